"""The policy a `tlcbench serve` process serves: one session per connection, and the calls that act for many.

Each session is one client's episode at a time: its own observation history and action queue, its own noise
generator, its own step count, so its actions never depend on the other sessions. A policy that keeps each
episode's state apart (LeRobot's, through `begin_episode` / `act_batch`, the code `--envs-per-worker` uses) is
loaded once and shared; any other policy (the baselines, ACT with temporal ensembling) is copied per session::

    model = ServedModel(build_policy("multi_task_dit", checkpoint))
    session = model.open_session()
    needs_frame = model.begin(session, np.random.SeedSequence(7), task)   # whether step 0 carries images
    [action] = model.act([Row(session, observation, "put the bowl on the plate")])

Requests arrive in two forms. openpi's LIBERO form (`observation/image`, `observation/wrist_image`,
`observation/state`, `prompt`, as any openpi evaluator sends it) is answered with a chunk of the policy's
`n_action_steps` actions; its session starts an episode at its first request, from the server's `--seed`, so a
client that opens one connection per episode gets the same actions every time. tlcbench's own form (extension
`tlcbench.episode/1`, listed in the metadata) starts each episode with the client's seed and sends the suite's
observation of every step, images only when the policy reads them: an episode served so is the in-process one.

A LeRobot policy is not thread-safe (a plan swaps the episode's queues into it): with `lanes` > 1 a shared
policy is copied once per lane, and `act` naming a lane runs in that lane's one inference thread (`server.py`); an
episode's state is its session's, so any lane may act for it, and its actions are the same. Opening, beginning
and closing a session touch no lane's policy (a shared policy's `begin_episode` makes the episode's queues
itself; a copied one's is the session's own), so they run beside the plans, not after them.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tlcbench.policies.base import Policy, TaskInfo
from tlcbench.policies.libero_contract import LIBERO_ACTION_DIM, LIBERO_CAMERAS, LIBERO_STATE_DIM

__all__ = ["OPENPI_IMAGE_KEYS", "RequestError", "Row", "ServedModel", "Session", "observation_from_openpi"]

# openpi's LIBERO request keys -> the tlcbench observation's pixel keys (agentview, eye-in-hand).
OPENPI_IMAGE_KEYS = {"observation/image": "image", "observation/wrist_image": "image2"}
PIXEL_OF_CAMERA = {camera: key.removeprefix("observation.images.") for key, camera in LIBERO_CAMERAS.items()}


class RequestError(ValueError):
    """A request the served policy cannot take (missing or wrong-shaped inputs): the session's error, no one else's."""


@dataclass
class Session:
    """One connection's episode: the shared policy's state for it, or its own copy of the policy."""

    id: int
    state: Any = None  # the shared policy's episode state (LeRobot's EpisodeState)
    policy: Any = None  # this session's own copy, for a policy that keeps one episode's state itself
    step: int = 0
    started: bool = False


@dataclass
class Row:
    """One session's request in a batched call."""

    session: Session
    observation: dict[str, Any]
    instruction: str


def observation_from_openpi(request: Mapping[str, Any], cameras: Sequence[str]) -> dict[str, Any]:
    """A tlcbench observation from openpi's LIBERO request: images rotated back (openpi's client rotates them
    180 degrees; the policy's own LIBERO contract rotates the suite's), the 8-dim state as it is."""
    state = request.get("observation/state")
    if not isinstance(state, np.ndarray) or state.shape != (LIBERO_STATE_DIM,):
        shape = getattr(state, "shape", None)
        raise RequestError(f"observation/state must be an array of shape ({LIBERO_STATE_DIM},), got {shape}")
    pixels = {}
    wanted = {PIXEL_OF_CAMERA[camera] for camera in cameras}
    for key, pixel in OPENPI_IMAGE_KEYS.items():
        if pixel not in wanted:
            continue
        image = request.get(key)
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise RequestError(f"{key} must be an HxWx3 uint8 image, got {got}")
        pixels[pixel] = np.ascontiguousarray(image[::-1, ::-1])
    return {"agent_pos": state.astype(np.float32), "pixels": pixels}


