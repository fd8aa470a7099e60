"""Figures of success rates (matplotlib, Agg backend, written as PNG and SVG).

Figures are built on ``matplotlib.figure.Figure`` directly, not pyplot, so they hold no global state and render
without a display::

    figure = severity_figure(success_layout(records, by="level"), baseline=unperturbed_baseline(records))
    save_figure(figure, Path("out/severity"))          # out/severity.png and out/severity.svg
    figure = change_figure(change_summary(records))    # success against the measured change
    figure = success_bars_figure(success_layout(records, by="group"))

Every rate is drawn with its Wilson 95% interval (a band around a line, an error bar on a bar).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tlcbench.bench.core.record import Tally
from tlcbench.reports.change import GRADED, ChangeRow
from tlcbench.reports.layouts import UNPERTURBED, Cell, Layout, policy_identity, policy_labels

__all__ = [
    "change_figure",
    "figure_png",
    "save_figure",
    "severity_figure",
    "success_bars_figure",
    "unperturbed_baseline",
]

FORMATS = ("png", "svg")
_PANEL_COLUMNS = 4  # severity panels per figure row


def unperturbed_baseline(records: Iterable[Mapping[str, Any]]) -> dict[str, Cell]:
    """Per policy label, the pooled cell of its unperturbed episodes (level 0 of a severity plot)."""
    records = list(records)
    # Labels come from all records, so a policy is named here as in the layouts built from the same records.
    labels = policy_labels(records)
    tallies: dict[str, Tally] = {}
    for record in records:
        if (record.get("perturbation") or {}).get("group") != UNPERTURBED:
            continue
        tallies.setdefault(labels[policy_identity(record)], Tally()).add(record)
    return {policy: Cell(t.n, t.successes, t.errors) for policy, t in tallies.items()}


def _percent_band(cells: list[Cell]) -> tuple[list[float], list[float], list[float]]:
    rates, lows, highs = [], [], []
    for cell in cells:
        low, high = cell.interval() or (math.nan, math.nan)
        rates.append(100 * cell.rate if cell.rate is not None else math.nan)
        lows.append(100 * low)
        highs.append(100 * high)
    return rates, lows, highs


def severity_figure(layout: Layout, baseline: Mapping[str, Cell] | None = None) -> Figure:
    """Success against severity level, a panel per perturbation group, a line per policy with its Wilson band.

    ``layout`` is a ``by="level"`` layout; ``baseline`` (policy label -> unperturbed cell) adds level 0.
    """
    if layout.by != "level":
        raise ValueError(f"a severity figure needs a by='level' layout, got by='{layout.by}'")
    groups = list(dict.fromkeys(row.keys[0] for row in layout.rows))
    levels = [int(column.removeprefix("Level ")) for column in layout.data_columns]
    columns = min(_PANEL_COLUMNS, len(groups))
    panel_rows = math.ceil(len(groups) / columns)
    figure = Figure(figsize=(3.2 * columns, 2.8 * panel_rows + 0.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(panel_rows, columns, squeeze=False, sharey=True)
    colors = {policy: f"C{i % 10}" for i, policy in enumerate(layout.policies)}
    for ax, group in zip(axes.flat, groups, strict=False):
        for row in (r for r in layout.rows if r.keys[0] == group):
            # Levels this row never ran (a run of levels 1,3,5) are left out, so the line joins the ones it ran.
            ran = [(level, cell) for level, cell in zip(levels, row.cells, strict=False) if cell.ran]
            x, cells = [level for level, _ in ran], [cell for _, cell in ran]
            if baseline and row.policy in baseline:
                cells, x = [baseline[row.policy], *cells], [0, *x]
            rates, lows, highs = _percent_band(cells)
            color = colors[row.policy]
            ax.plot(x, rates, marker="o", color=color, label=row.policy)
            ax.fill_between(x, lows, highs, color=color, alpha=0.2, linewidth=0)
        ax.set_title(group)
        ran_levels = [level for i, level in enumerate(levels) if any(row.cells[i].ran for row in layout.rows)]
        ticks = [0, *ran_levels] if baseline else ran_levels
        ax.set_xticks(ticks, ["none" if t == 0 else str(t) for t in ticks])
        ax.set_xlabel("Severity level")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("Success (%)")
    for ax in list(axes.flat)[len(groups) :]:
        ax.set_visible(False)
    _legend(figure, axes.flat[0])
    return figure


def change_figure(rows: Sequence[ChangeRow]) -> Figure:
    """Success against the measured change of what the policy saw, a panel per group: a point per level of our
    graded perturbations (joined, labelled L1..L5) and per severity bucket of an official benchmark's variants, at
    the median change with its 25-75% range as a horizontal bar and the Wilson interval as a vertical one.

    ``rows`` are ``reports.change.change_summary`` rows (one policy's episodes, or several pooled).
    """
    groups = list(dict.fromkeys(row.group for row in rows))
    if not groups:
        raise ValueError("no episode with a measured change to plot")
    columns = min(_PANEL_COLUMNS, len(groups))
    panel_rows = math.ceil(len(groups) / columns)
    figure = Figure(figsize=(3.4 * columns, 2.9 * panel_rows + 0.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(panel_rows, columns, squeeze=False, sharey=True)
    # A series per policy and source (one policy's series are labelled by source alone).
    series = list(dict.fromkeys((row.policy, row.source) for row in rows))
    several = len({policy for policy, _ in series}) > 1
    styles = {s: (f"C{i % 10}", "o" if s[1] == GRADED else "s") for i, s in enumerate(series)}
    for ax, group in zip(axes.flat, groups, strict=False):
        for policy, source in series:
            cells = [r for r in rows if r.group == group and (r.policy, r.source) == (policy, source)]
            if not cells:
                continue
            color, marker = styles[(policy, source)]
            label = f"{policy}: {source}" if several else source
            x = [r.mae[1] for r in cells]
            rates, lows, highs = _percent_band([Cell(r.n, r.successes, 0) for r in cells])
            spread = np.array([[r.mae[1] - r.mae[0] for r in cells], [r.mae[2] - r.mae[1] for r in cells]])
            height = np.array([np.subtract(rates, lows), np.subtract(highs, rates)])
            ax.errorbar(x, rates, xerr=spread, yerr=height, fmt=marker, color=color, capsize=2, label=label)
            if source == GRADED:
                ax.plot(x, rates, color=color, linewidth=0.8, alpha=0.6)
            for r, xi, yi in zip(cells, x, rates, strict=True):
                ax.annotate(f"L{r.level}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7, color=color)
        ax.set_title(group.capitalize())
        ax.set_xlabel("Pixel change of the first frame (MAE)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("Success (%)")
    for ax in list(axes.flat)[len(groups) :]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    for ax in axes.flat[1 : len(groups)]:  # a source absent from the first panel still gets its legend entry
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    if handles:
        figure.legend(handles, labels, loc="outside lower center", ncols=min(4, len(labels)), frameon=False)
    return figure


def success_bars_figure(layout: Layout) -> Figure:
    """Grouped bars, a group of bars per column (perturbation group or suite), a bar per policy, Wilson error bars.

    ``layout`` is a ``by="group"`` or ``by="suite"`` layout; columns without any episode are left out.
    """
    if layout.by not in ("group", "suite"):
        raise ValueError(f"a bar figure needs a by='group' or by='suite' layout, got by='{layout.by}'")
    shown = [i for i, _ in enumerate(layout.columns) if any(row.cells[i].n for row in layout.rows)]
    figure = Figure(figsize=(max(5.0, 1.1 * len(shown) + 2), 3.6), layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.subplots()
    width = 0.8 / max(1, len(layout.rows))
    for bar_index, row in enumerate(layout.rows):
        rates, lows, highs = _percent_band([row.cells[i] for i in shown])
        x = [i + (bar_index - (len(layout.rows) - 1) / 2) * width for i in range(len(shown))]
        errors = np.array([np.subtract(rates, lows), np.subtract(highs, rates)])  # asymmetric: below, above
        ax.bar(x, rates, width, yerr=errors, capsize=2, label=row.policy, color=f"C{bar_index % 10}")
    ax.set_xticks(range(len(shown)), [layout.columns[i] for i in shown], rotation=20, ha="right")
    if layout.pooled and shown and shown[-1] == len(layout.columns) - 1:
        ax.axvline(len(shown) - 1.5, color="0.6", linewidth=0.8, linestyle="--")  # sets the pooled total apart
    ax.set_ylabel("Success (%)")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(f"Success per {'perturbation group' if layout.by == 'group' else 'suite'}")
    _legend(figure, ax)
    return figure


def _legend(figure: Figure, ax: Any) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        figure.legend(handles, labels, loc="outside lower center", ncols=min(4, len(labels)), frameon=False)


def save_figure(figure: Figure, stem: Path) -> list[Path]:
    """Write the figure as ``<stem>.png`` and ``<stem>.svg``; returns the two paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_name(f"{stem.name}.{fmt}") for fmt in FORMATS]
    # The same figure gives the same bytes: no date in the SVG, and its element ids salted by a constant.
    with matplotlib.rc_context({"svg.hashsalt": "tlcbench"}):
        for path in paths:
            figure.savefig(path, dpi=150, metadata={"Date": None} if path.suffix == ".svg" else None)
    return paths


def figure_png(figure: Figure) -> bytes:
    """The figure as PNG bytes (for embedding in a page)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    return buffer.getvalue()
