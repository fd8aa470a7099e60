"""Gymnasium ids for LIBERO's tasks, as a user outside the harness makes them::

    import gymnasium as gym
    import tlcbench.bench.integrations.gym_ids  # registers tlcbench/LiberoSpatial-0-v0 ... tlcbench/Libero90-89-v0

    env = gym.make("tlcbench/LiberoSpatial-0-v0")  # or gym.make("tlcbench.bench.integrations.gym_ids:tlcbench/...")
    obs, info = env.reset(seed=0)                           # obs["pixels"]["image"]: the agentview, every step

An id's env renders both cameras every step (the harness renders only the frames a policy reads; a plain user
gets what the observation space promises), truncates at LeRobot's step limit and takes `options={"init_state": i}`
at reset; keyword arguments of `gym.make` go to `LiberoTaskEnv` (`image_size=128`, `cameras=("agentview",)`, ...).
Perturbations stack on it as on any env: `CameraPose(env, CameraPose.draw(rng, level=3))`.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "SUITE_NAMES", "register_envs"]

# LIBERO suite -> (Gymnasium name, number of tasks).
SUITE_NAMES = {
    "libero_spatial": ("LiberoSpatial", 10),
    "libero_object": ("LiberoObject", 10),
    "libero_goal": ("LiberoGoal", 10),
    "libero_10": ("Libero10", 10),
    "libero_90": ("Libero90", 90),
}
ENTRY_POINT = "tlcbench.bench.suites.libero:LiberoTaskEnv"


def _env_id(name: str, task_id: int) -> str:
    return f"tlcbench/{name}-{task_id}-v0"


ENV_IDS = tuple(_env_id(name, i) for name, n in SUITE_NAMES.values() for i in range(n))


def register_envs() -> None:
    """Register every id (idempotent: an id already registered is left as it is)."""
    for suite, (name, n) in SUITE_NAMES.items():
        for task_id in range(n):
            env_id = _env_id(name, task_id)
            if env_id not in gym.registry:
                kwargs = {"suite": suite, "task_id": task_id, "render_every_step": True}
                gym.register(id=env_id, entry_point=ENTRY_POINT, kwargs=kwargs)


register_envs()
