"""The paper's Tables 2 and 3 over seeds: per policy the middle-tier seed, mean and std over seeds, the paper's number.

The paper trains each model with three seeds and reports the one of middle-tier performance. Here every seed is
evaluated; a policy's seeds are ranked by their Table 2 average (the mean of the suite columns, as the paper's
"Avg."), and the middle one (the lower middle for an even count; ties by seed) is the policy's reported seed in
both tables. Table 3's summary is "Total", pooled over every perturbed episode, as the paper's Total is (its
Multitask DiT row: the group columns average 54.68, the Total is 54.07). Each of our cells is the reported seed's
success in percent with its Wilson 95% interval; "over seeds" is the mean and sample standard deviation of the
summary across all seeds; the paper's published number stands in a column beside each of ours::

    table = reproduction_table({"tlc_dit": {1: records_1, 2: records_2}}, "table2")
    print(render_reproduction(table, "md"))
"""

from __future__ import annotations

import csv
import io
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from tlcbench.bench.core.record import Tally
from tlcbench.reports.layouts import GROUP_COLUMNS, POOLED, SUITE_COLUMNS, Cell, success_layout

__all__ = [
    "PAPER",
    "POLICY_LABELS",
    "ReproductionRow",
    "ReproductionTable",
    "SeverityRow",
    "SeverityTable",
    "render_reproduction",
    "render_severity",
    "reproduction_table",
    "severity_table",
]

TableName = Literal["table2", "table3", "official"]  # official: LIBERO-plus's variants beside our grid's Table 3
POLICY_LABELS = {
    "smolvla": "SmolVLA",
    "multi_task_dit": "Multitask DiT",
    "tlc_dit": "TLC-DiT",
    "tlc_dit_no_coordconv": "(b) w/o CoordConv",
    "tlc_dit_no_adapter": "(c) w/o CNN adapter",
    "tlc_dit_no_film_no_cnn": "(d) w/o FiLM & CNN",
    "tlc_dit_no_film": "(e) w/o FiLM",
    "tlc_dit_no_film_no_coord": "(f) w/o FiLM & Coord.",
    "act": "ACT",
}
SUMMARY = {"table2": "Avg.", "table3": "Total", "official": "Total"}
# The paper's published success rates in percent (Tables II and III), by column label.
_T2 = ("Object", "Spatial", "Goal", "Long-10", "Avg.")
_T3 = ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout", "Total")
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "table2": {
        policy: dict(zip(_T2, values, strict=True))
        for policy, values in {
            "smolvla": (89, 79, 88, 61, 79.25),
            "multi_task_dit": (94, 86, 91, 75, 86.50),
            "tlc_dit": (98, 94, 95, 87, 93.50),
            "tlc_dit_no_coordconv": (95, 94, 93, 86, 92.00),
            "tlc_dit_no_adapter": (95, 95, 90, 86, 91.50),
            "tlc_dit_no_film_no_cnn": (97, 93, 95, 85, 92.50),
            "tlc_dit_no_film": (96, 94, 92, 86, 92.00),
            "tlc_dit_no_film_no_coord": (97, 96, 89, 88, 92.50),
        }.items()
    },
    "table3": {
        policy: dict(zip(_T3, values, strict=True))
        for policy, values in {
            "multi_task_dit": (42.71, 34.65, 72.54, 68.13, 52.88, 46.41, 65.44, 54.07),
            "tlc_dit": (48.78, 37.35, 73.52, 68.65, 58.55, 50.97, 67.02, 57.24),
            "tlc_dit_no_coordconv": (47.15, 37.03, 72.74, 69.09, 52.88, 46.97, 66.62, 55.55),
            "tlc_dit_no_adapter": (45.28, 38.06, 71.57, 67.25, 54.83, 49.28, 66.69, 55.61),
            "tlc_dit_no_film_no_cnn": (43.03, 35.03, 74.04, 72.07, 57.90, 39.29, 65.18, 54.22),
            "tlc_dit_no_film": (44.84, 34.65, 72.54, 68.21, 51.86, 42.54, 70.95, 54.53),
            "tlc_dit_no_film_no_coord": (43.84, 35.03, 70.27, 67.08, 55.30, 45.53, 64.39, 53.80),
        }.items()
    },
}
PAPER["official"] = PAPER["table3"]  # the paper's Table 3 is LIBERO-plus's official variants


