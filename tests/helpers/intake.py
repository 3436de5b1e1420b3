"""Shared set-ups of the intake tests: the bench point's level-two plant parameters and the
level-one model reduction at a speed."""

import epvajax as ej
from epvajax.intake import level_one_model
from epvajax.level_two import air_fraction_for_lift, level_two_params

#: The Table 5.1 bench point: 80 psi air, 90 psi oil, 100 ms period, 25 % duty, 5 ms lag.
BENCH_OP = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90)


def bench_level_two(**param_overrides):
    """The bench preset (with ``param_overrides``) at the Table 5.1 point with its air force
    calibrated to 9 mm. Returns ``(params, drive, air_fraction, level_two_params)``."""
    p = ej.default_params("bench")
    if param_overrides:
        p = ej.replace_params(p, **param_overrides)
    d = BENCH_OP.drive()
    fr = air_fraction_for_lift(p, d, 9e-3)
    return p, d, fr, level_two_params(p, d, air_fraction=fr)


def level_one_reduced(rpm, lag_ms):
    """The bench preset's level-one model reduced at ``rpm`` (80 psi air, 90 psi oil, 25 %
    duty, open-loop lag ``lag_ms`` ms). Returns ``(params, model, info)``."""
    p = ej.default_params("bench")
    return p, *level_one_model(p, rpm, 80.0, 90.0, 0.25, lag_ms)
