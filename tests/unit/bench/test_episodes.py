"""Episode identity and seeding: stable keys, policy-free variants, per-episode seeds, deterministic order."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tlcbench.bench.engine.episodes import EpisodeSpec, PerturbationSpec, RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.policies.base import PolicyIdentity

ZERO = PolicyIdentity("zero")
OBJECT = "libero_object"


def episode(**changes: object) -> EpisodeSpec:
    fields: dict = {
        "suite": OBJECT,
        "task_id": 0,
        "task_name": "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "instruction": "pick up the alphabet soup and place it in the basket",
        "init_state": 0,
        "perturbation": PerturbationSpec(),
        "seed": 0,
        "max_steps": 280,
        "policy": ZERO,
    }
    return EpisodeSpec(**{**fields, **changes})


@pytest.fixture(scope="module")
def suite():
    return SUITES.get(OBJECT)


def run_spec(**changes: object) -> RunSpec:
    fields: dict = {"policy": "zero", "checkpoint": None, "suite": OBJECT, "tasks": {OBJECT: (3, 1)}, "episodes": 3}
    return RunSpec(**{**fields, **changes})


IN_ANOTHER_PROCESS = """
import json, sys
from tlcbench.bench.engine.episodes import EpisodeSpec, PerturbationSpec
from tlcbench.policies.base import PolicyIdentity
e = EpisodeSpec(**json.loads(sys.argv[1]), perturbation=PerturbationSpec(), policy=PolicyIdentity("zero"))
print(json.dumps([e.key, e.variant, e.env_seed()]))
"""


def test_keys_and_seeds_are_the_same_in_another_python_process() -> None:
    e = episode()
    plain = {
        k: getattr(e, k) for k in ("suite", "task_id", "task_name", "instruction", "init_state", "seed", "max_steps")
    }
    # Another hash seed: nothing in the identity may come from hash().
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    done = subprocess.run(
        [sys.executable, "-c", IN_ANOTHER_PROCESS, json.dumps(plain)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert json.loads(done.stdout) == [e.key, e.variant, e.env_seed()]


def test_identity_is_pinned_so_old_run_folders_keep_resuming() -> None:
    # If this changes, every existing run folder silently re-runs from scratch: change it only on purpose.
    e = episode()
    assert (e.variant, e.key) == ("3f672cfde7021359", "ba0ffe1ae2eb1489")


def test_every_outcome_field_changes_the_key_and_variant() -> None:
    base = episode()
    changed = [
        episode(init_state=1),
        episode(task_id=1),
        episode(seed=1),
        episode(max_steps=20),
        episode(image_size=128),
        episode(perturbation=PerturbationSpec("camera", "orbit", 2, 0)),
        episode(perturbation=PerturbationSpec("camera", "orbit", 2, 1)),
    ]
    assert len({base.key, *(e.key for e in changed)}) == 1 + len(changed)
    assert len({base.variant, *(e.variant for e in changed)}) == 1 + len(changed)


def test_variant_ignores_the_policy_and_key_does_not() -> None:
    zero = episode()
    others = [
        episode(policy=PolicyIdentity("random")),
        episode(policy=PolicyIdentity("zero", checkpoint="ckpt/a")),
        episode(policy=PolicyIdentity("zero", config_digest="abc")),
    ]
    assert {e.variant for e in others} == {zero.variant}  # every policy meets the same episode
    assert len({zero.key, *(e.key for e in others)}) == 4
    # ... and so the same seeds: the scene a policy meets does not depend on which policy it is.
    assert [s.generate_state(2).tolist() for s in others[0].seeds()] == [
        s.generate_state(2).tolist() for s in zero.seeds()
    ]


def test_seeds_are_independent_per_episode_and_per_purpose() -> None:
    episodes = [episode(init_state=i, seed=s) for i in range(5) for s in (0, 1)]
    env_seeds = {e.env_seed() for e in episodes}
    policy_states = {tuple(e.seeds()[2].generate_state(4)) for e in episodes}
    assert len(env_seeds) == len(policy_states) == len(episodes)
    env, perturbation, policy = (tuple(s.generate_state(4)) for s in episodes[0].seeds())
    assert len({env, perturbation, policy}) == 3
    # A policy's generator drawn from its seed gives different actions in different episodes.
    draws = [np.random.default_rng(e.seeds()[2]).uniform(size=3).tolist() for e in episodes[:2]]
    assert draws[0] != draws[1]


def test_expand_order_is_part_then_task_as_selected_then_init_state(suite) -> None:
    episodes = run_spec().expand(suite, ZERO)
    assert [(e.suite, e.task_id, e.init_state) for e in episodes] == [
        (OBJECT, 3, 0),
        (OBJECT, 3, 1),
        (OBJECT, 3, 2),
        (OBJECT, 1, 0),
        (OBJECT, 1, 1),
        (OBJECT, 1, 2),
    ]
    assert run_spec().expand(suite, ZERO) == episodes  # deterministic
    assert len({e.key for e in episodes}) == len(episodes)
    tasks = suite.tasks(OBJECT)
    assert episodes[0].task_name == tasks[3].name and episodes[0].instruction == tasks[3].instruction
    assert {e.max_steps for e in episodes} == {280}  # the protocol's limit (openpi's) unless overridden
    assert {e.max_steps for e in run_spec(max_steps=7).expand(suite, ZERO)} == {7}


def test_expand_of_a_composite_suite_follows_its_parts() -> None:
    paper = SUITES.get("libero")
    spec = run_spec(suite="libero", tasks={part: (0,) for part in paper.parts}, episodes=1)
    assert [e.suite for e in spec.expand(paper, ZERO)] == list(paper.parts)
    assert len(run_spec(tasks=None, episodes=1).expand(SUITES.get(OBJECT), ZERO)) == 10  # None: all tasks


def test_run_spec_dict_is_the_json_identity_without_execution_details() -> None:
    spec = run_spec()
    as_dict = spec.to_dict()
    assert json.loads(json.dumps(as_dict)) == as_dict
    assert set(as_dict) == {
        "policy", "checkpoint", "suite", "tasks", "episodes", "seed", "max_steps", "image_size",
        "perturbations", "levels", "variants", "grid", "protocol",
    }  # fmt: skip
    assert as_dict["tasks"] == {OBJECT: [3, 1]}
    assert run_spec(tasks={OBJECT: [3, 1]}) == spec  # lists and tuples make the same spec


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"episodes": 0}, "episodes must be in 1..50, got 0"),
        ({"episodes": 51}, "episodes must be in 1..50, got 51"),
        ({"max_steps": 0}, "max steps must be at least 1, got 0"),
        ({"seed": -1}, "seed must be non-negative, got -1"),
        ({"tasks": {OBJECT: (1, 1)}}, "task id(s) 1 of libero_object given twice"),
    ],
)
def test_run_spec_refuses_bad_values(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        run_spec(**changes)


def test_out_of_range_task_names_the_valid_range(suite) -> None:
    with pytest.raises(ValueError, match=r"task id 10 out of range for libero_object: valid 0\.\.9"):
        run_spec(tasks={OBJECT: (0, 10)}).expand(suite, ZERO)
