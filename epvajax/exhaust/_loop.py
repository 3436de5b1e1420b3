"""Model-based predictive lift control of the exhaust valve: the real-time loop (Secs. 4.3.4,
4.4, 4.5, 5.4).

Each cycle, from the solenoid-1 command (t = 0), at every 40 us sample:

1. the sensor reads the lift plus white noise (sigma ``settings.noise``);
2. the Kalman estimator (4.29)-(4.30) of the segment of the current estimate gives
   (x_hat, v_hat) (or the plant's true state, for Fig 4.10's "known states");
3. the ICP (Sec. 4.3.2) predicts the state ``dt2`` ahead with the pulse still on
   (:func:`predict_pulse_end`);
4. the PDC (Sec. 4.3.1) gives the peak the valve would reach if the pulse ended there
   (:func:`predict_peak`);
5. solenoid 2 is commanded at the first sample where that peak reaches the reference
   plus the PI trim (or at ``lag_max``), so the pulse ends ``dt2`` later.

With the ``"table"`` feedforward (the bench's real-time scheme, Secs. 4.5 and 5.4) steps
3-5 are replaced by a lag looked up before the cycle: solenoid 2 is commanded at the
offline table's lag for the reference plus the PI trim (:func:`table_lag`).

With the level-one plant the PDC takes a valve still creeping at its horizon to end where
it is then (:func:`._piecewise.pdc_creep`).

Between cycles a PI on the measured peak (the maximum of the estimate over the window)
trims the reference: ``trim = kp e_n + ki sum e``, clamped to +-``trim_max`` with
conditional integration (no wind-up).

With ``cfg.smooth`` (off by default) the loop's hard decisions are smoothed so that it
is differentiable in its settings (``docs/TUNING.md``, "Exhaust"): the firing time
interpolated between the samples whose predicted peaks bracket the set point
(:func:`_fire_time`), the table's lag not rounded, the pulse and the solenoid-2 command
as the fraction of a substep or sample they cover.

Everything is ``lax.scan``: samples within a cycle (the controlled window, then the rest
of the period with the plant alone), cycles within a run; a run vmaps over keys or
settings. Errors are measured against the plant's true, noise-free state: the Kalman
error over each cycle's prediction window (from the arrival of the solenoid-1 force at
``dt1``, when the estimator starts from the known rest state, to the solenoid-2 command),
the prediction error between the state predicted at t and the true state at t + dt2 over
the same window.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..level_one import rest_state
from ..units import PSI
from . import _plant_l1 as l1
from ._config import EPS_T, N_SUB, ExhaustConfig, observers_for, select_observer
from ._cylinder import (
    CycleGas,
    blowdown_gas,
    chamber_gas,
    draw_chamber_drop,
    draw_p_evo,
    gas_state,
)
from ._kalman import DiscreteObserver, observer_step
from ._piecewise import (
    SegmentModel,
    Transitions,
    icp,
    icp_sampled,
    pdc,
    pdc_creep,
    pdc_sampled,
    transitions,
)
from ._plant import PlantState, Timing, plant_step


class CycleOut(eqx.Module):
    """Per-cycle results (SI)."""

    reference: jnp.ndarray
    trim: jnp.ndarray
    peak: jnp.ndarray  # true peak lift, m
    measured_peak: jnp.ndarray  # peak of the estimate, m
    lag: jnp.ndarray  # solenoid-2 command time from solenoid-1 command, s
    back_pressure: jnp.ndarray  # gauge Pa at dt1
    kalman_err_x: jnp.ndarray
    kalman_err_v: jnp.ndarray
    pred_err_x: jnp.ndarray
    pred_err_v: jnp.ndarray
    fired_by_prediction: jnp.ndarray
    solver_failed: jnp.ndarray  # level-one plant: a diffrax solve did not succeed
    closing: jnp.ndarray  # s from the solenoid-1 command (:func:`closing_time`)
    s1_off: jnp.ndarray  # s: the solenoid-1 off command
    traces: dict


class _CycleConsts(NamedTuple):
    """What every sample of one cycle's window shares."""

    model: SegmentModel  # scaled to the cycle's pressure
    observers: DiscreteObserver
    tr: Transitions | None  # the sampled predictor's transitions
    gas: CycleGas
    noise: jnp.ndarray  # (n_window,) sensor noise, m
    r_eff: jnp.ndarray  # m: the set point fired for, reference plus trim (ff_setpoint)
    lag_cmd: jnp.ndarray  # s: the fixed lag (open loop) or lag_max (fallback)
    release: jnp.ndarray  # s: solenoid-1 release, on_time + dt_off


