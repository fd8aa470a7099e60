"""LIBERO episodes of one policy with every action it gave noted: the in-process and the served policy compared
action for action (test_serve.py, test_remote_vlaeval.py)."""

from __future__ import annotations

import contextlib
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tests.support.cli import ENV, TLCBENCH
from tests.support.wrappers import BatchWrapper
from tlcbench.bench.core.record import TIMING_FIELDS
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.worker import Worker
from tlcbench.policies.base import EndsEpisodes, PerEpisodeFrames, TalksToServer, TaskInfo


class ActionSpy(BatchWrapper):
    """A policy whose actions are noted per episode (by the episode's policy seed)."""

    def __init__(self, policy: Any) -> None:
        super().__init__(policy)
        self.actions: dict[tuple, list[np.ndarray]] = {}
        self._seeds: dict[int, tuple] = {}  # episode state -> its seed
        self._seed: tuple = ()

    # Capabilities are declared, not forwarded: the harness checks them on the class (policies.base protocols).
    def episode_needs_frame(self, state: Any, step: int) -> bool:
        if isinstance(self.policy, PerEpisodeFrames):
            return self.policy.episode_needs_frame(state, step)
        return self.policy.needs_frame(step)

    def end_episode(self, state: Any) -> None:
        if isinstance(self.policy, EndsEpisodes):
            self.policy.end_episode(state)

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self._seed = (seed.entropy, seed.spawn_key)
        self.policy.reset(seed, task)

    def act(self, observation: dict, instruction: str) -> np.ndarray:
        action = self.policy.act(observation, instruction)
        self.actions.setdefault(self._seed, []).append(action)
        return action

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> Any:
        state = self.policy.begin_episode(seed, task)
        self._seeds[id(state)] = (seed.entropy, seed.spawn_key)
        return state

    def act_batch(self, states: list, observations: list, instructions: list) -> list[np.ndarray]:
        actions = self.policy.act_batch(states, observations, instructions)
        for state, action in zip(states, actions, strict=True):
            self.actions.setdefault(self._seeds[id(state)], []).append(action)
        return actions


class ServedActionSpy(ActionSpy):
    """The spy of a policy behind a server: it says which server, as the policy does (`TalksToServer`)."""

    @property
    def server(self) -> Any:
        return self.policy.server

    def server_time(self, episode: Any = None) -> tuple[float, int]:
        return self.policy.server_time(episode)


def noted_episodes(
    policy: Any, k: int = 1, episodes: int = 2, steps: int = 10, image_size: int | None = None
) -> tuple[list[dict], dict[tuple, list[np.ndarray]]]:
    """Episodes of one LIBERO task (one env per slot); 10 steps are two plans of the tiny policy. `image_size`: the
    rendered side (default: the protocol's, as `tlcbench run` renders without --image-size)."""
    spy = ServedActionSpy(policy) if isinstance(policy, TalksToServer) else ActionSpy(policy)
    suite = SUITES.get("libero_object")
    spec = RunSpec(policy=policy.identity.name, checkpoint=None, suite="libero_object", tasks={"libero_object": (0,)},
                   episodes=episodes, max_steps=steps, image_size=image_size)  # fmt: skip
    worker = Worker(spy, suite, envs_per_worker=k)  # type: ignore[arg-type]
    try:
        records = list(InProcessExecutor(worker).run(spec.expand(suite, policy.identity)))
    finally:
        worker.drop_env()
    return sorted(records, key=lambda r: r["init_state"]), spy.actions


def outcome(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in (*TIMING_FIELDS, "key", "policy", "run_id", "server")}


@contextlib.contextmanager
def serving(*args: str, log: Path | None = None) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """`tlcbench serve ARGS` as a user starts it (port 0 unless ARGS give one): its URL and process, stopped with
    SIGTERM (killed after 15 s) at the end; its stderr appended to `log` when given."""
    port = () if "--port" in args else ("--port", "0")
    stderr = log.open("a") if log is not None else subprocess.DEVNULL
    process = subprocess.Popen([TLCBENCH, "serve", *port, *args], stdout=subprocess.PIPE, stderr=stderr, text=True,
                               env=ENV)  # fmt: skip
    try:
        url = process.stdout.readline().strip()  # type: ignore[union-attr]
        assert url.startswith("ws://127.0.0.1:"), f"the server did not come up: {url!r}"
        yield url, process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if log is not None:
            stderr.close()  # type: ignore[union-attr]
