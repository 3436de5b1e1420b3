"""Compressible orifice flow, Eqs. (2.7)-(2.16), (2.39)-(2.47) and (4.3)-(4.5).

The thesis writes the flow through a restriction from an upstream pressure ``p_u`` at
temperature ``T_u`` to a downstream pressure ``p_d`` as

.. math::  \\dot m = C_d A \\gamma(p_d/p_u)\\, p_u \\sqrt{k / (R T_u)}

with the unchoked flow function (2.8)

.. math::  \\gamma(r) = \\sqrt{2/(k-1)}\\; r^{(k+1)/(2k)} \\sqrt{r^{(1-k)/k} - 1}
           = \\sqrt{\\tfrac{2}{k-1}\\,(r^{2/k} - r^{(k+1)/k})}

and the choked value (2.9) for ``r <= r_c``. Departures from the print (docs/MODEL.md):

- the critical ratio and the choked value are computed exactly,
  ``r_c = (2/(k+1))^(k/(k-1)) = 0.5283`` and ``gamma(r_c) = 0.5787`` for k = 1.4, instead of
  the rounded 0.53 and 0.58, so the two branches join continuously (clamping ``r`` at
  ``r_c`` also makes the first derivative continuous there);
- near ``r = 1`` the square root has an unbounded slope; in the factor
  ``sqrt(x)``, ``x = 1 - r^((k-1)/k)``, a laminar band ``x < d`` (default d = 1e-3, i.e.
  pressure ratios above ~0.9965, inside ISO 6358's 0.995-0.999) replaces the root by the
  cubic ``sqrt(d) (x/d) (3/2 - x/(2d))``, which joins it with equal value and slope at
  ``x = d`` and is linear in the pressure difference near zero. Outside the band the law is
  exactly the printed one.
- flow may go either way: the upstream side is the one at the higher pressure, and the
  enthalpy carried is the upstream stagnation enthalpy (Eqs. 2.3-2.4, 2.37-2.38).
"""

from __future__ import annotations

import jax.numpy as jnp

#: Width of the laminar band of the regularised root (in units of 1 - r^((k-1)/k)).
LAMINAR_BAND = 1e-3


def critical_ratio(k):
    """Critical pressure ratio r_c = (2/(k+1))^(k/(k-1)) (0.5283 for k = 1.4)."""
    return (2.0 / (k + 1.0)) ** (k / (k - 1.0))


def choked_gamma(k):
    """Choked flow function (2/(k+1))^((k+1)/(2(k-1))) (0.5787 for k = 1.4), Eq. (2.9)."""
    return (2.0 / (k + 1.0)) ** ((k + 1.0) / (2.0 * (k - 1.0)))


def _reg_root(x, d):
    """sqrt(x) for x >= d; below, a cubic with the same value and slope at d, linear at 0."""
    safe = jnp.where(x >= d, x, d)  # double-where: no sqrt of a value that is not used
    s = x / d
    return jnp.where(x >= d, jnp.sqrt(safe), jnp.sqrt(d) * s * (1.5 - 0.5 * s))


def flow_function(r, k, band=LAMINAR_BAND):
    """gamma(r) for a pressure ratio r = p_down / p_up in [0, 1], Eqs. (2.8)-(2.9).

    Continuous with a continuous first derivative at the critical ratio, zero at r = 1,
    and linear in (1 - r) inside the laminar band.
    """
    rc = critical_ratio(k)
    rr = jnp.maximum(r, rc)  # r <= 1 by construction; no clip (its gradient halves at r = 1)
    x = 1.0 - rr ** ((k - 1.0) / k)
    # gamma = sqrt(2/(k-1)) * r^(1/k) * sqrt(1 - r^((k-1)/k))   (algebraically = Eq. 2.8)
    return jnp.sqrt(2.0 / (k - 1.0)) * rr ** (1.0 / k) * _reg_root(x, band)


def mass_flow(cd_area, p_a, t_a, p_b, t_b, k, r_gas, band=LAMINAR_BAND):
    """Mass flow from side a to side b through an orifice of effective area cd_area.

    Returns ``(mdot, t_up)``: the mass flow in kg/s (positive from a to b) and the
    upstream temperature whose stagnation enthalpy the flow carries.

    **Arguments:** ``cd_area`` = C_d A (m^2, >= 0); pressures absolute (Pa), temperatures K.
    """
    a_up = p_a >= p_b
    p_u = jnp.where(a_up, p_a, p_b)
    p_d = jnp.where(a_up, p_b, p_a)
    t_u = jnp.where(a_up, t_a, t_b)
    # Double-where: keep p_u strictly positive inside the division even where unused.
    safe_pu = jnp.where(p_u > 0.0, p_u, 1.0)
    r = jnp.where(p_u > 0.0, p_d / safe_pu, 1.0)
    gam = flow_function(r, k, band)
    magnitude = cd_area * gam * p_u * jnp.sqrt(k / (r_gas * t_u))
    return jnp.where(a_up, magnitude, -magnitude), t_u
