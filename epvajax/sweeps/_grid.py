"""Sweep grids: the :class:`Grid`, its TOML file, its validation, and its expansion to points.

A grid is a product of axes (operating inputs in the thesis's units, or model parameters in
SI), optionally with a list of explicit points, times a list of parameter variations; it is
usually read from a small TOML file (:func:`load_grid`, format in ``docs/SWEEP.md``).
:func:`expand` turns it into a :class:`PointTable`, one entry per point, with the points the
model cannot take flagged (not raised).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import tomllib
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive, OperatingPoint
from .._params import (
    PARAM_INFO,
    PARAM_NAMES,
    PARAM_RELATIONS,
    PRESETS,
    Params,
    check_param_value,
    check_params,
    params_to_dict,
)
from ..units import BENCH_DT, MS, US, psig_to_pa_abs, rpm_to_period_s, s_to_ms
from ._models import MODELS

#: Operating inputs a grid may name (thesis units). ``rpm`` is an alternative to
#: ``period_ms`` (period = 120 / rpm s); ``oil_psi`` defaults to the supply pressure.
OP_INPUTS = ("supply_psi", "oil_psi", "period_ms", "rpm", "duty", "lag_ms")
_REQUIRED = ("supply_psi", "duty", "lag_ms")
_SECTIONS = ("sweep", "params", "axes", "fixed", "points", "variations")
_SWEEP_KEYS = ("preset", "cycles", "dt_us", "chunk_size", "model")
#: Largest grid accepted (rows).
MAX_POINTS = 10_000_000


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
    - `source`: where the grid came from (a file path), named in error messages.

    Raises :class:`epvajax.EpvaError` (one line) for an invalid grid.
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
        """Rows of the sweep: (product of the axes + explicit points) x variations."""
        return (self.n_product + len(self.points)) * max(1, len(self.variations))

    @property
    def n_product(self) -> int:
        """Points of the product of the axes (0 without axes)."""
        return math.prod(len(v) for v in self.axes.values()) if self.axes else 0


# --------------------------------------------------------------------------- checks


def _err(where: str, msg: str) -> EpvaError:
    return EpvaError(f"{where}: {msg}")


def _number(where: str, value) -> float:
    """``value`` as a finite float, or a one-line error naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(where, f"must be a number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise _err(where, f"must be finite, got {value!r}")
    return f


def _whole(value) -> bool:
    """Whether ``value`` is an int (not a bool) >= 1."""
    return not isinstance(value, bool) and isinstance(value, int) and value >= 1


def _check_input_name(where: str, name: str) -> None:
    if name in OP_INPUTS or name in PARAM_INFO:
        return
    raise _err(
        where,
        f"unknown input {name!r} (operating inputs: {', '.join(OP_INPUTS)}; or a parameter "
        "name of epvajax.PARAM_INFO)",
    )


def _range_axis(where: str, spec: Mapping) -> tuple[float, ...]:
    """An axis from a table {start, stop, num} (inclusive) or {start, stop, step}."""
    a, b = _number(f"{where}.start", spec["start"]), _number(f"{where}.stop", spec["stop"])
    if "num" in spec:
        num = spec["num"]
        if not _whole(num):
            raise _err(f"{where}.num", f"must be a whole number >= 1, got {num!r}")
        return tuple(float(v) for v in np.linspace(a, b, num))
    step = _number(f"{where}.step", spec["step"])
    if step == 0 or (b - a) / step < 0:
        raise _err(f"{where}.step", f"step {step:g} does not go from {a:g} to {b:g}")
    n = int(math.floor((b - a) / step + 1e-9)) + 1
    if n > MAX_POINTS:
        raise _err(where, f"{n} values is too many")
    return tuple(a + i * step for i in range(n))


def _axis_values(where: str, spec) -> tuple[float, ...]:
    """An axis from a list, a table {values}, or a range table (:func:`_range_axis`)."""
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise _err(where, "an axis needs at least one value")
        return tuple(_number(f"{where}[{i}]", v) for i, v in enumerate(spec))
    if isinstance(spec, Mapping):
        keys = set(spec)
        if keys == {"values"}:
            return _axis_values(where, spec["values"])
        if keys in ({"start", "stop", "num"}, {"start", "stop", "step"}):
            return _range_axis(where, spec)
        raise _err(
            where,
            "an axis is a list of numbers or a table with keys {start, stop, num} or "
            f"{{start, stop, step}}, got keys {sorted(keys)}",
        )
    raise _err(where, f"an axis is a list of numbers or a table, got {spec!r}")


def _check_settings(g: Grid) -> None:
    """The ``[sweep]`` settings: model, preset, cycles, dt, chunk size."""
    src = g.source
    if g.model not in MODELS:
        valid = ", ".join(MODELS)
        raise _err(f"{src}: [sweep].model", f"unknown model {g.model!r}; valid: {valid}")
    if g.preset not in PRESETS:
        valid = ", ".join(PRESETS)
        raise _err(f"{src}: [sweep].preset", f"unknown preset {g.preset!r}; valid: {valid}")
    if not _whole(g.cycles):
        raise _err(f"{src}: [sweep].cycles", f"must be a whole number >= 1, got {g.cycles!r}")
    if isinstance(g.dt, bool) or not isinstance(g.dt, (int, float)) or not (
        math.isfinite(g.dt) and g.dt > 0
    ):
        raise _err(f"{src}: [sweep].dt_us", f"must be > 0, got {g.dt!r}")
    if g.chunk_size is not None and not _whole(g.chunk_size):
        raise _err(
            f"{src}: [sweep].chunk_size", f"must be a whole number >= 1, got {g.chunk_size!r}"
        )


def _check_names(g: Grid) -> None:
    """Names of the axes, fixed inputs and ``[params]``; no input both swept and fixed."""
    src = g.source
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


def _check_variations(g: Grid) -> None:
    """Variations: named, names unique, each changing parameters that are not axes."""
    names = set()
    for i, (vname, vals) in enumerate(g.variations):
        where = f"{g.source}: [[variations]] #{i + 1}"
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


def _check_points(g: Grid) -> None:
    """Input names of the explicit points; the product of axes has every required input."""
    src = g.source
    required = ["supply_psi", "duty", "lag_ms", "period_ms|rpm"]
    have = set(g.axes) | set(g.fixed)
    for i, pt in enumerate(g.points):
        for k in pt:
            _check_input_name(f"{src}: [[points]] #{i + 1}", k)
    if g.axes:
        missing = [r for r in required if not any(part in have for part in r.split("|"))]
        if missing:
            raise _err(
                src,
                f"input {missing[0].replace('|', ' or ')} is neither an axis nor in [fixed]",
            )


def _check_param_values(g: Grid) -> None:
    """Every parameter value the grid gives lies in its range (:data:`epvajax.PARAM_INFO`);
    the error names the grid's key, e.g. ``grid.toml: [axes].c_f[2]: c_f = -3 N s/m ...``."""
    src = g.source
    for k, v in g.params.items():
        check_param_value(k, v, f"{src}: [params].{k}")
    for k, vals in g.axes.items():
        if k in PARAM_INFO:
            for i, v in enumerate(vals):
                check_param_value(k, v, f"{src}: [axes].{k}[{i}]")
    for k, v in g.fixed.items():
        if k in PARAM_INFO:
            check_param_value(k, v, f"{src}: [fixed].{k}")
    for i, pt in enumerate(g.points):
        for k, v in pt.items():
            if k in PARAM_INFO:
                check_param_value(k, v, f"{src}: [[points]] #{i + 1}.{k}")
    for i, (_, vals) in enumerate(g.variations):
        for k, v in vals.items():
            check_param_value(k, v, f"{src}: [[variations]] #{i + 1}.{k}")


def _validate_grid(g: Grid) -> None:
    _check_settings(g)
    _check_names(g)
    _check_variations(g)
    _check_points(g)
    _check_param_values(g)
    n = g.n_points
    if n > MAX_POINTS:
        raise _err(g.source, f"{n} points is more than the {MAX_POINTS} a sweep accepts")


# --------------------------------------------------------------------------- TOML


def _sweep_table(data: Mapping, source: str) -> Mapping:
    """The ``[sweep]`` table, after checking the section names and its keys."""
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
    return sw


def _table(data: Mapping, name: str, source: str) -> Mapping:
    t = data.get(name, {})
    if not isinstance(t, Mapping):
        raise _err(source, f"[{name}] must be a table")
    return t


def _array_of_tables(data: Mapping, name: str, source: str) -> list:
    v = data.get(name, [])
    if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
        raise _err(source, f"[[{name}]] must be an array of tables")
    return v


def _read_points(data: Mapping, source: str) -> list[dict]:
    points = []
    for i, pt in enumerate(_array_of_tables(data, "points", source)):
        where = f"{source}: [[points]] #{i + 1}"
        for k in pt:
            _check_input_name(where, k)
        points.append({k: _number(f"{where}.{k}", v) for k, v in pt.items()})
    return points


def _read_variations(data: Mapping, source: str) -> list[tuple[str, dict]]:
    variations = []
    for i, var in enumerate(_array_of_tables(data, "variations", source)):
        where = f"{source}: [[variations]] #{i + 1}"
        var = dict(var)
        name = var.pop("name", None)
        if not isinstance(name, str) or not name.strip():
            raise _err(where, "needs a name = \"...\"")
        variations.append((name, {k: _number(f"{where}.{k}", v) for k, v in var.items()}))
    return variations


def grid_from_dict(data: Mapping, source: str = "grid") -> Grid:
    """A :class:`Grid` from the parsed TOML tables (format in ``docs/SWEEP.md``).

    **Arguments:** `data`, the tables (``[sweep]``, ``[params]``, ``[axes]``, ``[fixed]``,
    ``[[points]]``, ``[[variations]]``; inputs in the thesis's units, parameters in SI,
    ``dt_us`` in us); `source`, the name errors carry (the file's path).

    **Returns:** the :class:`Grid`; raises :class:`epvajax.EpvaError` (one line) otherwise.
    """
    sw = _sweep_table(data, source)
    axes = {}
    for k, spec in _table(data, "axes", source).items():
        _check_input_name(f"{source}: [axes]", k)
        axes[k] = _axis_values(f"{source}: [axes].{k}", spec)
    fixed = {k: _number(f"{source}: [fixed].{k}", v)
             for k, v in _table(data, "fixed", source).items()}
    params = {k: _number(f"{source}: [params].{k}", v)
              for k, v in _table(data, "params", source).items()}
    points = _read_points(data, source)
    variations = _read_variations(data, source)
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
    """Read a grid from a TOML file (``tomllib``; format in ``docs/SWEEP.md``).

    **Arguments:** `path`, the file. **Returns:** the :class:`Grid`. Errors are one line
    naming the file (:class:`epvajax.EpvaError`); a missing file raises ``OSError``.
    """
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


def as_grid(grid) -> Grid:
    """A :class:`Grid` from a Grid, a mapping (parsed TOML) or a path to a TOML file."""
    if isinstance(grid, (str, os.PathLike)):
        return load_grid(grid)
    if isinstance(grid, Mapping):
        return grid_from_dict(grid)
    if not isinstance(grid, Grid):
        raise EpvaError(f"grid must be a Grid, a mapping or a TOML path, got {type(grid).__name__}")
    return grid


# --------------------------------------------------------------------------- expansion


@dataclasses.dataclass
class PointTable:
    """The expanded grid: one entry per point, in the thesis's units (inputs) and SI (params).

    **Fields:** `n` (points); `variation` (object array of names); `inputs` (the
    :data:`OP_INPUTS` columns: supply and oil psi gauge, period ms, rpm, duty, lag ms; NaN
    where an invalid point does not give them); `param_columns` (SI parameters that vary or
    are set by the grid); `valid` (bool); `reason` (object array, ``''`` where valid).
    """

    n: int
    variation: np.ndarray  # object (str)
    inputs: dict[str, np.ndarray]  # supply_psi, oil_psi, period_ms, rpm, duty, lag_ms
    param_columns: dict[str, np.ndarray]  # parameters that vary or are set by the grid
    valid: np.ndarray  # bool
    reason: np.ndarray  # object (str), '' where valid


def _grid_rows(grid: Grid, variations) -> list[tuple[str, dict]]:
    """``(variation, inputs)`` of every point: per variation, the product then the points."""
    base_points = []
    if grid.axes:
        names = list(grid.axes)
        for combo in itertools.product(*(grid.axes[k] for k in names)):
            base_points.append(dict(zip(names, combo)))
    base_points.extend(dict(p) for p in grid.points)
    rows = []
    for vname, vvals in variations:
        for bp in base_points:
            row = dict(grid.fixed)
            row.update(bp)
            row.update(vvals)
            rows.append((vname, row))
    return rows


def _param_names(grid: Grid, variations) -> list[str]:
    """Parameters the grid sets or varies, in :data:`epvajax.PARAM_NAMES` order."""
    return sorted(
        set(grid.params)
        | {k for k in grid.axes if k in PARAM_INFO}
        | {k for p in grid.points for k in p if k in PARAM_INFO}
        | {k for _, v in variations for k in v}
        | {k for k in grid.fixed if k in PARAM_INFO},
        key=PARAM_NAMES.index,
    )


def _operating_inputs(row: Mapping) -> dict[str, float]:
    """The :data:`OP_INPUTS` of one point, checked by :class:`epvajax.OperatingPoint`.

    The period comes from ``period_ms`` or ``rpm`` (period = 120 / rpm s); ``rpm`` is
    recomputed from the period. Raises ``ValueError`` for an input the model cannot take.
    """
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
    values = {k: d[k] for k in ("supply_psi", "oil_psi", "period_ms", "duty", "lag_ms")}
    values["rpm"] = 120.0 / (period_ms * MS)
    return values


def _check_relations(grid: Grid, base_dict: dict, pcols: dict, var) -> None:
    """The relations between parameters (:data:`epvajax.PARAM_RELATIONS`) hold at every
    point where the grid sets one of their parameters; the error names the grid, the row
    and the values."""
    for rel in PARAM_RELATIONS:
        involved = (rel.name, *rel.needs)
        if not any(n in pcols for n in involved):
            continue
        values = {n: np.asarray(pcols[n] if n in pcols else base_dict[n], dtype=float)
                  for n in involved}
        ok = np.broadcast_to(np.asarray(rel.holds(values)), var.shape)
        if ok.all():
            continue
        i = int(np.argmin(ok))
        shown = ", ".join(
            f"{n} = {float(np.broadcast_to(values[n], var.shape)[i]):.6g}"
            + ("" if PARAM_INFO[n].unit == "-" else f" {PARAM_INFO[n].unit}")
            for n in involved)
        raise _err(grid.source, f"row {i + 1} (variation {var[i]!r}): {rel.text} does not "
                                f"hold: {shown} ({rel.reason})")


def expand(grid: Grid, base: Params) -> PointTable:
    """Expand a grid to its points; invalid operating points are flagged, not raised.

    **Arguments:** `grid`; `base`, the :class:`epvajax.Params` the grid's ``[params]``,
    parameter axes and variations apply to. **Returns:** the :class:`PointTable`, in grid
    order (per variation: the product of axes, last axis fastest, then the points).
    **Raises:** :class:`epvajax.EpvaError` where `base` is invalid, or where a point's
    parameters break a relation between parameters (e.g. ``r2 > r1``).
    """
    check_params(base, f"{grid.source}: base parameters")
    variations = grid.variations or (("base", {}),)
    base_dict = params_to_dict(base)
    base_dict.update(grid.params)
    param_names = _param_names(grid, variations)
    rows = _grid_rows(grid, variations)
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
            values = _operating_inputs(row)
        except ValueError as e:
            valid[i] = False
            reason[i] = str(e).splitlines()[0]
            values = {k: row[k] for k in OP_INPUTS if k in row}
        for k, v in values.items():
            cols[k][i] = v
    _check_relations(grid, base_dict, pcols, var)
    return PointTable(n, var, cols, pcols, valid, reason)


def drives_and_params(table: PointTable, base: Params, idx: np.ndarray):
    """The SI :class:`epvajax.Drive` and :class:`epvajax.Params` batches of points ``idx``.

    Supply and oil pressure psi gauge -> Pa absolute, period, on-time (duty x period) and
    lag ms -> s; parameters from the table's columns, the others from `base`. Every leaf
    has the leading axis ``len(idx)``. **Returns:** ``(params, drive)``.
    """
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
