"""The measured change in the records: real LIBERO episodes, graded and official, against their unperturbed pair."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from tlcbench.bench.engine.change import image_change, paired_unperturbed, ssim
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.worker import Worker
from tlcbench.policies.baselines import ZeroPolicy

SIZE = 64
CAMERA, WRIST = "image", "image2"  # the suite's observation keys of the agentview and the wrist camera


class LookingZero(ZeroPolicy):
    """Zero actions, but it reads both cameras' first frame (so its episodes measure what changed in them)."""

    cameras = ("agentview", "robot0_eye_in_hand")

    def needs_frame(self, step: int) -> bool:
        return step == 0


def test_ssim_is_scikit_images_and_the_change_of_a_frame_to_itself_is_none() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (48, 40)).astype(float)
    b = np.clip(a + rng.normal(0, 25, a.shape), 0, 255)
    assert ssim(a, b) == pytest.approx(structural_similarity(a, b, data_range=255), abs=1e-12)
    frame = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    assert image_change(frame, frame) == {"mae": 0.0, "ssim": 1.0}
    assert image_change(np.zeros_like(frame), frame)["mae"] == pytest.approx(frame.mean(), abs=1e-4)
    with pytest.raises(ValueError, match="differ in shape"):
        image_change(frame, frame[:16])


def test_graded_episodes_carry_what_changed_against_their_unperturbed_pair() -> None:
    policy = LookingZero()
    suite = SUITES.get("libero_object")
    run = RunSpec(
        policy="zero",
        checkpoint=None,
        suite="libero_object",
        tasks={"libero_object": (0,)},
        episodes=1,
        max_steps=1,
        image_size=SIZE,
        perturbations=(("camera_pose",), ("blank_agentview",), ("paraphrase",), ("robot_init",), ("object_shift",)),
        levels=(5,),
    )
    specs = run.expand(suite, policy.identity)
    unperturbed = replace(run, perturbations=()).expand(suite, policy.identity)
    assert len(unperturbed) == 1
    worker = Worker(policy, suite)
    try:
        plain = worker.run(unperturbed[0])
        by_name = {r["perturbation"]["name"]: r for r in (worker.run(spec) for spec in specs)}
        # The unperturbed first frame the blank episode is measured against.
        blank_spec = next(s for s in specs if s.perturbation.name == "blank_agentview")
        variant, seed = paired_unperturbed(blank_spec)
    finally:
        worker.close()
    env = suite.make_env("libero_object", 0, cameras=policy.cameras, image_size=SIZE)
    try:
        obs, _ = env.reset(seed=seed, options={"init_state": 0, "render": True})
    finally:
        env.close()
    assert "change" not in plain and all(r["status"] == "ok" for r in by_name.values())
    assert variant == plain["variant"]
    assert {r["change"]["reference"] for r in by_name.values()} == {plain["variant"]}

    camera = by_name["camera_pose"]["change"]
    assert camera["pixels"][CAMERA]["mae"] > 10 and camera["pixels"][CAMERA]["ssim"] < 0.5
    assert camera["pixels"][WRIST] == {"mae": 0.0, "ssim": 1.0}  # the wrist camera does not move
    assert camera["joints_rad"] == camera["eef_m"] == camera["objects_m"] == 0.0
    # A black agentview differs from the unperturbed one by that frame's mean brightness.
    blank = by_name["blank_agentview"]["change"]["pixels"]
    assert blank[CAMERA]["mae"] == pytest.approx(float(obs["pixels"][CAMERA].mean()), abs=1e-3)
    assert blank[WRIST] == {"mae": 0.0, "ssim": 1.0}
    # A paraphrase changes nothing a camera sees: the reference reset renders the very frames of the episode.
    words = by_name["paraphrase"]["change"]
    assert all(c == {"mae": 0.0, "ssim": 1.0} for c in words["pixels"].values()) and words["joints_rad"] == 0.0
    robot = by_name["robot_init"]["change"]
    assert robot["joints_rad"] > 0.2 and robot["eef_m"] > 0.01 and robot["pixels"][WRIST]["mae"] > 5
    layout = by_name["object_shift"]["change"]
    assert layout["objects_m"] > 0.02 and layout["joints_rad"] == 0.0


def test_official_variants_are_measured_against_their_base_tasks_episode() -> None:
    policy = LookingZero()
    suite = SUITES.get("libero_plus_object")
    # Of libero_object task 0: a language, a camera and a layout variant (its own scene and init state).
    indices = {"language": 1042, "camera": 646, "layout": 1839}
    run = RunSpec(
        policy="zero",
        checkpoint=None,
        suite="libero_plus_object",
        tasks={"libero_plus_object": tuple(indices.values())},
        episodes=1,
        max_steps=1,
        image_size=SIZE,
    )
    worker = Worker(policy, suite)
    try:
        records = {r["official"]["category"]: r for r in (worker.run(s) for s in run.expand(suite, policy.identity))}
    finally:
        worker.close()
    assert set(records) == set(indices)
    for record in records.values():
        assert record["status"] == "ok"
        assert record["change"]["reference"] == record["official"]["base_variant"]
    # Every LIBERO-plus view is rounded to 4 decimals: a language variant's agentview is all but unchanged.
    assert 0 < records["language"]["change"]["pixels"][CAMERA]["mae"] < 2
    assert records["camera"]["change"]["pixels"][CAMERA]["mae"] > 10
    assert records["layout"]["change"]["objects_m"] > 0.02  # its own init state moves the objects
