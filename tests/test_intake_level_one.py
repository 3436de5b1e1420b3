"""Intake loop on the level-one plant (bench preset, 80 psi air, 90 psi oil, 25 % duty) at
1200 rpm (25 ms on-time, with holding: the lift integrator's step transfer on) and 5000 rpm
(6 ms on-time, without holding: the no-hold model reduction): the closed loop's reference
steps."""

import numpy as np
import pytest

from epvajax.intake import delta1_exact, delta1_hat, intake_run, level_one_settings
from epvajax.level_two import level_two_cycle
from tests.helpers.intake import level_one_reduced

#: Per speed: the level-one lag for 9 mm (ms; experiments/out/ch5_calibration.json), the
#: reference steps (mm), closed-loop cycles per step, whether solenoid 1 holds past the peak.
CASES = {
    1200.0: dict(lag_ms=5.0016, refs=[9.0, 6.0, 10.0, 7.0, 9.0], per=6, hold=True),
    5000.0: dict(lag_ms=5.06, refs=[9.0, 6.0, 10.0], per=4, hold=False),
}


@pytest.fixture(scope="module", params=sorted(CASES), ids=lambda r: f"{r:g}rpm")
def reduced(request):
    rpm = request.param
    return rpm, *level_one_reduced(rpm, CASES[rpm]["lag_ms"])


@pytest.mark.slow
@pytest.mark.parametrize("reduced", [5000.0], indirect=True, ids=["5000rpm"])
def test_no_hold_reduction_follows_the_level_one_lift_against_the_lag(reduced):
    rpm, _, model, info = reduced
    assert info["hold"] is False  # solenoid 1 is released before the peak (Table 5.2)
    assert info["opening_rms"] < 0.2e-3
    # the reduced model's peak at the reduction's lags against the level-one peaks
    for lag, peak in zip(info["lags"], info["peaks"]):
        y2 = float(level_two_cycle(model, lag, 6e-3).y_max)
        assert abs(y2 - peak) < 0.4e-3, (lag, y2, peak)
    # the exact feedforward inverts it at 9 mm near the level-one lag (not at its limits)
    lag9 = float(delta1_hat(delta1_exact(model, model.c_f1, 9e-3), model.dt1, model.dt2))
    assert lag9 == pytest.approx(CASES[rpm]["lag_ms"] * 1e-3, abs=0.3e-3)


@pytest.mark.slow
def test_closed_loop_reaches_each_reference_by_the_second_cycle(reduced):
    """Noise-free level-one plant: within 0.5 mm from the second closed-loop cycle at each
    reference on (Sec. 5.3.2's criterion; the thesis's 5000 rpm figure). At 1200 rpm the
    7 mm step's second cycle misses without the step transfer."""
    rpm, p, model, info = reduced
    case = CASES[rpm]
    assert info["hold"] is case["hold"]
    settings = level_one_settings(info, lag_init=case["lag_ms"] * 1e-3)
    _, rec = intake_run(p, rpm=rpm, lag_ms=case["lag_ms"], references_mm=case["refs"],
                        cycles_per_step=case["per"], plant="level_one", model=model,
                        settings=settings)
    closed = np.asarray(rec["closed"]).astype(bool)
    assert closed.any()
    err = np.abs(np.asarray(rec["peak"])[closed] - np.asarray(rec["reference"])[closed])
    err = err.reshape(len(case["refs"]), case["per"])
    assert np.all(err[:, 1:] < 0.5e-3), err
    if case["hold"]:
        # the fitted slope of the feedforward's error against the lift is negative: the
        # model asks too little lag below 9 mm and too much above (level_one_model)
        assert float(rec["feedforward_slope"][-1]) < 0.0
