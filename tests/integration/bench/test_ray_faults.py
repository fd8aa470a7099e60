"""Faults a Ray cluster brings, on a real local cluster of two nodes (Ray's own `cluster_utils.Cluster`: a head and
one more node on this machine, one CPU each, loopback only): a node lost (its processes killed) while its actor runs
an episode."""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.support.cli import install_fault_plugin
from tests.support.ray_cluster import RAY_ENV, SUITE, Observed, by_key, episodes, fault_policy
from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.faults import RetryingExecutor
from tlcbench.bench.engine.ray_executor import RayExecutor
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.worker import Worker, WorkerSetup


@pytest.fixture(scope="module")
def two_nodes() -> Iterator[dict[str, Any]]:
    """A head and one more node, one CPU each; the driver (this process) joined to them. Only the extra node's
    processes have TLCBENCH_FAULT_PAUSE: there `fault_pause` pauses at its first action, on the head it does not."""
    # Short and outside pytest's folders: Ray's socket paths must stay under 107 characters. RAY_TMPDIR: the
    # cluster's sessions and its address file go there, not to /tmp/ray where another Ray of this host looks.
    temp = Path(tempfile.mkdtemp(prefix="rayn", dir="/tmp"))
    site = install_fault_plugin(temp / "site")
    saved = {k: os.environ.get(k) for k in [*RAY_ENV, "PYTHONPATH", "RAY_TMPDIR", "TLCBENCH_FAULT_PAUSE"]}
    # Before ray is imported (it reads the binding variable then); each node's processes inherit this environment.
    os.environ.update(RAY_ENV, PYTHONPATH=str(site), RAY_TMPDIR=str(temp))
    cluster = None
    try:
        ray = pytest.importorskip("ray")
        from ray._private import ray_constants
        from ray.cluster_utils import Cluster

        assert not ray_constants.ENABLE_RAY_CLUSTER, "ray was imported before its loopback variable was set"
        head = {"num_cpus": 1, "include_dashboard": False}
        cluster = Cluster(initialize_head=True, head_node_args=head, enable_token_auth=False)
        os.environ["TLCBENCH_FAULT_PAUSE"] = str(temp / "paused")
        try:
            extra = cluster.add_node(num_cpus=1)
        finally:
            del os.environ["TLCBENCH_FAULT_PAUSE"]
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        yield {"ray": ray, "cluster": cluster, "extra": extra, "paused": temp / "paused", "site": site}
    finally:
        if cluster is not None:  # RAY_TMPDIR still set: the address file it deletes is ours
            if ray.is_initialized():
                ray.shutdown()
            cluster.shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        shutil.rmtree(temp, ignore_errors=True)


def test_a_node_removed_mid_episode_has_its_episode_run_again_on_the_other_node(two_nodes: dict[str, Any]) -> None:
    """Two workers, one actor per node. The extra node is lost (Ray's `remove_node`, not graceful: its processes
    are SIGKILLed, as a machine that went away) while its actor is in an episode: that episode ends as WorkerDied,
    runs again on the head's actor, and gives the record of an undisturbed run. The actor that replaces the lost
    one can be placed nowhere (the head's one CPU is taken): the run neither hands it an episode nor waits for it."""
    ray, cluster, paused = two_nodes["ray"], two_nodes["cluster"], two_nodes["paused"]
    nodes = [node for node in ray.nodes() if node["Alive"]]
    assert len(nodes) == 2 and {node["NodeManagerAddress"] for node in nodes} == {"127.0.0.1"}

    removed = threading.Event()

    def remove_the_extra_node_once_paused() -> None:
        deadline = time.monotonic() + 120
        while not paused.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        if paused.exists():
            cluster.remove_node(two_nodes["extra"], allow_graceful=False)
            removed.set()

    remover = threading.Thread(target=remove_the_extra_node_once_paused, daemon=True)
    remover.start()
    specs = episodes(2, "fault_pause")
    # The timeout: an episode handed to the actor that can never be placed fails the test, rather than hanging it.
    executor = RayExecutor(WorkerSetup(suite=SUITE, policy="fault_pause"), workers=2, episode_timeout=60)
    observed = Observed(executor)
    start = time.monotonic()
    retried = list(RetryingExecutor(observed, retries=1).run(specs))
    seconds = time.monotonic() - start
    remover.join(timeout=5)
    assert removed.is_set(), "the extra node's actor ran no episode"
    assert seconds < 120  # the paused actor sleeps 300 s: it was ended with its node, not waited for

    # ActorUnavailableError while Ray has not yet declared the node dead (its health checks take a while).
    (error,) = [r["error"] for r in observed.records if r["status"] == "error"]
    assert error.startswith(
        ("WorkerDied: the Ray actor died (ActorUnavailableError", "WorkerDied: the Ray actor died (ActorDiedError")
    ), error
    assert sorted((r["status"], r["retries"]) for r in retried) == [("ok", 0), ("ok", 1)]
    # Undisturbed: this process has no TLCBENCH_FAULT_PAUSE, so fault_pause never pauses here.
    worker = Worker(fault_policy(two_nodes["site"], "fault_pause")(), SUITES.get(SUITE))
    undisturbed = list(InProcessExecutor(worker).run(specs))
    worker.close()
    assert by_key(retried, "retries") == by_key(undisturbed, "retries")