def noise_free_gas(cfg: ExhaustConfig, draw) -> CycleGas:
    """The cycle's back-pressure gas constants: blowdown from the EVO pressure ``draw``
    (gauge Pa, Eqs. 4.6-4.8), or the chamber's (Sec. 5.2.1; its mass is the carried state)."""
    s, params = cfg.settings, cfg.params
    if cfg.kind == "blowdown":
        return blowdown_gas(draw, cfg.p2.dt1, cfg.omega, params, s)
    return chamber_gas(params, s, cfg.omega)


def _cycle_start(cfg: ExhaustConfig, m_ch, draw, y_act):
    """The cycle's gas, its mass before opening, the plant's initial state and the gauge
    back pressure before opening (what the transducer reads, Sec. 5.2.1)."""
    params, s = cfg.params, cfg.settings
    gas = noise_free_gas(cfg, draw)
    if cfg.kind == "blowdown":
        m0 = gas.m0
    else:
        m0 = m_ch - draw * s.chamber_volume / (params.gas_r * s.chamber_temp)
    z = jnp.zeros(())
    if cfg.plant == "level_one":
        st0 = l1.with_gas(l1.initial_state(params, cfg.drive, m0), y_act, m0)
    else:
        st0 = PlantState(x=z, v=z, m=m0, y_i=z, locked=jnp.asarray(False))
    p_before = gas_state(cfg.kind, m0, z, gas, params, s)[0] - params.p_atm
    return gas, m0, st0, p_before


def _cycle_model(cfg: ExhaustConfig, p_before):
    """The segment model and observers of this cycle: the F_b fit scaled to the pressure
    before opening, ``(p, q) + (P_0 / p_fit - 1) sens`` (Fig 4.18 per cycle), or as fitted."""
    model = cfg.model
    if not cfg.scale_pressure:
        return model, cfg.observers
    d_rel = p_before / cfg.p_fit - 1.0
    pq = (model.p + d_rel * cfg.sens[0], model.q + d_rel * cfg.sens[1])
    model = eqx.tree_at(lambda m: (m.p, m.q), model, pq)
    return model, observers_for(model, cfg.settings)


def _transitions_of(cfg: ExhaustConfig, model: SegmentModel, tr):
    if tr is None and cfg.predictor == "sampled":
        return transitions(model, cfg.settings.dt)
    return tr


def predict_pulse_end(cfg: ExhaustConfig, model: SegmentModel, x, v, tr=None):
    """The ICP (Sec. 4.3.2, Eq. 4.28): the state ``dt2`` ahead with the pulse still on.

    **Arguments:** `cfg` (its ``predictor`` and ``use_icp`` choose the method), `model` the
    segment model, `x` (m), `v` (m/s) the state now, `tr` the model's one-sample
    :class:`._piecewise.Transitions` (computed when None and the predictor is sampled).

    **Returns:** `(x, v)` in m and m/s: by ``cfg.n_dt2`` exact one-sample transitions
    (``"sampled"``), the closed form across the breaks (``"closed_form"``), or the state
    itself without the ICP.
    """
    if not cfg.use_icp:
        return x, v
    if cfg.predictor == "sampled":
        return icp_sampled(_transitions_of(cfg, model, tr), model, x, v, cfg.n_dt2)
    return icp(model, x, v, cfg.p2.dt2)


