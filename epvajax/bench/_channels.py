"""Channel maps: which channel of a recording file is which :class:`Recording` field.

A file read by any reader becomes a :class:`Table` (its channels by name, as raw values,
with the units the file states and the time axis of each), and :func:`assemble` turns a
table into a checked recording, through :func:`epvajax.bench.recording_from_arrays`, with a
:class:`ChannelMap` (a small TOML file, :func:`read_channel_map`, docs/FORMATS.md) or, with
none, by the bench CSV's naming convention (``time_s``, ``lift_mm``, ``supply_pa``, ...:
the unit is in the name, pressures gauge).

Every bad map is one :class:`epvajax.EpvaError` line naming the map file and the key; a
mapped channel that the file lacks names the map, the key, the channel and the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import tomllib
from collections.abc import Callable
from typing import Any

import numpy as np

from .._errors import EpvaError
from .._params import PRESETS
from ..units import P_ATM
from ._arrays import OPTIONAL_FIELDS, Recording, recording_from_arrays
from ._units import QUANTITY, UNITS, factor, parse_file_unit, units_of

#: The bench CSV's naming convention: channel name -> (Recording field, unit); pressures
#: gauge. ``cycle`` is an optional cycle index, checked against the split by ``sol1_cmd``.
CONVENTION = {
    "time_s": ("t", "s"),
    "lift_m": ("lift", "m"),
    "lift_mm": ("lift", "mm"),
    "sol1_cmd": ("sol1_cmd", "1"),
    "sol2_cmd": ("sol2_cmd", "1"),
    "sol1_current_a": ("sol1_current", "A"),
    "sol2_current_a": ("sol2_current", "A"),
    "supply_pa": ("supply", "Pa"),
    "oil_pa": ("oil", "Pa"),
    "chamber_pa": ("chamber", "Pa"),
    "cylinder_pa": ("cylinder", "Pa"),
    "cycle": ("cycle", "1"),
}

#: Map section -> Recording field.
SECTIONS = {"time": "t", "lift": "lift", "sol1_cmd": "sol1_cmd", "sol2_cmd": "sol2_cmd",
            **{f: f for f in OPTIONAL_FIELDS}}
_REQUIRED_SECTIONS = ("lift", "sol1_cmd", "sol2_cmd")
_KEYS = {
    "time": ("channel", "unit", "sample_rate_hz"),
    "length": ("channel", "unit", "scale", "offset"),
    "command": ("channel", "unit", "scale", "offset", "threshold"),
    "current": ("channel", "unit", "scale", "offset"),
    "pressure": ("channel", "unit", "scale", "offset", "reference"),
}
#: Metadata keys of a map checked for range: key -> (low, high, low inclusive).
_META_RANGES = {
    "supply_psi": (0.0, 300.0, False), "oil_psi": (0.0, 300.0, True),
    "period_ms": (0.0, math.inf, False), "duty": (0.0, 1.0, False),
    "lag_ms": (0.0, math.inf, True), "sample_rate_hz": (0.0, math.inf, False),
}
#: At most this many ignored channels are named in the note on stderr.
_MAX_LISTED = 20


@dataclasses.dataclass(frozen=True)
class Spec:
    """Where one field comes from: the file's ``channel``, its ``unit``, ``value = raw *
    scale + offset`` in that unit, a command's ``threshold`` (``value > threshold`` is on),
    a pressure's ``reference`` (``"gauge"`` or ``"absolute"``), and ``key`` (how messages
    name it)."""

    field: str
    channel: str
    unit: str
    scale: float = 1.0
    offset: float = 0.0
    threshold: float | None = None
    reference: str = "gauge"
    key: str = ""


@dataclasses.dataclass(frozen=True)
class ChannelMap:
    """A parsed channel map (:func:`read_channel_map`).

    **Fields:** `path` (the map file), `specs` (Recording field -> :class:`Spec`: lift,
    commands, and any currents and pressures), `time` (the time channel's :class:`Spec`, or
    ``None`` for the file's own time axis), `sample_rate_hz` (a rate that makes the time axis
    instead, or ``None``), `metadata` (defaults for the recording's metadata; the file's own
    metadata wins).
    """

    path: str
    specs: dict
    time: Spec | None
    sample_rate_hz: float | None
    metadata: dict


@dataclasses.dataclass
class Table:
    """A recording file as read, before any unit or name is applied.

    ``values``: raw values by channel name, in file order (arrays, or a CSV's cells);
    ``units``: the units the file states (non-empty only); ``base``: the time base of each
    channel (``axes`` key; one base unless the file has several rasters); ``axes``: time
    base -> ``(name, times, stated unit)``; ``meta``: the file's metadata; ``first_line``:
    a CSV's line of sample 0; ``number``: raw values -> float64 array (with the format's
    message for a non-number); ``what``: ``"column"`` or ``"channel"``; ``ambiguous``: names
    given to several channels (unusable).
    """

    source: str
    values: dict
    units: dict = dataclasses.field(default_factory=dict)
    base: dict = dataclasses.field(default_factory=dict)
    axes: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
    first_line: int | None = None
    number: Callable[[str, Any], np.ndarray] | None = None
    what: str = "channel"
    ambiguous: set = dataclasses.field(default_factory=set)

    def numbers(self, name: str) -> np.ndarray:
        """The channel's raw values as float64."""
        raw = self.values[name]
        if self.number is not None:
            return self.number(name, raw)
        a = np.asarray(raw)
        if a.dtype.kind not in "biuf":
            raise EpvaError(f"{self.source}: {self.what} {name!r}: values are not numbers "
                            f"({a.dtype})")
        return a.astype(np.float64).ravel()


