"""Random-weight Multitask DiT stand-ins act on what they see once their AdaLN-Zero projections are drawn."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from tlcbench.bench.engine.registry import POLICIES
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.tiny import INSTRUCTIONS, TinyEncoders, tiny_settings, without_adaln_zero

TASK = TaskInfo("libero_object", 0, "synthetic", INSTRUCTIONS[0])


def _first_actions(policy: Any, image_size: int) -> list[np.ndarray]:
    """The first action of one episode (same seed) for two different observations."""
    actions = []
    for picture in (0, 1):
        observation = synthetic_observation(np.random.default_rng(picture), image_size)
        state = policy.begin_episode(np.random.SeedSequence(0), TASK)
        actions.append(policy.act_batch([state], [observation], [TASK.instruction])[0])
    return actions


@pytest.mark.parametrize("name", ["multi_task_dit", "tlc_dit"])
def test_drawn_adaln_weights_make_the_actions_depend_on_the_observation(name: str, tiny_encoders: TinyEncoders) -> None:
    def build() -> Any:
        settings = tiny_settings(name, tiny_encoders)
        return POLICIES.get(name).untrained(image_size=tiny_encoders.image_size, **settings)

    zeroed = build()
    blocks = zeroed.policy.noise_predictor.transformer_blocks
    assert all(not block.adaLN_modulation[-1].weight.any() for block in blocks)  # LeRobot's AdaLN-Zero
    same, also_same = _first_actions(zeroed, tiny_encoders.image_size)
    np.testing.assert_array_equal(same, also_same)  # its blocks pass through: the observation is ignored

    drawn = build()
    before = torch.random.get_rng_state()
    assert without_adaln_zero(drawn, seed=3) is drawn
    assert torch.equal(torch.random.get_rng_state(), before)  # drawn from its own seed, the global one untouched
    first, second = _first_actions(drawn, tiny_encoders.image_size)
    assert not np.allclose(first, second)
    again = without_adaln_zero(build(), seed=3)
    projections = [
        [block.adaLN_modulation[-1].weight for block in p.policy.noise_predictor.transformer_blocks]
        for p in (drawn, again)
    ]
    assert all(torch.equal(ours, theirs) for ours, theirs in zip(*projections, strict=True))  # the seed decides


def test_a_policy_without_a_dit_is_left_as_it_is(tiny_encoders: TinyEncoders) -> None:
    policy = POLICIES.get("smolvla").untrained(
        image_size=tiny_encoders.image_size, **tiny_settings("smolvla", tiny_encoders)
    )
    before = {k: v.clone() for k, v in policy.policy.state_dict().items()}
    assert without_adaln_zero(policy) is policy
    assert all(torch.equal(v, before[k]) for k, v in policy.policy.state_dict().items())
