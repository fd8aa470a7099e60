"""Reference policies that need no model: the floor of every success table and a smoke test of the harness.

Both consume no pixels (`cameras = ()`), so the rollout never renders a frame for them::

    policy = RandomPolicy()
    policy.reset(np.random.SeedSequence(0), task)
    action = policy.act(observation, task.instruction)  # uniform in [-1, 1]^7
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tlcbench.bench.core import vocab
from tlcbench.policies.base import PolicyIdentity, TaskInfo

__all__ = ["RandomPolicy", "ZeroPolicy"]

# No motion, gripper open: LIBERO's own no-op.
NOOP_ACTION = np.array(vocab.NOOP_ACTION, dtype=np.float64)


class _Baseline:
    """What the baselines share: no checkpoint, no options, no cameras, every task accepted."""

    name = ""
    cameras: tuple[str, ...] = ()
    needs_privileged_state = False

    def __init__(self, checkpoint: str | None = None, **options: Any) -> None:
        if checkpoint is not None:
            raise ValueError(f"policy '{self.name}' takes no --checkpoint")
        if options:
            raise ValueError(f"policy '{self.name}' takes no options, got {', '.join(sorted(options))}")
        self.identity = PolicyIdentity(self.name)

    def check_task(self, task: TaskInfo) -> None:
        """Every task is accepted: a baseline pursues none of them."""

    def needs_frame(self, step: int) -> bool:
        return False

    def close(self) -> None:
        pass


class ZeroPolicy(_Baseline):
    """Does nothing: zero motion with the gripper open, every step."""

    name = "zero"

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        pass

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        return NOOP_ACTION.copy()  # a copy, so no caller can alter the constant


class RandomPolicy(_Baseline):
    """Uniform random actions in [-1, 1]^7, drawn from the episode's own seed."""

    name = "random"

    def __init__(self, checkpoint: str | None = None, **options: Any) -> None:
        super().__init__(checkpoint, **options)
        self._rng: np.random.Generator | None = None

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        if self._rng is None:
            raise RuntimeError("RandomPolicy.act called before reset")
        return self._rng.uniform(-1.0, 1.0, size=7)
