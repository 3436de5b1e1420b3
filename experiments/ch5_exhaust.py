"""Thesis Sec. 5.4 in simulation: 150 cycles at 600 rpm on the bench's pressurised chamber
(65 psi supply, ~60 psi at opening, up to 14.5 psi lower cycle to cycle), 120 psi supply,
reference 8 -> 6 -> 10 -> 8 mm with a change every 50 cycles (cycles 26, 76, 126).

Run: .venv/bin/python experiments/ch5_exhaust.py [--out DIR]   (about 1-2 minutes here)

``--plant level_one`` runs the chapter-2 actuator as the plant (the controller's model of
it identified from its open-loop lift response, ``identify_level_one``); each cycle there is
~420 diffrax solves, so shorten the steps, e.g. ``--steps 3,3,3,3`` (~2-3 minutes).
"""

import argparse
import json
import os

from epvajax import atomic_write_text
from epvajax.exhaust import control_exhaust


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant", default="level_two", choices=("level_two", "level_one"))
    ap.add_argument("--steps", default="25,50,50,25", help="cycles at 8, 6, 10, 8 mm")
    a = ap.parse_args()
    steps = [int(v) for v in a.steps.split(",")]
    os.makedirs(a.out, exist_ok=True)
    r, _ = control_exhaust(reference_mm=[8, 6, 10, 8], cycles_per_step=steps,
                           back_pressure="chamber", rpm=600, supply_psi=120, seed=a.seed,
                           plant=a.plant)  # fmt: skip
    out = dict(plant=a.plant, summary=r["summary"], kalman=r["kalman"],
               prediction=r["prediction"],
               thesis=dict(steady_state_below_mm=1.0, cycles_to_track_high=1,
                           cycles_to_track_low=2, transient_error_mm=0.7))  # fmt: skip
    print(json.dumps(out, indent=1))
    name = "ch5_exhaust.json" if a.plant == "level_two" else f"ch5_exhaust_{a.plant}.json"
    text = json.dumps(dict(out, cycles=r["cycles"]), indent=1)
    atomic_write_text(os.path.join(a.out, name), text)


if __name__ == "__main__":
    main()