@dataclass(frozen=True)
class ReproductionRow:
    """One policy: its reported seed's cells, the summary of every seed, and the paper's numbers."""

    policy: str
    label: str
    seed: int  # the reported (middle-tier) seed
    cells: tuple[Cell, ...]  # one per ReproductionTable.columns, of the reported seed
    summary: float | None  # the reported seed's Avg. (table2) or Total (table3), in [0, 1]
    pooled: Cell  # every episode of the reported seed (Table 3's Total)
    seed_summaries: dict[int, float | None]  # every seed's summary
    paper: dict[str, float]  # column label -> the paper's percent (empty for a policy the paper lacks)

    @property
    def n(self) -> int:
        """Episodes with an outcome behind the reported seed's row."""
        return int(self.pooled.n)

    @property
    def errors(self) -> int:
        return int(self.pooled.errors)

    def over_seeds(self) -> tuple[float, float | None] | None:
        """(mean, sample std) of the seeds' summaries in [0, 1]; std None with one seed."""
        values = [v for v in self.seed_summaries.values() if v is not None]
        if not values:
            return None
        return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else None


@dataclass(frozen=True)
class ReproductionTable:
    """Table 2 (columns of suites) or Table 3 (columns of perturbation groups) of a reproduction."""

    name: TableName
    columns: tuple[str, ...]  # the data columns (suite or group labels), the summary apart
    rows: tuple[ReproductionRow, ...]

    @property
    def summary_label(self) -> str:
        return SUMMARY[self.name]


def _seed_row(records: Sequence[Mapping[str, Any]], name: TableName) -> tuple[dict[str, Cell], Cell, float | None]:
    """(column label -> cell, the pooled cell, summary) of one seed's records."""
    layout = success_layout(records, "suite" if name == "table2" else "group", with_mean=True)
    if len(layout.rows) != 1:
        raise ValueError(f"one seed's records hold {len(layout.rows)} policies; expected one")
    (row,) = layout.rows
    cells = dict(zip(layout.columns, row.cells, strict=True))
    pooled = cells.pop(POOLED)
    return cells, pooled, row.mean if name == "table2" else pooled.rate


