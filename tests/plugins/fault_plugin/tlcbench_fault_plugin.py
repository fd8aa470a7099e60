"""Policies that fail on purpose, as entry points: a spawned worker or a Ray actor finds them by name.

All act like the random policy until their fault. `fault_segv_once` segfaults only while the file named by
`TLCBENCH_FAULT_MARKER` does not exist yet (it creates it first), so a retried episode succeeds; so do the
`_once` memory policies below. `fault_kill_once` likewise with `TLCBENCH_FAULT_KILL_MARKER`, mid-episode and also in
lockstep; `fault_pause` pauses only in a process that inherited `TLCBENCH_FAULT_PAUSE` (a Ray node started with
it), so the test can remove that node meanwhile. `fault_oom` moves its process into the memory cgroup named by
`TLCBENCH_FAULT_CGROUP` (whose limit the test set) and allocates until the kernel's out-of-memory killer ends it.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tlcbench.policies.baselines import RandomPolicy


class RaisingPolicy(RandomPolicy):
    """Raises on its first action."""

    name = "fault_raise"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        raise RuntimeError("policy fault on purpose")


class NaNPolicy(RandomPolicy):
    """Returns NaN actions."""

    name = "fault_nan"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        return np.full(7, np.nan)


class SegfaultPolicy(RandomPolicy):
    """Kills its own process with SIGSEGV on its first action."""

    name = "fault_segv"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        os.kill(os.getpid(), signal.SIGSEGV)
        time.sleep(10)  # the signal is delivered asynchronously
        raise AssertionError("still alive after SIGSEGV")


class SegfaultOncePolicy(RandomPolicy):
    """Segfaults on its first action unless the marker file exists (which it creates before dying)."""

    name = "fault_segv_once"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        marker = Path(os.environ["TLCBENCH_FAULT_MARKER"])
        if not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGSEGV)
            time.sleep(10)
        return super().act(observation, instruction)


def _first_to_create(marker: str) -> bool:
    """Creates the file `marker`: True only for the one process that created it."""
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


class KillOncePolicy(RandomPolicy):
    """SIGKILLs its own process at its third action, unless the marker file exists (which it creates first).

    It batches (`--envs-per-worker K`): with K episodes in lockstep the process dies with all of them mid-way. Its
    actions are the random policy's, from each episode's own seed, alone or batched.
    """

    name = "fault_kill_once"
    batches: ClassVar[bool] = True
    KILL_AT_STEP = 3

    def __init__(self, checkpoint: str | None = None, **options: Any) -> None:
        super().__init__(checkpoint, **options)
        self._steps = 0

    def _step(self, steps: int) -> None:
        if steps == self.KILL_AT_STEP and _first_to_create(os.environ["TLCBENCH_FAULT_KILL_MARKER"]):
            os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(10)
            raise AssertionError("still alive after SIGKILL")

    def reset(self, seed: np.random.SeedSequence, task: Any) -> None:
        super().reset(seed, task)
        self._steps = 0

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        self._steps += 1
        self._step(self._steps)
        return super().act(observation, instruction)

    def begin_episode(self, seed: np.random.SeedSequence, task: Any) -> dict[str, Any]:
        return {"rng": np.random.default_rng(seed), "steps": 0}

    def act_batch(
        self, states: Sequence[dict[str, Any]], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        for state in states:
            state["steps"] += 1
            self._step(state["steps"])
        return [state["rng"].uniform(-1.0, 1.0, size=7) for state in states]


class PausePolicy(RandomPolicy):
    """In a process started with `TLCBENCH_FAULT_PAUSE` set, touches that file at its first action and sleeps five
    minutes (to be ended with its node); elsewhere the random policy."""

    name = "fault_pause"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        marker = os.environ.get("TLCBENCH_FAULT_PAUSE")
        if marker:
            Path(marker).touch()
            time.sleep(300)
        return super().act(observation, instruction)


class SlowPolicy(RandomPolicy):
    """Takes half a second per action: over a short timeout between steps."""

    name = "fault_slow"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        time.sleep(0.5)
        return super().act(observation, instruction)


class HangingPolicy(RandomPolicy):
    """Never returns from its first action."""

    name = "fault_hang"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        time.sleep(3600)
        raise AssertionError("unreachable")


def _first_time() -> bool:
    """True once per marker file (it is created by the first call)."""
    marker = Path(os.environ["TLCBENCH_FAULT_MARKER"])
    if marker.exists():
        return False
    marker.touch()
    return True


class MemoryHogPolicy(RandomPolicy):
    """On its first action joins the test's memory cgroup and fills memory until the kernel kills its process."""

    name = "fault_oom"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        if self._hogs():
            cgroup = Path(os.environ["TLCBENCH_FAULT_CGROUP"])
            (cgroup / "cgroup.procs").write_text(str(os.getpid()))
            hoard = []
            for _ in range(256):  # 4 GiB at most: a cgroup that did not limit must not take the machine
                hoard.append(np.ones(16 << 20, dtype=np.uint8))  # written, so every page is charged
            raise AssertionError(f"still alive with {len(hoard) * 16} MiB in {cgroup}")
        return super().act(observation, instruction)

    def _hogs(self) -> bool:
        return True


class MemoryHogOncePolicy(MemoryHogPolicy):
    """fault_oom, the first time only."""

    name = "fault_oom_once"

    def _hogs(self) -> bool:
        return _first_time()


class MemoryErrorPolicy(RandomPolicy):
    """Asks for more memory than any address space holds (1 PiB): a real MemoryError, on every first action."""

    name = "fault_memoryerror"

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        np.empty(1 << 50, dtype=np.uint8)
        raise AssertionError("1 PiB allocated")
