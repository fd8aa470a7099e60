"""A policy behind a server against the same policy in the worker (`tlcbench perf --only remote,serve`).

remote: one worker's episodes per hour with the policy in process against the same policy behind a loopback
        `tlcbench serve` (tlcbench's extension: one request a step, frames only when read), and what one request
        of two 224x224 images costs on the wire (encode, decode, the round trip to a server that does nothing);
        and a one-observation-step policy in process against the same checkpoint behind vla-eval 0.8.0's own
        LeRobot bridge (`python -m vla_eval.model_servers.lerobot`; its protocol: one observation every step).
serve:  N worker processes, each with its own policy, against N workers that load no policy sharing one server
        (batch 1; batch N x K; batch 1 with N inference threads), with the peak memory of a simulator worker and
        of the server; and the server alone under S synthetic sessions (requests per second against its batch
        size and inference threads), the figure that sizes a deployment: how many simulators keep one server busy.

    with serving("multi_task_dit", checkpoint, max_batch=4) as server: ...   # `tlcbench serve` in a subprocess

Every server here is a process on loopback, as a user starts it (`tlcbench serve`, or vla-eval's bridge); the
simulators are the harness's own workers.
Rates are steady-state ones (`perf.steady_rate`: after every worker's first episode).

One concern in one module: what serving a policy costs against having it in process, measured side by side.
"""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE
from tlcbench.bench.tools.perf import Comparison, PerfSetup, alternate, pool_rate
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote.extension import seed_to_wire

__all__ = [
    "VLAEVAL_BRIDGE_PROFILE",
    "Served",
    "bridge_policy",
    "bridge_serves",
    "remote_vs_in_process",
    "request_overhead",
    "serve_scaling",
    "server_load",
    "serving",
    "shared_settings",
    "vlaeval_serving",
    "vlaeval_vs_in_process",
]

MAX_WINDOW_S = 300.0  # the longest a server-load measurement runs
BRIDGE_START_S = 180.0  # vla-eval's bridge imports torch and LeRobot first (13-15 s here when idle)
# What the in-process policy sees, sent the vla-eval way: robosuite's axis-angle (the bridge never asks for it, see
# docs/policies.md), the gripper as the policy said it (in process it is not binarised), frames at the size they
# are rendered (the checkpoint's own: the bridge passes them on unscaled). Rotation, cameras, one action a step:
# vlaeval_libero's.
VLAEVAL_BRIDGE_PROFILE = "vlaeval_libero,state_antipodal=false,binarize_gripper=false,image_size=none"


@dataclass(frozen=True)
class Served:
    url: str
    pid: int


@contextlib.contextmanager
def serving(name: str, checkpoint: Path | None, max_batch: int = 1, batch_wait_ms: float = 0.0,
            inference_threads: int = 1) -> Iterator[Served]:  # fmt: skip
    """`tlcbench serve` of a policy on a free loopback port, for the duration of the block."""
    command = [str(Path(sys.executable).with_name("tlcbench")), "serve", "--policy", name, "--port", "0"]
    command += ["--max-batch", str(max_batch), "--batch-wait-ms", str(batch_wait_ms)]
    command += ["--inference-threads", str(inference_threads)]
    if checkpoint is not None:
        command += ["--checkpoint", str(checkpoint)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = process.stdout.readline().strip() if process.stdout else ""
        if not url.startswith("ws://"):
            raise RuntimeError(f"tlcbench serve --policy {name} did not come up (exit {process.poll()})")
        yield Served(url, process.pid)
    finally:
        _stop(process)


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def vlaeval_serving(policy_type: str, checkpoint: Path, tries: int = 3) -> Iterator[Served]:
    """vla-eval's own LeRobot bridge serving a LeRobot checkpoint on the CPU on a free loopback port, for the
    duration of the block (up once its `GET /health` answers and the process is ours and alive). The bridge takes
    no port 0, so a port is picked first: one taken in between ends that start, and another port is tried."""
    from tlcbench.policies.remote.vlaeval_link import speaks_vlaeval

    for attempt in range(1, tries + 1):
        port = _free_port()
        url = f"ws://127.0.0.1:{port}"
        command = [sys.executable, "-m", "vla_eval.model_servers.lerobot", f"--args.policy_type={policy_type}",
                   f"--args.checkpoint={checkpoint}", "--args.device=cpu", f"--address=127.0.0.1:{port}"]  # fmt: skip
        with tempfile.TemporaryFile("w+") as log:  # not a pipe: a chatty server would block on a full one
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, text=True)
            try:
                deadline = time.monotonic() + BRIDGE_START_S
                while process.poll() is None and not speaks_vlaeval(url, timeout_s=1.0):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"vla-eval's LeRobot bridge ({policy_type}, {checkpoint}) is not up after "
                                           f"{BRIDGE_START_S:.0f} s")  # fmt: skip
                    time.sleep(0.5)
                if process.poll() is None:
                    yield Served(url, process.pid)
                    return
                log.seek(0)
                said = log.read().strip().splitlines()[-1:] or ["nothing"]
                if attempt == tries or "address already in use" not in said[0].lower():
                    raise RuntimeError(f"vla-eval's LeRobot bridge ({policy_type}, {checkpoint}) exited with "
                                       f"{process.returncode}: {said[0]}")  # fmt: skip
            finally:
                _stop(process)


