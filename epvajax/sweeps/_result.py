"""The rows of a sweep (:class:`SweepResult`), their statuses, and solver result texts."""

from __future__ import annotations

import dataclasses
import math

import diffrax
import jax
import numpy as np

STATUS_OK, STATUS_FAILED, STATUS_INVALID = "ok", "failed", "invalid"
#: Columns of a sweep's table that hold strings (the others hold floats).
STRING_COLUMNS = ("variation", "status", "reason")


@dataclasses.dataclass
class SweepResult:
    """The rows of a sweep and how they were computed.

    **Fields:** `table` maps each CSV column to a numpy array (floats, or strings for
    ``variation``, ``status`` and ``reason``), one entry per point in grid order;
    `columns` (CSV column order); `path` (the CSV, or ``None``); `chunk_size`; `n_devices`;
    `chunks_total`, `chunks_run` (solved in this run), `chunks_resumed` (read back from the
    parts folder); `compile_s` (the chunk function's compile, this run), `solve_s` (chunks
    solved in this run); `axes` (the grid axes with more than one value, plus
    ``"variation"`` if there are several); `on_grid` (bool per point: on the product of
    axes, not an explicit point).
    """

    table: dict
    columns: list
    path: str | None
    chunk_size: int
    n_devices: int
    chunks_total: int
    chunks_run: int
    chunks_resumed: int
    compile_s: float
    solve_s: float
    axes: tuple = ()
    on_grid: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        """Rows of the sweep."""
        return len(self.table["point"])

    def count(self, status: str) -> int:
        """Rows whose status is ``status`` (``"ok"``, ``"failed"``, ``"invalid"``)."""
        return int(np.sum(self.table["status"] == status))

    @property
    def points_per_s(self) -> float:
        """Points of the chunks solved in this run per second of solve time (NaN if none)."""
        solved = min(self.chunks_run * self.chunk_size, self.n_points)
        return solved / self.solve_s if self.solve_s > 0 else float("nan")

    def rows(self) -> list[dict]:
        """The rows as dicts column -> Python value."""
        return [{c: _py(self.table[c][i]) for c in self.columns} for i in range(self.n_points)]

    def summary(self) -> dict:
        """Counts, chunking, timings and the first 20 rows that are not ok (JSON-ready)."""
        failures = [
            dict(point=int(self.table["point"][i]), status=str(self.table["status"][i]),
                 reason=str(self.table["reason"][i]))
            for i in np.nonzero(self.table["status"] != STATUS_OK)[0][:20]
        ]
        return dict(
            out=self.path,
            points=self.n_points,
            ok=self.count(STATUS_OK),
            failed=self.count(STATUS_FAILED),
            invalid=self.count(STATUS_INVALID),
            chunk_size=self.chunk_size,
            devices=self.n_devices,
            processes=jax.process_count(),
            chunks=self.chunks_total,
            chunks_run=self.chunks_run,
            chunks_resumed=self.chunks_resumed,
            compile_s=round(self.compile_s, 3),
            solve_s=round(self.solve_s, 3),
            points_per_s=None if math.isnan(self.points_per_s) else round(self.points_per_s, 2),
            first_failures=failures,
        )


def _py(x):
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def result_message(code: int) -> str:
    """One-line text of a diffrax result code (``diffrax.RESULTS``), e.g. ``"solver
    result 1: The maximum number of solver steps was reached..."``."""
    try:
        msg = diffrax.RESULTS._index_to_message[int(code)]
    except (AttributeError, IndexError, TypeError):
        msg = ""
    msg = msg.strip().splitlines()[0] if msg and msg.strip() else ""
    return f"solver result {int(code)}: {msg}" if msg else f"solver result {int(code)}"
