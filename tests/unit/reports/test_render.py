"""Rendering layouts: markdown and CSV with the hand-computed numbers, LaTeX that is a well-formed tabular."""

from __future__ import annotations

import csv
import io
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.support.records import BASELINE, SUITE_RECORDS, group_records
from tlcbench.reports.layouts import success_layout
from tlcbench.reports.render import render_layout


def test_markdown_by_suite_shows_percent_n_errors_and_the_pooled_total() -> None:
    text = render_layout(success_layout(SUITE_RECORDS, by="suite", with_mean=True), "md")
    assert text.splitlines() == [
        "| Policy | Object | Spatial | Goal | Long-10 | Total (pooled) | Mean (columns) | Errors |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        "| tlc_dit | 75.00 (n=4, 1 error) | - | 0.00 (n=1) | - | 60.00 (n=5, 1 error) | 37.50 | 1 |",
    ]


def test_markdown_by_group_marks_the_best_and_adds_the_paired_change_row() -> None:
    lines = render_layout(success_layout(group_records(), by="group", reference=BASELINE), "md", ci=True).splitlines()
    base, ours, change = lines[2:]
    assert base.startswith("| multitask_dit | 37.50 [13.68, 69.43] (n=8, 1 error) | - |")
    assert ours.startswith("| tlc_dit | **80.00** [49.02, 94.33] (n=10) | - |")
    assert ours.endswith("| **83.33** [55.20, 95.30] (n=12) | 0 |")
    assert change.startswith("| Δ vs multitask_dit | +37.50 pp, p=0.375 (8 pairs) | - |")
    assert "+40.00 pp, p=0.219 (10 pairs)" in change
    assert len({len(re.split(r"(?<!\\)\|", line)) for line in lines}) == 1  # the same number of cells per line


def test_csv_gives_every_number_its_own_column() -> None:
    text = render_layout(success_layout(group_records(), by="group", reference=BASELINE), "csv", ci=True)
    rows = list(csv.DictReader(io.StringIO(text)))
    ours = rows[1]
    assert ours["Policy"] == "tlc_dit"
    assert (ours["Camera (%)"], ours["Camera n"]) == ("80.00", "10")
    assert (ours["Camera CI low (%)"], ours["Camera CI high (%)"]) == ("49.02", "94.33")
    assert ours["Camera change vs multitask_dit (pp)"] == "37.50"
    assert (ours["Camera pairs"], ours["Camera McNemar p"]) == ("8", "0.375")
    assert (ours["Robot (%)"], ours["Robot n"]) == ("", "0")  # empty, not a dash: pandas reads it as missing
    assert rows[0]["Camera change vs multitask_dit (pp)"] == ""  # the reference itself
    assert (rows[0]["Errors"], ours["Errors"]) == ("1", "0")


def test_csv_by_task_keeps_the_columns_of_the_earlier_table() -> None:
    text = render_layout(success_layout(SUITE_RECORDS, by="task"), "csv")
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == ["Policy", "Suite", "Task", "Task name", "Success (%)", "Success n", "Errors"]
    assert rows[1] == ["tlc_dit", "libero_goal", "0", "task_0", "0.00", "1", "0"]
    assert rows[2] == ["tlc_dit", "libero_object", "0", "task_0", "75.00", "4", "1"]


# -- LaTeX: a tabular that compiles --


def latex_cells(line: str) -> list[str]:
    """The cells of a tabular row: split on & that is not escaped (\\&)."""
    return re.split(r"(?<!\\)&", line.removesuffix(r"\\").strip())


def check_tabular(text: str) -> None:
    lines = text.strip().splitlines()
    spec = re.fullmatch(r"\\begin\{tabular\}\{([lcr]+)\}", lines[0])
    assert spec, lines[0]
    assert lines[-1] == r"\end{tabular}"
    assert text.count(r"\begin{") == text.count(r"\end{") == 1
    assert [line for line in lines if line.startswith("\\") and "rule" in line] == [
        r"\toprule",
        r"\midrule",
        r"\bottomrule",
    ]
    rows = [line for line in lines[1:-1] if not line.endswith("rule")]
    assert rows and all(line.endswith(r"\\") for line in rows)
    assert {len(latex_cells(line)) for line in rows} == {len(spec.group(1))}
    for line in rows:  # braces balance in every cell
        for cell in latex_cells(line):
            unescaped = re.sub(r"\\[{}]", "", cell)
            assert unescaped.count("{") == unescaped.count("}"), cell
            assert cell.count("$") % 2 == 0, cell


@pytest.mark.parametrize("by", ["suite", "group", "level", "task"])
def test_latex_is_a_balanced_tabular_with_one_cell_per_column(by: str) -> None:
    records = group_records()
    layout = success_layout(records, by=by, reference=BASELINE, with_mean=by != "task")
    check_tabular(render_layout(layout, "latex", ci=True))


def test_latex_escapes_text_and_marks_the_best_in_bold() -> None:
    text = render_layout(success_layout(group_records(), by="group", reference=BASELINE), "latex")
    assert r"Policy & Camera & Robot" in text
    assert r"tlc\_dit & \textbf{80.00} {\scriptsize ($n$=10)}" in text
    assert r"\quad $\Delta$ vs multitask\_dit & +37.50 pp, $p$=0.375 {\scriptsize (8 pairs)}" in text


def test_latex_compiles_when_pdflatex_is_installed(tmp_path: Path) -> None:
    table = render_layout(success_layout(group_records(), by="level", reference=BASELINE), "latex", ci=True)
    check_tabular(table)  # the structure is checked everywhere; TeX is not a dependency of the project
    if shutil.which("pdflatex") is None:
        return
    document = tmp_path / "table.tex"
    document.write_text(
        "\\documentclass{article}\n\\usepackage{booktabs}\n\\usepackage[T1]{fontenc}\n\\usepackage[utf8]{inputenc}\n"
        f"\\begin{{document}}\n\\tiny\n{table}\\end{{document}}\n"
    )
    done = subprocess.run(
        ["pdflatex", "-interaction=nonstopmode", "-halt-on-error", document.name],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout[-2000:]


def test_html_table_escapes_text_and_bolds_the_best() -> None:
    records = group_records()
    for record in records:
        record["policy"]["name"] = record["policy"]["name"].replace("tlc_dit", "tlc<dit>")
    text = render_layout(success_layout(records, by="group"), "html")
    assert "tlc&lt;dit&gt;" in text and "<dit>" not in text
    assert '<td><strong>80.00</strong> <span class="detail">(n=10)</span></td>' in text
