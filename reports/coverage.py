"""How much of an official benchmark a set of records covers ("7,045 of 10,030 variants").

Records of official variants carry `official` {`benchmark`, `variant`, `suite_variants`, ...}; a table of them
says over which variants its Total is pooled, since a run without LIBERO-plus's assets zip covers only part::

    coverage_line(records)   # "coverage: 1,791 of 2,591 LIBERO-plus variants (libero_plus_goal 1,791 of 2,591)"
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["coverage_line"]

BENCHMARK_NAMES = {"libero_plus": "LIBERO-plus"}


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
        name = BENCHMARK_NAMES.get(benchmark, benchmark)
        lines.append(f"coverage: {covered:,} of {total:,} {name} variants ({parts})")
    return "\n".join(lines)
