"""The Policy protocol the rollout calls, and the task description a policy may inspect up front.

`tlcbench.policies` imports nothing else from tlcbench but the shared vocabulary (`bench.core`: the identities are
defined there and re-exported here, where a policy's author looks for them): the engine depends on this, not the
other way round.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from tlcbench.bench.core.errors import Unavailable, UsageError
from tlcbench.bench.core.ids import PolicyIdentity, TaskInfo, as_json, json_digest

__all__ = [
    "BatchPolicy",
    "EndsEpisodes",
    "PerEpisodeFrames",
    "Policy",
    "PolicyFactory",
    "PolicyIdentity",
    "PolicyUnavailableError",
    "RendersAt",
    "ServedPolicy",
    "ServerInfo",
    "TakesUrl",
    "TalksToServer",
    "TaskInfo",
    "TrainedOnImages",
    "UnsupportedTaskError",
    "as_json",
    "json_digest",
]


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


class PolicyUnavailableError(Unavailable):
    """The policy could not be reached (its server is down, its connection broke, no reply came in time).

    An infrastructure error, like a dead worker: the harness runs the episode again (`--retries`). Any other
    exception of a policy is its own fault, which the episode's seeds would reproduce: never run again.
    """


class UnsupportedTaskError(UsageError):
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
class TalksToServer(Protocol):
    """What of a policy behind a server the harness records: `server` in the manifest and, with `server_time`, in
    every episode record (how long the episode waited on the server, in how many requests)."""

    server: ServerInfo

    def server_time(self) -> tuple[float, int]:
        """(seconds spent waiting on the server, requests sent) since the last reset."""


@runtime_checkable
class ServedPolicy(Policy, TalksToServer, Protocol):
    """A policy behind a server (`TalksToServer`)."""


@runtime_checkable
class BatchPolicy(Protocol):
    """A policy that keeps each episode's state apart and acts for several episodes in one call; with `batches`
    the harness steps several episodes of a worker in lockstep (`--envs-per-worker`)."""

    batches: bool

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> Any:
        """A new episode's state; every random draw of the episode comes from `seed`."""

    def act_batch(
        self, states: Sequence[Any], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[npt.NDArray[np.floating[Any]]]:
        """The next action of each episode (states are updated in place)."""


@runtime_checkable
class PerEpisodeFrames(Protocol):
    """A batch policy whose frame needs differ between episodes (a remote policy's chunk)."""

    def episode_needs_frame(self, state: Any, step: int) -> bool: ...


@runtime_checkable
class EndsEpisodes(Protocol):
    """A batch policy told when an episode ends (a remote policy frees its connection)."""

    def end_episode(self, state: Any) -> None: ...


@runtime_checkable
class RendersAt(Protocol):
    """A policy whose profile names the render size its reference client renders at (openpi's LIBERO: 256);
    None: whatever the run renders."""

    render_size: int | None


@runtime_checkable
class TrainedOnImages(Protocol):
    """A checkpoint's camera input shape (C, H, W), or None without cameras: the planner notes a render size that
    differs."""

    image_shape: tuple[int, ...] | None


@runtime_checkable
class TakesUrl(Protocol):
    """A policy factory for a model behind a server: it takes `--url` and `--profile`."""

    takes_url: bool


class PolicyFactory(Protocol):
    """What the POLICIES registry holds: a policy class (or any callable) built from an optional checkpoint."""

    def __call__(self, *, checkpoint: str | None = None, **options: Any) -> Policy: ...
