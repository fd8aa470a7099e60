"""How `tlcbench run` executes: the executor chosen by its options, wrapped to retry infrastructure errors.

These options are never part of a run's identity, so a run resumes under any of them (locally, on Ray, with
another worker count)::

    options = ExecutionOptions(workers=2, executor="ray", address="auto")
    if (problem := execution_problem(options)) is not None: ...  # one line for `error: ...`
    executor = make_executor(options, spec, policy, suite)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.policies.base import Policy

__all__ = ["EXECUTORS", "ExecutionOptions", "execution_problem", "make_executor"]

EXECUTORS = ["local", "ray"]


@dataclass
class ExecutionOptions:
    """Where episodes run and how faults are handled."""

    workers: int = 1
    executor: str = "local"  # local | ray
    address: str | None = None  # ray only: auto or HOST:PORT; None starts a local Ray
    gpus_per_worker: float = 0.0  # ray only
    retries: int = 1
    max_errors: int | None = None
    episode_timeout: float | None = None
    videos: bool = False  # film every episode (videos/<key>.mp4, frames/<key>.png)
    envs_per_worker: int = 1  # episodes a worker steps in lockstep, with one batched policy call per step
    stop_grace: float = 0.0  # seconds the episodes in progress may finish after a signal


def execution_problem(options: ExecutionOptions) -> str | None:
    """What is wrong with `options`, in one line, or None."""
    if options.executor not in EXECUTORS:
        from tlcbench.bench.engine.registry import UnknownNameError

        return str(UnknownNameError("executor", options.executor, EXECUTORS))
    if options.envs_per_worker < 1:
        return f"--envs-per-worker must be at least 1, got {options.envs_per_worker}"
    if options.retries < 0:
        return f"--retries must be non-negative, got {options.retries}"
    if options.max_errors is not None and options.max_errors < 0:
        return f"--max-errors must be non-negative, got {options.max_errors}"
    if options.stop_grace < 0:
        return f"--stop-grace must be non-negative, got {options.stop_grace:g}"
    if options.episode_timeout is not None and options.episode_timeout <= 0:
        return f"--episode-timeout must be positive, got {options.episode_timeout}"
    if options.gpus_per_worker < 0:
        return f"--gpus-per-worker must be non-negative, got {options.gpus_per_worker}"
    if options.executor != "ray" and (options.address is not None or options.gpus_per_worker):
        return "--address and --gpus-per-worker need --executor ray"
    if options.executor == "ray":
        from tlcbench.bench.engine.ray_executor import import_ray

        try:
            import_ray()
        except RuntimeError as exc:
            return str(exc)
    return None


def make_executor(options: ExecutionOptions, spec: RunSpec, policy: Policy, suite: Any) -> Any:
    """The executor of a run; `policy` (built for validation) is used in-process or closed."""
    from tlcbench.bench.engine.executors import InProcessExecutor, ProcessPoolExecutor
    from tlcbench.bench.engine.faults import RetryingExecutor
    from tlcbench.bench.engine.worker import Worker, WorkerSetup

    timeout = options.episode_timeout
    if options.executor == "local" and options.workers == 1:
        worker = Worker(policy, suite, videos=options.videos, envs_per_worker=options.envs_per_worker)
        inner: Any = InProcessExecutor(worker, episode_timeout=timeout)
        return RetryingExecutor(inner, retries=options.retries)
    policy.close()  # each worker process or actor builds its own; this one only answered the validation
    setup = WorkerSetup(
        suite=spec.suite,
        policy=spec.policy,
        checkpoint=spec.checkpoint,
        policy_options=spec.policy_options,
        videos=options.videos,
        envs_per_worker=options.envs_per_worker,
    )
    if options.executor == "ray":
        from tlcbench.bench.engine.ray_executor import RayExecutor

        inner = RayExecutor(
            setup, options.workers, options.address, gpus_per_worker=options.gpus_per_worker, episode_timeout=timeout
        )
    else:
        inner = ProcessPoolExecutor(setup, workers=options.workers, episode_timeout=timeout)
    return RetryingExecutor(inner, retries=options.retries)
