"""`tlcbench reproduce`: recipes checked before anything starts, and the smoke recipe end to end, killed and resumed."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.bench.tools.recipes import RECIPE_DIR, RECIPES, RecipeError, load_recipe
from tlcbench.bench.tools.reproduce import (
    MARKER,
    Stage,
    StageError,
    checkpoint_of,
    plan_stages,
    run_stages,
    training_step,
)

TLCBENCH = str(Path(sys.executable).parent / "tlcbench")
SMOKE = (RECIPE_DIR / "smoke.toml").read_text()


def reproduce(*args: str | Path) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["reproduce", *map(str, args)])
    return result.exit_code, result.stdout, result.stderr


def variant(tmp_path: Path, replace: dict[str, str]) -> Path:
    """The smoke recipe with some lines replaced, as a file."""
    text = SMOKE
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "recipe.toml"
    path.write_text(text)
    return path


# -- Checked before anything starts --


@pytest.mark.parametrize("name", RECIPES)
def test_the_shipped_recipes_are_valid(name: str) -> None:
    recipe = load_recipe(name)
    assert recipe.policies and recipe.seeds and recipe.evaluation.table2_suites


def test_the_paper_recipe_plans_the_papers_experiment_and_a_dry_run_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    code, stdout, _ = reproduce("paper", "--dry-run", "--out", out)
    assert code == 0, stdout
    stages = plan_stages(load_recipe("paper"), out)
    trainings = [s for s in stages if s.kind == "train"]
    assert len(trainings) == 7 * 3 and {s.seed for s in trainings} == {1, 2, 3}
    # Table 2: 7 policies x 3 seeds x 4 suites; Table 3: 7 x 3 runs of the official variants.
    assert sum(s.table == "table2" for s in stages) == 84 and sum(s.table == "table3" for s in stages) == 21
    tlc = next(s for s in trainings if s.policy == "tlc_dit_no_film")
    flags = set(tlc.command)
    for flag in ("--steps=100000", "--policy.n_obs_steps=2", "--policy.horizon=16", "--policy.n_action_steps=8",
                 "--policy.hidden_dim=512", "--policy.num_layers=6", "--policy.num_heads=8", "--policy.dropout=0.1",
                 "--policy.timestep_embed_dim=256", "--policy.rope_base=10000.0", "--policy.use_film=false",
                 "--policy.vision_encoder_name=openai/clip-vit-base-patch16", "--policy.type=tlc_dit",
                 "--policy.local_encoder_name=facebook/dinov2-small",
                 "--dataset.repo_id=HuggingFaceVLA/libero"):  # fmt: skip
        assert flag in flags, flag
    official = next(s for s in stages if s.table == "table3")
    assert official.command[official.command.index("--suite") + 1] == "libero_plus"
    assert f"[{len(stages)}/{len(stages)}]" in stdout
    assert not out.exists()


def test_the_quick_recipe_trains_act_from_scratch_and_renders_as_it_recorded(tmp_path: Path) -> None:
    stages = plan_stages(load_recipe("quick"), tmp_path / "quick")
    assert [s.kind for s in stages] == ["dataset", "train", "eval", "eval", "eval"]  # no encoders to build for ACT
    record, train, table2, table3, official = (list(s.command) for s in stages)
    assert record[record.index("--image-size") + 1] == "96" and record[record.index("--episodes") + 1] == "50"
    for flag in ("--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.use_vae=false",
                 "--policy.chunk_size=20", "--policy.n_action_steps=8", "--steps=7000"):  # fmt: skip
        assert flag in train, flag
    assert not any("encoder_name" in flag for flag in train)  # ACT has its own ResNet, no CLIP
    for command in (table2, table3):
        assert command[command.index("--image-size") + 1] == "96"  # the policy sees what it was trained on
    assert table3[table3.index("--levels") + 1] == "1,3,5" and table3[table3.index("--episodes") + 1] == "10"
    # Beside the grid: LIBERO-plus's own variants of task 0, by their index in the official list.
    assert stages[4].table == "official" and official[official.index("--suite") + 1] == "libero_plus_object"
    from tlcbench.bench.registry import SUITES

    variants = SUITES.get("libero_plus_object").variants("libero_plus_object")
    indices = [int(i) for i in official[official.index("--tasks") + 1].split(",")]
    task0 = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    assert indices == [v.index for v in variants if v.base_task == task0] and len(indices) == 242
    assert official[official.index("--episodes") + 1] == "1"
    quick = (RECIPE_DIR / "quick.toml").read_text().replace("dim_model = 256", "hidden_dim = 256")
    (tmp_path / "mine.toml").write_text(quick)
    with pytest.raises(RecipeError, match=r"train\.policy\.hidden_dim: not a field of LeRobot's act config"):
        load_recipe(str(tmp_path / "mine.toml"))
    errors = (('suite = "libero_plus_object"', 'suite = "libero_plus"',
               "not one official-variant suite; valid: libero_plus_10, libero_plus_goal, libero_plus_object"),
              ('base_tasks = "0"', 'base_tasks = "10"', "no task 10 in libero_object \\(0..9\\)"))  # fmt: skip
    for old, new, message in errors:
        (tmp_path / "mine.toml").write_text((RECIPE_DIR / "quick.toml").read_text().replace(old, new))
        with pytest.raises(RecipeError, match=f"mine.toml: eval.official.{old.split()[0]}: .*{message}"):
            load_recipe(str(tmp_path / "mine.toml"))


@pytest.mark.parametrize(
    ("replace", "message"),
    [
        ({"steps = 20": "stpes = 20"}, "smoke.toml: train.stpes: unknown field \\(did you mean 'steps'\\?\\)"),
        ({'"tlc_dit"]': '"tlc_ditt"]'}, "policies: 'tlc_ditt' cannot be trained here \\(did you mean 'tlc_dit'\\?\\)"),
        ({"hidden_dim = 32": "hiden_dim = 32"}, "train.policy.hiden_dim: not a field of LeRobot's .* config"),
        ({"episodes = 2\nmax_steps = 16": "episodes = 0\nmax_steps = 16"}, "eval.episodes: must be at least 1, got 0"),
        ({'table2_suites = ["libero_object"]': 'table2_suites = ["libero_objekt"]'}, "unknown suite 'libero_objekt'"),
        ({'perturb = "camera_pose,': 'perturb = "camera_posse,'}, "eval.table3: .*camera_posse"),
        ({'resume = "restart"': 'resume = "later"'}, "train.resume: 'later' is not a choice; valid: checkpoint"),
        ({"[dataset.record]": "[dataset.recorded]"}, "dataset.repo_id: missing"),
        ({"seeds = [1, 2, 3]": "seeds = []"}, "seeds: must be a non-empty list"),
        ({"[train]": "[train"}, "smoke.toml: not valid TOML"),
    ],
)
def test_a_recipe_error_is_one_line_and_nothing_is_written(
    tmp_path: Path, replace: dict[str, str], message: str
) -> None:
    recipe = variant(tmp_path, replace).rename(tmp_path / "smoke.toml")
    out = tmp_path / "out"
    code, _, stderr = reproduce(recipe, "--out", out)
    assert code == 2
    (line,) = stderr.strip().splitlines()
    assert line.startswith("error: ")
    assert re.search(message, line), line
    assert not out.exists()


def test_a_dataset_folder_that_does_not_exist_and_an_unknown_recipe(tmp_path: Path) -> None:
    record = SMOKE[SMOKE.index("[dataset.record]") : SMOKE.index("[encoders]")]
    recipe = variant(tmp_path, {record: '[dataset]\nrepo_id = "local/mine"\nroot = "no-such-dataset"\n\n'})
    code, _, stderr = reproduce(recipe, "--out", tmp_path / "out")
    assert code == 2 and "dataset.root: " in stderr and "no-such-dataset is not a LeRobotDataset folder" in stderr
    code, _, stderr = reproduce("smokey", "--out", tmp_path / "out")
    assert code == 2 and "no recipe 'smokey': give a TOML file or one of paper, smoke, quick" in stderr
    assert not (tmp_path / "out").exists()


# -- Running: the real stages --


def tables_of(out: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted((out / "tables").iterdir())}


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


@pytest.mark.slow
def test_smoke_runs_end_to_end_and_a_second_run_only_prints_the_tables(tmp_path: Path) -> None:
    out = tmp_path / "smoke"
    done = subprocess.run([TLCBENCH, "reproduce", "smoke", "--out", str(out)], capture_output=True, text=True,
                          env={**os.environ, "MUJOCO_GL": "egl"}, timeout=1800)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    stages = plan_stages(load_recipe("smoke"), out)
    assert len(stages) == 2 + 6 + 12 and all((s.folder / MARKER).is_file() for s in stages)
    for stage in stages:
        if stage.kind == "train":
            config = json.loads((checkpoint_of(stage.folder) / "config.json").read_text())
            assert config["type"] == ("tlc_dit" if stage.policy == "tlc_dit" else "multi_task_dit")
            assert (checkpoint_of(stage.folder).parent.resolve().name, config["hidden_dim"]) == ("000020", 32)
        if stage.kind == "eval":
            records = [json.loads(line) for line in (stage.folder / "episodes.jsonl").read_text().splitlines()]
            assert {r["status"] for r in records} == {"ok"}
            trained = checkpoint_of(out.resolve() / "train" / str(stage.policy) / f"seed{stage.seed}")
            assert {r["policy"]["checkpoint"] for r in records} == {str(trained)}
            assert len(records) == (2 if stage.table == "table2" else 7)
    files = tables_of(out)
    assert set(files) == {f"{name}.{fmt}" for name in ("table2", "table3", "severity") for fmt in ("md", "csv")} | {
        "severity.png",
        "severity.svg",
    }
    tables = {name: files[name].decode() for name in files if name.endswith(".md")}
    # Success against severity, per group: the unperturbed episodes (Table 2's) and the one level that ran.
    assert tables["severity.md"].startswith("| Model (seed) | Group | none (n) | Level 3 (n) |\n")
    assert tables["severity.md"].count("| Multitask DiT (") == 7 and tables["severity.md"] in done.stdout
    for label in ("| Multitask DiT | ", "| TLC-DiT | ", "(1, 2, 3)"):
        assert label in tables["table2.md"] and label in tables["table3.md"]
    header = tables["table3.md"].splitlines()[0]
    for group in ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout", "Total (paper)"):
        assert f"| {group} |" in header
    assert "| 57.24 |" in tables["table3.md"]  # the paper's TLC-DiT Total beside ours
    assert tables["table2.md"] in done.stdout

    again = subprocess.run([TLCBENCH, "reproduce", "smoke", "--out", str(out)], capture_output=True, text=True,
                           env={**os.environ, "MUJOCO_GL": "egl"}, timeout=600)  # fmt: skip
    assert again.returncode == 0
    assert again.stderr.count(": complete") == len(stages) and "running" not in again.stderr
    assert tables_of(out) == files  # the figures too, byte for byte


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


# -- The stage runner on its own --


FAKE_TRAINING = """
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
last = out / "checkpoints" / "last" / "pretrained_model"
if not last.exists():  # first attempt: write a checkpoint, then die as a killed training would
    last.mkdir(parents=True)
    (last / "train_config.json").write_text("{}")
    print("step:10 loss:1.0", flush=True)
    sys.exit(9)
