"""Closed-form solution of one linear stage of the level-two model, branch-free.

Every linear stage of the level-two model (Eqs. 3.1, 3.2 linearised, 3.5) has the form

$$M\\ddot y + C\\dot y + K y = F \\quad (F\\ \\text{constant over the stage}).$$

With $x = y - F/K$, $\\sigma = C/(2M)$, $\\omega_n^2 = K/M$ and
$d = \\omega_n^2 - \\sigma^2$ (positive: under-damped, zero: critical, negative:
over-damped), the solution from $(x_0, v_0)$ is

$$x(t) = e^{-\\sigma t}\\,[x_0\\,\\mathcal C(t) + (v_0 + \\sigma x_0)\\,\\mathcal S(t)],$$
$$\\dot x(t) = e^{-\\sigma t}\\,[v_0\\,\\mathcal C(t)
  - (\\sigma v_0 + \\omega_n^2 x_0)\\,\\mathcal S(t)]$$

with $\\mathcal C = \\cos(\\sqrt d\\,t)$, $\\mathcal S = \\sin(\\sqrt d\\,t)/\\sqrt d$ for $d > 0$,
$\\cosh$/$\\sinh$ of $\\sqrt{-d}\\,t$ for $d < 0$, and their Taylor series near $d t^2 = 0$,
so the three damping cases of the thesis are one expression with no Python branch on a
traced value (double-``where`` keeps the unused branch's gradient finite).
"""

from __future__ import annotations

import jax.numpy as jnp

# |d| t^2 below this uses the series (error < 1e-13 relative with four terms).
_SERIES = 1e-3


def _cs(d, t):
    """The pair (C(t), S(t)) above, for any sign of ``d``; smooth across d = 0."""
    u = d * t * t
    small = jnp.abs(u) < _SERIES
    # series: C = 1 - u/2 + u^2/24 - u^3/720,  S = t (1 - u/6 + u^2/120 - u^3/5040)
    c_ser = 1.0 - u / 2.0 + u * u / 24.0 - u * u * u / 720.0
    s_ser = t * (1.0 - u / 6.0 + u * u / 120.0 - u * u * u / 5040.0)
    pos = d > 0
    d_safe_pos = jnp.where(pos & ~small, d, 1.0)
    d_safe_neg = jnp.where(~pos & ~small, -d, 1.0)
    w_pos = jnp.sqrt(d_safe_pos)
    w_neg = jnp.sqrt(d_safe_neg)
    c_pos = jnp.cos(w_pos * t)
    s_pos = jnp.sin(w_pos * t) / w_pos
    # cosh/sinh overflow only far past any stage length here (w t < 700).
    c_neg = jnp.cosh(w_neg * t)
    s_neg = jnp.sinh(w_neg * t) / w_neg
    c = jnp.where(small, c_ser, jnp.where(pos, c_pos, c_neg))
    s = jnp.where(small, s_ser, jnp.where(pos, s_pos, s_neg))
    return c, s


def stage_state(mass, damping, stiffness, force, y0, v0, t):
    """State ``(y, v)`` at time ``t`` >= 0 after the start of a linear stage.

    **Arguments:** `mass` M (kg), `damping` C (N s/m), `stiffness` K (N/m), constant
    `force` F (N), initial lift `y0` (m) and velocity `v0` (m/s), elapsed time `t` (s).
    All broadcast together.

    **Returns:** `(y, v)` in m and m/s.
    """
    sigma = damping / (2.0 * mass)
    wn2 = stiffness / mass
    d = wn2 - sigma * sigma
    y_eq = force / stiffness
    x0 = y0 - y_eq
    c, s = _cs(d, t)
    e = jnp.exp(-sigma * t)
    x = e * (x0 * c + (v0 + sigma * x0) * s)
    v = e * (v0 * c - (sigma * v0 + wn2 * x0) * s)
    return x + y_eq, v


def _atan_like(d, r):
    """The t > 0 with S(t)/C(t) = r (first root), for r >= 0: atan / atanh, series at d=0."""
    u = d * r * r
    small = jnp.abs(u) < _SERIES
    # series of atan(sqrt(d) r)/sqrt(d) = r (1 - u/3 + u^2/5 - u^3/7)
    ser = r * (1.0 - u / 3.0 + u * u / 5.0 - u * u * u / 7.0)
    pos = d > 0
    w_pos = jnp.sqrt(jnp.where(pos & ~small, d, 1.0))
    w_neg = jnp.sqrt(jnp.where(~pos & ~small, -d, 1.0))
    t_pos = jnp.arctan(w_pos * r) / w_pos
    # atanh needs w r < 1; it is for the coasting stage (see time_to_peak).
    arg = jnp.clip(w_neg * r, 0.0, 1.0 - 1e-15)
    t_neg = jnp.arctanh(arg) / w_neg
    return jnp.where(small, ser, jnp.where(pos, t_pos, t_neg))


def time_to_peak(mass, damping, stiffness, force, y0, v0):
    """Time from the stage start to the first zero of the velocity (the peak), s.

    Valid for a rising valve above its stage equilibrium: ``v0 >= 0`` and
    ``y0 >= force / stiffness`` (the coasting stage after the air pulse, Eq. 3.1 with
    F(t) - F(t - delta_1) = 0). Solves ``v0 C(t) = (sigma v0 + wn^2 x0) S(t)`` in closed form:
    ``t = atan(r sqrt d)/sqrt d`` (under-damped) or ``atanh(r sqrt(-d))/sqrt(-d)`` (over-damped).
    """
    sigma = damping / (2.0 * mass)
    wn2 = stiffness / mass
    d = wn2 - sigma * sigma
    x0 = y0 - force / stiffness
    den = sigma * v0 + wn2 * x0
    r = v0 / jnp.where(den > 0, den, 1.0)
    r = jnp.where(den > 0, r, 0.0)
    return _atan_like(d, r)


def dominant_rate(mass, damping, stiffness):
    """The decay rate sigma of the thesis (Sec. 3.3.3), for the three damping cases, 1/s.

    ``C/(2M)`` when under- or critically damped (C^2 <= 4 K M); the slow root
    ``|(-C + sqrt(C^2 - 4 K M)) / (2 M)|`` when over-damped. Branch-free, double-where.
    """
    disc = damping * damping - 4.0 * stiffness * mass
    over = disc > 0
    root = jnp.sqrt(jnp.where(over, disc, 1.0))
    slow = jnp.abs((-damping + root) / (2.0 * mass))
    return jnp.where(over, slow, damping / (2.0 * mass))
