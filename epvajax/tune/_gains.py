"""Gains files: the settings a tuning found, and what they were tuned for (JSON).

One file per valve and speed::

    {"valve": "intake", "rpm": 1200.0, "plant": "level_one",
     "settings": {"ki_lift": 0.61, ...},
     "tuned_for": {"references_mm": [...], "runs": 8, "cycles_per_step": 10, "seeds": [...],
                   "weights": {...}, "iterations": 40, "cost_before": ..., "cost_after": ...},
     "epvajax_version": "0.1.0"}

Shared by both valves: :func:`read_gains` checks the layout, :func:`apply_gains` puts the
values into a settings Module and refuses names it does not have.
"""

from __future__ import annotations

import dataclasses
import json
import math

import equinox as eqx

from .._errors import EpvaError
from .._io import atomic_write_text

#: The valves a gains file can be for.
VALVES = ("intake", "exhaust")


def write_gains(path, valve: str, rpm: float, plant: str, settings: dict, tuned_for: dict,
                ) -> dict:
    """Write a gains file atomically (layout: module doc).

    **Arguments:** `path`; `valve` ``"intake"`` or ``"exhaust"``; `rpm`; `plant` the plant
    the gains are for; `settings` ``{name: value}`` (SI, as the valve's settings Module
    names them); `tuned_for` a JSON-ready dict of what the tuning used.

    **Returns:** the written dict.
    """
    from .. import __version__

    if valve not in VALVES:
        raise EpvaError(f"gains: valve must be one of {VALVES}, got {valve!r}")
    doc = dict(valve=valve, rpm=float(rpm), plant=str(plant),
               settings={k: float(v) for k, v in settings.items()},
               tuned_for=tuned_for, epvajax_version=__version__)
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    return doc


def read_gains(path):
    """Read a gains file. **Returns** ``(valve, settings, meta)``: the valve, the settings
    ``{name: float}`` and the rest of the file (``rpm``, ``plant``, ``tuned_for``,
    ``epvajax_version``). Raises :class:`~epvajax.EpvaError` (one line, naming the file and
    the key) on a file that is not a gains file."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise EpvaError(f"{path}: not JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise EpvaError(f"{path}: a gains file is a JSON object")
    valve = doc.get("valve")
    if valve not in VALVES:
        raise EpvaError(f"{path}: 'valve' must be one of {VALVES}, got {valve!r}")
    settings = doc.get("settings")
    if not isinstance(settings, dict) or not settings:
        raise EpvaError(f"{path}: 'settings' must be a non-empty object of name: value")
    out = {}
    for k, v in settings.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise EpvaError(f"{path}: settings.{k} must be a finite number, got {v!r}")
        out[str(k)] = float(v)
    meta = {k: v for k, v in doc.items() if k not in ("valve", "settings")}
    return valve, out, meta


def _field_names(settings) -> set:
    return {f.name for f in dataclasses.fields(settings)}


def apply_gains(settings, overrides: dict, *, valve: str, expected_valve: str,
                source: str = "gains"):
    """``settings`` (an ``eqx.Module`` of the valve's settings) with ``overrides`` put in.

    Refuses, one line each: a file for the other valve (``valve != expected_valve``), a name
    the settings do not have, a name that is static (not a number the loop takes).
    **Returns** the new settings.
    """
    if valve != expected_valve:
        raise EpvaError(f"{source}: gains for the {valve} valve, not the {expected_valve}")
    names = _field_names(settings)
    static = {f.name for f in dataclasses.fields(settings) if f.metadata.get("static")}
    for k in overrides:
        if k not in names:
            raise EpvaError(f"{source}: unknown {expected_valve} setting {k!r}")
        if k in static or not isinstance(getattr(settings, k), int | float):
            raise EpvaError(f"{source}: setting {k!r} is not a tunable number")
    keys = list(overrides)
    if not keys:
        return settings
    vals = tuple(type(getattr(settings, k))(overrides[k]) for k in keys)
    return eqx.tree_at(lambda s: tuple(getattr(s, k) for k in keys), settings, vals)
