"""Figs 2.12-2.20 of the thesis, redrawn from the level-one model (chapter2 preset).

For each (supply, period, duty) of Tables 2.1-2.2: the lift with 3 ms beside 5 ms between
the solenoids, the chamber pressure and the solenoid commands; the peak lift the text of
Sec. 2.4.2 reports is drawn dotted. Prints the table beside the thesis values.

Run: ``.venv/bin/python experiments/ch2_operating_matrix.py [--out docs/ch2_matrix.png]``
"""

import argparse

import matplotlib

import epvajax as e
from epvajax.level_one import CH2_REPORTED, format_matrix_table, matrix_table, plot_matrix


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/ch2_matrix.png")
    ap.add_argument("--preset", default="chapter2")
    args = ap.parse_args()
    matplotlib.use("Agg")
    ops = e.thesis_matrix()
    trace = e.check_trace(e.simulate_matrix(e.default_params(args.preset), ops),
                          label="the thesis matrix")
    print(format_matrix_table(matrix_table(ops, trace)))
    fig = plot_matrix(ops, trace, thesis={k: v[0] for k, v in CH2_REPORTED.items()})
    e.save_figure(fig, args.out)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
