"""Fit level-one parameters to bench recordings: the settings, the problem, the driver
choice, and the result (covariance and diagnostics in ``_summary``)."""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from epvajax import EpvaError, Params, check_params, default_params
from epvajax.bench import Recording
from epvajax.units import MM

from ._driver import DriveResult, lm_drive, optax_drive, optimistix_drive
from ._model import _RES_JIT, FitModel, evaluate_full
from ._probe import check_fit_start
from ._problem import (
    CYCLE_NUISANCE_KINDS,
    NUISANCE_KINDS,
    WARMUPS,
    Selection,
    build_groups,
    label_of,
    select_cycles,
)
from ._profile import profile_intervals
from ._properties import (
    DEFAULT_FREE,
    bounds_bijectors,
    default_properties,
    to_unconstrained,
    trainable_names,
)
from ._result import FitResult
from ._summary import summarize

METHODS = ("lm", "optimistix", "adam", "sgd")


@dataclasses.dataclass
class FitSettings:
    """How to fit (all fields have working defaults)."""

    free: tuple[str, ...] = DEFAULT_FREE
    #: user bounds ``{name: (low, high)}`` (SI) of free parameters: each fitted inside the
    #: open interval (``high`` may be ``inf``), which must lie in the parameter's range and
    #: contain its start value; the others get their default bijector (docs/FITTING.md,
    #: "Bounds")
    bounds: dict[str, tuple[float, float]] | None = None
    nuisance: tuple[str, ...] = ("offset",)
    cycle_nuisance: tuple[str, ...] = ("shift", "lag")
    method: str = "lm"
    max_cycles: int | None = 5
    warmup: str = "recording"
    #: unrecorded periods the valve ran (from rest, nominal drive) before each recording's
    #: first cycle: 1 for ``epvajax synth`` and the shipped data (their metadata's
    #: ``warmup_cycles``); 3 or more (``WARMUP_PERIODS``) for a valve long in periodic
    #: operation
    lead_periods: int = 1
    loss: str = "l2"
    robust_scale: float = 0.05e-3  # m, Huber threshold
    covariance: str = "gauss-newton"
    #: the 95 % intervals: "gauss-newton" (value +- 1.96 se) or "profile" (profile
    #: likelihood, :func:`profile_intervals`, beside the Gauss-Newton ones; re-fits)
    intervals: str = "gauss-newton"
    max_iter: int = 50
    xtol: float = 1e-8  # stop when the step is below this relative to |u|
    ftol: float = 1e-10  # ... or the loss fell by less than this fraction in a step
    se_tol: float = 0.01  # ... or the step is below this many standard errors
    gn_tol: float = 0.1  # ... or the Gauss-Newton optimum is within this many (Mahalanobis)
    settle_tol: float = 0.1  # no step accepted any more: converged if the last one was
    # below this many standard errors in every parameter, or if the Gauss-Newton optimum
    # is within stall_gn_tol standard errors (Mahalanobis)
    stall_gn_tol: float = 0.5
    #: a rejected step whose loss missed the local model's prediction by more than the
    #: model promises to its optimum ends the fit "at the loss's resolution" if that
    #: optimum is within this many standard errors (Mahalanobis; 0 turns the rule off)
    resolution_gn_tol: float = 1.0
    learning_rate: float = 0.02  # optax methods, in unconstrained units
    rtol: float | None = None  # ODE tolerance (rtol = atol, scaled state); None: the model's
    #: ODE step budget per period; None: the model's
    #: (:func:`epvajax.level_one.step_budget`: 4096 at the default tolerance, growing as
    #: tol^(-1/5) for tighter ones; a 24 ms bench cycle takes ~7,000 steps at 1e-11)
    max_steps: int | None = None


