"""The intake valve's adaptive lift and timing loop, cycle by cycle (Secs. 3.3.3, 3.5).

Per cycle, after the plant has run (all in one ``jax.lax.scan`` step, vmappable):

1. **Detect** the solenoid delays from the coil currents and the start, peak, return and
   window points from the measured lift (:mod:`._detect`).
2. **Identify**: the MIT rule over the opening window updates ``C_f1``, over the closing
   window ``C_f2`` (:mod:`._mit`): high gains in the open-loop period, low in closed loop.
3. **Convergence detector**: when both windows' RMS model error stay under ``conv_tol`` for
   ``conv_cycles`` cycles in a row, the loop switches to closed loop (once).
4. **Command the next cycle.** Open loop: the fixed lag ``lag_init`` and the default
   release. Closed loop:

   - lift: ``delta1_hat = delta1_hat_o(C_f1, y_ref) + K_p e + K_i sum(e)``, ``e = y_ref -
     y_measured`` of the cycle just run, with the exact (default) or first-order
     feedforward and ``dt1 - dt2`` from the detected delays (Eq. 3.18 corrected);
   - closing timing (when a closing reference is given): solenoid 1 off at
     ``t_close_ref - delta_2``, ``delta_2 = delta_2o(C_f2, y_ref) + dt_off + PI(e_close)``;
   - opening timing (when an opening reference is given): solenoid 1 on at
     ``t_open_ref - dt1_current - PI(e_open)`` (compensating the detected dt1, Sec. 3.5).

   Step transfer (``slope_memory`` > 0, off by default): the lift integrator moves at a
   reference step by the fitted slope of the feedforward's error against the lift times
   the step (see IntakeSettings; the level-one plant at 1200 rpm, intake._variation).

   Anti-windup: each integrator is clamped to ``+- windup`` of its output and stops
   integrating while the command it feeds is at a limit (conditional integration).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_two import LevelTwoParams, peak_after_pulse
from ._detect import detect_points, free_return_start, solenoid_delay, state_at_drop
from ._feedforward import (
    delta1_exact,
    delta1_first_order,
    delta1_hat,
    delta2_first_order,
    return_time_exact,
)
from ._mit import mit_window
from ._plant import Command


class IntakeSettings(eqx.Module):
    """Gains, limits and windows of the intake loop (SI). Defaults: see docs/CONTROL.md."""

    # MIT rule gains, normalised: gamma = gamma_bar / (integral of p^2 dt over the window),
    # so one window moves C_m by gamma_bar Gauss-Newton steps; high in open loop, low in
    # closed loop (the thesis gives no values)
    gamma1_open: float = 0.6
    gamma2_open: float = 0.6
    gamma1_closed: float = 0.05
    gamma2_closed: float = 0.05
    c1_init: float = 60.0  # N s/m
    c2_init: float = 60.0
    c_min: float = 5.0  # estimates are kept in [c_min, c_max]
    c_max: float = 400.0
    # convergence detector
    conv_tol: float = 10e-6  # m, RMS model error in both windows (noise-free part)
    noise_factor: float = 2.5  # the tolerance grows by this times the sensor noise
    conv_cycles: int = 3
    # or: both estimates change by less than this fraction per cycle (0 = off); for plants
    # whose cycle-to-cycle variation keeps the error above any useful tolerance
    conv_rate: float = 0.0
    min_open_cycles: int = 5
    # lift PI on delta1_hat, normalised by the model's lift sensitivity g = dy_max/d delta_1
    # at the feedforward: delta1_hat += (kp e + ki sum e) / g (loop gains, dimensionless)
    kp_lift: float = 0.0
    ki_lift: float = 0.5
    windup_lift: float = 2e-3  # s
    # step transfer of the lift integrator (0 = off): the feedforward's error at the measured
    # peak, lag - delta1_hat_o(y_peak), is fitted against the lift (least squares, samples
    # forgotten with memory slope_memory cycles, slope shrunk by a prior spread slope_prior
    # m of the lifts), and at a reference step the integrator moves by the slope times the
    # step: a model whose lift against the lag is off in slope misses every new reference
    # by a lift-dependent amount the integrator learned at the old one cannot carry
    slope_memory: float = 0.0  # cycles
    slope_prior: float = 0.5e-3  # m
    # closing-timing PI on delta_2 (s per s)
    kp_close: float = 0.0
    ki_close: float = 0.5
    windup_close: float = 3e-3
    # opening-timing PI on the S1 command (s per s)
    kp_open: float = 0.0
    ki_open: float = 0.5
    windup_open: float = 2e-3
    # actuator limits
    lag_min: float = 0.5e-3
    lag_max: float = 12e-3
    # smoothing of the detected delays over cycles (EMA weight of the newest)
    delay_weight: float = 0.3
    smooth_windows: bool = True
    # model pulse end after the solenoid-2 current's valley, s: 0 for the level-two plant;
    # for a level-one plant the model reduction's dt2 minus the current-based delay
    pulse_end_extra: float = 0.0
    # open-loop commands
    lag_init: float = 5e-3
    # detection (step None: from the sensor noise, see detect_points)
    step: float | None = None
    window_fraction: float = 0.5
    damper_margin: float = 1.0e-3
    # the closing window starts this far below the return point, from the measured state
    # (0: at the return point from rest, as the thesis; a level-one return is first held by
    # the chamber's residual air until the outlet port valve opens)
    close_start_drop: float = 0.0
    # static
    feedforward: str = eqx.field(static=True, default="exact")
    n_open_window: int = eqx.field(static=True, default=400)
    n_close_window: int = eqx.field(static=True, default=250)


class ControllerState(eqx.Module):
    c1: jnp.ndarray
    c2: jnp.ndarray
    closed: jnp.ndarray  # bool
    good: jnp.ndarray  # consecutive converged cycles
    n_cycles: jnp.ndarray
    n_closed: jnp.ndarray  # closed-loop cycles run
    per: jnp.ndarray  # closed-loop cycles per reference step (set at the switch)
    i_lift: jnp.ndarray  # integrator outputs, s
    i_close: jnp.ndarray
    i_open: jnp.ndarray
    fe: jnp.ndarray  # (5,) forgotten sums of 1, y, y^2, e, y e (feedforward error e, s)
    dt1: jnp.ndarray  # smoothed detected delays, s
    dt2: jnp.ndarray
    dt1_lift: jnp.ndarray  # start point - S1 command
    dt_off: jnp.ndarray  # return point - S1 off command
    cmd_lag: jnp.ndarray
    cmd_on1: jnp.ndarray
    cmd_off1: jnp.ndarray


class Reference(eqx.Module):
    """One cycle's references (SI); NaN opening/closing means no timing control."""

    lift: jnp.ndarray  # m
    opening: jnp.ndarray  # s from the cycle start
    closing: jnp.ndarray  # s from the cycle start


