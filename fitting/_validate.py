"""Validation of a fit on recordings it did not see: the held-out cycles simulated with the
fitted parameters through the fit's own model, and statistics of the residuals.

Every selected cycle of every held-out recording runs through the :class:`FitModel` that
:func:`build_problem` builds for it (same cycle selection, warm-up, solver and tolerances
as a fit), with every physical parameter frozen at the given values. Only the nuisance
parameters that the settings name are re-estimated, by the fit's Levenberg-Marquardt
driver on those alone: per recording the sensor ``offset`` and ``supply`` correction, per
cycle the response ``shift`` and solenoid-2 ``lag`` correction. They describe the
recording, not the actuator, so a held-out recording has its own (docs/FITTING.md,
"Validating a fit").

Residuals are ``simulated - measured`` (mm), the sign of the fit's residual vector; every
error below is simulated minus measured as well.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import numpy as np

from epvajax import EpvaError, Params, atomic_write_text
from epvajax.units import MM, MS, PSI

from ._driver import lm_drive
from ._fit import FitSettings, _memo_full, build_problem
from ._model import _EVAL_JIT
from ._properties import default_properties
from ._residuals import (
    CONSISTENCY_LEVEL,
    TIMING_FRACTION,
    CycleTrace,
    ValidationStats,
    cycle_errors,
    effective_samples,
    validation_statistics,
)
from ._result import FitResult, _clean

#: :class:`FitSettings` fields that shape only the fit of physical parameters, as
#: :func:`validate` sets them: :func:`build_problem` needs a free set (every physical
#: parameter is frozen in the model that is evaluated), residuals are plain, no bounds.
_PHYSICAL_ONLY = {"free": ("c_f",), "loss": "l2", "bounds": None}


#: What the report's statistics mean (written into :meth:`ValidationReport.to_json`).
DEFINITIONS = {
    "residual": "simulated - measured lift, mm, every observed sample of the validated cycles",
    "peak_error_mm": "max(simulated) - max(measured) per cycle, mean over cycles",
    "timing": "opening: first upward crossing, closing: last downward crossing, of "
              "timing_fraction x the cycle's measured peak lift (same level for both "
              "traces, linear interpolation); error simulated - measured, ms",
    "autocorrelation": "pooled within cycles about the mean; ljung_box_q over "
                       "ljung_box_lags lags against chi-square(lags); decorrelation lag: "
                       "first lag below 1/e",
    "test": "two-sided test of s^2 = SSR / (N - P) against sigma^2 on nu = (N - P) N_eff / N "
            "degrees of freedom, N_eff = N (1 - rho1^2) / (1 + rho1^2), P the nuisances "
            "re-estimated: F = s^2 / sigma^2 against F(nu, noise_dof) where the noise "
            "estimate has noise_dof degrees of freedom, else T = nu s^2 / sigma^2 against "
            "chi-square(nu); consistent when p >= level",
}


@dataclasses.dataclass(eq=False)
class ValidationReport:
    """What :func:`validate` returns.

    ``overall`` and ``recordings`` (by label) are :class:`ValidationStats`; ``cycles``
    lists per cycle its errors (:func:`cycle_errors`) and re-estimated ``shift_ms`` /
    ``lag_ms``; ``traces`` the :class:`CycleTrace` of every validated cycle; ``nuisance``
    the kinds re-estimated and the per-recording values (offset mm, supply psi, mean shift
    and lag ms); ``estimate`` the nuisance fit's convergence (None when none was
    re-estimated); ``warnings`` plain sentences.
    """

    overall: ValidationStats
    recordings: dict
    cycles: list
    traces: tuple
    nuisance: dict
    estimate: dict | None
    sources: dict
    operating_points: dict
    noise_sigma_mm: float | None
    noise_dof: float | None
    level: float
    timing_fraction: float
    warnings: list

    @property
    def consistent(self) -> bool | None:
        """The overall verdict of the consistency test (None without a noise estimate)."""
        return self.overall.consistent

    @property
    def rmse_mm(self) -> float:
        """The RMSE over every validated sample, mm."""
        return self.overall.rmse_mm

    def to_json(self) -> dict:
        """The JSON document of ``epvajax validate --json``."""
        recs = {}
        for label, st in self.recordings.items():
            recs[label] = dict(st.as_dict(), source=self.sources[label],
                               op=self.operating_points[label],
                               cycles=[c for c in self.cycles if c["recording"] == label])
        return _clean(dict(
            consistent=self.consistent, overall=self.overall.as_dict(), recordings=recs,
            nuisance=self.nuisance, estimate=self.estimate, noise_sigma_mm=self.noise_sigma_mm,
            noise_dof=self.noise_dof, level=self.level, timing_fraction=self.timing_fraction,
            definitions=DEFINITIONS, warnings=list(self.warnings),
        ))

    def residuals_csv(self) -> str:
        """Every validated sample as CSV text: ``recording, cycle, time_s, measured_mm,
        simulated_mm, residual_mm`` (residual = simulated - measured)."""
        lines = ["recording,cycle,time_s,measured_mm,simulated_mm,residual_mm"]
        for tr in self.traces:
            label = tr.recording.replace('"', '""')
            label = f'"{label}"' if any(ch in label for ch in ',"\n') else label
            for t, m, s in zip(tr.t, tr.measured / MM, tr.simulated / MM):
                lines.append(f"{label},{tr.cycle},{t:.9g},{m:.6f},{s:.6f},{s - m:.6f}")
        return "\n".join(lines) + "\n"

    def write_residuals_csv(self, path) -> None:
        """Write :meth:`residuals_csv` atomically."""
        atomic_write_text(str(path), self.residuals_csv())


#: :meth:`FitModel.split` as one compiled program (its eager ops compile one by one)
_SPLIT_JIT = eqx.filter_jit(lambda m, u: m.split(u))


def _estimate_nuisances(model, u0, s: FitSettings):
    """The re-estimated nuisances ``u``, the estimate's convergence (None if there was
    nothing to estimate), and the residual blocks and solver results at ``u``."""
    if u0.shape[0] == 0:
        _, blocks, results = _EVAL_JIT(model, u0)
        return u0, None, blocks, results
    full = _memo_full(model)
    n_obs = int(sum(int(np.asarray(g.mask).sum()) for g in model.groups))
    drive = lm_drive(full, lambda v: full(v)[0], u0, s, n_obs, lambda *a: None)
    _, _, blocks, results = full(drive.u)
    est = dict(converged=bool(drive.converged), reason=drive.reason,
               iterations=int(drive.iterations))
    return drive.u, est, blocks, results


def _traces(model, blocks, sels) -> list[tuple[CycleTrace, int, int]]:
    """``(trace, global cycle index, recording index)`` of every validated cycle, in the
    order of the recordings and their selected cycles."""
    taken = [0] * len(sels)
    slices = [sel.recording.cycle_slices() for sel in sels]
    out, c0 = [], 0
    for g, b in zip(model.groups, blocks):
        b, meas, mask = np.asarray(b), np.asarray(g.meas), np.asarray(g.mask)
        for c, r in enumerate(np.asarray(g.rec).tolist()):
            sel = sels[r]
            k = sel.cycles[taken[r]]
            taken[r] += 1
            mk = mask[c]
            t = sel.recording.t[slices[r][k]][: g.n][: int(mk.sum())]
            out.append((CycleTrace(sel.label, int(k), t, meas[c][mk],
                                   meas[c][mk] + b[c][mk] * MM), c0 + c, r))
        c0 += b.shape[0]
    out.sort(key=lambda x: (x[2], sels[x[2]].cycles.index(x[0].cycle)))
    return out


def _nuisance_table(model, u, s, sels, items) -> tuple[dict, dict]:
    """The re-estimated nuisances per recording, and per global cycle ``(shift_ms,
    lag_ms)`` (0 where not re-estimated)."""
    _, off, dp, per_cycle = _SPLIT_JIT(model, u)
    shift, lag = np.asarray(per_cycle["shift"]) / MS, np.asarray(per_cycle["lag"]) / MS
    per_rec = {}
    for r, sel in enumerate(sels):
        gidx = [gi for _, gi, rr in items if rr == r]
        d = {}
        if "offset" in s.nuisance:
            d["offset_mm"] = float(off[r]) / MM
        if "supply" in s.nuisance:
            d["supply_psi"] = float(dp[r]) / PSI
        if "shift" in s.cycle_nuisance:
            d["shift_mean_ms"] = float(np.mean(shift[gidx]))
        if "lag" in s.cycle_nuisance:
            d["lag_mean_ms"] = float(np.mean(lag[gidx]))
        per_rec[sel.label] = d
    kinds = dict(recording=list(s.nuisance), cycle=list(s.cycle_nuisance))
    return dict(estimated=kinds, per_recording=per_rec), {
        gi: (float(shift[gi]), float(lag[gi])) for _, gi, _ in items}


def _from_result(params, settings, noise_sigma, noise_dof):
    """``(params, settings, noise_sigma, noise_dof)`` with a :class:`FitResult` in place of
    ``params`` unpacked: its parameters, its settings, its noise estimate and that
    estimate's degrees of freedom (its ``dof`` reduced by its residuals' lag-1
    autocorrelation, :func:`effective_samples`)."""
    if isinstance(params, FitResult):
        if settings is None:
            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in params.settings.items()}
            settings = FitSettings(**kw)
        st = params.residual_stats
        if noise_sigma is None:
            noise_sigma = float(st["sigma_mm"]) * MM
            if noise_dof is None:
                noise_dof = effective_samples(st["dof"], st["lag1_autocorrelation"])
        params = params.params
    if not isinstance(params, Params):
        raise EpvaError(f"validate needs the fitted parameters (an epvajax.Params or a "
                        f"FitResult), got {type(params).__name__}")
    return params, settings, noise_sigma, noise_dof


def _check_options(noise_sigma, noise_dof, timing_fraction, level):
    """One-line errors for a noise level, its degrees of freedom, the timing fraction or
    the test level out of range."""
    if noise_sigma is not None and not (math.isfinite(noise_sigma) and noise_sigma > 0):
        raise EpvaError(f"noise_sigma must be a finite value > 0 m, got {noise_sigma!r}")
    if noise_dof is not None and not (math.isfinite(noise_dof) and noise_dof > 0):
        raise EpvaError(f"noise_dof must be a finite value > 0, got {noise_dof!r}")
    if not (0.0 < timing_fraction < 1.0):
        raise EpvaError(f"timing_fraction must be in (0, 1), got {timing_fraction!r}")
    if not (0.0 < level < 1.0):
        raise EpvaError(f"the test level must be in (0, 1), got {level!r}")


def validate(recordings, params, settings: FitSettings | None = None, *,
             noise_sigma: float | None = None, noise_dof: float | None = None,
             labels: list[str] | None = None,
             timing_fraction: float = TIMING_FRACTION, level: float = CONSISTENCY_LEVEL,
             lift_fn=None) -> ValidationReport:
    """Validate fitted parameters on held-out recordings.

    Simulates each selected cycle of each recording through the fit's model
    (:func:`build_problem`, :class:`FitModel`) with every physical parameter frozen at
    `params`, re-estimating the nuisances ``settings.nuisance`` (per recording) and
    ``settings.cycle_nuisance`` (per cycle) and nothing else, and compares the simulated
    with the measured lift (:func:`validation_statistics`, per recording and over all).

    **Arguments:**

    - `recordings`: the held-out :class:`epvajax.bench.Recording` list.
    - `params`: the fitted :class:`epvajax.Params`, or a :class:`FitResult` (then its
      settings and noise estimate are the defaults of `settings` and `noise_sigma`).
    - `settings`: a :class:`FitSettings`: the nuisances to re-estimate, the cycles per
      recording (``max_cycles``), warm-up, ODE tolerance, LM tolerances; ``free``,
      ``bounds`` and ``loss`` are ignored (nothing physical is fitted; residuals are
      plain). Default
      ``FitSettings()``: the nuisances a default fit estimates (offset, shift, lag), the
      ones the fit's noise estimate was made with.
    - `noise_sigma`: the fit's noise estimate, m (``residual_stats["sigma_mm"]`` x 1e-3);
      None: no consistency test.
    - `noise_dof`: the degrees of freedom of that estimate (a fit's ``dof`` reduced by its
      residuals' autocorrelation, :func:`effective_samples`): the F test of
      :func:`consistency_test`; None: `noise_sigma` taken as exact (chi-square).
    - `labels`: a name per recording (default the file names).
    - `timing_fraction`: the timing threshold, a fraction of each measured peak.
    - `level`: the level of the two-sided consistency test.
    - `lift_fn`: the model behind the residuals (``FitModel.lift_fn``; default the
      level-one solve).

    **Returns:** a :class:`ValidationReport`.

    **Raises:** :class:`epvajax.EpvaError` on invalid arguments or settings, a recording
    without a complete cycle, or a solve that fails at `params`.
    """
    params, settings, noise_sigma, noise_dof = _from_result(params, settings, noise_sigma,
                                                            noise_dof)
    _check_options(noise_sigma, noise_dof, timing_fraction, level)
    s = settings or FitSettings()
    fields = {f.name for f in dataclasses.fields(s)}
    s = dataclasses.replace(s, **{k: v for k, v in _PHYSICAL_ONLY.items() if k in fields})
    problem = build_problem(list(recordings), params, s, labels=labels)
    model = dataclasses.replace(problem.model, props=default_properties(()), n_phys=0)
    if lift_fn is not None:
        model = dataclasses.replace(model, lift_fn=lift_fn)
    u, estimate, blocks, results = _estimate_nuisances(
        model, problem.u0[problem.model.n_phys:], s)
    if any(np.any(np.asarray(x) != 0) for x in results):
        raise EpvaError("the model solve failed at the given parameters on a validated "
                        "cycle (it ran out of ODE steps)")
    sels = problem.selections
    items = _traces(model, blocks, sels)
    nuisance, per_cycle = _nuisance_table(model, u, s, sels, items)
    opts = dict(noise_dof=noise_dof, timing_fraction=timing_fraction, level=level)
    recs, cycles = _per_recording(items, sels, s, per_cycle, noise_sigma, opts)
    overall = validation_statistics([it[0] for it in items], noise_sigma, int(u.shape[0]),
                                    **opts)
    return ValidationReport(
        overall=overall, recordings=recs, cycles=cycles, traces=tuple(it[0] for it in items),
        nuisance=nuisance, estimate=estimate,
        sources={sel.label: sel.recording.source for sel in sels},
        operating_points={sel.label: sel.recording.op.as_dict() for sel in sels},
        noise_sigma_mm=None if noise_sigma is None else noise_sigma / MM, noise_dof=noise_dof,
        level=level, timing_fraction=timing_fraction,
        warnings=_warnings(estimate, noise_sigma, overall),
    )


def _per_recording(items, sels, s, per_cycle, noise_sigma, opts) -> tuple[dict, list]:
    """The :class:`ValidationStats` of each recording (its own nuisances taken off its
    degrees of freedom) and the per-cycle table (errors, re-estimated shift and lag)."""
    recs, cycles = {}, []
    for r, sel in enumerate(sels):
        mine = [it for it in items if it[2] == r]
        n_nuis = len(s.nuisance) + len(s.cycle_nuisance) * len(mine)
        recs[sel.label] = validation_statistics([it[0] for it in mine], noise_sigma, n_nuis,
                                                **opts)
        for tr, gi, _ in mine:
            cycles.append(dict(recording=sel.label, cycle=tr.cycle,
                               **cycle_errors(tr, opts["timing_fraction"]),
                               shift_ms=per_cycle[gi][0], lag_ms=per_cycle[gi][1]))
    return recs, cycles


def _warnings(estimate, noise_sigma, overall) -> list[str]:
    """Plain warnings: no noise estimate, a nuisance estimate that did not converge,
    cycles without a timing crossing."""
    out = []
    if noise_sigma is None:
        out.append("no noise estimate given: the consistency test was not made")
    if estimate is not None and not estimate["converged"]:
        out.append(f"the nuisance estimate did not converge ({estimate['reason']}) in "
                   f"{estimate['iterations']} iterations")
    if overall.timing_undefined:
        out.append(f"{overall.timing_undefined} cycle(s) have no opening or closing "
                   "crossing in the measured or simulated lift: their timing errors are "
                   "left out")
    return out
