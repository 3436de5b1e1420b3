"""Reverse mode over steps chosen with a tangent in the error norm ("held steps").

The stored-step adjoint over diffrax's plain steps blows up where the steps sit past a
stiff contact's stability limit (docs/MODEL.md "Integration"). With
``simulate(..., adjoint="reverse")`` (its default ``sensitivity_error_control=True``) the
forward pass of the differentiated solve integrates the state with a tangent along a fixed
direction in the differentiated parameters in the error norm, and the backward pass
differentiates the discrete solve over the steps it accepted. Compared, by ``jax.grad`` of
the same loss, with the stored-step adjoint over plain steps
(``sensitivity_error_control=False``), and:

- ``cf``: three bench cycles (80 psi, 24 ms, 25 % duty, 5 ms lag, ``bench`` preset),
  d sum(lift^2) / d c_f at c_f = 80 N s/m against the central difference at rtol 1e-11
  (c_f +- 0.5), at each rtol;
- ``mixed``: the same cycles at c_f and cd_in 1.02x the preset, the derivative along
  tests/test_sensitivity_tolerance.py's random direction (seed 3) in (c_f / 80, cd_in /
  cd_in0) against its central difference at rtol 1e-11 (h 2e-3);
- ``export``: tests/test_gradients_export.py's loss (30 psi, 24 ms, 30 %, 5 ms, default
  preset, mean squared lift error against the trace at other parameters, mm^2) at the
  default tolerance, the gradient in c_f, cd_in, cd_out, alpha_p against forward mode at
  rtol 1e-10 (errconS, ``jax.jacfwd``);
- ``cost``: value + gradient time of the export loss, plain against held steps (best of
  interleaved repeats; compile apart).

``--kinds`` picks the reverse paths compared (default ``plain,one``): ``plain`` (the
value solve's steps), ``one`` (held steps, the default of ``simulate``) and ``backsolve``
(``diffrax.BacksolveAdjoint``: the continuous adjoint, integrated backward with its own
error control, CVODES's other remedy; it has no switching-time derivatives).

Run: ``.venv/bin/python experiments/solver_checks/held_steps_reverse.py [--parts
cf,mixed,export,cost] [--kinds plain,one,backsolve] [--rtols 1e-5,...]``; prints Markdown
tables.
"""

from __future__ import annotations

import argparse
import os
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import epvajax as e

BENCH = e.default_params("bench")
OP3 = e.OperatingPoint(80.0, 24.0, 0.25, 5.0)
CYCLES = 3
BUDGET = e.level_one.step_budget(CYCLES, 1e-11, 1e-11)
P = e.default_params()
OPX = e.OperatingPoint(30.0, 24.0, 0.30, 5.0)
NAMES = ("c_f", "cd_in", "cd_out", "alpha_p")
#: forward mode at rtol 1e-10 at the export point (docs/RESULTS.md), for a quick check
EXPORT_REF = np.array([2.0209e-3, -4.1747e-2, 4.9002e-2, 1.6379e-3])


def lift(params, op, cycles, rtol, kind, max_steps):
    """The lift trace (m) of ``simulate(params, op, cycles, rtol=atol=rtol)`` by reverse
    mode over plain steps (``kind`` ``"plain"``: ``sensitivity_error_control=False``), held
    steps (``"one"``: the default) or diffrax's backsolve adjoint (``"backsolve"``); also
    the solver's step count (the forward solve's)."""
    drive = op.drive()
    n = int(np.floor(cycles * op.period_ms * 1e-3 / e.units.BENCH_DT + 1e-9))  # simulate's
    adjoint = diffrax.BacksolveAdjoint() if kind == "backsolve" else "reverse"
    tr, _, nsteps = e.level_one.simulate_with_steps(
        params, drive, e.rest_state(params, drive), cycles, n, adjoint=adjoint, rtol=rtol,
        atol=rtol, max_steps=int(max_steps), sensitivity_error_control=kind == "one")
    return tr.lift, nsteps


def bench_loss(x, rtol, kind):
    """sum(lift^2) over three bench cycles at c_f = 80 x[0], cd_in = cd_in0 x[1]."""
    p = e.replace_params(BENCH, c_f=80.0 * x[0], cd_in=BENCH.cd_in * x[1])
    y, _ = lift(p, OP3, CYCLES, rtol, kind, BUDGET)
    return jnp.sum(y**2)


def _row(rtol, vals, ref):
    cells = " | ".join(f"{v:.6e} | {abs(v - ref) / abs(ref):.1e}" for v in vals)
    return f"| {rtol:g} | {cells} |"


