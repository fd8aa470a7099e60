"""LIBERO-plus's official variants as perturbations: fixed parameters read from a variant's name, never drawn.

The `libero_plus_*` suites give each official variant its parameters (`bench/suites/libero_plus.py`); these classes
only apply them, so an official episode is recorded, replayed and tabulated like any other. They are not offered
by `--perturb` (`selectable = False`): their parameters come from the variant, not from a level.

- `AgentviewPose`: the agentview pose LIBERO-plus computes for the variant's view (every LIBERO-plus scene has one:
  even an unperturbed view is rounded to 4 decimals);
- `RobotInitPose`: the arm's `initstate_k` pose, `official` (as LIBERO-plus's own env leaves it: its reset builds
  the arm's controller at that pose, the init state then restores the recorded arm pose without telling the
  controller, whose goal orientation and nullspace target keep pulling the arm toward the new pose while it
  settles) or `held` (the arm is put in that pose after the init state and the controller re-synced, so the pose
  really holds);
- `LiberoPlusNoise`: one of LIBERO-plus's five corruptions at one of its ten severities, on the agentview image
  after reset and every step, seeded per episode and step (LIBERO-plus's own is unseeded);
- `FixedInstruction`: the instruction given to the policy (a language variant's rewrite, or LIBERO-plus's
  file-name instruction with `--prompt leaky`);
- `LayoutVariant`: the variant's own BDDL and init state build the scene; it records where the objects start;
- `SceneFiles`: a light, background or `_add_` variant's scene is compiled from LIBERO-plus's own files (scene XML,
  floor and wall textures, new objects: `bench/suites/libero_plus_scenes.py`); it records which, and changes nothing.

>>> params = {"camera": "agentview", "view": [11, 15, 100, 0, 0], "pos": [0.4186, 0.0814, 1.7532],
...           "quat": [0.6048, 0.197, 0.239, 0.7337]}
>>> AgentviewPose.group, AgentviewPose.selectable
('camera', False)
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from tlcbench.perturbations.base import InstructionEdit, ObservationEdit, SceneEdit
from tlcbench.perturbations.liberoplus_noise import corrupt
from tlcbench.perturbations.scene import Scene, object_start_positions

__all__ = [
    "ROBOT_INIT_MODES",
    "AgentviewPose",
    "FixedInstruction",
    "LayoutVariant",
    "LiberoPlusNoise",
    "RobotInitPose",
    "SceneFiles",
]

ROBOT_INIT_MODES = ("official", "held")


class _FixedParameters:
    """Parameters come from an official variant's name, never from a level: not offered by `--perturb`."""

    selectable: ClassVar[bool] = False

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        raise TypeError(f"{cls.__name__} takes the parameters of an official LIBERO-plus variant; it draws none")


class AgentviewPose(_FixedParameters, SceneEdit):
    """The agentview camera put at an absolute pose (pos, quat wxyz normalised); the wrist camera is untouched."""

    group: ClassVar[str] = "camera"
    name: ClassVar[str] = "liberoplus_camera"
    description: ClassVar[str] = "LIBERO-plus's agentview pose of an official variant"

    def apply(self, scene: Scene) -> dict[str, Any]:
        m = scene.model
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.params["camera"])
        if cid < 0:
            raise ValueError(f"scene has no camera '{self.params['camera']}'; cameras: {scene.camera_names()}")
        m.cam_pos[cid] = self.params["pos"]
        m.cam_quat[cid] = self.params["quat"]
        scene.forward()
        return {"camera_pos": [float(v) for v in m.cam_pos[cid]], "camera_quat": [float(v) for v in m.cam_quat[cid]]}


