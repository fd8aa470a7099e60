"""Batched inference in episodes: K episodes in lockstep on one in-process worker (one batched policy call per
step) against one at a time, with how far outcomes and actions moved (`tlcbench perf --only batch`)::

    for comparison in batch_scaling(setup, "multi_task_dit", checkpoint, envs=(1, 2, 4, 8)): ...
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.tools.perf import Comparison, PerfSetup
from tlcbench.bench.tools.perf_plan import CannotBatchError, check_batches, timed_plan
from tlcbench.policies.base import TaskInfo

__all__ = ["batch_scaling"]


class _ActionLog:
    """The policy, noting each episode's actions (by its policy seed) on either path: one episode at a time
    (`reset`/`act`) or in lockstep (`begin_episode`/`act_batch`)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.actions: dict[tuple[int, ...], list[np.ndarray]] = {}
        self._of_state: dict[int, list[np.ndarray]] = {}
        self._current: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    @property
    def batches(self) -> bool:  # declared: the harness checks capabilities on the class (policies.base)
        return bool(self.policy.batches)

    def _log(self, seed: np.random.SeedSequence) -> list[np.ndarray]:
        return self.actions.setdefault(tuple(int(v) for v in seed.generate_state(4)), [])

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self.policy.reset(seed, task)
        self._current = self._log(seed)

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        action = self.policy.act(observation, instruction)
        self._current.append(np.asarray(action))
        return action

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> Any:
        state = self.policy.begin_episode(seed, task)
        self._of_state[id(state)] = self._log(seed)
        return state

    def act_batch(self, states: list[Any], observations: list[Any], instructions: list[str]) -> list[np.ndarray]:
        actions = self.policy.act_batch(states, observations, instructions)
        for state, action in zip(states, actions, strict=True):
            self._of_state[id(state)].append(np.asarray(action))
        return actions


def _largest_difference(a: dict[Any, list[np.ndarray]], b: dict[Any, list[np.ndarray]]) -> tuple[float, int]:
    """The largest absolute difference between the actions two runs of the same episodes took (inf where an
    episode took another number of steps or ran in one of them only), and how many actions were compared."""
    if a.keys() != b.keys():
        return float("inf"), 0
    worst, compared = 0.0, 0
    for key, actions in a.items():
        if len(actions) != len(b[key]):
            return float("inf"), 0
        if actions:
            worst = max(worst, float(np.max(np.abs(np.stack(actions) - np.stack(b[key])))))
            compared += len(actions)
    return worst, compared


def batch_scaling(
    setup: PerfSetup, name: str, checkpoint: Path, envs: tuple[int, ...] = (1, 2, 4, 8)
) -> list[Comparison]:
    """Episodes per hour of one in-process worker stepping K episodes in lockstep (one batched policy call per
    step), for each K against the first (K = 1); how many outcomes (success, steps) differ from its, the largest
    difference of any action from its (floating point of batched matrix products), and each episode's mean
    policy and simulator seconds.

    Every K runs the same max(envs) episodes (init states 0..max-1) on one policy. Before each timing the K envs
    are built and reset and one plan of K synthetic episodes is made (untimed: a batch's first call costs more,
    its buffers new), so the rates are steady-state ones; the envs are closed after it, since every env holds its
    own compiled LIBERO scene (about 1 GB each here).
    """
    from tlcbench.bench.engine.executors import InProcessExecutor
    from tlcbench.bench.engine.registry import build_policy
    from tlcbench.bench.engine.worker import Worker

    policy = build_policy(name, str(checkpoint))
    if max(envs) > 1:
        try:
            check_batches(policy, name)
        except CannotBatchError:
            policy.close()
            raise
    suite = SUITES.get(setup.suite)
    specs = setup.specs(policy.identity, episodes=max(envs))
    outcomes: dict[int, dict[str, tuple[bool, int]]] = {}
    actions: dict[int, dict[tuple[int, ...], list[np.ndarray]]] = {}
    seconds: dict[int, dict[str, float]] = {}
    rates: dict[int, list[float]] = {k: [] for k in envs}
    try:
        for r in range(setup.repeats):
            for k in envs if r % 2 == 0 else tuple(reversed(envs)):  # alternate the order, as `alternate` does
                log = _ActionLog(policy)
                worker = Worker(log, suite, envs_per_worker=k)  # type: ignore[arg-type]
                try:
                    worker.warm(specs[0])
                    timed_plan(policy, k, setup.image_size, (setup.seed, r))  # untimed: a batch's first call
                    start = time.perf_counter()
                    records = list(InProcessExecutor(worker).run(specs))
                    rates[k].append(len(records) / (time.perf_counter() - start) * 3600)
                finally:
                    worker.drop_env()
                outcomes[k] = {rec["key"]: (bool(rec["success"]), int(rec["steps"])) for rec in records}
                actions[k] = log.actions
                seconds[k] = {part: statistics.mean(rec[part] for rec in records) for part in ("policy_s", "sim_s")}
    finally:
        policy.close()
    base = outcomes[envs[0]]
    comparisons = []
    for k in envs[1:]:
        differing = sum(outcomes[k][key] != outcome for key, outcome in base.items())
        largest, compared = _largest_difference(actions[envs[0]], actions[k])
        notes = {
            "episodes": len(specs),
            "outcomes_differing": differing,
            "largest_action_difference": f"{largest:.1e}",
            "actions_compared": compared,
        }
        for part, value in seconds[k].items():
            notes[f"{part}_per_episode"] = f"{value:.2f} (1 env: {seconds[envs[0]][part]:.2f})"
        comparison = Comparison(
            f"{k} episodes in lockstep vs 1", f"{envs[0]} env", f"{k} envs", tuple(rates[envs[0]]), tuple(rates[k]),
            unit="episodes/hour", higher_is_better=True, notes=notes,
        )  # fmt: skip
        comparisons.append(comparison)
    return comparisons
