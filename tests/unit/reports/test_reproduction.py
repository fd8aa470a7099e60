"""Tables 2 and 3 over seeds, on hand-made records whose numbers are worked out in the comments."""

from __future__ import annotations

from typing import Any

import pytest

from tests.support.records import seed_episode as episode
from tlcbench.reports.reproduction import render_reproduction, render_severity, reproduction_table, severity_table


def seed_records(policy: str, seed: int, object_hits: int, goal_hits: int) -> list[dict[str, Any]]:
    """10 episodes on Object and 10 on Goal with the given successes."""
    return [episode(policy, seed, i, i < object_hits, "libero_object") for i in range(10)] + [
        episode(policy, seed, i, i < goal_hits, "libero_goal") for i in range(10)
    ]


# Seed averages (mean of the Object and Goal columns): seed 1 (9+5)/2 = 70 %, seed 2 (6+2)/2 = 40 %,
# seed 3 (8+8)/2 = 80 %. Ranked 40 < 70 < 80: the middle-tier seed is 1.
RUNS = {"tlc_dit": {1: seed_records("tlc_dit", 1, 9, 5), 2: seed_records("tlc_dit", 2, 6, 2),
                    3: seed_records("tlc_dit", 3, 8, 8)}}  # fmt: skip


def test_the_middle_tier_seed_is_reported_with_mean_and_std_over_seeds() -> None:
    table = reproduction_table(RUNS, "table2")
    assert table.columns == ("Object", "Goal")  # only the suites that ran
    (row,) = table.rows
    assert row.seed == 1
    assert [cell.rate for cell in row.cells] == [0.9, 0.5]
    assert row.summary == pytest.approx(0.70) and row.n == 20
    mean, std = row.over_seeds() or (None, None)
    assert mean == pytest.approx((0.7 + 0.4 + 0.8) / 3)
    assert std == pytest.approx(0.2081666, abs=1e-6)  # sample std of 70, 40, 80 %
    assert row.paper == {"Object": 98, "Spatial": 94, "Goal": 95, "Long-10": 87, "Avg.": 93.5}

    markdown = render_reproduction(table, "md")
    header, _, line = markdown.splitlines()
    assert header.split(" | ")[2:6] == ["Object", "Object (paper)", "Goal", "Goal (paper)"]
    assert line.startswith("| TLC-DiT | 1 (1, 2, 3) | 90.00 [59.6, 98.2] | 98.00 | 50.00 [23.7, 76.3] | 95.00 | 70.00")
    assert "63.33 ± 20.82" in line


def test_an_even_number_of_seeds_reports_the_lower_middle_and_ties_go_by_seed() -> None:
    runs = {"multi_task_dit": {5: seed_records("multi_task_dit", 5, 5, 5), 4: seed_records("multi_task_dit", 4, 5, 5)}}
    (row,) = reproduction_table(runs, "table2").rows
    assert row.seed == 4  # both 50 %: the tie is broken by the seed number


def test_table3_reports_the_table2_seed_and_pools_its_total() -> None:
    # Seed 2: Camera 1/4, Noise 3/4 -> Total (pooled) 4/8 = 50 %. Seed 1: Camera 4/4, Noise 4/4 -> 100 %.
    def perturbed(seed: int, camera: int, noise: int) -> list[dict[str, Any]]:
        return [episode("tlc_dit", seed, i, i < camera, "libero_object", "camera") for i in range(4)] + [
            episode("tlc_dit", seed, i, i < noise, "libero_object", "noise") for i in range(4)
        ]

    runs = {"tlc_dit": {1: perturbed(1, 4, 4), 2: perturbed(2, 1, 3)}}
    table = reproduction_table(runs, "table3", {"tlc_dit": 2})
    (row,) = table.rows
    assert table.columns == ("Camera", "Noise") and table.summary_label == "Total"
    assert row.seed == 2 and row.summary == pytest.approx(0.5) and row.pooled.n == 8
    assert row.paper["Total"] == 57.24
    csv_lines = render_reproduction(table, "csv").splitlines()
    assert csv_lines[0].startswith("policy,seed,Camera,Camera ci_low,Camera ci_high,Camera paper,Noise")
    assert csv_lines[1].startswith("tlc_dit,2,0.25,")
    assert csv_lines[1].endswith(",2,0.75,0.3535533905932738,8,0")  # two seeds: mean 75 %, std 35.4 points


def test_a_policy_the_paper_lacks_gets_no_paper_numbers() -> None:
    runs = {"my_policy": {1: seed_records("my_policy", 1, 3, 3)}}
    (row,) = reproduction_table(runs, "table2").rows
    assert row.label == "my_policy" and row.paper == {}
    line = render_reproduction(reproduction_table(runs, "table2"), "md").splitlines()[2]
    assert "| 30.00 | — | 30.00 (one seed) | 20 |" in line


def test_the_severity_table_puts_the_unperturbed_episodes_before_the_levels_that_ran() -> None:
    # Unperturbed 8/10; camera at levels 1, 3, 5: 4/5, 2/5, 0/5; noise only at level 3: 5/5 (level 5's cell empty).
    unperturbed = [episode("act", 1, i, i < 8, "libero_object") for i in range(10)]
    perturbed = [
        episode("act", 1, 10 * level + i, i < hits, "libero_object", "camera", level)
        for level, hits in ((1, 4), (3, 2), (5, 0))
        for i in range(5)
    ] + [episode("act", 1, 100 + i, True, "libero_object", "noise", 3) for i in range(5)]
    table = severity_table({"act": unperturbed}, {"act": perturbed}, {"act": 1})
    assert table.levels == (1, 3, 5)  # levels 2 and 4 never ran: no column for them
    camera, noise = table.rows
    assert (camera.label, camera.group, noise.group) == ("ACT", "Camera", "Noise")
    assert [cell.rate for cell in camera.cells] == [0.8, 0.8, 0.4, 0.0]
    assert [cell.n for cell in noise.cells] == [10, 0, 5, 0]
    lines = render_severity(table, "md").splitlines()
    assert lines[0] == "| Model (seed) | Group | none (n) | Level 1 (n) | Level 3 (n) | Level 5 (n) |"
    assert lines[2].startswith("| ACT (1) | Camera | 80.00 [49.0, 94.3] (10) | 80.00 [37.6, 96.4] (5) |")
    assert lines[3].endswith("| — (0) | 100.00 [56.6, 100.0] (5) | — (0) |")
    csv_lines = render_severity(table, "csv").splitlines()
    assert csv_lines[0].startswith("policy,seed,group,none,none ci_low,none ci_high,none n,Level 1,")
    assert csv_lines[1].startswith("act,1,Camera,0.8,")
    low, high, n = csv_lines[1].split(",")[-3:]  # level 5: 0/5, Wilson upper bound z^2 / (n + z^2) = 0.434
    assert (float(low), round(float(high), 3), n) == (0.0, 0.434, "5")


def test_the_official_variants_table_is_laid_out_as_table3_with_the_papers_table3_beside() -> None:
    records = [episode("tlc_dit", 1, i, i < 3, "libero_plus_object", "camera") for i in range(4)]
    table = reproduction_table({"tlc_dit": {1: records}}, "official")
    (row,) = table.rows
    assert table.columns == ("Camera",) and table.summary_label == "Total"
    assert row.pooled.n == 4 and row.summary == pytest.approx(0.75) and row.paper["Camera"] == 48.78
    assert "| 75.00 [30.1, 95.4] | 48.78 |" in render_reproduction(table, "md")
