"""One websocket to a vla-eval model server: the HELLO exchange, then one observation -> one action.

The client speaks first (HELLO with its protocol version); the server answers with its own HELLO (its class name,
`observation_params`, action and observation specs). Per episode the client sends `episode_start`, then one
`observation` per env step and waits for the `action` (or `error`) that echoes its seq, and `episode_end` at the
end. The server answers nothing to `episode_start` and `episode_end` (an `episode_start` it fails on comes back
as an `error` in place of the next action)::

    link = VlaEvalLink("ws://127.0.0.1:8000")
    hello = link.connect()                       # ServerUnreachableError, WrongWireError: one line each
    link.send(MessageType.EPISODE_START, {"task": {...}})
    action = link.ask({"images": {...}, "task_description": "..."})   # ServerError, ReplyError, RemotePolicyError

An `error` message is the model's own fault (an error record, not run again); vla-eval keeps the connection open
after one, so the link stays usable. A timeout or a dropped connection is the infrastructure's
(`RemotePolicyError`, a PolicyUnavailableError: the harness runs the episode again); the link is closed, since a
late reply can't be told from the next one. vla-eval's protocol has no authentication: no key is sent.
`apply_observation_params` narrows a profile to what the server's HELLO asks to be sent.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any
from urllib.parse import urlsplit

from tlcbench.policies.remote.connection import (
    DEFAULT_OPEN_TIMEOUT_S,
    DEFAULT_REPLY_TIMEOUT_S,
    RemotePolicyError,
    ServerError,
    ServerUnreachableError,
    check_url,
    is_loopback,
    receive_frame,
)
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES, WireError
from tlcbench.policies.remote.profiles import ObservationProfile, ReplyError
from tlcbench.policies.remote.vlaeval_wire import (
    PROTOCOL_VERSION,
    Message,
    MessageType,
    NotAnEnvelopeError,
    decode_message,
    encode_message,
)

__all__ = ["CLIENT_NAME", "VlaEvalLink", "WrongWireError", "apply_observation_params", "speaks_vlaeval"]

CLIENT_NAME = "tlcbench"


class WrongWireError(ValueError):
    """The server at the URL speaks another wire (openpi's) or another version of vla-eval's protocol."""


WRIST = "robot0_eye_in_hand"
# HELLO observation_params a tlcbench run cannot honour (the controller's mode, a history of frames): refused.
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


def speaks_vlaeval(url: str, timeout_s: float = 2.0) -> bool:
    """Whether the server at `url` (its host and port, nothing else) answers `GET /health` as vla-eval's model
    servers do (200, JSON {"status": "ok"}); openpi's answers `/healthz` only. For a one-line hint, never a check."""
    import http.client
    import json

    parts = urlsplit(url)
    kind = http.client.HTTPSConnection if parts.scheme == "wss" else http.client.HTTPConnection
    try:
        connection = kind(parts.hostname or "", parts.port, timeout=timeout_s)
        try:
            connection.request("GET", "/health")
            response = connection.getresponse()
            body = response.read(256)
        finally:
            connection.close()
        return response.status == 200 and json.loads(body) == {"status": "ok"}
    except (OSError, ValueError, http.client.HTTPException):
        return False


def _client_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("tlcbench")
    except metadata.PackageNotFoundError:
        return "unknown"


class VlaEvalLink:
    """A lock-step websocket connection to one vla-eval model server."""

    def __init__(
        self,
        url: str,
        *,
        open_timeout_s: float = DEFAULT_OPEN_TIMEOUT_S,
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
        max_bytes: int = DEFAULT_MAX_BYTES,
        image_format: str = "raw",
    ) -> None:
        self.url = check_url(url)
        self.open_timeout_s = open_timeout_s
        self.reply_timeout_s = reply_timeout_s
        self.max_bytes = max_bytes
        self.image_format = image_format
        self._connection: Any = None
        self._seq = 0

    @property
    def is_open(self) -> bool:
        return self._connection is not None

    def connect(self) -> dict[str, Any]:
        """Open the websocket, send our HELLO and return the payload of the server's."""
        from websockets.exceptions import InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        self.close()
        try:
            self._connection = connect(
                self.url,
                compression=None,  # as vla-eval: deflate would only cost time
                open_timeout=self.open_timeout_s,
                max_size=self.max_bytes,
                ping_interval=None,  # as vla-eval: a server warming up a model answers no ping; our timeout decides
                proxy=None if is_loopback(urlsplit(self.url).hostname or "") else True,
                legacy=True,  # one connection that our faults close, never websockets' own reconnecting one
            )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise ServerUnreachableError(
                f"no policy server answers at {self.url} ({type(exc).__name__}: {exc})"
            ) from None
        hello = {"harness_version": f"{CLIENT_NAME} {_client_version()}", "protocol_version": PROTOCOL_VERSION}
        seq = self.send(MessageType.HELLO, hello | {"client": CLIENT_NAME})
        reply = self._receive("its hello", self.open_timeout_s, hello=True)
        if reply.type != MessageType.HELLO or reply.seq != seq:
            self.close()
            raise WrongWireError(f"the server at {self.url} answered our hello with {reply.type.value} #{reply.seq}")
        version = reply.payload.get("protocol_version")
        if version != PROTOCOL_VERSION:
            self.close()
            raise WrongWireError(
                f"the server at {self.url} speaks vla-eval's protocol version {version!r}; tlcbench speaks "
                f"{PROTOCOL_VERSION}"
            )
        return reply.payload

    def send(self, msg_type: MessageType, payload: dict[str, Any]) -> int:
        """Send one message; its seq."""
        if self._connection is None:
            raise RemotePolicyError(f"the connection to {self.url} is closed")
        from websockets.exceptions import ConnectionClosed

        self._seq += 1
        frame = encode_message(msg_type, payload, self._seq, image_format=self.image_format)
        try:
            self._connection.send(frame)
        except ConnectionClosed as exc:
            self.close()
            raise RemotePolicyError(f"the server at {self.url} closed the connection ({exc})") from None
        return self._seq

    def ask(self, observation: dict[str, Any]) -> dict[str, Any]:
        """Send one observation and wait for its action's payload (at most `reply_timeout_s`)."""
        return self.receive_action(self.send(MessageType.OBSERVATION, observation))

    def receive_action(self, seq: int) -> dict[str, Any]:
        """The payload of the action answering observation `seq` (several links may send first, so that a
        server that batches across sessions gets them together)."""
        if self._connection is None:
            raise RemotePolicyError(f"the connection to {self.url} is closed")
        reply = self._receive("an action", self.reply_timeout_s)
        if reply.type == MessageType.ERROR:
            # vla-eval's server: {"error": "observation_failed: ValueError: ..."}; it keeps the connection open.
            detail = reply.payload.get("error", reply.payload)
            raise ServerError(f"the server at {self.url} failed: {detail}")
        if reply.type != MessageType.ACTION or reply.seq != seq:
            self.close()  # out of step: what comes next could answer anything
            raise ReplyError(
                f"the server at {self.url} answered observation #{seq} with {reply.type.value} #{reply.seq}"
            )
        return reply.payload

    def _receive(self, what: str, timeout: float, hello: bool = False) -> Message:
        frame = receive_frame(self, self._connection, what, timeout)
        try:
            if isinstance(frame, str):
                raise WireError("a text frame, not a binary one")
            return decode_message(frame, self.max_bytes)
        except NotAnEnvelopeError as exc:
            self.close()
            if hello:  # openpi's server sends its metadata map unasked, with no envelope
                raise WrongWireError(
                    f"the server at {self.url} speaks openpi's wire, not vla-eval's (it sent {exc}): "
                    "use --policy openpi"
                ) from None
            raise ReplyError(f"{what} of {self.url} is not vla-eval's protocol: {exc}") from None
        except WireError as exc:
            self.close()
            raise ReplyError(f"{what} of {self.url} is not vla-eval's protocol: {exc}") from None

    def close(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            with contextlib.suppress(Exception):  # a broken connection has nothing left to release
                connection.close()
