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

The sigmas below come from ``experiments/ch5_intake_calibrate.py`` (the level-one plant's
sensitivities of the peak lift to the supply pressure and to each solenoid's delay, at the
lag that gives 9 mm open loop); its output is ``experiments/out/ch5_calibration.json``.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._operating import OperatingPoint
from .._units import BENCH_DT, MS, rpm_to_period_s
from ._plant import Variation

#: Sensor noise of the laser displacement sensor, m (1 sigma; issue: 10-20 um).
SENSOR_NOISE = 15e-6
#: Per-cycle correlation of the supply deviation.
SUPPLY_RHO = 0.95
#: Target open-loop 3 sigma of the peak lift (m) and correlated share of its variance.
TARGETS = {1200.0: (0.65e-3, 0.80), 5000.0: (0.40e-3, 0.60)}

# Calibrated by experiments/ch5_intake_calibrate.py on the bench preset (see the module
# docstring): rpm: (supply sigma Pa, delay jitter sigma s per solenoid). Measured there:
# 9 mm at a 1.89 ms lag at both speeds, d peak / d supply 0.120 mm/psi, d peak / d delay
# -5.76 (solenoid 1) and +5.76 (solenoid 2) mm/ms: 1.62 psi and 11.9 us at 1200 rpm,
# 0.86 psi and 10.4 us at 5000 rpm.
CALIBRATED = {
    1200.0: (11175.4, 11.90e-6),
    5000.0: (5947.8, 10.40e-6),
}


def mix_sigmas(s_supply, s_dt1, s_dt2, three_sigma, share):
    """Supply and jitter sigmas for a target 3 sigma and correlated share.

    ``s_supply`` m/Pa, ``s_dt1``, ``s_dt2`` m/s: sensitivities of the peak lift.
    """
    var = (three_sigma / 3.0) ** 2
    sig_p = jnp.sqrt(share * var) / jnp.abs(s_supply)
    sig_j = jnp.sqrt((1.0 - share) * var / (s_dt1**2 + s_dt2**2))
    return float(sig_p), float(sig_j)


def bench_variation(rpm: float) -> Variation:
    """The calibrated variation at ``rpm`` (linear between 1200 and 5000 rpm, clamped)."""
    lo, hi = CALIBRATED[1200.0], CALIBRATED[5000.0]
    w = min(max((rpm - 1200.0) / 3800.0, 0.0), 1.0)
    sp = (1 - w) * lo[0] + w * hi[0]
    sj = (1 - w) * lo[1] + w * hi[1]
    f = lambda x: jnp.float64(x)  # noqa: E731
    return Variation(supply_sigma=f(sp), supply_rho=f(SUPPLY_RHO), dt1_sigma=f(sj),
                     dt2_sigma=f(sj), noise=f(SENSOR_NOISE), current_noise=f(0.005))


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
    accepts estimates that have settled (less than 0.5 % change per cycle for 3 cycles), and
    the open-loop period lasts at least 20 cycles.
    """
    from ._loop import IntakeSettings

    kw = dict(
        c1_init=info["c_f1"], c2_init=info["c_f2"], pulse_end_extra=info["pulse_end_extra"],
        conv_tol=max(IntakeSettings.conv_tol, 2.0 * info["rms"]), conv_rate=0.005,
        min_open_cycles=20,
    )
    kw.update(overrides)
    return IntakeSettings(**kw)
