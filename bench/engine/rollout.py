"""The one rollout loop: episodes stepped on a worker's envs, one or several at once, until each ends.

Each slot holds one episode on its own env. At every step the policy gets the observations of all live slots at
once (`act_batch`); with one slot a plain `Policy` is driven through `OneAtATime` (its `reset` and `act`, one call
each). An episode that ends hands its slot to the next episode of the worker's queue at once, so the slots stay
full (`--envs-per-worker`). Records are built by `bench.engine.records`::

    for slot, record in run_episodes(next_spec, env_for, policy, task_of, slots=4):
        ...
    record = run_episode(env, policy, spec, task)          # one episode on one env

A failure of the harness (an exception in the policy or the env, a non-finite action) becomes status "error",
which the tables count apart and never as a policy failure; what kind of error it is (the policy's, the
infrastructure's, a timeout, memory) is decided where it happens (`EpisodeRun.fail`) and stored in the record. A
policy exception in a batched call is retried slot by slot, so it ends only the episode(s) whose own call raises.
An episode over `episode_timeout` seconds of its own time (building its env, its resets and steps, its share of
the batched calls: not the steps of its slot-mates, which it waits for) ends as a timeout error record.

`sim_s` is time spent in the env (reset and steps), `policy_s` time spent in the policy (reset and act),
`wall_s` the whole episode. Cameras render only the frames the policy will read (`needs_frame`); `eager=True`
renders every step, which gives the same inputs, actions and outcome (tests/integration/bench/test_lazy_rendering.py) at
several times the cost. `film=True` renders every step too and hands the episode's video back under
`videos.MEDIA_KEY` (bench/engine/videos.py). With a `bench.engine.change.ChangeMeter` (every Worker has one), a
perturbed episode's record gains `change`: how much its perturbation changed the first observation against its
paired unperturbed episode's.

Stopping is polled (`should_stop`, before every start and step) rather than signalled, because an exception raised
inside LIBERO's reset is swallowed there and the reset retried forever.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tlcbench.bench.core.record import EpisodeRecord
from tlcbench.bench.engine.change import ChangeMeter
from tlcbench.bench.engine.episode_run import EpisodeEnv, EpisodeRun
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.faults import timeout_message
from tlcbench.bench.engine.records import error_record, note_server
from tlcbench.policies.base import (
    BatchPolicy,
    EndsEpisodes,
    PerEpisodeFrames,
    Policy,
    ServerInfo,
    TalksToServer,
    TaskInfo,
)

__all__ = ["EpisodeInterrupted", "OneAtATime", "run_episode", "run_episodes"]


class EpisodeInterrupted(BaseException):
    """A stop was requested: the episode is abandoned without a record (a resume runs it again).

    A BaseException, like KeyboardInterrupt, so that no `except Exception` turns it into an error record.
    """


class OneAtATime:
    """A plain `Policy` as the loop drives every policy: one episode's state (none: the policy keeps it), its
    `reset` and `act` called once each (never batched: `batches` is False)."""

    batches = False

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self.policy.reset(seed, task)

    def episode_needs_frame(self, state: None, step: int) -> bool:
        return self.policy.needs_frame(step)

    def act_batch(
        self, states: Sequence[None], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        assert len(states) == 1, "one episode at a time"
        return [self.policy.act(observations[0], instructions[0])]


class _ServedOneAtATime(OneAtATime):
    """`OneAtATime` of a policy behind a server: the record says which server, and the time waited on it."""

    policy: TalksToServer  # type: ignore[assignment]

    @property
    def server(self) -> ServerInfo:
        return self.policy.server

    def server_time(self, state: None = None) -> tuple[float, int]:
        return self.policy.server_time()


def _driven(policy: Policy, slots: int) -> BatchPolicy:
    """The policy as the loop drives it: itself when it acts for several episodes at once, else `OneAtATime`."""
    if slots > 1:
        assert isinstance(policy, BatchPolicy) and policy.batches, "several slots need a policy that batches"
        return policy
    return _ServedOneAtATime(policy) if isinstance(policy, TalksToServer) else OneAtATime(policy)


def _needs_frame(policy: BatchPolicy, state: Any, step: int) -> bool:
    if isinstance(policy, PerEpisodeFrames):
        return bool(policy.episode_needs_frame(state, step))
    return bool(policy.needs_frame(step))  # type: ignore[attr-defined]  # a BatchPolicy is a Policy too


def _ended(policy: BatchPolicy, state: Any, run: EpisodeRun) -> EpisodeRecord:
    """The record of an episode that ended (the policy is told, when it wants to be)."""
    if isinstance(policy, EndsEpisodes):
        policy.end_episode(state)
    record = run.finish()
    note_server(record, policy, state)
    return record


@dataclass
class _Slot:
    run: EpisodeRun
    state: Any
    build_s: float  # building the episode's env: on its clock, though neither sim_s nor policy_s

    def own_s(self) -> float:
        return self.build_s + self.run.sim_s + self.run.policy_s


def _never() -> bool:
    return False


class _NoEnv:
    """The env of an episode that could not get one: never stepped."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        raise RuntimeError("no env")

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        raise RuntimeError("no env")

    def request_frame(self, render: bool) -> None:
        pass


