"""Perturbations: gymnasium wrappers over a suite env, graded in five levels of severity.

A perturbation class has `group`, `name`, `description` and levels 1..5. `draw(rng, level)` turns a generator spawned
from the episode seed into concrete, JSON-able parameters; the wrapper built from those parameters applies them, so
applying a stored parameter dict again reproduces the episode exactly::

    params = GaussianBlur.draw(np.random.default_rng(seed), level=3)
    env = GaussianBlur(base_env, params)      # a gymnasium.Wrapper
    obs, info = env.reset(seed=s, options={"init_state": 0})

Three kinds act through three doors only:
- `SceneEdit` changes the simulation through the Scene handle, after the init state is set and before the settle
  steps, on every reset (the suite rebuilds the model or restores its parameters before the next episode, so edits
  never leak; an edit the suite can't undo, such as new geometry, sets `needs_rebuild`);
- `ObservationEdit` transforms the rendered camera images (only frames that were rendered);
- `InstructionEdit` rewrites the instruction the policy is given (`info["instruction"]`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from tlcbench.bench.core.vocab import LEVELS
from tlcbench.perturbations.scene import Scene

__all__ = [
    "LEVELS",
    "Action",
    "InstructionEdit",
    "Observation",
    "ObservationEdit",
    "Perturbation",
    "SceneEdit",
    "check_level",
    "level_range",
]

# What a suite env observes (robot_state, pixels, privileged) and takes (a 7-dim action).
type Observation = dict[str, Any]
type Action = npt.NDArray[Any]


def check_level(level: int) -> None:
    if level not in LEVELS:
        raise ValueError(f"level must be one of 1..5, got {level}")


def level_range(level: int, low: float, high: float) -> tuple[float, float]:
    """The sub-interval of [low, high] that level 1..5 covers: level 1 the mildest fifth, level 5 the harshest."""
    check_level(level)
    step = (high - low) / len(LEVELS)
    return low + step * (level - 1), low + step * level


class Perturbation(gym.Wrapper[Observation, Action, Observation, Action]):
    """Base of every perturbation: class metadata, parameter drawing, and the stored parameters."""

    group: ClassVar[str] = ""
    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    levels: ClassVar[tuple[int, ...]] = LEVELS
    # False for perturbations whose parameters a suite fixes (LIBERO-plus's official variants): not in --perturb.
    selectable: ClassVar[bool] = True
    # False for a probe (perturbations.probes): one level, no severity to grade, not in `--perturb all`.
    graded: ClassVar[bool] = True
    # Bumped whenever `draw` or `apply` changes what an episode meets: it is part of the episode key (above 1), so a
    # resumed run never files an episode of the new code under the key of the old one.
    version: ClassVar[int] = 1

    def __init__(self, env: gym.Env[Observation, Action], params: dict[str, Any]) -> None:
        super().__init__(env)
        self.params = dict(params)

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        """Concrete parameters for `level`, JSON-able (plain floats, ints, strings, lists)."""
        raise NotImplementedError

    @classmethod
    def bind(cls, params: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """Complete parameters a suite fixed with what is random per episode (default: nothing is)."""
        return dict(params)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        return self.env.reset(seed=seed, options=options)


class SceneEdit(Perturbation):
    """Edits the simulation once per reset, through the Scene handle."""

    # True for edits a restore of the model's parameters can't undo (meshes, added bodies): the scene is then
    # recompiled before this episode, and so before the next one too.
    needs_rebuild: ClassVar[bool] = False

    def apply(self, scene: Scene) -> dict[str, Any]:
        """Apply `self.params` to the live scene; returns measurements worth recording (may be empty)."""
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        options = dict(options or {})
        hooks: list[Callable[[Scene], None]] = list(options.get("scene_hooks", ()))
        measured: dict[str, Any] = {}
        hooks.append(lambda scene: measured.update(self.apply(scene) or {}))
        options["scene_hooks"] = hooks
        options["rebuild"] = bool(options.get("rebuild", False)) or self.needs_rebuild
        obs, info = self.env.reset(seed=seed, options=options)
        self.after_settle(self.env.unwrapped, measured)
        info = dict(info)
        info.setdefault("perturbation_measured", {}).update(measured)
        return obs, info

    def after_settle(self, scene: Scene, measured: dict[str, Any]) -> None:
        """Measure what the settle steps left of the edit (default: nothing)."""


class ObservationEdit(Perturbation):
    """Transforms camera images, every step they are rendered."""

    def transform(self, image: npt.NDArray[np.uint8], camera: str) -> npt.NDArray[np.uint8]:
        raise NotImplementedError

    def _edit(self, obs: dict[str, Any]) -> dict[str, Any]:
        pixels = obs.get("pixels")
        if not pixels:
            return obs
        cameras = self.params.get("cameras")
        edited = {k: (self.transform(v, k) if cameras is None or k in cameras else v) for k, v in pixels.items()}
        return {**obs, "pixels": edited}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        self.start_episode()
        obs, info = self.env.reset(seed=seed, options=options)
        return self._edit(obs), info

    def step(self, action: Action) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._edit(obs), reward, terminated, truncated, info

    def start_episode(self) -> None:
        """Reset any per-episode state (e.g. the generator of per-step noise) from `self.params`."""


class InstructionEdit(Perturbation):
    """Rewrites the instruction the policy is given."""

    def rewrite(self, instruction: str) -> str:
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["instruction"] = self.rewrite(info["instruction"])
        return obs, info
