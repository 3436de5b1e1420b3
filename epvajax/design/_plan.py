"""The bench experiment's design: candidates from a sweep grid, the D-optimal plan, its
expected standard errors beside the chapter-2 operating matrix's, and the plan's CSV."""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Mapping

import numpy as np

from epvajax import (
    EpvaError,
    OperatingPoint,
    Params,
    atomic_write_text,
    default_params,
    replace_params,
    stack_drives,
    thesis_matrix,
)
from epvajax.sweeps import Grid, expand, grid_from_dict, load_grid
from epvajax.units import MM

from ._exchange import d_efficiency_bound, d_optimal_counts, logdet
from ._information import DEFAULT_SIGMA, WARM_PERIODS, _check_free, candidate_information

#: Columns of the plan's CSV (operating point in the thesis's units, then the count).
PLAN_COLUMNS = ("point", "supply_psi", "oil_psi", "period_ms", "rpm", "duty", "lag_ms",
                "count")


@dataclasses.dataclass
class DesignResult:
    """A D-optimal plan and what it is expected to give.

    **Fields:**

    - `free`: the free parameters, in order; `sigma`: the noise assumed, m.
    - `candidates`: the grid's valid operating points (:class:`epvajax.OperatingPoint`);
      `point`: each one's row in the expanded grid.
    - `info`: information of one cycle at each candidate, (C, P, P), SI.
    - `counts`: cycles of the plan at each candidate (C,), summing to `budget`.
    - `stderr`: expected standard error of each free parameter for the plan (SI).
    - `matrix_points`, `matrix_counts`, `matrix_info`, `matrix_stderr`: the same budget
      spread evenly over the 18 points of the chapter-2 operating matrix
      (:func:`epvajax.thesis_matrix`), their one-cycle information and standard errors.
    - `log_det`, `matrix_log_det`: ``log det`` of each plan's information.
    - `efficiency_bound`: lower bound on the plan's D-efficiency among all weightings of
      the candidates (:func:`d_efficiency_bound`).
    """

    free: tuple[str, ...]
    sigma: float
    budget: int
    candidates: list
    point: np.ndarray
    info: np.ndarray
    counts: np.ndarray
    stderr: np.ndarray
    log_det: float
    efficiency_bound: float
    matrix_points: list
    matrix_counts: np.ndarray
    matrix_info: np.ndarray
    matrix_stderr: np.ndarray
    matrix_log_det: float

    @property
    def det_ratio(self) -> float:
        """det of the plan's covariance over the matrix plan's (Fisher, predicted)."""
        return float(np.exp(self.matrix_log_det - self.log_det))

    @property
    def volume_ratio(self) -> float:
        """Volume of the plan's confidence ellipsoid over the matrix plan's (the square root
        of :attr:`det_ratio`)."""
        return float(np.sqrt(self.det_ratio))

    def chosen(self) -> list[tuple[OperatingPoint, int]]:
        """``(operating point, count)`` of every candidate the plan uses, in grid order."""
        return [(op, int(n)) for op, n in zip(self.candidates, self.counts) if n > 0]

    def summary(self) -> dict:
        """The plan and its expected standard errors as plain data (JSON-ready)."""
        return {
            "free": list(self.free), "sigma_mm": self.sigma / MM, "budget": self.budget,
            "plan": [dict(op.as_dict(), count=n) for op, n in self.chosen()],
            "stderr": dict(zip(self.free, map(float, self.stderr))),
            "matrix_stderr": dict(zip(self.free, map(float, self.matrix_stderr))),
            "matrix_counts": [int(n) for n in self.matrix_counts],
            "log_det": self.log_det, "matrix_log_det": self.matrix_log_det,
            "det_ratio": self.det_ratio, "volume_ratio": self.volume_ratio,
            "efficiency_bound": self.efficiency_bound,
        }


