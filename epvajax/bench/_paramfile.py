"""Parameter files: start a simulation from a fit result (``--params result.json``).

Two JSON shapes are accepted:

- a fit result as written by ``epvajax fit --out``:
  ``{"parameters": {NAME: {"value": v, "stderr": ..., "ci95": [...]}, ...}, ...}``
  (only ``value`` is used; values are SI, as everywhere in epvajax);
- a flat object ``{NAME: value, ...}`` (SI values).

Names are the public parameter names of :data:`epvajax.PARAM_INFO`. Nuisance parameters of a
fit (names starting ``nuisance.``, e.g. a recording's sensor offset) describe the data, not
the actuator, and are skipped.
"""

from __future__ import annotations

import json
import math
import os

from .._errors import EpvaError
from .._params import PARAM_INFO, Params, replace_params


def read_params_values(path) -> dict[str, float]:
    """The ``{NAME: SI value}`` pairs of a parameter file (see the module docstring)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise EpvaError(f"{path}: no such file")
    if os.path.isdir(path):
        raise EpvaError(f"{path}: is a directory, not a parameter file")
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except UnicodeDecodeError:
        raise EpvaError(f"{path}: binary file, not a JSON parameter file") from None
    except json.JSONDecodeError as e:
        raise EpvaError(
            f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})"
        ) from None
    if not isinstance(doc, dict):
        raise EpvaError(f"{path}: expected a JSON object of parameters")
    if "parameters" in doc:
        entries = doc["parameters"]
        if not isinstance(entries, dict):
            raise EpvaError(f"{path}: 'parameters' must be an object of NAME: {{\"value\": ...}}")
    else:
        entries = doc
    if not entries:
        raise EpvaError(f"{path}: no parameters in the file")
    out = {}
    for name, entry in entries.items():
        if name.startswith("nuisance."):
            continue
        if name not in PARAM_INFO:
            raise EpvaError(f"{path}: unknown parameter {name!r}")
        v = entry.get("value") if isinstance(entry, dict) else entry
        if isinstance(entry, dict) and "value" not in entry:
            raise EpvaError(f"{path}: parameter {name!r} has no 'value'")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise EpvaError(f"{path}: parameter {name!r}: value {v!r} is not a number")
        if not math.isfinite(v):
            raise EpvaError(f"{path}: parameter {name!r}: value {v!r} is not finite")
        out[name] = float(v)
    return out


def load_params_file(path, base: Params) -> Params:
    """``base`` with the values of a parameter file (fit result or flat JSON) applied.

    **Arguments:**

    - `path`: the JSON file.
    - `base`: the parameters to start from (e.g. ``default_params(preset)``).

    **Returns:** a new :class:`epvajax.Params`. Raises :class:`epvajax.EpvaError` with one
    line naming the file on any problem.
    """
    values = read_params_values(path)
    return replace_params(base, **values) if values else base
