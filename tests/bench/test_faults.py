"""Faults through the CLI: policy errors, dead workers and hung episodes become error records and the run goes on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run_tlcbench

pytestmark = pytest.mark.slow

PLUGINS = Path(__file__).parents[1] / "plugins"
RUN = ["run", "--suite", "libero_object", "--tasks", "0", "--max-steps", "5"]


def install_fault_plugin(target: Path) -> Path:
    """pip-install tests/plugins/fault_plugin into `target`: put it on PYTHONPATH to use its policies.

    An entry point rather than a test-local class: spawned workers and Ray actors find policies by name only.
    """
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target"]
    subprocess.run([*pip, str(target), str(PLUGINS / "fault_plugin")], check=True, capture_output=True)
    return target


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


def test_an_episode_whose_worker_died_once_is_retried_to_an_outcome(fault_env: dict[str, str], tmp_path: Path) -> None:
    env = {**fault_env, "TLCBENCH_FAULT_MARKER": str(tmp_path / "crashed")}
    out = tmp_path / "run"
    done = tlcbench(env, *RUN, "--policy", "fault_segv_once", "--episodes", "1", "--workers", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert (tmp_path / "crashed").exists()
    assert (record["status"], record["retries"]) == ("ok", 1)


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
    # The clock includes starting the worker process and building its env (~10 s on a loaded machine).
    out = tmp_path / "run"
    args = ["--policy", "fault_hang", "--episodes", "1", "--workers", "2", "--episode-timeout", "40", "--retries", "0"]
    done = tlcbench(fault_env, *RUN, *args, "--out", str(out))
    assert done.returncode == 0, done.stderr
    ((record),) = records(out)
    assert record["status"] == "error" and record["error"].startswith("timeout: ")
    assert record["retries"] == 0
