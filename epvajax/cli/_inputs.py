"""Recordings on the command line: ``FILE...`` with ``--channels MAP.toml``.

Every subcommand that reads bench recordings (``fit``, ``validate``, ``identify``) reads
them through :func:`read_recordings`, so every format (CSV, dSPACE MAT, ASAM MDF) and the
channel map work alike. The map is read and checked once, before any recording, so a bad
map fails at once with one line naming it.
"""

from __future__ import annotations

from epvajax.bench import read_channel_map, read_recording


def add_channels_arg(p):
    """Add ``--channels MAP.toml`` to the parser ``p``."""
    p.add_argument("--channels", metavar="MAP.toml", default=None,
                   help="channel map: which channel of the files is lift, the solenoid "
                   "commands, currents, pressures, in which unit (docs/FORMATS.md); "
                   "without one, channels must be named as the bench CSV's columns")


def channel_map(args):
    """The checked channel map of ``args.channels`` (``None`` without one)."""
    path = getattr(args, "channels", None)
    return None if path is None else read_channel_map(path)


def read_recordings(files, args) -> tuple[list, list[dict]]:
    """The recordings and metadata of ``files`` (``.csv``/``.csv.gz``, ``.mat``, ``.mf4``/
    ``.mdf``), read with the channel map ``args.channels``."""
    chmap = channel_map(args)
    recs, metas = [], []
    for f in files:
        r, m = read_recording(f, channels=chmap)
        recs.append(r)
        metas.append(m)
    return recs, metas
