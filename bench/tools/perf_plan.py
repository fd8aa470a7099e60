"""Batched planning alone, without a simulator: the seconds per episode of one plan of K fresh episodes made in
one `act_batch` call, on whatever device the policy runs on (CUDA when present).

It bounds what `--envs-per-worker K` can gain and imports no LIBERO, so it also runs where LIBERO cannot (a GPU
machine without its assets)::

    seconds = plan_seconds(policy, (1, 2, 4, 8), image_size=224, repeats=3)   # {K: [s per episode, ...]}
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from tlcbench.bench.core.errors import UsageError
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.tiny import INSTRUCTIONS

__all__ = ["CannotBatchError", "check_batches", "plan_device", "plan_seconds", "timed_plan"]

TASK = TaskInfo("libero_object", 0, "synthetic", INSTRUCTIONS[0])


class CannotBatchError(UsageError):
    """The policy plans one episode at a time: there is no K above 1 to time."""


def check_batches(policy: Any, name: str) -> None:
    """CannotBatchError unless the policy can plan several episodes in one call."""
    if not getattr(policy, "batches", False):
        raise CannotBatchError(f"policy '{name}' plans one episode at a time (it cannot batch)")


def plan_device(policy: Any) -> str:
    """The device the policy's network runs on ("cpu", "cuda:0", ...)."""
    return str(next(policy.policy.parameters()).device)


def _synchronised() -> None:
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()  # a GPU call returns before its work is done


def timed_plan(policy: Any, k: int, image_size: int, seed: tuple[int, ...] = (0,)) -> float:
    """The seconds per episode of one plan of `k` fresh episodes (seeded by `seed` and their index) in one
    `act_batch` call, on synthetic observations."""
    observation = synthetic_observation(np.random.default_rng(list(seed)), image_size)
    states = [policy.begin_episode(np.random.SeedSequence([*seed, i]), TASK) for i in range(k)]
    _synchronised()
    start = time.perf_counter()
    policy.act_batch(states, [observation] * k, [TASK.instruction] * k)
    _synchronised()
    return (time.perf_counter() - start) / k


def plan_seconds(
    policy: Any, envs: tuple[int, ...], image_size: int, repeats: int, seed: int = 0
) -> dict[int, list[float]]:
    """Per K of `envs`, `repeats` measurements of the seconds per episode of planning K fresh episodes at once
    (K = 1 through the one-episode path); the order of the K alternates between repeats, after one warm-up plan."""
    timed_plan(policy, 1, image_size, (seed, repeats))  # first call, untimed: lazy initialisation, caches
    seconds: dict[int, list[float]] = {k: [] for k in envs}
    for repeat in range(repeats):
        for k in envs if repeat % 2 == 0 else tuple(reversed(envs)):
            seconds[k].append(timed_plan(policy, k, image_size, (seed, repeat)))
    return seconds
