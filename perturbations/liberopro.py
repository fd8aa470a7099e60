"""LIBERO-PRO's suites as perturbations: what an episode of a LIBERO-PRO suite meets, with fixed parameters.

A LIBERO-PRO suite builds each task from its own BDDL and init states (`bench/suites/libero_pro.py`); the scene is
the perturbation. These classes give the policy the suite's instruction (`params["instruction"]`: the BDDL's own
for `_lan` and `_task`, LIBERO's file-name one otherwise or with `--prompt filename`) and record where the objects
start, so a LIBERO-PRO episode is recorded, replayed and tabulated like any other, under its category as its group.
Not offered by `--perturb` (`selectable = False`): their parameters come from the suite, not from a level.

>>> ProTask.group, ProTask.name, ProTask.selectable
('task', 'liberopro_task', False)
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from tlcbench.perturbations.base import Observation, SceneEdit
from tlcbench.perturbations.scene import Scene, object_start_positions

__all__ = ["ProInstruction", "ProObjects", "ProPositions", "ProTask"]


class _ProScene(SceneEdit):
    """A LIBERO-PRO suite's scene, built by the suite; records the objects' start positions, sets the instruction."""

    selectable: ClassVar[bool] = False

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        raise TypeError(f"{cls.__name__} takes the parameters of a LIBERO-PRO suite's task; it draws none")

    def apply(self, scene: Scene) -> dict[str, Any]:
        return {"object_positions": object_start_positions(scene)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        obs, info = super().reset(seed=seed, options=options)
        info["instruction"] = str(self.params["instruction"])
        return obs, info


class ProObjects(_ProScene):
    """`_object` suites: the objects' appearance replaced (other meshes and textures, same roles)."""

    group: ClassVar[str] = "object"
    name: ClassVar[str] = "liberopro_object"
    description: ClassVar[str] = "LIBERO-PRO: objects of another appearance (a `_object` suite's scene)"


class ProPositions(_ProScene):
    """`_swap` suites and the libero_object position sweeps: objects start elsewhere."""

    group: ClassVar[str] = "position"
    name: ClassVar[str] = "liberopro_position"
    description: ClassVar[str] = "LIBERO-PRO: objects' start positions swapped or shifted (`_swap`, `temp_*`)"


class ProInstruction(_ProScene):
    """`_lan` suites: the same scene and goal, the instruction paraphrased (the BDDL's own)."""

    group: ClassVar[str] = "language"
    name: ClassVar[str] = "liberopro_language"
    description: ClassVar[str] = "LIBERO-PRO: the instruction paraphrased (a `_lan` suite's BDDL language)"


class ProTask(_ProScene):
    """`_task` suites: the same scene, a new goal and its instruction."""

    group: ClassVar[str] = "task"
    name: ClassVar[str] = "liberopro_task"
    description: ClassVar[str] = "LIBERO-PRO: a new task in the same scene (a `_task` suite's goal and language)"
