"""MATLAB recordings as dSPACE ControlDesk exports them (``.mat``, v5/v7 and v7.3).

The layout: ONE top-level struct variable (named after the measurement) whose field ``X``
is a struct array with one element, the time axis (``Name``, ``Data`` in s, optionally
``Unit``), and whose field ``Y`` is a struct array of channels, each with ``Name``,
``Data`` (one value per time sample) and, where present, ``Unit``. Other fields
(``Description``, ``RTProgram``, ...) are ignored.

A v5/v7 file (a 128-byte text header starting ``MATLAB 5.0 MAT-file``) is read with
``scipy.io.loadmat``; a v7.3 file (HDF5 after a 512-byte header starting ``MATLAB 7.3
MAT-file``) with ``h5py``, where a struct array's fields are datasets of object references
and text is ``uint16`` character codes. Both are imported only when such a file is read
(``pip install 'epvajax[mat]'``).
"""

from __future__ import annotations

import numpy as np

from .._errors import EpvaError
from ._channels import Table, read_sidecar

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _needs(path: str, module: str) -> EpvaError:
    return EpvaError(f"reading {path} needs {module}: pip install 'epvajax[mat]'")


def mat_version(path: str, head: bytes) -> str:
    """``"7.3"`` or ``"5"`` from the file's first 520 bytes; an error if neither."""
    if head[512:520] == HDF5_SIGNATURE or head[:8] == HDF5_SIGNATURE:
        return "7.3"
    if head[:6] == b"MATLAB":
        return "5"
    if not head:
        raise EpvaError(f"{path}: empty file")
    raise EpvaError(f"{path}: not a MAT-file (no 'MATLAB ... MAT-file' header)")


# ----------------------------------------------------------------------------- v5 (scipy)


def _from_v5(x):
    """A loadmat value (struct_as_record) as plain Python: a struct (array) -> list of
    dicts, a char array -> str, a cell array -> list, numbers -> ndarray."""
    if isinstance(x, np.ndarray):
        if x.dtype.names:
            return [{f: _from_v5(e[f]) for f in x.dtype.names} for e in x.ravel(order="F")]
        if x.dtype.kind == "U":
            return "".join(x.ravel().tolist())
        if x.dtype.kind == "O":
            return [_from_v5(e) for e in x.ravel(order="F")]
    return x


def _read_v5(path: str) -> dict:
    try:
        import scipy.io
    except ImportError:
        raise _needs(path, "scipy") from None
    try:
        raw = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=True,
                               chars_as_strings=True)
    except Exception as e:  # scipy raises many kinds for a damaged file
        raise EpvaError(f"{path}: damaged or truncated MAT-file "
                        f"({type(e).__name__}: {' '.join(str(e).split())})") from None
    return {k: _from_v5(v) for k, v in raw.items() if not k.startswith("__")}


# ----------------------------------------------------------------------------- v7.3 (h5py)


def _cls(node) -> str:
    c = node.attrs.get("MATLAB_class", b"")
    return c.decode() if isinstance(c, bytes) else str(c)


def _from_h5(f, node):
    """An HDF5 node of a v7.3 file as plain Python (as :func:`_from_v5`)."""
    import h5py

    if isinstance(node, h5py.Group):
        fields = list(node.keys())
        if not fields:
            return [{}]
        refs = {k: node[k] for k in fields}
        if all(isinstance(d, h5py.Dataset) and h5py.check_ref_dtype(d.dtype) is not None
               and _cls(d) != "cell" for d in refs.values()):
            n = {d.size for d in refs.values()}
            if len(n) != 1:
                raise EpvaError("struct array fields of different lengths")
            flat = {k: d[()].ravel(order="F") for k, d in refs.items()}
            return [{k: _from_h5(f, f[flat[k][i]]) for k in fields} for i in range(n.pop())]
        return [{k: _from_h5(f, d) for k, d in refs.items()}]
    if node.attrs.get("MATLAB_empty", 0):
        return "" if _cls(node) == "char" else np.zeros(0)
    data = node[()]
    if h5py.check_ref_dtype(node.dtype) is not None:  # a cell array
        return [_from_h5(f, f[r]) for r in np.ravel(data, order="F")]
    if _cls(node) == "char":
        return "".join(chr(c) for c in np.ravel(data, order="F"))
    return np.asarray(data).T  # MATLAB stores column-major: HDF5 shape is transposed


