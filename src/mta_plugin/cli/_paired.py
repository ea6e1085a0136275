"""Paired statistics of ``mta-compare``: per (arm, metric), the paired differences ``arm − baseline`` by seed.

Every function takes the paired differences ``d_1..d_n`` (one per seed both arms ran) and returns plain floats:

* :func:`sign_flip_p`: the exact paired sign-flip (permutation) test. Under "the arm does nothing", each pair's
  difference is as likely to be ``+d_i`` as ``−d_i``; the two-sided p is the share of the ``2^n`` sign patterns
  whose ``|mean|`` is at least the observed ``|mean|``. Exact (every pattern enumerated) up to
  :data:`MAX_EXACT_PAIRS` pairs, a Monte Carlo with a fixed generator above that. Its floor is ``2 / 2^n``
  (the observed pattern and its mirror): 0.0625 at n = 5, 0.03125 at n = 6.
* :func:`t_interval`: the 95 % Student-t interval of the mean difference, ``mean ± t_{n−1} · sd / √n``.
* :func:`effect_dz`: the effect in units of the differences' own spread, ``d_z = mean / sd`` (ddof = 1).
* :func:`min_detectable_dz`: the smallest ``d_z`` that a two-sided paired t-test at ``alpha`` detects with
  ``power`` (default 80 %), from the noncentral t distribution (numerically exact, no normal approximation).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

MAX_EXACT_PAIRS = 20
"""Up to this many pairs :func:`sign_flip_p` enumerates all ``2^n`` sign patterns (2^20 sums: 8 MB)."""
MONTE_CARLO_PATTERNS = 200_000
MONTE_CARLO_SEED = 0
ALPHA = 0.05
POWER = 0.80


def _as_array(diffs: Sequence[float]) -> np.ndarray:
    return np.asarray(diffs, dtype=np.float64).reshape(-1)


def sign_flip_p(diffs: Sequence[float], max_exact: int = MAX_EXACT_PAIRS, patterns: int = MONTE_CARLO_PATTERNS,
                seed: int = MONTE_CARLO_SEED) -> tuple[float, bool]:
    """Two-sided p of the paired sign-flip test of ``mean(diffs) = 0``; returns ``(p, exact)``.

    Exact for ``n ≤ max_exact``: the sums of all ``2^n`` patterns ``Σ ±d_i``, built by doubling (each pair adds
    ``+d_i`` to one copy and ``−d_i`` to the other), and p = the share with ``|sum| ≥ |observed sum|`` (a
    tolerance of ``1e-9 · Σ|d_i|`` counts float ties as ties). Above it, ``patterns`` random sign patterns from
    numpy ``default_rng(seed)`` and ``p = (1 + hits) / (1 + patterns)``. No pair: NaN.

    Example:
        >>> sign_flip_p([1.0, 2.0, 3.0])  # only (+,+,+) and (−,−,−) reach |sum| = 6
        (0.25, True)
    """
    d = _as_array(diffs)
    if d.size == 0:
        return math.nan, True
    observed = abs(float(d.sum()))
    tolerance = 1e-9 * float(np.abs(d).sum())
    if d.size <= max_exact:
        sums = np.zeros(1)
        for value in d:
            sums = np.concatenate((sums + value, sums - value))
        return float(np.count_nonzero(np.abs(sums) >= observed - tolerance)) / sums.size, True
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, patterns, 10_000):
        signs = rng.choice((-1.0, 1.0), size=(min(10_000, patterns - start), d.size))
        hits += int(np.count_nonzero(np.abs(signs @ d) >= observed - tolerance))
    return (1.0 + hits) / (1.0 + patterns), False


def sign_flip_floor(n: int) -> float:
    """The smallest p the exact sign-flip test can give with ``n`` pairs: ``2 / 2^n`` (1 for n = 0)."""
    return min(1.0, 2.0 / 2.0**n)


def t_interval(diffs: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Student-t interval of the mean of ``diffs``: ``mean ± t_{n−1, (1+level)/2} · sd / √n`` (NaN below 2).

    Example:
        >>> [round(x, 4) for x in t_interval([1.0, 2.0, 3.0])]  # 2 ± 4.3027 · 1 / √3
        [-0.4841, 4.4841]
    """
    from scipy import stats

    d = _as_array(diffs)
    if d.size < 2:
        return math.nan, math.nan
    half = float(stats.t.ppf(0.5 + level / 2.0, d.size - 1)) * float(d.std(ddof=1)) / math.sqrt(d.size)
    mean = float(d.mean())
    return mean - half, mean + half


