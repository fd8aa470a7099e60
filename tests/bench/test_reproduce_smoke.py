"""`tlcbench reproduce smoke` end to end: every stage a real process, the tables, and a second run that only prints.

Two seeds instead of the recipe's three: each seed adds two trainings and four evaluation processes (~70 s here)
and nothing a process does; which seed is reported for three seeds, and the mean and std over them, are
reports.reproduction's, tested on records in tests/reports/test_reproduction.py.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from reproduce_helpers import TLCBENCH, tables_of, variant

from tlcbench.bench.tools.recipes import load_recipe
from tlcbench.bench.tools.reproduce import MARKER, checkpoint_of, plan_stages


@pytest.mark.slow
def test_smoke_runs_end_to_end_and_a_second_run_only_prints_the_tables(tmp_path: Path) -> None:
    out = tmp_path / "smoke"
    recipe = str(variant(tmp_path, {"seeds = [1, 2, 3]": "seeds = [1, 2]"}))
    done = subprocess.run([TLCBENCH, "reproduce", recipe, "--out", str(out)], capture_output=True, text=True,
                          env={**os.environ, "MUJOCO_GL": "egl"}, timeout=1800)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    stages = plan_stages(load_recipe(recipe), out)
    assert len(stages) == 2 + 4 + 8 and all((s.folder / MARKER).is_file() for s in stages)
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
    for label in ("| Multitask DiT | ", "| TLC-DiT | ", "(1, 2)"):
        assert label in tables["table2.md"] and label in tables["table3.md"]
    header = tables["table3.md"].splitlines()[0]
    for group in ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout", "Total (paper)"):
        assert f"| {group} |" in header
    assert "| 57.24 |" in tables["table3.md"]  # the paper's TLC-DiT Total beside ours
    assert tables["table2.md"] in done.stdout

    again = subprocess.run([TLCBENCH, "reproduce", recipe, "--out", str(out)], capture_output=True, text=True,
                           env={**os.environ, "MUJOCO_GL": "egl"}, timeout=600)  # fmt: skip
    assert again.returncode == 0
    assert again.stderr.count(": complete") == len(stages) and "running" not in again.stderr
    assert tables_of(out) == files  # the figures too, byte for byte
