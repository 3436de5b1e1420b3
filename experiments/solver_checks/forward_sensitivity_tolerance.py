"""Derivatives of a three-cycle lift loss against the ODE tolerance, every path.

Over three bench cycles (80 psi, 24 ms period, 25 % duty, 5 ms lag, ``bench`` preset,
``simulate(..., cycles=3)``), d sum(lift^2) / d c_f by: the batched solver's forward mode
with the tangents in the step's error norm (``adjoint="forward"``, the default), the same
without (``sensitivity_error_control=False``: the state's error only), the reverse path
(``jax.grad``, ``adjoint="reverse", sensitivity_error_control=False``: the stored-step
adjoint over diffrax's plain steps; over held steps, the default:
``held_steps_reverse.py``), and the central difference of a tight solve
(rtol 1e-11, c_f +- 0.5 N s/m). One step budget for every tolerance (one compilation per
path). See docs/MODEL.md "Integration".

Run: ``.venv/bin/python experiments/solver_checks/forward_sensitivity_tolerance.py
[--rtols 1e-5,1e-6,...] [--reverse-only] [--out table.md]`` (about 10 minutes on 2 shared
cores). Prints a Markdown table (and writes it to ``--out``).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import epvajax as e

P = e.default_params("bench")
OP = e.OperatingPoint(80.0, 24.0, 0.25, 5.0)
CYCLES = 3
C_F = 80.0
BUDGET = e.level_one.step_budget(CYCLES, 1e-11, 1e-11)


def loss(c_f, rtol, adjoint, control=True):
    tr = e.simulate(e.replace_params(P, c_f=c_f), OP, cycles=CYCLES, rtol=rtol, atol=rtol,
                    adjoint=adjoint, max_steps=BUDGET, sensitivity_error_control=control)
    return jnp.sum(tr.lift**2)


def derivatives(rtol, reverse_only=False):
    """d loss / d c_f by each path at ``rtol``: (controlled, uncontrolled, reverse), or
    (reverse,) alone."""
    rev = float(jax.grad(lambda c: loss(c, rtol, "reverse", False))(C_F))
    if reverse_only:
        return (rev,)
    on = jax.jvp(lambda c: loss(c, rtol, "forward"), (C_F,), (1.0,))[1]
    off = jax.jvp(lambda c: loss(c, rtol, "forward", False), (C_F,), (1.0,))[1]
    return float(on), float(off), rev


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtols", default="1e-5,1e-6,1e-7,1e-8,1e-9,1e-10")
    ap.add_argument("--out", default=None)
    ap.add_argument("--reverse-only", action="store_true", help="the reverse column alone")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    fd = float((loss(C_F + 0.5, 1e-11, "reverse") - loss(C_F - 0.5, 1e-11, "reverse")) / 1.0)
    head = ("| rtol | forward, error-controlled (default) | rel. error | forward, state error "
            "only | rel. error | ")
    lines = [
        f"d sum(lift^2)/d c_f over {CYCLES} cycles of {OP}; reference: central difference "
        f"at rtol 1e-11, {fd:.6e}",
        "",
        ("| rtol | " if a.reverse_only else head)
        + "reverse (stored steps, plain) | rel. error |",
        "|---|---|---|" + ("" if a.reverse_only else "---|---|---|---|"),
    ]
    print("\n".join(lines), flush=True)
    for rtol in (float(x) for x in a.rtols.split(",")):
        vals = derivatives(rtol, a.reverse_only)
        cells = " | ".join(f"{v:.6e} | {abs(v - fd) / abs(fd):.1e}" for v in vals)
        lines.append(f"| {rtol:g} | {cells} |")
        print(lines[-1], flush=True)
    lines.append("")
    lines.append(f"({time.perf_counter() - t0:.0f} s)")
    print(lines[-1])
    if a.out:
        with open(a.out, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
