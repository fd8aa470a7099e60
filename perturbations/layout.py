"""Object layout: the objects LIBERO placed on a surface shifted by 0.5..10 cm, never into another object.

LIBERO-plus shifts whole placement regions (its layout variants of libero_object task 0 move the largest object
3.0 cm at severity 1, 8.3 cm at 3, 14.2 cm at 5, measured). LIBERO's own regions are 2-5 cm boxes, smaller than
the harshest shifts, so here each object's region moves with it by the drawn shift,
and the shifted object must still rest on what supported it (the table, the floor, a box) and touch nothing else.
Objects that carry another object, and stacked ones, are left where they are. Shift directions are drawn at apply
time from the seed in the parameters, so a colliding draw is replaced reproducibly.

>>> params = ObjectShift.draw(np.random.default_rng(0), level=5)
>>> sorted(params)
['seed', 'shift_m']
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from tlcbench.perturbations.base import SceneEdit, check_level, level_range
from tlcbench.perturbations.scene import Scene, collision_geoms_by_root, geom_world_boxes

__all__ = ["ObjectShift"]

ATTEMPTS_PER_OBJECT = 24


def _overlap(a: np.ndarray, b: np.ndarray, slack: float) -> bool:
    """Whether any box of `a` (n, 2, 3) intersects any box of `b` (k, 2, 3) by more than `slack` on every axis."""
    lo = np.maximum(a[:, None, 0], b[None, :, 0])
    hi = np.minimum(a[:, None, 1], b[None, :, 1])
    return bool(np.any(np.all(hi - lo > slack, axis=-1)))


def _supports(boxes: np.ndarray, others: dict[int, np.ndarray]) -> set[int]:
    """Bodies with the highest geom top below the object's centre: what it rests on, or will rest on once the
    settle steps let it drop (LIBERO's init states hold objects up to ~7 cm above their support)."""
    bottom = boxes[:, 0, 2].min()
    center = (boxes[:, 0, :2].min(axis=0) + boxes[:, 1, :2].max(axis=0)) / 2
    tops: dict[int, float] = {}
    for root, other in others.items():
        below = (other[:, 1, 2] < bottom + 0.01) & np.all((other[:, 0, :2] <= center) & (center <= other[:, 1, :2]), 1)
        if np.any(below):
            tops[root] = float(other[below, 1, 2].max())
    if not tops:
        return set()
    highest = max(tops.values())
    return {root for root, top in tops.items() if top > highest - 0.01}


class ObjectShift(SceneEdit):
    """Every free-standing object shifted inside its (shifted) placement region, collision-free."""

    group: ClassVar[str] = "layout"
    name: ClassVar[str] = "object_shift"
    description: ClassVar[str] = "objects shifted 0.5..10 cm on their support, never into another object"
    # Version 2: level 5 was 4.1..5 cm, milder than LIBERO-plus's median layout variant of libero_object task 0
    # (its largest object displacement 8.3 cm, measured by `change`); now 8.1..10 cm (docs/reproduce.md).
    version: ClassVar[int] = 2

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        low, high = level_range(level, 0.005, 0.10)
        return {"shift_m": [round(low, 6), round(high, 6)], "seed": int(rng.integers(2**31))}

    def apply(self, scene: Scene) -> dict[str, Any]:
        m, d = scene.model, scene.data
        mujoco.mj_forward(m, d)
        geoms = collision_geoms_by_root(m)
        joints = {}
        for obj, joint in scene.movable_objects().items():
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
            joints[obj] = (jid, int(m.body_rootid[m.jnt_bodyid[jid]]))
        object_roots = {root for _, root in joints.values()}

        def boxes_of(root: int) -> np.ndarray:
            return geom_world_boxes(m, d, geoms.get(root, np.empty(0, dtype=int)))

        rng = np.random.default_rng(self.params["seed"])
        low, high = self.params["shift_m"]
        shifts: dict[str, float] = {}
        for obj in rng.permutation(sorted(scene.placement_regions())):
            obj = str(obj)
            if obj not in joints:
                continue
            jid, root = joints[obj]
            others = {r: boxes_of(r) for r in geoms if r != root}
            under = _supports(boxes_of(root), others)
            carried = any(root in _supports(boxes_of(r), {root: boxes_of(root)}) for r in object_roots if r != root)
            if not under or under & object_roots or carried:  # stacked objects stay where they are
                continue
            adr = m.jnt_qposadr[jid]
            start = d.qpos[adr : adr + 3].copy()
            obstacles = np.concatenate([b for r, b in others.items() if r not in under and len(b)])
            moved = 0.0
            for _ in range(ATTEMPTS_PER_OBJECT):
                angle, size = rng.uniform(0, 2 * np.pi), rng.uniform(low, high)
                d.qpos[adr : adr + 2] = start[:2] + size * np.array([np.cos(angle), np.sin(angle)])
                mujoco.mj_forward(m, d)
                placed = boxes_of(root)
                if _supports(placed, {r: others[r] for r in under}) and not _overlap(placed, obstacles, 0.001):
                    moved = float(size)
                    break
            else:
                d.qpos[adr : adr + 3] = start
            shifts[obj] = moved
            d.qvel[m.jnt_dofadr[jid] : m.jnt_dofadr[jid] + 6] = 0.0
        scene.forward()
        return {"shifts_m": shifts}
