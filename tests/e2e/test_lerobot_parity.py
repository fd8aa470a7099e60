"""Parity with lerobot-eval: for the same checkpoint, task, init states and step limit, tlcbench's run path sees and
does what LeRobot 0.6.1's own `eval_policy` on its `LiberoEnv` sees and does, bit for bit.

Both sides run for real: `tlcbench run`'s planner and in-process worker (soft resets, lazy rendering) and LeRobot's
eval loop (`bench/tools/perf_lerobot.py`: hard resets, every frame rendered). On both, the LeRobot policy's
`select_action` and LIBERO's `ControlEnv.step` are wrapped to record what passes through them. Per step the test
compares with exact equality: every key of the preprocessed batch (both cameras, the 8-dim state, the task string,
its tokens and attention mask), the action `select_action` returns, every action the simulator is stepped with
(the 10 settle steps included) and the MuJoCo state after it; per episode, the steps and the verdict on success.

Where LeRobot differs on purpose, LeRobot's side is made to do what tlcbench does, each in one place
(`_as_tlcbench_does`) with the reason: the fixture-placement seed, LIBERO's sampler list across hard resets, the
sampling noise. What needed nothing: tlcbench's soft reset against LeRobot's hard reset, its lazy rendering (the
frames a plan reads are LeRobot's pixels; the others are never read, see `_differences`), the gripper command
(LeRobot's hard reset rebuilds the robot; checked), image flips and state (LeRobot's own processor step on both
sides), action dtypes (LeRobot steps the simulator with float32 arrays and a list for the settle steps, tlcbench
with float64: the same values, the same MuJoCo states).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.plan import RunPlan, RunRequest, plan_run
from tlcbench.bench.engine.worker import Worker
from tlcbench.bench.tools.perf_lerobot import lerobot_eval_episodes
from tlcbench.policies.batching import episode_noise
from tlcbench.policies.lerobot_checkpoint import default_device
from tlcbench.policies.tiny import TinyEncoders, save_untrained

# libero_spatial task 4 opens a drawer at reset (an articulation sampler) and places the cabinet and the stove from
# NumPy's global random state: every difference neutralised below would change this scene's pixels if left alone.
SUITE, TASK_ID = "libero_spatial", 4
EPISODES = 2  # init states 0 and 1
MAX_STEPS = 24
SEED = 0
IMAGE_KEYS = ("observation.images.image", "observation.images.image2")
CHUNKING = {
    "multi_task_dit": {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8},  # plans at steps 0, 8, 16
    "smolvla": {"chunk_size": 10, "n_action_steps": 5},  # plans at steps 0, 5, 10, 15, 20
}


# -- What each side showed the policy and the simulator --


@dataclass
class EpisodeTrace:
    """One episode as the LeRobot policy and robosuite's ControlEnv saw it."""

    inputs: list[dict[str, Any]] = field(default_factory=list)  # the batch of each select_action call
    actions: list[torch.Tensor] = field(default_factory=list)  # what each select_action call returned
    env_actions: list[np.ndarray] = field(default_factory=list)  # every ControlEnv.step action, settle steps first
    # MuJoCo's (time, qpos, qvel) after set_init_state and after every ControlEnv.step
    sim_states: list[np.ndarray] = field(default_factory=list)


@dataclass
class Trace:
    """A run's episodes, in order, and their outcome as the run itself reports it."""

    episodes: list[EpisodeTrace] = field(default_factory=list)
    successes: tuple[bool, ...] = ()
    steps: tuple[int, ...] = ()

    @property
    def current(self) -> EpisodeTrace:
        return self.episodes[-1]


def _copied(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v.detach().clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v) for k, v in batch.items()}


def _watch_policy(policy: Any, trace: Trace, noise_of: Callable[[int], Any] | None = None) -> None:
    """Record what the LeRobot `policy` is given and returns; an episode starts at each `policy.reset()` (both
    loops call it once per episode, before the env reset). `noise_of(k)`: the generator episode k samples from."""
    reset, select_action = policy.reset, policy.select_action
    generator: list[Any] = [None]

    def watched_reset() -> None:
        reset()
        trace.episodes.append(EpisodeTrace())
        if noise_of is not None:
            generator[0] = noise_of(len(trace.episodes) - 1)

    def watched_select_action(batch: dict[str, Any], *args: Any, **kwargs: Any) -> torch.Tensor:
        trace.current.inputs.append(_copied(batch))
        noise = episode_noise([generator[0]]) if generator[0] is not None else contextlib.nullcontext()
        with noise:
            action = select_action(batch, *args, **kwargs)
        trace.current.actions.append(action.detach().clone())
        return action

    policy.reset, policy.select_action = watched_reset, watched_select_action


