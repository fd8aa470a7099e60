"""The Ray executor on a real local Ray (2 CPUs, loopback only): the records of the local executors; a dead actor's
episodes (a segfault, a SIGKILL mid-chunk) become error records, are retried on the actor that replaces it, and give
the records of an undisturbed run; a driver SIGKILLed mid-run is resumed; actors that cannot start or cannot be
placed neither hang the run nor get episodes; actors evaluate a policy behind one server. A node lost from a
cluster: test_ray_faults.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.support.cli import TLCBENCH, install_fault_plugin, stored_records
from tests.support.ray_cluster import (
    RAY_ENV,
    SUITE,
    Observed,
    by_key,
    end_processes_using,
    episodes,
    fault_policy,
)
from tlcbench.bench.engine import ray_executor
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.faults import RetryingExecutor
from tlcbench.bench.engine.ray_executor import RayExecutor
from tlcbench.bench.engine.registry import POLICIES, SUITES
from tlcbench.bench.engine.worker import Worker, WorkerSetup
from tlcbench.bench.tools.perf_serve import VLAEVAL_BRIDGE_PROFILE, serving, vlaeval_serving
from tlcbench.policies.baselines import RandomPolicy
from tlcbench.policies.tiny import TinyEncoders, save_untrained


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[dict[str, Any]]:
    """One local Ray for this module's tests (each start costs ~5 s); its workers see the fault plugin."""
    # Short and outside pytest's folders: Ray's socket paths must stay under 107 characters.
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    site = install_fault_plugin(temp / "site")
    markers = {"TLCBENCH_FAULT_MARKER": str(temp / "crashed"), "TLCBENCH_FAULT_KILL_MARKER": str(temp / "killed")}
    saved = {k: os.environ.get(k) for k in [*RAY_ENV, "PYTHONPATH", *markers]}
    # Before ray is imported (it reads the binding variable then). Ray's processes, actors included, inherit
    # this environment at ray.init: the plugin is found there, and the other tests never see it.
    os.environ.update(RAY_ENV, PYTHONPATH=str(site), **markers)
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
        yield {"ray": ray, "temp": temp, "site": site, "address": ray.get_runtime_context().gcs_address}
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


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


@pytest.mark.parametrize("wire", ["openpi", "vla_eval"])
def test_ray_actors_evaluate_a_policy_behind_one_server_as_one_process_does(
    ray_cluster: dict[str, Any], wire: str, tiny_encoders: TinyEncoders, tmp_path: Path
) -> None:
    """`--policy openpi|vla_eval --url` on Ray: each actor builds its client from the setup's options, loads no
    policy and opens its own session on the one server (`tlcbench serve`; vla-eval's own LeRobot bridge serving a
    tiny ACT); the records are those of one in-process client."""
    if wire == "openpi":
        served, options, requests = serving("random", None), (), 6  # episode_start, then one request a step
    else:
        act = save_untrained("act", tmp_path / "act", tiny_encoders)
        served, options, requests = vlaeval_serving("act", act), (("profile", VLAEVAL_BRIDGE_PROFILE),), 5
    with served as server:
        options = (("url", server.url), *options)
        client = POLICIES.get(wire)(**dict(options))
        spec = RunSpec(policy=wire, checkpoint=None, suite=SUITE, tasks={SUITE: (0,)}, episodes=3, max_steps=5)
        specs = spec.expand(SUITES.get(SUITE), client.identity)  # its identity holds the server's metadata digest
        worker = Worker(client, SUITES.get(SUITE))
        try:
            local = list(InProcessExecutor(worker).run(specs))
        finally:
            worker.close()
        remote = list(RayExecutor(WorkerSetup(suite=SUITE, policy=wire, policy_options=options), workers=2).run(specs))
    assert {r["status"] for r in local + remote} == {"ok"}
    assert {r["server"]["url"] for r in remote} == {server.url}
    assert all(r["server"]["requests"] == requests for r in remote)
    assert by_key(remote, "server") == by_key(local, "server")


def test_a_dead_actor_is_an_error_record_then_retried_on_a_fresh_actor(ray_cluster: dict[str, Any]) -> None:
    # fault_segv_once: the first action ever (the marker file is shared) segfaults the actor's process.
    setup = WorkerSetup(suite=SUITE, policy="fault_segv_once")
    once = list(RayExecutor(setup, workers=1).run(episodes(1, "fault_segv_once")))
    assert [(r["status"], r["error"].startswith("WorkerDied")) for r in once] == [("error", True)]
    # The marker now exists: a retry on the replaced actor runs to an outcome.
    (ray_cluster["temp"] / "crashed").unlink()
    retried = list(RetryingExecutor(RayExecutor(setup, workers=1), retries=1).run(episodes(2, "fault_segv_once")))
    assert sorted((r["status"], r["retries"]) for r in retried) == [("ok", 0), ("ok", 1)]


