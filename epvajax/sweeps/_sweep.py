"""Operating-matrix sweeps at scale: grids, chunked vmapped solves, resumable CSV output.

A :class:`Grid` is a product of axes (operating inputs in the thesis's units, or model
parameters in SI), optionally with a list of explicit points, times a list of parameter
variations; it is usually read from a small TOML file (:func:`load_grid`, format in
``docs/SWEEP.md``). :func:`sweep` expands it to one row per point, solves the points in
jitted, vmapped chunks of one fixed size (chosen for memory), optionally sharded over
several devices (:mod:`epvajax._sharding`) and split between processes
(``jax.distributed``), and writes one CSV row per point with its inputs, its metrics and
its solver status.

Robustness:

- An input the model cannot take (lag longer than the on-time, ...) is reported in its row
  as ``status = invalid`` with the reason; a solve that fails (diffrax ``result`` nonzero,
  ``throw=False``) or gives a non-finite metric is ``status = failed`` with the reason; the
  other points are unaffected. A chunk whose whole solve raises is retried point by point.
- With an output path, every chunk is written atomically to ``<out>.parts/`` as soon as it
  is solved; an interrupted sweep started again with the same grid skips those chunks. The
  final CSV is assembled atomically from the parts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _sharding
from .._errors import EpvaError
from .._io import atomic_write_text, save_figure
from .._operating import Drive, OperatingPoint
from .._params import PARAM_INFO, PARAM_NAMES, PRESETS, Params, default_params, params_to_dict
from ..units import BENCH_DT, MS, US, psig_to_pa_abs, rpm_to_period_s, s_to_ms
from ..level_one import (
    ATOL,
    LIFT_INDEX,
    MAX_STEPS,
    RTOL,
    STATE_INDEX,
    VELOCITY_INDEX,
    cycle_metrics,
    rest_state,
    sample_count,
    simulate_cycle,
    solve_batch,
)

M_IN = STATE_INDEX["m_in"]

#: Operating inputs a grid may name (thesis units). ``rpm`` is an alternative to
#: ``period_ms`` (period = 120 / rpm s); ``oil_psi`` defaults to the supply pressure.
OP_INPUTS = ("supply_psi", "oil_psi", "period_ms", "rpm", "duty", "lag_ms")
_REQUIRED = ("supply_psi", "duty", "lag_ms")
_SECTIONS = ("sweep", "params", "axes", "fixed", "points", "variations")
_SWEEP_KEYS = ("preset", "cycles", "dt_us", "chunk_size", "model")
#: Largest chunk chosen automatically. Larger chunks gained nothing on the 2-core CPU
#: (``benchmarks/sweep.py``) and make every member wait for the slowest in its chunk.
MAX_AUTO_CHUNK = 64
#: Largest grid accepted (rows).
MAX_POINTS = 10_000_000
STATUS_OK, STATUS_FAILED, STATUS_INVALID = "ok", "failed", "invalid"


# --------------------------------------------------------------------------- grid


@dataclasses.dataclass(frozen=True)
class Grid:
    """A sweep: the product of ``axes`` plus explicit ``points``, times ``variations``.

    **Fields:**

    - `axes`: ordered mapping name -> tuple of values. Names are operating inputs
      (:data:`OP_INPUTS`, thesis units) or parameter names (SI units). The last axis
      varies fastest.
    - `fixed`: values of inputs that are not swept (a name may not be both).
    - `points`: explicit points (mappings of inputs), appended after the product.
    - `variations`: ``(name, {param: SI value})`` pairs; every point is solved once per
      variation (default: one variation ``"base"`` with no change).
    - `params`: SI overrides applied to the base parameters for every point.
    - `preset`, `cycles`, `dt`: base parameter preset (used when :func:`sweep` gets no
      ``params``), solenoid periods per point (metrics are of the last one), sample
      period in s.
    - `chunk_size`: points per vmapped solve; ``None`` = chosen for memory.
    - `model`: the model's name (``"level_one"``).
    """

    axes: Mapping[str, tuple] = dataclasses.field(default_factory=dict)
    fixed: Mapping[str, float] = dataclasses.field(default_factory=dict)
    points: tuple = ()
    variations: tuple = ()
    params: Mapping[str, float] = dataclasses.field(default_factory=dict)
    preset: str = "chapter2"
    cycles: int = 1
    dt: float = BENCH_DT
    chunk_size: int | None = None
    model: str = "level_one"
    source: str = "grid"

    def __post_init__(self):
        _validate_grid(self)

    @property
    def n_points(self) -> int:
        n_axes = math.prod(len(v) for v in self.axes.values()) if self.axes else 0
        return (n_axes + len(self.points)) * max(1, len(self.variations))


def _err(where: str, msg: str) -> EpvaError:
    return EpvaError(f"{where}: {msg}")


def _number(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(where, f"must be a number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise _err(where, f"must be finite, got {value!r}")
    return f


def _check_input_name(where: str, name: str) -> None:
    if name in OP_INPUTS or name in PARAM_INFO:
        return
    raise _err(
        where,
        f"unknown input {name!r} (operating inputs: {', '.join(OP_INPUTS)}; or a parameter "
        "name of epvajax.PARAM_INFO)",
    )


def _axis_values(where: str, spec) -> tuple[float, ...]:
    """An axis from a list, or a table {start, stop, num} (inclusive) / {start, stop, step}."""
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise _err(where, "an axis needs at least one value")
        return tuple(_number(f"{where}[{i}]", v) for i, v in enumerate(spec))
    if isinstance(spec, Mapping):
        keys = set(spec)
        if keys == {"values"}:
            return _axis_values(where, spec["values"])
        if keys == {"start", "stop", "num"}:
            a, b = _number(f"{where}.start", spec["start"]), _number(f"{where}.stop", spec["stop"])
            num = spec["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise _err(f"{where}.num", f"must be a whole number >= 1, got {num!r}")
            return tuple(float(v) for v in np.linspace(a, b, num))
        if keys == {"start", "stop", "step"}:
            a, b = _number(f"{where}.start", spec["start"]), _number(f"{where}.stop", spec["stop"])
            step = _number(f"{where}.step", spec["step"])
            if step == 0 or (b - a) / step < 0:
                raise _err(f"{where}.step", f"step {step:g} does not go from {a:g} to {b:g}")
            n = int(math.floor((b - a) / step + 1e-9)) + 1
            if n > MAX_POINTS:
                raise _err(where, f"{n} values is too many")
            return tuple(a + i * step for i in range(n))
        raise _err(
            where,
            "an axis is a list of numbers or a table with keys {start, stop, num} or "
            f"{{start, stop, step}}, got keys {sorted(keys)}",
        )
    raise _err(where, f"an axis is a list of numbers or a table, got {spec!r}")


def _validate_grid(g: Grid) -> None:
    src = g.source
    if g.model not in MODELS:
        valid = ", ".join(MODELS)
        raise _err(f"{src}: [sweep].model", f"unknown model {g.model!r}; valid: {valid}")
    if g.preset not in PRESETS:
        valid = ", ".join(PRESETS)
        raise _err(f"{src}: [sweep].preset", f"unknown preset {g.preset!r}; valid: {valid}")
    if isinstance(g.cycles, bool) or not isinstance(g.cycles, int) or g.cycles < 1:
        raise _err(f"{src}: [sweep].cycles", f"must be a whole number >= 1, got {g.cycles!r}")
    if isinstance(g.dt, bool) or not isinstance(g.dt, (int, float)) or not (
        math.isfinite(g.dt) and g.dt > 0
    ):
        raise _err(f"{src}: [sweep].dt_us", f"must be > 0, got {g.dt!r}")
    if g.chunk_size is not None and (
        isinstance(g.chunk_size, bool) or not isinstance(g.chunk_size, int) or g.chunk_size < 1
    ):
        raise _err(
            f"{src}: [sweep].chunk_size", f"must be a whole number >= 1, got {g.chunk_size!r}"
        )
    for name in g.axes:
        _check_input_name(f"{src}: [axes]", name)
    for name in g.fixed:
        _check_input_name(f"{src}: [fixed]", name)
        if name in g.axes:
            raise _err(f"{src}: [fixed].{name}", "is also an axis")
    for name in g.params:
        if name not in PARAM_INFO:
            raise _err(f"{src}: [params]", f"unknown parameter {name!r}")
    if "period_ms" in g.axes and "rpm" in g.axes:
        raise _err(f"{src}: [axes]", "give period_ms or rpm, not both")
    if not g.axes and not g.points:
        raise _err(src, "the grid is empty: give [axes] or [[points]]")
    names = set()
    for i, (vname, vals) in enumerate(g.variations):
        where = f"{src}: [[variations]] #{i + 1}"
        if not vname or not isinstance(vname, str):
            raise _err(where, "needs a name")
        if vname in names:
            raise _err(where, f"duplicate name {vname!r}")
        names.add(vname)
        for k in vals:
            if k not in PARAM_INFO:
                raise _err(where, f"unknown parameter {k!r} (a variation changes parameters)")
            if k in g.axes:
                raise _err(where, f"parameter {k!r} is also an axis")
    required = ["supply_psi", "duty", "lag_ms", "period_ms|rpm"]
    have = set(g.axes) | set(g.fixed)
    for i, pt in enumerate(g.points):
        for k in pt:
            _check_input_name(f"{src}: [[points]] #{i + 1}", k)
    if g.axes:
        missing = [
            r for r in required
            if not any(part in have for part in r.split("|"))
        ]
        if missing:
            raise _err(
                src,
                f"input {missing[0].replace('|', ' or ')} is neither an axis nor in [fixed]",
            )
    n = g.n_points
    if n > MAX_POINTS:
        raise _err(src, f"{n} points is more than the {MAX_POINTS} a sweep accepts")


def grid_from_dict(data: Mapping, source: str = "grid") -> Grid:
    """A :class:`Grid` from the parsed TOML tables (see ``docs/SWEEP.md``)."""
    if not isinstance(data, Mapping):
        raise _err(source, "a grid is a table")
    for key in data:
        if key not in _SECTIONS:
            raise _err(source, f"unknown section [{key}]; valid: {', '.join(_SECTIONS)}")
    sw = data.get("sweep", {})
    if not isinstance(sw, Mapping):
        raise _err(source, "[sweep] must be a table")
    for key in sw:
        if key not in _SWEEP_KEYS:
            valid = ", ".join(_SWEEP_KEYS)
            raise _err(f"{source}: [sweep]", f"unknown key {key!r}; valid: {valid}")

    def table(name):
        t = data.get(name, {})
        if not isinstance(t, Mapping):
            raise _err(source, f"[{name}] must be a table")
        return t

    axes = {}
    for k, spec in table("axes").items():
        _check_input_name(f"{source}: [axes]", k)
        axes[k] = _axis_values(f"{source}: [axes].{k}", spec)
    fixed = {k: _number(f"{source}: [fixed].{k}", v) for k, v in table("fixed").items()}
    params = {k: _number(f"{source}: [params].{k}", v) for k, v in table("params").items()}

    def array_of_tables(name):
        v = data.get(name, [])
        if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
            raise _err(source, f"[[{name}]] must be an array of tables")
        return v

    points = []
    for i, pt in enumerate(array_of_tables("points")):
        where = f"{source}: [[points]] #{i + 1}"
        for k in pt:
            _check_input_name(where, k)
        points.append({k: _number(f"{where}.{k}", v) for k, v in pt.items()})
    variations = []
    for i, var in enumerate(array_of_tables("variations")):
        where = f"{source}: [[variations]] #{i + 1}"
        var = dict(var)
        name = var.pop("name", None)
        if not isinstance(name, str) or not name.strip():
            raise _err(where, "needs a name = \"...\"")
        variations.append((name, {k: _number(f"{where}.{k}", v) for k, v in var.items()}))

    dt_us = sw.get("dt_us", BENCH_DT / US)
    return Grid(
        axes=axes,
        fixed=fixed,
        points=tuple(points),
        variations=tuple(variations),
        params=params,
        preset=sw.get("preset", "chapter2"),
        cycles=sw.get("cycles", 1),
        dt=_number(f"{source}: [sweep].dt_us", dt_us) * US,
        chunk_size=sw.get("chunk_size"),
        model=sw.get("model", "level_one"),
        source=source,
    )


def load_grid(path) -> Grid:
    """Read a grid from a TOML file (``tomllib``). Errors are one line naming the file."""
    path = os.fspath(path)
    with open(path, "rb") as f:  # OSError (missing file) is the caller's one-line error
        raw = f.read()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise _err(path, f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise _err(path, f"invalid TOML: {str(e).splitlines()[0]}") from None
    return grid_from_dict(data, source=path)


# --------------------------------------------------------------------------- expansion


@dataclasses.dataclass
class PointTable:
    """The expanded grid: one entry per point, in the thesis's units (inputs) and SI (params)."""

    n: int
    variation: np.ndarray  # object (str)
    inputs: dict[str, np.ndarray]  # supply_psi, oil_psi, period_ms, rpm, duty, lag_ms
    param_columns: dict[str, np.ndarray]  # parameters that vary or are set by the grid
    valid: np.ndarray  # bool
    reason: np.ndarray  # object (str), '' where valid


