"""Faults through the CLI: policy errors, dead workers, memory exhausted and hung episodes become error records
and the run goes on."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.cli import TLCBENCH, error_line, install_fault_plugin, run_tlcbench

RUN = ["run", "--suite", "libero_object", "--tasks", "0", "--max-steps", "5"]


@pytest.fixture(scope="module")
def fault_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    site = install_fault_plugin(tmp_path_factory.mktemp("site"))
    return {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(site)}


def tlcbench(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return run_tlcbench(*args, env=env, timeout=300)


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.parametrize(
    ("policy", "error"),
    [("fault_raise", "policy: RuntimeError: policy fault on purpose"), ("fault_nan", "policy: non-finite action")],
)
def test_a_policy_error_is_recorded_never_retried_and_the_run_finishes(
    fault_env: dict[str, str], tmp_path: Path, policy: str, error: str
) -> None:
    done = tlcbench(fault_env, *RUN, "--policy", policy, "--episodes", "2", "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    stored = records(tmp_path / "run")
    assert [(r["status"], r["error"], r["retries"], r["success"]) for r in stored] == [("error", error, 0, False)] * 2
    assert "ran 2 episodes, 2 errors" in done.stderr


def test_a_segfaulting_worker_becomes_error_records_after_its_retries(
    fault_env: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    done = tlcbench(fault_env, *RUN, "--policy", "fault_segv", "--episodes", "2", "--workers", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    stored = records(out)
    assert len({r["key"] for r in stored}) == len(stored) == 2
    assert all(r["status"] == "error" and r["error"].startswith("BrokenProcessPool") for r in stored)
    assert [r["retries"] for r in stored] == [1, 1]  # worker death is infrastructure: run again once (default)


@pytest.fixture
def memory_cgroup() -> Iterator[Path]:
    """A memory cgroup that lets its processes allocate 200 MiB more (the fault_oom policy joins it): past that,
    the kernel's out-of-memory killer ends the process. Needs root and a memory controller (cgroup v1 or v2)."""
    limit = 200 << 20
    v1, v2 = Path("/sys/fs/cgroup/memory"), Path("/sys/fs/cgroup")
    if (v1 / "cgroup.procs").exists():
        group, limit_file = v1 / f"tlcbench-test-{os.getpid()}", "memory.limit_in_bytes"
    elif "memory" in ((v2 / "cgroup.controllers").read_text() if (v2 / "cgroup.controllers").exists() else ""):
        group, limit_file = v2 / f"tlcbench-test-{os.getpid()}", "memory.max"
    else:
        pytest.skip("no memory cgroup controller here: the out-of-memory killer cannot be provoked")
    try:
        group.mkdir()
        (group / limit_file).write_text(str(limit))
    except OSError as exc:
        pytest.skip(f"cannot make a memory cgroup here ({exc}): the out-of-memory killer cannot be provoked")
    try:
        yield group
    finally:
        with contextlib.suppress(OSError):
            group.rmdir()


def oom_kills(group: Path) -> int:
    """How many processes the kernel's out-of-memory killer ended in `group`."""
    for name in ("memory.oom_control", "memory.events"):  # v1, v2
        if (group / name).exists():
            fields = dict(line.split() for line in (group / name).read_text().splitlines())
            return int(fields.get("oom_kill", 0))
    raise AssertionError(f"{group} has no out-of-memory counter")


