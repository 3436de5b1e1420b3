"""Options shared by several subcommands: parameters (--preset, --params, --set), output
paths, progress (--quiet).

Every subcommand that simulates takes ``--preset NAME``, ``--params result.json`` (start
from a fit result, see :func:`epvajax.bench.load_params_file`) and ``--set NAME=VALUE`` (SI
units, repeatable; an unknown name is an error that lists the valid ones). The base preset
is ``--preset``, else the preset the ``--params`` file records
(:func:`epvajax.bench.params_file_preset`), else the command's default; an explicit
``--preset`` that differs from the file's wins (the file's values are applied over it) and a
note on stderr says so.

Output paths (``--out``, ``--plot``, ``--csv``, ``--report``; a command's output folder)
are checked by :func:`check_outputs` before the command does any work: a path whose
directory does not exist, is not writable, or that is itself a directory, is refused in one
line. Missing directories are never created, except an output folder itself (``demo
--out DIR``), whose parent must exist. Figures: the CLI selects matplotlib's file-only Agg
backend (:func:`use_agg`) before it plots, and saves with :func:`epvajax.save_figure`.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile

from epvajax import (
    PARAM_INFO,
    PARAM_NAMES,
    PRESETS,
    EpvaError,
    Progress,
    atomic_write_text,
    check_param_value,
    default_params,
    replace_params,
)
from epvajax.bench import load_params_file, params_file_preset


def add_param_args(p, default_preset="chapter2"):
    """Add ``--preset``, ``--params FILE`` and ``--set NAME=VALUE`` to the parser ``p``."""
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="parameter preset (default: the preset the --params file records, "
                   f"else {default_preset})")
    p.add_argument("--params", metavar="FILE",
                   help="start from the parameters in a fit result JSON (epvajax fit --out); "
                   "its values are applied over the preset")
    p.set_defaults(preset_default=default_preset)
    p.add_argument("--set", dest="set_values", action="append", default=[],
                   metavar="NAME=VALUE", help="set a parameter, SI units (repeatable)")


def parse_set(items):
    """The ``--set NAME=VALUE`` items as ``{NAME: float}`` (SI), each name and value checked."""
    out = {}
    for item in items:
        if "=" not in item:
            raise EpvaError(f"--set {item!r}: expected NAME=VALUE")
        name, _, text = item.partition("=")
        name = name.strip()
        if name not in PARAM_INFO:
            raise EpvaError(
                f"--set: unknown parameter {name!r}; valid names: {', '.join(sorted(PARAM_NAMES))}"
            )
        try:
            value = float(text)
        except ValueError:
            raise EpvaError(f"--set {name}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise EpvaError(f"--set {name}: value must be finite, got {text!r}")
        check_param_value(name, value, "--set")
        out[name] = value
    return out


def choose_preset(explicit, params_path, fallback) -> str:
    """The base preset: `explicit` (``--preset``), else the preset the parameter file
    `params_path` records, else `fallback`."""
    recorded = params_file_preset(params_path) if params_path else None
    return explicit or recorded or fallback


def note_preset_mismatch(explicit, params_path) -> None:
    """One line on stderr where an explicit ``--preset`` differs from the preset the
    ``--params`` file records: the explicit preset is the base, the file's values go over
    it (parameters the file does not list keep the explicit preset's values)."""
    recorded = params_file_preset(params_path) if (explicit and params_path) else None
    if recorded and recorded != explicit:
        print(f"epvajax: note: --preset {explicit} differs from the preset {recorded} that "
              f"{params_path} records; using {explicit} with the file's values over it",
              file=sys.stderr)


def resolve_preset(args) -> str:
    """The preset an invocation starts from (:func:`choose_preset` of its options)."""
    return choose_preset(getattr(args, "preset", None), getattr(args, "params", None),
                         getattr(args, "preset_default", "chapter2"))


def resolve_params(args):
    """The parameters an invocation asks for: preset (:func:`resolve_preset`), then the
    --params file's values, then --set."""
    params = default_params(resolve_preset(args))
    if getattr(args, "params", None):
        note_preset_mismatch(getattr(args, "preset", None), args.params)
        params = load_params_file(args.params, params)
    values = parse_set(getattr(args, "set_values", []) or [])
    return replace_params(params, **values) if values else params


def add_quiet_arg(p, *aliases):
    """Add ``--quiet`` (and `aliases`, e.g. ``--no-progress``): no progress display."""
    p.add_argument("--quiet", *aliases, dest="quiet", action="store_true",
                   help="no progress display on stderr (it shows only on a terminal or in a "
                   "notebook)")


def busy(args, text):
    """A transient status line ``epvajax COMMAND: text ... elapsed`` on stderr while a
    long step runs (:meth:`epvajax.Progress.status`); off with ``--quiet`` and where stderr
    is not a terminal. Use as ``with busy(args, "simulating"):``."""
    name = " ".join(x for x in (getattr(args, "command", None),
                                getattr(args, "control_command", None)) if x)
    return Progress.status(f"epvajax {name}: {text}" if name else f"epvajax: {text}",
                           enabled=False if getattr(args, "quiet", False) else None)


def write_json_atomic(path, obj):
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(os.fspath(path), json.dumps(obj, indent=2, sort_keys=False) + "\n")


def print_json(obj):
    """Print ``obj`` as indented JSON on stdout."""
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


#: Output options every command's paths are checked under (dest -> option).
OUTPUT_OPTIONS = {"out": "--out", "plot": "--plot", "csv": "--csv", "report": "--report"}
#: Options naming files a command reads: an output may not be one of them.
INPUT_DESTS = ("files", "file", "grid", "params", "channels")


def _check_writable_dir(d, what, path) -> None:
    """`d` exists, is a directory and a file can be created in it (tried: a temporary file,
    removed at once); else one line naming `what` and `path`."""
    if not os.path.exists(d):
        raise EpvaError(f"{what} {path}: directory {d} does not exist (it is not created)")
    if not os.path.isdir(d):
        raise EpvaError(f"{what} {path}: {d} is not a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise EpvaError(f"{what} {path}: directory {d} is not writable")
    try:
        fd, probe = tempfile.mkstemp(prefix=".epvajax-check-", dir=d)
    except OSError as e:
        raise EpvaError(f"{what} {path}: cannot write in directory {d} "
                        f"({e.strerror or type(e).__name__})") from None
    os.close(fd)
    os.unlink(probe)


def check_output_path(path, what="--out"):
    """Refuse, before any work, an output file that cannot be written: an empty name, a
    directory, something other than a regular file (a device), or a file whose directory
    does not exist or is not writable (missing directories are not created)."""
    text = os.fspath(path)
    if not str(text).strip():
        raise EpvaError(f"{what}: empty path")
    if os.path.isdir(text):
        raise EpvaError(f"{what} {text}: is a directory")
    if os.path.exists(text) and not os.path.isfile(text):
        raise EpvaError(f"{what} {text}: exists and is not a regular file")
    _check_writable_dir(os.path.dirname(os.path.abspath(text)), what, text)


def check_output_dir(path, what="--out", names=()):
    """Refuse, before any work, an output folder that cannot be used: an existing one must
    be a writable directory in which none of the files `names` is a directory; a missing one
    is created later by the command, so its parent must exist and be writable."""
    text = os.fspath(path)
    if not str(text).strip():
        raise EpvaError(f"{what}: empty path")
    if os.path.exists(text):
        if not os.path.isdir(text):
            raise EpvaError(f"{what} {text}: exists and is not a directory")
        _check_writable_dir(text, what, text)
        for name in names:
            if os.path.isdir(os.path.join(text, name)):
                raise EpvaError(f"{what} {text}: {os.path.join(text, name)} is a directory")
        return
    _check_writable_dir(os.path.dirname(os.path.abspath(text)), what, text)


def check_figure_path(path, what="--plot"):
    """:func:`check_output_path`, and the extension one matplotlib can write (none: PNG)."""
    check_output_path(path, what)
    ext = os.path.splitext(os.fspath(path))[1].lstrip(".").lower()
    if ext:
        from matplotlib.backend_bases import FigureCanvasBase

        formats = FigureCanvasBase.get_supported_filetypes()
        if ext not in formats:
            raise EpvaError(f"{what} {path}: unknown figure format .{ext}; use one of "
                            f"{', '.join('.' + k for k in sorted(formats))}")


def _input_paths(args) -> list[str]:
    """The existing files an invocation reads (its FILE arguments, --params, ...)."""
    out = []
    for dest in INPUT_DESTS:
        v = getattr(args, dest, None)
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(x, (str, os.PathLike)) and os.path.isfile(x):
                out.append(os.fspath(x))
    return out


def check_outputs(args) -> None:
    """Check every output path of an invocation before any work (:data:`OUTPUT_OPTIONS`;
    those named in the parser default ``output_dirs`` are folders, checked with
    :func:`check_output_dir`): writable, not one of the files it reads, no two the same."""
    dirs = getattr(args, "output_dirs", None) or {}
    inputs = _input_paths(args)
    seen = {}
    for dest, what in OUTPUT_OPTIONS.items():
        path = getattr(args, dest, None)
        if not isinstance(path, (str, os.PathLike)):
            continue  # not given (or a flag of the same name)
        if dest in dirs:
            check_output_dir(path, what, dirs[dest])
            continue
        (check_figure_path if dest == "plot" else check_output_path)(path, what)
        real = os.path.realpath(path)
        if real in seen:
            raise EpvaError(f"{what} {path}: the same file as {seen[real]}")
        seen[real] = what
        for f in inputs:
            if os.path.exists(real) and os.path.samefile(real, f):
                raise EpvaError(f"{what} {path}: is an input of this command; choose another "
                                "output file (inputs are never overwritten)")


def finite_or_none(x, scale=1.0, ndigits=6):
    """``x * scale`` rounded to ``ndigits`` decimals, or ``None`` where ``x`` is not finite."""
    x = float(x)
    return round(x * scale, ndigits) if math.isfinite(x) else None


def use_agg():
    """Select matplotlib's non-interactive Agg backend: the CLI only writes figures to files.
    Called by each subcommand before it draws its first figure."""
    import matplotlib

    matplotlib.use("Agg")
