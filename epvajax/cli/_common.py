"""Options shared by several subcommands: parameters (--preset, --params, --set), output.

Every subcommand that simulates takes ``--preset NAME``, ``--params result.json`` (start
from a fit result, see :func:`epvajax.bench.load_params_file`) and ``--set NAME=VALUE`` (SI
units, repeatable; an unknown name is an error that lists the valid ones). Figures: the
CLI selects matplotlib's file-only Agg backend (:func:`use_agg`) before it plots, and saves
with :func:`epvajax.save_figure`.
"""

from __future__ import annotations

import json
import math
import os
import sys

from epvajax import (
    PARAM_INFO,
    PARAM_NAMES,
    PRESETS,
    EpvaError,
    atomic_write_text,
    default_params,
    replace_params,
)
from epvajax.bench import load_params_file


def add_param_args(p, default_preset="chapter2"):
    """Add ``--preset``, ``--params FILE`` and ``--set NAME=VALUE`` to the parser ``p``."""
    p.add_argument("--preset", default=default_preset, choices=sorted(PRESETS),
                   help=f"parameter preset (default {default_preset})")
    p.add_argument("--params", metavar="FILE",
                   help="start from the parameters in a fit result JSON (epvajax fit --out)")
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
        out[name] = value
    return out


def resolve_params(args):
    """The parameters an invocation asks for: preset, then --params file, then --set."""
    params = default_params(args.preset)
    if getattr(args, "params", None):
        params = load_params_file(args.params, params)
    values = parse_set(getattr(args, "set_values", []) or [])
    return replace_params(params, **values) if values else params


def write_json_atomic(path, obj):
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(os.fspath(path), json.dumps(obj, indent=2, sort_keys=False) + "\n")


def print_json(obj):
    """Print ``obj`` as indented JSON on stdout."""
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


def check_output_path(path, what="--out"):
    """Fail early (before any simulation) if the output's directory does not exist."""
    d = os.path.dirname(os.path.abspath(os.fspath(path)))
    if not os.path.isdir(d):
        raise EpvaError(f"{what} {path}: directory {d} does not exist")
    if os.path.isdir(path):
        raise EpvaError(f"{what} {path}: is a directory")


def finite_or_none(x, scale=1.0, ndigits=6):
    """``x * scale`` rounded to ``ndigits`` decimals, or ``None`` where ``x`` is not finite."""
    x = float(x)
    return round(x * scale, ndigits) if math.isfinite(x) else None


def use_agg():
    """Select matplotlib's non-interactive Agg backend: the CLI only writes figures to files.
    Called by each subcommand before it draws its first figure."""
    import matplotlib

    matplotlib.use("Agg")
