"""A policy behind a server against the same policy in the worker (`tlcbench perf --only remote,serve`).

remote: one worker's episodes per hour with the policy in process against the same policy behind a loopback
        `tlcbench serve` (tlcbench's extension: one request a step, frames only when read), and what one request
        of two 224x224 images costs on the wire (encode, decode, the round trip to a server that does nothing).
serve:  N worker processes, each with its own policy, against N workers that load no policy sharing one server
        (batch 1 and batch N x K), with the peak memory of a simulator worker and of the server; and the server
        alone under S synthetic sessions (requests per second against its batch size), the figure that sizes a
        deployment: how many simulators keep one server busy.

    with serving("multi_task_dit", checkpoint, max_batch=4) as server: ...   # `tlcbench serve` in a subprocess

Every server here is a `tlcbench serve` process on loopback, as a user starts it; the simulators are the
harness's own workers. Rates are steady-state ones (`perf.steady_rate`: after every worker's first episode).
"""

from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tlcbench.bench.tools.perf import Comparison, PerfSetup, alternate, pool_rate
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote.extension import seed_to_wire

__all__ = ["Served", "remote_vs_in_process", "request_overhead", "serve_scaling", "server_load", "serving"]

MAX_WINDOW_S = 300.0  # the longest a server-load measurement runs


@dataclass(frozen=True)
class Served:
    url: str
    pid: int


@contextlib.contextmanager
def serving(name: str, checkpoint: Path | None, max_batch: int = 1, batch_wait_ms: float = 0.0) -> Iterator[Served]:
    """`tlcbench serve` of a policy on a free loopback port, for the duration of the block."""
    command = [str(Path(sys.executable).with_name("tlcbench")), "serve", "--policy", name, "--port", "0"]
    command += ["--max-batch", str(max_batch), "--batch-wait-ms", str(batch_wait_ms)]
    if checkpoint is not None:
        command += ["--checkpoint", str(checkpoint)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = process.stdout.readline().strip() if process.stdout else ""
        if not url.startswith("ws://"):
            raise RuntimeError(f"tlcbench serve --policy {name} did not come up (exit {process.poll()})")
        yield Served(url, process.pid)
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# -- remote --


def _worker_rate(setup: PerfSetup, policy: Any) -> float:
    """Episodes per hour of one in-process worker (its env built and reset first, untimed)."""
    from tlcbench.bench.executors import InProcessExecutor, Worker
    from tlcbench.bench.registry import SUITES

    specs = setup.specs(policy.identity)
    worker = Worker(policy, SUITES.get(setup.suite))
    try:
        worker.warm(specs[0])
        start = time.perf_counter()
        records = list(InProcessExecutor(worker).run(specs))
    finally:
        worker.drop_env()
    failed = [r["error"] for r in records if r["status"] != "ok"]
    if failed:
        raise RuntimeError(f"an episode failed: {failed[0]}")
    return len(records) / (time.perf_counter() - start) * 3600


def remote_vs_in_process(setup: PerfSetup, name: str, checkpoint: Path) -> Comparison:
    """One worker's episodes per hour: the policy in process, and behind a loopback `tlcbench serve`."""
    from tlcbench.bench.executors import build_policy
    from tlcbench.policies.remote import OpenPIPolicy

    local = build_policy(name, str(checkpoint))
    try:
        with serving(name, checkpoint) as server:
            remote = OpenPIPolicy(url=server.url)
            try:
                inside, served = alternate(
                    setup.repeats, lambda: _worker_rate(setup, local), lambda: _worker_rate(setup, remote)
                )
            finally:
                remote.close()
    finally:
        local.close()
    return Comparison(
        "policy behind a loopback server vs in process", "in process", "tlcbench serve", tuple(inside),
        tuple(served), unit="episodes/hour", higher_is_better=True,
        notes={"episodes": setup.episodes, "wire": "openpi + tlcbench.episode/1"},
    )  # fmt: skip


def request_overhead(size: int = 224, requests: int = 50) -> dict[str, float]:
    """Median milliseconds of one openpi LIBERO request of two size x size images: encoding it, decoding it, and
    its round trip to a served `zero` policy (which acts without looking: the wire and the server alone)."""
    from tlcbench.policies.remote.connection import WebsocketLink
    from tlcbench.policies.remote.openpi_wire import decode, encode

    rng = np.random.default_rng(0)
    request = {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8).astype(np.float32),
        "prompt": "put the black bowl on the plate",
    }
    encoded, decoded, trips = [], [], []
    payload = encode(request)
    with serving("zero", None) as server:
        link = WebsocketLink(server.url)
        link.connect()
        try:
            link.ask(request)  # the first one opens everything
            for _ in range(requests):
                t0 = time.perf_counter()
                payload = encode(request)
                t1 = time.perf_counter()
                decode(payload)
                t2 = time.perf_counter()
                link.ask(request)
                t3 = time.perf_counter()
                encoded.append(t1 - t0)
                decoded.append(t2 - t1)
                trips.append(t3 - t2)
        finally:
            link.close()
    return {
        "bytes": float(len(payload)),
        "encode_ms": 1000 * statistics.median(encoded),
        "decode_ms": 1000 * statistics.median(decoded),
        "round_trip_ms": 1000 * statistics.median(trips),
    }


