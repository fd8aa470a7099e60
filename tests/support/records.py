"""Hand-made episode records and run folders for the report tests, their numbers worked out in the comments."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from typer.testing import CliRunner

from tlcbench.bench.cli import app

BASELINE, OURS = "multitask_dit", "tlc_dit"


def episode(
    policy: str,
    variant: str,
    success: bool,
    *,
    suite: str = "libero_object",
    group: str = "none",
    level: int = 0,
    status: str = "ok",
    task_id: int = 0,
    checkpoint: str | None = None,
) -> dict[str, Any]:
    return {
        "key": f"{policy}-{checkpoint}-{variant}",
        "suite": suite,
        "task_id": task_id,
        "task_name": f"task_{task_id}",
        "perturbation": {"group": group, "name": f"{group}_shift", "level": level, "params": {}},
        "policy": {"name": policy, "checkpoint": checkpoint, "config_digest": "cfg"},
        "variant": variant,
        "success": success and status == "ok",
        "status": status,
    }


# Object: 4 ok, 3 successes (75 %) and 1 error; Goal: 1 ok, 0 successes (0 %).
# Total (pooled): 3 / 5 = 60 %; mean of the columns: (75 + 0) / 2 = 37.5 %.
SUITE_RECORDS = [
    *(episode(OURS, f"o{i}", i < 3) for i in range(4)),
    episode(OURS, "o-err", False, status="error"),
    episode(OURS, "g0", False, suite="libero_goal"),
]


# Camera (levels 1..5, two variants each):
#   variant: v1 v2 v3 v4 v5 v6 v7 v8 v11 v12
#   BASE:    S  S  F  F  F  F  F  S  -   error     -> n=8, 3 successes: 37.50 %, 1 error
#   OURS:    S  S  S  S  S  S  F  F  S   S         -> n=10, 8 successes: 80.00 %
# Pairs (both ok): v1..v8 -> ours 6, base 3: +37.50 pp; b = v3..v6 = 4, c = v8 = 1:
#   McNemar p = 2 * (C(5,0) + C(5,1)) / 2^5 = 12/32 = 0.375.
# camera+light (a composition, its own column): v20 S/S, v21 base F, ours S -> 50 % vs 100 %, b=1, c=0, p=1.
# Total (pooled, perturbed only): base 4/10 = 40 %, ours 10/12 = 83.33 %; pairs v1..v8, v20, v21:
#   ours 8, base 4 of 10 -> +40 pp; b = 5 (v3..v6, v21), c = 1 (v8): p = 2 * (1 + 6) / 64 = 0.21875.
# The unperturbed u1 is in no column.
CAMERA = {
    "v1": (1, True, True),
    "v2": (1, True, True),
    "v3": (2, False, True),
    "v4": (2, False, True),
    "v5": (3, False, True),
    "v6": (3, False, True),
    "v7": (4, False, False),
    "v8": (4, True, False),
}


def group_records() -> list[dict[str, Any]]:
    records = [episode(BASELINE, "u1", True), episode(OURS, "u1", True)]
    for variant, (level, base, ours) in CAMERA.items():
        records.append(episode(BASELINE, variant, base, group="camera", level=level))
        records.append(episode(OURS, variant, ours, group="camera", level=level))
    records.append(episode(OURS, "v11", True, group="camera", level=5))
    records.append(episode(BASELINE, "v12", False, group="camera", level=5, status="error"))
    records.append(episode(OURS, "v12", True, group="camera", level=5))
    for variant, base in (("v20", True), ("v21", False)):
        records.append(episode(BASELINE, variant, base, group="camera+light", level=2))
        records.append(episode(OURS, variant, True, group="camera+light", level=2))
    return records


def seed_episode(
    policy: str, seed: int, i: int, success: bool, suite: str, group: str = "none", level: int = 3
) -> dict[str, Any]:
    return {
        "key": f"{policy}-{seed}-{suite}-{group}-{i}",
        "suite": suite,
        "task_id": 0,
        "task_name": "task_0",
        "perturbation": {"group": group, "name": f"{group}_x", "level": level if group != "none" else 0, "params": {}},
        "policy": {"name": policy, "checkpoint": f"/ckpt/{policy}/seed{seed}", "config_digest": f"d{seed}"},
        "variant": f"v{i}",
        "success": success,
        "status": "ok",
    }


def write_runs(folder: Path, records: list[dict[str, Any]]) -> list[Path]:
    """One run folder per policy, as `tlcbench run` would leave them."""
    runs: dict[str, list[str]] = {}
    for record in records:
        runs.setdefault(record["policy"]["name"], []).append(json.dumps(record))
    paths = []
    for policy, lines in runs.items():
        run = folder / policy
        run.mkdir(parents=True)
        (run / "episodes.jsonl").write_text("\n".join(lines) + "\n")
        paths.append(run)
    return paths


def tlcbench(*args: str | Path) -> Any:
    return CliRunner().invoke(app, [str(arg) for arg in args])


def error_line(result: Any) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert [line for line in lines if line.startswith("error:")] == [lines[-1]], result.stderr
    assert result.stdout == ""
    return lines[-1]
