"""Durability: a driver SIGKILLed at several points and resumed each time stores every episode exactly once, with
the records of an uninterrupted one-worker run, whatever the worker count."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENV, TLCBENCH

from tlcbench.reports.record_format import TIMING_FIELDS

pytestmark = pytest.mark.slow

RUN = ["run", "--policy", "random", "--suite", "libero_object", "--tasks", "0", "--episodes", "5", "--max-steps", "20"]


def stored(out: Path) -> list[dict]:
    path = out / "episodes.jsonl"
    if not path.exists():
        return []
    # A line torn by the kill is no record (the next open cuts it off).
    return [json.loads(line) for line in path.read_bytes().decode().splitlines(keepends=True) if line.endswith("\n")]


def run_until_killed(out: Path, records: int, *extra: str) -> None:
    """Start the run and SIGKILL its driver once `records` records are stored in all."""
    process = subprocess.Popen(
        [TLCBENCH, *RUN, "--out", str(out), *extra], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 180
    while len(stored(out)) < records:
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before the kill"
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()


def test_killed_twice_and_resumed_gives_the_records_of_an_uninterrupted_run(tmp_path: Path) -> None:
    # Killed once running its episodes in its own process (one worker), once with a pool of two.
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    run_until_killed(killed, 1)
    run_until_killed(killed, 3, "--workers", "2")
    assert len(stored(killed)) < 5, "the second kill came too late to interrupt the run"
    resumed = subprocess.run([TLCBENCH, *RUN, "--out", str(killed)], env=ENV, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    uninterrupted = subprocess.run([TLCBENCH, *RUN, "--out", str(clean)], env=ENV, capture_output=True, text=True)
    assert uninterrupted.returncode == 0, uninterrupted.stderr

    keys = [r["key"] for r in stored(killed)]
    assert len(keys) == len(set(keys)) == 5  # none twice, none missing
    # Each record names the invocation that wrote it: the first and the resume wrote some, the second maybe.
    assert 2 <= len({r["run_id"] for r in stored(killed)}) <= 3

    def outcomes(out: Path) -> dict[str, dict]:
        return {r["key"]: {k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in stored(out)}

    assert outcomes(killed) == outcomes(clean)


def test_an_official_variant_run_killed_and_resumed_loses_nothing(tmp_path: Path) -> None:
    official = ["run", "--policy", "random", "--suite", "libero_plus_spatial", "--category", "camera,noise",
                "--sample", "6", "--max-steps", "20", "--workers", "2"]  # fmt: skip
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    process = subprocess.Popen(
        [TLCBENCH, *official, "--out", str(killed)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 180
    while len(stored(killed)) < 2:
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before the kill"
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert len(stored(killed)) < 6
    for out in (killed, clean):
        done = subprocess.run([TLCBENCH, *official, "--out", str(out)], env=ENV, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    outcomes = [{r["key"]: {k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in stored(out)}
                for out in (killed, clean)]  # fmt: skip
    assert len(outcomes[0]) == len(stored(killed)) == 6
    assert outcomes[0] == outcomes[1]
