"""The HTML report: one self-contained static page, readable offline.

Everything is inside the file: CSS and JavaScript inline, figures and frame thumbnails as base64 ``data:`` URIs, no
external URL. Episode videos stay in their run folders (``<run>/videos/<key>.mp4``) and are linked relative to the
page, so a report written beside its runs can be moved or archived together with them::

    runs = load_runs([Path("runs/multitask_dit"), Path("runs/tlc_dit")])
    records = [r for run in runs for r in run.records]
    layouts = {by: success_layout(records, by, reference="multitask_dit") for by in ("suite", "group", "level")}
    write_report(ReportInputs("LIBERO-plus", runs, records, layouts, figures={}), Path("report.html"))
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

from tlcbench.bench.core.record import MANIFEST_FILE, MEDIA_MISSING, frame_path, has_outcome, video_path
from tlcbench.reports.coverage import coverage_line
from tlcbench.reports.layouts import GROUP_COLUMNS, UNPERTURBED, Layout, policy_identity, policy_labels
from tlcbench.reports.records import RunRecords
from tlcbench.reports.render import render_layout

__all__ = ["MAX_THUMBNAILS", "ReportInputs", "build_report", "write_report"]

MAX_THUMBNAILS = 240  # one per perturbation (group, name, level); beyond that the page would grow by megabytes
THUMBNAIL_WIDTH = 192  # pixels
_SECTION_TITLES = {
    "suite": "Success by suite (Table 2 layout)",
    "group": "Success by perturbation group (Table 3 layout)",
    "level": "Success by severity level",
    "task": "Success by task",
    "change": "Success by measured change (pixel MAE of the first frame)",
}
_FIGURE_TITLES = {
    "suites": "Success per suite",
    "groups": "Success per perturbation group",
    "severity": "Success against severity",
    "change": "Success against the measured change of what the policy saw",
}


@dataclass(frozen=True)
class ReportInputs:
    """What a report shows; the caller decides the filters and layouts."""

    title: str
    runs: Sequence[RunRecords]  # for provenance, corrupt lines and media
    records: Sequence[Mapping[str, Any]]  # the episodes shown (filtered, duplicates dropped)
    layouts: Mapping[str, Layout]  # by -> layout, shown in this order
    figures: Mapping[str, Any] = field(default_factory=dict)  # file stem -> matplotlib Figure


# -- Pieces --


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def _png_data_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _thumbnail(path: Path) -> str | None:
    """A frame shrunk to THUMBNAIL_WIDTH as a data URI; None for a file that is not a readable image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            image = image.convert("RGB")
            if image.width > THUMBNAIL_WIDTH:
                image = image.resize((THUMBNAIL_WIDTH, max(1, round(image.height * THUMBNAIL_WIDTH / image.width))))
            buffer = io.BytesIO()
            image.save(buffer, format="PNG", optimize=True)
    except (OSError, UnidentifiedImageError):
        return None
    return _png_data_uri(buffer.getvalue())


def _run_of_key(runs: Sequence[RunRecords]) -> dict[str, Path]:
    folders: dict[str, Path] = {}
    for run in runs:
        for record in run.records:
            folders.setdefault(str(record.get("key")), run.folder)
    return folders


def _perturbation(record: Mapping[str, Any]) -> tuple[str, str, str]:
    perturbation = record.get("perturbation") or {}
    return str(perturbation.get("group", "")), str(perturbation.get("name", "")), str(perturbation.get("level", ""))


def _runs_section(runs: Sequence[RunRecords]) -> str:
    items = []
    for run in runs:
        details = [f"{len(run.records)} records"]
        if run.corrupt:
            details.append(f"{len(run.corrupt)} corrupt lines skipped")
        try:
            manifest = json.loads((run.folder / MANIFEST_FILE).read_text())
        except (OSError, ValueError):
            manifest = {}
        if isinstance(manifest, dict):
            spec = manifest.get("spec") if isinstance(manifest.get("spec"), dict) else {}
            for label, value in (
                ("policy", spec.get("policy")),
                ("checkpoint", spec.get("checkpoint")),
                ("suite", spec.get("suite")),
                ("started", manifest.get("started_utc")),
                ("git", str(manifest.get("git") or "")[:12] or None),
            ):
                if value:
                    details.append(f"{label} {value}")
        items.append(f"<li><code>{_e(run.folder)}</code>: {_e(', '.join(details))}</li>")
    corrupt = [line for run in runs for line in run.corrupt]
    warning = ""
    if corrupt:
        lines = "".join(f"<li><code>{_e(line.path)}:{line.line_no}</code></li>" for line in corrupt[:50])
        more = f"<li>and {len(corrupt) - 50} more</li>" if len(corrupt) > 50 else ""
        warning = f'<div class="warning">Corrupt lines skipped (not counted anywhere):<ul>{lines}{more}</ul></div>'
    return f"<section><h2>Runs</h2><ul>{''.join(items)}</ul>{warning}</section>"


