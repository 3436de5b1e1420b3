"""The result of a fit: estimates, uncertainty, diagnostics, and its JSON form."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from epvajax import PARAM_NAMES, atomic_write_text
from epvajax.units import MM, PSI


@dataclasses.dataclass(frozen=True)
class ParamEstimate:
    """A fitted value (SI) with its standard error and 95% interval (value +- 1.96 se)."""

    value: float
    stderr: float
    ci95: tuple[float, float]

    def as_dict(self):
        return {"value": self.value, "stderr": self.stderr, "ci95": list(self.ci95)}


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


@dataclasses.dataclass(eq=False)
class FitResult:
    """What :func:`epvajax.fitting.fit` returns.

    ``parameters`` (physical, SI) and ``nuisance`` (per recording: ``offset`` m, ``supply``
    Pa) map names to :class:`ParamEstimate`; ``correlation`` is over ``names`` (physical
    first, then nuisance); ``history`` lists each accepted iteration's loss and values;
    ``residual_stats`` has the RMSE (mm), mean, max, the noise estimate ``sigma_mm``, the
    lag-1 autocorrelation of the residuals and per-recording figures; ``params`` is the
    full fitted :class:`epvajax.Params`.
    """

    parameters: dict
    nuisance: dict
    cycle_nuisance: dict
    correlation: np.ndarray
    names: list
    converged: bool
    reason: str
    iterations: int
    history: list
    residual_stats: dict
    warnings: list
    condition_number: float
    wall_time_s: float
    compile_time_s: float
    settings: dict
    selections: list
    params: Any
    _model: Any = None
    _u: Any = None
    _evaluate: Any = None  # (model, u) -> (r, J, residual blocks, solver results)
    #: ``{name: ProfileInterval}`` of the physical parameters where profile intervals were
    #: asked for (``FitSettings(intervals="profile")``, :func:`profile_intervals`), else None
    profile: Any = None

    def interval_rows(self) -> list[tuple[str, ParamEstimate, Any]]:
        """``(name, estimate, profile interval or None)`` of every physical parameter, then
        every nuisance (never profiled)."""
        prof = self.profile or {}
        return ([(n, e, prof.get(n)) for n, e in self.parameters.items()]
                + [(n, e, None) for n, e in self.nuisance.items()])

    @property
    def rmse_mm(self) -> float:
        return self.residual_stats["rmse_mm"]

    def values(self) -> dict[str, float]:
        return {k: v.value for k, v in self.parameters.items()}

    def model_parameters(self) -> dict[str, float]:
        """Every parameter of the fitted model (all of :data:`epvajax.PARAM_NAMES`, the
        fitted values in place, the frozen ones as given), SI."""
        return {n: float(getattr(self.params, n)) for n in PARAM_NAMES}

    def to_json(self) -> dict:
        """The JSON document of ``epvajax fit --json`` / ``--out`` (SI values).

        ``"model_parameters"`` holds every parameter of the fitted model
        (:meth:`model_parameters`; JSON numbers round-trip float64 exactly), so that
        :func:`epvajax.bench.load_params_file` restores the fitted model bit for bit;
        ``"settings"`` the :class:`FitSettings` used (free set, bounds, nuisances, ...).
        Each parameter's ``"ci95"`` is its Gauss-Newton interval; with profile intervals
        (``"intervals": "profile"``) ``"profile95"`` is beside it, ``"profile_at_bound"``
        saying per end whether it is a bound the profile did not cross the threshold
        before (:class:`ProfileInterval`).
        """
        nuis = {}
        for k, v in self.nuisance.items():
            d = v.as_dict()
            if k.endswith(".offset"):
                d["value_mm"] = v.value / MM
                d["stderr_mm"] = v.stderr / MM
            elif k.endswith(".supply"):
                d["value_psi"] = v.value / PSI
                d["stderr_psi"] = v.stderr / PSI
            nuis[k] = d
        params = {k: v.as_dict() for k, v in self.parameters.items()}
        for k, p in (self.profile or {}).items():
            params[k]["profile95"] = list(p.interval)
            params[k]["profile_at_bound"] = list(p.at_bound)
        doc = {
            "parameters": params,
            "intervals": "profile" if self.profile is not None else "gauss-newton",
            "model_parameters": self.model_parameters(),
            "nuisance": nuis,
            "cycle_nuisance": self.cycle_nuisance,
            "converged": self.converged,
            "stop_reason": self.reason,
            "iterations": self.iterations,
            "rmse_mm": self.rmse_mm,
            "residuals": self.residual_stats,
            "correlation": {"names": self.names, "matrix": self.correlation.tolist()},
            "condition_number": self.condition_number,
            "warnings": self.warnings,
            "history": self.history,
            "wall_time_s": self.wall_time_s,
            "first_evaluation_s": self.compile_time_s,
            "settings": self.settings,
            "data": [
                {"label": s.label, "source": s.recording.source, "cycles_used": list(s.cycles),
                 "cycles_in_file": s.recording.n_cycles}
                for s in self.selections
            ],
            "units": "SI: c_f N s/m, cd_* and alpha_* dimensionless, offsets m, supply Pa",
        }
        return _clean(doc)

    def write_json(self, path) -> None:
        """Write :meth:`to_json` atomically."""
        atomic_write_text(str(path), json.dumps(self.to_json(), indent=2) + "\n")

    def evaluate(self):
        """One more evaluation of the fit's program at the fitted point: ``(residuals (N,)
        mm, Jacobian (N, P) in optimiser units, per-group residual blocks (C, n) mm,
        per-group solver results)``."""
        return self._evaluate(self._model, self._u)

    def predicted(self):
        """Per group: (model lift (C, n) m, measured (C, n) m, mask, recording index, dt)."""
        lifts = self.evaluate()[2]
        out = []
        for g, r in zip(self._model.groups, lifts):
            model_lift = np.asarray(r) * MM + np.asarray(g.meas)
            out.append((model_lift, np.asarray(g.meas), np.asarray(g.mask), np.asarray(g.rec),
                        g.dt))
        return out
