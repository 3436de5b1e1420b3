"""Closed-form motion of the linear valve model: PDC (Sec. 4.3.1) and ICP (Sec. 4.3.2).

Both rest on one linear ODE (Eqs. 4.12 and 4.28),

$$M\\ddot x + C\\dot x + K x = -F, \\qquad x(0) = x_0,\\ \\dot x(0) = v_0,$$

with ``F = Q`` (PDC, solenoid force removed) or ``F = W`` (ICP, force on). The thesis
solves it in four cases (under-, critically and over-damped with K > 0, and K <= 0) whose
formulas are singular at the case boundaries (1/sqrt(zeta^2 - 1) at zeta = 1, Q/K at
K = 0). Here one set of formulas covers all four cases without branching on values and
without those singularities. With $a = C/(2M)$, $b = K/M$, $g = F/M$, $d = a^2 - b$ and the
entire functions $\\mathcal C(d, t) = \\cosh(\\sqrt d\\,t)$, $\\mathcal S(d, t) =
\\sinh(\\sqrt d\\,t)/\\sqrt d$ (cos and sin for d < 0, t at d = 0):

$$\\dot x(t) = e^{-at}\\,[v_0 \\mathcal C + w \\mathcal S], \\quad w = -a v_0 - b x_0 - g,$$
$$x(t) = x_0 + v_0\\,[e^{-at}\\mathcal S + a R(t)] + w R(t), \\quad
  R(t) = \\int_0^t e^{-a\\tau}\\mathcal S(d, \\tau)\\,d\\tau .$$

$R$ is evaluated in dimensionless form $R = t^2 \\Psi(\\alpha, \\delta)$, $\\alpha = a t$,
$\\delta = d t^2$, in three regions selected by ``jnp.where`` (each computed on safe inputs,
so gradients stay finite): $\\delta < -0.01$ (complex roots: trigonometric form),
$\\delta > 0.01$ (real roots: exponential form through the two roots, the small root taken
as $-\\beta/(\\alpha + \\sqrt\\delta)$ so that K -> 0 is exact), and $|\\delta| \\le 0.01$
(near critical: a power series in $\\delta$ whose coefficients are the integrals
$\\int_0^1 s^m e^{-\\alpha s} ds$). Each region is accurate to about 1e-13 relative.

The peak time (first zero of the velocity with v0 > 0) is
$t_p = u\\,H(d u^2)$, $u = v_0/(-w)$ when $w < 0$, with $H(z) = \\operatorname{atanh}(\\sqrt
z)/\\sqrt z$ (z > 0), $\\arctan(\\sqrt{-z})/\\sqrt{-z}$ (z < 0), 1 at z = 0, and
$t_p = \\operatorname{atan2}(v_0\\omega, -w)/\\omega$ when $w \\ge 0$ and $d = -\\omega^2 < 0$.
This is the thesis's t_p of all four cases with the two-argument arctangent (THESIS-NOTES:
PDC/ICP case 1 need it) and no 1/(zeta^2 - 1) or 1/K. When the valve never stops
($w \\ge 0$ with $d \\ge 0$, or $d u^2 \\ge 1$) both outputs are +inf.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

_DELTA_C = 1e-2  # |delta| below which the near-critical series is used
_N_SERIES = 6  # terms n = 0..5 of the series in delta (truncation ~ 1e-19 relative)
_K_GAMMA = 26  # terms of the positive Kummer series for gamma_m(alpha), alpha < 3
_ALPHA_REC = 3.0  # alpha above which gamma_m is found by the (then stable) upward recurrence
_Z_C = 1e-3  # |z| below which H(z) uses its series


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def _phi1(z):
    """phi_1(z) = (e^z - 1)/z, entire; series near 0 (double where)."""
    small = jnp.abs(z) < 1e-3
    zs = jnp.where(small, 1.0, z)
    series = 1.0 + z / 2.0 + z**2 / 6.0 + z**3 / 24.0 + z**4 / 120.0
    return jnp.where(small, series, jnp.expm1(zs) / zs)


def _gammas(alpha, ms):
    """gamma_m(alpha) = int_0^1 s^m exp(-alpha s) ds for each m in ``ms`` (alpha >= 0).

    alpha < 3: e^-alpha sum_k alpha^k / ((m+1)(m+2)...(m+k+1)), all terms positive
    (26 terms: truncation below 1e-16). alpha >= 3: gamma_0 = (1 - e^-alpha)/alpha,
    gamma_m = (m gamma_{m-1} - e^-alpha)/alpha, which amplifies rounding by at most
    11!/3^11 ~ 225 for the m <= 11 used here.
    """
    small = alpha < _ALPHA_REC
    a_s = jnp.where(small, alpha, 1.0)
    a_l = jnp.where(small, _ALPHA_REC, alpha)
    e_l = jnp.exp(-a_l)
    rec = {}
    g = -jnp.expm1(-a_l) / a_l
    rec[0] = g
    for m in range(1, max(ms) + 1):
        g = (m * g - e_l) / a_l
        rec[m] = g
    # positive series, vectorised over (m, k)
    mv = np.asarray(ms, dtype=np.float64)
    kv = np.arange(1, _K_GAMMA, dtype=np.float64)
    inv_den = 1.0 / (mv[:, None] + kv[None, :] + 1.0)  # (n_m, K-1)
    shape = (1,) * a_s.ndim + inv_den.shape
    ratios = jnp.reshape(a_s, a_s.shape + (1, 1)) * jnp.reshape(inv_den, shape)
    terms = jnp.cumprod(ratios, axis=-1)
    total = (1.0 + jnp.sum(terms, axis=-1)) * jnp.reshape(1.0 / (mv + 1.0), shape[:-1])
    series = jnp.exp(-jnp.reshape(a_s, a_s.shape + (1,))) * total
    return [jnp.where(small, series[..., i], rec[m]) for i, m in enumerate(ms)]


def _kernels(alpha, delta):
    """(E_C, E_S, Psi) at alpha = a t >= 0, delta = d t^2.

    E_C = e^-alpha C, E_S = e^-alpha S / t, Psi = R / t^2 (see the module docstring).
    """
    beta = alpha**2 - delta  # = b t^2
    neg = delta < -_DELTA_C
    pos = delta > _DELTA_C
    near = ~(neg | pos)

    # complex roots
    dn = jnp.where(neg, delta, -1.0)
    om = jnp.sqrt(-dn)
    en = jnp.exp(-alpha)
    ec_n = en * jnp.cos(om)
    es_n = en * jnp.sin(om) / om
    bn = jnp.where(neg, beta, 1.0)
    psi_n = (1.0 - ec_n - alpha * es_n) / bn

    # real roots
    dp = jnp.where(pos, delta, 1.0)
    s = jnp.sqrt(dp)
    bp = jnp.where(pos, beta, 0.0)
    z1 = -bp / (alpha + s)  # the slow root, exact as beta -> 0
    z2 = -alpha - s
    e1 = jnp.exp(z1)
    e2 = jnp.exp(z2)
    ec_p = 0.5 * (e1 + e2)
    es_p = e1 * (-jnp.expm1(-2.0 * s)) / (2.0 * s)
    psi_eig = (_phi1(z1) - _phi1(z2)) / (2.0 * s)
    big_b = jnp.abs(bp) >= 1.0
    bg = jnp.where(big_b, bp, 1.0)
    psi_gen = (1.0 - ec_p - alpha * es_p) / bg
    psi_p = jnp.where(big_b, psi_gen, psi_eig)

    # near critical: series in delta
    dz = jnp.where(near, delta, 0.0)
    c_ser = 0.0 * dz
    s_ser = 0.0 * dz
    psi_ser = 0.0 * dz
    gam = _gammas(alpha, [2 * n + 1 for n in range(_N_SERIES)])
    dpow = 1.0 + 0.0 * dz
    for n in range(_N_SERIES):
        c_ser = c_ser + dpow / math.factorial(2 * n)
        s_ser = s_ser + dpow / math.factorial(2 * n + 1)
        psi_ser = psi_ser + dpow * gam[n] / math.factorial(2 * n + 1)
        dpow = dpow * dz
    ec_z = en * c_ser
    es_z = en * s_ser

    ec = jnp.where(neg, ec_n, jnp.where(pos, ec_p, ec_z))
    es = jnp.where(neg, es_n, jnp.where(pos, es_p, es_z))
    psi = jnp.where(neg, psi_n, jnp.where(pos, psi_p, psi_ser))
    return ec, es, psi


def _coeffs(M, C, K, F):
    a = C / (2.0 * M)
    b = K / M
    g = F / M
    return a, b, g, a**2 - b


def _state(a, b, g, d, x0, v0, t):
    alpha = a * t
    ec, es, psi = _kernels(alpha, d * t**2)
    w = -a * v0 - b * x0 - g
    v = v0 * ec + w * t * es
    x = x0 + v0 * t * (es + alpha * psi) + w * t**2 * psi
    return x, v


def predict_state(M, C, K, W, x0, v0, t):
    """State of the linear valve model after a time t: the ICP of Sec. 4.3.2.

    Solves $M\\ddot x + C\\dot x + K x = -W$ (Eq. 4.28; $W = q + K_p\\delta_p - F_a$) from
    $x(0) = x_0$, $\\dot x(0) = v_0$, in all four cases of the thesis (under-, critically and
    over-damped with K > 0, and K <= 0) by one branch-free formula, exact at and near
    zeta = 1 and K = 0. Elementwise over broadcastable arrays; differentiable.

    **Arguments:** `M` (kg, > 0), `C` (N s/m, >= 0), `K` (N/m, any sign), `W` (N),
    `x0` (m), `v0` (m/s), `t` (s, >= 0).

    **Returns:** `(x, v)`: displacement (m) and velocity (m/s) at time t.
    """
    M, C, K, W, x0, v0, t = jnp.broadcast_arrays(*(_f64(u) for u in (M, C, K, W, x0, v0, t)))
    a, b, g, d = _coeffs(M, C, K, W)
    return _state(a, b, g, d, x0, v0, t)


def _H(z):
    """H(z) = atanh(sqrt z)/sqrt z (0 < z < 1), atan(sqrt(-z))/sqrt(-z) (z < 0), 1 at 0."""
    small = jnp.abs(z) < _Z_C
    pos = (z >= _Z_C) & (z < 1.0)
    zp = jnp.where(pos, z, 0.5)
    zn = jnp.where(z <= -_Z_C, z, -0.5)
    hp = jnp.arctanh(jnp.sqrt(zp)) / jnp.sqrt(zp)
    hn = jnp.arctan(jnp.sqrt(-zn)) / jnp.sqrt(-zn)
    zs = jnp.where(small, z, 0.0)
    hs = 1.0 + zs / 3.0 + zs**2 / 5.0 + zs**3 / 7.0 + zs**4 / 9.0 + zs**5 / 11.0
    return jnp.where(small, hs, jnp.where(z < 0.0, hn, hp))


def _peak_time(a, b, g, d, x0, v0):
    """First t >= 0 with v(t) = 0 and v > 0 before it; 0 if v0 <= 0; inf if never."""
    w = -a * v0 - b * x0 - g
    moving = v0 > 0.0
    decel = w < 0.0
    # case w < 0: t = u H(d u^2)
    wneg = jnp.where(decel, w, -1.0)
    u = jnp.where(moving, v0, 0.0) / (-wneg)
    z = d * u**2
    stops_a = z < 1.0
    t_a = u * _H(jnp.where(stops_a, z, 0.0))
    # case w >= 0: only the under-damped valve stops
    under = d < 0.0
    om = jnp.sqrt(jnp.where(under, -d, 1.0))
    t_b = jnp.arctan2(jnp.where(moving, v0, 1.0) * om, -jnp.where(decel, 0.0, w)) / om
    t_p = jnp.where(decel, jnp.where(stops_a, t_a, jnp.inf), jnp.where(under, t_b, jnp.inf))
    return jnp.where(moving, t_p, 0.0)


def peak_displacement(M, C, K, Q, x0, v0):
    """Peak displacement of the linear valve model after the force is removed: the PDC.

    Solves $M\\ddot x + C\\dot x + K x = -Q$ (Eq. 4.12; $Q = K_p\\delta_p + q$) from
    $x(0) = x_0$, $\\dot x(0) = v_0$ for its first maximum at $t \\ge 0$, in all four cases
    of Sec. 4.3.1 by one branch-free formula, exact at and near zeta = 1 and K = 0.
    Elementwise over broadcastable arrays; differentiable.

    **Arguments:** `M` (kg, > 0), `C` (N s/m, >= 0), `K` (N/m, any sign), `Q` (N),
    `x0` (m), `v0` (m/s).

    **Returns:** `(x_peak, t_peak)` in m and s: `t_peak = 0` (and `x_peak = x0`) when
    `v0 <= 0`; both `+inf` when the valve never stops (over- or critically damped motion
    still accelerating towards a distant equilibrium, or K <= 0 with enough velocity).
    """
    M, C, K, Q, x0, v0 = jnp.broadcast_arrays(*(_f64(u) for u in (M, C, K, Q, x0, v0)))
    a, b, g, d = _coeffs(M, C, K, Q)
    t_p = _peak_time(a, b, g, d, x0, v0)
    finite = jnp.isfinite(t_p)
    ts = jnp.where(finite, t_p, 0.0)
    x_p, _ = _state(a, b, g, d, x0, v0, ts)
    return jnp.where(finite, x_p, jnp.inf), t_p
