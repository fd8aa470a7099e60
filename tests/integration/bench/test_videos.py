"""`tlcbench run --videos`: every episode filmed into the run folder, what the report links; nothing without it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.bench.engine.videos import EpisodeFilm, decode_video
from tlcbench.reports.records import frame_path, video_path

RUN = ["run", "--policy", "scripted", "--suite", "libero_object", "--tasks", "0", "--episodes", "1"]


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_videos_film_every_step_of_every_episode_and_the_report_links_them(tmp_path: Path) -> None:
    out = tmp_path / "filmed"
    result = CliRunner().invoke(app, [*RUN, "--max-steps", "5", "--perturb", "gaussian_noise", "--levels", "5",
                                      "--videos", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    (record,) = _records(out)
    assert "_media" not in record and record["status"] == "ok"
    frames = decode_video(video_path(out, record["key"]).read_bytes())
    # The reset's frame and one per step; both cameras side by side, as the policy would see them (noisy).
    assert len(frames) == 1 + record["steps"] == 6
    side = record["protocol"]["image_size"]  # the default protocol's render size
    assert side == 256 and frames[0].shape == (side, 2 * side, 3)
    first = cv2.cvtColor(cv2.imread(str(frame_path(out, record["key"]))), cv2.COLOR_BGR2RGB)
    assert first.shape == (side, 2 * side, 3) and first.std() > 20
    # The PNG is lossless; the video is close to it where no noise was added (the wrist camera, right half).
    assert np.abs(first[:, side:].astype(int) - frames[0][:, side:]).mean() < 8
    assert not list(out.rglob(".*.tmp"))  # written atomically
    report = CliRunner().invoke(app, ["report", str(out), "--out", str(tmp_path / "report.html")])
    assert report.exit_code == 0, report.output
    page = (tmp_path / "report.html").read_text()
    assert f"videos/{record['key']}.mp4" in page


def test_without_videos_nothing_is_filmed(tmp_path: Path) -> None:
    out = tmp_path / "plain"
    result = CliRunner().invoke(app, [*RUN, "--max-steps", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert not (out / "videos").exists() and not (out / "frames").exists()
    assert _records(out)[0]["status"] == "ok"


def test_a_film_is_upright_and_side_by_side() -> None:
    film = EpisodeFilm()
    agent = np.zeros((4, 6, 3), np.uint8)
    agent[0, 0] = 255  # LIBERO renders upside down: the top-left pixel ends bottom-right
    film.add({"pixels": {"image": agent, "image2": np.full((4, 6, 3), 7, np.uint8)}})
    film.add({"robot_state": {}})  # a step without pixels adds nothing
    (frame,) = film.frames
    assert frame.shape == (4, 12, 3) and frame[3, 5].tolist() == [255, 255, 255] and frame[0, 6:].max() == 7
    assert EpisodeFilm().encode() == {}
