"""Run the whole suite as several pytest processes, a few at a time (``make test``).

Why several processes: one process for the whole suite compiles several hundred XLA
programs and once crashed inside XLA's compiler late in the run (a segfault the same tests
did not reproduce on their own). Why a few at a time: most of the suite's time is XLA
compilation and small kernels run on the calling thread, so two processes on two cores
take about half the wall time of one after the other.

Usage: ``python tests/run_groups.py [--jobs N] GROUP [GROUP ...]``; each group (one glob,
or several separated by spaces) is one pytest process (``-m "not check"``: the slow
tests included, the ``check`` tier of ``make checks`` left out),
started in the order given (put the longest first).
Each group's output is printed whole when it ends; the exit status is non-zero if any
group failed.
"""

from __future__ import annotations

import argparse
import glob
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor


def _run(pattern: str) -> tuple[str, int, str, float]:
    files = sorted({f for part in pattern.split() for f in glob.glob(part)})
    if not files:
        return pattern, 1, f"no test files match {pattern}\n", 0.0
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "not check", *files],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    return pattern, proc.returncode, proc.stdout, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("groups", nargs="+")
    args = parser.parse_args(argv)
    status = 0
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for pattern, rc, out, wall in pool.map(_run, args.groups):
            print(f"== pytest {pattern} (exit {rc}, {wall:.0f} s)", flush=True)
            print(out, end="", flush=True)
            status = status or rc
    return status


if __name__ == "__main__":
    sys.exit(main())
