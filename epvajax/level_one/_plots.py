"""Figures of lift traces (matplotlib, non-interactive backend), written atomically."""

from __future__ import annotations

import numpy as np

from .._io import save_figure

from ..units import P_ATM, PSI


def _figure(*args, **kw):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kw)


def plot_trace(trace, path, title=""):
    """Lift, chamber pressure and the solenoid commands of one trace."""
    t = np.asarray(trace.t) * 1e3
    fig, ax = _figure(3, 1, figsize=(8, 7), sharex=True, height_ratios=[3, 2, 1],
                      layout="constrained")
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
    save_figure(fig, path)


def plot_matrix(ops, trace, path, thesis=None):
    """The analogue of Figs 2.12-2.20: per (supply, period, duty) panel, 3 ms beside 5 ms.

    Top of each panel: lift; below: chamber pressure (gauge psi) and solenoid commands.
    ``thesis`` maps (supply, period, duty, lag) -> reported peak lift (mm), drawn as a tick.
    """
    groups = []
    for k, op in enumerate(ops):
        key = (op.supply_psi, op.period_ms, op.duty)
        if key not in [g[0] for g in groups]:
            groups.append((key, []))
        next(g for g in groups if g[0] == key)[1].append(k)
    ncol = 3
    nrow = int(np.ceil(len(groups) / ncol))
    fig, axes = _figure(2 * nrow, ncol, figsize=(5 * ncol, 4.6 * nrow),
                        height_ratios=[2, 1] * nrow, squeeze=False, layout="constrained")
    colors = {3.0: "tab:blue", 5.0: "tab:red"}
    for g, (key, idx) in enumerate(groups):
        r, c = 2 * (g // ncol), g % ncol
        top, bot = axes[r][c], axes[r + 1][c]
        for k in idx:
            op = ops[k]
            t = np.asarray(trace.t[k]) * 1e3
            sel = np.isfinite(np.asarray(trace.lift[k]))
            col = colors.get(op.lag_ms, None)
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
    for g in range(len(groups), nrow * ncol):
        r, c = 2 * (g // ncol), g % ncol
        axes[r][c].axis("off")
        axes[r + 1][c].axis("off")
    fig.suptitle("Level-one model, thesis operating matrix (dotted: peak lift the thesis reports)")
    save_figure(fig, path)
