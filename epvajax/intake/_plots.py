"""Figures of an intake-control run (the layout of the thesis's Figs 3.8-3.10, 5.9-5.19)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _arr(rows, key):
    """One per-cycle column of the result's rows as floats (None as NaN)."""
    return np.array([np.nan if r[key] is None else r[key] for r in rows], dtype=float)


def plot_run(result, fig: Figure | None = None) -> Figure:
    """Peak lift against the reference, C_f1 and C_f2, and the lag against its feedforwards,
    per cycle, with the switch to closed loop marked.

    **Arguments:** `result` the result dict of :func:`~epvajax.intake.intake_run` (its
    ``cycles`` rows in mm, N s/m and ms, ``switch_cycle`` and ``meta``); `fig` a figure to
    draw into (three rows of axes are added; default a new 8 x 8 in figure).

    **Returns:** the matplotlib :class:`~matplotlib.figure.Figure` (not saved: save it with
    :func:`epvajax.save_figure`).
    """
    # imported on first use: matplotlib would double the package's import time
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 8)) if fig is None else fig
    ax = fig.subplots(3, 1, sharex=True)
    rows = result["cycles"]
    k = np.array([r["cycle"] for r in rows])
    ax[0].plot(k, _arr(rows, "peak_lift_mm"), "o-", ms=3, color="0.5", label="peak lift")
    ax[0].step(k, _arr(rows, "reference_mm"), where="mid", color="k", label="reference")
    ax[0].set_ylabel("lift, mm")
    ax[1].plot(k, _arr(rows, "c_f1"), label="C_f1")
    ax[1].plot(k, _arr(rows, "c_f2"), label="C_f2")
    ax[1].set_ylabel("damping, N s/m")
    ax[2].plot(k, _arr(rows, "delta1_hat_ms"), ":", label="delta1 hat (applied)")
    ax[2].plot(k, _arr(rows, "delta1o_ms"), "-", label="delta1o (feedforward)")
    ax[2].plot(k, _arr(rows, "delta1o_at_measured_ms"), "--", label="delta1o at measured lift")
    ax[2].plot(k, _arr(rows, "delta2o_at_measured_ms"), "-.", label="delta2o at measured lift")
    ax[2].set_ylabel("ms")
    ax[2].set_xlabel("cycle")
    sw = result.get("switch_cycle")
    for a in ax:
        if sw:
            a.axvline(sw, color="r", lw=0.8)
        a.legend(fontsize=7, loc="best")
        a.grid(alpha=0.3)
    m = result["meta"]
    ax[0].set_title(f"{m['plant']} plant, {m['rpm']:g} rpm, "
                    f"{m['operating_point']['supply_psi']:g} psi; switch at cycle {sw}")
    fig.tight_layout()
    return fig
