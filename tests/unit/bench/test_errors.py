"""What a user sees when something goes wrong: a TlcbenchError is one line on stderr and its class's exit code,
mapped in one place (bench/cli/__init__.py); any other exception is a bug, and ends in a traceback, not exit 2."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.bench.core.errors import EXIT_USAGE, TlcbenchError, Unavailable, UnknownNameError, UsageError
from tlcbench.bench.engine.registry import POLICIES
from tlcbench.bench.engine.store import FolderBusyError, SpecMismatchError, StorageFullError
from tlcbench.policies.base import PolicyUnavailableError, UnsupportedTaskError
from tlcbench.policies.lerobot_checkpoint import CheckpointError

NAME = "test_buggy_constructor"


@pytest.fixture
def buggy_policy() -> Iterator[str]:
    """A registered policy whose constructor has a bug (a KeyError, as a typo in a config lookup raises)."""

    @POLICIES.register(NAME)
    class Buggy:
        def __init__(self, checkpoint: str | None = None, **options: Any) -> None:
            raise KeyError("n_action_stepz")

    try:
        yield NAME
    finally:
        POLICIES._loaded.pop(NAME, None)


def _run(*args: str) -> Any:
    return CliRunner().invoke(app, ["run", *args])


def test_a_bug_in_a_policy_constructor_is_a_traceback_not_a_usage_error(buggy_policy: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = _run("--policy", buggy_policy, "--suite", "libero_object", "--tasks", "0", "--episodes", "1",
                  "--out", str(out))  # fmt: skip
    assert isinstance(result.exception, KeyError), result.output
    assert result.exit_code not in (0, EXIT_USAGE) and "error:" not in result.stderr
    assert not out.exists()


def test_bad_input_is_one_line_with_exit_code_2_naming_the_valid_choices(tmp_path: Path) -> None:
    result = _run("--policy", "zer", "--suite", "libero_object", "--out", str(tmp_path / "run"))
    assert result.exit_code == EXIT_USAGE, result.output
    assert result.stderr.splitlines() == ["error: unknown policy 'zer'; did you mean 'zero'? valid: " + ", ".join(
        UnknownNameError("policy", "zer", POLICIES.names()).valid)]  # fmt: skip
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "error",
    [UsageError, UnknownNameError, Unavailable, SpecMismatchError, FolderBusyError, StorageFullError,
     UnsupportedTaskError, PolicyUnavailableError, CheckpointError],
)  # fmt: skip
def test_the_errors_a_user_is_told_about_are_tlcbench_errors_and_keep_their_builtin_bases(error: type) -> None:
    assert issubclass(error, TlcbenchError)
    # `except ValueError` (or LookupError, OSError, RuntimeError) around them still catches what it caught before.
    bases = {UnknownNameError: LookupError, StorageFullError: OSError, FolderBusyError: RuntimeError,
             PolicyUnavailableError: RuntimeError, UsageError: ValueError}  # fmt: skip
    assert issubclass(error, bases.get(error, Exception))