def expand(grid: Grid, base: Params) -> PointTable:
    """Expand a grid to its points; invalid operating points are flagged, not raised."""
    base_points = []
    if grid.axes:
        names = list(grid.axes)
        for combo in itertools.product(*(grid.axes[k] for k in names)):
            base_points.append(dict(zip(names, combo)))
    base_points.extend(dict(p) for p in grid.points)
    variations = grid.variations or (("base", {}),)

    base_dict = params_to_dict(base)
    base_dict.update(grid.params)
    param_names = sorted(
        set(grid.params)
        | {k for k in grid.axes if k in PARAM_INFO}
        | {k for p in grid.points for k in p if k in PARAM_INFO}
        | {k for _, v in variations for k in v}
        | {k for k in grid.fixed if k in PARAM_INFO},
        key=PARAM_NAMES.index,
    )
    rows = []
    for vname, vvals in variations:
        for bp in base_points:
            row = dict(grid.fixed)
            row.update(bp)
            row.update(vvals)
            rows.append((vname, row))
    n = len(rows)
    cols = {k: np.full(n, np.nan) for k in OP_INPUTS}
    pcols = {k: np.full(n, base_dict[k]) for k in param_names}
    valid = np.ones(n, bool)
    reason = np.full(n, "", dtype=object)
    var = np.empty(n, dtype=object)
    for i, (vname, row) in enumerate(rows):
        var[i] = vname
        for k in param_names:
            if k in row:
                pcols[k][i] = row[k]
        try:
            if "period_ms" in row and "rpm" in row:
                raise ValueError("give period_ms or rpm, not both")
            if "period_ms" in row:
                period_ms = row["period_ms"]
            elif "rpm" in row:
                if row["rpm"] <= 0:
                    raise ValueError(f"rpm must be > 0, got {row['rpm']}")
                period_ms = s_to_ms(rpm_to_period_s(row["rpm"]))
            else:
                raise ValueError("period_ms (or rpm) is not given")
            for k in _REQUIRED:
                if k not in row:
                    raise ValueError(f"{k} is not given")
            op = OperatingPoint(
                row["supply_psi"], period_ms, row["duty"], row["lag_ms"], row.get("oil_psi")
            )
            d = op.as_dict()
            for k in ("supply_psi", "oil_psi", "period_ms", "duty", "lag_ms"):
                cols[k][i] = d[k]
            cols["rpm"][i] = 120.0 / (period_ms * MS)
        except ValueError as e:
            valid[i] = False
            reason[i] = str(e).splitlines()[0]
            for k in OP_INPUTS:
                if k in row:
                    cols[k][i] = row[k]
    return PointTable(n, var, cols, pcols, valid, reason)


