"""The Suite contract: what the harness needs of a suite of the SUITES registry (built-in or a plugin's).

A suite names its parts (a composite suite such as `libero` runs several), lists each part's tasks and step limit,
and builds one Gymnasium env per task inside the worker that uses it. The env is also the perturbations' Scene
(`tlcbench.perturbations.scene.Scene`) and takes `options={"init_state": i, "scene_hooks": [...]}` at reset::

    suite = SUITES.get("libero_object")
    env = suite.make_env(suite.parts[0], 0, image_size=128)
    obs, info = env.reset(seed=0, options={"init_state": 0})

A suite may also have capabilities, each a protocol below that the engine checks with `isinstance` (never by
probing a name): `PlansEpisodes` (a benchmark suite that plans its own episodes and takes the benchmark options:
LIBERO-plus's variants, LIBERO-PRO's changes), `BuiltOnBase` (the LIBERO suite a part is built on, whose step
limits a protocol then gives: `bench.core.protocols`), `SharesScenes` (episodes with equal keys share a compiled
scene), `FilmsCameras` (every camera its envs can render, for `--videos`) and `ReplaysFixtureStreams` (its envs
replay the reference clients' per-task fixture stream: `--seeding task`).

A new benchmark is a suite in this room: its entry point in pyproject, and, when its episodes are not tasks x init
states x perturbation cells, `PlansEpisodes`; nothing of the engine changes.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from tlcbench.bench.core.errors import UnknownNameError, UsageError
from tlcbench.policies.base import PolicyIdentity, TaskInfo

if TYPE_CHECKING:
    from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec

__all__ = [
    "BenchmarkOptions",
    "BuiltOnBase",
    "FilmsCameras",
    "PlansEpisodes",
    "ReplaysFixtureStreams",
    "Selection",
    "SharesScenes",
    "Suite",
    "TaskEnv",
    "check_categories",
    "cli_flag",
    "scene_of",
]

# A suite's env: dict observations ("robot_state", "pixels", "privileged"), 7-dim float actions.
type TaskEnv = gym.Env[dict[str, Any], np.ndarray[Any, np.dtype[np.floating[Any]]]]


@runtime_checkable
class Suite(Protocol):
    """A named set of tasks, in one or more parts."""

    @property
    def name(self) -> str:
        """The registry name, e.g. libero_object."""

    @property
    def parts(self) -> tuple[str, ...]:
        """The parts it runs (a single suite: its own name)."""

    @property
    def description(self) -> str:
        """One line for `tlcbench list suites`."""

    def tasks(self, part: str) -> tuple[TaskInfo, ...]:
        """A part's tasks, indexed by task id."""

    def max_steps(self, part: str) -> int:
        """A part's step limit per episode."""

    def make_env(self, part: str, task_id: int, **kwargs: Any) -> TaskEnv:
        """The env of one task (keyword arguments such as cameras, image_size, privileged, max_steps)."""


@dataclass(frozen=True, kw_only=True)
class BenchmarkOptions:
    """The options of the benchmark suites, as given (`tlcbench run`'s "Benchmark suites" panel, lerobot-eval's
    `--env.*`); a suite that plans its own episodes checks them, any other refuses them."""

    category: str | None = None
    sample: int | None = None
    robot_init: str | None = None
    prompt: str | None = None
    assets: Path | None = None  # also from $TLCBENCH_LIBEROPLUS_ASSETS, so never refused where unused

    def named(self) -> dict[str, Any]:
        """The options given, but the assets folder."""
        given = {"category": self.category, "sample": self.sample, "robot_init": self.robot_init, "prompt": self.prompt}
        return {k: v for k, v in given.items() if v is not None}


@dataclass
class Selection:
    """The tasks a benchmark run selects (each checked with the policy before anything runs) and the line said
    before the run starts (its coverage, what was left out)."""

    tasks: list[TaskInfo] = field(default_factory=list)
    note: str | None = None


def cli_flag(name: str) -> str:
    """How `tlcbench run` names a field in its messages: `robot_init` -> `--robot-init`."""
    return f"--{name.replace('_', '-')}"


def check_categories(text: str, valid: tuple[str, ...]) -> tuple[str, ...]:
    """`camera,robot` -> ("camera", "robot"); UnknownNameError naming the `valid` ones."""
    chosen = tuple(c.strip() for c in text.split(",") if c.strip())
    for category in chosen:
        if category not in valid:
            raise UnknownNameError("category", category, list(valid))
    if not chosen:
        raise UsageError(f"--category takes categories such as {','.join(valid[:2])}; valid: {', '.join(valid)}")
    return chosen


@runtime_checkable
class PlansEpisodes(Protocol):
    """A benchmark suite: it plans its own episodes and takes the benchmark options (`BenchmarkOptions`)."""

    default_episodes: int  # episodes per task without --episodes

    def run_fields(
        self, options: BenchmarkOptions, *, perturbed: bool, flag: Callable[[str], str] = cli_flag
    ) -> dict[str, Any]:
        """The RunSpec fields of `options` on this suite, checked: UsageError naming the option (by `flag`)
        otherwise. `perturbed`: --perturb or --grid was given."""

    def select(self, spec: RunSpec) -> Selection:
        """The tasks `spec` selects, and its note."""

    def plan(self, spec: RunSpec, policy: PolicyIdentity) -> list[EpisodeSpec]:
        """Every episode of `spec`, in run order."""


@runtime_checkable
class BuiltOnBase(Protocol):
    """A suite whose parts are built on LIBERO suites: a protocol's step limits are those of the base part."""

    def base_part(self, part: str) -> str: ...


@runtime_checkable
class SharesScenes(Protocol):
    """Tasks with equal scene keys share a worker's compiled scene (soft resets apply between them)."""

    def scene_key(self, part: str, task_id: int) -> Hashable: ...


def scene_of(suite: Suite, part: str, task_id: int) -> Hashable:
    """Which compiled scene a task's env is: tasks with equal answers share one."""
    return suite.scene_key(part, task_id) if isinstance(suite, SharesScenes) else (part, task_id)


@runtime_checkable
class FilmsCameras(Protocol):
    """Every camera the suite's envs can render: a film shows them all, whichever the policy reads."""

    cameras: tuple[str, ...]


@runtime_checkable
class ReplaysFixtureStreams(Protocol):
    """Envs that take `reset(options={"fixture_stream": ...})`: the reference clients' per-task stream."""

    fixture_streams: bool
