"""Gradient tuning of the intake loop (Ch. 5), checked and judged.

1. ``--gradcheck``: the gradient of the batch-averaged smoothed cost (forward mode) against
   central differences of that same cost (common random numbers, step ``--step`` in log
   space), and the hard (unsmoothed) cost's central differences beside it.
2. default: tune on the tuning seeds (< 10000) by clipped Adam, CMA-ES on the same cost and
   batch for the same wall time (cost against wall time for both, one plot), then the hand,
   tuned and CMA-ES settings on 10 evaluation seeds (>= 10000) on the plant of ``--eval-plant``
   (``--eval-runs``, nominal; ``--plants N`` adds N plants with c_f, cd_in, cd_out and supply
   scaled by U[0.9, 1.1]).

Run: .venv/bin/python experiments/tune_intake.py [--gradcheck] [--rpm 1200] [--runs 4]
[--per 6] [--iters 20] [--eval-plant level_two|level_one] [--eval-runs 10] [--plants 0]
[--free a,b] [--open-cycles N] [--tune-plant level_two|level_one]
Writes experiments/out/tune_intake_<rpm>.json and tune_intake_<rpm>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax.numpy as jnp
import numpy as np

import epvajax as ej
from epvajax.tune import (
    EVAL_SEED_MIN,
    IntakeTuneSettings,
    cma_tune,
    evaluate_intake,
    from_unconstrained,
    intake_problem,
    make_cost,
    plot_cost_history,
    seed_keys,
    to_unconstrained,
    tune_intake,
)

OUT = os.path.join(os.path.dirname(__file__), "out")


def gradcheck(ts, step):
    pr = intake_problem(ts)
    keys = seed_keys(ts.seed_list)
    th = to_unconstrained(pr.settings, ts.free_names)
    vg, v = make_cost(pr, keys, ts.weights, smooth=True)
    _, vh = make_cost(pr, keys, ts.weights, smooth=False)
    t0 = time.time()
    c, g = vg(th)
    t_grad = time.time() - t0
    g = {k: float(x) for k, x in g.items()}
    fd, fdh = {}, {}
    for k in th:
        up = dict(th, **{k: th[k] + step})
        dn = dict(th, **{k: th[k] - step})
        fd[k] = (float(v(up)) - float(v(dn))) / (2 * step)
        fdh[k] = (float(vh(up)) - float(vh(dn))) / (2 * step)
    norm = float(np.sqrt(sum(x * x for x in g.values())))
    rel = {k: abs(g[k] - fd[k]) / norm for k in g}
    relh = {k: abs(g[k] - fdh[k]) / norm for k in g}
    return dict(cost=float(c), hard_cost=float(vh(th)), step=step, grad=g, fd_smooth=fd,
                fd_hard=fdh, grad_norm=norm, max_rel_err_smooth=max(rel.values()),
                max_rel_err_hard=max(relh.values()), rel_err_smooth=rel, rel_err_hard=relh,
                first_call_s=t_grad)


def _scaled_params(p, rng):
    """The bench preset with c_f, cd_in, cd_out scaled by U[0.9, 1.1] each (the supply's
    factor is returned apart)."""
    import equinox as eqx

    f = rng.uniform(0.9, 1.1, 4)
    q = eqx.tree_at(lambda q: (q.c_f, q.cd_in, q.cd_out), p,
                    (p.c_f * f[0], p.cd_in * f[1], p.cd_out * f[2]))
    return q, float(f[3])


def evaluate(ts, settings_by_name, eval_plant, n_eval, n_plants, seed=0):
    """Each settings on the nominal plant and on ``n_plants`` scaled plants."""
    import equinox as eqx

    seeds = list(range(EVAL_SEED_MIN, EVAL_SEED_MIN + n_eval))
    out = {}
    pr = intake_problem(ts, plant=eval_plant)
    cases = [("nominal", pr)]
    rng = np.random.default_rng(seed)
    for i in range(n_plants):
        q, fs = _scaled_params(ej.default_params("bench"), rng)
        pi = intake_problem(ts, plant=eval_plant, params=q)
        if eval_plant == "level_one":
            d = pi.plant.drive
            pi = eqx.tree_at(lambda z: z.plant.drive.supply, pi,
                             (d.supply - 101325.0) * fs + 101325.0)
        else:
            pi = eqx.tree_at(lambda z: z.plant.p2.f_air, pi, pi.plant.p2.f_air * fs)
        cases.append((f"plant{i}", pi))
    for name, s_vals in settings_by_name.items():
        res = []
        for case, p in cases:
            th = {k: jnp.log(jnp.float64(v)) for k, v in s_vals.items()}
            s = from_unconstrained(th, p.settings, smooth=False)
            t0 = time.time()
            ev = evaluate_intake(p, s, seeds)
            fe = ev["first_errors"]
            res.append(dict(case=case, wall_s=time.time() - t0,
                            within_0p5=float(np.mean(np.abs(fe) <= 0.5)),
                            max_abs_first=float(np.nanmax(np.abs(fe))),
                            max_abs_steady=float(np.nanmax(ev["max_abs_steady"])),
                            three_sigma_9mm=ev["three_sigma_9mm"],
                            switched=float(np.mean(ev["switched"])),
                            first_errors=fe.tolist()))
            print(name, json.dumps({k: v for k, v in res[-1].items() if k != "first_errors"}),
                  flush=True)
        out[name] = res
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gradcheck", action="store_true")
    ap.add_argument("--step", type=float, default=1e-3)
    ap.add_argument("--rpm", type=float, default=1200.0)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--per", type=int, default=6)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--eval-plant", default="level_two")
    ap.add_argument("--eval-runs", type=int, default=10)
    ap.add_argument("--plants", type=int, default=0)
    ap.add_argument("--no-cma", action="store_true")
    ap.add_argument("--free", default=None,
                    help="comma-separated tuned names (default: tune.LIFT_TUNABLE)")
    ap.add_argument("--open-cycles", type=int, default=None,
                    help="cycles allowed before the switch (default min_open_cycles + 10)")
    ap.add_argument("--tune-plant", default="level_two",
                    help="the plant the cost runs on (level_two: the stand-in; level_one)")
    a = ap.parse_args()
    os.makedirs(OUT, exist_ok=True)
    free = None if a.free is None else tuple(a.free.split(","))
    ts = IntakeTuneSettings(rpm=a.rpm, runs=a.runs, cycles_per_step=a.per, iters=a.iters,
                            learning_rate=a.lr, free=free, open_cycles=a.open_cycles,
                            tune_plant=a.tune_plant)
    tag = f"{int(a.rpm)}" + ("" if a.tune_plant == "level_two" else f"_{a.tune_plant}")
    if a.gradcheck:
        r = gradcheck(ts, a.step)
        print(json.dumps(r, indent=1))
        ej.atomic_write_text(os.path.join(OUT, f"tune_gradcheck_{tag}.json"),
                             json.dumps(r, indent=2))
        return
    t0 = time.time()
    res = tune_intake(ts, progress=True)
    t_tune = time.time() - t0
    out = dict(settings=ts.__dict__, tuned=res.values, hand=res.hand,
               cost_before=res.cost_before, cost_after=res.cost_after,
               history=res.history.tolist(), wall_s=res.wall_s.tolist(),
               compile_s=res.compile_s, tune_wall_s=t_tune)
    curves = {"gradient (Adam)": (res.wall_s, np.minimum.accumulate(res.history))}
    settings = {"hand": res.hand, "tuned": res.values}
    if not a.no_cma:
        pr = intake_problem(ts)
        _, v = make_cost(pr, seed_keys(ts.seed_list), ts.weights, smooth=True)
        th0 = to_unconstrained(pr.settings, ts.free_names)
        v(th0)  # compile apart
        cm = cma_tune(v, th0, wall_s=float(res.wall_s[-1] - res.wall_s[0]))
        curves["CMA-ES"] = (cm["wall_s"], cm["history"])
        s_c = from_unconstrained(cm["best"], pr.settings, smooth=False)
        settings["cma"] = {k: float(getattr(s_c, k)) for k in ts.free_names}
        out.update(cma_best_cost=cm["best_cost"], cma_evaluations=cm["evaluations"])
    fig = plot_cost_history(curves, against="wall time (s)",
                            title=f"intake tuning, {int(a.rpm)} rpm: best smoothed cost")
    ej.save_figure(fig, os.path.join(OUT, f"tune_intake_{tag}.png"))
    out["evaluation"] = evaluate(ts, settings, a.eval_plant, a.eval_runs, a.plants)
    out["eval_plant"] = a.eval_plant
    ej.atomic_write_text(os.path.join(OUT, f"tune_intake_{tag}.json"),
                         json.dumps(out, indent=2, default=float))
    print(json.dumps({k: v for k, v in out.items() if k != "evaluation"}, default=float))


if __name__ == "__main__":
    main()
