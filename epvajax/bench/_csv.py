"""The bench CSV format: read and write valve-bench recordings (one module, both ways).

A recording is one CSV file (plain, or gzip-compressed as ``.csv.gz``), one row per sample,
every column's unit in its name. The format is documented for users in ``data/README.md``;
in short:

- required columns: ``time_s`` (s, strictly increasing), ``lift_m`` or ``lift_mm`` (exactly
  one of them; valve lift, positive = open), ``sol1_cmd`` and ``sol2_cmd`` (0/1 commands);
- optional columns: ``sol1_current_a``, ``sol2_current_a`` (A), ``supply_pa``, ``oil_pa``,
  ``chamber_pa``, ``cylinder_pa`` (gauge Pa), ``cycle`` (integer cycle index);
  any other column name is rejected, so a misnamed column (``lift``, ``supply_psi``) never
  goes unnoticed;
- metadata in ``# key: value`` lines before the header (values are JSON where they parse
  as JSON, else text; other ``#`` lines are free comments), and/or in a JSON sidecar with
  the same name ending ``.json`` instead of ``.csv``/``.csv.gz`` (``run.csv`` -> ``run.json``).
  Where both give a key, they must agree.

Metadata keys the reader understands: ``supply_psi`` (required unless a ``supply_pa`` column
is present), ``oil_psi``, ``period_ms``, ``duty``, ``lag_ms`` (inferred from the commands when
absent, and checked against them when present), ``sample_rate_hz`` (checked against
``time_s``), ``cycles`` (checked against the number of cycles found), ``preset``. Any other
key (``provenance``, ``synthetic``, ``true_parameters``, ...) is kept and returned.

A bench at 25 kHz (the thesis's 40 us sample period) that exports only the four required
columns plus a supply-pressure channel is readable with no metadata at all.

Cycles: a cycle starts at each rising edge of ``sol1_cmd`` (solenoid 1 switches on at the
start of every period, Fig 2.6). Samples before the first rising edge get cycle index -1
and are not used for fitting. A ``cycle`` column, when present, must agree with that split.

Inside, everything is SI with absolute pressures (like :class:`epvajax.Drive`); the CSV's
pressure columns are gauge Pa, converted at this edge with ``epvajax.units``.

Every bad input raises :class:`epvajax.EpvaError` with one line naming the file and the row
(as its 1-based line number in the file) or column; the file is only ever read.
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import json
import math
import os
import re
import zlib

import numpy as np

from .._errors import EpvaError
from .._io import atomic_write_bytes
from .._operating import OperatingPoint
from ..units import MM, MS, P_ATM, PSI

#: Column name -> (Recording field, scale to SI, offset to SI) for the numeric channels.
_OPTIONAL_CHANNELS = {
    "sol1_current_a": ("sol1_current", 1.0, 0.0),
    "sol2_current_a": ("sol2_current", 1.0, 0.0),
    "supply_pa": ("supply", 1.0, P_ATM),
    "oil_pa": ("oil", 1.0, P_ATM),
    "chamber_pa": ("chamber", 1.0, P_ATM),
    "cylinder_pa": ("cylinder", 1.0, P_ATM),
}
_REQUIRED = ("time_s", "sol1_cmd", "sol2_cmd")
_LIFT_COLUMNS = {"lift_m": 1.0, "lift_mm": MM}
#: Every column name the format knows, in the order :func:`write_bench_csv` writes them.
KNOWN_COLUMNS = (
    "time_s", "lift_m", "lift_mm", "sol1_cmd", "sol2_cmd", *_OPTIONAL_CHANNELS, "cycle"
)

#: Largest |lift| a poppet valve can show, m (intake lifts are ~10 mm; offsets a few mm).
MAX_LIFT = 30e-3
#: Below this largest |lift| a lift_mm column holds metres, not millimetres.
MIN_LIFT_SWING_MM = 0.05

_META_RE = re.compile(r"^#\s*([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*?)\s*$")
_NUMERIC_META = ("supply_psi", "oil_psi", "period_ms", "duty", "lag_ms", "sample_rate_hz")


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """A bench recording in SI units (host-side NumPy arrays, one entry per sample).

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
        names = [f for f, _, _ in _OPTIONAL_CHANNELS.values()]
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


