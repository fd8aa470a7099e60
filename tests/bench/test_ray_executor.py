"""The Ray executor on a real local Ray (2 CPUs, loopback only): the records of the local executors, and a dead
actor's episode becomes an error record, is retried, and its actor is replaced."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_helpers import TLCBENCH

from tlcbench.bench import ray_executor
from tlcbench.bench.episodes import EpisodeSpec, RunSpec
from tlcbench.bench.executors import InProcessExecutor, Worker, WorkerSetup
from tlcbench.bench.faults import RetryingExecutor
from tlcbench.bench.ray_executor import RayExecutor
from tlcbench.bench.registry import SUITES
from tlcbench.policies.base import PolicyIdentity
from tlcbench.policies.baselines import RandomPolicy
from tlcbench.policies.tiny import TinyEncoders, save_untrained
from tlcbench.reports.record_format import TIMING_FIELDS

pytestmark = pytest.mark.slow

SUITE = "libero_object"
PLUGINS = Path(__file__).parents[1] / "plugins"
# Before Ray starts: every listener on loopback, no usage report (shared/ENVIRONMENT.md, "Ray").
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[dict[str, Any]]:
    """One local Ray for this module's tests (each start costs ~5 s); its workers see the fault plugin."""
    # Short and outside pytest's folders: Ray's socket paths must stay under 107 characters.
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    site = temp / "site"
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target"]
    subprocess.run([*pip, str(site), str(PLUGINS / "fault_plugin")], check=True, capture_output=True)
    saved = {k: os.environ.get(k) for k in [*RAY_ENV, "PYTHONPATH", "TLCBENCH_FAULT_MARKER"]}
    # Before ray is imported (it reads the binding variable then). Ray's processes, actors included, inherit
    # this environment at ray.init: the plugin is found there, and the other tests never see it.
    os.environ.update(RAY_ENV, PYTHONPATH=str(site), TLCBENCH_FAULT_MARKER=str(temp / "crashed"))
    try:
        ray = pytest.importorskip("ray")
        ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp / "t"), log_to_driver=False)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    try:
        yield {"ray": ray, "temp": temp, "address": ray.get_runtime_context().gcs_address}
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def episodes(n: int, policy: str = "random") -> list[EpisodeSpec]:
    spec = RunSpec(policy=policy, checkpoint=None, suite=SUITE, tasks={SUITE: (0,)}, episodes=n, max_steps=5)
    return spec.expand(SUITES.get(SUITE), PolicyIdentity(policy))


def outcome(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


def by_key(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["key"]: outcome(r) for r in records}


def test_ray_listens_on_loopback_only(ray_cluster: dict[str, Any]) -> None:
    ray = ray_cluster["ray"]
    assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}
    assert ray_cluster["address"].startswith("127.0.0.1:")


def test_ray_actors_give_the_records_of_an_in_process_worker(ray_cluster: dict[str, Any]) -> None:
    specs = episodes(2)
    worker = Worker(RandomPolicy(), SUITES.get(SUITE))
    local = list(InProcessExecutor(worker).run(specs))
    worker.close()
    remote = list(RayExecutor(WorkerSetup(suite=SUITE, policy="random"), workers=2).run(specs))
    assert {r["status"] for r in local + remote} == {"ok"}
    assert by_key(remote) == by_key(local)
    assert ray_cluster["ray"].is_initialized()  # a Ray it did not start is left running


def test_a_dead_actor_is_an_error_record_then_retried_on_a_fresh_actor(ray_cluster: dict[str, Any]) -> None:
    # fault_segv_once: the first action ever (the marker file is shared) segfaults the actor's process.
    setup = WorkerSetup(suite=SUITE, policy="fault_segv_once")
    once = list(RayExecutor(setup, workers=1).run(episodes(1, "fault_segv_once")))
    assert [(r["status"], r["error"].startswith("WorkerDied")) for r in once] == [("error", True)]
    # The marker now exists: a retry on the replaced actor runs to an outcome.
    (ray_cluster["temp"] / "crashed").unlink()
    retried = list(RetryingExecutor(RayExecutor(setup, workers=1), retries=1).run(episodes(2, "fault_segv_once")))
    assert sorted((r["status"], r["retries"]) for r in retried) == [("ok", 0), ("ok", 1)]


