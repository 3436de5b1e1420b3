"""``epvajax demo``: the main job on the data shipped in ``data/`` (the README's Quickstart).

It simulates the chapter-2 operating matrix beside the thesis (table, JSON and figure) and
fits the model's unknown parameters to the shipped recordings with uncertainty
(``epvajax fit``).
"""

from __future__ import annotations

import os

from epvajax import default_params, level_one

from . import _fit
from ._common import add_quiet_arg, busy, write_json_atomic
from ._matrix import matrix_rows, save_matrix_plot

#: The files ``epvajax demo`` writes in its output folder.
OUTPUT_FILES = ("ch2_matrix.png", "ch2_matrix.json", "fit_result.json", "fit_report.png")


def add_parser(sub):
    p = sub.add_parser("demo", help="run the main job on the shipped data (README Quickstart)",
                       description="Simulate the chapter-2 operating matrix beside the thesis "
                       "and fit the model to the shipped bench recordings; writes "
                       f"{', '.join(OUTPUT_FILES)} in the output folder. Exits 3 if the fit "
                       "stops without converging.")
    p.add_argument("--out", default="out", metavar="DIR",
                   help="output folder, created if missing (its parent must exist; "
                   "default ./out)")
    add_quiet_arg(p)
    p.set_defaults(func=run, output_dirs={"out": OUTPUT_FILES})


def run(args):
    os.makedirs(args.out, exist_ok=True)
    print("== chapter-2 operating matrix (level-one model, chapter2 preset)")
    with busy(args, "compiling and simulating the 18 points"):
        ops, trace, rows = matrix_rows(default_params("chapter2"))
    print(level_one.format_matrix_table(rows))
    fig = os.path.join(args.out, "ch2_matrix.png")
    save_matrix_plot(ops, trace, fig)
    write_json_atomic(os.path.join(args.out, "ch2_matrix.json"), rows)
    print(f"wrote {fig} and {os.path.join(args.out, 'ch2_matrix.json')}")
    print("\n== fitting the shipped bench data (epvajax fit)")
    return _fit.demo(args.out, quiet=args.quiet)
