"""The default fit at a tight ODE tolerance, and the share of the fit's Jacobian probe.

``fitting.fit`` of the default problem (both shipped recordings, default settings) with
``FitSettings(rtol=RTOL)``: whether it converges, or stops with the Jacobian probe's
one-line error (``fitting/_probe.py``: a forward-mode column non-finite or more than 10x off
its finite-difference probe). Before the tangents were in the step's error norm, a fit at
rtol 1e-8 "converged" at its start values with only an identifiability warning. With
``--probe-share`` it also runs the default fit (default tolerance) and times the probe
inside it (the probe's residual evaluations, one per column; its first full evaluation is
the first iteration's, memoised, so it is not counted).

Run: ``.venv/bin/python -m experiments.solver_checks.tight_fit [--rtol 1e-8]
[--probe-share]`` from the repository root (minutes: each fit is one compilation and
tens of batched solves).
"""

from __future__ import annotations

import argparse
import time

from epvajax.fitting import _probe

import epvajax
from epvajax import fitting

from ..fitting_checks._default_model import read_shipped

_probe_time = []


def _timed_probe_columns(res_fn, u, r, jac, directions, **kw):
    """``_probe.probe_columns`` timed: the residual evaluations of the probe alone."""
    t0 = time.perf_counter()
    out = _PROBE_COLUMNS(res_fn, u, r, jac, directions, **kw)
    _probe_time.append((time.perf_counter() - t0, len(directions)))
    return out


_PROBE_COLUMNS = _probe.probe_columns
_probe.probe_columns = _timed_probe_columns


def run(recs, rtol):
    """One fit; prints its outcome and returns its wall time (s)."""
    _probe_time.clear()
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
    if _probe_time:
        dt, m = _probe_time[0]
        print(f"  probe: {m} residual evaluations in {dt:.1f} s = {100 * dt / wall:.1f} % of "
              f"the fit's wall time")
    return wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--probe-share", action="store_true",
                    help="also the default fit, with the probe's share of its wall time")
    a = ap.parse_args(argv)
    recs = read_shipped()
    run(recs, a.rtol)
    if a.probe_share:
        run(recs, None)


if __name__ == "__main__":
    main()
