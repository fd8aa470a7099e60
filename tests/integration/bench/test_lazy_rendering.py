"""Lazy rendering at the policy level: the frames a LeRobot policy plans from, its actions and the outcome are
bit-identical to rendering every step, for the paper's chunking (2 observations, 8 actions) and SmolVLA's."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.registry import POLICIES, SUITES
from tlcbench.bench.engine.rollout import run_episode
from tlcbench.bench.suites.libero import LiberoTaskEnv
from tlcbench.policies.tiny import TinyEncoders, tiny_settings, without_adaln_zero

ACTION = "action"
STEPS = 24
# lazy_frames: frames rendered after the reset, for the observations of steps 1..24 that a plan reads.
CHUNKING = {
    # The paper's: plans at steps 0, 8, 16 (and 24, never reached) from the frames of steps t-1 and t.
    "multi_task_dit": {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8, "lazy_frames": 6},
    # SmolVLA's: one observation per plan, a whole chunk executed (50 actions in its release, 10 here).
    "smolvla": {"chunk_size": 10, "n_action_steps": 10, "lazy_frames": 2},
}


class _Recorder:
    """Wraps the LeRobot model: the actions it hands out and, at every plan, the observations it planned from."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.plans: list[dict[str, torch.Tensor]] = []
        self.actions: list[torch.Tensor] = []
        self.select = model.select_action
        model.select_action = self

    def __call__(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        planning = len(self.model._queues[ACTION]) == 0
        action = self.select(batch, **kwargs)
        if planning:  # the batch and the observation queues (n_obs > 1) hold what the chunk was generated from
            inputs = {f"batch.{k}": v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
            queues = self.model._queues.items()
            inputs |= {f"queue.{k}": torch.stack(list(q)).clone() for k, q in queues if k != ACTION}
            self.plans.append(inputs)
        self.actions.append(action.clone())
        return action


class _CountingEnv(LiberoTaskEnv):
    """The real env, counting the frames the rollout asks for after the reset."""

    frames = 0

    def request_frame(self, render: bool) -> None:
        self.frames += bool(render)
        super().request_frame(render)


@pytest.mark.parametrize("name", sorted(CHUNKING))
def test_lazy_and_eager_rendering_give_the_same_plans_actions_and_outcome(
    name: str, tiny_encoders: TinyEncoders
) -> None:
    size, chunking = tiny_encoders.image_size, dict(CHUNKING[name])
    lazy_frames = chunking.pop("lazy_frames")
    policy = POLICIES.get(name).untrained(image_size=size, **tiny_settings(name, tiny_encoders) | chunking)
    without_adaln_zero(policy)  # else Multitask DiT's blocks pass through and its actions ignore the frames compared
    run = RunSpec(policy=name, checkpoint=None, suite="libero_object", tasks={"libero_object": (0,)}, episodes=1,
                  max_steps=STEPS, image_size=size)  # fmt: skip
    (spec,) = run.expand(SUITES.get("libero_object"), policy.identity)
    task = SUITES.get("libero_object").tasks("libero_object")[0]
    env = _CountingEnv("libero_object", 0, cameras=tuple(policy.cameras), image_size=size, max_steps=STEPS)
    runs = {}
    try:
        for eager in (False, True):
            env.frames = 0
            recorder = _Recorder(policy.policy)
            try:
                record = run_episode(env, policy, spec, task, eager=eager)
            finally:
                policy.policy.select_action = recorder.select
            assert record["status"] == "ok", record["error"]
            runs[eager] = (record, recorder, env.frames)
    finally:
        env.close()
    (lazy, lazy_rec, lazy_count), (eager, eager_rec, eager_count) = runs[False], runs[True]
    assert (lazy["success"], lazy["steps"]) == (eager["success"], eager["steps"]) == (False, STEPS)
    assert len(lazy_rec.actions) == len(eager_rec.actions) == STEPS
    for a, b in zip(lazy_rec.actions, eager_rec.actions, strict=True):
        assert torch.equal(a, b)
    assert len(lazy_rec.plans) == len(eager_rec.plans) == -(-STEPS // chunking["n_action_steps"])
    for a, b in zip(lazy_rec.plans, eager_rec.plans, strict=True):
        assert a.keys() == b.keys() and any("image" in k for k in a)
        for key in a:
            assert torch.equal(a[key], b[key]), key
    # Lazy rendering really skipped frames: after the reset, only those of the observations a plan reads.
    assert (lazy_count, eager_count) == (lazy_frames, STEPS)
