"""The sweep driver: chunking, compilation, solves sharded over devices and hosts, progress.

:func:`sweep` expands a grid to one row per point, solves the points in jitted, vmapped
chunks of one fixed size (chosen for memory), optionally sharded over several devices
(:mod:`epvajax._sharding`) and split between processes (``jax.distributed``), and writes one
CSV row per point with its inputs, its metrics and its solver status.

Robustness:

- An input the model cannot take (lag longer than the on-time, ...) is reported in its row
  as ``status = invalid`` with the reason; a solve that fails (diffrax ``result`` nonzero,
  ``throw=False``) or gives a non-finite metric is ``status = failed`` with the reason; the
  other points are unaffected. A chunk whose whole solve raises is retried point by point.
- With an output path, every chunk is written atomically to ``<out>.parts/`` as soon as it
  is solved (:mod:`epvajax.sweeps._store`); an interrupted sweep started again with the
  same grid skips those chunks.
"""

from __future__ import annotations

import math
import os
import re
import time

import jax
import numpy as np

from .. import _sharding
from .._io import atomic_write_text
from .._params import Params, default_params
from .._progress import Progress
from ..units import MS
from . import _store
from ._grid import OP_INPUTS, Grid, PointTable, as_grid, drives_and_params, expand
from ._models import MODELS, SweepModel
from ._result import (
    STATUS_FAILED,
    STATUS_INVALID,
    STATUS_OK,
    STRING_COLUMNS,
    SweepResult,
    result_message,
)

#: Largest chunk chosen automatically. Larger chunks gained nothing on the 2-core CPU
#: (``benchmarks/sweep.py``) and make every member wait for the slowest in its chunk.
MAX_AUTO_CHUNK = 64

_BATCHED: dict = {}
#: Compiled chunk functions by (batched function, devices, chunk size): a second sweep of
#: the same model and shapes does not compile again.
_COMPILED: dict = {}


# --------------------------------------------------------------------------- chunking


