"""``mta-compare``'s bootstrap interval against independent computations: exact enumeration and scipy's bootstrap."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from mta_plugin.cli.compare import RESAMPLES, bootstrap_ci
from tests.experiments._bootstrap_reference import bootstrap_distribution, exact_percentile_interval, exact_quantile

SAMPLES = ([1.0, 2.0, 4.0, 8.0], [0.5, -0.2, 0.1, 0.9])
LEVELS = (Fraction(95, 100), Fraction(80, 100))


def _monte_carlo_margin(values, level: Fraction) -> float:
    """In Monte Carlo standard errors (10,000 resamples), how far the CDF steps around each tail probability are
    from it: the premise that a correct bootstrap lands on the exact atom."""
    tail = (1 - level) / 2
    worst = math.inf
    for p in (tail, 1 - tail):
        _, below, at = exact_quantile(values, p)
        se = math.sqrt(float(p) * (1 - float(p)) / RESAMPLES)
        worst = min(worst, (float(p) - below) / se, (at - float(p)) / se)
    return worst


def test_the_exact_distribution_is_a_distribution_with_the_sample_mean_as_its_mean():
    atoms = bootstrap_distribution([1.0, 2.0, 4.0, 8.0])
    assert sum(w for _, w in atoms) == 1
    assert math.isclose(sum(float(w) * m for m, w in atoms), 3.75, rel_tol=1e-12)
    assert atoms[0] == (1.0, Fraction(1, 256)) and atoms[-1] == (8.0, Fraction(1, 256))  # all draws alike


@pytest.mark.parametrize("values", SAMPLES)
@pytest.mark.parametrize("level", LEVELS, ids=["95", "80"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bootstrap_interval_lands_on_the_exact_percentiles(values, level, seed):
    assert _monte_carlo_margin(values, level) > 3.0  # the premise: the exact atoms are 3 Monte Carlo SEs clear
    low, high = bootstrap_ci(values, seed=seed, level=float(level))
    want = exact_percentile_interval(values, level)
    assert (low, high) == pytest.approx(want, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("values", SAMPLES)
def test_bootstrap_interval_equals_scipys_percentile_bootstrap(values):
    scipy_stats = pytest.importorskip("scipy.stats")
    res = scipy_stats.bootstrap((np.asarray(values),), np.mean, n_resamples=RESAMPLES, method="percentile",
                                confidence_level=0.95, random_state=np.random.default_rng(123))
    ours = bootstrap_ci(values)
    theirs = (res.confidence_interval.low, res.confidence_interval.high)
    assert ours == pytest.approx(theirs, rel=1e-12, abs=1e-12)
    assert ours == pytest.approx(exact_percentile_interval(values), rel=1e-12, abs=1e-12)


def test_a_margin_too_small_is_seen_by_the_premise():
    """Five values put an atom within 2 SEs of the 2.5 % point: the premise check would refuse that sample."""
    assert _monte_carlo_margin([0.3, -0.1, 0.05, 0.22, -0.04], Fraction(95, 100)) < 3.0
