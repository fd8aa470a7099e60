"""Wilson intervals and the exact McNemar test against values worked out by hand or published."""

from __future__ import annotations

import time

import pytest

from tlcbench.reports.stats import mcnemar_exact, paired_change, wilson_interval


def test_wilson_interval_of_8_in_10_matches_the_published_value() -> None:
    # Wilson (1927) / Newcombe (1998) score interval for 8/10 at 95%: 0.4902 to 0.9433.
    low, high = wilson_interval(8, 10)
    assert (round(low, 4), round(high, 4)) == (0.4902, 0.9433)


@pytest.mark.parametrize(("n", "half_width_pp"), [(100, 9.6), (1000, 3.1), (10030, 0.98)])
def test_wilson_half_widths_near_55_percent_match_the_calibration_notes(n: int, half_width_pp: float) -> None:
    low, high = wilson_interval(round(0.55 * n), n)
    assert 100 * (high - low) / 2 == pytest.approx(half_width_pp, abs=0.05)


def test_wilson_interval_at_the_ends_stays_inside_0_1_and_is_not_degenerate() -> None:
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and 0.25 < high < 0.35  # 0/10: the normal interval would claim [0, 0]
    low, high = wilson_interval(10, 10)
    assert 0.65 < low < 0.75 and high == 1.0


def test_wilson_interval_rejects_no_episodes_and_impossible_counts() -> None:
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"successes must be in 0\.\.n=3"):
        wilson_interval(4, 3)


def test_mcnemar_exact_by_hand() -> None:
    # b=1, c=6: 7 discordant pairs; P(X <= 1) for X ~ Bin(7, 1/2) is (1 + 7) / 128, doubled: 16/128.
    assert mcnemar_exact(1, 6) == pytest.approx(0.125)
    assert mcnemar_exact(6, 1) == pytest.approx(0.125)  # two-sided: symmetric
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(4, 1) == pytest.approx(2 * (1 + 5) / 32)  # 0.375
    assert mcnemar_exact(3, 3) == 1.0  # capped: the doubled tail would exceed 1
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair, no evidence


def test_mcnemar_exact_is_fast_and_exact_at_benchmark_size() -> None:
    start = time.perf_counter()
    p = mcnemar_exact(4800, 5230)  # 10,030 discordant pairs, as many as LIBERO-plus has variants
    assert time.perf_counter() - start < 0.5
    assert p == pytest.approx(1.834001e-05, rel=1e-5)  # scipy.stats.binomtest(4800, 10030).pvalue


def test_paired_change_counts_discordant_pairs() -> None:
    pairs = [(True, True), (True, False), (True, False), (False, True), (False, False)]
    change = paired_change(pairs)
    assert (change.pairs, change.successes, change.reference_successes) == (5, 3, 2)
    assert (change.only_compared, change.only_reference) == (2, 1)
    assert change.change_pp == pytest.approx(20.0)
    assert change.p_value == pytest.approx(1.0)  # b=2, c=1: 2 * (1 + 3) / 8 capped at 1
    empty = paired_change([])
    assert (empty.pairs, empty.change_pp, empty.p_value) == (0, None, None)