def split_cycles(sol1_cmd: np.ndarray) -> np.ndarray:
    """Cycle index of each sample: a new cycle at each rising edge of solenoid 1.

    The first sample counts as a rising edge when ``sol1_cmd[0]`` is on. Samples before the
    first edge get -1.
    """
    on = np.asarray(sol1_cmd) > 0.5
    rising = on & ~np.concatenate([[False], on[:-1]])
    return np.cumsum(rising) - 1


# ----------------------------------------------------------------------------- reading


def _fail(path, msg):
    raise EpvaError(f"{path}: {msg}")


def _sidecar_path(path: str) -> str:
    for ext in (".csv.gz", ".csv"):
        if path.endswith(ext):
            return path[: -len(ext)] + ".json"
    return path + ".json"


def _read_text(path: str) -> str:
    if not os.path.exists(path):
        _fail(path, "no such file")
    if os.path.isdir(path):
        _fail(path, "is a directory, not a CSV file")
    with open(path, "rb") as f:
        raw = f.read()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as e:
            _fail(path, f"damaged gzip file ({e})")
    elif path.endswith(".gz"):
        _fail(path, "named .gz but is not gzip-compressed")
    if not raw.strip():
        _fail(path, "empty file")
    if b"\x00" in raw[:65536]:
        _fail(path, "binary file, not a text CSV")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        _fail(path, f"binary file, not a text CSV (byte {e.start} is not UTF-8)")


def _parse_meta_value(text: str):
    try:
        return json.loads(text)
    except (json.JSONDecodeError, ValueError):
        return text


