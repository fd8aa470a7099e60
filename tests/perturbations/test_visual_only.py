"""The privileged-state scripted expert sees no pixels: visual perturbations must not change its outcome."""

from __future__ import annotations

import numpy as np
import pytest

from tlcbench.bench.episodes import PerturbationSpec, RunSpec
from tlcbench.bench.registry import SUITES
from tlcbench.bench.rollout import run_episode
from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.policies.scripted import ScriptedExpert

VISUAL = ["camera_pose", "lighting", "table_texture", "gaussian_noise"]


@pytest.fixture(scope="module")
def expert_run():
    suite = SUITES.get("libero_object")
    policy = ScriptedExpert()
    spec = RunSpec(policy="scripted", checkpoint=None, suite="libero_object", tasks={"libero_object": (1,)}, episodes=1)
    (episode,) = spec.expand(suite, policy.identity)
    env = LiberoTaskEnv("libero_object", 1, cameras=(), privileged=True)
    task = suite.tasks("libero_object")[1]

    def run(name: str | None) -> tuple[dict, np.ndarray]:
        ep = episode
        if name is not None:
            from tlcbench.bench.registry import PERTURBATIONS

            group = PERTURBATIONS.get(name).group
            ep = type(episode)(**{**episode.__dict__, "perturbation": PerturbationSpec(group, name, 5, 0)})
        record = run_episode(env, policy, ep, task)
        return record, env.sim.get_state().flatten()

    yield run
    env.close()


@pytest.mark.slow
def test_same_outcome_with_and_without_visual_perturbations(expert_run) -> None:
    plain, plain_state = expert_run(None)
    assert plain["status"] == "ok" and plain["success"]
    for name in VISUAL:
        record, state = expert_run(name)
        assert record["status"] == "ok", record["error"]
        assert record["perturbation"]["name"] == name and record["perturbation"]["params"]
        assert (record["success"], record["steps"]) == (plain["success"], plain["steps"]), name
        np.testing.assert_array_equal(state, plain_state, err_msg=name)