def _default_memory_budget() -> int:
    """Bytes one chunk may use: an eighth of physical memory, at most 1 GiB."""
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        phys = 8 << 30
    return int(min(1 << 30, phys // 8))


def _balanced_chunk(n_points: int, cap: int, n_dev: int) -> int:
    """Fewest chunks of at most ``cap`` points, equal sizes, a multiple of ``n_dev``."""
    cap = max(n_dev, cap - cap % n_dev)
    n_chunks = math.ceil(n_points / cap)
    size = math.ceil(n_points / n_chunks)
    return math.ceil(size / n_dev) * n_dev


def _first_chunk(chunk_req: int | None, n: int, n_dev: int) -> int:
    """The requested chunk size rounded up to a multiple of ``n_dev``, else balanced chunks
    of at most :data:`MAX_AUTO_CHUNK` points."""
    if chunk_req is not None:
        return math.ceil(int(chunk_req) / n_dev) * n_dev
    return _balanced_chunk(max(1, n), MAX_AUTO_CHUNK, n_dev)


def _mine(n_chunks: int, n_proc: int, pid: int) -> list[int]:
    """The chunks process ``pid`` of ``n_proc`` solves: ``c % n_proc == pid``."""
    return [c for c in range(n_chunks) if c % n_proc == pid]


def _compiled_bytes(compiled) -> int | None:
    try:
        ma = compiled.memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


# --------------------------------------------------------------------------- compile


def _batched_cache(point_fn):
    """``jax.vmap(point_fn)``, one object per point function (so compilations are reused)."""
    f = _BATCHED.get(point_fn)
    if f is None:
        f = jax.vmap(lambda batch: point_fn(*batch))
        _BATCHED[point_fn] = f
    return f


def _batched_fn(model: SweepModel, grid: Grid, table: PointTable):
    """The chunk function of the sweep's valid points (``None`` if there are none), built
    for the longest period among them."""
    valid_idx = np.nonzero(table.valid)[0]
    if not valid_idx.size:
        return None
    max_period = float(np.max(table.inputs["period_ms"][valid_idx])) * MS
    if model.make_batch_fn is not None:
        return model.make_batch_fn(grid.cycles, grid.dt, max_period)
    return _batched_cache(model.make_point_fn(grid.cycles, grid.dt, max_period))


def _compile(batched, n_dev: int, example):
    """The compiled chunk function for ``example``'s shapes (cached); ``(compiled, seconds)``."""
    size = _sharding.batch_size(example)
    key = (batched, n_dev, size)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    c = _sharding.sharded(batched, n_dev).lower(example).compile()
    _COMPILED[key] = c
    return c, time.perf_counter() - t0


def _compile_chunks(batched, n_dev, table, base, chunk, auto: bool, memory_budget):
    """Compile the chunk function at ``chunk`` points; ``(compiled, chunk, seconds)``.

    With an `auto` chunk size, a chunk whose compiled memory (XLA's memory analysis)
    exceeds the budget (`memory_budget` bytes, default :func:`_default_memory_budget`) is
    shrunk in proportion and compiled again.
    """
    valid_idx = np.nonzero(table.valid)[0]
    fill = int(valid_idx[0]) if valid_idx.size else 0

    def compile_at(size):
        return _compile(batched, n_dev, drives_and_params(table, base, np.full(size, fill)))

    compiled, compile_s = compile_at(chunk)
    if not auto:
        return compiled, chunk, compile_s
    budget = _default_memory_budget() if memory_budget is None else int(memory_budget)
    used = _compiled_bytes(compiled)
    if used is not None and used > budget and chunk > n_dev:
        per_point = used / chunk
        new = max(n_dev, int(budget // per_point) // n_dev * n_dev)
        chunk = _balanced_chunk(table.n, new, n_dev)
        compiled, extra = compile_at(chunk)
        compile_s += extra
    return compiled, chunk, compile_s


# --------------------------------------------------------------------------- solve


_ERROR_LINE = re.compile(r"^\s*[A-Za-z_][\w.]*(?:Error|Exception): (.+)$")


def _error_line(e: BaseException) -> str:
    """The one line that says what went wrong, out of a runtime error's long message.

    A failed ``eqx.error_if`` inside jit reaches us as an XLA error whose text holds a
    traceback; the message the model gave is on its ``...Error: <message>`` line.
    """
    lines = [ln for ln in str(e).splitlines() if ln.strip()]
    found = ""
    for ln in lines:
        if ln.startswith("---"):
            break
        m = _ERROR_LINE.match(ln)
        if m:
            found = m.group(1).strip()
    return found or (lines[0].strip() if lines else type(e).__name__)


def _solve_points(batched, table, base, run_idx, reason: str) -> dict:
    """Solve the points ``run_idx`` one at a time; members that raise get ``__error__``
    (their message, else ``reason``) and ``result = -1``."""
    rows = []
    for i in run_idx:
        b = drives_and_params(table, base, np.array([i]))
        try:
            single, _ = _compile(batched, 1, b)
            rows.append({k: np.asarray(v) for k, v in single(b).items()})
        except Exception as e:  # noqa: BLE001
            rows.append({"__error__": _error_line(e) or reason})
    keys = next((list(r) for r in rows if "__error__" not in r), None)
    if keys is None:
        return {"__error__": np.array([r["__error__"] for r in rows], dtype=object)}
    outd = {k: np.full(len(rows), np.nan) for k in keys}
    outd["__error__"] = np.full(len(rows), "", dtype=object)
    for j, r in enumerate(rows):
        if "__error__" in r:
            outd["__error__"][j] = r["__error__"]
            outd["result"][j] = -1
        else:
            for k in keys:
                outd[k][j] = r[k][0]
    return outd


def _solve_chunk(compiled, batched, table, base, run_idx, n_dev):
    """The metrics (dict of arrays) of the points ``run_idx`` in one compiled call; if the
    call raises, point by point (:func:`_solve_points`) so that only the members that
    raise are marked."""
    batch = drives_and_params(table, base, run_idx)
    try:
        out = compiled(batch)
        return {k: np.asarray(v) for k, v in out.items()}
    except Exception as e:  # noqa: BLE001 - a raising member must not sink the chunk
        reason = _error_line(e)
    return _solve_points(batched, table, base, run_idx, reason)


def _fill_rows(result, model, table, idx, metrics):
    """Status, reason, solver result and metric columns (scaled to the CSV's units) of the
    rows ``idx``, in place; ``metrics`` is ``None`` for a chunk without valid points."""
    for j, i in enumerate(idx):
        if not table.valid[i]:
            result["status"][i] = STATUS_INVALID
            result["reason"][i] = table.reason[i]
            continue
        err = metrics.get("__error__")
        if err is not None and err[j]:
            result["status"][i] = STATUS_FAILED
            result["reason"][i] = f"error: {err[j]}"
            continue
        code = int(metrics["result"][j])
        result["solver_result"][i] = code
        for key, col, scale in model.columns:
            result[col][i] = float(metrics[key][j]) * scale
        bad = [k for k in model.finite if not np.isfinite(metrics[k][j])]
        if code != 0:
            result["status"][i] = STATUS_FAILED
            result["reason"][i] = result_message(code)
        elif bad:
            result["status"][i] = STATUS_FAILED
            result["reason"][i] = f"non-finite {', '.join(bad)}"
        else:
            result["status"][i] = STATUS_OK


class _Progress:
    """The sweep's progress line (:class:`epvajax._progress.Progress`): points done,
    points per second of solving, time left, the chunk."""

    def __init__(self, enabled, total_points):
        self.total = total_points
        self.line = Progress("sweep", "{desc}: {n}/{total} points ({percentage:.0f}%){postfix}",
                             total=max(1, total_points), enabled=enabled)

    def update(self, done, rate_points, rate_time, note=""):
        rate = rate_points / rate_time if rate_time > 0 else float("nan")
        left = (self.total - done) / rate if rate and rate > 0 else float("nan")
        eta = f"{left:.0f} s" if math.isfinite(left) else "?"
        self.line.update(done, f"{rate:.1f} points/s, {eta} left {note}".rstrip())

    def close(self):
        self.line.close()


# --------------------------------------------------------------------------- driver


def _columns(table: PointTable, model: SweepModel) -> list[str]:
    """The CSV columns: point, chunk, variation, inputs, parameters, metrics, status."""
    return (
        ["point", "chunk", "variation"]
        + list(OP_INPUTS)
        + list(table.param_columns)
        + [c for _, c, _ in model.columns]
        + ["status", "solver_result", "reason"]
    )


def _plot_layout(grid: Grid, n: int) -> tuple[tuple, np.ndarray]:
    """The axes that vary (plus ``"variation"`` if several) and, per row, whether it is on
    the product of axes (not an explicit point)."""
    n_product = grid.n_product
    on_grid = (np.arange(n) % (n_product + len(grid.points))) < n_product
    plot_axes = tuple(k for k, v in grid.axes.items() if len(v) > 1)
    if len(grid.variations) > 1:
        plot_axes += ("variation",)
    return plot_axes, on_grid


def _empty_result(table: PointTable, columns: list, chunk: int) -> dict:
    """The result table before solving: inputs and parameters set, metrics NaN."""
    n = table.n
    result = {c: np.full(n, np.nan) for c in columns if c not in STRING_COLUMNS}
    result["variation"] = table.variation
    result["status"] = np.full(n, "", dtype=object)
    result["reason"] = np.full(n, "", dtype=object)
    result["point"] = np.arange(n, dtype=float)
    result["chunk"] = (np.arange(n) // chunk).astype(float)
    for k, v in table.inputs.items():
        result[k] = v
    for k, v in table.param_columns.items():
        result[k] = v
    return result


def _run_idx(table: PointTable, idx: np.ndarray, chunk: int) -> np.ndarray:
    """The points a chunk's call solves: invalid members and the padding to ``chunk``
    points replaced by valid members of the chunk."""
    ok_mask = table.valid[idx]
    run_idx = np.where(ok_mask, idx, idx[ok_mask][0])
    return np.concatenate([run_idx, np.full(chunk - len(idx), run_idx[-1])])


def _solve_chunks(result, columns, *, model, table, base, compiled, batched, chunk, n_dev,
                  mine, done_chunks, out, progress) -> float:
    """Solve this process's chunks not yet done, fill their rows, write each part as it is
    solved; returns the solve time (s) of the chunks with valid points."""
    n = table.n
    n_chunks = math.ceil(n / chunk)
    prog = _Progress(progress, sum(min(chunk, n - c * chunk) for c in mine))
    solve_s, done_pts, solved_pts = 0.0, 0, 0
    for c in mine:
        lo, hi = c * chunk, min(n, (c + 1) * chunk)
        if c in done_chunks:
            done_pts += hi - lo
            continue
        idx = np.arange(lo, hi)
        t0 = time.perf_counter()
        if table.valid[idx].any():
            metrics = _solve_chunk(compiled, batched, table, base, _run_idx(table, idx, chunk),
                                   n_dev)
            metrics = {k: v[: len(idx)] for k, v in metrics.items()}
        else:
            metrics = None
        dt_chunk = time.perf_counter() - t0
        if metrics is not None:
            solve_s += dt_chunk
            solved_pts += len(idx)
        _fill_rows(result, model, table, idx, metrics)
        if out is not None:
            atomic_write_text(_store.chunk_path(out, c), _store.csv_text(columns, result, idx))
        done_pts += hi - lo
        prog.update(done_pts, solved_pts, solve_s, f"[chunk {c + 1}/{n_chunks}]")
    prog.close()
    return solve_s


def sweep(
    params: Params | None,
    grid,
    *,
    out=None,
    model: SweepModel | None = None,
    chunk_size: int | None = None,
    n_devices: int = 1,
    progress: bool | None = None,
    restart: bool = False,
    memory_budget: int | None = None,
) -> SweepResult:
    """Solve every point of a grid; one row per point with inputs, metrics and status.

    **Arguments:**

    - `params`: base :class:`epvajax.Params` (``None``: the grid's preset); the grid's
      ``[params]``, parameter axes and variations are applied on top.
    - `grid`: a :class:`Grid`, a mapping (parsed TOML), or a path to a TOML file.
    - `out`: CSV path. With it, each chunk is written atomically to ``<out>.parts/`` as it
      completes and the CSV is assembled at the end; starting the same sweep again after
      an interruption skips the chunks already written (``restart=True`` discards them).
    - `model`: a :class:`SweepModel` (default the grid's model, the level-one model).
    - `chunk_size`: points per vmapped, jitted solve (rounded up to a multiple of
      `n_devices`); default the grid's, else chosen for memory: balanced chunks of at most
      :data:`MAX_AUTO_CHUNK` points, shrunk if XLA's memory analysis of the compiled chunk
      exceeds `memory_budget` bytes (default an eighth of RAM, at most 1 GiB).
    - `n_devices`: shard each chunk over this many local devices (``jax.shard_map``).
    - `progress`: a progress display (a line on stderr, a widget in a notebook);
      ``None`` = only if stderr is a terminal or this is a notebook kernel.

    Multi-process (after ``jax.distributed.initialize``): process ``p`` of ``P`` solves the
    chunks ``c`` with ``c % P == p`` and writes them to the parts folder; after a barrier
    process 0 assembles the CSV if every part is visible to it (shared filesystem),
    otherwise copy the parts folders together and run the sweep again to assemble.

    **Returns:** a :class:`SweepResult` (the rows of all points, when every chunk is at hand).
    """
    grid = as_grid(grid)
    base = default_params(grid.preset) if params is None else params
    model = MODELS[grid.model]() if model is None else model
    n_dev = _sharding.check_devices(n_devices)
    table = expand(grid, base)
    n = table.n
    n_proc, pid = jax.process_count(), jax.process_index()
    columns = _columns(table, model)
    fp = _store.fingerprint(grid, table, base, model)
    plot_axes, on_grid = _plot_layout(grid, n)
    out = None if out is None else os.fspath(out)

    stored = None if out is None else _store.load_record(out, fp, restart)
    stored_chunk = None if stored is None else int(stored["chunk_size"])
    if stored is not None:
        done = _store.load_finished(out, stored, columns, n)
        if done is not None:
            return SweepResult(done, columns, out, stored_chunk, n_dev,
                               int(stored["chunks"]), 0, int(stored["chunks"]), 0.0, 0.0,
                               plot_axes, on_grid)
    chunk_req = stored_chunk or chunk_size or grid.chunk_size

    batched = _batched_fn(model, grid, table)
    chunk = _first_chunk(chunk_req, n, n_dev)
    n_chunks = math.ceil(n / chunk)
    done_chunks = set()
    if out is not None:
        done_chunks = _store.prepare_parts(out, restart, stored_chunk is None, n_chunks,
                                           n_proc, pid)
    todo = [c for c in _mine(n_chunks, n_proc, pid) if c not in done_chunks]
    compiled, compile_s = None, 0.0
    if any(table.valid[c * chunk:(c + 1) * chunk].any() for c in todo):
        compiled, chunk, compile_s = _compile_chunks(
            batched, n_dev, table, base, chunk, chunk_req is None, memory_budget
        )
    n_chunks = math.ceil(n / chunk)
    mine = _mine(n_chunks, n_proc, pid)
    record = dict(fp=fp, chunk=chunk, n=n, n_chunks=n_chunks, model=model.name)
    if out is not None and stored_chunk is None and pid == 0:
        _store.write_record(out, complete=False, **record)

    result = _empty_result(table, columns, chunk)
    solve_s = _solve_chunks(
        result, columns, model=model, table=table, base=base, compiled=compiled,
        batched=batched, chunk=chunk, n_dev=n_dev, mine=mine, done_chunks=done_chunks,
        out=out, progress=progress,
    )
    chunks_resumed = len([c for c in mine if c in done_chunks])
    if out is not None:
        _store.assemble(out, result, columns, n_chunks=n_chunks, done_chunks=done_chunks,
                        n_proc=n_proc, pid=pid, record=record)
    return SweepResult(
        table=result,
        columns=columns,
        path=out,
        chunk_size=chunk,
        n_devices=n_dev,
        chunks_total=n_chunks,
        chunks_run=len(mine) - chunks_resumed,
        chunks_resumed=chunks_resumed,
        compile_s=compile_s,
        solve_s=solve_s,
        axes=plot_axes,
        on_grid=on_grid,
    )
