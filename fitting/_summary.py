"""Statistics of a fit at its optimum: covariance, estimates with 95 % intervals,
identifiability warnings, residual statistics, and the :class:`FitResult` holding them."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from epvajax import EpvaError

from ._bijectors import Interval, Log
from ._problem import CYCLE_NUISANCE_BIJECTOR, NUISANCE_SCALE
from ._result import FitResult, ParamEstimate

Z95 = 1.959963984540054  # two-sided 95% point of the standard normal


def value_derivatives(model, u, props, phys_names, nuis_index, cycle_kinds) -> np.ndarray:
    """``d(value)/d(u)`` per entry of ``u``: physical leaves through their bijectors'
    ``forward``, per-recording nuisances by their units (``NUISANCE_SCALE``), per-cycle
    nuisances through ``CYCLE_NUISANCE_BIJECTOR`` (s per optimiser unit)."""
    dx = []
    for i, n in enumerate(phys_names):
        b = getattr(props, n).bijector
        dx.append(float(jax.grad(b.forward)(u[i])))
    for kind, _ in nuis_index:
        dx.append(NUISANCE_SCALE[kind])
    for j, kind in enumerate(cycle_kinds):
        a = model.n_global + j * model.n_cycles
        dfwd = jax.vmap(jax.grad(CYCLE_NUISANCE_BIJECTOR[kind].forward))
        dx.extend(float(v) for v in dfwd(u[a : a + model.n_cycles]))
    return np.asarray(dx)


def cluster_meat(jac_x, r, groups) -> tuple[np.ndarray, int]:
    """``sum_k g_k g_k^T`` with ``g_k = J_k^T r_k`` over the cycles ``k`` (the rows of each
    group's cycles in order), and the number of cycles."""
    meat = np.zeros((jac_x.shape[1], jac_x.shape[1]))
    ofs = 0
    n_clusters = 0
    for gr in groups:
        cyc, n = gr.meas.shape
        for k in range(cyc):
            sl = slice(ofs + k * n, ofs + (k + 1) * n)
            gk = jac_x[sl].T @ r[sl]
            meat += np.outer(gk, gk)
            n_clusters += 1
        ofs += cyc * n
    return meat, n_clusters


def covariance(jac_x, r, s2: float, groups, kind: str) -> tuple[np.ndarray, float]:
    """The covariance of the estimate and the condition number of ``J^T J`` in its
    correlation form (over all fitted quantities).

    ``J^T J`` is inverted in correlation form with eigenvalues floored at 1e-14 of the
    largest. ``kind="gauss-newton"``: ``s^2 (J^T J)^-1``; ``"cluster"``: the
    cluster-robust sandwich over cycles, ``C/(C-1) A^-1 M A^-1`` (:func:`cluster_meat`).
    """
    a = jac_x.T @ jac_x
    scale = 1.0 / np.sqrt(np.maximum(np.diag(a), 1e-300))
    c = a * scale[:, None] * scale[None, :]
    evals, evecs = np.linalg.eigh(c)
    cond = float(evals[-1] / max(evals[0], 1e-300))
    inv_c = (evecs / np.maximum(evals, evals[-1] * 1e-14)) @ evecs.T
    a_inv = inv_c * scale[:, None] * scale[None, :]
    if kind == "gauss-newton":
        return s2 * a_inv, cond
    meat, n_clusters = cluster_meat(jac_x, r, groups)
    corr_f = n_clusters / max(n_clusters - 1, 1)
    return corr_f * a_inv @ meat @ a_inv, cond


def cycle_nuisance_table(model, u, se_all, cycle_kinds) -> dict:
    """Per per-cycle nuisance kind: its unit, fitted values and standard errors (s)."""
    per_cycle = {}
    for j, kind in enumerate(cycle_kinds):
        a = model.n_global + j * model.n_cycles
        fwd = CYCLE_NUISANCE_BIJECTOR[kind].forward
        per_cycle[kind] = dict(
            unit="s",
            values=[float(v) for v in np.asarray(fwd(u[a : a + model.n_cycles]))],
            stderr=[float(v) for v in se_all[a : a + model.n_cycles]],
        )
    return per_cycle


def estimates(names, values, se) -> dict:
    """A :class:`ParamEstimate` per name: value, standard error, value +- ``Z95`` se."""
    return {
        n: ParamEstimate(value=float(values[i]), stderr=float(se[i]),
                         ci95=(float(values[i] - Z95 * se[i]), float(values[i] + Z95 * se[i])))
        for i, n in enumerate(names)
    }


def fit_warnings(cond, corr, names, phys_names, values, se, converged, reason,
                 iterations) -> list[str]:
    """The fit's warnings: a near-singular ``J^T J`` (condition number > 1e10), pairs
    correlated beyond 0.95, physical parameters whose standard error exceeds their value,
    and a fit that did not converge."""
    warnings = []
    if cond > 1e10:
        warnings.append(
            f"J^T J is near-singular (condition number {cond:.3g} of its correlation form): "
            "some combination of the free parameters is not identifiable from these data"
        )
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > 0.95:
                warnings.append(
                    f"{names[i]} and {names[j]} are correlated {corr[i, j]:+.3f}: the data "
                    "do not tell them apart (fix one, or add operating points)"
                )
    for i, n in enumerate(phys_names):
        if se[i] > abs(values[i]):
            warnings.append(f"{n} is not identifiable from these data (standard error "
                            f"{se[i]:.3g} exceeds its value {values[i]:.3g})")
    if not converged:
        warnings.append(f"the fit did not converge ({reason}) in {iterations} iterations")
    return warnings


#: A fitted value within this fraction of its bijector's interval width (or, open above,
#: of its lower end) of an end of the interval is at its bound.
BOUND_TOL = 1e-6


def bound_hits(props, phys_names, values) -> dict[int, float]:
    """``{index: end}`` of the fitted physical parameters at an end of their bijector's
    interval (an ``Interval``, or a ``Log`` above a nonzero ``low``; :data:`BOUND_TOL`):
    there the data pull the value beyond its bound, the bijector saturates, and the
    curvature of the loss says nothing about its uncertainty."""
    hits = {}
    for i, n in enumerate(phys_names):
        b, v = getattr(props, n).bijector, float(values[i])
        if isinstance(b, Interval):
            tol = BOUND_TOL * (b.hi - b.lo)
            end = b.lo if v - b.lo <= tol else b.hi if b.hi - v <= tol else None
        elif isinstance(b, Log) and b.low != 0.0:
            end = b.low if v - b.low <= BOUND_TOL * abs(b.low) else None
        else:
            end = None
        if end is not None:
            hits[i] = end
    return hits


def residual_stats(r, mask, groups, sels, s2, n_par, dof) -> dict:
    """Residual statistics (mm) over the observed samples: RMSE, mean, max, the noise
    estimate ``sigma_mm = sqrt(s^2)``, the lag-1 autocorrelation, and per recording its
    RMSE, cycles, samples, operating point and source."""
    rr_all = r[mask]
    rec_of_sample = np.concatenate(
        [np.repeat(np.asarray(gr.rec), gr.meas.shape[1]) for gr in groups])
    per_rec = {}
    for k, sel in enumerate(sels):
        m = mask & (rec_of_sample == k)
        per_rec[sel.label] = dict(
            rmse_mm=float(np.sqrt(np.mean(r[m] ** 2))), cycles=len(sel.cycles),
            samples=int(m.sum()), op=sel.recording.op.as_dict(), source=sel.recording.source,
        )
    lag1 = float(np.corrcoef(rr_all[:-1], rr_all[1:])[0, 1]) if rr_all.size > 2 else float("nan")
    return dict(
        rmse_mm=float(np.sqrt(np.mean(rr_all**2))),
        mean_mm=float(np.mean(rr_all)),
        max_abs_mm=float(np.max(np.abs(rr_all))),
        sigma_mm=math.sqrt(s2),
        n_samples=int(mask.sum()),
        n_parameters=n_par,
        dof=dof,
        lag1_autocorrelation=lag1,
        per_recording=per_rec,
    )


def summarize(problem, drive, full_fn, settings, history, wall, evaluate) -> FitResult:
    """The :class:`FitResult` of a drive (:class:`DriveResult`) on a ``problem``
    (:class:`FitProblem`): at the final point the residuals and Jacobian from ``full_fn``,
    the covariance (:func:`covariance`) of the physical and nuisance values in their own
    units (the Jacobian divided by :func:`value_derivatives`), estimates, warnings and
    residual statistics. ``evaluate(model, u)`` is kept for :meth:`FitResult.predicted`."""
    model, u, s = problem.model, drive.u, settings
    r, jac_u, _, results = full_fn(u)
    r, jac_u = np.asarray(r), np.asarray(jac_u)
    if any(np.any(np.asarray(x) != 0) for x in results):
        raise EpvaError("the level-one solve failed at the fitted parameters")
    mask = np.concatenate([np.asarray(g.mask).reshape(-1) for g in model.groups])
    n_obs = int(mask.sum())
    n_par = u.shape[0]
    dof = max(n_obs - n_par, 1)
    s2 = float(np.sum(r**2)) / dof
    phys_names, nuis_index = problem.phys_names, model.nuis_index
    values = np.asarray(
        [float(getattr(model.split(u)[0], n)) for n in phys_names]
        + [float(u[len(phys_names) + j]) * NUISANCE_SCALE[k] for j, (k, _) in enumerate(nuis_index)]
    )
    hits = bound_hits(problem.props, phys_names, values)
    dxdu = value_derivatives(model, u, problem.props, phys_names, nuis_index, s.cycle_nuisance)
    pinned = np.zeros(dxdu.shape, dtype=bool)
    pinned[list(hits)] = True
    # a parameter at its bound leaves the covariance (NaN): that of the others stands
    keep = ~pinned
    jac_x = jac_u[:, keep] / dxdu[keep][None, :]
    cov = np.full((dxdu.size, dxdu.size), np.nan)
    cov[np.ix_(keep, keep)], cond = covariance(jac_x, r, s2, model.groups, s.covariance)
    se_all = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se_all[pinned] = np.nan
    ng = model.n_global
    se = se_all[:ng]
    corr = cov[:ng, :ng] / np.maximum(np.outer(se, se), 1e-300)
    sels = problem.selections
    names = list(phys_names) + [f"nuisance.{sels[rr].label}.{k}" for k, rr in nuis_index]
    est = estimates(names, values, se)
    return FitResult(
        parameters={n: est[n] for n in phys_names},
        nuisance={n: est[n] for n in names[len(phys_names):]},
        cycle_nuisance=cycle_nuisance_table(model, u, se_all, s.cycle_nuisance),
        correlation=corr,
        names=names,
        converged=drive.converged,
        reason=drive.reason,
        iterations=drive.iterations,
        history=history,
        residual_stats=residual_stats(r, mask, model.groups, sels, s2, n_par, dof),
        warnings=fit_warnings(cond, corr, names, phys_names, values, se, drive.converged,
                              drive.reason, drive.iterations)
        + [f"{phys_names[i]} = {values[i]:.6g} is at its bound {end:g}: the data pull it "
           "further; it has no standard error" for i, end in hits.items()],
        condition_number=cond,
        wall_time_s=wall,
        compile_time_s=drive.first_evaluation_s,
        settings=dataclasses.asdict(s),
        selections=sels,
        params=model.split(u)[0],
        _model=model,
        _u=u,
        _evaluate=_memo_evaluate(model, full_fn, evaluate),
    )


def _memo_evaluate(model, full_fn, evaluate):
    """``evaluate(m, u)``, through the fit's memo ``full_fn`` for the fit's own model (the
    report's :meth:`FitResult.predicted` at the fitted point is then no new evaluation)."""

    def ev(m, u):
        return full_fn(u) if m is model else evaluate(m, u)

    return ev
