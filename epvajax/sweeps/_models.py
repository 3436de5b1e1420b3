"""What a sweep solves at each point: :class:`SweepModel` and the level-one sweep model.

The level-one model (chapter 2) runs ``cycles`` solenoid periods from rest and reports the
metrics of the last one (Sec. 2.4: peak lift, opening and closing times, rise times,
seating velocity, lift integral, air mass).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import diffrax
import jax
import jax.numpy as jnp

from ..level_one import (
    ATOL,
    LIFT_INDEX,
    MAX_STEPS,
    RTOL,
    STATE_INDEX,
    VELOCITY_INDEX,
    cycle_metrics,
    rest_state,
    sample_count,
    simulate_cycle,
    solve_batch,
)

M_IN = STATE_INDEX["m_in"]


@dataclasses.dataclass(frozen=True)
class SweepModel:
    """What a sweep solves at each point.

    **Fields:**

    - `name`: recorded in the output (a resumed sweep must use the same model).
    - `make_point_fn`: ``(cycles, dt, max_period) -> point_fn`` where ``point_fn(params,
      drive) -> dict`` of scalar arrays for ONE point (it is vmapped and jitted by the
      sweep). The dict holds the metric keys of `columns` and ``"result"`` (int, 0 =
      success, a ``diffrax.RESULTS`` code otherwise). Return the same function object
      for the same arguments (cache it) so that sweeps reuse their compilation.
    - `columns`: ``(key, csv column, scale)`` triples: the CSV column is
      ``value * scale`` (the edge conversion from SI to the column's unit).
    - `finite`: keys that must be finite for a point to count as solved.
    - `make_batch_fn`: optional ``(cycles, dt, max_period) -> batch_fn`` solving a whole
      chunk natively (``batch_fn((params, drives))``, leading batch axes, the same dict with
      per-point arrays); used instead of ``jax.vmap(point_fn)`` when given.
    """

    name: str
    make_point_fn: Callable
    columns: tuple
    finite: tuple = ()
    make_batch_fn: Callable | None = None


#: The level-one model's CSV columns: (metric key, column, scale from SI to the column's unit).
LEVEL_ONE_COLUMNS = (
    ("peak_lift", "peak_lift_mm", 1e3),
    ("opening_time", "opening_time_ms", 1e3),
    ("closing_time", "closing_time_ms", 1e3),
    ("open_duration", "open_duration_ms", 1e3),
    ("rise_time", "rise_time_ms", 1e3),
    ("rise_time_10_90", "rise_time_10_90_ms", 1e3),
    ("first_peak_time", "first_peak_time_ms", 1e3),
    ("seating_velocity", "seating_velocity_m_s", 1.0),
    ("lift_integral", "lift_integral_mm_ms", 1e6),
    ("air_mass", "air_mass_mg", 1e6),
    ("end_lift", "end_lift_mm", 1e3),
)

#: Level-one point and batch functions by (kind, cycles, dt, samples): one object per
#: shape, so that sweeps reuse their compilation.
_LEVEL_ONE_FNS: dict = {}
_NONFINITE = int(diffrax.RESULTS.nonfinite._value)


def _level_one_row(tr, drive, first_bad, nonfinite):
    """One point's CSV metrics from its last-period trace (see :func:`level_one_point_fn`)."""
    res = jnp.asarray(tr.result, dtype=jnp.int32)
    inside = tr.t < drive.period
    finite = jnp.isfinite(tr.lift) & jnp.isfinite(tr.velocity)
    res = jnp.where((res == 0) & jnp.any(inside & ~finite), nonfinite, res)
    res = jnp.where(first_bad != 0, first_bad, res)
    m = cycle_metrics(tr.t, tr.lift, tr.velocity, tr.air_mass_in)
    last = jnp.maximum(jnp.sum(inside) - 1, 0)
    out = {k: getattr(m, k) for k, _, _ in LEVEL_ONE_COLUMNS if k != "end_lift"}
    out["end_lift"] = tr.lift[last]
    out["result"] = res
    return out


def _chain_periods(period, y, first_bad, cycles: int):
    """Run ``cycles - 1`` periods (``period(y) -> (trace, y_end)``) in a ``lax.scan``,
    keeping the first nonzero solver result; returns the state and that result."""

    def body(carry, _):
        y, bad = carry
        tr, y_end = period(y)
        res = jnp.asarray(tr.result, dtype=jnp.int32)
        return (y_end, jnp.where(bad == 0, res, bad)), None

    (y, first_bad), _ = jax.lax.scan(body, (y, first_bad), None, length=cycles - 1)
    return y, first_bad


def level_one_point_fn(cycles: int, dt: float, max_period: float):
    """The per-point solve of the level-one model for a sweep (vmappable, jittable).

    **Arguments:** `cycles` (solenoid periods from rest), `dt` (sample period, s),
    `max_period` (the longest period of the sweep, s).

    **Returns:** ``point(params, drive) -> dict``: ``cycles`` periods from
    :func:`epvajax.rest_state`, each with :func:`epvajax.simulate_cycle` on
    ``floor(max_period / dt)`` samples (NaN past the point's own period); the metrics
    (:func:`epvajax.metrics.cycle_metrics`, Sec. 2.4) are those of the last period, timed
    from its solenoid-1 edge. ``end_lift`` is the lift at the last sample of the period
    (nonzero: the valve had not closed when the next cycle began). ``result`` is the first
    nonzero diffrax result over the cycles, or ``nonfinite`` if the lift has a non-finite
    sample inside the period although the solver reported success. Sweeps use
    :func:`level_one_batch_fn`, the same computation on the batched solver; this per-point
    form is the reference it is tested against.
    """
    n = max(2, sample_count(max_period, dt))
    key = ("point", int(cycles), float(dt), n)
    if key in _LEVEL_ONE_FNS:
        return _LEVEL_ONE_FNS[key]

    def period(params, drive, y):
        return simulate_cycle(params, drive, y, n, dt)

    def point(params, drive):
        y = rest_state(params, drive)
        first_bad = jnp.asarray(0, dtype=jnp.int32)
        if cycles > 1:
            y, first_bad = _chain_periods(lambda y: period(params, drive, y), y, first_bad,
                                          cycles)
        tr, _ = period(params, drive, y)
        return _level_one_row(tr, drive, first_bad, _NONFINITE)

    _LEVEL_ONE_FNS[key] = point
    return point


class _Samples(NamedTuple):
    """The sampled states a sweep row needs (a light stand-in for a full Trace)."""

    t: jnp.ndarray
    lift: jnp.ndarray
    velocity: jnp.ndarray
    air_mass_in: jnp.ndarray
    result: jnp.ndarray


def _batch_period(params, drives, y, grid, dt: float):
    """One period of a chunk with the batched segment solver: ``(_Samples, y_end)``.

    `grid` holds the sample times (s, step `dt`). Only lift, velocity and the intake air
    mass are saved (all the metrics need); samples past a point's own period are NaN.
    """
    n = grid.shape[0]
    save = (LIFT_INDEX, VELOCITY_INDEX, M_IN)
    ys, y_end, result, _ = solve_batch(
        params, drives, y, 1, n, dt, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS, save=save,
    )
    inside = grid[None, :] < drives.period[:, None]
    ys = jnp.where(inside[..., None], ys, jnp.nan)
    tr = _Samples(
        t=jnp.broadcast_to(grid, inside.shape),
        lift=ys[..., 0],
        velocity=ys[..., 1],
        air_mass_in=ys[..., 2],
        result=result,
    )
    return tr, y_end


def level_one_batch_fn(cycles: int, dt: float, max_period: float):
    """The level-one sweep solve for a whole chunk at once.

    **Arguments:** as :func:`level_one_point_fn`.

    **Returns:** ``batch_fn((params, drives))`` with leading batch axes -> dict of
    per-point arrays (the keys of :func:`level_one_point_fn`). Each period is one call of
    the batched segment solver (the kernel of :func:`epvajax.simulate_batch`), periods
    chained in a ``lax.scan``.
    """
    n = max(2, sample_count(max_period, dt))
    key = ("batch", int(cycles), float(dt), n)
    if key in _LEVEL_ONE_FNS:
        return _LEVEL_ONE_FNS[key]

    def batch_fn(batch):
        params, drives = batch
        y = jax.vmap(rest_state)(params, drives)
        first_bad = jnp.zeros(drives.period.shape, dtype=jnp.int32)
        grid = jnp.arange(n, dtype=jnp.float64) * dt

        def period(y):
            return _batch_period(params, drives, y, grid, dt)

        if cycles > 1:
            y, first_bad = _chain_periods(period, y, first_bad, cycles)
        tr, _ = period(y)
        return jax.vmap(lambda t, d, b: _level_one_row(t, d, b, _NONFINITE))(
            tr, drives, first_bad
        )

    _LEVEL_ONE_FNS[key] = batch_fn
    return batch_fn


def _level_one_model() -> SweepModel:
    return SweepModel(
        "level_one",
        level_one_point_fn,
        LEVEL_ONE_COLUMNS,
        ("peak_lift",),
        make_batch_fn=level_one_batch_fn,
    )


#: Sweep models by the name a grid's ``[sweep].model`` gives.
MODELS: dict[str, Callable[[], SweepModel]] = {"level_one": _level_one_model}