def _tables_section(layouts: Mapping[str, Layout]) -> str:
    parts = ["<section><h2>Tables</h2>"]
    parts.append(
        '<p class="note">Success in percent with n (episodes with an outcome) and the Wilson 95% interval per cell; '
        "error episodes are counted apart, never as failures. <em>Total (pooled)</em> counts every episode of the "
        "row, so it is not the mean of the columns. The best value per column is bold. A &Delta; row is the change "
        "against the reference policy on the episode variants both ran, in percentage points, with the two-sided "
        "exact McNemar p-value.</p>"
    )
    for by, layout in layouts.items():
        table = render_layout(layout, "html", ci=True)
        title = _e(_SECTION_TITLES.get(by, by))
        if by == "task":  # long: folded, so the paper's tables come first
            parts.append(f"<details><summary><h3>{title}</h3></summary>{table}</details>")
        else:
            parts.append(f"<h3>{title}</h3>{table}")
    parts.append("</section>")
    return "".join(parts)


def _figures_section(figures: Mapping[str, Any]) -> str:
    from tlcbench.reports.plots import figure_png

    if not figures:
        return ""
    images = []
    for name, figure in figures.items():
        title = _e(_FIGURE_TITLES.get(name, name))
        images.append(
            f'<figure><img alt="{title}" src="{_png_data_uri(figure_png(figure))}"><figcaption>{title}'
            " (bands and bars: Wilson 95%)</figcaption></figure>"
        )
    return f"<section><h2>Figures</h2>{''.join(images)}</section>"


def _frames_section(records: Sequence[Mapping[str, Any]], folders: Mapping[str, Path]) -> str:
    """The first frame of the first episode of each perturbation whose run saved frames."""
    found: dict[tuple[str, str, str], Path] = {}
    for record in records:
        perturbation = _perturbation(record)
        if perturbation in found or len(found) >= MAX_THUMBNAILS:
            continue
        key = str(record.get("key"))
        path = frame_path(folders[key], key) if key in folders else None
        if path is not None and path.is_file():
            found[perturbation] = path
    if not found:
        return ""
    order = {group: i for i, group in enumerate([UNPERTURBED, *GROUP_COLUMNS])}
    cards = []
    for group, name, level in sorted(found, key=lambda p: (order.get(p[0], len(order)), p)):
        uri = _thumbnail(found[group, name, level])
        if uri is None:
            continue
        caption = "unperturbed" if group == UNPERTURBED else f"{group} / {name} / level {level}"
        image = f'<img alt="{_e(caption)}" src="{uri}">'
        cards.append(f'<figure class="thumb">{image}<figcaption>{_e(caption)}</figcaption></figure>')
    return f'<section><h2>First frames per perturbation</h2><div class="gallery">{"".join(cards)}</div></section>'


def _link(target: Path, page_dir: Path) -> str:
    """A link to a local file, relative to the page so that both can move together."""
    try:
        relative = os.path.relpath(target.resolve(), page_dir.resolve())
    except ValueError:  # another drive (Windows): no relative path exists
        return target.resolve().as_uri()
    return quote(Path(relative).as_posix())


def _outcome(record: Mapping[str, Any]) -> str:
    if not has_outcome(record):
        return "error"
    return "success" if record.get("success") else "failure"


