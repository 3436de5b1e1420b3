"""Intake loop on the level-one plant at 1200 rpm (bench preset, 80 psi air, 90 psi oil,
25 ms on-time, with holding): reference steps with the lift integrator's step transfer."""

import numpy as np
import pytest

import epvajax as ej
from epvajax.intake import intake_run
from epvajax.intake._variation import level_one_model, level_one_settings

RPM = 1200.0
LAG_9MM_MS = 5.0016  # level-one lag for 9 mm at 1200 rpm (intake._variation.sensitivities)
REFS = [9.0, 6.0, 10.0, 7.0, 9.0]
PER = 6


@pytest.fixture(scope="module")
def reduced():
    p = ej.default_params("bench")
    return p, *level_one_model(p, RPM, 80.0, 90.0, 0.25, LAG_9MM_MS)


def _errors(p, model, info, **kw):
    settings = level_one_settings(info, lag_init=LAG_9MM_MS * 1e-3, **kw)
    _, rec = intake_run(p, rpm=RPM, lag_ms=LAG_9MM_MS, references_mm=REFS,
                        cycles_per_step=PER, plant="level_one", model=model, settings=settings)
    closed = np.asarray(rec["closed"]).astype(bool)
    assert closed.any()
    err = np.abs(np.asarray(rec["peak"])[closed] - np.asarray(rec["reference"])[closed])
    return err.reshape(len(REFS), PER), rec


@pytest.mark.slow
def test_closed_loop_reaches_each_reference_by_the_second_cycle(reduced):
    """Noise-free level-one plant, 9 -> 6 -> 10 -> 7 -> 9 mm: within 0.5 mm from the second
    closed-loop cycle at each reference on (Sec. 5.3.2's criterion). Without the step
    transfer the 7 mm step's second cycle is 0.75 mm short (measured)."""
    p, model, info = reduced
    assert info["hold"] is True
    err, rec = _errors(p, model, info)
    assert np.all(err[:, 1:] < 0.5e-3), err
    # the fitted slope of the feedforward's error against the lift is negative: the model
    # asks too little lag below 9 mm and too much above (level_one_model)
    assert float(rec["feedforward_slope"][-1]) < 0.0
