"""Figures of lift traces (matplotlib): each function draws into a figure and returns it.

The caller saves it (``epvajax.save_figure``) and picks the backend; matplotlib is
imported only when a figure is drawn.
"""

from __future__ import annotations

import numpy as np

from ..units import P_ATM, PSI


def _new_figure(figsize):
    """A new figure with the constrained layout."""
    import matplotlib.pyplot as plt

    return plt.figure(figsize=figsize, layout="constrained")


def plot_trace(trace, title: str = "", *, fig=None):
    """Lift, chamber and outlet pressure, and the solenoid commands of one trace.

    **Arguments:**

    - `trace`: a :class:`Trace` of one point (fields of shape (samples,); ``t`` s,
      ``lift`` m, pressures Pa absolute, commands 0/1).
    - `title`: the title of the lift panel.
    - `fig`: the figure to draw into (default a new 8 x 7 in one); three stacked axes
      are added to it.

    **Returns:** the matplotlib Figure (lift in mm, pressures in psig, time in ms).
    """
    fig = _new_figure((8, 7)) if fig is None else fig
    ax = fig.subplots(3, 1, sharex=True, height_ratios=[3, 2, 1])
    t = np.asarray(trace.t) * 1e3
    ax[0].plot(t, np.asarray(trace.lift) * 1e3, "k")
    ax[0].set_ylabel("lift (mm)")
    ax[0].set_title(title)
    ax[1].plot(t, (np.asarray(trace.chamber_pressure) - P_ATM) / PSI, label="chamber")
    ax[1].plot(t, (np.asarray(trace.outlet_pressure) - P_ATM) / PSI, label="outlet volume")
    ax[1].set_ylabel("pressure (psig)")
    ax[1].legend(fontsize=8)
    ax[2].step(t, np.asarray(trace.sol1_cmd), where="post", label="solenoid 1")
    ax[2].step(t, np.asarray(trace.sol2_cmd) * 0.9, where="post", label="solenoid 2 (x0.9)")
    ax[2].set_ylabel("command")
    ax[2].set_xlabel("time (ms)")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    return fig


def _groups(ops):
    """The indices of ``ops`` grouped by (supply, period, duty), in order of appearance."""
    groups = []
    for k, op in enumerate(ops):
        key = (op.supply_psi, op.period_ms, op.duty)
        if key not in [g[0] for g in groups]:
            groups.append((key, []))
        next(g for g in groups if g[0] == key)[1].append(k)
    return groups


_LAG_COLORS = {3.0: "tab:blue", 5.0: "tab:red"}


def _matrix_panel(top, bot, ops, trace, key, idx, thesis):
    """One (supply, period, duty) panel: lift on ``top``; chamber pressure and the
    commands (solenoid 2 per point, solenoid 1 of the first point, offset) on ``bot``."""
    for k in idx:
        op = ops[k]
        t = np.asarray(trace.t[k]) * 1e3
        sel = np.isfinite(np.asarray(trace.lift[k]))
        col = _LAG_COLORS.get(op.lag_ms, None)
        top.plot(t[sel], np.asarray(trace.lift[k])[sel] * 1e3, color=col,
                 label=f"lag {op.lag_ms:g} ms")
        if thesis and (*key, op.lag_ms) in thesis:
            top.axhline(thesis[(*key, op.lag_ms)], color=col, ls=":", lw=1)
        bot.plot(t[sel], (np.asarray(trace.chamber_pressure[k])[sel] - P_ATM) / PSI, color=col)
        bot.step(t[sel], np.asarray(trace.sol2_cmd[k])[sel] * 5 - 8, color=col, lw=0.8,
                 where="post")
    k0 = idx[0]
    t = np.asarray(trace.t[k0]) * 1e3
    sel = np.isfinite(np.asarray(trace.lift[k0]))
    bot.step(t[sel], np.asarray(trace.sol1_cmd[k0])[sel] * 5 - 15, color="k", lw=0.8,
             where="post")
    top.set_title(f"{key[0]:g} psi, {key[1]:g} ms, {key[2] * 100:g} % duty", fontsize=10)
    top.set_ylabel("lift (mm)")
    bot.set_ylabel("chamber (psig)\n/ commands")
    bot.set_xlabel("time (ms)")
    top.legend(fontsize=8)
    for a in (top, bot):
        a.grid(alpha=0.3)


def plot_matrix(ops, trace, thesis=None, *, fig=None):
    """The analogue of Figs 2.12-2.20: per (supply, period, duty) panel, 3 ms beside 5 ms.

    **Arguments:**

    - `ops`: the operating points (:class:`epvajax.OperatingPoint`), in the order of the
      trace's points axis.
    - `trace`: their batched :class:`Trace` (e.g. from :func:`simulate_matrix`).
    - `thesis`: optional map (supply psi, period ms, duty, lag ms) -> reported peak lift
      (mm), drawn as a dotted line.
    - `fig`: the figure to draw into (default a new one sized to the panels); a grid of
      axes, two rows per row of panels and three panels a row, is added to it.

    **Returns:** the matplotlib Figure. Top of each panel: lift (mm); below: chamber
    pressure (psig) and the solenoid commands.
    """
    groups = _groups(ops)
    ncol = 3
    nrow = int(np.ceil(len(groups) / ncol))
    fig = _new_figure((5 * ncol, 4.6 * nrow)) if fig is None else fig
    axes = fig.subplots(2 * nrow, ncol, height_ratios=[2, 1] * nrow, squeeze=False)
    for g, (key, idx) in enumerate(groups):
        r, c = 2 * (g // ncol), g % ncol
        _matrix_panel(axes[r][c], axes[r + 1][c], ops, trace, key, idx, thesis)
    for g in range(len(groups), nrow * ncol):
        r, c = 2 * (g // ncol), g % ncol
        axes[r][c].axis("off")
        axes[r + 1][c].axis("off")
    fig.suptitle("Level-one model, thesis operating matrix (dotted: peak lift the thesis reports)")
    return fig
