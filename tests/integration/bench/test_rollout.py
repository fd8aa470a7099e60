"""One real LIBERO episode per test: the record fields, the step limit, and harness failures as errors."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from tlcbench.bench.core.record import RECORD_FIELDS
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.rollout import run_episode
from tlcbench.policies.baselines import ZeroPolicy


class NaNPolicy(ZeroPolicy):
    """Returns a NaN action on the third step."""

    def reset(self, seed: np.random.SeedSequence, task: Any) -> None:
        self.calls = 0

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        self.calls += 1
        action = super().act(observation, instruction)
        if self.calls == 3:
            action[0] = np.nan
        return action


class CrashingPolicy(ZeroPolicy):
    """Raises as a buggy model would."""

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        raise RuntimeError("boom")


@pytest.fixture(scope="module")
def suite():
    return SUITES.get("libero_object")


@pytest.fixture(scope="module")
def env(suite):
    env = suite.make_env("libero_object", 0, cameras=(), max_steps=6)
    yield env
    env.close()


@pytest.fixture(scope="module")
def spec(suite):
    run = RunSpec(policy="zero", checkpoint=None, suite="libero_object", tasks={"libero_object": (0,)}, max_steps=6)
    return run.expand(suite, ZeroPolicy().identity)[1]


def test_a_zero_policy_runs_to_the_step_limit_and_fills_every_field(env, suite, spec) -> None:
    task = suite.tasks("libero_object")[0]
    record = run_episode(env, ZeroPolicy(), spec, task)
    assert set(record) >= set(RECORD_FIELDS)
    assert json.loads(json.dumps(record)) == record
    assert record["status"] == "ok" and record["error"] is None
    assert (record["success"], record["steps"]) == (False, 6)
    assert (record["key"], record["variant"], record["init_state"]) == (spec.key, spec.variant, 1)
    assert record["policy"] == {"name": "zero", "checkpoint": None, "config_digest": ""}
    assert record["perturbation"] == {"group": "none", "name": "none", "level": 0, "params": {}}
    assert record["instruction"] == record["policy_instruction"] == task.instruction
    assert 0 < record["sim_s"] <= record["wall_s"]


def test_a_nan_action_is_a_harness_error_not_a_failure(env, suite, spec) -> None:
    record = run_episode(env, NaNPolicy(), spec, suite.tasks("libero_object")[0])
    assert (record["status"], record["error"], record["success"]) == ("error", "policy: non-finite action", False)
    assert record["error_kind"] == "policy"  # the policy's own fault: never run again
    assert record["steps"] == 2  # the NaN action never reached the simulator


def test_a_policy_exception_is_recorded_with_its_type(env, suite, spec) -> None:
    record = run_episode(env, CrashingPolicy(), spec, suite.tasks("libero_object")[0])
    assert (record["status"], record["error"], record["success"]) == ("error", "policy: RuntimeError: boom", False)
