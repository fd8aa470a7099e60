"""Executors: run episode specs and yield their records as they finish, in this process or in a process pool.

Each runs its episodes on `worker.Worker`s (one policy and its envs). Every episode reseeds the env and the policy
from its own spec, so records do not depend on the executor, the worker count or the order episodes are run in::

    worker = Worker(build_policy("random"), SUITES.get("libero_object"))
    for record in InProcessExecutor(worker).run(episodes): ...

    setup = WorkerSetup(suite="libero_object", policy="random")
    for record in ProcessPoolExecutor(setup, workers=2).run(episodes): ...  # any order

The driver consumes the records and is the only writer; executors never touch the result store.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from tlcbench.bench.core.record import EpisodeRecord
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.faults import timeout_message
from tlcbench.bench.engine.records import error_record
from tlcbench.bench.engine.rollout import EpisodeInterrupted
from tlcbench.bench.engine.worker import Worker, WorkerSetup

__all__ = ["EpisodeChunks", "Executor", "InProcessExecutor", "ProcessPoolExecutor"]


class Executor(Protocol):
    """Runs episodes and yields one record per episode, in any order."""

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]: ...

    def request_stop(self) -> None:
        """Stop soon: `run` yields no more records. Safe to call from a signal handler (it only sets a flag)."""

    def request_drain(self) -> None:
        """Start no more episodes (also those already queued to a worker); those in progress finish. A flag too."""

    def close(self) -> None: ...


# -- In this process --


class InProcessExecutor:
    """Runs episodes one after the other in this process, in the order given.

    `episode_timeout` is only polled, before the reset and between steps (nothing can end a call that hangs
    in this process): a policy or env that hangs inside one call hangs the run; use a process pool for those.
    """

    def __init__(self, worker: Worker, episode_timeout: float | None = None) -> None:
        self.worker = worker
        self.episode_timeout = episode_timeout
        self._stopping = False

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[EpisodeRecord]:
        try:
            yield from self.worker.run_many(episodes, lambda: self._stopping, self.episode_timeout)
        except EpisodeInterrupted:
            return  # the episodes in progress are abandoned: a resume runs them again

    def request_drain(self) -> None:
        """Nothing is queued ahead in this process: the driver's own queue stops handing out episodes."""

    def request_stop(self) -> None:
        self._stopping = True  # for good: a stopped executor runs nothing more

    def close(self) -> None:
        self.worker.close()


# -- In a process pool --

# How often a waiting pool executor checks for a stop request.
STOP_POLL_S = 0.5

# State of a pool worker process (one Worker per process, built on its first episode).
_process_setup: WorkerSetup | None = None
_process_threads = 1
_process_draining: Any = None  # a multiprocessing Event: set, a chunk not started yet is handed back unrun
_process_worker: Worker | None = None


def _exit_with_parent(parent_pid: int) -> None:
    # A SIGKILLed driver leaves its pool behind; the workers' own queue ends keep them waiting forever otherwise.
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:
            os._exit(1)


def _init_process(setup: WorkerSetup, parent_pid: int, threads: int, draining: Any = None) -> None:
    global _process_setup, _process_threads, _process_draining
    os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is imported; an explicit choice is kept
    # Mesa's CPU renderer starts one thread per core in every process: workers sharing the cores take their share.
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    # Ctrl-C and a scheduler's SIGTERM reach the whole process group: a session of its own keeps the worker out of
    # it, so that the driver alone decides what stops, and when (its episodes may finish in the grace period). A
    # driver that dies without stopping it is noticed by _exit_with_parent.
    with contextlib.suppress(OSError):  # already a group leader: a test may run the initializer in its process
        os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _process_setup, _process_threads, _process_draining = setup, threads, draining
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()


def _close_process_worker() -> None:
    if _process_worker is not None:
        with contextlib.suppress(Exception):
            _process_worker.close()


