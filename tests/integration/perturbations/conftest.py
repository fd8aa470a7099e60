"""Helpers shared by the perturbation tests: one real LIBERO scene, rolled out with fixed actions."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tlcbench.bench.suites.libero import LiberoTaskEnv

NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


@pytest.fixture(scope="session")
def spatial_env() -> Iterator[LiberoTaskEnv]:
    """libero_spatial task 0 with both cameras at 96x96 (small frames keep rendering cheap)."""
    env = LiberoTaskEnv("libero_spatial", 0, image_size=96, privileged=True, render_every_step=False)
    yield env
    env.close()


@pytest.fixture(scope="session")
def rollout() -> Any:
    """`rollout(env, steps=3)`: reset and step with no-ops, every frame rendered -> (observations, info, states)."""
    return _rollout


def _rollout(env: Any, steps: int = 3, seed: int = 5, init_state: int = 0) -> tuple[list[dict], dict, list]:
    """Reset and step with no-op actions, rendering every frame; returns observations, reset info, sim states."""
    obs, info = env.reset(seed=seed, options={"init_state": init_state, "render": True})
    base = env.unwrapped
    observations, states = [obs], [base.sim.get_state().flatten()]
    for _ in range(steps):
        base.request_frame(True)
        obs, *_ = env.step(NOOP)
        observations.append(obs)
        states.append(base.sim.get_state().flatten())
    return observations, info, states
