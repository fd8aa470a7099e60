"""Camera pose: the agentview camera moved on a sphere around the workspace (LIBERO-plus's camera group).

Azimuth about the vertical through the pivot (up to 75 deg), elevation about the horizontal axis through it (up to
15 deg), a dolly move scaling the distance to the pivot (x1.0..2.0), and yaw/pitch jitter of the camera itself
(up to 10 deg). The pivot is where the camera's optical axis meets the height of the scene's objects, so the move
stays centred on the workspace in table and floor scenes alike. The wrist camera does not move (as in LIBERO-plus).

>>> from tlcbench.bench.suites.libero import LiberoTaskEnv  # a suite env; built lazily, at its first reset
>>> params = CameraPose.draw(np.random.default_rng(0), level=3)
>>> sorted(params)
['azimuth_deg', 'camera', 'distance_scale', 'elevation_deg', 'pitch_deg', 'yaw_deg']
>>> env = CameraPose(LiberoTaskEnv("libero_spatial", 0), params)  # applies itself at every reset
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from tlcbench.perturbations.base import SceneEdit, check_level, level_range
from tlcbench.perturbations.scene import Scene

__all__ = ["CameraPose"]


def _axis_rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float) / np.linalg.norm(axis), np.radians(degrees))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _signed(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high) * rng.choice([-1.0, 1.0]))


class CameraPose(SceneEdit):
    """Agentview camera moved around the workspace: azimuth, elevation, distance, yaw/pitch jitter."""

    group: ClassVar[str] = "camera"
    name: ClassVar[str] = "camera_pose"
    description: ClassVar[str] = "agentview moved on a sphere: azimuth <=75 deg, elevation <=15, distance x1-2, jitter"
    camera: ClassVar[str] = "agentview"

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        return {
            "camera": cls.camera,
            "azimuth_deg": _signed(rng, *level_range(level, 0.0, 75.0)),
            "elevation_deg": _signed(rng, *level_range(level, 0.0, 15.0)),
            "distance_scale": float(rng.uniform(*level_range(level, 1.0, 2.0))),
            "yaw_deg": _signed(rng, *level_range(level, 0.0, 10.0)),
            "pitch_deg": _signed(rng, *level_range(level, 0.0, 10.0)),
        }

    def apply(self, scene: Scene) -> dict[str, Any]:
        p = self.params
        m = scene.model
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, p["camera"])
        if cid < 0:
            raise ValueError(f"scene has no camera '{p['camera']}'; cameras: {', '.join(scene.camera_names())}")
        pos = np.array(m.cam_pos[cid])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.cam_quat[cid])
        rot = rot.reshape(3, 3)  # columns: camera x (right), y (up), z (backwards: it looks along -z)
        pivot = self._pivot(scene, pos, -rot[:, 2])
        # Azimuth about the world vertical, elevation about the camera's horizontal right axis, both through the pivot.
        turn = _axis_rotation([0.0, 0.0, 1.0], p["azimuth_deg"])
        right = turn @ rot[:, 0]
        right[2] = 0.0
        tilt = _axis_rotation(right, p["elevation_deg"])
        orbit = tilt @ turn
        new_pos = pivot + p["distance_scale"] * (orbit @ (pos - pivot))
        new_rot = orbit @ rot
        # Jitter turns the camera itself: yaw about its up axis, pitch about its right axis.
        new_rot = (
            new_rot @ _axis_rotation([0.0, 1.0, 0.0], p["yaw_deg"]) @ _axis_rotation([1.0, 0.0, 0.0], p["pitch_deg"])
        )
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, new_rot.flatten())
        m.cam_pos[cid] = new_pos
        m.cam_quat[cid] = quat
        scene.forward()
        return {"camera_pos": [float(v) for v in new_pos], "camera_quat": [float(v) for v in quat]}

    @staticmethod
    def _pivot(scene: Scene, pos: np.ndarray, forward: np.ndarray) -> np.ndarray:
        """Where the optical axis reaches the mean height of the movable objects."""
        d = scene.data
        heights = []
        for joint in scene.movable_objects().values():
            jid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            heights.append(d.xpos[scene.model.jnt_bodyid[jid]][2])
        z = float(np.mean(heights)) if heights else pos[2] - 0.8
        if forward[2] > -1e-3:  # looking level or up: orbit around a point 1 m ahead
            return pos + forward
        return pos + forward * (z - pos[2]) / forward[2]
