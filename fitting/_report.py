"""The report figure of a fit: measured against fitted lift per recording, residuals, and
the convergence history."""

from __future__ import annotations

import numpy as np

from epvajax.units import MM, MS


def report_figure(result, fig=None, max_cycles_shown: int = 3):
    """The report of a fit: per recording its measured and fitted lift (the first
    ``max_cycles_shown`` cycles) and the residuals, then the convergence history (loss
    ``0.5 sum r^2``, mm^2, per iteration) and a text summary of the estimates (with their
    profile-likelihood intervals where the fit has them, an end at a bound marked ``|``).

    **Arguments:** `result` a :class:`FitResult`; `fig` a matplotlib Figure to draw into
    (cleared first; default a new one, 11 x 2.6 (recordings + 1) inches);
    `max_cycles_shown` cycles drawn per recording.

    **Returns:** the Figure (the caller saves it, e.g. with :func:`epvajax.save_figure`).
    """
    import matplotlib.pyplot as plt

    sels = result.selections
    n_rec = len(sels)
    size = (11, 2.6 * (n_rec + 1))
    if fig is None:
        fig = plt.figure(figsize=size)
    else:
        fig.clear()
    axes = fig.subplots(n_rec + 1, 2, squeeze=False)
    per_rec = {k: [] for k in range(n_rec)}
    for model_lift, meas, mask, rec, dt in result.predicted():
        for c in range(model_lift.shape[0]):
            per_rec[int(rec[c])].append((model_lift[c], meas[c], mask[c], dt))
    for k, sel in enumerate(sels):
        ax, axr = axes[k, 0], axes[k, 1]
        op = sel.recording.op
        stats = result.residual_stats["per_recording"][sel.label]
        for j, (ml, me, mk, dt) in enumerate(per_rec[k][:max_cycles_shown]):
            t = np.arange(ml.size) * dt / MS
            ax.plot(t[mk], me[mk] / MM, ".", ms=1.5, color=f"C{j}", alpha=0.5,
                    label="measured" if j == 0 else None)
            ax.plot(t[mk], ml[mk] / MM, "-", lw=1.0, color=f"C{j}",
                    label="fitted model" if j == 0 else None)
            axr.plot(t[mk], (me[mk] - ml[mk]) / MM, lw=0.6, color=f"C{j}")
        ax.set_title(f"{sel.label}: {op.supply_psi:g} psi, {op.period_ms:g} ms, duty "
                     f"{op.duty:g}, lag {op.lag_ms:g} ms ({len(sel.cycles)} cycles fitted)",
                     fontsize=9)
        ax.set_ylabel("lift (mm)")
        ax.legend(fontsize=7, loc="upper right")
        axr.set_title(f"residual (RMSE {stats['rmse_mm'] * 1e3:.1f} um)", fontsize=9)
        axr.set_ylabel("measured - model (mm)")
        axr.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("time in cycle (ms)")
        axr.set_xlabel("time in cycle (ms)")
    axh = axes[n_rec, 0]
    it = [h["iteration"] for h in result.history]
    loss = [max(h["loss"], 1e-300) for h in result.history]
    axh.semilogy(it, loss, "o-", ms=3)
    axh.set_xlabel("iteration")
    axh.set_ylabel("loss (0.5 sum r^2, mm^2)")
    axh.set_title("convergence", fontsize=9)
    axt = axes[n_rec, 1]
    axt.axis("off")
    lines = [f"{'converged' if result.converged else 'NOT converged'} ({result.reason}), "
             f"{result.iterations} iterations"]
    for n, e, p in result.interval_rows()[: len(result.parameters)]:
        lines.append(f"{n} = {e.value:.5g} +- {e.stderr:.2g}  "
                     f"(95%: {e.ci95[0]:.5g} .. {e.ci95[1]:.5g})")
        if p is not None:  # the profile-likelihood interval, ends at a bound marked "|"
            marks = ["|" if b else "" for b in p.at_bound]
            lines.append(f"{'':{len(n) + 3}s}profile 95%: {marks[0]}{p.interval[0]:.5g} .. "
                         f"{p.interval[1]:.5g}{marks[1]}")
    lines.append(f"RMSE {result.rmse_mm * 1e3:.2f} um over "
                 f"{result.residual_stats['n_samples']} samples")
    for w in result.warnings[:3]:
        lines.append("warning: " + (w if len(w) < 90 else w[:87] + "..."))
    axt.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=7.5)
    fig.tight_layout()
    return fig
