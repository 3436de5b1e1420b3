"""Cycle-to-cycle variation calibrated to the bench (Tables 5.1, 5.2), and the estimator
model for the level-one plant.

**The mix.** The thesis's closed loop cut the worst 3 sigma of the peak lift by about 45 %
at 1200 rpm and 29 % at 5000 rpm (Tables 5.1/5.5, 5.2/5.7). A once-per-cycle integrator
cannot remove variation that is new every cycle (it even amplifies it, by
``2/(2 - a)`` in variance for a loop gain ``a``), only the slowly varying part. So the bench
had a correlated part. We take:

- correlated: the supply pressure as an AR(1) per cycle with ``rho = 0.95`` (a correlation
  time of 20 cycles, 2 s at 1200 rpm: a regulator hunting and the supply plenum, which the
  thesis names for its 5000 rpm undershoot);
- independent: solenoid delay jitter, equal on both solenoids, and 15 um of sensor noise.

The share of the correlated part in the open-loop variance of the peak lift is 80 % at
1200 rpm and 60 % at 5000 rpm: what a loop gain of ~0.5 needs to give the thesis's
reductions (variance ratio 0.30 = 0.2 x 4/3 + residual, and 0.50 = 0.4 x 4/3 + residual).
The total is set to the middle of the bench's range of 3 sigma over its five data groups:
0.65 mm at 1200 rpm (Table 5.1: 0.44-0.86), 0.40 mm at 5000 rpm (Table 5.2: 0.17-0.63).

The sigmas are computed by :func:`calibrate_variation` from the level-one plant's own
sensitivities of the peak lift to the supply pressure and to each solenoid's delay, at the
lag that gives 9 mm open loop, so they follow the preset (``epvajax control intake
--plant level_one`` calls it; ``experiments/ch5_intake_calibrate.py`` prints it).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._operating import OperatingPoint
from .._units import BENCH_DT, MS, PSI, rpm_to_period_s
from ._plant import Variation

#: Sensor noise of the laser displacement sensor, m (1 sigma; issue: 10-20 um).
SENSOR_NOISE = 15e-6
#: Per-cycle correlation of the supply deviation.
SUPPLY_RHO = 0.95
#: Target open-loop 3 sigma of the peak lift (m) and correlated share of its variance.
TARGETS = {1200.0: (0.65e-3, 0.80), 5000.0: (0.40e-3, 0.60)}

def mix_sigmas(s_supply, s_dt1, s_dt2, three_sigma, share):
    """Supply and jitter sigmas for a target 3 sigma and correlated share.

    ``s_supply`` m/Pa, ``s_dt1``, ``s_dt2`` m/s: sensitivities of the peak lift.
    """
    var = (three_sigma / 3.0) ** 2
    sig_p = jnp.sqrt(share * var) / jnp.abs(s_supply)
    sig_j = jnp.sqrt((1.0 - share) * var / (s_dt1**2 + s_dt2**2))
    return float(sig_p), float(sig_j)


def calibrate_variation(params, rpm: float, *, supply_psi=80.0, oil_psi=90.0, duty=0.25,
                        lift=9e-3, target=None):
    """Calibrate the level-one plant's variation at ``rpm`` to the bench (see module doc).

    Finds the lag at which the level-one model peaks at ``lift`` (bisection), measures the
    peak's sensitivity to the supply pressure and to each solenoid's delay (central
    differences), and splits the target 3 sigma (``TARGETS``, interpolated in rpm, or
    ``target = (three_sigma_m, correlated_share)``) between them.

    **Returns:** ``(Variation, info)``; ``info`` holds the lag (s), the sensitivities and the
    sigmas.
    """
    import jax

    from .. import rest_state, simulate_cycle
    from .._operating import Drive

    if target is None:
        (t_lo, s_lo), (t_hi, s_hi) = TARGETS[1200.0], TARGETS[5000.0]
        w = min(max((rpm - 1200.0) / 3800.0, 0.0), 1.0)
        target = ((1 - w) * t_lo + w * t_hi, (1 - w) * s_lo + w * s_hi)
    period_ms = rpm_to_period_s(rpm) / MS
    n = int(round(period_ms * MS / BENCH_DT))
    base = OperatingPoint(supply_psi, period_ms, duty, 0.1 * duty * period_ms,
                          oil_psi=oil_psi).drive()
    y0 = rest_state(params, base)
    sim = jax.jit(simulate_cycle, static_argnums=3)

    def drive(**kw):
        f = {k: getattr(base, k) for k in ("supply", "oil", "period", "on_time", "lag")}
        f.update({k: jnp.float64(v) for k, v in kw.items()})
        return Drive(**f)

    def peak(**kw):
        tr, _ = sim(params, drive(**kw), y0, n)
        return float(jnp.nanmax(tr.lift))

    lo, hi = 0.3e-3, float(base.on_time) - 0.3e-3
    for _ in range(13):
        mid = 0.5 * (lo + hi)
        if peak(lag=mid) < lift:
            lo = mid
        else:
            hi = mid
    lag = 0.5 * (lo + hi)
    on = float(base.on_time)
    dp, dj = 0.5 * PSI, 50e-6  # Pa (half a psi), s
    sup = float(base.supply)
    s_sup = (peak(lag=lag, supply=sup + dp) - peak(lag=lag, supply=sup - dp)) / (2 * dp)
    # solenoid 1 later by j: lag - j and on-time - j; solenoid 2 later by j: lag + j
    s_j1 = (peak(lag=lag - dj, on_time=on - dj) - peak(lag=lag + dj, on_time=on + dj)) / (2 * dj)
    s_j2 = (peak(lag=lag + dj) - peak(lag=lag - dj)) / (2 * dj)
    sig_p, sig_j = mix_sigmas(s_sup, s_j1, s_j2, target[0], target[1])
    f = lambda x: jnp.float64(x)  # noqa: E731
    var = Variation(supply_sigma=f(sig_p), supply_rho=f(SUPPLY_RHO), dt1_sigma=f(sig_j),
                    dt2_sigma=f(sig_j), noise=f(SENSOR_NOISE), current_noise=f(0.005))
    info = dict(lag=lag, peak=peak(lag=lag), d_peak_d_supply=s_sup, d_peak_d_dt1=s_j1,
                d_peak_d_dt2=s_j2, three_sigma_target=target[0], correlated_share=target[1],
                supply_sigma=sig_p, jitter_sigma=sig_j)
    return var, info


def level_one_model(params, rpm, supply_psi, oil_psi, duty, lag_ms):
    """The estimator's level-two model for the level-one plant: model reduction of one
    nominal level-one cycle at the open-loop operating point.

    **Returns:** ``(model, info)``: the reduced :class:`LevelTwoParams` and a dict with the
    reduction (``rms`` m, fitted values) and ``pulse_end_extra`` (s): the reduced ``dt2``
    minus the delay the current detector sees on the level-one coil (the port valve and the
    chamber's expansion lag the solenoid-2 armature).
    """
    import jax

    from .. import rest_state, simulate_cycle
    from ..level_two import reduce_level_one

    period_ms = rpm_to_period_s(rpm) / MS
    d = OperatingPoint(supply_psi, period_ms, duty, lag_ms, oil_psi=oil_psi).drive()
    n = int(round(period_ms * MS / BENCH_DT))
    tr, _ = jax.jit(simulate_cycle, static_argnums=3)(params, d, rest_state(params, d), n)
    t = jnp.where(jnp.isfinite(tr.lift), tr.t, 0.0)
    red = reduce_level_one(params, d, t, tr.lift)
    from ._detect import solenoid_delay

    d2, _ = solenoid_delay(t, tr.sol2_current, d.lag)
    info = dict(
        rms=float(red.rms), c_f1=float(red.c_f1), c_f2=float(red.c_f2),
        air_fraction=float(red.air_fraction), dt1=float(red.dt1), dt2=float(red.dt2),
        dt_off=float(red.dt_off), current_dt2=float(d2),
        pulse_end_extra=float(red.dt2 - d2), peak=float(jnp.nanmax(tr.lift)),
    )
    return red.params(params, d), info


def level_one_settings(info, **overrides):
    """Loop settings for the level-one plant from its model reduction ``info``.

    The MIT rule starts from the reduced ``c_f1``, ``c_f2`` (the level-two parameters that
    belong to the level-one model) and refines them online; the model's pulse ends
    ``pulse_end_extra`` after the solenoid-2 current's valley; the identification error of
    a variable plant cannot fall below its cycle-to-cycle variation, so the detector also
    accepts estimates that have settled (less than 0.5 % change per cycle for 3 cycles); the
    open-loop period lasts at least 20 cycles; the closing window starts 1 mm into the
    return, from the measured state (the level-one return is first held back by the
    chamber's residual air until the outlet port valve opens); the windows start at each
    cycle's own detected points (its solenoid jitter is real and larger than the detection
    noise: averaging the delays over cycles, right for a noise-only plant, misaligned the
    model here and, measured, broke the 7 mm and final 9 mm steps).
    """
    from ._loop import IntakeSettings

    kw = dict(
        c1_init=info["c_f1"], c2_init=info["c_f2"], pulse_end_extra=info["pulse_end_extra"],
        conv_tol=max(IntakeSettings.conv_tol, 2.0 * info["rms"]), conv_rate=0.005,
        min_open_cycles=20, close_start_drop=1.0e-3, smooth_windows=False,
    )
    kw.update(overrides)
    return IntakeSettings(**kw)
