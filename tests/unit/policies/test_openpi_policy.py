"""The openpi client policy against a server of our own on loopback (the real openpi-server is in
tests/integration/bench/test_remote_openpi.py): one request per executed chunk, the API key as a header and nowhere
else, an identity that follows the served model and not its URL, and every fault of the server one line."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from tlcbench.policies.base import PolicyUnavailableError, ServedPolicy, TaskInfo
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote import (
    OpenPIPolicy,
    RemotePolicyError,
    ReplyError,
    ServedModelChangedError,
    ServerUnreachableError,
)
from tlcbench.policies.remote.openpi_policy import API_KEY_ENV
from tlcbench.policies.remote.openpi_wire import decode, encode

TASK = TaskInfo("libero_object", 0, "task", "pick up the soup")


@dataclass
class Server:
    """A websocket server speaking openpi's wire with our codec; `answer(request, n)` makes each reply."""

    metadata: dict[str, Any] = field(default_factory=lambda: {"model": "ours"})
    answer: Callable[[dict[str, Any], int], Any] = lambda request, n: {"actions": np.full((10, 7), n, np.float32)}
    headers: list[str | None] = field(default_factory=list)
    requests: list[dict[str, Any]] = field(default_factory=list)
    url: str = ""

    def handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        self.headers.append(connection.request.headers.get("Authorization"))
        connection.send(encode(self.metadata))
        try:
            for frame in connection:
                self.requests.append(decode(frame))
                connection.send(encode(self.answer(self.requests[-1], len(self.requests))))
        except ConnectionClosed:
            pass


@pytest.fixture
def server() -> Iterator[Server]:
    from websockets.sync.server import serve

    state = Server()
    with serve(state.handle, "127.0.0.1", 0, compression=None, max_size=None) as ws_server:
        state.url = f"ws://127.0.0.1:{ws_server.socket.getsockname()[1]}"
        thread = threading.Thread(target=ws_server.serve_forever, daemon=True)
        thread.start()
        yield state
        ws_server.shutdown()
    thread.join(timeout=5)


def _episode(policy: OpenPIPolicy, steps: int) -> tuple[list[bool], list[np.ndarray]]:
    """Step like the rollout: needs_frame before each observation, frames only where it said so."""
    policy.reset(np.random.SeedSequence(0), TASK)
    full = synthetic_observation(np.random.default_rng(0), 64)
    frames, actions = [], []
    for step in range(steps):
        wanted = policy.needs_frame(step)
        frames.append(wanted)
        observation = full if wanted else {"robot_state": full["robot_state"]}
        actions.append(policy.act(observation, TASK.instruction))
    return frames, actions


def test_one_request_per_executed_chunk_and_frames_only_for_it(server: Server) -> None:
    policy = OpenPIPolicy(url=server.url)
    assert isinstance(policy, ServedPolicy)
    frames, actions = _episode(policy, 12)
    assert [i for i, wanted in enumerate(frames) if wanted] == [0, 5, 10]
    assert [a[0] for a in actions] == [1] * 5 + [2] * 5 + [3] * 2  # the first 5 of each chunk, then ask again
    assert policy.server_time()[1] == 3 and policy.server_time()[0] > 0
    assert server.requests[0]["observation/image"].shape == (224, 224, 3)
    policy.close()


def test_a_chunk_shorter_than_replan_steps_is_used_up_then_replanned(server: Server) -> None:
    server.answer = lambda request, n: {"actions": np.full((3, 7), n, np.float32)}
    frames, actions = _episode(OpenPIPolicy(url=server.url, profile="openpi_libero,binarize_gripper=true"), 7)
    assert [i for i, wanted in enumerate(frames) if wanted] == [0, 3, 6]
    assert [a[-1] for a in actions] == [1.0] * 7  # gripper binarised by its sign