def _drives_and_params(table: PointTable, base: Params, idx: np.ndarray):
    """The SI :class:`Drive` and :class:`Params` batches (leading axis) of points ``idx``."""
    ins = {k: v[idx] for k, v in table.inputs.items()}
    drive = Drive(
        supply=jnp.asarray(psig_to_pa_abs(ins["supply_psi"]), dtype=jnp.float64),
        oil=jnp.asarray(psig_to_pa_abs(ins["oil_psi"]), dtype=jnp.float64),
        period=jnp.asarray(ins["period_ms"] * MS, dtype=jnp.float64),
        on_time=jnp.asarray(ins["duty"] * ins["period_ms"] * MS, dtype=jnp.float64),
        lag=jnp.asarray(ins["lag_ms"] * MS, dtype=jnp.float64),
    )
    k = len(idx)
    fields = {}
    for name in PARAM_NAMES:
        if name in table.param_columns:
            fields[name] = jnp.asarray(table.param_columns[name][idx], dtype=jnp.float64)
        else:
            fields[name] = jnp.full((k,), getattr(base, name), dtype=jnp.float64)
    return Params(**fields), drive


# --------------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True)
class SweepModel:
    """What a sweep solves at each point.

    **Fields:**

    - `name`: recorded in the output (a resumed sweep must use the same model).
    - `make_point_fn`: ``(cycles, dt, max_period) -> point_fn`` where ``point_fn(params,
      drive) -> dict`` of scalar arrays for ONE point (it is vmapped and jitted by the
      sweep). The dict holds the metric keys of `columns` and ``"result"`` (int, 0 =
      success, a ``diffrax.RESULTS`` code otherwise). Return the same function object
      for the same arguments (cache it) so that sweeps reuse their compilation.
    - `columns`: ``(key, csv column, scale)`` triples: the CSV column is
      ``value * scale`` (the edge conversion from SI to the column's unit).
    - `finite`: keys that must be finite for a point to count as solved.
    - `make_batch_fn`: optional ``(cycles, dt, max_period) -> batch_fn`` solving a whole
      chunk natively (``batch_fn((params, drives))``, leading batch axes, the same dict with
      per-point arrays); used instead of ``jax.vmap(point_fn)`` when given.
    """

    name: str
    make_point_fn: Callable
    columns: tuple
    finite: tuple = ()
    make_batch_fn: Callable | None = None


