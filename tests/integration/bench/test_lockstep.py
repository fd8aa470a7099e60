"""Episodes in lockstep with batched policy calls (`--envs-per-worker`): the same actions and records as one at a
time, whatever shares a batch; a failure ends only its own episode; refused where a policy cannot batch."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support.cli import run_tlcbench
from tests.support.wrappers import BatchWrapper
from tlcbench.bench.core.record import TIMING_FIELDS
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.faults import RetryingExecutor, is_infrastructure_error
from tlcbench.bench.engine.registry import POLICIES, SUITES
from tlcbench.bench.engine.worker import Worker
from tlcbench.bench.suites.libero import NOOP_ACTION
from tlcbench.policies.tiny import TinyEncoders, save_untrained, tiny_settings, without_adaln_zero

STEPS = 20
CHUNKING = {
    "multi_task_dit": {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8},  # the paper's schedule
    "smolvla": {"chunk_size": 10, "n_action_steps": 5},
}
SUITE = SUITES.get("libero_object")


def _policy(name: str, encoders: TinyEncoders) -> Any:
    settings = tiny_settings(name, encoders) | CHUNKING[name]
    # Drawn AdaLN: else Multitask DiT's blocks pass through, and its actions ignore the instruction and the frames.
    return without_adaln_zero(POLICIES.get(name).untrained(image_size=encoders.image_size, **settings))


def _episodes(policy: Any, tasks: tuple[int, ...], episodes: int, size: int) -> list:
    spec = RunSpec(policy=policy.identity.name, checkpoint=None, suite="libero_object", tasks={"libero_object": tasks},
                   episodes=episodes, max_steps=STEPS, image_size=size)  # fmt: skip
    return spec.expand(SUITE, policy.identity)


def _outcomes(records: list[dict]) -> dict[str, tuple]:
    return {r["key"]: (r["status"], r["success"], r["steps"], r["policy_instruction"]) for r in records}


@pytest.mark.parametrize("name", sorted(CHUNKING))
def test_an_episodes_actions_do_not_depend_on_its_batch(name: str, tiny_encoders: TinyEncoders) -> None:
    """Four episodes planned together get the actions each gets alone (same seeds, same observations); four: the
    batched Multitask DiT multiplies its AdaLN rows by transposed weights from 4 rows on."""
    policy = _policy(name, tiny_encoders)
    specs = _episodes(policy, (0, 1, 2, 3), 1, tiny_encoders.image_size)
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
        together.append(policy.act_batch(states, [f] * 4, [t.instruction for t in tasks]))
    steps_apart = np.array(alone)  # (episode, step, 7)
    steps_together = np.array(together).transpose(1, 0, 2)
    assert steps_apart.shape == (4, 12, 7)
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


class _NaNForOne(BatchWrapper):
    """A real tiny policy whose second episode gets NaN actions: that episode alone must end as a policy error."""

    def __init__(self, policy: Any) -> None:
        super().__init__(policy)
        self.begun: list[Any] = []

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


class _FrameFault(BatchWrapper):
    """A real tiny policy whose `needs_frame` raises at one step of every episode."""

    def __init__(self, policy: Any, step: int) -> None:
        super().__init__(policy)
        self.step = step

    def needs_frame(self, step: int) -> bool:
        if step == self.step:
            raise RuntimeError(f"needs_frame fault at step {step}")
        return self.policy.needs_frame(step)


@pytest.mark.parametrize("step", [0, 3])
def test_a_raising_needs_frame_is_a_policy_error_in_lockstep_as_at_k1(step: int, tiny_encoders: TinyEncoders) -> None:
    """Asking the policy whether it reads the next frame is a policy call: its exception is a policy error (never
    retried), at the reset and mid-episode, with K = 2 as with K = 1."""
    inner = _policy("multi_task_dit", tiny_encoders)
    specs = _episodes(inner, (0,), 2, tiny_encoders.image_size)
    errors = {}
    for k in (1, 2):
        worker = Worker(_FrameFault(inner, step), SUITE, envs_per_worker=k)  # type: ignore[arg-type]
        try:
            records = list(InProcessExecutor(worker).run(specs))
        finally:
            worker.drop_env()
        assert not any(is_infrastructure_error(r) for r in records), records
        errors[k] = sorted((r["key"], r["status"], r["error"], r["steps"]) for r in records)
    assert errors[2] == errors[1]
    for _, status, error, steps in errors[1]:
        assert status == "error" and steps == max(step - 1, 0), error
        assert error.startswith("policy: ") and f"needs_frame fault at step {step}" in error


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


# -- Faults inside a lockstep chunk: each episode's record is the one it gets at K = 1 --


class _Spied(BatchWrapper):
    """A real tiny policy that notes each episode's actions (by instruction: one episode per task) and raises a
    policy error for the episode of `faulty` once it has taken `after` steps. `reset`/`act` are the K = 1 path."""

    def __init__(self, policy: Any, faulty: str, after: int) -> None:
        super().__init__(policy)
        self.faulty, self.after = faulty, after
        self.actions: dict[str, list[np.ndarray]] = {}
        self._state: Any = None

    def reset(self, seed: Any, task: Any) -> None:
        self._state = self.begin_episode(seed, task)

    def act(self, observation: dict, instruction: str) -> np.ndarray:
        return self.act_batch([self._state], [observation], [instruction])[0]

    def act_batch(self, states: list, observations: list, instructions: list) -> list[np.ndarray]:
        if any(i == self.faulty and s.step >= self.after for s, i in zip(states, instructions, strict=True)):
            raise RuntimeError("policy fault on purpose")
        actions = self.policy.act_batch(states, observations, instructions)
        for instruction, action in zip(instructions, actions, strict=True):
            self.actions.setdefault(instruction, []).append(action)
        return actions


def _outcome(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


def test_a_raising_batched_call_gives_every_episode_its_record_and_actions_of_one_at_a_time(
    tiny_encoders: TinyEncoders,
) -> None:
    """The first batched plan fails midway (as out of memory at batch size 3 would, after the noise is drawn): the
    episodes, planned alone, get the actions they get at K = 1. One episode's own exception ends it alone, as the
    policy error it is at K = 1 (never retried)."""
    inner = _policy("multi_task_dit", tiny_encoders)
    specs = _episodes(inner, (0, 1, 2), 1, tiny_encoders.image_size)
    faulty = specs[1].instruction
    failed_batches = []

    def out_of_memory_once(_module: Any, args: tuple) -> None:
        if args[0].shape[0] > 1 and not failed_batches:
            failed_batches.append(args[0].shape[0])
            raise RuntimeError("CUDA out of memory (on purpose)")

    inner.policy.noise_predictor.register_forward_pre_hook(out_of_memory_once)
    by_k, actions = {}, {}
    for k in (1, 3):
        policy = _Spied(inner, faulty, after=9)  # raises in the second chunk, after one batched plan
        worker = Worker(policy, SUITE, envs_per_worker=k)  # type: ignore[arg-type]
        by_k[k] = {r["key"]: _outcome(r) for r in RetryingExecutor(InProcessExecutor(worker), retries=1).run(specs)}
        worker.drop_env()
        actions[k] = policy.actions
    assert failed_batches == [3]  # the batched path failed once, at K = 3 only
    assert by_k[3] == by_k[1]
    outcomes = [(by_k[3][s.key]["status"], by_k[3][s.key]["error"], by_k[3][s.key]["steps"]) for s in specs]
    error = "policy: RuntimeError: policy fault on purpose"
    assert outcomes == [("ok", None, STEPS), ("error", error, 9), ("ok", None, STEPS)]
    assert [by_k[3][s.key]["retries"] for s in specs] == [0, 0, 0]
    for spec in specs:
        alone, together = np.array(actions[1][spec.instruction]), np.array(actions[3][spec.instruction])
        assert alone.shape == together.shape == (9 if spec is specs[1] else STEPS, 7)
        # In closed loop a batched matmul's last bits pass through the simulator into later plans (2.1e-5 seen on
        # MuJoCo 3.17, 1.05e-4 on 3.2.3, whose contacts amplify them more).
        np.testing.assert_allclose(together, alone, rtol=0, atol=1e-3)


class _SlowAfterReset:
    """An env that steps `seconds` slower after a reset to init state `slow_init` (one episode's own slowness)."""

    def __init__(self, env: Any, slow_init: int, seconds: float) -> None:
        self.env, self.slow_init, self.seconds = env, slow_init, seconds
        self.slow = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.slow = (options or {}).get("init_state") == self.slow_init
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self.slow:
            time.sleep(self.seconds)
        return self.env.step(action)


class _SlowSuite:
    """libero_object whose envs are `_SlowAfterReset`."""

    def __init__(self, slow_init: int, seconds: float) -> None:
        self.slow_init, self.seconds = slow_init, seconds

    def __getattr__(self, name: str) -> Any:
        return getattr(SUITE, name)

    def make_env(self, part: str, task_id: int, **kwargs: Any) -> Any:
        return _SlowAfterReset(SUITE.make_env(part, task_id, **kwargs), self.slow_init, self.seconds)


def test_an_episode_over_its_timeout_in_a_chunk_ends_as_at_k1_and_its_chunk_mates_run_on(
    tiny_encoders: TinyEncoders,
) -> None:
    """One episode steps 0.75 s slower (20 steps: 15 s); the timeout, 8 s, is well above the others' own time (~2 s).
    Its chunk-mates wait for its steps, but that time is not theirs: they end as at K = 1."""
    policy = _policy("multi_task_dit", tiny_encoders)
    specs = _episodes(policy, (0,), 3, tiny_encoders.image_size)  # init states 0, 1, 2; the last one is slow
    by_k = {}
    for k in (1, 3):
        worker = Worker(policy, _SlowSuite(slow_init=2, seconds=0.75), envs_per_worker=k)
        worker.warm(specs[0])  # env builds out of the clocks, which at K = 1 include them
        by_k[k] = {r["key"]: _outcome(r) for r in InProcessExecutor(worker, episode_timeout=8).run(specs)}
        worker.drop_env()
    assert by_k[3] == by_k[1]
    slow = by_k[3][specs[2].key]
    assert (slow["status"], slow["steps"]) == ("error", 0) and slow["error"].startswith("timeout: ")
    assert is_infrastructure_error(slow)  # retried under --retries, as at K = 1
    assert [(by_k[3][s.key]["status"], by_k[3][s.key]["steps"]) for s in specs[:2]] == [("ok", STEPS)] * 2