def run_episodes(
    next_spec: Callable[[], EpisodeSpec | None],
    env_for: Callable[[int, EpisodeSpec], EpisodeEnv],
    policy: Policy,
    task_of: Callable[[EpisodeSpec], TaskInfo],
    slots: int = 1,
    should_stop: Callable[[], bool] | None = None,
    *,
    episode_timeout: float | None = None,
    eager: bool = False,
    film: bool = False,
    meter: ChangeMeter | None = None,
) -> Iterator[tuple[int, EpisodeRecord]]:
    """(slot, record) of each episode as it ends; EpisodeInterrupted when `should_stop` answers True.

    `env_for(slot, spec)` gives the slot's env for an episode (raising: the episode's error record). With `slots`
    above 1 the policy must batch (`BatchPolicy` with `batches`).
    """
    driven = _driven(policy, slots)
    stop = should_stop or _never
    live: dict[int, _Slot] = {}
    finished: list[tuple[int, EpisodeRecord]] = []
    clock = time.perf_counter
    limit = float("inf") if episode_timeout is None else episode_timeout

    def start(slot: int) -> None:
        """Fill `slot` with the next episode that starts (episodes that fail to start end at once, in `finished`)."""
        while (spec := next_spec()) is not None:
            t0 = clock()
            try:
                run = EpisodeRun(env_for(slot, spec), spec, eager=eager, film=film, meter=meter)
                task = task_of(spec)
            except Exception as exc:
                run = EpisodeRun(_NoEnv(), spec)
                run.fail(exc, by_policy=False)
                finished.append((slot, run.finish()))
                continue
            build_s = clock() - t0
            t0 = clock()
            try:
                state = driven.begin_episode(run.policy_seed, task)
            except Exception as exc:
                run.fail(exc, by_policy=True)
                record = run.finish()
                note_server(record, driven)
                finished.append((slot, record))
                continue
            try:
                render = _needs_frame(driven, state, 0)
            except Exception as exc:
                run.fail(exc, by_policy=True)
                finished.append((slot, _ended(driven, state, run)))
                continue
            run.policy_s += clock() - t0
            try:
                run.reset(render)
            except Exception as exc:
                run.fail(exc, by_policy=False)
            if run.done:
                finished.append((slot, _ended(driven, state, run)))
                continue
            live[slot] = _Slot(run, state, build_s)
            return

    while True:
        if finished:  # yielded first: a record may put its episode back (a retry), which the refill then takes
            yield finished.pop(0)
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
            if isinstance(driven, EndsEpisodes):
                driven.end_episode(timed_out.state)
            finished.append((slot, error_record(timed_out.run.spec, timeout_message(limit), "timeout")))
        if not live:
            continue
        actions, raised, seconds = _act(driven, live)
        for slot in sorted(live):
            held = live[slot]
            held.run.policy_s += seconds
            if slot not in raised:
                try:
                    render = _needs_frame(driven, held.state, held.run.steps + 1)
                except Exception as exc:  # the policy's own failure
                    raised[slot] = exc
            if slot in raised:
                held.run.fail(raised[slot], by_policy=True)
            else:
                try:
                    held.run.advance(actions[slot], render)
                except Exception as exc:  # the env's (a non-finite action is the policy's: faults.error_kind)
                    held.run.fail(exc, by_policy=False)
            if held.run.done:
                del live[slot]
                finished.append((slot, _ended(driven, held.state, held.run)))


def _act(policy: BatchPolicy, held: dict[int, _Slot]) -> tuple[dict[int, np.ndarray], dict[int, Exception], float]:
    """The action of each slot, the slots whose policy call raised, and the policy seconds each slot is charged
    (the batched call's time, shared equally)."""
    order = sorted(held)
    t0 = time.perf_counter()
    raised: dict[int, Exception] = {}
    states, runs = [held[s].state for s in order], [held[s].run for s in order]
    try:
        result = dict(zip(order, policy.act_batch(states, [r.obs for r in runs], [r.instruction for r in runs]),
                          strict=True))  # fmt: skip
    except Exception as exc:
        result = {}
        if len(order) == 1:
            raised[order[0]] = exc
        else:  # one episode's input may be what raised: each alone, so that only its own episode ends
            for slot in order:
                run = held[slot].run
                try:
                    result[slot] = policy.act_batch([held[slot].state], [run.obs], [run.instruction])[0]
                except Exception as one:
                    raised[slot] = one
    return result, raised, (time.perf_counter() - t0) / max(len(order), 1)


def run_episode(
    env: EpisodeEnv,
    policy: Policy,
    spec: EpisodeSpec,
    task: TaskInfo,
    should_stop: Callable[[], bool] | None = None,
    *,
    eager: bool = False,
    film: bool = False,
    meter: ChangeMeter | None = None,
) -> EpisodeRecord:
    """Run `spec` on `env` (built for its task) with `policy`: the one loop with one slot. EpisodeInterrupted when
    `should_stop` answers True."""
    specs = iter([spec])
    episodes = run_episodes(lambda: next(specs, None), lambda slot, spec: env, policy, lambda spec: task, 1,
                            should_stop, eager=eager, film=film, meter=meter)  # fmt: skip
    ((_, record),) = episodes
    return record
