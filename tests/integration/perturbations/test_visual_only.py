"""The privileged-state scripted expert sees no pixels: visual perturbations must not change its outcome."""

from __future__ import annotations

import numpy as np
import pytest

from tlcbench.bench.engine.episodes import EpisodeSpec, PerturbationSpec, RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.rollout import run_episode
from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.policies.scripted import ScriptedExpert

VISUAL = ["camera_pose", "lighting", "table_texture", "gaussian_noise"]


class _PairedSeeds(EpisodeSpec):
    """A perturbed episode with the env and policy seeds of its unperturbed one (as an official variant pairs).

    LIBERO's reset places the objects from the env seed before the init state overwrites them, and the constraint
    solver's warm start that placement leaves reaches the episode's physics (measured on MuJoCo 3.2.3, libero_object
    task 1: 3.5e-5 in qpos after 122 steps between two env seeds): the same physics is asked of the same seeds."""

    unperturbed: EpisodeSpec | None = None

    def seeds(self) -> tuple[np.random.SeedSequence, np.random.SeedSequence, np.random.SeedSequence]:
        assert self.unperturbed is not None
        env, _, policy = self.unperturbed.seeds()
        return env, super().seeds()[1], policy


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
            from tlcbench.bench.engine.registry import PERTURBATIONS

            group = PERTURBATIONS.get(name).group
            ep = _PairedSeeds(**{**episode.__dict__, "perturbation": PerturbationSpec(group, name, 5, 0)})
            object.__setattr__(ep, "unperturbed", episode)
        record = run_episode(env, policy, ep, task)
        return record, env.sim.get_state().flatten()

    yield run
    env.close()


def test_same_outcome_with_and_without_visual_perturbations(expert_run) -> None:
    plain, plain_state = expert_run(None)
    assert plain["status"] == "ok" and plain["success"]
    for name in VISUAL:
        record, state = expert_run(name)
        assert record["status"] == "ok", record["error"]
        assert record["perturbation"]["name"] == name and record["perturbation"]["params"]
        assert (record["success"], record["steps"]) == (plain["success"], plain["steps"]), name
        np.testing.assert_array_equal(state, plain_state, err_msg=name)