def _episodes_section(records: Sequence[Mapping[str, Any]], folders: Mapping[str, Path], page_dir: Path) -> str:
    labels = policy_labels(records)
    header = ["Policy", "Suite", "Task", "Init", "Group", "Perturbation", "Level", "Instruction given", "Outcome"]
    header += ["Steps", "Error", "Video", "Key"]
    rows = []
    for record in records:
        key = str(record.get("key"))
        group, name, level = _perturbation(record)
        video = video_path(folders[key], key) if key in folders else None
        link = f'<a href="{_e(_link(video, page_dir))}">video</a>' if video is not None and video.is_file() else ""
        if not link and record.get(MEDIA_MISSING):  # filmed, but the disk was full: say so rather than nothing
            link = f'<span title="{_e(record[MEDIA_MISSING])}">missing</span>'
        outcome = _outcome(record)
        cells = [
            _e(labels[policy_identity(record)]),
            _e(record.get("suite")),
            _e(record.get("task_id")),
            _e(record.get("init_state")),
            _e(group),
            _e(name),
            _e(level),
            _e(record.get("policy_instruction") or record.get("instruction")),
            _e(outcome),
            _e(record.get("steps")),
            _e(record.get("error")),
            link,
            f"<code>{_e(key)}</code>",
        ]
        rows.append(f'<tr class="{outcome}">' + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "".join(f"<th>{_e(name)}</th>" for name in header)
    return (
        "<section><h2>Episodes</h2>"
        '<p><input id="episode-filter" type="search" placeholder="Filter: words that must all appear in a row, '
        'e.g. tlc_dit camera failure" size="60"> <span id="episode-count"></span></p>'
        f'<div class="scroll"><table id="episodes"><thead><tr>{head}</tr></thead><tbody>'
        + "\n".join(rows)
        + "</tbody></table></div></section>"
    )


_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1400px; padding: 0 1em; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: 0.9em; margin: 0.5em 0 1em; }
th, td { border: 1px solid #ddd; padding: 0.25em 0.5em; text-align: right; vertical-align: top; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
.success-table tr.change td { color: #555; font-size: 0.85em; background: #fafafa; }
.detail { color: #666; font-size: 0.85em; white-space: nowrap; }
#episodes td, #episodes th { text-align: left; } #episodes tr.success td:nth-child(9) { color: #17692b; }
#episodes tr.failure td:nth-child(9) { color: #a11; } #episodes tr.error td:nth-child(9) { color: #a60; }
.scroll { max-height: 36em; overflow: auto; } .note { color: #444; max-width: 70em; }
.warning { background: #fff4e0; border: 1px solid #e0b060; padding: 0.5em 1em; }
.gallery { display: flex; flex-wrap: wrap; gap: 0.8em; } figure { margin: 0.5em 0; }
figure.thumb { width: 192px; font-size: 0.8em; } figure img { max-width: 100%; }
details summary h3 { display: inline; cursor: pointer; }
"""

# Plain JavaScript, no library: every word of the filter must occur in a row's text (case-insensitive).
_SCRIPT = """
(function () {
  var input = document.getElementById("episode-filter");
  var count = document.getElementById("episode-count");
  var rows = Array.prototype.slice.call(document.querySelectorAll("#episodes tbody tr"));
  var texts = rows.map(function (row) { return row.textContent.toLowerCase(); });
  function apply() {
    var words = input.value.toLowerCase().split(/\\s+/).filter(Boolean);
    var shown = 0;
    rows.forEach(function (row, i) {
      var match = words.every(function (w) { return texts[i].indexOf(w) !== -1; });
      row.style.display = match ? "" : "none";
      shown += match;
    });
    count.textContent = shown + " of " + rows.length + " episodes";
  }
  var timer = null;
  input.addEventListener("input", function () { clearTimeout(timer); timer = setTimeout(apply, 120); });
  // A filter in the address (report.html#filter=camera%20failure) can be bookmarked or shared.
  if (location.hash.indexOf("#filter=") === 0) { input.value = decodeURIComponent(location.hash.slice(8)); }
  apply();
})();
"""


# -- The page --


def build_report(inputs: ReportInputs, page_dir: Path) -> str:
    """The page as a string; ``page_dir`` is the folder it will be written to (video links are relative to it)."""
    folders = _run_of_key(inputs.runs)
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    n_errors = sum(not has_outcome(record) for record in inputs.records)
    summary = f"{len(inputs.records)} episodes ({n_errors} without an outcome), generated {generated}"
    coverage = coverage_line(inputs.records)  # official variants: over which of them the totals pool
    body = [
        f"<h1>{_e(inputs.title)}</h1><p>{_e(summary)}</p>"
        + (f'<p class="note">{_e(coverage)}</p>' if coverage else ""),
        _runs_section(inputs.runs),
        _tables_section(inputs.layouts),
        _figures_section(inputs.figures),
        _frames_section(inputs.records, folders),
        _episodes_section(inputs.records, folders, page_dir),
    ]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_e(inputs.title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
        + "\n".join(part for part in body if part)
        + f"\n<script>{_SCRIPT}</script>\n</body>\n</html>\n"
    )


def write_report(inputs: ReportInputs, out: Path) -> Path:
    """Build the page and write it to ``out`` atomically (a reader never sees half a page); returns ``out``."""
    out = Path(out)
    page = build_report(inputs, out.parent)  # first, so that a failure leaves nothing behind
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    partial.write_text(page, encoding="utf-8")
    os.replace(partial, out)
    return out
