"""A bench recording from arrays: the one validating constructor every reader goes through.

:func:`recording_from_arrays` takes the channels in SI units (absolute pressures) and checks
what a recording must satisfy, whatever file it came from: equal lengths, finite values,
time strictly increasing, commands 0 or 1, a lift that can be a valve lift in the unit it
was recorded in, the cycle split (a new cycle at each rising edge of ``sol1_cmd``, Fig 2.6)
and a ``cycle`` channel's agreement with it, the metadata (numbers finite; period, duty,
lag, sample rate, cycle count and supply pressure consistent with the data), and the
operating point. Each failure is one :class:`epvajax.EpvaError` line naming the source, the
channel and the sample (0-based index, or the 1-based line of a CSV file).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._errors import EpvaError
from .._operating import OperatingPoint
from ..units import MM, MS, P_ATM, PSI
from ._units import UNITS, factor

#: The optional channels of a :class:`Recording`, by field name (currents in A, pressures in
#: Pa absolute).
OPTIONAL_FIELDS = ("sol1_current", "sol2_current", "supply", "oil", "chamber", "cylinder")
#: The required channels, by field name.
REQUIRED_FIELDS = ("t", "lift", "sol1_cmd", "sol2_cmd")

#: Largest |lift| a poppet valve can show, m (intake lifts are ~10 mm; offsets a few mm).
MAX_LIFT = 30e-3
#: Below this largest |lift| (mm) a lift recorded in mm (or a smaller unit) is really in a
#: larger unit.
MIN_LIFT_SWING_MM = 0.05

#: Metadata keys that must be finite numbers.
NUMERIC_META = ("supply_psi", "oil_psi", "period_ms", "duty", "lag_ms", "sample_rate_hz")


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """A bench recording in SI units (host-side NumPy arrays, one entry per sample).

    Made by the readers (:func:`epvajax.bench.read_recording`,
    :func:`epvajax.bench.read_bench_csv`) and :func:`epvajax.bench.recording_from_arrays`,
    which check it; constructing one directly checks nothing.

    **Fields:**

    - `t`: time, s, strictly increasing.
    - `lift`: measured valve lift, m (positive = open).
    - `sol1_cmd`, `sol2_cmd`: solenoid commands, 0.0 or 1.0.
    - `cycle`: integer cycle index of each sample (0, 1, ...; -1 before the first cycle).
    - `op`: the nominal :class:`epvajax.OperatingPoint` (from the metadata and commands).
    - `sol1_current`, `sol2_current` (A), `supply`, `oil`, `chamber`, `cylinder` (Pa
      absolute): optional channels, ``None`` where not recorded.
    - `source`: where it came from (a file name), used in messages.
    """

    t: np.ndarray
    lift: np.ndarray
    sol1_cmd: np.ndarray
    sol2_cmd: np.ndarray
    cycle: np.ndarray
    op: OperatingPoint
    sol1_current: np.ndarray | None = None
    sol2_current: np.ndarray | None = None
    supply: np.ndarray | None = None
    oil: np.ndarray | None = None
    chamber: np.ndarray | None = None
    cylinder: np.ndarray | None = None
    source: str = "<recording>"

    @property
    def n_samples(self) -> int:
        """The number of samples."""
        return int(self.t.shape[0])

    @property
    def n_cycles(self) -> int:
        """The number of cycles (0 when no sample is in a cycle)."""
        return int(self.cycle.max()) + 1 if self.cycle.size and self.cycle.max() >= 0 else 0

    @property
    def dt(self) -> float:
        """The median sample period, s."""
        return float(np.median(np.diff(self.t))) if self.n_samples > 1 else float("nan")

    def cycle_slices(self) -> list[slice]:
        """One ``slice`` of sample indices per cycle, in order."""
        out = []
        for k in range(self.n_cycles):
            idx = np.flatnonzero(self.cycle == k)
            out.append(slice(int(idx[0]), int(idx[-1]) + 1))
        return out

    def channels(self) -> dict[str, np.ndarray]:
        """The optional channels that are present, by Recording field name."""
        return {n: getattr(self, n) for n in OPTIONAL_FIELDS if getattr(self, n) is not None}


def split_cycles(sol1_cmd: np.ndarray) -> np.ndarray:
    """Cycle index of each sample: a new cycle at each rising edge of solenoid 1.

    The first sample counts as a rising edge when ``sol1_cmd[0]`` is on. Samples before the
    first edge get -1.
    """
    on = np.asarray(sol1_cmd) > 0.5
    rising = on & ~np.concatenate([[False], on[:-1]])
    return np.cumsum(rising) - 1


# ----------------------------------------------------------------------------- origin


@dataclasses.dataclass(frozen=True)
class _Origin:
    """How messages name things: the source, each field's channel name, the lift's unit,
    and (for a CSV file) the line of sample 0."""

    source: str
    names: dict
    lift_unit: str
    first_line: int | None

    def fail(self, msg):
        raise EpvaError(f"{self.source}: {msg}")

    def at(self, k: int) -> str:
        """Where sample ``k`` is: a CSV line, else the sample index."""
        return f"sample {k}" if self.first_line is None else f"line {self.first_line + k}"

    def ch(self, field: str) -> str:
        """The field's channel, as the source names it."""
        kind = "channel" if self.first_line is None else "column"
        return f"{kind} {self.names.get(field, field)!r}"

    def name(self, field: str) -> str:
        return self.names.get(field, field)

    @property
    def convention(self) -> bool:
        """Whether the source is a bench CSV named by its convention (the unit in the
        column name), so that a fix is a new column name."""
        return self.first_line is not None and self.name("lift") in ("lift_m", "lift_mm")

    def lift_hint(self, too_big: bool) -> str:
        """What to change when the lift cannot be a lift in its unit."""
        if self.convention:
            if too_big:
                return " (is it in mm? name the column 'lift_mm')" if self.lift_unit == "m" else ""
            return " (name the column 'lift_m')"
        which = "smaller" if too_big else "larger"
        return f" (is it in a {which} unit than {self.lift_unit!r}? give the lift's unit in " \
            "the channel map)"