def _local_then_resumed_on_ray(
    ray_cluster: dict[str, Any],
    tmp_path: Path,
    args: list[str],
    kept: int,
    on_ray: tuple[str, ...] = ("--workers", "2"),
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The records of a local run, and of the same run resumed on Ray (`on_ray`: its options there) after only its
    first `kept` were stored."""
    env = {**os.environ, **RAY_ENV, "MUJOCO_GL": "egl"}

    def run(out: Path, *extra: str) -> list[dict[str, Any]]:
        done = subprocess.run(
            [TLCBENCH, *args, "--out", str(out), *extra], env=env, capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr
        return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]

    local = run(tmp_path / "local")
    resumed = tmp_path / "resumed"
    shutil.copytree(tmp_path / "local", resumed)
    lines = (resumed / "episodes.jsonl").read_text().splitlines(keepends=True)
    (resumed / "episodes.jsonl").write_text("".join(lines[:kept]))  # as if the driver was killed then
    return local, run(resumed, "--executor", "ray", "--address", ray_cluster["address"], *on_ray)


def test_a_local_run_resumes_on_ray_to_the_same_records(ray_cluster: dict[str, Any], tmp_path: Path) -> None:
    args = ["run", "--policy", "random", "--suite", SUITE, "--tasks", "0", "--episodes", "2", "--max-steps", "5"]
    local, resumed = _local_then_resumed_on_ray(ray_cluster, tmp_path, args, kept=1)
    assert by_key(resumed) == by_key(local)


def test_lockstep_chunks_on_a_ray_actor_resume_a_local_run_to_the_same_records(
    ray_cluster: dict[str, Any], tmp_path: Path, tiny_encoders: TinyEncoders
) -> None:
    """`--envs-per-worker 2` on one actor: the 4 episodes left run in two chunks of two in lockstep, with batched
    calls of the tiny Multitask DiT, and give the records the local run (one at a time) gave."""
    # `run` renders 224x224: the tiny policy resizes to its encoders' size.
    size = (tiny_encoders.image_size, tiny_encoders.image_size)
    folder = save_untrained("multi_task_dit", tmp_path / "ckpt", tiny_encoders, image_resize_shape=size,
                            n_obs_steps=2, horizon=16, n_action_steps=8)  # fmt: skip
    args = ["run", "--policy", "multi_task_dit", "--checkpoint", str(folder), "--suite", SUITE, "--tasks", "0",
            "--episodes", "5", "--max-steps", "12"]  # fmt: skip
    on_ray = ("--workers", "1", "--envs-per-worker", "2")
    local, resumed = _local_then_resumed_on_ray(ray_cluster, tmp_path, args, kept=1, on_ray=on_ray)
    assert [(r["status"], r["steps"]) for r in resumed] == [("ok", 12)] * 5
    assert by_key(resumed) == by_key(local)


def test_a_hung_actor_is_killed_at_the_timeout_and_replaced(ray_cluster: dict[str, Any]) -> None:
    # The clock starts once the actor is up; it includes building its env (~3 s, ~10 s on a loaded machine).
    setup = WorkerSetup(suite=SUITE, policy="fault_hang")
    (record,) = RayExecutor(setup, workers=1, episode_timeout=15).run(episodes(1, "fault_hang"))
    assert record["status"] == "error" and record["error"].startswith("timeout: ")


def test_with_no_actor_placeable_the_run_says_so_once_and_stops_on_request(
    ray_cluster: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Actors that need a GPU on this CPU-only Ray are never placed: the episode waits (no actor was ever ready to
    take it), the run says so once on stderr, and a stop request ends it with nothing run."""
    monkeypatch.setattr(ray_executor, "STALL_WARNING_S", 0.5)
    executor = RayExecutor(WorkerSetup(suite=SUITE, policy="random"), workers=1, gpus_per_worker=1)
    stop = threading.Timer(2.0, executor.request_stop)
    stop.start()
    try:
        assert list(executor.run(episodes(1))) == []
    finally:
        stop.cancel()
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and "no Ray actor has been ready" in warnings[0] and "1 GPU" in warnings[0], warnings


class _Unimportable(WorkerSetup):
    """A setup that Ray's workers cannot unpickle (this test module is not on their path): as if tlcbench were
    not installed on a node, every actor dies creating itself."""


def test_actors_that_cannot_start_end_the_episodes_as_errors_not_a_hung_run(ray_cluster: dict[str, Any]) -> None:
    setup = _Unimportable(suite=SUITE, policy="random")
    records = list(RetryingExecutor(RayExecutor(setup, workers=1), retries=1).run(episodes(2)))
    assert [(r["status"], r["retries"]) for r in records] == [("error", 1)] * 2
    assert all(r["error"].startswith("WorkerDied: the Ray actor died (ActorDiedError") for r in records)


def test_official_variants_resume_on_ray_to_the_same_records(ray_cluster: dict[str, Any], tmp_path: Path) -> None:
    """LIBERO-plus variants of every runnable category (two share a scene, a layout has its own)."""
    # libero_object: camera 703, 896; robot 249; noise 1429; language 1100; layout (level) 1932.
    args = ["run", "--policy", "random", "--suite", "libero_plus_object", "--tasks", "703,896,249,1429,1100,1932",
            "--max-steps", "5"]  # fmt: skip
    local, resumed = _local_then_resumed_on_ray(ray_cluster, tmp_path, args, kept=2)
    assert {r["official"]["category"] for r in local} == {"camera", "robot", "noise", "language", "layout"}
    assert by_key(resumed) == by_key(local)