def test_the_api_key_travels_as_a_header_and_nowhere_else(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(API_KEY_ENV, "s3cret")
    policy = OpenPIPolicy(url=server.url)
    assert server.headers == ["Api-Key s3cret"]
    assert "s3cret" not in repr(policy.identity) + repr(policy.server.describe())
    monkeypatch.delenv(API_KEY_ENV)
    OpenPIPolicy(url=server.url)
    assert server.headers[-1] is None


def test_identity_follows_the_served_model_and_profile_not_the_url(server: Server) -> None:
    first = OpenPIPolicy(url=server.url)
    same = OpenPIPolicy(url=server.url.replace("127.0.0.1", "localhost"))
    assert same.identity == first.identity and same.server.url != first.server.url
    assert OpenPIPolicy(url=server.url, profile="openpi_libero,replan_steps=8").identity != first.identity
    assert OpenPIPolicy(url=server.url, checkpoint="pi05_libero").identity.checkpoint == "pi05_libero"
    server.metadata = {"model": "another"}
    other = OpenPIPolicy(url=server.url)
    assert other.identity != first.identity
    assert other.server.metadata_digest != first.server.metadata_digest


def test_a_late_reply_ends_the_episode_and_the_next_one_reconnects(server: Server) -> None:
    def slow(request: dict[str, Any], n: int) -> Any:
        if n == 1:
            time.sleep(1.0)
        return {"actions": np.zeros((10, 7), np.float32)}

    server.answer = slow
    policy = OpenPIPolicy(url=server.url, reply_timeout_s=0.2)
    with pytest.raises(RemotePolicyError, match=r"no reply from ws://127\.0\.0\.1:\d+ within 0\.2 s"):
        _episode(policy, 1)
    _episode(policy, 1)  # a new connection: the late reply of the first can't be taken for this one's
    assert len(server.headers) == 2


def test_a_reconnect_to_another_model_is_refused(server: Server) -> None:
    server.answer = lambda request, n: {"actions": np.zeros((10, 7))} if n > 1 else "not a map"
    policy = OpenPIPolicy(url=server.url)
    with pytest.raises(ValueError, match="the reply is a str, not a map"):
        _episode(policy, 1)
    policy.close()  # as after a fault that closed the link
    server.metadata = {"model": "swapped"}
    with pytest.raises(ServedModelChangedError, match=r"a different metadata on reconnecting .* another model"):
        policy.reset(np.random.SeedSequence(0), TASK)
    assert not isinstance(ServedModelChangedError("x"), PolicyUnavailableError)  # final: rerunning can't help


def _policy_whose_server_stopped(state: Server, delays: tuple[float, ...]) -> tuple[OpenPIPolicy, int]:
    """A policy that connected to a server which is gone now (its link closed, as a fault leaves it), and the port."""
    from websockets.sync.server import serve

    with serve(state.handle, "127.0.0.1", 0, compression=None) as gone:
        threading.Thread(target=gone.serve_forever, daemon=True).start()
        port: int = gone.socket.getsockname()[1]
        policy = OpenPIPolicy(url=f"ws://127.0.0.1:{port}", reconnect_delays_s=delays)
        gone.shutdown()
    policy.close()
    return policy, port


def test_a_restarted_server_is_reached_again() -> None:
    from websockets.sync.server import serve

    state = Server()
    policy, port = _policy_whose_server_stopped(state, (0.2,) * 10)
    done = threading.Event()

    def restart() -> None:
        time.sleep(0.5)  # down for a while, then back on the same port
        with serve(state.handle, "127.0.0.1", port, compression=None) as again:
            threading.Thread(target=again.serve_forever, daemon=True).start()
            done.wait(10)
            again.shutdown()

    threading.Thread(target=restart, daemon=True).start()
    try:
        _episode(policy, 1)  # the reset waits for the server and connects again
    finally:
        done.set()
    assert len(state.headers) == 2


def test_a_server_gone_for_good_is_an_infrastructure_error() -> None:
    policy, port = _policy_whose_server_stopped(Server(), (0.05, 0.05))
    with pytest.raises(ServerUnreachableError, match=f"no policy server answers at ws://127.0.0.1:{port}") as caught:
        policy.reset(np.random.SeedSequence(0), TASK)
    assert isinstance(caught.value, PolicyUnavailableError)  # the harness runs such an episode again


def test_an_oversized_reply_is_refused(server: Server) -> None:
    server.answer = lambda request, n: {"actions": np.zeros((10, 7)), "junk": np.zeros(100_000)}
    policy = OpenPIPolicy(url=server.url, max_bytes=100_000)
    with pytest.raises(ReplyError, match=r"a reply of ws://127\.0\.0\.1:\d+ is over the limit of 100,000 bytes"):
        _episode(policy, 1)
