"""Model-based predictive lift control of the exhaust valve (Secs. 4.3.4, 4.4, 4.5, 5.4).

Each cycle, from the solenoid-1 command (t = 0), at every 40 us sample:

1. the sensor reads the lift plus white noise (sigma ``settings.noise``);
2. the Kalman estimator (4.29)-(4.30) of the segment of the current estimate gives
   (x_hat, v_hat) (or the plant's true state, for Fig 4.10's "known states");
3. the ICP (Sec. 4.3.2) predicts the state ``dt2`` ahead with the pulse still on;
4. the PDC (Sec. 4.3.1) gives the peak the valve would reach if the pulse ended there;
5. solenoid 2 is commanded at the first sample where that peak reaches the reference
   plus the PI trim (or at ``lag_max``), so the pulse ends ``dt2`` later.

With the level-one plant the controller's model (pulse, damping, stiffness) is identified
from the plant's open-loop lift response (:func:`identify_level_one`), and the PDC takes a
valve still creeping at its horizon to end where it is then (:func:`pdc_creep`).

Between cycles a PI on the measured peak (the maximum of the estimate over the window)
trims the reference: ``trim = kp e_n + ki sum e``, clamped to +-``trim_max`` with
conditional integration (no wind-up).

Everything is ``lax.scan``: samples within a cycle (the controlled window, then the rest
of the period with the plant alone), cycles within a run; a run vmaps over keys or
settings. Errors are measured against the plant's true, noise-free state: the Kalman
error over each cycle's prediction window (from the arrival of the solenoid-1 force at
``dt1``, when the estimator starts from the known rest state, to the solenoid-2 command),
the prediction error between the state predicted at t and the true state at t + dt2 over
the same window.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive
from ..units import MM, MS, P_ATM, PSI, rpm_to_period_s
from ..level_one import rest_state
from ..level_two import LevelTwoParams, level_two_params
from . import _plant_l1 as l1
from ._cylinder import (
    KINDS,
    CycleGas,
    blowdown_gas,
    chamber_gas,
    draw_chamber_drop,
    draw_p_evo,
    gas_state,
)
from ._kalman import DiscreteObserver, design_observer, observer_step
from ._piecewise import (
    BREAKS,
    SegmentModel,
    fit_segments,
    fit_segments_pressure,
    icp,
    icp_sampled,
    pdc,
    pdc_creep,
    pdc_sampled,
    transitions,
)
from ._plant import PlantState, Timing, plant_step
from ._settings import ExhaustSettings, replace_settings

_EPS_T = 1e-9
N_SUB = 2  # plant RK4 substeps per 40 us sample (20 us)
PLANTS = ("level_two", "level_one")
PREDICTORS = ("sampled", "closed_form")
FIT_PRESSURE_AFFINE = True  # F_b fit coefficients affine in the cycle's pressure
PDC_HORIZON = 10e-3  # s: a valve still rising this long after the pulse "never stops"
# level-one plant: its identified model is overdamped and peaks up to ~12 ms after the
# pulse (the level-one valve peaks 11-15 ms after solenoid 1); 40 ms is past any peak
PDC_HORIZON_L1 = 40e-3  # s


class ExhaustConfig(eqx.Module):
    """Everything one run needs (a pytree; the static fields choose the variant)."""

    params: object  # epvajax.Params
    p2: LevelTwoParams  # the level-two plant, and the controller's model of the actuator
    drive: Drive  # operating point (the level-one plant's supply, oil and on-time)
    settings: ExhaustSettings
    model: SegmentModel
    observers: DiscreteObserver  # stacked over the three segments (leading axis 3)
    period: jnp.ndarray
    on_time: jnp.ndarray
    omega: jnp.ndarray
    p_fit: jnp.ndarray  # Pa gauge: mean back pressure at t = 0 of the fitting cycles
    sens: jnp.ndarray  # (2, 3): d(p, q)/d(P_0/p_fit) of the fit (proportional: (p, q))
    kind: str = eqx.field(static=True)
    plant: str = eqx.field(static=True)  # "level_two" | "level_one"
    predictor: str = eqx.field(static=True)  # "sampled" | "closed_form" ICP and PDC
    source: str = eqx.field(static=True)  # "kalman" | "true"
    use_icp: bool = eqx.field(static=True)
    closed: bool = eqx.field(static=True)  # predictive firing (False: fixed lag)
    n_window: int = eqx.field(static=True)
    n_cycle: int = eqx.field(static=True)
    full_cycle: bool = eqx.field(static=True)
    scale_pressure: bool = eqx.field(static=True)  # scale F_b fit by this cycle's pressure
    n_dt1: int = eqx.field(static=True)  # samples to the first sample at or after dt1
    n_dt2: int = eqx.field(static=True)  # dt2 in samples
    n_pdc: int = eqx.field(static=True)  # PDC horizon in samples (sampled predictor)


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
    traces: dict


def _select_observer(obs: DiscreteObserver, j):
    return jax.tree_util.tree_map(lambda a: a[j], obs)


def _noise_free_gas(cfg: ExhaustConfig, draw):
    s, params = cfg.settings, cfg.params
    if cfg.kind == "blowdown":
        return blowdown_gas(draw, cfg.p2.dt1, cfg.omega, params, s)
    return chamber_gas(params, s, cfg.omega)


def _cycle(cfg: ExhaustConfig, carry, inputs):
    """One engine cycle. carry = (m_chamber, integ, trim, y_act); inputs = (ref, draw,
    lag_cmd, noise). ``y_act`` is the level-one actuator's states at the cycle start
    (carried from the end of the last period; unused by the level-two plant, which
    starts every cycle at rest)."""
    m_ch, integ, trim, y_act = carry
    ref, draw, lag_cmd, noise = inputs
    params, s, p2, model = cfg.params, cfg.settings, cfg.p2, cfg.model
    level_one = cfg.plant == "level_one"
    dt = s.dt
    gas: CycleGas = _noise_free_gas(cfg, draw)
    if cfg.kind == "blowdown":
        m0 = gas.m0
    else:
        m0 = m_ch - draw * s.chamber_volume / (params.gas_r * s.chamber_temp)
    z = jnp.zeros(())
    if level_one:
        st0 = l1.with_gas(l1.initial_state(params, cfg.drive, m0), y_act, m0)
    else:
        st0 = PlantState(x=z, v=z, m=m0, y_i=z, locked=jnp.asarray(False))
    # the back pressure before opening, read by the pressure transducer (Sec. 5.2.1)
    p_before = gas_state(cfg.kind, m0, z, gas, params, s)[0] - params.p_atm
    if cfg.scale_pressure:
        d_rel = p_before / cfg.p_fit - 1.0
        pq = (model.p + d_rel * cfg.sens[0], model.q + d_rel * cfg.sens[1])
        model = eqx.tree_at(lambda m: (m.p, m.q), model, pq)
        observers = _observers(model, s)
    else:
        observers = cfg.observers
    release = cfg.on_time + s.dt_off
    r_eff = ref + trim
    tr = transitions(model, dt) if cfg.predictor == "sampled" else None
    dt1, dt2 = p2.dt1, p2.dt2  # the controller's delays (the level-two plant's own)

    def sample(c, k):
        st, xhat, fired, t_fire = c
        t = k * dt
        if level_one:
            x_true, v_true = l1.lift(st)
            f_act = l1.air_force(st, params)
        else:
            x_true, v_true = st.x, st.v
            f_act = jnp.where((t >= dt1 - _EPS_T) & (t < t_fire + dt2 - _EPS_T), p2.f_air, 0.0)
        y = x_true + noise[k]
        active = t >= dt1 - _EPS_T
        xs, vs = (xhat[0], xhat[1]) if cfg.source == "kalman" else (x_true, v_true)
        if cfg.use_icp and cfg.predictor == "sampled":
            xq, vq = icp_sampled(tr, model, xs, vs, cfg.n_dt2)
        elif cfg.use_icp:
            xq, vq = icp(model, xs, vs, dt2)
        else:
            xq, vq = xs, vs
        if cfg.closed:
            if cfg.predictor == "sampled" and level_one:
                xpk = pdc_creep(tr, model, xq, vq, cfg.n_pdc)
            elif cfg.predictor == "sampled":
                xpk = pdc_sampled(tr, model, xq, vq, cfg.n_pdc)
            else:
                xpk, _ = pdc(model, xq, vq)
            hit = xpk >= r_eff
        else:
            hit = jnp.asarray(False)
        fire = ~fired & active & (hit | (t >= lag_cmd - _EPS_T))
        t_fire = jnp.where(fire, t, t_fire)
        by_pred = fire & hit
        fired = fired | fire
        tm = Timing(pulse_on=dt1, pulse_off=t_fire + dt2, release=release)
        if level_one:
            p_gas = l1.pressure(cfg.kind, t, st, gas, params, s)
            c1 = t < cfg.on_time - _EPS_T
            c2 = fired & (t >= t_fire - _EPS_T) & (t < t_fire + cfg.on_time - _EPS_T)
            st_new = l1.step(cfg.kind, st, t, dt, c1, c2, params, cfg.drive, gas, s)
        else:
            st_new, p_gas = plant_step(cfg.kind, st, t, dt, N_SUB, tm, p2, gas, params, s)
        # estimator: input force of the segment of the estimate over this sample
        tmid = t + 0.5 * dt
        pulse = (tmid >= tm.pulse_on) & (tmid < tm.pulse_off)
        j = model.index(xhat[0])
        _, q_j, _ = model.by_index(j)
        u = jnp.where(pulse, p2.f_air, 0.0) + p2.f_oil - p2.k_p * p2.delta_p - q_j
        # the pulse-on stiffness also after the pulse, as identified on the rise (an
        # observer of the post-pulse k_off read the level-one peak 0.3-0.9 mm low)
        xh_new = observer_step(_select_observer(observers, j), xhat, u, y)
        active_next = t + dt >= dt1 - _EPS_T
        xh_new = jnp.where(active_next, xh_new, jnp.zeros(2))
        out = dict(x=x_true, v=v_true, xhat=xhat[0], vhat=xhat[1], xpred=xq, vpred=vq,
                   p=p_gas, y=y, by_pred=by_pred, f_air=f_act)  # fmt: skip
        return (st_new, xh_new, fired, t_fire), out

    c0 = (st0, jnp.zeros(2), jnp.asarray(False), jnp.asarray(jnp.inf))
    (st_w, _, fired, t_fire), w = jax.lax.scan(sample, c0, jnp.arange(cfg.n_window))
    t_fire = jnp.where(fired, t_fire, jnp.inf)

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
        ks = jnp.arange(cfg.n_window, cfg.n_cycle)
        st_r, ys = l1.rest(cfg.kind, st_w, cfg.n_window * dt, cfg.period, ks * dt, cfg.on_time,
                           t_fire + cfg.on_time, params, cfg.drive, gas, s)  # fmt: skip
        p_r = jax.vmap(lambda t, y: l1.pressure(cfg.kind, t, l1.L1State(
            u=y / l1.SCALE, h=st_r.h, fail=st_r.fail), gas, params, s))(ks * dt, ys)  # fmt: skip
        traces["rest"] = dict(x=ys[:, l1.Y], p=p_r)
        peak = jnp.maximum(peak, jnp.max(ys[:, l1.Y]))
        m_end = st_r.u[-1] * l1.SCALE[-1]
        y_end = st_r.u[:-1] * l1.SCALE[:-1]
        failed = st_r.fail
    elif cfg.full_cycle:
        tm = Timing(pulse_on=dt1, pulse_off=t_fire + dt2, release=release)

        def rest(st, k):
            t = k * dt
            st2, p_gas = plant_step(cfg.kind, st, t, dt, N_SUB, tm, p2, gas, params, s)
            return st2, dict(x=st.x, p=p_gas)

        st_r, r = jax.lax.scan(rest, st_w, jnp.arange(cfg.n_window, cfg.n_cycle))
        traces["rest"] = r
        peak = jnp.maximum(peak, jnp.max(r["x"]))
        m_end = st_r.m
    if level_one and not cfg.full_cycle:  # the next cycle starts at rest
        y_end = y_act

    # errors over the prediction window [dt1, t_fire]
    tk = jnp.arange(cfg.n_window) * dt
    mask = (tk >= dt1 - _EPS_T) & (tk <= t_fire + _EPS_T)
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
    measured = jnp.max(w["xhat"]) if cfg.source == "kalman" else peak
    bp = w["p"][min(cfg.n_dt1, cfg.n_window - 1)] - params.p_atm

    # per-cycle PI on the measured peak (conditional integration)
    e = ref - measured
    integ_new = integ + e
    raw = s.kp * e + s.ki * integ_new
    sat = jnp.abs(raw) > s.trim_max
    integ_new = jnp.where(sat, integ, integ_new)
    trim_new = jnp.clip(s.kp * e + s.ki * integ_new, -s.trim_max, s.trim_max)
    if not cfg.closed:
        trim_new, integ_new = trim, integ

    out = CycleOut(
        reference=ref, trim=trim, peak=peak, measured_peak=measured, lag=t_fire,
        back_pressure=bp, kalman_err_x=ex, kalman_err_v=ev, pred_err_x=px, pred_err_v=pv,
        fired_by_prediction=jnp.any(w["by_pred"]), solver_failed=failed, traces=traces,
    )  # fmt: skip
    return (m_end, integ_new, trim_new, y_end), out


def _actuator_rest(cfg: ExhaustConfig):
    """The level-one actuator's states at rest (unused zeros for the level-two plant)."""

    if cfg.plant == "level_one":
        return rest_state(cfg.params, cfg.drive)
    return jnp.zeros(18)


