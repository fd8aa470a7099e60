"""The Suite contract: what the harness needs of a suite of the SUITES registry (built-in or a plugin's).

A suite names its parts (a composite suite such as `libero` runs several), lists each part's tasks and step limit,
and builds one Gymnasium env per task inside the worker that uses it. The env is also the perturbations' Scene
(`tlcbench.perturbations.scene.Scene`) and takes `options={"init_state": i, "scene_hooks": [...]}` at reset::

    suite = SUITES.get("libero_object")
    env = suite.make_env(suite.parts[0], 0, image_size=128)
    obs, info = env.reset(seed=0, options={"init_state": 0})

A suite may add, and the harness then uses: `official = True` with `official_fields`, `variants`,
`variant_perturbation`, `base_task` (a suite of official variants, see `libero_plus`), `base_part` (the LIBERO suite
a part is built on, whose step limits a protocol then gives: `bench.protocols`), `scene_key` (episodes with
equal keys share a compiled scene), `cameras` (every camera its envs can render) and `fixture_streams` (its envs
replay the reference clients' per-task fixture stream: `--seeding task`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from tlcbench.policies.base import TaskInfo

__all__ = ["Suite", "TaskEnv"]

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
