"""Forward mode's value + Jacobian (4 parameters) of a one-cycle trace loss against the
value-only solve of the same (batched segment) solver, with the tangents' error control
off and on, in one process: best of interleaved rounds, compile + first call apart.

Run: .venv/bin/python benchmarks/forward_jacobian.py [--rounds 10]
(the operating point and loss of ``benchmarks/level_one.py``'s gradient section).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import epvajax as e

P = e.default_params("bench")
OP = e.OperatingPoint(30.0, 100.0, 0.30, 5.0)  # as benchmarks/level_one.py
NAMES = ("c_f", "cd_in", "cd_out", "alpha_p")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10)
    a = ap.parse_args()
    ref = e.simulate(e.replace_params(P, c_f=70.0, cd_in=0.65, cd_out=0.7, alpha_p=0.85),
                     OP).lift
    x0 = jnp.array([float(getattr(P, n)) for n in NAMES])

    def loss(x, control):
        p = e.replace_params(P, **dict(zip(NAMES, x)))
        tr = e.simulate(p, OP, adjoint="forward", sensitivity_error_control=control)
        return jnp.mean((tr.lift - ref) ** 2)

    def value_and_jac(control):
        return jax.jit(lambda x: (loss(x, control), jax.jacfwd(lambda z: loss(z, control))(x)))

    calls = (("value only (batched solver)", jax.jit(lambda x: loss(x, False))),
             ("value + jacfwd, error control off", value_and_jac(False)),
             ("value + jacfwd, error control on (the default)", value_and_jac(True)))
    first = []
    for _, f in calls:
        t0 = time.perf_counter()
        jax.block_until_ready(f(x0))
        first.append(time.perf_counter() - t0)
    best = [np.inf] * len(calls)
    for _ in range(a.rounds):
        for k, (_, f) in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(f(x0))
            best[k] = min(best[k], time.perf_counter() - t0)
    print("| call | time (ms) | ratio to the value-only solve | compile + first call (s) |")
    print("|---|---|---|---|")
    for (name, _), b, c in zip(calls, best, first):
        print(f"| {name} | {b * 1e3:.1f} | {b / best[0]:.2f} | {c:.1f} |")


if __name__ == "__main__":
    main()
