"""Plots of a sweep: lift and timing maps over two swept inputs, or metrics by point.

The functions draw into a matplotlib Figure (a new one, or the caller's ``fig=``) and
return it; the caller saves it (:func:`epvajax.save_figure`) and picks the backend.
"""

from __future__ import annotations

import math

import numpy as np

from .._errors import EpvaError
from .._params import PARAM_INFO
from ._grid import OP_INPUTS
from ._result import STATUS_OK, SweepResult

_META_COLUMNS = {"point", "chunk", "variation", "status", "solver_result", "reason"}


def _panels(fig, n_panels: int, height: float):
    """A figure (``fig``, or a new one 4.2 in per column and ``height`` in per row) with
    up to three columns of panels; returns ``(fig, axes array)``."""
    ncol = min(3, n_panels)
    nrow = math.ceil(n_panels / ncol)
    if fig is None:
        # matplotlib is imported here, not with the module: it adds about a second to
        # ``import epvajax``, which every user of the package would pay.
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(4.2 * ncol, height * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False)
    for ax in list(axes.flat)[n_panels:]:
        ax.set_visible(False)
    return fig, axes


def _metric_columns(res: SweepResult) -> list[str]:
    """The model's metric columns of a sweep (not inputs, parameters or bookkeeping)."""
    return [c for c in res.columns if c not in _META_COLUMNS and c not in OP_INPUTS
            and c not in PARAM_INFO]


def _edges_of(v):
    """Cell edges of a heat map around the values ``v`` (indices for strings)."""
    v = np.asarray(v, dtype=float) if v.dtype != object else np.arange(len(v), dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _map_axes(res: SweepResult, x, y):
    """The columns on the map's x and y (defaults: x the last varying numeric axis, y the
    first); ``x`` is ``None`` when nothing varies."""
    varying = list(res.axes)
    numeric = [c for c in varying if c != "variation"]
    x = x or (numeric[-1] if numeric else (varying[0] if varying else None))
    y = y or (numeric[0] if len(numeric) > 1 else None)
    if x is None:
        return x, y
    for c in (x, y):
        if c is not None and c not in res.table:
            raise EpvaError(f"plot: no column {c!r}; axes: {', '.join(varying)}")
    return x, y


def _held_rows(res: SweepResult, x, y, at):
    """Rows on the product of axes with the other axes held at ``at`` (default their first
    value); returns the row mask and the ``name=value`` texts of the held axes."""
    t = res.table
    at = dict(at or {})
    sel = np.ones(res.n_points, bool) if res.on_grid is None else np.array(res.on_grid)
    held = []
    for c in res.axes:
        if c in (x, y):
            continue
        v = at.get(c, t[c][0])
        sel &= t[c] == v
        held.append(f"{c}={v if isinstance(v, str) else f'{float(v):g}'}")
    return sel, held


def _heat_map(fig, ax, res: SweepResult, col: str, x, y, sel):
    """One panel: ``col`` over ``x`` (and ``y``) on the rows ``sel``; not-ok rows blank."""
    t = res.table
    ok = t["status"] == STATUS_OK
    xs = np.unique(t[x][sel])
    ys = np.unique(t[y][sel]) if y else np.array([0.0])
    z = np.full((len(ys), len(xs)), np.nan)
    for i in np.nonzero(sel)[0]:
        xi = int(np.nonzero(xs == t[x][i])[0][0])
        yi = int(np.nonzero(ys == t[y][i])[0][0]) if y else 0
        z[yi, xi] = t[col][i] if ok[i] else np.nan
    im = ax.pcolormesh(_edges_of(xs), _edges_of(ys), z, shading="flat", cmap="viridis")
    fig.colorbar(im, ax=ax)
    ax.set_title(col)
    ax.set_xlabel(x)
    if xs.dtype == object:
        ax.set_xticks(np.arange(len(xs)), [str(v) for v in xs])
    if y:
        ax.set_ylabel(y)
        if ys.dtype == object:
            ax.set_yticks(np.arange(len(ys)), [str(v) for v in ys])
    else:
        ax.set_yticks([])


def plot_sweep(res: SweepResult, *, x=None, y=None, at=None, fig=None):
    """Lift and timing maps of a sweep, as heat maps over two swept inputs.

    **Arguments:**

    - `res`: the :class:`SweepResult`.
    - `x`, `y`: the grid axes on the plot's axes (default: x the last axis with more than
      one value, y the first); the other axes are held at `at` (mapping column -> value,
      in the column's unit), by default their first value, as the title says. Only the
      product of axes is mapped (explicit points are not on it); a sweep without varying
      axes is drawn as metrics by point.
    - `fig`: a matplotlib Figure to draw into (default a new one).

    Panels: the model's metric columns (lift map first, then the timing maps, Sec. 2.4);
    failed and invalid points are blank.

    **Returns:** the matplotlib Figure (save it with :func:`epvajax.save_figure`).
    """
    x, y = _map_axes(res, x, y)
    if x is None:
        return _plot_by_point(res, fig)
    sel, held = _held_rows(res, x, y, at)
    metric_cols = _metric_columns(res)
    fig, axes = _panels(fig, len(metric_cols), 3.4)
    for ax, col in zip(axes.flat, metric_cols):
        _heat_map(fig, ax, res, col, x, y, sel)
    title = "sweep: lift and timing maps (blank = failed or invalid)"
    if held:
        title += "\nat " + ", ".join(held)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _plot_by_point(res: SweepResult, fig=None):
    """A grid with no axis to map (explicit points only): each metric against the point."""
    t = res.table
    ok = t["status"] == STATUS_OK
    cols = _metric_columns(res)
    fig, axes = _panels(fig, len(cols), 3.0)
    for ax, col in zip(axes.flat, cols):
        ax.plot(t["point"][ok], t[col][ok], "o")
        ax.set_title(col)
        ax.set_xlabel("point")
    fig.suptitle("sweep: metrics by point (failed and invalid points left out)")
    fig.tight_layout()
    return fig