def run(cfg: ExhaustConfig, references, key, lags=None):
    """Run len(references) cycles; returns a :class:`CycleOut` with a leading cycles axis.

    **Arguments:** `references` (m, shape (n,)), `key` a PRNG key (back-pressure draws and
    sensor noise), `lags` (s, shape (n,)) fixed solenoid-2 command times for the open-loop
    configuration (ignored in closed loop, where ``settings.lag_max`` is the fallback).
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
    m_ch0 = (cfg.params.p_atm + s.chamber_supply - 5.0 * PSI) * s.chamber_volume / (
        cfg.params.gas_r * s.chamber_temp
    )
    carry0 = (m_ch0, jnp.zeros(()), jnp.zeros(()), _actuator_rest(cfg))
    _, out = jax.lax.scan(lambda c, i: _cycle(cfg, c, i), carry0, (references, draws, lags, noise))
    return out


run_jit = eqx.filter_jit(run)


def run_with_draws(cfg: ExhaustConfig, references, draws, noise, lags, m_ch0):
    """As :func:`run` with explicit back-pressure draws (n,), noise (n, n_window), lags (n,)."""
    carry0 = (jnp.asarray(m_ch0), jnp.zeros(()), jnp.zeros(()), _actuator_rest(cfg))
    _, out = jax.lax.scan(lambda c, i: _cycle(cfg, c, i), carry0, (references, draws, lags, noise))
    return out


def make_config(
    params,
    settings: ExhaustSettings,
    *,
    rpm: float = 600.0,
    supply_psi: float = 120.0,
    oil_psi: float | None = None,
    kind: str = "blowdown",
    source: str = "kalman",
    use_icp: bool = True,
    closed: bool = True,
    full_cycle: bool = True,
    scale_pressure: bool = True,
    model: SegmentModel | None = None,
    p_fit: float | None = None,
    sens=None,
    fit: bool = True,
    plant: str = "level_two",
    actuator: LevelTwoParams | None = None,
    predictor: str = "sampled",
) -> ExhaustConfig:
    """Build a run configuration.

    ``plant``: ``"level_two"`` (the exhaust actuator of :mod:`._plant`) or ``"level_one"``
    (the chapter-2 model with the back pressure, :mod:`._plant_l1`). ``actuator``: the
    controller's level-two model of the actuator; by default the level-two plant's own
    parameters, and for the level-one plant the model reduction of its open-loop response
    (:func:`level_one_actuator` for dt1 and the starting pulse, then
    :func:`identify_level_one` on the lift response). ``predictor``: ``"sampled"`` (ICP and
    PDC by the exact per-segment one-sample transitions, :func:`._piecewise.icp_sampled`,
    ~1 us) or ``"closed_form"`` (:func:`._piecewise.icp` and :func:`._piecewise.pdc`).

    When ``model`` is None and ``fit`` is true, the segment model (Fig 4.18) is fitted from
    20 open-loop cycles of the same plant (:func:`fit_model`); ``p_fit`` is the gauge back
    pressure (Pa) the given model belongs to (the reference of the per-cycle scaling).
    """
    if kind not in KINDS:
        raise EpvaError(f"back pressure {kind!r} unknown; valid: {', '.join(KINDS)}")
    if plant not in PLANTS:
        raise EpvaError(f"plant {plant!r} unknown; valid: {', '.join(PLANTS)}")
    if predictor not in PREDICTORS:
        raise EpvaError(f"predictor {predictor!r} unknown; valid: {', '.join(PREDICTORS)}")
    if source not in ("kalman", "true"):
        raise EpvaError(f"state source {source!r} unknown; valid: kalman, true")
    if not (rpm > 0 and np.isfinite(rpm)):
        raise EpvaError(f"rpm must be > 0, got {rpm}")
    if not (0 < supply_psi <= 300):
        raise EpvaError(f"supply_psi must be in (0, 300] psi, got {supply_psi}")
    period = rpm_to_period_s(rpm)
    s = settings
    dt = float(s.dt)
    on_time = float(s.duty) * period
    n_window = int(round(float(s.window) / dt))
    n_cycle = int(round(period / dt))
    if n_window >= n_cycle:
        raise EpvaError(f"rpm {rpm}: the period ({period / MS:g} ms) is shorter than the "
                        f"controlled window ({float(s.window) / MS:g} ms)")  # fmt: skip
    if plant == "level_two":
        if float(s.lag_max) + float(params.dt2) + 2 * MS > float(s.window):
            raise EpvaError("settings: window must exceed lag_max + dt2 + 2 ms")
        if abs(float(params.dt2) / dt - round(float(params.dt2) / dt)) > 1e-6:
            raise EpvaError(f"params.dt2 must be a multiple of the {dt * 1e6:g} us sample period")
        for name in ("dt1", "dt2"):
            val = float(getattr(params, name)) / (dt / N_SUB)
            if abs(val - round(val)) > 1e-6:
                raise EpvaError(f"params.{name} must be a multiple of {dt / N_SUB * 1e6:g} us")
    oil = supply_psi if oil_psi is None else oil_psi
    drive = Drive(
        supply=jnp.asarray(P_ATM + supply_psi * PSI),
        oil=jnp.asarray(P_ATM + oil * PSI),
        period=jnp.asarray(period),
        on_time=jnp.asarray(on_time),
        lag=jnp.asarray(4.0 * MS),
    )
    if actuator is not None:
        p2 = actuator
    elif plant == "level_one":
        p2 = level_one_actuator(params, drive, s)
    else:
        p2 = level_two_params(params, drive, dt_off=s.dt_off)
    if plant == "level_one":  # the controller's delays on its sample grid
        p2 = eqx.tree_at(lambda m: (m.dt1, m.dt2), p2,
                         (jnp.round(p2.dt1 / dt) * dt, jnp.round(p2.dt2 / dt) * dt))  # fmt: skip
        if float(s.lag_max) + float(p2.dt2) + 2 * MS > float(s.window):
            s = replace_settings(s, window=float(s.lag_max + p2.dt2) + 3 * MS)
            n_window = int(round(float(s.window) / dt))
            if n_window >= n_cycle:
                raise EpvaError(f"rpm {rpm}: the period is shorter than the controlled window")
    omega = jnp.asarray(4.0 * np.pi / period)
    if model is None:
        model = _blank_model(p2, jnp.zeros(3), jnp.zeros(3))
    cfg = ExhaustConfig(
        params=params, p2=p2, drive=drive, plant=plant, predictor=predictor, settings=s,
        model=model,
        observers=_observers(model, s), period=jnp.asarray(period),
        on_time=jnp.asarray(on_time), omega=omega,
        p_fit=jnp.asarray(1.0 if p_fit is None else p_fit),
        sens=jnp.stack([model.p, model.q]) if sens is None else sens, kind=kind, source=source,
        use_icp=use_icp, closed=closed, n_window=n_window, n_cycle=n_cycle,
        full_cycle=full_cycle, scale_pressure=scale_pressure,
        n_dt1=int(np.ceil(float(p2.dt1) / dt - 1e-9)),
        n_dt2=int(round(float(p2.dt2) / dt)),
        n_pdc=int(round((PDC_HORIZON_L1 if plant == "level_one" else PDC_HORIZON) / dt)),
    )  # fmt: skip
    if fit and not np.any(np.asarray(model.q)):
        fitted, p_mean, sens = fit_model(cfg)
        cfg = eqx.tree_at(lambda c: (c.model, c.p_fit, c.sens), cfg, (fitted, p_mean, sens))
        cfg = eqx.tree_at(lambda c: c.observers, cfg, _observers(cfg.model, s))
        if plant == "level_one" and actuator is None:
            cfg = identify_level_one(cfg)
    return cfg


def level_one_actuator(params, drive: Drive, settings: ExhaustSettings, lift=9.0e-3,
                       back_psi=60.0):  # fmt: skip
    """The starting point of the controller's level-two model of the level-one actuator:
    its air pulse as the equivalent rectangular pulse (f_air over [dt1, lag + dt2)). It
    gives the controller's dt1 and the longest dt2 (which sizes the window);
    :func:`identify_level_one` then fits the model to the lift response.

    Open-loop level-one cycles on the chamber at ``back_psi``, solenoid 2 at lags 2-9 ms
    (0.25 ms apart); at the lag whose peak is nearest ``lift`` (the middle of the range
    the controller works in), from the air force on the piston ``F(t) = (P_p - P_atm) A_p``
    (Eq. 2.23): ``dt1`` and ``lag + dt2`` are where F crosses half its maximum (rising,
    then falling after the solenoid-2 command), and ``f_air`` is the pulse's impulse over
    that width (same impulse as the level-one pulse, so the chamber's expansion as the
    valve rises is in it, as the air fraction of the level-two reduction). The damping
    is the level-one piston's ``c_f``. The back pressure is not in this model: its
    piecewise fit comes from the plant's open-loop cycles (:func:`fit_model`).
    """
    s = replace_settings_chamber(settings, back_psi)
    p2 = level_two_params(params, drive, dt_off=s.dt_off, c_f1=params.c_f)
    cfg = make_config(params, s, rpm=120.0 / float(drive.period), kind="chamber",
                      closed=False, use_icp=False, source="true", fit=False, full_cycle=False,
                      scale_pressure=False, plant="level_one", actuator=p2,
                      supply_psi=float((drive.supply - P_ATM) / PSI),
                      oil_psi=float((drive.oil - P_ATM) / PSI))  # fmt: skip
    m0 = (params.p_atm + back_psi * PSI) * s.chamber_volume / (params.gas_r * s.chamber_temp)
    lags = jnp.arange(2.0, 9.0 + 1e-9, 0.25) * MS
    peaks, f_all, _, _ = _open_loop_batch(cfg, lags, m0, jnp.zeros(()))
    i = int(np.argmin(np.abs(np.asarray(peaks) - lift)))
    lag = float(lags[i])
    f = np.asarray(f_all[i])
    t = np.arange(f.size) * float(s.dt)
    half = 0.5 * f.max()
    i_on = int(np.argmax(f >= half))
    # the pulse ends after both its start and the solenoid-2 command (with the level-one
    # delays the command can come before the inlet port valve has opened)
    after = (t > max(lag, t[i_on])) & (f < half)
    if f.max() <= 0.0 or i_on == 0 or not after.any():
        raise EpvaError("level-one actuator: no complete air pulse inside the window at "
                        f"{float(peaks[i]) * 1e3:.2f} mm lift")  # fmt: skip
    i_off = int(np.argmax(after))
    # linear interpolation of the half crossings between samples
    t_on = t[i_on - 1] + (half - f[i_on - 1]) / (f[i_on] - f[i_on - 1]) * (t[i_on] - t[i_on - 1])
    t_off = t[i_off - 1] + (f[i_off - 1] - half) / (f[i_off - 1] - f[i_off]) * float(s.dt)
    impulse = float(np.trapezoid(f, t))
    return eqx.tree_at(lambda m: (m.dt1, m.dt2, m.f_air), p2,
                       (jnp.asarray(t_on), jnp.asarray(t_off - lag),
                        jnp.asarray(impulse / (t_off - t_on))))  # fmt: skip


@eqx.filter_jit
def _open_loop_batch(cfg, lags, m0, draw):
    """Open-loop single cycles at each of ``lags`` (noise-free, back-pressure draw ``draw``,
    chamber gas mass ``m0`` before the draw): (true peaks, air-force, lift and velocity
    traces over the window), each with a leading lags axis."""

    def one(lag):
        out = run_with_draws(cfg, jnp.zeros(1), jnp.reshape(draw, (1,)),
                             jnp.zeros((1, cfg.n_window)), lag[None], m0)  # fmt: skip
        w = out.traces["window"]
        return out.peak[0], w["f_air"][0], w["x"][0], w["v"][0]

    return jax.vmap(one)(lags)


# Identification of the controller's model of the level-one actuator (identify_level_one)
IDENT_STEP_MS = 0.24  # ms between the open-loop lags (~0.65 mm of peak lift per step)
IDENT_SPAN_MS = 3.0  # ms of lags after dt1: peaks ~6 to ~14 mm on the exhaust preset
IDENT_LIFT_MAX = 13.5e-3  # m: the working range 6-11 mm plus the PI trim's 2 mm and margin
IDENT_DT2_MIN = 1.0e-3  # s: shortest dt2 tried (the inlet port valve shuts ~1.5 ms after
# solenoid 2); the longest is the equivalent rectangle's, which sized the window
IDENT_REL_P = (-0.15, 0.0, 0.15)  # back pressures (relative to the fit's mean) identified
# at: about +-2 sigma of the EVO pressure (+-9 psi) and the chamber's 14.5 psi range
IDENT_W_ICP = 0.3  # weight of the ICP's state error against the peak error (both in mm)
# N/m: the least post-pulse segment stiffness K_off + p_j above 2 mm. The plant's valve
# stops at a peak that moves continuously with the pulse-end state; a segment with
# K <= 0 has no stable equilibrium (the model runs to the next break: a jump of ~1 mm in
# the predicted peak at 8 mm). 0: neutral at worst, the damping still stops the valve.
IDENT_K_OFF_MIN = 0.0


def _ident_predict(model: SegmentModel, s: ExhaustSettings, y, dt1, ks, n2, n_pdc):
    """What the loop computes at samples ``ks`` of a cycle whose measured lift is ``y``
    (noise-free, solenoid 2 not yet commanded): the Kalman estimate (as in :func:`_cycle`:
    from rest at dt1, the input force of the estimate's segment with the pulse on), the ICP
    over n2 samples, then the PDC. Returns (predicted peaks, ICP lifts) at ``ks``."""
    obs = _observers(model, s)
    dt = s.dt

    def step(xh, k):
        j = model.index(xh[0])
        _, q_j, _ = model.by_index(j)
        pulse = (k + 0.5) * dt >= dt1
        u = jnp.where(pulse, model.f_air, 0.0) + model.f_oil - model.k_p * model.delta_p - q_j
        xn = observer_step(_select_observer(obs, j), xh, u, y[k])
        xn = jnp.where((k + 1) * dt >= dt1 - _EPS_T, xn, jnp.zeros(2))
        return xn, xh

    _, xh = jax.lax.scan(step, jnp.zeros(2), jnp.arange(y.shape[0]))
    tr = transitions(model, dt)
    xq, vq = icp_sampled(tr, model, xh[ks, 0], xh[ks, 1], n2)
    return pdc_creep(tr, model, xq, vq, n_pdc), xq


_ident_predict_jit = jax.jit(_ident_predict, static_argnums=(6,))


def _lm(res, z0, lo, hi, iters=40):
    """Levenberg-Marquardt with a forward-difference Jacobian on box-bounded ``z``."""
    z = np.asarray(z0, float)
    r = res(z)
    cost = float(r @ r)
    lam = 1e-2
    for _ in range(iters):
        jac = np.stack([(res(z + 1e-5 * np.eye(z.size)[i]) - r) / 1e-5 for i in range(z.size)], 1)
        a = jac.T @ jac
        g = jac.T @ r
        while True:
            dz = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g)
            z_new = np.clip(z + dz, lo, hi)
            r_new = res(z_new)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                z, r, cost, lam = z_new, r_new, c_new, lam / 3.0
                break
            lam *= 4.0
            if lam > 1e8:
                return z, cost
        if np.max(np.abs(dz)) < 1e-6:
            break
    return z, cost


def _ident_data(cfg: ExhaustConfig):
    """The open-loop level-one cycles :func:`identify_level_one` fits: ``(ks, groups)``,
    the solenoid-2 command samples and, per back pressure of ``IDENT_REL_P``, ``(rel, y,
    peaks, xs, rows)``: the relative pressure before opening the loop scales the model by,
    the measured lift before any command, the true peaks of the cycles used, all cycles'
    lift traces and the indices of the cycles used (peaks <= ``IDENT_LIFT_MAX``)."""
    s, params, p2 = cfg.settings, cfg.params, cfg.p2
    dt = float(s.dt)
    ol = ExhaustConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                          "closed": False, "use_icp": False, "source": "true",
                          "scale_pressure": False, "full_cycle": True})  # fmt: skip
    n1 = int(np.ceil(float(p2.dt1) / dt - 1e-9))
    k_step = int(round(IDENT_STEP_MS * MS / dt))
    ks = n1 + k_step * np.arange(int(round(IDENT_SPAN_MS / IDENT_STEP_MS)) + 1)
    lags = jnp.asarray(ks * dt)
    groups = []  # per back pressure: (relative pressure, measured lift, peaks, lifts, rows)
    for rel in IDENT_REL_P:
        p_open = cfg.p_fit * (1.0 + rel)  # gauge Pa before opening
        if cfg.kind == "blowdown":  # the EVO pressure (gauge) is the draw
            draw, m0 = p_open, jnp.zeros(())
        else:  # the chamber opens at p_open (no draw)
            draw = jnp.zeros(())
            m0 = (params.p_atm + p_open) * s.chamber_volume / (params.gas_r * s.chamber_temp)
        peaks, _, xs, vs = _open_loop_batch(ol, lags, m0, draw)
        peaks, xs, vs = np.asarray(peaks), np.asarray(xs), np.asarray(vs)
        use = np.isfinite(peaks) & (peaks <= IDENT_LIFT_MAX)
        if use.sum() < 4:
            raise EpvaError("level-one identification: fewer than 4 open-loop cycles peak "
                            f"below {IDENT_LIFT_MAX * 1e3:g} mm")  # fmt: skip
        rows = np.nonzero(use)[0]
        # the model is scaled by the pressure before opening, as the loop reads it (t = 0:
        # in the cylinder, before EVO, the gas is compressed above the EVO pressure)
        gas = _noise_free_gas(cfg, draw)
        m_b = gas.m0 if cfg.kind == "blowdown" else m0
        p_b = gas_state(cfg.kind, m_b, jnp.zeros(()), gas, params, s)[0] - params.p_atm
        rel = float(p_b / cfg.p_fit - 1.0)
        # before its solenoid-2 command every cycle of a pressure is the same: the lift of
        # the latest-fired one is the measurement the estimator sees at all the lags
        groups.append((rel, xs[-1], peaks[rows], xs, rows))
    return ks, groups


def identify_level_one(cfg: ExhaustConfig) -> ExhaustConfig:
    """Identify the controller's level-two model of the level-one actuator from the
    plant's open-loop lift response (issue 5).

    The equivalent rectangular pulse of :func:`level_one_actuator` (the air force's
    half-width) mis-predicts the level-one lift: after the inlet shuts the trapped air keeps
    pushing (a tail of ~45 % of the pulse force, decaying as the piston moves) and the valve
    creeps to its peak 11-15 ms after solenoid 1, quasi-statically (damping-dominated)
    against a back pressure that falls with the lift (the fitted F_b slope is -57 to
    -68 kN/m below 8 mm, stronger than the spring). With the rectangle the model's peak
    from rest was ~21 mm at every lag (level-one: 6 to 13 mm) and the loop fired at dt1.

    Here, with the back-pressure fit of ``cfg.model`` fixed, six parameters are least
    squares (Levenberg-Marquardt, :func:`_lm`): ``f_air``; ``f_oil`` (the oil force plus the
    trapped-air tail that stays after the pulse); the damping ``c_f``; the stiffness ``K_p``
    with the pulse on (the spring plus the air forces' decrease with lift; the preload force
    ``K_p delta_p`` is kept, ``delta_p`` rescaled); the stiffness after the pulse
    ``k_off`` (the model's :attr:`SegmentModel.k_off`: once the inlet shuts the trapped air
    is a spring, and the plant's valve stops at a peak that moves continuously with the
    pulse-end state, so ``k_off`` is fitted as ``kappa >= 0`` above the floor that keeps
    ``k_off + p_j >= IDENT_K_OFF_MIN`` in the segments above 2 mm at every identified
    pressure; with one lumped stiffness K_p + p_2 was negative, -13 (chamber) to -46 kN/m
    (blowdown), and the predicted peak jumped by ~1 mm where the path crossed the 8 mm
    break); and a gain ``g`` on the F_b fit's pressure sensitivity ``cfg.sens`` (with the
    lumped stiffness the fit's own sensitivity moved the predicted peak about twice as much
    as the plant's peak moves with the pressure). The mass stays
    the valve's. The residual is what the loop computes against the plant: at each
    open-loop solenoid-2 command, the Kalman estimate (the model's own observer, redesigned
    with each trial, fed the noise-free lift), the ICP over dt2 and the PDC, minus that
    cycle's true peak; plus ``IDENT_W_ICP`` x the ICP's lift minus the true lift dt2 later.
    (Fitted on the true states instead, the model predicted well from them, but its
    observer's velocity lagged the plant's by up to 45 % early in the rise and the loop
    fired late.) The cycles: lags ``dt1`` to ``dt1 + IDENT_SPAN_MS`` every
    ``IDENT_STEP_MS``, at the back pressures ``IDENT_REL_P`` relative to the fitting
    cycles' mean, the model's F_b fit scaled to each as the loop scales it (by the pressure
    before opening), those peaking at or below ``IDENT_LIFT_MAX``. dt2 is chosen on the
    40 us grid between ``IDENT_DT2_MIN`` and the rectangle's dt2 (0.4 ms steps, then 80 us
    steps around the best).

    Returns the configuration with the identified ``p2``, model, observers and ``n_dt2``.
    """
    s, p2 = cfg.settings, cfg.p2
    dt = float(s.dt)
    ks, groups = _ident_data(cfg)
    scale = np.array([100.0, 100.0, 100.0, 1e4, 1.0, 1e4])  # N, N, N s/m, N/m, -, N/m
    lo = np.array([0.0, -2000.0, 1.0, 0.0, 0.0, 0.0]) / scale
    hi = np.array([3000.0, 3000.0, 5000.0, 3e5, 2.0, 3e5]) / scale
    preload = float(p2.k_p * p2.delta_p)
    rels = np.array([g[0] for g in groups])
    p_fit, dp_fit = np.asarray(cfg.model.p), np.asarray(cfg.sens[0])

    def k_floor(g):
        """The least post-pulse stiffness, k_off + p_j >= IDENT_K_OFF_MIN in the
        segments above 2 mm at every identified pressure (N/m)."""
        p_j = p_fit[None, 1:] + rels[:, None] * g * dp_fit[None, 1:]
        return IDENT_K_OFF_MIN - float(np.min(p_j))

    def model_of(th, rel=0.0):
        f_air, f_oil, c_f, k_p, g, kappa = th
        with np.errstate(divide="ignore"):  # a trial at the bound K_p = 0 gives a
            delta_p = np.float64(preload) / k_p  # non-finite residual: _lm rejects it
        m = cfg.model
        fields = {f: getattr(m, f) for f in m.__dataclass_fields__}
        vals = (f_air, f_oil, c_f, k_p, delta_p, kappa + k_floor(g))
        names = ("f_air", "f_oil", "c_f", "k_p", "delta_p", "k_off")
        fields.update({f: jnp.asarray(v) for f, v in zip(names, vals)})
        # as the loop scales the back-pressure fit to the cycle's pressure (_cycle)
        fields.update(p=m.p + rel * g * cfg.sens[0], q=m.q + rel * g * cfg.sens[1])
        return SegmentModel(**fields)

    n_pdc = int(round(PDC_HORIZON_L1 / dt))
    n2_lo, n2_hi = int(round(IDENT_DT2_MIN / dt)), int(round(float(p2.dt2) / dt))

    def fit(n2, z0):
        def res(z):
            out = []
            for rel, y, pk, xs, rows in groups:
                x_true = xs[rows, np.minimum(ks[rows] + n2, xs.shape[1] - 1)]
                xp, xq = _ident_predict_jit(model_of(z * scale, rel), s, y, p2.dt1,
                                            ks[rows], n2, n_pdc)  # fmt: skip
                xp = np.where(np.isfinite(xp), np.asarray(xp), 2.0 * IDENT_LIFT_MAX)
                out += [xp - pk, IDENT_W_ICP * (np.asarray(xq) - x_true)]
            return np.concatenate(out) / MM

        return _lm(res, np.clip(z0, lo, hi), lo, hi)

    z0 = np.array([float(p2.f_air), float(p2.f_oil) + 150.0, 300.0, 1e4, 1.0, 1e4]) / scale
    best = None
    # dt2: a coarse grid (0.4 ms), then the 40 us grid around its best
    for n2 in range(n2_lo, n2_hi + 1, 10):
        z, cost = fit(n2, z0)
        if best is None or cost < best[0]:
            best = (cost, n2, z)
    for n2 in range(max(n2_lo, best[1] - 8), min(n2_hi, best[1] + 8) + 1, 2):
        if n2 != best[1]:
            z, cost = fit(n2, best[2])
            if cost < best[0]:
                best = (cost, n2, z)
    best = (best[0], best[1], best[2] * scale)
    _, n2, th = best
    f_air, f_oil, c_f, k_p, g, _ = (jnp.asarray(v) for v in th)
    p2n = eqx.tree_at(lambda m: (m.f_air, m.f_oil, m.c_f1, m.k_p, m.delta_p, m.dt2), p2,
                      (f_air, f_oil, c_f, k_p, preload / k_p, jnp.asarray(n2 * dt)))  # fmt: skip
    model = model_of(th)
    return ExhaustConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                            "p2": p2n, "model": model, "observers": _observers(model, s),
                            "sens": g * cfg.sens, "n_dt2": n2})  # fmt: skip


def replace_settings_chamber(settings: ExhaustSettings, back_psi):
    """Settings of a chamber that opens at exactly ``back_psi`` every cycle."""
    return replace_settings(settings, chamber_var=0.0, chamber_supply=(back_psi + 5.0) * PSI)


def _blank_model(p2, p, q):
    return SegmentModel(
        mass=p2.mass, c_f=p2.c_f1, k_p=p2.k_p, delta_p=p2.delta_p, f_air=p2.f_air,
        f_oil=p2.f_oil, p=p, q=q, breaks=jnp.asarray(BREAKS),
    )  # fmt: skip


def _observers(model: SegmentModel, s: ExhaustSettings) -> DiscreteObserver:
    """The Kalman observers (4.29)-(4.30) of the three segments (pulse-on stiffness)."""
    ks = [model.k_p + model.p[j] for j in range(3)]
    obs = [
        # designed for at least 1 um of sensor noise, so a noise-free run stays well posed
        design_observer(model.mass, model.c_f, k, jnp.maximum(s.noise, 1e-6), s.dt,
                        s.kf_qx, s.kf_qv)
        for k in ks
    ]  # fmt: skip
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *obs)


# Pulse widths delta_1 of the 20 open-loop fitting cycles (4 each): lifts of ~6-13 mm on the
# default exhaust preset. The solenoid-2 lag is delta_1 + dt1 - dt2 (Sec. 3.3.1).
FIT_PULSES_MS = (3.1, 3.5, 3.9, 4.3, 4.7)


def fit_model(cfg: ExhaustConfig, key=None, pulses_ms=FIT_PULSES_MS, per_lag: int = 4):
    """Fit F_b(x) = p x + q (three segments) from open-loop cycles of the plant (Fig 4.18).

    Returns ``(model, p_mean, sens)``: the fitted model, the mean gauge back pressure (Pa)
    before opening over the fitting cycles (the reference of the per-cycle scaling) and
    the coefficients' sensitivity (2, 3) to the relative pressure P_0 / p_mean - 1
    (:func:`._piecewise.fit_segments_pressure`; with ``FIT_PRESSURE_AFFINE`` false, the
    proportional scaling (p, q)).

    Pools the (lift, force) samples of ``per_lag`` cycles at each of ``pulses_ms`` (20 cycles
    by default, as the thesis's 20), from the valve leaving the seat to its peak, with the
    plant's own cycle-to-cycle back-pressure variation.
    """
    key = jax.random.PRNGKey(1234) if key is None else key
    ol = ExhaustConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                          "closed": False, "use_icp": False, "source": "true",
                          "scale_pressure": False,
                          "full_cycle": cfg.kind == "chamber"})  # fmt: skip
    offset = float(cfg.p2.dt1) - float(cfg.p2.dt2)
    if cfg.plant == "level_one" and offset < 0.0:
        # the pulse outlasts the command by more than dt1: the shortest pulse starts
        # with the command at dt1 (the controller cannot fire earlier); widen from there
        offset = float(cfg.p2.dt1) - (pulses_ms[0] * MS)
    lags = jnp.repeat(jnp.asarray(pulses_ms) * MS + offset, per_lag)
    refs = jnp.zeros_like(lags)
    out = run_jit(ol, refs, key, lags)
    w = out.traces["window"]
    x, p = w["x"], w["p"]
    # samples from lift-off to the peak of each cycle
    kpk = jnp.argmax(x, axis=1)
    idx = jnp.arange(x.shape[1])[None, :]
    use = (x > 0.0) & (idx <= kpk[:, None])
    f = (p - cfg.params.p_atm) * jnp.pi * cfg.params.r_valve**2
    p0 = p[:, 0] - cfg.params.p_atm  # each cycle's pressure before opening
    p_mean = jnp.mean(p0)
    d = jnp.broadcast_to((p0 / p_mean - 1.0)[:, None], x.shape)
    if FIT_PRESSURE_AFFINE:
        pp, qq, p1, q1 = fit_segments_pressure(x, f, d, weights=use.astype(jnp.float64))
    else:
        pp, qq = fit_segments(x, f, weights=use.astype(jnp.float64))
        p1, q1 = pp, qq
    return eqx.tree_at(lambda m: (m.p, m.q), cfg.model, (pp, qq)), p_mean, jnp.stack([p1, q1])
