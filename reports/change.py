"""Measured change: how much a perturbation changed what the policy saw, read from the records' `change`.

Each perturbed episode's record carries, per camera the policy reads, the mean absolute pixel difference (MAE,
0-255) and the SSIM between its first frame and the first frame of its paired unperturbed episode (see
`tlcbench.bench.engine.change`). An episode's size of change is the largest over its cameras: the MAE, or 1 - SSIM
(`measure="ssim"`). Graded levels and LIBERO-plus's official variants are then placed on one axis::

    rows = change_summary(records)                  # per group, source and level: median change and success
    print(render_change_summary(rows, "md"))
    change_bin(change_size(record))                 # the column of `tlcbench table --by change`
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Any, Literal

import numpy as np

from tlcbench.bench.core.record import CHANGE_KEY, has_outcome
from tlcbench.reports.stats import wilson_interval

__all__ = [
    "CHANGE_BINS",
    "GRADED",
    "MEASURES",
    "ChangeRow",
    "change_bin",
    "change_bins",
    "change_size",
    "change_source",
    "change_summary",
    "render_change_summary",
]

Measure = Literal["mae", "ssim"]
MEASURES: tuple[Measure, ...] = ("mae", "ssim")
# Bin edges of the MAE (0-255): small steps where official noise and layout variants sit, wide ones for views.
CHANGE_BINS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 40.0, 60.0)
GRADED = "graded"  # the source of an episode of tlcbench's own graded levels


def change_size(record: Mapping[str, Any], measure: Measure = "mae") -> float | None:
    """The episode's size of change (the largest over its cameras); None without a measured change."""
    change = record.get(CHANGE_KEY)
    if not isinstance(change, Mapping):
        return None
    cameras = [c for c in (change.get("pixels") or {}).values() if isinstance(c, Mapping)]
    if not cameras:
        return None
    if measure == "mae":
        return max(float(c["mae"]) for c in cameras)
    return max(1.0 - float(c["ssim"]) for c in cameras)


def change_bin(size: float) -> str:
    """The label of the MAE bin `size` falls in: "0-1", "1-2", ..., "60+"."""
    edges = CHANGE_BINS
    for low, high in pairwise(edges):
        if size < high:
            return f"{low:g}-{high:g}"
    return f"{edges[-1]:g}+"


def change_bins() -> list[str]:
    """Every bin label, in order."""
    return [change_bin(e) for e in CHANGE_BINS]


def change_source(record: Mapping[str, Any]) -> str:
    """ "graded" for tlcbench's own levels, else the official benchmark (e.g. "libero_plus")."""
    official = record.get("official")
    if isinstance(official, Mapping):
        return str(official.get("benchmark") or "official")
    return GRADED


@dataclass(frozen=True)
class ChangeRow:
    """One policy's episodes of one group, source and level with a measured change."""

    policy: str  # its label (reports.layouts.policy_labels)
    group: str
    source: str
    level: int
    n: int  # episodes with an outcome
    successes: int
    mae: tuple[float, float, float]  # 25th, 50th and 75th percentile of the size of change (MAE)
    ssim_distance: float  # median of 1 - SSIM

    @property
    def rate(self) -> float | None:
        return self.successes / self.n if self.n else None


def _quartiles(values: Sequence[float]) -> tuple[float, float, float]:
    q = np.percentile(np.asarray(values, dtype=float), [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


def change_summary(records: Iterable[Mapping[str, Any]]) -> list[ChangeRow]:
    """A row per (policy, group, source, level) of the perturbed episodes with an outcome and a measured change;
    groups in the paper's order, the policies of a group side by side, graded levels before the official ones."""
    from tlcbench.reports.layouts import GROUP_COLUMNS, policy_identity, policy_labels

    records = list(records)
    labels = policy_labels(records)
    cells: dict[tuple[str, str, str, int], list[tuple[float, float, bool]]] = {}
    for record in records:
        size = change_size(record)
        if size is None or not has_outcome(record):
            continue
        perturbation = record.get("perturbation") or {}
        group, level = str(perturbation.get("group")), int(perturbation.get("level") or 0)
        key = (labels[policy_identity(record)], group, change_source(record), level)
        cells.setdefault(key, []).append((size, change_size(record, "ssim") or 0.0, bool(record["success"])))
    order = {g: i for i, g in enumerate(GROUP_COLUMNS)}
    rank = {label: i for i, label in enumerate(dict.fromkeys(labels.values()))}

    def place(k: tuple[str, str, str, int]) -> tuple[Any, ...]:
        return (order.get(k[1], len(order)), k[1], rank[k[0]], k[2] != GRADED, k[2], k[3])

    rows = []
    for key in sorted(cells, key=place):
        episodes = cells[key]
        rows.append(
            ChangeRow(
                *key,
                n=len(episodes),
                successes=sum(s for _, _, s in episodes),
                mae=_quartiles([m for m, _, _ in episodes]),
                ssim_distance=float(np.median([d for _, d, _ in episodes])),
            )
        )
    return rows


def render_change_summary(rows: Sequence[ChangeRow], fmt: Literal["md", "csv"]) -> str:
    """Per policy, group, source and level: the median size of change (MAE, its quartiles; 1 - SSIM) and the
    success."""
    header = [
        "Policy",
        "Group",
        "Source",
        "Level",
        "n",
        "MAE median",
        "MAE 25-75%",
        "1-SSIM median",
        "Success (%)",
        "Wilson 95%",
    ]
    lines = []
    for r in rows:
        interval = wilson_interval(r.successes, r.n) if r.n else None
        lines.append(
            [
                r.policy,
                r.group,
                r.source,
                str(r.level),
                str(r.n),
                f"{r.mae[1]:.1f}",
                f"{r.mae[0]:.1f}-{r.mae[2]:.1f}",
                f"{r.ssim_distance:.3f}",
                f"{100 * r.rate:.1f}" if r.rate is not None else "-",
                f"[{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]" if interval else "-",
            ]
        )
    if fmt == "csv":
        return "\n".join(",".join(cells) for cells in [header, *lines]) + "\n"
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cells) + " |" for cells in lines]
    return "\n".join(out) + "\n"