class ServedModel:
    """A policy of the registry, served to many sessions (see the module docstring)."""

    def __init__(self, policy: Policy, lanes: int = 1) -> None:
        if getattr(policy, "needs_privileged_state", False):
            raise ValueError(f"policy '{policy.identity.name}' reads the simulator's state: it cannot be served")
        if getattr(policy, "takes_url", False):
            raise ValueError(f"policy '{policy.identity.name}' is itself behind a server: serve the model directly")
        if lanes < 1:
            raise ValueError(f"--inference-threads must be at least 1, got {lanes}")
        self.policy = policy
        self.shared = callable(getattr(policy, "begin_episode", None)) and bool(getattr(policy, "batches", False))
        # One copy a lane (the first is the policy itself); a policy copied per session needs none.
        self._lanes = [policy, *(copy.deepcopy(policy) for _ in range(lanes - 1) if self.shared)]
        self.lanes = lanes
        self.chunk = max(1, int(getattr(policy, "n_action_steps", 1)))
        self.cameras = tuple(policy.cameras)
        self._ids = itertools.count(1)

    def metadata(self, extensions: Sequence[str]) -> dict[str, Any]:
        """What the server sends on connect: the model, what it takes and gives, the extensions it speaks."""
        who = self.policy.identity
        shape = getattr(self.policy, "image_shape", None)  # (C, H, W) of a LeRobot policy
        image = [int(shape[1]), int(shape[2]), int(shape[0])] if shape else None
        keys = {"observation/state": [LIBERO_STATE_DIM], "prompt": "str"}
        keys |= {k: image for k, pixel in OPENPI_IMAGE_KEYS.items() if pixel in self._pixel_keys()}
        return {
            "server": "tlcbench",
            "policy": {"name": who.name, "checkpoint": who.checkpoint, "config_digest": who.config_digest},
            "cameras": list(self.cameras),
            "observation": keys,
            "action_dim": LIBERO_ACTION_DIM,
            "action_horizon": self.chunk,
            "extensions": list(extensions),
        }

    def close(self) -> None:
        """Free the lanes' copies (the policy given stays its owner's to close)."""
        for copied in self._lanes[1:]:
            copied.close()
        del self._lanes[1:]

    def _pixel_keys(self) -> set[str]:
        return {PIXEL_OF_CAMERA[camera] for camera in self.cameras}

    # -- Sessions --

    def open_session(self) -> Session:
        session = Session(next(self._ids))
        if not self.shared:
            session.policy = copy.deepcopy(self.policy)  # its episode state is its own
        return session

    def close_session(self, session: Session) -> None:
        session.state = None
        if session.policy is not None:
            session.policy.close()
            session.policy = None

    def _lane(self, lane: int) -> Any:
        return self._lanes[lane % len(self._lanes)]

    def begin(self, session: Session, seed: np.random.SeedSequence, task: TaskInfo) -> bool:
        """Start the session's next episode; whether its first observation must carry images."""
        if self.shared:
            session.state = self.policy.begin_episode(seed, task)  # type: ignore[attr-defined]
        else:
            session.policy.reset(seed, task)
        session.step, session.started = 0, True
        return self.needs_frame(session, 0)

    def needs_frame(self, session: Session, step: int) -> bool:
        policy = self.policy if self.shared else session.policy
        return bool(policy.needs_frame(step))

    # -- Acting --

    def act(self, rows: Sequence[Row], lane: int = 0) -> list[np.ndarray | Exception]:
        """Each row's next action, or the exception its own call raised (the others' are unaffected): the rows
        are planned in one batched call where the policy can, each alone after a batched call that raised; in
        `lane`'s thread."""
        if not all(row.session.started for row in rows):  # each such row's own error; the others are acted on
            acted = iter(self.act([row for row in rows if row.session.started], lane))
            early = "a step before the episode started"
            return [next(acted) if r.session.started else RequestError(early) for r in rows]
        results: list[np.ndarray | Exception]
        policy = self._lane(lane)
        if self.shared and len(rows) > 1:
            try:
                actions = policy.act_batch(
                    [r.session.state for r in rows], [r.observation for r in rows], [r.instruction for r in rows]
                )
                results = list(actions)
            except Exception:
                results = [self._act_one(policy, row) for row in rows]  # one row's input may be what raised
        else:
            results = [self._act_one(policy, row) for row in rows]
        for row, result in zip(rows, results, strict=True):
            if not isinstance(result, Exception):
                row.session.step += 1
        return results

    def _act_one(self, policy: Any, row: Row) -> np.ndarray | Exception:
        try:
            if self.shared:
                return policy.act_batch([row.session.state], [row.observation], [row.instruction])[0]
            return np.asarray(row.session.policy.act(row.observation, row.instruction), dtype=np.float64)
        except Exception as exc:
            return exc