def _read_v73(path: str) -> dict:
    try:
        import h5py
    except ImportError:
        raise _needs(path, "h5py") from None
    try:
        with h5py.File(path, "r") as f:
            return {k: _from_h5(f, f[k]) for k in f.keys() if not k.startswith("#")}
    except EpvaError as e:
        raise EpvaError(f"{path}: wrong struct layout: {e}") from None
    except Exception as e:  # h5py raises OSError, KeyError, ValueError for damage
        raise EpvaError(f"{path}: damaged or truncated MAT-file (v7.3) "
                        f"({type(e).__name__}: {' '.join(str(e).split())})") from None


# ----------------------------------------------------------------------------- layout


def _layout_error(path, msg):
    raise EpvaError(f"{path}: wrong struct layout (a dSPACE ControlDesk export has one "
                    f"struct with fields X and Y): {msg}")


def _text(path, where, v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, np.ndarray) and v.size == 0:
        return ""
    _layout_error(path, f"{where} is not text")


def _data(path, where, v) -> np.ndarray:
    if not isinstance(v, np.ndarray) or v.dtype.kind not in "biuf":
        _layout_error(path, f"{where}.Data is not numeric")
    if v.ndim > 1 and sorted(v.shape)[-2] > 1:
        _layout_error(path, f"{where}.Data has shape {v.shape}, not one row of samples")
    return np.ravel(v)


def _the_struct(path: str, variables: dict) -> dict:
    """The one top-level struct with fields X and Y."""
    found = [k for k, v in variables.items() if isinstance(v, list) and v
             and isinstance(v[0], dict) and {"X", "Y"} <= set(v[0])]
    if not found:
        _layout_error(path, f"no such struct among the variables "
                      f"({', '.join(variables) or 'none'})")
    if len(found) > 1:
        _layout_error(path, f"several (variables {', '.join(found)}): export one per file")
    s = variables[found[0]]
    if len(s) != 1:
        _layout_error(path, f"variable {found[0]!r} is a {len(s)}-element struct array")
    return s[0]


def _elements(path, what, v) -> list[dict]:
    if not isinstance(v, list) or not all(isinstance(e, dict) for e in v):
        _layout_error(path, f"{what} is not a struct array")
    for k, e in enumerate(v):
        for need in ("Name", "Data"):
            if need not in e:
                _layout_error(path, f"{what}({k + 1}) has no field {need!r}")
    return v


def mat_table(path: str, variables: dict) -> Table:
    """The :class:`Table` of a MAT-file's variables (as :func:`_from_v5` gives them)."""
    s = _the_struct(path, variables)
    xs = _elements(path, "X", s["X"])
    if len(xs) != 1:
        _layout_error(path, f"X has {len(xs)} time axes; export the channels on one raster")
    x_name = _text(path, "X(1).Name", xs[0]["Name"]) or "X"
    x = _data(path, f"X {x_name!r}", xs[0]["Data"]).astype(np.float64)
    axis = (x_name, x, _text(path, "X(1).Unit", xs[0].get("Unit", "")))
    values, units, ambiguous = {}, {}, set()
    for k, y in enumerate(_elements(path, "Y", s["Y"])):
        name = _text(path, f"Y({k + 1}).Name", y["Name"])
        if not name:
            _layout_error(path, f"Y({k + 1}) has an empty Name")
        d = _data(path, f"channel {name!r}", y["Data"])
        if d.size != x.size:
            raise EpvaError(f"{path}: channel {name!r} has {d.size} samples, the time axis "
                            f"{x_name!r} has {x.size}")
        if name in values:
            ambiguous.add(name)
        values.setdefault(name, d)
        unit = _text(path, f"channel {name!r} Unit", y.get("Unit", ""))
        if unit.strip():
            units.setdefault(name, unit)
    return Table(source=path, values=values, units=units, axes={0: axis},
                 meta=read_sidecar(path, {}), ambiguous=ambiguous)


def read_mat_table(path: str, head: bytes) -> Table:
    """A dSPACE ControlDesk MAT-file (v5/v7 or v7.3, from ``head``, its first bytes) as a
    :class:`Table`."""
    version = mat_version(path, head)
    variables = _read_v73(path) if version == "7.3" else _read_v5(path)
    return mat_table(path, variables)
