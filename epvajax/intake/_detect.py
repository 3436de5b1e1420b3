"""Detection of the critical points and solenoid delays from sampled traces (Sec. 3.3.3).

The thesis: "an algorithm developed to detect critical points including maximum valve lift
height, valve opening and closing locations and peak displacement", and "Algorithms were
designed to allocate these locations automatically" for the start point (point 1) of the
opening window and the return point (point 3) of the closing window; the solenoid delays
from the current's two-step rise. It prints none of the algorithms; ours, pure JAX on one
cycle's samples (jit- and vmap-safe, no Python branch on data):

- **Solenoid delay** (:func:`solenoid_delay`): smooth the current, take its first peak
  (the electrical step: the current turns down by more than a hysteresis from its running
  maximum) and the valley after it (the current turns up again by the hysteresis from its
  running minimum: the armature is at its stop). ``delay = t_valley - t_command``; the
  electrical part is ``t_peak - t_command``. The peak is refined by a parabola through
  three samples, the valley (a kink) by intersecting the lines on either side.
- **Start point** (point 1): the valve starts from rest under a step of force, so
  ``y = A tau^2 + B tau^3 + ...`` (tau = t - t_s) and ``sqrt(y)`` is a smooth function of t
  through zero at t_s. With the crossing times t_a, t_b, t_c of ``h``, ``4 h``, ``9 h``
  (``sqrt`` levels 1, 2, 3), quadratic inverse interpolation of t against ``sqrt(y)`` at 0
  gives ``t_s = 3 t_a - 3 t_b + t_c``, independent of the unknown A and B (the two-level
  rule ``2 t_a - t_b`` leaves a bias of ~25 us from the cubic term).
- **Peak** (point 2): located on the smoothed lift, valued by a least-squares parabola
  through the seven raw samples around it.
- **Return point** (point 3): after ``max(S1 off command, peak)``, the top ``y_top`` of the
  smoothed lift, then the same rule on the way down: ``t_r = 3 t_a - 3 t_b + t_c`` with the
  crossings of ``y_top - h``, ``y_top - 4 h``, ``y_top - 9 h``; ``y_return = y_top``.
- **Point 4** (end of the closing window, the pure free return): where the lift has fallen
  to ``max(f * y_return, p_1 + margin)``: before the level-one chamber's residual air and the
  damper act (the thesis leaves the detection of point 4 unstated; this is our choice).
- **Opening and closing times**: the first up- and last down-crossing of
  ``threshold`` (0.1 mm, ``epvajax.level_one.OPEN_THRESHOLD`` as :func:`epvajax.metrics`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_one import OPEN_THRESHOLD


def smooth(x, width: int = 5):
    """Centred moving average (odd ``width``), edges padded with the end values."""
    pad = width // 2
    xp = jnp.concatenate([jnp.full((pad,), x[0]), x, jnp.full((pad,), x[-1])])
    return jnp.convolve(xp, jnp.ones(width) / width, mode="valid")


def _parabola_offset(x, k):
    """Sub-sample offset of an extremum at index k from a parabola through k-1, k, k+1."""
    n = x.shape[0]
    k = jnp.clip(k, 1, n - 2)
    a, b, c = x[k - 1], x[k], x[k + 1]
    den = a - 2.0 * b + c
    off = jnp.where(jnp.abs(den) > 0, 0.5 * (a - c) / jnp.where(den == 0, 1.0, den), 0.0)
    return k, jnp.clip(off, -0.5, 0.5)


def _first_index(mask):
    """First True index of ``mask`` (len if none)."""
    return jnp.where(jnp.any(mask), jnp.argmax(mask), mask.shape[0])


def crossing_up(t, y, level, start_index):
    """First time at or after ``start_index`` that ``y`` rises to ``level`` (interpolated)."""
    n = y.shape[0]
    idx = jnp.arange(n)
    k = _first_index((idx >= jnp.maximum(start_index, 1)) & (y >= level))
    k = jnp.clip(k, 1, n - 1)
    y0, y1 = y[k - 1], y[k]
    f = jnp.clip((level - y0) / jnp.where(y1 - y0 > 0, y1 - y0, 1.0), 0.0, 1.0)
    return t[k - 1] + f * (t[k] - t[k - 1])


def crossing_down(t, y, level, start_index):
    """First time at or after ``start_index`` that ``y`` falls to ``level`` (interpolated)."""
    return crossing_up(t, -y, -level, start_index)


def solenoid_delay(t, current, t_cmd, hysteresis: float = 0.03, width: int = 3):
    """Total and electrical delay of a solenoid from its current (two-step rise), s.

    **Arguments:** sample times `t` (s), `current` (A), command time `t_cmd` (s),
    `hysteresis` as a fraction of the largest current, smoothing `width` (samples).

    **Returns:** ``(delay, electrical_delay)``: command to the valley after the first peak
    (armature at its stop), and command to the first peak.
    """
    dt = t[1] - t[0]
    s = smooth(current, width)
    n = s.shape[0]
    idx = jnp.arange(n)
    after = t >= t_cmd
    h = hysteresis * jnp.max(s)
    run_max = jax.lax.cummax(jnp.where(after, s, 0.0))
    k_turn = _first_index(after & (run_max - s > h))
    k_peak = jnp.argmax(jnp.where(after & (idx <= k_turn), s, -jnp.inf))
    after_peak = idx >= k_peak
    run_min = -jax.lax.cummax(jnp.where(after_peak, -s, -jnp.inf))
    k_up = _first_index(after_peak & (s - run_min > h))
    k_valley = jnp.argmin(jnp.where(after_peak & (idx <= k_up), s, jnp.inf))
    kp, op = _parabola_offset(s, k_peak)
    t_peak = t[kp] + op * dt
    # the valley is a kink (the armature hits its stop): intersect the lines through the
    # two samples on either side, outside the smoothing's reach
    kv = jnp.clip(k_valley, 3, n - 4)
    sl = (s[kv - 2] - s[kv - 3]) / dt
    sr = (s[kv + 3] - s[kv + 2]) / dt
    tl, tr = t[kv - 2], t[kv + 2]
    den = sl - sr
    t_x = (s[kv + 2] - s[kv - 2] + sl * tl - sr * tr) / jnp.where(den == 0, 1.0, den)
    t_valley = jnp.where((den < 0) & (t_x > tl) & (t_x < tr), t_x, t[kv])
    return t_valley - t_cmd, t_peak - t_cmd


class CyclePoints(eqx.Module):
    """Critical points of one measured cycle (SI; times from the cycle's start)."""

    t_start: jnp.ndarray  # point 1
    t_peak: jnp.ndarray  # point 2
    y_peak: jnp.ndarray
    t_return: jnp.ndarray  # point 3
    y_return: jnp.ndarray
    t_point4: jnp.ndarray  # end of the closing window
    opening_time: jnp.ndarray
    closing_time: jnp.ndarray
    lift_integral: jnp.ndarray  # m s


def detect_points(
    t,
    lift,
    t_off1,
    damper_p1,
    *,
    step=None,
    window_fraction: float = 0.5,
    damper_margin: float = 1.0e-3,
    threshold: float = OPEN_THRESHOLD,
    width: int = 9,
) -> CyclePoints:
    """Start, peak, return and window points of one cycle's lift trace (see module doc).

    **Arguments:** sample times `t` (s), measured `lift` (m), solenoid-1 off command time
    `t_off1` (s), damper onset `damper_p1` (m); `step` the first level of the start and
    return rules (m; default ``clip(8 sigma, 0.05 mm, 0.3 mm)`` with sigma the sensor noise
    estimated from the last 50 samples, where the valve is seated: small steps make the rule
    exact, large ones keep noise from triggering it), `window_fraction` and
    `damper_margin` place point 4, `threshold` the open/closed level.
    """
    n = lift.shape[0]
    idx = jnp.arange(n)
    dt = t[1] - t[0]
    ys = smooth(lift, width)
    if step is None:
        step = jnp.clip(8.0 * jnp.std(lift[-50:]), 0.05e-3, 0.3e-3)
    t_a = crossing_up(t, lift, step, 0)
    t_b = crossing_up(t, lift, 4.0 * step, 0)
    t_c = crossing_up(t, lift, 9.0 * step, 0)
    t_start = 3.0 * t_a - 3.0 * t_b + t_c
    # the peak: locate on a light smoothing, then a least-squares parabola through the 7 raw
    # samples around it (unbiased at a quadratic top, noise averaged)
    yp = smooth(lift, 5)
    k_pk = jnp.clip(jnp.argmax(yp), 3, n - 4)
    xs = jnp.arange(-3.0, 4.0)
    win = jax.lax.dynamic_slice(lift, (k_pk - 3,), (7,))
    # normal equations for a + b x + c x^2 on x = -3..3 (sums: 7, 28, 196)
    s0, s2, s4 = 7.0, 28.0, 196.0
    b = jnp.sum(xs * win) / s2
    c = (s0 * jnp.sum(xs * xs * win) - s2 * jnp.sum(win)) / (s0 * s4 - s2 * s2)
    a = (jnp.sum(win) - c * s2) / s0
    off = jnp.where(c < 0, jnp.clip(-b / (2.0 * jnp.where(c < 0, c, -1.0)), -3.0, 3.0), 0.0)
    t_peak = t[k_pk] + off * dt
    y_peak = jnp.where(c < 0, a + b * off + c * off * off, yp[k_pk])
    k_off = jnp.clip(jnp.ceil(t_off1 / dt).astype(jnp.int32), 0, n - 1)
    k_reg = jnp.maximum(k_off, k_pk)
    k_fall = _first_index((idx >= k_reg) & (ys < jnp.where(idx >= k_reg, ys, 0.0).max() - 4 * step))
    region = (idx >= k_reg) & (idx <= k_fall)
    y_top = jnp.max(jnp.where(region, ys, -jnp.inf))
    k_top = jnp.argmax(jnp.where(region, ys, -jnp.inf))
    r_a = crossing_down(t, lift, y_top - step, k_top)
    r_b = crossing_down(t, lift, y_top - 4.0 * step, k_top)
    r_c = crossing_down(t, lift, y_top - 9.0 * step, k_top)
    t_return = jnp.maximum(3.0 * r_a - 3.0 * r_b + r_c, t[k_top])
    y4 = jnp.maximum(window_fraction * y_top, damper_p1 + damper_margin)
    t_point4 = crossing_down(t, lift, y4, k_top)
    opening = t_a
    k_last = n - 1 - _first_index((lift >= threshold)[::-1])
    k_last = jnp.clip(k_last, 0, n - 2)
    y0, y1 = lift[k_last], lift[k_last + 1]
    f = jnp.clip((y0 - threshold) / jnp.where(y0 - y1 > 0, y0 - y1, 1.0), 0.0, 1.0)
    closing = t[k_last] + f * dt
    return CyclePoints(
        t_start=t_start,
        t_peak=t_peak,
        y_peak=y_peak,
        t_return=t_return,
        y_return=y_top,
        t_point4=t_point4,
        opening_time=opening,
        closing_time=closing,
        lift_integral=jnp.sum(lift) * dt,
    )


def free_return_start(t, lift, t_top, t_point4, *, rest_fraction: float = 0.1,
                      width: int = 9):
    """Where the free return that ends at point 4 starts: the last time before
    ``t_point4`` (and not before ``t_top``) that the valve was nearly at rest, i.e. its speed
    (smoothed lift, central differences) below ``rest_fraction`` of its speed at point 4.

    On a plant whose return is held part way down (the level-one chamber's residual air
    until the outlet port valve opens: a stall of several ms with the bench preset's port
    cups) this is the end of the stall; without a stall it is the end of the top (the return
    point). **Returns** ``(t, y)``: the time and the smoothed lift there.
    """
    dt = t[1] - t[0]
    n = t.shape[0]
    idx = jnp.arange(n)
    ys = smooth(lift, width)
    v = jnp.gradient(ys, dt)
    k4 = jnp.clip(jnp.round(t_point4 / dt).astype(jnp.int32), 1, n - 1)
    k_top = jnp.clip(jnp.floor(t_top / dt).astype(jnp.int32), 0, n - 1)
    slow = (idx >= k_top) & (idx < k4) & (jnp.abs(v) < rest_fraction * jnp.abs(v[k4]))
    k = jnp.where(jnp.any(slow), n - 1 - jnp.argmax(slow[::-1]), k_top)
    return t[k], ys[k]


def state_at_drop(t, lift, y_top, t_top, drop):
    """Measured state where the return has fallen ``drop`` below ``y_top`` (after t_top).

    **Returns:** ``(t0, y0, v0)``: the crossing time, the level ``y_top - drop`` and the
    velocity there from a least-squares line through the seven raw samples around it.
    """
    dt = t[1] - t[0]
    n = t.shape[0]
    k_top = jnp.clip(jnp.floor(t_top / dt).astype(jnp.int32), 0, n - 1)
    t0 = crossing_down(t, lift, y_top - drop, k_top)
    k = jnp.clip(jnp.round(t0 / dt).astype(jnp.int32), 3, n - 4)
    win = jax.lax.dynamic_slice(lift, (k - 3,), (7,))
    xs = jnp.arange(-3.0, 4.0)
    v0 = jnp.sum(xs * win) / 28.0 / dt
    return t0, y_top - drop, v0
