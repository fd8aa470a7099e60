"""`tlcbench reproduce` on the smoke recipe, every stage a real process: end to end with its tables, a second run
that only prints them, and a run SIGKILLed in a training and in an evaluation that ends as the uninterrupted one.

One reproduction serves both: the killed run re-runs the last training and its evaluations in the same folder,
the other stages being complete (a re-run skips them). Two seeds instead of the recipe's three: each seed adds two
trainings and four evaluation processes (~70 s here) and nothing a process does; which seed is reported for three
seeds, and the mean and std over them, are reports.reproduction's, tested on records in test_reproduction.py.
Trainings of 60 steps instead of 20, so that a kill at step 10 lands well inside one.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support.reproduce import TLCBENCH, tables_of, variant
from tlcbench.bench.tools.recipes import load_recipe
from tlcbench.bench.tools.reproduce import MARKER, Stage, checkpoint_of, plan_stages

ENV = {**os.environ, "MUJOCO_GL": "egl"}


@dataclass(frozen=True)
class Reproduction:
    recipe: str
    out: Path
    done: subprocess.CompletedProcess[str]

    def stages(self) -> list[Stage]:
        return plan_stages(load_recipe(self.recipe), self.out)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> Reproduction:
    """The smoke recipe (two seeds, 60 training steps) reproduced once, uninterrupted."""
    folder = tmp_path_factory.mktemp("smoke")
    recipe = str(variant(folder, {"seeds = [1, 2, 3]": "seeds = [1, 2]", "steps = 20": "steps = 60"}))
    out = folder / "smoke"
    done = subprocess.run([TLCBENCH, "reproduce", recipe, "--out", str(out)], capture_output=True, text=True,
                          env=ENV, timeout=1800)  # fmt: skip
    return Reproduction(recipe, out, done)


def test_smoke_runs_end_to_end_and_a_second_run_only_prints_the_tables(smoke: Reproduction) -> None:
    done, out = smoke.done, smoke.out
    assert done.returncode == 0, done.stderr[-3000:]
    stages = smoke.stages()
    assert len(stages) == 2 + 4 + 8 and all((s.folder / MARKER).is_file() for s in stages)
    for stage in stages:
        if stage.kind == "train":
            config = json.loads((checkpoint_of(stage.folder) / "config.json").read_text())
            assert config["type"] == ("tlc_dit" if stage.policy == "tlc_dit" else "multi_task_dit")
            assert (checkpoint_of(stage.folder).parent.resolve().name, config["hidden_dim"]) == ("000060", 32)
        if stage.kind == "eval":
            records = [json.loads(line) for line in (stage.folder / "episodes.jsonl").read_text().splitlines()]
            assert {r["status"] for r in records} == {"ok"}
            trained = checkpoint_of(out.resolve() / "train" / str(stage.policy) / f"seed{stage.seed}")
            assert {r["policy"]["checkpoint"] for r in records} == {str(trained)}
            assert len(records) == (2 if stage.table == "table2" else 7)
    files = tables_of(out)
    tables_made = ("table2", "table3", "severity", "change")
    figures = {f"{name}.{fmt}" for name in ("severity", "change") for fmt in ("png", "svg")}
    assert set(files) == {f"{name}.{fmt}" for name in tables_made for fmt in ("md", "csv")} | figures
    tables = {name: files[name].decode() for name in files if name.endswith(".md")}
    # Success against severity, per group: the unperturbed episodes (Table 2's) and the one level that ran.
    assert tables["severity.md"].startswith("| Model (seed) | Group | none (n) | Level 3 (n) |\n")
    assert tables["severity.md"].count("| Multitask DiT (") == 7 and tables["severity.md"] in done.stdout
    # The measured change of the grid's episodes: a row per policy and group (a paraphrase changes no pixel).
    change = tables["change.md"]
    assert change.startswith("| Policy | Group | Source | Level | n | MAE median |") and change in done.stdout
    assert (
        change.count("| graded | 3 | 1 |") == 14 and "| language | graded | 3 | 1 | 0.0 | 0.0-0.0 | 0.000 |" in change
    )
    for label in ("| Multitask DiT | ", "| TLC-DiT | ", "(1, 2)"):
        assert label in tables["table2.md"] and label in tables["table3.md"]
    header = tables["table3.md"].splitlines()[0]
    for group in ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout", "Total (paper)"):
        assert f"| {group} |" in header
    assert "| 57.24 |" in tables["table3.md"]  # the paper's TLC-DiT Total beside ours
    assert tables["table2.md"] in done.stdout

    again = subprocess.run([TLCBENCH, "reproduce", smoke.recipe, "--out", str(out)], capture_output=True, text=True,
                           env=ENV, timeout=600)  # fmt: skip
    assert again.returncode == 0
    assert again.stderr.count(": complete") == len(stages) and "running" not in again.stderr
    assert tables_of(out) == files  # the figures too, byte for byte


# -- Killed and resumed --


def children_of(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(child) for child in text.split()]


def wait_for(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def start(recipe: str, out: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([TLCBENCH, "reproduce", recipe, "--out", str(out)], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip


def kill_when(process: subprocess.Popen[bytes], ready: object, what: str) -> None:
    """SIGKILL the reproduction once `ready()` holds; its running stage's process must die with it."""
    wait_for(lambda: ready() or process.poll() is not None, 600, what)  # type: ignore[operator]
    assert process.poll() is None, f"the reproduction ended before {what}"
    children = children_of(process.pid)
    process.send_signal(signal.SIGKILL)
    process.wait()
    wait_for(lambda: not any(Path(f"/proc/{c}").exists() for c in children), 30, "the stage process to die")


