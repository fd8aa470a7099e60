"""Perturbation plugins: a package outside the repo declares an entry point and the CLI runs it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from tests.support.cli import TLCBENCH
from tests.support.plugins import install_plugin


@pytest.fixture(scope="module")
def demo_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    return install_plugin("demo_plugin", tmp_path_factory.mktemp("site"))


def test_plugin_is_listed_and_runs_through_the_cli(demo_env: dict[str, str], tmp_path: Path) -> None:
    listed = subprocess.run([TLCBENCH, "list", "perturbations"], env=demo_env, capture_output=True, text=True)
    assert listed.returncode == 0, listed.stderr
    line = next(row for row in listed.stdout.splitlines() if "color_invert" in row)
    assert line.split()[:3] == ["demo", "color_invert", "1-5"]
    out = tmp_path / "run"
    ran = subprocess.run(
        [
            TLCBENCH,
            "run",
            "--policy",
            "zero",
            "--suite",
            "libero_object",
            "--tasks",
            "0",
            "--episodes",
            "1",
            "--max-steps",
            "2",
            "--perturb",
            "demo",
            "--levels",
            "2",
            "--out",
            str(out),
        ],
        env=demo_env,
        capture_output=True,
        text=True,
    )
    assert ran.returncode == 0, ran.stderr
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["status"] == "ok", record["error"]
    assert record["perturbation"]["group"] == "demo" and record["perturbation"]["name"] == "color_invert"
    assert record["perturbation"]["level"] == 2 and 0.2 <= record["perturbation"]["params"]["amount"] <= 0.4


def test_a_plugin_that_fails_to_import_is_named_with_exit_2(tmp_path: Path) -> None:
    env = install_plugin("broken_plugin", tmp_path / "site")
    out = tmp_path / "run"
    ran = subprocess.run(
        [TLCBENCH, "run", "--policy", "zero", "--suite", "libero_object", "--perturb", "all", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
    )
    assert ran.returncode == 2
    assert "broken" in ran.stderr.splitlines()[-1] and "failed to import" in ran.stderr.splitlines()[-1]
    assert not out.exists()
