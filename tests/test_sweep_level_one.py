"""The sweep on the real level-one model agrees with point-by-point simulate + metrics.

Slow (each compiles the level-one solve under vmap, 10-20 s here).
"""

from __future__ import annotations

import numpy as np
import pytest

import epvajax
from epvajax.sweeps import LEVEL_ONE_COLUMNS, grid_from_dict, plot_sweep, sweep

pytestmark = pytest.mark.slow

#: Absolute tolerances by the unit ending the column's name (checked in this order).
ATOL = (("_mm_ms", 1e-3), ("_m_s", 1e-4), ("_mm", 1e-5), ("_ms", 1e-3), ("_mg", 1e-4))


def _atol(col):
    return next(tol for suffix, tol in ATOL if col.endswith(suffix))


# Four of the thesis's points (Tables 2.1-2.2) plus one whose lag does not fit.
POINTS = [
    dict(supply_psi=30, period_ms=100, duty=0.3, lag_ms=3),
    dict(supply_psi=40, period_ms=40, duty=0.25, lag_ms=5),
    dict(supply_psi=40, period_ms=24, duty=0.3, lag_ms=5),
    dict(supply_psi=30, period_ms=24, duty=0.3, lag_ms=3),
    dict(supply_psi=30, period_ms=24, duty=0.25, lag_ms=6.5),  # lag >= on-time (6 ms)
]


def _reference(params, op, cycles):
    tr = epvajax.simulate(params, op, cycles)
    n = tr.lift.shape[-1] // cycles
    last = lambda a: a[..., (cycles - 1) * n:]  # noqa: E731
    m = epvajax.metrics.cycle_metrics(last(tr.t) - last(tr.t)[0], last(tr.lift),
                                      last(tr.velocity), last(tr.air_mass_in))
    return m, int(tr.result)


def test_level_one_sweep_equals_simulate(tmp_path):
    p = epvajax.default_params()
    res = sweep(p, grid_from_dict({"points": POINTS}), chunk_size=4)
    t = res.table
    assert list(t["status"]) == ["ok"] * 4 + ["invalid"]
    for i, pt in enumerate(POINTS[:4]):
        m, code = _reference(p, epvajax.OperatingPoint(**pt), 1)
        assert code == 0 and t["solver_result"][i] == 0
        for key, col, scale in LEVEL_ONE_COLUMNS:
            if key == "end_lift":
                continue
            want = float(getattr(m, key)) * scale
            # vmapped and unbatched solves differ in the last bits of the vectorised
            # transcendental functions, which the adaptive step control turns into
            # differences of the order of the tolerance (1e-6); the first peak is found on
            # the 40 us sample grid, so it (and the rise time) may move by one sample.
            atol = 0.041 if key in ("first_peak_time", "rise_time") else _atol(col)
            np.testing.assert_allclose(t[col][i], want, rtol=1e-4, atol=atol, err_msg=col)
    # the thesis's 5 ms lag lifts the valve further than 3 ms (Sec. 2.4.2)
    assert t["peak_lift_mm"][2] > t["peak_lift_mm"][3]
    assert 2.0 < t["peak_lift_mm"][0] < 12.0
    path = epvajax.save_figure(plot_sweep(res), tmp_path / "maps.png")
    assert open(path, "rb").read(4) == b"\x89PNG"


def test_level_one_two_cycles_reports_the_second():
    p = epvajax.default_params()
    pts = POINTS[1:3]
    res = sweep(p, grid_from_dict({"sweep": {"cycles": 2}, "points": pts}))
    t = res.table
    assert list(t["status"]) == ["ok", "ok"]
    for i, pt in enumerate(pts):
        m, code = _reference(p, epvajax.OperatingPoint(**pt), 2)
        # one solve over two periods vs two chained solves: equal to the tolerances
        np.testing.assert_allclose(t["peak_lift_mm"][i], float(m.peak_lift) * 1e3, rtol=1e-4)
        np.testing.assert_allclose(t["opening_time_ms"][i], float(m.opening_time) * 1e3,
                                   atol=2e-3)
        np.testing.assert_allclose(t["closing_time_ms"][i], float(m.closing_time) * 1e3,
                                   atol=2e-3)