def spread_counts(n_points: int, budget: int) -> np.ndarray:
    """``budget`` cycles spread evenly over ``n_points`` points: ``budget // n_points``
    each, the remainder one more at evenly spaced points."""
    base = np.full(n_points, budget // n_points, dtype=int)
    rem = budget - int(base.sum())
    if rem:
        pick = np.round(np.linspace(0, n_points - 1, rem)).astype(int)
        base[np.unique(pick)] += 1
    return base


def plan_stderr(info, counts) -> np.ndarray:
    """Expected standard errors ``sqrt(diag(M(n)^-1))`` of a plan (``inf`` if singular;
    NaN for an empty plan)."""
    info = np.asarray(info)
    if info.shape[0] == 0:
        return np.full(info.shape[1:2] if info.ndim == 3 else 0, np.nan)
    total = np.einsum("i,ijk->jk", np.asarray(counts, dtype=float), np.asarray(info))
    if not np.isfinite(logdet(total)):
        return np.full(total.shape[0], np.inf)
    return np.sqrt(np.diag(np.linalg.inv(total)))


def _as_grid(grid) -> Grid:
    if isinstance(grid, Grid):
        return grid
    if isinstance(grid, Mapping):
        return grid_from_dict(grid)
    if isinstance(grid, (str, os.PathLike)):
        return load_grid(grid)
    raise EpvaError(f"design: grid must be a Grid, a mapping or a TOML path, "
                    f"got {type(grid).__name__}")


def grid_candidates(grid, params: Params | None = None):
    """The candidate operating points of a grid and the parameters they are designed at.

    **Arguments:** `grid` a :class:`epvajax.sweeps.Grid`, parsed TOML tables or a TOML
    path; `params` the base (default: the grid's preset), the grid's ``[params]`` applied
    over it.

    **Returns:** ``(points (list of OperatingPoint), rows (grid row of each), params)``;
    the grid's invalid points are left out. **Raises:** :class:`epvajax.EpvaError` for a
    grid that varies parameters (axes or variations: a design chooses operating points of
    one actuator) or has no valid point.
    """
    g = _as_grid(grid)
    for name in g.axes:
        if name not in ("supply_psi", "oil_psi", "period_ms", "rpm", "duty", "lag_ms"):
            raise EpvaError(f"{g.source}: [axes].{name}: a design's candidates are operating "
                            "points; a parameter axis is not one")
    if len(g.variations) > 1 or any(v for _, v in g.variations):
        raise EpvaError(f"{g.source}: [[variations]]: a design's candidates are operating "
                        "points of one actuator; give the parameters in [params]")
    base = default_params(g.preset) if params is None else params
    base = replace_params(base, **g.params) if g.params else base
    table = expand(g, base)
    rows = np.flatnonzero(table.valid)
    if rows.size == 0:
        raise EpvaError(f"{g.source}: no valid operating point to choose from")
    ins = table.inputs
    pts = [OperatingPoint(float(ins["supply_psi"][i]), float(ins["period_ms"][i]),
                          float(ins["duty"][i]), float(ins["lag_ms"][i]),
                          float(ins["oil_psi"][i])) for i in rows]
    return pts, rows, base


def _key(op: OperatingPoint):
    return tuple(round(v, 9) for v in (op.supply_psi, op.oil_psi_effective, op.period_ms,
                                       op.duty, op.lag_ms))


def design_plan(grid, free, budget: int, *, params: Params | None = None,
                sigma: float = DEFAULT_SIGMA, nuisance=("offset",),
                cycle_nuisance=("shift", "lag"), warm_periods: int = WARM_PERIODS,
                rtol: float | None = None, matrix: bool = True) -> DesignResult:
    """Choose ``budget`` recorded cycles on a sweep grid's operating points that maximise
    the information about the free parameters (D-optimal: ``log det`` of the Fisher
    information ``J^T J / sigma^2`` of the fit's model, nuisances profiled out).

    **Arguments:**

    - `grid`: the candidates, a sweep grid (:class:`epvajax.sweeps.Grid`, tables or a
      TOML path; docs/SWEEP.md), its preset and ``[params]`` the parameters the
      sensitivities are taken at (unless `params` is given); its ``dt_us`` the sample
      period of the recordings.
    - `free`: the parameters the fit will free (names of :data:`epvajax.PARAM_NAMES`).
    - `budget`: the number of recorded cycles K (>= the number of free parameters); a
      point may be chosen more than once.
    - `sigma`: the lift sensor noise, m (default 15 um, the shipped recordings').
    - `nuisance`, `cycle_nuisance`, `warm_periods`, `rtol`: as the fit
      (:func:`candidate_information`).
    - `matrix`: also compute the chapter-2 matrix plan beside it (18 more lanes); without
      it the ``matrix_*`` fields are empty and the ratios NaN.

    **Returns:** a :class:`DesignResult`, with the same budget spread over the chapter-2
    operating matrix beside it. The candidates and the 18 matrix points are the lanes of
    one batched solve.

    **Raises:** :class:`epvajax.EpvaError` for an unknown free parameter, a budget below
    the number of free parameters, a grid that varies parameters or has no valid point.
    """
    free = _check_free(free)
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) \
            or budget < max(1, len(free)):
        raise EpvaError(f"design: the budget must be a whole number of cycles >= "
                        f"{len(free)} (the number of free parameters: {', '.join(free)}), "
                        f"got {budget!r}")
    g = _as_grid(grid)
    pts, rows, base = grid_candidates(g, params)
    matrix = thesis_matrix() if matrix else []
    keys = {_key(p): i for i, p in enumerate(pts)}
    extra = [m for m in matrix if _key(m) not in keys]
    for j, m in enumerate(extra):
        keys[_key(m)] = len(pts) + j
    info_all = candidate_information(
        base, stack_drives(pts + extra), free, sigma=sigma, dt=g.dt, nuisance=nuisance,
        cycle_nuisance=cycle_nuisance, warm_periods=warm_periods, rtol=rtol)
    info = info_all[: len(pts)]
    m_info = info_all[[keys[_key(m)] for m in matrix]]
    counts = d_optimal_counts(info, int(budget))
    m_counts = spread_counts(len(matrix), int(budget)) if matrix else np.zeros(0, int)
    total = np.einsum("i,ijk->jk", counts.astype(float), info)
    m_total = np.einsum("i,ijk->jk", m_counts.astype(float), m_info)
    return DesignResult(
        free=free, sigma=float(sigma), budget=int(budget), candidates=pts, point=rows,
        info=info, counts=counts, stderr=plan_stderr(info, counts), log_det=logdet(total),
        efficiency_bound=d_efficiency_bound(info, counts), matrix_points=matrix,
        matrix_counts=m_counts, matrix_info=m_info, matrix_stderr=plan_stderr(m_info, m_counts),
        matrix_log_det=logdet(m_total) if matrix else float("nan"),
    )


