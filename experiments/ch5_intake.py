"""Chapter 5 on the level-one plant: Tables 5.1, 5.2, 5.4-5.7 and Figs 5.7-5.10, 5.19.

At 1200 rpm (100 ms) and 5000 rpm (24 ms), 80 psi air, 90 psi oil, 25 % duty, bench preset:

1. calibrate the plant's variation (``calibrate_variation``: 9 mm lag, sensitivities, mix);
2. reduce the level-one model to the estimator's level-two model at that lag (with holding,
   1200 rpm: the one cycle; without holding, 5000 rpm: the opening of three cycles, then the
   return; ``level_one_model``);
3. open loop, 200 cycles at the 9 mm lag: mu +- 3 sigma of the peak lift and of the lift
   integral (normalised to its mean) beside Tables 5.1 and 5.2;
4. closed loop, reference 9 -> 6 -> 10 -> 7 -> 9 mm, N cycles per step: cycles to reach
   0.5 mm after each step and the steady maximum absolute error beside Tables 5.4, 5.6;
5. closed loop at 9 mm, 200 cycles after the switch: mu +- 3 sigma beside Tables 5.5, 5.7
   and the reduction of 3 sigma against step 3 (thesis: ~45 % at 1200, 29 % at 5000 rpm);
6. histograms of peak lift and lift integral, open against closed (Figs 5.7-5.10).

Run: .venv/bin/python experiments/ch5_intake.py [--per-step N] [--stats N] [--rpm R ...]
[--groups G] [--open-only [--open-lag-ms L]] (defaults 40 cycles per step, 200 cycles of
statistics, one data group; about 5 min per speed and group on one core). The thesis's
counts: ``--per-step 500 --groups 5``; Table 5.3: ``--rpm 1200 --open-only --open-lag-ms
3.4 --groups 5``. Writes experiments/out/ch5_intake.json
and ch5_histograms_<rpm>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from matplotlib.figure import Figure

import epvajax as ej
from epvajax.intake import (
    IntakeSettings,
    calibrate_variation,
    intake_run,
    level_one_model,
    level_one_settings,
)

OUT = os.path.join(os.path.dirname(__file__), "out")
#: The lift integrator's loop gain (the default ``ki_lift``, the gain the variation model's
#: mix is derived for).
LOOP_GAIN = IntakeSettings.ki_lift
THESIS = {
    1200: dict(open_three_sigma_mm=(0.44, 0.86), open_integral_pct=(4.64, 10.87),
               closed_three_sigma_mm=(0.35, 0.45), closed_integral_pct=(2.92, 5.45),
               reduction_pct=45, max_error_mm={6: 0.75, 7: 1.3, 9: 0.5, 10: 0.4},
               cycles_to_0p5mm=1),
    5000: dict(open_three_sigma_mm=(0.17, 0.63), open_integral_pct=(4.45, 11.7),
               closed_three_sigma_mm=(0.25, 0.45), closed_integral_pct=(5.12, 9.45),
               reduction_pct=29, max_error_mm={6: 0.8, 7: 1.1, 9: 0.8, 10: 0.7},
               cycles_to_0p5mm=2),
}


def _stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(3 * np.std(x, ddof=1))


def _ideal_integrator(y, a=LOOP_GAIN):
    """Open-loop peaks through the ideal integrator u_{k+1} = u_k - a (y_k + u_k - mean)."""
    y = np.asarray(y, float) - np.nanmean(y)
    out, u = np.empty_like(y), 0.0
    for k, yk in enumerate(y):
        out[k] = yk + u
        u -= a * out[k]
    return out


def _group(p, rpm, n_stats, seed, settings, s_open, common, open_only):
    """One data group (Tables 5.1/5.5): closed loop at 9 mm for n_stats cycles after the
    switch, and the open loop at the 9 mm lag with the same random numbers (common random
    numbers: the plant draws the same supply, jitter and noise in cycle k of both runs),
    statistics over the same cycles, so that the reduction is not a sampling accident."""
    if open_only:
        _, rec_open = intake_run(p, references_mm=[9.0], cycles=n_stats, settings=s_open,
                                 seed=seed, **common)
        cl = np.ones(n_stats, bool)
        rec_cl = None
    else:
        res_cl, rec_cl = intake_run(p, references_mm=[9.0], cycles_per_step=n_stats,
                                    settings=settings, seed=seed, **common)
        cl = rec_cl["closed"].astype(bool)
        _, rec_open = intake_run(p, references_mm=[9.0], cycles=int(cl.size), settings=s_open,
                                 seed=seed, **common)
    pk_o = rec_open["peak"][cl]
    li_o = rec_open["lift_integral"][cl] / np.nanmean(rec_open["lift_integral"][cl])
    mo, so = _stats(pk_o)
    _, sio = _stats(li_o)
    g = dict(seed=seed, open_loop=dict(peak_mean_mm=mo * 1e3, peak_three_sigma_mm=so * 1e3,
                                        integral_three_sigma_pct=sio * 100))
    hist = dict(pk_o=pk_o, li_o=li_o)
    if rec_cl is not None and cl.any():
        pk_c = rec_cl["peak"][cl]
        li_c = rec_cl["lift_integral"][cl] / np.nanmean(rec_cl["lift_integral"][cl])
        mc, sc = _stats(pk_c)
        _, sic = _stats(li_c)
        # the ideal per-cycle integrator (loop gain LOOP_GAIN, linear plant), same draws
        ideal = _ideal_integrator(rec_open["peak"])[cl]
        g.update(switch_cycle=res_cl["switch_cycle"],
                 closed_loop_9mm=dict(peak_mean_mm=mc * 1e3, peak_three_sigma_mm=sc * 1e3,
                                      integral_three_sigma_pct=sic * 100, cycles=int(cl.sum())),
                 reduction_three_sigma_pct=100 * (1 - sc / so),
                 reduction_integral_pct=100 * (1 - sic / sio),
                 ideal_integrator_reduction_pct=100 * (1 - _stats(ideal)[1] / so))
        hist.update(pk_c=pk_c, li_c=li_c)
    return g, hist


def run_speed(p, rpm, per_step, n_stats, seed, groups=1, open_only=False, open_lag_ms=None):
    t0 = time.time()
    var, vinfo = calibrate_variation(p, rpm)
    lag_ms = vinfo["lag"] * 1e3 if open_lag_ms is None else open_lag_ms
    model, minfo = level_one_model(p, rpm, 80.0, 90.0, 0.25, lag_ms)
    settings = level_one_settings(minfo, lag_init=vinfo["lag"])
    s_open = level_one_settings(minfo, lag_init=lag_ms * 1e-3, min_open_cycles=10**6)
    common = dict(rpm=rpm, lag_ms=lag_ms, plant="level_one", variation=var, model=model)
    grp, hists = [], []
    for k in range(groups):
        g, h = _group(p, rpm, n_stats, seed + 2 + 10 * k, settings, s_open, common, open_only)
        grp.append(g)
        hists.append(h)
        print(json.dumps(g), flush=True)
    out = dict(rpm=rpm, lag_ms=lag_ms, calibration=vinfo, model_reduction=minfo,
               groups=grp, thesis=THESIS[int(rpm)], per_step=per_step, stats_cycles=n_stats)
    so = [g["open_loop"]["peak_three_sigma_mm"] for g in grp]
    sio = [g["open_loop"]["integral_three_sigma_pct"] for g in grp]
    if grp:
        out["open_loop_worst"] = dict(peak_three_sigma_mm=max(so),
                                      integral_three_sigma_pct=max(sio))
    if grp and all("closed_loop_9mm" in g for g in grp):
        sc = [g["closed_loop_9mm"]["peak_three_sigma_mm"] for g in grp]
        sic = [g["closed_loop_9mm"]["integral_three_sigma_pct"] for g in grp]
        out["closed_loop_worst"] = dict(peak_three_sigma_mm=max(sc),
                                        integral_three_sigma_pct=max(sic))
        # the thesis's measure: worst closed-loop group against worst open-loop group
        out["reduction_of_worst_pct"] = dict(peak=100 * (1 - max(sc) / max(so)),
                                             integral=100 * (1 - max(sic) / max(sio)))
        out["reduction_mean_pct"] = dict(
            peak=float(np.mean([g["reduction_three_sigma_pct"] for g in grp])),
            ideal_integrator=float(np.mean([g["ideal_integrator_reduction_pct"] for g in grp])))
    if not open_only:
        # 4. reference steps
        res_steps, _ = intake_run(p, references_mm=[9, 6, 10, 7, 9], cycles_per_step=per_step,
                                  settings=settings, seed=seed + 1, **common)
        steps = res_steps["summary"].get("steps", [])
        out.update(
            switch_cycle_steps=res_steps["switch_cycle"],
            steps=[dict(reference_mm=s["reference_mm"], cycles_to_0p5mm=s["cycles_to_0p5mm"],
                        first_cycle_error_mm=s["first_cycle_error_mm"],
                        max_abs_error_after_5_mm=s["max_abs_error_after_5_mm"],
                        max_abs_steady_error_mm=s["max_abs_steady_error_mm"],
                        peak_three_sigma_mm=s["peak_three_sigma_mm"]) for s in steps],
            c_f1_c_f2_at_switch=(res_steps["summary"].get("c_f1"),
                                 res_steps["summary"].get("c_f2")),
        )
    out["wall_s"] = time.time() - t0
    if hists:
        h = hists[0]
        fig = _hist(h["pk_o"], h.get("pk_c"), h["li_o"], h.get("li_c"), rpm)
        tag = "" if open_lag_ms is None else f"_lag{open_lag_ms:g}"
        ej.save_figure(fig, os.path.join(OUT, f"ch5_histograms_{int(rpm)}{tag}.png"))
    return out


def _hist(pk_o, pk_c, li_o, li_c, rpm):
    """Figs 5.7-5.10: histograms of the peak lift and the lift integral, open against closed
    loop (m and fraction of the mean; closed None: open loop only). Returns the Figure."""
    fig = Figure(figsize=(10, 6))
    ax = fig.subplots(2, 2)
    if pk_c is None:  # open loop only
        pk_c, li_c = np.full(2, np.nan), np.full(2, np.nan)
    lo = np.nanmin(np.r_[pk_o, pk_c]) * 1e3
    hi = np.nanmax(np.r_[pk_o, pk_c]) * 1e3
    bins = np.linspace(lo, hi, 25)
    ax[0, 0].hist(pk_o * 1e3, bins=bins, color="0.5")
    ax[0, 0].set_title(f"open loop, peak lift (mm), {int(rpm)} rpm")
    ax[0, 1].hist(pk_c * 1e3, bins=bins, color="0.3")
    ax[0, 1].set_title("closed loop, 9 mm reference, peak lift (mm)")
    bi = np.linspace(np.nanmin(np.r_[li_o, li_c]), np.nanmax(np.r_[li_o, li_c]), 25)
    ax[1, 0].hist(li_o, bins=bi, color="0.5")
    ax[1, 0].set_title("open loop, lift integral / mean")
    ax[1, 1].hist(li_c, bins=bi, color="0.3")
    ax[1, 1].set_title("closed loop, lift integral / mean")
    fig.tight_layout()
    return fig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-step", type=int, default=40)
    ap.add_argument("--stats", type=int, default=200)
    ap.add_argument("--rpm", type=float, nargs="+", default=[1200.0, 5000.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--groups", type=int, default=1,
                    help="data groups (thesis: 5; 0: the reference steps only)")
    ap.add_argument("--open-only", action="store_true", help="open-loop statistics only")
    ap.add_argument("--open-lag-ms", type=float, default=None,
                    help="with --open-only: the lag of the open-loop runs (default: the 9 mm "
                    "lag; Table 5.3: 3.4)")
    ap.add_argument("--json-name", default="ch5_intake.json",
                    help="result file in experiments/out (keys by speed and mode are merged)")
    a = ap.parse_args()
    p = ej.default_params("bench")
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, a.json_name)
    results = {}
    if os.path.exists(path):
        with open(path) as f:
            results = json.load(f)
    for rpm in a.rpm:
        if a.open_lag_ms is not None and not a.open_only:
            ap.error("--open-lag-ms needs --open-only")
        r = run_speed(p, rpm, a.per_step, a.stats, a.seed, a.groups, a.open_only, a.open_lag_ms)
        key = str(int(rpm)) + ("_open" if a.open_only else "") + ("_steps" if not a.groups else "")
        if a.open_lag_ms is not None:
            key += f"_lag{a.open_lag_ms:g}"
        if a.per_step != 40 and a.groups:
            key += f"_per{a.per_step}"
        results[key] = r
        skip = ("calibration", "model_reduction", "thesis")
        print(json.dumps({k: v for k, v in r.items() if k not in skip}, indent=1))
        ej.atomic_write_text(path, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
