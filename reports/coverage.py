"""How much of an official benchmark a set of records covers ("7,045 of 10,030 variants").

Records of official variants carry `official` {`benchmark`, `variant`, `suite_variants`, ...}; a table of them
says over which variants its Total is pooled, since a run without LIBERO-plus's assets zip covers only part (a
LIBERO-PRO record's variant is one of its protocol's episodes: a task and an init state)::

    coverage_line(records)   # "coverage: 1,791 of 2,591 LIBERO-plus variants (libero_plus_goal 1,791 of 2,591)"
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["coverage_line"]

# benchmark -> (its name, what its variants are)
BENCHMARK_NAMES = {"libero_plus": ("LIBERO-plus", "variants"), "libero_pro": ("LIBERO-PRO", "protocol episodes")}


def coverage_line(records: Iterable[Mapping[str, Any]]) -> str | None:
    """One line per benchmark of official variants in the records; None when none is official."""
    seen: dict[str, dict[str, set[str]]] = {}
    totals: dict[str, dict[str, int]] = {}
    for record in records:
        official = record.get("official")
        if not official:
            continue
        benchmark = str(official.get("benchmark"))
        suite = str(record.get("suite"))
        seen.setdefault(benchmark, {}).setdefault(suite, set()).add(str(official.get("variant")))
        totals.setdefault(benchmark, {})[suite] = int(official.get("suite_variants", 0))
    if not seen:
        return None
    lines = []
    for benchmark, suites in seen.items():
        covered = sum(len(v) for v in suites.values())
        total = sum(totals[benchmark].values())
        parts = ", ".join(f"{s} {len(v):,} of {totals[benchmark][s]:,}" for s, v in sorted(suites.items()))
        name, unit = BENCHMARK_NAMES.get(benchmark, (benchmark, "variants"))
        lines.append(f"coverage: {covered:,} of {total:,} {name} {unit} ({parts})")
    return "\n".join(lines)
