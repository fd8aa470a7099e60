"""Reusing the compiled scene between episodes: the same episodes as a hard reset, and a worker flat in memory."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.perturbing import draw_params, wrap
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.worker import Worker
from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.bench.suites.model_snapshot import ModelSnapshot
from tlcbench.perturbations.base import SceneEdit
from tlcbench.policies.base import PolicyIdentity, TaskInfo

# Every scene perturbation (each edits another part of the model or the state), then none, then some again.
SCENE = ("camera_pose", "lighting", "table_texture", "floor_texture", "object_shift", "robot_init")
EPISODES = [(11, 0, ()), (12, 1, SCENE), (13, 2, ()), (14, 3, ("lighting", "table_texture")), (12, 1, SCENE)]


def _episode(env: LiberoTaskEnv, seed: int, init_state: int, names: tuple[str, ...], steps: int = 12) -> dict:
    """Reset under `names`, then `steps` random actions with a frame every 4 steps: what a policy would meet."""
    wrapped = wrap(env, names, draw_params(names, 4, np.random.SeedSequence(seed))) if names else env
    obs, info = wrapped.reset(seed=seed, options={"init_state": init_state, "render": True})
    start = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy(), "frames": obs["pixels"]}
    model = ModelSnapshot(env.model)
    texels = env.model.tex_data.copy()
    rng = np.random.default_rng(seed)
    trajectory = []
    for t in range(steps):
        env.request_frame(t % 4 == 3)
        obs, *_ = wrapped.step(rng.uniform(-1, 1, 7))
        trajectory.append((env.data.qpos.copy(), obs.get("pixels")))
    return {"reset": info["reset"], "start": start, "model": model, "texels": texels, "trajectory": trajectory}


@pytest.fixture(scope="module")
def envs() -> Iterator[tuple[LiberoTaskEnv, LiberoTaskEnv]]:
    # libero_goal: drawers and a stove (fixtures LIBERO re-places from the global random state), textured table.
    reused = LiberoTaskEnv("libero_goal", 2, render_every_step=False)  # frames only where asked, as in a run
    rebuilt = LiberoTaskEnv("libero_goal", 2, reuse_scene=False, render_every_step=False)
    yield reused, rebuilt
    reused.close()
    rebuilt.close()


def _assert_frames_equal(a: dict | None, b: dict | None) -> None:
    assert (a is None) == (b is None)
    for key in a or {}:
        np.testing.assert_array_equal(a[key], b[key])


def test_reused_scene_gives_the_episodes_of_a_hard_reset(envs: tuple[LiberoTaskEnv, LiberoTaskEnv]) -> None:
    reused, rebuilt = envs
    for i, (seed, init_state, names) in enumerate(EPISODES):
        soft, hard = _episode(reused, seed, init_state, names), _episode(rebuilt, seed, init_state, names)
        assert (soft["reset"], hard["reset"]) == ("soft", "hard")  # a freshly built scene needs no recompile
        # The initial state, every model parameter and texel, the first frames and the trajectory.
        np.testing.assert_array_equal(soft["start"]["qpos"], hard["start"]["qpos"])
        np.testing.assert_array_equal(soft["start"]["qvel"], hard["start"]["qvel"])
        assert soft["model"].differences(hard["model"]) == []
        assert np.array_equal(soft["texels"], hard["texels"]), f"episode {i}: textures differ"
        _assert_frames_equal(soft["start"]["frames"], hard["start"]["frames"])
        for (q_soft, f_soft), (q_hard, f_hard) in zip(soft["trajectory"], hard["trajectory"], strict=True):
            np.testing.assert_array_equal(q_soft, q_hard)
            _assert_frames_equal(f_soft, f_hard)
    # The perturbed episodes really changed the scene: otherwise the equalities above would prove nothing.
    plain, perturbed = _episode(reused, 12, 1, ()), _episode(reused, 12, 1, SCENE)
    assert plain["model"].differences(perturbed["model"])
    assert not np.array_equal(plain["start"]["frames"]["image"], perturbed["start"]["frames"]["image"])
    assert not np.array_equal(plain["texels"], perturbed["texels"])


class _NewGeometry(SceneEdit):
    """Stands for an edit a parameter restore can't undo (e.g. added distractor bodies)."""

    name = "new_geometry"
    needs_rebuild = True

    def apply(self, scene: Any) -> dict[str, Any]:
        return {}


def test_an_edit_that_needs_a_rebuild_recompiles_this_scene_and_the_next(
    envs: tuple[LiberoTaskEnv, LiberoTaskEnv],
) -> None:
    reused, _ = envs
    resets = []
    for env in (reused, _NewGeometry(reused, {}), reused, reused):
        resets.append(env.reset(seed=1, options={"init_state": 0})[1]["reset"])
    assert resets[1:] == ["hard", "hard", "soft"]


class _FirstFramePolicy:
    """Looks at the first frame of each episode and then acts at random (the worker and env are the real ones)."""

    name = "first_frame"
    cameras = ("agentview",)
    needs_privileged_state = False
    identity = PolicyIdentity("first_frame")

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self._rng = np.random.default_rng(seed)

    def needs_frame(self, step: int) -> bool:
        return step == 0

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        return self._rng.uniform(-1, 1, 7)

    def check_task(self, task: TaskInfo) -> None:
        pass

    def close(self) -> None:
        pass


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def test_a_worker_stays_flat_in_memory_over_many_episodes() -> None:
    # A hard reset leaks ~30 MB of GL memory: the 60 episodes measured would grow the process by 1.8 GB, against the
    # 40 MB allowed (200 episodes before 2026-12-18: 75 s, for no more power to see a leak of that size).
    spec = RunSpec(
        policy="first_frame", checkpoint=None, suite="libero_object", tasks={"libero_object": (0,)},
        episodes=20, max_steps=2, perturbations=(("lighting",), ("table_texture",)), levels=(2, 5),
    )  # fmt: skip
    episodes = spec.expand(SUITES.get("libero_object"), _FirstFramePolicy.identity)
    assert len(episodes) == 80
    worker = Worker(_FirstFramePolicy(), SUITES.get("libero_object"))
    try:
        rss = []
        for i, episode in enumerate(episodes):
            record = worker.run(episode)
            assert record["status"] == "ok", record["error"]
            if i in (19, len(episodes) - 1):
                rss.append(_rss_mb())
    finally:
        worker.close()
    assert rss[1] - rss[0] < 40, f"memory grew {rss[1] - rss[0]:.0f} MB over 60 episodes"
