"""Success tables on hand-made records whose numbers are known."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import pytest

from tlcbench.reports.records import load_records
from tlcbench.reports.tables import render_rich, render_table, success_table


def rec(
    suite: str, task_id: int, success: bool, status: str = "ok", policy: str = "tlc_dit", **extra: Any
) -> dict[str, Any]:
    return {
        "key": f"{policy}-{suite}-{task_id}-{success}-{status}-{extra.get('seed', 0)}",
        "suite": suite,
        "task_id": task_id,
        "task_name": f"pick_{suite}_{task_id}",
        "policy": {"name": policy, "checkpoint": "ckpt", "config_digest": "d"},
        "perturbation": {"group": "none", "name": "none", "level": 0, "params": {}},
        "success": success,
        "status": status,
        **extra,
    }


# libero_object: 3 ok (2 successes) + 1 error -> 66.67 %, n=3, errors=1.
# libero_goal: 1 ok, 1 success -> 100 %. Pooled: 3/4 = 75 %, whereas the mean of the rows is 83.33 %.
OBJECT = [
    rec("libero_object", 0, True),
    rec("libero_object", 0, True, seed=1),
    rec("libero_object", 1, False),
]
OBJECT_ERROR = rec("libero_object", 1, False, status="error", error="MuJoCo warning")
GOAL = [rec("libero_goal", 3, True)]
RECORDS = [*OBJECT, OBJECT_ERROR, *GOAL]


def test_errors_are_counted_apart_not_as_failures() -> None:
    rows = success_table([*OBJECT, OBJECT_ERROR], by="suite")
    assert len(rows) == 1  # one suite: no pooled row
    row = rows[0]
    assert (row.policy, row.suite, row.task_id, row.n, row.successes, row.errors) == (
        "tlc_dit",
        "libero_object",
        None,
        3,
        2,
        1,
    )
    assert row.success_rate == pytest.approx(2 / 3)


def test_pooled_row_pools_episodes_not_rows() -> None:
    rows = success_table(RECORDS, by="suite")
    assert [(r.suite, r.n, r.successes, r.errors) for r in rows] == [
        ("libero_goal", 1, 1, 0),
        ("libero_object", 3, 2, 1),
        ("all", 4, 3, 1),
    ]
    mean_of_rows = (rows[0].success_rate + rows[1].success_rate) / 2
    assert rows[2].success_rate == pytest.approx(0.75)
    assert mean_of_rows == pytest.approx(5 / 6)  # the number the pooled row must not be


def test_rows_are_grouped_per_policy_and_sorted() -> None:
    other = [rec("libero_object", 0, False, policy="smolvla"), rec("libero_goal", 3, True, policy="smolvla")]
    rows = success_table([*RECORDS, *other], by="suite")
    assert [(r.policy, r.suite) for r in rows] == [
        ("smolvla", "libero_goal"),
        ("smolvla", "libero_object"),
        ("smolvla", "all"),
        ("tlc_dit", "libero_goal"),
        ("tlc_dit", "libero_object"),
        ("tlc_dit", "all"),
    ]


def test_per_task_table() -> None:
    rows = success_table(RECORDS, by="task")
    assert [(r.suite, r.task_id, r.task_name, r.n, r.successes, r.errors) for r in rows] == [
        ("libero_goal", 3, "pick_libero_goal_3", 1, 1, 0),
        ("libero_object", 0, "pick_libero_object_0", 2, 2, 0),
        ("libero_object", 1, "pick_libero_object_1", 1, 0, 1),
    ]
    assert all(r.suite != "all" for r in rows)


def test_task_with_only_errors_has_no_rate() -> None:
    (row,) = success_table([OBJECT_ERROR], by="task")
    assert (row.n, row.errors, row.success_rate) == (0, 1, None)
    assert "| tlc_dit | libero_object | 1 | pick_libero_object_1 | - | 0 | 1 |" in render_table([row], "md")


def test_markdown_table() -> None:
    text = render_table(success_table(RECORDS, by="suite"), "md")
    assert text.splitlines() == [
        "| Policy | Suite | Success (%) | n | Errors |",
        "|---|---|---:|---:|---:|",
        "| tlc_dit | libero_goal | 100.00 | 1 | 0 |",
        "| tlc_dit | libero_object | 66.67 | 3 | 1 |",
        "| tlc_dit | all | 75.00 | 4 | 1 |",
    ]


def test_csv_table_has_plain_numbers() -> None:
    text = render_table(success_table(RECORDS, by="task"), "csv")
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == ["Policy", "Suite", "Task", "Task name", "Success (%)", "n", "Errors"]
    assert rows[1:] == [
        ["tlc_dit", "libero_goal", "3", "pick_libero_goal_3", "100.00", "1", "0"],
        ["tlc_dit", "libero_object", "0", "pick_libero_object_0", "100.00", "2", "0"],
        ["tlc_dit", "libero_object", "1", "pick_libero_object_1", "0.00", "1", "1"],
    ]


def test_latex_table_is_a_tabular_with_escaped_text() -> None:
    lines = render_table(success_table(RECORDS, by="suite"), "latex").splitlines()
    assert lines[0] == r"\begin{tabular}{llrrr}"
    assert lines[-1] == r"\end{tabular}"
    assert lines.count(r"\hline") == 3
    assert r"Policy & Suite & Success (\%) & n & Errors \\" in lines
    assert r"tlc\_dit & libero\_object & 66.67 & 3 & 1 \\" in lines
    assert r"tlc\_dit & all & 75.00 & 4 & 1 \\" in lines


def test_success_rate_of_985_in_1000_renders_with_two_decimals() -> None:
    records = [rec("libero_10", 0, i < 985, seed=i) for i in range(1000)]
    assert "| 98.50 | 1000 | 0 |" in render_table(success_table(records, by="suite"), "md")


def test_rich_table_has_the_same_columns() -> None:
    table = render_rich(success_table(RECORDS, by="suite"))
    assert [c.header for c in table.columns] == ["Policy", "Suite", "Success (%)", "n", "Errors"]
    assert table.row_count == 3


def test_table_from_a_run_folder_skips_the_corrupt_line(tmp_path: Path) -> None:
    lines = [json.dumps(r) for r in RECORDS]
    lines.insert(2, '{"key": "half')
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    records, corrupt = load_records([tmp_path])
    assert [(c.line_no, c.text) for c in corrupt] == [(3, '{"key": "half')]
    assert "| tlc_dit | all | 75.00 | 4 | 1 |" in render_table(success_table(records, by="suite"), "md")
