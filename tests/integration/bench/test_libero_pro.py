"""LIBERO-PRO's suites in the real LIBERO scenes: their own BDDL, init states and instructions, and paired records."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from tests.support.cli import run_tlcbench
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.suites.libero_pro import PART_NAMES, load_init_states

NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_the_26_suites_are_listed_with_their_category_and_the_family_runs_them_all() -> None:
    done = run_tlcbench("list", "suites")
    assert done.returncode == 0, done.stderr
    lines = {line.split()[0]: line for line in done.stdout.splitlines() if line.strip()}
    assert len(PART_NAMES) == 26
    for name in PART_NAMES:
        category = "position" if "temp" in name or name.endswith("_swap") else None
        category = category or {"object": "object", "lan": "language", "task": "task"}[name.rsplit("_", 1)[1]]
        assert f"LIBERO-PRO {category}:" in lines[name], lines.get(name)
    assert SUITES.get("libero_pro").parts == PART_NAMES


@pytest.mark.parametrize("part", PART_NAMES)
def test_every_suite_has_ten_tasks_with_fifty_init_states_of_its_own(part: str) -> None:
    suite = SUITES.get(part)
    tasks = suite.tasks(part)
    assert len(tasks) == 10 and all(t.goal for t in tasks)
    states = load_init_states(part, 9)  # the suite's own file, under its own folder
    assert states.shape[0] == 50 and np.isfinite(states).all()


def test_libero_10_task_asks_for_the_new_goal_and_the_success_check_uses_it(tmp_path: Path) -> None:
    suite = SUITES.get("libero_10_task")
    task, base = suite.tasks("libero_10_task")[0], suite.base_task("libero_10_task", 0)
    filename = suite.filename_instruction("libero_10_task", 0)
    # LIBERO's task.language is the base task's (the file name is): it asks for the alphabet soup.
    assert filename == base.instruction and "alphabet soup" in filename
    assert task.instruction != filename and "cream cheese" in task.instruction
    assert task.goal != base.goal and any("cream_cheese" in " ".join(p) for p in task.goal)
    _, info = _reset_with_in_basket(suite, ())
    assert info["instruction"] == task.instruction
    # The success check is the suite's BDDL goal: the new goal's objects in the basket succeed, the base goal's fail.
    assert _reset_with_in_basket(suite, ("cream_cheese_1", "tomato_sauce_1"))[1]["is_success"] is True
    assert _reset_with_in_basket(suite, ("alphabet_soup_1", "tomato_sauce_1"))[1]["is_success"] is False


def _reset_with_in_basket(suite, objects: tuple[str, ...]) -> tuple[dict, dict]:
    """libero_10_task task 0 at init state 0 with `objects` dropped into the basket, after 30 no-op steps."""
    env = suite.make_env("libero_10_task", 0, cameras=(), privileged=True)
    try:
        obs, info = env.reset(seed=0, options={"init_state": 0})
        basket = obs["privileged"]["objects"]["basket_1"]["pos"]
        joints = env.movable_objects()
        for i, name in enumerate(objects):
            joint = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, joints[name])
            adr, dof = env.model.jnt_qposadr[joint], env.model.jnt_dofadr[joint]
            env.data.qpos[adr : adr + 3] = basket + np.array([0.08 * i - 0.04, 0.0, 0.08])
            env.data.qvel[dof : dof + 6] = 0.0
        env.forward()
        for _ in range(30):
            obs, _, _, _, step_info = env.step(NOOP)
            info = {**info, "is_success": step_info["is_success"]}
        return obs, info
    finally:
        env.close()


def test_records_say_benchmark_category_prompt_and_pair_with_the_base_task(tmp_path: Path) -> None:
    common = ("--policy", "zero", "--tasks", "0", "--episodes", "2", "--max-steps", "3")
    runs = {}
    for name, suite, extra in (
        ("lan", "libero_object_lan", ()),
        ("filename", "libero_object_lan", ("--prompt", "filename")),
        ("base", "libero_object", ("--max-steps", "3")),
    ):
        runs[name] = tmp_path / name
        done = run_tlcbench("run", *common, "--suite", suite, *extra, "--out", str(runs[name]))
        assert done.returncode == 0, done.stderr
    lan, filename, base = (_records(runs[n]) for n in ("lan", "filename", "base"))
    pro = SUITES.get("libero_object_lan")
    assert [r["perturbation"]["group"] for r in lan] == ["language", "language"]
    assert [r["init_state"] for r in lan] == [0, 1] and {r["official"]["max_steps"] for r in lan} == {3}
    official = lan[0]["official"]
    assert official["benchmark"] == "libero_pro" and official["category"] == "language"
    assert (official["base_suite"], official["base_task_id"], official["prompt"]) == ("libero_object", 0, "clean")
    assert lan[0]["policy_instruction"] == pro.tasks("libero_object_lan")[0].instruction  # the BDDL's paraphrase
    assert filename[0]["policy_instruction"] == pro.filename_instruction("libero_object_lan", 0)
    assert filename[0]["official"]["prompt"] == "filename" and filename[0]["key"] != lan[0]["key"]
    # Each episode pairs with the base task's unperturbed episode at the same init state.
    assert [r["official"]["base_variant"] for r in lan] == [r["variant"] for r in base]
    done = run_tlcbench("table", str(runs["lan"]), "--by", "category", "--base", str(runs["base"]))
    assert done.returncode == 0, done.stderr
    assert "| zero | Language | 2 |" in done.stdout and "coverage: 2 of 500 LIBERO-PRO protocol episodes" in done.stdout


def test_a_position_sweep_starts_its_objects_elsewhere() -> None:
    measured = {}
    for part in ("libero_object", "libero_object_temp_x0.5"):
        suite = SUITES.get(part)
        env = suite.make_env(part, 0, cameras=(), privileged=True)
        try:
            obs, _ = env.reset(seed=0, options={"init_state": 0})
            measured[part] = obs["privileged"]["objects"]["alphabet_soup_1"]["pos"]
        finally:
            env.close()
    assert abs(measured["libero_object_temp_x0.5"][0] - measured["libero_object"][0]) > 0.05


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--prompt", "leaky"), ("unknown --prompt mode 'leaky'", "clean", "filename")),
        (("--category", "camera"), ("unknown category 'camera'", "object", "position", "language", "task")),
        (("--sample", "3"), ("--sample only apply to the official-variant suites",)),
        (("--perturb", "camera"), ("leave out --perturb and --grid",)),
    ],
)
def test_bad_options_on_a_libero_pro_suite_are_one_line(
    tmp_path: Path, args: tuple[str, ...], message: tuple[str, ...]
) -> None:
    out = tmp_path / "run"
    done = run_tlcbench("run", "--policy", "zero", "--suite", "libero_goal_swap", "--tasks", "0", *args,
                        "--out", str(out))  # fmt: skip
    assert done.returncode == 2 and all(part in done.stderr for part in message), done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_the_one_shipped_scene_libero_cannot_build_is_named() -> None:
    suite = SUITES.get("libero_object_temp_y0.5")
    with pytest.raises(ValueError, match=r"libero_object_temp_y0.5 task 1: region \w+ has inverted ranges"):
        suite.make_env("libero_object_temp_y0.5", 1, cameras=())
    suite.make_env("libero_object_temp_y0.5", 0, cameras=()).close()  # the others build
