"""Forward-mode sensitivities against the ODE tolerance, over three bench cycles.

A known defect, kept here to reproduce it: the batched segment solver's forward-mode
derivative (``adjoint="forward"``) of a lift-trace loss blows up at rtol = 1e-8, and only
there (1e-7 and 1e-9 are fine), from the seated phase of the second cycle on; the reverse
path and diffrax's ``ForwardMode`` stay right. The sensitivities are not error-controlled
(the step controller sees the state only), see docs/MODEL.md "Integration".

Run: ``.venv/bin/python experiments/solver_checks/forward_sensitivity_tolerance.py``
(about 3 minutes on 2 cores). Prints d loss / d c_f per tolerance and path.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp

import epvajax as e

P = e.default_params("bench")
OP = e.OperatingPoint(80.0, 24.0, 0.25, 5.0)
CYCLES = 3


def loss(c_f, rtol, adjoint):
    tr = e.simulate(e.replace_params(P, c_f=c_f), OP, cycles=CYCLES, rtol=rtol, atol=rtol,
                    adjoint=adjoint)
    return jnp.sum(tr.lift**2)


def main():
    print(f"d loss/d c_f, loss = sum(lift^2) over {CYCLES} cycles of {OP}")
    print("| rtol | batched forward (jacfwd) | diffrax ForwardMode | reverse (grad) | "
          "central difference (h = 0.5 N s/m) |")
    print("|---|---|---|---|---|")
    for rtol in (1e-6, 1e-7, 1e-8, 1e-9):
        fwd = jax.jacfwd(lambda c: loss(c, rtol, "forward"))(80.0)
        fm = jax.jacfwd(lambda c: loss(c, rtol, diffrax.ForwardMode()))(80.0)
        rev = jax.grad(lambda c: loss(c, rtol, "reverse"))(80.0)
        fd = (loss(80.5, rtol, "reverse") - loss(79.5, rtol, "reverse")) / 1.0
        print(f"| {rtol:g} | {float(fwd):.6e} | {float(fm):.6e} | {float(rev):.6e} | "
              f"{float(fd):.6e} |", flush=True)


if __name__ == "__main__":
    main()
