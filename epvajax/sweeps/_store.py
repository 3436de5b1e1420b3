"""The on-disk store of a sweep: chunk parts, the sweep record, resume, and the final CSV.

With an output path ``<out>``, every chunk is written atomically to
``<out>.parts/chunk_NNNNNN.csv`` as soon as it is solved, beside a record
``<out>.sweep.json`` holding the sweep's fingerprint (a hash of the grid's points, the base
parameters and the model) and chunk size. A sweep started again with the same fingerprint
skips the chunks already written; the final CSV is assembled atomically from the parts.
Several processes (``jax.distributed``) share the parts folder and meet at barriers.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import shutil
from collections.abc import Sequence

import numpy as np
from jax.experimental import multihost_utils

from .._errors import EpvaError
from .._io import atomic_write_text
from .._params import Params, params_to_dict
from ._grid import Grid, PointTable
from ._models import SweepModel
from ._result import STRING_COLUMNS


def fingerprint(grid: Grid, table: PointTable, base: Params, model: SweepModel) -> str:
    """SHA-256 (hex) of what a sweep's rows depend on: the model and its columns, cycles,
    dt, the base parameters, and every point's inputs, parameters and variation."""
    h = hashlib.sha256()
    meta = dict(
        model=model.name,
        columns=[c for _, c, _ in model.columns],
        cycles=grid.cycles,
        dt=grid.dt,
        base=params_to_dict(base),
    )
    h.update(json.dumps(meta, sort_keys=True).encode())
    for k in sorted(table.inputs):
        h.update(k.encode())
        h.update(np.ascontiguousarray(table.inputs[k]).tobytes())
    for k in sorted(table.param_columns):
        h.update(k.encode())
        h.update(np.ascontiguousarray(table.param_columns[k]).tobytes())
    h.update("\0".join(table.variation.tolist()).encode())
    return h.hexdigest()


def parts_dir(out: str) -> str:
    """The folder of a sweep's chunk parts."""
    return out + ".parts"


def meta_path(out: str) -> str:
    """The sweep record beside the CSV."""
    return out + ".sweep.json"


def chunk_path(out: str, c: int) -> str:
    """The part file of chunk ``c``."""
    return os.path.join(parts_dir(out), f"chunk_{c:06d}.csv")


# --------------------------------------------------------------------------- CSV


def _fmt(x) -> str:
    """A CSV cell: strings as they are, whole floats as integers, others by ``repr``."""
    if isinstance(x, str):
        return x
    f = float(x)
    if not math.isfinite(f):
        return repr(f)  # nan, inf, -inf: float() reads them back
    if f == int(f) and abs(f) < 1e15:
        return str(int(f))
    return repr(f)


def csv_text(columns: Sequence[str], table: dict, idx) -> str:
    """CSV text (header, then the rows ``idx`` of ``table``) of the given columns."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for i in idx:
        w.writerow([_fmt(table[c][i]) for c in columns])
    return buf.getvalue()


def read_csv(path: str) -> tuple[list[str], dict]:
    """A sweep CSV (or part) read back: ``(header, column -> array)``; the string columns
    as object arrays, the others as floats."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise EpvaError(f"{path}: empty part file")
    header, body = rows[0], rows[1:]
    table = {}
    for j, c in enumerate(header):
        vals = [r[j] for r in body]
        table[c] = np.array(vals, dtype=object) if c in STRING_COLUMNS else np.array(
            [float(v) for v in vals]
        )
    return header, table


def merge_part(result: dict, part: dict, columns, where: str) -> None:
    """Copy a part's rows (by its ``point`` column) into ``result``, in place."""
    idx = part["point"].astype(int)
    for c in columns:
        if c not in part:
            raise EpvaError(f"{where}: column {c!r} missing")
        if c in STRING_COLUMNS:
            result[c] = np.array(result[c], dtype=object)
            result[c][idx] = part[c]
        else:
            result[c] = np.array(result[c], dtype=float)
            result[c][idx] = part[c]


# --------------------------------------------------------------------------- record


