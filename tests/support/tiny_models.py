"""A random but well-formed LIBERO observation for the policy tests (the tiny encoders: tlcbench.policies.tiny)."""

from __future__ import annotations

from typing import Any

import numpy as np

from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.tiny import IMAGE_SIZE


def fake_observation(rng: np.random.Generator, pixels: bool = True) -> dict[str, Any]:
    """A LIBERO observation as LiberoTaskEnv formats it (LeRobot's contract), random but well-formed."""
    return synthetic_observation(rng, IMAGE_SIZE, pixels)
