"""Background textures (group `background`): the table, the floor or the walls repainted with a procedural texture.

Each perturbation draws a pattern (solid, checker, stripes, noise, wood-like, marble-like), two colours and a seed,
writes it into `model.tex_data` at the texture's own size, and uploads it with `scene.upload_texture`. Severity sets
how far from the original it goes: level 1 blends a low-contrast pattern a quarter of the way over the original
texture (a mild tint), level 5 replaces it by a high-contrast pattern. Only the texels of the current episode's model
change, through `scene.texture_texels`: the suite puts the originals back before the next episode::

    params = TableTexture.draw(np.random.default_rng(0), level=5)  # {"pattern": "checker", "colors": ..., ...}
    env = TableTexture(LiberoTaskEnv("libero_goal", 0), params)

The table is the material of geom `table_visual` (kitchen and plain tabletop scenes) or the textured materials of a
`*_table` fixture (living room, study, coffee table). Floor scenes (libero_object) have no table: there the table
perturbation repaints the main support surface, the floor, and records `"surface": "floor"`, so the group means the
same thing, "the surface the objects stand on", in every suite.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any, ClassVar

import cv2
import mujoco
import numpy as np

from tlcbench.perturbations.base import SceneEdit, check_level, level_range
from tlcbench.perturbations.noise import fractal_noise
from tlcbench.perturbations.scene import Scene

__all__ = ["PATTERNS", "SCENE_PERTURBATIONS", "FloorTexture", "SurfaceTexture", "TableTexture", "WallTexture"]

PATTERNS = ("solid", "checker", "stripes", "noise", "wood", "marble")
WORK_SIZE = 512  # patterns are drawn at most this large, then resized to the texture (a 2000-px floor stays fast)
_RGB = 1  # role index of the colour texture in model.mat_texid
_WALL_GEOM = re.compile(r"^wall_.*_visual$")


def _pattern(kind: str, rng: np.random.Generator, shape: tuple[int, int], cells: float, angle: float) -> np.ndarray:
    """A map in [0, 1] of shape (h, w); `cells` pattern periods across the texture."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = x / w, y / h
    along = x * np.cos(angle) + y * np.sin(angle)
    if kind == "solid":
        return np.zeros(shape, np.float32)
    if kind == "checker":
        return ((np.floor(x * cells) + np.floor(y * cells)) % 2).astype(np.float32)
    if kind == "stripes":
        return (np.sin(2 * np.pi * cells * along) > 0).astype(np.float32)
    if kind == "noise":
        return fractal_noise(rng, shape, exponent=1.2 + 8 / max(cells, 1.0))
    warp = fractal_noise(rng, shape, exponent=2.0 if kind == "marble" else 2.6)
    if kind == "wood":  # growth rings around a centre off the texture, wobbled by low-frequency noise
        rings = np.hypot(along + 0.6, 0.15 * (y - x)) * cells + 0.7 * warp
        return (rings - np.floor(rings)) ** 2
    if kind == "marble":  # thin dark veins where a noise-warped sine crosses zero
        return 1 - np.abs(np.sin(np.pi * (cells * along + 4 * warp))) ** 0.3
    raise ValueError(f"unknown pattern {kind!r}; valid: {', '.join(PATTERNS)}")


