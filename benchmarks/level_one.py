"""Level-one benchmark: epvajax (diffrax Tsit5, and the batched segment solver) against SciPy
solve_ivp, at matched accuracy.

What it measures, in one run on this machine:

1. A work-precision table of our solver (tolerance, max lift error against a tight
   reference, steps, wall time per 100 ms cycle).
2. One 100 ms cycle (30 psi, 30 % duty, 5 ms lag): our default against each SciPy method
   (LSODA, BDF, Radau on the exported vector field, with a jitted right-hand side and a
   jitted Jacobian, restarting at the solenoid edges) at the loosest SciPy tolerance that
   is at least as accurate as ours against the reference.
3. The 18-point thesis matrix: one batched call (``simulate_matrix``: the batched segment
   solver; and, for comparison, ``jax.vmap`` over diffrax) against SciPy point by point
   (the best SciPy method at its matched tolerance).
4. Value plus gradient of a lift-trace loss with respect to c_f, cd_in, cd_out, alpha_p, in
   reverse mode (jax.grad; over steps chosen with one tangent in the error norm, the
   default, and over the value solve's plain steps, ``sensitivity_error_control=False``;
   diffrax's checkpointed and backsolve adjoints) and forward mode (jax.jacfwd), against
   one forward solve.

Compile times are reported on their own; every timed call is run after a warm-up, best of
several repeats. Run: ``.venv/bin/python benchmarks/level_one.py [--quick]
[--gradients-only [--forward-only]] [--repeats N]`` (``--forward-only``: section 4's
batched value solve and its two forward Jacobians alone).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import epvajax as e
from epvajax.level_one import RTOL, rest_state, simulate_with_steps

P = e.default_params()
OP = e.OperatingPoint(30.0, 100.0, 0.30, 5.0)
NAMES = ("c_f", "cd_in", "cd_out", "alpha_p")


def best_time(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    return min(times), out


def ours(rtol, op=OP, max_steps=None, adjoint=None):
    tr = e.simulate(P, op, rtol=rtol, atol=rtol, max_steps=max_steps, adjoint=adjoint)
    return tr.lift


def scipy_lift(method, rtol, op=OP):
    ode = e.export_ode(P, op)
    t = np.arange(int(round(op.period_ms * 1e-3 / 40e-6))) * 40e-6
    y, nfev = e.solve_ivp_restarting(ode, t, method=method, rtol=rtol, atol=rtol)
    return y[ode.lift_index], nfev


def reference():
    """Our solver at a very tight tolerance, checked against Radau: the lift trace (m)."""
    t0 = time.perf_counter()
    ref = np.asarray(ours(1e-11, max_steps=200_000))
    assert np.all(np.isfinite(ref)), "reference solve failed"
    print(f"reference (Tsit5, tol 1e-11) in {time.perf_counter() - t0:.1f} s (incl. compile)")
    radau_ref, _ = scipy_lift("Radau", 1e-10)
    err = np.max(np.abs(radau_ref - ref))
    print(f"reference check: |Tsit5 1e-11 - Radau 1e-10| max = {err:.2e} m")
    return ref


def work_precision(args, reps, ref):
    """Section 1: tolerance, max lift error, steps and time per cycle of our solver."""
    print("\n## work-precision, epvajax Tsit5 (one 100 ms cycle)\n")
    print("| tolerance | max lift error (um) | steps | time per cycle (ms) |")
    print("|---|---|---|---|")
    drive = OP.drive()
    tols = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8) if not args.quick else (1e-5, 1e-6, 1e-7)
    for tol in tols:
        run = lambda tol=tol: simulate_with_steps(  # noqa: E731
            P, drive, rest_state(P, drive), 1, 2500, 40e-6, rtol=tol, atol=tol, max_steps=20_000
        )
        jax.block_until_ready(run())
        dt, (tr, _, nsteps) = best_time(run, reps)
        err = np.max(np.abs(np.asarray(tr.lift) - ref))
        print(f"| {tol:g} | {err * 1e6:.3f} | {int(nsteps)} | {dt * 1e3:.2f} |")


def one_cycle(reps, ref):
    """Section 2: one cycle, ours (default) against SciPy at matched accuracy; returns the
    fastest SciPy method as ``(method, tol, time)`` (None if none matched)."""
    t0 = time.perf_counter()
    jax.block_until_ready(ours(RTOL))
    compile_s = time.perf_counter() - t0
    t_ours, lift = best_time(lambda: ours(RTOL), reps)
    e_ours = np.max(np.abs(np.asarray(lift) - ref))
    jax.block_until_ready(ours(RTOL, adjoint="forward"))
    t_kern, lift_k = best_time(lambda: ours(RTOL, adjoint="forward"), reps)
    e_kern = np.max(np.abs(np.asarray(lift_k) - ref))
    print(f"\n## one 100 ms cycle\n\nepvajax Tsit5 tol {RTOL:g}: {t_ours * 1e3:.2f} ms, "
          f"error {e_ours * 1e6:.3f} um (compile + first call {compile_s:.2f} s); batched "
          f"segment solver on one point: {t_kern * 1e3:.2f} ms, error {e_kern * 1e6:.3f} um\n")
    e_ours = max(e_ours, e_kern)  # SciPy must match the less accurate of the two
    print("| method | matched tolerance | error (um) | RHS evals | time (ms) | ratio to epvajax |")
    print("|---|---|---|---|---|---|")
    best = None
    scipy_tols = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
    for method in ("LSODA", "BDF", "Radau"):
        chosen = None
        for tol in scipy_tols:
            y, nfev = scipy_lift(method, tol)
            err = np.max(np.abs(y - ref))
            if err <= e_ours:
                chosen = (tol, err, nfev)
                break
        if chosen is None:
            print(f"| {method} | none down to {scipy_tols[-1]:g} | - | - | - | - |")
            continue
        tol, err, nfev = chosen
        dt, _ = best_time(lambda m=method, t=tol: scipy_lift(m, t)[0], max(1, reps // 2))
        print(f"| {method} | {tol:g} | {err * 1e6:.3f} | {nfev} | {dt * 1e3:.1f} | "
              f"{dt / t_ours:.1f}x |")
        if best is None or dt < best[2]:
            best = (method, tol, dt)
    return best


def matrix(reps, best):
    """Section 3: the 18-point matrix in one batched call against SciPy point by point."""
    ops = e.thesis_matrix()
    t0 = time.perf_counter()
    jax.block_until_ready(e.simulate_matrix(P, ops).lift)
    compile_m = time.perf_counter() - t0
    t_mat, _ = best_time(lambda: e.simulate_matrix(P, ops).lift, reps)
    t0 = time.perf_counter()
    jax.block_until_ready(e.simulate_matrix(P, ops, adjoint="reverse").lift)
    compile_v = time.perf_counter() - t0
    t_vmap, _ = best_time(lambda: e.simulate_matrix(P, ops, adjoint="reverse").lift, reps)
    print(f"\n## 18-point matrix\n\nepvajax batched segment solver: {t_mat * 1e3:.1f} ms "
          f"(compile + first call {compile_m:.1f} s); jax.vmap over diffrax: "
          f"{t_vmap * 1e3:.1f} ms (compile + first call {compile_v:.1f} s)")
    if best is not None:
        method, tol, _ = best
        t0 = time.perf_counter()
        for op in ops:
            scipy_lift(method, tol, op)
        t_sp = time.perf_counter() - t0
        print(f"SciPy {method} (tol {tol:g}) point by point: {t_sp * 1e3:.0f} ms -> "
              f"ratio {t_sp / t_mat:.1f}x (vmapped diffrax: {t_sp / t_vmap:.1f}x)")


def interleaved_best(calls, x, rounds):
    """Best time of each ``(name, fn)`` of ``calls`` at ``x`` over interleaved ``rounds``
    (a burst of load on a shared machine then hits every call alike instead of one of
    them), and each one's compile + first call, apart. **Returns** ``(best, first)`` (s)."""
    first = []
    for _, fn in calls:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        first.append(time.perf_counter() - t0)
    best = [np.inf] * len(calls)
    for _ in range(rounds):
        for k, (_, fn) in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            best[k] = min(best[k], time.perf_counter() - t0)
    return best, first


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats and tolerances")
    ap.add_argument("--gradients-only", action="store_true",
                    help="only section 4 (value and gradient against one forward solve)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed repeats (default 5, --quick 2; section 4 runs 3x as many rounds)")
    ap.add_argument("--forward-only", action="store_true",
                    help="in section 4 only the batched solver's value solve and its two "
                    "forward Jacobians (tangents' error control on and off)")
    args = ap.parse_args()
    reps = args.repeats or (2 if args.quick else 5)
    print(f"# level-one benchmark ({platform.processor() or platform.machine()}, "
          f"jax {jax.__version__}, {jax.device_count()} device(s) {jax.devices()[0].platform})")

    if not args.gradients_only:
        ref = reference()
        work_precision(args, reps, ref)
        matrix(reps, one_cycle(reps, ref))

    # 4. value + gradient
    ref_lift = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7,
                                           alpha_p=0.85), OP).lift
    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])

    def loss(x, adjoint, control=True):
        p = e.replace_params(P, **dict(zip(NAMES, x)))
        tr = e.simulate(p, OP, adjoint=adjoint, sensitivity_error_control=control)
        return jnp.mean((tr.lift - ref_lift) ** 2)

    fwd = jax.jit(lambda x: loss(x, None))
    fwd_b = jax.jit(lambda x: loss(x, "forward"))
    vg_rev = jax.jit(jax.value_and_grad(lambda x: loss(x, "reverse", False)))
    vg_held = jax.jit(jax.value_and_grad(lambda x: loss(x, "reverse")))
    rca = diffrax.RecursiveCheckpointAdjoint()
    vg_rca = jax.jit(jax.value_and_grad(lambda x: loss(x, rca)))
    vg_bs = jax.jit(jax.value_and_grad(lambda x: loss(x, diffrax.BacksolveAdjoint())))
    jac_fwd = jax.jit(lambda x: (loss(x, "forward"), jax.jacfwd(lambda z: loss(z, "forward"))(x)))
    jac_off = jax.jit(lambda x: (loss(x, "forward"),
                                 jax.jacfwd(lambda z: loss(z, "forward", False))(x)))
    fm = diffrax.ForwardMode()
    jac_fm = jax.jit(lambda x: (loss(x, fm), jax.jacfwd(lambda z: loss(z, fm))(x)))
    print("\n## value and gradient of a trace loss (4 parameters)\n")
    print(f"load average at the start: {os.getloadavg()[0]:.1f}")
    calls = (("forward solve", fwd), ("forward solve (batched segment solver)", fwd_b),
             ("value+grad, reverse over held steps (one tangent in the error norm; the "
              "default)", vg_held),
             ("value+grad, reverse over plain steps (error control off)", vg_rev),
             ("value+grad, reverse (diffrax RecursiveCheckpointAdjoint)", vg_rca),
             ("value+grad, reverse (diffrax BacksolveAdjoint: the continuous adjoint)", vg_bs),
             ("value+jacfwd, forward (batched segment solver)", jac_fwd),
             ("value+jacfwd, forward (batched, tangents not error-controlled)", jac_off),
             ("value+jacfwd, forward (diffrax ForwardMode)", jac_fm))
    if args.forward_only:
        calls = tuple(c for c in calls if c[1] in (fwd_b, jac_fwd, jac_off))
    best, comps = interleaved_best(calls, x0, 3 * reps)
    rows = [(name, dt, comp) for (name, _), dt, comp in zip(calls, best, comps)]
    base = rows[0][1]
    base_b = next(dt for (name, dt, _) in rows if "batched segment solver)" in name)
    print(f"| call | time (ms) | ratio to {rows[0][0]} | ratio to the batched "
          "solver's forward solve | compile + first call (s) |")
    print("|---|---|---|---|---|")
    for name, dt, comp in rows:
        print(f"| {name} | {dt * 1e3:.1f} | {dt / base:.2f} | {dt / base_b:.2f} | {comp:.1f} |")
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