def predict_peak(cfg: ExhaustConfig, model: SegmentModel, x, v, tr=None):
    """The PDC (Sec. 4.3.1, Eq. 4.12): the peak lift (m) if the pulse ended at state (x, v).

    **Arguments:** as :func:`predict_pulse_end`. With the sampled predictor the valve is
    stepped for at most ``cfg.n_pdc`` samples; on the level-one plant a valve still rising
    then is taken to creep to where it is (:func:`._piecewise.pdc_creep`), on the level-two
    plant it never stops (+inf).

    **Returns:** the predicted peak, m.
    """
    if cfg.predictor == "sampled":
        tr = _transitions_of(cfg, model, tr)
        if cfg.plant == "level_one":
            return pdc_creep(tr, model, x, v, cfg.n_pdc)
        return pdc_sampled(tr, model, x, v, cfg.n_pdc)
    return pdc(model, x, v)[0]


def kalman_step(cfg: ExhaustConfig, model: SegmentModel, observers, xhat, y, pulse):
    """One sample of the Kalman estimator (Eqs. 4.29-4.30, discretised at dt).

    **Arguments:** `model` the segment model, `observers` its three stacked observers
    (:func:`._config.observers_for`), `xhat` the estimate (x m, v m/s), `y` the measured
    lift (m), `pulse` whether the air force acts over this sample (or, in the smooth
    loop, the fraction of the sample it acts over). The input force is that
    of the estimate's segment, ``f_air 1_pulse + f_oil - K_p delta_p - q_j`` (the actuator
    ``cfg.p2``), with the pulse-on stiffness also after the pulse, as identified on the rise
    (an observer of the post-pulse k_off read the level-one peak 0.3-0.9 mm low).

    **Returns:** the estimate one sample later.
    """
    p2 = cfg.p2
    j = model.index(xhat[0])
    _, q_j, _ = model.by_index(j)
    u = p2.f_air * pulse + p2.f_oil - p2.k_p * p2.delta_p - q_j
    return observer_step(select_observer(observers, j), xhat, u, y)


def _plant_output(cfg: ExhaustConfig, st, t, t_fire):
    """The plant's true lift (m), velocity (m/s) and air force (N) at sample time t."""
    p2 = cfg.p2
    if cfg.plant == "level_one":
        x_true, v_true = l1.lift(st)
        return x_true, v_true, l1.air_force(st, cfg.params)
    f_act = jnp.where((t >= p2.dt1 - EPS_T) & (t < t_fire + p2.dt2 - EPS_T), p2.f_air, 0.0)
    return st.x, st.v, f_act


def _overlap(t, dt, t_on, t_off):
    """The fraction of the sample [t, t + dt] inside [t_on, t_off] (smooth loop)."""
    return jnp.clip((jnp.minimum(t + dt, t_off) - jnp.maximum(t, t_on)) / dt, 0.0, 1.0)


def _plant_advance(cfg: ExhaustConfig, st, t, fired, t_fire, tm: Timing, gas):
    """The plant over one sample: the level-one solve with the solenoid commands held, or
    the level-two RK4 substeps. Returns the new state and the gas pressure (Pa abs) at t.
    In the smooth loop the solenoid-2 command over the sample is the fraction of it after
    ``t_fire`` (level one) and the air pulse that of each substep (level two)."""
    params, s, dt = cfg.params, cfg.settings, cfg.settings.dt
    if cfg.plant == "level_one":
        p_gas = l1.pressure(cfg.kind, t, st, gas, params, s)
        c1 = t < cfg.on_time - EPS_T
        c2 = fired & (t >= t_fire - EPS_T) & (t < t_fire + cfg.on_time - EPS_T)
        if cfg.smooth:
            c2 = _overlap(t, dt, t_fire, t_fire + cfg.on_time)
        st_new = l1.step(cfg.kind, st, t, dt, c1, c2, params, cfg.drive, gas, s,
                         forward=cfg.smooth)  # fmt: skip
        return st_new, p_gas
    return plant_step(cfg.kind, st, t, dt, N_SUB, tm, cfg.p2, gas, params, s,
                      smooth=cfg.smooth)  # fmt: skip


