"""Figs 2.12-2.20 of the thesis, redrawn from the level-one model (chapter2 preset).

For each (supply, period, duty) of Tables 2.1-2.2: the lift with 3 ms beside 5 ms between
the solenoids, the chamber pressure and the solenoid commands; the peak lift the text of
Sec. 2.4.2 reports is drawn dotted. Prints the table beside the thesis values.

Run: ``.venv/bin/python experiments/ch2_operating_matrix.py [--out docs/ch2_matrix.png]``
"""

import argparse

import epvajax as e
from epvajax.level_one._plots import plot_matrix
from epvajax.level_one._thesis import CH2_REPORTED
from epvajax.cli._matrix import matrix_rows, print_table


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/ch2_matrix.png")
    ap.add_argument("--preset", default="chapter2")
    args = ap.parse_args()
    ops, trace, rows = matrix_rows(e.default_params(args.preset))
    print_table(rows)
    plot_matrix(ops, trace, args.out, {k: v[0] for k, v in CH2_REPORTED.items()})
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
