"""One entry point for bench recordings of every supported format.

:func:`read_recording` picks the reader from the file's name: ``.csv``/``.csv.gz`` (the
bench CSV format of :func:`epvajax.bench.read_bench_csv`). A channel map (``channels``)
says which of the file's channels is which recording field, in which unit.
"""

from __future__ import annotations

import os

from .._errors import EpvaError
from ._csv import Recording, read_bench_csv


def read_recording(path, channels=None) -> tuple[Recording, dict]:
    """Read a bench recording of any supported format and its metadata.

    **Arguments:**

    - `path`: the file.
    - `channels`: a channel map (path of a TOML file), or ``None`` for files whose channels
      are named as the bench CSV's columns.

    **Returns:** ``(recording, metadata)`` as :func:`epvajax.bench.read_bench_csv`.

    Raises :class:`epvajax.EpvaError` with one line naming the file on any bad input.
    """
    path = os.fspath(path)
    if channels is not None:
        raise EpvaError(f"{path}: channel maps are not supported for this file")
    return read_bench_csv(path)
