"""The sweep tests' stand-in model (``tests/helpers/sweep.py``) against its exact solution."""

from __future__ import annotations

import jax
import numpy as np

import epvajax
from tests.helpers.sweep import exact_lift, oscillator_point_fn, standin_params


def test_standin_matches_exact_solution():
    p = standin_params()
    op = epvajax.OperatingPoint(30.0, 40.0, 0.3, 3.0)
    drive = op.drive()
    dt = 40e-6
    fn = oscillator_point_fn(1, dt, 40e-3)
    got = jax.jit(fn)(p, drive)
    assert int(got["result"]) == 0
    t = np.arange(int(40e-3 / dt)) * dt
    force = float((drive.supply - p.p_atm) * np.pi * p.r_p**2)
    x = exact_lift(t, float(p.mass), float(p.c_f), float(p.k_p), force, float(drive.on_time))
    np.testing.assert_allclose(float(got["peak_lift"]), x.max(), rtol=1e-6)
    assert float(got["peak_time"]) == t[np.argmax(x)]
    np.testing.assert_allclose(float(got["lift_integral"]), x.sum() * dt, rtol=1e-5)