class RobotInitPose(_FixedParameters, SceneEdit):
    """The arm's LIBERO-plus init pose `joints`, in mode `official` (the controller starts there, the arm at the
    init state's pose: LIBERO-plus's own env, bit for bit) or `held` (the arm starts there)."""

    group: ClassVar[str] = "robot"
    name: ClassVar[str] = "liberoplus_robot"
    description: ClassVar[str] = "LIBERO-plus's robot init pose of an official variant (official or held)"
    # 2: `official` builds the controller's whole state at the pose, as LIBERO-plus's reset does (1 only moved the
    # nullspace target there, after re-syncing at the recorded pose: the arm drifted far less than in LIBERO-plus).
    version: ClassVar[int] = 2

    def apply(self, scene: Scene) -> dict[str, Any]:
        mode = self.params["mode"]
        if mode not in ROBOT_INIT_MODES:
            raise ValueError(f"robot init mode must be one of {', '.join(ROBOT_INIT_MODES)}, got '{mode}'")
        target = np.asarray(self.params["joints"], dtype=float)
        idx = np.asarray(scene.robot_joint_qpos_indexes())
        self._target = target
        if mode == "held":
            scene.data.qpos[idx] = target
            scene.data.qvel[idx] = 0.0
            scene.forward()
            scene.resync_controller(target)
        else:
            scene.start_controller_at(target)
        return {"mode": mode, "joints_after_init": [float(v) for v in scene.data.qpos[idx]]}

    def after_settle(self, scene: Any, measured: dict[str, Any]) -> None:
        q = scene.data.qpos[np.asarray(scene.robot_joint_qpos_indexes())]
        measured["joints_after_settle"] = [float(v) for v in q]
        measured["distance_to_pose_rad"] = float(np.linalg.norm(q - self._target))


class LiberoPlusNoise(_FixedParameters, ObservationEdit):
    """A LIBERO-plus corruption (`kind`, `severity`, its parameters) of the agentview image, every frame.

    The random part of a frame (blur angle, fog map, glass shuffle) comes from (`seed`, step), so a frame is the
    same whichever frames before it were rendered (lazy or eager rendering, any policy).
    """

    group: ClassVar[str] = "noise"
    name: ClassVar[str] = "liberoplus_noise"
    description: ClassVar[str] = "LIBERO-plus's image corruption of an official variant (agentview)"
    steps_since_reset = 0  # env steps since the last reset: which frame of the episode an image is

    @classmethod
    def bind(cls, params: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        return {**params, "seed": int(rng.integers(2**31))}

    def start_episode(self) -> None:
        self.steps_since_reset = 0

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self.steps_since_reset += 1
        return super().step(action)

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        # Settle steps count too: the env steps them inside reset, so frame 0 is the one after settling.
        rng = np.random.default_rng([int(self.params["seed"]), self.steps_since_reset])
        return corrupt(image, self.params["kind"], self.params["corruption"], rng)


class FixedInstruction(_FixedParameters, InstructionEdit):
    """The policy is given `instruction` (`source`: the variant's rewrite, or LIBERO-plus's file-name text)."""

    group: ClassVar[str] = "language"
    name: ClassVar[str] = "liberoplus_language"
    description: ClassVar[str] = "LIBERO-plus's instruction of an official variant"

    def rewrite(self, instruction: str) -> str:
        return str(self.params["instruction"])


class LayoutVariant(_FixedParameters, SceneEdit):
    """A layout variant's scene comes from its own BDDL and init state; this records where its objects start."""

    group: ClassVar[str] = "layout"
    name: ClassVar[str] = "liberoplus_layout"
    description: ClassVar[str] = "LIBERO-plus's layout of an official variant (its own BDDL and init state)"

    def apply(self, scene: Scene) -> dict[str, Any]:
        return {"object_positions": object_start_positions(scene)}


class SceneFiles(_FixedParameters, SceneEdit):
    """A variant's scene was compiled from these files (scene XML, floor and wall styles and their textures, new
    objects); the suite builds it, this only records them. It edits and measures nothing."""

    group: ClassVar[str] = "scene"
    name: ClassVar[str] = "liberoplus_scene"
    description: ClassVar[str] = "LIBERO-plus's scene of an official variant (its scene XML, textures, new objects)"

    def apply(self, scene: Scene) -> dict[str, Any]:
        return {}
