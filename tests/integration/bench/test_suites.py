"""The LIBERO suite env: LeRobot's observation contract, lazy cameras, seeding, the Scene handle."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from tlcbench.bench.engine.registry import SUITES, UnknownNameError
from tlcbench.bench.suites.libero import MAX_STEPS, LiberoTaskEnv, SimulationUnstableError, suite_tasks
from tlcbench.perturbations.scene import Scene

NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


@pytest.fixture(scope="module")
def camera_env() -> Iterator[LiberoTaskEnv]:
    env = LiberoTaskEnv("libero_object", 0, image_size=128, render_every_step=False)  # as the harness builds it
    yield env
    env.close()


def test_rendered_observation_follows_lerobot_contract(camera_env: LiberoTaskEnv) -> None:
    obs, info = camera_env.reset(seed=0, options={"init_state": 0, "render": True})
    assert set(obs) == {"pixels", "robot_state"}
    assert set(obs["pixels"]) == {"image", "image2"}  # agentview, eye-in-hand
    for image in obs["pixels"].values():
        assert image.shape == (128, 128, 3) and image.dtype == np.uint8
        assert image.std() > 5  # a real scene, not a placeholder
    state = obs["robot_state"]
    assert state["eef"]["pos"].shape == (3,) and state["eef"]["quat"].shape == (4,)
    assert state["eef"]["mat"].shape == (3, 3)
    assert state["gripper"]["qpos"].shape == (2,) and state["joints"]["pos"].shape == (7,)
    assert camera_env.observation_space["pixels"]["image"].shape == (128, 128, 3)
    # A freshly built scene is not compiled a second time: the first reset is already a soft one.
    assert info == {"is_success": False, "instruction": camera_env.task.instruction, "reset": "soft"}


def test_unrendered_step_leaves_no_image_and_requested_one_matches_eager(camera_env: LiberoTaskEnv) -> None:
    camera_env.reset(seed=3, options={"init_state": 1})
    lazy = []
    for t in range(4):
        camera_env.request_frame(t == 3)
        obs, *_ = camera_env.step(NOOP)
        lazy.append(obs)
    assert all("pixels" not in o for o in lazy[:3])
    camera_env.reset(seed=3, options={"init_state": 1})
    for _ in range(4):
        camera_env.request_frame(True)
        eager, *_ = camera_env.step(NOOP)
    for key in ("image", "image2"):
        np.testing.assert_array_equal(lazy[3]["pixels"][key], eager["pixels"][key])
    np.testing.assert_array_equal(lazy[3]["robot_state"]["joints"]["pos"], eager["robot_state"]["joints"]["pos"])


@pytest.fixture(scope="module")
def state_env() -> Iterator[LiberoTaskEnv]:
    env = LiberoTaskEnv("libero_spatial", 0, cameras=(), privileged=True)
    yield env
    env.close()


def _sim_state(env: LiberoTaskEnv) -> np.ndarray:
    return env.sim.get_state().flatten()


def test_same_seed_same_initial_state_and_init_states_differ(state_env: LiberoTaskEnv) -> None:
    obs_a, _ = state_env.reset(seed=7, options={"init_state": 2})
    a = _sim_state(state_env)
    state_env.reset(seed=7, options={"init_state": 2})
    np.testing.assert_array_equal(a, _sim_state(state_env))
    state_env.reset(seed=7, options={"init_state": 3})
    assert not np.allclose(a, _sim_state(state_env))
    assert "pixels" not in obs_a  # no camera asked for, none built


def test_same_seed_same_scene_whatever_ran_before() -> None:
    # LIBERO's drawer samplers used to pile up on every hard reset, so the scene drifted with the episode count.
    env = LiberoTaskEnv("libero_spatial", 4, cameras=())
    try:
        env.reset(seed=11, options={"init_state": 3})
        first = _sim_state(env)
        env.reset(seed=12, options={"init_state": 5})
        env.reset(seed=11, options={"init_state": 3})
        np.testing.assert_array_equal(first, _sim_state(env))
    finally:
        env.close()


def test_privileged_state_and_goal(state_env: LiberoTaskEnv) -> None:
    obs, _ = state_env.reset(seed=0, options={"init_state": 0})
    priv = obs["privileged"]
    assert priv["goal"] == [["on", "akita_black_bowl_1", "plate_1"]]
    bowl = priv["objects"]["akita_black_bowl_1"]
    size = bowl["hi"] - bowl["lo"]
    assert 0.09 < size[0] < 0.12 and 0.09 < size[1] < 0.12  # LIBERO's black bowl is ~10.7 cm wide
    assert np.all(bowl["lo"][:2] < bowl["pos"][:2]) and np.all(bowl["pos"][:2] < bowl["hi"][:2])
    assert priv["objects"]["wooden_cabinet_1"]["fixture"]


def test_scene_handle_and_step_limit(state_env: LiberoTaskEnv) -> None:
    assert isinstance(state_env, Scene)
    state_env.reset(seed=0, options={"init_state": 0})
    assert "agentview" in state_env.camera_names()
    assert "akita_black_bowl_1" in state_env.movable_objects()
    assert len(state_env.robot_joint_qpos_indexes()) == 7
    assert state_env.max_steps == MAX_STEPS["libero_spatial"] == 220  # the published protocol's (openpi's)
    truncated = False
    for _ in range(state_env.max_steps):
        *_, terminated, truncated, _ = state_env.step(NOOP)
        if truncated:
            break
    assert truncated and not terminated


def test_a_diverging_simulation_raises_instead_of_going_on(state_env: LiberoTaskEnv) -> None:
    state_env.reset(seed=0, options={"init_state": 0})
    state_env.data.qvel[:] = np.nan
    with pytest.raises(SimulationUnstableError, match="unstable"):
        state_env.step(NOOP)
    state_env.reset(seed=0, options={"init_state": 0})  # a reset builds a fresh simulation
    state_env.step(NOOP)


def test_bad_init_state_and_camera_are_refused(state_env: LiberoTaskEnv) -> None:
    with pytest.raises(ValueError, match=r"0\.\.49"):
        state_env.reset(seed=0, options={"init_state": 50})
    with pytest.raises(ValueError, match="agentview"):
        LiberoTaskEnv("libero_spatial", 0, cameras=("frontview",))


def test_suite_registry_covers_the_paper_suites() -> None:
    assert {"libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90", "libero"} <= set(SUITES.names())
    paper = SUITES.get("libero")
    assert paper.parts == ("libero_object", "libero_spatial", "libero_goal", "libero_10")
    assert len(suite_tasks("libero_90")) == 90
    with pytest.raises(UnknownNameError, match="did you mean 'libero_goal'"):
        SUITES.get("libero_gaol")


def test_a_bare_env_carries_images_every_step_and_the_suites_env_renders_lazily() -> None:
    bare = LiberoTaskEnv("libero_spatial", 0, image_size=64)  # as a plain Gymnasium user makes it
    harness = SUITES.get("libero_spatial").make_env("libero_spatial", 0, image_size=64)
    try:
        for env, renders in ((bare, True), (harness, False)):
            obs, _ = env.reset(seed=0, options={"init_state": 0})
            observations = [obs] + [env.step(NOOP)[0] for _ in range(2)]
            assert [("pixels" in o) for o in observations] == [renders] * 3
        assert bare.observation_space.contains(bare.step(NOOP)[0])
    finally:
        bare.close()
        harness.close()


def test_every_built_in_suite_meets_the_suite_contract() -> None:
    from tlcbench.bench.suites.protocol import Suite

    for name in SUITES.names():
        suite = SUITES.get(name)
        assert isinstance(suite, Suite), name
        assert suite.name == name and suite.parts and suite.description
        for part in suite.parts:
            assert suite.tasks(part) and suite.max_steps(part) > 0
