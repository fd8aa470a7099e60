"""The identities a redesign must not change, pinned before the house moved: the episode keys and variant hashes
of a fixed set of runs (LIBERO under both protocols and per-task seeding, a graded grid, the LIBERO-plus-sized
grid, LIBERO-plus samples and options, LIBERO-PRO suites, the composite paper suite, a policy behind `tlcbench
serve`), as `tlcbench run --dry-run` prints them, equal to tests/data/golden_plans.json (written at 4c57c41); and
run folders made before the redesign (tests/data/run_folders) resume without re-running an episode.

`python tests/integration/test_golden_plans.py` rewrites the file: only for a change that means to change identities
(and then every existing run folder stops resuming: say so in the change)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.support.served import serving
from tlcbench.bench.cli import app

DATA = Path(__file__).parents[1] / "data"
GOLDEN = DATA / "golden_plans.json"
SERVED = "{served}"  # the URL of a `tlcbench serve --policy random`

PLANS: dict[str, list[str]] = {
    "libero": ["--policy", "zero", "--suite", "libero_object", "--tasks", "0,1", "--episodes", "2"],
    "libero_lerobot_task_seeding": ["--policy", "zero", "--suite", "libero_spatial", "--tasks", "4", "--episodes",
                                    "3", "--protocol", "lerobot", "--image-size", "224", "--seeding", "task"],
    "libero_paper_suite": ["--policy", "random", "--suite", "libero", "--tasks", "0", "--episodes", "1",
                           "--max-steps", "50", "--seed", "3"],
    "graded_grid": ["--policy", "random", "--suite", "libero_goal", "--tasks", "0", "--episodes", "1", "--perturb",
                    "all", "--levels", "1,3,5", "--variants", "2"],
    "composed": ["--policy", "zero", "--suite", "libero_10", "--tasks", "2", "--episodes", "2", "--perturb",
                 "camera+light,noise", "--levels", "2"],
    "grid_plus": ["--policy", "random", "--grid", "plus"],
    "libero_plus_sample": ["--policy", "zero", "--suite", "libero_plus", "--sample", "40"],
    "libero_plus_options": ["--policy", "zero", "--suite", "libero_plus_object", "--category", "camera,robot,language",
                            "--prompt", "leaky", "--robot-init", "held", "--sample", "12"],
    "libero_pro": ["--policy", "zero", "--suite", "libero_pro", "--tasks", "0", "--episodes", "2"],
    "libero_pro_swap": ["--policy", "zero", "--suite", "libero_object_swap", "--episodes", "3", "--prompt",
                        "filename"],
    "served": ["--policy", "openpi", "--url", SERVED, "--suite", "libero_object", "--tasks", "0", "--episodes", "2"],
}  # fmt: skip
# Plans printed in full in the golden file; the others by count, digest and first lines.
FULL_UP_TO = 200


def _plan_lines(args: list[str], served: str, out: Path) -> list[str]:
    args = [served if a == SERVED else a for a in args]
    result = CliRunner().invoke(app, ["run", *args, "--dry-run", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert not out.exists(), "--dry-run wrote the run folder"
    return result.stdout.splitlines()


def _summary(lines: list[str]) -> dict[str, object]:
    digest = hashlib.sha256("\n".join(lines).encode()).hexdigest()
    if len(lines) <= FULL_UP_TO:
        return {"n": len(lines), "sha256": digest, "episodes": [json.loads(line) for line in lines]}
    return {"n": len(lines), "sha256": digest, "first": [json.loads(line) for line in lines[:5]]}


@contextlib.contextmanager
def _serving() -> Iterator[str]:
    """`tlcbench serve` of the random policy, as a user starts it; its URL."""
    with serving("--policy", "random") as (url, _):
        yield url


@pytest.fixture(scope="module")
def served() -> Iterator[str]:
    with _serving() as url:
        yield url


@pytest.mark.parametrize("name", list(PLANS))
def test_episode_keys_and_variants_are_those_pinned(name: str, served: str, tmp_path: Path) -> None:
    expected = json.loads(GOLDEN.read_text())[name]
    got = _summary(_plan_lines(PLANS[name], served, tmp_path / "out"))
    assert got["n"] == expected["n"]
    assert got == expected


@pytest.mark.parametrize("folder", ["libero_object", "libero_plus"])
def test_a_run_folder_made_before_the_redesign_resumes_without_rerunning(folder: str, tmp_path: Path) -> None:
    out = tmp_path / folder
    shutil.copytree(DATA / "run_folders" / folder, out)
    command = json.loads((out / "manifest.json").read_text())["command"]
    before = (out / "episodes.jsonl").read_bytes()
    args = [*command[: command.index("--out")], "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    stored = len(before.splitlines())
    assert f"{stored} episodes, {stored} already finished, 0 to run" in result.stderr
    assert (out / "episodes.jsonl").read_bytes() == before


if __name__ == "__main__":
    import tempfile

    with _serving() as url, tempfile.TemporaryDirectory() as tmp:
        plans = {name: _summary(_plan_lines(args, url, Path(tmp) / name)) for name, args in PLANS.items()}
    GOLDEN.write_text(json.dumps(plans, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}: " + ", ".join(f"{name} {p['n']}" for name, p in plans.items()))
