"""What the harness does for a policy behind a server, without a simulator or a server: every record says which
server and how long the episode waited on it (also when it ends as an error), the manifest says which model, the
run identity names the served model's digest but not its URL, and a server that is gone is an infrastructure
error (run again) where the model's own fault is final."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from tlcbench.bench.engine.driver import build_manifest, run_identity
from tlcbench.bench.engine.episodes import NO_PERTURBATION, EpisodeSpec, RunSpec
from tlcbench.bench.engine.executors import InProcessExecutor
from tlcbench.bench.engine.faults import RetryingExecutor
from tlcbench.bench.engine.rollout import run_episode
from tlcbench.bench.engine.worker import Worker
from tlcbench.policies.base import PolicyIdentity, ServedPolicy, ServerInfo, TaskInfo
from tlcbench.policies.remote import RemotePolicyError, ReplyError, ServerError

TASK = TaskInfo("libero_object", 0, "task", "pick up the soup")
SERVER = ServerInfo("openpi", "ws://127.0.0.1:8000", "openpi_libero", {"replan_steps": 5}, {"model": "m"}, "d" * 16)


class _Env:
    """Steps nothing: the rollout's env calls, with no simulator behind them."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        return {"robot_state": {}}, {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        return {"robot_state": {}}, 0.0, False, False, {}

    def request_frame(self, render: bool) -> None:
        pass


class _Served:
    """A served policy that waited 0.25 s in 2 requests, and fails at `fail_at` if given."""

    cameras: tuple[str, ...] = ()
    needs_privileged_state = False
    identity = PolicyIdentity("openpi", None, "abc")
    server = SERVER

    def __init__(self, fail_at: int | None = None, error: Exception | None = None) -> None:
        self.fail_at, self.calls = fail_at, 0
        self.error = error or RuntimeError("the server at ws://127.0.0.1:8000 failed: ValueError: no")

    def check_task(self, task: TaskInfo) -> None: ...

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self.calls = 0

    def needs_frame(self, step: int) -> bool:
        return False

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        self.calls += 1
        if self.calls == self.fail_at:
            raise self.error
        return np.zeros(7)

    def close(self) -> None: ...

    def server_time(self) -> tuple[float, int]:
        return 0.25, 2


def _spec(max_steps: int = 4) -> EpisodeSpec:
    return EpisodeSpec("libero_object", 0, "task", TASK.instruction, 0, NO_PERTURBATION, 0, max_steps,
                       _Served.identity)  # fmt: skip


def test_every_record_names_its_server_and_the_time_waited_on_it() -> None:
    assert isinstance(_Served(), ServedPolicy)
    record = run_episode(_Env(), _Served(), _spec(), TASK)  # type: ignore[arg-type]
    assert record["status"] == "ok" and record["steps"] == 4
    assert record["server"] == {"wire": "openpi", "url": "ws://127.0.0.1:8000", "profile": "openpi_libero",
                                "metadata_digest": "d" * 16, "metadata": {"model": "m"}, "wait_s": 0.25,
                                "requests": 2}  # fmt: skip
    failed = run_episode(_Env(), _Served(fail_at=2), _spec(), TASK)  # type: ignore[arg-type]
    assert failed["status"] == "error" and "ValueError: no" in failed["error"]
    assert failed["server"]["wait_s"] == 0.25  # an error record says how long it waited too


def test_the_identity_names_the_served_model_not_its_url() -> None:
    spec = RunSpec(policy="openpi", checkpoint=None, suite="libero_object", policy_options=(("url", "ws://a:1"),))
    moved = RunSpec(policy="openpi", checkpoint=None, suite="libero_object", policy_options=(("url", "ws://b:2"),))
    assert spec == moved and spec.to_dict() == moved.to_dict()  # a URL is where the model is, not what it is
    identity = run_identity(spec, _Served.identity, SERVER)
    assert identity["server_metadata_digest"] == "d" * 16 and identity["server_profile"] == "openpi_libero"
    assert "ws://" not in str(identity)
    manifest = build_manifest(spec, _Served.identity, "run", server=SERVER)
    assert manifest["server"]["url"] == "ws://127.0.0.1:8000" and manifest["server"]["metadata"] == {"model": "m"}
    assert "server" not in build_manifest(spec, _Served.identity, "run") and "server_profile" not in run_identity(
        spec, _Served.identity
    )


class _Suite:
    """The two calls a Worker makes of a suite."""

    def make_env(self, part: str, task_id: int, **options: Any) -> _Env:
        return _Env()

    def tasks(self, part: str) -> list[TaskInfo]:
        return [TASK]


@pytest.mark.parametrize(
    ("error", "stored", "retries"),
    [
        (RemotePolicyError("no reply from ws://h:1 within 300 s"), "RemotePolicyError: no reply from", 1),
        (ServerError("the server at ws://h:1 failed: ValueError: no"), "policy: ServerError: the server", 0),
        (ReplyError("'actions' has shape (10, 6)"), "policy: ReplyError: 'actions' has shape", 0),
    ],
)
def test_a_gone_server_is_run_again_and_a_faulty_model_is_final(error: Exception, stored: str, retries: int) -> None:
    policy = _Served(fail_at=2, error=error)
    executor = RetryingExecutor(InProcessExecutor(Worker(policy, _Suite())), retries=1)  # type: ignore[arg-type]
    [record] = list(executor.run([_spec()]))
    assert record["status"] == "error" and record["error"].startswith(stored)
    assert record["retries"] == retries
