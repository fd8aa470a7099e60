"""camera_pose: moves the agentview camera only; physics and the wrist view are untouched."""

from __future__ import annotations

import numpy as np

from tlcbench.perturbations.camera import CameraPose


def test_changes_agentview_only_and_physics_stays_identical(spatial_env, rollout) -> None:
    plain, _, plain_states = rollout(spatial_env)
    params = CameraPose.draw(np.random.default_rng(1), level=3)
    moved, info, moved_states = rollout(CameraPose(spatial_env, params))
    for a, b in zip(plain, moved, strict=True):
        # The view holds for the whole episode, not only its first frame.
        assert np.abs(b["pixels"]["image"].astype(int) - a["pixels"]["image"]).mean() > 10
        np.testing.assert_array_equal(a["pixels"]["image2"], b["pixels"]["image2"])  # the wrist camera stays
    for a, b in zip(plain_states, moved_states, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(info["perturbation_measured"]["camera_pos"]) == 3


def test_stored_params_reproduce_the_frames(spatial_env, rollout) -> None:
    params = CameraPose.draw(np.random.default_rng(2), level=5)
    first, _, _ = rollout(CameraPose(spatial_env, params), steps=1)
    again, _, _ = rollout(CameraPose(spatial_env, dict(params)), steps=1)
    np.testing.assert_array_equal(first[1]["pixels"]["image"], again[1]["pixels"]["image"])


def test_draws_are_seeded_and_graded() -> None:
    a = CameraPose.draw(np.random.default_rng(7), 2)
    assert a == CameraPose.draw(np.random.default_rng(7), 2)
    assert a != CameraPose.draw(np.random.default_rng(8), 2)
    for level in range(1, 6):
        p = CameraPose.draw(np.random.default_rng(level), level)
        assert 15 * (level - 1) <= abs(p["azimuth_deg"]) <= 15 * level
        assert 1 + 0.2 * (level - 1) <= p["distance_scale"] <= 1 + 0.2 * level
