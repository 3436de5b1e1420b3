"""Parameter files: start a simulation from a fit result (``--params result.json``).

Two JSON shapes are accepted:

- a fit result as written by ``epvajax fit --out``: its ``"model_parameters"``
  (``{NAME: value}`` of every parameter of the fitted model, the fitted values in place)
  restore exactly that model; a result without them (or any document with
  ``{"parameters": {NAME: {"value": v, "stderr": ..., "ci95": [...]}, ...}}``) gives the
  fitted values only (``value`` is used), on top of the base parameters;
- a flat object ``{NAME: value, ...}``.

Values are SI, as everywhere in epvajax. Names are the public parameter names of
:data:`epvajax.PARAM_INFO`; a value that is not finite, outside its range, or that breaks a
relation between parameters (:func:`epvajax.check_params`) is an error naming the file and
the parameter. Nuisance parameters of a fit (names starting ``nuisance.``, e.g. a
recording's sensor offset) describe the data, not the actuator, and are skipped. A
top-level ``"preset"`` names the preset the values belong to (:func:`params_file_preset`).
"""

from __future__ import annotations

import json
import math
import os

from .._errors import EpvaError
from .._params import PARAM_INFO, PRESETS, Params, check_param_value, params_from_dict


def _read_doc(path) -> dict:
    """The top-level JSON object of a parameter file; one-line errors naming the file."""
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
    return doc


def params_file_preset(path) -> str | None:
    """The preset a parameter file records (top-level key ``"preset"``), or ``None``.

    A fit result written by the CLI records the preset it was fitted on, so that a
    simulation started from the file can use the same base parameters. An unknown preset
    name (or a non-string) raises :class:`epvajax.EpvaError` naming the file.
    """
    doc = _read_doc(path)
    preset = doc.get("preset")
    if preset is None:
        return None
    if not isinstance(preset, str) or preset not in PRESETS:
        raise EpvaError(
            f"{os.fspath(path)}: 'preset' {preset!r} is unknown; "
            f"valid presets: {', '.join(PRESETS)}"
        )
    return preset


def _entries(doc: dict, path: str) -> tuple[dict, bool]:
    """The ``{NAME: entry}`` mapping of a parameter document, and whether it is a complete
    model (a fit result's ``"model_parameters"``)."""
    for key, complete in (("model_parameters", True), ("parameters", False)):
        if key in doc:
            entries = doc[key]
            if not isinstance(entries, dict):
                shape = "NAME: value" if complete else 'NAME: {"value": ...}'
                raise EpvaError(f"{path}: {key!r} must be an object of {shape}")
            return entries, complete
    return {k: v for k, v in doc.items() if k != "preset"}, False


def read_params_values(path) -> dict[str, float]:
    """The ``{NAME: SI value}`` pairs of a parameter file (see the module docstring).

    Each value must be a finite number inside its range (:data:`epvajax.PARAM_INFO`);
    a fit result's ``"model_parameters"`` must name every parameter.
    """
    path = os.fspath(path)
    entries, complete = _entries(_read_doc(path), path)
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
        check_param_value(name, float(v), path)
        out[name] = float(v)
    if complete:
        missing = [n for n in PARAM_INFO if n not in out]
        if missing:
            raise EpvaError(f"{path}: 'model_parameters' misses {len(missing)} parameter(s), "
                            f"first {missing[0]!r}")
    return out


def load_params_file(path, base: Params) -> Params:
    """``base`` with the values of a parameter file (fit result or flat JSON) applied.

    **Arguments:**

    - `path`: the JSON file.
    - `base`: the parameters to start from (e.g. ``default_params(preset)``, the preset
      from :func:`params_file_preset`). A fit result that records its
      ``"model_parameters"`` replaces every leaf: the model it gives is the fitted one,
      bit for bit, whatever the base.

    **Returns:** a new :class:`epvajax.Params`. Raises :class:`epvajax.EpvaError` with one
    line naming the file on any problem (also where the values break a relation between
    parameters, with the base's values for the others).
    """
    path = os.fspath(path)
    return params_from_dict(read_params_values(path), base, where=path)