def effect_dz(diffs: Sequence[float]) -> float:
    """``mean / sd`` of the paired differences (ddof = 1): NaN below 2 pairs or when all are 0; ±inf when they
    are all equal and not 0 (no spread at all)."""
    d = _as_array(diffs)
    if d.size < 2:
        return math.nan
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    if sd == 0.0:
        return math.nan if mean == 0.0 else math.copysign(math.inf, mean)
    return mean / sd


def paired_t_power(dz: float, n: int, alpha: float = ALPHA) -> float:
    """Power of the two-sided paired t-test at ``alpha`` with ``n`` pairs when the true effect is ``dz``:
    ``P(|T| > t_crit)`` with ``T`` noncentral t (``df = n − 1``, noncentrality ``dz · √n``).

    Computed as ``T = (Z + dz·√n) / √(V/df)``, ``Z`` normal and ``V`` chi² (df): the normal tail probabilities
    integrated over the chi² density (``scipy.integrate.quad``), which stays finite where ``scipy.stats.nct``
    returns NaN (df = 1 at large noncentralities).
    """
    from scipy import integrate, special, stats

    if n < 2:
        return math.nan
    df, shift = n - 1, dz * math.sqrt(n)
    critical = float(stats.t.ppf(1.0 - alpha / 2.0, df))
    log_norm = -(df / 2.0) * math.log(2.0) - math.lgamma(df / 2.0)

    def reject(v: float) -> float:
        if v <= 0.0:
            return 0.0
        bound = critical * math.sqrt(v / df)
        density = math.exp(log_norm + (df / 2.0 - 1.0) * math.log(v) - v / 2.0)  # chi² (df) density
        return float((special.ndtr(shift - bound) + special.ndtr(-bound - shift)) * density)

    lo, hi = stats.chi2.ppf([1e-12, 1.0 - 1e-12], df)
    value, _ = integrate.quad(reject, float(lo), float(hi), limit=200, points=[float(df)])
    return min(1.0, max(0.0, float(value)))


@functools.lru_cache(maxsize=256)
def min_detectable_dz(n: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """The ``d_z`` that a two-sided paired t-test at ``alpha`` with ``n`` pairs detects with ``power``
    (the root of :func:`paired_t_power` − ``power``, noncentral t; NaN below 2 pairs).

    Example:
        >>> round(min_detectable_dz(6), 2)  # 6 seeds: an effect of ~1.4 sd of the differences
        1.43
    """
    from scipy.optimize import brentq

    if n < 2:
        return math.nan
    high = 1.0
    while paired_t_power(high, n, alpha) < power:
        high *= 2.0
    return float(brentq(lambda dz: paired_t_power(dz, n, alpha) - power, 0.0, high, xtol=1e-10))


def paired_stats(diffs: Sequence[float]) -> dict[str, float | int | bool]:
    """Every paired statistic of one (arm, metric) cell, as the keys of ``summary.csv``.

    ``sd_diff``, ``t_low``/``t_high`` (95 % t-interval), ``p_signflip`` and ``p_exact``, ``d_z``,
    ``n_positive``/``n_negative`` (pairs with a difference > 0 / < 0), ``mde_dz`` (the d_z detectable with
    80 % power at α = 0.05 by a paired t-test with these many pairs) and ``mde_diff`` (the same in the metric's
    units, with the observed ``sd_diff``), and ``p_floor`` (the sign-flip test's smallest possible p).
    """
    d = _as_array(diffs)
    p, exact = sign_flip_p(d)
    low, high = t_interval(d)
    sd = float(d.std(ddof=1)) if d.size > 1 else math.nan
    mde = min_detectable_dz(int(d.size))
    return {"sd_diff": sd, "t_low": low, "t_high": high, "p_signflip": p, "p_exact": exact, "d_z": effect_dz(d),
            "n_positive": int(np.count_nonzero(d > 0)), "n_negative": int(np.count_nonzero(d < 0)),
            "mde_dz": mde, "mde_diff": mde * sd if not math.isnan(sd) else math.nan,
            "p_floor": sign_flip_floor(int(d.size))}
