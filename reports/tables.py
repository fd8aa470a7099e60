"""The long success table (a row per policy and suite, or per task), as the run command prints it.

The paper's wide layouts (by suite, group, level; with intervals and paired tests) are ``reports.layouts`` and
``reports.render``; this module is the plain per-run summary.

An episode with status "error" (the harness failed, not the policy) is counted apart and never as a failure,
so an infrastructure problem cannot pass for a robustness result::

    records, _ = load_records([Path("runs/demo")])
    rows = success_table(records, by="suite")
    print(render_table(rows, "md"))
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from tlcbench.bench.core.record import Tally
from tlcbench.reports.render import latex_escape

if TYPE_CHECKING:  # rich is only needed by the CLI's console output
    from rich.table import Table

__all__ = ["POOLED_SUITE", "Row", "SuccessRow", "render_rich", "render_table", "success_table"]

# The suite label of the row that pools every episode of a policy across suites.
POOLED_SUITE = "all"


@dataclass(frozen=True)
class SuccessRow:
    """One line of a success table."""

    policy: str  # record["policy"]["name"]
    suite: str  # a suite name, or POOLED_SUITE for the pooled row
    task_id: int | None  # None in a per-suite table
    task_name: str | None  # None in a per-suite table
    n: int  # episodes with status "ok": the denominator
    successes: int  # of those n, how many succeeded
    errors: int  # episodes that did not run to an outcome; not in n
    success_rate: float | None  # successes / n in [0, 1]; None when n == 0


Row = SuccessRow  # the short name other modules use


@dataclass
class _Tally(Tally):
    task_name: str | None = None  # the name a per-task row shows


def _row(policy: str, suite: str, task_id: int | None, tally: _Tally) -> SuccessRow:
    return SuccessRow(
        policy=policy,
        suite=suite,
        task_id=task_id,
        task_name=tally.task_name if task_id is not None else None,
        n=tally.n,
        successes=tally.successes,
        errors=tally.errors,
        success_rate=tally.rate,
    )


def success_table(records: Iterable[Mapping[str, Any]], by: Literal["suite", "task"]) -> list[SuccessRow]:
    """Success rate per (policy, suite) or per (policy, suite, task), sorted by policy, suite, task id.

    In a per-suite table a policy seen in several suites also gets a final pooled row (suite ``"all"``) over
    all its episodes: with unequal episode counts that is not the mean of its suite rows.
    """
    if by not in ("suite", "task"):
        raise ValueError(f"by must be 'suite' or 'task', got {by!r}")
    groups: dict[tuple[str, str, int | None], _Tally] = {}
    pooled: dict[str, _Tally] = {}
    for record in records:
        policy = str(record["policy"]["name"])
        task_id = int(record["task_id"]) if by == "task" else None
        tally = groups.setdefault((policy, str(record["suite"]), task_id), _Tally())
        if tally.task_name is None and by == "task":
            tally.task_name = record.get("task_name")
        tally.add(record)
        pooled.setdefault(policy, _Tally()).add(record)

    rows: list[SuccessRow] = []
    suites_of: dict[str, int] = {}
    for policy, suite, task_id in sorted(groups, key=lambda k: (k[0], k[1], -1 if k[2] is None else k[2])):
        rows.append(_row(policy, suite, task_id, groups[policy, suite, task_id]))
        suites_of[policy] = suites_of.get(policy, 0) + 1
    if by == "suite":
        # Insert each pooled row right after its policy's suite rows, so a policy reads as one block.
        with_pooled: list[SuccessRow] = []
        for i, row in enumerate(rows):
            with_pooled.append(row)
            last_of_policy = i + 1 == len(rows) or rows[i + 1].policy != row.policy
            if last_of_policy and suites_of[row.policy] > 1:
                with_pooled.append(_row(row.policy, POOLED_SUITE, None, pooled[row.policy]))
        rows = with_pooled
    return rows


# -- Rendering --


def _has_tasks(rows: Sequence[SuccessRow]) -> bool:
    return any(row.task_id is not None for row in rows)


def _header(rows: Sequence[SuccessRow]) -> list[str]:
    task_columns = ["Task", "Task name"] if _has_tasks(rows) else []
    return ["Policy", "Suite", *task_columns, "Success (%)", "n", "Errors"]


def _percent(rate: float | None, missing: str) -> str:
    return missing if rate is None else f"{100 * rate:.2f}"


def _cells(row: SuccessRow, with_tasks: bool, missing: str) -> list[str]:
    task_cells = [
        "" if row.task_id is None else str(row.task_id),
        row.task_name or "",
    ]
    return [
        row.policy,
        row.suite,
        *(task_cells if with_tasks else []),
        _percent(row.success_rate, missing),
        str(row.n),
        str(row.errors),
    ]


def render_table(rows: Sequence[SuccessRow], fmt: Literal["md", "latex", "csv"]) -> str:
    """The rows as a GitHub markdown table, a LaTeX ``tabular`` or CSV; success in percent, two decimals."""
    header = _header(rows)
    with_tasks = _has_tasks(rows)
    # Text columns left-aligned, numbers right-aligned.
    numeric = [name in ("Task", "Success (%)", "n", "Errors") for name in header]
    if fmt == "md":
        body = [_cells(row, with_tasks, "-") for row in rows]
        lines = [
            "| " + " | ".join(header) + " |",
            "|" + "|".join("---:" if num else "---" for num in numeric) + "|",
            *("| " + " | ".join(cell.replace("|", r"\|") for cell in cells) + " |" for cells in body),
        ]
        return "\n".join(lines) + "\n"
    if fmt == "latex":
        spec = "".join("r" if num else "l" for num in numeric)
        lines = [
            rf"\begin{{tabular}}{{{spec}}}",
            r"\hline",
            " & ".join(latex_escape(name) for name in header) + r" \\",
            r"\hline",
            *(" & ".join(latex_escape(c) for c in _cells(row, with_tasks, "--")) + r" \\" for row in rows),
            r"\hline",
            r"\end{tabular}",
        ]
        return "\n".join(lines) + "\n"
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(header)
        # An empty cell, not a dash, for "no episodes": spreadsheets and pandas read it as missing.
        writer.writerows(_cells(row, with_tasks, "") for row in rows)
        return buffer.getvalue()
    raise ValueError(f"fmt must be 'md', 'latex' or 'csv', got {fmt!r}")


def render_rich(rows: Sequence[SuccessRow]) -> Table:
    """The rows as a rich table for the console."""
    from rich.table import Table

    header = _header(rows)
    with_tasks = _has_tasks(rows)
    table = Table()
    for name in header:
        table.add_column(name, justify="right" if name in ("Task", "Success (%)", "n", "Errors") else "left")
    for row in rows:
        # The pooled row closes a policy's block; a rule makes that visible.
        table.add_row(*_cells(row, with_tasks, "-"), end_section=row.suite == POOLED_SUITE)
    return table
