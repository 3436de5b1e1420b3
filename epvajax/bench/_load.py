"""One entry point for bench recordings of every supported format.

:func:`read_recording` picks the reader from the file's name and, where that does not
decide, its first bytes: ``.csv``/``.csv.gz`` (the bench CSV format of
:func:`epvajax.bench.read_bench_csv`), ``.mat`` (dSPACE ControlDesk, MATLAB v5/v7 or v7.3),
``.mf4``/``.mdf`` (ASAM MDF). A channel map (``channels``) says which of the file's
channels is which recording field, in which unit; without one, the channels must be named
as the bench CSV's columns. docs/FORMATS.md has the formats and the map.
"""

from __future__ import annotations

import os

from .._errors import EpvaError
from ._arrays import Recording
from ._channels import ChannelMap, assemble, read_channel_map
from ._csv import read_csv_table
from ._mat import HDF5_SIGNATURE, read_mat_table
from ._mdf import MDF_SIGNATURE, read_mdf_table

#: File name endings of each format.
SUFFIXES = {"csv": (".csv", ".csv.gz"), "mat": (".mat",), "mdf": (".mf4", ".mdf")}


def _head(path: str) -> bytes:
    if not os.path.exists(path):
        raise EpvaError(f"{path}: no such file")
    if os.path.isdir(path):
        raise EpvaError(f"{path}: is a directory, not a recording file")
    try:
        with open(path, "rb") as f:
            return f.read(520)
    except OSError as e:
        raise EpvaError(f"{path}: cannot read the file ({e.strerror})") from None


def file_format(path: str, head: bytes) -> str:
    """``"csv"``, ``"mat"`` or ``"mdf"``: by the name's ending, else by the first bytes
    (MDF's identification block, MATLAB's header, HDF5's signature), else CSV."""
    low = path.lower()
    for fmt, endings in SUFFIXES.items():
        if low.endswith(endings):
            return fmt
    if head[:8] == MDF_SIGNATURE:
        return "mdf"
    if head[:6] == b"MATLAB" or HDF5_SIGNATURE in (head[:8], head[512:520]):
        return "mat"
    return "csv"


def read_recording(path, channels=None) -> tuple[Recording, dict]:
    """Read a bench recording of any supported format and its metadata.

    **Arguments:**

    - `path`: the file: ``.csv``/``.csv.gz``, ``.mat`` (v5/v7 or v7.3, as dSPACE ControlDesk
      exports it), ``.mf4``/``.mdf``; another name is read by its first bytes. A JSON sidecar
      (same name, ``.json``) adds metadata.
    - `channels`: a channel map (the path of its TOML file, or a :class:`ChannelMap` from
      :func:`read_channel_map`), or ``None`` for files whose channels are named as the bench
      CSV's columns. The file's channels that the map does not use are ignored, with one
      line on stderr naming them (a CSV without a map rejects them instead).

    **Returns:** ``(recording, metadata)`` as :func:`epvajax.bench.read_bench_csv`.

    Raises :class:`epvajax.EpvaError` with one line naming the file (or the map) and the
    channel on any bad input; the files are only read. A missing optional reader says which
    extra to install (``pip install 'epvajax[mat]'`` / ``'epvajax[mdf]'``).
    """
    path = os.fspath(path)
    chmap = channels
    if channels is not None and not isinstance(channels, ChannelMap):
        chmap = read_channel_map(channels)
    head = _head(path)
    fmt = file_format(path, head)
    if fmt == "csv":
        return assemble(read_csv_table(path, mapped=chmap is not None), chmap)
    if fmt == "mat":
        return assemble(read_mat_table(path, head), chmap)
    table, mdf = read_mdf_table(path, head)
    try:
        return assemble(table, chmap)
    finally:
        mdf.close()