def plan_csv(points, counts, rows=None) -> str:
    """The plan as CSV text: one row per point with a nonzero count, columns
    :data:`PLAN_COLUMNS` (``point``: the row in the expanded grid, else the index)."""
    buf = io.StringIO()
    buf.write(",".join(PLAN_COLUMNS) + "\n")
    rows = range(len(points)) if rows is None else rows
    for op, n, r in zip(points, counts, rows):
        if int(n) <= 0:
            continue
        d = op.as_dict()
        rpm = 120.0 / (op.period_ms * 1e-3)
        vals = [str(int(r)), *(f"{d[k]:.10g}" for k in ("supply_psi", "oil_psi", "period_ms")),
                f"{rpm:.10g}", f"{d['duty']:.10g}", f"{d['lag_ms']:.10g}", str(int(n))]
        buf.write(",".join(vals) + "\n")
    return buf.getvalue()


def write_plan(path, result: DesignResult) -> str:
    """Write a :class:`DesignResult`'s plan as CSV (:func:`plan_csv`) atomically to ``path``;
    returns the path."""
    atomic_write_text(os.fspath(path), plan_csv(result.candidates, result.counts, result.point))
    return os.fspath(path)


def read_plan(path) -> list[tuple[OperatingPoint, int]]:
    """The ``(operating point, count)`` rows of a plan CSV written by :func:`write_plan`.
    **Raises:** :class:`epvajax.EpvaError` naming the file and row for a malformed one."""
    path = os.fspath(path)
    with open(path, encoding="utf-8") as f:
        lines = [ln.strip() for ln in f if ln.strip()]
    if not lines or tuple(lines[0].split(",")) != PLAN_COLUMNS:
        raise EpvaError(f"{path}: not a design plan (header must be {','.join(PLAN_COLUMNS)})")
    out = []
    for k, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        try:
            v = dict(zip(PLAN_COLUMNS, parts, strict=True))
            op = OperatingPoint(float(v["supply_psi"]), float(v["period_ms"]),
                                float(v["duty"]), float(v["lag_ms"]), float(v["oil_psi"]))
            n = int(v["count"])
        except ValueError as e:
            raise EpvaError(f"{path}: row {k}: {str(e).splitlines()[0]}") from None
        if n < 1:
            raise EpvaError(f"{path}: row {k}: count must be >= 1, got {n}")
        out.append((op, n))
    return out
