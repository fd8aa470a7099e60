"""A random but well-formed LIBERO observation for the policy tests (the tiny encoders: tlcbench.policies.tiny)."""

from __future__ import annotations

from typing import Any

import numpy as np

from tlcbench.policies.tiny import IMAGE_SIZE


def fake_observation(rng: np.random.Generator, pixels: bool = True) -> dict[str, Any]:
    """A LIBERO observation as LiberoTaskEnv formats it (LeRobot's contract), random but well-formed."""
    quat = rng.normal(size=4)
    observation: dict[str, Any] = {
        "robot_state": {
            "eef": {"pos": rng.normal(size=3), "quat": quat / np.linalg.norm(quat), "mat": np.eye(3)},
            "gripper": {"qpos": rng.uniform(0, 0.04, size=2), "qvel": np.zeros(2)},
            "joints": {"pos": rng.normal(size=7), "vel": np.zeros(7)},
        }
    }
    if pixels:
        shape = (IMAGE_SIZE, IMAGE_SIZE, 3)
        observation["pixels"] = {name: rng.integers(0, 256, size=shape, dtype=np.uint8) for name in ("image", "image2")}
    return observation
