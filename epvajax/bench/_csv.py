"""The bench CSV format: read and write valve-bench recordings (one module, both ways).

A recording is one CSV file (plain, or gzip-compressed as ``.csv.gz``), one row per sample,
every column's unit in its name. The format is documented for users in ``data/README.md``;
in short:

- required columns: ``time_s`` (s, strictly increasing), ``lift_m`` or ``lift_mm`` (exactly
  one of them; valve lift, positive = open), ``sol1_cmd`` and ``sol2_cmd`` (0/1 commands);
- optional columns: ``sol1_current_a``, ``sol2_current_a`` (A), ``supply_pa``, ``oil_pa``,
  ``chamber_pa``, ``cylinder_pa`` (gauge Pa), ``cycle`` (integer cycle index);
  any other column name is rejected, so a misnamed column (``lift``, ``supply_psi``) never
  goes unnoticed; a CSV with other column names (and units) is read with a channel map
  (:func:`epvajax.bench.read_recording`, docs/FORMATS.md), and its unmapped columns are
  ignored;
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
pressure columns are gauge Pa, converted at this edge with ``epvajax.units``. This module
parses the text (a :class:`Table` of cells); the checks of the data are those of
:func:`epvajax.bench.recording_from_arrays`, which every reader shares.

Every bad input raises :class:`epvajax.EpvaError` with one line naming the file and the row
(as its 1-based line number in the file) or column; the file is only ever read.
"""

from __future__ import annotations

import csv
import functools
import gzip
import io
import json
import os
import re
import zlib

import numpy as np

from .._errors import EpvaError
from .._io import atomic_write_bytes
from ..units import MM, P_ATM
from ._arrays import OPTIONAL_FIELDS, Recording, split_cycles  # noqa: F401 (re-exported)
from ._channels import CONVENTION, Table, assemble, read_sidecar

#: Column name -> (Recording field, scale to SI, offset to SI) for the numeric channels.
_OPTIONAL_CHANNELS = {
    col: (field, 1.0, P_ATM if unit == "Pa" else 0.0)
    for col, (field, unit) in CONVENTION.items() if field in OPTIONAL_FIELDS
}
_REQUIRED = ("time_s", "sol1_cmd", "sol2_cmd")
_LIFT_COLUMNS = {"lift_m": 1.0, "lift_mm": MM}
#: Every column name the format knows, in the order :func:`write_bench_csv` writes them.
KNOWN_COLUMNS = tuple(CONVENTION)

_META_RE = re.compile(r"^#\s*([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*?)\s*$")


# ----------------------------------------------------------------------------- reading


def _fail(path, msg):
    raise EpvaError(f"{path}: {msg}")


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
    """The ``# key: value`` lines' metadata (other comment lines under ``comments``), with
    the JSON sidecar's (:func:`read_sidecar`)."""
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
    meta = read_sidecar(path, meta)
    if comments:
        meta.setdefault("comments", comments)
    return meta


def _column(path: str, first_line: int, name: str, cells: list[str]) -> np.ndarray:
    """A column's cells as float64 (a cell that is not a number names its line)."""
    try:
        return np.asarray(cells, dtype=np.float64)
    except ValueError:
        for i, c in enumerate(cells):
            try:
                float(c)
            except ValueError:
                _fail(path, f"line {first_line + i}, column {name!r}: {c!r} is not a number")
        raise  # pragma: no cover - np and float disagree


def _split_preamble(lines: list[str]) -> tuple[list[tuple[int, str]], int]:
    """The leading comment lines as ``(1-based line number, stripped text)`` (blank lines
    skipped) and the index of the first line that is neither blank nor a comment."""
    comment_lines, i = [], 0
    while i < len(lines) and (not lines[i].strip() or lines[i].lstrip().startswith("#")):
        if lines[i].strip():
            comment_lines.append((i + 1, lines[i].strip()))
        i += 1
    return comment_lines, i


