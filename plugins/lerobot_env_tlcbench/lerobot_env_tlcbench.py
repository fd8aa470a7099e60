"""LeRobot's plugin module for tlcbench's suites: LeRobot imports it when lerobot-eval starts, which registers
`--env.type=tlcbench`::

    lerobot-eval --policy.path=CKPT --env.type=tlcbench --env.suite=libero_plus_spatial --env.category=camera \
        --eval.n_episodes=1 --eval.batch_size=1 --output_dir=outputs/eval/camera

The config and its envs are `tlcbench.bench.integrations.lerobot_env`; importing it builds no scene and imports no
simulator.
"""

from tlcbench.bench.integrations.lerobot_env import TlcbenchEnvConfig

__all__ = ["TlcbenchEnvConfig"]
