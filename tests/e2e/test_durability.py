"""Durability: a driver SIGKILLed at several points, a run preempted (SIGTERM to its process group, then SIGKILL),
a full disk and a log damaged in the middle: resumed each time, every episode is stored exactly once, with the
records of an uninterrupted one-worker run, whatever the worker count."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.cli import ENV, TLCBENCH, error_line, small_filesystem
from tlcbench.bench.core.record import MEDIA_MISSING, TIMING_FIELDS, frame_path, video_path

RUN = ["run", "--policy", "random", "--suite", "libero_object", "--tasks", "0", "--episodes", "5", "--max-steps", "20"]


def stored(out: Path) -> list[dict]:
    path = out / "episodes.jsonl"
    if not path.exists():
        return []
    # A line torn by the kill is no record (the next open cuts it off).
    return [json.loads(line) for line in path.read_bytes().decode().splitlines(keepends=True) if line.endswith("\n")]


def outcomes(out: Path) -> dict[str, dict]:
    return {r["key"]: {k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in stored(out)}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RUN once without a fault, in its own process (the records every faulted run must end with)."""
    out = tmp_path_factory.mktemp("clean") / "run"
    done = subprocess.run([TLCBENCH, *RUN, "--out", str(out)], env=ENV, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return out


def wait_for_records(process: subprocess.Popen, out: Path, records: int) -> None:
    deadline = time.monotonic() + 180
    while len(stored(out)) < records:
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before the fault"
        time.sleep(0.02)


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


def test_killed_twice_and_resumed_gives_the_records_of_an_uninterrupted_run(
    tmp_path: Path, uninterrupted: Path
) -> None:
    # Killed once running its episodes in its own process (one worker), once with a pool of two.
    killed = tmp_path / "killed"
    run_until_killed(killed, 1)
    run_until_killed(killed, 3, "--workers", "2")
    assert len(stored(killed)) < 5, "the second kill came too late to interrupt the run"
    resumed = subprocess.run([TLCBENCH, *RUN, "--out", str(killed)], env=ENV, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr

    keys = [r["key"] for r in stored(killed)]
    assert len(keys) == len(set(keys)) == 5  # none twice, none missing
    # Each record names the invocation that wrote it: the first and the resume wrote some, the second maybe.
    assert 2 <= len({r["run_id"] for r in stored(killed)}) <= 3
    assert outcomes(killed) == outcomes(uninterrupted)


def test_preempted_by_sigterm_to_its_group_then_sigkill_in_the_grace_a_run_loses_nothing(
    tmp_path: Path, uninterrupted: Path
) -> None:
    out = tmp_path / "run"

    def start(*extra: str) -> subprocess.Popen:
        # A session of its own, as a scheduler's job step: the signals go to its whole process group.
        command = [TLCBENCH, *RUN, "--out", str(out), "--workers", "2", *extra]
        return subprocess.Popen(
            command, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )

    first = start("--stop-grace", "60")
    wait_for_records(first, out, 1)
    at_signal = len(stored(out))
    os.killpg(first.pid, signal.SIGTERM)
    _, stderr = first.communicate(timeout=120)
    assert first.returncode == 128 + signal.SIGTERM, stderr
    assert (
        stderr.decode()
        .rstrip()
        .endswith(f"resume with:\n  tlcbench {' '.join(RUN)} --out {out} --workers 2 --stop-grace 60")
    )
    # The episodes in progress (one per worker) finished in the grace, in workers the group's SIGTERM did not end;
    # none started after the signal.
    assert at_signal < len(stored(out)) <= at_signal + 2 < 5
    assert {r["status"] for r in stored(out)} == {"ok"}

    # Preempted again, and killed 0.3 s into its grace period (the scheduler's SIGKILL, to the whole group).
    second = start("--stop-grace", "60")
    wait_for_records(second, out, len(stored(out)) + 1)
    os.killpg(second.pid, signal.SIGTERM)
    time.sleep(0.3)
    os.killpg(second.pid, signal.SIGKILL)
    second.wait()
    finished = subprocess.run([TLCBENCH, *RUN, "--out", str(out)], env=ENV, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    keys = [r["key"] for r in stored(out)]
    assert len(keys) == len(set(keys)) == 5
    assert outcomes(out) == outcomes(uninterrupted)


def test_a_full_disk_stops_the_run_and_a_resume_after_freeing_space_finishes_it(
    tmp_path: Path, uninterrupted: Path
) -> None:
    # Each filmed episode needs ~240 kB (a 180 kB first frame, a 55 kB video): the first fits in 400 kB, the second's
    # frame does not.
    filmed = [*RUN[:-4], "--episodes", "3", *RUN[-2:], "--videos"]  # init states 0..2 of RUN, the same keys
    with small_filesystem(tmp_path / "disk", 400 * 1024) as disk:
        out = disk / "run"
        full = subprocess.run([TLCBENCH, *filmed, "--out", str(out)], env=ENV, capture_output=True, text=True)
        assert full.returncode == 4, full.stderr
        line = error_line(full)
        assert line.startswith(f"error: stopped: no space left writing {frame_path(out, stored(out)[1]['key'])} (")
        assert f" free on its disk); finished episodes are kept in {out}; " in line
        assert line.endswith(f"free some space, then resume with: tlcbench {' '.join(filmed)} --out {out}")
        first, second = stored(out)
        assert MEDIA_MISSING not in first and video_path(out, first["key"]).is_file()
        assert second[MEDIA_MISSING].startswith("no space left writing")  # stored, saying its media are missing
        assert not video_path(out, second["key"]).exists() and not frame_path(out, second["key"]).exists()
        assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]  # no partial file left behind

        subprocess.run(["mount", "-o", "remount,size=4m", str(disk)], check=True)
        resumed = subprocess.run([TLCBENCH, *filmed, "--out", str(out)], env=ENV, capture_output=True, text=True)
        assert resumed.returncode == 0, resumed.stderr
        assert "3 episodes, 2 already finished, 1 to run" in resumed.stderr
        keys = [r["key"] for r in stored(out)]
        assert len(keys) == len(set(keys)) == 3
        clean = outcomes(uninterrupted)
        without_note = {k: {f: v for f, v in r.items() if f != MEDIA_MISSING} for k, r in outcomes(out).items()}
        assert without_note == {k: clean[k] for k in keys}
        assert all(video_path(out, key).is_file() for key in keys if key != second["key"])


def test_a_log_damaged_in_the_middle_is_refused_naming_the_line_and_salvaged(
    tmp_path: Path, uninterrupted: Path
) -> None:
    out = tmp_path / "run"
    shutil.copytree(uninterrupted, out)
    lines = (out / "episodes.jsonl").read_bytes().splitlines(keepends=True)
    (out / "episodes.jsonl").write_bytes(b"".join([*lines[:2], b"\0" * 300 + b"\n", *lines[3:]]))  # record 3 lost
    refused = subprocess.run([TLCBENCH, *RUN, "--out", str(out)], env=ENV, capture_output=True, text=True)
    assert refused.returncode == 2
    line = error_line(refused)
    assert line.startswith(f"error: {out / 'episodes.jsonl'}, line 3: corrupt record (")
    assert line.endswith(f"keep the readable records with: tlcbench salvage {out}")

    salvaged = subprocess.run([TLCBENCH, "salvage", str(out)], env=ENV, capture_output=True, text=True)
    assert salvaged.returncode == 0, salvaged.stderr
    assert salvaged.stdout.splitlines() == [
        f"{out / 'episodes.jsonl'}: kept 4 records; moved 1 damaged lines (3) to {out / 'episodes.damaged.jsonl'}",
        f"resume with: tlcbench {' '.join(RUN)} --out {uninterrupted}",  # the command the manifest recorded
    ]
    resumed = subprocess.run([TLCBENCH, *RUN, "--out", str(out)], env=ENV, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "5 episodes, 4 already finished, 1 to run" in resumed.stderr
    assert outcomes(out) == outcomes(uninterrupted)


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
