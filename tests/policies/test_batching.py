"""Batched plans on the CPU run each vision tower once per episode: the same calls an episode makes alone."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from tlcbench.bench.registry import POLICIES
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.batching import per_episode_calls
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.tiny import INSTRUCTIONS, TinyEncoders, tiny_settings

TASK = TaskInfo("libero_object", 0, "synthetic", INSTRUCTIONS[0])


def test_per_episode_calls_split_episode_major_rows_and_restore_the_method() -> None:
    tower = torch.nn.Linear(3, 2)
    seen: list[int] = []
    tower.register_forward_pre_hook(lambda _, args: seen.append(args[0].shape[0]))
    inner = torch.nn.Sequential(tower)  # the hook sees each call the sliced forward makes
    rows = torch.randn(6, 3)
    whole = inner(rows)
    seen.clear()
    with per_episode_calls([(inner, "forward"), (inner, "forward")], episodes=3):  # listed twice: sliced once
        sliced = inner(rows)
        assert seen == [2, 2, 2]
        seen.clear()
        inner(torch.randn(5, 3))  # not a multiple of the episodes: one call
        assert seen == [5]
    torch.testing.assert_close(sliced, whole)
    assert "forward" not in vars(inner)  # the class's forward again
    seen.clear()
    inner(rows)
    assert seen == [6]


def _tower_inputs(policy: Any) -> tuple[list[Any], list[int]]:
    """Hooks on the modules inside each vision tower that note the leading dimension of every call."""
    seen: list[int] = []
    modules = []
    for owner, _ in policy._vision_towers():
        inner = getattr(owner, "model", None)  # CLIP's and DINOv2's encoders wrap a transformers model
        if inner is None:  # SmolVLA's embed_image: its SigLIP
            inner = owner.get_vlm_model().vision_model
        modules.append(inner.register_forward_pre_hook(lambda _, args, kw: seen.append(
            (args[0] if args else kw["pixel_values"]).shape[0]), with_kwargs=True))  # fmt: skip
    return modules, seen


@pytest.mark.parametrize("name", ["multi_task_dit", "tlc_dit", "smolvla"])
def test_a_batched_plan_runs_the_vision_towers_once_per_episode_on_the_cpu(
    name: str, tiny_encoders: TinyEncoders
) -> None:
    policy = POLICIES.get(name).untrained(image_size=tiny_encoders.image_size, **tiny_settings(name, tiny_encoders))
    assert policy._vision_towers()
    hooks, seen = _tower_inputs(policy)
    observation = synthetic_observation(np.random.default_rng(0), tiny_encoders.image_size)
    try:
        policy.act_batch([policy.begin_episode(np.random.SeedSequence(0), TASK)], [observation], [TASK.instruction])
        alone = list(seen)
        seen.clear()
        states = [policy.begin_episode(np.random.SeedSequence(i), TASK) for i in range(3)]
        policy.act_batch(states, [observation] * 3, [TASK.instruction] * 3)
    finally:
        for hook in hooks:
            hook.remove()
    assert alone and len(seen) == 3 * len(alone)
    assert sorted(set(seen)) == sorted(set(alone))  # every call has one episode's rows, as alone
