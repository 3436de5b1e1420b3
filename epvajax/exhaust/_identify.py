"""The controller's model of the plant: the back-pressure fit (Fig 4.18) and, on the
level-one plant, the identification of the actuator's model (4.10) from its open-loop lift
response (Secs. 4.3, 4.4).

- :func:`fit_model`: F_b(x) = p x + q in three segments from open-loop cycles of the plant;
- :func:`level_one_actuator`: the level-one air pulse as an equivalent rectangular pulse
  (dt1, the longest dt2, f_air), the starting point of
- :func:`identify_level_one`: least squares of the loop's own Kalman -> ICP -> PDC
  prediction against the plant's open-loop peaks, on :mod:`epvajax.lsq`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive
from ..level_two import level_two_params
from ..lsq import lm_init, lm_propose, lm_update
from ..units import MM, MS, P_ATM, PSI
from ._config import (
    EPS_T,
    PDC_HORIZON_L1,
    ExhaustConfig,
    assemble_config,
    chamber_settings,
    observers_for,
    open_loop_variant,
    operating_drive,
    select_observer,
    with_fields,
)
from ._cylinder import gas_state
from ._kalman import observer_step
from ._loop import noise_free_gas, open_loop_batch, run
from ._piecewise import SegmentModel, fit_segments, fit_segments_pressure, pdc_creep
from ._piecewise import icp_sampled, transitions
from ._settings import ExhaustSettings

FIT_PRESSURE_AFFINE = True  # F_b fit coefficients affine in the cycle's pressure
# Pulse widths delta_1 of the 20 open-loop fitting cycles (4 each): lifts of ~6-13 mm on the
# default exhaust preset. The solenoid-2 lag is delta_1 + dt1 - dt2 (Sec. 3.3.1).
FIT_PULSES_MS = (3.1, 3.5, 3.9, 4.3, 4.7)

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
# The identified parameters theta = (f_air, f_oil, c_f, K_p, g, kappa): their scales (the
# least squares works on theta / scale, all of order one) and box bounds
IDENT_SCALE = np.array([100.0, 100.0, 100.0, 1e4, 1.0, 1e4])  # N, N, N s/m, N/m, -, N/m
IDENT_LO = np.array([0.0, -2000.0, 1.0, 0.0, 0.0, 0.0]) / IDENT_SCALE
IDENT_HI = np.array([3000.0, 3000.0, 5000.0, 3e5, 2.0, 3e5]) / IDENT_SCALE
IDENT_FD_STEP = 1e-5  # forward-difference step of the Jacobian, in scaled units
IDENT_LM_LAMBDA0 = 1e-2  # initial damping
IDENT_LM_ITERS = 100  # most Levenberg-Marquardt steps (accepted or not) per dt2
IDENT_LM_XTOL = 1e-9  # stop once an accepted step is below this (scaled units, max norm)
IDENT_LM_LAMBDA_MAX = 1e10  # stop once the damping exceeds this (no descent step left)


def fit_model(cfg: ExhaustConfig, key=None, pulses_ms=FIT_PULSES_MS, per_lag: int = 4):
    """Fit F_b(x) = p x + q (three segments) from open-loop cycles of the plant (Fig 4.18).

    **Arguments:** `cfg` the configuration (its plant, back pressure and model), `key` a
    PRNG key (default 1234: the cycles' back-pressure draws), `pulses_ms` the pulse widths
    (ms) and `per_lag` cycles at each: the (lift, force) samples of all these cycles are
    pooled (20 cycles by default, as the thesis's 20), from the valve leaving the seat to
    its peak, with the plant's own cycle-to-cycle back-pressure variation.

    **Returns:** ``(model, p_mean, sens)``: the fitted model, the mean gauge back pressure
    (Pa) before opening over the fitting cycles (the reference of the per-cycle scaling) and
    the coefficients' sensitivity (2, 3) to the relative pressure P_0 / p_mean - 1
    (:func:`._piecewise.fit_segments_pressure`; with ``FIT_PRESSURE_AFFINE`` false, the
    proportional scaling (p, q)).
    """
    key = jax.random.PRNGKey(1234) if key is None else key
    ol = open_loop_variant(cfg, full_cycle=cfg.kind == "chamber")
    offset = float(cfg.p2.dt1) - float(cfg.p2.dt2)
    if cfg.plant == "level_one" and offset < 0.0:
        # the pulse outlasts the command by more than dt1: the shortest pulse starts
        # with the command at dt1 (the controller cannot fire earlier); widen from there
        offset = float(cfg.p2.dt1) - (pulses_ms[0] * MS)
    lags = jnp.repeat(jnp.asarray(pulses_ms) * MS + offset, per_lag)
    refs = jnp.zeros_like(lags)
    out = run(ol, refs, key, lags)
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


def _half_crossings(f, t, lag, dt):
    """The times the air force ``f`` crosses half its maximum, rising and then falling after
    the solenoid-2 command at ``lag`` (linear interpolation between samples), s."""
    half = 0.5 * f.max()
    i_on = int(np.argmax(f >= half))
    # the pulse ends after both its start and the solenoid-2 command (with the level-one
    # delays the command can come before the inlet port valve has opened)
    after = (t > max(lag, t[i_on])) & (f < half)
    if f.max() <= 0.0 or i_on == 0 or not after.any():
        return None
    i_off = int(np.argmax(after))
    t_on = t[i_on - 1] + (half - f[i_on - 1]) / (f[i_on] - f[i_on - 1]) * (t[i_on] - t[i_on - 1])
    t_off = t[i_off - 1] + (f[i_off - 1] - half) / (f[i_off - 1] - f[i_off]) * dt
    return t_on, t_off


def level_one_actuator(params, drive: Drive, settings: ExhaustSettings, lift=9.0e-3,
                       back_psi=60.0):  # fmt: skip
    """The starting point of the controller's level-two model of the level-one actuator:
    its air pulse as the equivalent rectangular pulse (f_air over [dt1, lag + dt2)).

    Open-loop level-one cycles on the chamber at ``back_psi`` (psi gauge), solenoid 2 at
    lags 2-9 ms (0.25 ms apart); at the lag whose peak is nearest ``lift`` (m; the middle of
    the range the controller works in), from the air force on the piston
    ``F(t) = (P_p - P_atm) A_p`` (Eq. 2.23): ``dt1`` and ``lag + dt2`` are where F crosses
    half its maximum (rising, then falling after the solenoid-2 command), and ``f_air`` is
    the pulse's impulse over that width (the chamber's expansion as the valve rises is in
    it, as the air fraction of the level-two reduction). The damping is the level-one
    piston's ``c_f``. The back pressure is not in this model: its piecewise fit comes from
    the plant's open-loop cycles (:func:`fit_model`).

    **Returns:** the :class:`epvajax.level_two.LevelTwoParams` with that dt1, dt2 (the
    longest :func:`identify_level_one` tries; it sizes the window) and f_air.
    """
    s = chamber_settings(settings, back_psi)
    p2 = level_two_params(params, drive, dt_off=s.dt_off, c_f1=params.c_f)
    rpm = 120.0 / float(drive.period)
    drive_cfg = operating_drive(rpm, float((drive.supply - P_ATM) / PSI),
                                float((drive.oil - P_ATM) / PSI), s)  # fmt: skip
    cfg = assemble_config(params, s, drive_cfg, p2, rpm=rpm, kind="chamber", plant="level_one",
                          predictor="sampled", source="true", use_icp=False, closed=False,
                          full_cycle=False, scale_pressure=False)  # fmt: skip
    m0 = (params.p_atm + back_psi * PSI) * s.chamber_volume / (params.gas_r * s.chamber_temp)
    lags = jnp.arange(2.0, 9.0 + 1e-9, 0.25) * MS
    peaks, f_all, _, _ = open_loop_batch(cfg, lags, m0, jnp.zeros(()))
    i = int(np.argmin(np.abs(np.asarray(peaks) - lift)))
    lag = float(lags[i])
    f = np.asarray(f_all[i])
    t = np.arange(f.size) * float(s.dt)
    cross = _half_crossings(f, t, lag, float(s.dt))
    if cross is None:
        raise EpvaError("level-one actuator: no complete air pulse inside the window at "
                        f"{float(peaks[i]) * 1e3:.2f} mm lift")  # fmt: skip
    t_on, t_off = cross
    impulse = float(np.trapezoid(f, t))
    return eqx.tree_at(lambda m: (m.dt1, m.dt2, m.f_air), p2,
                       (jnp.asarray(t_on), jnp.asarray(t_off - lag),
                        jnp.asarray(impulse / (t_off - t_on))))  # fmt: skip


def _ident_predict(model: SegmentModel, s: ExhaustSettings, y, dt1, ks, n2, n_pdc):
    """What the loop computes at samples ``ks`` of a cycle whose measured lift is ``y``
    (noise-free, solenoid 2 not yet commanded): the Kalman estimate (as the loop's: from
    rest at dt1, the input force of the estimate's segment with the pulse on), the ICP over
    n2 samples, then the PDC. Returns (predicted peaks, ICP lifts) at ``ks``, m."""
    obs = observers_for(model, s)
    dt = s.dt

    def step(xh, k):
        j = model.index(xh[0])
        _, q_j, _ = model.by_index(j)
        pulse = (k + 0.5) * dt >= dt1
        u = jnp.where(pulse, model.f_air, 0.0) + model.f_oil - model.k_p * model.delta_p - q_j
        xn = observer_step(select_observer(obs, j), xh, u, y[k])
        xn = jnp.where((k + 1) * dt >= dt1 - EPS_T, xn, jnp.zeros(2))
        return xn, xh

    _, xh = jax.lax.scan(step, jnp.zeros(2), jnp.arange(y.shape[0]))
    tr = transitions(model, dt)
    xq, vq = icp_sampled(tr, model, xh[ks, 0], xh[ks, 1], n2)
    return pdc_creep(tr, model, xq, vq, n_pdc), xq


_ident_predict_jit = jax.jit(_ident_predict, static_argnums=(6,))


def _fd_jacobian(res, z, r):
    """Forward-difference Jacobian of ``res`` at ``z`` (residuals ``r`` there), step
    :data:`IDENT_FD_STEP`. The residual is the sampled loop's prediction, piecewise smooth
    with small jumps on the 40 us grid, so a finite difference is used, not jax's."""
    eye = np.eye(z.size)
    return np.stack([(res(z + IDENT_FD_STEP * eye[i]) - r) / IDENT_FD_STEP
                     for i in range(z.size)], 1)  # fmt: skip


def least_squares_box(res, z0, lo, hi):
    """Minimise ``|res(z)|^2`` over the box ``lo <= z <= hi`` by Levenberg-Marquardt
    (:mod:`epvajax.lsq`: Marquardt's scaling, Nielsen's damping update) with a
    forward-difference Jacobian (:func:`_fd_jacobian`).

    Bounds: each proposed step is clipped to the box and its predicted reduction is that of
    the clipped step, so the gain ratio judges the step taken; a parameter at a bound stays
    there while the gradient pushes it out. Stops after :data:`IDENT_LM_ITERS` steps, an
    accepted step below :data:`IDENT_LM_XTOL` or a damping above
    :data:`IDENT_LM_LAMBDA_MAX`.

    **Arguments:** `res` a function of the scaled parameters returning a numpy residual
    vector, `z0` the start (clipped to the box), `lo`, `hi` the bounds.

    **Returns:** ``(z, cost)``: the solution and ``|res(z)|^2``.
    """
    z = np.clip(np.asarray(z0, float), lo, hi)
    r = res(z)
    state = lm_init(jnp.asarray(z), jnp.asarray(r), jnp.asarray(_fd_jacobian(res, z, r)),
                    lam0=IDENT_LM_LAMBDA0)  # fmt: skip
    for _ in range(IDENT_LM_ITERS):
        step, _ = lm_propose(state)
        u = np.asarray(state.u)
        z_new = np.clip(u + np.asarray(step), lo, hi)
        step = jnp.asarray(z_new - u)
        a = state.jac.T @ state.jac
        predicted = -(state.jac.T @ state.r) @ step - 0.5 * step @ (a @ step)
        r_new = res(z_new)
        state, rho = lm_update(state, step, predicted, jnp.asarray(r_new), state.jac)
        if rho > 1e-4 and np.isfinite(r_new @ r_new):  # accepted: the Jacobian there
            state = state._replace(jac=jnp.asarray(_fd_jacobian(res, z_new, r_new)))
            if float(jnp.max(jnp.abs(step))) < IDENT_LM_XTOL:
                break
        elif float(state.lam) > IDENT_LM_LAMBDA_MAX:
            break
    z = np.asarray(state.u)
    r = np.asarray(state.r)
    return z, float(r @ r)


def _ident_data(cfg: ExhaustConfig):
    """The open-loop level-one cycles :func:`identify_level_one` fits: ``(ks, groups)``,
    the solenoid-2 command samples and, per back pressure of ``IDENT_REL_P``, ``(rel, y,
    peaks, xs, rows)``: the relative pressure before opening the loop scales the model by,
    the measured lift before any command, the true peaks of the cycles used, all cycles'
    lift traces and the indices of the cycles used (peaks <= ``IDENT_LIFT_MAX``)."""
    s, params, p2 = cfg.settings, cfg.params, cfg.p2
    dt = float(s.dt)
    ol = open_loop_variant(cfg, full_cycle=True)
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
        peaks, _, xs, vs = open_loop_batch(ol, lags, m0, draw)
        peaks, xs, vs = np.asarray(peaks), np.asarray(xs), np.asarray(vs)
        use = np.isfinite(peaks) & (peaks <= IDENT_LIFT_MAX)
        if use.sum() < 4:
            raise EpvaError("level-one identification: fewer than 4 open-loop cycles peak "
                            f"below {IDENT_LIFT_MAX * 1e3:g} mm")  # fmt: skip
        rows = np.nonzero(use)[0]
        # the model is scaled by the pressure before opening, as the loop reads it (t = 0:
        # in the cylinder, before EVO, the gas is compressed above the EVO pressure)
        gas = noise_free_gas(cfg, draw)
        m_b = gas.m0 if cfg.kind == "blowdown" else m0
        p_b = gas_state(cfg.kind, m_b, jnp.zeros(()), gas, params, s)[0] - params.p_atm
        rel = float(p_b / cfg.p_fit - 1.0)
        # before its solenoid-2 command every cycle of a pressure is the same: the lift of
        # the latest-fired one is the measurement the estimator sees at all the lags
        groups.append((rel, xs[-1], peaks[rows], xs, rows))
    return ks, groups


class _IdentModel:
    """The trial models of :func:`identify_level_one`: theta = (f_air, f_oil, c_f, K_p, g,
    kappa) on ``cfg.model``'s back-pressure fit, the preload K_p delta_p kept and the
    post-pulse stiffness k_off = kappa + its floor (:meth:`k_floor`)."""

    def __init__(self, cfg: ExhaustConfig, rels):
        self.cfg = cfg
        self.preload = float(cfg.p2.k_p * cfg.p2.delta_p)
        self.rels = np.asarray(rels)
        self.p_fit, self.dp_fit = np.asarray(cfg.model.p), np.asarray(cfg.sens[0])

    def k_floor(self, g):
        """The least post-pulse stiffness, k_off + p_j >= IDENT_K_OFF_MIN in the
        segments above 2 mm at every identified pressure (N/m)."""
        p_j = self.p_fit[None, 1:] + self.rels[:, None] * g * self.dp_fit[None, 1:]
        return IDENT_K_OFF_MIN - float(np.min(p_j))

    def __call__(self, th, rel=0.0) -> SegmentModel:
        """The segment model of theta at the relative pressure ``rel`` (the F_b fit scaled as
        the loop scales it, by ``g`` times the fit's sensitivity)."""
        f_air, f_oil, c_f, k_p, g, kappa = th
        with np.errstate(divide="ignore"):  # a trial at the bound K_p = 0 gives a
            delta_p = np.float64(self.preload) / k_p  # non-finite residual: it is rejected
        m, sens = self.cfg.model, self.cfg.sens
        fields = {f: getattr(m, f) for f in m.__dataclass_fields__}
        vals = (f_air, f_oil, c_f, k_p, delta_p, kappa + self.k_floor(g))
        names = ("f_air", "f_oil", "c_f", "k_p", "delta_p", "k_off")
        fields.update({f: jnp.asarray(v) for f, v in zip(names, vals)})
        fields.update(p=m.p + rel * g * sens[0], q=m.q + rel * g * sens[1])
        return SegmentModel(**fields)


def _ident_residual(cfg: ExhaustConfig, model_of: _IdentModel, ks, groups, n2, n_pdc):
    """The residual (mm) of scaled parameters z at dt2 = n2 samples: per pressure, the
    predicted peak minus the true one at each command, then IDENT_W_ICP x the ICP's lift
    minus the true lift n2 samples later."""
    s, dt1 = cfg.settings, cfg.p2.dt1

    def res(z):
        out = []
        for rel, y, pk, xs, rows in groups:
            x_true = xs[rows, np.minimum(ks[rows] + n2, xs.shape[1] - 1)]
            xp, xq = _ident_predict_jit(model_of(z * IDENT_SCALE, rel), s, y, dt1, ks[rows],
                                        n2, n_pdc)  # fmt: skip
            xp = np.where(np.isfinite(xp), np.asarray(xp), 2.0 * IDENT_LIFT_MAX)
            out += [xp - pk, IDENT_W_ICP * (np.asarray(xq) - x_true)]
        return np.concatenate(out) / MM

    return res


def _best_dt2(fit, n2_lo, n2_hi, z0):
    """dt2 (samples) by the least cost: a coarse grid (0.4 ms), then the 80 us grid
    within 0.32 ms of its best, warm-started there. Returns (cost, n2, z)."""
    best = None
    for n2 in range(n2_lo, n2_hi + 1, 10):
        z, cost = fit(n2, z0)
        if best is None or cost < best[0]:
            best = (cost, n2, z)
    for n2 in range(max(n2_lo, best[1] - 8), min(n2_hi, best[1] + 8) + 1, 2):
        if n2 != best[1]:
            z, cost = fit(n2, best[2])
            if cost < best[0]:
                best = (cost, n2, z)
    return best


def identify_level_one(cfg: ExhaustConfig) -> ExhaustConfig:
    """Identify the controller's level-two model of the level-one actuator from the
    plant's open-loop lift response.

    The equivalent rectangular pulse of :func:`level_one_actuator` mis-predicts the
    level-one lift: after the inlet shuts the trapped air keeps pushing (a tail of ~45 % of
    the pulse force, decaying as the piston moves) and the valve creeps to its peak
    11-15 ms after solenoid 1, quasi-statically (damping-dominated) against a back pressure
    that falls with the lift.

    With the back-pressure fit of ``cfg.model`` fixed, six parameters are least squares
    (:func:`least_squares_box`): ``f_air``; ``f_oil`` (the oil force plus the trapped-air
    tail that stays after the pulse); the damping ``c_f``; the stiffness ``K_p`` with the
    pulse on (the preload ``K_p delta_p`` kept, ``delta_p`` rescaled); the stiffness after
    the pulse ``k_off`` (:attr:`SegmentModel.k_off`: the trapped air is a spring once the
    inlet shuts), fitted as ``kappa >= 0`` above the floor that keeps ``k_off + p_j >=
    IDENT_K_OFF_MIN`` in the segments above 2 mm at every identified pressure (a negative
    segment stiffness makes the predicted peak jump at the 8 mm break); and a gain ``g`` on
    the F_b fit's pressure sensitivity ``cfg.sens``. The mass stays the valve's.

    The residual is what the loop computes against the plant: at each open-loop solenoid-2
    command, the Kalman estimate (the model's own observer, redesigned with each trial, fed
    the noise-free lift), the ICP over dt2 and the PDC, minus that cycle's true peak; plus
    ``IDENT_W_ICP`` x the ICP's lift minus the true lift dt2 later. (Fitted on the true
    states, the model's observer lagged the plant's velocity early in the rise and the
    loop fired late.) The cycles: lags ``dt1`` to ``dt1 + IDENT_SPAN_MS`` every
    ``IDENT_STEP_MS``, at the back pressures ``IDENT_REL_P`` relative to the fitting
    cycles' mean, those peaking at or below ``IDENT_LIFT_MAX``. dt2 is chosen on the 40 us
    grid between ``IDENT_DT2_MIN`` and the rectangle's dt2 (:func:`_best_dt2`).

    **Returns:** the configuration with the identified ``p2``, model, observers, ``sens``
    and ``n_dt2``.
    """
    s, p2 = cfg.settings, cfg.p2
    dt = float(s.dt)
    ks, groups = _ident_data(cfg)
    model_of = _IdentModel(cfg, [g[0] for g in groups])
    n_pdc = int(round(PDC_HORIZON_L1 / dt))
    n2_lo, n2_hi = int(round(IDENT_DT2_MIN / dt)), int(round(float(p2.dt2) / dt))

    def fit(n2, z0):
        res = _ident_residual(cfg, model_of, ks, groups, n2, n_pdc)
        return least_squares_box(res, z0, IDENT_LO, IDENT_HI)

    z0 = np.array([float(p2.f_air), float(p2.f_oil) + 150.0, 300.0, 1e4, 1.0, 1e4]) / IDENT_SCALE
    _, n2, z = _best_dt2(fit, n2_lo, n2_hi, z0)
    th = z * IDENT_SCALE
    f_air, f_oil, c_f, k_p, g, _ = (jnp.asarray(v) for v in th)
    p2n = eqx.tree_at(lambda m: (m.f_air, m.f_oil, m.c_f1, m.k_p, m.delta_p, m.dt2), p2,
                      (f_air, f_oil, c_f, k_p, model_of.preload / k_p,
                       jnp.asarray(n2 * dt)))  # fmt: skip
    model = model_of(th)
    return with_fields(cfg, p2=p2n, model=model, observers=observers_for(model, s),
                       sens=g * cfg.sens, n_dt2=n2)  # fmt: skip
