"""The same episode as the field's: tlcbench's LIBERO env against the reference stack behind the published numbers.

The reference is what openpi's and OpenVLA-OFT's LIBERO clients pin: mujoco 3.2.3, robosuite 1.4.1, numpy 1.26 and
the original LIBERO code (PyPI's hf-libero 0.1.4), in an environment of its own (.venv-reference, built by
scripts/reference_env.sh; offline once built). scripts/reference_libero.py drives it in one subprocess, building each
task's env as openpi's client does, while this process runs `LiberoTaskEnv` as a default run does (256x256) with
the same seed, init state and settle steps. Compared: the first frames of one task of every suite (raw, both
cameras), the state right after the init state is set, the compiled model arrays, and open-loop replays of recorded
scripted-expert episodes (qpos and qvel at every step, the success step). See docs/fidelity.md for the numbers.

tests/data/reference_replays.npz holds the replayed episodes: the scripted expert's actions, recorded once on
tlcbench (`MUJOCO_GL=egl .venv/bin/python tests/integration/bench/test_reference_stack.py --record`), until its
first success.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support.cli import built_environment
from tlcbench.bench.core.protocols import DEFAULT_PROTOCOL, PROTOCOLS
from tlcbench.bench.engine.episode_run import EpisodeRun
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.policies.base import PolicyIdentity

ROOT = Path(__file__).parents[3]
DRIVER = ROOT / "scripts" / "reference_libero.py"
REPLAYS = ROOT / "tests" / "data" / "reference_replays.npz"
SETTLE_STEPS = 10
# The render size of a default `tlcbench run` (openpi's protocol, as the example client renders).
RENDER_SIZE = PROTOCOLS[DEFAULT_PROTOCOL].render_size
NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]  # tlcbench's and openpi's settle action
# One task of every suite: (suite, task id, init state, episode seed). Each case is one episode on each stack: its
# first frames, then the recorded expert actions replayed open loop.
CASES = (
    ("libero_spatial", 0, 0, 7),
    ("libero_object", 0, 0, 0),
    ("libero_goal", 1, 0, 42),
    ("libero_10", 0, 1, 3),
    ("libero_90", 9, 0, 2**32 + 5),  # a seed past 2**32: both stacks seed np.random with S % 2**32
)
IDS = [case[0] for case in CASES]
CAMERAS = {"agentview": "image", "robot0_eye_in_hand": "image2"}
# First frames: the same MuJoCo renders the same pixels; on mujoco 3.17 0.3-86% of pixels differed, max 26-153.
FRAME_MEAN_ABS, FRAME_MAX_ABS, FRAME_DIFFERING = 0.5, 4, 0.01
# robosuite 1.4.1 gave the Panda's link7 a collision mesh that 1.4.0 (tlcbench's) lacks: tlcbench adds it
# (bench/suites/robosuite_compat.py), so the geom lists are the same on both stacks.
LINK7_COLLISION = "robot0_link7_collision"
# Without that geom, or with a soft reset whose solver warm start differed from a hard reset's, libero_object's
# replay was 2.7e-5 apart at most over its 135 steps; every replay is bitwise now.
REPLAY_QPOS_GAP = 1e-4


def _reference_env() -> dict[str, str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("LIBERO_CONFIG_PATH", None)  # the driver finds the config folder inside the environment
    return env


@pytest.fixture(scope="module")
def reference_python() -> Path:
    """.venv-reference's interpreter (the reference LIBERO stack)."""
    return built_environment("reference_env.sh", ".venv-reference")


@dataclass
class Episode:
    """One case on one stack: frames after settling, state after set_init_state, model arrays, trajectory."""

    frames: dict[str, np.ndarray]
    init_state: np.ndarray
    set_qpos: np.ndarray
    set_qvel: np.ndarray
    model: dict[str, Any]
    qpos: np.ndarray  # row 0 after settling, row t after step t
    qvel: np.ndarray
    success: np.ndarray


@dataclass
class Comparison:
    episodes: dict[str, tuple[Episode, Episode, int]]  # suite -> (tlcbench, reference, success step recorded)
    reference_versions: dict[str, str]
    seconds: dict[str, float]


def _replay_data() -> dict[tuple[str, int, int, int], tuple[np.ndarray, int, int]]:
    """Recorded episodes by case: the actions, the success step and the key of the actions in REPLAYS."""
    with np.load(REPLAYS) as data:
        return {
            (m["suite"], m["task_id"], m["init_state"], m["seed"]): (data[f"actions_{i}"], m["success"], i)
            for i, m in enumerate(json.loads(str(data["episodes"])))
        }