@contextlib.contextmanager
def _watched_simulator(trace: Trace) -> Iterator[None]:
    """Record every action LIBERO's ControlEnv is stepped with and the MuJoCo state it leaves (both sides step the
    same ControlEnv class: tlcbench's env directly, LeRobot's through OffScreenRenderEnv)."""
    from libero.libero.envs.env_wrapper import ControlEnv

    step, set_init_state = ControlEnv.step, ControlEnv.set_init_state

    def watched_step(env: Any, action: Any) -> Any:
        trace.current.env_actions.append(np.array(action, dtype=np.float64))  # float32 -> float64 is exact
        result = step(env, action)
        trace.current.sim_states.append(env.sim.get_state().flatten().copy())
        return result

    def watched_set_init_state(env: Any, state: Any) -> Any:
        result = set_init_state(env, state)
        trace.current.sim_states.append(env.sim.get_state().flatten().copy())
        return result

    ControlEnv.step, ControlEnv.set_init_state = watched_step, watched_set_init_state
    try:
        yield
    finally:
        ControlEnv.step, ControlEnv.set_init_state = step, set_init_state


# -- The two runs --


@dataclass
class TlcbenchRun:
    trace: Trace
    needs_frame: Callable[[int], bool]  # the steps whose frames tlcbench renders (those a plan reads)
    env_seeds: list[int]  # what each episode seeds NumPy's global random state with before its reset
    noise_states: list[tuple[torch.Tensor, torch.Tensor]]  # (episode generator, torch global) at each episode start


def _run_tlcbench(name: str, checkpoint: Path, image_size: int, out: Path) -> TlcbenchRun:
    """`tlcbench run --policy NAME --checkpoint C --suite S --tasks T --episodes 2 --max-steps N` in one worker."""
    request = RunRequest(
        policy=name, checkpoint=str(checkpoint), suite=SUITE, tasks=str(TASK_ID), episodes=EPISODES,
        max_steps=MAX_STEPS, image_size=image_size, seed=SEED,
    )  # fmt: skip
    plan: RunPlan = plan_run(request, out, new_folder=True)
    adapter: Any = plan.policy
    trace = Trace()
    noise_states: list[tuple[torch.Tensor, torch.Tensor]] = []
    begin_episode = adapter.begin_episode

    def noted_begin_episode(seed: np.random.SeedSequence, task: Any) -> Any:
        state = begin_episode(seed, task)
        noise_states.append((state.generator.get_state(), torch.get_rng_state()))
        return state

    adapter.begin_episode = noted_begin_episode
    _watch_policy(adapter.policy, trace)
    executor = InProcessExecutor(Worker(adapter, plan.suite))
    try:
        with _watched_simulator(trace):
            records = list(executor.run(plan.episodes))
    finally:
        executor.close()
    assert [r["status"] for r in records] == ["ok"] * EPISODES, [r["error"] for r in records]
    assert [r["init_state"] for r in records] == list(range(EPISODES))
    trace.successes = tuple(bool(r["success"]) for r in records)
    trace.steps = tuple(int(r["steps"]) for r in records)
    return TlcbenchRun(trace, adapter.needs_frame, [spec.env_seed() for spec in plan.episodes], noise_states)


def _as_tlcbench_does(vec_env: Any, policy: Any, tlcbench: TlcbenchRun, trace: Trace) -> None:
    """Neutralise, on LeRobot's side, what LeRobot does differently on purpose; then watch its policy."""
    lerobot_env = vec_env.unwrapped.envs[0].unwrapped  # lerobot.envs.libero.LiberoEnv
    control_env = lerobot_env._env  # LIBERO's OffScreenRenderEnv, built by perf_lerobot before this hook
    episode = [0]

    # 1. Fixture placement seed. Both seed NumPy's global random state right before each reset (LIBERO places the
    # cabinet and stove from it), but LeRobot seeds episode k with `seed + k` and tlcbench with a seed derived from
    # the run seed and the episode's identity (EpisodeSpec.env_seed), so that an episode does not depend on its
    # position in a run. LeRobot's env is given tlcbench's seeds.
    reset = lerobot_env.reset

    def reset_with_tlcbench_seed(seed: int | None = None, **kwargs: Any) -> Any:
        result = reset(seed=tlcbench.env_seeds[episode[0]], **kwargs)
        episode[0] += 1
        return result

    lerobot_env.reset = reset_with_tlcbench_seed

    control_reset = control_env.reset

    def reset_as_first_load() -> Any:
        # 2. LIBERO appends its articulation samplers (this task's drawer) on every model load and never drops the
        # old ones, so each of LeRobot's hard resets draws more numbers from the global random state before placing
        # the fixtures than the one before: episode k's scene depends on k. tlcbench rebuilds the list on a hard
        # reset and keeps it on a soft one (bench/suites/libero.py); starting it empty here gives the one list a
        # first load has.
        control_env.env.object_property_initializers.clear()
        result = control_reset()
        # 3. The gripper integrates its commands into `current_action`, which a soft reset keeps (tlcbench zeroes it
        # after every reset). LeRobot's hard reset builds a new robot whose gripper starts at zero: nothing to
        # neutralise, but LeRobot's opt-in soft reset (hard_reset=False) would carry it over, so it is checked.
        for robot in control_env.env.robots:
            assert not np.any(robot.gripper.current_action), "LeRobot's reset kept the last gripper command"
        return result

    control_env.reset = reset_as_first_load

    def tlcbench_noise(k: int) -> Any:
        # 4. Sampling noise. LeRobot seeds torch's global generator once per run (set_seed) and its policies draw
        # diffusion and flow noise from it, so episode k's noise depends on the episodes before; tlcbench draws each
        # episode's noise from its own generator (LeRobotPolicy.begin_episode, policies/batching.episode_noise).
        # LeRobot's policy draws from a generator in the state tlcbench's episode k started with, and torch's
        # global generator is put where tlcbench put it.
        generator_state, global_state = tlcbench.noise_states[k]
        torch.set_rng_state(global_state)
        generator = torch.Generator()
        generator.set_state(generator_state)
        return generator

    _watch_policy(policy, trace, tlcbench_noise)


