"""``epvajax matrix``: the 18 operating points of Tables 2.1-2.2 beside the thesis."""

from __future__ import annotations

from epvajax import EpvaError, check_trace, level_one, save_figure, simulate_matrix, thesis_matrix

from ._common import add_param_args, add_quiet_arg, busy, print_json, resolve_params, use_agg


def add_parser(sub):
    p = sub.add_parser("matrix", help="the chapter-2 operating matrix beside the thesis",
                       description="Simulate the 18 points of Tables 2.1-2.2 in one vmapped "
                       "call and print them beside the responses the thesis reports.")
    add_param_args(p)
    p.add_argument("--json", action="store_true", help="print a JSON list of objects")
    p.add_argument("--plot", metavar="FILE.png", help="the analogue of Figs 2.12-2.20")
    p.add_argument("--devices", type=int, default=1,
                   help="shard the points over N devices (default 1)")
    add_quiet_arg(p)
    p.set_defaults(func=run)


def matrix_rows(params, devices=1):
    """Simulate the thesis matrix (Tables 2.1-2.2) on ``devices`` devices; returns
    ``(ops, trace, rows)`` with the rows of :func:`epvajax.level_one.matrix_table`."""
    ops = thesis_matrix()
    trace = simulate_matrix(params, ops, n_devices=devices)
    check_trace(trace, label="the thesis matrix")
    return ops, trace, level_one.matrix_table(ops, trace)


def save_matrix_plot(ops, trace, path) -> None:
    """Draw the analogue of Figs 2.12-2.20 (the thesis's peak lifts dotted) and save it."""
    use_agg()
    thesis = {k: v[0] for k, v in level_one.CH2_REPORTED.items()}
    fig = level_one.plot_matrix(ops, trace, thesis=thesis)
    save_figure(fig, path)


def run(args):
    if args.devices < 1:
        raise EpvaError(f"--devices must be >= 1, got {args.devices}")
    params = resolve_params(args)
    with busy(args, "compiling and simulating the 18 points"):
        ops, trace, rows = matrix_rows(params, args.devices)
    if args.plot:
        save_matrix_plot(ops, trace, args.plot)
    if args.json:
        print_json(rows)
        return 0
    print(level_one.format_matrix_table(rows))
    return 0
