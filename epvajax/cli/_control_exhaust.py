"""``epvajax control exhaust`` and ``epvajax control exhaust-lags`` (thesis Secs. 4.4, 4.5, 5.4).

``add_parsers(control_subparsers)`` is called by ``epvajax/cli/_control.py``.
"""

from __future__ import annotations

import json
import sys

from epvajax import EpvaError

from ._common import add_quiet_arg, busy


def _floats(text: str, what: str):
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise EpvaError(f"--{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise EpvaError(f"--{what}: expected at least one number")
    return vals


def add_parsers(control_subparsers) -> None:
    """Add the ``exhaust`` and ``exhaust-lags`` subcommands to ``epvajax control``."""
    p = control_subparsers.add_parser(
        "exhaust",
        help="closed-loop exhaust lift control: Kalman + ICP + PDC feedforward with a PI (ch. 4)",
        description="Model-based predictive exhaust-valve lift control (thesis Secs. 4.3-4.4, "
        "5.4) on the level-two or level-one exhaust plant with in-cylinder or chamber back "
        "pressure.",
    )
    p.add_argument("--rpm", type=float, default=600.0, help="engine speed, rpm (default 600)")
    p.add_argument("--supply-psi", type=float, default=120.0, help="air and oil supply, psi gauge")
    p.add_argument("--reference", default="11,6,8,11", help="reference lifts, mm (comma list)")
    p.add_argument("--cycles-per-step", type=int, default=20, help="cycles per reference value")
    p.add_argument("--plant", choices=("level_two", "level_one"), default="level_two",
                   help="plant: the level-two exhaust actuator (default) or the chapter-2 "
                   "level-one model with the back-pressure force")  # fmt: skip
    p.add_argument("--back-pressure", choices=("blowdown", "chamber"), default="blowdown",
                   help="in-cylinder blowdown with cycle-to-cycle variation, or the bench "
                   "chamber")
    p.add_argument("--feedforward", choices=("predictive", "table"), default="predictive",
                   help="predictive: PDC + ICP on the Kalman estimate, fired within the cycle "
                   "(default); table: the bench's real-time scheme, an offline lag table for "
                   "the PI-trimmed reference (Secs. 4.5, 5.4)")
    p.add_argument("--noise-mm", type=float, default=0.1,
                   help="sensor white-noise sigma at the 40 us sample period, mm "
                   "(default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (back pressure, noise)")
    p.add_argument("--gains", metavar="FILE",
                   help="a gains file (JSON, `epvajax tune`) for the exhaust valve: its "
                   "settings replace the hand settings (PI gains, estimator noise densities, "
                   "feedforward correction)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the full result as JSON")
    p.add_argument("--plot", metavar="FILE", help="write a plot (PNG/PDF) of lift and error")
    add_quiet_arg(p)
    p.set_defaults(func=_run_exhaust)

    q = control_subparsers.add_parser(
        "exhaust-lags",
        help="offline feedforward table: lag between the solenoids against lift (Sec. 4.5)",
    )
    q.add_argument("--lifts", default="6,8,10", help="target lifts, mm (comma list)")
    q.add_argument("--supply-psi", type=float, default=120.0, help="supply, psi gauge")
    q.add_argument("--back-psi", type=float, default=60.0, help="chamber pressure at opening, psi")
    q.add_argument("--json", action="store_true", help="print JSON")
    add_quiet_arg(q)
    q.set_defaults(func=_run_lags)


def _gains_settings(path):
    """The exhaust settings of a gains file: one-line error for a file of the other valve
    or a setting the exhaust loop does not have."""
    from epvajax.tune import exhaust_settings_with, read_gains

    valve, values, _ = read_gains(path)
    if valve != "exhaust":
        raise EpvaError(f"--gains {path}: gains for the {valve} valve, not the exhaust")
    return exhaust_settings_with(values, source=f"--gains {path}")


def _run_exhaust(args) -> int:
    from epvajax.exhaust import control_exhaust

    refs = _floats(args.reference, "reference")
    if args.cycles_per_step < 1:
        raise EpvaError(f"--cycles-per-step must be >= 1, got {args.cycles_per_step}")
    gains = getattr(args, "gains", None)
    settings = _gains_settings(gains) if gains else None
    with busy(args, f"{args.plant} plant, {len(refs) * args.cycles_per_step} cycles"):
        result, out = control_exhaust(
            rpm=args.rpm, supply_psi=args.supply_psi, reference_mm=refs,
            cycles_per_step=args.cycles_per_step, plant=args.plant,
            back_pressure=args.back_pressure, noise_mm=args.noise_mm, seed=args.seed,
            feedforward=args.feedforward, settings=settings,
        )  # fmt: skip
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        from epvajax import save_figure

        save_figure(_plot(result), args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"{'cycle':>5} {'ref mm':>7} {'peak mm':>8} {'err mm':>7} {'lag ms':>7} {'P psi':>6}")
    for c in result["cycles"]:
        print(f"{c['cycle']:5d} {c['reference_mm']:7.2f} {c['peak_lift_mm']:8.3f} "
              f"{c['error_mm']:7.3f} {c['lag_ms']:7.2f} {c['back_pressure_psi']:6.1f}")  # fmt: skip
    k, pr, sm = result["kalman"], result["prediction"], result["summary"]
    print(f"Kalman max |error|: {k['max_abs_error_mm']:.3f} mm, {k['max_abs_error_m_s']:.3f} m/s; "
          f"prediction: {pr['max_abs_error_mm']:.3f} mm, "
          f"{pr['max_abs_error_m_s']:.3f} m/s")
    print(f"steady-state max |error| {sm['steady_state_max_abs_error_mm']:.3f} mm, first cycle "
          f"at a new reference max {sm['first_cycle_max_abs_error_mm']:.3f} mm")  # fmt: skip
    return 0


def _run_lags(args) -> int:
    from epvajax.exhaust import exhaust_lags

    lifts = _floats(args.lifts, "lifts")
    with busy(args, f"solving the lags of {len(lifts)} lift(s)"):
        rows = exhaust_lags(lifts, supply_psi=args.supply_psi, back_psi=args.back_psi)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'lift mm':>8} {'lag ms':>7} {'open-loop lag ms':>17} {'peak mm':>8}")
    for r in rows:
        ol = "-" if r["open_loop_lag_ms"] is None else f"{r['open_loop_lag_ms']:.3f}"
        print(f"{r['lift_mm']:8.2f} {r['lag_ms']:7.3f} {ol:>17} {r['peak_lift_mm']:8.3f}")
    return 0