def _validate(s: FitSettings):
    if s.method not in METHODS:
        raise EpvaError(f"unknown method {s.method!r}; choose one of {', '.join(METHODS)}")
    if s.warmup not in WARMUPS:
        raise EpvaError(f"unknown warmup {s.warmup!r}; choose one of {', '.join(WARMUPS)}")
    if s.loss not in ("l2", "huber"):
        raise EpvaError(f"unknown loss {s.loss!r}; choose 'l2' or 'huber'")
    if s.covariance not in ("gauss-newton", "cluster"):
        raise EpvaError(f"unknown covariance {s.covariance!r}; choose 'gauss-newton' or 'cluster'")
    if s.intervals not in ("gauss-newton", "profile"):
        raise EpvaError(f"unknown intervals {s.intervals!r}; choose 'gauss-newton' or 'profile'")
    for k in s.nuisance:
        if k not in NUISANCE_KINDS:
            raise EpvaError(f"unknown nuisance parameter {k!r}; "
                            f"choose from {', '.join(NUISANCE_KINDS)}")
    for k in s.cycle_nuisance:
        if k not in CYCLE_NUISANCE_KINDS:
            raise EpvaError(f"unknown per-cycle nuisance {k!r}; "
                            f"choose from {', '.join(CYCLE_NUISANCE_KINDS)}")
    if s.max_cycles is not None and s.max_cycles < 1:
        raise EpvaError(f"max_cycles must be >= 1, got {s.max_cycles}")
    if not s.free:
        raise EpvaError("nothing to fit: the free set is empty")
    if s.bounds is not None and not isinstance(s.bounds, dict):
        raise EpvaError(f"bounds must be a dict of name: (low, high), got {s.bounds!r}")



class FitProblem(NamedTuple):
    """A fitting problem as :func:`fit` builds it (:func:`build_problem`): the model of the
    residuals, the start point in optimiser units, the properties tree, the names of the
    fitted physical parameters, and the selected cycles of each recording."""

    model: FitModel
    u0: jnp.ndarray
    props: Params
    phys_names: tuple[str, ...]
    selections: list[Selection]


def build_problem(recordings: list[Recording], params: Params | None = None,
                  settings: FitSettings | None = None, *,
                  labels: list[str] | None = None) -> FitProblem:
    """The problem :func:`fit` solves, without solving it.

    **Arguments:** as :func:`fit` (`recordings`, start values `params`, `settings`,
    `labels`).

    **Returns:** a :class:`FitProblem`; ``u0`` holds the start values of the physical
    parameters through their bijectors and zeros for every nuisance.

    **Raises:** :class:`epvajax.EpvaError` on invalid settings, start values or frozen
    values outside their ranges (:func:`epvajax.check_params`), bounds that do not fit
    the ranges or the start values, no recordings, or a Jacobian over 6e7 entries.
    """
    s = settings or FitSettings()
    _validate(s)
    params = default_params("bench") if params is None else params
    check_params(params, "fit start values")
    props = default_properties(s.free, bounds_bijectors(s.bounds, tuple(s.free), params), params)
    if not recordings:
        raise EpvaError("fit needs at least one recording")
    labels = labels or [label_of(r, k) for k, r in enumerate(recordings)]
    if len(set(labels)) != len(labels):
        labels = [f"{lab}#{k}" for k, lab in enumerate(labels)]
    sels = [select_cycles(r, s.max_cycles, lab) for r, lab in zip(recordings, labels)]
    groups = build_groups(sels, s.lead_periods)
    phys_names = trainable_names(props)
    nuis_index = tuple((kind, r) for r in range(len(sels)) for kind in s.nuisance)
    model = FitModel(
        base=params,
        props=props,
        groups=groups,
        n_rec=len(sels),
        n_phys=len(phys_names),
        nuis_index=nuis_index,
        cycle_kinds=tuple(s.cycle_nuisance),
        n_cycles=sum(int(g.meas.shape[0]) for g in groups),
        warmup=s.warmup,
        loss=s.loss,
        robust_scale_mm=s.robust_scale / MM,
        rtol=s.rtol,
        max_steps=s.max_steps,
    )
    n_cyc_par = len(s.cycle_nuisance) * model.n_cycles
    n_rows = sum(int(g.meas.size) for g in groups)
    if n_rows * (model.n_global + n_cyc_par) > 6e7:
        raise EpvaError(
            f"the Jacobian would have {n_rows} x {model.n_global + n_cyc_par} entries: "
            "fit fewer cycles (--max-cycles) or no per-cycle nuisances (--cycle-nuisance none)"
        )
    u0 = jnp.concatenate([to_unconstrained(params, props), jnp.zeros(len(nuis_index) + n_cyc_par)])
    return FitProblem(model, u0, props, phys_names, sels)


def _memo_full(model):
    """``u -> evaluate_full(model, u)`` remembering the last two points (the LM driver's
    final point has been evaluated already when the statistics ask for it)."""
    recent = []

    def full_fn(v):
        for w, out in recent:
            if np.array_equal(w, np.asarray(v)):
                return out
        out = evaluate_full(model, v)
        recent[:] = recent[-1:] + [(np.asarray(v), out)]
        return out

    return full_fn