def _from_npz(path: Path) -> Episode:
    with np.load(path) as data:
        return Episode(
            frames={c: data[f"frame_{c}"] for c in CAMERAS if f"frame_{c}" in data},
            init_state=data["init_state"],
            set_qpos=data["set_qpos"],
            set_qvel=data["set_qvel"],
            model={k[len("model_") :]: data[k] for k in data.files if k.startswith("model_")},
            qpos=data["qpos"],
            qvel=data["qvel"],
            success=data["success"],
        )


def _tlcbench_episode(env: Any, init_state: int, seed: int, actions: np.ndarray) -> Episode:
    """An episode on tlcbench's env as the harness runs it: first frame rendered, replayed steps not."""
    from tlcbench.bench.suites.libero import init_states

    if str(DRIVER.parent) not in sys.path:
        sys.path.insert(0, str(DRIVER.parent))
    from reference_libero import model_arrays  # the same field list, read from tlcbench's model

    captured: dict[str, np.ndarray] = {}

    def after_set_init_state(scene: Any) -> None:  # scene hooks run after set_init_state, before settling
        captured["qpos"], captured["qvel"] = np.array(scene.data.qpos), np.array(scene.data.qvel)

    obs, info = env.reset(seed=seed, options={"init_state": init_state, "render": True,
                                               "scene_hooks": [after_set_init_state]})  # fmt: skip
    frames = {camera: obs["pixels"][key] for camera, key in CAMERAS.items()}
    model = {k[len("model_") :]: v for k, v in model_arrays(env.model).items()}
    qpos, qvel, success = [np.array(env.data.qpos)], [np.array(env.data.qvel)], [info["is_success"]]
    for action in actions:
        _, _, _, _, step_info = env.step(action)
        qpos.append(np.array(env.data.qpos))
        qvel.append(np.array(env.data.qvel))
        success.append(step_info["is_success"])
    return Episode(frames, init_states(env.suite, env.task_id)[init_state], captured["qpos"], captured["qvel"], model,
                   np.stack(qpos), np.stack(qvel), np.array(success))  # fmt: skip


