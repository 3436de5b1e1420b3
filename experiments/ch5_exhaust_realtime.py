"""The bench's real-time exhaust scheme against the predictive feedforward (Secs. 4.5, 5.4).

The thesis ran no prediction on the bench: an offline lag table, computed in simulation
with the predictive strategy at the chamber's nominal pressure, gave the feedforward lag
for each set point, and a low-gain PI trimmed it (L1513, L1829). Here both schemes run on
the same level-two plant, seeds and PI gains, 600 rpm, 120 psi:

- chamber (Sec. 5.4): 8 -> 6 -> 10 -> 8 mm, 25 / 50 / 50 / 25 cycles, the chamber's
  pressure up to 14.5 psi lower cycle to cycle, and once with no variation;
- blowdown (Sec. 4.4): 11 -> 6 -> 8 -> 11 mm, 20 cycles each;
- each case again with the closing timing set by a predetermined delta_2 per lift (L987):
  solenoid 1 off delta_2(reference) before the wanted closing time (``CLOSING_MS``).

The thesis's chamber result (L1831): 6 mm in 2 cycles, 10 and 8 mm in 1, every error
under 0.7 mm, steady under 1 mm. Also the open-loop lift against the back pressure at a
fixed lag, the sensitivity a table cannot follow within a cycle.

Run: .venv/bin/python experiments/ch5_exhaust_realtime.py [--out DIR]  (about 8 minutes)
Writes DIR/ch5_exhaust_realtime.json.
"""

import argparse
import json
import os
import time

import jax.numpy as jnp
import numpy as np

from epvajax import atomic_write_text, default_params
from epvajax.exhaust import (
    control_exhaust,
    default_settings,
    make_config,
    nominal_chamber_mass,
    replace_settings,
    run_single_cycles,
)
from epvajax.units import MM, PSI

CASES = {
    "chamber": dict(back_pressure="chamber", reference_mm=[8, 6, 10, 8],
                    cycles_per_step=[25, 50, 50, 25]),
    "blowdown": dict(back_pressure="blowdown", reference_mm=[11, 6, 8, 11], cycles_per_step=20),
}
#: The wanted closing time of the closing-timing runs, ms from the solenoid-1 command: 2.8
#: ms before the nominal 8 mm cycle closes (58.8 ms, solenoid 1 off at the 25 % duty, 50
#: ms), so that every set point's delta_2 fits.
CLOSING_MS = 56.0
THESIS_CHAMBER = dict(cycles_to_track={6: 2, 10: 1, 8: 1}, transient_error_below_mm=0.7,
                      steady_state_below_mm=1.0, line="L1831")


def _row(result):
    s = result["summary"]
    return dict(
        steps=[dict(reference_mm=p["reference_mm"], first_cycle_error_mm=p["first_cycle_error_mm"],
                    cycles_to_0_5_mm=p["cycles_to_0_5_mm"],
                    steady_state_max_abs_error_mm=p["steady_state_max_abs_error_mm"])
               for p in s["steps"]],
        steady_state_max_abs_error_mm=s["steady_state_max_abs_error_mm"],
        max_abs_error_mm=s["max_abs_error_mm"],
        closing_ms_range=[p["closing_ms_range"] for p in s["steps"]],
    )


def _sensitivity(kind, lag_s=4.32e-3):
    """Open-loop peak lift (mm) against the back pressure at a fixed lag."""
    p, s = default_params("exhaust"), default_settings()
    cfg = make_config(p, s, rpm=600, supply_psi=120, kind=kind, closed=False)
    if kind == "chamber":
        back = np.array([0.0, 7.25, 14.5])  # the drop below the recovered pressure
    else:
        back = 55.0 + np.array([-14.5, 0.0, 14.5])  # EVO pressure
    peaks, _ = run_single_cycles(cfg, jnp.zeros(3), jnp.full(3, lag_s),
                                 nominal_chamber_mass(cfg), jnp.asarray(back * PSI))
    peaks = np.asarray(peaks) / MM
    return dict(lag_ms=lag_s * 1e3, back_psi=back.tolist(), peak_mm=peaks.tolist(),
                mm_per_psi=float((peaks[-1] - peaks[0]) / (back[-1] - back[0])))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    out = dict(thesis_chamber=THESIS_CHAMBER, runs={}, sensitivity={})
    quiet = replace_settings(default_settings(), chamber_var=0.0)
    runs = [(c, ff, None, None) for c in CASES for ff in ("predictive", "table")]
    runs += [("chamber", ff, quiet, None) for ff in ("predictive", "table")]
    runs += [(c, ff, None, CLOSING_MS) for c in CASES for ff in ("predictive", "table")]
    for case, ff, settings, closing in runs:
        t0 = time.time()
        r, _ = control_exhaust(rpm=600, supply_psi=120, seed=a.seed, feedforward=ff,
                               settings=settings, closing_ms=closing, **CASES[case])
        key = (f"{case}{'' if settings is None else '_no_variation'}/{ff}"
               f"{'' if closing is None else f'/closing_{closing:g}ms'}")
        out["runs"][key] = dict(_row(r), wall_s=time.time() - t0)
        print(key, json.dumps(out["runs"][key]), flush=True)
    for kind in CASES:
        out["sensitivity"][kind] = _sensitivity(kind)
        print(kind, json.dumps(out["sensitivity"][kind]), flush=True)
    atomic_write_text(os.path.join(a.out, "ch5_exhaust_realtime.json"), json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
