"""Official variants against their base task: per category, how often a variant changes the outcome.

Each official record names the unperturbed episode it pairs with (`official.base_variant`: the same base task,
init state, fixture placement and policy seeds, without the perturbation), which a plain run of the base suite
produces (`tlcbench run --suite libero_object --episodes 1`). Pairing them per policy gives, per category, the
variants' success, the base episodes' success on the same pairs, how many outcomes changed (and how many step
counts), and the exact McNemar p-value of the change::

    rows = base_pairs(official_records, base_records)
    print(render_base_pairs(rows))
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from tlcbench.bench.core.record import has_outcome
from tlcbench.reports.layouts import GROUP_COLUMNS
from tlcbench.reports.stats import PairedChange, paired_change

__all__ = ["BasePairRow", "base_pairs", "render_base_pairs"]

TOTAL = "Total (pooled)"


@dataclass(frozen=True)
class BasePairRow:
    """One policy and category: its variants paired with their base episodes (status "ok" on both sides)."""

    policy: str
    category: str  # a category label, or TOTAL
    change: PairedChange  # variant (compared) against base (reference)
    same_steps: int  # pairs whose episodes also took the same number of steps
    unpaired: int  # variants whose base episode is not in the base records (or has no outcome)


def base_pairs(official: Iterable[Mapping[str, Any]], base: Iterable[Mapping[str, Any]]) -> list[BasePairRow]:
    """Rows per (policy, category) in the paper's column order, then a pooled row per policy."""
    outcome = {
        (str(r["policy"]["name"]), str(r["variant"])): (bool(r["success"]), int(r["steps"]))
        for r in base
        if has_outcome(r)
    }
    cells: dict[tuple[str, str], list[tuple[tuple[bool, int], tuple[bool, int]]]] = {}
    unpaired: dict[tuple[str, str], int] = {}
    for record in official:
        info = record.get("official")
        if not info or not has_outcome(record):
            continue
        policy, category = str(record["policy"]["name"]), str(info["category"])
        theirs = outcome.get((policy, str(info.get("base_variant"))))
        for key in ((policy, category), (policy, TOTAL)):
            if theirs is None:
                unpaired[key] = unpaired.get(key, 0) + 1
            else:
                cells.setdefault(key, []).append(((bool(record["success"]), int(record["steps"])), theirs))
    order = {c: i for i, c in enumerate([*GROUP_COLUMNS, TOTAL])}
    keys = sorted(set(cells) | set(unpaired), key=lambda k: (k[0], order.get(k[1], len(order) - 1), k[1]))
    rows = []
    for key in keys:
        pairs = cells.get(key, [])
        change = paired_change((ours[0], theirs[0]) for ours, theirs in pairs)
        rows.append(BasePairRow(key[0], key[1], change, sum(a == b for a, b in pairs), unpaired.get(key, 0)))
    return rows


def _percent(successes: int, n: int) -> str:
    return f"{100 * successes / n:.2f}" if n else "-"


def render_base_pairs(rows: Sequence[BasePairRow]) -> str:
    """A markdown table: variant and base success on the pairs, changed outcomes, equal step counts, p."""
    lines = [
        "| Policy | Category | Pairs | Variant (%) | Base (%) | Outcome changed | Same steps | McNemar p | Unpaired |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        c = row.change
        p = "-" if c.p_value is None else f"{c.p_value:.3g}"
        label = GROUP_COLUMNS.get(row.category, row.category)
        lines.append(
            f"| {row.policy} | {label} | {c.pairs} | {_percent(c.successes, c.pairs)} | "
            f"{_percent(c.reference_successes, c.pairs)} | {c.only_compared + c.only_reference} | {row.same_steps} | "
            f"{p} | {row.unpaired} |"
        )
    return "\n".join(lines) + "\n"
