"""Thesis Figs 3.8-3.10 on the level-two plant (simulation, noise-free), and the
feedforward check of Sec. 3.3.3 (first-order against exact).

Plant: bench preset with the thesis's simulation damping C_f1 = 80, C_f2 = 85; 80 psi air,
90 psi oil, 100 ms period (1200 rpm), 25 ms on-time, 5 ms lag in the open loop; its air
force calibrated so that this point peaks at the 9 mm of Table 5.1.

- Figs 3.8/3.9: 40 cycles of open-loop identification at the 5 ms lag (C_f1, C_f2 and the
  feedforwards delta1o, delta2o evaluated at the measured lift).
- Fig 3.10: 5 mm reference, open loop for the first ten cycles (as the thesis), the
  convergence detector then switches to closed loop.
- Feedforward table: the pulse width and return time for 5-10 mm, first-order
  (3.19)-(3.21 corrected) against the exact level-two solutions.

Run: .venv/bin/python experiments/ch3_intake.py  (about a minute)
Writes experiments/out/ch3_intake.json and ch3_fig3_8_to_3_10.png.
"""

from __future__ import annotations

import json
import os
import time

import jax
import numpy as np
from matplotlib.figure import Figure

import epvajax as ej
from epvajax.intake import (
    IntakeSettings,
    bench_air_fraction,
    delta1_exact,
    delta1_first_order,
    delta1_hat,
    delta2_first_order,
    free_return_exact,
    intake_run,
    return_time_exact,
)
from epvajax.level_two import level_two_cycle, level_two_params

OUT = os.path.join(os.path.dirname(__file__), "out")


def main():
    t0 = time.time()
    p = ej.replace_params(ej.default_params("bench"), c_f1=80.0, c_f2=85.0)
    # Figs 3.8-3.9: open loop only (the detector may not switch before cycle 41)
    ident, _ = intake_run(p, references_mm=[9.0], cycles=40,
                          settings=IntakeSettings(min_open_cycles=41))
    # Fig 3.10: 5 mm, ten open-loop cycles first
    closed, _ = intake_run(p, references_mm=[5.0], cycles=40,
                           settings=IntakeSettings(min_open_cycles=10))
    rows = ident["cycles"]
    first_within = lambda key, target, tol: next(  # noqa: E731
        (r["cycle"] for r in rows if r[key] is not None and abs(r[key] - target) <= tol), None)
    fig38 = dict(
        c_f1_final=rows[-1]["c_f1"], c_f2_final=rows[-1]["c_f2"],
        cycle_c_f1_within_1pct=first_within("c_f1", 80.0, 0.8),
        cycle_c_f2_within_1pct=first_within("c_f2", 85.0, 0.85),
        delta1o_final_ms=rows[-1]["delta1o_at_measured_ms"],
        delta2o_final_ms=rows[-1]["delta2o_at_measured_ms"],
        true_return_ms=None,
    )
    # the plant's true return time (return point to seat) for comparison with delta2o
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    fr = bench_air_fraction(p)
    p2 = level_two_params(p, d, air_fraction=fr)
    cyc = jax.jit(level_two_cycle)(p2, d.lag, d.on_time)
    fig38["true_return_ms"] = float(cyc.return_time) * 1e3
    crow = closed["cycles"]
    sw = closed["switch_cycle"]
    fig310 = dict(
        switch_cycle=sw,
        peak_first_closed_mm=crow[sw - 1]["peak_lift_mm"] if sw else None,
        peak_last_mm=crow[-1]["peak_lift_mm"],
        delta1o_ms=crow[-1]["delta1o_ms"],
        delta1_hat_first_closed_ms=crow[sw - 1]["delta1_hat_ms"] if sw else None,
        steady_error_mm=abs(crow[-1]["peak_lift_mm"] - 5.0),
    )
    # feedforward table
    ff = []
    f1 = jax.jit(delta1_exact)
    fr_ = jax.jit(free_return_exact)
    rt = jax.jit(return_time_exact)
    for y in (5.0, 6.0, 7.0, 9.0, 10.0):
        ym = y * 1e-3
        w_ex = float(f1(p2, 80.0, ym))
        w_fo = float(delta1_first_order(p2, 80.0, ym))
        ff.append(dict(
            lift_mm=y,
            delta1_exact_ms=w_ex * 1e3, delta1_first_order_ms=w_fo * 1e3,
            delta1_hat_exact_ms=float(delta1_hat(w_ex, p2.dt1, p2.dt2)) * 1e3,
            delta1_hat_first_order_ms=float(delta1_hat(w_fo, p2.dt1, p2.dt2)) * 1e3,
            free_return_first_order_ms=float(delta2_first_order(p2, 85.0, ym)) * 1e3,
            free_return_exact_ms=float(fr_(p2, 85.0, ym)) * 1e3,
            return_with_damper_ms=float(rt(p2, 85.0, ym)) * 1e3,
        ))
    out = dict(air_fraction=fr, fig3_8_3_9=fig38, fig3_10=fig310, feedforward=ff,
               thesis=dict(c_f1=80, c_f2=85, delta1o_ms=5, delta2o_ms=3, switch_cycle=11,
                           delta1o_5mm_ms=3.6),
               wall_s=time.time() - t0)
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "ch3_intake.json")
    ej.atomic_write_text(path, json.dumps(out, indent=2))
    ej.save_figure(_plot(ident, closed), os.path.join(OUT, "ch3_fig3_8_to_3_10.png"))
    print(json.dumps({k: v for k, v in out.items() if k != "feedforward"}, indent=1))
    for r in ff:
        print({k: round(v, 3) for k, v in r.items()})


def _column(res, key):
    """One per-cycle column of a run's rows (None as NaN)."""
    return np.array([np.nan if r[key] is None else r[key] for r in res["cycles"]])


def _plot(ident, closed):
    """Figs 3.8-3.10 from the identification run and the 5 mm run; returns the Figure."""
    g = _column
    k = np.arange(1, len(ident["cycles"]) + 1)
    fig = Figure(figsize=(10, 6))
    ax = fig.subplots(2, 2)
    ax[0, 0].plot(k, g(ident, "c_f1"), label="C_f1 (plant 80)")
    ax[0, 0].plot(k, g(ident, "c_f2"), label="C_f2 (plant 85)")
    ax[0, 0].set_title("Fig 3.8: identification, 5 ms lag, open loop")
    ax[0, 1].plot(k, g(ident, "delta1o_at_measured_ms"), label="delta1o hat (true lag 5 ms)")
    ax[0, 1].plot(k, g(ident, "delta2o_at_measured_ms"), label="delta2o")
    ax[0, 1].set_title("Fig 3.9: feedforwards at the measured lift, ms")
    kc = np.arange(1, len(closed["cycles"]) + 1)
    ax[1, 0].plot(kc, g(closed, "peak_lift_mm"), "o-", ms=3, label="peak lift")
    ax[1, 0].axhline(5.0, color="k", lw=0.8, label="reference 5 mm")
    ax[1, 0].set_title(f"Fig 3.10: switch at cycle {closed['switch_cycle']}")
    ax[1, 1].plot(kc, g(closed, "delta1_hat_ms"), ":", label="delta1 hat applied")
    ax[1, 1].plot(kc, g(closed, "delta1o_ms"), label="delta1o feedforward")
    ax[1, 1].set_title("Fig 3.10: inputs, ms")
    for a in ax.flat:
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
        a.set_xlabel("cycle")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