def _plot(result, fig=None):
    """Peak lift against the reference, the error and the back pressure per cycle of a
    :func:`epvajax.exhaust.control_exhaust` result, on three axes of ``fig`` (a new one by
    default). Returns the Figure."""
    import matplotlib.pyplot as plt

    cyc = [c["cycle"] for c in result["cycles"]]
    if fig is None:
        fig = plt.figure(figsize=(8, 8))
    ax = fig.subplots(3, 1, sharex=True)
    ax[0].step(cyc, [c["reference_mm"] for c in result["cycles"]], "k", where="mid",
               label="reference")
    ax[0].plot(cyc, [c["peak_lift_mm"] for c in result["cycles"]], "o-", color="0.5", ms=3,
               label="peak lift (true)")  # fmt: skip
    ax[0].set_ylabel("lift, mm")
    ax[0].legend()
    ax[1].plot(cyc, [c["error_mm"] for c in result["cycles"]], "o-", ms=3)
    ax[1].axhline(0.6, ls=":", c="k")
    ax[1].axhline(-0.6, ls=":", c="k")
    ax[1].set_ylabel("peak - ref, mm")
    ax[2].plot(cyc, [c["back_pressure_psi"] for c in result["cycles"]], ".-")
    ax[2].set_ylabel("back pressure, psi")
    ax[2].set_xlabel("cycle")
    fig.tight_layout()
    return fig
