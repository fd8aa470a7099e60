"""Batched plans on the CPU run each vision tower once per episode (the same calls an episode makes alone), and from
4 episodes on multiply the AdaLN rows by transposed copies of the weights; each thread planning at once (a server's
inference threads) draws its rows from its own episodes' generators."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
import torch

from tlcbench.bench.engine.registry import POLICIES
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.batching import episode_noise, per_episode_calls, transposed_products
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


def test_threads_inside_episode_noise_at_once_each_draw_from_their_own_generators() -> None:
    def generators(*seeds: int) -> list[torch.Generator]:
        return [torch.Generator().manual_seed(seed) for seed in seeds]

    inside, drawn = threading.Barrier(3), threading.Barrier(3)
    got: dict[str, torch.Tensor] = {}

    def planner(name: str, seeds: tuple[int, ...]) -> None:
        with episode_noise(generators(*seeds)):
            inside.wait()  # every thread is inside before any draws
            got[name] = torch.randn(len(seeds), 4)
            drawn.wait()  # and none leaves before all have drawn

    def outsider() -> None:
        inside.wait()
        torch.manual_seed(5)
        got["outside"] = torch.randn(2, 4)  # the same leading dimension as planner a's, but no episode's draw
        drawn.wait()

    threads = [threading.Thread(target=planner, args=("a", (1, 2))), threading.Thread(target=planner, args=("b", (3,))),
               threading.Thread(target=outsider)]  # fmt: skip
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    for name, seeds in (("a", (1, 2)), ("b", (3,))):
        expected = torch.stack([torch.randn(4, generator=g) for g in generators(*seeds)])
        torch.testing.assert_close(got[name], expected, rtol=0, atol=0)
    torch.manual_seed(5)
    torch.testing.assert_close(got["outside"], torch.randn(2, 4), rtol=0, atol=0)
    randn = torch.randn
    with episode_noise(generators(1)):
        assert torch.randn is not randn
    assert torch.randn is randn  # torch's own once no thread is inside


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


def test_transposed_products_from_min_rows_on_and_the_forward_restored() -> None:
    torch.manual_seed(0)
    linear = torch.nn.Linear(300, 200)
    few, many, tokens = torch.randn(3, 300), torch.randn(4, 300), torch.randn(2, 4, 300)
    copies: dict[int, Any] = {}
    with transposed_products([linear, linear], copies, min_rows=4):  # listed twice: wrapped once
        assert torch.equal(linear(few), torch.nn.functional.linear(few, linear.weight, linear.bias))
        assert torch.equal(linear(tokens), torch.nn.functional.linear(tokens, linear.weight, linear.bias))
        assert not copies  # no copy until a call has the rows
        product = linear(many)
        assert len(copies) == 1
        assert torch.equal(product, torch.addmm(linear.bias, many, linear.weight.t().contiguous()))
        torch.testing.assert_close(product, torch.nn.functional.linear(many, linear.weight, linear.bias))
        with torch.no_grad():
            linear.weight.mul_(2.0)  # a copy of the weight before is not used again
        torch.testing.assert_close(linear(many), torch.nn.functional.linear(many, linear.weight, linear.bias))
    assert "forward" not in vars(linear)  # the class's forward again
    with torch.inference_mode():
        made_inside = torch.nn.Linear(300, 200)  # its weight an inference tensor: no version to read
    with torch.inference_mode(), transposed_products([made_inside], {}, min_rows=4):
        torch.testing.assert_close(
            made_inside(many), torch.nn.functional.linear(many, made_inside.weight, made_inside.bias)
        )


@pytest.mark.parametrize("name", ["multi_task_dit", "tlc_dit"])
def test_a_plan_of_four_episodes_multiplies_the_adaln_rows_by_transposed_weights(
    name: str, tiny_encoders: TinyEncoders
) -> None:
    policy = POLICIES.get(name).untrained(image_size=tiny_encoders.image_size, **tiny_settings(name, tiny_encoders))
    blocks = policy.policy.noise_predictor.transformer_blocks
    observation = synthetic_observation(np.random.default_rng(0), tiny_encoders.image_size)
    for episodes, copies in ((2, 0), (4, len(blocks))):
        states = [policy.begin_episode(np.random.SeedSequence(i), TASK) for i in range(episodes)]
        policy.act_batch(states, [observation] * episodes, [TASK.instruction] * episodes)
        assert len(policy._transposed) == copies
    assert all("forward" not in vars(block.adaLN_modulation[-1]) for block in blocks)
