"""`tlcbench reproduce`: recipes checked before anything starts, and the stage runner on its own (the real runs,
uninterrupted and killed, are in test_reproduce_smoke.py)."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import re
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.support.reproduce import SMOKE, variant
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


def reproduce(*args: str | Path) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["reproduce", *map(str, args)])
    return result.exit_code, result.stdout, result.stderr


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
    from tlcbench.bench.engine.registry import SUITES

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
