"""The fit's heavy checks, outside the test suite: each prints its figures and the script
exits non-zero if one fails.

- ``jacobian``: the structured Jacobian at ODE tolerance 1e-11 against central differences
  (every nuisance nonzero: offset, supply, per-cycle shift and lag; both lag routes; the
  custom JVP; the LM driver's one program). Forward mode differentiates the solve with the
  step sizes the controller chose for the *state* (the sensitivities are not
  error-controlled), so at rtol 1e-9 the c_f column of this point is off central
  differences by 67 % with the batched solver; at 1e-11 the columns agree
  (docs/FITTING.md, "Known limits"). About 11 minutes on 2 cores.
- ``coverage``: sensor noise only (15 um), 30 noise seeds x 3 parameters: the Gauss-Newton
  95 % intervals hold the truth about 95 % of the time and the standardised errors have
  unit spread. With 90 intervals at a true coverage of 95 %, 81..90 hold it with
  probability 0.996; intervals half as wide as they should be cover ~68 %, twice as wide
  ~99.99 %, which the spread check (0.75..1.3; its sampling s.d. is ~0.08) catches. About
  2 minutes.

Run: ``.venv/bin/python benchmarks/fit_checks.py [jacobian] [coverage]`` (default both).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epvajax  # enables float64
from epvajax import OperatingPoint, fitting
from epvajax.bench import synthesize
from epvajax.units import MM

OP = OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0)  # the 5000 rpm bench point
BENCH = epvajax.default_params("bench")
#: ODE tolerance of the Jacobian check (the sensitivities resolved; module docstring)
JAC_RTOL = 1e-11


class CheckFailed(Exception):
    """A check's assertion failed."""


def _require(ok: bool, what: str):
    print(("  ok    " if ok else "  FAIL  ") + what, flush=True)
    if not ok:
        raise CheckFailed(what)


def _jacobian_models():
    """The two lag routes of a 2-cycle, 2-parameter problem with every nuisance."""
    rec2, _ = synthesize(BENCH, OP, 2)
    groups = fitting.build_groups([fitting.select_cycles(rec2, None, "r")])
    props = fitting.default_properties(("c_f", "cd_in"))
    kw = dict(base=BENCH, props=props, groups=groups, n_rec=1, n_phys=2,
              nuis_index=(("offset", 0), ("supply", 0)), cycle_kinds=("shift", "lag"),
              n_cycles=2, warmup="recording", loss="l2", robust_scale_mm=0.05, rtol=JAC_RTOL,
              max_steps=32768)
    u = jnp.concatenate([fitting.to_unconstrained(BENCH, props),
                         jnp.array([0.01, 0.2, 0.03, -0.02, 0.1, -0.15])])
    return fitting.FitModel(**kw), fitting.FitModel(**kw, lag_fd=False), u