#: m: the smooth loop's cap on the firing margin (a PDC of +inf, "never stops", counts
#: as this far above the set point when the firing time is interpolated)
MARGIN_CAP = 20e-3


def _fire_time(cfg: ExhaustConfig, cc, t, g, g_prev, hit):
    """The solenoid-2 command time of a sample that fires, s. Real-time loop: the sample
    time t. Smooth loop, fired by prediction: ``t + (lead - lam) dt`` with ``lam =
    g / (g - g_prev)`` the linear interpolation of the firing margin g (predicted peak less
    set point) to its zero between this sample and the last: continuous in the settings (a
    one-sample-wide smoothing). ``lead`` is 1/2 on the level-two plant (on average the
    real-time loop's time) and 1 on the level-one plant, whose command must start within
    the deciding sample (on average half a sample, 20 us, later than the real-time loop).
    Smooth loop, fallback: the commanded lag itself (not rounded)."""
    if not cfg.smooth:
        return t
    gk = jnp.clip(g, -MARGIN_CAP, MARGIN_CAP)
    gp = jnp.clip(g_prev, -MARGIN_CAP, MARGIN_CAP)
    ok = (gp < 0.0) & (gk - gp > 0.0)
    lam = jnp.where(ok, gk / jnp.where(ok, gk - gp, 1.0), 0.0)
    # level two: the pulse ends dt2 after the command, so the command may sit half a sample
    # before the sample that decides it (unbiased); level one: the command starts in it
    lead = 1.0 if cfg.plant == "level_one" else 0.5
    return jnp.where(hit, t + (lead - lam) * cfg.settings.dt, jnp.maximum(t, cc.lag_cmd))


def _sample(cfg: ExhaustConfig, cc: _CycleConsts, c, k):
    """One 40 us sample of the window: measure, predict (ICP, PDC), fire, plant, estimate."""
    st, xhat, fired, t_fire, g_prev = c
    dt, dt1, dt2 = cfg.settings.dt, cfg.p2.dt1, cfg.p2.dt2
    t = k * dt
    x_true, v_true, f_act = _plant_output(cfg, st, t, t_fire)
    y = x_true + cc.noise[k]
    active = t >= dt1 - EPS_T
    xs, vs = (xhat[0], xhat[1]) if cfg.source == "kalman" else (x_true, v_true)
    xq, vq = predict_pulse_end(cfg, cc.model, xs, vs, cc.tr)
    if cfg.closed and cfg.feedforward == "predictive":
        g = predict_peak(cfg, cc.model, xq, vq, cc.tr) - cc.r_eff
        hit = g >= 0.0
    else:
        g, hit = jnp.asarray(-jnp.inf), jnp.asarray(False)
    late = t + dt > cc.lag_cmd + EPS_T if cfg.smooth else t >= cc.lag_cmd - EPS_T
    fire = ~fired & active & (hit | late)
    t_fire = jnp.where(fire, _fire_time(cfg, cc, t, g, g_prev, hit), t_fire)
    by_pred = fire & hit
    fired = fired | fire
    tm = Timing(pulse_on=dt1, pulse_off=t_fire + dt2, release=cc.release)
    st_new, p_gas = _plant_advance(cfg, st, t, fired, t_fire, tm, cc.gas)
    # estimator: input force of the segment of the estimate over this sample
    tmid = t + 0.5 * dt
    pulse = (tmid >= tm.pulse_on) & (tmid < tm.pulse_off)
    if cfg.smooth:
        pulse = _overlap(t, dt, tm.pulse_on, tm.pulse_off)
    xh_new = kalman_step(cfg, cc.model, cc.observers, xhat, y, pulse)
    xh_new = jnp.where(t + dt >= dt1 - EPS_T, xh_new, jnp.zeros(2))
    out = dict(x=x_true, v=v_true, xhat=xhat[0], vhat=xhat[1], xpred=xq, vpred=vq,
               p=p_gas, y=y, by_pred=by_pred, f_air=f_act)  # fmt: skip
    return (st_new, xh_new, fired, t_fire, g), out


