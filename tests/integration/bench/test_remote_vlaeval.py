"""`--policy vla_eval` against the REAL third-party server: vla-eval 0.8.0's own `PredictModelServer` (in the dev
extra of our venv: it fits our pins) serving a small deterministic model (vlaeval_test_server.py) on loopback, as
a process of its own.

What a user relies on: one observation per env step reaches the server with 256x256 uint8 frames flipped as
vla-eval's LIBERO benchmark flips them and the cameras and state its HELLO asked for; with --envs-per-worker K,
K sessions, each episode getting what it would alone; records say which server and model were evaluated and how
long each episode waited; a resume is refused when another model is behind the URL;
an `error` message, a timeout and a reply that can't be executed each end as what they are; a server of the other
wire is named as such; a server that is not up is one line with nothing written. And vla-eval's own LeRobot bridge
(its `model_servers/lerobot.py`, started as a user starts it) serving a tiny LeRobot checkpoint made here plays
the episodes the same checkpoint plays in process.
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.support.cli import ENV, built_environment, error_line, run_tlcbench, stored_records
from tests.support.served import noted_episodes, outcome
from tlcbench.bench.engine.registry import POLICIES
from tlcbench.bench.tools.perf_serve import VLAEVAL_BRIDGE_PROFILE, vlaeval_serving
from tlcbench.policies.base import PolicyUnavailableError, TaskInfo
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote import ReplyError, ServedModelChangedError, ServerError, VlaEvalPolicy, WrongWireError
from tlcbench.policies.remote.connection import WebsocketLink
from tlcbench.policies.tiny import TinyEncoders, save_untrained

ROOT = Path(__file__).parents[3]
HERE = Path(__file__).parents[2] / "support"  # the test servers
BOTH = {"send_wrist_image": True, "send_state": True}
TASK = TaskInfo("libero_object", 0, "task", "pick up the alphabet soup and place it in the basket")


@dataclass
class VlaEvalServer:
    """One vlaeval_test_server.py process: its URL, the control file that picks its answers, its message log."""

    url: str
    control: Path
    log: Path

    def answer(self, **control: object) -> None:
        self.control.write_text(json.dumps(control, sort_keys=True))

    def messages(self, kind: str) -> list[dict]:
        lines = self.log.read_text().splitlines() if self.log.exists() else []
        return [m for m in map(json.loads, lines) if m["kind"] == kind]

    def settled(self, kind: str, count: int, timeout: float = 5.0) -> list[dict]:
        """The messages of `kind` once `count` have arrived: episode_end has no reply to wait for."""
        deadline = time.monotonic() + timeout
        while len(self.messages(kind)) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.messages(kind)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _healthy(port: int, path: str) -> bool:
    with contextlib.suppress(OSError):
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
        connection.request("GET", path)
        return connection.getresponse().status == 200
    return False


@contextlib.contextmanager
def _process(args: list[str], port: int, health: str, log: Path) -> Iterator[None]:
    with log.open("w") as output:
        process = subprocess.Popen(args, stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while not _healthy(port, health):
            assert process.poll() is None, log.read_text()
            assert time.monotonic() < deadline, f"the server did not come up: {log.read_text()}"
            time.sleep(0.1)
        yield
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


@contextlib.contextmanager
def _serving(folder: Path, observation_params: dict, port: int | None = None) -> Iterator[VlaEvalServer]:
    folder.mkdir(parents=True, exist_ok=True)
    port = port or _free_port()
    server = VlaEvalServer(f"ws://127.0.0.1:{port}", folder / "control.json", folder / "messages.jsonl")
    args = [sys.executable, str(HERE / "vlaeval_test_server.py"), "--port", str(port), "--control", str(server.control)]
    args += ["--log", str(server.log), "--observation-params", json.dumps(observation_params)]
    with _process(args, port, "/health", folder / "server.log"):
        yield server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[VlaEvalServer]:
    with _serving(tmp_path_factory.mktemp("vlaeval-server"), BOTH) as running:
        yield running


# -- The client policy against the real server --


def test_one_observation_a_step_as_vlaevals_libero_benchmark_sends_it(server: VlaEvalServer) -> None:
    server.answer(mode="ok", test="steps")
    policy = VlaEvalPolicy(url=server.url, image_format="png")  # vla-eval's own default (the run below: raw)
    try:
        hello = policy.server.metadata
        assert (hello["model_server"], hello["protocol_version"], hello["observation_params"]) == (
            "DeterministicServer", 1, BOTH)  # fmt: skip
        server.log.unlink(missing_ok=True)
        observation = synthetic_observation(np.random.default_rng(0), 256)
        policy.reset(np.random.SeedSequence(0), TASK)
        actions = np.stack([policy.act(observation, TASK.instruction) for _ in range(12)])
        assert policy.server_time()[1] == 12 and policy.server_time()[0] > 0
    finally:
        policy.close()
    # The server keeps the chunk of 10: it predicts at steps 0 and 10, and answers each observation with one action.
    assert [m["step"] for m in server.messages("predict")] == [0, 10]
    np.testing.assert_array_equal(actions[:, 6], [-1.0] * 5 + [1.0] * 5 + [-1.0, -1.0])  # -0.3 -> -1, 0.0 -> +1
    [start] = server.messages("episode_start")
    task = {"name": TASK.instruction, "suite": "libero_object", "task_id": 0, "task": "task"}
    assert start["payload"]["task"] == task
    assert [m["payload"] for m in server.settled("episode_end", 1)] == [{"steps": 12}]  # sent at close
    first = server.messages("observation")[0]
    assert first["keys"] == ["images", "states", "task_description"] and first["task_description"] == TASK.instruction
    flipped = np.ascontiguousarray(observation["pixels"]["image"][::-1, ::-1])  # 256 already: no resize
    assert first["images"]["agentview"]["sha256"] == hashlib.sha256(flipped.tobytes()).hexdigest()
    assert first["images"]["wrist"]["shape"] == [256, 256, 3] and first["states_dtype"] == "<f8"


def test_several_episodes_at_once_each_on_a_session_of_its_own(server: VlaEvalServer) -> None:
    """--envs-per-worker K: K connections, one vla-eval session each; every episode gets what it would alone."""
    server.answer(mode="ok", test="batch")
    policy = VlaEvalPolicy(url=server.url)
    observations = [synthetic_observation(np.random.default_rng(seed), 256) for seed in (1, 2)]
    try:
        alone = []
        for observation in observations:
            policy.reset(np.random.SeedSequence(0), TASK)
            alone.append(np.stack([policy.act(observation, TASK.instruction) for _ in range(11)]))
        server.log.unlink(missing_ok=True)
        episodes = [policy.begin_episode(np.random.SeedSequence(0), TASK) for _ in observations]
        together = np.stack([policy.act_batch(episodes, observations, [TASK.instruction] * 2) for _ in range(11)])
        for episode in episodes:
            assert policy.server_time(episode)[1] == 11
            policy.end_episode(episode)
    finally:
        policy.close()
    np.testing.assert_array_equal(together[:, 0], alone[0])
    np.testing.assert_array_equal(together[:, 1], alone[1])
    sessions = {m["session"] for m in server.messages("observation")}
    assert len(sessions) == 2 and len(server.messages("observation")) == 22
    # The two together, and the second one alone, whose episode ends at close.
    assert [m["payload"] for m in server.settled("episode_end", 3)] == [{"steps": 11}] * 3


@pytest.mark.parametrize(
    ("control", "error", "message"),
    [
        ({"mode": "bad_shape"}, ReplyError, r"'actions' has shape \(6,\); expected \(H, 7\)"),
        ({"mode": "nan"}, ReplyError, r"'actions' holds NaN or inf"),
        ({"mode": "no_actions"}, ReplyError, r"has no 'actions' \(its keys: 'velocity'\)"),
        ({"mode": "raise", "from": 1}, ServerError, "failed: observation_failed: ValueError: test server refuses"),
    ],
)
def test_unusable_replies_of_the_real_server_say_what_was_wrong(
    server: VlaEvalServer, control: dict, error: type, message: str
) -> None:
    policy = VlaEvalPolicy(url=server.url)
    observation = synthetic_observation(np.random.default_rng(0), 256)
    server.answer(**control, test="unusable")
    try:
        policy.reset(np.random.SeedSequence(0), TASK)
        with pytest.raises(error, match=message):
            for _ in range(4):  # the NaN is in the chunk's 4th action
                policy.act(observation, TASK.instruction)
        server.answer(mode="ok")
        policy.reset(np.random.SeedSequence(0), TASK)  # vla-eval keeps the connection after an error
        assert policy.act(observation, TASK.instruction).shape == (7,)
    finally:
        server.answer(mode="ok")
        policy.close()


def test_a_silent_server_is_an_infrastructure_error_and_the_next_episode_reconnects(server: VlaEvalServer) -> None:
    policy = VlaEvalPolicy(url=server.url, reply_timeout_s=0.3)
    observation = synthetic_observation(np.random.default_rng(0), 256)
    server.answer(mode="sleep", s=1.0)
    try:
        policy.reset(np.random.SeedSequence(0), TASK)
        with pytest.raises(PolicyUnavailableError, match=r"no reply from .* within 0.3 s"):
            policy.act(observation, TASK.instruction)
        server.answer(mode="ok")
        time.sleep(1.0)  # the late predict ends (vla-eval runs one predict at a time)
        policy.reset(np.random.SeedSequence(0), TASK)
        assert policy.act(observation, TASK.instruction).shape == (7,)
    finally:
        server.answer(mode="ok")
        policy.close()


def test_a_server_killed_and_restarted_is_reached_again_and_another_model_refused(tmp_path: Path) -> None:
    port = _free_port()
    observation = synthetic_observation(np.random.default_rng(0), 256)
    with _serving(tmp_path / "first", BOTH, port) as first:
        policy = VlaEvalPolicy(url=first.url, reconnect_delays_s=(0.2,) * 10)
        policy.reset(np.random.SeedSequence(0), TASK)
        policy.act(observation, TASK.instruction)
    try:
        with pytest.raises(PolicyUnavailableError):  # the episode in flight: an infrastructure error, run again
            policy.act(observation, TASK.instruction)
        with _serving(tmp_path / "second", BOTH, port) as second:
            policy.reset(np.random.SeedSequence(0), TASK)  # reconnects to the same model (the same HELLO)
            assert policy.act(observation, TASK.instruction).shape == (7,)
            assert [m["step"] for m in second.messages("observation")] == [0]
        with pytest.raises(PolicyUnavailableError):
            policy.act(observation, TASK.instruction)
        other = _serving(tmp_path / "third", {"send_state": True}, port)  # another HELLO: another model
        with other, pytest.raises(ServedModelChangedError, match="sent a different hello on reconnecting"):
            policy.reset(np.random.SeedSequence(0), TASK)
    finally:
        policy.close()


@pytest.fixture(scope="module")
def openpi_python() -> Path:
    """.venv-openpi's interpreter (openpi's own server and client)."""
    return built_environment("openpi_env.sh", ".venv-openpi")


def test_a_server_of_the_other_wire_is_named(server: VlaEvalServer, openpi_python: Path, tmp_path: Path) -> None:
    port = _free_port()
    args = [str(openpi_python), str(HERE / "openpi_test_server.py"), "--port", str(port)]
    args += ["--control", str(tmp_path / "control.json"), "--log", str(tmp_path / "requests.jsonl")]
    wrong = r"speaks openpi's wire, not vla-eval's .*: use --policy openpi"
    with _process(args, port, "/healthz", tmp_path / "server.log"), pytest.raises(WrongWireError, match=wrong):
        VlaEvalPolicy(url=f"ws://127.0.0.1:{port}")
    with pytest.raises(WrongWireError, match="speaks vla-eval's protocol, use --policy vla_eval"):
        WebsocketLink(server.url, open_timeout_s=0.5).connect()  # openpi's client waits for metadata that never comes


# -- tlcbench run --


RUN = ["run", "--policy", "vla_eval", "--suite", "libero_object", "--tasks", "0", "--max-steps", "11"]


def test_a_libero_run_through_the_real_server(server: VlaEvalServer, tmp_path: Path) -> None:
    # The second episode's second predict (its step 10) fails: one record ok, one error, in one run.
    server.answer(mode="raise", episode=2, test="cli", **{"from": 2})
    server.log.unlink(missing_ok=True)
    out = tmp_path / "run"
    # Both episodes in lockstep on one worker: two connections, two vla-eval sessions, their observations sent
    # together at every step.
    command = [*RUN, "--url", server.url, "--episodes", "2", "--envs-per-worker", "2", "--image-size", "256"]
    command += ["--videos", "--out", str(out)]
    try:
        done = run_tlcbench(*command, env=ENV, timeout=300)
    finally:
        server.answer(mode="ok")
    assert done.returncode == 0, done.stderr  # an error record is no failure of the command
    records = stored_records(out)
    assert len(records) == 2 and {r["init_state"] for r in records} == {0, 1}
    [ok] = [r for r in records if r["status"] == "ok"]
    [failed] = [r for r in records if r["status"] == "error"]
    assert (ok["error"], ok["steps"], ok["server"]["requests"]) == (None, 11, 11)  # one request per step
    assert failed["success"] is False and failed["steps"] == 10 and failed["server"]["requests"] == 11
    assert failed["error"] == (
        f"policy: ServerError: the server at {server.url} failed: observation_failed: ValueError: "
        "test server refuses predict 2"
    )
    for record in records:
        assert record["policy"]["name"] == "vla_eval" and record["policy"]["checkpoint"] is None
        served = record["server"]
        assert (served["wire"], served["url"], served["profile"]) == ("vla_eval", server.url, "vlaeval_libero")
        assert served["metadata"]["observation_params"] == BOTH and len(served["metadata_digest"]) == 16
        assert served["wait_s"] > 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["server"]["metadata"]["model_server"] == "DeterministicServer"
    assert manifest["spec"]["server_metadata_digest"] == ok["server"]["metadata_digest"]

    observations = server.messages("observation")
    assert len(observations) == 22 and len(server.messages("episode_start")) == 2
    assert len({o["session"] for o in observations}) == 2  # one session per episode in lockstep
    for observation in observations:
        for camera in ("agentview", "wrist"):  # rendered every step, never the blank stand-in of a skipped frame
            image = observation["images"][camera]
            assert image["shape"] == [256, 256, 3] and image["mean"] > 10
        assert len(observation["states"]) == 8 and observation["task_description"] == ok["instruction"]
    # The first observation's frames are the film's first frame, agentview left of the wrist camera: flipped as
    # vla-eval flips them, and not resized at 256.
    import cv2

    first = cv2.cvtColor(cv2.imread(str(out / "frames" / f"{ok['key']}.png")), cv2.COLOR_BGR2RGB)
    starts = [i for i, o in enumerate(observations) if o["step"] == 0]
    sent = {observations[i]["images"]["agentview"]["sha256"] for i in starts}
    assert hashlib.sha256(np.ascontiguousarray(first[:, :256]).tobytes()).hexdigest() in sent

    # The same command resumes (nothing to run); another model behind a URL is refused in one line.
    again = run_tlcbench(*command, env=ENV, timeout=300)
    assert again.returncode == 0 and "0 to run" in again.stderr, again.stderr
    with _serving(tmp_path / "other", {**BOTH, "quat_no_antipodal": True}) as other:
        moved = [other.url if part == server.url else part for part in command]
        refused = run_tlcbench(*moved, env=ENV, timeout=300)
    assert refused.returncode == 2
    assert "server_metadata_digest" in error_line(refused) and "holds results of a different run" in refused.stderr
    assert stored_records(out) == records


def test_a_server_that_is_not_up_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    not_up = f"ws://127.0.0.1:{_free_port()}"
    done = run_tlcbench(*RUN, "--url", not_up, cwd=tmp_path, timeout=120)
    assert done.returncode == 2
    assert error_line(done).startswith(f"error: no policy server answers at {not_up} ")
    assert list(tmp_path.iterdir()) == []


# -- vla-eval's own LeRobot bridge --
def test_a_lerobot_checkpoint_behind_vlaevals_own_bridge_plays_the_in_process_episodes(
    tiny_encoders: TinyEncoders, tmp_path: Path
) -> None:
    # ACT reads one observation step (the bridge refuses others); chunks of 10, 5 executed: 10 steps, two plans.
    checkpoint = save_untrained("act", tmp_path / "act", tiny_encoders)
    local = POLICIES.get("act")(checkpoint=str(checkpoint))
    size = tiny_encoders.image_size  # rendered at the checkpoint's size: the bridge would rescale other frames
    expected, expected_actions = noted_episodes(local, image_size=size)
    local.close()
    with vlaeval_serving("act", checkpoint) as server:  # up in ~15 s: it imports torch and LeRobot
        remote = VlaEvalPolicy(url=server.url, profile=VLAEVAL_BRIDGE_PROFILE)
        try:
            records, actions = noted_episodes(remote, image_size=size)
        finally:
            remote.close()
    assert [outcome(r) for r in records] == [outcome(r) for r in expected]
    assert all(r["status"] == "ok" and r["steps"] == 10 and r["server"]["requests"] == 10 for r in records), records
    assert {r["server"]["metadata"]["model_server"] for r in records} == {"LeRobotModelServer"}
    assert len(expected_actions) == 2
    for seed, taken in expected_actions.items():
        # The first plan reads the same first observation on both sides: equal but for another process's float32
        # arithmetic (measured: within 2.4e-7). The second plan reads a state those last bits moved (up to 3.4e-5).
        served, own = np.stack(actions[seed]), np.stack(taken)
        np.testing.assert_allclose(served[:5], own[:5], atol=1e-6, err_msg=str(seed))
        np.testing.assert_allclose(served, own, atol=1e-4, err_msg=str(seed))
