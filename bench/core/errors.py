"""The error tree: every error tlcbench reports to a user is a `TlcbenchError`, and carries its exit code.

The CLI catches `TlcbenchError` in one place (`bench/cli/app.py`) and prints `report()` on stderr; anything else
that reaches it is a bug and ends in a traceback::

    raise UsageError("--episodes must be in 1..50, got 0")    # error: --episodes ... (exit 2, nothing written)

Errors that end an episode (the simulator's, the policy's, a server's) become error records instead
(`record.ErrorKind` says which kind); they reach the CLI only when they happen before the first episode.
"""

from __future__ import annotations

import difflib

__all__ = [
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_STORAGE_FULL",
    "EXIT_TERMINATED",
    "EXIT_TOO_MANY_ERRORS",
    "EXIT_USAGE",
    "CheckFailed",
    "PluginLoadError",
    "RunStopped",
    "TlcbenchError",
    "Unavailable",
    "UnknownNameError",
    "UsageError",
    "closest_first",
]

EXIT_FAILED = 1  # a check or a stage did not pass
EXIT_USAGE = 2  # bad input: nothing was written
EXIT_TOO_MANY_ERRORS = 3  # a run stopped at --max-errors (resumable)
EXIT_STORAGE_FULL = 4  # a run stopped on a full disk (resumable)
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT)
EXIT_TERMINATED = 143  # SIGTERM (128 + SIGTERM)


class TlcbenchError(Exception):
    """The root: an error a user is told about in one line, and the exit code of the command it ends."""

    exit_code = EXIT_FAILED

    def report(self) -> str:
        """What the CLI prints on stderr."""
        return f"error: {self}"


class UsageError(TlcbenchError, ValueError):
    """Bad input (an unknown name, a malformed option, a folder that is not this run's): nothing was written."""

    exit_code = EXIT_USAGE


class Unavailable(TlcbenchError, RuntimeError):
    """Something the command needs is not there (a policy's server, a checkpoint's files): nothing was written."""

    exit_code = EXIT_USAGE


class CheckFailed(TlcbenchError):
    """A check or a stage ran and did not pass (`tlcbench check`, a stage of `tlcbench reproduce`); what failed was
    printed already."""

    def report(self) -> str:
        return str(self)


class RunStopped(TlcbenchError):
    """A run stopped before its end (signal, --max-errors, full disk): finished episodes are kept, the message says
    how to resume."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code

    def report(self) -> str:
        return str(self)


def closest_first(name: str, valid: list[str]) -> list[str]:
    """Valid names ordered by similarity to `name` (closest first), then alphabetically."""
    close = difflib.get_close_matches(name, valid, n=len(valid), cutoff=0.0)
    return close + sorted(set(valid) - set(close))


class UnknownNameError(UsageError, LookupError):
    """A lookup miss; the message lists the valid names, closest first."""

    def __init__(self, kind: str, name: str, valid: list[str]) -> None:
        ordered = closest_first(name, valid)
        hint = f"; did you mean '{ordered[0]}'?" if ordered and difflib.get_close_matches(name, valid, 1) else ""
        super().__init__(f"unknown {kind} '{name}'{hint} valid: {', '.join(ordered)}")
        self.kind, self.name, self.valid = kind, name, ordered


class PluginLoadError(Unavailable, ImportError):
    """An entry point that is declared but fails to import."""
