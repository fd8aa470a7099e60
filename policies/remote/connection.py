"""One websocket to an openpi policy server, strictly lock-step: one request frame, one reply frame.

openpi's wire has no request ids, no reset message and no episode boundaries: the server sends its metadata once
on connect, then answers each binary frame with one binary frame, or with a text frame holding its traceback
(and closes with code 1011). So a link that missed a reply (a timeout, a dropped connection) can never be trusted
again: it is closed, and the next episode opens a new one (`reconnect`)::

    link = WebsocketLink("ws://127.0.0.1:8000")
    metadata = link.connect()          # ServerUnreachableError (a ConnectionError) if nothing answers there
    reply = link.ask({"prompt": "..."})  # ServerError, ReplyError or RemotePolicyError: one line each

The server's traceback and a reply that can't be executed are the model's faults (the episode's error record is
final); a broken link or a server that is gone is the infrastructure's (`PolicyUnavailableError`: the harness runs
the episode again, `--retries`).

An API key, when given, travels as openpi's client sends it (header `Authorization: Api-Key <key>`); it is never
part of the URL, an identity or a record.
"""

from __future__ import annotations

import contextlib
import ipaddress
from typing import Any
from urllib.parse import urlsplit

from tlcbench.policies.base import PolicyUnavailableError
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES, WireError, decode, encode
from tlcbench.policies.remote.profiles import ReplyError

__all__ = [
    "DEFAULT_OPEN_TIMEOUT_S",
    "DEFAULT_REPLY_TIMEOUT_S",
    "RemotePolicyError",
    "ServerError",
    "ServerUnreachableError",
    "WebsocketLink",
    "check_url",
    "is_loopback",
    "receive_frame",
]

DEFAULT_OPEN_TIMEOUT_S = 10.0
MESSAGE_TOO_BIG = 1009  # the websocket close code for a frame over `max_size`
# A first call may compile the model on the server (JAX: a minute or more); a reply later than this is a fault.
DEFAULT_REPLY_TIMEOUT_S = 300.0


class RemotePolicyError(PolicyUnavailableError):
    """The link failed during an episode (closed, no reply in time): an infrastructure error, run again."""


class ServerError(RuntimeError):
    """The server answered with its traceback (openpi sends it as a text frame, then closes): the model's own
    fault, an error record that is not run again."""


class ServerUnreachableError(PolicyUnavailableError, ConnectionError):
    """No policy server answered at the URL (refused, timed out, or not a websocket endpoint)."""


def check_url(url: str) -> str:
    """`url` if it is a ws:// or wss:// address without credentials; ValueError saying what to give otherwise."""
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise ValueError(f"--url takes a websocket address such as ws://127.0.0.1:8000, got '{url}'")
    if parts.username or parts.password or parts.query or parts.fragment:
        # The command line lands in the run's manifest: a secret there would be written to disk (and is not
        # echoed back here either).
        shown = f"{parts.scheme}://{parts.hostname}{f':{parts.port}' if parts.port else ''}{parts.path}"
        raise ValueError(
            f"--url must not carry credentials, a query or a fragment (got {shown} with them); "
            "give an API key in $TLCBENCH_POLICY_API_KEY"
        )
    try:
        parts.port  # noqa: B018 - urlsplit parses the port lazily and raises on a bad one
    except ValueError as exc:
        raise ValueError(f"--url has a bad port: '{url}' ({exc})") from None
    return url


