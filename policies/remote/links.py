"""The connections of one remote policy: one per episode in progress, reused by the next, reopened after a fault.

Both wires' policies (`openpi_policy`, `vlaeval_policy`) hold their links so: `--envs-per-worker K` keeps K
episodes on K connections, so a server that batches across connections gets them together; a link closed by a
fault is opened again at the next episode, waiting out a server that restarts, and must lead to the same model::

    pool = LinkPool(first, make_link, digest, "metadata", delays)
    link = pool.take()          # an idle link, or a new one
    pool.reopen(link)           # if it is closed: retry with `delays`, then the greeting's digest is checked
    pool.give_back(link)        # its episode is over
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from tlcbench.policies.base import TaskInfo, as_json, json_digest
from tlcbench.policies.remote.connection import ServerUnreachableError

__all__ = ["RECONNECT_DELAYS_S", "Link", "LinkPool", "RemoteEpisodes", "ServedModelChangedError"]

# Waits between tries to reach a server again after a fault (about 15 s in all: a restarting server comes back).
RECONNECT_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 8.0)


class ServedModelChangedError(RuntimeError):
    """The server came back with another greeting: another model is behind the URL, this run's keys don't fit it."""


class Link(Protocol):
    url: str

    @property
    def is_open(self) -> bool: ...

    def connect(self) -> Any:
        """Open the connection; the server's greeting (openpi's metadata, vla-eval's HELLO)."""

    def close(self) -> None: ...


class LinkPool:
    """Every link a remote policy opened, and which of them no episode holds (see the module docstring)."""

    def __init__(
        self, first: Link, make: Callable[[], Link], digest: str, greeting: str, delays_s: Sequence[float]
    ) -> None:
        self._make = make
        self.digest = digest  # of the greeting the run's identity was made from
        self.greeting = greeting  # what the wire calls it, for the message
        self.delays_s = tuple(delays_s)
        self._links: list[Link] = [first]
        self._idle: list[Link] = [first]

    def take(self) -> Any:
        """An idle link (closed, maybe), or a new one (not yet opened)."""
        if self._idle:
            return self._idle.pop()
        link = self._make()
        self._links.append(link)
        return link

    def give_back(self, link: Link) -> None:
        if link not in self._idle:
            self._idle.append(link)

    def reopen(self, link: Link) -> None:
        """Open a closed `link`, waiting out a server that restarts (`delays_s` between tries); the server's
        greeting must be the one the run began with (ServedModelChangedError otherwise)."""
        if link.is_open:
            return
        greeting = None
        for delay in self.delays_s:
            try:
                greeting = link.connect()
                break
            except ServerUnreachableError:
                time.sleep(delay)
        if greeting is None:
            greeting = link.connect()  # the last try's failure is the episode's (infrastructure) error
        digest = json_digest(as_json(greeting))
        if digest != self.digest:
            link.close()
            raise ServedModelChangedError(
                f"the server at {link.url} sent a different {self.greeting} on reconnecting (digest {digest}, "
                f"this run's {self.digest}): another model is behind it"
            )

    def close(self) -> None:
        for link in self._links:
            link.close()


class RemoteEpisodes:
    """What both wires' policies share: one episode at a time (`reset`, `act`) through their several-at-once
    methods (`begin_episode`, `end_episode`, `act_batch`, each episode with `wait_s` and `requests`)."""

    _episode: Any = None  # the episode of `reset` / `act`

    def check_task(self, task: TaskInfo) -> None:
        """Every task is accepted: the model pursues whatever its prompt says."""

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        """A new episode (see `begin_episode`); the last one ends first."""
        if self._episode is not None:
            self.end_episode(self._episode)  # type: ignore[attr-defined]
            self._episode = None
        self._episode = self.begin_episode(seed, task)  # type: ignore[attr-defined]

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        if self._episode is None:
            raise RuntimeError("act() before reset()")
        return self.act_batch([self._episode], [observation], [instruction])[0]  # type: ignore[attr-defined]

    def server_time(self, episode: Any = None) -> tuple[float, int]:
        """(seconds spent waiting on the server, requests sent) of `episode` (default: the episode of `reset`)."""
        episode = episode or self._episode
        return (episode.wait_s, episode.requests) if episode is not None else (0.0, 0)
