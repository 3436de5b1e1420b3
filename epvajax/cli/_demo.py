"""``epvajax demo``: the main job on the data shipped in ``data/`` (the README's Quickstart).

It simulates the chapter-2 operating matrix beside the thesis (table, JSON and figure) and
fits the model's unknown parameters to the shipped recordings with uncertainty
(``epvajax fit``).
"""

from __future__ import annotations

import os

from epvajax import default_params, level_one

from . import _fit
from ._common import write_json_atomic
from ._matrix import matrix_rows, save_matrix_plot


def add_parser(sub):
    p = sub.add_parser("demo", help="run the main job on the shipped data (README Quickstart)")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args):
    os.makedirs(args.out, exist_ok=True)
    print("== chapter-2 operating matrix (level-one model, chapter2 preset)")
    ops, trace, rows = matrix_rows(default_params("chapter2"))
    print(level_one.format_matrix_table(rows))
    fig = os.path.join(args.out, "ch2_matrix.png")
    save_matrix_plot(ops, trace, fig)
    write_json_atomic(os.path.join(args.out, "ch2_matrix.json"), rows)
    print(f"wrote {fig} and {os.path.join(args.out, 'ch2_matrix.json')}")
    print("\n== fitting the shipped bench data (epvajax fit)")
    return _fit.demo(args.out, quiet=args.quiet)
