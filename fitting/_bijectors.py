"""Bijectors from the unconstrained optimisation space to a parameter's valid range.

The optimiser works on ``u`` in R; the model sees ``x = forward(u)``. Each bijector is an
``eqx.Module`` (a pytree with static settings), as in dynamax's ``parameters.py``.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp


class Bijector(eqx.Module):
    """Base class: ``forward(u) -> x`` and its inverse ``inverse(x) -> u``."""

    @abc.abstractmethod
    def forward(self, u):
        """The constrained value x for an unconstrained u."""

    @abc.abstractmethod
    def inverse(self, x):
        """The unconstrained u for a value x (NaN outside the range)."""

    def contains(self, x) -> bool:
        """Whether the (concrete) value ``x`` lies in the bijector's range."""
        return bool(jnp.isfinite(self.inverse(jnp.asarray(x, dtype=jnp.float64))))

    @abc.abstractmethod
    def describe(self) -> str:
        """The range as text, e.g. ``(0, inf)``."""


class Affine(Bijector):
    """x = shift + scale * u (real line; ``scale`` sets the optimiser's unit)."""

    scale: float = eqx.field(static=True, default=1.0)
    shift: float = eqx.field(static=True, default=0.0)

    def forward(self, u):
        return self.shift + self.scale * u

    def inverse(self, x):
        return (x - self.shift) / self.scale

    def describe(self):
        return "real"


class Log(Bijector):
    """x = low + exp(u): values above ``low`` (default 0: positive values), for a range
    open above, such as a fit bound ``(low, inf)``."""

    low: float = eqx.field(static=True, default=0.0)

    def forward(self, u):
        return self.low + jnp.exp(u)

    def inverse(self, x):
        d = x - self.low
        safe = jnp.where(d > 0, d, 1.0)
        return jnp.where(d > 0, jnp.log(safe), jnp.nan)

    def describe(self):
        return f"({self.low:g}, inf)"


class Interval(Bijector):
    """x = lo + (hi - lo) * sigmoid(u): values in the open interval (lo, hi)."""

    lo: float = eqx.field(static=True)
    hi: float = eqx.field(static=True)

    def forward(self, u):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(u)

    def inverse(self, x):
        s = (x - self.lo) / (self.hi - self.lo)
        ok = (s > 0) & (s < 1)
        s_safe = jnp.where(ok, s, 0.5)
        return jnp.where(ok, jnp.log(s_safe) - jnp.log1p(-s_safe), jnp.nan)

    def describe(self):
        return f"({self.lo:g}, {self.hi:g})"
