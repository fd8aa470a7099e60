"""The HTML report: self-contained, with frames and video links, and a real browser shows its table."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.support.records import BASELINE, OURS, group_records, write_runs
from tlcbench.bench.core.record import MEDIA_MISSING
from tlcbench.reports.html import ReportInputs, write_report
from tlcbench.reports.layouts import success_layout
from tlcbench.reports.plots import severity_figure, success_bars_figure
from tlcbench.reports.records import frame_path, load_runs, video_path

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1200,900",
]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A report of two policies; OURS saved a first frame for camera level 1 and a video of v1."""
    folder = tmp_path_factory.mktemp("report")
    runs = write_runs(folder / "runs", group_records())
    frame = np.zeros((64, 128, 3), dtype=np.uint8)
    frame[:, 64:] = (200, 40, 40)  # two "cameras" side by side, one red
    for key in (f"{OURS}-None-v1", f"{OURS}-None-u1"):
        frame_path(runs[1], key).parent.mkdir(exist_ok=True)
        Image.fromarray(frame).save(frame_path(runs[1], key))
    video_path(runs[1], f"{OURS}-None-v1").parent.mkdir()
    video_path(runs[1], f"{OURS}-None-v1").write_bytes(b"not really a video")
    # u1 was filmed on a full disk: its record says why it has no video (bench.engine.driver), and no file exists.
    log = runs[1] / "episodes.jsonl"
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    for record in lines:
        if record["key"] == f"{OURS}-None-u1":
            record[MEDIA_MISSING] = "no space left writing x.mp4 (No space left on device; 0 B free on its disk)"
    log.write_text("".join(json.dumps(record) + "\n" for record in lines))

    loaded = load_runs(runs)
    records = [r for run in loaded for r in run.records]
    layouts = {by: success_layout(records, by, reference=BASELINE) for by in ("suite", "group", "level", "task")}
    figures = {
        "groups": success_bars_figure(layouts["group"]),
        "severity": severity_figure(success_layout(records, by="level")),
    }
    out = folder / "site" / "report.html"
    return write_report(ReportInputs("Camera study", loaded, records, layouts, figures), out)


def test_the_page_is_self_contained(report: Path) -> None:
    page = report.read_text()
    assert not re.search(r"https?://", page)  # nothing to fetch: readable offline
    assert '<link rel="stylesheet"' not in page and "<script src" not in page
    sources = re.findall(r'src="([^"]*)"', page)
    assert len(sources) == 4  # 2 figures + 2 thumbnails (camera level 1, unperturbed)
    assert all(src.startswith("data:image/png;base64,") for src in sources)
    assert not (report.parent / ".report.html.partial").exists()


def test_frames_and_videos_are_shown_when_the_run_saved_them(report: Path) -> None:
    page = report.read_text()
    assert "<figcaption>unperturbed</figcaption>" in page
    assert "<figcaption>camera / camera_shift / level 1</figcaption>" in page
    links = re.findall(r'href="([^"]*)"', page)
    assert links == [f"../runs/{OURS}/videos/{OURS}-None-v1.mp4"]  # relative: moves with the runs
    assert (report.parent / links[0]).resolve().is_file()
    # A video the full disk refused is named missing, never linked.
    assert (
        page.count('<span title="no space left writing x.mp4 (No space left on device; 0 B free on its disk)">missing')
        == 1
    )


def chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.fail("chromium is not installed: `make setup` installs the Debian package chromium for this test")
    return found


def test_headless_chromium_shows_the_table(report: Path, tmp_path: Path) -> None:
    shot = tmp_path / "shot.png"
    flags = [*CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
    subprocess.run(
        [chromium(), *flags, f"--screenshot={shot}", report.as_uri()], capture_output=True, timeout=60, check=True
    )
    pixels = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert pixels.shape == (900, 1200)
    assert pixels.std() > 10  # not a blank page
    assert (pixels < 80).mean() > 0.005  # dark text on the light page

    # The DOM after the scripts ran: the tables' values and the episode filter, set from the address.
    url = report.as_uri() + "#filter=camera%20failure%20tlc_dit"
    dom = subprocess.run(
        [chromium(), *flags, "--dump-dom", url], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    assert "<h1>Camera study</h1>" in dom
    assert "<strong>80.00</strong>" in dom and "37.50" in dom
    assert "+37.50 pp, p=0.375" in dom
    # OURS failed only v7 and v8 (camera): 2 of the 25 episodes match every word of the filter.
    assert re.search(r'<span id="episode-count">2 of 25 episodes</span>', dom), dom[-3000:]


def test_no_figure_of_the_report_is_empty(report: Path, tmp_path: Path) -> None:
    """Every figure carries ink: axes, bars or lines, not a blank canvas (what Chromium shows is what is embedded)."""
    import base64
    import io

    html = report.read_text()
    images = re.findall(r'<figure><img alt="([^"]*)" src="data:image/png;base64,([^"]+)"', html)
    assert len(images) == 2
    for title, data in images:
        pixels = np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("L"), dtype=float)
        ink = (pixels < 128).mean()
        assert ink > 0.01, f"figure '{title}' is empty ({ink:.2%} dark pixels)"
        # Data beyond axes and labels: more than two grey levels in use (bars or lines drawn in colour).
        assert len(np.unique(pixels.round())) > 10, f"figure '{title}' shows no data"
    # Chromium decodes and lays out both figures: they appear in the page it renders.
    dom = subprocess.run(
        [chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'p'}", "--dump-dom", report.as_uri()],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    assert dom.count("<figure><img") == 2
