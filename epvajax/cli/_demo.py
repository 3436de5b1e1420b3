"""``epvajax demo``: the main job on the data shipped in ``data/`` (the README's Quickstart).

It simulates the chapter-2 operating matrix beside the thesis (table, JSON and figure) and,
where the fitting subcommand and the shipped bench data are present, fits the model's
unknown parameters to the shipped recordings with uncertainty (``epvajax fit``).
"""

from __future__ import annotations

import os


def add_parser(sub):
    p = sub.add_parser("demo", help="run the main job on the shipped data (README Quickstart)")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args):
    import epvajax as e

    from ._common import write_json_atomic
    from ._matrix import matrix_rows, print_table

    os.makedirs(args.out, exist_ok=True)
    print("== chapter-2 operating matrix (level-one model, chapter2 preset)")
    ops, trace, rows = matrix_rows(e.default_params("chapter2"))
    print_table(rows)
    from epvajax.level_one import CH2_REPORTED, plot_matrix

    fig = os.path.join(args.out, "ch2_matrix.png")
    plot_matrix(ops, trace, fig, {k: v[0] for k, v in CH2_REPORTED.items()})
    write_json_atomic(os.path.join(args.out, "ch2_matrix.json"), rows)
    print(f"wrote {fig} and {os.path.join(args.out, 'ch2_matrix.json')}")
    import importlib.util

    if importlib.util.find_spec("epvajax.cli._fit") is None:
        return 0
    from . import _fit

    if hasattr(_fit, "demo"):
        print("\n== fitting the shipped bench data (epvajax fit)")
        return _fit.demo(args.out, quiet=args.quiet)
    return 0
