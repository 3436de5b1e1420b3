"""The intake valve's adaptive lift and timing loop, cycle by cycle (Secs. 3.3.3, 3.5).

Per cycle, after the plant has run (all in one ``jax.lax.scan`` step, vmappable):

1. **Detect** the solenoid delays from the coil currents and the start, peak, return and
   window points from the measured lift (:mod:`._detect`).
2. **Identify**: the MIT rule over the opening window updates ``C_f1``, over the closing
   window ``C_f2`` (:mod:`._mit`): high gains in the open-loop period, low in closed loop.
3. **Convergence detector**: when both windows' RMS model error stay under ``conv_tol`` (or
   both estimates settle, ``conv_rate``) for ``conv_cycles`` cycles in a row, the loop
   switches to closed loop (once).
4. **Command the next cycle.** Open loop: the fixed lag ``lag_init`` and the default
   release. Closed loop:

   - lift: ``delta1_hat = delta1_hat_o(C_f1, y_ref) + K_p e + K_i sum(e)``, ``e = y_ref -
     y_measured`` of the cycle just run over the model's lift sensitivity (floored at
     ``lift_gain_floor`` of its largest), with the exact (default) or first-order
     feedforward and ``dt1 - dt2`` from the detected delays (Eq. 3.18 corrected);
   - closing timing (when a closing reference is given): solenoid 1 off at
     ``t_close_ref - delta_2``, ``delta_2 = delta_2o(C_f2, y_ref) + dt_off + PI(e_close)``;
   - opening timing (when an opening reference is given): solenoid 1 on at
     ``t_open_ref - dt1_current - PI(e_open)`` (compensating the detected dt1, Sec. 3.5).

   Step transfer (``slope_memory`` > 0, off by default): the lift integrator moves at a
   reference step by the fitted slope of the feedforward's error against the lift times
   the step (see IntakeSettings; on for the level-one plant with holding,
   :func:`~epvajax.intake.level_one_settings`).

   Anti-windup: each integrator is clamped to ``+- windup`` of its output and stops
   integrating while the command it feeds is at a limit (conditional integration).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_two import LevelTwoParams
from ._detect import (
    CyclePoints,
    detect_points,
    free_return_start,
    solenoid_delay,
    state_at_drop,
)
from ._feedforward import (
    delta1_first_order,
    delta1_floored,
    delta1_hat,
    delta2_first_order,
    largest_lift_gain,
    lift_gain,
    return_time_exact,
    saturation_point,
)
from ._mit import WindowResult, mit_window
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
    # floor of g as a fraction of the model's largest sensitivity over the pulse widths up to
    # the rise time (-): where the model's peak saturates (a reference at or above its
    # largest peak) its g falls to 0 while the plant's does not; the PI's per-cycle pole,
    # 1 - ki g_true / g (kp = 0), stays above -1 while g_true / g < 2 / (ki + 2 kp), i.e.
    # below 4 for the hand gains: a floor of 1/3 keeps a plant as sensitive as the model at
    # its most sensitive lift at a pole of -1/2 (lift_command)
    lift_gain_floor: float = 1.0 / 3.0
    # step transfer of the lift integrator (0 = off): the feedforward's error at the measured
    # peak, lag - delta1_hat_o(y_peak), is fitted against the lift (least squares, samples
    # forgotten with memory slope_memory cycles, slope shrunk by a prior spread slope_prior
    # m of the lifts), and at a reference step the integrator moves by the slope times the
    # step: a model whose lift against the lag is off in slope misses every new reference
    # by a lift-dependent amount the integrator learned at the old one cannot carry
    slope_memory: float = 0.0  # cycles
    slope_prior: float = 0.5e-3  # m
    # the prior's mean slope (s/m; 0: shrunk towards no transfer): the slope a tuning on the
    # plant has learned before any step, e.g. the level-one plant's lift-against-lag mismatch
    slope_mean: float = 0.0  # s/m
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
    # smoothing for gradients through the loop (off by default: the hard loop, unchanged).
    # With ``smooth`` on: the open/closed switch becomes a weight q in [0, 1] that blends the
    # gains and commands of the two modes; each window's tolerance test a sigmoid of width
    # ``switch_width`` in log(rms / tol) (and of the settling test in the relative change);
    # the count of converged cycles a sigmoid of width ``count_width`` cycles about
    # ``conv_cycles - 1/2``; the MIT windows' end a linear ramp over one sample (docs/TUNING.md)
    switch_width: float = 0.1  # -, in log(rms / tol)
    count_width: float = 0.1  # cycles
    # static
    smooth: bool = eqx.field(static=True, default=False)
    feedforward: str = eqx.field(static=True, default="exact")
    n_open_window: int = eqx.field(static=True, default=400)
    n_close_window: int = eqx.field(static=True, default=250)


class ControllerState(eqx.Module):
    """The loop's state between cycles (SI): estimates, detector, integrators, smoothed
    delays and the next cycle's commands."""

    c1: jnp.ndarray  # estimates of C_f1, C_f2, N s/m
    c2: jnp.ndarray
    closed: jnp.ndarray  # bool
    good: jnp.ndarray  # consecutive converged cycles
    n_cycles: jnp.ndarray
    n_closed: jnp.ndarray  # closed-loop cycles run
    q: jnp.ndarray  # closed-loop weight in [0, 1] (smooth settings; else closed as 0/1)
    good_soft: jnp.ndarray  # smoothed count of converged cycles (smooth settings)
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
    """The state before the first cycle: the estimates at ``c1_init``, ``c2_init``, the
    delays at the model's ``dt1``, ``dt2``, ``dt_off``, the open-loop commands (lag
    ``lag_init``, solenoid 1 on at 0 for ``on_time`` s).

    Every leaf has a fixed (not weak) dtype, the one the cycle's update returns: a
    ``lax.scan`` whose initial carry is weakly typed traces its body twice, to promote it."""
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    n = lambda x: jnp.asarray(x, dtype=int)  # noqa: E731
    return ControllerState(
        c1=f(settings.c1_init),
        c2=f(settings.c2_init),
        closed=jnp.asarray(False),
        good=n(0),
        n_cycles=n(0),
        n_closed=n(0),
        q=f(0.0),
        good_soft=f(0.0),
        per=n(1),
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
    """A PI step with anti-windup: the integrator moves by ``ki err``, clamped to ``+-
    windup`` and held while ``frozen``. **Returns** ``(integrator, output)``."""
    new = jnp.clip(integ + ki * err, -windup, windup)
    new = jnp.where(frozen, integ, new)
    return new, kp * err + new


def _pi_weighted(integ, err, kp, ki, windup, weight):
    """:func:`_pi` with the hold as a weight (smooth settings): the integrator moves by
    ``weight`` (0 held, 1 free) of its clamped step. **Returns** ``(integrator, output)``."""
    new = integ + weight * (jnp.clip(integ + ki * err, -windup, windup) - integ)
    return new, kp * err + new


class _Detection(NamedTuple):
    """Step 1's result: this cycle's detected delays and points, the smoothed delays and the
    identification windows' start points (SI)."""

    d1: jnp.ndarray  # solenoid delays detected this cycle, s (d2 with pulse_end_extra)
    d2: jnp.ndarray
    pts: CyclePoints
    dt1: jnp.ndarray  # smoothed over cycles, s
    dt2: jnp.ndarray
    dt1_lift: jnp.ndarray
    dt_off: jnp.ndarray
    t_start: jnp.ndarray  # opening window's start, s
    t_return: jnp.ndarray  # return point for the closing window, s


def detect_cycle(s: IntakeSettings, model: LevelTwoParams, state: ControllerState, t, meas):
    """Step 1, detection: the solenoid delays from the coil currents, the start, peak, return
    and window points from the measured lift, and the delays smoothed over cycles (EMA of
    weight ``delay_weight``; the first cycle replaces the prior). **Returns** a
    :class:`_Detection`."""
    w = s.delay_weight
    t_on1, lag, t_off1 = state.cmd_on1, state.cmd_lag, state.cmd_off1
    d1, _ = solenoid_delay(t, meas.i1, t_on1)
    d2, _ = solenoid_delay(t, meas.i2, t_on1 + lag)
    d2 = d2 + s.pulse_end_extra
    pts = detect_points(
        t, meas.lift, t_off1, model.damper_p1, step=s.step,
        window_fraction=s.window_fraction, damper_margin=s.damper_margin,
    )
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
    return _Detection(d1=d1, d2=d2, pts=pts, dt1=dt1, dt2=dt2, dt1_lift=dt1_lift,
                      dt_off=dt_off, t_start=t_s, t_return=t_r)


def _opening_window(s: IntakeSettings, model: LevelTwoParams, state: ControllerState,
                    det: _Detection) -> dict:
    """The opening window's arguments of :func:`mit_window`: from the start point to the
    peak, the pulse ending ``dt2`` after the solenoid-2 command, from rest (the opening
    stage's model, Eq. 3.9)."""
    return dict(
        t0=det.t_start, t_end=det.pts.t_peak, t_pulse_end=state.cmd_on1 + state.cmd_lag + det.dt2,
        y0=jnp.float64(0.0), c0=state.c1, f_pulse=model.f_pulse, f_free=model.f_free,
        n_window=s.n_open_window, mass=model.mass, k_p=model.k_p, ramp=s.smooth,
    )


def _closing_window(s: IntakeSettings, model: LevelTwoParams, state: ControllerState, t, meas,
                    det: _Detection) -> dict:
    """The closing window's arguments of :func:`mit_window`: the free return to point 4,
    from the return point at rest or (``close_start_drop`` > 0) from the measured state
    ``close_start_drop`` below where the final free return starts, after any stall part
    way down (the closing stage's free return, Sec. 3.3.2)."""
    pts = det.pts
    t_fr, y_fr = free_return_start(t, meas.lift, pts.t_return, pts.t_point4)
    tc0, yc0, vc0 = state_at_drop(t, meas.lift, y_fr, t_fr, s.close_start_drop)
    late = s.close_start_drop > 0
    tc0 = jnp.where(late, tc0, det.t_return)
    yc0 = jnp.where(late, yc0, pts.y_return)
    vc0 = jnp.where(late, vc0, 0.0)
    return dict(
        t0=tc0, t_end=pts.t_point4, t_pulse_end=tc0, y0=yc0, v0=vc0,
        c0=state.c2, f_pulse=model.f_free, f_free=model.f_free, n_window=s.n_close_window,
        mass=model.mass, k_p=model.k_p, ramp=s.smooth,
    )


def _window_energy(w, dt, smooth=False):
    """The window's sensitivity energy ``integral of p^2 dt`` (the MIT gain's normaliser;
    `smooth`: weighted by the window's sample weights)."""
    p = jnp.where(jnp.isnan(w.sensitivity), 0.0, w.sensitivity)  # NaN outside: no NaN grad
    if smooth:
        return jnp.maximum(jnp.sum(w.weight * p**2) * dt, 1e-30)
    return jnp.maximum(jnp.sum(p**2) * dt, 1e-30)


class _Identification(NamedTuple):
    """Step 2's result: both windows' MIT results, whether the cycle counts, and the new
    estimates (N s/m)."""

    opening: WindowResult
    closing: WindowResult
    ok: jnp.ndarray  # bool
    c1: jnp.ndarray
    c2: jnp.ndarray


def identify_cycle(s: IntakeSettings, model: LevelTwoParams, state: ControllerState, t, meas,
                   det: _Detection) -> _Identification:
    """Step 2, identification: the MIT rule over the opening window updates ``C_f1``, over
    the closing window ``C_f2`` (Eq. 3.17 and the closing stage's law, Sec. 3.3.2), at the
    gains normalised by each window's sensitivity energy, high in open loop and low in
    closed loop; the estimates are kept in ``[c_min, c_max]`` and held on a failed cycle.
    **Returns** an :class:`_Identification`."""
    if s.smooth:
        g1 = state.q * s.gamma1_closed + (1.0 - state.q) * s.gamma1_open
        g2 = state.q * s.gamma2_closed + (1.0 - state.q) * s.gamma2_open
    else:
        g1 = jnp.where(state.closed, s.gamma1_closed, s.gamma1_open)
        g2 = jnp.where(state.closed, s.gamma2_closed, s.gamma2_open)
    dt = t[1] - t[0]
    open_w = _opening_window(s, model, state, det)
    close_w = _closing_window(s, model, state, t, meas, det)
    e1 = _window_energy(mit_window(t, meas.lift, gamma=0.0, adapt=False, **open_w), dt, s.smooth)
    e2 = _window_energy(mit_window(t, meas.lift, gamma=0.0, adapt=False, **close_w), dt,
                        s.smooth)
    w1 = mit_window(t, meas.lift, gamma=g1 / e1, **open_w)
    w2 = mit_window(t, meas.lift, gamma=g2 / e2, **close_w)
    ok = meas.ok & jnp.isfinite(w1.c) & jnp.isfinite(w2.c)
    c1 = jnp.where(ok, jnp.clip(w1.c, s.c_min, s.c_max), state.c1)
    c2 = jnp.where(ok, jnp.clip(w2.c, s.c_min, s.c_max), state.c2)
    return _Identification(opening=w1, closing=w2, ok=ok, c1=c1, c2=c2)


def detect_convergence(s: IntakeSettings, state: ControllerState, meas, idf: _Identification):
    """Step 3, the convergence detector: a cycle converges when both windows' RMS model
    error are under ``conv_tol`` plus ``noise_factor`` times the sensor noise (estimated
    where the valve is seated: the noise enters the error directly and through the timing
    of the detected windows), or both estimates have settled (``conv_rate``); the loop
    switches to closed loop (once) after ``conv_cycles`` such cycles in a row and at least
    ``min_open_cycles`` cycles. **Returns** ``(good, n_cycles, closed)``."""
    c1, c2 = idf.c1, idf.c2
    noise2 = jnp.var(meas.lift[-50:])
    tol = jnp.sqrt(s.conv_tol**2 + s.noise_factor**2 * noise2)
    steady = (jnp.abs(c1 - state.c1) < s.conv_rate * c1) & (
        jnp.abs(c2 - state.c2) < s.conv_rate * c2
    )
    conv = ((idf.opening.rms_error < tol) & (idf.closing.rms_error < tol) | steady) & idf.ok
    good = jnp.where(conv, state.good + 1, 0)
    n_cycles = state.n_cycles + 1
    closed = state.closed | ((good >= s.conv_cycles) & (n_cycles >= s.min_open_cycles))
    return good, n_cycles, closed


def _soft_above(x, w):
    """``sigmoid(x / w)``: a smoothed ``x > 0`` of width ``w``."""
    return jax.nn.sigmoid(x / w)


def detect_convergence_smooth(s: IntakeSettings, state: ControllerState, meas,
                              idf: _Identification):
    """Step 3 smoothed (``smooth`` settings): each tolerance test ``rms < tol`` a sigmoid
    of width ``switch_width`` in ``log(tol / rms)``, the settling test likewise in the
    relative change (``conv_rate`` > 0), "and"/"or" as product and probabilistic sum; the
    count of converged cycles ``good_soft = conv (good_soft + 1)``; the switch weight
    ``q`` grows by ``(1 - q) sigmoid((good_soft - conv_cycles + 1/2) / count_width)`` once
    ``min_open_cycles`` have run; the hard switch (references, records) is ``q >= 1/2``.
    **Returns** ``(good, n_cycles, closed, q, good_soft)``."""
    w = s.switch_width
    c1, c2 = idf.c1, idf.c2
    noise2 = jnp.var(meas.lift[-50:])
    tol = jnp.sqrt(s.conv_tol**2 + s.noise_factor**2 * noise2)
    tiny = 1e-30
    p1 = _soft_above(jnp.log(tol / jnp.maximum(idf.opening.rms_error, tiny)), w)
    p2 = _soft_above(jnp.log(tol / jnp.maximum(idf.closing.rms_error, tiny)), w)
    rate = jnp.maximum(s.conv_rate, tiny)
    r1 = jnp.abs(c1 - state.c1) / c1
    r2 = jnp.abs(c2 - state.c2) / c2
    steady = jnp.where(s.conv_rate > 0, _soft_above(jnp.log(rate / jnp.maximum(r1, tiny)), w)
                       * _soft_above(jnp.log(rate / jnp.maximum(r2, tiny)), w), 0.0)
    both = p1 * p2
    conv = (both + steady - both * steady) * idf.ok
    good_soft = conv * (state.good_soft + 1.0)
    n_cycles = state.n_cycles + 1
    fire = _soft_above(good_soft - s.conv_cycles + 0.5, s.count_width)
    fire = jnp.where(n_cycles >= s.min_open_cycles, fire, 0.0)
    q = state.q + (1.0 - state.q) * fire
    closed = state.closed | (q >= 0.5)
    good = jnp.where(conv >= 0.5, state.good + 1, 0)
    return good, n_cycles, closed, q, good_soft


def _select(c, a, b):
    """Elementwise ``where(c, a, b)`` over two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def select_references(schedule: Schedule, state: ControllerState, closed, n_cycles, n_total):
    """This cycle's and the next cycle's references (closed loop from the switch on; the
    open-loop cycles carry ``open_lift`` only); at the switch the closed-loop cycles per
    step are fixed, ``per <= 0`` spreading the steps over the ``n_total - n_cycles`` cycles
    left. **Returns** ``(ref_now, ref_next, n_closed, per)``."""
    ref_open = Reference(lift=schedule.open_lift, opening=jnp.nan, closing=jnp.nan)
    ref_now = _select(state.closed, schedule.at(state.n_closed, state.per), ref_open)
    n_closed = state.n_closed + state.closed.astype(jnp.int32)
    switching = closed & ~state.closed
    n_steps = schedule.lift.shape[0]
    spread = jnp.maximum((n_total - n_cycles + n_steps - 1) // n_steps, 1)
    per = jnp.where(switching, jnp.where(schedule.per > 0, schedule.per, spread), state.per)
    ref_next = _select(closed, schedule.at(n_closed, per), ref_open)
    return ref_now, ref_next, n_closed, per


def feedforward_laws(s: IntakeSettings, model: LevelTwoParams, c1, c2):
    """The lift and return feedforwards at the estimates, exact (level-two solutions) or
    first order (Eqs. 3.19-3.21). **Returns** ``(m1, ff1, ff2, g_floor)``: the model with
    ``c_f1 = c1``, the pulse width ``ff1(y)`` (s) for a peak ``y`` (m), the return time
    ``ff2(y)`` (s) from a return point ``y``, and the lift PI's sensitivity floor (m/s,
    :func:`lift_floor`; the model's sensitivity grid evaluated once a cycle)."""
    m1 = eqx.tree_at(lambda q: q.c_f1, model, c1)
    if s.feedforward == "exact":  # above the model's saturation: the floored line
        point = saturation_point(m1, s.lift_gain_floor)
        ff1 = lambda y: delta1_floored(m1, c1, y, point)  # noqa: E731
        ff2 = lambda y: return_time_exact(model, c2, y)  # noqa: E731
        g_floor = point[2]
    elif s.feedforward == "first_order":
        ff1 = lambda y: delta1_first_order(m1, c1, y)  # noqa: E731
        ff2 = lambda y: delta2_first_order(model, c2, y)  # noqa: E731
        g_floor = lift_floor(s, m1)
    else:
        raise ValueError(f"feedforward must be 'exact' or 'first_order', got {s.feedforward!r}")
    return m1, ff1, ff2, g_floor


def lift_floor(s: IntakeSettings, m1):
    """The lift PI's sensitivity floor (m/s): ``lift_gain_floor`` times the model's largest
    sensitivity, at least 1e-6 m/s (finite for a floor of 0 or a degenerate model); the
    same value as :func:`saturation_point`'s ``g_f``."""
    return jnp.maximum(s.lift_gain_floor * largest_lift_gain(m1), 1e-6)


class _Feedforward(NamedTuple):
    """The feedforward lag ``delta1o`` and return time ``delta2o`` (s) at the next reference,
    at the measured lift (the Fig. 3.9 quantity) and, for comparison, in first order."""

    d1o_next: jnp.ndarray
    d1o_meas: jnp.ndarray
    d2o_next: jnp.ndarray
    d2o_meas: jnp.ndarray
    d1o_first: jnp.ndarray
    d2o_first: jnp.ndarray


def feedforwards(model: LevelTwoParams, m1, ff1, ff2, c1, c2, ref_next: Reference,
                 det: _Detection) -> _Feedforward:
    """The feedforwards of :class:`_Feedforward`; the lag ``delta1_hat`` from the pulse width
    and the smoothed ``dt1 - dt2`` (Eq. 3.18 corrected)."""
    pts = det.pts
    return _Feedforward(
        d1o_next=delta1_hat(ff1(ref_next.lift), det.dt1_lift, det.dt2),
        d1o_meas=delta1_hat(ff1(pts.y_peak), det.dt1_lift, det.dt2),
        d2o_next=ff2(ref_next.lift),
        d2o_meas=ff2(pts.y_return),
        d1o_first=delta1_hat(delta1_first_order(m1, c1, ref_next.lift), det.dt1_lift, det.dt2),
        d2o_first=delta2_first_order(model, c2, ref_next.lift),
    )


def feedforward_slope(s: IntakeSettings, state: ControllerState, lag, det: _Detection,
                      d1o_meas, ok):
    """Step transfer: the feedforward's error at the measured peak, ``lag - delta1o(y_peak)``,
    fitted against the lift (forgotten least squares, memory ``slope_memory`` cycles, the
    slope shrunk by a prior spread ``slope_prior`` of the lifts towards the prior mean
    ``slope_mean``; see IntakeSettings). **Returns** ``(fe, slope)``: the forgotten sums
    and the slope (s/m, 0 when off)."""
    use_slope = s.slope_memory > 0
    lam = jnp.where(use_slope, 1.0 - 1.0 / jnp.maximum(s.slope_memory, 1.0), 0.0)
    yk, ek = det.pts.y_peak, lag - d1o_meas
    sample = jnp.stack([jnp.ones_like(yk), yk, yk * yk, ek, yk * ek])
    fe = jnp.where(ok & jnp.isfinite(sample).all(), lam * state.fe + sample, state.fe)
    n_w = jnp.maximum(fe[0], 1e-12)
    y_bar, e_bar = fe[1] / n_w, fe[3] / n_w
    s_yy = fe[2] - n_w * y_bar**2
    s_ye = fe[4] - n_w * y_bar * e_bar
    w_p = n_w * s.slope_prior**2  # the prior's weight, shrinking towards slope_mean
    slope = jnp.where(use_slope, (s_ye + w_p * s.slope_mean) / (s_yy + w_p), 0.0)  # s/m
    return fe, slope


def lift_command(s: IntakeSettings, state: ControllerState, m1, ff1, ref_now: Reference,
                 ref_next: Reference, det: _Detection, d1o_next, closed, slope, q=None,
                 g_floor=None):
    """Step 4, the lift PI updated once a cycle (Fig. 3.17, L929): ``delta1_hat = delta1o(y_ref)
    + (K_p e + K_i sum(e)) / g`` with ``e = y_ref - y_measured`` and ``g`` the model's lift
    sensitivity ``dy_max / d delta_1`` at the feedforward, the integrator frozen in open
    loop and while the lag is at a limit and the error would push it further (conditional
    integration); at a reference step the integrator moves by ``slope`` times the step
    (``smooth`` settings: the holds and the step weighted by the switch weights ``state.q``
    and ``q``). **Returns** ``(i_lift, lag_closed)`` (s).

    ``g`` is held at or above ``lift_gain_floor`` times the model's largest sensitivity
    (``largest_lift_gain``). On a plant of sensitivity ``g_true`` the error moves as ``x+ =
    (1 - (K_i + K_p) r) x + K_p r x-``, ``r = g_true / g``, stable (Jury) while ``r < 2 /
    (K_i + 2 K_p)`` and ``K_p r < 1``; toward the model's largest peak its ``g`` falls to 0
    while the plant's does not, so without the floor the loop gain is unbounded there and
    the loop falls into a period-2 limit cycle. Above the lift where ``g`` reaches the floor
    the feedforward is the straight line of that slope (``delta1_floored``), so ``g`` is
    the floor there. `g_floor` is that floor (m/s) where the caller has it
    (:func:`feedforward_laws`), else :func:`lift_floor`."""
    e_lift = ref_now.lift - det.pts.y_peak
    g = lift_gain(m1, ff1(ref_next.lift))
    g_floor = lift_floor(s, m1) if g_floor is None else g_floor
    e_lift = e_lift / jnp.maximum(g, g_floor)  # m -> s of pulse width
    lag_ff = d1o_next
    at_limit = (lag_ff + state.i_lift <= s.lag_min) | (lag_ff + state.i_lift >= s.lag_max)
    held = at_limit & (jnp.sign(e_lift) == jnp.sign(state.i_lift))
    if s.smooth:
        i_lift, u_lift = _pi_weighted(state.i_lift, e_lift, s.kp_lift, s.ki_lift,
                                      s.windup_lift, state.q * (1.0 - held))
        both = q * state.q
    else:
        i_lift, u_lift = _pi(state.i_lift, e_lift, s.kp_lift, s.ki_lift, s.windup_lift,
                             ~state.closed | held)
        both = closed & state.closed
    shift = jnp.where(both, slope * (ref_next.lift - ref_now.lift), 0.0)
    shift = jnp.where(jnp.isfinite(shift), shift, 0.0)
    i_lift = jnp.clip(i_lift + shift, -s.windup_lift, s.windup_lift)
    u_lift = u_lift + shift
    lag_closed = jnp.clip(lag_ff + u_lift, s.lag_min, s.lag_max)
    return i_lift, lag_closed


def closing_command(s: IntakeSettings, state: ControllerState, ref_now: Reference,
                    det: _Detection, d2o_next):
    """Step 4, the closing timing: ``delta_2 = delta_2o(C_f2, y_ref) + dt_off + PI(e_close)``
    (s), solenoid 1 off at ``t_close_ref - delta_2``. **Returns** ``(i_close, delta2)``."""
    e_close = jnp.where(jnp.isfinite(ref_now.closing), det.pts.closing_time - ref_now.closing,
                        0.0)
    if s.smooth:
        i_close, u_close = _pi_weighted(state.i_close, e_close, s.kp_close, s.ki_close,
                                        s.windup_close, state.q)
    else:
        i_close, u_close = _pi(
            state.i_close, e_close, s.kp_close, s.ki_close, s.windup_close, ~state.closed
        )
    return i_close, d2o_next + det.dt_off + u_close


def opening_command(s: IntakeSettings, state: ControllerState, ref_now: Reference,
                    ref_next: Reference, det: _Detection):
    """Step 4, the opening timing: solenoid 1 on at ``t_open_ref - dt1 - PI(e_open)`` (s; 0
    without an opening reference), compensating the detected ``dt1`` (Sec. 3.5).
    **Returns** ``(i_open, t_on1)``."""
    has_open = jnp.isfinite(ref_next.opening)
    e_open = jnp.where(jnp.isfinite(ref_now.opening), det.pts.opening_time - ref_now.opening,
                       0.0)
    if s.smooth:
        i_open, u_open = _pi_weighted(state.i_open, e_open, s.kp_open, s.ki_open, s.windup_open,
                                      state.q)
    else:
        i_open, u_open = _pi(state.i_open, e_open, s.kp_open, s.ki_open, s.windup_open,
                             ~state.closed)
    on_closed = jnp.where(has_open, jnp.maximum(ref_next.opening - det.dt1 - u_open, 0.0), 0.0)
    return i_open, on_closed


def _off_command(s: IntakeSettings, ref_next: Reference, on_closed, lag_closed, delta2,
                 on_time_default):
    """Solenoid 1's off time (s): ``t_close_ref - delta_2``, or without a closing reference
    the default on-time after the on command; never before the lag plus ``lag_min``."""
    has_close = jnp.isfinite(ref_next.closing)
    off_closed = jnp.where(has_close, ref_next.closing - delta2, on_closed + on_time_default)
    return jnp.maximum(off_closed, on_closed + lag_closed + s.lag_min)


def _record(state: ControllerState, meas, det: _Detection, idf: _Identification,
            ff: _Feedforward, ref_now: Reference, ref_next: Reference, i_lift, slope, delta2):
    """The cycle's record: a dict of per-cycle scalars (SI)."""
    t_on1, t_off1, pts = state.cmd_on1, state.cmd_off1, det.pts
    return dict(
        closed=state.closed,
        lag=state.cmd_lag,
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
        c_f1=idf.c1,
        c_f2=idf.c2,
        lift_integral_s=i_lift,
        feedforward_slope=slope,
        rms_open=idf.opening.rms_error,
        rms_close=idf.closing.rms_error,
        dt1_detected=det.d1,
        dt2_detected=det.d2,
        dt1_lift=pts.t_start - t_on1,
        dt_off=pts.t_return - t_off1,
        delta1o_next=ff.d1o_next,
        delta1o_measured=ff.d1o_meas,
        delta1o_first_order=ff.d1o_first,
        delta2o_next=ff.d2o_next,
        delta2o_measured=ff.d2o_meas,
        delta2o_first_order=ff.d2o_first,
        delta2_next=jnp.where(jnp.isfinite(ref_next.closing), delta2, jnp.nan),
        delta2_measured=meas.true_closing - t_off1,
        supply_dev=meas.supply_dev,
        ok=idf.ok,
    )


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
    """One cycle of the controller: detect, identify, decide, command the next cycle (the
    steps of the module doc).

    **Arguments:** `settings`; `model` the estimator's level-two model (its ``c_f1``,
    ``c_f2`` are replaced by the estimates); `state` the :class:`ControllerState`; `t` the
    cycle's sample times (s); `meas` a :class:`~epvajax.intake.Measurement`; the reference
    :class:`Schedule`; the default solenoid-1 on-time (s) and the run's total cycles (for an
    even spread).

    **Returns:** ``(state, record)``, the record a dict of per-cycle scalars (SI).
    """
    s = settings
    det = detect_cycle(s, model, state, t, meas)
    idf = identify_cycle(s, model, state, t, meas, det)
    if s.smooth:
        good, n_cycles, closed, q, good_soft = detect_convergence_smooth(s, state, meas, idf)
    else:
        good, n_cycles, closed = detect_convergence(s, state, meas, idf)
        q, good_soft = closed.astype(jnp.float64), state.good_soft
    ref_now, ref_next, n_closed, per = select_references(schedule, state, closed, n_cycles,
                                                         n_total)
    m1, ff1, ff2, g_floor = feedforward_laws(s, model, idf.c1, idf.c2)
    ff = feedforwards(model, m1, ff1, ff2, idf.c1, idf.c2, ref_next, det)
    fe, slope = feedforward_slope(s, state, state.cmd_lag, det, ff.d1o_meas, idf.ok)
    i_lift, lag_closed = lift_command(s, state, m1, ff1, ref_now, ref_next, det, ff.d1o_next,
                                      closed, slope, q, g_floor)
    i_close, delta2 = closing_command(s, state, ref_now, det, ff.d2o_next)
    i_open, on_closed = opening_command(s, state, ref_now, ref_next, det)
    off_closed = _off_command(s, ref_next, on_closed, lag_closed, delta2, on_time_default)
    # the switch: the first closed-loop cycle is the one after the detector fires
    if s.smooth:  # the commands blended by the switch weight
        mix = lambda a, b: q * a + (1.0 - q) * b  # noqa: E731
    else:
        mix = lambda a, b: jnp.where(closed, a, b)  # noqa: E731
    new = ControllerState(
        c1=idf.c1, c2=idf.c2, closed=closed, good=good, n_cycles=n_cycles, n_closed=n_closed,
        q=q, good_soft=good_soft,
        per=per, i_lift=i_lift, i_close=i_close, i_open=i_open, fe=fe, dt1=det.dt1,
        dt2=det.dt2, dt1_lift=det.dt1_lift, dt_off=det.dt_off,
        cmd_lag=mix(lag_closed, s.lag_init),
        cmd_on1=mix(on_closed, 0.0),
        cmd_off1=mix(off_closed, on_time_default),
    )
    record = _record(state, meas, det, idf, ff, ref_now, ref_next, i_lift, slope, delta2)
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
