"""What the Ray tests share: the loopback environment, the fault plugin loaded here, short LIBERO episodes,
records compared by outcome, and ending the processes a killed driver's Ray left behind."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import signal
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from tlcbench.bench.core.record import TIMING_FIELDS
from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.policies.base import PolicyIdentity

SUITE = "libero_object"
# Before Ray starts: every listener on loopback, no usage report (shared/ENVIRONMENT.md, "Ray").
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def fault_policy(site: Path, name: str) -> Any:
    """The class of the fault plugin's policy `name`, loaded in this process from `site` (kept off sys.path)."""
    module_spec = importlib.util.spec_from_file_location("tlcbench_fault_plugin", site / "tlcbench_fault_plugin.py")
    assert module_spec is not None and module_spec.loader is not None
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return next(cls for cls in vars(module).values() if getattr(cls, "name", None) == name)


def episodes(n: int, policy: str = "random") -> list[EpisodeSpec]:
    spec = RunSpec(policy=policy, checkpoint=None, suite=SUITE, tasks={SUITE: (0,)}, episodes=n, max_steps=5)
    return spec.expand(SUITES.get(SUITE), PolicyIdentity(policy))


def outcome(record: dict[str, Any], *also: str) -> dict[str, Any]:
    """The record without what differs between two runs of its episode (and without the fields `also`)."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS and k not in also}


def by_key(records: list[dict[str, Any]], *also: str) -> dict[str, dict[str, Any]]:
    return {r["key"]: outcome(r, *also) for r in records}


class Observed:
    """An executor's records as it yields them: also the attempts a RetryingExecutor around it runs again."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.records: list[dict[str, Any]] = []

    def run(self, specs: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]:
        for record in self.inner.run(specs):
            self.records.append(dict(record))
            yield record

    def request_stop(self) -> None:
        self.inner.request_stop()

    def close(self) -> None:
        self.inner.close()


def processes_using(folder: Path) -> list[int]:
    """The processes holding a file under `folder` open (a Ray's processes all hold their logs in its temp folder,
    whatever their names: Ray renames its workers and agents)."""
    prefix = str(folder.resolve()) + os.sep
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        with contextlib.suppress(OSError):  # gone meanwhile, or not ours to read
            if any(os.readlink(fd).startswith(prefix) for fd in (entry / "fd").iterdir()):
                found.append(int(entry.name))
    return found


def end_processes_using(folder: Path, timeout: float = 10.0) -> list[int]:
    """SIGKILL the processes `processes_using(folder)`, by id, and wait until none is left; the ids ended."""
    ended = processes_using(folder)
    for pid in ended:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while processes_using(folder) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not processes_using(folder), f"processes of {folder} still running"
    return ended