class Schedule(eqx.Module):
    """References from the switch to closed loop on (SI).

    The closed-loop cycle ``j`` (0 from the switch) follows step ``min(j // per, L - 1)`` of
    the ``L`` values; ``per <= 0`` spreads the steps evenly over the closed-loop cycles left
    in a run of ``n_cycles`` (known at the switch). The open-loop cycles run the fixed
    open-loop commands; their lift reference ``open_lift`` only labels them.
    """

    lift: jnp.ndarray  # (L,) m
    opening: jnp.ndarray  # (L,) s, NaN = no opening-timing control
    closing: jnp.ndarray  # (L,) s, NaN = no closing-timing control
    per: jnp.ndarray  # closed-loop cycles per step (<= 0: even spread)
    open_lift: jnp.ndarray  # m

    def at(self, j, per):
        i = jnp.clip(j // jnp.maximum(per, 1), 0, self.lift.shape[0] - 1)
        return Reference(lift=self.lift[i], opening=self.opening[i], closing=self.closing[i])


def initial_controller(settings: IntakeSettings, p2: LevelTwoParams, on_time) -> ControllerState:
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    return ControllerState(
        c1=f(settings.c1_init),
        c2=f(settings.c2_init),
        closed=jnp.asarray(False),
        good=jnp.asarray(0),
        n_cycles=jnp.asarray(0),
        n_closed=jnp.asarray(0),
        per=jnp.asarray(1),
        i_lift=f(0.0),
        i_close=f(0.0),
        i_open=f(0.0),
        fe=jnp.zeros(5, dtype=jnp.float64),
        dt1=f(p2.dt1),
        dt2=f(p2.dt2),
        dt1_lift=f(p2.dt1),
        dt_off=f(p2.dt_off),
        cmd_lag=f(settings.lag_init),
        cmd_on1=f(0.0),
        cmd_off1=f(on_time),
    )


def _pi(integ, err, kp, ki, windup, frozen):
    new = jnp.clip(integ + ki * err, -windup, windup)
    new = jnp.where(frozen, integ, new)
    return new, kp * err + new


def controller_update(
    settings: IntakeSettings,
    model: LevelTwoParams,
    state: ControllerState,
    t,
    meas,
    schedule: Schedule,
    on_time_default,
    n_total=0,
):
    """One cycle of the controller: detect, identify, decide, command the next cycle.

    **Arguments:** `model` the estimator's level-two model (its ``c_f1``, ``c_f2`` are
    replaced by the estimates), `t` the cycle's sample times, `meas` a
    :class:`~epvajax.intake._plant.Measurement`, the reference :class:`Schedule`, the
    default solenoid-1 off time and the run's total cycles (for an even spread).

    **Returns:** ``(state, record)``, the record a dict of per-cycle scalars (SI).
    """
    s = settings
    w = s.delay_weight
    t_on1, lag, t_off1 = state.cmd_on1, state.cmd_lag, state.cmd_off1
    # 1. detection
    d1, _ = solenoid_delay(t, meas.i1, t_on1)
    d2, _ = solenoid_delay(t, meas.i2, t_on1 + lag)
    d2 = d2 + s.pulse_end_extra
    pts = detect_points(
        t, meas.lift, t_off1, model.damper_p1, step=s.step,
        window_fraction=s.window_fraction, damper_margin=s.damper_margin,
    )
    # smoothed delays (the first cycle replaces the prior)
    first = state.n_cycles == 0
    ema = lambda old, new: jnp.where(first, new, (1.0 - w) * old + w * new)  # noqa: E731
    dt1 = ema(state.dt1, d1)
    dt2 = ema(state.dt2, d2)
    dt1_lift = ema(state.dt1_lift, pts.t_start - t_on1)
    dt_off = ema(state.dt_off, pts.t_return - t_off1)
    # window starts: the detected points, or (smooth_windows) the command times plus the
    # detected delays averaged over cycles: the detection's timing noise (tens of us at
    # 15 um of sensor noise) would otherwise dominate the windows' error
    t_s = jnp.where(s.smooth_windows, t_on1 + dt1_lift, pts.t_start)
    t_r = jnp.where(s.smooth_windows, t_off1 + dt_off, pts.t_return)
    # 2. identification (windows located by the detection only)
    g1 = jnp.where(state.closed, s.gamma1_closed, s.gamma1_open)
    g2 = jnp.where(state.closed, s.gamma2_closed, s.gamma2_open)
    dt = t[1] - t[0]
    open_w = dict(
        t0=t_s, t_end=pts.t_peak, t_pulse_end=t_on1 + lag + dt2, y0=jnp.float64(0.0),
        c0=state.c1, f_pulse=model.f_pulse, f_free=model.f_free, n_window=s.n_open_window,
        mass=model.mass, k_p=model.k_p,
    )
    # (a late start: from the measured state, close_start_drop below where the final free
    # return starts, after any stall part way down)
    t_fr, y_fr = free_return_start(t, meas.lift, pts.t_return, pts.t_point4)
    tc0, yc0, vc0 = state_at_drop(t, meas.lift, y_fr, t_fr, s.close_start_drop)
    late = s.close_start_drop > 0
    tc0 = jnp.where(late, tc0, t_r)
    yc0 = jnp.where(late, yc0, pts.y_return)
    vc0 = jnp.where(late, vc0, 0.0)
    close_w = dict(
        t0=tc0, t_end=pts.t_point4, t_pulse_end=tc0, y0=yc0, v0=vc0,
        c0=state.c2, f_pulse=model.f_free, f_free=model.f_free, n_window=s.n_close_window,
        mass=model.mass, k_p=model.k_p,
    )

    def energy(w):
        return jnp.maximum(jnp.nansum(w.sensitivity**2) * dt, 1e-30)

    e1 = energy(mit_window(t, meas.lift, gamma=0.0, adapt=False, **open_w))
    e2 = energy(mit_window(t, meas.lift, gamma=0.0, adapt=False, **close_w))
    w1 = mit_window(t, meas.lift, gamma=g1 / e1, **open_w)
    w2 = mit_window(t, meas.lift, gamma=g2 / e2, **close_w)
    ok = meas.ok & jnp.isfinite(w1.c) & jnp.isfinite(w2.c)
    c1 = jnp.where(ok, jnp.clip(w1.c, s.c_min, s.c_max), state.c1)
    c2 = jnp.where(ok, jnp.clip(w2.c, s.c_min, s.c_max), state.c2)
    # 3. convergence detector
    # tolerance: conv_tol plus noise_factor times the sensor noise (estimated where the
    # valve is seated): the noise enters the error directly and through the timing of the
    # detected windows
    noise2 = jnp.var(meas.lift[-50:])
    tol = jnp.sqrt(s.conv_tol**2 + s.noise_factor**2 * noise2)
    steady = (jnp.abs(c1 - state.c1) < s.conv_rate * c1) & (
        jnp.abs(c2 - state.c2) < s.conv_rate * c2
    )
    conv = ((w1.rms_error < tol) & (w2.rms_error < tol) | steady) & ok
    good = jnp.where(conv, state.good + 1, 0)
    n_cycles = state.n_cycles + 1
    closed = state.closed | ((good >= s.conv_cycles) & (n_cycles >= s.min_open_cycles))
    # references: this cycle's, and the next cycle's (closed loop from the switch on)
    ref_open = Reference(lift=schedule.open_lift, opening=jnp.nan, closing=jnp.nan)
    sel = lambda c, a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)  # noqa: E731
    ref_now = sel(state.closed, schedule.at(state.n_closed, state.per), ref_open)
    n_closed = state.n_closed + state.closed.astype(jnp.int32)
    switching = closed & ~state.closed
    n_steps = schedule.lift.shape[0]
    spread = jnp.maximum((n_total - n_cycles + n_steps - 1) // n_steps, 1)
    per = jnp.where(switching, jnp.where(schedule.per > 0, schedule.per, spread), state.per)
    ref_next = sel(closed, schedule.at(n_closed, per), ref_open)
    # feedforward at the next reference, and at the measured lift (the Fig. 3.9 quantity)
    m1 = eqx.tree_at(lambda q: q.c_f1, model, c1)
    if s.feedforward == "exact":
        ff1 = lambda y: delta1_exact(m1, c1, y)  # noqa: E731
        ff2 = lambda y: return_time_exact(model, c2, y)  # noqa: E731
    elif s.feedforward == "first_order":
        ff1 = lambda y: delta1_first_order(m1, c1, y)  # noqa: E731
        ff2 = lambda y: delta2_first_order(model, c2, y)  # noqa: E731
    else:
        raise ValueError(f"feedforward must be 'exact' or 'first_order', got {s.feedforward!r}")
    d1o_next = delta1_hat(ff1(ref_next.lift), dt1_lift, dt2)
    d1o_meas = delta1_hat(ff1(pts.y_peak), dt1_lift, dt2)
    d2o_next = ff2(ref_next.lift)
    d2o_meas = ff2(pts.y_return)
    d1o_first = delta1_hat(delta1_first_order(m1, c1, ref_next.lift), dt1_lift, dt2)
    d2o_first = delta2_first_order(model, c2, ref_next.lift)
    # step transfer: the feedforward's error against the lift (see IntakeSettings)
    use_slope = s.slope_memory > 0
    lam = jnp.where(use_slope, 1.0 - 1.0 / jnp.maximum(s.slope_memory, 1.0), 0.0)
    yk, ek = pts.y_peak, lag - d1o_meas
    sample = jnp.stack([jnp.ones_like(yk), yk, yk * yk, ek, yk * ek])
    fe = jnp.where(ok & jnp.isfinite(sample).all(), lam * state.fe + sample, state.fe)
    n_w = jnp.maximum(fe[0], 1e-12)
    y_bar, e_bar = fe[1] / n_w, fe[3] / n_w
    s_yy = fe[2] - n_w * y_bar**2
    s_ye = fe[4] - n_w * y_bar * e_bar
    slope = jnp.where(use_slope, s_ye / (s_yy + n_w * s.slope_prior**2), 0.0)  # s/m
    # 4. closed-loop commands (PI integrates only in closed loop)
    e_lift = ref_now.lift - pts.y_peak
    w_next = ff1(ref_next.lift)
    g = jax.jvp(lambda wd: peak_after_pulse(m1, wd)[0], (w_next,), (jnp.ones_like(w_next),))[1]
    e_lift = e_lift / jnp.maximum(g, 0.1)  # m -> s of pulse width
    lag_ff = d1o_next
    at_limit = (lag_ff + state.i_lift <= s.lag_min) | (lag_ff + state.i_lift >= s.lag_max)
    i_lift, u_lift = _pi(
        state.i_lift, e_lift, s.kp_lift, s.ki_lift, s.windup_lift,
        ~state.closed | (at_limit & (jnp.sign(e_lift) == jnp.sign(state.i_lift))),
    )
    shift = jnp.where(closed & state.closed, slope * (ref_next.lift - ref_now.lift), 0.0)
    shift = jnp.where(jnp.isfinite(shift), shift, 0.0)
    i_lift = jnp.clip(i_lift + shift, -s.windup_lift, s.windup_lift)
    u_lift = u_lift + shift
    lag_closed = jnp.clip(lag_ff + u_lift, s.lag_min, s.lag_max)
    has_close = jnp.isfinite(ref_next.closing)
    e_close = jnp.where(jnp.isfinite(ref_now.closing), pts.closing_time - ref_now.closing, 0.0)
    i_close, u_close = _pi(
        state.i_close, e_close, s.kp_close, s.ki_close, s.windup_close, ~state.closed
    )
    delta2 = d2o_next + dt_off + u_close
    has_open = jnp.isfinite(ref_next.opening)
    e_open = jnp.where(jnp.isfinite(ref_now.opening), pts.opening_time - ref_now.opening, 0.0)
    i_open, u_open = _pi(state.i_open, e_open, s.kp_open, s.ki_open, s.windup_open, ~state.closed)
    on_closed = jnp.where(has_open, jnp.maximum(ref_next.opening - dt1 - u_open, 0.0), 0.0)
    # without a closing reference solenoid 1 stays on for the default on-time
    off_closed = jnp.where(has_close, ref_next.closing - delta2, on_closed + on_time_default)
    off_closed = jnp.maximum(off_closed, on_closed + lag_closed + s.lag_min)
    # the switch: the first closed-loop cycle is the one after the detector fires
    lag_next = jnp.where(closed, lag_closed, s.lag_init)
    on_next = jnp.where(closed, on_closed, 0.0)
    off_next = jnp.where(closed, off_closed, on_time_default)
    new = ControllerState(
        c1=c1, c2=c2, closed=closed, good=good, n_cycles=n_cycles, n_closed=n_closed, per=per,
        i_lift=i_lift,
        i_close=i_close, i_open=i_open, fe=fe, dt1=dt1, dt2=dt2, dt1_lift=dt1_lift, dt_off=dt_off,
        cmd_lag=lag_next, cmd_on1=on_next, cmd_off1=off_next,
    )
    record = dict(
        closed=state.closed,
        lag=lag,
        t_on1=t_on1,
        t_off1=t_off1,
        reference=ref_now.lift,
        opening_reference=ref_now.opening,
        closing_reference=ref_now.closing,
        peak=meas.true_peak,
        measured_peak=pts.y_peak,
        opening=meas.true_opening,
        closing=meas.true_closing,
        measured_opening=pts.opening_time,
        measured_closing=pts.closing_time,
        lift_integral=meas.true_integral,
        c_f1=c1,
        c_f2=c2,
        lift_integral_s=i_lift,
        feedforward_slope=slope,
        rms_open=w1.rms_error,
        rms_close=w2.rms_error,
        dt1_detected=d1,
        dt2_detected=d2,
        dt1_lift=pts.t_start - t_on1,
        dt_off=pts.t_return - t_off1,
        delta1o_next=d1o_next,
        delta1o_measured=d1o_meas,
        delta1o_first_order=d1o_first,
        delta2o_next=d2o_next,
        delta2o_measured=d2o_meas,
        delta2o_first_order=d2o_first,
        delta2_next=jnp.where(has_close, delta2, jnp.nan),
        delta2_measured=meas.true_closing - t_off1,
        supply_dev=meas.supply_dev,
        ok=ok,
    )
    return new, record


def run_loop(plant, model: LevelTwoParams, settings: IntakeSettings, schedule: Schedule, key,
             on_time_default, n_cycles: int):
    """Run the whole loop for ``n_cycles`` cycles under ``jax.lax.scan``.

    **Arguments:** a plant (:class:`~epvajax.intake.LevelTwoPlant` or
    :class:`~epvajax.intake.LevelOnePlant`), the estimator's level-two `model`, the
    settings, the reference :class:`Schedule`, a PRNG `key`, the default solenoid-1 off
    time (s) and the static number of cycles.

    **Returns:** a dict of per-cycle arrays (SI). vmap over `key` (or the plant, or the
    schedule) for Monte-Carlo runs.
    """
    t = jnp.arange(plant.n_samples) * plant.dt
    k_init, k_run = jax.random.split(key)
    pstate = plant.init(k_init)
    cstate = initial_controller(settings, model, on_time_default)
    keys = jax.random.split(k_run, n_cycles)

    def body(carry, k):
        ps, cs = carry
        cmd = Command(t_on1=cs.cmd_on1, lag=cs.cmd_lag, t_off1=cs.cmd_off1)
        ps, meas = plant.step(ps, cmd, k)
        cs, rec = controller_update(
            settings, model, cs, t, meas, schedule, on_time_default, n_cycles
        )
        return (ps, cs), rec

    _, records = jax.lax.scan(body, (pstate, cstate), keys)
    return records