def _rest_level_one(cfg: ExhaustConfig, st_w, t_fire, gas, s1_off=None):
    """The level-one plant over the rest of the period: one solve with the command edges
    (solenoid 1 off at ``s1_off``, default ``on_time``) as jump times. Returns (final
    state, rest traces)."""
    params, s, dt = cfg.params, cfg.settings, cfg.settings.dt
    s1_off = cfg.on_time if s1_off is None else s1_off
    ks = jnp.arange(cfg.n_window, cfg.n_cycle)
    st_r, ys = l1.rest(cfg.kind, st_w, cfg.n_window * dt, cfg.period, ks * dt, s1_off,
                       t_fire + cfg.on_time, params, cfg.drive, gas, s,
                       forward=cfg.smooth)  # fmt: skip
    p_r = jax.vmap(lambda t, y: l1.pressure(cfg.kind, t, l1.L1State(
        u=y / l1.SCALE, h=st_r.h, fail=st_r.fail), gas, params, s))(ks * dt, ys)  # fmt: skip
    return st_r, dict(x=ys[:, l1.Y], p=p_r)


def _rest_level_two(cfg: ExhaustConfig, st_w, t_fire, gas, release):
    """The level-two plant over the rest of the period, sample by sample."""
    dt, p2 = cfg.settings.dt, cfg.p2
    tm = Timing(pulse_on=p2.dt1, pulse_off=t_fire + p2.dt2, release=release)

    def rest(st, k):
        t = k * dt
        st2, p_gas = plant_step(cfg.kind, st, t, dt, N_SUB, tm, p2, gas, cfg.params,
                                cfg.settings, smooth=cfg.smooth)  # fmt: skip
        return st2, dict(x=st.x, p=p_gas)

    return jax.lax.scan(rest, st_w, jnp.arange(cfg.n_window, cfg.n_cycle))


def _cycle_end(cfg: ExhaustConfig, st_w, w, y_act, t_fire, gas, release, s1_off=None):
    """The peak over the cycle and the state the next cycle starts from: (peak, chamber gas
    mass, level-one actuator states, solver failed, traces); ``s1_off`` the solenoid-1 off
    command of the level-one rest solve (default ``on_time``)."""
    level_one = cfg.plant == "level_one"
    traces = dict(window=w)
    peak = jnp.max(w["x"])
    failed = jnp.asarray(False)
    if level_one:
        m_end = st_w.u[-1] * l1.SCALE[-1]
        y_end = st_w.u[:-1] * l1.SCALE[:-1]
        failed = st_w.fail
    else:
        m_end = st_w.m
        y_end = y_act
    if cfg.full_cycle and level_one:
        st_r, traces["rest"] = _rest_level_one(cfg, st_w, t_fire, gas, s1_off)
        peak = jnp.maximum(peak, jnp.max(traces["rest"]["x"]))
        m_end = st_r.u[-1] * l1.SCALE[-1]
        y_end = st_r.u[:-1] * l1.SCALE[:-1]
        failed = st_r.fail
    elif cfg.full_cycle:
        st_r, traces["rest"] = _rest_level_two(cfg, st_w, t_fire, gas, release)
        peak = jnp.maximum(peak, jnp.max(traces["rest"]["x"]))
        m_end = st_r.m
    if level_one and not cfg.full_cycle:  # the next cycle starts at rest
        y_end = y_act
    if cfg.chamber_recovered:
        m_end = nominal_chamber_mass(cfg)
    return peak, m_end, y_end, failed, traces


