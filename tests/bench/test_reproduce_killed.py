"""`tlcbench reproduce` SIGKILLed in a training and in an evaluation ends as an uninterrupted run ends."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from reproduce_helpers import TLCBENCH, tables_of, variant

from tlcbench.bench.tools.recipes import load_recipe
from tlcbench.bench.tools.reproduce import MARKER, checkpoint_of, plan_stages


def children_of(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(child) for child in text.split()]


def wait_for(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def start(recipe: Path | str, out: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.Popen([TLCBENCH, "reproduce", str(recipe), "--out", str(out)], env=env,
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


@pytest.mark.slow
def test_killed_in_training_and_in_evaluation_it_ends_with_the_tables_of_an_uninterrupted_run(tmp_path: Path) -> None:
    # The smoke recipe, smaller: one policy, one seed, two perturbations, a longer training to be killed in.
    perturb = "camera_pose,robot_init,paraphrase,lighting,table_texture,gaussian_noise,object_shift"
    recipe = variant(tmp_path, {'policies = ["multi_task_dit", "tlc_dit"]': 'policies = ["tlc_dit"]',
                                "seeds = [1, 2, 3]": "seeds = [1]", "steps = 20": "steps = 60",
                                perturb: "camera_pose,gaussian_noise"})  # fmt: skip
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert start(recipe, whole).wait(timeout=1800) == 0
    stages = {s.name: s for s in plan_stages(load_recipe(str(recipe)), killed)}
    training = stages["train tlc_dit seed 1"]
    evaluation = stages["eval table3 tlc_dit seed 1 libero_object"]

    process = start(recipe, killed)
    kill_when(process, lambda: training.log.exists() and b"step:10 " in training.log.read_bytes(), "training")
    assert not (training.folder / MARKER).exists()  # killed in the middle: not complete
    process = start(recipe, killed)
    records = evaluation.folder / "episodes.jsonl"
    kill_when(process, lambda: records.exists() and records.read_text().count("\n") >= 1, "evaluation")
    assert not (evaluation.folder / MARKER).exists() and records.read_text().count("\n") < 2
    finished = start(recipe, killed)
    output = finished.communicate(timeout=1800)[0].decode()
    assert finished.returncode == 0, output[-3000:]
    assert f"[1/{len(stages)}] encoders (tiny, random): complete" in output

    assert tables_of(killed) == tables_of(whole)
    weights = [checkpoint_of(root / "train" / "tlc_dit" / "seed1") / "model.safetensors" for root in (whole, killed)]
    assert weights[0].read_bytes() == weights[1].read_bytes()  # the killed training started over: bit-identical
    table3 = [root / "eval" / "table3" / "tlc_dit" / "seed1" / "libero_object" for root in (whole, killed)]
    assert episode_outcomes(table3[0]) == episode_outcomes(table3[1]) and len(episode_outcomes(table3[0])) == 2
