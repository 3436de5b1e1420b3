"""Calibrate the level-one plant's cycle-to-cycle variation to Tables 5.1 and 5.2.

For 1200 rpm and 5000 rpm (80 psi air, 90 psi oil, 25 % duty, bench preset): the lag at
which the level-one model peaks at 9 mm, the peak's sensitivities to supply pressure and
solenoid delays; the slow supply drift and the solenoid jitter from the 1200 rpm point
(3 sigma 0.65 mm over 200 cycles, the correlated share that gives the thesis's 45 %
reduction), the plenum fluctuation that gives 29 % at 5000 rpm, and the open-loop 3 sigma
that the mix then predicts (epvajax.intake.calibrate_variation).

Also the open-loop response at 5000 rpm (one cycle from rest, the thesis's 6 ms on-time
and longer ones): peak lift against the lag and the on-time, with the times the inlet port
valve opens and shuts (half its travel, ms from the solenoid-1 command), to see what the
loop can reach there.

Run: .venv/bin/python experiments/ch5_intake_calibrate.py [--no-sweep]  (about a minute,
plus half a minute for the sweep). Writes experiments/out/ch5_calibration.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import epvajax as ej
from epvajax import Drive, OperatingPoint
from epvajax.intake import calibrate_variation
from epvajax.units import BENCH_DT, MS, PSI

OUT = os.path.join(os.path.dirname(__file__), "out", "ch5_calibration.json")


#: (lag, on-time) pairs of the 5000 rpm sweep, ms: the lag at the 6 ms on-time, the on-time
#: at a 5 ms lag, and the loop's rule for long lags (solenoid 1 held to the lag + 0.5 ms).
SWEEP_5000 = ([(lag, 6.0) for lag in (3.0, 4.0, 4.5, 5.0, 5.5, 5.9, 7.0, 10.0)]
              + [(5.0, on) for on in (5.0, 6.5, 8.0)] + [(5.8, 6.3), (6.0, 6.5)])


def sweep_5000(p):
    """Open-loop peak and inlet-valve timing at 5000 rpm, 80 psi air, 90 psi oil."""
    base = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0).drive()
    n = int(round(24.0 * MS / BENCH_DT))
    y0 = ej.rest_state(p, base)

    @jax.jit
    def cycle(lag, on):
        d = Drive(supply=base.supply, oil=base.oil, period=base.period, on_time=on, lag=lag)
        return ej.simulate_cycle(p, d, y0, n)[0]

    rows = []
    for lag, on in SWEEP_5000:
        tr = cycle(jnp.float64(lag * MS), jnp.float64(on * MS))
        ok = np.isfinite(np.asarray(tr.lift))
        t, lift = np.asarray(tr.t)[ok], np.asarray(tr.lift)[ok]
        iv = np.asarray(tr.inlet_valve)[ok]
        above = np.flatnonzero(iv > 0.5 * iv.max()) if iv.max() > 0 else np.array([], int)
        rows.append(dict(
            lag_ms=lag, on_time_ms=on, peak_mm=float(lift.max() * 1e3),
            t_peak_ms=float(t[lift.argmax()] / MS),
            inlet_open_ms=float(t[above[0]] / MS) if above.size else None,
            inlet_shut_ms=float(t[above[-1]] / MS) if above.size else None))
        print(json.dumps(rows[-1]))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-sweep", action="store_true", help="skip the 5000 rpm sweep")
    a = ap.parse_args()
    p = ej.default_params("bench")
    t0 = time.time()
    result = {}
    for rpm in (1200.0, 5000.0):
        _, info = calibrate_variation(p, rpm)
        row = dict(
            lag_for_9mm_ms=info["lag"] * 1e3, peak_mm=info["peak"] * 1e3,
            d_peak_d_supply_mm_per_psi=info["d_peak_d_supply"] * PSI * 1e3,
            d_peak_d_dt1_mm_per_ms=info["d_peak_d_dt1"],
            d_peak_d_dt2_mm_per_ms=info["d_peak_d_dt2"],
            supply_tau_s=info["supply_tau"], supply_rho_per_cycle=info["supply_rho"],
            supply_sigma_psi=info["supply_sigma"] / PSI, jitter_sigma_us=info["jitter_sigma"] * 1e6,
            plenum_sigma_psi=info["plenum_sigma"] / PSI,
            correlated_share=info["correlated_share"],
            reduction_target=info["reduction_target"],
            predicted_ideal_reduction=info["predicted_ideal_reduction"],
            predicted_open_three_sigma_mm=info["predicted_three_sigma"] * 1e3,
        )
        result[str(int(rpm))] = row
        print(int(rpm), json.dumps(row))
    if not a.no_sweep:
        result["open_loop_5000"] = sweep_5000(p)
    result["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    ej.atomic_write_text(OUT, json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