def episode_outcomes(run: Path) -> list[tuple[str, str, bool, int]]:
    """(variant, drawn parameters, success, steps) per episode; keys name the checkpoint folder, these do not."""
    records = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    return sorted((r["variant"], json.dumps(r["perturbation"]["params"], sort_keys=True), r["success"], r["steps"])
                  for r in records)  # fmt: skip


def test_killed_in_training_and_in_evaluation_it_ends_with_the_tables_of_an_uninterrupted_run(
    smoke: Reproduction,
) -> None:
    assert smoke.done.returncode == 0, smoke.done.stderr[-3000:]
    out, stages = smoke.out, {s.name: s for s in smoke.stages()}
    training = stages["train tlc_dit seed 2"]
    evaluations = [s for s in stages.values() if (s.kind, s.policy, s.seed) == ("eval", "tlc_dit", 2)]
    evaluation = stages["eval table3 tlc_dit seed 2 libero_object"]
    assert evaluation in evaluations and len(evaluations) == 2
    # What the uninterrupted run made of them, then the reproduction as if it had stopped before them.
    tables = tables_of(out)
    weights = (checkpoint_of(training.folder) / "model.safetensors").read_bytes()
    outcomes = {s.name: episode_outcomes(s.folder) for s in evaluations}
    for stage in (training, *evaluations):
        shutil.rmtree(stage.folder)
        stage.log.unlink()
    shutil.rmtree(out / "tables")

    process = start(smoke.recipe, out)
    kill_when(process, lambda: training.log.exists() and b"step:10 " in training.log.read_bytes(), "training")
    assert not (training.folder / MARKER).exists()  # killed in the middle: not complete
    process = start(smoke.recipe, out)
    records = evaluation.folder / "episodes.jsonl"
    kill_when(process, lambda: records.exists() and records.read_text().count("\n") >= 1, "evaluation")
    assert not (evaluation.folder / MARKER).exists() and records.read_text().count("\n") < 7
    finished = start(smoke.recipe, out)
    output = finished.communicate(timeout=1800)[0].decode()
    assert finished.returncode == 0, output[-3000:]
    assert f"[1/{len(stages)}] encoders (tiny, random): complete" in output

    assert tables_of(out) == tables
    # The killed training started over: bit-identical weights; the killed evaluation resumed to the same episodes.
    assert (checkpoint_of(training.folder) / "model.safetensors").read_bytes() == weights
    assert {s.name: episode_outcomes(s.folder) for s in evaluations} == outcomes
