"""Reading the documented record format: corrupt and torn lines are reported by line number and skipped."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tlcbench.reports.records import CorruptLine, load_records


def write_run(folder: Path, lines: list[str], trailing_newline: bool = True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    text = "\n".join(lines) + ("\n" if trailing_newline else "")
    (folder / "episodes.jsonl").write_text(text)
    return folder


def line(key: str) -> str:
    return json.dumps({"key": key, "status": "ok", "success": True})


def test_corrupt_line_is_reported_with_its_line_number_and_skipped(tmp_path: Path) -> None:
    run = write_run(tmp_path / "run", [line("a"), "{broken", line("b")])
    records, corrupt = load_records([run])
    assert [r["key"] for r in records] == ["a", "b"]
    assert corrupt == [CorruptLine(path=run / "episodes.jsonl", line_no=2, text="{broken")]


def test_torn_last_line_is_corrupt_but_a_whole_one_without_newline_is_kept(tmp_path: Path) -> None:
    torn = write_run(tmp_path / "torn", [line("a"), '{"key":"b","sta'], trailing_newline=False)
    records, corrupt = load_records([torn])
    assert [r["key"] for r in records] == ["a"]
    assert [(c.line_no, c.text) for c in corrupt] == [(2, '{"key":"b","sta')]

    whole = write_run(tmp_path / "whole", [line("a"), line("b")], trailing_newline=False)
    records, corrupt = load_records([whole / "episodes.jsonl"])  # the file itself is accepted too
    assert [r["key"] for r in records] == ["a", "b"]
    assert corrupt == []


def test_several_runs_are_read_in_order(tmp_path: Path) -> None:
    first = write_run(tmp_path / "one", [line("a")])
    second = write_run(tmp_path / "two", [line("b"), line("c")])
    records, _ = load_records([first, second])
    assert [r["key"] for r in records] == ["a", "b", "c"]


def test_missing_run_or_missing_records_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no run folder"):
        load_records([tmp_path / "nope"])
    with pytest.raises(FileNotFoundError, match=r"holds no episodes\.jsonl"):
        load_records([tmp_path])


def test_run_without_records_is_an_error(tmp_path: Path) -> None:
    empty = write_run(tmp_path / "empty", [], trailing_newline=False)
    with pytest.raises(ValueError, match="no episode records in"):
        load_records([empty])