def _window_errors(cfg: ExhaustConfig, w, t_fire):
    """Max |error| over the prediction window [dt1, t_fire]: the Kalman estimate's (x, v)
    against the true state, and the ICP's against the true state dt2 later."""
    dt, dt1 = cfg.settings.dt, cfg.p2.dt1
    tk = jnp.arange(cfg.n_window) * dt
    mask = (tk >= dt1 - EPS_T) & (tk <= t_fire + EPS_T)
    ex = jnp.max(jnp.where(mask, jnp.abs(w["xhat"] - w["x"]), 0.0))
    ev = jnp.max(jnp.where(mask, jnp.abs(w["vhat"] - w["v"]), 0.0))
    n2 = cfg.n_dt2 if cfg.use_icp else 0
    if n2 > 0:
        x_sh = jnp.concatenate([w["x"][n2:], jnp.full((n2,), jnp.nan)])
        v_sh = jnp.concatenate([w["v"][n2:], jnp.full((n2,), jnp.nan)])
        m2 = mask & (jnp.arange(cfg.n_window) + n2 < cfg.n_window)
        px = jnp.max(jnp.where(m2, jnp.abs(w["xpred"] - x_sh), 0.0))
        pv = jnp.max(jnp.where(m2, jnp.abs(w["vpred"] - v_sh), 0.0))
    else:
        px = jnp.max(jnp.where(mask, jnp.abs(w["xpred"] - w["x"]), 0.0))
        pv = jnp.max(jnp.where(mask, jnp.abs(w["vpred"] - w["v"]), 0.0))
    return ex, ev, px, pv


def _pi_trim(cfg: ExhaustConfig, ref, measured, integ, trim):
    """The per-cycle PI on the measured peak with conditional integration: the next
    (integral, trim), trim clamped to +-trim_max; unchanged in open loop."""
    s = cfg.settings
    e = ref - measured
    integ_new = integ + e
    raw = s.kp * e + s.ki * integ_new
    sat = jnp.abs(raw) > s.trim_max
    integ_new = jnp.where(sat, integ, integ_new)
    trim_new = jnp.clip(s.kp * e + s.ki * integ_new, -s.trim_max, s.trim_max)
    if not cfg.closed:
        return integ, trim
    return integ_new, trim_new


def table_lag(cfg: ExhaustConfig, lift):
    """The solenoid-2 lag (s) of the offline table for the lift ``lift`` (m): linear
    interpolation in ``cfg.table_lift``/``cfg.table_lag``, held at the table's ends."""
    return jnp.interp(lift, cfg.table_lift, cfg.table_lag)


#: The valve counts as closed below this fraction of the cycle's peak (:func:`closing_time`).
CLOSING_FRACTION = 0.1


def closing_time(cfg: ExhaustConfig, traces, peak, s1_off):
    """The cycle's closing time, s from the solenoid-1 command: its first fall through
    :data:`CLOSING_FRACTION` of ``peak`` after the solenoid-1 off command ``s1_off``,
    interpolated between samples (a later bounce off the seat does not count); NaN where
    the rest of the period was not simulated (``full_cycle`` false) or the valve did not
    close."""
    if "rest" not in traces:
        return jnp.asarray(jnp.nan)
    x = jnp.concatenate([traces["window"]["x"], traces["rest"]["x"]])
    n = x.shape[0]
    dt = cfg.settings.dt
    thr = CLOSING_FRACTION * peak
    k = jnp.arange(n)
    below = (x < thr) & (k * dt >= s1_off) & (k > 0)
    first = jnp.min(jnp.where(below, k, n))
    x0, x1 = x[jnp.clip(first - 1, 0, n - 1)], x[jnp.clip(first, 0, n - 1)]
    frac = jnp.where(x0 > x1, (x0 - thr) / (x0 - x1), 1.0)
    t = (first - 1 + jnp.clip(frac, 0.0, 1.0)) * dt
    return jnp.where(first < n, t, jnp.nan)


def s1_off_command(cfg: ExhaustConfig, ref):
    """The solenoid-1 off command, s: at ``on_time``, or, with a closing reference,
    delta_2(ref) before it on the sample grid (the predetermined delta_2 per lift, L987)."""
    if cfg.closing_ref is None:
        return cfg.on_time
    dt = cfg.settings.dt
    delta2 = jnp.interp(ref, cfg.table_lift, cfg.table_delta2)
    return jnp.round((cfg.closing_ref - delta2) / dt) * dt


