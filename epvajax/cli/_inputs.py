"""Recordings on the command line: ``FILE...`` with ``--channels MAP.toml``.

Every subcommand that reads bench recordings (``fit``, ``validate``, ``identify``) reads
them through :func:`read_recordings`, so every format and the channel map work alike.
"""

from __future__ import annotations

from epvajax.bench import read_recording


def add_channels_arg(p):
    """Add ``--channels MAP.toml`` to the parser ``p``."""
    p.add_argument("--channels", metavar="MAP.toml", default=None,
                   help="channel map: which channel of the files is lift, the solenoid "
                   "commands, currents, supply, in which unit (docs/FORMATS.md)")


def read_recordings(files, args) -> tuple[list, list[dict]]:
    """The recordings and metadata of ``files`` (read with ``args.channels``)."""
    recs, metas = [], []
    for f in files:
        r, m = read_recording(f, channels=getattr(args, "channels", None))
        recs.append(r)
        metas.append(m)
    return recs, metas
