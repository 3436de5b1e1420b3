"""Tail areas of the chi-square and F distributions for the validation's tests.

Regularised incomplete gamma and beta functions by their series and continued fractions
(modified Lentz; Numerical Recipes 6.2, 6.4), in plain Python: the package has no SciPy,
and JAX's versions cost a second of compilation each for a handful of scalars. Each tail
is computed directly on the side where it is the smaller one, so a small p-value keeps
its relative accuracy (checked against SciPy in tests/test_validate.py).
"""

from __future__ import annotations

import math

_EPS, _TINY, _MAX_TERMS = 1e-15, 1e-300, 100_000


def _nonzero(v: float) -> float:
    return _TINY if abs(v) < _TINY else v


def _gamma_series(a: float, x: float) -> float:
    """The regularised lower incomplete gamma P(a, x) by its series (x < a + 1)."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _gamma_fraction(a: float, x: float) -> float:
    """The regularised upper incomplete gamma Q(a, x) by its continued fraction (x >= a + 1)."""
    b = x + 1.0 - a
    c, d = 1.0 / _TINY, 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = 1.0 / _nonzero(an * d + b)
        c = _nonzero(b + an / c)
        h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return math.exp(-x + a * math.log(x) - math.lgamma(a)) * h


def chi2_tails(x: float, dof: float) -> tuple[float, float]:
    """``(P(X <= x), P(X > x))`` of a chi-square variable with ``dof`` degrees of freedom."""
    a, h = dof / 2.0, x / 2.0
    if h <= 0.0:
        return 0.0, 1.0
    if h < a + 1.0:
        lower = _gamma_series(a, h)
        return lower, 1.0 - lower
    upper = _gamma_fraction(a, h)
    return 1.0 - upper, upper


def _beta_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function I_x(a, b)."""
    c, d = 1.0, 1.0 / _nonzero(1.0 - (a + b) * x / (a + 1.0))
    h = d
    for m in range(1, _MAX_TERMS):
        for aa in (m * (b - m) * x / ((a - 1.0 + 2 * m) * (a + 2 * m)),
                   -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 1.0 + 2 * m))):
            d = 1.0 / _nonzero(1.0 + aa * d)
            c = _nonzero(1.0 + aa / c)
            h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return h


def f_tails(x: float, dof1: float, dof2: float) -> tuple[float, float]:
    """``(P(F <= x), P(F > x))`` of an F variable with ``(dof1, dof2)`` degrees of freedom."""
    if x <= 0.0:
        return 0.0, 1.0
    a, b = dof1 / 2.0, dof2 / 2.0
    z = dof1 * x / (dof1 * x + dof2)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(z)
                     + b * math.log1p(-z))
    if z < (a + 1.0) / (a + b + 2.0):
        lower = front * _beta_fraction(a, b, z) / a
        return lower, 1.0 - lower
    upper = front * _beta_fraction(b, a, 1.0 - z) / b
    return 1.0 - upper, upper
