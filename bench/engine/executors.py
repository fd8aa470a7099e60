"""Executors: run episode specs and yield their records as they finish, in this process or in a process pool.

A `Worker` owns one policy and keeps the env of the task it ran last, so consecutive episodes of a task reuse it.
Every episode reseeds the env and the policy from its own spec, so records do not depend on the executor, the
worker count or the order episodes are run in::

    worker = Worker(build_policy("random"), SUITES.get("libero_object"))
    for record in InProcessExecutor(worker).run(episodes): ...

    setup = WorkerSetup(suite="libero_object", policy="random")
    for record in ProcessPoolExecutor(setup, workers=2).run(episodes): ...  # any order

The driver consumes the records and is the only writer; executors never touch the result store.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import gc
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from tlcbench.bench.core.record import STATUS_ERROR, EpisodeRecord, error_kind_of
from tlcbench.bench.engine.change import ChangeMeter
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.faults import timeout_message
from tlcbench.bench.engine.records import error_record
from tlcbench.bench.engine.registry import SUITES, build_policy
from tlcbench.bench.engine.rollout import EpisodeInterrupted, run_episodes
from tlcbench.bench.suites.protocol import FilmsCameras, scene_of
from tlcbench.policies.base import BatchPolicy, Policy

__all__ = [
    "EpisodeChunks",
    "Executor",
    "InProcessExecutor",
    "ProcessPoolExecutor",
    "Worker",
    "WorkerSetup",
    "build_policy",
]


# -- One worker: a policy and a cached env --


class Worker:
    """Runs episode specs with one policy, rebuilding the env only when the task changes.

    With `envs_per_worker` K above 1, `run_many` steps K episodes at once, each on its own env, with one batched
    policy call per step; `run` is one episode on the first env. Both are the one rollout loop.
    """

    def __init__(self, policy: Policy, suite: Any, videos: bool = False, envs_per_worker: int = 1) -> None:
        if envs_per_worker < 1:
            raise ValueError(f"envs per worker must be at least 1, got {envs_per_worker}")
        if envs_per_worker > 1 and not (isinstance(policy, BatchPolicy) and policy.batches):
            name = policy.identity.name
            raise ValueError(f"policy '{name}' cannot act for several episodes at once: use --envs-per-worker 1")
        self.policy = policy
        self.suite = suite  # a suite of the SUITES registry: make_env(part, task_id, ...), tasks(part), cameras
        self.videos = videos  # film every episode: every camera of the suite, rendered every step
        self.envs_per_worker = envs_per_worker
        self._envs: dict[int, tuple[tuple, Any]] = {}  # slot -> (what it was built for, env)
        self._base_env: tuple[tuple, Any] | None = None  # an official variant's base task (for its measured change)
        self.meter = ChangeMeter(self._base_env_for, cameras=tuple(policy.cameras))

    def run(self, spec: EpisodeSpec, should_stop: Callable[[], bool] | None = None) -> EpisodeRecord:
        """The record of one episode; never raises for a failure of the policy or the env.

        EpisodeInterrupted is raised when `should_stop` answers True (polled every step).
        """
        (record,) = self.run_many([spec], should_stop)
        return record

    def run_many(
        self,
        specs: Iterable[EpisodeSpec],
        should_stop: Callable[[], bool] | None = None,
        episode_timeout: float | None = None,
    ) -> Iterator[EpisodeRecord]:
        """The records of `specs`, `envs_per_worker` of them at once, each as it ends (in finishing order): the one
        rollout loop (`bench.engine.rollout.run_episodes`).

        An episode over `episode_timeout` seconds of its own time (polled every step; the steps of the episodes it
        shares the worker with are not its time) ends as a timeout error record;
        EpisodeInterrupted is raised when `should_stop` answers True (the episodes in progress are abandoned).
        """
        pending = iter(specs)

        def env_for(slot: int, spec: EpisodeSpec) -> Any:
            if spec.policy != self.policy.identity:
                # The key names a policy: running another one under it would file wrong results.
                raise ValueError(f"worker policy {self.policy.identity} is not the episode's {spec.policy}")
            return self._env_for(slot, spec)

        for slot, record in run_episodes(
            lambda: next(pending, None),
            env_for,
            self.policy,
            lambda spec: self.suite.tasks(spec.suite)[spec.task_id],
            self.envs_per_worker,
            should_stop,
            episode_timeout=episode_timeout,
            film=self.videos,
            meter=self.meter,
        ):
            yield self._filed(slot, record)

    def _filed(self, slot: int, record: EpisodeRecord) -> EpisodeRecord:
        """The record as it is stored; after an error the slot's env is dropped (after memory ran out, all)."""
        if record["status"] == STATUS_ERROR:
            if error_kind_of(record) == "oom":
                self.drop_env()  # free what this worker can before the retry
                self._close_base_env()
                gc.collect()
            self.drop_env(slot)  # an env that raised mid-episode may be left half-stepped: never reuse it
        return record

    def _env_for(self, slot: int, spec: EpisodeSpec) -> Any:
        # Tasks that share a scene (the official variants of one base task) share the env: soft resets apply.
        where = scene_of(self.suite, spec.suite, spec.task_id)
        key = (where, spec.max_steps, spec.image_size)
        built = self._envs.get(slot)
        if built is None or built[0] != key:
            self.drop_env(slot)
            cameras = tuple(self.policy.cameras)
            if self.videos:  # the film shows every camera, whichever the policy reads
                cameras = tuple(self.suite.cameras) if isinstance(self.suite, FilmsCameras) else cameras
            env = self.suite.make_env(
                spec.suite,
                spec.task_id,
                cameras=cameras,
                image_size=spec.image_size,
                privileged=bool(self.policy.needs_privileged_state),
                max_steps=spec.max_steps,
                **({"assets": spec.assets} if spec.assets is not None else {}),
            )
            self._envs[slot] = (key, env)
        return self._envs[slot][1]

    def _base_env_for(self, suite: str, task_id: int, image_size: int) -> Any:
        """The env of a base task (kept while the episodes pair with it), with the cameras the policy reads."""
        key = (suite, task_id, image_size)
        if self._base_env is None or self._base_env[0] != key:
            self._close_base_env()
            cameras = tuple(self.policy.cameras)
            env = SUITES.get(suite).make_env(suite, task_id, cameras=cameras, image_size=image_size)
            self._base_env = (key, env)
        return self._base_env[1]

    def _close_base_env(self) -> None:
        if self._base_env is not None:
            with contextlib.suppress(Exception):
                self._base_env[1].close()
            self._base_env = None

    def warm(self, spec: EpisodeSpec) -> None:
        """Build and reset the env of every slot for `spec`'s task (so timings that follow leave the build out)."""
        for slot in range(self.envs_per_worker):
            self._env_for(slot, spec).reset(seed=0, options={"init_state": spec.init_state})

    def drop_env(self, slot: int | None = None) -> None:
        """Close the env of `slot` (None: every env), so that its next episode builds a fresh one."""
        for index in list(self._envs) if slot is None else [slot]:
            built = self._envs.pop(index, None)
            if built is not None:
                with contextlib.suppress(Exception):  # a broken env must not hide the episode's own error
                    built[1].close()

    def close(self) -> None:
        self.drop_env()
        self._close_base_env()
        self.policy.close()


@dataclass(frozen=True)
class WorkerSetup:
    """What a worker process needs to build its own suite and policy (picklable, unlike a live policy)."""

    suite: str  # a SUITES name
    policy: str  # a POLICIES name
    checkpoint: str | None = None
    policy_options: tuple[tuple[str, Any], ...] = ()
    videos: bool = False
    envs_per_worker: int = 1

    def build(self) -> Worker:
        policy = build_policy(self.policy, self.checkpoint, **dict(self.policy_options))
        return Worker(policy, SUITES.get(self.suite), videos=self.videos, envs_per_worker=self.envs_per_worker)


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
