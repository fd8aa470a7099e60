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
the server, i.e. once per executed chunk.

Faults: the server's traceback or a reply that can't be executed ends the episode as an error record that stays
(the model's own fault); a broken link or a server that is gone is an infrastructure error, so the harness runs
the episode again (`--retries`), and its reset reconnects, waiting about 15 s for a server that restarts.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import deque
from typing import Any, ClassVar

import numpy as np

from tlcbench.policies.base import PolicyIdentity, ServerInfo, TaskInfo, json_digest
from tlcbench.policies.remote.connection import (
    DEFAULT_REPLY_TIMEOUT_S,
    ServerUnreachableError,
    WebsocketLink,
    check_url,
)
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES
from tlcbench.policies.remote.profiles import (
    DEFAULT_PROFILE,
    ObservationProfile,
    ReplyError,
    build_request,
    parse_actions,
    resolve_profile,
)

__all__ = ["API_KEY_ENV", "OpenPIPolicy", "ServedModelChangedError"]

API_KEY_ENV = "TLCBENCH_POLICY_API_KEY"
WIRE = "openpi"
# Waits between tries to reach a server again after a fault (about 15 s in all: a restarting server comes back).
RECONNECT_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 8.0)


class ServedModelChangedError(RuntimeError):
    """The server came back with other metadata: another model is behind the URL, this run's keys don't fit it."""


def _jsonable(value: Any) -> Any:
    """Metadata as JSON (numpy arrays as lists, bytes as their digest), so records and digests can hold it."""
    if isinstance(value, dict):
        return {str(k.decode() if isinstance(k, bytes) else k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, bytes):
        return f"<{len(value)} bytes, sha256 {hashlib.sha256(value).hexdigest()[:16]}>"
    return value


class OpenPIPolicy:
    """A model behind an openpi websocket policy server (--url ws://HOST:PORT), observations as its --profile."""

    name: ClassVar[str] = "openpi"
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
        self.profile: ObservationProfile = resolve_profile(profile or DEFAULT_PROFILE)  # before connecting
        self.url = check_url(url)
        self.cameras = tuple(camera for _, camera in self.profile.cameras)
        self._link = WebsocketLink(
            self.url,
            api_key=api_key if api_key is not None else os.environ.get(API_KEY_ENV) or None,
            reply_timeout_s=reply_timeout_s,
            max_bytes=max_bytes,
        )
        metadata = _jsonable(self._link.connect())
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
        self._reconnect_delays_s = reconnect_delays_s
        self._queue: deque[np.ndarray] = deque()
        self._wait_s = 0.0
        self._requests = 0

    # -- Policy protocol --

    def check_task(self, task: TaskInfo) -> None:
        """Every task is accepted: the model pursues whatever the prompt says."""

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        """A new episode: the chunk left over is dropped; a link closed by an earlier fault is opened again
        (retrying for a while: a server may be restarting), and must lead to the same model.

        openpi's wire has no reset message and the seed cannot travel: a server that samples draws its own noise.
        """
        self._queue.clear()
        self._wait_s, self._requests = 0.0, 0
        if not self._link.is_open:
            t0 = time.perf_counter()
            try:
                metadata = _jsonable(self._reconnect())
            finally:
                self._wait_s += time.perf_counter() - t0
            if json_digest(metadata) != self.server.metadata_digest:
                self._link.close()
                raise ServedModelChangedError(
                    f"the server at {self.url} now sends other metadata (digest {json_digest(metadata)}, this run's "
                    f"{self.server.metadata_digest}): another model is behind it"
                )

    def _reconnect(self) -> dict[str, Any]:
        """Open the link again, waiting out a server that restarts (`reconnect_delays_s` between tries)."""
        for delay in self._reconnect_delays_s:
            try:
                return self._link.connect()
            except ServerUnreachableError:
                time.sleep(delay)
        return self._link.connect()  # the last try's failure is the episode's (infrastructure) error

    def needs_frame(self, step: int) -> bool:
        """Whether the next `act` asks the server (its chunk is used up), so that observation needs its images.

        Answered for the observation the rollout is about to take (`step` = the steps done so far), as it asks.
        """
        return not self._queue

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        if not self._queue:
            request = build_request(observation, instruction, self.profile)
            t0 = time.perf_counter()
            try:
                reply = self._link.ask(request)
            finally:
                self._wait_s += time.perf_counter() - t0
                self._requests += 1
            try:
                chunk = parse_actions(reply, self.profile)
            except ReplyError as exc:
                raise ReplyError(f"the reply of {self.url} cannot be executed: {exc}") from None
            self._queue.extend(chunk[: self.profile.replan_steps])
        action = self._queue.popleft().copy()
        if self.profile.binarize_gripper:
            action[-1] = 1.0 if action[-1] > 0 else -1.0
        return action

    def close(self) -> None:
        self._link.close()

    # -- What the records say of the server --

    def server_time(self) -> tuple[float, int]:
        """(seconds spent waiting on the server, requests sent) since the last reset."""
        return self._wait_s, self._requests
