"""Image corruptions: they degrade the listed cameras' frames only, graded by level, reproducibly; physics untouched."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from tlcbench.perturbations.noise import OBSERVATION_PERTURBATIONS, GaussianNoise, ImageCorruption


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


def _plain_types(value: Any) -> bool:
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain_types(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain_types(v) for v in value)
    return type(value) in (int, float, str, bool)


@pytest.fixture(scope="module")
def plain(spatial_env, rollout) -> tuple[list[dict], list[np.ndarray]]:
    observations, _, states = rollout(spatial_env, steps=2)
    return observations, states


@pytest.fixture(scope="module")
def frames(plain) -> list[np.ndarray]:
    """Real agentview frames of three consecutive steps."""
    return [obs["pixels"]["image"] for obs in plain[0]]


def test_corrupts_agentview_only_and_leaves_physics_identical(spatial_env, rollout, plain) -> None:
    params = GaussianNoise.draw(np.random.default_rng(0), level=3)
    assert params["cameras"] == ["image"]  # LIBERO-plus corrupts the agentview camera only
    noisy, _, states = rollout(GaussianNoise(spatial_env, params), steps=2)
    for a, b in zip(plain[0], noisy, strict=True):
        assert _diff(a["pixels"]["image"], b["pixels"]["image"]) > 5
        np.testing.assert_array_equal(a["pixels"]["image2"], b["pixels"]["image2"])
        for key in ("pos", "vel"):
            np.testing.assert_array_equal(a["robot_state"]["joints"][key], b["robot_state"]["joints"][key])
    for a, b in zip(plain[1], states, strict=True):
        np.testing.assert_array_equal(a, b)


def test_stored_params_reproduce_the_episode_on_both_cameras(spatial_env, rollout, plain) -> None:
    params = {**GaussianNoise.draw(np.random.default_rng(1), level=2), "cameras": ["image", "image2"]}
    first, _, _ = rollout(GaussianNoise(spatial_env, params), steps=2)
    again, _, _ = rollout(GaussianNoise(spatial_env, json.loads(json.dumps(params))), steps=2)
    for a, b, clean in zip(first, again, plain[0], strict=True):
        for key in ("image", "image2"):
            np.testing.assert_array_equal(a["pixels"][key], b["pixels"][key])
            assert _diff(a["pixels"][key], clean["pixels"][key]) > 5


@pytest.mark.parametrize("cls", OBSERVATION_PERTURBATIONS, ids=lambda c: c.name)
def test_transform_keeps_the_format_and_grows_with_the_level(spatial_env, frames, cls: type[ImageCorruption]) -> None:
    frame = frames[0]
    diffs = []
    for level in (1, 5):
        out = cls(spatial_env, cls.draw(np.random.default_rng(4), level)).transform(frame, "image")
        assert out.shape == frame.shape and out.dtype == np.uint8
        diffs.append(_diff(out, frame))
    assert 0.5 < diffs[0] < diffs[1], diffs


@pytest.mark.parametrize("cls", OBSERVATION_PERTURBATIONS, ids=lambda c: c.name)
def test_replayed_params_give_identical_frames(spatial_env, frames, cls: type[ImageCorruption]) -> None:
    params = cls.draw(np.random.default_rng(3), level=4)
    first = cls(spatial_env, params)
    outputs = [first.transform(f, "image") for f in frames]
    replay = cls(spatial_env, json.loads(json.dumps(params)))
    for frame, out in zip(frames, outputs, strict=True):
        np.testing.assert_array_equal(replay.transform(frame, "image"), out)
    first.start_episode()  # a new episode with the same params starts the same per-step randomness again
    np.testing.assert_array_equal(first.transform(frames[0], "image"), outputs[0])


def test_gaussian_noise_is_fresh_every_frame(spatial_env, frames) -> None:
    noise = GaussianNoise(spatial_env, GaussianNoise.draw(np.random.default_rng(0), level=1))
    assert not np.array_equal(noise.transform(frames[0], "image"), noise.transform(frames[0], "image"))


@pytest.mark.parametrize("cls", OBSERVATION_PERTURBATIONS, ids=lambda c: c.name)
def test_draws_are_seeded_plain_json_and_checked(cls: type[ImageCorruption]) -> None:
    for level in range(1, 6):
        params = cls.draw(np.random.default_rng(11), level)
        assert params == cls.draw(np.random.default_rng(11), level)
        assert _plain_types(params) and json.loads(json.dumps(params)) == params
        assert params["cameras"] == ["image"]
    distinct = {json.dumps(cls.draw(np.random.default_rng(seed), 3), sort_keys=True) for seed in range(5)}
    assert len(distinct) >= 3  # JPEG's integer quality may repeat; every other draw is continuous
    for level in (0, 6):
        with pytest.raises(ValueError, match="level"):
            cls.draw(np.random.default_rng(0), level)