# ----------------------------------------------------------------------------- the map file


class _MapError:
    """Raises one-line errors that name the map file and the key."""

    def __init__(self, path):
        self.path = path

    def __call__(self, msg):
        raise EpvaError(f"{self.path}: {msg}")


def _number(fail, where, v, *, positive=False, nonzero=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        fail(f"{where} must be a number, got {v!r}")
    if not math.isfinite(v):
        fail(f"{where} = {v!r} is not finite")
    if positive and v <= 0:
        fail(f"{where} = {v!r} must be > 0")
    if nonzero and v == 0:
        fail(f"{where} = {v!r} must not be 0")
    return float(v)


def _check_keys(fail, section, table, allowed):
    for k in table:
        if k not in allowed:
            fail(f"[{section}] unknown key {k!r}; allowed: {', '.join(allowed)}")


def _unit(fail, section, table, quantity, default=None):
    u = table.get("unit", default)
    if u is None:
        fail(f"[{section}] needs a unit ({', '.join(units_of(quantity))})")
    if not isinstance(u, str) or u not in UNITS or UNITS[u][0] != quantity:
        fail(f"[{section}] unit = {u!r}: unknown unit; allowed for a {quantity}: "
             f"{', '.join(units_of(quantity))}")
    return u


def _channel_name(fail, section, table):
    ch = table.get("channel")
    if ch is None:
        fail(f"[{section}] needs channel = \"<name of the channel in the file>\"")
    if not isinstance(ch, str) or not ch.strip():
        fail(f"[{section}] channel must be a non-empty text, got {ch!r}")
    return ch


def _spec(fail, section, table) -> Spec:
    """One channel section of the map as a :class:`Spec`."""
    field = SECTIONS[section]
    quantity = QUANTITY[field]
    _check_keys(fail, section, table, _KEYS[quantity])
    kw = {}
    for k in ("scale", "offset", "threshold"):
        if k in table:
            kw[k] = _number(fail, f"[{section}] {k}", table[k], nonzero=(k == "scale"))
    if "reference" in table:
        if table["reference"] not in ("gauge", "absolute"):
            fail(f"[{section}] reference = {table['reference']!r}: choose 'gauge' or 'absolute'")
        kw["reference"] = table["reference"]
    unit = _unit(fail, section, table, quantity, "1" if quantity == "command" else None)
    return Spec(field, _channel_name(fail, section, table), unit, key=f"[{section}]", **kw)


def _time_section(fail, table):
    """``[time]``: ``(Spec or None, sample_rate_hz or None)``."""
    _check_keys(fail, "time", table, _KEYS["time"])
    if "sample_rate_hz" in table:
        if "channel" in table or "unit" in table:
            fail("[time] give either channel (and unit) or sample_rate_hz, not both")
        return None, _number(fail, "[time] sample_rate_hz", table["sample_rate_hz"],
                             positive=True)
    unit = _unit(fail, "time", table, "time", "s")
    return Spec("t", _channel_name(fail, "time", table), unit, key="[time]"), None


def _map_metadata(fail, table) -> dict:
    """``[metadata]``: the known keys checked (finite, in range; a known preset)."""
    meta = {}
    for k, v in table.items():
        if k in _META_RANGES:
            lo, hi, incl = _META_RANGES[k]
            x = _number(fail, f"[metadata] {k}", v)
            if not ((lo <= x if incl else lo < x) and x <= hi):
                left = "[" if incl else "("
                fail(f"[metadata] {k} = {v!r} is out of range {left}{lo:g}, {hi:g}]")
        elif k == "cycles" and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            fail(f"[metadata] cycles = {v!r} must be a whole number >= 1")
        elif k == "preset" and v not in PRESETS:
            fail(f"[metadata] preset = {v!r}: unknown preset; valid presets: "
                 f"{', '.join(PRESETS)}")
        try:
            json.dumps(v)
        except (TypeError, ValueError):
            fail(f"[metadata] {k} = {v!r}: only text, numbers, booleans, arrays and tables")
        meta[k] = v
    return meta


def _parse_map(fail, doc: dict, path: str) -> ChannelMap:
    allowed = (*SECTIONS, "metadata")
    for sec, table in doc.items():
        if sec not in allowed:
            fail(f"unknown section [{sec}]; allowed: {', '.join(allowed)}")
        if not isinstance(table, dict):
            fail(f"{sec} must be a section [{sec}], got {table!r}")
    for sec in _REQUIRED_SECTIONS:
        if sec not in doc:
            fail(f"missing section [{sec}] (with channel = \"<name in the file>\")")
    specs = {SECTIONS[s]: _spec(fail, s, t) for s, t in doc.items() if s in SECTIONS
             and s != "time"}
    tspec, rate = _time_section(fail, doc["time"]) if "time" in doc else (None, None)
    seen = {}
    for s in ([tspec] if tspec else []) + list(specs.values()):
        if s.channel in seen:
            fail(f"{s.key} channel {s.channel!r} is already mapped by {seen[s.channel]}")
        seen[s.channel] = s.key
    return ChannelMap(path, specs, tspec, rate, _map_metadata(fail, doc.get("metadata", {})))


def read_channel_map(path) -> ChannelMap:
    """Read and check a channel map (a TOML file; the format is in docs/FORMATS.md).

    **Arguments:** `path`: the map file.

    **Returns:** a :class:`ChannelMap`.

    Raises :class:`epvajax.EpvaError`, one line naming the map file and the key, on a
    missing or unreadable file, invalid TOML, an unknown section or key, an unknown unit, a
    number that is not finite or out of range, a missing required section (``[lift]``,
    ``[sol1_cmd]``, ``[sol2_cmd]``) or a channel mapped twice.
    """
    path = os.fspath(path)
    fail = _MapError(path)
    if not os.path.isfile(path):
        fail("no such channel map file" if not os.path.exists(path) else
             "is a directory, not a channel map file")
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        fail(f"not valid TOML ({' '.join(str(e).split())})")
    except (OSError, UnicodeDecodeError) as e:
        fail(f"cannot read the channel map ({e})")
    return _parse_map(fail, doc, path)


# ----------------------------------------------------------------------------- sidecar

#: File name endings a JSON sidecar replaces (``run.mat`` -> ``run.json``).
_SUFFIXES = (".csv.gz", ".csv", ".mat", ".mf4", ".mdf")


def sidecar_path(path: str) -> str:
    """The JSON sidecar of a recording file: the same name ending ``.json``."""
    for ext in _SUFFIXES:
        if path.lower().endswith(ext):
            return path[: -len(ext)] + ".json"
    return path + ".json"


def read_sidecar(path: str, meta: dict) -> dict:
    """``meta`` with the keys of ``path``'s JSON sidecar, where there is one; a key given in
    both must agree."""
    side = sidecar_path(path)
    if not os.path.isfile(side):
        return meta
    try:
        with open(side, encoding="utf-8") as f:
            extra = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpvaError(f"{side}: not a readable JSON sidecar ({e})") from None
    if not isinstance(extra, dict):
        raise EpvaError(f"{side}: JSON sidecar must be an object of key: value")
    meta = dict(meta)
    for key, val in extra.items():
        if key in meta and meta[key] != val:
            raise EpvaError(f"{side}: metadata {key!r} = {val!r} contradicts {meta[key]!r} "
                            f"in {path}")
        meta[key] = val
    return meta


# ----------------------------------------------------------------------------- convention


def _convention(table: Table) -> tuple[dict, Spec | None]:
    """Specs for a file whose channels are named as the bench CSV's columns."""
    src, what = table.source, table.what
    lifts = [n for n in ("lift_m", "lift_mm") if n in table.values]
    if len(lifts) > 1:
        raise EpvaError(f"{src}: give one lift {what}, 'lift_m' or 'lift_mm', not both")
    needed = ["lift_m' or 'lift_mm"] if not lifts else []
    needed += [n for n in ("sol1_cmd", "sol2_cmd") if n not in table.values]
    if needed:
        raise EpvaError(
            f"{src}: missing required {what} '{needed[0]}' (name the {what}s as the bench "
            f"CSV's, or give a channel map: --channels MAP.toml, docs/FORMATS.md); has: "
            f"{_listing(list(table.values))}"
        )
    specs, tspec = {}, None
    for name in table.values:
        if name in CONVENTION:
            field, unit = CONVENTION[name]
            s = Spec(field, name, unit, key=f"{what} {name!r}")
            if field == "t":
                tspec = s
            else:
                specs[field] = s
    return specs, tspec


def _listing(names: list[str]) -> str:
    shown = ", ".join(names[:_MAX_LISTED])
    more = len(names) - _MAX_LISTED
    return shown + (f" (and {more} more)" if more > 0 else "")


# ----------------------------------------------------------------------------- assembling


def _missing(table: Table, chmap: ChannelMap | None, spec: Spec):
    if chmap is None:
        raise EpvaError(f"{table.source}: no {table.what} {spec.channel!r}")
    raise EpvaError(
        f"{chmap.path}: {spec.key} channel {spec.channel!r} is not a {table.what} of "
        f"{table.source} (it has: {_listing(list(table.values))})"
    )


def _axis_of(table: Table, base) -> tuple[str, np.ndarray, str] | None:
    return table.axes.get(base)


def _check_present(table: Table, specs: dict, tspec: Spec | None, chmap) -> None:
    lift_base = table.base.get(specs["lift"].channel, 0)
    for s in ([tspec] if tspec else []) + list(specs.values()):
        axis = _axis_of(table, lift_base)
        if s.field == "t" and axis is not None and s.channel == axis[0]:
            continue
        if s.channel not in table.values:
            _missing(table, chmap, s)
        if s.channel in table.ambiguous:
            raise EpvaError(f"{table.source}: several channels are named {s.channel!r}; "
                            "cannot tell which one is meant")


def _check_unit(table: Table, s: Spec, stated: str, chmap) -> None:
    """The unit the file states for ``s.channel`` agrees with the spec's."""
    unit, ref = parse_file_unit(stated)
    if unit is None and QUANTITY[s.field] == "command":
        return  # a command's unit is free text in many files ("on/off", "bool")
    by = f"{chmap.path} {s.key}" if chmap is not None else "the bench CSV names"
    if unit != s.unit:
        raise EpvaError(f"{table.source}: {table.what} {s.channel!r} has unit {stated!r} in "
                        f"the file; expected {s.unit!r} ({by})")
    if ref is not None and QUANTITY[s.field] == "pressure" and ref != s.reference:
        raise EpvaError(f"{table.source}: {table.what} {s.channel!r} is {ref} in the file "
                        f"({stated!r}); expected {s.reference} ({by})")


def _check_units(table: Table, specs: dict, tspec: Spec | None, chmap) -> None:
    """Every used channel's stated unit (and the time axis's) agrees with its spec."""
    checks = [(s, table.units.get(s.channel, "")) for s in specs.values() if s.field != "cycle"]
    axis = _axis_of(table, table.base.get(specs["lift"].channel, 0))
    if tspec is not None and tspec.channel in table.values:
        checks.append((tspec, table.units.get(tspec.channel, "")))
    elif axis is not None:  # the file's own time axis, in the map's time unit or s
        unit = tspec.unit if tspec is not None else "s"
        key = tspec.key if tspec is not None else "the time axis"
        checks.append((Spec("t", axis[0], unit, key=key), axis[2]))
    for s, stated in checks:
        if str(stated).strip():
            _check_unit(table, s, str(stated), chmap)


def _note_extras(table: Table, used: set, chmap) -> None:
    """One line on stderr naming the file's channels that nothing uses."""
    extra = [n for n in table.values if n not in used]
    if extra:
        why = "not in the channel map" if chmap is not None else "not named as bench CSV columns"
        print(f"epvajax: {table.source}: ignoring {len(extra)} {table.what}"
              f"{'s' if len(extra) > 1 else ''} {why}: {_listing(extra)}", file=sys.stderr)


def _hold(tb: np.ndarray, x: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """Zero-order hold of ``x`` (at times ``tb``) at times ``t0``."""
    idx = np.clip(np.searchsorted(tb, t0, side="right") - 1, 0, x.size - 1)
    return x[idx]


def _resample(table: Table, raw: dict, specs: dict, lift_base) -> tuple[dict, np.ndarray]:
    """Channels of several time bases onto the lift's, over the span they all cover
    (linear interpolation; zero-order hold for commands)."""
    names = {s.channel: s for s in specs.values()}
    bases = {table.base.get(n, 0) for n in names}
    for b in bases:
        tb = table.axes[b][1]
        if tb.size < 2 or np.any(np.diff(tb) <= 0):
            n = next(n for n in names if table.base.get(n, 0) == b)
            raise EpvaError(f"{table.source}: the time base of channel {n!r} is not "
                            "strictly increasing")
    lo = max(table.axes[b][1][0] for b in bases)
    hi = min(table.axes[b][1][-1] for b in bases)
    t0 = table.axes[lift_base][1]
    keep = (t0 >= lo) & (t0 <= hi)
    if keep.sum() < 2:
        raise EpvaError(f"{table.source}: the channels' time bases do not overlap")
    t0 = t0[keep]
    out = {}
    for field, x in raw.items():
        b = table.base.get(specs[field].channel, 0)
        tb = table.axes[b][1]
        if b == lift_base:
            out[field] = x[keep]
        elif QUANTITY.get(field) == "command" or field == "cycle":
            out[field] = _hold(tb, x, t0)
        else:
            out[field] = np.interp(t0, tb, x)
    others = sorted(n for n in names if table.base.get(n, 0) != lift_base)
    print(f"epvajax: {table.source}: channels on several time bases; resampled "
          f"{', '.join(others)} onto the time base of lift channel "
          f"{specs['lift'].channel!r} ({t0.size} samples)", file=sys.stderr)
    return out, t0


def _to_si(s: Spec, x: np.ndarray) -> np.ndarray:
    """Raw values -> the field in SI (pressures absolute; commands 0/1 past a threshold)."""
    if s.scale != 1.0 or s.offset != 0.0:
        x = x * s.scale + s.offset
    if s.field == "cycle":
        return x
    if QUANTITY[s.field] == "command":
        if s.threshold is None:
            return x
        return np.where(np.isfinite(x), (x > s.threshold).astype(np.float64), x)  # NaN stays
    f = factor(s.unit)
    if f != 1.0:
        x = x * f
    if QUANTITY[s.field] == "pressure" and s.reference == "gauge":
        x = x + P_ATM
    return x


def _time(table, chmap, tspec, raw_t, axis_t, n):
    """The time axis (s) and its name: a rate's, a time channel's, or the file's axis."""
    if chmap is not None and chmap.sample_rate_hz is not None:
        return np.arange(n) / chmap.sample_rate_hz, "time"
    if tspec is not None and raw_t is not None:
        return _to_si(tspec, raw_t), tspec.channel
    if axis_t is not None:
        return axis_t[1] * factor(tspec.unit if tspec else "s"), axis_t[0]
    if chmap is not None:
        raise EpvaError(f"{chmap.path}: no [time] section, and {table.source} has no time "
                        "axis: give [time] channel = \"...\" (and unit) or sample_rate_hz")
    raise EpvaError(f"{table.source}: missing required {table.what} 'time_s'")


def assemble(table: Table, chmap: ChannelMap | None = None) -> tuple[Recording, dict]:
    """The checked recording of ``table``, by ``chmap`` or (``None``) by the bench CSV's
    naming convention; the file's metadata over the map's ``[metadata]`` defaults."""
    specs, tspec = (dict(chmap.specs), chmap.time) if chmap is not None else _convention(table)
    _check_present(table, specs, tspec, chmap)
    _check_units(table, specs, tspec, chmap)
    lift_base = table.base.get(specs["lift"].channel, 0)
    axis = _axis_of(table, lift_base)
    t_is_channel = tspec is not None and tspec.channel in table.values
    used = {s.channel for s in specs.values()} | ({tspec.channel} if t_is_channel else set())
    _note_extras(table, used, chmap)
    if t_is_channel:
        specs["t"] = tspec
    raw = {f: table.numbers(s.channel) for f, s in specs.items()}
    meta = {**(chmap.metadata if chmap is not None else {}), **table.meta}
    if len({table.base.get(s.channel, 0) for s in specs.values()}) > 1:
        raw, t_axis = _resample(table, raw, specs, lift_base)
        axis = (axis[0], t_axis, axis[2])
        meta["resampled_onto"] = specs["lift"].channel
    t, t_name = _time(table, chmap, tspec, raw.pop("t", None), axis, raw["lift"].size)
    arrays = {f: _to_si(specs[f], x) for f, x in raw.items()}
    names = {f: s.channel for f, s in specs.items()}
    names["t"] = t_name
    return recording_from_arrays(
        t, arrays.pop("lift"), arrays.pop("sol1_cmd"), arrays.pop("sol2_cmd"),
        source=table.source, metadata=meta, cycle=arrays.pop("cycle", None), names=names,
        lift_unit=specs["lift"].unit, first_line=table.first_line, **arrays,
    )
