"""The libero_plus_* suites in the real LIBERO scenes: each official variant re-created, records that audit it."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.support.cli import run_tlcbench
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.perturbing import episode_params, wrap
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.bench.suites.libero_plus_plan import select_variants
from tlcbench.bench.suites.libero_plus_variants import load_pruned_init
from tlcbench.policies.base import PolicyIdentity

PART = "libero_plus_spatial"
SUITE = SUITES.get(PART)
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _first(category: str, base_task_id: int = 0, where=lambda v: True) -> int:
    for v in SUITE.variants(PART):
        if v.category == category and SUITE.base_task(PART, v.index).task_id == base_task_id and where(v):
            return v.index
    raise AssertionError(f"no {category} variant")


def _episode(index: int, robot_init: str = "official", prompt: str = "clean", seed: int = 0):
    spec = RunSpec(policy="zero", checkpoint=None, suite=PART, tasks={PART: (index,)}, episodes=1, seed=seed,
                   robot_init=robot_init, prompt=prompt)  # fmt: skip
    (episode,) = spec.expand(SUITE, PolicyIdentity("zero"))
    return episode


def _reset(env: LiberoTaskEnv, episode) -> tuple[object, dict, dict, list]:
    params = episode_params(episode.perturbation, episode.seeds()[1])
    wrapped = wrap(env, episode.perturbation.parts, params)
    obs, info = wrapped.reset(seed=episode.env_seed(), options={"init_state": 0, "render": True})
    return wrapped, obs, info, params


@pytest.fixture(scope="module")
def base_env() -> Iterator[LiberoTaskEnv]:
    """libero_spatial task 0, both cameras at 96x96: the scene every non-layout variant of it shares."""
    env = SUITE.make_env(PART, _first("camera"), image_size=96)
    yield env
    env.close()


def _camera(env: LiberoTaskEnv, name: str) -> tuple[np.ndarray, np.ndarray]:
    cid = env.sim.model.camera_name2id(name)
    return np.array(env.model.cam_pos[cid]), np.array(env.model.cam_quat[cid])


def test_camera_variant_moves_the_agentview_only(base_env) -> None:
    clean = _episode(_first("robot", where=lambda v: v.params["initstate"] == 1))  # default view, rounded
    _, clean_obs, *_ = _reset(base_env, clean)
    wrist_clean = _camera(base_env, "robot0_eye_in_hand")
    index = _first("camera", where=lambda v: v.params["view"][1] == 15)  # 15 deg higher, 11+ deg around
    episode = _episode(index)
    _, obs, info, params = _reset(base_env, episode)
    pos, quat = _camera(base_env, "agentview")
    assert np.allclose(pos, params[0]["pos"]) and np.allclose(quat, params[0]["quat"])
    wrist = _camera(base_env, "robot0_eye_in_hand")
    assert np.array_equal(wrist[0], wrist_clean[0]) and np.array_equal(wrist[1], wrist_clean[1])
    assert np.abs(obs["pixels"]["image"].astype(int) - clean_obs["pixels"]["image"]).mean() > 10
    assert info["reset"] == "soft"  # variants of one base task share the compiled scene


def test_robot_init_official_pulls_toward_the_pose_held_holds(base_env) -> None:
    index = _first("robot", where=lambda v: v.params["initstate"] > 400)  # 0.5 rad away from the rest pose
    distances, starts = {}, {}
    for mode in ("official", "held"):
        episode = _episode(index, robot_init=mode)
        assert episode.official["robot_init"] == mode
        _, _, info, params = _reset(base_env, episode)
        target = np.asarray(params[1]["joints"])
        q = base_env.data.qpos[base_env.robot_joint_qpos_indexes()]
        distances[mode] = float(np.linalg.norm(q - target))
        measured = info["perturbation_measured"]
        assert measured["distance_to_pose_rad"] == pytest.approx(distances[mode])
        starts[mode] = float(np.linalg.norm(np.asarray(measured["joints_after_init"]) - target))
    # Official (LIBERO-plus's own env): the init state put the recorded arm pose back, 0.5 rad from the variant's
    # pose, but the controller was built at that pose: settling pulls the arm a good part of the way toward it.
    assert starts["official"] == pytest.approx(0.5, abs=0.05)
    covered = 1 - distances["official"] / starts["official"]
    assert 0.15 < covered < 0.7, covered  # measured: 0.56
    assert starts["held"] < 1e-9 and distances["held"] < 0.05


def test_noise_variant_corrupts_the_agentview_seeded_per_episode(base_env) -> None:
    index = _first("noise", where=lambda v: 33 <= v.params["noise"] <= 40)  # fog, severity 3+
    episode = _episode(index)
    frames = []
    for _ in range(2):
        wrapped, obs, _, params = _reset(base_env, episode)
        assert params[1]["kind"] == "fog" and params[1]["severity"] >= 3 and "seed" in params[1]
        base_env.request_frame(True)
        frames.append((obs, wrapped.step(NOOP)[0]))
    # The same episode without its noise: the same scene, camera pose and env seed.
    camera_only = wrap(base_env, ["liberoplus_camera"], [params[0]])
    clean_obs, _ = camera_only.reset(seed=episode.env_seed(), options={"init_state": 0, "render": True})
    (first, stepped), (again, stepped_again) = frames
    assert np.array_equal(first["pixels"]["image"], again["pixels"]["image"])  # replay: same seed, same fog
    assert np.array_equal(stepped["pixels"]["image"], stepped_again["pixels"]["image"])
    assert not np.array_equal(first["pixels"]["image"], stepped["pixels"]["image"])  # a fresh map every frame
    assert np.array_equal(first["pixels"]["image2"], clean_obs["pixels"]["image2"])  # the wrist camera is clean
    assert np.abs(first["pixels"]["image"].astype(int) - clean_obs["pixels"]["image"]).mean() > 10


def test_prompts_clean_by_default_leaky_on_request(base_env) -> None:
    index = _first("camera")
    variant = SUITE.variant(PART, index)
    _, _, clean_info, _ = _reset(base_env, _episode(index))
    assert clean_info["instruction"] == SUITE.base_task(PART, index).instruction
    _, _, leaky_info, _ = _reset(base_env, _episode(index, prompt="leaky"))
    assert leaky_info["instruction"] == variant.name.replace("_", " ")
    assert "view" in leaky_info["instruction"]
    language = _first("language")
    _, _, info, params = _reset(base_env, _episode(language))
    assert info["instruction"] == params[-1]["instruction"] != SUITE.base_task(PART, language).instruction


def test_layout_variant_builds_its_own_scene_and_init_state() -> None:
    index = _first("layout", where=lambda v: v.kind == "level" and v.params["level"] == 5)
    variant = SUITE.variant(PART, index)
    assert SUITE.scene_key(PART, index) != SUITE.scene_key(PART, _first("camera"))
    env = SUITE.make_env(PART, index, cameras=())
    try:
        _, _, info, _ = _reset(env, _episode(index))
        row = load_pruned_init(variant.init_file)[0]
        assert env.sim.get_state().flatten().shape == row.shape
        moved = info["perturbation_measured"]["object_positions"]
        base_env = LiberoTaskEnv("libero_spatial", 0, cameras=())
        try:
            base_env.reset(seed=0, options={"init_state": 0})
            base = {o: base_env.data.xpos[base_env._env.env.obj_body_id[o]] for o in moved}
        finally:
            base_env.close()
        shifts = [np.linalg.norm(np.asarray(moved[o][:2]) - base[o][:2]) for o in moved]
        assert max(shifts) > 0.01  # level 5: the regions moved by centimetres
    finally:
        env.close()


def test_selection_by_index_category_and_sample() -> None:
    spec = RunSpec(policy="zero", checkpoint=None, suite="libero_plus", episodes=1, categories=("camera", "noise"),
                   sample=40, seed=3)  # fmt: skip
    suite = SUITES.get("libero_plus")
    chosen = select_variants(spec, suite)
    assert len(chosen.variants) == 40 and {v.category for _, v in chosen.variants} == {"camera", "noise"}
    assert len({part for part, _ in chosen.variants}) == 4  # stratified by suite too
    again = select_variants(RunSpec(**{**spec.__dict__}), suite)
    assert [v.name for _, v in again.variants] == [v.name for _, v in chosen.variants]
    other_seed = select_variants(RunSpec(**{**spec.__dict__, "seed": 4}), suite)
    assert [v.name for _, v in other_seed.variants] != [v.name for _, v in chosen.variants]
    everything = select_variants(RunSpec(policy="zero", checkpoint=None, suite="libero_plus", episodes=1), suite)
    assert everything.coverage() == "7,045 of 10,030 variants"


def test_scripted_expert_outcome_unchanged_by_camera_noise_language(tmp_path: Path) -> None:
    """The expert acts on simulator state: camera, noise and language variants pair exactly with the base."""
    indices = [_first(c, base_task_id=1) for c in ("camera", "noise", "language")]
    official = tmp_path / "official"
    result = run_tlcbench("run", "--policy", "scripted", "--suite", PART, "--tasks", ",".join(map(str, indices)),
                          "--out", str(official))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "coverage: 3 of 2,402 LIBERO-plus variants" in result.stdout
    base = tmp_path / "base"
    result = run_tlcbench("run", "--policy", "scripted", "--suite", "libero_spatial", "--tasks", "1",
                          "--episodes", "1", "--out", str(base))  # fmt: skip
    assert result.returncode == 0, result.stderr
    (reference,) = [json.loads(line) for line in (base / "episodes.jsonl").read_text().splitlines()]
    records = [json.loads(line) for line in (official / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["task_id"] for r in records) == sorted(indices)
    for record in records:
        assert record["official"]["base_variant"] == reference["variant"]
        assert (record["success"], record["steps"]) == (reference["success"], reference["steps"]), record["task_name"]
        assert record["official"]["variant"] == record["task_name"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--suite", PART, "--tasks", "2402"], "out of range for libero_plus_spatial: valid 0..2401"),
        (["--suite", PART, "--category", "lighting"], "unknown category 'lighting'"),
        (["--suite", "libero_spatial", "--category", "camera"], "only apply to the benchmark suites"),
        (["--suite", PART, "--episodes", "3"], "one episode each"),
        (["--suite", PART, "--robot-init", "hold"], "valid: held, official"),
        (["--suite", PART, "--perturb", "camera"], "leave out --perturb"),
    ],
)
def test_bad_input_is_one_line_and_nothing_is_written(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "run"
    result = run_tlcbench("run", "--policy", "zero", *args, "--out", str(out))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not out.exists()
