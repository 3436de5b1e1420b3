"""The exhaust loop tuned by gradients through the closed loop, against the hand settings
(the predictive loop and the bench's lag-table scheme) and against CMA-ES.

Tuning: the level-two plant (the window-only stand-in, ``ExhaustTuneSettings.window_only``),
both cases (blowdown 11-6-8-11 mm, chamber 8-6-10-8 mm) at 600 rpm, 120 psi, tuning seeds
0..R-1 (< 10000), clipped Adam on the smoothed cost's forward-mode gradient; CMA-ES
(``cma``) on the same smoothed cost, the same batch, for the same wall time (compilation
apart). Evaluation: the real-time (hard) loop over full cycles on seeds 10000.., on the
level-two plant and (``--level-one-seeds``) on the level-one plant.

Run: .venv/bin/python experiments/tune_exhaust.py [--out DIR] [--iters N] [--runs R]
     [--eval-seeds N] [--eval-cycles C] [--level-one-seeds K] [--level-one-cycles C]
Writes DIR/tune_exhaust.json, DIR/tune_exhaust_gains.json, DIR/tune_exhaust_cost.png.
"""

import argparse
import dataclasses
import json
import os
import time

import numpy as np

from epvajax import atomic_write_text, save_figure
from epvajax.exhaust import default_settings
from epvajax.tune import (
    ExhaustTuneSettings,
    cma_tune,
    evaluate_exhaust,
    exhaust_cost,
    exhaust_from_unconstrained,
    exhaust_to_unconstrained,
    plot_cost_history,
    read_gains,
    tune_exhaust,
)

THESIS = dict(first_cycle_chamber_mm=0.7, steady_state_below_mm=1.0, line="L1831")


def _stats(ev):
    f = ev["first_errors"]
    return dict(first_cycle_max_mm=float(np.max(f)), first_cycle_mean_mm=float(np.mean(f)),
                first_cycle_max_per_change_mm=np.max(f, axis=0).round(3).tolist(),
                steady_max_mm=float(np.max(ev["steady_max"])),
                steady_rms_mm=float(np.sqrt(np.mean(ev["steady_rms"] ** 2))),
                solver_failures=ev["solver_failures"], runs=len(ev["seeds"]),
                cycles_per_step=ev["cycles_per_step"])


def _evaluate(rows, label, values, ts, seeds, plant, cycles, feedforward="predictive"):
    for case in ts.cases:
        t0 = time.time()
        ev = evaluate_exhaust(values, ts, seeds, case=case, plant=plant,
                              cycles_per_step=cycles, feedforward=feedforward)
        rows[f"{plant}/{case}/{label}"] = dict(_stats(ev), wall_s=time.time() - t0)
        print(f"{plant}/{case}/{label}", json.dumps(rows[f"{plant}/{case}/{label}"]),
              flush=True)


def _level_one_only(a, ts):
    """Hand against the gains file on the level-one chamber case (tuned on level two)."""
    rows = {}
    seeds = list(range(10_000, 10_000 + a.level_one_seeds))
    ts = dataclasses.replace(ts, cases=("chamber",))
    _evaluate(rows, "hand", {}, ts, seeds, "level_one", a.level_one_cycles)
    values, meta = {}, {}
    if a.level_one_only != "hand":  # "hand": the hand settings' row only
        while a.wait and not os.path.exists(a.level_one_only):
            time.sleep(10)
        _, values, meta = read_gains(a.level_one_only)
        _evaluate(rows, "tuned", values, ts, seeds, "level_one", a.level_one_cycles)
    out = dict(date=time.strftime("%Y-%m-%d"), gains=a.level_one_only, tuned=values,
               tuned_for=meta.get("tuned_for", {}), evaluation=rows, thesis=THESIS)
    atomic_write_text(os.path.join(a.out, "tune_exhaust_level_one.json"),
                      json.dumps(out, indent=1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--eval-seeds", type=int, default=10)
    ap.add_argument("--eval-cycles", type=int, default=10)
    ap.add_argument("--level-one-seeds", type=int, default=0)
    ap.add_argument("--level-one-cycles", type=int, default=3)
    ap.add_argument("--level-one-only", metavar="GAINS",
                    help="skip the tuning: evaluate the hand settings and this gains file on "
                    "the level-one plant's chamber case (DIR/tune_exhaust_level_one.json); "
                    "'hand': the hand settings only")
    ap.add_argument("--wait", action="store_true",
                    help="with --level-one-only: build the plant first, then wait for GAINS")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    ts = ExhaustTuneSettings(seeds=tuple(range(a.runs)), iters=a.iters)
    if a.level_one_only:
        return _level_one_only(a, ts)
    res = tune_exhaust(ts)
    res.write(os.path.join(a.out, "tune_exhaust_gains.json"))
    grad_wall = float(res.wall_s[-1] - res.wall_s[0])
    # CMA-ES: the same smoothed cost and batch, the gradient run's wall time (after compile)
    value = lambda th: exhaust_cost(th, ts, ts.seeds)  # noqa: E731
    theta0 = exhaust_to_unconstrained(default_settings(), ts.tunable)
    value(theta0)  # compile
    cm = cma_tune(value, theta0, wall_s=grad_wall, sigma0=0.3)
    best_cma = exhaust_from_unconstrained(cm["best"], default_settings())
    cma_values = {k: float(getattr(best_cma, k)) for k in ts.tunable}
    out = dict(
        date="2026-12-17", tuned=res.values, hand=res.hand, cma=cma_values,
        cost=dict(hand_hard=res.cost_before, tuned_hard=res.cost_after,
                  tuned_smoothed=float(np.min(res.history)),
                  cma_smoothed=float(cm["best_cost"]),
                  cma_hard=float(exhaust_cost({k: float(v) for k, v in cm["best"].items()},
                                              ts, ts.seeds, smooth=False))),
        gradient=dict(iters=a.iters, wall_s=grad_wall, compile_s=res.compile_s,
                      history=[float(c) for c in res.history]),
        cma_run=dict(evaluations=cm["evaluations"], wall_s=float(cm["wall_s"][-1])),
        thesis=THESIS, evaluation={},
    )  # fmt: skip
    fig = plot_cost_history({
        "gradient (Adam)": (res.wall_s - res.wall_s[0], np.minimum.accumulate(res.history)),
        "CMA-ES": (cm["wall_s"], cm["history"]),
    }, against="wall time (s)", title="exhaust tuning: smoothed cost, best so far")
    save_figure(fig, os.path.join(a.out, "tune_exhaust_cost.png"))
    seeds = list(range(10_000, 10_000 + a.eval_seeds))
    rows = out["evaluation"]
    for label, vals, ff in [("hand", {}, "predictive"), ("hand_table", {}, "table"),
                            ("tuned", res.values, "predictive"),
                            ("cma", cma_values, "predictive")]:
        _evaluate(rows, label, vals, ts, seeds, "level_two", a.eval_cycles, ff)
    if a.level_one_seeds:
        l1 = seeds[: a.level_one_seeds]
        for label, vals in [("hand", {}), ("tuned", res.values)]:
            _evaluate(rows, label, vals, ts, l1, "level_one", a.level_one_cycles)
    atomic_write_text(os.path.join(a.out, "tune_exhaust.json"), json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
