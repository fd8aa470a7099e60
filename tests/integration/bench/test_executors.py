"""Executors: outcomes do not depend on where or after what an episode runs, and a dead worker never hangs a run."""

from __future__ import annotations

import multiprocessing
import os
import signal
from typing import Any

import numpy as np

from tlcbench.bench.core.record import TIMING_FIELDS
from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec
from tlcbench.bench.engine.executors import InProcessExecutor, ProcessPoolExecutor
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.worker import Worker, WorkerSetup
from tlcbench.policies.baselines import RandomPolicy

SUITE = "libero_object"


class TrajectoryRandomPolicy(RandomPolicy):
    """The random policy, also keeping the end-effector positions it observed, to compare whole trajectories."""

    def reset(self, seed: np.random.SeedSequence, task: Any) -> None:
        super().reset(seed, task)
        self.trajectory: list[list[float]] = []

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        self.trajectory.append(observation["robot_state"]["eef"]["pos"].tolist())
        return super().act(observation, instruction)


def episodes(n: int, max_steps: int) -> list[EpisodeSpec]:
    spec = RunSpec(policy="random", checkpoint=None, suite=SUITE, tasks={SUITE: (0,)}, episodes=n, max_steps=max_steps)
    return spec.expand(SUITES.get(SUITE), RandomPolicy().identity)


def outcome(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}


def run_recording(specs: list[EpisodeSpec]) -> tuple[list[dict], list[list[list[float]]]]:
    """Records and trajectories of `specs` run one after the other by one in-process worker (one env)."""
    policy = TrajectoryRandomPolicy()
    worker = Worker(policy, SUITES.get(SUITE))
    records, trajectories = [], []
    try:
        for record in InProcessExecutor(worker).run(specs):
            records.append(record)
            trajectories.append(policy.trajectory)
    finally:
        worker.close()
    return records, trajectories


def test_two_worker_processes_give_the_records_of_one_in_process_worker() -> None:
    specs = episodes(2, max_steps=10)
    in_process, trajectories = run_recording(specs)
    pooled = list(ProcessPoolExecutor(WorkerSetup(suite=SUITE, policy="random"), workers=2).run(specs))
    assert {r["status"] for r in in_process + pooled} == {"ok"}
    assert sorted(map(outcome, pooled), key=lambda r: r["key"]) == sorted(
        map(outcome, in_process), key=lambda r: r["key"]
    )

    # In the pool each episode had a fresh env; in-process the second one reused the first one's env.
    # The trajectory of that episode run alone must be the same: nothing carries over between episodes.
    _, alone = run_recording(specs[1:])
    assert alone[0] == trajectories[1]
    assert trajectories[0] != trajectories[1]  # ... and the episodes do differ


def test_a_killed_worker_becomes_error_records_and_the_run_goes_on() -> None:
    specs = episodes(4, max_steps=5)
    run = ProcessPoolExecutor(WorkerSetup(suite=SUITE, policy="random"), workers=1).run(specs)
    records = [next(run)]
    for child in multiprocessing.active_children():  # the pool's worker process
        os.kill(child.pid, signal.SIGKILL)
    records += list(run)  # must end: no hang on a dead pool

    assert sorted(r["key"] for r in records) == sorted(e.key for e in specs)  # each episode exactly once
    by_key = {r["key"]: r for r in records}
    lost = [r for r in records if r["status"] == "error"]
    assert lost and all(r["error"].startswith("BrokenProcessPool") for r in lost)
    assert not any(r["success"] for r in lost)
    # The first episode finished before the kill; the last one ran on a fresh pool.
    assert by_key[specs[0].key]["status"] == by_key[specs[-1].key]["status"] == "ok"
