"""A worker: one policy and its suite's envs, cached per slot, running episodes through the one rollout loop.

A `Worker` keeps the env each slot ran last, so consecutive episodes of a task reuse it (and the variants of one
base task share a compiled scene, `suites.protocol.SharesScenes`). Every episode reseeds the env and the policy from
its own spec, so records do not depend on the executor, the worker count or the order episodes are run in::

    worker = Worker(build_policy("random"), SUITES.get("libero_object"))
    record = worker.run(spec)
    records = list(worker.run_many(specs))        # envs_per_worker of them at once, in finishing order

`WorkerSetup` is what a worker process (a pool's, a Ray actor's) builds its own worker from.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from tlcbench.bench.core.record import STATUS_ERROR, EpisodeRecord, error_kind_of
from tlcbench.bench.engine.change import ChangeMeter
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.registry import SUITES, build_policy
from tlcbench.bench.engine.rollout import run_episodes
from tlcbench.bench.suites.protocol import FilmsCameras, scene_of
from tlcbench.policies.base import BatchPolicy, Policy

__all__ = ["Worker", "WorkerSetup"]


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
