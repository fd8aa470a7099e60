"""`tlcbench serve`: any registry policy behind openpi's wire, evaluated by simulators that load no policy.

What a user relies on: openpi's own client (the real `openpi-client` 0.1.2, in .venv-openpi) gets from the server
the actions the policy gives in process, through tlcbench's extension and through openpi's plain LIBERO request;
LIBERO episodes served at batch 1 are the in-process episodes action for action, also two at once by two
inference threads; batching across sessions keeps outcomes and steps (two workers' sessions too), and with two
threads a batch fills before the other thread takes a request; bad options are refused in one line; one
session's NaN or exception ends only its episode, a client that leaves frees its session; a server killed and
restarted during a 2-worker run loses and duplicates nothing."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.support.cli import ENV, TLCBENCH, stored_records
from tests.support.served import noted_episodes, outcome, serving
from tlcbench.bench.cli import app
from tlcbench.bench.engine.registry import POLICIES
from tlcbench.bench.serving.model import ServedModel
from tlcbench.bench.serving.server import PolicyServer
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.baselines import RandomPolicy
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote import OpenPIPolicy, ReplyError, ServerError
from tlcbench.policies.remote.connection import WebsocketLink
from tlcbench.policies.remote.extension import seed_to_wire
from tlcbench.policies.remote.profiles import axis_angle
from tlcbench.policies.tiny import INSTRUCTIONS, TinyEncoders, save_untrained

ROOT = Path(__file__).parents[3]
OPENPI_PYTHON = ROOT / ".venv-openpi" / "bin" / "python"
TASK = TaskInfo("libero_object", 0, "task", INSTRUCTIONS[0])
SEED = np.random.SeedSequence(11, spawn_key=(5,))


@pytest.fixture(scope="module")
def checkpoint(tiny_encoders: TinyEncoders, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Multitask DiT (2 observation steps, chunks of 8) taking the 224x224 frames `tlcbench run` renders."""
    size = (tiny_encoders.image_size, tiny_encoders.image_size)
    folder = tmp_path_factory.mktemp("served") / "pretrained_model"
    return save_untrained("multi_task_dit", folder, tiny_encoders, draw_adaln=True, image_resize_shape=size,
                          n_obs_steps=2, horizon=16, n_action_steps=8)  # fmt: skip


@contextlib.contextmanager
def _serving(checkpoint: Path, *args: str, port: int = 0, log: Path | None = None) -> Iterator[tuple[str, Any]]:
    """`tlcbench serve` of the tiny checkpoint as a user starts it; its URL and process."""
    with serving("--policy", "multi_task_dit", "--checkpoint", str(checkpoint), "--port", str(port), *args,
                 log=log) as served:  # fmt: skip
        yield served


@pytest.fixture(scope="module")
def in_process(checkpoint: Path) -> tuple[list[dict], dict[tuple, list[np.ndarray]]]:
    """The records and actions of 2 episodes of 10 steps with the policy in process."""
    local = POLICIES.get("multi_task_dit")(checkpoint=str(checkpoint))
    try:
        return noted_episodes(local)
    finally:
        local.close()


@pytest.fixture(scope="module")
def served(checkpoint: Path) -> Iterator[str]:
    with _serving(checkpoint, "--max-batch", "4", "--batch-wait-ms", "20") as (url, _):
        yield url


# -- openpi's own client --

OPENPI_CLIENT = """
import json, sys, numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
url, inputs, out = sys.argv[1], dict(np.load(sys.argv[2], allow_pickle=False)), sys.argv[3]
start = json.loads(inputs.pop("start").tobytes())
client = WebsocketClientPolicy(host=url)
metadata = client.get_server_metadata()
assert "tlcbench.episode/1" in metadata["extensions"], metadata
flags = [client.infer({"tlcbench/episode_start": start})["tlcbench/needs_frame"]]
native = []
for step in range(int(inputs["steps"])):
    obs = {"robot_state": {"eef": {"pos": inputs[f"pos{step}"], "quat": inputs[f"quat{step}"]},
                           "gripper": {"qpos": inputs[f"qpos{step}"]}}}
    if flags[-1]:
        obs["pixels"] = {"image": inputs[f"image{step}"], "image2": inputs[f"image2_{step}"]}
    reply = client.infer({"tlcbench/step": step, "observation": obs, "prompt": start["task"]["instruction"]})
    native.append(reply["actions"][0])
    flags.append(bool(reply["tlcbench/needs_frame"]))
plain = WebsocketClientPolicy(host=url).infer({
    "observation/image": inputs["image0"][::-1, ::-1], "observation/wrist_image": inputs["image2_0"][::-1, ::-1],
    "observation/state": inputs["state0"], "prompt": start["task"]["instruction"]})["actions"]
np.savez(out, native=np.stack(native), flags=np.array(flags), plain=plain)
"""