@pytest.fixture(scope="module")
def comparison(reference_python: Path, tmp_path_factory: pytest.TempPathFactory) -> Comparison:
    """Every case on both stacks: the reference subprocess runs while this process runs tlcbench's side."""
    from tlcbench.bench.suites.libero import LiberoSuite

    out = tmp_path_factory.mktemp("reference")
    replays = _replay_data()
    assert sorted(replays) == sorted(CASES), "tests/data/reference_replays.npz is not of CASES: record it again"
    requests = [
        {"suite": suite, "task_id": task, "init_state": init, "env_seed": seed, "camera_size": RENDER_SIZE,
         "settle_steps": SETTLE_STEPS, "settle_action": NOOP, "render_replay": False,
         "actions_npz": [str(REPLAYS), f"actions_{replays[suite, task, init, seed][2]}"],
         "out": str(out / f"{suite}.npz")}
        for suite, task, init, seed in CASES
    ]  # fmt: skip
    (out / "requests.json").write_text(json.dumps(requests))
    start = time.monotonic()
    reference = subprocess.Popen(
        [reference_python, DRIVER, out / "requests.json"],
        env=_reference_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ours: dict[str, Episode] = {}
        for suite, task, init, seed in CASES:
            # The harness's env at a default run's settings.
            env = LiberoSuite(suite, (suite,), "").make_env(suite, task, image_size=RENDER_SIZE)
            try:
                ours[suite] = _tlcbench_episode(env, init, seed, replays[suite, task, init, seed][0])
            finally:
                env.close()
        ours_done = time.monotonic() - start
        _, stderr = reference.communicate(timeout=600)
    finally:
        if reference.poll() is None:
            reference.kill()
            reference.wait()
    assert reference.returncode == 0, stderr[-4000:]
    episodes = {case[0]: (ours[case[0]], _from_npz(out / f"{case[0]}.npz"), replays[case][1]) for case in CASES}
    with np.load(out / f"{CASES[0][0]}.npz") as data:
        versions = json.loads(str(data["versions"]))
    return Comparison(episodes, versions, {"tlcbench": ours_done, "both": time.monotonic() - start})


def test_reference_is_the_field_stack(comparison: Comparison) -> None:
    """The reference really is the pinned stack, and tlcbench runs its MuJoCo."""
    import mujoco

    versions = comparison.reference_versions
    assert (versions["mujoco"], versions["robosuite"], versions["numpy"], versions["hf-libero"]) == (
        "3.2.3",
        "1.4.1",
        "1.26.4",
        "0.1.4",
    )
    assert versions["python"].startswith(("3.10.", "3.11."))
    assert mujoco.__version__ == versions["mujoco"], "tlcbench's MuJoCo is not the reference's: frames will differ"


@pytest.mark.parametrize("suite", IDS)
def test_first_frames_match(comparison: Comparison, suite: str) -> None:
    """The first frames a policy sees (after reset, init state and 10 settle steps), both cameras, raw."""
    ours, ref, _ = comparison.episodes[suite]
    for camera in CAMERAS:
        a, b = ours.frames[camera], ref.frames[camera]
        assert a.shape == b.shape == (RENDER_SIZE, RENDER_SIZE, 3) and a.dtype == b.dtype == np.uint8
        diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
        differing = float((diff.max(axis=-1) > 0).mean())
        stats = f"{camera}: mean {diff.mean():.3f}, max {diff.max()}, {differing:.1%} of pixels differ"
        assert diff.mean() < FRAME_MEAN_ABS and diff.max() <= FRAME_MAX_ABS and differing < FRAME_DIFFERING, stats


@pytest.mark.parametrize("suite", IDS)
def test_init_state_is_the_same(comparison: Comparison, suite: str) -> None:
    """The shipped init state and the simulator state right after set_init_state are bitwise the reference's."""
    ours, ref, _ = comparison.episodes[suite]
    np.testing.assert_array_equal(ours.init_state, ref.init_state)
    np.testing.assert_array_equal(ours.set_qpos, ref.set_qpos)
    np.testing.assert_array_equal(ours.set_qvel, ref.set_qvel)


@pytest.mark.parametrize("suite", IDS)
def test_compiled_models_are_equal(comparison: Comparison, suite: str) -> None:
    """Every compared model array is equal, bit for bit, geom for geom: robosuite 1.4.1's link7 collision geom
    included (tlcbench adds it to robosuite 1.4.0's Panda), texels and fixture placements too."""
    ours, ref, _ = comparison.episodes[suite]
    assert LINK7_COLLISION in set(ref.model["geom_names"])
    assert list(ours.model["geom_names"]) == list(ref.model["geom_names"])
    a, b = ours.model, ref.model
    assert a["tex_data_sha256"] == b["tex_data_sha256"]
    assert sorted(a) == sorted(b)
    unequal = [
        name
        for name in sorted(set(a) - {"names_sha256", "tex_data_sha256"})
        if np.shape(a[name]) != np.shape(b[name]) or not np.array_equal(a[name], b[name])
    ]
    assert not unequal, f"model arrays that differ: {unequal}"


@pytest.mark.parametrize("suite", IDS)
def test_replays_succeed_at_the_recorded_step(comparison: Comparison, suite: str) -> None:
    """A recorded expert episode replayed open loop: success first at the step it was recorded at, on both stacks."""
    ours, ref, recorded = comparison.episodes[suite]
    assert len(ours.qpos) == len(ref.qpos) == recorded + 1
    first = [int(np.argmax(s)) if s.any() else None for s in (ours.success, ref.success)]
    assert first == [recorded, recorded]


def _first_differing_step(ours: Episode, ref: Episode) -> int | None:
    same = [np.array_equal(a, b) and np.array_equal(c, d) for a, b, c, d in zip(ours.qpos, ref.qpos, ours.qvel,
                                                                                 ref.qvel, strict=True)]  # fmt: skip
    return None if all(same) else same.index(False)


@pytest.mark.parametrize("suite", IDS)
def test_replays_stay_close(comparison: Comparison, suite: str) -> None:
    """qpos within REPLAY_QPOS_GAP of the reference's at every step (mujoco 3.17 was 1e-3 within 60 steps of
    contact, objects 2.2 cm apart at the end)."""
    ours, ref, _ = comparison.episodes[suite]
    gap = float(np.abs(ours.qpos - ref.qpos).max())
    assert gap <= REPLAY_QPOS_GAP, f"max qpos gap {gap:.3g}, first differing step {_first_differing_step(ours, ref)}"


@pytest.mark.parametrize("suite", IDS)
def test_replays_are_bitwise_equal(comparison: Comparison, suite: str) -> None:
    """qpos and qvel bitwise the reference's at every step, from the settled state to the success step."""
    ours, ref, _ = comparison.episodes[suite]
    first = _first_differing_step(ours, ref)
    gap = float(np.abs(ours.qpos - ref.qpos).max())
    assert first is None, f"steps differ from step {first} of {len(ours.qpos) - 1}; max qpos gap {gap:.3g}"


# --------------------------------------------------------------------------------------------------------------------
# Recording the replayed episodes (run once; the file ships in tests/data)
# --------------------------------------------------------------------------------------------------------------------


def test_task_seeding_places_fixtures_as_the_reference_clients_stream(reference_python: Path, tmp_path: Path) -> None:
    """`--seeding task --seed 7`: every episode's fixtures, drawer included, are where openpi's client has them when
    it seeds its task's env once with 7 and runs init states 0, 1, 2 in order (full resets, each drawing on from
    the last); tlcbench runs them out of order, each on its own, through the run path (`EpisodeRun`)."""
    suite, task = "libero_spatial", 4  # a drawer sampler at reset, the cabinet and stove placed from the stream
    requests = [
        {"suite": suite, "task_id": task, "init_state": k, "camera_size": 64, "settle_steps": SETTLE_STEPS,
         "settle_action": NOOP, "out": str(tmp_path / f"ref{k}.npz")} | ({"env_seed": 7} if k == 0 else {})
        for k in range(3)
    ]  # fmt: skip
    (tmp_path / "requests.json").write_text(json.dumps(requests))
    reference = subprocess.Popen(
        [reference_python, DRIVER, tmp_path / "requests.json"], env=_reference_env(), stderr=subprocess.PIPE, text=True
    )
    spec = RunSpec(policy="zero", checkpoint=None, suite=suite, tasks={suite: (task,)}, episodes=3, seed=7,
                   image_size=64, seeding="task")  # fmt: skip
    episodes = spec.expand(SUITES.get(suite), PolicyIdentity("zero"))
    env = SUITES.get(suite).make_env(suite, task, image_size=64)
    try:
        ours = {}
        for episode in [episodes[2], episodes[0], episodes[1]]:
            EpisodeRun(env, episode).reset(render=True)
            ours[episode.init_state] = (np.array(env.model.body_pos), np.array(env.data.qpos))
        EpisodeRun(env, replace(episodes[1], seeding="episode")).reset(render=True)
        own_seed = np.array(env.model.body_pos)
    finally:
        env.close()
    _, stderr = reference.communicate(timeout=600)
    assert reference.returncode == 0, stderr[-4000:]
    for k, (body_pos, qpos) in ours.items():
        with np.load(tmp_path / f"ref{k}.npz") as ref:
            assert np.array_equal(body_pos, ref["model_body_pos"]), f"init state {k}: fixtures elsewhere"
            assert np.array_equal(qpos, ref["qpos"][0]), f"init state {k}: another state after settling"
    with np.load(tmp_path / "ref1.npz") as ref:
        assert not np.array_equal(own_seed, ref["model_body_pos"])  # each episode's own seed places them elsewhere


def record(path: Path = REPLAYS) -> None:
    """Run the scripted expert on tlcbench's env for each case until its first success and store its actions
    (float64, as the expert returns them)."""
    from tlcbench.bench.suites.libero import LiberoTaskEnv
    from tlcbench.policies.scripted import ScriptedExpert

    episodes, arrays = [], {}
    for i, (suite, task, init, seed) in enumerate(CASES):
        env = LiberoTaskEnv(suite, task, privileged=True, cameras=())
        policy = ScriptedExpert()
        policy.reset(np.random.SeedSequence(seed), env.task)
        obs, info = env.reset(seed=seed, options={"init_state": init})
        actions, success = [], None
        for step in range(env.max_steps):
            action = np.asarray(policy.act(obs, info["instruction"]), dtype=np.float64)
            actions.append(action)
            obs, _, _, _, step_info = env.step(action)
            if step_info["is_success"]:
                success = step + 1
                break
        env.close()
        if success is None:
            raise RuntimeError(f"the expert did not solve {suite} task {task} from init state {init}")
        arrays[f"actions_{i}"] = np.stack(actions)
        episodes.append({"suite": suite, "task_id": task, "init_state": init, "seed": seed, "success": success})
        print(f"{suite} task {task}: success at step {success}")
    np.savez_compressed(path, episodes=json.dumps(episodes), **arrays)


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(f"usage: {sys.argv[0]} --record   (writes {REPLAYS.relative_to(ROOT)})")
    os.environ.setdefault("MUJOCO_GL", "egl")
    record()