def _read_metadata(path: str, comment_lines: list[tuple[int, str]]) -> dict:
    meta: dict = {}
    comments = []
    for lineno, line in comment_lines:
        m = _META_RE.match(line)
        if not m:
            comments.append(line.lstrip("#").strip())
            continue
        key, val = m.group(1), _parse_meta_value(m.group(2))
        if key in meta and meta[key] != val:
            _fail(path, f"line {lineno}: metadata key {key!r} given twice with different values")
        meta[key] = val
    side = _sidecar_path(path)
    if os.path.isfile(side):
        try:
            with open(side, encoding="utf-8") as f:
                extra = json.load(f)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise EpvaError(f"{side}: not a readable JSON sidecar ({e})") from None
        if not isinstance(extra, dict):
            raise EpvaError(f"{side}: JSON sidecar must be an object of key: value")
        for key, val in extra.items():
            if key in meta and meta[key] != val:
                raise EpvaError(
                    f"{side}: metadata {key!r} = {val!r} contradicts {meta[key]!r} in {path}"
                )
            meta[key] = val
    for key in _NUMERIC_META:
        if key in meta:
            v = meta[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                _fail(path, f"metadata {key!r} must be a finite number, got {v!r}")
    if comments:
        meta.setdefault("comments", comments)
    return meta


def _column(path, name, cells: list[str], first_line: int) -> np.ndarray:
    try:
        x = np.asarray(cells, dtype=np.float64)
    except ValueError:
        for i, c in enumerate(cells):
            try:
                float(c)
            except ValueError:
                _fail(path, f"line {first_line + i}, column {name!r}: {c!r} is not a number")
        raise  # pragma: no cover - np and float disagree
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        _fail(path, f"line {first_line + i}, column {name!r}: value {cells[i]!r} is not finite")
    return x


def _edges(on: np.ndarray):
    prev = np.concatenate([[False], on[:-1]])
    rise = np.flatnonzero(on & ~prev)
    fall = np.flatnonzero(~on & prev)
    return rise, fall


def _infer_timing(path, t, s1, s2):
    """Period, on-time and lag (s) from the commands, as medians over the cycles."""
    on1, on2 = s1 > 0.5, s2 > 0.5
    r1, f1 = _edges(on1)
    r2, _ = _edges(on2)
    if r1.size == 0:
        _fail(path, "column 'sol1_cmd' never switches on: no cycle to read")
    if r2.size == 0:
        _fail(path, "column 'sol2_cmd' never switches on: no cycle to read")
    period = float(np.median(np.diff(t[r1]))) if r1.size > 1 else None
    ons = [t[f1[f1 > r][0]] - t[r] for r in r1 if np.any(f1 > r)]
    on_time = float(np.median(ons)) if ons else None
    lags = [t[r2[r2 >= r][0]] - t[r] for r in r1 if np.any(r2 >= r)]
    lag = float(np.median(lags)) if lags else None
    return period, on_time, lag


def _split_preamble(lines: list[str]) -> tuple[list[tuple[int, str]], int]:
    """The leading comment lines as ``(1-based line number, stripped text)`` (blank lines
    skipped) and the index of the first line that is neither blank nor a comment."""
    comment_lines, i = [], 0
    while i < len(lines) and (not lines[i].strip() or lines[i].lstrip().startswith("#")):
        if lines[i].strip():
            comment_lines.append((i + 1, lines[i].strip()))
        i += 1
    return comment_lines, i


def _read_header(path: str, line: str, header_line: int) -> tuple[list[str], str]:
    """The header's column names, checked (known, unique, the required ones present), and
    the name of its one lift column (``lift_m`` or ``lift_mm``)."""
    header = [h.strip() for h in next(csv.reader([line]))]
    if any(not h for h in header):
        _fail(path, f"line {header_line}: empty column name in the header")
    for j, h in enumerate(header):
        if h not in KNOWN_COLUMNS:
            _fail(
                path,
                f"unknown column {h!r} (column {j + 1}); known columns: {', '.join(KNOWN_COLUMNS)}",
            )
        if header.count(h) > 1:
            _fail(path, f"column {h!r} appears more than once in the header")
    for req in _REQUIRED:
        if req not in header:
            _fail(path, f"missing required column {req!r}; header has: {', '.join(header)}")
    lift_cols = [h for h in header if h in _LIFT_COLUMNS]
    if not lift_cols:
        _fail(
            path,
            f"missing required column 'lift_m' or 'lift_mm'; header has: {', '.join(header)}",
        )
    if len(lift_cols) > 1:
        _fail(path, "give one lift column, 'lift_m' or 'lift_mm', not both")
    return header, lift_cols[0]


def _read_columns(
    path: str, header: list[str], body: list[str], first_line: int
) -> tuple[dict[str, list[str]], dict[str, np.ndarray]]:
    """The data rows as columns: ``(cells, values)``, each keyed by column name (the cells as
    stripped text, for messages; the values as float64 arrays, all finite)."""
    rows = list(csv.reader(body))
    # drop blank lines at the end only; a blank line inside is a wrong-length row
    while rows and not rows[-1]:
        rows.pop()
    if not rows:
        _fail(path, "header but no data rows")
    ncol = len(header)
    for k, r in enumerate(rows):
        if len(r) != ncol:
            _fail(path, f"line {first_line + k} has {len(r)} fields, the header has {ncol}")
    cols = {h: [r[j].strip() for r in rows] for j, h in enumerate(header)}
    data = {h: _column(path, h, cells, first_line) for h, cells in cols.items()}
    return cols, data


def _check_time(path: str, t: np.ndarray, cells: list[str], first_line: int) -> np.ndarray:
    """Check that ``time_s`` strictly increases; returns its differences, s."""
    dtv = np.diff(t)
    if np.any(dtv <= 0):
        k = int(np.flatnonzero(dtv <= 0)[0]) + 1
        what = "repeats" if dtv[k - 1] == 0 else "goes backwards"
        _fail(path, f"line {first_line + k}, column 'time_s': time {cells[k]} {what}")
    return dtv


def _check_commands(path: str, cols: dict, data: dict, first_line: int) -> None:
    """Check that ``sol1_cmd`` and ``sol2_cmd`` hold only 0 and 1."""
    for c in ("sol1_cmd", "sol2_cmd"):
        bad = (data[c] != 0.0) & (data[c] != 1.0)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            _fail(path, f"line {first_line + k}, column {c!r}: {cols[c][k]!r} is not 0 or 1")


def _read_lift(path: str, lc: str, cells: list[str], x: np.ndarray, n_samples: int,
               first_line: int) -> np.ndarray:
    """The lift column ``lc`` (values ``x`` in its unit) in m, checked against
    :data:`MAX_LIFT` and, for ``lift_mm``, against values that are really metres."""
    lift = x * _LIFT_COLUMNS[lc]
    big = np.abs(lift) > MAX_LIFT
    if big.any():
        k = int(np.flatnonzero(big)[0])
        hint = " (is it in mm? name the column 'lift_mm')" if lc == "lift_m" else ""
        _fail(
            path,
            f"line {first_line + k}, column {lc!r}: {cells[k]} cannot be a valve lift "
            f"(|lift| > {MAX_LIFT / MM:g} mm){hint}",
        )
    if lc == "lift_mm" and np.max(np.abs(x)) < MIN_LIFT_SWING_MM and n_samples > 1:
        _fail(
            path,
            f"column 'lift_mm': largest |lift| is {np.max(np.abs(x)):.3g} mm; "
            "the values look like metres (name the column 'lift_m')",
        )
    return lift


def _check_cycle_column(path: str, cyc: np.ndarray, given: np.ndarray, cells: list[str],
                        first_line: int) -> None:
    """Check a ``cycle`` column (values ``given``) against the split ``cyc`` by sol1_cmd:
    whole numbers, differing from ``cyc`` by one constant over the cycles."""
    if np.any(given != np.round(given)):
        k = int(np.flatnonzero(given != np.round(given))[0])
        _fail(path, f"line {first_line + k}, column 'cycle': {cells[k]!r} is not an integer")
    valid = cyc >= 0
    shift = given[valid] - cyc[valid]
    if shift.size and np.any(shift != shift[0]):
        k = int(np.flatnonzero(valid)[np.flatnonzero(shift != shift[0])[0]])
        _fail(
            path,
            f"line {first_line + k}, column 'cycle': cycle {cells[k]} does not start "
            "at a rising edge of sol1_cmd",
        )


def _check_stated_ms(path: str, key: str, inferred_s, given_ms, what: str, tol: float) -> None:
    """Fail if the metadata's ``key`` (``given_ms``, ms) differs from the value inferred from
    the data (``inferred_s``, s; ``None`` = not inferable) by more than ``tol`` s."""
    if inferred_s is not None and abs(inferred_s - given_ms * MS) > tol:
        _fail(
            path,
            f"metadata {key} = {given_ms:g} ms contradicts the {what} in the data "
            f"({inferred_s / MS:.4g} ms)",
        )


def _stated_or_inferred(path, meta, key, inferred_s, what, tol, missing):
    """A time (s): the metadata's ``key`` (ms; checked against ``inferred_s`` within ``tol``
    s where that is known), else ``inferred_s``; neither is an error (``missing``)."""
    if key in meta:
        _check_stated_ms(path, key, inferred_s, meta[key], what, tol)
        return meta[key] * MS
    if inferred_s is not None:
        return inferred_s
    _fail(path, missing)


def _resolve_timing(path: str, meta: dict, inferred: tuple, tol: float):
    """Period (s), duty (fraction) and lag (s): the metadata's where given (checked against
    the data within ``tol`` s), else ``inferred`` = ``(period, on_time, lag)`` from
    :func:`_infer_timing`."""
    period, on_time, lag = inferred
    period_s = _stated_or_inferred(
        path, meta, "period_ms", period, "sol1_cmd period", tol,
        "only one cycle and no 'period_ms' metadata: cannot tell the period",
    )
    if "duty" in meta:
        if on_time is not None and abs(on_time - meta["duty"] * period_s) > tol:
            _fail(
                path,
                f"metadata duty = {meta['duty']:g} contradicts the sol1_cmd on-time in the "
                f"data ({on_time / period_s:.4g} of the period)",
            )
        duty = float(meta["duty"])
    elif on_time is not None:
        duty = on_time / period_s
    else:
        _fail(path, "sol1_cmd never switches off and no 'duty' metadata: cannot tell the duty")
    lag_s = _stated_or_inferred(
        path, meta, "lag_ms", lag, "sol1-to-sol2 lag", tol,
        "sol2_cmd never follows sol1_cmd and no 'lag_ms' metadata: cannot tell the lag",
    )
    return period_s, duty, lag_s


def _check_sample_rate(path: str, meta: dict, dtv: np.ndarray, dt: float) -> None:
    """Check the metadata's ``sample_rate_hz`` against ``1 / dt`` (within 1 %)."""
    if "sample_rate_hz" in meta and dtv.size:
        rate = 1.0 / dt
        if abs(rate - meta["sample_rate_hz"]) > 0.01 * meta["sample_rate_hz"]:
            _fail(
                path,
                f"metadata sample_rate_hz = {meta['sample_rate_hz']:g} contradicts time_s "
                f"({rate:.6g} Hz)",
            )


def _resolve_pressures(path: str, meta: dict, data: dict):
    """Supply and oil pressure, psi gauge (oil ``None`` where not known): the metadata's
    ``supply_psi``/``oil_psi`` where given (supply checked against a ``supply_pa`` column),
    else the mean of the ``supply_pa``/``oil_pa`` column."""
    supply_col = data.get("supply_pa")
    if "supply_psi" in meta:
        supply_psi = float(meta["supply_psi"])
        if supply_col is not None:
            measured = float(np.mean(supply_col)) / PSI
            if abs(measured - supply_psi) > max(5.0, 0.2 * supply_psi):
                _fail(
                    path,
                    f"metadata supply_psi = {supply_psi:g} contradicts column 'supply_pa' "
                    f"(mean {measured:.4g} psi gauge)",
                )
    elif supply_col is not None:
        supply_psi = float(np.mean(supply_col)) / PSI
    else:
        _fail(path, "no supply pressure: give 'supply_psi' metadata or a 'supply_pa' column")
    oil_psi = meta.get("oil_psi")
    if oil_psi is None and "oil_pa" in data:
        oil_psi = float(np.mean(data["oil_pa"])) / PSI
    return supply_psi, oil_psi


def _operating_point(
    path: str, meta: dict, data: dict, dtv: np.ndarray
) -> tuple[OperatingPoint, float]:
    """The recording's :class:`OperatingPoint` from its metadata and commands (timing to
    within 1.5 sample periods), and the median sample period ``dt``, s."""
    t = data["time_s"]
    inferred = _infer_timing(path, t, data["sol1_cmd"], data["sol2_cmd"])
    dt = float(np.median(dtv)) if dtv.size else float("nan")
    tol = 1.5 * dt + 1e-9
    period_s, duty, lag_s = _resolve_timing(path, meta, inferred, tol)
    _check_sample_rate(path, meta, dtv, dt)
    supply_psi, oil_psi = _resolve_pressures(path, meta, data)
    try:
        op = OperatingPoint(
            supply_psi=supply_psi,
            period_ms=round(period_s / MS, 9),
            duty=round(duty, 9),
            lag_ms=round(lag_s / MS, 9),
            oil_psi=None if oil_psi is None else float(oil_psi),
        )
    except ValueError as e:
        _fail(path, f"operating point: {e}")
    return op, dt


def read_bench_csv(path) -> tuple[Recording, dict]:
    """Read a bench recording (``.csv`` or ``.csv.gz``) and its metadata.

    **Arguments:**

    - `path`: the file. A JSON sidecar (same name, ``.json``) is read too when present.

    **Returns:** ``(recording, metadata)``: a :class:`Recording` in SI units (absolute
    pressures) and the metadata dict, completed with the operating point inferred from the
    commands (``supply_psi``, ``oil_psi``, ``period_ms``, ``duty``, ``lag_ms``) and
    ``cycles``, ``sample_rate_hz``, ``lift_column``.

    Raises :class:`epvajax.EpvaError` (one line naming the file and row or column) on any
    bad input; never modifies the file.
    """
    path = os.fspath(path)
    lines = _read_text(path).splitlines()
    comment_lines, i = _split_preamble(lines)
    meta = _read_metadata(path, comment_lines)
    if i >= len(lines):
        _fail(path, "no header row (only comments)")
    header_line = i + 1
    header, lc = _read_header(path, lines[i], header_line)
    first_line = header_line + 1
    cols, data = _read_columns(path, header, lines[i + 1 :], first_line)

    t = data["time_s"]
    dtv = _check_time(path, t, cols["time_s"], first_line)
    _check_commands(path, cols, data, first_line)
    lift = _read_lift(path, lc, cols[lc], data[lc], t.size, first_line)
    cyc = split_cycles(data["sol1_cmd"])
    if "cycle" in data:
        _check_cycle_column(path, cyc, data["cycle"], cols["cycle"], first_line)
    op, dt = _operating_point(path, meta, data, dtv)
    n_cyc = int(cyc.max()) + 1
    if "cycles" in meta and meta["cycles"] != n_cyc:
        _fail(
            path,
            f"metadata cycles = {meta['cycles']!r} contradicts the data "
            f"({n_cyc} cycles by sol1_cmd)",
        )

    channels = {}
    for col, (field, scale, offset) in _OPTIONAL_CHANNELS.items():
        if col in data:
            channels[field] = data[col] * scale + offset
    rec = Recording(
        t=t,
        lift=lift,
        sol1_cmd=data["sol1_cmd"],
        sol2_cmd=data["sol2_cmd"],
        cycle=cyc,
        op=op,
        source=path,
        **channels,
    )
    meta = dict(meta)
    meta.update(op.as_dict())
    meta.update(cycles=n_cyc, sample_rate_hz=meta.get("sample_rate_hz", 1.0 / dt), lift_column=lc)
    return rec, meta

# ----------------------------------------------------------------------------- writing


def _fmt(x: np.ndarray, decimals: int | None) -> list[str]:
    if decimals is None:
        return [repr(float(v)) for v in x]
    out = np.round(x, decimals)
    out = np.where(out == 0.0, 0.0, out)  # no "-0.000"
    return [f"{v:.{decimals}f}" for v in out]


def write_bench_csv(
    path,
    recording: Recording,
    metadata: dict | None = None,
    *,
    lift_unit: str = "mm",
    lift_decimals: int | None = None,
    pressure_decimals: int | None = None,
    current_decimals: int | None = None,
) -> None:
    """Write a recording as a bench CSV (gzip-compressed when ``path`` ends ``.gz``).

    Written atomically: a temporary file in the same directory, then ``os.replace``, so an
    interrupted write leaves no half-written file.

    **Arguments:**

    - `path`: output file (``.csv`` or ``.csv.gz``).
    - `recording`: the :class:`Recording` (SI, absolute pressures).
    - `metadata`: extra ``# key: value`` lines (JSON-encoded values); the operating point,
      ``cycles`` and ``sample_rate_hz`` are always written from the recording.
    - `lift_unit`: ``"mm"`` (column ``lift_mm``) or ``"m"`` (``lift_m``).
    - `lift_decimals`, `pressure_decimals`, `current_decimals`: round to this many decimals
      (in the column's unit), e.g. to the sensor's resolution; ``None`` writes full precision.
    """
    path = os.fspath(path)
    if lift_unit not in ("mm", "m"):
        raise EpvaError(f"lift_unit must be 'mm' or 'm', got {lift_unit!r}")
    meta = {"format": "epvajax bench csv v1"}
    meta.update(metadata or {})
    meta.update(recording.op.as_dict())
    dt = recording.dt
    meta.update(cycles=recording.n_cycles, sample_rate_hz=round(1.0 / dt, 6))
    cols: dict[str, list[str]] = {}
    cols["time_s"] = [f"{v:.9g}" for v in recording.t]
    lc = "lift_mm" if lift_unit == "mm" else "lift_m"
    lift = recording.lift / _LIFT_COLUMNS[lc]
    cols[lc] = _fmt(lift, lift_decimals)
    cols["sol1_cmd"] = [str(int(v)) for v in recording.sol1_cmd]
    cols["sol2_cmd"] = [str(int(v)) for v in recording.sol2_cmd]
    for col, (field, scale, offset) in _OPTIONAL_CHANNELS.items():
        x = getattr(recording, field)
        if x is not None:
            dec = pressure_decimals if col.endswith("_pa") else current_decimals
            cols[col] = _fmt((np.asarray(x) - offset) / scale, dec)
    cols["cycle"] = [str(int(v)) for v in recording.cycle]

    buf = io.StringIO()
    for k, v in meta.items():
        buf.write(f"# {k}: {json.dumps(v, sort_keys=True)}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(cols))
    w.writerows(zip(*cols.values()))
    payload = buf.getvalue().encode("utf-8")
    if path.endswith(".gz"):
        payload = gzip.compress(payload, compresslevel=9, mtime=0)
    atomic_write_bytes(path, payload)