#: The level-one model's CSV columns: (metric key, column, scale from SI to the column's unit).
LEVEL_ONE_COLUMNS = (
    ("peak_lift", "peak_lift_mm", 1e3),
    ("opening_time", "opening_time_ms", 1e3),
    ("closing_time", "closing_time_ms", 1e3),
    ("open_duration", "open_duration_ms", 1e3),
    ("rise_time", "rise_time_ms", 1e3),
    ("rise_time_10_90", "rise_time_10_90_ms", 1e3),
    ("first_peak_time", "first_peak_time_ms", 1e3),
    ("seating_velocity", "seating_velocity_m_s", 1.0),
    ("lift_integral", "lift_integral_mm_ms", 1e6),
    ("air_mass", "air_mass_mg", 1e6),
    ("end_lift", "end_lift_mm", 1e3),
)

_LEVEL_ONE_FNS: dict = {}


def _level_one_row(tr, drive, first_bad, nonfinite):
    """One point's CSV metrics from its last-period trace (see :func:`level_one_point_fn`)."""

    res = jnp.asarray(tr.result, dtype=jnp.int32)
    inside = tr.t < drive.period
    finite = jnp.isfinite(tr.lift) & jnp.isfinite(tr.velocity)
    res = jnp.where((res == 0) & jnp.any(inside & ~finite), nonfinite, res)
    res = jnp.where(first_bad != 0, first_bad, res)
    m = cycle_metrics(tr.t, tr.lift, tr.velocity, tr.air_mass_in)
    last = jnp.maximum(jnp.sum(inside) - 1, 0)
    out = {k: getattr(m, k) for k, _, _ in LEVEL_ONE_COLUMNS if k != "end_lift"}
    out["end_lift"] = tr.lift[last]
    out["result"] = res
    return out


def level_one_point_fn(cycles: int, dt: float, max_period: float):
    """The per-point solve of the level-one model for a sweep (vmappable, jittable).

    ``cycles`` periods from :func:`epvajax.rest_state`, each with
    :func:`epvajax.simulate_cycle` on ``floor(max_period / dt)`` samples (NaN past the
    point's own period); the metrics (:func:`epvajax.metrics.cycle_metrics`) are those of
    the last period, timed from its solenoid-1 edge. ``end_lift`` is the lift at the last
    sample of the period (nonzero: the valve had not closed when the next cycle began).
    ``result`` is the first nonzero diffrax result over the cycles, or ``nonfinite`` if
    the lift has a non-finite sample inside the period although the solver reported
    success. (Sweeps use :func:`level_one_batch_fn`, the same computation on the batched
    solver; this per-point form is the reference it is tested against.)
    """
    import diffrax


    n = max(2, sample_count(max_period, dt))
    key = ("point", int(cycles), float(dt), n)
    if key in _LEVEL_ONE_FNS:
        return _LEVEL_ONE_FNS[key]
    nonfinite = int(diffrax.RESULTS.nonfinite._value)

    def point(params, drive):
        y = rest_state(params, drive)
        first_bad = jnp.asarray(0, dtype=jnp.int32)
        if cycles > 1:

            def body(carry, _):
                y, bad = carry
                tr, y_end = simulate_cycle(params, drive, y, n, dt)
                res = jnp.asarray(tr.result, dtype=jnp.int32)
                return (y_end, jnp.where(bad == 0, res, bad)), None

            (y, first_bad), _ = jax.lax.scan(body, (y, first_bad), None, length=cycles - 1)
        tr, _ = simulate_cycle(params, drive, y, n, dt)
        return _level_one_row(tr, drive, first_bad, nonfinite)

    _LEVEL_ONE_FNS[key] = point
    return point


