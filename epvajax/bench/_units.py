"""The units a recording's channels may be in: names, what they measure, factor to SI.

One table for the channel map (``unit = "um"``), the bench CSV's column names
(``lift_mm``), and the units that MAT and MDF files state for their channels. Pressures are
gauge or absolute as the map or the format says; the factor here is only the scale (bar ->
Pa), the reference (``+ P_ATM`` for gauge) is applied by the caller.
"""

from __future__ import annotations

from ..units import MM, MS, PSI, US

#: Unit name -> (quantity, factor to SI).
UNITS = {
    "s": ("time", 1.0),
    "ms": ("time", MS),
    "us": ("time", US),
    "m": ("length", 1.0),
    "mm": ("length", MM),
    "um": ("length", 1e-6),
    "in": ("length", 0.0254),  # exact (international inch)
    "A": ("current", 1.0),
    "mA": ("current", 1e-3),
    "Pa": ("pressure", 1.0),
    "kPa": ("pressure", 1e3),
    "MPa": ("pressure", 1e6),
    "mbar": ("pressure", 1e2),
    "bar": ("pressure", 1e5),
    "psi": ("pressure", PSI),
    "1": ("command", 1.0),  # a 0/1 command, dimensionless
    "V": ("command", 1.0),  # a command recorded as a voltage (with a threshold)
}

#: What each Recording field measures (``t`` is the time axis).
QUANTITY = {
    "t": "time",
    "lift": "length",
    "sol1_cmd": "command",
    "sol2_cmd": "command",
    "sol1_current": "current",
    "sol2_current": "current",
    "supply": "pressure",
    "oil": "pressure",
    "chamber": "pressure",
    "cylinder": "pressure",
}

#: Other spellings of a unit, as files write them.
_ALIASES = {
    "\u00b5m": "um", "\u03bcm": "um", "micron": "um", "\u00b5s": "us", "\u03bcs": "us",
    "sec": "s", "inch": "in", "-": "1", "bool": "1",
}
#: Pressure units with the reference in the name (``psia``, ``barg``).
_REFERENCED = {"psia": ("psi", "absolute"), "psig": ("psi", "gauge"),
               "bara": ("bar", "absolute"), "barg": ("bar", "gauge")}


def units_of(quantity: str) -> list[str]:
    """The unit names for ``quantity`` (``"length"``, ``"pressure"``, ...), in table order."""
    return [u for u, (q, _) in UNITS.items() if q == quantity]


def factor(unit: str) -> float:
    """The factor from ``unit`` (a key of :data:`UNITS`) to SI."""
    return UNITS[unit][1]


def parse_file_unit(text) -> tuple[str | None, str | None]:
    """A unit as a file states it -> ``(unit name or None if not one of ours, reference)``.

    Brackets and spaces are dropped (``"[mm]"`` -> ``"mm"``), micro signs read as ``u``, and
    ``psia``/``barg`` give the reference (``"absolute"``/``"gauge"``; else ``None``); ``"-"``
    is a dimensionless ``"1"``. An empty unit (not stated) is the caller's to skip.
    """
    s = str(text).strip()
    if len(s) > 1 and s[0] + s[-1] in ("[]", "()"):
        s = s[1:-1].strip()
    if s in _REFERENCED:
        return _REFERENCED[s]
    for suffix, ref in (("abs", "absolute"), ("(a)", "absolute"), ("(g)", "gauge")):
        if s.endswith(suffix):
            base = s[: -len(suffix)].strip()
            if UNITS.get(base, ("",))[0] == "pressure":
                return base, ref
    s = _ALIASES.get(s, s)
    return (s if s in UNITS else None), None