def load_record(out: str, fp: str, restart: bool) -> dict | None:
    """The sweep record of ``out`` if it holds this sweep (fingerprint ``fp``), else None.

    Raises :class:`epvajax.EpvaError` if the record is unreadable or of another sweep, or
    if ``out`` exists without a record (unless `restart`, which ignores both).
    """
    meta_p = meta_path(out)
    if os.path.exists(meta_p) and not restart:
        try:
            with open(meta_p) as f:
                meta = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise EpvaError(f"{meta_p}: unreadable sweep record ({e}); pass restart") from None
        if meta.get("fingerprint") != fp:
            raise EpvaError(
                f"{out}: holds results of a different sweep (grid, parameters or model "
                "changed); choose another --out or restart (--restart)"
            )
        return meta
    if os.path.exists(out) and not restart:
        raise EpvaError(f"{out}: exists and is not a sweep record; remove it or --restart")
    return None


def load_finished(out: str, record: dict, columns: list, n: int) -> dict | None:
    """The rows of a finished sweep (``record`` complete and its CSV present), else None."""
    if not (record.get("complete") and os.path.exists(out)):
        return None
    header, done = read_csv(out)
    if header != columns or len(done["point"]) != n:
        raise EpvaError(f"{out}: does not match its sweep record; --restart")
    return done


def write_record(out: str, fp: str, chunk: int, n: int, n_chunks: int, model: str,
                 complete: bool) -> None:
    """Write the sweep record atomically (JSON)."""
    atomic_write_text(
        meta_path(out),
        json.dumps(dict(fingerprint=fp, chunk_size=chunk, points=n, chunks=n_chunks,
                        model=model, complete=complete), indent=1),
    )


def barrier(name: str) -> None:
    """Wait until every ``jax.distributed`` process reaches the barrier ``name``."""
    multihost_utils.sync_global_devices(name)


def prepare_parts(out: str, restart: bool, fresh: bool, n_chunks: int, n_proc: int,
                  pid: int) -> set[int]:
    """Set up the parts folder; returns the chunks already written there.

    Process 0 removes the CSV and record on `restart`, and the parts of a `fresh` sweep
    (parts without a record are stale), then creates the folder; the processes meet at
    barriers around it.
    """
    parts = parts_dir(out)
    if restart and pid == 0:
        for p in (out, meta_path(out)):
            if os.path.exists(p):
                os.unlink(p)
    if fresh and pid == 0 and os.path.isdir(parts):
        shutil.rmtree(parts)
    if n_proc > 1:
        barrier("epvajax-sweep-setup")
    if pid == 0:
        os.makedirs(parts, exist_ok=True)
    if n_proc > 1:
        barrier("epvajax-sweep-mkdir")
    done = set()
    if os.path.isdir(parts):
        for c in range(n_chunks):
            if os.path.exists(chunk_path(out, c)):
                done.add(c)
    return done


def assemble(out: str, result: dict, columns: list, *, n_chunks: int, done_chunks: set,
             n_proc: int, pid: int, record: dict) -> None:
    """Merge the parts this process did not solve into ``result`` and, on process 0, write
    the CSV and the complete record atomically and remove the parts folder.

    `record`: the arguments of :func:`write_record` but `out` and `complete`. Raises
    :class:`epvajax.EpvaError` on process 0 if some parts are not in the folder.
    """
    if n_proc > 1:
        barrier("epvajax-sweep-done")
    have = [c for c in range(n_chunks) if os.path.exists(chunk_path(out, c))]
    complete = len(have) == n_chunks
    if complete:
        for c in have:
            if c in done_chunks or c % n_proc != pid:
                _, part = read_csv(chunk_path(out, c))
                merge_part(result, part, columns, chunk_path(out, c))
    if n_proc > 1:
        barrier("epvajax-sweep-merged")
    if complete and pid == 0:
        atomic_write_text(out, csv_text(columns, result, range(record["n"])))
        write_record(out, complete=True, **record)
        shutil.rmtree(parts_dir(out), ignore_errors=True)
    elif not complete and pid == 0:
        missing = n_chunks - len(have)
        raise EpvaError(
            f"{out}: {missing} of {n_chunks} chunks are not in {parts_dir(out)} (written "
            "by other processes elsewhere?); gather the parts there and run again to assemble"
        )
