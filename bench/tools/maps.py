"""The inputs of `tlcbench maps`: what TLC-DiT checkpoints see of a task, and their local feature maps.

Each condition (unperturbed, then every perturbation at every level asked for) is rendered once per image size, at
the first frame of an episode; every checkpoint then plans once from that same observation, through the adapter's
`act()`, and leaves its local map M (C, h, w) per camera in `policy.local_feature_maps`::

    conditions = conditions_of(choices=(("gaussian_blur",), ("lighting",)), levels=(3,))
    frames = render_conditions(suite, "libero_goal", 1, conditions, size=224, seed=0, init_state=0)
    views = policy_views(adapter, *frames[0], np.random.SeedSequence(0), task)  # {camera: (rgb, map)}

The RGB shown is the image exactly as the policy receives it (LeRobot's LIBERO contract rotates LIBERO's
upside-down renders by 180 degrees), so the maps line up with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tlcbench.policies.base import TaskInfo

__all__ = ["Condition", "conditions_of", "policy_views", "render_conditions"]


@dataclass(frozen=True)
class Condition:
    """One column of the figure: perturbations composed in one episode, at one level (none: unperturbed)."""

    names: tuple[str, ...]
    level: int

    @property
    def label(self) -> str:
        return f"{'+'.join(self.names)} L{self.level}" if self.names else "unperturbed"


def conditions_of(choices: Sequence[tuple[str, ...]], levels: Sequence[int]) -> list[Condition]:
    """Unperturbed first, then each perturbation choice at each level."""
    return [Condition((), 0)] + [Condition(tuple(names), level) for names in choices for level in levels]


def render_conditions(
    suite: Any,
    part: str,
    task_id: int,
    conditions: Sequence[Condition],
    size: int,
    seed: int,
    init_state: int,
) -> list[tuple[dict[str, Any], str]]:
    """Per condition, the first observation (both cameras rendered at `size`) and the instruction given.

    The perturbation parameters and the reset seed of a condition depend only on `seed` and its column, so every
    image size (and so every checkpoint) sees the same perturbed scene.
    """
    from tlcbench.bench.engine.perturbing import perturbed_reset

    env = suite.make_env(part, task_id, image_size=size)
    frames = []
    try:
        for column, condition in enumerate(conditions):
            cell_seed = np.random.SeedSequence([seed, column, condition.level])
            obs, info = perturbed_reset(env, condition.names, condition.level, cell_seed, init_state)
            frames.append((obs, info["instruction"]))
    finally:
        env.close()
    return frames


def policy_views(
    adapter: Any, observation: dict[str, Any], instruction: str, seed: np.random.SeedSequence, task: TaskInfo
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Camera name -> (RGB (H, W, 3) uint8 as the policy sees it, map intensity (h, w)) after one inference.

    `adapter` is a TLC-DiT-family `LeRobotPolicy`: it is reset, plans once from `observation` with `act()`, and
    its LeRobot policy's `local_feature_maps` are read back (the newest observation step).
    """
    from tlcbench.policies.libero_contract import LIBERO_CAMERAS, libero_to_lerobot
    from tlcbench.reports.feature_maps import map_intensity

    adapter.reset(seed, task)
    adapter.act(observation, instruction)
    maps = adapter.policy.local_feature_maps
    missing = [key for key in adapter.image_keys if key not in maps]
    if missing:
        raise RuntimeError(f"the policy kept no local feature map for {', '.join(missing)}")
    # The same contract the adapter applies, for the pixels: float CHW in [0, 1], rotated 180 degrees.
    batch = libero_to_lerobot({"robot_state": observation["robot_state"], "pixels": observation["pixels"]}, instruction)
    views = {}
    for key in adapter.image_keys:
        image = batch[key][0].permute(1, 2, 0).float().cpu().numpy()
        rgb = np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)
        views[LIBERO_CAMERAS[key]] = (rgb, map_intensity(maps[key].float().numpy()))
    return views
