"""Public entry points of the exhaust work: closed-loop runs and the lag table, with
results in the thesis's units (mm, ms, psi) for the CLI, experiments and JSON."""

from __future__ import annotations

import math

import jax
import numpy as np

from .._errors import EpvaError
from .._params import default_params
from ..units import MM, MS, PSI
from ._config import FEEDFORWARDS, PLANTS
from ._lags import lag_table, with_closing, with_table
from ._loop import run
from ._make import make_config
from ._settings import default_settings, replace_settings


def _check_list(name, values, lo=0.0, hi=30.0):
    vals = [float(v) for v in values]
    if not vals or any((not math.isfinite(v)) or v <= lo or v > hi for v in vals):
        raise EpvaError(f"{name} must be numbers in ({lo:g}, {hi:g}], got {values}")
    return vals


def references_for(reference_mm, cycles_per_step):
    """The per-cycle reference (m): each value of ``reference_mm`` for ``cycles_per_step``."""
    refs = _check_list("reference", reference_mm)
    if isinstance(cycles_per_step, int):
        steps = [cycles_per_step] * len(refs)
    else:
        steps = [int(c) for c in cycles_per_step]
    if len(steps) != len(refs) or any(c < 1 for c in steps):
        raise EpvaError(f"cycles per step must be >= 1 for each reference, got {cycles_per_step}")
    return np.repeat(np.asarray(refs) * MM, steps), steps


def control_exhaust(
    *,
    rpm=600.0,
    supply_psi=120.0,
    reference_mm=(11.0, 6.0, 8.0, 11.0),
    cycles_per_step=20,
    plant="level_two",
    back_pressure="blowdown",
    noise_mm=0.1,
    seed=0,
    params=None,
    settings=None,
    source="kalman",
    use_icp=True,
    predictor="sampled",
    feedforward="predictive",
    closing_ms=None,
):
    """Run the closed-loop exhaust lift control (Secs. 4.3-4.4, 5.4).

    ``feedforward``: ``"predictive"`` (the model-based predictive feedforward, PDC + ICP on
    the Kalman estimate, fired within the cycle) or ``"table"`` (the bench's real-time
    scheme: the offline lag table of :func:`realtime_table` for the trimmed reference,
    Secs. 4.5 and 5.4); both with the per-cycle PI of ``settings``. ``closing_ms``: the
    wanted closing time, ms from the solenoid-1 command; solenoid 1 is then commanded off
    a predetermined delta_2 per lift before it (L987; level-two plant); ``None``: off at
    the fixed duty.

    **Returns:** ``(result, out)``: a JSON-ready dict in mm/ms/psi (``cycles``, ``kalman``,
    ``prediction``, ``summary``) and the raw :class:`CycleOut` (SI, with traces).
    """
    if plant not in PLANTS:
        raise EpvaError(f"plant {plant!r} is not available; valid: {', '.join(PLANTS)}")
    if not (isinstance(noise_mm, (int, float)) and math.isfinite(noise_mm) and noise_mm >= 0):
        raise EpvaError(f"noise_mm must be >= 0, got {noise_mm}")
    if not (isinstance(rpm, (int, float)) and 100.0 <= rpm <= 3000.0):
        raise EpvaError(f"rpm must be in [100, 3000] (the 16 ms controlled window), got {rpm}")
    if feedforward not in FEEDFORWARDS:
        raise EpvaError(f"feedforward {feedforward!r} unknown; valid: {', '.join(FEEDFORWARDS)}")
    refs, steps = references_for(reference_mm, cycles_per_step)
    params = default_params("exhaust") if params is None else params
    s = default_settings() if settings is None else settings
    s = replace_settings(s, noise=noise_mm * MM)
    cfg = make_config(params, s, rpm=rpm, supply_psi=supply_psi, kind=back_pressure,
                      source=source, use_icp=use_icp, plant=plant,
                      predictor=predictor)  # fmt: skip
    if feedforward == "table":
        cfg = with_table(cfg, closing_ms=closing_ms)
    elif closing_ms is not None:
        cfg = with_closing(cfg, closing_ms)
    out = run(cfg, refs, jax.random.PRNGKey(int(seed)))
    return summarize(out, steps), out


def _ms_or_none(t):
    """A time in s as ms, or ``None`` where it is not finite."""
    t = float(t)
    return t / MS if math.isfinite(t) else None


def _range_ms(ts):
    """``[min, max]`` of the finite times ``ts`` (s) in ms, or ``None``."""
    ts = np.asarray(ts)
    ts = ts[np.isfinite(ts)]
    return [float(ts.min() / MS), float(ts.max() / MS)] if ts.size else None


