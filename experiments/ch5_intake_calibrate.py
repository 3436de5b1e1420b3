"""Calibrate the level-one plant's cycle-to-cycle variation to Tables 5.1 and 5.2.

For 1200 rpm and 5000 rpm (80 psi air, 90 psi oil, 25 % duty, bench preset): the lag at
which the level-one model peaks at 9 mm, the peak's sensitivities to supply pressure and
solenoid delays, and the supply and jitter sigmas that give the target open-loop 3 sigma
with the chosen correlated share (epvajax.intake._variation.calibrate_variation).

Run: .venv/bin/python experiments/ch5_intake_calibrate.py   (about a minute)
Writes experiments/out/ch5_calibration.json.
"""

from __future__ import annotations

import json
import os
import time

import epvajax as ej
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
            target_three_sigma_mm=info["three_sigma_target"] * 1e3,
            correlated_share=info["correlated_share"],
            supply_sigma_psi=info["supply_sigma"] / PSI, jitter_sigma_us=info["jitter_sigma"] * 1e6,
        )
        result[str(int(rpm))] = row
        print(int(rpm), json.dumps(row))
    result["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT + ".tmp", "w") as f:
        json.dump(result, f, indent=2)
    os.replace(OUT + ".tmp", OUT)


if __name__ == "__main__":
    main()