def _run_in_process(specs: list[EpisodeSpec], episode_timeout: float | None = None) -> list[dict[str, Any]] | None:
    """The records of a chunk of episodes: one (`run`), or `envs_per_worker` in lockstep (`run_many`); None for a
    chunk that the pool's drain found not started (it was queued when the run was asked to stop)."""
    global _process_worker
    if _process_draining is not None and _process_draining.is_set():
        return None
    if _process_worker is None:
        assert _process_setup is not None, "pool worker used without its initializer"
        # Built here rather than in the initializer: a failure becomes this episode's error, not a broken pool.
        _process_worker = _process_setup.build()
        if "torch" in sys.modules:  # workers sharing the cores must not each start one thread per core
            sys.modules["torch"].set_num_threads(_process_threads)
        # multiprocessing ends its children with os._exit, which skips atexit: its own finalizers still run.
        multiprocessing.util.Finalize(None, _close_process_worker, exitpriority=10)
    return list(_process_worker.run_many(specs, episode_timeout=episode_timeout))


class EpisodeChunks:
    """The episodes in consecutive chunks of `size` (the last may be shorter): a worker's unit of work.

    Asked again after it ran dry, it asks its episodes again (it never caches the end), so an episode put back
    into a `faults.EpisodeQueue` meanwhile is still handed out.
    """

    def __init__(self, episodes: Iterable[EpisodeSpec], size: int) -> None:
        self._episodes = iter(episodes)
        self._size = size

    def __iter__(self) -> EpisodeChunks:
        return self

    def __next__(self) -> list[EpisodeSpec]:
        chunk = []
        for _ in range(self._size):
            spec = next(self._episodes, None)
            if spec is None:
                break
            chunk.append(spec)
        if not chunk:
            raise StopIteration
        return chunk


