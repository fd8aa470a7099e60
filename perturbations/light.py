"""Lighting changes (group `light`): one coherent change of the scene's own lights, graded by severity.

`lighting` draws a severity `s` inside the level's fifth of [0, 1] and, scaled by it, a change of every component
LIBERO-plus varies and a few more: diffuse intensity and colour, light direction and position, specular, ambient,
shadows and the headlight. The params are relative to the scene's own values (factors, angles, offsets), so one
dict means the same change in any scene; `apply` returns the absolute values it set. It touches only model fields
that the renderer reads (`light_*`, `vis.headlight`) and calls `scene.forward()` for the moved lights, so physics
is unchanged::

    params = Lighting.draw(np.random.default_rng(0), level=4)
    env = Lighting(LiberoTaskEnv("libero_spatial", 0), params)
    obs, info = env.reset(seed=0, options={"init_state": 0})  # info["perturbation_measured"]["lights"]
"""

from __future__ import annotations

import colorsys
from typing import Any, ClassVar

import numpy as np

from tlcbench.perturbations.base import SceneEdit, check_level, level_range
from tlcbench.perturbations.scene import Scene

__all__ = ["SCENE_PERTURBATIONS", "Lighting"]

# Deviations at severity 1 (level 5's upper end); each component's size is severity x its maximum.
MAX_DIM = 5.0  # diffuse down to 1/5 ...
MAX_BRIGHTEN = 2.2  # ... or up to 2.2x (the default lights already sum to ~2x the headlight)
MAX_SATURATION = 0.6  # colour tint of the diffuse light (HSV saturation)
MAX_SPECULAR = 4.0  # specular x/÷ 4
MAX_AMBIENT = 0.15  # grey ambient added per light (the default is 0)
MAX_TILT_DEG = 40.0  # light direction tilted (LIBERO's spot lights have a 45 deg cutoff)
MAX_SHIFT_M = 1.5  # light position moved horizontally
MAX_HEADLIGHT = 3.0  # headlight diffuse/ambient x/÷ 3


def _signed_log_factor(rng: np.random.Generator, s: float, down: float, up: float) -> float:
    """A factor >1 or <1 (equal odds) whose log is s times the log of the largest allowed change."""
    return float(up**s) if rng.random() < 0.5 else float(down**-s)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about unit `axis` by `angle` radians (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


class Lighting(SceneEdit):
    """Change diffuse intensity and colour, direction and position, specular, ambient, shadows and headlight.

    Params (all relative to the scene's own lights, applied identically to each):
    `severity` (0..1), `diffuse_scale`, `diffuse_color` [r, g, b] (max 1), `specular_scale`, `ambient_add`,
    `tilt_deg` and `tilt_azimuth_deg` (the light directions tip towards this world azimuth), `shift` [dx, dy, dz] m,
    `castshadow` (bool), `headlight_scale`.

    >>> params = Lighting.draw(np.random.default_rng(0), level=1)
    >>> 0.0 <= params["severity"] <= 0.2
    True
    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = Lighting(LiberoTaskEnv("libero_goal", 3), params)
    """

    group: ClassVar[str] = "light"
    name: ClassVar[str] = "lighting"
    description: ClassVar[str] = "light intensity, colour, direction, specular, ambient, shadows, headlight"

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        s = float(rng.uniform(*level_range(level, 0.0, 1.0)))
        color = colorsys.hsv_to_rgb(float(rng.uniform()), MAX_SATURATION * s, 1.0)
        heading = float(rng.uniform(0, 2 * np.pi))
        shift = MAX_SHIFT_M * s * np.array([np.cos(heading), np.sin(heading), 0.0])
        return {
            "severity": s,
            "diffuse_scale": _signed_log_factor(rng, s, MAX_DIM, MAX_BRIGHTEN),
            "diffuse_color": [float(c) for c in color],
            "specular_scale": _signed_log_factor(rng, s, MAX_SPECULAR, MAX_SPECULAR),
            "ambient_add": float(MAX_AMBIENT * s * rng.uniform(0.5, 1.0)),
            "tilt_deg": float(MAX_TILT_DEG * s),
            "tilt_azimuth_deg": float(rng.uniform(0, 360)),
            "shift": [float(v) for v in shift],
            # Shadows are off in LIBERO; the stronger the level, the likelier they are switched on.
            "castshadow": bool(rng.random() < s),
            "headlight_scale": _signed_log_factor(rng, s, MAX_HEADLIGHT, MAX_HEADLIGHT),
        }

    def apply(self, scene: Scene) -> dict[str, Any]:
        p = self.params
        m = scene.model  # the current episode's model: the suite restored it, so edits never accumulate
        azimuth = np.deg2rad(p["tilt_azimuth_deg"])
        # Tipping towards azimuth a = rotating about the horizontal axis perpendicular to it.
        tilt = _rotation(np.array([-np.sin(azimuth), np.cos(azimuth), 0.0]), np.deg2rad(p["tilt_deg"]))
        color = np.asarray(p["diffuse_color"], dtype=float)
        lights = []
        for i in scene.light_ids():
            m.light_diffuse[i] = np.clip(m.light_diffuse[i] * p["diffuse_scale"] * color, 0.0, None)
            m.light_specular[i] = np.clip(m.light_specular[i] * p["specular_scale"], 0.0, 1.0)
            m.light_ambient[i] = np.clip(m.light_ambient[i] + p["ambient_add"], 0.0, 1.0)
            direction = tilt @ m.light_dir[i]
            m.light_dir[i] = direction / np.linalg.norm(direction)
            m.light_pos[i] = m.light_pos[i] + np.asarray(p["shift"], dtype=float)
            m.light_castshadow[i] = bool(p["castshadow"])
            lights.append(
                {
                    field: [round(float(v), 6) for v in getattr(m, f"light_{field}")[i]]
                    for field in ("diffuse", "specular", "ambient", "pos", "dir")
                }
            )
        head = m.vis.headlight
        head.diffuse = np.clip(np.asarray(head.diffuse) * p["headlight_scale"], 0.0, 1.0)
        head.ambient = np.clip(np.asarray(head.ambient) * p["headlight_scale"], 0.0, 1.0)
        scene.forward()  # light_pos/light_dir reach the renderer through the derived light_xpos/light_xdir
        headlight = {"diffuse": [float(v) for v in head.diffuse], "ambient": [float(v) for v in head.ambient]}
        return {"lights": lights, "headlight": headlight, "castshadow": bool(p["castshadow"])}


SCENE_PERTURBATIONS: tuple[type[SceneEdit], ...] = (Lighting,)
