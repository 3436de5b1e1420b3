"""Build a run configuration: the operating point, the controller's actuator model, the
back-pressure fit (Fig 4.18) and, on the level-one plant, its identification."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ..level_two import LevelTwoParams, level_two_params
from ._config import (
    ExhaustConfig,
    assemble_config,
    check_level_two_grid,
    check_options,
    check_window,
    observers_for,
    operating_drive,
    peak_window,
)
from ._identify import fit_model, identify_level_one, level_one_actuator
from ._piecewise import SegmentModel
from ._settings import ExhaustSettings


def make_config(
    params,
    settings: ExhaustSettings,
    *,
    rpm: float = 600.0,
    supply_psi: float = 120.0,
    oil_psi: float | None = None,
    kind: str = "blowdown",
    source: str = "kalman",
    use_icp: bool = True,
    closed: bool = True,
    full_cycle: bool = True,
    scale_pressure: bool = True,
    model: SegmentModel | None = None,
    p_fit: float | None = None,
    sens=None,
    fit: bool = True,
    plant: str = "level_two",
    actuator: LevelTwoParams | None = None,
    predictor: str = "sampled",
) -> ExhaustConfig:
    """Build a run configuration of the exhaust loop (Secs. 4.3-4.5, 5.4).

    **Arguments:** `params` (:class:`epvajax.Params`, the ``exhaust`` preset), `settings`
    the :class:`ExhaustSettings`; `rpm`, `supply_psi` (psi gauge), `oil_psi` (default the
    supply); `kind` the back pressure (``"blowdown"`` | ``"chamber"``); `source` the state
    the predictor starts from (``"kalman"`` | ``"true"``); `use_icp`; `closed` (predictive
    firing, else a fixed lag); `full_cycle` (simulate the rest of the period); 
    `scale_pressure` (scale the F_b fit to each cycle's pressure).

    ``plant``: ``"level_two"`` (the exhaust actuator of :mod:`._plant`) or ``"level_one"``
    (the chapter-2 model with the back pressure, :mod:`._plant_l1`). ``actuator``: the
    controller's level-two model of the actuator; by default the level-two plant's own
    parameters, and for the level-one plant the model reduction of its open-loop response
    (:func:`level_one_actuator` for dt1 and the starting pulse, then
    :func:`identify_level_one` on the lift response). ``predictor``: ``"sampled"`` (ICP and
    PDC by the exact per-segment one-sample transitions, :func:`._piecewise.icp_sampled`,
    ~1 us) or ``"closed_form"`` (:func:`._piecewise.icp` and :func:`._piecewise.pdc`).

    When ``model`` is None and ``fit`` is true, the segment model (Fig 4.18) is fitted from
    20 open-loop cycles of the same plant (:func:`fit_model`); ``p_fit`` is the gauge back
    pressure (Pa) the given model belongs to (the reference of the per-cycle scaling) and
    ``sens`` its pressure sensitivity (2, 3).

    **Returns:** the :class:`ExhaustConfig`.
    """
    check_options(kind=kind, plant=plant, predictor=predictor, source=source, rpm=rpm,
                  supply_psi=supply_psi)  # fmt: skip
    s = settings
    check_window(s, rpm)
    if plant == "level_two":
        check_level_two_grid(params, s)
    drive = operating_drive(rpm, supply_psi, oil_psi, s)
    if actuator is not None:
        p2 = actuator
    elif plant == "level_one":
        p2 = level_one_actuator(params, drive, s)
    else:
        p2 = level_two_params(params, drive, dt_off=s.dt_off)
    cfg = assemble_config(params, s, drive, p2, rpm=rpm, kind=kind, plant=plant,
                          predictor=predictor, source=source, use_icp=use_icp, closed=closed,
                          full_cycle=full_cycle, scale_pressure=scale_pressure, model=model,
                          p_fit=p_fit, sens=sens)  # fmt: skip
    if fit and not np.any(np.asarray(cfg.model.q)):
        fitted, p_mean, sens = fit_model(cfg)
        cfg = eqx.tree_at(lambda c: (c.model, c.p_fit, c.sens), cfg, (fitted, p_mean, sens))
        cfg = eqx.tree_at(lambda c: c.observers, cfg, observers_for(cfg.model, cfg.settings))
        if plant == "level_one" and actuator is None:
            cfg = identify_level_one(cfg)
    return peak_window(cfg) if plant == "level_one" else cfg
