"""Robot initial state: the arm's joints offset along a random unit direction of joint space (0.03..0.5 rad).

LIBERO-plus sets its perturbed joints before the init state, which then restores the default pose, so most of its
perturbation is undone. Here the offset is applied after the init state, the controller is re-synced to hold the new
pose, and what the settle steps left of it is measured and recorded (joint drift, end-effector offset).

>>> params = RobotInit.draw(np.random.default_rng(0), level=2)
>>> params["magnitude_rad"]
0.1475
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from tlcbench.perturbations.base import LEVELS, SceneEdit, check_level
from tlcbench.perturbations.scene import Scene

__all__ = ["RobotInit"]

MAX_ATTEMPTS = 32
MAGNITUDE_RAD = (0.03, 0.5)  # level 1 and level 5, linear between


def _robot_in_contact(scene: Scene, robot_bodies: set[int]) -> bool:
    """Whether any robot geom touches a geom of another body (the table, an object)."""
    m, d = scene.model, scene.data
    for i in range(d.ncon):
        b1, b2 = m.geom_bodyid[d.contact[i].geom1], m.geom_bodyid[d.contact[i].geom2]
        if (b1 in robot_bodies) != (b2 in robot_bodies):
            return True
    return False


class RobotInit(SceneEdit):
    """Initial arm joints = default + magnitude x a random unit direction (collision-free, held after settling)."""

    group: ClassVar[str] = "robot"
    name: ClassVar[str] = "robot_init"
    description: ClassVar[str] = "initial joints offset by 0.03..0.5 rad along a random direction, held after settling"
    # Version 2: level 1 was 0.1 rad (largest joint offset ~0.08), harsher than LIBERO-plus's median robot variant
    # of libero_object task 0 (largest joint offset 0.033 rad, measured by `change`); now 0.03 (docs/reproduce.md).
    version: ClassVar[int] = 2

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        magnitude = MAGNITUDE_RAD[0] + (MAGNITUDE_RAD[1] - MAGNITUDE_RAD[0]) * (level - 1) / (len(LEVELS) - 1)
        # Directions are drawn at apply time from this seed, so a colliding one can be replaced reproducibly.
        return {"magnitude_rad": round(magnitude, 10), "seed": int(rng.integers(2**31))}

    def apply(self, scene: Scene) -> dict[str, Any]:
        m, d = scene.model, scene.data
        idx = np.asarray(scene.robot_joint_qpos_indexes())
        start = d.qpos[idx].copy()
        eef_start = scene.end_effector_pos()
        joint_ids = [j for j in range(m.njnt) if m.jnt_qposadr[j] in set(idx.tolist())]
        lo, hi = m.jnt_range[joint_ids, 0], m.jnt_range[joint_ids, 1]
        robot_bodies = {int(m.jnt_bodyid[j]) for j in joint_ids}
        robot_bodies |= {b for b in range(m.nbody) if m.body_rootid[b] in {m.body_rootid[x] for x in robot_bodies}}
        rng = np.random.default_rng(self.params["seed"])
        target, direction, tries = start, np.zeros(len(idx)), 0
        for attempt in range(1, MAX_ATTEMPTS + 1):
            tries = attempt
            direction = rng.normal(size=len(idx))
            direction /= np.linalg.norm(direction)
            candidate = start + self.params["magnitude_rad"] * direction
            if np.any(candidate < lo) or np.any(candidate > hi):
                continue
            d.qpos[idx] = candidate
            mujoco.mj_forward(m, d)
            if not _robot_in_contact(scene, robot_bodies):
                target = candidate
                break
        else:
            direction = np.zeros(len(idx))  # no collision-free pose found: leave the arm where it was
        d.qpos[idx] = target
        d.qvel[idx] = 0.0
        scene.forward()
        scene.resync_controller(target)
        self._target, self._eef_start = target, eef_start
        return {
            "direction": [float(v) for v in direction],
            "attempts": tries,
            "applied": bool(direction.any()),
            "eef_offset_m": float(np.linalg.norm(scene.end_effector_pos() - eef_start)),
            "joint_target": [float(v) for v in target],
        }

    def after_settle(self, scene: Any, measured: dict[str, Any]) -> None:
        q = scene.data.qpos[np.asarray(scene.robot_joint_qpos_indexes())]
        measured["joint_drift_rad"] = float(np.linalg.norm(q - self._target))
        measured["eef_offset_after_settle_m"] = float(np.linalg.norm(scene.end_effector_pos() - self._eef_start))
