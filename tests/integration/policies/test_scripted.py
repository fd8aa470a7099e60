"""The privileged-state scripted expert: it solves pick-and-place tasks and refuses the others up front."""

from __future__ import annotations

import numpy as np
import pytest

from tlcbench.bench.suites.libero import LiberoTaskEnv, suite_tasks
from tlcbench.policies.base import UnsupportedTaskError
from tlcbench.policies.scripted import ScriptedExpert, supported_placements


def _episode(env: LiberoTaskEnv, policy: ScriptedExpert, init_state: int) -> tuple[bool, int]:
    policy.reset(np.random.SeedSequence(init_state), env.task)
    obs, _ = env.reset(seed=init_state, options={"init_state": init_state})
    for step in range(1, env.max_steps + 1):
        obs, _, terminated, truncated, _ = env.step(policy.act(obs, env.task.instruction))
        assert "pixels" not in obs  # it sees no pixels, so nothing is rendered for it
        if terminated or truncated:
            return terminated, step
    return False, env.max_steps


def test_solves_a_libero_object_task_without_pixels() -> None:
    policy = ScriptedExpert()
    assert policy.cameras == () and not any(policy.needs_frame(t) for t in range(300))
    env = LiberoTaskEnv("libero_object", 2, cameras=(), privileged=True)
    try:
        success, steps = _episode(env, policy, init_state=7)
    finally:
        env.close()
    assert success, policy.events
    assert steps < env.max_steps


def test_refuses_goals_that_need_more_than_pick_and_place() -> None:
    goal = suite_tasks("libero_goal")
    supported = [t.task_id for t in goal if supported_placements(t) is not None]
    # 0 opens a drawer, 3 needs the drawer opened first, 5 pushes a plate, 7 turns on the stove.
    assert supported == [1, 2, 4, 6, 8, 9]
    policy = ScriptedExpert()
    with pytest.raises(UnsupportedTaskError, match="needs more than pick-and-place"):
        policy.check_task(goal[0])
    policy.check_task(goal[8])  # put the bowl on the plate


def test_plans_the_placements_of_a_two_object_task() -> None:
    task = suite_tasks("libero_10")[0]
    assert supported_placements(task) == [
        ("alphabet_soup_1", "basket_1_contain_region"),
        ("tomato_sauce_1", "basket_1_contain_region"),
    ]


def test_takes_no_checkpoint() -> None:
    with pytest.raises(ValueError, match="no --checkpoint"):
        ScriptedExpert(checkpoint="some/weights")
