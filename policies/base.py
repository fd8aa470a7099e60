"""The Policy protocol the rollout calls, and the task description a policy may inspect up front.

`tlcbench.policies` imports nothing else from tlcbench: the rollout in `tlcbench.bench` depends on this, not the
other way round.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = ["Policy", "PolicyFactory", "PolicyIdentity", "TaskInfo", "UnsupportedTaskError"]


@dataclass(frozen=True)
class TaskInfo:
    """What a policy may know about a task before the first episode (no simulator needed)."""

    suite: str
    task_id: int
    name: str
    instruction: str
    goal: tuple[tuple[str, ...], ...] = ()  # BDDL goal predicates, lower-case, e.g. ("on", "bowl_1", "plate_1")
    objects: tuple[str, ...] = ()  # movable objects of the scene
    fixtures: tuple[str, ...] = ()  # fixed furniture (cabinets, stoves, ...)


@dataclass(frozen=True)
class PolicyIdentity:
    """What identifies a policy in episode keys and records."""

    name: str
    checkpoint: str | None = None
    config_digest: str = ""


class UnsupportedTaskError(ValueError):
    """A policy that knows up front it can't pursue a task's goal refuses it, naming what it supports."""


@runtime_checkable
class Policy(Protocol):
    """A closed-loop controller for one episode at a time.

    `cameras` lists the camera images it consumes (empty: none, nothing is rendered for it); with
    `needs_privileged_state` the suite adds object poses and goal predicates to the observation under "privileged".
    """

    cameras: tuple[str, ...]
    needs_privileged_state: bool
    identity: PolicyIdentity

    def check_task(self, task: TaskInfo) -> None:
        """Raise UnsupportedTaskError if the policy can't pursue this task."""

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        """Start a new episode; every random draw of the policy comes from `seed`."""

    def needs_frame(self, step: int) -> bool:
        """Whether the observation after `step` env steps (0 = the initial one) must carry camera images."""

    def act(self, observation: dict[str, Any], instruction: str) -> npt.NDArray[np.floating[Any]]:
        """The next action (7,) in [-1, 1]: delta eef position, delta rotation, gripper (-1 open, +1 close)."""

    def close(self) -> None:
        """Release resources."""


class PolicyFactory(Protocol):
    """What the POLICIES registry holds: a policy class (or any callable) built from an optional checkpoint."""

    def __call__(self, *, checkpoint: str | None = None, **options: Any) -> Policy: ...