class _Samples(NamedTuple):
    """The sampled states a sweep row needs (a light stand-in for a full Trace)."""

    t: jnp.ndarray
    lift: jnp.ndarray
    velocity: jnp.ndarray
    air_mass_in: jnp.ndarray
    result: jnp.ndarray


def level_one_batch_fn(cycles: int, dt: float, max_period: float):
    """The level-one sweep solve for a whole chunk at once: ``batch_fn((params, drives))``
    with leading batch axes -> dict of per-point arrays (the keys of
    :func:`level_one_point_fn`). Each period is one call of the batched segment solver
    (``epvajax.simulate_batch``'s kernel), periods chained in a ``lax.scan``."""
    import diffrax


    n = max(2, sample_count(max_period, dt))
    key = ("batch", int(cycles), float(dt), n)
    if key in _LEVEL_ONE_FNS:
        return _LEVEL_ONE_FNS[key]
    nonfinite = int(diffrax.RESULTS.nonfinite._value)

    def batch_fn(batch):
        params, drives = batch
        y = jax.vmap(rest_state)(params, drives)
        first_bad = jnp.zeros(drives.period.shape, dtype=jnp.int32)

        grid = jnp.arange(n, dtype=jnp.float64) * dt
        save = (LIFT_INDEX, VELOCITY_INDEX, M_IN)  # all the metrics need

        def period(y):
            ys, y_end, result, _ = solve_batch(
                params, drives, y, 1, n, dt, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS,
                save=save,
            )
            inside = grid[None, :] < drives.period[:, None]
            ys = jnp.where(inside[..., None], ys, jnp.nan)
            tr = _Samples(
                t=jnp.broadcast_to(grid, inside.shape),
                lift=ys[..., 0],
                velocity=ys[..., 1],
                air_mass_in=ys[..., 2],
                result=result,
            )
            return tr, y_end

        if cycles > 1:

            def body(carry, _):
                y, bad = carry
                tr, y_end = period(y)
                res = jnp.asarray(tr.result, dtype=jnp.int32)
                return (y_end, jnp.where(bad == 0, res, bad)), None

            (y, first_bad), _ = jax.lax.scan(body, (y, first_bad), None, length=cycles - 1)
        tr, _ = period(y)
        return jax.vmap(lambda t, d, b: _level_one_row(t, d, b, nonfinite))(tr, drives, first_bad)

    _LEVEL_ONE_FNS[key] = batch_fn
    return batch_fn


def _level_one_model() -> SweepModel:
    return SweepModel(
        "level_one",
        level_one_point_fn,
        LEVEL_ONE_COLUMNS,
        ("peak_lift",),
        make_batch_fn=level_one_batch_fn,
    )


MODELS: dict[str, Callable[[], SweepModel]] = {"level_one": _level_one_model}


def result_message(code: int) -> str:
    """One-line text of a diffrax result code."""
    import diffrax

    try:
        msg = diffrax.RESULTS._index_to_message[int(code)]
    except (AttributeError, IndexError, TypeError):
        msg = ""
    msg = msg.strip().splitlines()[0] if msg and msg.strip() else ""
    return f"solver result {int(code)}: {msg}" if msg else f"solver result {int(code)}"


# --------------------------------------------------------------------------- solving


