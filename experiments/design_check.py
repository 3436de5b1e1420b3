"""Check the D-optimal bench design on synthetic data (docs/DESIGN.md, docs/RESULTS.md).

1. The design: ``epvajax.design.design_plan`` on a candidate grid (default
   ``experiments/design_grid.toml``: 30-60 psi, the chapter-2 periods, duties and lags;
   chapter2 preset), K cycles (default 18), free ``c_f,cd_in,cd_out,alpha_p``; its
   predicted (Fisher) standard errors beside the same K cycles spread over the chapter-2
   operating matrix's 18 points, and the design restricted to those 18 points.
2. Monte-Carlo (``--seeds N``, default 20; 0 skips it): per seed, synthetic recordings
   (``epvajax.bench.synthesize``, the truth = the preset; 15 um noise, 0.05 ms solenoid
   jitter, 0.04 mm offset) at the designed plan's points (one recording per point, its
   count of cycles) and at the matrix plan's, each fitted (``epvajax.fitting.fit``, same
   free parameters, every cycle, started 5-10 % off the truth); the det of each fit's
   covariance and whether each 95 % interval holds the truth.

Run: ``.venv/bin/python experiments/design_check.py [--seeds 20] [--plans design,matrix]
[--json out.json]``. A fit of 18 cycles takes minutes on 2 shared cores: size --seeds.
"""

import argparse
import json
import pathlib
import time

import numpy as np

import epvajax as e
from epvajax import design, fitting
from epvajax.units import MM, MS

FREE = ("c_f", "cd_in", "cd_out", "alpha_p")
#: Start values of the fits, relative to the truth (5-10 % off, alternating sides).
START = {"c_f": 1.10, "cd_in": 0.93, "cd_out": 1.06, "alpha_p": 0.95}
NOISE = design.DEFAULT_SIGMA  # m, the design's sigma
JITTER = 0.05 * MS  # s per solenoid, as the shipped recordings
OFFSET = 0.04 * MM  # m, as the shipped recordings
GRID = pathlib.Path(__file__).with_name("design_grid.toml")


def recordings(truth, plan, seed):
    """One synthetic recording per (operating point, count) of ``plan``."""
    recs = []
    for k, (op, n) in enumerate(plan):
        rec, _ = e.bench.synthesize(truth, op, cycles=int(n), noise=NOISE, jitter=JITTER,
                                    offset=OFFSET, seed=1000 * seed + k)
        recs.append(rec)
    return recs


def fit_once(truth, plan, seed):
    """Fit the recordings of ``plan`` at ``seed``: values, se, covariance, coverage."""
    recs = recordings(truth, plan, seed)
    start = e.replace_params(truth, **{n: float(getattr(truth, n)) * START[n] for n in FREE})
    t0 = time.perf_counter()
    res = fitting.fit(recs, start, fitting.FitSettings(free=FREE, max_cycles=None),
                      labels=[f"p{k}" for k in range(len(recs))])
    idx = [res.names.index(n) for n in FREE]
    se = np.array([res.parameters[n].stderr for n in FREE])
    cov = res.correlation[np.ix_(idx, idx)] * np.outer(se, se)
    cover = {n: bool(res.parameters[n].ci95[0] <= float(getattr(truth, n))
                     <= res.parameters[n].ci95[1]) for n in FREE}
    return dict(seed=seed, converged=bool(res.converged), wall_s=time.perf_counter() - t0,
                values={n: res.parameters[n].value for n in FREE},
                stderr=dict(zip(FREE, se.tolist())), log_det_cov=float(np.linalg.slogdet(cov)[1]),
                covers=cover, sigma_mm=float(res.residual_stats.get("sigma_mm", np.nan)))


def predicted(r):
    """The predicted (Fisher, at the truth) figures of a design result."""
    sub = design.d_optimal_counts(r.matrix_info, r.budget)  # the design on the 18 points
    out = dict(r.summary())
    out["matrix_only_design"] = dict(
        counts=[int(n) for n in sub],
        stderr=dict(zip(FREE, map(float, design.plan_stderr(r.matrix_info, sub)))),
        log_det=design.logdet(np.einsum("i,ijk->jk", sub, r.matrix_info)))
    sub_log_det = out["matrix_only_design"]["log_det"]
    out["matrix_only_det_ratio"] = float(np.exp(r.matrix_log_det - sub_log_det))
    return out, sub


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", default=str(GRID))
    ap.add_argument("--budget", type=int, default=18)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--plans", default="design,matrix")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file")
    args = ap.parse_args()
    truth = e.default_params("chapter2")
    t0 = time.perf_counter()
    r = design.design_plan(args.grid, FREE, args.budget, params=truth, sigma=NOISE)
    pred, _ = predicted(r)
    pred["design_wall_s"] = time.perf_counter() - t0
    print(json.dumps({k: pred[k] for k in ("plan", "stderr", "matrix_stderr", "det_ratio",
                                           "volume_ratio", "efficiency_bound",
                                           "matrix_only_det_ratio", "design_wall_s")}, indent=1))
    plans = {"design": r.chosen(),
             "matrix": [(op, int(n)) for op, n in zip(r.matrix_points, r.matrix_counts) if n]}
    out = {"predicted": pred, "fits": {}}
    for name in args.plans.split(","):
        runs = out["fits"].setdefault(name, [])
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            runs.append(fit_once(truth, plans[name], seed))
            print(name, json.dumps(runs[-1]), flush=True)
            if args.json:
                e.atomic_write_text(args.json, json.dumps(out, indent=1) + "\n")
    for name, runs in out["fits"].items():
        if runs:
            cover = {n: sum(x["covers"][n] for x in runs) for n in FREE}
            print(f"{name}: {len(runs)} fits, converged {sum(x['converged'] for x in runs)}, "
                  f"mean log det cov {np.mean([x['log_det_cov'] for x in runs]):.3f}, "
                  f"95 % coverage {cover}")
    if args.json:
        e.atomic_write_text(args.json, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
