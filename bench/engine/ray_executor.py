"""The Ray executor: one actor per worker, each owning its env and policy; records stream back to the driver.

Ray is an optional extra (``pip install 'tlcbench[ray]'``), imported only when this executor runs::

    setup = WorkerSetup(suite="libero_object", policy="random")
    for record in RayExecutor(setup, workers=4, address="auto").run(episodes): ...  # in finishing order

Each actor runs one episode at a time (so a timeout names exactly one episode) with the same `Worker` as the
local executors, so keys and records do not depend on the executor. The driver stays the only writer. An actor
that dies (segfault, OOM kill, lost node) turns its episodes into error records ("WorkerDied: ...") and is replaced
by a fresh one; Ray's own restarts and task retries are off, so that the caller's `--retries` alone decides.

Episodes go only to actors that are up (their `__ray_ready__` answered): a replacement that cannot be placed (its
node gone, no free CPU or GPU) holds none while the others run them, and an episode's `episode_timeout` clock starts
when a ready actor takes it. If episodes wait with no actor up or working for STALL_WARNING_S, a warning on stderr
says so, once per stall, and the run keeps waiting (a cluster may get nodes back; Ctrl-C stops it, a re-run
resumes). An actor whose creation fails (tlcbench missing on its node) would fail again: each one that does ends
a chunk of episodes as errors, as it would have had it taken them, so such a run ends instead of waiting.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.executors import STOP_POLL_S, EpisodeChunks
from tlcbench.bench.engine.faults import timeout_message
from tlcbench.bench.engine.records import error_record
from tlcbench.bench.engine.worker import Worker, WorkerSetup

__all__ = ["RayExecutor", "import_ray"]

# How long a finished run waits for each actor to close its env and policy before it is killed.
CLOSE_TIMEOUT_S = 10.0
# After how long without an actor ready or working, while episodes wait, the run says so on stderr (once).
STALL_WARNING_S = 60.0


def import_ray() -> Any:
    """The `ray` module, or a RuntimeError that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--executor ray needs Ray: pip install 'tlcbench[ray]'") from exc
    return ray


class _EpisodeActor:
    """The body of one Ray actor: a Worker built from its setup on the first episode."""

    def __init__(self, setup: WorkerSetup) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is imported in this actor's process
        self.setup = setup
        self.worker: Worker | None = None

    def run(self, specs: list[EpisodeSpec], episode_timeout: float | None = None) -> list[dict[str, Any]]:
        if self.worker is None:
            # Built here rather than in __init__: a failure becomes these episodes' error, not a dead actor.
            try:
                self.worker = self.setup.build()
            except Exception as exc:
                return [error_record(spec, exc) for spec in specs]
        return list(self.worker.run_many(specs, episode_timeout=episode_timeout))

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()