def _check_convention(path: str, header: list[str]) -> None:
    """Without a channel map: every column is one of :data:`KNOWN_COLUMNS`, the required
    ones present, exactly one lift column."""
    for j, h in enumerate(header):
        if h not in KNOWN_COLUMNS:
            _fail(
                path,
                f"unknown column {h!r} (column {j + 1}); known columns: "
                f"{', '.join(KNOWN_COLUMNS)}; for other column names give a channel map "
                "(--channels MAP.toml, docs/FORMATS.md)",
            )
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


def _read_header(path: str, line: str, header_line: int, mapped: bool) -> list[str]:
    """The header's column names: non-empty, unique, and (``mapped`` false) by the
    convention (:func:`_check_convention`)."""
    header = [h.strip() for h in next(csv.reader([line]))]
    if any(not h for h in header):
        _fail(path, f"line {header_line}: empty column name in the header")
    for h in header:
        if header.count(h) > 1:
            _fail(path, f"column {h!r} appears more than once in the header")
    if not mapped:
        _check_convention(path, header)
    return header


def _numeric_columns(header: list[str], body: list[str]) -> dict | None:
    """The data rows as float64 columns keyed by column name, where every row is
    ``len(header)`` plain numbers (the common case, parsed by NumPy's reader in C); else
    ``None``, and :func:`_read_cells` reads the cells one by one and names what is wrong.

    Both convert each number by correct rounding, so they give the same doubles. Blank
    lines at the end are dropped; one inside (which NumPy would skip) or a quoted cell
    makes this decline."""
    n = len(body)
    while n and not body[n - 1].strip():
        n -= 1
    if n == 0:
        return None
    text = "\n".join(body[:n])
    if '"' in text:
        return None
    try:
        arr = np.loadtxt(io.StringIO(text), delimiter=",", dtype=np.float64, ndmin=2,
                         comments=None)
    except ValueError:
        return None
    if arr.shape != (n, len(header)):
        return None
    return {h: np.ascontiguousarray(arr[:, j]) for j, h in enumerate(header)}


def _read_cells(path: str, header: list[str], body: list[str], first_line: int) -> dict:
    """The data rows as columns of stripped cell text, keyed by column name."""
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
    return {h: [r[j].strip() for r in rows] for j, h in enumerate(header)}


def read_csv_table(path, mapped: bool = False) -> Table:
    """A CSV file as a :class:`Table` of cells (``mapped``: its columns are named by a
    channel map, so any names are allowed; else by the convention)."""
    path = os.fspath(path)
    lines = _read_text(path).splitlines()
    comment_lines, i = _split_preamble(lines)
    meta = _read_metadata(path, comment_lines)
    if i >= len(lines):
        _fail(path, "no header row (only comments)")
    header = _read_header(path, lines[i], i + 1, mapped)
    first_line = i + 2
    body = lines[i + 1:]
    cells = _numeric_columns(header, body)
    if cells is None:
        cells = _read_cells(path, header, body, first_line)
    return Table(source=path, values=cells, meta=meta, first_line=first_line,
                 number=functools.partial(_column, path, first_line), what="column")


def read_bench_csv(path) -> tuple[Recording, dict]:
    """Read a bench recording (``.csv`` or ``.csv.gz``) and its metadata.

    **Arguments:**

    - `path`: the file. A JSON sidecar (same name, ``.json``) is read too when present.

    **Returns:** ``(recording, metadata)``: a :class:`Recording` in SI units (absolute
    pressures) and the metadata dict, completed with the operating point inferred from the
    commands (``supply_psi``, ``oil_psi``, ``period_ms``, ``duty``, ``lag_ms``) and
    ``cycles``, ``sample_rate_hz``, ``lift_column``.

    Raises :class:`epvajax.EpvaError` (one line naming the file and row or column) on any
    bad input; never modifies the file. Columns named otherwise: a channel map, with
    :func:`epvajax.bench.read_recording`.
    """
    return assemble(read_csv_table(path))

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
