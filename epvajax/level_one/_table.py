"""The chapter-2 operating matrix as a table beside the responses the thesis reports."""

from __future__ import annotations

import math

from ._metrics import trace_metrics
from ._thesis import CH2_REPORTED


def _finite_or_none(x, scale=1.0, ndigits=6):
    """``x * scale`` rounded to ``ndigits`` decimals, or ``None`` where ``x`` is not finite."""
    x = float(x)
    return round(x * scale, ndigits) if math.isfinite(x) else None


def matrix_table(ops, trace) -> list[dict]:
    """One row per operating point of a simulated matrix, beside the thesis (Sec. 2.4.2).

    **Arguments:**

    - `ops`: the operating points (e.g. :func:`epvajax.thesis_matrix`, Tables 2.1-2.2).
    - `trace`: their batched :class:`epvajax.Trace` (e.g. from :func:`epvajax.simulate_matrix`).

    **Returns:** a list of dicts, one per point in the order of ``ops``: ``supply_psi``,
    ``period_ms``, ``duty``, ``lag_ms``; the model's ``peak_lift_mm``, ``rise_time_ms``,
    ``opening_time_ms``, ``closing_time_ms`` and ``seating_velocity_m_s`` (4 decimals,
    ``None`` where undefined); and ``thesis_peak_lift_mm``, ``thesis_rise_time_ms``, the
    values the thesis reports for the point (:data:`CH2_REPORTED`; ``None`` where it
    reports none).
    """
    m = trace_metrics(trace)
    rows = []
    for k, op in enumerate(ops):
        rep = CH2_REPORTED.get((op.supply_psi, op.period_ms, op.duty, op.lag_ms), (None, None))
        rows.append(dict(
            supply_psi=op.supply_psi, period_ms=op.period_ms, duty=op.duty, lag_ms=op.lag_ms,
            peak_lift_mm=_finite_or_none(m.peak_lift[k], 1e3, 4),
            rise_time_ms=_finite_or_none(m.rise_time[k], 1e3, 4),
            opening_time_ms=_finite_or_none(m.opening_time[k], 1e3, 4),
            closing_time_ms=_finite_or_none(m.closing_time[k], 1e3, 4),
            seating_velocity_m_s=_finite_or_none(m.seating_velocity[k], 1.0, 4),
            thesis_peak_lift_mm=rep[0], thesis_rise_time_ms=rep[1],
        ))
    return rows


def _cell(v, width, decimals=2):
    """``v`` in a field of ``width`` characters, or a right-aligned dash for ``None``."""
    return f"{v:{width}.{decimals}f}" if v is not None else " " * (width - 1) + "-"


def format_matrix_table(rows: list[dict]) -> str:
    """The rows of :func:`matrix_table` as a fixed-width text table (no trailing newline).

    **Arguments:** `rows` as returned by :func:`matrix_table`.

    **Returns:** the header, a rule, one line per row (supply psi, period ms, duty, lag ms;
    peak lift mm and the thesis's; rise time ms and the thesis's; opening and closing time
    ms; seating velocity m/s) and a closing line citing Sec. 2.4.2.
    """
    hdr = (f"{'psi':>4} {'period':>6} {'duty':>5} {'lag':>4} | {'peak mm':>8} {'thesis':>6} |"
           f" {'rise ms':>7} {'thesis':>6} | {'open ms':>7} {'close ms':>8} {'seat m/s':>8}")
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        lines.append(
            f"{r['supply_psi']:4.0f} {r['period_ms']:6.0f} {r['duty']:5.2f} {r['lag_ms']:4.1f} |"
            f" {_cell(r['peak_lift_mm'], 8)} {_cell(r['thesis_peak_lift_mm'], 6, 1)} |"
            f" {_cell(r['rise_time_ms'], 7)} {_cell(r['thesis_rise_time_ms'], 6, 1)} |"
            f" {_cell(r['opening_time_ms'], 7)} {_cell(r['closing_time_ms'], 8)}"
            f" {_cell(r['seating_velocity_m_s'], 8)}"
        )
    lines.append("thesis: Sec. 2.4.2 (40 psi rise times: 4-6 ms for all six figures)")
    return "\n".join(lines)