class RayExecutor:
    """Runs episodes on `workers` Ray actors; yields records in finishing order.

    `address`: None starts a local Ray (or joins the one `RAY_ADDRESS` names), "auto" or "HOST:PORT" joins a
    running cluster. A Ray already initialized in this process is used as it is and left running.
    """

    def __init__(
        self,
        setup: WorkerSetup,
        workers: int,
        address: str | None = None,
        gpus_per_worker: float = 0.0,
        cpus_per_worker: float = 1.0,
        episode_timeout: float | None = None,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        if gpus_per_worker < 0:
            raise ValueError(f"gpus per worker must be non-negative, got {gpus_per_worker}")
        self.setup = setup
        self.workers = workers
        self.address = address
        self.gpus_per_worker = gpus_per_worker
        self.cpus_per_worker = cpus_per_worker
        self.episode_timeout = episode_timeout
        self._stopping = False

    def request_drain(self) -> None:
        """An actor is given episodes as it goes idle, from the driver's queue, which stops handing them out."""

    def request_stop(self) -> None:
        self._stopping = True  # for good: a stopped executor runs nothing more

    def close(self) -> None:
        pass  # each run() owns its actors and ends them

    def _connect(self, ray: Any) -> bool:
        """Initialize Ray unless it is; True when this executor started it (and so shuts it down)."""
        if ray.is_initialized():
            return False
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        main = threading.current_thread() is threading.main_thread()
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
        ray.init(address=self.address, include_dashboard=False, log_to_driver=False)
        # Ray's core installs its own SIGTERM handler, which aborts the driver: the driver's handler (a preempted
        # run stops cleanly and says how to resume, bench.engine.driver) must stay the one that answers.
        for sig, handler in handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
        return True

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]:
        ray = import_ray()
        from ray.exceptions import RayActorError

        started_ray = self._connect(ray)
        actor_class = ray.remote(
            num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker, max_restarts=0, max_task_retries=0
        )(_EpisodeActor)
        # Every actor index is in exactly one of: starting (its ready call pending), idle, in flight.
        actors: list[Any] = [None] * self.workers
        starting: dict[Any, int] = {}  # ref of an actor's ready call -> actor index
        idle: list[int] = []
        in_flight: dict[Any, tuple[int, list[EpisodeSpec], float]] = {}  # ref -> actor index, episodes, start
        pending = EpisodeChunks(episodes, self.setup.envs_per_worker)
        waiting: list[EpisodeSpec] | None = None  # a chunk taken from `pending` that no ready actor took yet
        stalled_since: float | None = None  # since when a chunk waits with no actor ready or working
        warned = False
        finished = False

        def start(index: int) -> None:
            # Handed chunks only once ready: one that cannot be placed (its node gone, no free CPU) just waits.
            actors[index] = actor_class.remote(self.setup)
            starting[actors[index].__ray_ready__.remote()] = index

        def replace(index: int) -> None:
            with contextlib.suppress(Exception):
                ray.kill(actors[index], no_restart=True)
            start(index)

        for index in range(self.workers):
            start(index)
        try:
            while not self._stopping:
                while idle:
                    chunk = waiting if waiting is not None else next(pending, None)
                    waiting = None
                    if chunk is None:
                        break
                    index = idle.pop()
                    in_flight[actors[index].run.remote(chunk, self.episode_timeout)] = (index, chunk, time.monotonic())
                if not in_flight and waiting is None:
                    waiting = next(pending, None)  # more to run, though no actor is ready to take it?
                    if waiting is None:
                        finished = True
                        return
                if waiting is not None and not in_flight:
                    stalled_since = stalled_since or time.monotonic()
                    if not warned and time.monotonic() - stalled_since > STALL_WARNING_S:
                        warned = True
                        self._warn_stalled(ray, time.monotonic() - stalled_since)
                else:
                    stalled_since, warned = None, False
                # A timeout, to notice a stop request or an episode over time.
                done, _ = ray.wait([*in_flight, *starting], num_returns=1, timeout=STOP_POLL_S)
                for ref in done:
                    if ref in starting:
                        index = starting.pop(ref)
                        try:
                            ray.get(ref)
                        except RayActorError as exc:
                            # Died before it ran anything: its node was lost (replaced, nothing lost with it), or
                            # its creation failed, which would recur: a chunk ends as errors, as if handed to it.
                            replace(index)
                            if exc.actor_init_failed and (chunk := waiting or next(pending, None)) is not None:
                                waiting = None
                                yield from (error_record(spec, _died(exc)) for spec in chunk)
                        else:
                            idle.append(index)
                        continue
                    # Also after a stop request: a finished episode is worth keeping.
                    index, chunk, _ = in_flight.pop(ref)
                    try:
                        records = ray.get(ref)
                    except RayActorError as exc:
                        records = [error_record(spec, _died(exc)) for spec in chunk]
                        replace(index)
                    except Exception as exc:  # raised in the actor outside the episode, or not serializable
                        last = (str(exc).strip().splitlines() or [""])[-1]  # a remote traceback ends with the message
                        records = [error_record(spec, f"{type(exc).__name__}: {last}") for spec in chunk]
                        idle.append(index)
                    else:
                        idle.append(index)
                    yield from records
                if self.episode_timeout is not None:
                    now = time.monotonic()
                    for ref, (index, chunk, start_s) in list(in_flight.items()):
                        # A chunk in lockstep ends its own late episodes; this ends a hung actor.
                        if now - start_s > self.episode_timeout * len(chunk):
                            del in_flight[ref]
                            replace(index)  # kills the hung actor's process
                            for spec in chunk:
                                yield error_record(spec, timeout_message(self.episode_timeout), "timeout")
        finally:
            if finished:
                with contextlib.suppress(Exception):
                    ray.get([actors[index].close.remote() for index in idle], timeout=CLOSE_TIMEOUT_S)
            for actor in actors:
                with contextlib.suppress(Exception):
                    ray.kill(actor, no_restart=True)
            if started_ray:
                ray.shutdown()

    def _warn_stalled(self, ray: Any, seconds: float) -> None:
        """Said once per stall: episodes wait and no actor is ready (none placeable, or each one's node lost)."""
        need = f"{self.cpus_per_worker:g} CPU" + (f", {self.gpus_per_worker:g} GPU" if self.gpus_per_worker else "")
        try:
            free = ", ".join(f"{k} {v:g}" for k, v in sorted(ray.available_resources().items()) if k in ("CPU", "GPU"))
        except Exception:
            free = "unknown"
        print(
            f"warning: no Ray actor has been ready for {seconds:.0f} s (each needs {need}; the cluster has "
            f"{free or 'nothing'} free): still waiting; Ctrl-C stops, re-running the command resumes",
            file=sys.stderr,
            flush=True,
        )


def _died(exc: Exception) -> str:
    """The error of an episode whose actor died, with Ray's cause in short (its process died, its node died...)."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    cause = f": {lines[-1].split('. ')[0].rstrip('.')}" if len(lines) > 1 else ""  # the first sentence of the last
    return f"WorkerDied: the Ray actor died ({type(exc).__name__}{cause})"
