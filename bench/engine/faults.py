"""Faults: which error records are worth running again, and an executor wrapper that retries them.

An episode's record has status "error" when it could not run to an outcome. Two kinds are told apart:

- infrastructure errors: the worker process or Ray actor died (segfault, OOM kill), the episode ran over
  `--episode-timeout`, the env raised (building it, reset, step, a simulator instability), memory ran out (a
  MemoryError or a CUDA out-of-memory error, in the policy too: `out of memory: `). They say nothing certain
  about the policy, so the episode is run again, at most `retries` times.
- policy errors: the policy raised, or returned a NaN/inf action. Every episode reseeds the policy from its
  spec, so running it again reproduces the same fault: it is recorded once and never retried.

Which kind an error is gets decided once, where the episode ended (`error_kind`), and stored in its record
(`error_kind`; the message keeps a readable prefix: `policy: `, `timeout: `, `out of memory: `).

A task failure (status "ok", success False) is an outcome, never an error, and never retried::

    executor = RetryingExecutor(ProcessPoolExecutor(setup, workers=2), retries=1)
    for record in executor.run(episodes): ...  # record["retries"]: how often that episode was run again
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator, Iterable, Iterator
from typing import TYPE_CHECKING, Any

from tlcbench.bench.core.record import ErrorKind, error_kind_of
from tlcbench.policies.base import PolicyUnavailableError

if TYPE_CHECKING:
    from tlcbench.bench.engine.executors import Executor
from tlcbench.bench.engine.episodes import EpisodeSpec

__all__ = [
    "OUT_OF_MEMORY_PREFIX",
    "POLICY_ERROR_PREFIX",
    "TIMEOUT_PREFIX",
    "EpisodeQueue",
    "NonFiniteActionError",
    "RetryingExecutor",
    "describe",
    "error_kind",
    "error_message",
    "is_infrastructure_error",
    "is_out_of_memory",
    "timeout_message",
]

POLICY_ERROR_PREFIX = "policy: "
TIMEOUT_PREFIX = "timeout: "
OUT_OF_MEMORY_PREFIX = "out of memory: "


def is_out_of_memory(exc: BaseException) -> bool:
    """An allocation that failed: Python's and numpy's MemoryError, torch's (CUDA) OutOfMemoryError."""
    return isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError"


class NonFiniteActionError(ValueError):
    """The policy returned NaN or inf: stepping the simulator with it would corrupt the episode."""


def error_kind(exc: BaseException, *, by_policy: bool) -> ErrorKind:
    """The kind of the error `exc` ended an episode with; `by_policy`: a call of the policy raised it.

    Memory is the machine's limit as much as the policy's, and a policy that cannot be reached (its server, its
    link) is not at fault: both infrastructure. A non-finite action is the policy's wherever it is noticed.
    """
    if is_out_of_memory(exc):
        return "oom"
    if isinstance(exc, NonFiniteActionError):
        return "policy"
    if by_policy and not isinstance(exc, PolicyUnavailableError):
        return "policy"
    return "infra"


def error_message(exc: BaseException | str, kind: ErrorKind) -> str:
    """The record's `error`: the exception named, after the prefix that says its kind to a reader."""
    text = exc if isinstance(exc, str) else str(exc) if isinstance(exc, NonFiniteActionError) else describe(exc)
    prefix = {"policy": POLICY_ERROR_PREFIX, "oom": OUT_OF_MEMORY_PREFIX, "timeout": TIMEOUT_PREFIX}.get(kind, "")
    return text if text.startswith(prefix) else prefix + text


def describe(exc: BaseException) -> str:
    """An exception as records name it: `Type: message`."""
    return f"{type(exc).__name__}: {exc}"


def timeout_message(seconds: float) -> str:
    return f"{TIMEOUT_PREFIX}the episode ran over --episode-timeout {seconds:g} s"


def is_infrastructure_error(record: dict[str, Any]) -> bool:
    """An error record whose cause was not the policy (see the module doc)."""
    kind = error_kind_of(record)
    return kind is not None and kind != "policy"


class EpisodeQueue:
    """The episodes to run, refillable while an executor consumes it: episodes put back are handed out first.

    Executors ask with `next()` again after an exhausted answer (they never cache StopIteration), so an episode
    put back while the executor waits at a `yield` is run before it finishes.
    """

    def __init__(self, episodes: Iterable[EpisodeSpec]) -> None:
        self._pending = iter(episodes)
        self._first: deque[EpisodeSpec] = deque()
        self.handed_out: dict[str, EpisodeSpec] = {}

    def __iter__(self) -> EpisodeQueue:
        return self

    def __next__(self) -> EpisodeSpec:
        spec = self._first.popleft() if self._first else next(self._pending)
        self.handed_out[spec.key] = spec
        return spec

    def put_back(self, spec: EpisodeSpec) -> None:
        self._first.append(spec)


class RetryingExecutor:
    """Wraps an executor: an infrastructure error is run again up to `retries` times before it is yielded."""

    def __init__(self, inner: Executor, retries: int = 1) -> None:
        if retries < 0:
            raise ValueError(f"retries must be non-negative, got {retries}")
        self.inner = inner
        self.retries = retries
        self._draining = False

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]:
        queue = EpisodeQueue(episodes)
        attempts: dict[str, int] = {}
        records = self.inner.run(queue)
        try:
            for record in records:
                key = record["key"]
                done = attempts.get(key, 0)
                retry = done < self.retries and not self._draining
                if is_infrastructure_error(record) and retry and key in queue.handed_out:
                    attempts[key] = done + 1
                    queue.put_back(queue.handed_out[key])  # the failed attempt is never stored
                    continue
                record["retries"] = done
                yield record
        finally:
            if isinstance(records, Generator):  # ends its pool now
                records.close()

    def request_stop(self) -> None:
        self.inner.request_stop()

    def request_drain(self) -> None:
        """Start no more episodes, retries included (an error then is stored or dropped by the driver)."""
        self._draining = True
        self.inner.request_drain()

    def close(self) -> None:
        self.inner.close()
