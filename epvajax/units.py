"""Unit conversions at the edges (CLI, CSV, plots). SI inside, always.

Every constant here has its source beside it. Pressures that the thesis gives in psi are
gauge pressures (it says so in chapter 4); the model works in absolute pascals, so the
conversion from a thesis figure is ``P_abs = P_ATM + psi * PSI``.
"""

from __future__ import annotations

#: Pascal per psi (exact: 1 lbf/in^2 = 4.4482216152605 N / 0.00064516 m^2).
PSI = 6894.757293168361
#: Standard atmosphere, Pa (ISO 2533). Used as the bench's ambient pressure.
P_ATM = 101325.0
#: Metre per millimetre.
MM = 1e-3
#: Second per millisecond.
MS = 1e-3
#: Second per microsecond.
US = 1e-6
#: The bench's sample period, s: 40 us (thesis Sec. 3.5 and 5.2.2, CPU #2 at 40 us).
BENCH_DT = 40e-6


def psi_to_pa(psi):
    """Gauge psi -> gauge Pa."""
    return psi * PSI


def pa_to_psi(pa):
    """Gauge Pa -> gauge psi."""
    return pa / PSI


def psig_to_pa_abs(psi):
    """Gauge psi -> absolute Pa (ambient = standard atmosphere)."""
    return P_ATM + psi * PSI


def pa_abs_to_psig(pa):
    """Absolute Pa -> gauge psi."""
    return (pa - P_ATM) / PSI


def mm_to_m(mm):
    """mm -> m."""
    return mm * MM


def m_to_mm(m):
    """m -> mm."""
    return m / MM


def ms_to_s(ms):
    """ms -> s."""
    return ms * MS


def s_to_ms(s):
    """s -> ms."""
    return s / MS


def rpm_to_period_s(rpm):
    """Engine speed -> valve event period of a four-stroke engine (one event per two revs).

    The thesis pairs 1200 rpm with 100 ms, 3000 rpm with 40 ms and 5000 rpm with 24 ms
    (Sec. 2.4.1, 3.3.3): period = 120 / rpm seconds.
    """
    return 120.0 / rpm


def period_s_to_rpm(period_s):
    """Valve event period, s -> engine speed, rpm (inverse of :func:`rpm_to_period_s`)."""
    return 120.0 / period_s
