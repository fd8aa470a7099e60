"""Plain Gymnasium use, as a user outside the harness tries it: registered ids, images every step, check_env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import tlcbench.bench.integrations.gym_ids
from tests.support.cli import run_tlcbench
from tlcbench.bench.suites.libero_tasks import suite_tasks
from tlcbench.perturbations.camera import CameraPose


def test_ids_cover_every_task_and_images_come_every_step() -> None:
    assert len(tlcbench.bench.integrations.gym_ids.ENV_IDS) == 130 and "tlcbench/Libero90-89-v0" in gym.registry
    env = gym.make("tlcbench/LiberoObject-3-v0", image_size=64)
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["pixels"]["image"].shape == obs["pixels"]["image2"].shape == (64, 64, 3)
        assert info["instruction"] == suite_tasks("libero_object")[3].instruction
        for _ in range(2):
            obs, _, terminated, truncated, _ = env.step(np.zeros(7))
            assert env.observation_space.contains(obs) and not (terminated or truncated)
        # A perturbation wrapper stacks on it like on any env.
        moved, _ = CameraPose(env, CameraPose.draw(np.random.default_rng(0), level=4)).reset(seed=0)
        assert np.abs(moved["pixels"]["image"].astype(int) - env.reset(seed=0)[0]["pixels"]["image"]).mean() > 5
    finally:
        env.close()


def test_check_env_passes() -> None:
    env = gym.make("tlcbench/LiberoGoal-1-v0", image_size=64).unwrapped
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # any warning of the checker is a failure, but for:
            # joint velocities and end-effector poses have no finite bounds
            warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is.*infinity")
            check_env(env)
    finally:
        env.close()


def test_version() -> None:
    from importlib.metadata import version

    result = run_tlcbench("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"tlcbench {version('tlcbench')}"
