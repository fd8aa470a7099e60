"""A model behind an openpi policy server (pi0, pi0-FAST, pi0.5, or anything else that speaks openpi's wire).

It is a Policy like any other: the rollout, lazy rendering, records, resume, the process pool and Ray do not know
it is remote. One websocket per policy object (each worker process or Ray actor opens its own), strictly
lock-step; the observation profile decides what a request carries and how many actions of a reply are executed::

    policy = OpenPIPolicy(url="ws://127.0.0.1:8000")            # connects, reads the server's metadata
    policy.reset(np.random.SeedSequence(0), task)
    action = policy.act(observation, task.instruction)         # a request every `replan_steps` actions

Identity: the server's metadata is digested into the policy identity with the wire and the resolved profile, so
episode keys change when the model behind a URL changes and a resume against another model is refused. The URL is
a location, not an identity (the same model may move to another host); `--checkpoint`, optional here, names the
served model in keys and records when its metadata does not. An API key comes from $TLCBENCH_POLICY_API_KEY only,
so it is never on a command line, in the manifest or in a record.

Only the frames a request carries are rendered: `needs_frame` answers True exactly when the next `act` will ask
the server, i.e. once per executed chunk. A server that lists tlcbench's extension (`tlcbench serve`, see
`extension`) is used through it unless a --profile is given: every episode starts with its own seed, every step
sends the suite's observation (images only when the served policy reads them), so the episode is the in-process one.

Several episodes at once (`--envs-per-worker K`): one connection per episode in progress, each request of a step
sent before any reply is read, so a server that batches across connections gets all K together.

Faults: the server's traceback or a reply that can't be executed ends the episode as an error record that stays
(the model's own fault); a broken link or a server that is gone is an infrastructure error, so the harness runs
the episode again (`--retries`), and its reset reconnects, waiting about 15 s for a server that restarts.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from tlcbench.policies.base import PolicyIdentity, ServerInfo, TaskInfo, as_json, json_digest
from tlcbench.policies.remote.connection import (
    DEFAULT_REPLY_TIMEOUT_S,
    WebsocketLink,
    check_url,
)
from tlcbench.policies.remote.extension import EPISODE_EXTENSION, seed_to_wire, task_to_wire
from tlcbench.policies.remote.links import RECONNECT_DELAYS_S, LinkPool, RemoteEpisodes, ServedModelChangedError
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES
from tlcbench.policies.remote.profiles import (
    DEFAULT_PROFILE,
    NATIVE_PROFILE,
    PIXEL_KEYS,
    PROFILES,
    ObservationProfile,
    ReplyError,
    build_request,
    parse_actions,
    resolve_profile,
)

__all__ = ["API_KEY_ENV", "OpenPIPolicy", "RemoteEpisode", "ServedModelChangedError"]

API_KEY_ENV = "TLCBENCH_POLICY_API_KEY"
WIRE = "openpi"


@dataclass
class RemoteEpisode:
    """One episode in progress on its own connection: the chunk left to execute, what it waited on the server."""

    link: WebsocketLink
    queue: deque[np.ndarray] = field(default_factory=deque)
    next_frame: bool = True  # whether the next request carries images (the served policy's own answer)
    wait_s: float = 0.0
    requests: int = 0
    reply: Any = None  # the answer (chunk or exception) of the request in flight, until `act_batch` hands it out
    sent_at: float = 0.0
    step: int = 0  # actions handed out


class OpenPIPolicy(RemoteEpisodes):
    """A model behind an openpi websocket policy server (--url ws://HOST:PORT), observations as its --profile."""

    name: ClassVar[str] = "openpi"
    takes_url: ClassVar[bool] = True  # the planner refuses --url for policies without it
    needs_privileged_state = False
    batches: ClassVar[bool] = True  # --envs-per-worker K: K connections, their requests sent together

    def __init__(
        self,
        checkpoint: str | None = None,
        *,
        url: str | None = None,
        profile: str | None = None,
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
        max_bytes: int = DEFAULT_MAX_BYTES,
        api_key: str | None = None,
        reconnect_delays_s: tuple[float, ...] = RECONNECT_DELAYS_S,
        **options: Any,
    ) -> None:
        if options:
            raise ValueError(f"policy '{self.name}' takes only --url and --profile, got {', '.join(sorted(options))}")
        if url is None:
            raise ValueError(
                f"policy '{self.name}' needs --url: the websocket address of an openpi policy server, "
                "e.g. ws://127.0.0.1:8000"
            )
        chosen = resolve_profile(profile) if profile else None  # before connecting: a typo costs no connection
        if chosen is not None and chosen.wire != WIRE:
            raise ValueError(f"profile '{chosen.name}' is for --policy {chosen.wire}, not {self.name}")
        self.url = check_url(url)
        self._link_settings = {
            "api_key": api_key if api_key is not None else os.environ.get(API_KEY_ENV) or None,
            "reply_timeout_s": reply_timeout_s,
            "max_bytes": max_bytes,
        }
        first = WebsocketLink(self.url, **self._link_settings)  # type: ignore[arg-type]
        metadata = as_json(first.connect())
        extensions = metadata.get("extensions") if isinstance(metadata.get("extensions"), list) else []
        if chosen is not None and chosen.name == NATIVE_PROFILE and EPISODE_EXTENSION not in extensions:
            first.close()
            raise ValueError(
                f"profile '{NATIVE_PROFILE}' needs a server that lists the extension {EPISODE_EXTENSION} "
                f"(tlcbench serve); the server at {self.url} lists {extensions or 'none'}"
            )
        native = chosen is None and EPISODE_EXTENSION in extensions
        self.profile: ObservationProfile = chosen or PROFILES[NATIVE_PROFILE if native else DEFAULT_PROFILE]
        self.native = self.profile.name == NATIVE_PROFILE
        self.render_size = self.profile.render_size  # the planner renders at it (or refuses another --image-size)
        if self.native:
            self.cameras = self._served_cameras(metadata, first)
        else:
            self.cameras = tuple(camera for _, camera in self.profile.cameras)
        self.server = ServerInfo(
            wire=WIRE,
            url=self.url,
            profile=self.profile.label(),
            settings=self.profile.to_dict(),
            metadata=metadata,
            metadata_digest=json_digest(metadata),
        )
        served = {"wire": WIRE, "profile": self.server.settings, "metadata_digest": self.server.metadata_digest}
        self.identity = PolicyIdentity(self.name, checkpoint, json_digest(served))
        self._links = LinkPool(
            first, lambda: WebsocketLink(self.url, **self._link_settings), self.server.metadata_digest, "metadata",
            reconnect_delays_s,
        )  # fmt: skip
        self._episode: RemoteEpisode | None = None  # the episode of `reset` / `act`

    def _served_cameras(self, metadata: dict[str, Any], link: WebsocketLink) -> tuple[str, ...]:
        cameras = metadata.get("cameras")
        if not isinstance(cameras, list) or not all(camera in PIXEL_KEYS for camera in cameras):
            link.close()
            raise ReplyError(f"the server at {self.url} names cameras {cameras!r}; LIBERO has {list(PIXEL_KEYS)}")
        return tuple(cameras)

    # -- Policy protocol (one episode; reset and act: RemoteEpisodes) --

    def needs_frame(self, step: int) -> bool:
        """Whether the next `act` asks the server (its chunk is used up, or the served policy reads the images),
        so that observation needs its images. Answered for the observation the rollout is about to take."""
        return self._episode is None or self.episode_needs_frame(self._episode, step)

    # -- Several episodes at once (bench.engine.rollout) --

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> RemoteEpisode:
        """A new episode on a free connection. A connection closed by an earlier fault is opened again (retrying
        for a while: a server may be restarting) and must lead to the same model. With tlcbench's extension the
        server starts the episode from `seed`; openpi's plain wire has no reset and carries no seed."""
        episode = RemoteEpisode(self._links.take())
        t0 = time.perf_counter()
        try:
            self._links.reopen(episode.link)
            if self.native:
                start = {"tlcbench/episode_start": {"seed": seed_to_wire(seed), "task": task_to_wire(task)}}
                reply = episode.link.ask(start)
                episode.requests += 1
                episode.next_frame = self._frame_flag(reply)
        except BaseException:
            self._links.give_back(episode.link)
            raise
        finally:
            episode.wait_s += time.perf_counter() - t0
        return episode

    def end_episode(self, episode: RemoteEpisode) -> None:
        """The episode is over: its connection serves the next one."""
        self._links.give_back(episode.link)

    def episode_needs_frame(self, episode: RemoteEpisode, step: int) -> bool:
        return episode.next_frame if self.native else not episode.queue

    def act_batch(
        self, episodes: Sequence[RemoteEpisode], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        """The next action of each episode: every request sent first, then every reply read.

        A failed request raises (the first failure, when several episodes asked) and keeps every reply and error,
        so a caller that then asks for each episode alone gets each its own action or its own error, with nothing
        sent twice; an episode that failed keeps failing (it is over).
        """
        asking = [i for i, e in enumerate(episodes) if e.reply is None and (self.native or not e.queue)]
        for i in asking:
            self._send(episodes[i], observations[i], instructions[i])
        for i in asking:
            self._receive(episodes[i])
        failed = [e for e in episodes if isinstance(e.reply, BaseException)]
        if failed:
            raise failed[0].reply  # kept on its episode: a retry of that episode alone gets it again, unsent
        return [self._next_action(e) for e in episodes]

    def _send(self, episode: RemoteEpisode, observation: dict[str, Any], instruction: str) -> None:
        episode.sent_at = time.perf_counter()
        try:
            if self.native:
                request = {"tlcbench/step": episode.step, "observation": self._native(observation)}
                request["prompt"] = instruction
            else:
                request = build_request(observation, instruction, self.profile)
            episode.link.send(request)
            episode.reply = _SENT
        except Exception as exc:
            episode.reply = exc
        finally:
            episode.wait_s += time.perf_counter() - episode.sent_at

    def _receive(self, episode: RemoteEpisode) -> None:
        if episode.reply is not _SENT:
            return
        t0 = time.perf_counter()
        try:
            reply = episode.link.receive()
            chunk = parse_actions(reply, self.profile)
            if self.native:
                episode.next_frame = self._frame_flag(reply)
            episode.reply = chunk
        except ReplyError as exc:
            episode.reply = ReplyError(f"the reply of {self.url} cannot be executed: {exc}")
        except Exception as exc:
            episode.reply = exc
        finally:
            episode.wait_s += time.perf_counter() - t0
            episode.requests += 1

    def _next_action(self, episode: RemoteEpisode) -> np.ndarray:
        if episode.reply is not None:
            chunk, episode.reply = episode.reply, None
            episode.queue.extend(chunk[: self.profile.replan_steps])
        action = episode.queue.popleft().copy()
        episode.step += 1
        if self.profile.binarize_gripper:
            action[-1] = 1.0 if action[-1] > 0 else -1.0
        return action

    def _native(self, observation: dict[str, Any]) -> dict[str, Any]:
        """The suite's observation as the extension sends it: the robot state, and the served cameras' images if
        the observation carries them."""
        pixels = observation.get("pixels") or {}
        sent: dict[str, Any] = {"robot_state": observation["robot_state"]}
        wanted = {PIXEL_KEYS[camera] for camera in self.cameras}
        if pixels and wanted <= set(pixels):
            sent["pixels"] = {key: np.ascontiguousarray(pixels[key]) for key in sorted(wanted)}
        return sent

    def _frame_flag(self, reply: Any) -> bool:
        flag = reply.get("tlcbench/needs_frame") if isinstance(reply, dict) else None
        if not isinstance(flag, bool | np.bool_):
            raise ReplyError(f"the server at {self.url} did not say whether the next step needs images")
        return bool(flag)

    def close(self) -> None:
        self._links.close()


_SENT = object()  # a request is out, its reply not read yet