def _middle(summaries: Mapping[int, float | None]) -> int:
    ranked = sorted(summaries, key=lambda seed: (summaries[seed] is not None, summaries[seed] or 0.0, seed))
    return ranked[(len(ranked) - 1) // 2]


def reproduction_table(
    runs: Mapping[str, Mapping[int, Sequence[Mapping[str, Any]]]],
    name: TableName,
    reported_seeds: Mapping[str, int] | None = None,
) -> ReproductionTable:
    """Table `name` from `runs` (policy -> seed -> that seed's episode records).

    `reported_seeds` fixes a policy's reported seed (Table 3 takes Table 2's); otherwise it is the middle-tier seed
    of this table's own summaries.
    """
    order = list(SUITE_COLUMNS.values() if name == "table2" else GROUP_COLUMNS.values())
    per_policy = {
        policy: {seed: _seed_row(records, name) for seed, records in sorted(seeds.items())}
        for policy, seeds in runs.items()
    }
    present = {  # the layouts list the paper's columns even without episodes: keep the ones that ran
        column
        for seeds in per_policy.values()
        for cells, _, _ in seeds.values()
        for column, cell in cells.items()
        if cell.n or cell.errors
    }
    columns = tuple([c for c in order if c in present] + sorted(present - set(order)))
    rows = []
    for policy, seeds in per_policy.items():
        summaries = {seed: summary for seed, (_, _, summary) in seeds.items()}
        seed = (reported_seeds or {}).get(policy, _middle(summaries))
        cells, pooled, summary = seeds[seed]
        rows.append(
            ReproductionRow(
                policy=policy,
                label=POLICY_LABELS.get(policy, policy),
                seed=seed,
                cells=tuple(cells.get(c, Cell(0, 0, 0)) for c in columns),
                summary=summary,
                pooled=pooled,
                seed_summaries=summaries,
                paper=PAPER[name].get(policy, {}),
            )
        )
    return ReproductionTable(name, columns, tuple(rows))


# -- Rendering --


def _ours(cell: Cell) -> str:
    bounds = cell.interval()
    if cell.rate is None or bounds is None:
        return "—"
    return f"{100 * cell.rate:.2f} [{100 * bounds[0]:.1f}, {100 * bounds[1]:.1f}]"


def _paper(row: ReproductionRow, column: str) -> str:
    value = row.paper.get(column)
    return "—" if value is None else f"{value:.2f}"


def _over_seeds(row: ReproductionRow) -> str:
    spread = row.over_seeds()
    if spread is None:
        return "—"
    mean, std = spread
    return f"{100 * mean:.2f} ± {100 * std:.2f}" if std is not None else f"{100 * mean:.2f} (one seed)"


def render_reproduction(table: ReproductionTable, fmt: Literal["md", "csv"]) -> str:
    """Markdown (a cell per number with its interval, the paper beside) or CSV (one number per column)."""
    summary = table.summary_label
    if fmt == "csv":
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        header = ["policy", "seed"]
        for column in (*table.columns, summary):
            header += [column, f"{column} ci_low", f"{column} ci_high", f"{column} paper"]
        writer.writerow([*header, "seeds", "seeds mean", "seeds std", "n", "errors"])
        for row in table.rows:
            line: list[Any] = [row.policy, row.seed]
            for cell, column in zip(row.cells, table.columns, strict=True):
                bounds = cell.interval() or (None, None)
                line += [cell.rate, *bounds, row.paper.get(column)]
            bounds = row.pooled.interval() if table.name != "table2" else None
            line += [row.summary, *(bounds or (None, None)), row.paper.get(summary)]
            spread = row.over_seeds() or (None, None)
            writer.writerow([*line, len(row.seed_summaries), *spread, row.n, row.errors])
        return out.getvalue()
    header = ["Model", "Seed (middle of)"]
    for column in table.columns:
        header += [column, f"{column} (paper)"]
    header += [summary, f"{summary} (paper)", f"{summary} over seeds", "n"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in table.rows:
        cells = [row.label, f"{row.seed} ({', '.join(map(str, row.seed_summaries))})"]
        for cell, column in zip(row.cells, table.columns, strict=True):
            cells += [_ours(cell), _paper(row, column)]
        if table.name != "table2":
            ours = _ours(row.pooled)
        else:
            ours = "—" if row.summary is None else f"{100 * row.summary:.2f}"
        errors = f" ({row.errors} errors)" if row.errors else ""
        cells += [ours, _paper(row, summary), _over_seeds(row), f"{row.n}{errors}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- Severity --


@dataclass(frozen=True)
class SeverityRow:
    """One policy and perturbation group of the reported seed: unperturbed first, then one cell per level."""

    policy: str
    label: str
    seed: int
    group: str  # the group's column label (Camera, Robot, ...)
    cells: tuple[Cell, ...]  # (unperturbed, level of SeverityTable.levels...)


@dataclass(frozen=True)
class SeverityTable:
    """Success against severity, per group: does it fall as the level rises?"""

    levels: tuple[int, ...]  # the levels that ran
    rows: tuple[SeverityRow, ...]
    name: str = "severity"


def severity_table(
    unperturbed: Mapping[str, Sequence[Mapping[str, Any]]],
    perturbed: Mapping[str, Sequence[Mapping[str, Any]]],
    seeds: Mapping[str, int],
) -> SeverityTable:
    """Per policy (name -> the reported seed's records) and group, the unperturbed success and each level's."""
    layouts = {policy: success_layout(records, "level") for policy, records in perturbed.items()}
    ran = sorted(
        {
            int(column.removeprefix("Level "))
            for layout in layouts.values()
            for row in layout.rows
            for column, cell in zip(layout.data_columns, row.cells, strict=False)
            if cell.ran
        }
    )
    rows = []
    for policy, layout in layouts.items():
        tally = Tally()
        for record in unperturbed.get(policy, ()):
            tally.add(record)
        base = Cell(tally.n, tally.successes, tally.errors)
        for row in layout.rows:
            by_level = dict(zip(layout.data_columns, row.cells, strict=False))
            cells = (base, *(by_level[f"Level {level}"] for level in ran))
            label = POLICY_LABELS.get(policy, policy)
            rows.append(SeverityRow(policy, label, seeds[policy], row.keys[0], cells))
    return SeverityTable(tuple(ran), tuple(rows))


def render_severity(table: SeverityTable, fmt: Literal["md", "csv"]) -> str:
    """Markdown (each cell: success with its Wilson interval, and n) or CSV (one number per column)."""
    columns = ["none", *(f"Level {level}" for level in table.levels)]
    if fmt == "csv":
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        header = ["policy", "seed", "group"]
        for column in columns:
            header += [column, f"{column} ci_low", f"{column} ci_high", f"{column} n"]
        writer.writerow(header)
        for row in table.rows:
            line: list[Any] = [row.policy, row.seed, row.group]
            for cell in row.cells:
                line += [cell.rate, *(cell.interval() or (None, None)), cell.n]
            writer.writerow(line)
        return out.getvalue()
    header = ["Model (seed)", "Group", *(f"{c} (n)" for c in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in table.rows:
        cells = [f"{_ours(cell)} ({cell.n})" for cell in row.cells]
        lines.append("| " + " | ".join([f"{row.label} ({row.seed})", row.group, *cells]) + " |")
    return "\n".join(lines) + "\n"
