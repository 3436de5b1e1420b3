"""The recordings shipped with the package (``data/`` of the source tree, installed as the
package ``epvajax.data``), found through :mod:`importlib.resources`.

The same names work from a source checkout, an editable install and a wheel: code that needs
a shipped file asks for it by name here instead of building a path next to the checkout.
"""

from __future__ import annotations

import importlib.resources
import pathlib

from ._errors import EpvaError

#: The package that holds the shipped files.
_PACKAGE = "epvajax.data"
#: File names that count as recordings.
_RECORDING_SUFFIXES = (".csv", ".csv.gz")


def _root() -> pathlib.Path:
    """The installed folder of :data:`_PACKAGE` on the file system."""
    try:
        root = importlib.resources.files(_PACKAGE)
    except ModuleNotFoundError:
        raise EpvaError(f"{_PACKAGE}: the shipped data is not installed (reinstall epvajax, "
                        "e.g. pip install -e . in the source checkout)") from None
    if not isinstance(root, pathlib.Path):
        raise EpvaError(f"{_PACKAGE}: the shipped data is inside an archive ({root}); "
                        "install epvajax unpacked (pip install)")
    return root


def shipped_data(name: str | None = None) -> pathlib.Path:
    """The path of a file shipped with epvajax, or of the folder that holds them.

    **Arguments:** `name` the file's name relative to that folder, with ``/`` between
    folders (``"bench_1200rpm_80psi.csv.gz"``, ``"chapter2/ch2_30psi_100ms_duty30_lag3ms.csv"``);
    ``None`` for the folder itself. :func:`shipped_recordings` lists the recordings.

    **Returns:** a :class:`pathlib.Path` on the file system (readable by every reader of
    :mod:`epvajax.bench`; the files are the package's own and are not to be written).

    Raises :class:`epvajax.EpvaError` naming the file when there is no such shipped file.
    """
    root = _root()
    if name is None:
        return root
    parts = pathlib.PurePosixPath(name).parts
    if not parts or pathlib.PurePosixPath(name).is_absolute() or ".." in parts:
        raise EpvaError(f"shipped data: {name!r} is not a file name inside {_PACKAGE} "
                        "(relative, no '..')")
    path = root.joinpath(*parts)
    if not path.is_file():
        some = ", ".join(shipped_recordings()[:4])
        raise EpvaError(f"shipped data: no file {name!r} in {root} (recordings: {some}, ...; "
                        "see epvajax.shipped_recordings())")
    return path


def shipped_recordings(folder: str | None = None) -> list[str]:
    """The names of the shipped recordings (``.csv`` and ``.csv.gz``), sorted, relative to
    the data folder as :func:`shipped_data` takes them.

    **Arguments:** `folder` only the recordings in this subfolder (``"chapter2"``,
    ``"examples"``); ``None`` for all. The two bench recordings at 80 psi that ``epvajax fit``
    uses by default are ``bench_1200rpm_80psi.csv.gz`` and ``bench_5000rpm_80psi.csv.gz``;
    those in ``examples/`` are a DAQ's export, read with their channel map
    ``examples/bench_daq.toml`` (:func:`epvajax.bench.read_recording`, docs/tutorial.md).
    """
    root = _root()
    base = root.joinpath(*pathlib.PurePosixPath(folder).parts) if folder else root
    if not base.is_dir():
        raise EpvaError(f"shipped data: no folder {folder!r} in {root}")
    names = (p.relative_to(root).as_posix() for p in base.rglob("*") if p.is_file())
    return sorted(n for n in names if n.endswith(_RECORDING_SUFFIXES))
