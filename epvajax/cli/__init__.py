"""Command-line interface: a thin layer over the public API.

Each subcommand lives in its own module ``epvajax/cli/_<name>.py`` defining
``add_parser(subparsers)`` (which sets ``func`` on its parser). Before a command runs,
every output path it was given is checked (``_common.check_outputs``: writable, no
directory created but a command's own output folder), so that a bad path fails at once, not
after the work. Errors of the user's making (:class:`epvajax.EpvaError`, ``ValueError``,
``OSError``) are printed as one line and exit with status 2; nothing prints a traceback.
``epvajax fit`` exits 3 when the fit stopped without converging (result still written).
Progress shows on stderr only on a terminal or in a notebook; ``--quiet`` silences it.
"""

from __future__ import annotations

import argparse
import os
import sys

from epvajax import __version__

from . import (
    _control,
    _demo,
    _design,
    _fit,
    _identify,
    _matrix,
    _simulate,
    _sweep,
    _synth,
    _tune,
    _validate,
)
from ._common import check_outputs

# Subcommand modules, in the order they appear in --help.
_COMMANDS = (_demo, _simulate, _matrix, _synth, _fit, _validate, _control, _identify, _sweep,
             _design, _tune)


def build_parser() -> argparse.ArgumentParser:
    """The ``epvajax`` argument parser, one subparser per subcommand module."""
    parser = argparse.ArgumentParser(
        prog="epvajax",
        description="Differentiable simulator of electro-pneumatic valve actuators (EPVA).",
        epilog="Exit status: 0 success; 2 bad input (one line on stderr); 3 a fit that stopped "
        "without converging (its result still written); 130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"epvajax {__version__}",
                        help="print the version (epvajax VERSION) and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _COMMANDS:
        mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Run the ``epvajax`` command line.

    **Arguments:** `argv` the arguments after the program name (default ``sys.argv[1:]``).

    **Returns:** the exit status: 0 on success; 2 with no subcommand (after the help) or on
    an error of the user's making (printed as one line on stderr; an output path that
    cannot be written is one, found before any work); 3 when ``fit`` stopped without
    converging (the result written all the same, marked ``"converged": false``); 130 when
    interrupted. Invalid options and ``--help``/``--version`` exit through argparse
    (``SystemExit`` with status 2, or 0).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        check_outputs(args)
        rc = args.func(args)
    except KeyboardInterrupt:
        print("epvajax: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (silence the flush at exit)
        except OSError:
            pass
        return 0
    except (ValueError, OSError) as e:  # EpvaError is a ValueError
        msg = str(e).strip().splitlines()
        print(f"epvajax: error: {msg[0] if msg else type(e).__name__}", file=sys.stderr)
        return 2
    return 0 if rc is None else int(rc)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
