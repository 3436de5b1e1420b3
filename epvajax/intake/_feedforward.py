"""Feedforward of the lift and closing-timing loops (Sec. 3.3.3, Eqs. 3.18-3.21).

First-order forms, as the thesis states them (with its misprints corrected):

- (3.18) ``delta1_hat_o = delta_1 + (dt1 - dt2)``: solenoid 2 fires at delta1_hat and acts
  dt2 later, the pulse starts dt1 after solenoid 1, so the pulse width is
  ``delta_1 = delta1_hat + dt2 - dt1`` (Sec. 3.3.1); the print's minus sign contradicts it.
- (3.19)-(3.20) ``delta_1 = (2/sigma) ln(a / (a - y_des))``, ``a = f_0/K_p - delta_p``,
  ``f_0`` the pulse force (air and oil), sigma the decay rate of the three damping cases.
- (3.21) ``delta_2o = (1/sigma) ln((y_max + d)/d)``: the free return of a first-order
  system with the dominant rate sigma from ``y_max`` to the seat, ``d`` the distance from the
  seat to the return's equilibrium (``delta_p - f_oil/K_p`` in our model, ``delta_p`` in the
  thesis's, whose (3.5) has no oil force). The print's factor ``100/C_f2`` is stray and its
  logarithm has the wrong sign.

Exact forms, from the level-two model itself (closed form plus a scalar root find):
:func:`delta1_exact` (the pulse width whose peak, after the coast, is ``y_des``),
:func:`free_return_exact` (the second-order free return (3.5) to the seat) and
:func:`return_time_exact` (stage III with the damper, the seat time the closing loop sees).
The loop's lift feedforward is :func:`delta1_floored`: the exact form up to where the
model's lift sensitivity (:func:`lift_gain`) falls to a floor on its way to the model's
largest peak, a straight line of the floored slope above (docs/CONTROL.md, section 3).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_two import LevelTwoParams, closing_stage, dominant_rate, peak_after_pulse, stage_state

_BISECT = 50
#: Longest pulse searched by the exact lift feedforward, s.
MAX_PULSE = 20e-3
#: Pulse widths on which :func:`largest_lift_gain` takes the model's largest sensitivity.
GAIN_GRID = 32


def delta1_hat(delta_1, dt1, dt2):
    """Eq. (3.18), sign corrected: the solenoid lag ``delta1_hat = delta_1 + dt1 - dt2``."""
    return delta_1 + dt1 - dt2


def delta1_first_order(p2: LevelTwoParams, c_f1, y_des):
    """Pulse width for the desired lift, first-order form (3.19)-(3.20), s."""
    sigma = dominant_rate(p2.mass, c_f1, p2.k_p)
    a = (p2.f_air + p2.f_oil) / p2.k_p - p2.delta_p
    y = jnp.clip(y_des, 0.0, a * (1.0 - 1e-9))
    return 2.0 / sigma * jnp.log(a / (a - y))


def rise_time(p2: LevelTwoParams, c_f1):
    """Time (s) from the pulse start to the valve's first velocity zero under the pulse force,
    ``pi / omega_d`` (under-damped; ``inf`` when critically or over-damped): the longest pulse
    over which the peak lift still rises with the width."""
    sigma = c_f1 / (2.0 * p2.mass)
    d = p2.k_p / p2.mass - sigma * sigma
    return jnp.where(d > 0, jnp.pi / jnp.sqrt(jnp.where(d > 0, d, 1.0)), jnp.inf)


def delta1_exact(p2: LevelTwoParams, c_f1, y_des):
    """Pulse width (s) whose level-two peak lift (pulse plus coast) equals ``y_des`` (m).

    Bisection on (0, MAX_PULSE] of the peak after a pulse of width ``min(w, rise_time)``:
    up to the rise time the peak rises monotonically with the width; a longer pulse of an
    under-damped model ends with the valve already falling and its coast "peak" is lower, so
    a bisection over the whole range can run to its upper end. Held at the rise time, the
    search returns the rise time for a lift the model cannot reach (its largest peak) and
    is unchanged for any pulse within it.

    Derivatives by the implicit function theorem on ``peak(w; c_f1, p2) = y_des`` (the
    bisection's own derivative is zero): ``dw = (dy_des - d_p peak) / (d peak / d w)``, or
    the rise time's derivative where the width is held at it.
    """
    return _delta1_solve(p2, jnp.asarray(c_f1, dtype=jnp.float64),
                         jnp.asarray(y_des, dtype=jnp.float64))


def _peak_at(p2, c_f1, w):
    return peak_after_pulse(eqx.tree_at(lambda q: q.c_f1, p2, c_f1), w)[0]


@jax.custom_jvp
def _delta1_solve(p2, c_f1, y_des):
    q = eqx.tree_at(lambda q: q.c_f1, p2, c_f1)
    t_rise = rise_time(q, q.c_f1)

    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        low = peak_after_pulse(q, jnp.minimum(mid, t_rise))[0] < y_des
        return jnp.where(low, mid, lo), jnp.where(low, hi, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECT, body, (jnp.float64(0.0), jnp.float64(MAX_PULSE)))
    return jnp.minimum(0.5 * (lo + hi), t_rise)


@_delta1_solve.defjvp
def _delta1_solve_jvp(primals, tangents):
    p2, c, y = primals
    dp2, dc, dy = tangents
    w = _delta1_solve(p2, c, y)
    _, g_w = jax.jvp(lambda w_: _peak_at(p2, c, w_), (w,), (jnp.ones_like(w),))
    _, g_p = jax.jvp(lambda p_, c_: _peak_at(p_, c_, w), (p2, c), (dp2, dc))
    dw_free = (dy - g_p) / jnp.where(jnp.abs(g_w) > 0, g_w, 1.0)
    t_rise, dt_rise = jax.jvp(lambda p_, c_: rise_time(p_, c_), (p2, c), (dp2, dc))
    held = (w >= t_rise) & jnp.isfinite(t_rise)
    dw = jnp.where(held, dt_rise, dw_free)
    return w, dw


def lift_gain(p2: LevelTwoParams, width):
    """The model's lift sensitivity ``g = dy_max / d delta_1`` (m/s) at the pulse ``width``
    (s), forward mode."""
    return jax.jvp(lambda w: peak_after_pulse(p2, w)[0], (width,), (jnp.ones_like(width),))[1]


def _gain_grid(p2: LevelTwoParams):
    """The pulse widths (s) of :func:`largest_lift_gain`'s grid, up to the rise time."""
    w_hi = jnp.minimum(rise_time(p2, p2.c_f1), MAX_PULSE)
    return w_hi * jnp.arange(1, GAIN_GRID + 1) / GAIN_GRID


def largest_lift_gain(p2: LevelTwoParams):
    """The model's largest lift sensitivity ``max_w dy_max / d delta_1`` (m/s) over the pulse
    widths up to the rise time (the reachable lifts), on ``GAIN_GRID`` widths. The peak
    against the width is S-shaped: ``g`` rises from 0 (a short pulse only coasts up against
    the free force) to this maximum and falls back to 0 at the rise time, where the model's
    largest peak is."""
    return jnp.max(jax.vmap(lambda w: lift_gain(p2, w))(_gain_grid(p2)))


def saturation_point(p2: LevelTwoParams, floor_frac):
    """Where the model's sensitivity, falling towards its largest peak, reaches ``floor_frac``
    of its largest: ``(w_c, y_c, g_f)``, the pulse width (s), its peak (m) and the floored
    sensitivity ``g_f = floor_frac * largest_lift_gain`` (m/s). ``w_c`` interpolates
    linearly in ``g`` between the two widths of :func:`largest_lift_gain`'s grid past its
    most sensitive one that bracket ``g_f``, and is held in derivatives (``y_c`` and
    ``g_f`` follow the model)."""
    widths = _gain_grid(p2)
    gains = jax.vmap(lambda w: lift_gain(p2, w))(widths)
    g_f = jnp.maximum(floor_frac * jnp.max(gains), 1e-6)
    idx = jnp.arange(GAIN_GRID)
    below = (idx > jnp.argmax(gains)) & (gains <= g_f)
    j = jnp.where(below.any(), jnp.argmax(below), GAIN_GRID - 1)
    g_a, g_b = gains[j - 1], gains[j]
    frac = jnp.clip((g_a - g_f) / jnp.where(g_a > g_b, g_a - g_b, 1.0), 0.0, 1.0)
    w_c = jax.lax.stop_gradient(widths[j - 1] + frac * (widths[j] - widths[j - 1]))
    return w_c, peak_after_pulse(p2, w_c)[0], g_f


def delta1_floored(p2: LevelTwoParams, c_f1, y_des, point):
    """The lift feedforward with the model's saturation cut off, s: :func:`delta1_exact` up to
    the lift ``y_c`` of ``point`` (:func:`saturation_point`), above it the straight line on
    with the floored sensitivity, ``w_c + (y_des - y_c) / g_f``: a lift at or above the
    model's largest peak gets a finite, increasing width, the one the lift loop's floored
    sensitivity assumes (:func:`~epvajax.intake._loop.lift_command`), not the rise time."""
    w_c, y_c, g_f = point
    exact = delta1_exact(p2, c_f1, jnp.minimum(y_des, y_c))
    return jnp.where(y_des <= y_c, exact, w_c + (y_des - y_c) / g_f)


def delta2_first_order(p2: LevelTwoParams, c_f2, y_max):
    """Free-return time, first-order form (3.21) corrected, s."""
    sigma = dominant_rate(p2.mass, c_f2, p2.k_p)
    d = -p2.f_free / p2.k_p
    return jnp.log((y_max + d) / d) / sigma


def free_return_exact(p2: LevelTwoParams, c_f2, y_max):
    """Time of the second-order free return (3.5) from ``(y_max, 0)`` to the seat, s."""
    m, k, f = p2.mass, p2.k_p, p2.f_free

    def y_at(t):
        return stage_state(m, c_f2, k, f, y_max, 0.0, t)[0]

    # the free return falls monotonically to its equilibrium below the seat; bracket first
    grid = jnp.linspace(0.0, 40e-3, 401)
    ys = y_at(grid)
    i = jnp.clip(jnp.argmax(ys <= 0.0), 1, 400)

    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        above = y_at(mid) > 0.0
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECT, body, (grid[i - 1], grid[i]))
    return 0.5 * (lo + hi)


def return_time_exact(p2: LevelTwoParams, c_f2, y_return):
    """Stage III from ``(y_return, 0)`` to the seat, with the damper (3.6), s."""
    q = eqx.tree_at(lambda q: q.c_f2, p2, jnp.asarray(c_f2, dtype=jnp.float64))
    t5, _, _, _, t_seat, _ = closing_stage(q, y_return, jnp.float64(0.0))
    return t5 + t_seat
