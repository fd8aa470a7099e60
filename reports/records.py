"""Reading episode records (``<run>/episodes.jsonl``, one JSON object per line) for reports.

The record format is the documented contract between the harness and the reports, so this module reads it
on its own and imports nothing from ``tlcbench.bench``. Reading is tolerant where writing is strict: a report
on a partial or damaged run still shows everything that can be read, and lists what could not::

    records, corrupt = load_records([Path("runs/smolvla"), Path("runs/tlc_dit")])
    for line in corrupt:
        print(f"skipped {line.path}:{line.line_no}")

Beside the records a run folder may hold media, named by the episode key (written by ``tlcbench run`` with
``--save-frames`` / ``--save-video``; the reports only read them when present)::

    <run>/episodes.jsonl        one record per line
    <run>/frames/<key>.png      the episode's first frame as the policy saw it (perturbation applied),
                                RGB, any size; several cameras may be tiled side by side in the one image
    <run>/videos/<key>.mp4      the episode's video
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tlcbench.bench.core.record import EPISODES_FILE, FRAMES_DIR, VIDEOS_DIR, frame_path, log_lines, video_path

__all__ = [
    "EPISODES_FILE",
    "FRAMES_DIR",
    "VIDEOS_DIR",
    "CorruptLine",
    "RunRecords",
    "drop_duplicate_keys",
    "episodes_file",
    "frame_path",
    "load_records",
    "load_runs",
    "video_path",
]

# The format's names are owned by bench.core.record; re-exported here for the readers that load records.


@dataclass(frozen=True)
class CorruptLine:
    """A line of an episodes file that is not a JSON object, skipped by the reports."""

    path: Path  # the episodes.jsonl file
    line_no: int  # 1-based, as an editor or `sed -n Np` counts
    text: str  # the raw line (undecodable bytes replaced)


@dataclass(frozen=True)
class RunRecords:
    """The records of one run folder, kept apart so that its media can be found next to them."""

    folder: Path  # the run folder (the parent of the episodes file when a file was given)
    records: list[dict[str, Any]]  # in file order
    corrupt: list[CorruptLine]  # lines that could not be parsed, skipped


def episodes_file(run: Path) -> Path:
    """The episodes file of a run folder; the file itself is accepted too."""
    run = Path(run)
    if not run.exists():
        raise FileNotFoundError(f"no run folder or episodes file at {run}")
    path = run / EPISODES_FILE if run.is_dir() else run
    if not path.is_file():
        raise FileNotFoundError(f"{run} holds no {EPISODES_FILE} (not a tlcbench run folder?)")
    return path


def _read_one(path: Path) -> tuple[list[dict[str, Any]], list[CorruptLine]]:
    records: list[dict[str, Any]] = []
    corrupt: list[CorruptLine] = []
    # A final line without "\n" is still being written (or torn by a crash): kept when it parses, reported otherwise.
    for line in log_lines(path.read_bytes()):
        if line.record is not None:
            records.append(line.record)
        else:
            corrupt.append(
                CorruptLine(path=path, line_no=line.line_no, text=line.raw.decode("utf-8", errors="replace"))
            )
    return records, corrupt


def load_runs(run_dirs: Sequence[Path]) -> list[RunRecords]:
    """The records of each given run, in the order given.

    Raises ``FileNotFoundError`` for a path that is not a run, and ``ValueError`` for a run without a single
    record (a table of nothing would look like a result).
    """
    runs: list[RunRecords] = []
    for run in run_dirs:
        path = episodes_file(run)
        records, corrupt = _read_one(path)
        if not records:
            detail = f" ({len(corrupt)} corrupt lines)" if corrupt else ""
            raise ValueError(f"no episode records in {path}{detail}")
        runs.append(RunRecords(folder=path.parent, records=records, corrupt=corrupt))
    return runs


def load_records(run_dirs: Sequence[Path]) -> tuple[list[dict[str, Any]], list[CorruptLine]]:
    """All episode records of the given runs, in file order, plus the lines that could not be parsed.

    Raises as ``load_runs`` does.
    """
    runs = load_runs(run_dirs)
    return [r for run in runs for r in run.records], [line for run in runs for line in run.corrupt]


def drop_duplicate_keys(records: Sequence[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The records with each episode key kept once (the first), and how many repeats were dropped.

    The same episode can reach a report twice (one run folder given twice, or copied into another); counting
    it twice would inflate n. Records without a key are all kept.
    """
    seen: set[str] = set()
    kept: list[dict[str, Any]] = []
    for record in records:
        key = record.get("key")
        if isinstance(key, str):
            if key in seen:
                continue
            seen.add(key)
        kept.append(record)
    return kept, len(records) - len(kept)
