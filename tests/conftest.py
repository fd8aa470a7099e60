"""The suite's layout and shared fixtures.

Tests are laid out by kind, and each test gets the marker of its folder:

    tests/unit/         seconds, no simulator: the engine's logic, the wires, the reports (`make test-fast`)
    tests/integration/  real LIBERO scenes, Ray, servers, other projects' environments
    tests/e2e/          the `tlcbench` command (and lerobot-eval, reproduce) run as a user runs it
    tests/support/      helpers shared by the tests (a package: `from tests.support.cli import run_tlcbench`)

The shared fixtures: the tiny offline encoders and LIBERO-shaped normalisation statistics (built once per session;
real LIBERO envs are shared per module).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is first imported

from pathlib import Path
from typing import Any

import pytest

from tlcbench.policies.tiny import TinyEncoders, build_tiny_encoders


@pytest.fixture(scope="session")
def tiny_encoders(tmp_path_factory: pytest.TempPathFactory) -> TinyEncoders:
    """Tiny random CLIP, DINOv2 and SmolVLM folders standing in for the hub encoders."""
    return build_tiny_encoders(tmp_path_factory.mktemp("encoders"))


@pytest.fixture(scope="session")
def libero_stats() -> dict[str, dict[str, Any]]:
    """Normalisation statistics shaped like a LIBERO dataset's (state 8, action 7, RGB images)."""
    import torch

    def stats(dim: int | tuple[int, ...]) -> dict[str, Any]:
        shape = (dim,) if isinstance(dim, int) else dim
        return {
            "mean": torch.full(shape, 0.1),
            "std": torch.full(shape, 0.5),
            "min": torch.full(shape, -1.0),
            "max": torch.full(shape, 1.0),
        }

    image = stats((3, 1, 1)) | {"mean": torch.full((3, 1, 1), 0.45), "std": torch.full((3, 1, 1), 0.25)}
    return {
        "observation.state": stats(8),
        "action": stats(7),
        "observation.images.image": image,
        "observation.images.image2": image,
    }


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


KINDS = ("unit", "integration", "e2e")
TESTS = Path(__file__).parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Each test marked with its folder's kind; the longest modules first, every module's tests together and in
    their order (the sort is stable)."""
    for item in items:
        kind = item.path.relative_to(TESTS).parts[0]
        if kind in KINDS:
            item.add_marker(getattr(pytest.mark, kind))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