class SurfaceTexture(SceneEdit):
    """Base: repaint the textures of one surface (`surface` = table | floor | walls) with a drawn pattern.

    Params: `severity` (0..1), `pattern` (one of PATTERNS), `colors` two [r, g, b] in 0..1, `blend` (weight of the
    new texture over the original, 0..1), `cells` (pattern periods across the texture), `angle_deg`, `seed`.

    >>> params = FloorTexture.draw(np.random.default_rng(3), level=1)
    >>> params["blend"] < 0.5
    True
    """

    group: ClassVar[str] = "background"
    surface: ClassVar[str] = ""
    # 2: blend from 0.1 (was 0.25), so that level 1 changes a frame less than the median LIBERO-plus background
    # variant does (measured change, docs/reproduce.md "Severity that means harm").
    version: ClassVar[int] = 2

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        s = float(rng.uniform(*level_range(level, 0.0, 1.0)))
        hue, saturation, value = rng.uniform(0, 1), rng.uniform(0.15, 0.85), rng.uniform(0.5, 0.95)
        contrast = 0.1 + 0.9 * s  # the second colour is this much darker
        light = cv2.cvtColor(np.array([[[hue * 360, saturation, value]]], np.float32), cv2.COLOR_HSV2RGB)[0, 0]
        return {
            "severity": s,
            "pattern": str(rng.choice(PATTERNS)),
            "colors": [[float(c) for c in light], [float(c) * (1 - contrast) for c in light]],
            "blend": 0.1 + 0.9 * s,
            "cells": int(rng.integers(3, 13)),  # whole periods, so checkers tile on repeated textures
            "angle_deg": float(rng.uniform(0, 180)),
            "seed": int(rng.integers(2**31)),
        }

    def materials(self, scene: Scene) -> tuple[str, list[int]]:
        """The surface actually repainted and its material ids in the current model."""
        raise NotImplementedError

    def apply(self, scene: Scene) -> dict[str, Any]:
        m = scene.model  # the current episode's model, never one cached from an earlier reset
        surface, mats = self.materials(scene)
        textures = sorted({int(m.mat_texid[i, _RGB]) for i in mats} - {-1})
        others = {int(m.mat_texid[i, _RGB]) for i in range(m.nmat) if i not in mats}
        shared = [t for t in textures if t in others]  # repainting these would change other objects too
        rng = np.random.default_rng(int(self.params["seed"]))
        changed = []
        for tex in textures:
            if tex not in shared and self._repaint(scene, tex, rng):
                scene.upload_texture(tex)
                changed.append(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TEXTURE, tex) or str(tex))
        geoms = [g for g in range(m.ngeom) if int(m.geom_matid[g]) in set(mats)]
        # A surface no camera sees changes nothing the policy gets: the record says so (None: nothing renders).
        seen = scene.cameras_see_geoms(geoms) if changed else False
        return {
            "applied": bool(changed),
            "surface": surface,
            "textures": changed,
            "shared_skipped": len(shared),
            "seen_by_cameras": seen,
        }

    def _repaint(self, scene: Scene, tex: int, rng: np.random.Generator) -> bool:
        m = scene.model
        w, h, nc = int(m.tex_width[tex]), int(m.tex_height[tex]), int(m.tex_nchannel[tex])
        if nc < 3 or m.tex_type[tex] == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
            return False
        texels = scene.texture_texels(tex)
        # A cube texture given as six stacked faces gets the same face six times; otherwise one image.
        faces = 6 if m.tex_type[tex] == mujoco.mjtTexture.mjTEXTURE_CUBE and h == 6 * w else 1
        face_h = h // faces
        scale = min(1.0, WORK_SIZE / max(face_h, w))
        small = (max(2, round(face_h * scale)), max(2, round(w * scale)))
        p = self.params
        shape = _pattern(p["pattern"], rng, small, float(p["cells"]), np.deg2rad(p["angle_deg"]))[..., None]
        light, dark = (np.asarray(c, np.float32) * 255 for c in p["colors"])
        painted = np.clip(light * (1 - shape) + dark * shape + 0.5, 0, 255).astype(np.uint8)
        # Colour at the working size, then one uint8 resize and blend: full-size float passes cost ~1 s at 2000 px.
        flat = cv2.INTER_NEAREST if p["pattern"] in ("checker", "stripes") else cv2.INTER_LINEAR
        painted = np.tile(cv2.resize(painted, (w, face_h), interpolation=flat), (faces, 1, 1))
        blend = float(p["blend"])
        texels[..., :3] = cv2.addWeighted(np.ascontiguousarray(texels[..., :3]), 1 - blend, painted, blend, 0.0)
        return True


def _geom_materials(m: Any, keep: Callable[[str], bool]) -> list[int]:
    """Material ids of the geoms whose name passes `keep`."""
    names = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom))
    return sorted({int(m.geom_matid[g]) for g, n in enumerate(names) if keep(n) and m.geom_matid[g] >= 0})


def _floor(m: Any) -> list[int]:
    return _geom_materials(m, lambda n: n == "floor")


class TableTexture(SurfaceTexture):
    """Repaint the table top (in floor scenes without a table: the floor, the surface the objects stand on).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = TableTexture(LiberoTaskEnv("libero_spatial", 0), TableTexture.draw(np.random.default_rng(0), level=3))
    """

    name: ClassVar[str] = "table_texture"
    description: ClassVar[str] = "table top (or the floor where there is no table) repainted procedurally"
    surface: ClassVar[str] = "table"

    def materials(self, scene: Scene) -> tuple[str, list[int]]:
        m = scene.model
        top = _geom_materials(m, lambda n: n == "table_visual")
        if top:
            return "table", top
        tables = {b for b in range(m.nbody) if re.search(r"(^|_)table$", self._body(m, b))}
        fixture = sorted(
            {int(m.geom_matid[g]) for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] in tables} - {-1}
        )
        fixture = [i for i in fixture if m.mat_texid[i, _RGB] >= 0]
        return ("table", fixture) if fixture else ("floor", _floor(m))

    @staticmethod
    def _body(m: Any, b: int) -> str:
        return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""


class FloorTexture(SurfaceTexture):
    """Repaint the floor (geom `floor`).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = FloorTexture(LiberoTaskEnv("libero_object", 0), FloorTexture.draw(np.random.default_rng(0), level=3))
    """

    name: ClassVar[str] = "floor_texture"
    description: ClassVar[str] = "floor repainted procedurally"
    surface: ClassVar[str] = "floor"

    def materials(self, scene: Scene) -> tuple[str, list[int]]:
        return "floor", _floor(scene.model)


class WallTexture(SurfaceTexture):
    """Repaint the room's walls (geoms `wall_*_visual`; wall pictures and backdrops stay).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = WallTexture(LiberoTaskEnv("libero_10", 0), WallTexture.draw(np.random.default_rng(0), level=3))
    """

    name: ClassVar[str] = "wall_texture"
    description: ClassVar[str] = "walls repainted procedurally"
    surface: ClassVar[str] = "walls"

    def materials(self, scene: Scene) -> tuple[str, list[int]]:
        return "walls", _geom_materials(scene.model, lambda n: bool(_WALL_GEOM.match(n)))


SCENE_PERTURBATIONS: tuple[type[SceneEdit], ...] = (TableTexture, FloorTexture, WallTexture)