# -- remote --


def _worker_rate(setup: PerfSetup, policy: Any) -> float:
    """Episodes per hour of one in-process worker (its env built and reset first, untimed)."""
    from tlcbench.bench.engine.executors import InProcessExecutor
    from tlcbench.bench.engine.registry import SUITES
    from tlcbench.bench.engine.worker import Worker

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


def _in_process_vs_served(setup: PerfSetup, name: str, checkpoint: Path, served: Any, client: Any) -> tuple:
    """Episodes per hour of one worker, repeats alternated: the policy in process, then behind the server the
    context manager `served` runs for the block, reached by `client(url)`."""
    from tlcbench.bench.engine.registry import build_policy

    local = build_policy(name, str(checkpoint))
    try:
        with served as server:
            remote = client(server.url)
            try:
                return alternate(setup.repeats, lambda: _worker_rate(setup, local), lambda: _worker_rate(setup, remote))
            finally:
                remote.close()
    finally:
        local.close()


def remote_vs_in_process(setup: PerfSetup, name: str, checkpoint: Path) -> Comparison:
    """One worker's episodes per hour: the policy in process, and behind a loopback `tlcbench serve`."""
    from tlcbench.policies.remote import OpenPIPolicy

    client = lambda url: OpenPIPolicy(url=url)  # noqa: E731
    inside, served = _in_process_vs_served(setup, name, checkpoint, serving(name, checkpoint), client)
    return Comparison(
        "policy behind a loopback server vs in process", "in process", "tlcbench serve", tuple(inside),
        tuple(served), unit="episodes/hour", higher_is_better=True,
        notes={"episodes": setup.episodes, "wire": "openpi + tlcbench.episode/1"},
    )  # fmt: skip


def bridge_serves(checkpoint: Path) -> bool:
    """Whether vla-eval's LeRobot bridge serves this checkpoint on its default path: it refuses policies that read
    more than one observation step (its chunk buffer skips the observations they need), and that path fails on
    Multitask DiT even with one (docs/policies.md)."""
    config_file = checkpoint / "config.json"
    if not config_file.is_file():
        return False
    config = json.loads(config_file.read_text())
    return int(config.get("n_obs_steps") or 1) == 1 and config.get("type") != "multi_task_dit"


def bridge_policy(label: str, name: str, folder: Path, size: int, scratch: Path) -> tuple[str, str, Path]:
    """The (label, registry name, checkpoint) vla-eval's LeRobot bridge serves in the remote section: the
    section's own policy when the bridge serves it, else a tiny ACT saved in `scratch`."""
    from tlcbench.policies.tiny import build_tiny_encoders, save_untrained

    if bridge_serves(folder):
        return label, name, folder
    act = save_untrained("act", scratch / "act", build_tiny_encoders(scratch / "encoders", image_size=size))
    return "ACT, tiny, n_obs 1 / n_action 5 (the bridge serves one-observation-step policies only)", "act", act


def vlaeval_vs_in_process(setup: PerfSetup, name: str, checkpoint: Path) -> Comparison:
    """One worker's episodes per hour: the policy in process, and behind vla-eval's LeRobot bridge (every step
    rendered and sent: vla-eval's protocol keeps the chunk on the server and wants each step's observation)."""
    from tlcbench.policies.remote import VlaEvalPolicy

    policy_type = json.loads((checkpoint / "config.json").read_text())["type"]
    inside, served = _in_process_vs_served(
        setup, name, checkpoint, vlaeval_serving(policy_type, checkpoint),
        lambda url: VlaEvalPolicy(url=url, profile=VLAEVAL_BRIDGE_PROFILE),
    )  # fmt: skip
    return Comparison(
        "policy behind vla-eval's LeRobot bridge vs in process", "in process", "vla-eval bridge", tuple(inside),
        tuple(served), unit="episodes/hour", higher_is_better=True,
        notes={"episodes": setup.episodes, "wire": "vla_eval (one observation a step)",
               "profile": VLAEVAL_BRIDGE_PROFILE},
    )  # fmt: skip


