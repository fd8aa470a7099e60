"""Several episodes stepped in lockstep on one worker, with one batched policy call per step (`--envs-per-worker`).

Each slot holds one episode on its own env. At every step the policy gets the observations of all live slots at
once (`act_batch`); the ones at a chunk boundary are planned in one batched call, the others take the next action
of their queue. An episode that ends hands its slot to the next episode of the worker's queue at once, so the
slots stay full. Records are those `run_episode` writes (the same `EpisodeRun`), so keys, resume and tables do
not see the difference::

    for slot, record, policy_failed in run_lockstep(next_spec, env_for, policy, task_of, slots=4):
        ...

A policy exception in a batched call is retried slot by slot, so it ends only the episode(s) whose own call
raises; a non-finite action ends only its own episode. An episode over `episode_timeout` seconds of its own time
(building its env, its resets and steps, its share of the batched calls: not the steps of its chunk-mates, which
it waits for) ends as `timeout_record(spec)` and its slot moves on, as one over its time does at K = 1.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from tlcbench.bench.change import ChangeMeter
from tlcbench.bench.episodes import EpisodeSpec
from tlcbench.bench.rollout import EpisodeEnv, EpisodeInterrupted, EpisodeRun, NonFiniteActionError, note_server
from tlcbench.policies.base import PolicyUnavailableError, TaskInfo

__all__ = ["BatchPolicy", "run_lockstep"]


class BatchPolicy(Protocol):
    """A policy that keeps each episode's state apart and acts for several episodes in one call."""

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> Any:
        """A new episode's state; every random draw of the episode comes from `seed`."""

    def act_batch(
        self, states: Sequence[Any], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        """The next action of each episode (states are updated in place)."""

    def needs_frame(self, step: int) -> bool: ...

    # Optional: `episode_needs_frame(state, step)`, when the answer differs between episodes (a remote policy's
    # chunk); `end_episode(state)`, told when an episode ends (a remote policy frees its connection).


def _needs_frame(policy: BatchPolicy, state: Any, step: int) -> bool:
    per_episode = getattr(policy, "episode_needs_frame", None)
    return bool(per_episode(state, step)) if per_episode is not None else policy.needs_frame(step)


def _ended(policy: BatchPolicy, state: Any, run: EpisodeRun, raised: BaseException | None) -> tuple[dict, bool]:
    """The record of an episode that ended, and whether the policy failed it (its server's or link's failure is
    not the policy's own: the harness runs the episode again)."""
    end = getattr(policy, "end_episode", None)
    if end is not None:
        end(state)
    record = run.finish()
    note_server(record, policy, state)
    return record, raised is not None and not isinstance(raised, PolicyUnavailableError)


@dataclass
class _Slot:
    run: EpisodeRun
    state: Any
    build_s: float  # building the episode's env: on its clock (as at K = 1), though neither sim_s nor policy_s

    def own_s(self) -> float:
        return self.build_s + self.run.sim_s + self.run.policy_s


def _never() -> bool:
    return False


def run_lockstep(
    next_spec: Callable[[], EpisodeSpec | None],
    env_for: Callable[[int, EpisodeSpec], EpisodeEnv],
    policy: BatchPolicy,
    task_of: Callable[[EpisodeSpec], TaskInfo],
    slots: int,
    should_stop: Callable[[], bool] | None = None,
    *,
    episode_timeout: float | None = None,
    timeout_record: Callable[[EpisodeSpec], dict[str, Any]] | None = None,
    film: bool = False,
    meter: ChangeMeter | None = None,
) -> Iterator[tuple[int, dict[str, Any], bool]]:
    """(slot, record, the policy failed) of each episode as it ends; EpisodeInterrupted when `should_stop`.

    `env_for(slot, spec)` gives the slot's env for an episode (raising: the episode's error record).
    """
    stop = should_stop or _never
    live: dict[int, _Slot] = {}
    finished: list[tuple[int, dict[str, Any], bool]] = []
    clock = time.perf_counter
    limit = float("inf") if episode_timeout is None else episode_timeout

    def start(slot: int) -> None:
        """Fill `slot` with the next episode that starts (episodes that fail to start end at once, in `finished`)."""
        while (spec := next_spec()) is not None:
            t0 = clock()
            try:
                run = EpisodeRun(env_for(slot, spec), spec, film=film, meter=meter)
                task = task_of(spec)
            except Exception as exc:
                run = EpisodeRun(_NoEnv(), spec)
                run.fail(exc)
                finished.append((slot, run.finish(), False))
                continue
            build_s = clock() - t0
            t0 = clock()
            try:
                state = policy.begin_episode(run.policy_seed, task)
            except Exception as exc:
                run.fail(exc)
                finished.append((slot, run.finish(), not isinstance(exc, PolicyUnavailableError)))
                continue
            try:
                render = _needs_frame(policy, state, 0)
            except Exception as exc:  # the policy's own failure, as at K = 1
                run.fail(exc)
                finished.append((slot, *_ended(policy, state, run, exc)))
                continue
            run.policy_s += clock() - t0
            try:
                run.reset(render)
            except Exception as exc:
                run.fail(exc)
            if run.done:
                finished.append((slot, *_ended(policy, state, run, None)))
                continue
            live[slot] = _Slot(run, state, build_s)
            return

    while True:
        if finished:  # yielded first: a record may put its episode back (a retry), which the refill then takes
            yield from _drain(finished)
            continue
        if stop():
            raise EpisodeInterrupted
        for slot in range(slots):
            if slot not in live:
                start(slot)
        if finished:
            continue
        if not live:
            return
        for slot in [s for s, held in live.items() if held.own_s() > limit]:
            timed_out = live.pop(slot)
            spec = timed_out.run.spec
            if (end := getattr(policy, "end_episode", None)) is not None:
                end(timed_out.state)
            assert timeout_record is not None, "a timeout needs a timeout record"
            finished.append((slot, timeout_record(spec), False))
        if not live:
            continue
        actions, raised, seconds = _act(policy, live)
        for slot in sorted(live):
            held = live[slot]
            held.run.policy_s += seconds
            if slot not in raised:
                try:
                    render = _needs_frame(policy, held.state, held.run.steps + 1)
                except Exception as exc:  # the policy's own failure, as at K = 1
                    raised[slot] = exc
            if slot in raised:
                held.run.fail(raised[slot])
            else:
                try:
                    held.run.advance(actions[slot], render)
                except NonFiniteActionError as exc:
                    held.run.fail(exc)
                    raised[slot] = exc
                except Exception as exc:
                    held.run.fail(exc)
            if held.run.done:
                del live[slot]
                finished.append((slot, *_ended(policy, held.state, held.run, raised.get(slot))))


def _drain(finished: list[tuple[int, dict[str, Any], bool]]) -> Iterator[tuple[int, dict[str, Any], bool]]:
    while finished:
        yield finished.pop(0)


def _act(policy: BatchPolicy, held: dict[int, _Slot]) -> tuple[dict[int, np.ndarray], dict[int, Exception], float]:
    """The action of each slot, the slots whose policy call raised, and the policy seconds each slot is charged
    (the batched call's time, shared equally)."""
    order = sorted(held)
    t0 = time.perf_counter()
    raised: dict[int, Exception] = {}
    try:
        states, runs = [held[s].state for s in order], [held[s].run for s in order]
        actions = policy.act_batch(states, [r.obs for r in runs], [r.instruction for r in runs])
        result = dict(zip(order, actions, strict=True))
    except Exception:
        # One episode's input may be what raised: each alone, so that only its own episode ends.
        result = {}
        for slot in order:
            run = held[slot].run
            try:
                result[slot] = policy.act_batch([held[slot].state], [run.obs], [run.instruction])[0]
            except Exception as exc:
                raised[slot] = exc
    return result, raised, (time.perf_counter() - t0) / max(len(order), 1)


class _NoEnv:
    """The env of an episode that could not get one: never stepped."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        raise RuntimeError("no env")

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        raise RuntimeError("no env")

    def request_frame(self, render: bool) -> None:
        pass