@dataclasses.dataclass
class SweepResult:
    """The rows of a sweep and how they were computed.

    ``table`` maps each CSV column to a numpy array (floats, or strings for
    ``variation``, ``status`` and ``reason``), one entry per point in grid order.
    Timing covers this run only: ``compile_s`` (the chunk function's compile),
    ``solve_s`` (chunks solved in this run), ``points_per_s`` (points of those chunks per
    second of solve time).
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
        return len(self.table["point"])

    def count(self, status: str) -> int:
        return int(np.sum(self.table["status"] == status))

    @property
    def points_per_s(self) -> float:
        solved = min(self.chunks_run * self.chunk_size, self.n_points)
        return solved / self.solve_s if self.solve_s > 0 else float("nan")

    def rows(self) -> list[dict]:
        return [{c: _py(self.table[c][i]) for c in self.columns} for i in range(self.n_points)]

    def summary(self) -> dict:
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


def _compiled_bytes(compiled) -> int | None:
    try:
        ma = compiled.memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


class _Progress:
    """One self-overwriting line on a terminal (stderr); silent otherwise."""

    def __init__(self, enabled, total_points):
        self.on = sys.stderr.isatty() if enabled is None else bool(enabled)
        self.total = total_points
        self.t0 = time.perf_counter()

    def update(self, done, rate_points, rate_time, note=""):
        if not self.on:
            return
        rate = rate_points / rate_time if rate_time > 0 else float("nan")
        left = (self.total - done) / rate if rate and rate > 0 else float("nan")
        eta = f"{left:.0f} s" if math.isfinite(left) else "?"
        sys.stderr.write(
            f"\rsweep: {done}/{self.total} points ({100 * done / self.total:.0f}%), "
            f"{rate:.1f} points/s, {eta} left {note}\x1b[K"
        )
        sys.stderr.flush()

    def close(self):
        if self.on:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    f = float(x)
    if not math.isfinite(f):
        return repr(f)  # nan, inf, -inf: float() reads them back
    if f == int(f) and abs(f) < 1e15:
        return str(int(f))
    return repr(f)


def _csv_text(columns: Sequence[str], table: dict, idx) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for i in idx:
        w.writerow([_fmt(table[c][i]) for c in columns])
    return buf.getvalue()


_STRING_COLUMNS = ("variation", "status", "reason")


def _read_csv(path: str) -> tuple[list[str], dict]:
    import csv

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise EpvaError(f"{path}: empty part file")
    header, body = rows[0], rows[1:]
    table = {}
    for j, c in enumerate(header):
        vals = [r[j] for r in body]
        table[c] = np.array(vals, dtype=object) if c in _STRING_COLUMNS else np.array(
            [float(v) for v in vals]
        )
    return header, table


def _fingerprint(grid: Grid, table: PointTable, base: Params, model: SweepModel) -> str:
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


def _parts_dir(out: str) -> str:
    return out + ".parts"


def _meta_path(out: str) -> str:
    return out + ".sweep.json"


def _chunk_path(out: str, c: int) -> str:
    return os.path.join(_parts_dir(out), f"chunk_{c:06d}.csv")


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
    - `progress`: a progress line on stderr; ``None`` = only if stderr is a terminal.

    Multi-process (after ``jax.distributed.initialize``): process ``p`` of ``P`` solves the
    chunks ``c`` with ``c % P == p`` and writes them to the parts folder; after a barrier
    process 0 assembles the CSV if every part is visible to it (shared filesystem),
    otherwise copy the parts folders together and run the sweep again to assemble.

    **Returns:** a :class:`SweepResult` (the rows of all points, when every chunk is at hand).
    """
    if isinstance(grid, (str, os.PathLike)):
        grid = load_grid(grid)
    elif isinstance(grid, Mapping):
        grid = grid_from_dict(grid)
    elif not isinstance(grid, Grid):
        raise EpvaError(f"grid must be a Grid, a mapping or a TOML path, got {type(grid).__name__}")
    base = default_params(grid.preset) if params is None else params
    model = MODELS[grid.model]() if model is None else model
    n_dev = _sharding.check_devices(n_devices)
    table = expand(grid, base)
    n = table.n
    n_proc, pid = jax.process_count(), jax.process_index()

    columns = (
        ["point", "chunk", "variation"]
        + list(OP_INPUTS)
        + list(table.param_columns)
        + [c for _, c, _ in model.columns]
        + ["status", "solver_result", "reason"]
    )
    fp = _fingerprint(grid, table, base, model)
    # rows of the product of axes (not the explicit points), and the axes that vary
    n_product = math.prod(len(v) for v in grid.axes.values()) if grid.axes else 0
    on_grid = (np.arange(n) % (n_product + len(grid.points))) < n_product
    plot_axes = tuple(k for k, v in grid.axes.items() if len(v) > 1)
    if len(grid.variations) > 1:
        plot_axes += ("variation",)
    out = None if out is None else os.fspath(out)

    # ---- resume bookkeeping
    stored_chunk = None
    if out is not None:
        meta_p = _meta_path(out)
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
            stored_chunk = int(meta["chunk_size"])
            if meta.get("complete") and os.path.exists(out):
                header, done = _read_csv(out)
                if header != columns or len(done["point"]) != n:
                    raise EpvaError(f"{out}: does not match its sweep record; --restart")
                return SweepResult(done, header, out, stored_chunk, n_dev,
                                   int(meta["chunks"]), 0, int(meta["chunks"]), 0.0, 0.0,
                                   plot_axes, on_grid)
        elif os.path.exists(out) and not restart:
            raise EpvaError(f"{out}: exists and is not a sweep record; remove it or --restart")
    chunk_req = stored_chunk or chunk_size or grid.chunk_size

    # ---- the batched function and its chunk size
    valid_idx = np.nonzero(table.valid)[0]
    if valid_idx.size:
        max_period = float(np.max(table.inputs["period_ms"][valid_idx])) * MS
    else:
        max_period = 0.0
    if not valid_idx.size:
        batched = None
    elif model.make_batch_fn is not None:
        batched = model.make_batch_fn(grid.cycles, grid.dt, max_period)
    else:
        batched = _batched_cache(model.make_point_fn(grid.cycles, grid.dt, max_period))

    if chunk_req is not None:
        chunk = math.ceil(int(chunk_req) / n_dev) * n_dev
    else:
        chunk = _balanced_chunk(max(1, n), MAX_AUTO_CHUNK, n_dev)
    compile_s = 0.0
    compiled = None
    fill = int(valid_idx[0]) if valid_idx.size else 0

    def compile_at(size):
        return _compile(batched, n_dev, _drives_and_params(table, base, np.full(size, fill)))

    n_chunks = math.ceil(n / chunk)
    mine = [c for c in range(n_chunks) if c % n_proc == pid]

    done_chunks = set()
    if out is not None:
        parts = _parts_dir(out)
        if restart and pid == 0:
            for p in (out, _meta_path(out)):
                if os.path.exists(p):
                    os.unlink(p)
        if stored_chunk is None and pid == 0 and os.path.isdir(parts):
            # parts without a sweep record (restart, or the record was removed) are stale
            shutil.rmtree(parts)
        if n_proc > 1:
            _barrier("epvajax-sweep-setup")
        if pid == 0:
            os.makedirs(parts, exist_ok=True)
        if n_proc > 1:
            _barrier("epvajax-sweep-mkdir")
        if os.path.isdir(parts):
            for c in range(n_chunks):
                if os.path.exists(_chunk_path(out, c)):
                    done_chunks.add(c)
    todo = [c for c in mine if c not in done_chunks]

    need_solve = any(table.valid[c * chunk:(c + 1) * chunk].any() for c in todo)
    if need_solve and chunk_req is None:
        compiled, compile_s = compile_at(chunk)
        budget = _default_memory_budget() if memory_budget is None else int(memory_budget)
        used = _compiled_bytes(compiled)
        if used is not None and used > budget and chunk > n_dev:
            per_point = used / chunk
            new = max(n_dev, int(budget // per_point) // n_dev * n_dev)
            chunk = _balanced_chunk(n, new, n_dev)
            compiled, extra = compile_at(chunk)
            compile_s += extra
            n_chunks = math.ceil(n / chunk)
            mine = [c for c in range(n_chunks) if c % n_proc == pid]
            todo = [c for c in mine if c not in done_chunks]
    elif need_solve:
        compiled, compile_s = compile_at(chunk)

    if out is not None and stored_chunk is None and pid == 0:
        atomic_write_text(
            _meta_path(out),
            json.dumps(dict(fingerprint=fp, chunk_size=chunk, points=n, chunks=n_chunks,
                            model=model.name, complete=False), indent=1),
        )

    # ---- solve
    result = {c: np.full(n, np.nan) for c in columns if c not in _STRING_COLUMNS}
    result["variation"] = table.variation
    result["status"] = np.full(n, "", dtype=object)
    result["reason"] = np.full(n, "", dtype=object)
    result["point"] = np.arange(n, dtype=float)
    result["chunk"] = (np.arange(n) // chunk).astype(float)
    for k, v in table.inputs.items():
        result[k] = v
    for k, v in table.param_columns.items():
        result[k] = v

    prog = _Progress(progress, sum(min(chunk, n - c * chunk) for c in mine))
    solve_s, done_pts, solved_pts = 0.0, 0, 0
    for c in mine:
        lo, hi = c * chunk, min(n, (c + 1) * chunk)
        if c in done_chunks:
            done_pts += hi - lo
            continue
        idx = np.arange(lo, hi)
        ok_mask = table.valid[idx]
        t0 = time.perf_counter()
        if ok_mask.any():
            run_idx = np.where(ok_mask, idx, idx[ok_mask][0])
            run_idx = np.concatenate([run_idx, np.full(chunk - len(idx), run_idx[-1])])
            metrics = _solve_chunk(compiled, batched, table, base, run_idx, n_dev)
            metrics = {k: v[: len(idx)] for k, v in metrics.items()}
        else:
            metrics = None
        dt_chunk = time.perf_counter() - t0
        if metrics is not None:
            solve_s += dt_chunk
            solved_pts += len(idx)
        _fill_rows(result, model, table, idx, metrics)
        if out is not None:
            atomic_write_text(_chunk_path(out, c), _csv_text(columns, result, idx))
        done_pts += hi - lo
        prog.update(done_pts, solved_pts, solve_s, f"[chunk {c + 1}/{n_chunks}]")
    prog.close()

    # ---- assemble
    chunks_resumed = len([c for c in mine if c in done_chunks])
    if out is not None:
        if n_proc > 1:
            _barrier("epvajax-sweep-done")
        have = [c for c in range(n_chunks) if os.path.exists(_chunk_path(out, c))]
        complete = len(have) == n_chunks
        if complete:
            for c in have:
                if c in done_chunks or c % n_proc != pid:
                    _, part = _read_csv(_chunk_path(out, c))
                    _merge_part(result, part, columns, _chunk_path(out, c))
        if n_proc > 1:
            _barrier("epvajax-sweep-merged")
        if complete and pid == 0:
            atomic_write_text(out, _csv_text(columns, result, range(n)))
            atomic_write_text(
                _meta_path(out),
                json.dumps(dict(fingerprint=fp, chunk_size=chunk, points=n, chunks=n_chunks,
                                model=model.name, complete=True), indent=1),
            )
            shutil.rmtree(_parts_dir(out), ignore_errors=True)
        elif not complete and pid == 0:
            missing = n_chunks - len(have)
            raise EpvaError(
                f"{out}: {missing} of {n_chunks} chunks are not in {_parts_dir(out)} (written "
                "by other processes elsewhere?); gather the parts there and run again to assemble"
            )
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


def _merge_part(result, part, columns, where):
    idx = part["point"].astype(int)
    for c in columns:
        if c not in part:
            raise EpvaError(f"{where}: column {c!r} missing")
        if c in _STRING_COLUMNS:
            result[c] = np.array(result[c], dtype=object)
            result[c][idx] = part[c]
        else:
            result[c] = np.array(result[c], dtype=float)
            result[c][idx] = part[c]


def _barrier(name: str) -> None:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(name)


_BATCHED: dict = {}
#: Compiled chunk functions by (batched function, devices, chunk size): a second sweep of
#: the same model and shapes does not compile again.
_COMPILED: dict = {}


def _batched_cache(point_fn):
    """``jax.vmap(point_fn)``, one object per point function (so compilations are reused)."""
    f = _BATCHED.get(point_fn)
    if f is None:
        f = jax.vmap(lambda batch: point_fn(*batch))
        _BATCHED[point_fn] = f
    return f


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


def _solve_chunk(compiled, batched, table, base, run_idx, n_dev):
    batch = _drives_and_params(table, base, run_idx)
    try:
        out = compiled(batch)
        return {k: np.asarray(v) for k, v in out.items()}
    except Exception as e:  # noqa: BLE001 - a raising member must not sink the chunk
        reason = _error_line(e)
    # Point by point, so that only the members that raise are marked.
    rows = []
    for i in run_idx:
        b = _drives_and_params(table, base, np.array([i]))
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


def _fill_rows(result, model, table, idx, metrics):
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


# --------------------------------------------------------------------------- plots


def plot_sweep(res: SweepResult, path, *, x=None, y=None, at=None, model=None) -> str:
    """Lift and timing maps of a sweep, as heat maps over two swept inputs.

    ``x``, ``y``: the grid axes on the plot's axes (default: x the last axis with more
    than one value, y the first); the other axes are held at ``at`` (mapping column ->
    value), by default their first value, as the title says. Only the product of axes is
    mapped (explicit points are not on it). Panels: the model's metric columns (lift map
    first, then the timing maps); failed and invalid points are blank. Written atomically.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.table
    ok = t["status"] == STATUS_OK
    varying = list(res.axes)
    numeric = [c for c in varying if c != "variation"]
    x = x or (numeric[-1] if numeric else (varying[0] if varying else None))
    y = y or (numeric[0] if len(numeric) > 1 else None)
    if x is None:
        return _plot_by_point(res, path)
    for c in (x, y):
        if c is not None and c not in t:
            raise EpvaError(f"plot: no column {c!r}; axes: {', '.join(varying)}")
    at = dict(at or {})
    sel = np.ones(res.n_points, bool) if res.on_grid is None else np.array(res.on_grid)
    held = []
    for c in varying:
        if c in (x, y):
            continue
        v = at.get(c, t[c][0])
        sel &= t[c] == v
        held.append(f"{c}={v if isinstance(v, str) else f'{float(v):g}'}")
    metric_cols = _metric_columns(res)
    xs = np.unique(t[x][sel])
    ys = np.unique(t[y][sel]) if y else np.array([0.0])
    n_panels = len(metric_cols)
    ncol = min(3, n_panels)
    nrow = math.ceil(n_panels / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    for ax, col in zip(axes.flat, metric_cols):
        z = np.full((len(ys), len(xs)), np.nan)
        for i in np.nonzero(sel)[0]:
            xi = int(np.nonzero(xs == t[x][i])[0][0])
            yi = int(np.nonzero(ys == t[y][i])[0][0]) if y else 0
            z[yi, xi] = t[col][i] if ok[i] else np.nan
        im = ax.pcolormesh(_edges_of(xs), _edges_of(ys), z, shading="flat", cmap="viridis")
        fig.colorbar(im, ax=ax)
        ax.set_title(col)
        ax.set_xlabel(x)
        if xs.dtype == object:
            ax.set_xticks(np.arange(len(xs)), [str(v) for v in xs])
        if y:
            ax.set_ylabel(y)
            if ys.dtype == object:
                ax.set_yticks(np.arange(len(ys)), [str(v) for v in ys])
        else:
            ax.set_yticks([])
    for ax in list(axes.flat)[n_panels:]:
        ax.set_visible(False)
    title = "sweep: lift and timing maps (blank = failed or invalid)"
    if held:
        title += "\nat " + ", ".join(held)
    fig.suptitle(title)
    fig.tight_layout()
    return _save_figure(fig, path)


def _metric_columns(res):
    meta = {"point", "chunk", "variation", "status", "solver_result", "reason"}
    return [c for c in res.columns if c not in meta and c not in OP_INPUTS
            and c not in PARAM_INFO]


def _save_figure(fig, path) -> str:
    return save_figure(fig, path)


def _plot_by_point(res, path) -> str:
    """A grid with no axis to map (explicit points only): each metric against the point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.table
    ok = t["status"] == STATUS_OK
    cols = _metric_columns(res)
    ncol = min(3, len(cols))
    nrow = math.ceil(len(cols) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    for ax, col in zip(axes.flat, cols):
        ax.plot(t["point"][ok], t[col][ok], "o")
        ax.set_title(col)
        ax.set_xlabel("point")
    for ax in list(axes.flat)[len(cols):]:
        ax.set_visible(False)
    fig.suptitle("sweep: metrics by point (failed and invalid points left out)")
    fig.tight_layout()
    return _save_figure(fig, path)


def _edges_of(v):
    v = np.asarray(v, dtype=float) if v.dtype != object else np.arange(len(v), dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
