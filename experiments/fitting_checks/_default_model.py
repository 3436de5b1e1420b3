"""The default fit's model (both shipped recordings, 5 cycles each, default settings) and
its start point, as ``fitting.fit`` builds them (``fitting.build_problem``), for the
compile-time diagnostics."""

import dataclasses
import os

from epvajax import fitting, shipped_data
from epvajax.bench import read_bench_csv

#: The shipped recordings (data/README.md), as ``epvajax fit`` fits them with no file.
DATA_DIR = os.fspath(shipped_data())
DEFAULT_DATA = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


def read_shipped(files=DEFAULT_DATA):
    """The shipped recordings ``files`` (names in ``DATA_DIR``)."""
    return [read_bench_csv(os.path.join(DATA_DIR, f))[0] for f in files]


def default_model(files=DEFAULT_DATA, cycles=5, **kw):
    """``(model, u0)`` of the default fit (``files``: data file names; ``kw``: fields of
    ``fitting.FitModel`` to change)."""
    problem = fitting.build_problem(read_shipped(files), None,
                                    fitting.FitSettings(max_cycles=cycles))
    return dataclasses.replace(problem.model, **kw), problem.u0
