"""LIBERO-plus's agentview poses and robot init poses, recomputed from a variant's name (LIBERO_PLUS.md).

Camera: LIBERO-plus rebuilds the agentview pose of every scene from a hard-coded base pose of its problem class:
elevation about the horizontal line through (x=0, z=0.8) (only if non-zero), azimuth about the world z axis
(always, even by 0 deg), a dolly move from the pivot (0, 0, 0.8), then yaw and pitch of the camera itself. Every
rotation is a world-frame left multiplication of the quaternion, and pos and quat are rounded to 4 decimals after
each step that runs; so even an unperturbed LIBERO-plus camera differs from base LIBERO's by up to 5e-5::

    pose = agentview_pose("LIBERO_Tabletop_Manipulation", (11, 15, 100, 0, 0))
    pose.pos, pose.quat    # (0.4186, 0.0814, 1.7532), (0.6048, 0.197, 0.239, 0.7337) before normalising

Robot: `initstate_k` replaces the Panda's rest pose by q0 + m_k * u_k, u_k the k-th of 500 unit directions drawn
after a legacy `np.random.seed(42)`, m_k = 0.1 rad for k 1-100, 0.2 for 101-200, ..., 0.5 for 401-500.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

__all__ = ["CameraPose", "agentview_pose", "robot_init_qpos"]

PIVOT = np.array([0.0, 0.0, 0.8])
_TABLETOP_QUAT = (0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349)
_FLOOR_QUAT = (0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979)
# Base agentview pose (pos, quat wxyz) per BDDL problem class, as LIBERO-plus hard-codes them.
BASE_POSES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float]]] = {
    "LIBERO_Tabletop_Manipulation": ((0.6586131746834771, 0.0, 1.6103500240372423), _TABLETOP_QUAT),
    "LIBERO_Kitchen_Tabletop_Manipulation": ((0.6586131746834771, 0.0, 1.6103500240372423), _TABLETOP_QUAT),
    "LIBERO_Floor_Manipulation": ((0.8965773716836134, 5.216182733499864e-07, 0.65), _FLOOR_QUAT),
    "LIBERO_Living_Room_Tabletop_Manipulation": ((0.6065773716836134, 0.0, 0.96), _FLOOR_QUAT),
    "LIBERO_Study_Tabletop_Manipulation": ((0.4586131746834771, 0.0, 1.6103500240372423), _TABLETOP_QUAT),
}
ROBOT_REST_QPOS = np.array([0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.2267522, np.pi / 4])


@dataclass(frozen=True)
class CameraPose:
    """An agentview pose as LIBERO-plus writes it into the scene (quat wxyz, not normalised yet)."""

    pos: tuple[float, ...]
    quat: tuple[float, ...]

    def normalised_quat(self) -> tuple[float, ...]:
        q = np.asarray(self.quat, dtype=float)
        return tuple(float(v) for v in q / np.linalg.norm(q))


def _axis_quat(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    # cos/sin of the half angle as given (not reduced mod 360), so the sign matches the composition upstream.
    half = np.radians(degrees) / 2
    return np.array([np.cos(half), *(np.sin(half) * np.asarray(axis, dtype=float))])


def _turn(quat: np.ndarray, by: np.ndarray) -> np.ndarray:
    """World-frame rotation `by` applied to orientation `quat` (by * quat); the rounded input is normalised first,
    as LIBERO-plus's rotation library does."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, by, quat / np.linalg.norm(quat))
    return out


def _rotate(vec: np.ndarray, by: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(vec, dtype=float), by)
    return out


def _rounded(values: np.ndarray) -> np.ndarray:
    return np.array([round(float(v), 4) for v in values])


def agentview_pose(problem: str, view: tuple[int, ...] | list[int]) -> CameraPose:
    """The agentview pose LIBERO-plus gives a scene of BDDL problem class `problem` for `view`.

    `view` = (azimuth, elevation, distance percent, yaw, pitch) as the variant name writes them (degrees; angles
    above 180 are negative ones mod 360, which the rotations treat alike).
    """
    if problem not in BASE_POSES:
        raise ValueError(f"no LIBERO-plus camera for problem class '{problem}'; known: {', '.join(BASE_POSES)}")
    azimuth, elevation, distance, yaw, pitch = (int(v) for v in view)
    base_pos, base_quat = BASE_POSES[problem]
    pos, quat = np.array(base_pos), np.array(base_quat)
    if elevation:
        tilt = _axis_quat((0.0, 1.0, 0.0), -elevation)
        pos = _rounded(PIVOT + _rotate(pos - PIVOT, tilt))
        quat = _rounded(_turn(quat, tilt))
    spin = _axis_quat((0.0, 0.0, 1.0), azimuth)
    pos, quat = _rounded(_rotate(pos, spin)), _rounded(_turn(quat, spin))
    if distance != 100:
        pos = _rounded(PIVOT + (pos - PIVOT) * (distance / 100))
    if yaw:
        quat = _rounded(_turn(quat, _axis_quat((0.0, 0.0, 1.0), yaw)))
    if pitch:
        quat = _rounded(_turn(quat, _axis_quat((0.0, 1.0, 0.0), -pitch)))
    return CameraPose(tuple(float(v) for v in pos), tuple(float(v) for v in quat))


@cache
def _robot_init_table() -> np.ndarray:
    # The legacy global-state generator of LIBERO-plus's robot table, kept local so nothing else is reseeded.
    legacy = np.random.RandomState(42)
    directions = legacy.randn(500, 7)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    magnitudes = np.repeat([0.1, 0.2, 0.3, 0.4, 0.5], 100)[:, None]
    return np.round(ROBOT_REST_QPOS + directions * magnitudes, 8)


def robot_init_qpos(initstate: int) -> list[float]:
    """The Panda's initial joint pose of `initstate_k` (k 1..500), as LIBERO-plus's robot classes declare it."""
    if not 1 <= initstate <= 500:
        raise ValueError(f"LIBERO-plus robot init states are 1..500, got {initstate}")
    return [float(v) for v in _robot_init_table()[initstate - 1]]
