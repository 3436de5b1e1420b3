"""Calibrate the level-one plant's cycle-to-cycle variation to Tables 5.1 and 5.2.

For 1200 rpm (100 ms) and 5000 rpm (24 ms), 80 psi air, 90 psi oil, 25 % duty, bench
preset: find the solenoid lag at which the level-one model peaks at 9 mm (the bench's
target), measure the peak lift's sensitivity to the supply pressure and to each solenoid's
delay by central differences, and split the target open-loop 3 sigma into the correlated
(supply) and independent (delay jitter) parts (see epvajax/intake/_variation.py).

Run: .venv/bin/python experiments/ch5_intake_calibrate.py   (about 1-2 min on 1 core)
Writes experiments/out/ch5_calibration.json.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp

import epvajax as ej
from epvajax._units import BENCH_DT, PSI
from epvajax.intake._variation import TARGETS, mix_sigmas

OUT = os.path.join(os.path.dirname(__file__), "out", "ch5_calibration.json")


def main():
    p = ej.default_params("bench")
    sim = jax.jit(ej.simulate_cycle, static_argnums=3)
    result = {}
    t0 = time.time()
    for rpm, (three_sigma, share) in TARGETS.items():
        period_ms = 120e3 / rpm
        n = int(round(period_ms * 1e-3 / BENCH_DT))
        base = ej.OperatingPoint(80.0, period_ms, 0.25, min(5.0, 0.2 * period_ms), oil_psi=90.0).drive()
        y0 = ej.rest_state(p, base)

        def peak(drive):
            tr, _ = sim(p, drive, y0, n)
            return float(jnp.nanmax(tr.lift))

        def with_(**kw):
            return ej.Drive(**{**{f: getattr(base, f) for f in ("supply", "oil", "period", "on_time", "lag")}, **kw})

        # secant on the lag for 9 mm
        lo, hi = 0.5e-3, float(base.on_time) - 0.3e-3
        y_lo, y_hi = peak(with_(lag=jnp.float64(lo))), peak(with_(lag=jnp.float64(hi)))
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            y_mid = peak(with_(lag=jnp.float64(mid)))
            if y_mid < 9e-3:
                lo, y_lo = mid, y_mid
            else:
                hi, y_hi = mid, y_mid
        lag = 0.5 * (lo + hi)
        d0 = with_(lag=jnp.float64(lag))
        y9 = peak(d0)
        dp, dj = 0.5 * PSI, 50e-6
        s_sup = (peak(with_(lag=d0.lag, supply=base.supply + dp))
                 - peak(with_(lag=d0.lag, supply=base.supply - dp))) / (2 * dp)
        # solenoid 1 later by j: lag - j, on-time - j; solenoid 2 later by j: lag + j
        s_j1 = (peak(with_(lag=d0.lag - dj, on_time=base.on_time - dj))
                - peak(with_(lag=d0.lag + dj, on_time=base.on_time + dj))) / (2 * dj)
        s_j2 = (peak(with_(lag=d0.lag + dj)) - peak(with_(lag=d0.lag - dj))) / (2 * dj)
        sig_p, sig_j = mix_sigmas(s_sup, s_j1, s_j2, three_sigma, share)
        result[str(int(rpm))] = dict(
            lag_for_9mm_ms=lag * 1e3, peak_mm=y9 * 1e3,
            d_peak_d_supply_mm_per_psi=s_sup * PSI * 1e3,
            d_peak_d_dt1_mm_per_ms=s_j1, d_peak_d_dt2_mm_per_ms=s_j2,
            target_three_sigma_mm=three_sigma * 1e3, correlated_share=share,
            supply_sigma_pa=sig_p, supply_sigma_psi=sig_p / PSI, jitter_sigma_s=sig_j,
            jitter_sigma_us=sig_j * 1e6,
        )
        print(rpm, json.dumps(result[str(int(rpm))]))
    result["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    tmp = OUT + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, OUT)


if __name__ == "__main__":
    main()
