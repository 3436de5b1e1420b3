"""Fitting benchmark: ``fitting.fit`` against the route a SciPy user would otherwise take.

The SciPy route: ``scipy.optimize.least_squares`` (trust-region reflective, bounds, Jacobian
by finite differences with the column sparsity of the per-cycle nuisances given, so the
cycles' columns are differenced together) over ``scipy.integrate.solve_ivp`` (LSODA, with
the exported jitted Jacobian, restarting at every solenoid edge:
``epvajax.solve_ivp_restarting``) on ``epvajax.export_ode``.

Same problem for both, in one run: by default the shipped 5000 rpm recording
(``data/bench_5000rpm_80psi.csv.gz``) with 3 evenly spaced cycles (``--cycles``), so that
the run stays a few minutes here; ``--default-fit`` takes the problem of ``epvajax fit``
itself (both shipped recordings, 5 cycles each). The default free set (c_f, cd_in,
cd_out, alpha_p) from the bench preset, the default nuisances (sensor offset; per-cycle
response shift and solenoid-2 lag), the same residual (mm), the same model construction
(cycle k of a recording from the state after min(k + 1, WARMUP_PERIODS) periods from
rest at the nominal drive, the shipped data having one unrecorded period; the cycle's
recorded supply; the shift by linear interpolation on the sample grid), the same ODE
tolerances (rtol = atol = 1e-6 on the scaled state), and the
same stopping tolerances ``ftol = xtol = 1e-8`` for SciPy's own stop.

**Equal accuracy.** Both are timed to the same target: a loss within ``--target`` (default
0.05) s^2 of the optimum our fit converges to (s^2 the residual variance at it). Near an
optimum the loss exceeds its minimum by s^2/2 times the squared Mahalanobis distance, so
0.05 s^2 is a point within 0.32 standard errors (in the metric of the confidence
ellipsoid) of it. Our time to the target is that of the first accepted iterate below it
(its Jacobian included). SciPy's is that of the first residual evaluation below it, *any*
evaluation, finite-difference points included (generous to SciPy); SciPy runs with tight
tolerances (``ftol = xtol = 1e-12``) and is stopped there, or after ``--scipy-budget``
seconds (then only a lower bound of the ratio is known, and it says so). SciPy's own
stop at ``ftol = xtol = 1e-8`` is reported beside it from the same run's history.

**Compilation.** Our side runs twice, each in a fresh Python process, with JAX's persistent
compilation cache in a temporary directory (never the user's; removed afterwards): the
first run compiles cold (the cache empty; it fills it), the second loads the compiled
programs from it (as a repeated ``epvajax fit`` does; tracing is not cached). Reported,
each as a ratio to SciPy's time: cold, warm cache, and without compilation (the cold run's
time to the target less its first evaluation, plus one evaluation's run time measured
after the fit).

Reported besides: each side's iterations and evaluations, wall and CPU time, final losses,
and the distance between the two solutions in units of our standard errors.

Run: ``.venv/bin/python benchmarks/fitting.py [--cycles N] [--target T] [--scipy-budget S]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

import epvajax as e
from epvajax import fitting
from epvajax.bench import read_bench_csv
from epvajax.fitting import CYCLE_NUISANCE_BIJECTOR, WARMUP_PERIODS, select_cycles
from epvajax.units import MM

DATA_DIR = os.fspath(e.shipped_data())
#: The shipped recordings (data/README.md), as ``epvajax fit`` fits them with no file.
DEFAULT_DATA = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")
FREE = fitting.DEFAULT_FREE
TOL = 1e-6  # the model's default rtol = atol (scaled state)
FTOL = XTOL = 1e-8


class _Reached(Exception):
    """SciPy reached the accuracy target (raised from its residual function)."""


class _OutOfTime(Exception):
    """SciPy ran past its time budget."""


def scipy_problem(selections, base):
    """Residual function of the SciPy route, its bounds, start, per-variable FD steps and
    column sparsity, for recordings with their selected cycles ``[(rec, cycles), ...]``.

    Layout of x (as our fit's): the free parameters, one offset (mm) per recording, then
    every cycle's shift (ms), then every cycle's lag correction (ms)."""
    nphys = len(FREE)
    nrec = len(selections)
    counter = {"solves": 0, "fun": 0, "log": []}
    exps = []  # per recording: (nominal drive, dt, n, grid, [(meas, supply, warm-up periods)])
    for rec, cycles in selections:
        dt = rec.dt
        n = int(np.floor(rec.op.period_ms * 1e-3 / dt + 1e-6))
        slices = rec.cycle_slices()
        cyc = [(np.asarray(rec.lift[slices[k]][:n]), float(np.mean(rec.supply[slices[k]])),
                min(k + 1, WARMUP_PERIODS)) for k in cycles]
        exps.append((rec.op.drive(), dt, n, np.arange(n) * dt, cyc))
    c = sum(len(x[4]) for x in exps)

    def drive_of(nominal, supply, lag):
        return e.Drive(*(np.float64(v) for v in (supply, float(nominal.oil),
                                                 float(nominal.period),
                                                 float(nominal.on_time), lag)))

    def solve(params, drive, y0, t_eval):
        ode = e.export_ode(params, drive)
        if y0 is not None:
            ode = dataclasses.replace(ode, y0=y0)
        y, _ = e.solve_ivp_restarting(ode, t_eval, method="LSODA", rtol=TOL, atol=TOL)
        counter["solves"] += 1
        return y

    def fun(x):
        counter["fun"] += 1
        out = _fun(x)
        loss = 0.5 * float(np.sum(out**2))
        counter["log"].append((time.perf_counter(), loss))
        if counter.get("target") is not None and loss <= counter["target"]:
            raise _Reached(x)
        if counter.get("deadline") is not None and time.perf_counter() > counter["deadline"]:
            raise _OutOfTime(x)
        return out

    def _fun(x):
        params = e.replace_params(base, **{k: float(v) for k, v in zip(FREE, x[:nphys])})
        shift = x[nphys + nrec : nphys + nrec + c] * 1e-3
        dlag = x[nphys + nrec + c :] * 1e-3
        out, j = [], 0
        for r, (nominal, dt, n, grid, cyc) in enumerate(exps):
            offset = x[nphys + r] * MM
            period = float(nominal.period)
            warm = drive_of(nominal, float(nominal.supply), float(nominal.lag))
            # the end states of the warm-up periods (as our fit: fitting.group_lift_raw): each
            # sampled 1e-12 of a period short of its end (solve_ivp_restarting appends the
            # end time itself and rejects a repeat)
            states = [None]
            for _ in range(max(w for _, _, w in cyc)):
                states.append(solve(params, warm, states[-1],
                                    np.append(grid, period * (1.0 - 1e-12)))[:, -1])
            for meas, supply, w in cyc:
                y0 = states[w]
                lag = min(max(float(nominal.lag) + dlag[j], 0.0), float(nominal.on_time) - dt)
                y = solve(params, drive_of(nominal, supply, lag), y0, grid)
                lift = np.interp(grid - shift[j], grid, y[e.LIFT_INDEX])
                out.append((lift + offset - meas) / MM)
                j += 1
        return np.concatenate(out)

    props = fitting.default_properties(FREE)
    lo, hi = [], []
    for name in FREE:
        b = getattr(props, name).bijector
        if isinstance(b, fitting.Interval):
            lo.append(b.lo)
            hi.append(b.hi)
        else:
            lo.append(1e-9)
            hi.append(np.inf)
    sb, lb = CYCLE_NUISANCE_BIJECTOR["shift"], CYCLE_NUISANCE_BIJECTOR["lag"]
    lo += [-np.inf] * nrec + [sb.lo * 1e3] * c + [lb.lo * 1e3] * c
    hi += [np.inf] * nrec + [sb.hi * 1e3] * c + [lb.hi * 1e3] * c
    x0 = np.concatenate([[float(getattr(base, k)) for k in FREE], np.zeros(nrec + 2 * c)])
    # FD steps (relative, x max(1, |x|)): 1e-3 of each parameter, 1 um of offset, 10 us of
    # shift and lag (as our lag columns: far above the ODE solve's noise)
    diff_step = np.concatenate([np.full(nphys + nrec, 1e-3), np.full(2 * c, 1e-2)])
    rows = [x[2] for x in exps for _ in x[4]]
    sparsity = np.zeros((sum(rows), x0.size), dtype=int)
    sparsity[:, :nphys] = 1
    r0, j = 0, 0
    for r, x in enumerate(exps):
        for _ in x[4]:
            sl = slice(r0, r0 + x[2])
            sparsity[sl, nphys + r] = 1
            sparsity[sl, nphys + nrec + j] = 1
            sparsity[sl, nphys + nrec + c + j] = 1
            r0 += x[2]
            j += 1
    return fun, x0, (np.asarray(lo), np.asarray(hi)), diff_step, sparsity, counter


def _selections(args):
    files = DEFAULT_DATA if args.default_fit else DEFAULT_DATA[1:]
    ncyc = 5 if args.default_fit else args.cycles
    recs = [read_bench_csv(os.path.join(DATA_DIR, f))[0] for f in files]
    return files, recs, [select_cycles(r, ncyc, f) for r, f in zip(recs, files)], ncyc


def ours_only(args):
    """Our side alone (run in a fresh subprocess by :func:`main`): the fit, then one more
    evaluation of its one program at the optimum (its run time after compilation); the
    figures as JSON to ``args.ours_only``."""
    files, recs, sels, ncyc = _selections(args)
    base = e.default_params("bench")
    settings = fitting.FitSettings(max_cycles=ncyc, xtol=XTOL, ftol=FTOL, max_iter=100)
    cpu = []
    c0, t0 = time.process_time(), time.perf_counter()
    res = fitting.fit(recs, base, settings,
                      callback=lambda *a: cpu.append(time.process_time() - c0) if not cpu else None)
    t_total, cpu_total = time.perf_counter() - t0, time.process_time() - c0
    # the same compiled program at the fitted parameters (nuisances at zero): a new point,
    # so that no memo of the fit answers it
    at_fit = fitting.build_problem(recs, res.params, settings)
    one = []
    for _ in range(2):
        t1 = time.perf_counter()
        jax.block_until_ready(fitting.evaluate_full(at_fit.model, at_fit.u0))
        one.append(time.perf_counter() - t1)
    doc = dict(
        wall_s=t_total, cpu_s=cpu_total, first_evaluation_s=res.compile_time_s,
        first_evaluation_cpu_s=cpu[0], one_evaluation_s=min(one),
        iterations=res.iterations, converged=res.converged, reason=res.reason,
        sigma_mm=res.residual_stats["sigma_mm"],
        history=[dict(iteration=h["iteration"], loss=h["loss"], time_s=h["time_s"])
                 for h in res.history],
        values=[res.parameters[k].value for k in FREE],
        stderr=[res.parameters[k].stderr for k in FREE],
    )
    with open(args.ours_only, "w") as f:
        json.dump(doc, f)


def _run_ours(args, cache_dir, label):
    """Our side in a fresh Python process with JAX's persistent compilation cache in
    ``cache_dir`` (as ``epvajax fit`` keeps one): its figures, and the cache's file count."""
    out = os.path.join(cache_dir, "..", f"ours-{label}.json")
    cmd = [sys.executable, os.path.abspath(__file__), "--ours-only", out,
           "--cycles", str(args.cycles)] + (["--default-fit"] if args.default_fit else [])
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache_dir)
    subprocess.run(cmd, check=True, env=env)
    with open(out) as f:
        doc = json.load(f)
    doc["cache_files"] = sum(len(fs) for _, _, fs in os.walk(cache_dir))
    return doc


