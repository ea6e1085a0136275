"""The paired statistics of `mta-compare` against hand computations, scipy's own tests and a Monte Carlo."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import stats

from mta_plugin.cli._paired import (
    effect_dz,
    min_detectable_dz,
    paired_stats,
    paired_t_power,
    sign_flip_floor,
    sign_flip_p,
    t_interval,
)


def _enumerated_p(diffs):
    """The sign-flip p by brute force over itertools.product, with exact fractions of integer data."""
    observed = abs(sum(diffs))
    hits = sum(abs(sum(s * d for s, d in zip(signs, diffs))) >= observed
               for signs in itertools.product((1, -1), repeat=len(diffs)))
    return hits / 2 ** len(diffs)


def test_sign_flip_p_of_hand_counted_small_cases():
    # n = 3, d = (1, 2, 3): sums of the 8 patterns are ±6, ±4, ±2, ±0 -> only (+++) and (---) reach |6|
    assert sign_flip_p([1.0, 2.0, 3.0]) == (0.25, True)
    # d = (1, -1, 3), observed |sum| 3: the 8 patterns' |sum| are 5,1,3,3,3,3,1,5 -> 6 of 8 reach 3
    assert sign_flip_p([1.0, -1.0, 3.0]) == (0.75, True)
    # n = 6, every pair positive and distinct: the floor 2/64
    assert sign_flip_p([0.1, 0.2, 0.15, 0.3, 0.05, 0.12]) == (2 / 64, True)
    # n = 6, one small negative pair: (+ + + + + −)-like patterns with |sum| >= observed:
    # observed 0.1+0.2+0.15+0.3+0.12-0.05 = 0.82; only flipping the 0.05 pair keeps |sum| >= 0.82 -> 4 of 64
    assert sign_flip_p([0.1, 0.2, 0.15, 0.3, -0.05, 0.12])[0] == pytest.approx(4 / 64)
    assert sign_flip_p([0.0, 0.0, 0.0]) == (1.0, True)
    assert math.isnan(sign_flip_p([])[0])
    assert sign_flip_floor(5) == 0.0625 and sign_flip_floor(6) == 0.03125


def test_sign_flip_p_counts_float_ties_as_ties():
    # flipping the subset (0.1, 0.2, -0.3) keeps the sum in exact arithmetic, not always in floats: the reference
    # counts with exact fractions of the decimal values
    for d in ([0.1, 0.2, -0.3, 1.0, 0.7, -0.4], [0.7, -0.6, -0.8, 0.7, -0.9]):  # the second: 20/32, 18 without
        exact = [Fraction(str(x)) for x in d]  # the tolerance (two tied patterns round below the observed sum)
        observed = abs(sum(exact))
        hits = sum(abs(sum(s * x for s, x in zip(signs, exact))) >= observed
                   for signs in itertools.product((1, -1), repeat=len(d)))
        assert sign_flip_p(d)[0] == hits / 2 ** len(d) and hits > 2
    assert sign_flip_p([0.1, 0.2, -0.3])[0] == 1.0  # observed 5.6e-17 in floats, 0 exactly: every pattern ties


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sign_flip_p_equals_brute_force_and_scipy_permutation_test(seed):
    rng = np.random.default_rng(seed)
    diffs = rng.integers(-5, 9, size=7).astype(float)  # integer data: exact sums, no float ties to argue about
    p, exact = sign_flip_p(diffs)
    assert exact and p == pytest.approx(_enumerated_p(list(diffs)))
    # scipy's paired permutation test permutes the two members of each pair: the same 2^n sign flips of d
    x = rng.normal(size=7)
    y = x - diffs
    res = stats.permutation_test((x, y), lambda a, b, axis: np.mean(a - b, axis=axis), permutation_type="samples",
                                 alternative="two-sided", n_resamples=np.inf)
    assert p == pytest.approx(res.pvalue, abs=1e-12)


def test_sign_flip_p_beyond_the_exact_limit_is_a_seeded_monte_carlo():
    rng = np.random.default_rng(5)
    diffs = rng.normal(0.3, 1.0, size=24)
    p, exact = sign_flip_p(diffs)
    assert not exact and p == sign_flip_p(diffs)[0]  # fixed generator: reproducible
    p_exact, flag = sign_flip_p(diffs, max_exact=24)  # 2^24 patterns, enumerated (128 MB: once, here)
    assert flag and p == pytest.approx(p_exact, abs=0.005)


def test_t_interval_equals_scipy_ttest_1samp():
    rng = np.random.default_rng(3)
    for n in (2, 3, 6, 11):
        d = rng.normal(0.1, 0.2, size=n)
        ci = stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
        assert t_interval(d) == pytest.approx((ci.low, ci.high), rel=1e-12)
    assert all(math.isnan(x) for x in t_interval([0.3]))
    # by hand: d = (1, 2, 3): mean 2, sd 1, t_{2, 0.975} = 4.302653 -> 2 ± 4.302653/√3
    assert t_interval([1.0, 2.0, 3.0]) == pytest.approx((2 - 4.302653 / math.sqrt(3), 2 + 4.302653 / math.sqrt(3)),
                                                        abs=1e-6)


def test_effect_dz_is_mean_over_sd_of_differences():
    assert effect_dz([1.0, 2.0, 3.0]) == pytest.approx(2.0)  # mean 2, sd 1
    assert effect_dz([0.2, 0.2]) == math.inf and effect_dz([-0.1, -0.1]) == -math.inf
    assert math.isnan(effect_dz([0.0, 0.0])) and math.isnan(effect_dz([1.0]))


def test_power_agrees_with_scipy_nct_where_it_is_finite():
    for n, dz in ((3, 1.0), (6, 0.5), (6, 1.4), (10, 1.0), (20, 0.3)):
        df, crit = n - 1, stats.t.ppf(0.975, n - 1)
        nc = dz * math.sqrt(n)
        assert paired_t_power(dz, n) == pytest.approx(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc),
                                                      abs=1e-8)
    assert paired_t_power(0.0, 6) == pytest.approx(0.05, abs=1e-8)  # no effect: the test's own size


@pytest.mark.parametrize("n", [3, 6, 10])
def test_the_minimum_detectable_effect_is_detected_80_percent_of_the_time(n):
    # independent check: simulate 4,000 designs at the MDE and count how often scipy's paired t-test rejects
    dz = min_detectable_dz(n)
    rng = np.random.default_rng(n)
    d = rng.normal(dz, 1.0, size=(4000, n))
    rejected = stats.ttest_1samp(d, 0.0, axis=1).pvalue < 0.05
    assert rejected.mean() == pytest.approx(0.80, abs=0.025)


def test_mde_hand_values_and_edges():
    # normal approximation (z_0.975 + z_0.8) / √n = 2.80 / √n is a lower bound; t's heavier tails lift it
    for n in (6, 20):
        assert min_detectable_dz(n) > 2.8016 / math.sqrt(n)
    assert min_detectable_dz(50) == pytest.approx(2.8016 / math.sqrt(50), rel=0.03)
    assert math.isnan(min_detectable_dz(1))


def test_paired_stats_bundles_every_number():
    row = paired_stats([0.1, 0.2, 0.15, 0.3, 0.05, 0.12])
    assert row["p_signflip"] == 2 / 64 and row["p_exact"] is True and row["p_floor"] == 2 / 64
    assert row["n_positive"] == 6 and row["n_negative"] == 0
    sd = np.std([0.1, 0.2, 0.15, 0.3, 0.05, 0.12], ddof=1)
    assert row["sd_diff"] == pytest.approx(sd) and row["mde_diff"] == pytest.approx(row["mde_dz"] * sd)
    assert row["d_z"] == pytest.approx(np.mean([0.1, 0.2, 0.15, 0.3, 0.05, 0.12]) / sd)
