"""Episodes in lockstep with batched policy calls (`--envs-per-worker`): the same actions and records as one at a
time, whatever shares a batch; a failure ends only its own episode; refused where a policy cannot batch."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import run_tlcbench

from tlcbench.bench.episodes import RunSpec
from tlcbench.bench.executors import InProcessExecutor, Worker
from tlcbench.bench.registry import POLICIES, SUITES
from tlcbench.bench.suites.libero import NOOP_ACTION
from tlcbench.policies.tiny import TinyEncoders, save_untrained, tiny_settings

STEPS = 20
CHUNKING = {
    "multi_task_dit": {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8},  # the paper's schedule
    "smolvla": {"chunk_size": 10, "n_action_steps": 5},
}
SUITE = SUITES.get("libero_object")


def _policy(name: str, encoders: TinyEncoders) -> Any:
    settings = tiny_settings(name, encoders) | CHUNKING[name]
    return POLICIES.get(name).untrained(image_size=encoders.image_size, **settings)


def _episodes(policy: Any, tasks: tuple[int, ...], episodes: int, size: int) -> list:
    spec = RunSpec(policy=policy.identity.name, checkpoint=None, suite="libero_object", tasks={"libero_object": tasks},
                   episodes=episodes, max_steps=STEPS, image_size=size)  # fmt: skip
    return spec.expand(SUITE, policy.identity)


def _outcomes(records: list[dict]) -> dict[str, tuple]:
    return {r["key"]: (r["status"], r["success"], r["steps"], r["policy_instruction"]) for r in records}


@pytest.mark.parametrize("name", sorted(CHUNKING))
def test_an_episodes_actions_do_not_depend_on_its_batch(name: str, tiny_encoders: TinyEncoders) -> None:
    """Three episodes planned together get the actions each gets alone (same seeds, same observations)."""
    policy = _policy(name, tiny_encoders)
    specs = _episodes(policy, (0, 1, 2), 1, tiny_encoders.image_size)
    tasks = [SUITE.tasks("libero_object")[s.task_id] for s in specs]
    env = SUITE.make_env("libero_object", 0, cameras=tuple(policy.cameras), image_size=tiny_encoders.image_size,
                         render_every_step=True)  # fmt: skip
    try:
        obs, _ = env.reset(seed=0, options={"init_state": 0, "render": True})
        frames = [obs] + [env.step(NOOP_ACTION)[0] for _ in range(3)]
    finally:
        env.close()
    for frame in frames[1:]:  # every frame rendered: any step may plan
        assert "pixels" in frame
    alone, together = [], []
    for spec, task in zip(specs, tasks, strict=True):
        state = policy.begin_episode(spec.seeds()[2], task)
        alone.append([policy.act_batch([state], [f], [task.instruction])[0] for f in frames * 3])
    states = [policy.begin_episode(spec.seeds()[2], task) for spec, task in zip(specs, tasks, strict=True)]
    for f in frames * 3:
        together.append(policy.act_batch(states, [f] * 3, [t.instruction for t in tasks]))
    steps_apart = np.array(alone)  # (episode, step, 7)
    steps_together = np.array(together).transpose(1, 0, 2)
    assert steps_apart.shape == (3, 12, 7)
    # Floating point of a batched matmul may differ in the last bits; nothing more.
    np.testing.assert_allclose(steps_together, steps_apart, rtol=0, atol=1e-5)
    assert not np.allclose(steps_apart[0], steps_apart[1])  # the episodes' own noise differs


@pytest.mark.parametrize("name", sorted(CHUNKING))
def test_lockstep_records_equal_one_at_a_time_and_every_episode_is_run(name: str, tiny_encoders: TinyEncoders) -> None:
    policy = _policy(name, tiny_encoders)
    specs = _episodes(policy, (0, 1), 3, tiny_encoders.image_size)  # 6 episodes over 4 slots: slots refill
    by_k = {}
    for k in (1, 4):
        worker = Worker(policy, SUITE, envs_per_worker=k)
        records = list(InProcessExecutor(worker).run(specs))
        worker.drop_env()
        by_k[k] = records
    assert sorted(_outcomes(by_k[1])) == sorted(s.key for s in specs)
    assert _outcomes(by_k[4]) == _outcomes(by_k[1])
    assert all(r["status"] == "ok" and r["steps"] == STEPS for r in by_k[4])
    assert all(r["policy_s"] > 0 and r["sim_s"] > 0 for r in by_k[4])


class _NaNForOne:
    """A real tiny policy whose second episode gets NaN actions: that episode alone must end as a policy error."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.begun: list[Any] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def begin_episode(self, seed: Any, task: Any) -> Any:
        state = self.policy.begin_episode(seed, task)
        self.begun.append(state)
        return state

    def act_batch(self, states: list, observations: list, instructions: list) -> list[np.ndarray]:
        actions = self.policy.act_batch(states, observations, instructions)
        return [a * np.nan if s is self.begun[1] else a for s, a in zip(states, actions, strict=True)]


