"""Thesis Sec. 5.4 in simulation: 150 cycles at 600 rpm on the bench's pressurised chamber
(65 psi supply, ~60 psi at opening, up to 14.5 psi lower cycle to cycle), 120 psi supply,
reference 8 -> 6 -> 10 -> 8 mm with a change every 50 cycles (cycles 26, 76, 126).

Run: .venv/bin/python experiments/ch5_exhaust.py [--out DIR]   (about 1-2 minutes here)
"""

import argparse
import json
import os

from epvajax.exhaust import control_exhaust


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    r, _ = control_exhaust(reference_mm=[8, 6, 10, 8], cycles_per_step=[25, 50, 50, 25],
                           back_pressure="chamber", rpm=600, supply_psi=120, seed=a.seed)  # fmt: skip
    out = dict(summary=r["summary"], kalman=r["kalman"], prediction=r["prediction"],
               thesis=dict(steady_state_below_mm=1.0, cycles_to_track_high=1,
                           cycles_to_track_low=2, transient_error_mm=0.7))  # fmt: skip
    print(json.dumps(out, indent=1))
    tmp = os.path.join(a.out, "ch5_exhaust.json.tmp")
    with open(tmp, "w") as f:
        json.dump(dict(out, cycles=r["cycles"]), f, indent=1)
    os.replace(tmp, os.path.join(a.out, "ch5_exhaust.json"))


if __name__ == "__main__":
    main()