# -- serve --


def serve_scaling(
    setup: PerfSetup, name: str, checkpoint: Path, workers: int = 2, envs_per_worker: int = 2
) -> list[Comparison]:
    """`workers` simulator processes each with its own policy, against as many that share one server: at batch
    1 (one episode a worker) and at batch workers x envs_per_worker (that many episodes in lockstep a worker)."""
    from tlcbench.bench.executors import WorkerSetup, build_policy
    from tlcbench.policies.remote import OpenPIPolicy

    local = build_policy(name, str(checkpoint))
    identity = local.identity
    local.close()
    peaks: dict[str, tuple[float, float]] = {}
    comparisons = []
    own = WorkerSetup(suite=setup.suite, policy=name, checkpoint=str(checkpoint))
    for batch, k in ((1, 1), (workers * envs_per_worker, envs_per_worker)):
        label = f"shared server, batch {batch}"
        with serving(name, checkpoint, max_batch=batch, batch_wait_ms=2.0 if batch > 1 else 0.0) as server:
            probe = OpenPIPolicy(url=server.url)
            remote_identity = probe.identity
            probe.close()
            shared = WorkerSetup(suite=setup.suite, policy="openpi", policy_options=(("url", server.url),),
                                 envs_per_worker=k)  # fmt: skip
            sides = {"own": (own, identity), label: (shared, remote_identity)}
            mine, theirs = alternate(
                setup.repeats, _rate_of(setup, sides, "own", workers, server.pid, peaks),
                _rate_of(setup, sides, label, workers, server.pid, peaks),
            )  # fmt: skip
        comparisons.append(Comparison(
            f"{workers} workers sharing one server (batch {batch}, {k} episode(s) a worker) vs each its own policy",
            "own policy", label, tuple(mine), tuple(theirs), unit="episodes/hour", higher_is_better=True,
            notes={"worker_peak_mb_own_policy": peaks["own"][0], "worker_peak_mb_shared": peaks[label][0],
                   "server_peak_mb": peaks[label][1]},
        ))  # fmt: skip
    return comparisons


def _rate_of(setup: PerfSetup, sides: dict[str, tuple[Any, Any]], label: str, workers: int, server_pid: int,
             peaks: dict[str, tuple[float, float]]) -> Any:  # fmt: skip
    """A measurement of one side of `serve_scaling` (its peaks noted in `peaks`)."""

    def run() -> float:
        worker_setup, identity = sides[label]
        rate, worker_mb, server_mb = pool_rate(setup, worker_setup, workers, identity, [server_pid])
        peaks[label] = (max(worker_mb, peaks.get(label, (0.0, 0.0))[0]), server_mb)
        return rate

    return run


def _synthetic_session(url: str, i: int, image_size: int, counts: list[int], stop: threading.Event,
                       started: threading.Barrier) -> None:  # fmt: skip
    """One synthetic client: episodes of 64 tlcbench steps of random observations, counting its requests."""
    from tlcbench.policies.remote.connection import WebsocketLink

    rng = np.random.default_rng(i)
    instruction = "put the black bowl on the plate"
    link = WebsocketLink(url)
    link.connect()
    try:
        started.wait()
        while not stop.is_set():
            seed = seed_to_wire(np.random.SeedSequence(i))
            reply = link.ask({"tlcbench/episode_start": {"seed": seed, "task": {"instruction": instruction}}})
            for step in range(64):
                if stop.is_set():
                    break
                obs = synthetic_observation(rng, image_size, pixels=bool(reply["tlcbench/needs_frame"]))
                reply = link.ask({"tlcbench/step": step, "observation": obs, "prompt": instruction})
                counts[i] += 1
    finally:
        link.close()


def server_load(name: str, checkpoint: Path, sessions: int, batches: tuple[int, ...], seconds: float = 10.0,
                image_size: int = 224) -> dict[int, float]:  # fmt: skip
    """Requests per second of one `tlcbench serve` under `sessions` synthetic clients (threads of this process,
    frames sent when the policy reads them), for each batch size."""
    rates: dict[int, float] = {}
    for batch in batches:
        with serving(name, checkpoint, max_batch=batch, batch_wait_ms=2.0 if batch > 1 else 0.0) as server:
            counts, stop, started = [0] * sessions, threading.Event(), threading.Barrier(sessions + 1)
            threads = [
                threading.Thread(target=_synthetic_session, args=(server.url, i, image_size, counts, stop, started),
                                 daemon=True)
                for i in range(sessions)
            ]  # fmt: skip
            for thread in threads:
                thread.start()
            started.wait()
            time.sleep(1.0)  # warm: the first batches allocate
            before, t0 = sum(counts), time.perf_counter()
            # At least `seconds`, and at least 16 requests a session (two chunks of 8: a slow network's plans
            # must be inside the window), at most `MAX_WINDOW_S`.
            while (elapsed := time.perf_counter() - t0) < MAX_WINDOW_S and (
                elapsed < seconds or sum(counts) - before < 16 * sessions
            ):
                time.sleep(0.2)
            rates[batch] = (sum(counts) - before) / (time.perf_counter() - t0)
            stop.set()
            for thread in threads:
                thread.join(60)
    return rates