def _num(v) -> str:
    """A sample value as text (shortest form that shows it)."""
    return f"{float(v):.10g}"


# ----------------------------------------------------------------------------- checks


def _as_arrays(o: _Origin, arrays: dict) -> dict[str, np.ndarray]:
    """The channels as 1-D float64 arrays of one length, all finite."""
    out, n = {}, None
    for field, x in arrays.items():
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            o.fail(f"{o.ch(field)}: values are not numbers")
        if a.ndim != 1:
            o.fail(f"{o.ch(field)}: expected one value per sample, got shape {a.shape}")
        if n is None:
            n = a.size
        elif a.size != n:
            o.fail(f"{o.ch(field)} has {a.size} samples, {o.ch('t')} has {n}")
        bad = ~np.isfinite(a)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            o.fail(f"{o.at(k)}, {o.ch(field)}: value {_num(a[k])!r} is not finite")
        out[field] = a
    if not n:
        o.fail("no samples")
    return out


def _check_metadata(o: _Origin, meta: dict) -> None:
    """The metadata's numeric keys are finite numbers."""
    for key in NUMERIC_META:
        if key in meta:
            v = meta[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                o.fail(f"metadata {key!r} must be a finite number, got {v!r}")


def _check_time(o: _Origin, t: np.ndarray) -> np.ndarray:
    """Time strictly increases; returns its differences, s."""
    dtv = np.diff(t)
    if np.any(dtv <= 0):
        k = int(np.flatnonzero(dtv <= 0)[0]) + 1
        what = "repeats" if dtv[k - 1] == 0 else "goes backwards"
        unit = "" if o.first_line is not None else " s"
        o.fail(f"{o.at(k)}, {o.ch('t')}: time {_num(t[k])}{unit} {what}")
    return dtv


def _check_commands(o: _Origin, data: dict) -> None:
    """The solenoid commands hold only 0 and 1."""
    for c in ("sol1_cmd", "sol2_cmd"):
        bad = (data[c] != 0.0) & (data[c] != 1.0)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            o.fail(f"{o.at(k)}, {o.ch(c)}: {_num(data[c][k])!r} is not 0 or 1")


def _check_lift(o: _Origin, lift: np.ndarray) -> None:
    """The lift (m) is within :data:`MAX_LIFT`, and not so small that its unit is wrong."""
    scale = factor(o.lift_unit)
    big = np.abs(lift) > MAX_LIFT
    if big.any():
        k = int(np.flatnonzero(big)[0])
        o.fail(
            f"{o.at(k)}, {o.ch('lift')}: {_num(lift[k] / scale)} cannot be a valve lift "
            f"(|lift| > {MAX_LIFT / MM:g} mm){o.lift_hint(True)}"
        )
    peak_mm = float(np.max(np.abs(lift))) / MM
    if scale < 1.0 and peak_mm < MIN_LIFT_SWING_MM and lift.size > 1:
        looks = "metres" if o.convention else "a larger unit"
        o.fail(
            f"{o.ch('lift')}: largest |lift| is {peak_mm:.3g} mm; "
            f"the values look like {looks}{o.lift_hint(False)}"
        )


def _check_cycle(o: _Origin, cyc: np.ndarray, given: np.ndarray) -> None:
    """A ``cycle`` channel: whole numbers, differing from the split ``cyc`` by one constant
    over the cycles."""
    if np.any(given != np.round(given)):
        k = int(np.flatnonzero(given != np.round(given))[0])
        o.fail(f"{o.at(k)}, {o.ch('cycle')}: {_num(given[k])!r} is not an integer")
    valid = cyc >= 0
    shift = given[valid] - cyc[valid]
    if shift.size and np.any(shift != shift[0]):
        k = int(np.flatnonzero(valid)[np.flatnonzero(shift != shift[0])[0]])
        o.fail(f"{o.at(k)}, {o.ch('cycle')}: cycle {_num(given[k])} does not start at a "
               f"rising edge of {o.name('sol1_cmd')}")


# ----------------------------------------------------------------------------- timing


def _edges(on: np.ndarray):
    prev = np.concatenate([[False], on[:-1]])
    return np.flatnonzero(on & ~prev), np.flatnonzero(~on & prev)


def _infer_timing(o: _Origin, t, s1, s2):
    """Period, on-time and lag (s) from the commands, as medians over the cycles (``None``
    where the data cannot tell)."""
    r1, f1 = _edges(s1 > 0.5)
    r2, _ = _edges(s2 > 0.5)
    if r1.size == 0:
        o.fail(f"{o.ch('sol1_cmd')} never switches on: no cycle to read")
    if r2.size == 0:
        o.fail(f"{o.ch('sol2_cmd')} never switches on: no cycle to read")
    period = float(np.median(np.diff(t[r1]))) if r1.size > 1 else None
    ons = [t[f1[f1 > r][0]] - t[r] for r in r1 if np.any(f1 > r)]
    lags = [t[r2[r2 >= r][0]] - t[r] for r in r1 if np.any(r2 >= r)]
    return (period, float(np.median(ons)) if ons else None,
            float(np.median(lags)) if lags else None)


def _stated_or_inferred(o, meta, key, inferred_s, what, tol, missing):
    """A time (s): the metadata's ``key`` (ms; checked against ``inferred_s`` within ``tol``
    s where that is known), else ``inferred_s``; neither is an error (``missing``)."""
    if key in meta:
        given_ms = meta[key]
        if inferred_s is not None and abs(inferred_s - given_ms * MS) > tol:
            o.fail(f"metadata {key} = {given_ms:g} ms contradicts the {what} in the data "
                   f"({inferred_s / MS:.4g} ms)")
        return given_ms * MS
    if inferred_s is not None:
        return inferred_s
    o.fail(missing)


def _resolve_timing(o: _Origin, meta: dict, inferred: tuple, tol: float):
    """Period (s), duty (fraction) and lag (s): the metadata's where given (checked against
    the data within ``tol`` s), else ``inferred`` = ``(period, on_time, lag)``."""
    period, on_time, lag = inferred
    period_s = _stated_or_inferred(
        o, meta, "period_ms", period, "sol1_cmd period", tol,
        "only one cycle and no 'period_ms' metadata: cannot tell the period",
    )
    if "duty" in meta:
        if on_time is not None and abs(on_time - meta["duty"] * period_s) > tol:
            o.fail(f"metadata duty = {meta['duty']:g} contradicts the sol1_cmd on-time in the "
                   f"data ({on_time / period_s:.4g} of the period)")
        duty = float(meta["duty"])
    elif on_time is not None:
        duty = on_time / period_s
    else:
        o.fail("sol1_cmd never switches off and no 'duty' metadata: cannot tell the duty")
    lag_s = _stated_or_inferred(
        o, meta, "lag_ms", lag, "sol1-to-sol2 lag", tol,
        "sol2_cmd never follows sol1_cmd and no 'lag_ms' metadata: cannot tell the lag",
    )
    return period_s, duty, lag_s


def _check_sample_rate(o: _Origin, meta: dict, dtv: np.ndarray, dt: float) -> None:
    """The metadata's ``sample_rate_hz`` agrees with ``1 / dt`` (within 1 %)."""
    if "sample_rate_hz" in meta and dtv.size:
        rate = 1.0 / dt
        if abs(rate - meta["sample_rate_hz"]) > 0.01 * meta["sample_rate_hz"]:
            o.fail(f"metadata sample_rate_hz = {meta['sample_rate_hz']:g} contradicts "
                   f"{o.name('t')} ({rate:.6g} Hz)")


def _resolve_pressures(o: _Origin, meta: dict, data: dict):
    """Supply and oil pressure, psi gauge (oil ``None`` where not known): the metadata's
    ``supply_psi``/``oil_psi`` where given (supply checked against a supply channel), else
    the mean of the supply/oil channel."""
    supply = data.get("supply")
    if "supply_psi" in meta:
        supply_psi = float(meta["supply_psi"])
        if supply is not None:
            measured = float(np.mean(supply - P_ATM)) / PSI
            if abs(measured - supply_psi) > max(5.0, 0.2 * supply_psi):
                o.fail(f"metadata supply_psi = {supply_psi:g} contradicts {o.ch('supply')} "
                       f"(mean {measured:.4g} psi gauge)")
    elif supply is not None:
        supply_psi = float(np.mean(supply - P_ATM)) / PSI
    else:
        where = "a 'supply_pa' column" if o.convention else "a supply pressure channel"
        o.fail(f"no supply pressure: give 'supply_psi' metadata or {where}")
    oil_psi = meta.get("oil_psi")
    if oil_psi is None and "oil" in data:
        oil_psi = float(np.mean(data["oil"] - P_ATM)) / PSI
    return supply_psi, oil_psi


def _operating_point(o: _Origin, meta: dict, data: dict, dtv: np.ndarray):
    """The recording's :class:`OperatingPoint` from its metadata and commands (timing to
    within 1.5 sample periods), and the median sample period ``dt``, s."""
    inferred = _infer_timing(o, data["t"], data["sol1_cmd"], data["sol2_cmd"])
    dt = float(np.median(dtv)) if dtv.size else float("nan")
    tol = 1.5 * dt + 1e-9
    period_s, duty, lag_s = _resolve_timing(o, meta, inferred, tol)
    _check_sample_rate(o, meta, dtv, dt)
    supply_psi, oil_psi = _resolve_pressures(o, meta, data)
    try:
        op = OperatingPoint(
            supply_psi=supply_psi,
            period_ms=round(period_s / MS, 9),
            duty=round(duty, 9),
            lag_ms=round(lag_s / MS, 9),
            oil_psi=None if oil_psi is None else float(oil_psi),
        )
    except ValueError as e:
        o.fail(f"operating point: {e}")
    return op, dt


# ----------------------------------------------------------------------------- constructor


def recording_from_arrays(
    t,
    lift,
    sol1_cmd,
    sol2_cmd,
    *,
    source: str,
    metadata: dict | None = None,
    cycle=None,
    names: dict | None = None,
    lift_unit: str = "m",
    first_line: int | None = None,
    **channels,
) -> tuple[Recording, dict]:
    """A checked :class:`Recording` (and its completed metadata) from arrays in SI units.

    Every reader of :mod:`epvajax.bench` builds its recordings through this function, so a
    recording from a CSV, MAT or MDF file, or from arrays in a script, satisfies the same
    rules.

    **Arguments:**

    - `t` (s), `lift` (m, positive = open), `sol1_cmd`, `sol2_cmd` (0/1): one value per
      sample each.
    - `source`: what the data came from (a file name), the start of every message.
    - `metadata`: keys as the bench CSV's (``supply_psi``, ``oil_psi``, ``period_ms``,
      ``duty``, ``lag_ms``, ``sample_rate_hz``, ``cycles``, ``preset``, any other); given
      ones are checked against the data, missing ones inferred.
    - `cycle`: an optional cycle index per sample, checked against the split by
      ``sol1_cmd`` (it may differ from it by one constant).
    - `names`: the channel name in the source of each field (``{"lift": "Lift_um"}``), for
      messages; a field not named is called by its field name.
    - `lift_unit`: the unit the lift was recorded in (``"m"``, ``"mm"``, ``"um"``, ``"in"``):
      a largest |lift| over 30 mm, or, in a unit smaller than metres, under 0.05 mm, says
      the unit is wrong.
    - `first_line`: for a text file, the 1-based line of sample 0 (messages then name lines
      and columns instead of sample indices and channels).
    - `**channels`: the optional channels, by field name: ``sol1_current``,
      ``sol2_current`` (A), ``supply``, ``oil``, ``chamber``, ``cylinder`` (Pa absolute).

    **Returns:** ``(recording, metadata)``: the metadata completed with the operating point
    (``supply_psi``, ``oil_psi``, ``period_ms``, ``duty``, ``lag_ms``), ``cycles``,
    ``sample_rate_hz`` and ``lift_column`` (the lift's channel name).

    Raises :class:`epvajax.EpvaError`, one line naming the source, channel and sample, on
    any data that cannot be a bench recording.
    """
    unknown = sorted(set(channels) - set(OPTIONAL_FIELDS))
    if unknown:
        raise TypeError(f"unknown channel {unknown[0]!r}; optional channels: "
                        f"{', '.join(OPTIONAL_FIELDS)}")
    if lift_unit not in UNITS or UNITS[lift_unit][0] != "length":
        raise EpvaError(f"{source}: lift_unit must be a length unit (m, mm, um, in), "
                        f"got {lift_unit!r}")
    o = _Origin(str(source), dict(names or {}), lift_unit, first_line)
    meta = dict(metadata or {})
    arrays = {"t": t, "lift": lift, "sol1_cmd": sol1_cmd, "sol2_cmd": sol2_cmd}
    arrays.update({k: v for k, v in channels.items() if v is not None})
    if cycle is not None:
        arrays["cycle"] = cycle
    return _checked(o, meta, _as_arrays(o, arrays))


def _checked(o: _Origin, meta: dict, data: dict) -> tuple[Recording, dict]:
    """The checks of :func:`recording_from_arrays` on finite arrays of one length."""
    _check_metadata(o, meta)
    dtv = _check_time(o, data["t"])
    _check_commands(o, data)
    _check_lift(o, data["lift"])
    cyc = split_cycles(data["sol1_cmd"])
    if "cycle" in data:
        _check_cycle(o, cyc, data.pop("cycle"))
    op, dt = _operating_point(o, meta, data, dtv)
    n_cyc = int(cyc.max()) + 1
    if "cycles" in meta and meta["cycles"] != n_cyc:
        o.fail(f"metadata cycles = {meta['cycles']!r} contradicts the data "
               f"({n_cyc} cycles by {o.name('sol1_cmd')})")
    rec = Recording(
        cycle=cyc, op=op, source=o.source,
        **{k: data[k] for k in REQUIRED_FIELDS},
        **{k: data[k] for k in OPTIONAL_FIELDS if k in data},
    )
    meta.update(op.as_dict())
    meta.update(cycles=n_cyc, sample_rate_hz=meta.get("sample_rate_hz", 1.0 / dt),
                lift_column=o.name("lift"))
    return rec, meta
