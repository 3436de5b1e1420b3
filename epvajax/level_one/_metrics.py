"""Per-cycle metrics of a lift trace: peak, timing, rise time, seating, air use.

Pure JAX on sampled traces (jit- and vmap-safe; NaN samples, as past a point's end in
:func:`epvajax.simulate_matrix`, are ignored). Crossing times are interpolated linearly
between samples.

Definitions (the thesis's, where it has one):

- ``opening_time``: first time the lift rises through ``threshold`` (default 0.1 mm, about
  five times the laser sensor's noise); the valve "leaves its seat" then.
- ``closing_time``: the last time the lift falls back through ``threshold``.
- ``peak_lift``: the maximum lift; ``first_peak_time``: the first sample after opening at
  which the velocity turns from positive to non-positive (the valve's first peak).
- ``rise_time``: the thesis's rising time (Sec. 2.4.2), from leaving the seat to the first
  peak; ``rise_time_10_90``: from 10 % to 90 % of the peak lift, on the way up.
- ``open_duration`` = closing - opening; ``lift_integral`` = integral of lift dt (m s), the
  thesis's "integral area" (Sec. 5.3.1).
- ``seating_velocity``: the valve's speed when it comes back through ``threshold``.
- ``air_mass``: supply air drawn over the trace, kg (the actuator's running cost).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

#: Lift above which the valve counts as open, m.
OPEN_THRESHOLD = 0.1e-3


class Metrics(eqx.Module):
    """Metrics of one cycle (or batched, with leading axes). SI units; NaN if undefined."""

    peak_lift: jnp.ndarray
    opening_time: jnp.ndarray
    closing_time: jnp.ndarray
    first_peak_time: jnp.ndarray
    rise_time: jnp.ndarray
    rise_time_10_90: jnp.ndarray
    open_duration: jnp.ndarray
    lift_integral: jnp.ndarray
    seating_velocity: jnp.ndarray
    air_mass: jnp.ndarray


def _first_up_crossing(t, x, level, start_mask):
    """Time x first crosses ``level`` upwards at or after start_mask (NaN if never)."""
    above = x >= level
    cross = (~above[:-1]) & above[1:] & start_mask[1:]
    any_c = jnp.any(cross)
    i = jnp.argmax(cross)
    x0, x1 = x[i], x[i + 1]
    frac = jnp.where(x1 != x0, (level - x0) / jnp.where(x1 != x0, x1 - x0, 1.0), 0.0)
    return jnp.where(any_c, t[i] + frac * (t[i + 1] - t[i]), jnp.nan)


def _last_down_crossing(t, x, level):
    above = x >= level
    cross = above[:-1] & (~above[1:])
    n = cross.shape[0]
    any_c = jnp.any(cross)
    i = n - 1 - jnp.argmax(cross[::-1])
    x0, x1 = x[i], x[i + 1]
    frac = jnp.where(x1 != x0, (x0 - level) / jnp.where(x1 != x0, x0 - x1, 1.0), 0.0)
    return jnp.where(any_c, t[i] + frac * (t[i + 1] - t[i]), jnp.nan), i, frac, any_c


def cycle_metrics(t, lift, velocity, air_mass_in=None, threshold: float = OPEN_THRESHOLD):
    """Metrics of one sampled cycle (1-D arrays over time). See the module docstring."""
    valid = jnp.isfinite(lift)
    x = jnp.where(valid, lift, 0.0)
    v = jnp.where(valid, velocity, 0.0)
    peak = jnp.max(x)
    t_open = _first_up_crossing(t, x, threshold, jnp.ones_like(valid))
    t_close, ic, frac, closed = _last_down_crossing(t, x, threshold)
    after_open = t >= jnp.nan_to_num(t_open, nan=jnp.inf)
    turn = after_open[1:] & (v[:-1] > 0.0) & (v[1:] <= 0.0)
    has_turn = jnp.any(turn)
    j = jnp.argmax(turn)
    t_first_peak = jnp.where(has_turn, t[j + 1], jnp.nan)
    rise = t_first_peak - t_open
    t10 = _first_up_crossing(t, x, 0.1 * peak, jnp.ones_like(valid))
    t90 = _first_up_crossing(t, x, 0.9 * peak, jnp.ones_like(valid))
    dt = t[1] - t[0]
    integral = jnp.sum(x) * dt
    v_seat = jnp.abs(v[ic] + frac * (v[ic + 1] - v[ic]))
    v_seat = jnp.where(closed & (t_close > t_open), v_seat, jnp.nan)
    if air_mass_in is None:
        air = jnp.asarray(jnp.nan)
    else:
        am = jnp.where(jnp.isfinite(air_mass_in), air_mass_in, -jnp.inf)
        air = jnp.max(am) - air_mass_in[0]
    return Metrics(
        peak_lift=peak,
        opening_time=t_open,
        closing_time=t_close,
        first_peak_time=t_first_peak,
        rise_time=rise,
        rise_time_10_90=t90 - t10,
        open_duration=t_close - t_open,
        lift_integral=integral,
        seating_velocity=v_seat,
        air_mass=air,
    )


def trace_metrics(trace, threshold: float = OPEN_THRESHOLD) -> Metrics:
    """:func:`cycle_metrics` of a :class:`epvajax.Trace` (any leading batch axes)."""
    import jax

    fn = lambda t, x, v, m: cycle_metrics(t, x, v, m, threshold)  # noqa: E731
    for _ in range(trace.lift.ndim - 1):
        fn = jax.vmap(fn)
    return fn(trace.t, trace.lift, trace.velocity, trace.air_mass_in)


def per_cycle_metrics(trace, period: float, threshold: float = OPEN_THRESHOLD) -> Metrics:
    """Metrics of each period of a multi-cycle trace (1-D), with a leading cycles axis."""
    import jax

    n = trace.lift.shape[-1]
    per = int(round(period / float(trace.t[1] - trace.t[0])))
    cycles = n // per
    cut = lambda a: a[: cycles * per].reshape(cycles, per)  # noqa: E731
    return jax.vmap(lambda t, x, v, m: cycle_metrics(t, x, v, m, threshold))(
        cut(trace.t), cut(trace.lift), cut(trace.velocity), cut(trace.air_mass_in)
    )
