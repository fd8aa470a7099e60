"""The installed `tlcbench` command run as a user runs it, in a subprocess (shared by the CLI tests)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

TLCBENCH = str(Path(sys.executable).parent / "tlcbench")
ENV = {**os.environ, "MUJOCO_GL": "egl"}
PLUGINS = Path(__file__).parents[1] / "plugins"
ROOT = Path(__file__).parents[2]


def built_environment(script: str, env_dir: str, timeout: float = 900) -> Path:
    """The interpreter of another project's environment (`scripts/<script>` builds `<env_dir>` from the package
    registry once, as `make setup` does, and reuses it offline after)."""
    env = {**os.environ, "UV": str(Path(sys.executable).with_name("uv"))}
    done = subprocess.run([ROOT / "scripts" / script], env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout + done.stderr
    return ROOT / env_dir / "bin" / "python"


def run_tlcbench(
    *args: str, cwd: Path | None = None, env: dict[str, str] | None = None, timeout: float = 600
) -> subprocess.CompletedProcess[str]:
    return subprocess.run([TLCBENCH, *args], cwd=cwd, env=env or ENV, capture_output=True, text=True, timeout=timeout)


def stored_records(out: Path) -> list[dict]:
    """The episode records of a run folder, in the order stored (none if the run wrote nothing)."""
    path = out / "episodes.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def error_line(done: subprocess.CompletedProcess[str]) -> str:
    """The one `error: ...` line a refused command printed (asserting it is one)."""
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, done.stderr
    return errors[0]


@contextlib.contextmanager
def small_filesystem(where: Path, size: int) -> Iterator[Path]:
    """A tmpfs of `size` bytes mounted at `where` (a real full disk: writes past it fail with ENOSPC).

    Mounting needs root (as on the project's machines and CI); elsewhere the test is skipped, and says why.
    """
    where.mkdir(parents=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def install_fault_plugin(site: Path) -> Path:
    """pip-install tests/plugins/fault_plugin into the folder `site`: put it on PYTHONPATH to use its policies.

    An entry point rather than a test-local class: spawned workers and Ray actors find policies by name only.
    """
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target"]
    subprocess.run([*pip, str(site), str(PLUGINS / "fault_plugin")], check=True, capture_output=True)
    return site