def is_loopback(host: str) -> bool:
    """Whether `host` is this machine (no proxy is asked for it)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "(empty)"


def receive_frame(link: Any, connection: Any, what: str, timeout: float) -> str | bytes:
    """The next frame of `link`'s websocket `connection` within `timeout` seconds. Without one the link is done
    (`link.close()`: a late reply would be taken for the next request's): RemotePolicyError, or ReplyError when
    our side closed it for a frame over `link.max_bytes`."""
    from websockets.exceptions import ConnectionClosed

    try:
        frame: str | bytes = connection.recv(timeout=timeout)
    except TimeoutError:
        link.close()
        raise RemotePolicyError(f"no reply from {link.url} within {timeout:g} s (waiting for {what})") from None
    except ConnectionClosed as exc:
        link.close()
        if exc.sent is not None and exc.sent.code == MESSAGE_TOO_BIG:  # we closed it: the reply is too large
            raise ReplyError(f"{what} of {link.url} is over the limit of {link.max_bytes:,} bytes") from None
        raise RemotePolicyError(f"the server at {link.url} closed the connection ({exc})") from None
    return frame


class WebsocketLink:
    """A lock-step websocket connection to one openpi policy server."""

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        open_timeout_s: float = DEFAULT_OPEN_TIMEOUT_S,
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        self.url = check_url(url)
        self._api_key = api_key
        self.open_timeout_s = open_timeout_s
        self.reply_timeout_s = reply_timeout_s
        self.max_bytes = max_bytes
        self._connection: Any = None

    @property
    def is_open(self) -> bool:
        return self._connection is not None

    def connect(self) -> dict[str, Any]:
        """Open the websocket and read the server's metadata (its first frame)."""
        from websockets.exceptions import InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        self.close()
        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        host = urlsplit(self.url).hostname or ""
        try:
            self._connection = connect(
                self.url,
                compression=None,  # as openpi: images are sent raw, deflate would only cost time
                additional_headers=headers,
                open_timeout=self.open_timeout_s,
                max_size=self.max_bytes,
                # openpi's server runs inference inside its event loop, so it answers no ping meanwhile: our own
                # reply timeout decides when a server is gone, not the keepalive.
                ping_interval=None,
                proxy=None if is_loopback(host) else True,
                legacy=True,  # a connection held across calls (closed by `close`), not one `with` block
            )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise ServerUnreachableError(
                f"no policy server answers at {self.url} ({type(exc).__name__}: {exc})"
            ) from None
        try:
            metadata = self._receive("its metadata", self.open_timeout_s)
        except RemotePolicyError:
            from tlcbench.policies.remote.vlaeval_link import WrongWireError, speaks_vlaeval

            if speaks_vlaeval(self.url):  # it waits for its client's hello: vla-eval's protocol, not openpi's wire
                raise WrongWireError(
                    f"the server at {self.url} sent no metadata and answers GET /health as vla-eval's model servers "
                    "do: it speaks vla-eval's protocol, use --policy vla_eval"
                ) from None
            raise
        if not isinstance(metadata, dict):
            self.close()
            raise ReplyError(f"the server at {self.url} sent {type(metadata).__name__} metadata, not a map")
        return metadata

    def ask(self, message: Any) -> Any:
        """Send one request and wait for its reply (at most `reply_timeout_s`)."""
        self.send(message)
        return self.receive()

    def send(self, message: Any) -> None:
        """Send one request (`receive` takes its reply: several links may send first, so a server batches them)."""
        if self._connection is None:
            raise RemotePolicyError(f"the connection to {self.url} is closed")
        from websockets.exceptions import ConnectionClosed

        payload = encode(message)
        try:
            self._connection.send(payload)
        except ConnectionClosed as exc:
            self.close()
            raise RemotePolicyError(f"the server at {self.url} closed the connection ({exc})") from None

    def receive(self) -> Any:
        """The reply to the request sent (at most `reply_timeout_s`)."""
        if self._connection is None:
            raise RemotePolicyError(f"the connection to {self.url} is closed")
        return self._receive("a reply", self.reply_timeout_s)

    def _receive(self, what: str, timeout: float) -> Any:
        frame = receive_frame(self, self._connection, what, timeout)
        if isinstance(frame, str):
            # openpi's server: its traceback as text, then close code 1011.
            self.close()
            raise ServerError(f"the server at {self.url} failed: {_last_line(frame)}")
        try:
            return decode(frame, self.max_bytes)
        except WireError as exc:
            raise ReplyError(f"{what} of {self.url} is not openpi's wire: {exc}") from None

    def close(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            with contextlib.suppress(Exception):  # a broken connection has nothing left to release
                connection.close()