def bench_table(name, x0, v, h, rtols, kinds):
    """The derivative of :func:`bench_loss` at ``x0`` along ``v`` by each path and rtol."""
    value = jax.jit(lambda x: bench_loss(x, 1e-11, "plain"))
    ref = float(value(x0 + h * v) - value(x0 - h * v)) / (2 * h)
    grads = {k: jax.jit(jax.grad(lambda x, r, k=k: bench_loss(x, r, k))) for k in kinds}
    print(f"\n### {name}: reference (central difference, rtol 1e-11) {ref:.6e}\n")
    print("| rtol | " + " | ".join(f"reverse, {k} steps | rel. error"
                                  for k in kinds) + " |")
    print("|---|" + "---|---|" * len(kinds))
    for rtol in rtols:
        vals = [float(jnp.dot(grads[k](x0, rtol), v)) for k in kinds]
        print(_row(rtol, vals, ref), flush=True)


def export_loss(kind, rtol=1e-6, steps=False):
    """tests/test_gradients_export.py's loss (mm^2) through plain or held steps; with
    ``steps`` it returns ``(loss, solver steps)``."""
    ref = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7, alpha_p=0.85),
                     OPX).lift

    def loss(x):
        p = e.replace_params(P, **dict(zip(NAMES, x)))
        y, n = lift(p, OPX, 1, rtol, kind, e.level_one.step_budget(1, rtol, rtol))
        value = jnp.mean((y - ref) ** 2) * 1e6
        return (value, n) if steps else value

    return loss


def export_table(kinds, forward_ref):
    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])
    ref = EXPORT_REF
    if forward_ref:
        ref0 = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7,
                                           alpha_p=0.85), OPX).lift

        def fwd(x):
            p = e.replace_params(P, **dict(zip(NAMES, x)))
            tr = e.simulate(p, OPX, adjoint="forward", rtol=1e-10, atol=1e-10)
            return jnp.mean((tr.lift - ref0) ** 2) * 1e6

        ref = np.asarray(jax.jit(jax.jacfwd(fwd))(x0))
    print(f"\n### export point, default tolerance; reference forward rtol 1e-10: {ref}\n")
    print("| steps | " + " | ".join(NAMES) + " | max rel. error |")
    print("|---|" + "---|" * (len(NAMES) + 1))
    for k in kinds:
        g = np.asarray(jax.jit(jax.grad(export_loss(k)))(x0))
        rel = np.abs(g - ref) / np.abs(ref)
        cells = " | ".join(f"{a:.4e} ({r:.1e})" for a, r in zip(g, rel))
        print(f"| {k} | {cells} | {rel.max():.1e} |", flush=True)


def cost_table(kinds, rounds=5):
    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])
    calls = [("value only (plain steps)", jax.jit(export_loss("plain", steps=True)))]
    for k in kinds:
        calls.append((f"value+grad, {k} steps",
                      jax.jit(jax.value_and_grad(export_loss(k, steps=True), has_aux=True))))
    comp, best, nsteps = [], [np.inf] * len(calls), []
    for _, fn in calls:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(x0))
        comp.append(time.perf_counter() - t0)
        nsteps.append(int(out[1] if len(out) == 2 and np.ndim(out[1]) == 0 else out[0][1]))
    for _ in range(rounds):
        for i, (_, fn) in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x0))
            best[i] = min(best[i], time.perf_counter() - t0)
    print("\n### cost at the export point (default tolerance, 4 parameters)\n")
    print("| call | solver steps | time (ms) | ratio to value only | ratio to "
          f"{calls[1][0]} | compile + first call (s) |")
    print("|---|---|---|---|---|---|")
    for (name, _), n, b, c in zip(calls, nsteps, best, comp):
        print(f"| {name} | {n} | {b * 1e3:.1f} | {b / best[0]:.2f} | {b / best[1]:.2f} | "
              f"{c:.1f} |")
    print(f"\nload average: {os.getloadavg()[0]:.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="cf,mixed,export,cost")
    ap.add_argument("--rtols", default="1e-5,1e-6,1e-7,1e-8,1e-9,1e-10")
    ap.add_argument("--kinds", default="plain,one", help="plain, one, backsolve")
    ap.add_argument("--forward-ref", action="store_true",
                    help="recompute the export point's forward-mode reference")
    a = ap.parse_args(argv)
    kinds = a.kinds.split(",")
    unknown = sorted(set(kinds) - {"plain", "one", "backsolve"})
    if unknown:
        ap.error(f"--kinds: unknown {', '.join(unknown)} (plain, one, backsolve)")
    rtols = [float(r) for r in a.rtols.split(",")]
    parts = a.parts.split(",")
    t0 = time.perf_counter()
    if "cf" in parts:
        bench_table("d/d c_f", jnp.array([1.0, 1.0]), jnp.array([1.0 / 80.0, 0.0]), 0.5,
                    rtols, kinds)
    if "mixed" in parts:
        v = jnp.array(np.random.default_rng(3).normal(size=2))
        bench_table("mixed direction", jnp.array([1.02, 1.02]), v, 2e-3, rtols, kinds)
    if "export" in parts:
        export_table(kinds, a.forward_ref)
    if "cost" in parts:
        cost_table(kinds)
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
