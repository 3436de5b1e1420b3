"""The estimator's level-two model for the level-one plant: model reduction of nominal
level-one cycles at the open-loop operating point (Sec. 3.3.1, Table 5.2), and the loop
settings that go with it.

Two cases, told apart on the nominal cycle:

- **with holding** (solenoid 1 released after the first peak: 1200 rpm): the whole trace of
  one cycle at each reduction lag is reduced (:func:`epvajax.level_two.reduce_level_one`);
- **without holding** (solenoid 1 released before the peak: 5000 rpm): the latch lets go
  while the chamber still holds its air and the return is held up by that air until the
  outlet port valve opens; no level-two parameter set fits that return and the opening
  together, so the opening is reduced alone first, then the return with the opening held.

The measurements behind the choices (lags, fit windows, the step transfer) are reported
with the results (docs/CONTROL.md links them).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._operating import OperatingPoint
from ..level_one import rest_state, simulate_cycle
from ..level_two import reduce_level_one
from ..units import BENCH_DT, MS, rpm_to_period_s
from ._detect import detect_points, solenoid_delay
from ._loop import IntakeSettings

#: Lags (times the open-loop lag) of the level-one cycles the model with holding is reduced
#: from: the one cycle at the open-loop lag (a three-lag reduction follows the plant's lift
#: against the lag but leaves C_f1 nearly undamped, and the detector then never fires on the
#: bench variation).
REDUCTION_LAGS = (1.0,)
#: Lags (times the open-loop lag) of the level-one cycles the no-hold model is reduced from
#: (6, 9 and 9.5 mm at 5000 rpm).
NO_HOLD_LAGS = (0.8, 1.0, 1.1)
#: The no-hold model's opening fit ends this long after each trace's first peak, s.
OPENING_FIT_END = 0.3e-3
#: Memory (cycles) of the lift integrator's step transfer on the level-one plant with
#: holding (IntakeSettings.slope_memory): two reference steps of the bench's 30 cycles, so
#: that the fit of the feedforward's error against the lift still holds the last
#: reference's cycles at the next step.
SLOPE_MEMORY = 60.0


def reduction_start(params, t, lift, on_time):
    """Starting delays for the model reduction from one trace's detected points.

    **Arguments:** `params` the level-one :class:`epvajax.Params` (its ``damper_p1``), `t`
    the sample times (s from the solenoid-1 command), `lift` the trace (m; NaN read as 0),
    `on_time` the solenoid-1 on-time (s).

    **Returns:** a dict of ``dt1`` and ``dt2`` (the lift start, s) and ``dt_off`` (the
    return after the solenoid-1 off command, s, at least 0.3 ms). The bench preset's port
    cups delay the opening by several ms, far from the solenoid's own ``dt1``: started
    there, the fit can end in a wrong minimum.
    """
    pts = detect_points(t, jnp.nan_to_num(lift), on_time, params.damper_p1)
    dt1_0 = float(pts.t_start)
    return dict(dt1=dt1_0, dt2=dt1_0, dt_off=max(float(pts.t_return - on_time), 0.3e-3))


def _inlet_shut_delay(tr, lag):
    """The inlet port valve's shut (half its travel, falling) after the solenoid-2 command, s:
    where the level-one pulse of supply air ends."""
    iv = jnp.where(jnp.isfinite(tr.inlet_valve), tr.inlet_valve, 0.0)
    half = 0.5 * jnp.max(iv)
    i_open = jnp.argmax(iv > half)
    after = (jnp.arange(iv.shape[0]) > i_open) & (iv <= half)
    return float(tr.t[jnp.argmax(after)] - lag)


def _nominal_traces(params, rpm, supply_psi, oil_psi, duty, lag_ms, lag_factors):
    """The nominal level-one cycles from rest at the operating point (thesis units: rpm,
    psi gauge, fraction, ms): at the open-loop lag and at each reduction lag.

    **Returns** ``(drive, t, tr0, trs, lags, hold)``: the drive, the sample times (s), the
    trace at the open-loop lag, the traces at the reduction lags ``lags`` (s; default
    ``REDUCTION_LAGS`` with holding, ``NO_HOLD_LAGS`` without) and whether solenoid 1 holds
    the valve past its first peak."""
    period_ms = rpm_to_period_s(rpm) / MS
    d = OperatingPoint(supply_psi, period_ms, duty, lag_ms, oil_psi=oil_psi).drive()
    n = int(round(period_ms * MS / BENCH_DT))
    sim = jax.jit(simulate_cycle, static_argnums=3)

    def trace(lag):
        dk = eqx.tree_at(lambda q: q.lag, d, jnp.float64(lag))
        return sim(params, dk, rest_state(params, dk), n)[0]

    tr0 = trace(float(d.lag))
    t = jnp.where(jnp.isfinite(tr0.lift), tr0.t, 0.0)
    t_peak = float(t[jnp.nanargmax(tr0.lift)])
    hold = float(d.on_time) > t_peak
    if lag_factors is None:
        lag_factors = REDUCTION_LAGS if hold else NO_HOLD_LAGS
    lags = [float(d.lag) * f for f in lag_factors]
    trs = [tr0 if abs(lag - float(d.lag)) < 1e-12 else trace(lag) for lag in lags]
    return d, t, tr0, trs, lags, hold


def _reduce_no_hold(params, d, t, tr0, trs, lifts, lags_a, init):
    """The no-hold reduction: the opening alone on the traces up to ``OPENING_FIT_END``
    after each peak, ``dt2`` started at the inlet port valve's measured shut and ``dt_off``
    held (it does not act on the opening); then ``c_f2`` and ``dt_off`` on the whole traces
    with the opening part held. **Returns** ``(reduction, opening_reduction)``."""
    ends = jnp.asarray([float(t[jnp.nanargmax(tr.lift)]) for tr in trs]) + OPENING_FIT_END
    opening = jnp.where(t[None, :] <= ends[:, None], lifts, jnp.nan)
    init["dt2"] = _inlet_shut_delay(tr0, float(d.lag))
    ro = reduce_level_one(params, d, t, opening, lags=lags_a, init=init,
                          fixed=dict(dt_off=init["dt_off"]))
    held = {k: getattr(ro, k) for k in ("c_f1", "air_fraction", "dt1", "dt2")}
    red = reduce_level_one(params, d, t, lifts, lags=lags_a,
                           init=dict(dt_off=init["dt_off"], c_f2=params.c_f2), fixed=held)
    return red, ro


def level_one_model(params, rpm, supply_psi, oil_psi, duty, lag_ms, lag_factors=None):
    """The estimator's level-two model for the level-one plant, by model reduction of
    nominal level-one cycles at the open-loop operating point (module doc).

    **Arguments:** `params` the level-one :class:`epvajax.Params`; `rpm`; `supply_psi`,
    `oil_psi` (psi gauge); `duty` (fraction of the period); `lag_ms` the open-loop lag
    (ms); `lag_factors` the reduction's lags as multiples of ``lag_ms`` (default
    ``REDUCTION_LAGS`` with holding, ``NO_HOLD_LAGS`` without).

    **Returns:** ``(model, info)``: the reduced :class:`~epvajax.level_two.LevelTwoParams`
    and a dict with the reduction (``rms`` m over the whole traces, the fitted ``c_f1``,
    ``c_f2`` (N s/m), ``air_fraction``, ``dt1``, ``dt2``, ``dt_off`` (s), the ``lags`` (s)
    and the traces' ``peaks`` (m), ``hold``; without holding ``opening_rms``) and
    ``pulse_end_extra`` (s): the reduced ``dt2`` minus the delay the current detector sees
    on the level-one coil (the port valve and the chamber's expansion lag the solenoid-2
    armature).
    """
    d, t, tr0, trs, lags, hold = _nominal_traces(params, rpm, supply_psi, oil_psi, duty,
                                                 lag_ms, lag_factors)
    lifts = jnp.stack([tr.lift for tr in trs])
    peaks = [float(jnp.nanmax(tr.lift)) for tr in trs]
    init = reduction_start(params, t, tr0.lift, d.on_time)
    lags_a = jnp.asarray(lags)
    if hold:
        red = reduce_level_one(params, d, t, lifts, lags=lags_a, init=init)
    else:
        red, ro = _reduce_no_hold(params, d, t, tr0, trs, lifts, lags_a, init)
    d2, _ = solenoid_delay(t, tr0.sol2_current, d.lag)
    info = dict(
        rms=float(red.rms), c_f1=float(red.c_f1), c_f2=float(red.c_f2),
        air_fraction=float(red.air_fraction), dt1=float(red.dt1), dt2=float(red.dt2),
        dt_off=float(red.dt_off), current_dt2=float(d2), pulse_end_extra=float(red.dt2 - d2),
        peak=float(jnp.nanmax(tr0.lift)), lags=lags, peaks=peaks, hold=hold,
    )
    if not hold:
        info["opening_rms"] = float(ro.rms)
    return red.params(params, d), info


def level_one_settings(info, **overrides):
    """Loop settings for the level-one plant from its model reduction.

    **Arguments:** `info` the dict of :func:`level_one_model`; `overrides` any
    :class:`IntakeSettings` fields (SI), applied last.

    **Returns:** the :class:`IntakeSettings`. The MIT rule starts from the reduced
    ``c_f1``, ``c_f2`` and refines them online; the model's pulse ends
    ``pulse_end_extra`` after the solenoid-2 current's valley; the identification error of
    a variable plant cannot fall below its cycle-to-cycle variation, so the tolerance is at
    least twice the reduction's RMS and the detector also accepts estimates that have
    settled (less than 0.5 % change per cycle); the open-loop period lasts at least 20
    cycles; the closing window starts 1 mm into the return, from the measured state (the
    level-one return is first held back by the chamber's residual air until the outlet port
    valve opens); the windows start at each cycle's own detected points (the plant's
    solenoid jitter is real and larger than the detection noise). With holding the lift
    integrator's step transfer is on (memory ``SLOPE_MEMORY`` cycles: the one-lag model's
    lift against the lag is off in slope), without holding off.
    """
    kw = dict(
        c1_init=info["c_f1"], c2_init=info["c_f2"], pulse_end_extra=info["pulse_end_extra"],
        conv_tol=max(IntakeSettings.conv_tol, 2.0 * info["rms"]), conv_rate=0.005,
        min_open_cycles=20, close_start_drop=1.0e-3, smooth_windows=False,
        slope_memory=SLOPE_MEMORY if info["hold"] else 0.0,
    )
    kw.update(overrides)
    return IntakeSettings(**kw)