#: ``(model, u, names) -> values (len(names),)`` of physical parameters, one compiled program
#: (op by op, the split of ``u`` took a dispatch per leaf at every recorded iterate)
PHYS_VALUES = eqx.filter_jit(
    lambda m, u, names: jnp.stack([jnp.asarray(getattr(m.split(u)[0], n), u.dtype)
                                   for n in names]))


def _recorder(problem: FitProblem, t_start, callback):
    """The history list and ``record(iteration, loss, u, extra)`` appending to it (and
    calling ``callback(iteration, loss, values)``)."""
    history = []

    def record(it, loss, u, extra=None):
        vals = dict(zip(problem.phys_names, np.asarray(
            PHYS_VALUES(problem.model, u, problem.phys_names)).tolist()))
        history.append(dict(iteration=it, loss=float(loss), values=vals,
                            time_s=time.perf_counter() - t_start, **(extra or {})))
        if callback is not None:
            callback(it, float(loss), vals)

    return history, record


def drive_problem(problem: FitProblem, settings: FitSettings, full_fn,
                  record) -> DriveResult:
    """Run the optimiser ``settings.method`` on ``problem`` from ``problem.u0``.

    ``full_fn(u) -> (r, J, residual blocks, solver results)`` (:func:`evaluate_full`);
    ``record(iteration, loss, u, extra)`` is called at each iterate. Returns a
    :class:`DriveResult`."""
    model, u0, s = problem.model, problem.u0, settings

    def res_fn(v):
        return _RES_JIT(model, v)

    if s.method == "lm":
        n_obs = int(sum(int(np.asarray(g.mask).sum()) for g in model.groups))
        return lm_drive(full_fn, res_fn, u0, s, n_obs, record)
    if s.method == "optimistix":
        return optimistix_drive(model, res_fn, u0, s, record)
    return optax_drive(model, u0, s, record)


def fit(
    recordings: list[Recording],
    params: Params | None = None,
    settings: FitSettings | None = None,
    *,
    labels: list[str] | None = None,
    callback=None,
) -> FitResult:
    """Fit the free parameters (and nuisance parameters) to bench recordings jointly.

    Minimises ``0.5 sum r^2`` of the residuals (mm) of every selected cycle against the
    level-one model (chapter 2 of the dissertation) over the free parameters in their
    unconstrained space and the nuisances (:class:`FitModel`), by Levenberg-Marquardt
    (:func:`lm_drive`) or the method chosen; the uncertainty from the Gauss-Newton matrix
    at the optimum.

    **Arguments:**

    - `recordings`: one or more :class:`epvajax.bench.Recording` (e.g. from
      :func:`epvajax.read_bench_csv`), at any operating points.
    - `params`: start values and the frozen parameters (default ``default_params("bench")``).
    - `settings`: a :class:`FitSettings` (free set, nuisance set, method, cycles, ...).
    - `labels`: a name per recording (default: the file names).
    - `callback`: called after each iteration with ``(iteration, loss, values)``, ``values``
      a dict of the current physical parameter values (for a progress display).

    **Returns:** a :class:`FitResult` (values, standard errors, 95% intervals,
    correlations, warnings, residual statistics, history). ``converged`` is true only where
    a convergence test of the method held (never for ``adam`` and ``sgd``, nor at
    ``max_iter``).

    **Raises:** :class:`epvajax.EpvaError` as :func:`build_problem` (start values and
    frozen values outside their ranges, bounds that do not fit, invalid settings).
    """
    s = settings or FitSettings()
    problem = build_problem(recordings, params, s, labels=labels)
    full_fn = _memo_full(problem.model)
    t_start = time.perf_counter()
    history, record = _recorder(problem, t_start, callback)
    t0 = time.perf_counter()
    jax.block_until_ready(full_fn(problem.u0)[1])  # remembered: the probe and LM reuse it
    first_s = time.perf_counter() - t0  # compilation included
    check_fit_start(problem, full_fn, lambda v: _RES_JIT(problem.model, v))
    result = drive_problem(problem, s, full_fn, record)
    if s.method == "lm":  # its own first call found the start evaluated
        result = result._replace(first_evaluation_s=first_s)
    wall = time.perf_counter() - t_start
    out = summarize(problem, result, full_fn, s, history, wall, evaluate_full)
    if s.intervals == "profile":
        out.profile = profile_intervals(out)
    try:  # the ranges hold by the bijectors; a relation with a frozen parameter may not
        check_params(out.params, "the fitted model")
    except EpvaError as e:
        out.warnings.append(str(e))
    return out

