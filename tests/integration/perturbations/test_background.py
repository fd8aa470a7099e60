"""table/floor/wall textures: repaint exactly the surface's own texture, visibly and graded; physics stays identical."""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
import pytest

from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.perturbations.background import (
    PATTERNS,
    SCENE_PERTURBATIONS,
    FloorTexture,
    SurfaceTexture,
    TableTexture,
    WallTexture,
)


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


def _texture_digests(env: LiberoTaskEnv) -> dict[str, int]:
    """A checksum of every texture of the live model, by texture name."""
    m = env.model
    ends = [*m.tex_adr[1:], m.tex_data.size]
    return {
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TEXTURE, t) or str(t): zlib.crc32(m.tex_data[m.tex_adr[t] : ends[t]])
        for t in range(m.ntex)
    }


def _run(env: Any, rollout: Any) -> dict[str, Any]:
    observations, info, states = rollout(env, steps=1)
    return {"obs": observations, "info": info, "states": states, "textures": _texture_digests(env.unwrapped)}


@pytest.fixture(scope="module")
def spatial_runs(spatial_env, rollout) -> dict[Any, dict[str, Any]]:
    """On libero_spatial: plain, table level 1 and 5, table 5 replayed from its dict, walls 5, plain again."""
    runs = {"plain": _run(spatial_env, rollout)}
    for level in (1, 5):
        runs[level] = _run(TableTexture(spatial_env, TableTexture.draw(np.random.default_rng(0), level)), rollout)
    stored = json.loads(json.dumps(TableTexture.draw(np.random.default_rng(0), 5)))
    runs["replay"] = _run(TableTexture(spatial_env, stored), rollout)
    runs["walls"] = _run(WallTexture(spatial_env, WallTexture.draw(np.random.default_rng(1), 5)), rollout)
    runs["plain_again"] = _run(spatial_env, rollout)
    return runs


@pytest.fixture(scope="module")
def floor_runs(rollout) -> Iterator[dict[str, dict[str, Any]]]:
    """On libero_object, a floor scene without a table: plain, floor level 5, table level 5."""
    env = LiberoTaskEnv("libero_object", 0, image_size=96)
    runs = {"plain": _run(env, rollout)}
    runs["floor"] = _run(FloorTexture(env, FloorTexture.draw(np.random.default_rng(2), 5)), rollout)
    runs["table"] = _run(TableTexture(env, TableTexture.draw(np.random.default_rng(3), 5)), rollout)
    yield runs
    env.close()


def _assert_repaints_only(run: dict, plain: dict, textures: set[str], min_diff: float) -> None:
    changed = {name for name, digest in run["textures"].items() if digest != plain["textures"][name]}
    assert changed == textures, changed
    assert run["info"]["perturbation_measured"]["textures"] == sorted(textures)
    assert _diff(run["obs"][0]["pixels"]["image"], plain["obs"][0]["pixels"]["image"]) > min_diff
    for a, b in zip(plain["states"], run["states"], strict=True):
        np.testing.assert_array_equal(a, b)


def test_table_repaints_the_table_top_only_more_at_level_5(spatial_runs) -> None:
    plain = spatial_runs["plain"]
    _assert_repaints_only(spatial_runs[1], plain, {"tex-table"}, min_diff=0.5)
    _assert_repaints_only(spatial_runs[5], plain, {"tex-table"}, min_diff=5)
    for key in ("image", "image2"):
        mild = _diff(spatial_runs[1]["obs"][0]["pixels"][key], plain["obs"][0]["pixels"][key])
        strong = _diff(spatial_runs[5]["obs"][0]["pixels"][key], plain["obs"][0]["pixels"][key])
        assert mild < strong, (key, mild, strong)
    assert spatial_runs[5]["info"]["perturbation_measured"]["surface"] == "table"


def test_walls_repaint_the_wall_texture_only(spatial_runs) -> None:
    _assert_repaints_only(spatial_runs["walls"], spatial_runs["plain"], {"tex-wall"}, min_diff=0.5)


def test_stored_params_reproduce_the_frames_and_nothing_leaks(spatial_runs) -> None:
    for a, b in zip(spatial_runs[5]["obs"], spatial_runs["replay"]["obs"], strict=True):
        for key in ("image", "image2"):
            np.testing.assert_array_equal(a["pixels"][key], b["pixels"][key])
    assert spatial_runs["plain_again"]["textures"] == spatial_runs["plain"]["textures"]
    np.testing.assert_array_equal(
        spatial_runs["plain_again"]["obs"][0]["pixels"]["image"], spatial_runs["plain"]["obs"][0]["pixels"]["image"]
    )


def test_floor_scene_repaints_the_floor_for_floor_and_table(floor_runs) -> None:
    plain = floor_runs["plain"]
    _assert_repaints_only(floor_runs["floor"], plain, {"texplane"}, min_diff=5)
    # No table in libero_object: the table perturbation repaints the support surface, the floor.
    _assert_repaints_only(floor_runs["table"], plain, {"texplane"}, min_diff=5)
    assert floor_runs["table"]["info"]["perturbation_measured"]["surface"] == "floor"


@pytest.mark.parametrize("cls", SCENE_PERTURBATIONS, ids=lambda c: c.name)
def test_draws_are_seeded_graded_and_plain_json(cls: type[SurfaceTexture]) -> None:
    a = cls.draw(np.random.default_rng(7), 3)
    assert a == cls.draw(np.random.default_rng(7), 3) != cls.draw(np.random.default_rng(8), 3)
    assert json.loads(json.dumps(a)) == a and a["pattern"] in PATTERNS
    assert all(type(v) in (float, int, str, list) for v in a.values())
    blends = [cls.draw(np.random.default_rng(5), level)["blend"] for level in range(1, 6)]
    assert blends == sorted(blends) and blends[0] < 0.45 and blends[-1] > 0.85  # a tint at 1, a repaint at 5
    assert {cls.draw(np.random.default_rng(s), 5)["pattern"] for s in range(30)} == set(PATTERNS)
    with pytest.raises(ValueError, match="level"):
        cls.draw(np.random.default_rng(0), 0)