def _run_lerobot(checkpoint: Path, image_size: int, tlcbench: TlcbenchRun) -> Trace:
    trace = Trace()
    with _watched_simulator(trace):
        result = lerobot_eval_episodes(
            checkpoint, SUITE, TASK_ID, EPISODES, episode_length=MAX_STEPS, image_size=image_size, seed=SEED,
            device=default_device(),
            before_eval=lambda vec_env, policy: _as_tlcbench_does(vec_env, policy, tlcbench, trace),
        )  # fmt: skip
    trace.successes = result.episode_success
    trace.steps = tuple(len(episode.actions) for episode in trace.episodes)  # one select_action per env step
    assert sum(trace.steps) == result.steps
    return trace


# -- The comparison --


def _tensor_difference(a: torch.Tensor, b: torch.Tensor) -> str | None:
    if a.dtype != b.dtype or a.shape != b.shape:
        return f"{a.dtype} {tuple(a.shape)} vs {b.dtype} {tuple(b.shape)}"
    if not torch.equal(a, b):
        where = (a != b).nonzero()
        return f"{len(where)} values differ, first at {tuple(where[0].tolist())}"
    return None


def _differences(ours: Trace, theirs: Trace, needs_frame: Callable[[int], bool]) -> list[str]:
    """Every place where tlcbench's trace and LeRobot's differ, named by episode, step and key."""
    found: list[str] = []
    if (ours.steps, ours.successes) != (theirs.steps, theirs.successes):
        found.append(f"outcome: steps {ours.steps} vs {theirs.steps}, success {ours.successes} vs {theirs.successes}")
    for k, (a, b) in enumerate(zip(ours.episodes, theirs.episodes, strict=True)):
        for t, (batch, their_batch) in enumerate(zip(a.inputs, b.inputs, strict=True)):
            if set(batch) != set(their_batch):
                found.append(f"episode {k} step {t}: keys {sorted(set(batch) ^ set(their_batch))} on one side only")
            for key in sorted(set(batch) & set(their_batch)):
                if key in IMAGE_KEYS and not needs_frame(t):
                    # tlcbench renders only the frames a plan reads (bench/engine/rollout.py); at this step the policy
                    # is handed the last rendered frame, which only fills an observation slot dropped before the next
                    # plan (LeRobotPolicy refuses to plan from such a frame), so the actions below still compare.
                    continue
                x, y = batch[key], their_batch[key]
                diff = _tensor_difference(x, y) if isinstance(x, torch.Tensor) else (None if x == y else f"{x!r}")
                if diff is not None:
                    found.append(f"episode {k} step {t} {key}: {diff}")
            diff = _tensor_difference(a.actions[t], b.actions[t])
            if diff is not None:
                found.append(f"episode {k} step {t} action: {diff}")
        if len(a.env_actions) != len(b.env_actions):
            found.append(f"episode {k}: {len(a.env_actions)} vs {len(b.env_actions)} simulator steps")
        for t, (x, y) in enumerate(zip(a.env_actions, b.env_actions, strict=False)):
            if not np.array_equal(x, y):
                found.append(f"episode {k} simulator step {t}: action {x} vs {y}")
        for t, (x, y) in enumerate(zip(a.sim_states, b.sim_states, strict=False)):
            if not np.array_equal(x, y):
                found.append(f"episode {k} simulator state {t}: {int((x != y).sum())} values differ")
    return found


@pytest.mark.parametrize("name", list(CHUNKING))
def test_tlcbench_sees_and_does_what_lerobot_eval_does(name: str, tiny_encoders: TinyEncoders, tmp_path: Path) -> None:
    # Drawn AdaLN: else Multitask DiT's blocks pass through and its actions would ignore what it sees.
    checkpoint = save_untrained(name, tmp_path / "ckpt", tiny_encoders, draw_adaln=True, **CHUNKING[name])
    size = tiny_encoders.image_size
    ours = _run_tlcbench(name, checkpoint, size, tmp_path / "run")
    theirs = _run_lerobot(checkpoint, size, ours)

    assert len(ours.trace.episodes) == len(theirs.episodes) == EPISODES
    assert ours.trace.steps == (MAX_STEPS,) * EPISODES  # untrained: every episode runs to the step limit
    assert all(len(e.inputs) == MAX_STEPS for e in theirs.episodes)
    assert not (found := _differences(ours.trace, theirs, ours.needs_frame)), "\n".join(found[:20])
