"""The reference clients' fixture placement: one `np.random` stream per task, its episodes drawing in order.

LIBERO places fixtures (and sets drawers and stoves) from the global `np.random` at every reset; init states don't
store them. openpi's LIBERO example seeds that stream once when it makes a task's env (`env.seed(7)`) and then runs
the task's episodes in order, each after a full reset, so episode k's scene depends on everything the k resets
before it drew. tlcbench reseeds every episode from its own seed instead (the same scene whoever runs it); with
`--seeding task` an episode starts from the state the reference stream would be in, replayed here without the
resets: each earlier reset's draws are drawn again, in the same order and number, and nothing else is done.

What one full reset of LIBERO draws, in order (measured against hf-libero on robosuite 1.4.1, tests in
tests/integration/bench/test_reference_stack.py): each robot's initialization noise (`randn(len(init_qpos))`, drawn
even at magnitude 0), each articulated object's state sampler once per compiled model so far (LIBERO appends a model's
samplers at every load and never drops them: the env's construction and each full reset add one copy, so reset k
of a task runs k + 2 copies), then the object placement and its two conditional samplers. A placement that fails
its sampler's retries draws again in the reference, which this does not replay (it has not been seen in LIBERO's
suites).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["articulated_samplers", "enter_stream", "sampler_copies"]


def sampler_copies(episode: int) -> int:
    """How many copies of a model's articulated samplers the reference's reset of `episode` (0-based) runs."""
    return episode + 2


def articulated_samplers(inner: Any) -> list[Any]:
    """The samplers of one compiled model that LIBERO's reset draws from (drawers, stoves), in its order."""
    from libero.libero.envs.regions.object_property_sampler import OpenCloseSampler, TurnOnOffSampler

    return [s for s in inner.object_property_initializers if isinstance(s, (OpenCloseSampler, TurnOnOffSampler))]


def _draw_one_reset(inner: Any, samplers: list[Any], copies: int) -> None:
    for robot in inner.robots:
        np.random.randn(len(robot.init_qpos))
    for _ in range(copies):
        for sampler in samplers:
            sampler.sample()
    placements = inner.placement_initializer.sample()
    placements = inner.conditional_placement_initializer.sample(inner.sim, placements)
    inner.conditional_placement_on_objects_initializer.sample(placements)


def enter_stream(inner: Any, seed: int, episode: int) -> None:
    """Put the global `np.random` where the reference's stream is just before the reset of `episode`: seeded with
    `seed` when the task's env was made, then the draws of resets 0..episode-1."""
    np.random.seed(seed % 2**32)
    samplers = articulated_samplers(inner)
    for earlier in range(episode):
        _draw_one_reset(inner, samplers, sampler_copies(earlier))
