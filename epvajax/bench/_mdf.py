"""ASAM MDF recordings (``.mf4``, ``.mdf``), read with ``asammdf``.

Channel names and units come from the file; each channel group has its own time base (its
master channel, s). Channels are read only when used: an export of hundreds of channels
costs what the mapped ones cost. ``asammdf`` is imported only when such a file is read
(``pip install 'epvajax[mdf]'``).
"""

from __future__ import annotations

import gc
import sys

import numpy as np

from .._errors import EpvaError
from ._channels import Table, read_sidecar

MDF_SIGNATURE = b"MDF     "


def _damaged(path, e):
    return EpvaError(f"{path}: damaged or truncated MDF file "
                     f"({type(e).__name__}: {' '.join(str(e).split())})")


def _unit(ch) -> str:
    conv = getattr(ch, "conversion", None)
    return (getattr(conv, "unit", "") if conv is not None else "") or ch.unit or ""


class _Loader:
    """Reads one channel's values from the open file on demand."""

    def __init__(self, path, mdf, where: dict):
        self.path, self.mdf, self.where = path, mdf, where

    def __call__(self, name, _raw) -> np.ndarray:
        gi, ci = self.where[name]
        try:
            x = np.asarray(self.mdf.get(group=gi, index=ci, raw=False).samples)
        except Exception as e:  # asammdf raises many kinds for damaged data blocks
            raise _damaged(self.path, e) from None
        if x.dtype.kind not in "biuf" or x.ndim != 1:
            raise EpvaError(f"{self.path}: channel {name!r} is not a numeric channel "
                            f"({x.dtype}, shape {x.shape})")
        return x.astype(np.float64)


def _open(path: str):
    try:
        from asammdf import MDF
    except ImportError:
        raise EpvaError(f"reading {path} needs asammdf: pip install 'epvajax[mdf]'") from None
    hook = sys.unraisablehook
    sys.unraisablehook = _quiet  # a half-built MDF object complains as it is collected
    try:
        try:
            return MDF(path)
        except Exception as e:  # asammdf raises many kinds for a damaged file
            err = _damaged(path, e)
        gc.collect()
    finally:
        sys.unraisablehook = hook
    raise err


def _quiet(_unraisable) -> None:
    """An unraisable-exception hook that prints nothing."""


def read_mdf_table(path: str, head: bytes) -> tuple[Table, object]:
    """An MDF file (``head``: its first bytes) as a :class:`Table` whose channels load on
    demand, and the open file (the caller closes it with ``.close()``)."""
    if head[:8] != MDF_SIGNATURE:
        raise EpvaError(f"{path}: not an MDF file (no 'MDF' identification block)"
                        if head else f"{path}: empty file")
    meta = read_sidecar(path, {})
    mdf = _open(path)
    try:
        values, units, base, axes, where, ambiguous = {}, {}, {}, {}, {}, set()
        for gi, grp in enumerate(mdf.groups):
            master = mdf.masters_db.get(gi)
            for ci, ch in enumerate(grp.channels):
                if ci == master:
                    continue
                if ch.name in values:
                    ambiguous.add(ch.name)
                    continue
                values[ch.name] = None
                where[ch.name] = (gi, ci)
                base[ch.name] = gi
                if _unit(ch).strip():
                    units[ch.name] = _unit(ch)
                if gi not in axes:
                    name = grp.channels[master].name if master is not None else "time"
                    axes[gi] = (name, np.asarray(mdf.get_master(gi), dtype=np.float64), "s")
    except EpvaError:
        mdf.close()
        raise
    except Exception as e:
        mdf.close()
        raise _damaged(path, e) from None
    table = Table(source=path, values=values, units=units, base=base, axes=axes,
                  meta=meta, number=_Loader(path, mdf, where),
                  ambiguous=ambiguous)
    return table, mdf