def _cycle(cfg: ExhaustConfig, carry, inputs):
    """One engine cycle. carry = (m_chamber, integ, trim, y_act); inputs = (ref, draw,
    lag_cmd, noise). ``y_act`` is the level-one actuator's states at the cycle start
    (carried from the end of the last period; unused by the level-two plant, which
    starts every cycle at rest)."""
    m_ch, integ, trim, y_act = carry
    ref, draw, lag_cmd, noise = inputs
    gas, _, st0, p_before = _cycle_start(cfg, m_ch, draw, y_act)
    model, observers = _cycle_model(cfg, p_before)
    s1_off = s1_off_command(cfg, ref)
    release = s1_off + cfg.settings.dt_off
    tr = transitions(model, cfg.settings.dt) if cfg.predictor == "sampled" else None
    r_eff = cfg.settings.ff_setpoint(ref + trim)
    if cfg.closed and cfg.feedforward == "table":  # commanded on the sample grid
        dt = cfg.settings.dt
        lag_cmd = table_lag(cfg, r_eff)
        lag_cmd = lag_cmd if cfg.smooth else jnp.round(lag_cmd / dt) * dt
    cc = _CycleConsts(model=model, observers=observers, tr=tr, gas=gas, noise=noise,
                      r_eff=r_eff, lag_cmd=lag_cmd, release=release)  # fmt: skip
    c0 = (st0, jnp.zeros(2), jnp.asarray(False), jnp.asarray(jnp.inf), jnp.asarray(-jnp.inf))
    (st_w, _, fired, t_fire, _), w = jax.lax.scan(
        lambda c, k: _sample(cfg, cc, c, k), c0, jnp.arange(cfg.n_window)
    )
    t_fire = jnp.where(fired, t_fire, jnp.inf)
    peak, m_end, y_end, failed, traces = _cycle_end(cfg, st_w, w, y_act, t_fire, gas, release,
                                                    s1_off)
    ex, ev, px, pv = _window_errors(cfg, w, t_fire)
    measured = jnp.max(w["xhat"]) if cfg.source == "kalman" else peak
    bp = w["p"][min(cfg.n_dt1, cfg.n_window - 1)] - cfg.params.p_atm
    integ_new, trim_new = _pi_trim(cfg, ref, measured, integ, trim)
    out = CycleOut(
        reference=ref, trim=trim, peak=peak, measured_peak=measured, lag=t_fire,
        back_pressure=bp, kalman_err_x=ex, kalman_err_v=ev, pred_err_x=px, pred_err_v=pv,
        fired_by_prediction=jnp.any(w["by_pred"]), solver_failed=failed, traces=traces,
        closing=closing_time(cfg, traces, peak, s1_off), s1_off=s1_off,
    )  # fmt: skip
    return (m_end, integ_new, trim_new, y_end), out


def _actuator_rest(cfg: ExhaustConfig):
    """The level-one actuator's states at rest (unused zeros for the level-two plant)."""
    if cfg.plant == "level_one":
        return rest_state(cfg.params, cfg.drive)
    return jnp.zeros(18)


def run_with_draws(cfg: ExhaustConfig, references, draws, noise, lags, m_ch0) -> CycleOut:
    """Run len(references) cycles with given random inputs (Secs. 4.4, 5.4).

    **Arguments:** `references` (m, (n,)), `draws` (n,) the back-pressure draws (blowdown:
    the gauge EVO pressure, Pa; chamber: the drop below the recovered pressure, Pa), `noise`
    (m, (n, n_window)) the sensor noise, `lags` (s, (n,)) the solenoid-2 command times
    (open loop; the lag_max fallback in closed loop), `m_ch0` (kg) the chamber's gas mass
    at the start (unused by the blowdown).

    **Returns:** the :class:`CycleOut` with a leading cycles axis.
    """
    carry0 = (jnp.asarray(m_ch0), jnp.zeros(()), jnp.zeros(()), _actuator_rest(cfg))
    _, out = jax.lax.scan(lambda c, i: _cycle(cfg, c, i), carry0, (references, draws, lags, noise))
    return out