def summarize(out, steps):
    """The JSON-ready result of a run in mm, ms and psi (see :func:`control_exhaust`).

    **Arguments:** `out` the :class:`CycleOut` of a run, `steps` the number of cycles at
    each reference value.

    **Returns:** dict with ``cycles`` (one row per cycle), ``kalman`` and ``prediction``
    (max errors over the prediction windows) and ``summary`` (per step: the first cycle's
    error, cycles to 0.5 mm, the steady state over the second half of the step).
    """
    ref = np.asarray(out.reference)
    peak = np.asarray(out.peak)
    err = peak - ref
    cycles = []
    for i in range(ref.shape[0]):
        cycles.append(dict(
            cycle=i + 1,
            reference_mm=float(ref[i] / MM),
            peak_lift_mm=float(peak[i] / MM),
            error_mm=float(err[i] / MM),
            measured_peak_lift_mm=float(out.measured_peak[i] / MM),
            lag_ms=float(out.lag[i] / MS),
            back_pressure_psi=float(out.back_pressure[i] / PSI),
            trim_mm=float(out.trim[i] / MM),
            kalman_max_abs_error_mm=float(out.kalman_err_x[i] / MM),
            kalman_max_abs_error_m_s=float(out.kalman_err_v[i]),
            prediction_max_abs_error_mm=float(out.pred_err_x[i] / MM),
            prediction_max_abs_error_m_s=float(out.pred_err_v[i]),
            fired_by_prediction=bool(out.fired_by_prediction[i]),
            closing_ms=_ms_or_none(out.closing[i]),
            s1_off_ms=float(out.s1_off[i] / MS),
            solver_failed=bool(out.solver_failed[i]),
        ))  # fmt: skip
    # per step: first-cycle error, cycles to 0.5 mm, steady state (second half of the step)
    per_step = []
    start = 0
    for n in steps:
        e = np.abs(err[start : start + n]) / MM
        within = np.nonzero(e <= 0.5)[0]
        ss = e[n // 2 :] if n >= 2 else e
        per_step.append(dict(
            reference_mm=float(ref[start] / MM), first_cycle=start + 1,
            first_cycle_error_mm=float(e[0]),
            cycles_to_0_5_mm=int(within[0] + 1) if within.size else None,
            steady_state_max_abs_error_mm=float(np.max(ss)),
            steady_state_mean_error_mm=float(np.mean(err[start + n // 2 : start + n]) / MM),
            closing_ms_range=_range_ms(out.closing[start : start + n]),
        ))  # fmt: skip
        start += n
    result = dict(
        cycles=cycles,
        kalman=dict(max_abs_error_mm=float(np.max(out.kalman_err_x) / MM),
                    max_abs_error_m_s=float(np.max(out.kalman_err_v))),
        prediction=dict(max_abs_error_mm=float(np.max(out.pred_err_x) / MM),
                        max_abs_error_m_s=float(np.max(out.pred_err_v))),
        summary=dict(
            n_cycles=int(ref.shape[0]),
            steps=per_step,
            steady_state_max_abs_error_mm=max(p["steady_state_max_abs_error_mm"] for p in per_step),
            first_cycle_max_abs_error_mm=max(p["first_cycle_error_mm"] for p in per_step),
            max_abs_error_mm=float(np.max(np.abs(err)) / MM),
            back_pressure_psi_range=[float(np.min(out.back_pressure) / PSI),
                                     float(np.max(out.back_pressure) / PSI)],
            fired_by_prediction=int(np.sum(np.asarray(out.fired_by_prediction))),
            solver_failures=int(np.sum(np.asarray(out.solver_failed))),
        ),
    )  # fmt: skip
    return result


def exhaust_lags(lifts_mm=(6.0, 8.0, 10.0), *, supply_psi=120.0, back_psi=60.0, params=None,
                 settings=None):  # fmt: skip
    """The Sec. 4.5 table: ``[{"lift_mm", "lag_ms", "open_loop_lag_ms", "peak_lift_mm"}]``."""
    lifts = _check_list("lifts", lifts_mm)
    if not (0 < supply_psi <= 300):
        raise EpvaError(f"supply_psi must be in (0, 300], got {supply_psi}")
    params = default_params("exhaust") if params is None else params
    s = default_settings() if settings is None else settings
    r = lag_table(params, s, np.asarray(lifts) * MM, supply_psi=supply_psi, back_psi=back_psi)
    rows = []
    for i, lift in enumerate(lifts):
        ol = r["open_loop_lag"][i]
        rows.append(dict(
            lift_mm=lift, lag_ms=float(r["lag"][i] / MS),
            open_loop_lag_ms=None if not np.isfinite(ol) else float(ol / MS),
            peak_lift_mm=float(r["peak"][i] / MM),
        ))  # fmt: skip
    return rows
