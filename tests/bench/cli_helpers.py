"""The installed `tlcbench` command run as a user runs it, in a subprocess (shared by the CLI tests)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TLCBENCH = str(Path(sys.executable).parent / "tlcbench")
ENV = {**os.environ, "MUJOCO_GL": "egl"}


def run_tlcbench(
    *args: str, cwd: Path | None = None, env: dict[str, str] | None = None, timeout: float = 600
) -> subprocess.CompletedProcess[str]:
    return subprocess.run([TLCBENCH, *args], cwd=cwd, env=env or ENV, capture_output=True, text=True, timeout=timeout)
