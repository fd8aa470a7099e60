"""LeRobot's LIBERO observation contract, as LeRobot's own code applies it in `lerobot-eval`.

A tlcbench LIBERO observation (`pixels.image` agentview, `pixels.image2` eye-in-hand, HxWx3 uint8, and
`robot_state.{eef,gripper,joints}`) goes through LeRobot's `preprocess_observation` and `LiberoProcessorStep`:
images become float CHW in [0, 1], rotated 180 degrees; the state becomes 8 numbers (eef position 3, axis-angle 3,
gripper qpos 2); the instruction becomes `task`::

    batch = libero_to_lerobot(observation, "put the bowl on the plate")
    batch["observation.state"].shape  # (1, 8)

The recorder writes datasets through the same function, so what a policy is trained on is what it sees here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from tlcbench.bench.core.errors import UsageError

if TYPE_CHECKING:
    from lerobot.configs import PreTrainedConfig
    from lerobot.processor import PolicyProcessorPipeline

__all__ = [
    "LIBERO_ACTION_DIM",
    "LIBERO_CAMERAS",
    "LIBERO_STATE_DIM",
    "FeatureMismatchError",
    "check_libero_features",
    "frame_needed",
    "libero_env_preprocessor",
    "libero_to_lerobot",
]

# LeRobot feature key -> robosuite camera (LeRobot's LIBERO env: agentview -> image, eye-in-hand -> image2).
LIBERO_CAMERAS = {"observation.images.image": "agentview", "observation.images.image2": "robot0_eye_in_hand"}
LIBERO_STATE_DIM = 8  # eef position 3 + axis-angle 3 + gripper qpos 2
LIBERO_ACTION_DIM = 7  # delta eef position 3 + delta rotation 3 + gripper
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z"]
STATE_NAMES += ["gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


class FeatureMismatchError(UsageError):
    """A policy's input or output features do not fit what the LIBERO env provides."""


def _batched(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {key: _batched(value) for key, value in tree.items()}
    # Contiguous: robosuite hands out flipped views, which torch.from_numpy refuses.
    return np.ascontiguousarray(np.asarray(tree)[None])


def libero_env_preprocessor() -> PolicyProcessorPipeline:
    """LeRobot's env-side pipeline for LIBERO (what `LiberoEnv.get_env_processors` returns)."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.env_processor import LiberoProcessorStep

    return PolicyProcessorPipeline(steps=[LiberoProcessorStep()])


def libero_to_lerobot(
    observation: dict[str, Any], instruction: str, env_preprocessor: PolicyProcessorPipeline | None = None
) -> dict[str, Any]:
    """A batch of one in LeRobot's format: `observation.images.*`, `observation.state` (1, 8), `task`."""
    from lerobot.envs.utils import preprocess_observation

    # `agent_pos`: the 8 numbers themselves (a served request's `observation/state`), taken as they are.
    raw: dict[str, Any] = {k: _batched(observation[k]) for k in ("robot_state", "agent_pos") if k in observation}
    if not raw:
        raise KeyError("a LIBERO observation carries robot_state (or the 8-dim agent_pos)")
    if observation.get("pixels"):
        raw["pixels"] = _batched(observation["pixels"])
    batch = preprocess_observation(raw)
    batch["task"] = [instruction]
    return (env_preprocessor or libero_env_preprocessor())(batch)


def frame_needed(step: int, n_obs_steps: int, n_action_steps: int) -> bool:
    """Whether the observation after `step` steps is among the frames of a chunk's plan.

    A policy that plans at steps 0, n, 2n, ... from its last k observations (k = n_obs_steps, n = n_action_steps)
    uses exactly the frames of steps q-k+1..q of each planning step q.
    """
    return any((step + back) % n_action_steps == 0 for back in range(n_obs_steps))


def check_libero_features(config: PreTrainedConfig) -> tuple[str, ...]:
    """The robosuite cameras a policy consumes; FeatureMismatchError naming what the policy expects otherwise."""
    from lerobot.configs import FeatureType

    inputs = config.input_features or {}
    provided = ", ".join(f"{key} ({camera})" for key, camera in LIBERO_CAMERAS.items())
    # SmolVLA pads with blank "empty_camera" views of its own: they are not env inputs.
    images = [k for k, f in inputs.items() if f.type is FeatureType.VISUAL and "empty_camera" not in k]
    unknown = [f"{k} {tuple(inputs[k].shape)}" for k in images if k not in LIBERO_CAMERAS]
    if unknown:
        raise FeatureMismatchError(f"the policy expects camera(s) {', '.join(unknown)}; LIBERO provides {provided}")
    for key, feature in inputs.items():
        if feature.type is FeatureType.STATE:
            if key != "observation.state" or tuple(feature.shape) != (LIBERO_STATE_DIM,):
                raise FeatureMismatchError(
                    f"the policy expects a state {key} of shape {tuple(feature.shape)}; LIBERO provides "
                    f"observation.state of shape ({LIBERO_STATE_DIM},) (eef position, axis-angle, gripper qpos)"
                )
        elif feature.type is not FeatureType.VISUAL:
            raise FeatureMismatchError(f"the policy expects input {key} ({feature.type.value}); LIBERO has none")
    action = (config.output_features or {}).get("action")
    if action is None or tuple(action.shape) != (LIBERO_ACTION_DIM,):
        shape = None if action is None else tuple(action.shape)
        raise FeatureMismatchError(f"the policy outputs actions of shape {shape}; LIBERO takes ({LIBERO_ACTION_DIM},)")
    return tuple(LIBERO_CAMERAS[key] for key in images)


def synthetic_observation(rng: np.random.Generator, image_size: int, pixels: bool = True) -> dict[str, Any]:
    """A random but well-formed LIBERO observation, as the suite's env formats it (for policies without a
    simulator: tests, timing a network alone)."""
    quat = rng.normal(size=4)
    observation: dict[str, Any] = {
        "robot_state": {
            "eef": {"pos": rng.normal(size=3), "quat": quat / np.linalg.norm(quat), "mat": np.eye(3)},
            "gripper": {"qpos": rng.uniform(0, 0.04, size=2), "qvel": np.zeros(2)},
            "joints": {"pos": rng.normal(size=7), "vel": np.zeros(7)},
        }
    }
    if pixels:
        shape = (image_size, image_size, 3)
        observation["pixels"] = {name: rng.integers(0, 256, size=shape, dtype=np.uint8) for name in ("image", "image2")}
    return observation