def test_a_non_finite_action_ends_only_its_own_episode(tiny_encoders: TinyEncoders) -> None:
    policy = _NaNForOne(_policy("multi_task_dit", tiny_encoders))
    specs = _episodes(policy.policy, (0,), 3, tiny_encoders.image_size)
    worker = Worker(policy, SUITE, envs_per_worker=3)  # type: ignore[arg-type]
    records = {r["key"]: r for r in InProcessExecutor(worker).run(specs)}
    worker.drop_env()
    statuses = [(records[s.key]["status"], records[s.key]["error"], records[s.key]["steps"]) for s in specs]
    assert statuses == [("ok", None, STEPS), ("error", "policy: non-finite action", 0), ("ok", None, STEPS)]


def test_envs_per_worker_through_the_cli_with_a_pool_and_refused_where_a_policy_cannot_batch(
    tmp_path: Path, tiny_encoders: TinyEncoders
) -> None:
    # `run` renders 224x224: the tiny policy resizes to its encoders' size.
    size = (tiny_encoders.image_size, tiny_encoders.image_size)
    folder = save_untrained("multi_task_dit", tmp_path / "ckpt", tiny_encoders, image_resize_shape=size,
                            **CHUNKING["multi_task_dit"])  # fmt: skip
    common = ("run", "--policy", "multi_task_dit", "--checkpoint", str(folder), "--suite", "libero_object",
              "--tasks", "0,1", "--episodes", "2", "--max-steps", "12")  # fmt: skip
    runs = {}
    for name, extra in (("k1", ()), ("k2", ("--envs-per-worker", "2", "--workers", "2"))):
        runs[name] = tmp_path / name
        done = run_tlcbench(*common, *extra, "--out", str(runs[name]))
        assert done.returncode == 0, done.stderr
    records = {n: [json.loads(line) for line in (runs[n] / "episodes.jsonl").read_text().splitlines()] for n in runs}
    assert _outcomes(records["k2"]) == _outcomes(records["k1"]) and len(records["k1"]) == 4
    assert all(r["status"] == "ok" and r["steps"] == 12 for r in records["k2"])
    # An episode whose env cannot be built is an infrastructure error: retried once, then recorded, alone.
    out = tmp_path / "retried"
    done = run_tlcbench(*common[:5], "--suite", "libero_object_temp_y0.5", "--tasks", "0,1", "--episodes", "1",
                        "--max-steps", "4", "--envs-per-worker", "2", "--out", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    stored = sorted((json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()),
                    key=lambda r: r["task_id"])  # fmt: skip
    assert [(r["task_id"], r["status"], r["retries"]) for r in stored] == [(0, "ok", 0), (1, "error", 1)]
    assert "inverted ranges" in stored[1]["error"]
    out = tmp_path / "refused"
    done = run_tlcbench("run", "--policy", "scripted", "--suite", "libero_object", "--tasks", "0",
                        "--envs-per-worker", "2", "--out", str(out))  # fmt: skip
    assert done.returncode == 2 and "--envs-per-worker" in done.stderr and not out.exists(), done.stderr
    done = run_tlcbench(*common, "--envs-per-worker", "0", "--out", str(out))
    assert done.returncode == 2 and "--envs-per-worker must be at least 1" in done.stderr
