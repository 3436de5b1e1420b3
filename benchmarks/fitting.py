"""Fitting benchmark: ``fitting.fit`` against the route a SciPy user would otherwise take.

The SciPy route: ``scipy.optimize.least_squares`` (trust-region reflective, bounds, Jacobian
by finite differences with the column sparsity of the per-cycle nuisances given, so the
cycles' columns are differenced together) over ``scipy.integrate.solve_ivp`` (LSODA, with
the exported jitted Jacobian, restarting at every solenoid edge:
``epvajax.solve_ivp_restarting``) on ``epvajax.export_ode``.

Same problem for both, in one run: the shipped 5000 rpm recording
(``data/bench_5000rpm_80psi.csv.gz``), the same evenly spaced cycles (``--cycles``, default
3), the default free set (c_f, cd_in, cd_out, alpha_p) from the bench preset, the default
nuisances (sensor offset; per-cycle response shift and solenoid-2 lag), the same residual
(mm), the same model construction (each cycle from the end state of one period from rest
at the nominal drive; the cycle's recorded supply; the shift by linear interpolation on the
sample grid), the same ODE tolerances (rtol = atol = 1e-6 on the scaled state), and the
same stopping tolerances ``ftol = xtol = 1e-8`` (the relative loss change and the relative
step; our fit keeps its default extra criteria: a step below 0.01 standard errors, or a
point the ODE solve cannot improve on). Whether both reached the same optimum is shown by
the distance between their solutions in standard errors.

Reported: both wall times (ours with its compile/first evaluation included and apart), the
ratio, each side's iterations and function evaluations, final loss, and the distance
between the two solutions in units of our standard errors ("same accuracy").

Run: ``.venv/bin/python benchmarks/fitting.py [--cycles N]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time

# Run as a script, this file's folder comes first on sys.path and this module would shadow
# the `fitting` package it benchmarks.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import jax  # noqa: E402
import numpy as np  # noqa: E402

import epvajax as e  # noqa: E402
import fitting  # noqa: E402
from epvajax._bench_csv import read_bench_csv  # noqa: E402
from epvajax._units import MM  # noqa: E402
from fitting._problem import CYCLE_NUISANCE_BIJECTOR, select_cycles  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "..", "data", "bench_5000rpm_80psi.csv.gz")
FREE = fitting.DEFAULT_FREE
TOL = 1e-6  # the model's default rtol = atol (scaled state)
FTOL = XTOL = 1e-8


def scipy_problem(rec, cycles, base):
    """Residual function of the SciPy route and its bounds, start, column sparsity."""
    op_drive = rec.op.drive()
    dt = rec.dt
    n = int(np.floor(rec.op.period_ms * 1e-3 / dt + 1e-6))
    grid = np.arange(n) * dt
    period = float(op_drive.period)
    slices = rec.cycle_slices()
    meas = [np.asarray(rec.lift[slices[k]][:n]) for k in cycles]
    supplies = [float(np.mean(rec.supply[slices[k]])) for k in cycles]
    c = len(cycles)
    nphys = len(FREE)
    counter = {"solves": 0, "fun": 0}

    def drive_of(supply, lag):
        return e.Drive(*(np.float64(v) for v in (supply, float(op_drive.oil), period,
                                                 float(op_drive.on_time), lag)))

    def solve(params, drive, y0, t_eval):
        ode = e.export_ode(params, drive)
        if y0 is not None:
            ode = dataclasses.replace(ode, y0=y0)
        y, _ = e.solve_ivp_restarting(ode, t_eval, method="LSODA", rtol=TOL, atol=TOL)
        counter["solves"] += 1
        return y

    def fun(x):
        counter["fun"] += 1
        params = e.replace_params(base, **{k: float(v) for k, v in zip(FREE, x[:nphys])})
        offset = x[nphys] * MM
        shift = x[nphys + 1 : nphys + 1 + c] * 1e-3
        dlag = x[nphys + 1 + c :] * 1e-3
        nominal = drive_of(float(op_drive.supply), float(op_drive.lag))
        # the end state of the warm-up period: sampled 1e-12 of a period short of its end
        # (solve_ivp_restarting appends the end time itself and rejects a repeated time)
        y_warm = solve(params, nominal, None, np.append(grid, period * (1.0 - 1e-12)))
        y0 = y_warm[:, -1]
        out = []
        for j in range(c):
            lag = min(max(float(op_drive.lag) + dlag[j], 0.0), float(op_drive.on_time) - dt)
            y = solve(params, drive_of(supplies[j], lag), y0, grid)
            lift = np.interp(grid - shift[j], grid, y[e.LIFT_INDEX])
            out.append((lift + offset - meas[j]) / MM)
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
    lo += [-np.inf] + [sb.lo * 1e3] * c + [lb.lo * 1e3] * c
    hi += [np.inf] + [sb.hi * 1e3] * c + [lb.hi * 1e3] * c
    x0 = np.concatenate([[float(getattr(base, k)) for k in FREE], np.zeros(1 + 2 * c)])
    sparsity = np.zeros((c * n, x0.size), dtype=int)
    sparsity[:, : nphys + 1] = 1
    for j in range(c):
        sparsity[j * n : (j + 1) * n, nphys + 1 + j] = 1
        sparsity[j * n : (j + 1) * n, nphys + 1 + c + j] = 1
    return fun, x0, (np.asarray(lo), np.asarray(hi)), sparsity, counter


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3)
    args = ap.parse_args()
    from scipy.optimize import least_squares

    print(f"# fitting benchmark ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__}, {jax.devices()[0].platform})")
    rec, _ = read_bench_csv(DATA)
    base = e.default_params("bench")
    sel = select_cycles(rec, args.cycles, "bench_5000rpm_80psi")
    print(f"data: {os.path.basename(DATA)}, cycles {list(sel.cycles)}, free {', '.join(FREE)}"
          ", nuisances offset + per-cycle shift and lag")

    settings = fitting.FitSettings(max_cycles=args.cycles, xtol=XTOL, ftol=FTOL, max_iter=100)
    t0 = time.perf_counter()
    res = fitting.fit([rec], base, settings)
    t_ours = time.perf_counter() - t0
    ours_x = np.asarray([res.parameters[k].value for k in FREE])
    ours_se = np.asarray([res.parameters[k].stderr for k in FREE])
    ours_loss = res.history[-1]["loss"]
    print(f"\nepvajax (scaled LM, forward sensitivities): {t_ours:.1f} s wall "
          f"(first evaluation incl. compile {res.compile_time_s:.1f} s, "
          f"after it {t_ours - res.compile_time_s:.1f} s), {res.iterations} iterations, "
          f"{'converged' if res.converged else 'NOT converged'} ({res.reason}), "
          f"loss {ours_loss:.6g}")

    fun, x0, bounds, sparsity, counter = scipy_problem(rec, sel.cycles, base)
    t0 = time.perf_counter()
    sp = least_squares(fun, x0, bounds=bounds, jac="2-point", jac_sparsity=sparsity,
                       x_scale="jac", diff_step=1e-3, ftol=FTOL, xtol=XTOL, gtol=1e-12,
                       method="trf", max_nfev=2000)
    t_scipy = time.perf_counter() - t0
    sp_loss = 0.5 * float(np.sum(sp.fun**2))
    print(f"SciPy least_squares (trf, FD Jacobian) over solve_ivp LSODA: {t_scipy:.1f} s wall, "
          f"{sp.nfev} residual evaluations + {sp.njev} Jacobians ({counter['fun']} calls, "
          f"{counter['solves']} ODE solves), status {sp.status} ({sp.message}), "
          f"loss {sp_loss:.6g}")

    print("\n| parameter | epvajax | std err | SciPy | difference / std err |")
    print("|---|---|---|---|---|")
    for k, a, s, b in zip(FREE, ours_x, ours_se, sp.x[: len(FREE)]):
        print(f"| {k} | {a:.6g} | {s:.3g} | {b:.6g} | {(b - a) / s:+.2f} |")
    print(f"\nwall-time ratio SciPy / epvajax: {t_scipy / t_ours:.1f}x with our compile "
          f"included, {t_scipy / max(t_ours - res.compile_time_s, 1e-9):.1f}x without")


if __name__ == "__main__":
    main()
