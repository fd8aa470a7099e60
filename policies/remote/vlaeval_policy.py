"""A model behind a vla-eval model server (allenai's vla-evaluation-harness: pi0, OpenVLA, OFT, GR00T, X-VLA,
CogACT, its LeRobot bridge, ... or anything else that speaks its protocol).

A Policy like any other, as `OpenPIPolicy` is: one websocket per policy object (each worker process or Ray actor
opens its own), an observation profile (`vlaeval_libero` by default) deciding what an observation carries::

    policy = VlaEvalPolicy(url="ws://127.0.0.1:8000")           # connects: HELLO both ways
    policy.reset(np.random.SeedSequence(0), task)               # episode_start (episode_end of the last one first)
    action = policy.act(observation, task.instruction)          # one observation -> one action, every step

The server's HELLO decides what is sent, as in vla-eval's own LIBERO benchmark: the wrist image only if its
`observation_params` say `send_wrist_image`, the state only with `send_state`, the robosuite axis-angle (not the
antipodal one) with `quat_no_antipodal`. Settings of the benchmark itself (`seed`, `env_seed`, `num_steps_wait`,
`max_steps`) are tlcbench's suite's to decide and are not applied; `absolute_action` and `send_video_history`
cannot be honoured and are refused in one line.

Identity: the server's HELLO (its class, protocol version, observation params and specs) is digested into the
policy identity with the wire and the resolved profile, so a resume against another model is refused. vla-eval's
server keeps the action chunk and hands out one action per observation, so `needs_frame` is True at every step:
every step is rendered (the cost of this wire, see docs/policies.md).

Faults: an `error` message (the server's predict raised) or a reply that can't be executed is an error record
that stays; a broken link or a silent server is an infrastructure error (`RemotePolicyError`): the harness runs
the episode again, and its reset reconnects, waiting about 15 s for a server that restarts.

Our Policy protocol has no end-of-episode hook: `episode_end` (with the steps acted) is sent at the next reset
and at close, and carries no success (the policy never learns it). vla-eval's predict server only drops the
session's chunk on it, which `episode_start` does as well.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any, ClassVar

import numpy as np

from tlcbench.policies.base import PolicyIdentity, ServerInfo, TaskInfo, as_json, json_digest
from tlcbench.policies.libero_contract import LIBERO_ACTION_DIM
from tlcbench.policies.remote.connection import DEFAULT_REPLY_TIMEOUT_S, RemotePolicyError, ServerUnreachableError
from tlcbench.policies.remote.openpi_policy import ServedModelChangedError
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES
from tlcbench.policies.remote.profiles import (
    ObservationProfile,
    ReplyError,
    build_request,
    parse_actions,
    resolve_profile,
)
from tlcbench.policies.remote.vlaeval_link import VlaEvalLink
from tlcbench.policies.remote.vlaeval_wire import MessageType

__all__ = ["DEFAULT_PROFILE", "VlaEvalPolicy", "apply_observation_params"]

WIRE = "vla_eval"
DEFAULT_PROFILE = "vlaeval_libero"
RECONNECT_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 8.0)  # about 15 s in all: a restarting server comes back
WRIST = "robot0_eye_in_hand"
# observation_params a tlcbench run cannot honour (the controller's mode, a history of frames): refused.
UNSUPPORTED_PARAMS = ("absolute_action", "send_video_history")


def apply_observation_params(profile: ObservationProfile, params: Any) -> ObservationProfile:
    """`profile` as the server's HELLO `observation_params` narrow it (vla-eval's benchmark defaults: no wrist
    image, no state); ValueError for a setting tlcbench cannot honour."""
    params = params if isinstance(params, dict) else {}
    refused = [key for key in UNSUPPORTED_PARAMS if params.get(key)]
    if refused:
        raise ValueError(
            f"the vla-eval model server asks for {', '.join(f'{key}=true' for key in refused)}, "
            "which tlcbench cannot provide"
        )
    cameras = profile.cameras if params.get("send_wrist_image") else tuple(c for c in profile.cameras if c[1] != WRIST)
    return dataclasses.replace(
        profile,
        cameras=cameras,
        state_key=profile.state_key if params.get("send_state") else None,
        state_antipodal=profile.state_antipodal and not params.get("quat_no_antipodal", False),
    )


class VlaEvalPolicy:
    """A model behind a vla-eval model server (--url ws://HOST:PORT), observations as its --profile."""

    name: ClassVar[str] = "vla_eval"
    takes_url: ClassVar[bool] = True  # the planner refuses --url for policies without it
    needs_privileged_state = False

    def __init__(
        self,
        checkpoint: str | None = None,
        *,
        url: str | None = None,
        profile: str | None = None,
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
        max_bytes: int = DEFAULT_MAX_BYTES,
        image_format: str = "raw",
        reconnect_delays_s: tuple[float, ...] = RECONNECT_DELAYS_S,
        **options: Any,
    ) -> None:
        if options:
            raise ValueError(f"policy '{self.name}' takes only --url and --profile, got {', '.join(sorted(options))}")
        if url is None:
            raise ValueError(
                f"policy '{self.name}' needs --url: the websocket address of a vla-eval model server, "
                "e.g. ws://127.0.0.1:8000"
            )
        requested = resolve_profile(profile or DEFAULT_PROFILE)  # before connecting
        if requested.wire != WIRE:
            raise ValueError(f"profile '{requested.name}' is for {requested.wire}'s wire, not vla-eval's")
        if requested.replan_steps != 1:
            raise ValueError("vla-eval's server keeps the chunk and answers one action a step: replan_steps must be 1")
        # Raw and PNG (vla-eval's default) are lossless: the server sees the same pixels, so not in the identity.
        # Raw by default: PNG-encoding two 256x256 frames costs ~20 ms a step of our CPU and only saves bandwidth.
        self._link = VlaEvalLink(url, reply_timeout_s=reply_timeout_s, max_bytes=max_bytes, image_format=image_format)
        self.url = self._link.url
        hello = as_json(self._link.connect())
        try:
            self.profile = apply_observation_params(requested, hello.get("observation_params"))
        except ValueError as exc:
            self._link.close()
            raise ValueError(f"{exc} (server at {self.url})") from None
        self.cameras = tuple(camera for _, camera in self.profile.cameras)
        self.server = ServerInfo(
            wire=WIRE,
            url=self.url,
            profile=requested.label(),
            settings=self.profile.to_dict(),
            metadata=hello,
            metadata_digest=json_digest(hello),
        )
        served = {"wire": WIRE, "profile": self.server.settings, "metadata_digest": self.server.metadata_digest}
        self.identity = PolicyIdentity(self.name, checkpoint, json_digest(served))
        self._reconnect_delays_s = reconnect_delays_s
        self._in_episode = False
        self._steps = 0
        self._wait_s = 0.0
        self._requests = 0

    # -- Policy protocol --

    def check_task(self, task: TaskInfo) -> None:
        """Every task is accepted: the model pursues whatever the task description says."""

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        """A new episode: the last one ends, a link closed by a fault is opened again (it must lead to the same
        model) and the server hears `episode_start`. The seed cannot travel: a server that samples draws its own."""
        self._wait_s, self._requests = 0.0, 0
        t0 = time.perf_counter()
        try:
            with contextlib.suppress(RemotePolicyError):  # a link that broke since is opened again below
                self._end_episode()
            if not self._link.is_open:
                hello = as_json(self._reconnect())
                if json_digest(hello) != self.server.metadata_digest:
                    self._link.close()
                    raise ServedModelChangedError(
                        f"the server at {self.url} now sends another hello (digest {json_digest(hello)}, this run's "
                        f"{self.server.metadata_digest}): another model is behind it"
                    )
            # As vla-eval's LIBERO benchmark: the task's name is its instruction.
            info = {"name": task.instruction, "suite": task.suite, "task_id": task.task_id, "task": task.name}
            self._link.send(MessageType.EPISODE_START, {"task": info})
            self._in_episode, self._steps = True, 0
        finally:
            self._wait_s += time.perf_counter() - t0

    def _reconnect(self) -> dict[str, Any]:
        """Open the link again, waiting out a server that restarts (`reconnect_delays_s` between tries)."""
        for delay in self._reconnect_delays_s:
            try:
                return self._link.connect()
            except ServerUnreachableError:
                time.sleep(delay)
        return self._link.connect()  # the last try's failure is the episode's (infrastructure) error

    def _end_episode(self) -> None:
        if self._in_episode and self._link.is_open:
            self._link.send(MessageType.EPISODE_END, {"steps": self._steps})
        self._in_episode = False

    def needs_frame(self, step: int) -> bool:
        """True: every observation goes to the server (it keeps the chunk), so every step carries its images."""
        return True

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        request = build_request(observation, instruction, self.profile)
        payload: dict[str, Any] = {"images": {key: request.pop(key) for key, _ in self.profile.cameras}, **request}
        if self.profile.state_key is not None:
            # vla-eval computes the axis-angle in float32 and the rest of the state in float64.
            state = payload[self.profile.state_key]
            state[3:6] = state[3:6].astype(np.float32)
        t0 = time.perf_counter()
        try:
            reply = self._link.ask(payload)
        finally:
            self._wait_s += time.perf_counter() - t0
            self._requests += 1
        self._steps += 1
        key = self.profile.action_key
        if key not in reply and "action" in reply:  # vla-eval's benchmark reads either
            reply = {key: reply["action"]}
        try:
            chunk = parse_actions(reply, self.profile)
            if chunk.shape[0] != 1:
                raise ReplyError(
                    f"'{key}' has shape {reply[key].shape}; expected one action ({LIBERO_ACTION_DIM},): "
                    "vla-eval's server hands out one action per observation (set its chunk_size)"
                )
        except ReplyError as exc:
            raise ReplyError(f"the reply of {self.url} cannot be executed: {exc}") from None
        action = chunk[0]
        if self.profile.binarize_gripper:  # as vla-eval's LIBERO benchmark: 0 closes
            action[-1] = -1.0 if action[-1] < 0 else 1.0
        return action

    def close(self) -> None:
        with contextlib.suppress(Exception):  # a link that broke has nothing to end
            self._end_episode()
        self._link.close()

    # -- What the records say of the server --

    def server_time(self) -> tuple[float, int]:
        """(seconds spent waiting on the server, observations sent) since the last reset."""
        return self._wait_s, self._requests