(out / "argv.json").write_text(json.dumps(sys.argv[2:]))
"""


def fake_training(tmp_path: Path, resume: str) -> Stage:
    script = tmp_path / "train.py"
    script.write_text(FAKE_TRAINING)
    folder = tmp_path / "out" / "train" / "p" / "seed1"
    return Stage("train p seed 1", "train", folder, (sys.executable, str(script), str(folder)), 20, "p", 1,
                 resume=resume)  # fmt: skip


def test_a_failed_stage_is_an_error_naming_its_log_and_the_rerun_resumes_from_the_checkpoint(tmp_path: Path) -> None:
    stage = fake_training(tmp_path, "checkpoint")
    with pytest.raises(StageError, match=r"(?s)train p seed 1 failed \(exit 9\); end of .*seed1\.log:\n.*step:10"):
        run_stages([stage], tmp_path / "out", echo=lambda line: None)
    assert not (stage.folder / MARKER).exists()
    lines: list[str] = []
    run_stages([stage], tmp_path / "out", echo=lines.append)
    last = checkpoint_of(stage.folder) / "train_config.json"
    assert json.loads((stage.folder / "argv.json").read_text()) == ["--resume=true", f"--config_path={last}"]
    assert json.loads((stage.folder / MARKER).read_text())["command"] == list(stage.command)  # without the resume
    assert lines[0] == "[1/1] train p seed 1: running (log: train/p/seed1.log)" and "done in" in lines[-1]
    run_stages([stage], tmp_path / "out", echo=lines.append)
    assert lines[-1] == "[1/1] train p seed 1: complete"


def test_restart_clears_an_interrupted_training_and_a_changed_command_is_refused(tmp_path: Path) -> None:
    stage = fake_training(tmp_path, "restart")
    with pytest.raises(StageError):
        run_stages([stage], tmp_path / "out", echo=lambda line: None)
    with pytest.raises(StageError):  # restarted from nothing: the same first attempt again, never a resume
        run_stages([stage], tmp_path / "out", echo=lambda line: None)
    assert not (stage.folder / "argv.json").exists()
    resumable = fake_training(tmp_path, "checkpoint")
    run_stages([resumable], tmp_path / "out", echo=lambda line: None)
    changed = dataclasses.replace(resumable, command=(*resumable.command, "--steps=40"))
    with pytest.raises(RecipeError, match=r"seed1 was completed by another command"):
        run_stages([changed], tmp_path / "out", echo=lambda line: None)


def test_two_reproductions_cannot_share_a_folder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    with (out / ".reproduce.lock").open("w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        code, _, stderr = reproduce("smoke", "--out", out)
    assert code == 2 and f"another tlcbench reproduce is running on {out}" in stderr


def test_the_training_progress_is_read_from_the_bar_and_else_from_the_log_lines() -> None:
    bar = b"Training:  24%|##4       | 1705/7000 [15:21<45:25,  1.94step/s]Training:  24%|##4  | 1706/7000 [15:21<47:34"
    assert training_step(b"INFO ot_train.py:641 step:2K smpl:14K ep:1 " + bar) == 1706
    assert training_step(b"INFO ot_train.py:641 step:900 smpl:7K ep:51\nINFO ot_train.py:641 step:2K smpl:14K ") == 2000
    assert training_step(b"INFO ot_train.py:641 step:20 smpl:80 ") == 20 and training_step(b"loading") is None