def _death_cause(pool: cf.ProcessPoolExecutor) -> str:
    """How the pool's dead workers ended, e.g. " (killed by SIGKILL: ...)", for the error records.

    The pool's own thread reaps its dead workers concurrently, so an exit code may be known only a moment later:
    asked again for up to half a second.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    causes: set[str] = set()
    for _ in range(5):
        for process in processes:
            process.join(timeout=0.1 / max(len(processes), 1))  # ended: reaped, and its exit code known
            code = process.exitcode
            if code is None or code in (0, -signal.SIGTERM):  # SIGTERM: the pool ending the others once one died
                continue
            if code < 0:
                name = signal.Signals(-code).name if -code in signal.valid_signals() else f"signal {-code}"
                why = ": the kernel's out-of-memory killer, or a kill" if -code == signal.SIGKILL else ""
                causes.add(f"killed by {name}{why}")
            else:
                causes.add(f"exit code {code}")
        if causes:
            break
    return f" ({'; '.join(sorted(causes))})" if causes else ""


class ProcessPoolExecutor:
    """Runs episodes in `workers` spawned processes, each with its own policy and env; yields in finishing order.

    Episodes are submitted in the order given with at most `2 * workers` in flight, so with task-major order each
    process mostly stays on one task (and one env). A worker process that dies turns the episodes in flight into
    error records and the rest run on a fresh pool.

    With `episode_timeout`, at most `workers` episodes are in flight, so each is taken by a process as soon as it
    is submitted; its clock starts then and includes building a fresh worker and env (choose the timeout well
    above an episode's time). An episode over time ends as an error record and its pool is ended and replaced
    (a process pool cannot end one process); the other episodes in flight are run again, uncounted.
    """

    def __init__(self, setup: WorkerSetup, workers: int, episode_timeout: float | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.setup = setup
        self.workers = workers
        self.episode_timeout = episode_timeout
        self.max_in_flight = workers if episode_timeout is not None else 2 * workers
        self._stopping = False
        self._context = multiprocessing.get_context("spawn")  # never fork: the driver may hold a GL context
        self._draining = self._context.Event()
        self._drain_requested = False

    def request_stop(self) -> None:
        self._stopping = True  # for good: a stopped executor runs nothing more

    def request_drain(self) -> None:
        """Start no more episodes: those in progress finish; those queued to a worker come back unrun.

        Safe in the driver's signal handler: the event's lock is never taken by this process's main thread before a
        drain (only the workers read it), so the handler cannot wait on a lock its own thread holds.
        """
        self._drain_requested = True
        self._draining.set()  # at once: a worker finishing its episode must not start the next one queued to it

    def _start_pool(self) -> cf.ProcessPoolExecutor:
        threads = max(1, (os.cpu_count() or 1) // self.workers)
        return cf.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=self._context,
            initializer=_init_process,
            initargs=(self.setup, os.getpid(), threads, self._draining),
        )

    @staticmethod
    def _stop_pool(pool: cf.ProcessPoolExecutor, graceful: bool) -> None:
        if graceful:
            pool.shutdown(wait=True)
            return
        # Interrupted or broken: do not wait for episodes in progress (minutes each); end the processes.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=10)
            if process.is_alive():  # SIGTERM blocked or ignored (a hung native call may): no leftover process
                process.kill()
                process.join(timeout=10)

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]:
        pending = EpisodeChunks(episodes, self.setup.envs_per_worker)
        in_flight: dict[cf.Future, list[EpisodeSpec]] = {}
        started: dict[cf.Future, float] = {}
        abandoned: list[list[EpisodeSpec]] = []  # in flight when a pool was ended for a timeout: run again
        pool = self._start_pool()
        finished = False
        try:
            while not self._stopping:
                broken: list[dict[str, Any]] = []
                while (
                    len(in_flight) < self.max_in_flight
                    and not self._drain_requested
                    and (chunk := abandoned.pop(0) if abandoned else next(pending, None)) is not None
                ):
                    try:
                        future = pool.submit(_run_in_process, chunk, self.episode_timeout)
                        in_flight[future], started[future] = chunk, time.monotonic()
                    except BrokenProcessPool as exc:  # broke since the last wait: this one never started
                        broken.extend(error_record(spec, exc) for spec in chunk)
                        break
                if not in_flight and not broken:
                    finished = True
                    return
                if in_flight and not broken:
                    # A timeout, to notice a stop request: the driver's signal handler only sets a flag.
                    done, _ = cf.wait(in_flight, timeout=STOP_POLL_S, return_when=cf.FIRST_COMPLETED)
                    for future in done:  # also after a stop request: a finished episode is worth keeping
                        chunk = in_flight.pop(future)
                        started.pop(future, None)
                        try:
                            records = future.result() or []  # None: queued when the drain began, never run
                        except BrokenProcessPool as exc:
                            broken.extend(error_record(spec, exc) for spec in chunk)
                            continue
                        except Exception as exc:  # raised in the worker outside the episode, or not picklable
                            records = [error_record(spec, exc) for spec in chunk]
                        yield from records
                if broken:
                    # Every future of a broken pool fails: all episodes in flight are lost with it.
                    cause = f"BrokenProcessPool: a worker process died{_death_cause(pool)}"
                    broken = [{**record, "error": cause} for record in broken]
                    lost = [error_record(spec, cause) for chunk in in_flight.values() for spec in chunk]
                    in_flight.clear()
                    self._stop_pool(pool, graceful=False)
                    yield from broken + lost
                    pool = self._start_pool()
                elif self.episode_timeout is not None:
                    now = time.monotonic()
                    # A chunk of K episodes in lockstep ends its own late episodes; this ends a hung process.
                    late = [f for f in in_flight if now - started[f] > self.episode_timeout * len(in_flight[f])]
                    if late:
                        message = timeout_message(self.episode_timeout)
                        timed_out = [error_record(spec, message, "timeout") for f in late for spec in in_flight.pop(f)]
                        abandoned.extend(in_flight.values())
                        in_flight.clear()
                        self._stop_pool(pool, graceful=False)  # kills the hung process with the others
                        yield from timed_out
                        pool = self._start_pool()
        finally:
            self._stop_pool(pool, graceful=finished)

    def close(self) -> None:
        pass  # each run() owns its pool and ends it