def _to_target(doc, target):
    h = next(h for h in doc["history"] if h["loss"] <= target)
    return h["time_s"], h["iteration"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3, help="cycles per recording (default 3)")
    ap.add_argument("--default-fit", action="store_true",
                    help="the full default fit (both shipped recordings, 5 cycles each; "
                    "the SciPy side takes about 10 minutes on 2 loaded cores)")
    ap.add_argument("--target", type=float, default=0.05,
                    help="accuracy target: loss within this many s^2 of our optimum (0.05)")
    ap.add_argument("--scipy-budget", type=float, default=400.0,
                    help="wall-time budget of the SciPy side, s (default 400)")
    ap.add_argument("--ours-only", metavar="JSON", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ours_only:
        return ours_only(args)
    from scipy.optimize import least_squares

    print(f"# fitting benchmark ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__}, {jax.devices()[0].platform}; "
          f"load average {os.getloadavg()[0]:.1f})")
    files, recs, sels, ncyc = _selections(args)
    base = e.default_params("bench")
    for f, sel in zip(files, sels):
        print(f"data: {f}, cycles {list(sel.cycles)}")
    print(f"free {', '.join(FREE)}; nuisances: offset per recording, shift and lag per cycle")

    # Our side twice, each in a fresh process, sharing a temporary persistent compilation
    # cache (never the user's): the first compiles cold (the cache empty; it fills it),
    # the second loads from it, as a repeated `epvajax fit` does.
    tmp = tempfile.mkdtemp(prefix="epvajax-fit-bench-")
    cache = os.path.join(tmp, "jax-cache")
    os.makedirs(cache)
    try:
        cold = _run_ours(args, cache, "cold")
        warm = _run_ours(args, cache, "warm")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ours_x, ours_se = np.asarray(cold["values"]), np.asarray(cold["stderr"])
    ours_loss = cold["history"][-1]["loss"]
    s2 = cold["sigma_mm"] ** 2
    target = ours_loss + args.target * s2
    t_cold, it_target = _to_target(cold, target)
    t_warm, _ = _to_target(warm, target)
    # run time without compilation: to the target less the first evaluation, plus that
    # evaluation's own run time (one more call of the compiled program at the end)
    t_run = t_cold - cold["first_evaluation_s"] + cold["one_evaluation_s"]
    for label, d in (("cold", cold), ("warm", warm)):
        print(f"\nepvajax (scaled LM, forward sensitivities), {label} persistent cache "
              f"({d['cache_files']} files in it after the run): {d['wall_s']:.1f} s wall / "
              f"{d['cpu_s']:.1f} CPU s to its stop (first evaluation incl. compile "
              f"{d['first_evaluation_s']:.1f} s wall / {d['first_evaluation_cpu_s']:.1f} CPU s), "
              f"{d['iterations']} iterations, "
              f"{'converged' if d['converged'] else 'NOT converged'} ({d['reason']}), "
              f"loss {d['history'][-1]['loss']:.6g} mm^2 (s = {d['sigma_mm'] * 1e3:.2f} um)")
    print(f"accuracy target: loss <= {target:.6g} mm^2 (optimum + {args.target:g} s^2); "
          f"epvajax reached it at iteration {it_target}: cold {t_cold:.1f} s, warm cache "
          f"{t_warm:.1f} s, without compilation {t_run:.1f} s (one evaluation "
          f"{cold['one_evaluation_s']:.2f} s)")

    fun, x0, bounds, diff_step, sparsity, counter = scipy_problem(
        [(r, sel.cycles) for r, sel in zip(recs, sels)], base)
    counter["target"] = target
    c0, t0 = time.process_time(), time.perf_counter()
    counter["deadline"] = t0 + args.scipy_budget
    outcome, sp = "stopped", None
    try:
        sp = least_squares(fun, x0, bounds=bounds, jac="2-point", jac_sparsity=sparsity,
                           x_scale="jac", diff_step=diff_step, ftol=1e-12, xtol=1e-12,
                           gtol=1e-12, method="trf", max_nfev=5000)
        x_sp = sp.x
    except _Reached as hit:
        outcome, x_sp = "reached", np.asarray(hit.args[0])
    except _OutOfTime as late:
        outcome, x_sp = "out of time", np.asarray(late.args[0])
    t_scipy, c_scipy = time.perf_counter() - t0, time.process_time() - c0
    log = counter["log"]
    sp_loss = min(v for _, v in log)
    print(f"SciPy least_squares (trf, sparse FD Jacobian) over solve_ivp LSODA: "
          f"{t_scipy:.1f} s wall / {c_scipy:.1f} CPU s, {counter['fun']} residual evaluations "
          f"({counter['solves']} ODE solves), best loss {sp_loss:.6g} mm^2 "
          f"({(sp_loss - ours_loss) / s2:+.2f} s^2 from our optimum); "
          + ("reached the target" if outcome == "reached" else
             f"did NOT reach the target ({outcome}"
             + (f": status {sp.status}, {sp.message}" if sp is not None else "") + ")"))
    print("\n| parameter | epvajax | std err | SciPy (at its stop) | difference / std err |")
    print("|---|---|---|---|---|")
    for k, a, s, b in zip(FREE, ours_x, ours_se, x_sp[: len(FREE)]):
        print(f"| {k} | {a:.6g} | {s:.3g} | {b:.6g} | {(b - a) / s:+.2f} |")
    bound = "" if outcome == "reached" else " at least (SciPy did not get there)"
    print(f"\ntime to the target, SciPy / epvajax{bound}: {t_scipy / t_cold:.1f}x cold "
          f"(compilation included, no cached programs), {t_scipy / t_warm:.1f}x with the "
          f"persistent cache warm, {t_scipy / max(t_run, 1e-9):.1f}x without compilation "
          f"(load average at the end {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
