"""Cycle-to-cycle variation of the level-one plant, calibrated to the bench (Tables 5.1,
5.2, 5.5, 5.7).

**The mix, from the thesis's reductions.** The closed loop cut the worst 3 sigma of the peak
lift by about 45 % at 1200 rpm and 29 % at 5000 rpm (Tables 5.1/5.5, 5.2/5.7). Behind a
once-per-cycle integrator of loop gain ``a`` (``u_{k+1} = u_k - a e_k``) the lift is
``H(z) w``, ``H(z) = (1 - z^-1)/(1 - (1 - a) z^-1)``: variation that is new every cycle is
amplified (variance x ``2/(2 - a)``), an AR(1) part of per-cycle correlation ``rho`` is
reduced to ``2/(2 - a) (1 - rho)/(1 - (1 - a) rho)`` of its variance. Both taken over the
bench's 200-cycle window (the sample variance of a correlated process over a finite window
is smaller than its stationary variance: :func:`window_factors`), the reduction fixes the
share of the correlated part in the open-loop variance (:func:`correlated_share`).

The bench we model, one set of physical sources for both speeds:

- **slow supply drift** (regulator and compressor): AR(1) with a correlation time of
  ``SUPPLY_TAU`` = 2 s, ``rho = exp(-T/tau)`` per cycle (0.951 at 1200 rpm, 0.988 at 5000);
- **solenoid delay jitter** (driver and armature), equal on both solenoids, the same in us at
  both speeds;
- **supply fluctuation** (``plenum_sigma``): new every cycle, zero at 1200 rpm. A modelling
  choice that stands for the part of the 5000 rpm variation a per-cycle integrator cannot
  remove: the thesis itself blames its smaller reduction at 5000 rpm on the fixed control
  sample rate (Sec. 5.3.3), and its supply remark there is about a supply that sags with
  the lift and recovers slowly (the cause it gives for the 10 -> 7 mm undershoot);
- **sensor noise** 15 um (per sample).

The 1200 rpm point fixes the first two: 3 sigma over 200 cycles ``THREE_SIGMA_1200`` = 0.65
mm (the middle of Table 5.1, 0.44-0.86) with the correlated share that gives 45 % (87 % with
``a`` = 0.5). At 5000 rpm the same drift and jitter go through that point's sensitivities
(the drift shows less within 200 cycles: the window is 4.8 s, 2.4 correlation times), and the
plenum's sigma is what makes the 29 % (a correlated share of 66 %); the open-loop 3 sigma at
5000 rpm is then a prediction, checked against Table 5.2 (0.17-0.63 mm). Slower drifts (oil
temperature, minutes) are constant within a 200-cycle window: they move the mean between
the bench's data groups (Table 5.1's means span 8.83-9.69 mm), not the 3 sigma.

The sigmas are computed by :func:`calibrate_variation` from the level-one plant's own
sensitivities of the peak lift to the supply pressure and to each solenoid's delay, at the
lag that gives 9 mm open loop, so they follow the preset (``epvajax control intake
--plant level_one`` calls it; ``experiments/ch5_intake_calibrate.py`` prints it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._operating import Drive, OperatingPoint
from ..level_one import rest_state, simulate_cycle
from ..units import BENCH_DT, MS, PSI, rpm_to_period_s
from ._plant import Variation

#: Sensor noise of the laser displacement sensor, m (1 sigma; the bench's 10-20 um).
SENSOR_NOISE = 15e-6
#: Correlation time of the slow supply drift, s.
SUPPLY_TAU = 2.0
#: The bench's statistics window, cycles (Tables 5.1, 5.2, 5.5, 5.7: 200 cycles a group).
WINDOW = 200
#: Open-loop 3 sigma of the peak lift at 9 mm, 1200 rpm, over the window, m (Table 5.1).
THREE_SIGMA_1200 = 0.65e-3
#: The thesis's reductions of the worst 3 sigma by the closed loop (Sec. 5.3.2).
REDUCTIONS = {1200.0: 0.45, 5000.0: 0.29}
#: Loop gain of the per-cycle lift integrator the mix is derived for (IntakeSettings.ki_lift).
LOOP_GAIN = 0.5


def window_factors(rho, a=LOOP_GAIN, n=WINDOW):
    """Expected sample variance over ``n`` cycles of a unit AR(1) (``rho``; 0: white),
    open loop and behind the integrator ``H(z)`` of loop gain ``a`` (module doc).

    ``E[s^2] = c_0 - 2/(n(n-1)) sum_{k=1}^{n-1} (n-k) c_k`` from the autocovariance ``c_k``
    (the closed loop's by FFT of the impulse response). **Returns** ``(open, closed)``.
    """
    big = 1 << 15
    k = np.arange(big)
    g = np.sqrt(1.0 - rho**2) * rho**k if rho > 0 else (k == 0).astype(float)
    h = np.r_[1.0, -a * (1.0 - a) ** np.arange(big - 1)]
    f = np.fft.irfft(np.fft.rfft(g, 2 * big) * np.fft.rfft(h, 2 * big))[:big]
    ff = np.fft.rfft(f, 2 * big)
    c_closed = np.fft.irfft(ff * np.conj(ff))[:big]
    c_open = rho**k if rho > 0 else (k == 0).astype(float)
    j = np.arange(1, n)

    def win(c):
        return float(c[0] - 2.0 / (n * (n - 1)) * np.sum((n - j) * c[1:n]))

    return win(c_open), win(c_closed)


def correlated_share(reduction, rho, a=LOOP_GAIN, n=WINDOW):
    """Share of an AR(1) part (``rho``) in the open-loop windowed variance that makes the
    integrator reduce 3 sigma by ``reduction`` (the rest new every cycle); clipped to [0, 1].
    """
    co, cc = window_factors(rho, a, n)
    wo, wc = window_factors(0.0, a, n)
    q = (1.0 - reduction) ** 2
    # stationary share s: s cc + (1 - s) wc = q (s co + (1 - s) wo)
    s = (q * wo - wc) / ((cc - wc) - q * (co - wo))
    s = min(max(s, 0.0), 1.0)
    return s * co / (s * co + (1.0 - s) * wo)


def predicted_reduction(var_slow, var_indep, rho, a=LOOP_GAIN, n=WINDOW):
    """Reduction of the windowed 3 sigma by the ideal integrator, for stationary variances
    ``var_slow`` (AR(1), ``rho``) and ``var_indep`` (new every cycle)."""
    co, cc = window_factors(rho, a, n)
    wo, wc = window_factors(0.0, a, n)
    return 1.0 - math.sqrt((var_slow * cc + var_indep * wc) / (var_slow * co + var_indep * wo))


def _reduction_at(rpm):
    w = min(max((rpm - 1200.0) / 3800.0, 0.0), 1.0)
    return (1 - w) * REDUCTIONS[1200.0] + w * REDUCTIONS[5000.0]


def sensitivities(params, rpm: float, *, supply_psi=80.0, oil_psi=90.0, duty=0.25, lift=9e-3):
    """The lag at which the level-one model peaks at ``lift`` (bisection; the longest lag if
    it cannot), and the peak's sensitivities there (central differences): to the supply
    pressure (m/Pa) and to each solenoid's delay (m/s). **Returns** a dict (SI)."""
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
    return dict(lag=lag, peak=peak(lag=lag), d_peak_d_supply=s_sup, d_peak_d_dt1=s_j1,
                d_peak_d_dt2=s_j2, period=period_ms * MS)


def bench_sources(params, *, supply_psi=80.0, oil_psi=90.0, duty=0.25, lift=9e-3,
                  three_sigma=THREE_SIGMA_1200, sens=None):
    """The slow supply drift's stationary sigma (Pa) and the solenoid jitter's sigma (s),
    from the 1200 rpm point: ``three_sigma`` over the window with the correlated share that
    gives the 1200 rpm reduction (module doc). **Returns** ``(sigma_supply, sigma_jitter,
    info)``."""
    s = sens or sensitivities(params, 1200.0, supply_psi=supply_psi, oil_psi=oil_psi,
                              duty=duty, lift=lift)
    rho = math.exp(-s["period"] / SUPPLY_TAU)
    share = correlated_share(REDUCTIONS[1200.0], rho)
    co, _ = window_factors(rho)
    var = (three_sigma / 3.0) ** 2  # windowed
    sig_p = math.sqrt(share * var / co) / abs(s["d_peak_d_supply"])
    sig_j = math.sqrt((1.0 - share) * var / (s["d_peak_d_dt1"] ** 2 + s["d_peak_d_dt2"] ** 2))
    return sig_p, sig_j, dict(share_1200=share, rho_1200=rho, sensitivities_1200=s)


def calibrate_variation(params, rpm: float, *, supply_psi=80.0, oil_psi=90.0, duty=0.25,
                        lift=9e-3, target=None):
    """Calibrate the level-one plant's variation at ``rpm`` to the bench (module doc).

    The slow supply drift and the solenoid jitter from the 1200 rpm point
    (:func:`bench_sources`); at ``rpm`` the drift's per-cycle correlation
    ``exp(-T/SUPPLY_TAU)`` and the plenum sigma that gives the thesis's reduction
    (interpolated in rpm between 45 % at 1200 and 29 % at 5000; zero when the drift and the
    jitter alone already reduce no more).

    **Arguments:** `params` the level-one :class:`epvajax.Params`; `rpm`; `supply_psi`,
    `oil_psi` (psi gauge); `duty` (fraction of the period); `lift` the open-loop peak the
    sensitivities are taken at (m); `target` ``(three_sigma_1200, reduction)`` (m, fraction)
    overrides the two bench figures (Table 5.1's 3 sigma, the reduction at ``rpm``).

    **Returns:** ``(Variation, info)``; ``info`` holds the lag (s), the sensitivities, the
    sigmas, the shares, the predicted open-loop 3 sigma over the window and the ideal
    integrator's predicted reduction.
    """
    three = THREE_SIGMA_1200 if target is None else target[0]
    red = _reduction_at(rpm) if target is None else target[1]
    kw = dict(supply_psi=supply_psi, oil_psi=oil_psi, duty=duty, lift=lift)
    s = sensitivities(params, rpm, **kw)
    s12 = s if abs(rpm - 1200.0) < 1e-9 else None
    sig_p, sig_j, binfo = bench_sources(params, three_sigma=three, sens=s12, **kw)
    rho = math.exp(-s["period"] / SUPPLY_TAU)
    var_slow = (s["d_peak_d_supply"] * sig_p) ** 2  # stationary
    var_jit = (s["d_peak_d_dt1"] ** 2 + s["d_peak_d_dt2"] ** 2) * sig_j**2
    co, _ = window_factors(rho)
    share = correlated_share(red, rho)
    # independent (windowed = stationary) variance the reduction asks for
    var_indep = var_slow * co * (1.0 - share) / share if share > 0 else var_jit
    var_plenum = max(var_indep - var_jit, 0.0)
    sig_plenum = math.sqrt(var_plenum) / abs(s["d_peak_d_supply"])
    var_window = var_slow * co + var_jit + var_plenum
    f = lambda x: jnp.float64(x)  # noqa: E731
    var = Variation(supply_sigma=f(sig_p), supply_rho=f(rho), dt1_sigma=f(sig_j),
                    dt2_sigma=f(sig_j), plenum_sigma=f(sig_plenum), noise=f(SENSOR_NOISE),
                    current_noise=f(0.005))
    info = dict(
        s, supply_tau=SUPPLY_TAU, supply_rho=rho, supply_sigma=sig_p, jitter_sigma=sig_j,
        plenum_sigma=sig_plenum, reduction_target=red, three_sigma_1200=three,
        correlated_share=var_slow * co / var_window,
        predicted_three_sigma=3.0 * math.sqrt(var_window),
        predicted_ideal_reduction=predicted_reduction(var_slow, var_jit + var_plenum, rho),
        share_1200=binfo["share_1200"],
    )
    return var, info
