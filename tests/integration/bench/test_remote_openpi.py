"""`--policy openpi` against the REAL third-party server: PyPI's `openpi-server` 0.1.0 and `openpi-client` 0.1.2,
in their own environment (.venv-openpi, built by scripts/openpi_env.sh: they pin numpy<2), serving a small
deterministic policy (openpi_test_server.py) on loopback.

What a user relies on: our codec is openpi's byte for byte, our images are its `resize_with_pad`'s, a LIBERO run
through `tlcbench run` sends one request per executed chunk with frames rendered at 256 and resized to 224 as
openpi's LIBERO example does (with no option given; another --image-size is refused), records say which server and
model were evaluated and how long each episode waited, a resume is refused when another model is behind the URL, a
server's traceback becomes an error record, and a server that is not up is one line with nothing written.
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.support.cli import ENV, built_environment, error_line, run_tlcbench, stored_records
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote import OpenPIPolicy, ReplyError, ServerError
from tlcbench.policies.remote.openpi_wire import decode, encode
from tlcbench.policies.remote.profiles import resize_with_pad

ROOT = Path(__file__).parents[3]
SERVER_SCRIPT = Path(__file__).parents[2] / "support" / "openpi_test_server.py"
METADATA = {"model": "deterministic-test", "action_horizon": 10}
API_KEY = "key-that-must-not-be-stored"
TASK = TaskInfo("libero_object", 0, "task", "pick up the alphabet soup and place it in the basket")


@pytest.fixture(scope="module")
def openpi_python() -> Path:
    """.venv-openpi's interpreter (openpi's own server and client)."""
    return built_environment("openpi_env.sh", ".venv-openpi")


@dataclass
class OpenPIServer:
    """One openpi_test_server.py process: its URL, the control file that picks its answers, its request log."""

    url: str
    control: Path
    log: Path

    def answer(self, **control: object) -> None:
        self.control.write_text(json.dumps(control, sort_keys=True))

    def requests(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines()] if self.log.exists() else []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _healthy(port: int) -> bool:
    with contextlib.suppress(OSError):
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
        connection.request("GET", "/healthz")
        return connection.getresponse().status == 200
    return False


@contextlib.contextmanager
def _serving(python: Path, folder: Path, metadata: dict) -> Iterator[OpenPIServer]:
    folder.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    server = OpenPIServer(f"ws://127.0.0.1:{port}", folder / "control.json", folder / "requests.jsonl")
    args = [str(python), str(SERVER_SCRIPT), "--port", str(port), "--control", str(server.control)]
    args += ["--log", str(server.log), "--metadata", json.dumps(metadata)]
    with (folder / "server.log").open("w") as output:
        process = subprocess.Popen(args, stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while not _healthy(port):
            assert process.poll() is None, (folder / "server.log").read_text()
            assert time.monotonic() < deadline, "the openpi server did not come up"
            time.sleep(0.1)
        yield server
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


@pytest.fixture(scope="module")
def server(openpi_python: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[OpenPIServer]:
    with _serving(openpi_python, tmp_path_factory.mktemp("openpi-server"), METADATA) as running:
        yield running


def _reference(python: Path, code: str, inputs: Path) -> dict:
    """Run `code` with openpi's own packages (.venv-openpi) on `inputs` (an .npz); its outputs as an .npz."""
    out = inputs.with_name("reference_out.npz")
    done = subprocess.run([str(python), "-c", code, str(inputs), str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    with np.load(out) as loaded:
        return dict(loaded)


# -- The codec and the images are openpi's --

PACK = """
import sys, numpy as np
from openpi_client import msgpack_numpy
arrays = dict(np.load(sys.argv[1]))
packed = msgpack_numpy.packb({"state": arrays["state"], "image": arrays["image"], "prompt": "go", "n": 3})
ours = msgpack_numpy.unpackb(arrays["ours"].tobytes())
np.savez(sys.argv[2], packed=np.frombuffer(packed, np.uint8), image=ours["image"], state=ours["state"])
"""


def test_our_frames_are_openpis_byte_for_byte(openpi_python: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    message = {"state": rng.normal(size=8), "image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)}
    ours = encode({**message, "prompt": "go", "n": 3})
    np.savez(tmp_path / "in.npz", **message, ours=np.frombuffer(ours, np.uint8))
    theirs = _reference(openpi_python, PACK, tmp_path / "in.npz")
    assert theirs["packed"].tobytes() == ours  # what openpi's client sends is what we send
    np.testing.assert_array_equal(theirs["image"], message["image"])  # and openpi's decoder reads ours
    np.testing.assert_array_equal(decode(theirs["packed"].tobytes())["state"], message["state"])


RESIZE = """
import sys, numpy as np
from openpi_client import image_tools
images = dict(np.load(sys.argv[1]))
np.savez(sys.argv[2], **{k: image_tools.resize_with_pad(v, 224, 224) for k, v in images.items()})
"""


def test_resize_with_pad_is_openpis_image_tools(openpi_python: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    images = {
        f"{h}x{w}": rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in [(256, 256), (128, 256), (300, 97)]
    }
    np.savez(tmp_path / "in.npz", **images)
    theirs = _reference(openpi_python, RESIZE, tmp_path / "in.npz")
    for name, image in images.items():
        np.testing.assert_array_equal(resize_with_pad(image, 224), theirs[name], err_msg=name)


# -- The client policy against the real server --


@pytest.mark.parametrize(
    ("control", "error", "message"),
    [
        ({"mode": "bad_shape"}, ReplyError, r"'actions' has shape \(10, 6\); expected \(H, 7\)"),
        ({"mode": "nan"}, ReplyError, r"'actions' holds NaN or inf \(row\(s\) 3\)"),
        ({"mode": "no_actions"}, ReplyError, r"has no 'actions' \(its keys: 'action', 'server_timing'\)"),
        ({"mode": "raise", "from": 1}, ServerError, "failed: ValueError: test server refuses request 1"),
    ],
)
def test_unusable_replies_of_the_real_server_say_what_was_wrong(
    server: OpenPIServer, control: dict, error: type, message: str
) -> None:
    policy = OpenPIPolicy(url=server.url)
    assert policy.server.metadata == METADATA
    observation = synthetic_observation(np.random.default_rng(0), 128)
    server.answer(**control, test="unusable")
    try:
        policy.reset(np.random.SeedSequence(0), TASK)
        with pytest.raises(error, match=message):
            policy.act(observation, TASK.instruction)
        server.answer(mode="ok")
        policy.reset(np.random.SeedSequence(0), TASK)  # reconnects if the server closed the link after its traceback
        assert policy.act(observation, TASK.instruction).shape == (7,)
    finally:
        server.answer(mode="ok")
        policy.close()


# -- tlcbench run --


RUN = ["run", "--policy", "openpi", "--suite", "libero_object", "--tasks", "0", "--max-steps", "12"]


def test_a_libero_run_through_the_real_server(server: OpenPIServer, openpi_python: Path, tmp_path: Path) -> None:
    server.answer(mode="ok")
    server.log.unlink(missing_ok=True)
    out = tmp_path / "run"
    command = [*RUN, "--url", server.url, "--episodes", "2", "--workers", "2"]  # rendered at 256: the protocol's
    command += ["--out", str(out)]
    env = {**ENV, "TLCBENCH_POLICY_API_KEY": API_KEY}
    done = run_tlcbench(*command, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    records = stored_records(out)
    assert len(records) == 2 and {r["init_state"] for r in records} == {0, 1}
    for record in records:
        assert (record["status"], record["error"], record["steps"]) == ("ok", None, 12)
        assert record["policy"]["name"] == "openpi" and record["policy"]["checkpoint"] is None
        served = record["server"]
        assert (served["wire"], served["url"], served["profile"]) == ("openpi", server.url, "openpi_libero")
        assert served["metadata"] == METADATA and len(served["metadata_digest"]) == 16
        assert served["requests"] == 3  # steps 0, 5 and 10: one request per executed chunk of 5
        assert 0 < served["wait_s"] <= record["policy_s"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["server"]["url"] == server.url and manifest["server"]["metadata"] == METADATA
    assert manifest["spec"]["server_metadata_digest"] == records[0]["server"]["metadata_digest"]
    assert not any(API_KEY.encode() in path.read_bytes() for path in out.rglob("*") if path.is_file())

    requests = server.requests()
    assert len(requests) == 6
    for request in requests:
        assert request["keys"] == ["observation/image", "observation/state", "observation/wrist_image", "prompt"]
        for camera in ("observation/image", "observation/wrist_image"):
            # rendered at 256, padded-resized to 224; never the blank stand-in of an unrendered step
            assert (request[camera]["shape"], request[camera]["dtype"]) == ([224, 224, 3], "|u1")
            assert request[camera]["mean"] > 10
        assert len(request["state"]) == 8 and request["observation/state"]["dtype"] == "<f8"
        assert request["prompt"] == records[0]["instruction"]
    assert len({r["observation/image"]["sha256"] for r in requests}) == 6  # the arm moved between requests

    # The same command resumes (nothing to run); another model behind a URL is refused in one line.
    again = run_tlcbench(*command, env=env, timeout=300)
    assert again.returncode == 0 and "0 to run" in again.stderr, again.stderr
    with _serving(openpi_python, tmp_path / "other", {"model": "another"}) as other:
        moved = [other.url if part == server.url else part for part in command]
        refused = run_tlcbench(*moved, env=env, timeout=300)
    assert refused.returncode == 2
    assert "server_metadata_digest" in error_line(refused) and "holds results of a different run" in refused.stderr
    assert stored_records(out) == records


EXAMPLE_IMAGES = """
import sys, numpy as np
from openpi_client import image_tools
frames = dict(np.load(sys.argv[1]))
np.savez(sys.argv[2], **{k: image_tools.convert_to_uint8(image_tools.resize_with_pad(v, 224, 224))
                         for k, v in frames.items()})
"""


def test_a_server_traceback_becomes_an_error_record(server: OpenPIServer, openpi_python: Path, tmp_path: Path) -> None:
    server.answer(mode="raise", test="cli", **{"from": 2})
    server.log.unlink(missing_ok=True)
    out = tmp_path / "run"
    command = [*RUN, "--url", server.url, "--episodes", "1", "--videos", "--out", str(out)]
    try:
        done = run_tlcbench(*command, timeout=300)
    finally:
        server.answer(mode="ok")
    assert done.returncode == 0, done.stderr  # an error record is no failure of the command
    [record] = stored_records(out)
    assert record["status"] == "error" and record["success"] is False
    assert record["error"] == f"policy: ServerError: the server at {server.url} failed: ValueError: " + (
        "test server refuses request 2"
    )
    assert record["steps"] == 5 and record["server"]["requests"] == 2  # the first chunk was executed
    assert record["protocol"] == {"name": "openpi", "image_size": 256, "max_steps": 12, "seeding": "episode"}

    # With no option given, the first request's images are what openpi's LIBERO example sends for the same frames:
    # rendered at 256 (the film's first frame: upright, agentview left of the wrist camera), then openpi-client's
    # own `resize_with_pad` to 224, bit for bit.
    import cv2

    first = cv2.cvtColor(cv2.imread(str(out / "frames" / f"{record['key']}.png")), cv2.COLOR_BGR2RGB)
    assert first.shape == (256, 512, 3)
    frames = tmp_path / "frames.npz"
    np.savez(frames, **{"observation/image": first[:, :256], "observation/wrist_image": first[:, 256:]})
    example = _reference(openpi_python, EXAMPLE_IMAGES, frames)
    request = server.requests()[0]
    for camera, image in example.items():
        assert image.shape == (224, 224, 3)
        assert hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest() == request[camera]["sha256"]


def test_an_image_size_other_than_the_profiles_render_size_is_refused(server: OpenPIServer, tmp_path: Path) -> None:
    done = run_tlcbench(*RUN, "--url", server.url, "--image-size", "224", "--out", str(tmp_path / "run"))
    assert done.returncode == 2
    assert error_line(done).startswith("error: --image-size 224: policy 'openpi' is evaluated on frames rendered at")
    assert not (tmp_path / "run").exists()
    kept = run_tlcbench(*RUN, "--url", server.url, "--image-size", "224", "--profile", "openpi_libero,render_size=none",
                        "--episodes", "1", "--max-steps", "5", "--out", str(tmp_path / "kept"))  # fmt: skip
    assert kept.returncode == 0, kept.stderr
    assert stored_records(tmp_path / "kept")[0]["protocol"]["image_size"] == 224


# -- Bad input: one line, exit 2, nothing written --


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "openpi"], "error: policy 'openpi' needs --url: the websocket address"),
        (["--policy", "zero", "--url", "ws://127.0.0.1:1"], "error: policy 'zero' takes no --url; policies behind "),
        (["--policy", "openpi", "--url", "NOT_UP", "--profile", "pi"], "error: unknown profile 'pi'"),
        (["--policy", "openpi", "--url", "ws://key@127.0.0.1:1"], "error: --url must not carry credentials"),
        (["--policy", "openpi", "--url", "NOT_UP"], "error: no policy server answers at ws://127.0.0.1:"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, args: list[str], message: str) -> None:
    not_up = f"ws://127.0.0.1:{_free_port()}"  # the profile is checked before connecting: no server needed
    done = run_tlcbench("run", "--suite", "libero_object", *[not_up if a == "NOT_UP" else a for a in args],
                        cwd=tmp_path, timeout=120)  # fmt: skip
    assert done.returncode == 2
    line = error_line(done)
    assert line.startswith(message), line
    if message.startswith("error: no policy"):
        assert f"{not_up} " in line  # names the URL
    assert list(tmp_path.iterdir()) == []