def check_jacobian():
    """Columns against 1e-3 central differences (5e-3 relative; the default lag columns,
    themselves a 10 us central difference, 2e-2), per-cycle columns zero outside their
    cycle, ``residuals_ad``'s JVP equal to J t, and the LM driver's one program equal to
    the traceable Jacobian."""
    m_fd, m_ad, u = _jacobian_models()
    jac_fn = eqx.filter_jit(lambda mm, v: mm.jacobian(v))
    res_j = eqx.filter_jit(lambda mm, v: mm.residuals(v))
    jac, jac_ad = np.asarray(jac_fn(m_fd, u)), np.asarray(jac_fn(m_ad, u))
    _require(jac.shape == (2 * 600, 8), f"Jacobian shape {jac.shape}")
    outside = all(np.all(j[other, col] == 0.0) for j in (jac, jac_ad)
                  for col, other in ((4, slice(600, None)), (5, slice(0, 600)),
                                     (6, slice(600, None)), (7, slice(0, 600))))
    _require(outside, "per-cycle columns zero outside their cycle")
    _require(np.array_equal(jac[:, :6], jac_ad[:, :6]), "non-lag columns equal on both routes")
    for i in range(8):
        h = 1e-3
        e = jnp.zeros(8).at[i].set(h)
        fd = (np.asarray(res_j(m_fd, u + e)) - np.asarray(res_j(m_fd, u - e))) / (2 * h)
        err = np.linalg.norm(jac[:, i] - fd) / np.linalg.norm(fd)
        tol = 2e-2 if i >= 6 else 5e-3
        _require(np.linalg.norm(fd) > 0 and err < tol,
                 f"column {i}: relative error {err:.3g} (< {tol:g})")
        if i >= 6:
            err_ad = np.linalg.norm(jac_ad[:, i] - fd) / np.linalg.norm(fd)
            _require(err_ad < 5e-3, f"column {i}, forward-mode lag: {err_ad:.3g} (< 5e-3)")
    t = jnp.linspace(-1.0, 1.0, 8)
    jvp = eqx.filter_jit(lambda mm, v, dv: jax.jvp(mm.residuals_ad, (v,), (dv,))[1])(m_fd, u, t)
    dev = np.max(np.abs(np.asarray(jvp) - jac @ np.asarray(t)))
    _require(np.allclose(np.asarray(jvp), jac @ np.asarray(t), rtol=1e-9, atol=1e-9),
             f"custom JVP = J t (max deviation {dev:.3g})")
    full = eqx.filter_jit(lambda mm, v: mm.evaluate_jacobian(v))
    for name, mm, want in (("lag by differences", m_fd, jac), ("forward lag", m_ad, jac_ad)):
        r_f, jac_f, blocks, results = full(mm, u)
        dr = np.max(np.abs(np.asarray(r_f) - np.asarray(res_j(mm, u))))
        dj = np.max(np.abs(np.asarray(jac_f) - want)) / np.max(np.abs(want))
        _require(dr <= 1e-7 and dj <= 1e-6,
                 f"one program ({name}): residuals {dr:.3g} mm, Jacobian {dj:.3g} relative")
        _require([np.asarray(b).shape for b in blocks] == [(2, 600)]
                 and [np.asarray(x).tolist() for x in results] == [[0, 0]],
                 f"one program ({name}): blocks and solver results")


def check_coverage():
    """30 noise seeds x (c_f, cd_in, alpha_p), one cycle each: coverage of the 95 %
    intervals in 81/90..1, spread of the standardised errors in 0.75..1.3, mean below
    0.4 (its standard error ~0.1)."""
    true = epvajax.replace_params(BENCH, **{k: float(getattr(BENCH, k)) * f for k, f in
                                            {"c_f": 1.10, "cd_in": 0.95, "cd_out": 1.05,
                                             "alpha_p": 0.97}.items()})
    clean, _ = synthesize(true, OP, 1)
    names = ("c_f", "cd_in", "alpha_p")
    settings = fitting.FitSettings(free=names, nuisance=(), cycle_nuisance=(), max_cycles=1)
    start = epvajax.replace_params(true, **{n: float(getattr(true, n)) * 1.02 for n in names})
    z = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        rec = dataclasses.replace(
            clean, lift=clean.lift + 0.015 * MM * rng.standard_normal(clean.lift.shape))
        res = fitting.fit([rec], start, settings)
        _require(res.converged, f"seed {seed} converged ({res.reason})")
        z.extend((res.parameters[n].value - float(getattr(true, n))) / res.parameters[n].stderr
                 for n in names)
    z = np.asarray(z)
    covered = float(np.mean(np.abs(z) <= fitting.Z95))
    _require(81 / 90 <= covered <= 1.0, f"coverage {covered:.3f} ({round(covered * 90)}/90)")
    _require(0.75 < np.std(z) < 1.3, f"spread of z {np.std(z):.3f}")
    _require(abs(np.mean(z)) < 0.4, f"mean of z {np.mean(z):+.3f}")


CHECKS = {"jacobian": check_jacobian, "coverage": check_coverage}


def main(argv) -> int:
    names = argv or list(CHECKS)
    unknown = [n for n in names if n not in CHECKS]
    if unknown:
        print(f"unknown check(s): {', '.join(unknown)}; choose from {', '.join(CHECKS)}")
        return 2
    failed = []
    for name in names:
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        try:
            CHECKS[name]()
        except CheckFailed:
            failed.append(name)
        print(f"   {name}: {time.perf_counter() - t0:.0f} s wall", flush=True)
    print("FAILED: " + ", ".join(failed) if failed else "all checks passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
