"""Figures: the expected panels, lines, bands and bars, with the numbers of the hand-made records."""

from __future__ import annotations

from pathlib import Path

import pytest
from matplotlib.collections import PolyCollection
from matplotlib.container import BarContainer

from tests.support.records import BASELINE, OURS, SUITE_RECORDS, group_records
from tests.support.records import seed_episode as episode
from tlcbench.reports.layouts import success_layout
from tlcbench.reports.plots import (
    figure_png,
    save_figure,
    severity_figure,
    success_bars_figure,
    unperturbed_baseline,
)


def test_severity_figure_has_a_panel_per_group_and_a_line_with_a_band_per_policy() -> None:
    records = group_records()
    figure = severity_figure(success_layout(records, by="level"), baseline=unperturbed_baseline(records))
    panels = [ax for ax in figure.axes if ax.get_visible()]
    assert [ax.get_title() for ax in panels] == ["Camera", "Camera+Light"]
    camera = panels[0]
    lines = {line.get_label(): line for line in camera.get_lines()}
    assert set(lines) == {BASELINE, OURS}
    # Level 0 is the unperturbed episode u1 (both succeeded); levels 1..5 as in test_layouts.
    assert list(lines[BASELINE].get_xdata()) == [0, 1, 2, 3, 4, 5]
    assert list(lines[BASELINE].get_ydata()[:5]) == [100, 100, 0, 0, 50]
    assert str(lines[BASELINE].get_ydata()[5]) == "nan"  # level 5: only an error episode, no point
    assert list(lines[OURS].get_ydata()) == [100, 100, 100, 100, 0, 100]
    bands = [c for c in camera.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2  # one Wilson band per policy
    assert camera.get_xlabel() == "Severity level" and camera.get_ylabel() == "Success (%)"
    assert [t.get_text() for t in camera.get_xticklabels()] == ["none", "1", "2", "3", "4", "5"]
    assert camera.get_ylim() == (0, 100)
    assert [t.get_text() for t in figure.legends[0].get_texts()] == [BASELINE, OURS]


def test_group_bars_have_a_bar_per_policy_and_group_with_interval_bars() -> None:
    figure = success_bars_figure(success_layout(group_records(), by="group"))
    (ax,) = figure.axes
    # Only the columns with episodes: Camera, Camera+Light and the pooled total.
    assert [t.get_text() for t in ax.get_xticklabels()] == ["Camera", "Camera+Light", "Total (pooled)"]
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert [b.get_label() for b in bars] == [BASELINE, OURS]
    heights = [[round(patch.get_height(), 2) for patch in bar.patches] for bar in bars]
    assert heights == [[37.5, 50.0, 40.0], [80.0, 100.0, 83.33]]
    assert all(bar.errorbar is not None for bar in bars)


def test_suite_bars_and_the_figure_files(tmp_path: Path) -> None:
    figure = success_bars_figure(success_layout(SUITE_RECORDS, by="suite"))
    paths = save_figure(figure, tmp_path / "figs" / "suites")
    assert [p.name for p in paths] == ["suites.png", "suites.svg"]
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<svg" in paths[1].read_text()[:500]
    assert figure_png(figure)[:4] == b"\x89PNG"


def test_figures_refuse_the_wrong_layout() -> None:
    with pytest.raises(ValueError, match="by='level'"):
        severity_figure(success_layout(SUITE_RECORDS, by="suite"))
    with pytest.raises(ValueError, match="by='group' or by='suite'"):
        success_bars_figure(success_layout(SUITE_RECORDS, by="task"))


def test_severity_lines_join_the_levels_that_ran() -> None:
    # A run of levels 1, 3, 5: no gaps at levels 2 and 4, and no ticks for them.
    records = [episode("act", 1, i, i < 4, "libero_object") for i in range(5)] + [
        episode("act", 1, 10 * level + i, i < hits, "libero_object", "camera", level)
        for level, hits in ((1, 4), (3, 2), (5, 1))
        for i in range(5)
    ]
    figure = severity_figure(success_layout(records, by="level"), baseline=unperturbed_baseline(records))
    (line,) = figure.axes[0].get_lines()
    assert list(line.get_xdata()) == [0, 1, 3, 5]
    assert list(line.get_ydata()) == [80, 80, 40, 20]
    assert [t.get_text() for t in figure.axes[0].get_xticklabels()] == ["none", "1", "3", "5"]


def test_the_same_figure_is_written_to_the_same_bytes(tmp_path: Path) -> None:
    records = group_records()
    for folder in ("a", "b"):
        figure = severity_figure(success_layout(records, by="level"), baseline=unperturbed_baseline(records))
        save_figure(figure, tmp_path / folder / "severity")
    for fmt in ("png", "svg"):
        assert (tmp_path / "a" / f"severity.{fmt}").read_bytes() == (tmp_path / "b" / f"severity.{fmt}").read_bytes()
