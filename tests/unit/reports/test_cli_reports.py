"""`tlcbench table`, `plot` and `report` as a user calls them: numbers, warnings, one-line errors, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.records import BASELINE, OURS, episode, error_line, group_records, tlcbench, write_runs


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    return write_runs(tmp_path / "runs", group_records())


def test_table_by_group_with_intervals_and_the_paired_test(runs: list[Path]) -> None:
    result = tlcbench("table", *runs, "--by", "group", "--ci", "--vs", BASELINE)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert (
        lines[0].startswith("| Policy | Camera | Robot |") and "| Camera+Light | Total (pooled) | Errors |" in lines[0]
    )
    assert lines[3].startswith(f"| {OURS} | **80.00** [49.02, 94.33] (n=10) |")
    assert lines[4].startswith(f"| Δ vs {BASELINE} | +37.50 pp, p=0.375 (8 pairs) |")


def test_table_by_task_as_csv_keeps_the_earlier_columns(runs: list[Path]) -> None:
    result = tlcbench("table", runs[1], "--by", "task", "--format", "csv")
    assert result.exit_code == 0, result.output
    header, row = result.stdout.splitlines()
    assert header == "Policy,Suite,Task,Task name,Success (%),Success n,Errors"
    assert row == f"{OURS},libero_object,0,task_0,84.62,13,0"  # u1, v1..v8, v11, v12, v20, v21: 11 of 13


def test_a_corrupt_line_is_reported_with_file_and_line_and_skipped(runs: list[Path]) -> None:
    episodes = runs[0] / "episodes.jsonl"
    lines = episodes.read_text().splitlines()
    episodes.write_text("\n".join([lines[0], '{"key": "torn', *lines[1:]]) + "\n")
    result = tlcbench("table", *runs, "--by", "group", "--format", "csv")
    assert result.exit_code == 0
    assert f"warning: skipped corrupt record at {episodes}:2" in result.stderr
    assert result.stdout.splitlines()[1].startswith(f"{BASELINE},37.50,8,")  # every good line still counted


def test_the_same_run_twice_is_counted_once(runs: list[Path]) -> None:
    result = tlcbench("table", runs[1], runs[1], "--by", "group", "--format", "csv")
    assert "episode(s) appear in several runs" in result.stderr
    assert result.stdout.splitlines()[1].startswith(f"{OURS},80.00,10,")


def test_mean_and_filters(runs: list[Path]) -> None:
    result = tlcbench("table", *runs, "--by", "suite", "--group", "none", "--mean")
    assert result.exit_code == 0, result.output
    # Only u1, which both policies solved: a tie, so both rows are bold.
    assert f"| {OURS} | **100.00** (n=1) | - | - | - | **100.00** (n=1) | **100.00** | 0 |" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--by", "group", "--vs", "smolvla"], "error: unknown --vs policy 'smolvla'; valid: multitask_dit, tlc_dit"),
        (["--suite", "libero_10"], "error: no episodes of suite 'libero_10' in these runs; valid: libero_object"),
        (["--group", "light"], "valid: camera, camera+light, none"),
        (["--by", "level", "--group", "none"], "no perturbed episode"),
        (["--by", "task", "--mean"], "valid with --by suite, group or level"),
    ],
)
def test_bad_choices_are_one_error_line_naming_the_valid_ones(runs: list[Path], args: list[str], message: str) -> None:
    assert message in error_line(tlcbench("table", *runs, *args))


def test_runs_of_different_suites_where_one_is_needed(tmp_path: Path) -> None:
    records = [
        episode(BASELINE, "a", True, group="camera", level=1),
        episode(OURS, "b", True, group="camera", level=1, suite="libero_goal"),
    ]
    runs = write_runs(tmp_path, records)
    line = error_line(tlcbench("table", *runs, "--by", "group"))
    assert "ran different suites" in line and "choices: libero_goal, libero_object" in line
    result = tlcbench("table", *runs, "--by", "group", "--suite", "libero_goal")
    assert result.exit_code == 0 and f"| {OURS} | **100.00**" not in result.stdout  # one policy left: no bold


def test_missing_and_empty_runs(tmp_path: Path) -> None:
    assert "no run folder" in error_line(tlcbench("table", tmp_path / "nothing"))
    assert "holds no episodes.jsonl" in error_line(tlcbench("table", tmp_path))
    (tmp_path / "episodes.jsonl").write_text("")
    assert "no episode records in" in error_line(tlcbench("table", tmp_path))


def test_report_and_plot_write_their_files(runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "site" / "report.html"
    result = tlcbench("report", *runs, "--out", out, "--vs", BASELINE)
    assert result.exit_code == 0, result.output
    page = out.read_text()
    assert page.startswith("<!DOCTYPE html>") and "Success by perturbation group" in page
    figures = tlcbench("plot", *runs, "--out", tmp_path / "figures")
    assert figures.exit_code == 0, figures.output
    written = sorted(p.name for p in (tmp_path / "figures").iterdir())
    assert written == [f"{stem}.{ext}" for stem in ("groups", "severity", "suites") for ext in ("png", "svg")]


def test_report_on_bad_input_writes_nothing(runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "site" / "report.html"
    assert "unknown --vs policy" in error_line(tlcbench("report", *runs, "--out", out, "--vs", "nope"))
    assert "no run folder" in error_line(tlcbench("report", tmp_path / "nothing", "--out", out))
    assert "is a folder" in error_line(tlcbench("report", *runs, "--out", tmp_path))
    assert not (tmp_path / "site").exists()


def test_vs_without_common_variants_warns_instead_of_inventing_a_change(tmp_path: Path) -> None:
    runs = write_runs(tmp_path, [episode(BASELINE, "a", True), episode(OURS, "b", False)])
    result = tlcbench("table", *runs, "--vs", BASELINE)
    assert result.exit_code == 0
    assert f"warning: {OURS} shares no episode variant with {BASELINE}" in result.stderr
    assert f"| Δ vs {BASELINE} | - | - | - | - | - |  |" in result.stdout
