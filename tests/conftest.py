"""Shared fixtures: the tiny offline encoders (built once per session; real LIBERO envs are shared per module)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is first imported

import pytest

from tlcbench.policies.tiny import TinyEncoders, build_tiny_encoders


@pytest.fixture(scope="session")
def tiny_encoders(tmp_path_factory: pytest.TempPathFactory) -> TinyEncoders:
    """Tiny random CLIP, DINOv2 and SmolVLM folders standing in for the hub encoders."""
    return build_tiny_encoders(tmp_path_factory.mktemp("encoders"))


# `make test` runs two pytest workers that take one module at a time, in collection order (--dist loadfile
# --no-loadscope-reorder): the longest modules go first, so that no long one starts when the other worker is
# nearly done. Seconds per module measured 2026-12-18 on this project's 2-core machine, in one serial run.
LONGEST_FIRST = (
    "test_reproduce_smoke.py",  # ~480: smoke end to end (308) and killed in it (was 330 with a run of its own)
    "test_lockstep.py",  # 276
    "test_conformance.py",  # ~250 (368 before its noise perturbations went to one suite)
    "test_soft_reset.py",  # 173
    "test_perf.py",  # ~210: + both wires against in process (67)
    "test_ray_executor.py",  # ~190: + an actor killed mid-chunk, the driver killed and resumed (replaced a 13 s one)
    "test_serve.py",  # ~140: a server killed during a 2-worker run (75), served LIBERO episodes (28)
    "test_faults.py",  # ~110: + memory exhausted twice, two runs on one folder; the hung worker's timeout 40 -> 15 s
    "test_durability.py",  # ~110: + preempted (SIGTERM then SIGKILL), a full disk (tmpfs), a damaged log salvaged
    "test_remote_vlaeval.py",  # ~85: vla-eval's own LeRobot bridge (~50), a LIBERO run of 2 episodes (22-24)
    "test_liberoplus_own_env.py",  # ~110-160 under load (LIBERO-plus's own env beside tlcbench's)
    "test_reference_stack.py",  # ~125-130 under load (the reference's process beside tlcbench's)
    "test_lerobot_parity.py",  # 81
    "test_cli.py",  # 61
    "test_lerobot_env.py",  # ~55: two lerobot-evals and LeRobot's plugin discovery beside two tlcbench runs (44)
    "test_remote_openpi.py",  # ~40
    "test_ray_faults.py",  # ~18: a two-node Ray cluster (7), a node removed mid-episode (9)
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Longest modules first; every module's tests stay together and in their order (the sort is stable)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
