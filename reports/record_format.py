"""The one owner of the run-folder format: file names, media paths, record fields, statuses, and the tally.

The harness writes it (`bench.rollout` builds records, `bench.store` and `bench.driver` write them) and the reports
read it; both take every name from here, so the format is defined once::

    <run>/manifest.json         MANIFEST_FILE: the run's spec, versions, git revision, host (written first)
    <run>/episodes.jsonl        EPISODES_FILE: one record per line, RECORD_FIELDS at least
    <run>/frames/<key>.png      frame_path: the episode's first frame as the policy saw it (when filmed)
    <run>/videos/<key>.mp4      video_path: the episode's video (when filmed)
    <run>/.tlcbench.lock        held by the one run writing the folder (bench.store)
    <run>/episodes.damaged.jsonl  lines `tlcbench salvage` moved out of a damaged log (only after one)

A record's status is STATUS_OK (it ran to an outcome: success or failure) or STATUS_ERROR (the harness failed:
no outcome). Every table counts episodes with `Tally`: errors apart, never as failures, and anything but "ok"
(a status a newer writer might add, or none) as no outcome.

>>> tally = Tally()
>>> for record in ({"status": "ok", "success": True}, {"status": "ok", "success": False}, {"status": "error"}):
...     tally.add(record)
>>> (tally.n, tally.successes, tally.errors, tally.rate)
(2, 1, 1, 0.5)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "CHANGE_KEY",
    "EPISODES_FILE",
    "FRAMES_DIR",
    "MANIFEST_FILE",
    "MEDIA_MISSING",
    "RECORD_FIELDS",
    "STATUSES",
    "STATUS_ERROR",
    "STATUS_OK",
    "TIMING_FIELDS",
    "VIDEOS_DIR",
    "Tally",
    "frame_path",
    "has_outcome",
    "video_path",
]

MANIFEST_FILE = "manifest.json"
EPISODES_FILE = "episodes.jsonl"
FRAMES_DIR = "frames"
VIDEOS_DIR = "videos"

STATUS_OK = "ok"  # ran to an outcome: `success` says which
STATUS_ERROR = "error"  # the harness failed (policy exception, simulator, worker death, timeout): no outcome
STATUSES = (STATUS_OK, STATUS_ERROR)

# The documented fields every record has (DESIGN.md, "Episode record"); writers may add more, never rename these.
RECORD_FIELDS = (
    "key",
    "run_id",
    "suite",
    "task_id",
    "task_name",
    "instruction",
    "policy_instruction",
    "init_state",
    "perturbation",
    "policy",
    "seed",
    "variant",
    "success",
    "steps",
    "status",
    "error",
    "retries",
    "wall_s",
    "sim_s",
    "policy_s",
)

# An optional field: why a filmed episode has no video or first frame on disk (e.g. the disk was full); a report
# links only files that exist, and every media file is written whole or not at all.
MEDIA_MISSING = "media_missing"

# An optional field of a perturbed episode: how much its perturbation changed what the policy saw against its paired
# unperturbed episode (bench/change.py writes it, reports/change.py reads it); {"error": ...} when it failed.
CHANGE_KEY = "change"

# Fields that differ between two runs of the same episode (which invocation, how long it took): all others are equal.
TIMING_FIELDS = ("run_id", "wall_s", "sim_s", "policy_s")


def frame_path(run: Path, key: str) -> Path:
    """Where a run folder keeps the first frame of an episode (it may not exist)."""
    return Path(run) / FRAMES_DIR / f"{key}.png"


def video_path(run: Path, key: str) -> Path:
    """Where a run folder keeps the video of an episode (it may not exist)."""
    return Path(run) / VIDEOS_DIR / f"{key}.mp4"


def has_outcome(record: Mapping[str, Any]) -> bool:
    """Whether the episode ran to an outcome (its `success` counts); errors and unknown statuses do not."""
    return record.get("status") == STATUS_OK


@dataclass
class Tally:
    """Episodes counted as every table counts them: n with an outcome, their successes, errors apart."""

    n: int = 0
    successes: int = 0
    errors: int = 0

    def add(self, record: Mapping[str, Any]) -> None:
        if has_outcome(record):
            self.n += 1
            self.successes += bool(record.get("success"))
        else:
            self.errors += 1

    @property
    def rate(self) -> float | None:
        """successes / n in [0, 1]; None without an outcome."""
        return self.successes / self.n if self.n else None
