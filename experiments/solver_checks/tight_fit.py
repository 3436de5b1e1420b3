"""The default fit at a tight ODE tolerance.

``fitting.fit`` of the default problem (both shipped recordings, default settings) with
``FitSettings(rtol=RTOL)``: whether it converges, or stops with the Jacobian probe's
one-line error (a forward-mode Jacobian column non-finite or more than 10x off its
finite-difference probe). Without error-controlled tangents a fit at rtol 1e-8 stopped at
its start values with only an identifiability warning. With ``--default`` it also runs
the default fit (default tolerance) for comparison.

Run: ``.venv/bin/python -m experiments.solver_checks.tight_fit [--rtol 1e-8] [--default]``
from the repository root (minutes: each fit is one compilation and tens of batched
solves).
"""

from __future__ import annotations

import argparse
import time

import epvajax
from epvajax import fitting

from ..fitting_checks._default_model import read_shipped


def run(recs, rtol):
    """One fit; prints its outcome and returns its wall time (s)."""
    t0 = time.perf_counter()
    settings = fitting.FitSettings() if rtol is None else fitting.FitSettings(rtol=rtol)
    try:
        res = fitting.fit(recs, None, settings)
    except epvajax.EpvaError as err:
        print(f"rtol {rtol}: stopped with EpvaError after {time.perf_counter() - t0:.0f} s: "
              f"{err}")
        return time.perf_counter() - t0
    wall = time.perf_counter() - t0
    print(f"rtol {rtol or 'default'}: converged={res.converged}, {res.iterations} iterations, "
          f"{res.reason}; {wall:.0f} s wall (compile {res.compile_time_s:.0f} s)")
    for k, p in res.parameters.items():
        print(f"  {k} = {p.value:.6g} +- {p.stderr:.3g}")
    for w in res.warnings:
        print(f"  warning: {w}")
    return wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--default", action="store_true",
                    help="also the default fit (default tolerance)")
    a = ap.parse_args(argv)
    recs = read_shipped()
    run(recs, a.rtol)
    if a.default:
        run(recs, None)


if __name__ == "__main__":
    main()
