"""A model behind a vla-eval model server (allenai's vla-evaluation-harness: pi0, OpenVLA, OFT, GR00T, X-VLA,
CogACT, its LeRobot bridge, ... or anything else that speaks its protocol).

A Policy like any other, as `OpenPIPolicy` is: one websocket per policy object (each worker process or Ray actor
opens its own), an observation profile (`vlaeval_libero` by default) deciding what an observation carries::

    policy = VlaEvalPolicy(url="ws://127.0.0.1:8000")           # connects: HELLO both ways
    policy.reset(np.random.SeedSequence(0), task)               # episode_start (the last one's episode_end first)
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

`--envs-per-worker K` (bench.engine.rollout): K connections, one vla-eval session per episode in progress, the K
observations of a step sent before any action is read, so a server with `max_batch_size` > 1 can predict them
together. `episode_end` (the steps acted; the outcome is the harness's, never sent) goes when lockstep ends an
episode, or at the next reset and at close (the one-episode Policy protocol has no end hook); vla-eval's predict
server only drops the session's chunk on it, which `episode_start` does as well.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from tlcbench.policies.base import PolicyIdentity, ServerInfo, TaskInfo, as_json, json_digest
from tlcbench.policies.libero_contract import LIBERO_ACTION_DIM
from tlcbench.policies.remote.connection import DEFAULT_REPLY_TIMEOUT_S, RemotePolicyError
from tlcbench.policies.remote.links import RECONNECT_DELAYS_S, LinkPool, RemoteEpisodes
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES
from tlcbench.policies.remote.profiles import (
    ReplyError,
    build_request,
    parse_actions,
    resolve_profile,
)
from tlcbench.policies.remote.vlaeval_link import VlaEvalLink, apply_observation_params
from tlcbench.policies.remote.vlaeval_wire import MessageType

__all__ = ["DEFAULT_PROFILE", "VlaEvalEpisode", "VlaEvalPolicy"]

WIRE = "vla_eval"
DEFAULT_PROFILE = "vlaeval_libero"


@dataclass(frozen=True)
class _Sent:
    """An observation is out (its seq), its action not read yet."""

    seq: int


@dataclass
class VlaEvalEpisode:
    """One episode in progress on its own connection (one vla-eval session): what it waited on the server."""

    link: VlaEvalLink
    wait_s: float = 0.0
    requests: int = 0
    steps: int = 0  # actions handed out
    reply: Any = None  # the request in flight (`_Sent`), then its action or exception until `act_batch` hands it out


class VlaEvalPolicy(RemoteEpisodes):
    """A model behind a vla-eval model server (--url ws://HOST:PORT), observations as its --profile."""

    name: ClassVar[str] = "vla_eval"
    takes_url: ClassVar[bool] = True  # the planner refuses --url for policies without it
    needs_privileged_state = False
    batches: ClassVar[bool] = True  # --envs-per-worker K: K connections (sessions), their observations sent together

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
        self._link_settings: dict[str, Any] = {
            "reply_timeout_s": reply_timeout_s,
            "max_bytes": max_bytes,
            "image_format": image_format,
        }
        first = VlaEvalLink(url, **self._link_settings)
        self.url = first.url
        hello = as_json(first.connect())
        try:
            self.profile = apply_observation_params(requested, hello.get("observation_params"))
        except ValueError as exc:
            first.close()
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
        self._links = LinkPool(
            first, lambda: VlaEvalLink(self.url, **self._link_settings), self.server.metadata_digest, "hello",
            reconnect_delays_s,
        )  # fmt: skip
        self._episode: VlaEvalEpisode | None = None  # the episode of `reset` (one at a time)

    # -- Policy protocol --

    def needs_frame(self, step: int) -> bool:
        """True: every observation goes to the server (it keeps the chunk), so every step carries its images."""
        return True

    # -- Several episodes at once (bench.engine.rollout): one connection, one vla-eval session each --

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> VlaEvalEpisode:
        """A new episode on a free connection: one closed by an earlier fault is opened again (retrying for a
        while: a server may be restarting) and must lead to the same model; the server hears `episode_start`.
        The seed cannot travel: a server that samples draws its own noise."""
        episode = VlaEvalEpisode(self._links.take())
        t0 = time.perf_counter()
        try:
            self._links.reopen(episode.link)
            # As vla-eval's LIBERO benchmark: the task's name is its instruction.
            info = {"name": task.instruction, "suite": task.suite, "task_id": task.task_id, "task": task.name}
            episode.link.send(MessageType.EPISODE_START, {"task": info})
        except BaseException:
            self._links.give_back(episode.link)
            raise
        finally:
            episode.wait_s += time.perf_counter() - t0
        return episode

    def end_episode(self, episode: VlaEvalEpisode) -> None:
        """The episode is over: the server hears `episode_end` (the steps acted; the outcome is the harness's),
        and the connection serves the next episode."""
        if episode.link.is_open:
            with contextlib.suppress(RemotePolicyError):  # a link that broke is opened again by the next episode
                episode.link.send(MessageType.EPISODE_END, {"steps": episode.steps})
        self._links.give_back(episode.link)

    def episode_needs_frame(self, episode: VlaEvalEpisode, step: int) -> bool:
        return True

    def act_batch(
        self, episodes: Sequence[VlaEvalEpisode], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        """The next action of each episode: every observation sent first (a server with `max_batch_size` > 1
        predicts them in one batch), then every action read.

        A failed request raises (the first failure, when several episodes asked) and keeps the others' actions and
        its own error, so a caller that then asks for each episode alone gets each its own action or its own error,
        with nothing sent twice (an episode whose request failed is over: asking again repeats its error).
        """
        asking = [i for i, e in enumerate(episodes) if e.reply is None]
        for i in asking:
            self._send(episodes[i], observations[i], instructions[i])
        for i in asking:
            self._receive(episodes[i])
        failed = [e for e in episodes if isinstance(e.reply, BaseException)]
        if failed:
            raise failed[0].reply
        actions = []
        for episode in episodes:
            action, episode.reply = episode.reply, None
            episode.steps += 1
            actions.append(action)
        return actions

    def _send(self, episode: VlaEvalEpisode, observation: dict[str, Any], instruction: str) -> None:
        t0 = time.perf_counter()
        try:
            request = build_request(observation, instruction, self.profile)
            payload: dict[str, Any] = {"images": {key: request.pop(key) for key, _ in self.profile.cameras}}
            if self.profile.state_key is not None:
                # vla-eval computes the axis-angle in float32 and the rest of the state in float64.
                state = request[self.profile.state_key]
                state[3:6] = state[3:6].astype(np.float32)
            episode.reply = _Sent(episode.link.send(MessageType.OBSERVATION, payload | request))
        except Exception as exc:
            episode.reply = exc
        finally:
            episode.wait_s += time.perf_counter() - t0

    def _receive(self, episode: VlaEvalEpisode) -> None:
        if not isinstance(episode.reply, _Sent):
            return
        t0 = time.perf_counter()
        try:
            episode.reply = self._action(episode.link.receive_action(episode.reply.seq))
        except Exception as exc:
            episode.reply = exc
        finally:
            episode.wait_s += time.perf_counter() - t0
            episode.requests += 1

    def _action(self, reply: dict[str, Any]) -> np.ndarray:
        """The one action of a reply, checked, its gripper binarised as the profile says."""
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
        if self._episode is not None:
            self.end_episode(self._episode)
            self._episode = None
        self._links.close()