def test_a_worker_the_kernel_kills_for_memory_is_retried_on_a_fresh_worker(
    fault_env: dict[str, str], tmp_path: Path, memory_cgroup: Path
) -> None:
    env = {**fault_env, "TLCBENCH_FAULT_MARKER": str(tmp_path / "hogged"), "TLCBENCH_FAULT_CGROUP": str(memory_cgroup)}
    out = tmp_path / "run"
    done = tlcbench(env, *RUN, "--policy", "fault_oom_once", "--episodes", "1", "--workers", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert (tmp_path / "hogged").exists() and oom_kills(memory_cgroup) == 1  # the kernel ended it, no one else
    assert (record["status"], record["retries"]) == ("ok", 1)


def test_a_policy_that_always_exhausts_memory_ends_as_error_records(
    fault_env: dict[str, str], tmp_path: Path, memory_cgroup: Path
) -> None:
    env = {**fault_env, "TLCBENCH_FAULT_CGROUP": str(memory_cgroup)}
    out = tmp_path / "run"
    done = tlcbench(env, *RUN, "--policy", "fault_oom", "--episodes", "1", "--workers", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert oom_kills(memory_cgroup) == 2  # the episode and its one retry, each on a fresh worker
    assert (record["status"], record["retries"]) == ("error", 1)
    assert record["error"] == (
        "BrokenProcessPool: a worker process died (killed by SIGKILL: the kernel's out-of-memory killer, or a kill)"
    )


def test_a_memory_error_is_an_infrastructure_error_retried_once(fault_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = tlcbench(fault_env, *RUN, "--policy", "fault_memoryerror", "--episodes", "1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert (record["status"], record["retries"]) == ("error", 1)  # not a policy error: those are never retried
    assert record["error"].startswith("out of memory: MemoryError: Unable to allocate 1.00 PiB")


def test_more_errors_than_max_errors_stop_the_run_resumably(fault_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = [*RUN, "--policy", "fault_raise", "--episodes", "3", "--out", str(out)]
    stopped = tlcbench(fault_env, *args, "--max-errors", "1")
    assert stopped.returncode == 3, stopped.stderr
    last = stopped.stderr.rstrip().splitlines()[-1]
    assert last.startswith("error: stopped: 2 error records, more than --max-errors 1") and "resume with" in last
    assert len(records(out)) == 2
    resumed = tlcbench(fault_env, *args)  # the options of execution are not the run's identity
    assert resumed.returncode == 0, resumed.stderr
    keys = [r["key"] for r in records(out)]
    assert len(keys) == len(set(keys)) == 3


def test_an_episode_over_time_in_process_ends_as_an_error(fault_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["--policy", "fault_slow", "--episodes", "1", "--max-steps", "50", "--episode-timeout", "1"]
    done = tlcbench(fault_env, *RUN, *args, "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert record["status"] == "error" and record["error"].startswith("timeout: ")
    assert record["retries"] == 1  # a timeout is infrastructure


def test_a_hung_worker_is_killed_at_the_timeout_and_the_run_finishes(fault_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    # Started late or hung, the episode ends at the timeout as the same error: 15 s only bounds the test's time.
    args = ["--policy", "fault_hang", "--episodes", "1", "--workers", "2", "--episode-timeout", "15", "--retries", "0"]
    done = tlcbench(fault_env, *RUN, *args, "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert record["status"] == "error" and record["error"].startswith("timeout: ")
    assert record["retries"] == 0


def test_a_second_run_on_a_folder_in_use_is_refused_and_a_killed_runs_lock_does_not_block(
    fault_env: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    (tmp_path / "link").symlink_to(out, target_is_directory=True)
    args = [*RUN, "--policy", "fault_slow", "--episodes", "2"]  # 2.5 s an episode
    first = subprocess.Popen([TLCBENCH, *args, "--out", str(out)], env=fault_env, stderr=subprocess.PIPE, text=True)
    assert first.stderr is not None
    while "to run" not in first.stderr.readline():  # the folder is held from its first line on
        assert first.poll() is None, "the first run ended before the second started"
    second = tlcbench(fault_env, *args, "--out", str(tmp_path / "link"))  # the same folder, by another path
    assert second.returncode == 2
    assert error_line(second).startswith(
        f"error: {tmp_path / 'link'} is in use by another tlcbench run (pid {first.pid} "
    )
    assert first.poll() is None  # refused while the first ran
    first.send_signal(signal.SIGKILL)
    first.wait()
    resumed = tlcbench(fault_env, *args, "--out", str(tmp_path / "link"))
    assert resumed.returncode == 0, resumed.stderr
    assert len(records(out)) == 2
