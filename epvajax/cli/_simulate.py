"""``epvajax simulate``: one operating point of the level-one model."""

from __future__ import annotations

import numpy as np

from epvajax import EpvaError, OperatingPoint, check_trace, save_figure, simulate
from epvajax.bench import Recording, split_cycles, write_bench_csv
from epvajax.level_one import per_cycle_metrics, plot_trace, trace_metrics

from ._common import (
    add_param_args,
    add_quiet_arg,
    busy,
    finite_or_none,
    print_json,
    resolve_params,
    resolve_preset,
    use_agg,
)


def add_parser(sub):
    p = sub.add_parser("simulate", help="simulate one operating point (level-one model)",
                       description="Simulate the level-one model at one operating point.")
    p.add_argument("--supply-psi", type=float, required=True, help="air supply, psi gauge")
    p.add_argument("--period-ms", type=float, required=True, help="solenoid period, ms")
    p.add_argument("--duty", type=float, required=True, help="on-time fraction, (0, 1)")
    p.add_argument("--lag-ms", type=float, required=True, help="solenoid 1 -> 2 lag, ms")
    p.add_argument("--oil-psi", type=float, default=None, help="oil supply (default = air)")
    p.add_argument("--cycles", type=int, default=1, help="solenoid periods (default 1)")
    add_param_args(p)
    p.add_argument("--out", metavar="FILE.csv", help="write the trace as a bench CSV")
    p.add_argument("--plot", metavar="FILE.png", help="plot lift, pressure and commands")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    add_quiet_arg(p)
    p.set_defaults(func=run)


def metrics_dict(m, k=None):
    """The lift metrics ``m`` (:class:`epvajax.Metrics`; entry ``k`` of batched ones) as a
    JSON-ready dict in mm, ms, m/s and mg (``None`` where undefined)."""
    g = (lambda f: getattr(m, f)) if k is None else (lambda f: getattr(m, f)[k])
    return {
        "peak_lift_mm": finite_or_none(g("peak_lift"), 1e3),
        "rise_time_ms": finite_or_none(g("rise_time"), 1e3),
        "rise_time_10_90_ms": finite_or_none(g("rise_time_10_90"), 1e3),
        "opening_time_ms": finite_or_none(g("opening_time"), 1e3),
        "closing_time_ms": finite_or_none(g("closing_time"), 1e3),
        "open_duration_ms": finite_or_none(g("open_duration"), 1e3),
        "lift_integral_mm_ms": finite_or_none(g("lift_integral"), 1e6),
        "seating_velocity_m_s": finite_or_none(g("seating_velocity")),
        "air_mass_mg": finite_or_none(g("air_mass"), 1e6),
    }


def _summary(trace, op, args) -> dict:
    """The JSON result: operating point, cycles, preset and the first cycle's metrics (and
    every cycle's under ``per_cycle`` when there are several)."""
    out = {"operating_point": op.as_dict(), "cycles": args.cycles,
           "preset": resolve_preset(args)}
    if args.cycles > 1:  # top level: the first cycle; every cycle under "per_cycle"
        per = per_cycle_metrics(trace, op.period_ms * 1e-3)
        out.update(metrics_dict(per, 0))
        out["per_cycle"] = [dict(cycle=k + 1, **metrics_dict(per, k)) for k in range(args.cycles)]
    else:
        out.update(metrics_dict(trace_metrics(trace)))
    return out


def _write_trace_csv(path, trace, op, preset) -> None:
    """Write the trace as a bench CSV (marked synthetic)."""
    cmd1 = np.asarray(trace.sol1_cmd)
    rec = Recording(
        t=np.asarray(trace.t), lift=np.asarray(trace.lift), sol1_cmd=cmd1,
        sol2_cmd=np.asarray(trace.sol2_cmd), cycle=split_cycles(cmd1), op=op,
        sol1_current=np.asarray(trace.sol1_current),
        sol2_current=np.asarray(trace.sol2_current),
        chamber=np.asarray(trace.chamber_pressure),
    )
    write_bench_csv(path, rec, {"synthetic": True, "source": "epvajax simulate",
                                "preset": preset})


def _print(out, op) -> None:
    print(_label(op))
    for k, v in out.items():
        if k not in ("operating_point", "per_cycle"):
            print(f"  {k:24s} {v}")
    for row in out.get("per_cycle", []):
        print(f"  cycle {row['cycle']}: peak {row['peak_lift_mm']} mm, "
              f"rise {row['rise_time_ms']} ms")


def run(args):
    op = OperatingPoint(args.supply_psi, args.period_ms, args.duty, args.lag_ms, args.oil_psi)
    if args.cycles < 1:
        raise EpvaError(f"--cycles must be >= 1, got {args.cycles}")
    params = resolve_params(args)
    with busy(args, f"simulating {_label(op)}"):
        trace = check_trace(simulate(params, op, cycles=args.cycles), label=_label(op))
        out = _summary(trace, op, args)
    if args.out:
        _write_trace_csv(args.out, trace, op, out["preset"])
    if args.plot:
        use_agg()
        save_figure(plot_trace(trace, title=_label(op)), args.plot)
    if args.json:
        print_json(out)
    else:
        _print(out, op)
    return 0


def _label(op):
    """The operating point in words, for titles and messages."""
    return (f"{op.supply_psi:g} psi, {op.period_ms:g} ms period, {op.duty * 100:g} % duty, "
            f"lag {op.lag_ms:g} ms")
