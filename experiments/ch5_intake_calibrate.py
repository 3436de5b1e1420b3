"""Calibrate the level-one plant's cycle-to-cycle variation to Tables 5.1 and 5.2.

For 1200 rpm and 5000 rpm (80 psi air, 90 psi oil, 25 % duty, bench preset): the lag at
which the level-one model peaks at 9 mm, the peak's sensitivities to supply pressure and
solenoid delays; the slow supply drift and the solenoid jitter from the 1200 rpm point
(3 sigma 0.65 mm over 200 cycles, the correlated share that gives the thesis's 45 %
reduction), the plenum fluctuation that gives 29 % at 5000 rpm, and the open-loop 3 sigma
that the mix then predicts (epvajax.intake._variation.calibrate_variation).

Run: .venv/bin/python experiments/ch5_intake_calibrate.py   (about a minute)
Writes experiments/out/ch5_calibration.json.
"""

from __future__ import annotations

import json
import os
import time

import epvajax as ej
from epvajax._io import atomic_write_text
from epvajax._units import PSI
from epvajax.intake._variation import calibrate_variation

OUT = os.path.join(os.path.dirname(__file__), "out", "ch5_calibration.json")


def main():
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
    result["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    atomic_write_text(OUT, json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
