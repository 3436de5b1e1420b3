"""Gradient tuning of the intake loop: one tuning step (cost and gradient over the batch)
against one cost evaluation, as a ratio, compile times apart; wall time to a tuned result.

Run: .venv/bin/python benchmarks/tune.py [--runs 4] [--per 6] [--iters 0] [--repeat 3]
(the level-two stand-in at 1200 rpm; --iters N > 0 also times a whole tune_intake of N
iterations).
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from epvajax.tune import (
    IntakeTuneSettings,
    intake_problem,
    make_cost,
    seed_keys,
    to_unconstrained,
    tune_intake,
)


def _time(f, x, repeat):
    t0 = time.perf_counter()
    jax.block_until_ready(f(x))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        best = min(best, time.perf_counter() - t0)
    return first - best, best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--per", type=int, default=6)
    ap.add_argument("--iters", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mode", default="forward", choices=("forward", "reverse"))
    a = ap.parse_args()
    ts = IntakeTuneSettings(runs=a.runs, cycles_per_step=a.per, iters=a.iters)
    pr = intake_problem(ts)
    keys = seed_keys(ts.seed_list)
    th = to_unconstrained(pr.settings, ts.free_names)
    vg, v = make_cost(pr, keys, ts.weights, smooth=True, mode=a.mode)
    c_cost, t_cost = _time(v, th, a.repeat)
    c_step, t_step = _time(vg, th, a.repeat)
    out = dict(runs=a.runs, cycles=pr.n_cycles, tuned=len(th), mode=a.mode,
               cost_s=t_cost, step_s=t_step, ratio=t_step / t_cost,
               compile_cost_s=c_cost, compile_step_s=c_step)
    if a.iters:
        t0 = time.perf_counter()
        res = tune_intake(ts, problem=pr, progress=False)
        out.update(tune_wall_s=time.perf_counter() - t0, tune_compile_s=res.compile_s,
                   cost_before=res.cost_before, cost_after=res.cost_after)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
