"""lighting: changes the rendered frames (more at higher levels) through the lights only; physics stays identical."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from tlcbench.perturbations.light import MAX_TILT_DEG, Lighting


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


@pytest.fixture(scope="module")
def runs(spatial_env, rollout) -> dict[str, Any]:
    """Plain, level 1, level 5, level 5 replayed from its stored dict, and plain again, on one env."""
    out: dict[str, Any] = {"plain": rollout(spatial_env, steps=2)}
    for level in (1, 5):
        params = Lighting.draw(np.random.default_rng(2), level)
        out[level] = (params, rollout(Lighting(spatial_env, params), steps=2))
    out["replay"] = rollout(Lighting(spatial_env, json.loads(json.dumps(out[5][0]))), steps=2)
    out["plain_again"] = rollout(spatial_env, steps=2)
    return out


def test_changes_both_cameras_more_at_level_5_and_leaves_physics_identical(runs) -> None:
    plain, _, plain_states = runs["plain"]
    for key in ("image", "image2"):
        mild = _diff(runs[1][1][0][0]["pixels"][key], plain[0]["pixels"][key])
        strong = _diff(runs[5][1][0][0]["pixels"][key], plain[0]["pixels"][key])
        assert 0.5 < mild < strong, (key, mild, strong)
    for level in (1, 5):
        for a, b in zip(plain_states, runs[level][1][2], strict=True):
            np.testing.assert_array_equal(a, b)


def test_measures_the_lights_it_set(spatial_env, runs) -> None:
    params, (_, info, _) = runs[5]
    measured = info["perturbation_measured"]
    assert len(measured["lights"]) == len(spatial_env.light_ids()) == 2
    light = measured["lights"][0]
    # LIBERO's key light: diffuse 0.8 grey, at (1, 1, 4); the edit is relative to it.
    expected = 0.8 * params["diffuse_scale"] * np.asarray(params["diffuse_color"])
    np.testing.assert_allclose(light["diffuse"], expected, atol=1e-5)
    np.testing.assert_allclose(light["pos"], np.array([1.0, 1.0, 4.0]) + params["shift"], atol=1e-5)
    assert np.isclose(np.linalg.norm(light["dir"]), 1.0)
    assert measured["castshadow"] == params["castshadow"]


def test_stored_params_reproduce_the_frames_and_nothing_leaks(spatial_env, runs) -> None:
    for a, b in zip(runs[5][1][0], runs["replay"][0], strict=True):
        for key in ("image", "image2"):
            np.testing.assert_array_equal(a["pixels"][key], b["pixels"][key])
    for a, b in zip(runs["plain"][0], runs["plain_again"][0], strict=True):  # the next episode is unlit by it
        np.testing.assert_array_equal(a["pixels"]["image"], b["pixels"]["image"])
    model = spatial_env.model  # the last (plain) episode's model has the scene's own lights
    np.testing.assert_allclose(model.light_diffuse, 0.8, rtol=1e-6)
    assert not model.light_castshadow.any()


def test_draws_are_seeded_graded_and_plain_json() -> None:
    a = Lighting.draw(np.random.default_rng(7), 3)
    assert a == Lighting.draw(np.random.default_rng(7), 3) != Lighting.draw(np.random.default_rng(8), 3)
    assert json.loads(json.dumps(a)) == a
    assert all(type(v) in (float, bool, list) for v in a.values())
    previous = 0.0
    for level in range(1, 6):
        p = Lighting.draw(np.random.default_rng(5), level)  # one seed: same signs and hue, growing size
        assert 0.2 * (level - 1) <= p["severity"] <= 0.2 * level
        assert p["tilt_deg"] == pytest.approx(MAX_TILT_DEG * p["severity"])
        assert abs(np.log(p["diffuse_scale"])) > previous  # the deviation grows with the level
        previous = abs(np.log(p["diffuse_scale"]))
    with pytest.raises(ValueError, match="level"):
        Lighting.draw(np.random.default_rng(0), 6)
