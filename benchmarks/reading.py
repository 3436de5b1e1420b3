"""Reading benchmark: ``epvajax.read_bench_csv`` against NumPy's own reader of the same file.

The shipped recordings (``data/*.csv.gz``: 2 x 310,000 rows of 8 columns) are what every
``epvajax fit``, ``validate`` and ``identify`` reads first. Our reader decompresses the file,
reads its metadata, checks every column by the format's rules (names, units, finite values,
increasing time, 0/1 commands, the cycle split) and builds the SI recording; the baseline is
the parse alone, ``numpy.loadtxt`` of the same decompressed text with the comment lines and
the header skipped (what a user without the format's checks would write). Both read from
memory-cached files in the same process, alternating, best of ``--repeats``; reported as
seconds per file pair and as the ratio ours / NumPy.

Run: ``.venv/bin/python benchmarks/reading.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import gzip
import io
import os
import platform
import time

import numpy as np

import epvajax as e
from epvajax.bench import read_bench_csv

FILES = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


def _numpy_parse(path):
    """The file's data rows as a float array, by ``numpy.loadtxt`` (no checks)."""
    with open(path, "rb") as f:
        text = gzip.decompress(f.read()).decode("utf-8-sig")
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.strip() and not line.startswith("#"))
    return np.loadtxt(io.StringIO("\n".join(lines[i + 1:])), delimiter=",", ndmin=2)


def _time(fn, paths):
    """Seconds to read every file of ``paths`` with ``fn``."""
    t0 = time.perf_counter()
    for p in paths:
        fn(p)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="runs of each reader (best kept)")
    args = ap.parse_args()
    paths = [os.path.join(os.fspath(e.shipped_data()), f) for f in FILES]
    print(f"# reading benchmark ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f})")
    rows = sum(read_bench_csv(p)[0].t.size for p in paths)  # warms the file cache
    ours, numpy_ = [], []
    for _ in range(args.repeats):  # alternating, so that load drift hits both
        ours.append(_time(read_bench_csv, paths))
        numpy_.append(_time(_numpy_parse, paths))
    t_ours, t_np = min(ours), min(numpy_)
    print(f"{len(paths)} files, {rows} rows: read_bench_csv {t_ours:.3f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in ours)}), numpy.loadtxt {t_np:.3f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in numpy_)}); ours / NumPy {t_ours / t_np:.2f}x")


if __name__ == "__main__":
    main()
