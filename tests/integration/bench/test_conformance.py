"""`check_perturbation` on every built-in over the suites' first tasks, and `tlcbench check` on a broken plugin."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.cli import TLCBENCH
from tests.support.plugins import install_plugin
from tlcbench.bench.engine.perturbing import group_members
from tlcbench.bench.engine.registry import PERTURBATIONS, SUITES
from tlcbench.bench.tools.conformance import check_perturbation
from tlcbench.perturbations.base import ObservationEdit

SUITE_NAMES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
BUILT_INS = [name for names in group_members().values() for name in names]
# An observation edit transforms the rendered frames and reads nothing of the scene: one suite covers its code
# path. Scene and instruction edits act on what differs between scenes (objects, fixtures, textures, lights, the
# instruction's words), so they are checked on every suite.
FRAME_ONLY = {name for name in BUILT_INS if issubclass(PERTURBATIONS.get(name), ObservationEdit)}


@pytest.fixture(scope="module", params=SUITE_NAMES)
def suite_env(request: pytest.FixtureRequest) -> Iterator[tuple[str, object]]:
    """The suite's first task, built once for every perturbation."""
    suite = SUITES.get(request.param)
    env = suite.make_env(suite.parts[0], 0, image_size=128)
    yield request.param, env
    env.close()


def test_every_built_in_passes_on_the_suites_first_tasks(suite_env: tuple[str, object]) -> None:
    suite, env = suite_env
    assert FRAME_ONLY and set(BUILT_INS) > FRAME_ONLY  # the noise group, and not every group
    failures = []
    for name in BUILT_INS if suite == SUITE_NAMES[0] else [n for n in BUILT_INS if n not in FRAME_ONLY]:
        for result in check_perturbation(name, suite, 0, env=env):
            if not result.passed:
                failures.append(f"{name}: {result.check}: {result.detail}")
    assert not failures, f"on {suite} task 0:\n" + "\n".join(failures)


def test_check_names_both_faults_of_a_broken_plugin(tmp_path: Path) -> None:
    env = install_plugin("leaky_plugin", tmp_path / "site")
    result = subprocess.run([TLCBENCH, "check", "leaky_tint"], env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 1, result.stderr
    failed = {
        line.split(":")[0].removeprefix("FAIL  ") for line in result.stdout.splitlines() if line.startswith("FAIL")
    }
    assert "draw is deterministic (level 1)" in failed
    assert "edits are undone before the next episode" in failed
    assert "checks failed" in result.stderr


def test_check_refuses_an_unknown_name_in_one_line() -> None:
    result = subprocess.run([TLCBENCH, "check", "lightning"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.startswith("error: unknown perturbation 'lightning'; did you mean 'lighting'?")