def test_openpis_own_client_gets_the_in_process_actions(served: str, checkpoint: Path, tmp_path: Path) -> None:
    """The real openpi-client, through the extension (an episode of 17 steps, two plans, frames only where the
    policy reads them) and through openpi's plain LIBERO request (one chunk), against the policy in this process."""
    policy = POLICIES.get("multi_task_dit")(checkpoint=str(checkpoint))
    rng = np.random.default_rng(3)
    steps, inputs, expected, flags = 17, {}, [], []
    policy.reset(SEED, TASK)
    for step in range(steps):
        flags.append(policy.needs_frame(step))
        observation = synthetic_observation(rng, 224)
        robot = observation["robot_state"]
        inputs |= {f"pos{step}": robot["eef"]["pos"], f"quat{step}": robot["eef"]["quat"],
                   f"qpos{step}": robot["gripper"]["qpos"], f"image{step}": observation["pixels"]["image"],
                   f"image2_{step}": observation["pixels"]["image2"]}  # fmt: skip
        if not flags[-1]:
            del observation["pixels"]
        expected.append(policy.act(observation, TASK.instruction))
    flags.append(policy.needs_frame(steps))
    first = inputs["pos0"], axis_angle(inputs["quat0"]), inputs["qpos0"]
    inputs["state0"] = np.concatenate(first).astype(np.float32)
    start = {"seed": seed_to_wire(SEED), "task": {"instruction": TASK.instruction, "suite": TASK.suite}}
    np.savez(tmp_path / "in.npz", steps=steps, start=np.frombuffer(json.dumps(start).encode(), np.uint8), **inputs)
    done = subprocess.run([str(OPENPI_PYTHON), "-c", OPENPI_CLIENT, served, str(tmp_path / "in.npz"),
                           str(tmp_path / "out.npz")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    theirs = np.load(tmp_path / "out.npz")
    assert theirs["flags"].tolist() == flags and flags.count(True) < len(flags)  # frames only when read
    np.testing.assert_array_equal(theirs["native"], np.stack(expected))  # bit for bit
    # openpi's plain request: images already rotated, the 8-dim state; a chunk of the policy's 8 actions.
    policy.reset(np.random.SeedSequence(0), TaskInfo("served", 0, TASK.instruction, TASK.instruction))
    plain_obs = {"agent_pos": inputs["state0"], "pixels": {"image": inputs["image0"], "image2": inputs["image2_0"]}}
    chunk = [policy.act(plain_obs, TASK.instruction) for _ in range(8)]
    np.testing.assert_array_equal(theirs["plain"], np.stack(chunk))
    policy.close()


# -- LIBERO episodes served --
def test_libero_episodes_served_are_the_in_process_ones_and_batching_keeps_outcomes(
    served: str, in_process: tuple[list[dict], dict[tuple, list[np.ndarray]]]
) -> None:
    expected, expected_actions = in_process
    remote = OpenPIPolicy(url=served)
    try:
        records, actions = noted_episodes(remote)
        assert [outcome(r) for r in records] == [outcome(r) for r in expected]
        assert all(r["status"] == "ok" and r["steps"] == 10 for r in records), records
        assert len(expected_actions) == 2
        for seed, taken in expected_actions.items():
            np.testing.assert_array_equal(np.stack(actions[seed]), np.stack(taken), err_msg=str(seed))
        assert all(r["server"]["profile"] == "tlcbench" and r["server"]["requests"] == 11 for r in records)
        # Two episodes in lockstep on two connections, batched by the server: the same outcomes, actions equal
        # to float32 rounding (a batch's rows may differ from an episode's alone in the last bits).
        batched, batched_actions = noted_episodes(remote, k=2)
        assert [outcome(r) for r in batched] == [outcome(r) for r in expected]
        for seed, taken in expected_actions.items():
            np.testing.assert_allclose(np.stack(batched_actions[seed]), np.stack(taken), atol=1e-5)
    finally:
        remote.close()


def test_two_inference_threads_serve_two_episodes_at_once_with_the_in_process_actions(
    checkpoint: Path, in_process: tuple[list[dict], dict[tuple, list[np.ndarray]]], tmp_path: Path
) -> None:
    expected, expected_actions = in_process
    log = tmp_path / "server.log"
    with _serving(checkpoint, "--inference-threads", "2", log=log) as (url, _):
        remote = OpenPIPolicy(url=url)
        try:  # two episodes in lockstep, each on its connection: each batch of one, on whichever thread is free
            records, actions = noted_episodes(remote, k=2)
        finally:
            remote.close()
    assert [outcome(r) for r in records] == [outcome(r) for r in expected]
    for seed, taken in expected_actions.items():  # bit for bit: each thread its own copy, each episode its noise
        np.testing.assert_array_equal(np.stack(actions[seed]), np.stack(taken), err_msg=str(seed))
    text = log.read_text()
    assert "batches of up to 1, 2 inference threads" in text, text
    by_thread = re.search(r"\(mean 1\.00, (\d+) \+ (\d+) by thread\)", text)
    assert by_thread and min(int(n) for n in by_thread.groups()) > 0, text  # both threads served


def test_an_episode_starts_without_touching_the_shared_policy(checkpoint: Path) -> None:
    # The server begins episodes beside the plans of its inference threads: the policy's queues stay as they are.
    policy = POLICIES.get("multi_task_dit")(checkpoint=str(checkpoint))
    try:
        model = ServedModel(policy)
        assert model.shared
        before = policy.policy._queues
        session = model.open_session()
        assert model.begin(session, SEED, TASK)  # a policy that reads images needs them at step 0
        assert policy.policy._queues is before
        queues = session.state.queues
        assert {k: q.maxlen for k, q in queues.items()} == {k: q.maxlen for k, q in before.items()}
        assert not any(queues.values()) and all(q is not before[k] for k, q in queues.items())
    finally:
        policy.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--max-batch", "0"], "--max-batch must be at least 1, got 0"),
        (["--inference-threads", "0"], "--inference-threads must be at least 1, got 0"),
        (["--batch-wait-ms", "-1"], "--batch-wait-ms must not be negative, got -1.0"),
        (["--port", "70000"], "--port must be in 0..65535, got 70000"),
    ],
)
def test_serve_refuses_bad_options_in_one_line(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, ["serve", "--policy", "zero", *args])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [f"error: {message}"]