def nominal_chamber_mass(cfg: ExhaustConfig):
    """The chamber's gas mass (kg) at its recovered pressure, 5 psi below its supply (the
    state a run starts from; unused by the blowdown)."""
    s = cfg.settings
    p = cfg.params.p_atm + s.chamber_supply - 5.0 * PSI
    return p * s.chamber_volume / (cfg.params.gas_r * s.chamber_temp)


@eqx.filter_jit
def run(cfg: ExhaustConfig, references, key, lags=None) -> CycleOut:
    """Run len(references) cycles of the loop (jitted; the configuration's static fields
    choose the variant, so one compile per variant and shape).

    **Arguments:** `cfg` the :class:`ExhaustConfig`, `references` (m, shape (n,)), `key` a
    PRNG key (the back-pressure draws, :func:`._cylinder.draw_p_evo` or
    :func:`._cylinder.draw_chamber_drop`, and the sensor noise), `lags` (s, shape (n,))
    fixed solenoid-2 command times for the open-loop configuration (ignored in closed loop,
    where ``settings.lag_max`` is the fallback).

    **Returns:** a :class:`CycleOut` with a leading cycles axis.
    """
    s = cfg.settings
    references = jnp.asarray(references, dtype=jnp.float64)
    n = references.shape[0]
    k1, k2 = jax.random.split(key)
    if cfg.kind == "blowdown":
        draws = draw_p_evo(k1, n, s)
    else:
        draws = draw_chamber_drop(k1, n, s)
    noise = s.noise * jax.random.normal(k2, (n, cfg.n_window), dtype=jnp.float64)
    if lags is None or cfg.closed:
        lags = jnp.full((n,), 1.0) * s.lag_max
    m_ch0 = nominal_chamber_mass(cfg)
    carry0 = (m_ch0, jnp.zeros(()), jnp.zeros(()), _actuator_rest(cfg))
    _, out = jax.lax.scan(lambda c, i: _cycle(cfg, c, i), carry0, (references, draws, lags, noise))
    return out



@eqx.filter_jit
def run_single_cycles(cfg: ExhaustConfig, references, lags, m_chamber, draws=None, noise=None,
                      closing: bool = False):  # fmt: skip
    """Independent single cycles, one per lane, vmapped and jitted (:func:`run_with_draws`
    of one cycle each).

    **Arguments:** `cfg`, `references` (m, (n,)), `lags` (s, (n,)) the solenoid-2 commands
    (open loop; the fallback in closed loop), `m_chamber` (kg) the chamber's gas mass before
    the draw, `draws` (n,) the back-pressure draws (None: 0), `noise` (m, (n, n_window)) the
    sensor noise (None: noise-free), `closing` (static) also return the closing times.

    **Returns:** `(peaks, lags)`: the true peak lift (m) and the solenoid-2 command time (s)
    of each cycle; with `closing`, `(peaks, lags, closings)` (s, :func:`closing_time`).
    """
    n = references.shape[0]
    if noise is None:
        noise = jnp.zeros((n, cfg.n_window))

    def one(r, lag, nz, d):
        d = jnp.zeros(1) if d is None else d[None]
        out = run_with_draws(cfg, r[None], d, nz[None], lag[None], m_chamber)
        if closing:
            return out.peak[0], out.lag[0], out.closing[0]
        return out.peak[0], out.lag[0]

    return jax.vmap(one)(references, lags, noise, draws)



@eqx.filter_jit
def open_loop_batch(cfg: ExhaustConfig, lags, m0, draw):
    """Open-loop single cycles at each of ``lags`` (noise-free, back-pressure draw ``draw``,
    chamber gas mass ``m0`` before the draw): (true peaks, air-force, lift and velocity
    traces over the window), each with a leading lags axis."""

    def one(lag):
        out = run_with_draws(cfg, jnp.zeros(1), jnp.reshape(draw, (1,)),
                             jnp.zeros((1, cfg.n_window)), lag[None], m0)  # fmt: skip
        w = out.traces["window"]
        return out.peak[0], w["f_air"][0], w["x"][0], w["v"][0]

    return jax.vmap(one)(lags)
