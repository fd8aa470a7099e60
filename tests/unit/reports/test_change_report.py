"""Measured change in the reports: bins, the summary per group, source and level, the figure (hand-made records)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tlcbench.reports.change import change_bin, change_size, change_summary, render_change_summary
from tlcbench.reports.layouts import POOLED, LayoutError, success_layout
from tlcbench.reports.plots import change_figure


def measured(
    variant: str,
    success: bool,
    group: str,
    level: int,
    mae: tuple[float, float],
    ssim: float = 0.5,
    official: bool = False,
) -> dict[str, Any]:
    record: dict[str, Any] = {
        "key": variant,
        "suite": "libero_plus_object" if official else "libero_object",
        "task_id": 0,
        "perturbation": {"group": group, "name": group, "level": level, "params": {}},
        "policy": {"name": "act", "checkpoint": None, "config_digest": "cfg"},
        "variant": variant,
        "success": success,
        "status": "ok",
        "change": {
            "pixels": {"image": {"mae": mae[0], "ssim": ssim}, "image2": {"mae": mae[1], "ssim": 1.0}},
            "joints_rad": 0.0,
            "eef_m": 0.0,
            "objects_m": 0.0,
            "reference": "base",
        },
    }
    if official:
        record["official"] = {"benchmark": "libero_plus", "category": group, "base_variant": "base"}
    return record


RECORDS = [
    measured("g1", True, "camera", 1, (12.0, 0.0)),  # bin 10-20
    measured("g2", False, "camera", 1, (18.0, 0.0)),  # bin 10-20
    measured("g3", True, "camera", 5, (45.0, 0.0), ssim=0.1),  # bin 40-60
    measured("o1", False, "camera", 1, (29.0, 0.0), official=True),  # bin 20-30
    measured("o2", False, "camera", 1, (31.0, 0.0), official=True),  # bin 30-40
    measured("r1", True, "robot", 1, (1.5, 15.0)),  # the wrist's 15 counts: bin 10-20
]


def test_the_size_of_change_is_the_largest_over_the_cameras_and_bins_are_labelled_by_their_edges() -> None:
    assert change_size(RECORDS[-1]) == 15.0
    assert change_size(RECORDS[2], "ssim") == pytest.approx(0.9)  # 1 - the smallest SSIM
    assert change_size({"perturbation": {"group": "none"}}) is None
    assert [change_bin(v) for v in (0.0, 0.99, 1.0, 29.9, 60.0, 200.0)] == ["0-1", "0-1", "1-2", "20-30", "60+", "60+"]


def test_by_change_is_a_row_per_group_and_source_with_the_bins_present() -> None:
    layout = success_layout(RECORDS, "change")
    assert layout.key_names == ("Group", "Source")
    assert layout.columns == ("10-20", "20-30", "30-40", "40-60", POOLED)
    rows = {row.keys: row for row in layout.rows}
    assert list(rows) == [("Camera", "graded"), ("Camera", "libero_plus"), ("Robot", "graded")]
    graded = rows[("Camera", "graded")].cells
    assert (graded[0].n, graded[0].successes) == (2, 1) and (graded[3].n, graded[3].successes) == (1, 1)
    assert (graded[-1].n, graded[-1].successes) == (3, 2)
    official = rows[("Camera", "libero_plus")].cells
    assert [c.n for c in official] == [0, 1, 1, 0, 2]


def test_records_without_a_measured_change_say_how_to_get_one() -> None:
    old = [{**r, "change": None} for r in RECORDS]
    with pytest.raises(LayoutError, match="measured change"):
        success_layout(old, "change")


def test_the_summary_gives_median_change_and_success_per_level_and_the_figure_draws_it() -> None:
    rows = change_summary(RECORDS)
    assert {r.policy for r in rows} == {"act"}
    assert [(r.group, r.source, r.level, r.n, r.successes) for r in rows] == [
        ("camera", "graded", 1, 2, 1),
        ("camera", "graded", 5, 1, 1),
        ("camera", "libero_plus", 1, 2, 0),
        ("robot", "graded", 1, 1, 1),
    ]
    assert rows[0].mae == (13.5, 15.0, 16.5)  # quartiles of 12 and 18
    assert rows[1].ssim_distance == pytest.approx(0.9)
    table = render_change_summary(rows, "md")
    assert "| act | camera | libero_plus | 1 | 2 | 30.0 | 29.5-30.5 | 0.500 | 0.0 |" in table
    assert render_change_summary(rows, "csv").splitlines()[0].startswith("Policy,Group,Source,Level,n,MAE median")
    figure = change_figure(rows)
    assert [ax.get_title() for ax in figure.axes if ax.get_visible()] == ["Camera", "Robot"]


def test_table_by_change_from_the_command_line(tmp_path: Path) -> None:
    from tests.support.records import error_line, tlcbench, write_runs

    (measured_run,) = write_runs(tmp_path / "measured", RECORDS)
    result = tlcbench("table", measured_run, "--by", "change")
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines()[0] == (
        "| Policy | Group | Source | 10-20 | 20-30 | 30-40 | 40-60 | Total (pooled) | Errors |"
    )
    (old_run,) = write_runs(tmp_path / "old", [{k: v for k, v in r.items() if k != "change"} for r in RECORDS])
    assert "carries a measured change" in error_line(tlcbench("table", old_run, "--by", "change"))