# -- Faults of one session --


class _Faulty(RandomPolicy):
    """Random actions, but a NaN from step 2 for "nan" instructions and an exception for "raise" ones."""

    name = "faulty"

    def __init__(self) -> None:
        super().__init__()
        self.steps = 0

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        super().reset(seed, task)
        self.steps = 0

    def act(self, observation: dict, instruction: str) -> np.ndarray:
        self.steps += 1
        if instruction == "raise" and self.steps >= 2:
            raise RuntimeError("fault on purpose")
        action = super().act(observation, instruction)
        return np.full(7, np.nan) if instruction == "nan" and self.steps >= 2 else action


def _wait_for(condition: Any, seconds: float = 10.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@contextlib.contextmanager
def _in_thread(server: PolicyServer) -> Iterator[str]:
    ready = threading.Event()
    thread = threading.Thread(target=lambda: __import__("asyncio").run(server.run(lambda _: ready.set())))
    thread.start()
    try:
        assert ready.wait(30)
        yield f"ws://127.0.0.1:{server.port}"
    finally:
        server.stop()
        thread.join(30)


def test_one_sessions_nan_or_exception_ends_only_its_episode_and_a_client_that_leaves_frees_its_session() -> None:
    server = PolicyServer(ServedModel(_Faulty()), port=0, max_batch=3, batch_wait_ms=50)
    observation = {"robot_state": {}}
    with _in_thread(server) as url:
        clients = {name: OpenPIPolicy(url=url) for name in ("ok", "nan", "raise")}
        try:
            for name, client in clients.items():
                client.reset(np.random.SeedSequence(1), TaskInfo("s", 0, name, name))
            episodes = [c._episode for c in clients.values()]
            first = clients["ok"].act_batch(episodes, [observation] * 3, list(clients))
            assert all(np.isfinite(a).all() for a in first)
            with pytest.raises(ReplyError, match="NaN"):  # the first failure, of "nan"
                clients["ok"].act_batch(episodes, [observation] * 3, list(clients))
            # Each alone: its own reply, nothing sent twice.
            assert np.isfinite(clients["ok"].act_batch([episodes[0]], [observation], ["ok"])[0]).all()
            with pytest.raises(ReplyError, match=r"'actions' holds NaN or inf \(row\(s\) 0\)"):
                clients["nan"].act_batch([episodes[1]], [observation], ["nan"])
            with pytest.raises(ServerError, match="RuntimeError: fault on purpose"):
                clients["raise"].act_batch([episodes[2]], [observation], ["raise"])
            assert max(server.batches) > 1  # the sessions were served together
            stray = WebsocketLink(url)  # a step without an episode: its own error, refused before any batch
            stray.connect()
            with pytest.raises(ServerError, match="a tlcbench/step before any tlcbench/episode_start"):
                stray.ask({"tlcbench/step": 0, "observation": observation, "prompt": "ok"})
            assert clients["ok"].act(observation, "ok").shape == (7,)  # the others go on
            _wait_for(lambda: server.sessions == 2)  # the server ended the session that raised
            clients["nan"].close()  # mid-episode: its session is freed
            _wait_for(lambda: server.sessions == 1)
            assert clients["ok"].act(observation, "ok").shape == (7,)
        finally:
            for client in clients.values():
                client.close()


def test_with_two_inference_threads_a_batch_fills_before_the_other_thread_takes_a_request() -> None:
    # Two sessions' requests sent together: one thread gathers both, the idle one takes neither.
    server = PolicyServer(ServedModel(RandomPolicy(), lanes=2), port=0, max_batch=2, batch_wait_ms=500)
    observation = {"robot_state": {}}
    with _in_thread(server) as url:
        clients = [OpenPIPolicy(url=url) for _ in range(2)]
        try:
            for client in clients:
                client.reset(np.random.SeedSequence(1), TaskInfo("s", 0, "ok", "ok"))
            episodes = [c._episode for c in clients]
            for _ in range(3):
                clients[0].act_batch(episodes, [observation] * 2, ["ok"] * 2)
        finally:
            for client in clients:
                client.close()
    assert server.batches == [2, 2, 2]


# -- A server killed during a run --
def test_two_workers_against_one_batching_server_give_the_outcomes_of_batch_one(
    checkpoint: Path, tmp_path: Path
) -> None:
    log, out = tmp_path / "server.log", tmp_path / "served"
    with _serving(checkpoint, "--max-batch", "4", "--batch-wait-ms", "20", log=log) as (url, _):
        run = subprocess.run([TLCBENCH, "run", "--policy", "openpi", "--url", url, "--suite", "libero_object",
                              "--tasks", "0", "--episodes", "4", "--max-steps", "10", "--workers", "2",
                              "--envs-per-worker", "2", "--out", str(out)],
                             capture_output=True, text=True, env=ENV, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    served = {r["init_state"]: outcome(r) for r in stored_records(out)}
    local = POLICIES.get("multi_task_dit")(checkpoint=str(checkpoint))
    try:
        expected, _ = noted_episodes(local, episodes=4)  # one at a time, in process
    finally:
        local.close()
    assert len(served) == 4 and served == {r["init_state"]: outcome(r) for r in expected}
    mean = re.search(r"in \d+ batches \(mean ([\d.]+)", log.read_text())
    assert mean and float(mean.group(1)) > 1, log.read_text()[-2000:]  # the sessions were batched


def test_a_server_killed_and_restarted_during_a_two_worker_run_loses_and_duplicates_nothing(
    checkpoint: Path, tmp_path: Path
) -> None:
    log, out = tmp_path / "server.log", tmp_path / "served"
    common = ("--suite", "libero_object", "--tasks", "0", "--episodes", "3", "--max-steps", "24", "--retries", "2")
    with _serving(checkpoint, log=log) as (url, server):
        port = url.rsplit(":", 1)[1]
        run = subprocess.Popen([TLCBENCH, "run", "--policy", "openpi", "--url", url, *common, "--workers", "2",
                                "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=ENV)  # fmt: skip
        deadline = time.monotonic() + 300
        while not stored_records(out) and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert run.poll() is None, run.communicate()
        os.kill(server.pid, signal.SIGKILL)  # mid-run: the next episodes are in flight
        server.wait()
    with _serving(checkpoint, port=int(port), log=log):
        _, stderr = run.communicate(timeout=300)
    assert run.returncode == 0, stderr
    records = stored_records(out)
    assert len(records) == len({r["key"] for r in records}) == 3  # none lost, none twice
    assert sum(r["retries"] for r in records) >= 1  # what was in flight was run again
    # The uninterrupted run: the same episodes with the policy in process.
    local = POLICIES.get("multi_task_dit")(checkpoint=str(checkpoint))
    expected, _ = noted_episodes(local, episodes=3, steps=24)
    local.close()
    served = {r["init_state"]: outcome(r) | {"retries": 0} for r in records}
    assert served == {r["init_state"]: outcome(r) for r in expected}, log.read_text()[-2000:]
