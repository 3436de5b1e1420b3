"""The fit's check of its own Jacobian at the start: a finite-difference probe per column.

A forward-mode Jacobian that is wrong (non-finite, or orders of magnitude off where a
solver's sensitivities go unstable) makes a least-squares fit stop at its start values
with nothing worse than an identifiability warning. So before the first iteration every
forward-mode column ``J d`` whose direction reaches the ODE solve (``d`` a direction of
:meth:`FitModel._ad_tangents` in :meth:`FitModel._solve_tangents`: the physical parameters,
the supply corrections, a forward-mode lag) is compared with a one-sided difference of the
residuals along ``d``, ``(r(u + h d) - r(u)) / h``: one residual evaluation per column.
The offset and shift columns act on the solve's output only, so theirs are the exact
derivatives of that algebra, and are not probed (three residual evaluations fewer at the
default fit's start). A non-finite column, or one whose distance from its probe is more than
:data:`PROBE_FACTOR` times the probe's size (or whose size is that far from the probe's),
stops the fit with one line naming the column, the solver and its tolerance.
"""

from __future__ import annotations

import numpy as np

from epvajax import EpvaError

#: How far a column may be from its probe before the fit stops (a factor, both ways).
PROBE_FACTOR = 10.0
#: Probe step in optimiser units: 1e-3 is a 0.1 % change of a log-transformed parameter,
#: large against the solve's noise (rtol 1e-6 gives a difference noise of about 1e-3
#: relative), small against the residuals' curvature.
PROBE_STEP = 1e-3
#: Columns whose probe and value are both below this fraction of the largest probe are
#: not compared (a parameter the data do not see: its column is rounding noise).
PROBE_FLOOR = 1e-6


def column_disagreement(col, probe) -> float:
    """How far a Jacobian column is from its finite-difference probe, as a factor >= 1:
    the larger of ``|col - probe| / |probe|`` and the ratio of the two norms either way
    (inf where the column is not finite)."""
    col, probe = np.asarray(col, dtype=float), np.asarray(probe, dtype=float)
    if not np.all(np.isfinite(col)):
        return float("inf")
    n_c, n_p = np.linalg.norm(col), np.linalg.norm(probe)
    if n_p == 0.0:
        return float("inf") if n_c > 0.0 else 1.0
    ratio = max(n_c / n_p, n_p / n_c) if n_c > 0.0 else float("inf")
    return max(1.0, np.linalg.norm(col - probe) / n_p, ratio)


def probe_columns(res_fn, u, r, jac, directions, step: float = PROBE_STEP):
    """The probed columns: for each direction ``d`` (rows of ``directions``, (m, P)), the
    column ``jac @ d`` and the one-sided difference ``(res_fn(u + step d) - r) / step``.
    Returns ``(columns (m, N), probes (m, N))`` as NumPy arrays."""
    jac = np.asarray(jac, dtype=float)
    r = np.asarray(r, dtype=float)
    dirs = np.asarray(directions, dtype=float)
    cols = dirs @ jac.T
    probes = np.stack([(np.asarray(res_fn(u + step * d), dtype=float) - r) / step
                       for d in dirs]) if dirs.shape[0] else np.zeros_like(cols)
    return cols, probes


def check_columns(cols, probes, names, where: str) -> None:
    """Raise :class:`EpvaError` for the first column that is not finite or is more than
    :data:`PROBE_FACTOR` from its probe (``names`` one per column, ``where`` says which
    solver and tolerance made the Jacobian)."""
    cols, probes = np.asarray(cols), np.asarray(probes)
    if cols.shape[0] == 0:
        return
    scale = max(float(np.max(np.linalg.norm(probes, axis=1))), 1e-300)
    for name, c, p in zip(names, cols, probes):
        if not np.all(np.isfinite(c)):
            raise EpvaError(f"the fit's Jacobian column for {name} is not finite at the start "
                            f"({where}): the solver's sensitivities failed; try another rtol")
        if max(np.linalg.norm(c), np.linalg.norm(p)) < PROBE_FLOOR * scale:
            continue
        factor = column_disagreement(c, p)
        if factor > PROBE_FACTOR:
            raise EpvaError(
                f"the fit's Jacobian column for {name} is {factor:.3g}x off a "
                f"finite-difference probe at the start ({where}): the solver's "
                "sensitivities are wrong there; try another rtol"
            )


def check_start_jacobian(model, u0, full_fn, res_fn, names, where: str) -> None:
    """Probe the forward-mode columns of the fit's Jacobian that reach the solve at ``u0``
    (see the module docstring). ``full_fn(u) -> (r, J, ...)`` and ``res_fn(u) -> r`` are
    the fit's own programs; ``names`` names the global parameters (the per-cycle kinds are
    named by kind). Raises :class:`EpvaError` on a bad column."""
    r, jac = full_fn(u0)[:2]
    idx = list(model._solve_tangents())
    directions = np.asarray(model._ad_tangents(u0))[idx]
    labels = list(names)[: model.n_global]
    labels += [f"the per-cycle {k}" for k in model._ad_kinds()]
    labels = [labels[i] for i in idx]
    cols, probes = probe_columns(res_fn, np.asarray(u0), r, jac, directions)
    check_columns(cols, probes, labels, where)


def check_fit_start(problem, full_fn, res_fn) -> None:
    """:func:`check_start_jacobian` for a :class:`FitProblem` (names from its parameters
    and nuisances; the solver and tolerance from its model)."""
    model = problem.model
    names = list(problem.phys_names) + [f"{kind} ({rec})" for kind, rec in model.nuis_index]
    rtol = "default" if model.rtol is None else f"{model.rtol:g}"
    solver = "batched solver" if model.solver == "batch" else f"{model.solver} solver"
    where = f"forward mode of the {solver}, rtol {rtol}"
    check_start_jacobian(model, problem.u0, full_fn, res_fn, names, where)
