"""The overlay figure of a validation: measured and simulated lift of the validated cycles
of each recording, cycles side by side, with the residuals underneath."""

from __future__ import annotations

from epvajax.units import MM, MS


def _verdict(st) -> str:
    """The test's verdict in a few words."""
    if st.consistent is None:
        return "no noise estimate"
    word = "consistent" if st.consistent else "NOT consistent"
    return f"{word} with the noise estimate (p = {st.p_value:.2g})"


def _draw_recording(ax, axr, traces, sigma_mm):
    """One recording's cycles, concatenated along the time axis (each cycle's own time
    from its first sample), with dotted lines at the cycle boundaries."""
    start = 0.0
    for j, tr in enumerate(traces):
        t = (tr.t - tr.t[0]) / MS + start
        ax.plot(t, tr.measured / MM, ".", ms=1.5, color="C0", alpha=0.5,
                label="measured" if j == 0 else None)
        ax.plot(t, tr.simulated / MM, "-", lw=0.9, color="C1",
                label="simulated" if j == 0 else None)
        axr.plot(t, tr.residual_mm, lw=0.6, color="C2")
        if j:
            for a in (ax, axr):
                a.axvline(start, color="0.6", lw=0.6, ls=":")
        ax.text(start, 1.0, f" cycle {tr.cycle}", transform=ax.get_xaxis_transform(),
                va="top", fontsize=6.5, color="0.35")
        start = t[-1] + tr.dt / MS
    axr.axhline(0.0, color="k", lw=0.5)
    if sigma_mm is not None:
        for sgn in (-2.0, 2.0):
            axr.axhline(sgn * sigma_mm, color="0.5", lw=0.5, ls="--")


def validation_figure(report, fig=None, max_cycles_shown: int = 5):
    """Measured against simulated lift per recording (the first ``max_cycles_shown``
    validated cycles, side by side on one time axis), the residuals (simulated -
    measured) underneath with +-2 noise sigmas dashed, and per recording its RMSE and
    verdict in the title.

    **Arguments:** `report` a :class:`ValidationReport`; `fig` a matplotlib Figure to draw
    into (cleared first; default a new one, 11 x 3.6 inches per recording);
    `max_cycles_shown` cycles drawn per recording.

    **Returns:** the Figure (the caller saves it, e.g. with :func:`epvajax.save_figure`).
    """
    import matplotlib.pyplot as plt

    labels = list(report.recordings)
    n = len(labels)
    if fig is None:
        fig = plt.figure(figsize=(11, 3.6 * n))
    else:
        fig.clear()
    axes = fig.subplots(2 * n, 1, squeeze=False,
                        gridspec_kw=dict(height_ratios=[3, 1.3] * n))[:, 0]
    for k, label in enumerate(labels):
        ax, axr = axes[2 * k], axes[2 * k + 1]
        st = report.recordings[label]
        traces = [tr for tr in report.traces if tr.recording == label][:max_cycles_shown]
        _draw_recording(ax, axr, traces, report.noise_sigma_mm)
        op = report.operating_points[label]
        ax.set_title(f"{label}: {op['supply_psi']:g} psi, {op['period_ms']:g} ms - RMSE "
                     f"{st.rmse_mm * 1e3:.1f} um over {st.n_cycles} cycles, {_verdict(st)}",
                     fontsize=9)
        ax.set_ylabel("lift (mm)")
        ax.legend(fontsize=7, loc="upper right")
        axr.set_ylabel("sim - meas (mm)", fontsize=8)
        axr.set_xlabel("time, validated cycles side by side (ms)")
        ax.sharex(axr)
        ax.tick_params(labelbottom=False)
    fig.tight_layout()
    return fig
