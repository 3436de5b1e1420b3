"""Reproduce thesis Figs 4.10-4.16 (Sec. 4.4) and Fig 4.19 (Sec. 4.5) in simulation.

- Fig 4.10: PDC alone with known (true) states and no solenoid-2 delay, 11 mm reference,
  80 cycles of varying in-cylinder back pressure.
- Figs 4.11-4.16: the full loop (Kalman + ICP over dt2 = 2 ms + PDC + PI), 80 cycles at
  11, 6, 8, 11 mm, sensor noise 0.1 mm at 40 us; errors against the true state.
- Fig 4.19: the lag table at 120 psi supply, 60 psi chamber pressure.

Run: .venv/bin/python experiments/ch4_figs.py [--out DIR]   (about 2 minutes here)
Writes ch4_figs.json and ch4_figs.png into DIR (default out/).
"""

import argparse
import json
import os

import numpy as np

import epvajax as ep
from epvajax.units import MM, PSI
from epvajax.exhaust import control_exhaust, exhaust_lags


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    res = {}
    # Fig 4.10: known states, no solenoid-2 delay (dt2 = 0 in plant and controller)
    p0 = ep.replace_params(ep.default_params("exhaust"), dt2=0.0)
    r410, o410 = control_exhaust(reference_mm=[11.0], cycles_per_step=80, params=p0,
                                 source="true", use_icp=False, noise_mm=0.0, seed=10)  # fmt: skip
    pk = np.array([c["peak_lift_mm"] for c in r410["cycles"]])
    bp = np.array([c["back_pressure_psi"] for c in r410["cycles"]])
    res["fig4_10"] = dict(peak_mm_mean=float(pk.mean()), peak_mm_min=float(pk.min()),
                          peak_mm_max=float(pk.max()), back_psi_min=float(bp.min()),
                          back_psi_max=float(bp.max()))  # fmt: skip
    # Figs 4.11-4.16
    r, o = control_exhaust(reference_mm=[11, 6, 8, 11], cycles_per_step=20, seed=0)
    res["fig4_11_12_prediction"] = r["prediction"]
    res["fig4_13_15_kalman"] = r["kalman"]
    res["fig4_16"] = {k: r["summary"][k] for k in ("steady_state_max_abs_error_mm",
                                                    "first_cycle_max_abs_error_mm", "steps")}  # fmt: skip
    # Fig 4.19
    res["fig4_19"] = exhaust_lags([6.0, 8.0, 10.0])
    res["fig4_19_thesis_lag_ms"] = [3.8, 4.1, 4.8]
    print(json.dumps(res, indent=1))
    ep.atomic_write_text(os.path.join(a.out, "ch4_figs.json"), json.dumps(res, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    ep.save_figure(plot_figs(o410, o), os.path.join(a.out, "ch4_figs.png"))


def plot_figs(o410, o, fig=None):
    """Figs 4.10, 4.11/4.14, 4.11-4.15 and 4.16 on four axes of ``fig`` (a new one by
    default); returns the Figure."""
    import matplotlib.pyplot as plt

    if fig is None:
        fig = plt.figure(figsize=(9, 11))
    ax = fig.subplots(4, 1)
    c = np.arange(1, o410.peak.shape[0] + 1)
    ax[0].plot(c, np.asarray(o410.peak) / MM, "o-", ms=3, label="peak (PDC, known states)")
    ax[0].axhline(11.0, c="k")
    ax0b = ax[0].twinx()
    ax0b.plot(c, np.asarray(o410.back_pressure) / PSI, "r.", ms=3)
    ax0b.set_ylabel("back pressure at opening, psi", color="r")
    ax[0].set_ylabel("lift, mm")
    ax[0].set_title("Fig 4.10")
    i = 5  # one cycle of the closed loop: plant, estimate, prediction (Figs 4.11, 4.14)
    w = o.traces["window"]
    t = np.arange(w["x"].shape[1]) * 40e-3
    ax[1].plot(t, np.asarray(w["y"][i]) / MM, ".", c="0.7", ms=2, label="measured")
    ax[1].plot(t, np.asarray(w["x"][i]) / MM, "k", label="plant (true)")
    ax[1].plot(t, np.asarray(w["xhat"][i]) / MM, "b--", label="Kalman")
    ax[1].plot(t + 2.0, np.asarray(w["xpred"][i]) / MM, "r:", label="ICP (at t + dt2)")
    ax[1].set_xlim(0, 12)
    ax[1].set_xlabel("ms from solenoid 1")
    ax[1].set_ylabel("lift, mm")
    ax[1].legend(fontsize=7)
    c = np.arange(1, o.peak.shape[0] + 1)
    ax[2].plot(c, np.asarray(o.kalman_err_x) / MM, "b.-", label="Kalman |x err| mm")
    ax[2].plot(c, np.asarray(o.pred_err_x) / MM, "r.-", label="ICP |x err| mm")
    ax[2].plot(c, np.asarray(o.kalman_err_v), "b:", label="Kalman |v err| m/s")
    ax[2].plot(c, np.asarray(o.pred_err_v), "r:", label="ICP |v err| m/s")
    ax[2].legend(fontsize=7)
    ax[2].set_title("Figs 4.11-4.15: max errors over each prediction window")
    ax[3].step(c, np.asarray(o.reference) / MM, "k", where="mid")
    ax[3].plot(c, np.asarray(o.peak) / MM, "o", c="0.5", ms=3)
    ax[3].set_title("Fig 4.16")
    ax[3].set_xlabel("cycle")
    ax[3].set_ylabel("peak lift, mm")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
