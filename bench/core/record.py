"""The one owner of the run-folder format: file names, media paths, record fields, statuses, and the tally.

The harness writes it (`bench.engine.records` builds every record, `bench.engine.store` and `bench.engine.driver`
write them) and the reports read it; both take every name from here, so the format is defined once::

    <run>/manifest.json         MANIFEST_FILE: the run's spec, versions, git revision, host (written first)
    <run>/episodes.jsonl        EPISODES_FILE: one record per line, RECORD_FIELDS at least
    <run>/frames/<key>.png      frame_path: the episode's first frame as the policy saw it (when filmed)
    <run>/videos/<key>.mp4      video_path: the episode's video (when filmed)
    <run>/.tlcbench.lock        held by the one run writing the folder (bench.engine.store)
    <run>/episodes.damaged.jsonl  lines `tlcbench salvage` moved out of a damaged log (only after one)

A record's status is STATUS_OK (it ran to an outcome: success or failure) or STATUS_ERROR (the harness failed:
no outcome); an error record says what kind of error it was (`error_kind`, one decision made where the episode
ended: `ErrorKind`; records written before the field existed are read by their message's prefix). Every table
counts episodes with `Tally`: errors apart, never as failures, and anything but "ok" (a status a newer writer
might add, or none) as no outcome.

>>> tally = Tally()
>>> for record in ({"status": "ok", "success": True}, {"status": "ok", "success": False}, {"status": "error"}):
...     tally.add(record)
>>> (tally.n, tally.successes, tally.errors, tally.rate)
(2, 1, 1, 0.5)
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NotRequired, TypedDict, get_args

__all__ = [
    "CHANGE_KEY",
    "DAMAGED_FILE",
    "EPISODES_FILE",
    "ERROR_KINDS",
    "FRAMES_DIR",
    "LOCK_FILE",
    "MANIFEST_FILE",
    "MEDIA_MISSING",
    "RECORD_FIELDS",
    "STATUSES",
    "STATUS_ERROR",
    "STATUS_OK",
    "TIMING_FIELDS",
    "VIDEOS_DIR",
    "EpisodeRecord",
    "ErrorKind",
    "LogLine",
    "Tally",
    "error_kind_of",
    "frame_path",
    "has_outcome",
    "log_lines",
    "video_path",
]

MANIFEST_FILE = "manifest.json"
EPISODES_FILE = "episodes.jsonl"
FRAMES_DIR = "frames"
VIDEOS_DIR = "videos"
LOCK_FILE = ".tlcbench.lock"  # held by the one run writing the folder
DAMAGED_FILE = "episodes.damaged.jsonl"  # the lines `tlcbench salvage` moved out of a damaged log

STATUS_OK = "ok"  # ran to an outcome: `success` says which
STATUS_ERROR = "error"  # the harness failed (policy exception, simulator, worker death, timeout): no outcome
STATUSES = (STATUS_OK, STATUS_ERROR)

# The documented fields every record has (docs/architecture.md, "The episode record"); writers may add more, never
# rename these.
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
# unperturbed episode (bench/engine/change.py writes it, reports/change.py reads it); {"error": ...} when it failed.
CHANGE_KEY = "change"

# What kind of error an error record is, decided once where the episode ended (bench.engine.faults.error_kind):
# the policy's own fault (its seeds reproduce it: never run again), an infrastructure failure (the env, a dead
# worker, a server that is gone: run again under --retries), an episode over --episode-timeout, memory exhausted.
ErrorKind = Literal["policy", "infra", "timeout", "oom"]
ERROR_KINDS: tuple[ErrorKind, ...] = get_args(ErrorKind)
# The message prefixes that said the kind before `error_kind` existed (still written, for people reading a log).
_LEGACY_PREFIXES: dict[str, ErrorKind] = {"policy: ": "policy", "timeout: ": "timeout", "out of memory: ": "oom"}


class EpisodeRecord(TypedDict):
    """One line of `episodes.jsonl`: what `bench.engine.records.base_record` builds and the reports read."""

    key: str
    run_id: str | None
    suite: str  # the suite part
    task_id: int
    task_name: str
    instruction: str  # the task's own
    policy_instruction: str  # what the policy was given (a language perturbation's rewrite)
    init_state: int
    perturbation: dict[str, Any]  # group, name, level, params (drawn or fixed), measured
    policy: dict[str, Any]  # name, checkpoint, config_digest
    seed: int
    variant: str
    success: bool
    steps: int
    status: str  # STATUS_OK | STATUS_ERROR
    error: str | None
    error_kind: NotRequired[ErrorKind | None]  # on error records written since the field exists
    retries: int
    wall_s: float
    sim_s: float
    policy_s: float
    protocol: NotRequired[dict[str, Any]]  # name, image_size, max_steps, seeding
    official: NotRequired[dict[str, Any]]  # a benchmark suite's episode: its variant, category, base pair
    server: NotRequired[dict[str, Any]]  # a policy behind a server: which, and the time waited on it
    change: NotRequired[dict[str, Any]]  # CHANGE_KEY
    media_missing: NotRequired[str]  # MEDIA_MISSING


def error_kind_of(record: Mapping[str, Any]) -> ErrorKind | None:
    """The kind of an error record (None for a record with an outcome): its `error_kind`, or for a record written
    before that field, what its message's prefix said (no prefix: an infrastructure error)."""
    if record.get("status") != STATUS_ERROR:
        return None
    kind = record.get("error_kind")
    if kind in ERROR_KINDS:
        return kind
    message = str(record.get("error") or "")
    return next((k for prefix, k in _LEGACY_PREFIXES.items() if message.startswith(prefix)), "infra")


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


@dataclass(frozen=True)
class LogLine:
    """One line of `episodes.jsonl` as read back: its number (as `sed -n Np` counts), its bytes, and what it is."""

    line_no: int
    raw: bytes  # without the newline
    ended: bool  # False for a last line without "\n" (still being written, or torn by a crash)
    record: dict[str, Any] | None  # the JSON object on it, if it holds one
    problem: str | None  # why it is not an episode record (None: it is one, with a string `key`)


def log_lines(data: bytes) -> Iterator[LogLine]:
    """The lines of an episode log, blank ones left out: the one parser of `episodes.jsonl`, used by the store (a
    resume), `tlcbench salvage` and the reports, which each decide what to do with a line that is not a record.

    Lines are split on "\\n" only, the separator the store writes.
    """
    pieces = data.split(b"\n")
    for line_no, raw in enumerate(pieces, start=1):
        if not raw.strip():
            continue
        ended = line_no < len(pieces)
        try:
            parsed = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            yield LogLine(line_no, raw, ended, None, f"corrupt record ({exc})")
            continue
        record = parsed if isinstance(parsed, dict) else None
        keyed = record is not None and isinstance(record.get("key"), str)
        yield LogLine(line_no, raw, ended, record, None if keyed else "not an episode record (no 'key')")
