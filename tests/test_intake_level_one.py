"""Intake loop on the level-one plant at 5000 rpm (bench preset, 80 psi air, 90 psi oil,
6 ms on-time): the no-hold model reduction and the closed loop's reference steps."""

import numpy as np
import pytest

import epvajax as ej
from epvajax.intake import intake_run
from epvajax.intake._feedforward import delta1_exact, delta1_hat
from epvajax.intake._variation import level_one_model, level_one_settings
from epvajax.level_two import level_two_cycle

RPM = 5000.0
LAG_9MM_MS = 5.06  # level-one lag for 9 mm at 5000 rpm (experiments/out/ch5_calibration.json)


@pytest.fixture(scope="module")
def reduced():
    p = ej.default_params("bench")
    return p, *level_one_model(p, RPM, 80.0, 90.0, 0.25, LAG_9MM_MS)


@pytest.mark.slow
def test_no_hold_reduction_follows_the_level_one_lift_against_the_lag(reduced):
    _, model, info = reduced
    assert info["hold"] is False  # solenoid 1 is released before the peak (Table 5.2)
    assert info["opening_rms"] < 0.2e-3
    # the reduced model's peak at the reduction's lags against the level-one peaks
    for lag, peak in zip(info["lags"], info["peaks"]):
        y2 = float(level_two_cycle(model, lag, 6e-3).y_max)
        assert abs(y2 - peak) < 0.4e-3, (lag, y2, peak)
    # the exact feedforward inverts it at 9 mm near the level-one lag (not at its limits)
    lag9 = float(delta1_hat(delta1_exact(model, model.c_f1, 9e-3), model.dt1, model.dt2))
    assert lag9 == pytest.approx(LAG_9MM_MS * 1e-3, abs=0.3e-3)


@pytest.mark.slow
def test_closed_loop_reaches_each_reference_by_the_second_cycle(reduced):
    """Noise-free level-one plant, 9 -> 6 -> 10 mm: within 0.5 mm by the second closed-loop
    cycle at each reference (the thesis's 5000 rpm figure, Sec. 5.3.2)."""
    p, model, info = reduced
    settings = level_one_settings(info, lag_init=LAG_9MM_MS * 1e-3)
    res, rec = intake_run(p, rpm=RPM, lag_ms=LAG_9MM_MS, references_mm=[9.0, 6.0, 10.0],
                          cycles_per_step=4, plant="level_one", model=model,
                          settings=settings)
    closed = np.asarray(rec["closed"]).astype(bool)
    assert closed.any()
    err = np.abs(np.asarray(rec["peak"])[closed] - np.asarray(rec["reference"])[closed])
    for k in range(3):
        assert np.all(err[4 * k + 1:4 * k + 4] < 0.5e-3), (k, err)
