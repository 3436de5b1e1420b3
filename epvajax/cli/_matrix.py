"""``epvajax matrix``: the 18 operating points of Tables 2.1-2.2 beside the thesis."""

from __future__ import annotations

from ._common import add_param_args, check_output_path, finite_or_none, print_json, resolve_params


def add_parser(sub):
    p = sub.add_parser("matrix", help="the chapter-2 operating matrix beside the thesis",
                       description="Simulate the 18 points of Tables 2.1-2.2 in one vmapped "
                       "call and print them beside the responses the thesis reports.")
    add_param_args(p)
    p.add_argument("--json", action="store_true", help="print a JSON list of objects")
    p.add_argument("--plot", metavar="FILE.png", help="the analogue of Figs 2.12-2.20")
    p.add_argument("--devices", type=int, default=1,
                   help="shard the points over N devices (default 1)")
    p.set_defaults(func=run)


def matrix_rows(params, devices=1):
    """Simulate the thesis matrix; return (ops, trace, rows)."""
    import epvajax as e
    from epvajax.level_one import CH2_REPORTED, trace_metrics

    ops = e.thesis_matrix()
    trace = e.simulate_matrix(params, ops, n_devices=devices)
    e.check_trace(trace, label="the thesis matrix")
    m = trace_metrics(trace)
    rows = []
    for k, op in enumerate(ops):
        rep = CH2_REPORTED.get((op.supply_psi, op.period_ms, op.duty, op.lag_ms), (None, None))
        rows.append(dict(
            supply_psi=op.supply_psi, period_ms=op.period_ms, duty=op.duty, lag_ms=op.lag_ms,
            peak_lift_mm=finite_or_none(m.peak_lift[k], 1e3, 4),
            rise_time_ms=finite_or_none(m.rise_time[k], 1e3, 4),
            opening_time_ms=finite_or_none(m.opening_time[k], 1e3, 4),
            closing_time_ms=finite_or_none(m.closing_time[k], 1e3, 4),
            seating_velocity_m_s=finite_or_none(m.seating_velocity[k], 1.0, 4),
            thesis_peak_lift_mm=rep[0], thesis_rise_time_ms=rep[1],
        ))
    return ops, trace, rows


def run(args):
    import epvajax as e

    if args.devices < 1:
        raise e.EpvaError(f"--devices must be >= 1, got {args.devices}")
    if args.plot:
        check_output_path(args.plot, "--plot")
    params = resolve_params(args)
    ops, trace, rows = matrix_rows(params, args.devices)
    if args.plot:
        from epvajax.level_one import CH2_REPORTED, plot_matrix

        plot_matrix(ops, trace, args.plot, {k: v[0] for k, v in CH2_REPORTED.items()})
    if args.json:
        print_json(rows)
        return 0
    print_table(rows)
    return 0


def print_table(rows):
    hdr = (f"{'psi':>4} {'period':>6} {'duty':>5} {'lag':>4} | {'peak mm':>8} {'thesis':>6} |"
           f" {'rise ms':>7} {'thesis':>6} | {'open ms':>7} {'close ms':>8} {'seat m/s':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        f = lambda v, w, d=2: (f"{v:{w}.{d}f}" if v is not None else " " * (w - 1) + "-")  # noqa: E731
        print(f"{r['supply_psi']:4.0f} {r['period_ms']:6.0f} {r['duty']:5.2f} {r['lag_ms']:4.1f} |"
              f" {f(r['peak_lift_mm'], 8)} {f(r['thesis_peak_lift_mm'], 6, 1)} |"
              f" {f(r['rise_time_ms'], 7)} {f(r['thesis_rise_time_ms'], 6, 1)} |"
              f" {f(r['opening_time_ms'], 7)} {f(r['closing_time_ms'], 8)}"
              f" {f(r['seating_velocity_m_s'], 8)}")
    print("thesis: Sec. 2.4.2 (40 psi rise times: 4-6 ms for all six figures)")
