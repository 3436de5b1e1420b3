"""Gradient tuning of the intake loop (Ch. 5), checked and judged.

1. ``--gradcheck``: the gradient of the batch-averaged smoothed cost (forward mode) against
   central differences of that same cost (common random numbers, step ``--step`` in log
   space), and the hard (unsmoothed) cost's central differences beside it.
2. default: tune on the tuning seeds (< 10000) by clipped Adam (or read a tuned gains file,
   ``--gains``: its batch, cycles and cost history), CMA-ES on the same cost and batch for
   the same wall time, the compilation apart (or read its gains file, ``--cma-gains``); cost
   against wall time for both, one plot; then the hand, tuned and CMA-ES settings on
   ``--eval-runs`` evaluation seeds (>= 10000) on the plant of ``--eval-plant``, nominal, and
   with ``--plants N`` N plants whose c_f, cd_in, cd_out and supply are scaled by
   U[0.9, 1.1] each; ``--eval-per`` closed-loop cycles per step in the evaluation.
3. ``--slope-plants N``: only the step transfer's prior mean calibrated on the nominal
   tuning plant and N plants scaled as the evaluation's, drawn from another numpy seed
   (``--slope-plant-seed``, not 0), on the tuning seeds; a gains file for ``--gains``.
4. ``--trace N --gains FILE``: only the per-cycle records of evaluation case N for the hand
   and the file's settings, and the reduced model's feedforward at the largest reference
   against C_f1.

Run: .venv/bin/python experiments/tune_intake.py [--gradcheck] [--rpm 1200] [--runs 4]
[--per 6] [--iters 20] [--gains FILE] [--cma-gains FILE] [--cma-wall S] [--no-cma]
[--eval-plant level_two|level_one] [--eval-runs 10] [--eval-per N] [--plants 0]
[--free a,b] [--open-cycles N] [--tune-plant level_two|level_one]
[--slope-plants N [--slope-plant-seed 1] [--slope-rounds 3]] [--trace N [--trace-seeds A,B]]
Writes experiments/out/tune_intake_<rpm>.json (the evaluation as it goes), .png (the cost
against wall time), and tune_cma_<rpm>.json (CMA-ES's best settings, a gains file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epvajax as ej
from epvajax.intake import delta1_exact
from epvajax.level_two import peak_after_pulse
from epvajax.tune import (
    EVAL_SEED_MIN,
    IntakeTuneSettings,
    apply_gains,
    calibrate_slope_mean,
    cma_tune,
    evaluate_intake,
    evaluation_seeds,
    from_unconstrained,
    intake_problem,
    make_cost,
    plot_cost_history,
    read_gains,
    rollout,
    seed_keys,
    to_unconstrained,
    tune_intake,
    write_gains,
)

OUT = os.path.join(os.path.dirname(__file__), "out")


def gradcheck(ts, step):
    pr = intake_problem(ts, adjoint="forward")  # the level-one plant's jvp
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


def slope_on_plants(ts, n_plants, plant_seed, rounds, tag):
    """``slope_mean`` calibrated (:func:`~epvajax.tune.calibrate_slope_mean`, tuning seeds)
    on the nominal tuning plant and ``n_plants`` plants scaled as the evaluation's (c_f,
    cd_in, cd_out, supply by U[0.9, 1.1]) but drawn from numpy seed ``plant_seed`` (not
    the evaluation plants' 0); then the hard cost on those plants at the result. Writes
    the gains file ``gains_<tag>.json`` that ``--gains`` evaluates."""
    if plant_seed == 0:
        raise ej.EpvaError("--slope-plant-seed 0 draws the evaluation plants: use another")
    t0 = time.time()
    cases = eval_cases(ts, ts.tune_plant, n_plants, ts.cycles_per_step, seed=plant_seed)
    s0 = cases[0][1].settings
    arr = lambda pr, m: eqx.tree_at(lambda z: z.settings.slope_mean, pr,  # noqa: E731
                                    jnp.float64(m))
    problems = [arr(pr, s0.slope_mean) for _, pr, _ in cases]
    keys = seed_keys(ts.seed_list)
    mean, hist = calibrate_slope_mean(problems, keys, rounds=rounds, weights=ts.weights)
    last = calibrate_slope_mean([arr(pr, mean) for pr in problems], keys, rounds=1,
                                weights=ts.weights)[1][0]
    hist.append(dict(prior=mean, hard_cost=last["hard_cost"], slopes=last["slopes"]))
    tf = dict(method="calibrate_slope_mean on scaled tuning plants",
              references_mm=list(ts.references_mm), cycles_per_step=ts.cycles_per_step,
              runs=ts.runs, seeds=list(ts.seed_list), iterations=0,
              learning_rate=ts.learning_rate, tune_plant=ts.tune_plant,
              open_cycles=ts.open_cycles, free=["slope_mean"], slope_rounds=rounds,
              tuning_plants=dict(nominal=True, scaled=n_plants, numpy_seed=plant_seed,
                                 factors_cf_cdin_cdout_supply=[f for _, _, f in cases]),
              weights=dict(steady=ts.weights[0], first_cycle=ts.weights[1],
                           effort=ts.weights[2]),
              slope_calibration=hist, cost_before=hist[0]["hard_cost"],
              cost_after=last["hard_cost"], smoothed_cost_history=[], iteration_wall_s=[],
              compile_s=0.0, wall_s=time.time() - t0,
              hand={"slope_mean": float(s0.slope_mean)})
    path = os.path.join(OUT, f"gains_{tag}.json")
    write_gains(path, "intake", ts.rpm, ts.plant, {"slope_mean": mean}, tf)
    print(json.dumps(dict(slope_mean=mean, rounds=[(h["prior"], h["hard_cost"]) for h in hist],
                          wall_s=tf["wall_s"], out=path)), flush=True)
    return path


def trace_case(ts, case, settings_by_name, seeds, tag):
    """Per-cycle records of one evaluation case (0 the nominal plant, i + 1 scaled plant i)
    on evaluation ``seeds`` for each settings, and the reduced model's feedforward at the
    largest reference against C_f1 (pulse width, the model's peak at it, its lift
    sensitivity g): writes ``tune_intake_<tag>_trace<case>.json``."""
    name, pr, f = eval_cases(ts, "level_one", max(case, 0), ts.cycles_per_step)[case]
    keys = seed_keys(evaluation_seeds(seeds))
    run = eqx.filter_jit(lambda p_, s_, k_: rollout(p_, s_, k_, checkpoint=False))
    out = dict(case=name, factors_cf_cdin_cdout_supply=f, seeds=list(seeds), records={})
    for sname, s_vals in settings_by_name.items():
        ks = list(s_vals)
        s = from_unconstrained({}, eqx.tree_at(lambda q: tuple(getattr(q, k) for k in ks),
                                               pr.settings,
                                               tuple(jnp.float64(s_vals[k]) for k in ks)),
                               smooth=False)
        rec = run(pr, s, keys)
        out["records"][sname] = {k: np.asarray(v).tolist() for k, v in rec.items()}
    y = float(max(ts.references_mm)) * 1e-3
    rows = []
    for c1 in np.linspace(60.0, 66.0, 13):
        q = eqx.tree_at(lambda m: m.c_f1, pr.model, jnp.float64(c1))
        w = delta1_exact(pr.model, c1, y)
        pk, g = jax.jvp(lambda x: peak_after_pulse(q, x)[0], (w,), (jnp.ones_like(w),))
        rows.append(dict(c_f1=float(c1), width_ms=float(w) * 1e3, model_peak_mm=float(pk) * 1e3,
                         g_m_per_s=float(g)))
    out["feedforward_at_largest_reference"] = dict(reference_mm=y * 1e3, rows=rows)
    for r in rows:
        print(json.dumps(r), flush=True)
    path = os.path.join(OUT, f"tune_intake_{tag}_trace{case}.json")
    ej.atomic_write_text(path, json.dumps(out))
    print(path)


def _scaled_params(p, rng):
    """The bench preset with c_f, cd_in, cd_out scaled by U[0.9, 1.1] each (the supply's
    factor is returned apart)."""
    f = rng.uniform(0.9, 1.1, 4)
    q = eqx.tree_at(lambda q: (q.c_f, q.cd_in, q.cd_out), p,
                    (p.c_f * f[0], p.cd_in * f[1], p.cd_out * f[2]))
    return q, f


def eval_cases(ts, eval_plant, n_plants, per, seed=0):
    """The nominal problem and ``n_plants`` scaled ones (arrays: one compiled program for
    all), with the scale factors drawn."""
    pr = intake_problem(ts, plant=eval_plant, cycles_per_step=per)
    cases = [("nominal", pr, [1.0, 1.0, 1.0, 1.0])]
    rng = np.random.default_rng(seed)
    for i in range(n_plants):
        q, f = _scaled_params(ej.default_params("bench"), rng)
        pi = intake_problem(ts, plant=eval_plant, params=q, cycles_per_step=per)
        if eval_plant == "level_one":
            d = pi.plant.drive
            pi = eqx.tree_at(lambda z: z.plant.drive.supply, pi,
                             (d.supply - 101325.0) * f[3] + 101325.0)
        else:  # the stand-in: the air force scales with the gauge supply
            pi = eqx.tree_at(lambda z: z.plant.p2.f_air, pi, pi.plant.p2.f_air * f[3])
        cases.append((f"plant{i}", pi, [float(x) for x in f]))
    return cases


def _row(case, factors, ev, wall):
    fe = ev["first_errors"]
    return dict(case=case, factors_cf_cdin_cdout_supply=factors, wall_s=wall,
                within_0p5=float(np.mean(np.abs(fe) <= 0.5)),
                max_abs_first=float(np.nanmax(np.abs(fe))),
                max_abs_steady=float(np.nanmax(ev["max_abs_steady"])),
                three_sigma_9mm=ev["three_sigma_9mm"], n_three_sigma=ev["n_three_sigma"],
                switched=float(np.mean(ev["switched"])), first_errors=fe.tolist(),
                max_abs_steady_per_seed=ev["max_abs_steady"].tolist())


def evaluate(cases, settings_by_name, n_eval, on_row=None):
    """Each settings (``{name: value}``, SI) on every case, on ``n_eval`` evaluation seeds:
    all cases and seeds vmapped in one call per settings (one compiled program)."""
    seeds = list(range(EVAL_SEED_MIN, EVAL_SEED_MIN + n_eval))
    out = {}
    for name, s_vals in settings_by_name.items():
        base = cases[0][1].settings
        apply_gains(base, s_vals, valve="intake", expected_valve="intake")  # the names
        keys = list(s_vals)  # arrays, not floats: one compiled program for every settings
        s = from_unconstrained({}, eqx.tree_at(lambda q: tuple(getattr(q, k) for k in keys),
                                               base, tuple(jnp.float64(s_vals[k]) for k in keys)),
                               smooth=False)
        t0 = time.time()
        evs = evaluate_intake([p for _, p, _ in cases], s, seeds)
        wall = time.time() - t0
        out[name] = [_row(case, f, ev, wall) for (case, _, f), ev in zip(cases, evs)]
        for r in out[name]:
            print(name, json.dumps({k: v for k, v in r.items()
                                    if k not in ("first_errors", "max_abs_steady_per_seed")}),
                  flush=True)
        if on_row is not None:
            on_row(out)
    return out


def summary(evaluation):
    """Per settings: the figures over all (case, seed, step) pairs; 3 sigma and steady error
    on the nominal plant and the worst scaled plant."""
    out = {}
    for name, rows in evaluation.items():
        fe = np.abs(np.concatenate([np.asarray(r["first_errors"]).ravel() for r in rows]))
        nom = [r for r in rows if r["case"] == "nominal"]
        sc = [r for r in rows if r["case"] != "nominal"]
        out[name] = dict(
            cases=len(rows), pairs=int(fe.size), within_0p5=float(np.mean(fe <= 0.5)),
            max_abs_first=float(np.nanmax(fe)),
            max_abs_steady=max(r["max_abs_steady"] for r in rows),
            three_sigma_9mm_nominal=nom[0]["three_sigma_9mm"] if nom else None,
            three_sigma_9mm_scaled_max=max((r["three_sigma_9mm"] for r in sc), default=None),
            three_sigma_9mm_scaled_mean=(float(np.mean([r["three_sigma_9mm"] for r in sc]))
                                         if sc else None),
            max_abs_steady_nominal=nom[0]["max_abs_steady"] if nom else None)
    return out


def _adam_from_gains(path):
    """Tuned values and the Adam curve (cost, wall time after each iteration) of a gains
    file of ``epvajax tune intake``."""
    valve, values, meta = read_gains(path)
    tf = meta["tuned_for"]
    hist = np.asarray(tf["smoothed_cost_history"])
    if "iteration_wall_s" in tf:
        wall = np.asarray(tf["iteration_wall_s"])
    else:  # an older file: the iterations spaced evenly over the tune's wall time
        wall = tf["wall_s"] * np.arange(1, hist.size + 1) / hist.size
    return values, tf, hist, wall


def _settings_from(a):
    free = None if a.free is None else tuple(a.free.split(","))
    kw = dict(rpm=a.rpm, runs=a.runs, cycles_per_step=a.per, iters=a.iters,
              learning_rate=a.lr, free=free, open_cycles=a.open_cycles,
              tune_plant=a.tune_plant)
    if a.gains:  # the same cost and batch as the tune that wrote the file
        _, values, meta = read_gains(a.gains)
        tf = meta["tuned_for"]
        kw.update(rpm=meta["rpm"], runs=tf["runs"], cycles_per_step=tf["cycles_per_step"],
                  iters=tf["iterations"], learning_rate=tf["learning_rate"],
                  seeds=tuple(tf["seeds"]), free=tuple(values), tune_plant=tf["tune_plant"],
                  open_cycles=tf.get("open_cycles", a.open_cycles),
                  weights=(tf["weights"]["steady"], tf["weights"]["first_cycle"],
                           tf["weights"]["effort"]))
    return IntakeTuneSettings(**kw)


def _gradient_part(a, ts, out):
    """The Adam tune (or the gains file's): tuned and hand values, the curve."""
    if a.gains:
        values, tf, hist, wall = _adam_from_gains(a.gains)
        out.update(gains_file=a.gains, tuned=values, hand=tf["hand"],
                   cost_before=tf["cost_before"], cost_after=tf["cost_after"],
                   history=hist.tolist(), wall_s=wall.tolist(), tune_wall_s=tf["wall_s"],
                   compile_s=tf.get("compile_s"))
        return values, tf["hand"], (wall, np.minimum.accumulate(hist))
    t0 = time.time()
    res = tune_intake(ts, progress=True)
    out.update(tuned=res.values, hand=res.hand, cost_before=res.cost_before,
               cost_after=res.cost_after, history=res.history.tolist(),
               wall_s=res.wall_s.tolist(), compile_s=res.compile_s,
               tune_wall_s=time.time() - t0)
    return res.values, res.hand, (res.wall_s, np.minimum.accumulate(res.history))


def _cma_run(a, ts, budget, tag):
    """CMA-ES on the same smoothed cost and batch for ``budget`` s (its compilation apart);
    its record written as a gains file (``tune_cma_<tag>.json``) with every improvement."""
    pr = intake_problem(ts)
    _, v = make_cost(pr, seed_keys(ts.seed_list), ts.weights, smooth=True)
    th0 = to_unconstrained(pr.settings, ts.free_names)
    t0 = time.time()
    v(th0)  # compile apart
    compile_s = time.time() - t0
    print(f"CMA-ES: compiled in {compile_s:.0f} s; budget {budget:.0f} s", flush=True)
    cm = cma_tune(v, th0, wall_s=budget)
    s_c = from_unconstrained(cm["best"], pr.settings, smooth=False)
    values = {k: float(getattr(s_c, k)) for k in ts.free_names}
    tf = dict(method="CMA-ES (cma_tune, sigma0 0.3)", runs=ts.runs,
              cycles_per_step=ts.cycles_per_step, seeds=list(ts.seed_list),
              tune_plant=ts.tune_plant, budget_s=budget, compile_s=compile_s,
              evaluations=cm["evaluations"], cost_before=float(cm["history"][0]),
              cost_after=cm["best_cost"], history=cm["history"].tolist(),
              iteration_wall_s=cm["wall_s"].tolist(), improvements=cm["improvements"])
    path = os.path.join(OUT, f"tune_cma_{tag}.json")
    write_gains(path, "intake", ts.rpm, ts.plant, values, tf)
    print(f"CMA-ES: {cm['evaluations']} evaluations, best {cm['best_cost']:.5g}; {path}",
          flush=True)
    return path


def _cma_part(a, ts, span, tag, out):
    """CMA-ES's best settings within Adam's ``span`` (s after each side's compilation and
    first cost) and its curve, from ``--cma-gains`` or a run of that budget."""
    path = a.cma_gains or _cma_run(a, ts, a.cma_wall or span, tag)
    _, _, meta = read_gains(path)
    tf = meta["tuned_for"]
    wall, hist = np.asarray(tf["iteration_wall_s"]), np.asarray(tf["history"])
    inside = [m for m in tf["improvements"] if m["wall_s"] <= span]
    best = inside[-1]
    pr = intake_problem(ts)
    s_c = from_unconstrained({k: jnp.float64(x) for k, x in best["theta"].items()},
                             pr.settings, smooth=False)
    values = {k: float(getattr(s_c, k)) for k in ts.free_names}
    n_in = int(np.sum(wall <= span)) - 1
    out.update(cma_gains_file=path, cma_best_cost_in_span=best["cost"],
               cma_best_cost_whole_run=tf["cost_after"], cma_evaluations_in_span=n_in,
               cma_evaluations=tf["evaluations"], cma_budget_s=tf["budget_s"],
               cma_compile_s=tf.get("compile_s"), adam_span_s=span, cma=values)
    return values, (wall, hist)


def _args():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gradcheck", action="store_true")
    ap.add_argument("--step", type=float, default=1e-3)
    ap.add_argument("--rpm", type=float, default=1200.0)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--per", type=int, default=6)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--gains", default=None, help="a tuned gains file: no Adam tune")
    ap.add_argument("--cma-gains", default=None, help="CMA-ES's gains file: no CMA-ES run")
    ap.add_argument("--cma-wall", type=float, default=None, help="CMA-ES's budget, s")
    ap.add_argument("--eval-plant", default="level_two")
    ap.add_argument("--eval-runs", type=int, default=10)
    ap.add_argument("--eval-per", type=int, default=None,
                    help="closed-loop cycles per step in the evaluation (default --per)")
    ap.add_argument("--plants", type=int, default=0)
    ap.add_argument("--no-cma", action="store_true")
    ap.add_argument("--cma-only", action="store_true",
                    help="only the CMA-ES run (budget --cma-wall) and its gains file")
    ap.add_argument("--no-eval", action="store_true")
    ap.add_argument("--free", default=None,
                    help="comma-separated tuned names (default: tune.LIFT_TUNABLE)")
    ap.add_argument("--open-cycles", type=int, default=None,
                    help="cycles allowed before the switch (default min_open_cycles + 10)")
    ap.add_argument("--tune-plant", default="level_two",
                    help="the plant the cost runs on (level_two: the stand-in; level_one)")
    ap.add_argument("--eval-open", type=int, default=None,
                    help="cycles allowed before the switch in the evaluation (default as tuned)")
    ap.add_argument("--only", default=None,
                    help="evaluate only these of hand,tuned,cma (hand alone: no tune)")
    ap.add_argument("--tag", default=None, help="output name's tag (default: the rpm)")
    ap.add_argument("--slope-plants", type=int, default=None,
                    help="only calibrate slope_mean on the nominal tuning plant and this many "
                    "scaled ones (numpy seed --slope-plant-seed), write gains_<tag>.json")
    ap.add_argument("--slope-plant-seed", type=int, default=1)
    ap.add_argument("--slope-rounds", type=int, default=3)
    ap.add_argument("--trace", type=int, default=None,
                    help="only the per-cycle records of evaluation case N (0 nominal, i + 1 "
                    "scaled plant i) for hand and tuned settings (--gains), --trace-seeds")
    ap.add_argument("--trace-seeds", default="10001,10002")
    return ap.parse_args()


def main():
    a = _args()
    os.makedirs(OUT, exist_ok=True)
    ts = _settings_from(a)
    tag = a.tag or (f"{int(ts.rpm)}" + ("" if ts.tune_plant == "level_two"
                                        else f"_{ts.tune_plant}"))
    if a.gradcheck:
        r = gradcheck(ts, a.step)
        print(json.dumps(r, indent=1))
        ej.atomic_write_text(os.path.join(OUT, f"tune_gradcheck_{tag}.json"),
                             json.dumps(r, indent=2))
        return
    if a.slope_plants is not None:
        slope_on_plants(ts, a.slope_plants, a.slope_plant_seed, a.slope_rounds, tag)
        return
    if a.cma_only:
        _cma_run(a, ts, a.cma_wall or 1200.0, tag)
        return
    path = os.path.join(OUT, f"tune_intake_{tag}.json")
    out = dict(settings=ts.__dict__)
    only = None if a.only is None else set(a.only.split(","))
    if a.trace is not None:
        _, values, meta = read_gains(a.gains)
        ts_e = dataclasses.replace(ts, open_cycles=a.eval_open or ts.open_cycles,
                                   cycles_per_step=a.eval_per or ts.cycles_per_step)
        trace_case(ts_e, a.trace, {"hand": meta["tuned_for"]["hand"], "tuned": values},
                   [int(x) for x in a.trace_seeds.split(",")], tag)
        return
    if only == {"hand"}:  # the hand settings alone: no tune, no CMA-ES
        hs = intake_problem(ts).settings
        settings = {"hand": {k: float(getattr(hs, k)) for k in ts.free_names}}
        a.no_cma = True
    else:
        tuned, hand, adam_curve = _gradient_part(a, ts, out)
        curves = {"gradient (Adam)": adam_curve}
        settings = {"hand": hand, "tuned": tuned}
    if not a.no_cma:
        adam_x = np.asarray(adam_curve[0]) - adam_curve[0][0]  # after compile + 1st cost
        curves["gradient (Adam)"] = (adam_x, adam_curve[1])
        settings["cma"], curves["CMA-ES"] = _cma_part(a, ts, float(adam_x[-1]), tag, out)
        fig = plot_cost_history(curves, against="wall time (s)", title=(
            f"intake tuning, {int(ts.rpm)} rpm, {ts.runs} runs: best smoothed cost"))
        fig.axes[0].set_xlabel("wall time after compilation and the first cost (s)")
        fig.axes[0].axvline(float(adam_x[-1]), color="0.6", lw=0.8, ls=":")
        ej.save_figure(fig, os.path.join(OUT, f"tune_intake_{tag}.png"))
    write = lambda: ej.atomic_write_text(path, json.dumps(out, indent=2, default=float))  # noqa: E731
    write()
    print(json.dumps({k: v for k, v in out.items() if k not in ("history", "cma_history",
                                                                  "wall_s", "cma_wall_s")},
                     default=float), flush=True)
    if a.no_eval:
        return
    if only is not None:
        settings = {k: v for k, v in settings.items() if k in only}
    per = a.eval_per or ts.cycles_per_step
    ts_e = dataclasses.replace(ts, open_cycles=a.eval_open or ts.open_cycles)
    out.update(eval_plant=a.eval_plant, eval_per=per, eval_runs=a.eval_runs,
               eval_open=ts_e.open_cycles)
    cases = eval_cases(ts_e, a.eval_plant, a.plants, per)
    out["eval_cycles"] = cases[0][1].n_cycles

    def on_row(ev):
        out["evaluation"] = ev
        out["summary"] = summary(ev)
        write()

    evaluate(cases, settings, a.eval_runs, on_row)
    print(json.dumps(out["summary"], indent=1))


if __name__ == "__main__":
    main()
