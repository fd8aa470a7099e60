"""A policy wrapped for a test: every attribute forwarded, and the batch capability declared on the class, as the
harness checks capabilities there (`policies.base.BatchPolicy`: Python's runtime protocols read attributes
statically, so forwarding by `__getattr__` alone would hide it)."""

from __future__ import annotations

from typing import Any

import numpy as np


class BatchWrapper:
    """`policy` as it is, batching as it batches; a subclass overrides what its test changes."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    @property
    def batches(self) -> bool:
        return bool(self.policy.batches)

    def begin_episode(self, seed: np.random.SeedSequence, task: Any) -> Any:
        return self.policy.begin_episode(seed, task)

    def act_batch(self, states: list, observations: list, instructions: list) -> list[np.ndarray]:
        return list(self.policy.act_batch(states, observations, instructions))