def request_overhead(size: int = TRAINED_IMAGE_SIZE, requests: int = 50) -> dict[str, float]:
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


# The shared server's settings timed against each worker with its own policy: (max batch, episodes in lockstep a
# worker, inference threads), as functions of the workers N and the episodes K a worker runs in lockstep when
# batching: batch 1; batch N x K on one thread; batch 1 on a thread a worker; batch K on each of N threads (N x K
# rows at once, a core each: on a CPU a batch of K on one core costs less than K plans of one).
def shared_settings(workers: int, k: int) -> list[tuple[int, int, int]]:
    return [(1, 1, 1), (workers * k, k, 1), (1, 1, workers), (k, k, workers)]


def serve_scaling(
    setup: PerfSetup, name: str, checkpoint: Path, workers: int = 2, envs_per_worker: int = 2
) -> list[Comparison]:
    """`workers` simulator processes each with its own policy, against as many that share one server in each
    of `shared_settings`. The own-policy side is timed once a repeat, beside every shared one (their order
    reversed every other repeat; the inference threads' settings next to it either way)."""
    from tlcbench.bench.engine.registry import build_policy
    from tlcbench.bench.engine.worker import WorkerSetup

    local = build_policy(name, str(checkpoint))
    identity = local.identity
    local.close()
    settings = shared_settings(workers, envs_per_worker)
    own = WorkerSetup(suite=setup.suite, policy=name, checkpoint=str(checkpoint))
    peaks: dict[Any, tuple[float, float]] = {}
    rates: dict[Any, list[float]] = {"own": [], **{setting: [] for setting in settings}}

    def measure(side: Any) -> None:
        if side == "own":
            rate, worker_mb, _ = pool_rate(setup, own, workers, identity)
            server_mb = 0.0
        else:
            batch, k, threads = side
            wait = 2.0 if batch > 1 else 0.0
            with serving(name, checkpoint, max_batch=batch, batch_wait_ms=wait, inference_threads=threads) as server:
                shared = WorkerSetup(suite=setup.suite, policy="openpi", policy_options=(("url", server.url),),
                                     envs_per_worker=k)  # fmt: skip
                rate, worker_mb, server_mb = pool_rate(setup, shared, workers, _identity(server), [server.pid])
        rates[side].append(rate)
        previous = peaks.get(side, (0.0, 0.0))
        peaks[side] = (max(worker_mb, previous[0]), max(server_mb, previous[1]))

    # The inference threads' settings beside the own-policy side in either order: the ones the goal is about.
    threaded = [setting for setting in settings if setting[2] > 1]
    order = ["own", *threaded, *(setting for setting in settings if setting not in threaded)]
    for repeat in range(setup.repeats):
        for side in order[:: 1 if repeat % 2 == 0 else -1]:
            measure(side)
    comparisons = []
    for batch, k, threads in settings:
        label = f"shared server, batch {batch}" + (f" a thread, {threads} inference threads" if threads > 1 else "")
        comparisons.append(Comparison(
            f"{workers} workers sharing one server (batch {batch}, {k} episode(s) a worker, {threads} inference "
            f"thread(s)) vs each its own policy", "own policy", label, tuple(rates["own"]),
            tuple(rates[(batch, k, threads)]), unit="episodes/hour", higher_is_better=True,
            notes={"worker_peak_mb_own_policy": peaks["own"][0], "worker_peak_mb_shared": peaks[(batch, k, threads)][0],
                   "server_peak_mb": peaks[(batch, k, threads)][1]},
        ))  # fmt: skip
    return comparisons


def _identity(server: Served) -> Any:
    """The served policy's identity, as a client reads it from the server's metadata."""
    from tlcbench.policies.remote import OpenPIPolicy

    probe = OpenPIPolicy(url=server.url)
    try:
        return probe.identity
    finally:
        probe.close()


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


def server_load(
    name: str,
    checkpoint: Path,
    sessions: int,
    settings: tuple[tuple[int, int], ...],
    seconds: float = 10.0,
    image_size: int = TRAINED_IMAGE_SIZE,
) -> dict[tuple[int, int], float]:
    """Requests per second of one `tlcbench serve` under `sessions` synthetic clients (threads of this process,
    frames sent when the policy reads them), for each (max batch, inference threads) of `settings`."""
    rates: dict[tuple[int, int], float] = {}
    for batch, lanes in settings:
        wait = 2.0 if batch > 1 else 0.0
        with serving(name, checkpoint, max_batch=batch, batch_wait_ms=wait, inference_threads=lanes) as server:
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
            rates[(batch, lanes)] = (sum(counts) - before) / (time.perf_counter() - t0)
            stop.set()
            for thread in threads:
                thread.join(60)
    return rates
