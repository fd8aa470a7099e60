"""The Policy protocol the rollout calls, and the task description a policy may inspect up front.

`tlcbench.policies` imports nothing else from tlcbench: the rollout in `tlcbench.bench` depends on this, not the
other way round.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = [
    "Policy",
    "PolicyFactory",
    "PolicyIdentity",
    "PolicyUnavailableError",
    "ServedPolicy",
    "ServerInfo",
    "TaskInfo",
    "UnsupportedTaskError",
    "as_json",
    "json_digest",
]


def as_json(value: Any) -> Any:
    """`value` (a served model's metadata) as JSON: numpy arrays as lists, bytes as their length and digest, keys
    as str, so records and `json_digest` can hold it."""
    if isinstance(value, dict):
        return {str(k.decode() if isinstance(k, bytes) else k): as_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [as_json(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, bytes):
        return f"<{len(value)} bytes, sha256 {hashlib.sha256(value).hexdigest()[:16]}>"
    return value


def json_digest(value: Any) -> str:
    """16 hex digits of the sha256 of `value`'s canonical JSON: the same across processes, machines and Pythons.

    Episode keys and variants (bench/episodes.py) and a served model's metadata digest use it; a value that is not
    JSON-able is refused (TypeError), never stringified into a digest.
    """
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


@dataclass(frozen=True)
class ServerInfo:
    """What a policy behind a server says about it: stored in the run's manifest and in every episode record.

    Never a credential. The URL is where the server was reached, a location: it is not in the episode keys (the
    same model may move to another host); the metadata digest is, through the policy identity.
    """

    wire: str  # e.g. "openpi"
    url: str
    profile: str  # the observation profile and its overrides, e.g. "openpi_libero" or "openpi_libero,replan_steps=10"
    settings: Mapping[str, Any] = field(default_factory=dict)  # the profile's resolved fields
    metadata: Any = None  # what the server sent on connect, as JSON
    metadata_digest: str = ""  # 16 hex digits of the metadata's canonical JSON

    def describe(self) -> dict[str, Any]:
        """The JSON-able description the manifest stores."""
        return {
            "wire": self.wire,
            "url": self.url,
            "profile": self.profile,
            "settings": dict(self.settings),
            "metadata": self.metadata,
            "metadata_digest": self.metadata_digest,
        }


class PolicyUnavailableError(RuntimeError):
    """The policy could not be reached (its server is down, its connection broke, no reply came in time).

    An infrastructure error, like a dead worker: the harness runs the episode again (`--retries`). Any other
    exception of a policy is its own fault, which the episode's seeds would reproduce: never run again.
    """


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


@runtime_checkable
class ServedPolicy(Policy, Protocol):
    """A policy behind a server: the harness stores `server` in the manifest and, with `server_time`, in every
    episode record (how long the episode waited on the server, in how many requests)."""

    server: ServerInfo

    def server_time(self) -> tuple[float, int]:
        """(seconds spent waiting on the server, requests sent) since the last reset."""


class PolicyFactory(Protocol):
    """What the POLICIES registry holds: a policy class (or any callable) built from an optional checkpoint."""

    def __call__(self, *, checkpoint: str | None = None, **options: Any) -> Policy: ...
