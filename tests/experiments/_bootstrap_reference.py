"""The percentile bootstrap interval of a mean computed exactly, by enumerating every resample (small n only).

A resample of ``n`` values with replacement is one of the ``n**n`` index tuples, all equally likely; its mean
depends only on how often each value is drawn, so the multisets with their multinomial weights give the whole
bootstrap distribution of the mean. Its ``p``-quantile ``min{x : F(x) >= p}`` is what a Monte Carlo percentile
bootstrap (``mta-compare``'s) tends to as the number of resamples grows; where ``F`` steps by more than the
Monte Carlo error around ``p``, a run with 10,000 resamples lands on that very atom.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from fractions import Fraction


def bootstrap_distribution(values: Sequence[float]) -> list[tuple[float, Fraction]]:
    """Every possible resample mean with its exact probability, sorted by the mean."""
    n = len(values)
    atoms: dict[float, Fraction] = {}
    for combo in itertools.combinations_with_replacement(range(n), n):
        counts = [combo.count(i) for i in range(n)]
        weight = Fraction(math.factorial(n), math.prod(math.factorial(c) for c in counts)) / n**n
        mean = math.fsum(values[i] for i in combo) / n
        atoms[mean] = atoms.get(mean, Fraction(0)) + weight
    return sorted(atoms.items())


def exact_quantile(values: Sequence[float], p: Fraction) -> tuple[float, float, float]:
    """``(q, F(q⁻), F(q))``: the smallest mean whose cumulative probability reaches ``p``, and the CDF just
    below and at it (how far the Monte Carlo estimate may stray before it leaves the atom)."""
    below = Fraction(0)
    for mean, weight in bootstrap_distribution(values):
        if below + weight >= p:
            return mean, float(below), float(below + weight)
        below += weight
    raise AssertionError("a distribution sums to 1")


def exact_percentile_interval(values: Sequence[float], level: Fraction = Fraction(95, 100)) -> tuple[float, float]:
    """The exact percentile bootstrap interval of the mean at ``level``."""
    tail = (1 - level) / 2
    return exact_quantile(values, tail)[0], exact_quantile(values, 1 - tail)[0]
