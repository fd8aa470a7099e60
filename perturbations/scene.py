"""The Scene handle: the narrow, simulator-neutral object a perturbation acts on.

It lives here because it is what perturbations need; suites in `tlcbench.bench` implement it (LIBERO does, another
MuJoCo suite can too) so every scene perturbation works unchanged on any suite that provides it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "PlacementRegion",
    "Scene",
    "collision_geoms_by_root",
    "geom_corners",
    "geom_world_boxes",
    "object_start_positions",
]

_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def collision_geoms_by_root(model: mujoco.MjModel) -> dict[int, npt.NDArray[Any]]:
    """Root body id (an object, a fixture, the robot) -> indexes of its collision geoms."""
    collides = np.flatnonzero((model.geom_contype != 0) | (model.geom_conaffinity != 0))
    roots = model.body_rootid[model.geom_bodyid[collides]]
    return {int(r): collides[roots == r] for r in np.unique(roots)}


def geom_corners(model: mujoco.MjModel, data: mujoco.MjData, geoms: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """World positions (n, 8, 3) of the corners of each geom's local bounding box."""
    aabb = model.geom_aabb[geoms]  # (n, 6): local center, half-size
    local = aabb[:, None, :3] + aabb[:, None, 3:] * _CORNERS[None]
    rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
    corners: npt.NDArray[Any] = np.einsum("nij,nkj->nki", rot, local) + data.geom_xpos[geoms][:, None, :]
    return corners


def geom_world_boxes(model: mujoco.MjModel, data: mujoco.MjData, geoms: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """World-frame axis-aligned bounds (n, 2, 3) of each geom."""
    if not len(geoms):
        return np.empty((0, 2, 3))
    world = geom_corners(model, data, geoms)
    return np.stack([world.min(axis=1), world.max(axis=1)], axis=1)


@dataclass(frozen=True)
class PlacementRegion:
    """An axis-aligned box (world frame) inside which an object may be placed."""

    name: str
    center: npt.NDArray[Any]  # (3,)
    half_size: npt.NDArray[Any]  # (3,)


@runtime_checkable
class Scene(Protocol):
    """Live handles on the current simulation. Never cache them across resets: a hard reset rebuilds the sim.

    Model edits need no undo of their own: a suite either rebuilds the model or restores its parameters before the
    next episode (textures excepted: see `texture_texels`). Mesh and collision geometry are not restored: a
    perturbation that edits them sets `needs_rebuild` (see perturbations.base.SceneEdit)."""

    @property
    def model(self) -> mujoco.MjModel:
        """The raw `mujoco.MjModel` of the current episode."""

    @property
    def data(self) -> mujoco.MjData:
        """The raw `mujoco.MjData` of the current episode."""

    def forward(self) -> None:
        """Recompute derived quantities after editing positions, camera poses or lights."""

    def camera_names(self) -> list[str]:
        """Named cameras of the scene (e.g. agentview, robot0_eye_in_hand)."""

    def light_ids(self) -> list[int]:
        """Indices of the scene's lights in `model.light_*` (the headlight is `model.vis.headlight`)."""

    def movable_objects(self) -> dict[str, str]:
        """Object name -> its free joint name, for objects a layout perturbation may move."""

    def placement_regions(self) -> dict[str, PlacementRegion]:
        """Object name -> the region it was sampled in."""

    def robot_joint_qpos_indexes(self) -> list[int]:
        """qpos indexes of the arm joints."""

    def resync_controller(self, joint_qpos: npt.NDArray[Any]) -> None:
        """Make the controller hold `joint_qpos` as its new rest pose (after editing the arm joints)."""

    def start_controller_at(self, joint_qpos: npt.NDArray[Any]) -> None:
        """Give the arm's controller the state a reset with the arm at `joint_qpos` gives it (its cached state, goal
        and nullspace target), without moving the arm: LIBERO-plus's robot init, whose init state then moves the
        arm back while the controller keeps that pose."""

    def cameras_see_geoms(self, geom_ids: list[int]) -> bool | None:
        """Whether a camera the episode renders sees any of these geoms now (None: nothing renders)."""

    def texture_texels(self, texture_id: int) -> npt.NDArray[Any]:
        """The writable (height, width, channels) texels of a texture in `model.tex_data`.

        Edit texels only through this view: a suite that reuses its compiled scene between episodes keeps the
        originals and puts them back before the next episode (direct writes to `tex_data` would leak)."""

    def upload_texture(self, texture_id: int) -> None:
        """Push edited texels of `model.tex_data` to the GL context (no-op when nothing renders)."""

    def end_effector_pos(self) -> npt.NDArray[Any]:
        """World position of the end-effector site."""


def object_start_positions(scene: Scene) -> dict[str, list[float]]:
    """Where each movable object is now (world xyz, 0.01 mm): what a layout's record says about its start."""
    import mujoco

    m, d = scene.model, scene.data
    starts = {}
    for obj, joint in scene.movable_objects().items():
        adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)]
        starts[obj] = [round(float(v), 5) for v in d.qpos[adr : adr + 3]]
    return starts