def test_an_actor_killed_mid_chunk_has_its_chunk_run_again_to_the_records_of_an_undisturbed_run(
    ray_cluster: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """fault_kill_once SIGKILLs its actor at the third step of a chunk of two episodes in lockstep: both end as
    WorkerDied errors, run again on the actor that replaced it, and give the records of a run nobody killed."""
    marker = ray_cluster["temp"] / "killed"
    marker.unlink(missing_ok=True)  # the first actor to reach the third step dies
    specs = episodes(2, "fault_kill_once")
    setup = WorkerSetup(suite=SUITE, policy="fault_kill_once", envs_per_worker=2)
    observed = Observed(RayExecutor(setup, workers=1))
    retried = list(RetryingExecutor(observed, retries=1).run(specs))
    died = "WorkerDied: the Ray actor died (ActorDiedError: The actor is dead because its worker process has died)"
    assert [(r["status"], r["error"]) for r in observed.records[:2]] == [("error", died)] * 2
    assert [(r["status"], r["steps"], r["retries"]) for r in retried] == [("ok", 5, 1)] * 2
    # Undisturbed: the same lockstep chunk in this process (the marker exists: it kills nothing).
    assert marker.exists()
    monkeypatch.setenv("TLCBENCH_FAULT_KILL_MARKER", str(marker))
    worker = Worker(fault_policy(ray_cluster["site"], "fault_kill_once")(), SUITES.get(SUITE), envs_per_worker=2)
    undisturbed = list(InProcessExecutor(worker).run(specs))
    worker.close()
    assert by_key(retried, "retries") == by_key(undisturbed, "retries")  # only `retries` tells them apart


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


def test_a_ray_run_preempted_then_killed_resumes_to_the_records_of_an_uninterrupted_run(
    ray_cluster: dict[str, Any], tmp_path: Path
) -> None:
    """`--executor ray` (it started its own Ray) preempted by SIGTERM to its process group after its first record:
    it stops cleanly, exit 143 with the command that resumes; resumed on Ray and SIGKILLed after one more record,
    then resumed again: every episode stored once, with the records of an uninterrupted local run."""
    args = ["run", "--policy", "random", "--suite", SUITE, "--tasks", "0", "--episodes", "6", "--max-steps", "5"]
    killed, local = tmp_path / "killed", tmp_path / "local"
    own_ray = Path(tempfile.mkdtemp(prefix="rayk", dir="/tmp"))  # the driver's own Ray keeps everything here
    env = {**os.environ, **RAY_ENV, "MUJOCO_GL": "egl"}
    on_ray = ["--executor", "ray", "--workers", "2"]

    def wait_for_records(driver: subprocess.Popen, n: int) -> None:
        deadline = time.monotonic() + 120
        while len(stored_records(killed)) < n:
            assert driver.poll() is None and time.monotonic() < deadline, "the run ended before the fault"
            time.sleep(0.02)

    # A session of its own, as a scheduler's job: SIGTERM goes to its whole group, its own Ray's processes too.
    own = {**env, "RAY_TMPDIR": str(own_ray)}
    driver = subprocess.Popen([TLCBENCH, *args, "--out", str(killed), *on_ray], env=own, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    try:
        wait_for_records(driver, 1)
        os.killpg(driver.pid, signal.SIGTERM)
        _, stderr = driver.communicate(timeout=120)
    finally:
        driver.kill()
        driver.wait()
        # Its Ray outlives it in part (its agents do): end what this test started, by id.
        end_processes_using(own_ray)
        shutil.rmtree(own_ray, ignore_errors=True)
    assert driver.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert stderr.rstrip().endswith(f"resume with:\n  tlcbench {' '.join(args)} --out {killed} {' '.join(on_ray)}")
    assert 1 <= len(stored_records(killed)) < 6, "the signal came too late to interrupt the run"
    assert {r["status"] for r in stored_records(killed)} == {"ok"}  # no episode the signal ended was stored

    # On the module's Ray this time, SIGKILLed after one more record.
    address = ["--address", ray_cluster["address"]]
    driver = subprocess.Popen([TLCBENCH, *args, "--out", str(killed), *on_ray, *address], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        wait_for_records(driver, len(stored_records(killed)) + 1)
    finally:
        driver.kill()
        driver.wait()

    def run(out: Path, *extra: str) -> list[dict[str, Any]]:
        done = subprocess.run(
            [TLCBENCH, *args, "--out", str(out), *extra], env=env, capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr
        return stored_records(out)

    resumed = run(killed, *on_ray, *address)
    assert len(resumed) == len({r["key"] for r in resumed}) == 6  # none twice, none missing
    assert by_key(resumed) == by_key(run(local))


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
