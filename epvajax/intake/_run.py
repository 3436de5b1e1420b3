"""A whole intake-control run from the thesis's units: plants, schedule, summary.

The layer the CLI (``epvajax control intake``) and the experiments use; the loop itself is
:func:`epvajax.intake.run_loop`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import OperatingPoint
from ..level_one import Supply
from ..level_two import air_fraction_for_lift, level_two_params
from ..units import BENCH_DT, MM, MS, rpm_to_period_s
from ._current import CurrentShape
from ._loop import IntakeSettings, Schedule, run_loop
from ._plant import HeadPlant, LevelOnePlant, LevelTwoPlant, Variation

#: The bench point of Table 5.1 that calibrates the level-two plant's air force:
#: 80 psi air, 90 psi oil, 100 ms period (1200 rpm), 25 % duty, 5 ms lag -> 9 mm.
BENCH_POINT = dict(supply_psi=80.0, oil_psi=90.0, period_ms=100.0, duty=0.25, lag_ms=5.0)
BENCH_LIFT = 9e-3
#: Cycles allowed for the open-loop identification before the closed-loop schedule.
OPEN_BUDGET = 60


def bench_air_fraction(params) -> float:
    """The level-two ``air_fraction`` at which the Table 5.1 bench point (``BENCH_POINT``)
    peaks at 9 mm, for the level-one :class:`epvajax.Params` `params` (Eq. 3.1's air force
    scaled; :func:`epvajax.level_two.air_fraction_for_lift`). **Returns** the fraction."""
    d = OperatingPoint(**BENCH_POINT).drive()
    return float(air_fraction_for_lift(params, d, BENCH_LIFT))


def _check(name, value, lo=None, hi=None, positive=False):
    """Raise :class:`~epvajax.EpvaError` unless ``value`` is a finite number in range."""
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise EpvaError(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise EpvaError(f"{name} must be > 0, got {value}")
    if lo is not None and value < lo:
        raise EpvaError(f"{name} must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise EpvaError(f"{name} must be <= {hi}, got {value}")


def _check_run(rpm, supply_psi, oil_psi, duty, lag_ms, noise_mm, references_mm, cycles,
               cycles_per_step, plant):
    """Check :func:`intake_run`'s operating point, references and plant (thesis units).
    **Returns** ``(refs, cycles_per_step)``: the references (mm) and the cycles per step
    (default 20 when neither it nor ``cycles`` is given)."""
    for name, v in (("rpm", rpm), ("supply_psi", supply_psi), ("duty", duty), ("lag_ms", lag_ms)):
        _check(name, v, positive=True)
    _check("oil_psi", oil_psi, lo=0.0)
    _check("noise_mm", noise_mm, lo=0.0, hi=1.0)
    if rpm < 100 or rpm > 12000:
        raise EpvaError(f"rpm must be in [100, 12000], got {rpm}")
    refs = [float(r) for r in references_mm]
    if not refs:
        raise EpvaError("reference: at least one lift is needed")
    for r in refs:
        _check("reference (mm)", r, lo=0.5, hi=20.0)
    if cycles is not None and cycles_per_step is not None:
        raise EpvaError("give either cycles_per_step or cycles, not both")
    if cycles is None and cycles_per_step is None:
        cycles_per_step = 20
    if plant not in ("level_two", "level_one", "head"):
        raise EpvaError(f"plant must be 'level_two', 'level_one' or 'head', got {plant!r}")
    return refs, cycles_per_step


def _cycle_counts(cycles, cycles_per_step, open_budget, n_refs):
    """The run's total cycles and closed-loop cycles per step (0: spread evenly over a run
    of ``cycles``). **Returns** ``(n_total, per)``."""
    if cycles is not None:
        if not isinstance(cycles, int) or cycles < 2:
            raise EpvaError(f"cycles must be an integer >= 2, got {cycles!r}")
        return cycles, 0
    if not isinstance(cycles_per_step, int) or cycles_per_step < 1:
        raise EpvaError(f"cycles_per_step must be an integer >= 1, got {cycles_per_step!r}")
    return open_budget + n_refs * cycles_per_step, cycles_per_step


def _make_plant(plant, params, drive, p2, fr, var, n_samples, supply=None):
    """The :class:`LevelTwoPlant` (level-two parameters ``p2``, air fraction ``fr``), the
    :class:`LevelOnePlant` (``params`` at ``drive``) or the :class:`HeadPlant` (``params``
    at ``drive`` on ``supply``, default :class:`epvajax.level_one.Supply` at the drive's
    supply pressure; the exhaust actuator on the intake's nominal drive), with the
    variation ``var``."""
    if plant == "head":
        sup = Supply(set_point=drive.supply) if supply is None else supply
        return HeadPlant(params=params, drive=drive, exhaust=drive, supply=sup, variation=var,
                         n_samples=n_samples, dt=BENCH_DT)
    if plant == "level_two":
        return LevelTwoPlant(p2=p2, a_p=params.a_p, air_fraction=jnp.float64(fr),
                             variation=var, shape=CurrentShape(), n_samples=n_samples,
                             dt=BENCH_DT)
    return LevelOnePlant(params=params, drive=drive, variation=var, n_samples=n_samples,
                         dt=BENCH_DT)


def _schedule(refs, opening_ms, closing_ms, per):
    """The reference :class:`Schedule` from the lifts (mm) and the timing references (ms;
    None: no timing control)."""
    nan = jnp.full(len(refs), jnp.nan)
    return Schedule(
        lift=jnp.asarray(refs) * MM,
        opening=nan if opening_ms is None else jnp.full(len(refs), opening_ms * MS),
        closing=nan if closing_ms is None else jnp.full(len(refs), closing_ms * MS),
        per=jnp.asarray(per),
        open_lift=jnp.float64(refs[0] * MM),
    )


def _switch_cycle(closed):
    """The first closed-loop cycle (1-based), None if the loop never switched."""
    return int(np.argmax(closed)) + 1 if closed.any() else None


def intake_run(
    params,
    *,
    rpm: float = 1200.0,
    supply_psi: float = 80.0,
    oil_psi: float = 90.0,
    duty: float = 0.25,
    lag_ms: float = 5.0,
    references_mm=(9.0, 6.0, 10.0, 7.0, 9.0),
    cycles_per_step: int | None = None,
    cycles: int | None = None,
    opening_ms: float | None = None,
    closing_ms: float | None = None,
    plant: str = "level_two",
    noise_mm: float = 0.0,
    variation: Variation | None = None,
    seed: int = 0,
    settings: IntakeSettings | None = None,
    model=None,
    air_fraction: float | None = None,
    open_budget: int = OPEN_BUDGET,
    supply=None,
):
    """Run the adaptive intake loop (Secs. 3.3-3.5, 5.3); returns ``(result_dict, records)``.

    `params`: the plant's :class:`epvajax.Params` (its ``c_f1``, ``c_f2`` are the level-two
    plant's true damping); thesis units for the operating point (rpm, psi gauge, duty
    fraction, ms, mm). ``cycles_per_step`` gives each reference N closed-loop cycles after
    the switch (the run is cut there); ``cycles`` fixes the total instead (the steps spread
    evenly after the switch); ``open_budget`` is the cycles allowed before the switch.
    ``opening_ms``, ``closing_ms``: timing references (ms from the cycle start). The
    level-two plant is noise-free unless ``noise_mm`` (sensor noise, 1 sigma) or
    ``variation`` ask; the level-one plant gets ``variation`` (default none). ``model``: the
    estimator's level-two parameters (default: the level-two plant's own structure; for the
    level-one plant pass :func:`level_one_model`'s); ``air_fraction`` the level-two plant's
    (default :func:`bench_air_fraction`). ``plant="head"``: the level-one head on its
    shared supply (:class:`HeadPlant`; `supply` a :class:`epvajax.level_one.Supply`, default
    the bench's at ``supply_psi``).

    **Returns:** the JSON-ready result of :func:`summarize` and the per-cycle records of
    :func:`~epvajax.intake.run_loop` as numpy arrays (SI).
    """
    refs, cycles_per_step = _check_run(rpm, supply_psi, oil_psi, duty, lag_ms, noise_mm,
                                       references_mm, cycles, cycles_per_step, plant)
    period_ms = rpm_to_period_s(rpm) / MS
    op = OperatingPoint(supply_psi, period_ms, duty, lag_ms, oil_psi=oil_psi)
    drive = op.drive()
    for name, v in (("opening_ms", opening_ms), ("closing_ms", closing_ms)):
        if v is not None:
            _check(name, v, lo=0.0, hi=period_ms)
    n_total, per = _cycle_counts(cycles, cycles_per_step, open_budget, len(refs))
    n_samples = int(round(period_ms * MS / BENCH_DT))
    settings = IntakeSettings(lag_init=lag_ms * MS) if settings is None else settings
    var = Variation() if variation is None else variation
    if noise_mm:
        var = eqx.tree_at(lambda v: v.noise, var, jnp.float64(noise_mm * MM))
    fr = bench_air_fraction(params) if air_fraction is None else air_fraction
    p2 = level_two_params(params, drive, air_fraction=fr)
    pl = _make_plant(plant, params, drive, p2, fr, var, n_samples, supply)
    est = p2 if model is None else model
    sched = _schedule(refs, opening_ms, closing_ms, per)
    rec = _run(pl, est, settings, sched, jax.random.PRNGKey(seed), drive.on_time, n_total)
    rec = {k: np.asarray(v) for k, v in rec.items()}
    switch = _switch_cycle(rec["closed"])
    if cycles is None and switch is not None:
        keep = switch - 1 + len(refs) * per
        rec = {k: v[:keep] for k, v in rec.items()}
    meta = dict(rpm=rpm, period_ms=period_ms, operating_point=op.as_dict(), plant=plant,
                references_mm=refs, cycles_per_step=per if per else None,
                air_fraction=fr, noise_mm=noise_mm, seed=seed,
                opening_ms=opening_ms, closing_ms=closing_ms)
    return summarize(rec, meta), rec


@eqx.filter_jit
def _run(pl, est, settings, sched, key, on_time, n_total):
    return run_loop(pl, est, settings, sched, key, on_time, n_total)


def _f(x, scale=1.0, nd=6):
    x = float(x)
    return round(x * scale, nd) if math.isfinite(x) else None


def _stats(x):
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return None, None
    return float(np.mean(x)), float(3.0 * np.std(x, ddof=1))


def _previous(x):
    """The value that fed each cycle: computed after the cycle before (NaN for the first)."""
    return np.concatenate([[np.nan], x[:-1]])


def _cycle_row(rec, k, closed, d1o, d1o_fo, d2o, d2o_fo):
    """Cycle ``k``'s row of the result (mm, ms, N s/m, um; None where undefined)."""
    c = closed[k]
    return dict(
        cycle=k + 1,
        mode="closed" if c else "open",
        reference_mm=_f(rec["reference"][k], 1e3) if c else None,
        peak_lift_mm=_f(rec["peak"][k], 1e3),
        measured_peak_lift_mm=_f(rec["measured_peak"][k], 1e3),
        error_mm=_f(rec["reference"][k] - rec["peak"][k], 1e3) if c else None,
        opening_ms=_f(rec["opening"][k], 1e3),
        closing_ms=_f(rec["closing"][k], 1e3),
        opening_reference_ms=_f(rec["opening_reference"][k], 1e3),
        closing_reference_ms=_f(rec["closing_reference"][k], 1e3),
        lift_integral_mm_ms=_f(rec["lift_integral"][k], 1e6),
        c_f1=_f(rec["c_f1"][k]),
        c_f2=_f(rec["c_f2"][k]),
        rms_error_open_um=_f(rec["rms_open"][k], 1e6, 2),
        rms_error_close_um=_f(rec["rms_close"][k], 1e6, 2),
        delta1_hat_ms=_f(rec["lag"][k], 1e3),
        delta1o_ms=_f(d1o[k], 1e3) if c else None,
        delta1o_first_order_ms=_f(d1o_fo[k], 1e3) if c else None,
        delta1o_at_measured_ms=_f(rec["delta1o_measured"][k], 1e3),
        delta2_ms=_f(rec["delta2_measured"][k], 1e3),
        delta2o_ms=_f(d2o[k], 1e3) if c else None,
        delta2o_first_order_ms=_f(d2o_fo[k], 1e3) if c else None,
        delta2o_at_measured_ms=_f(rec["delta2o_measured"][k], 1e3),
        s1_on_ms=_f(rec["t_on1"][k], 1e3),
        s1_off_ms=_f(rec["t_off1"][k], 1e3),
        dt1_ms=_f(rec["dt1_detected"][k], 1e3),
        dt2_ms=_f(rec["dt2_detected"][k], 1e3),
        ok=bool(rec["ok"][k]),
    )


def _step_summary(rec, a, b):
    """The closed-loop cycles ``a:b`` at one reference: cycles to within 0.5 mm, the
    error of the first cycle (reference minus peak), the steady (second-half) maximum error
    and the maximum error after the first five cycles, mean and 3 sigma of the peak (mm)
    and the 3 sigma of the lift integral (% of its mean)."""
    ref = rec["reference"]
    err = ref[a:b] - rec["peak"][a:b]
    within = np.where(np.abs(err) <= 0.5e-3)[0]
    ss = err[(b - a) // 2:] if b - a >= 4 else err
    mp, s3p = _stats(rec["peak"][a + (b - a) // 2:b])
    li = rec["lift_integral"][a + (b - a) // 2:b]
    mi, s3i = _stats(li / np.nanmean(li)) if li.size > 1 else (None, None)
    return dict(
        reference_mm=_f(ref[a], 1e3),
        first_cycle=int(a) + 1,
        cycles=int(b - a),
        cycles_to_0p5mm=int(within[0]) + 1 if within.size else None,
        in_one_cycle=bool(within.size and within[0] <= 1),
        first_cycle_error_mm=_f(err[0], 1e3) if err.size else None,
        max_abs_steady_error_mm=_f(np.max(np.abs(ss)), 1e3) if ss.size else None,
        max_abs_error_after_5_mm=_f(np.max(np.abs(err[5:])), 1e3) if err.size > 5 else None,
        peak_mean_mm=_f(mp if mp is not None else np.nan, 1e3),
        peak_three_sigma_mm=_f(s3p if s3p is not None else np.nan, 1e3),
        integral_three_sigma_pct=_f(s3i if s3i is not None else np.nan, 100.0, 3),
    )


def _steps(rec, closed, n):
    """One :func:`_step_summary` per reference value of the closed-loop cycles."""
    ref = rec["reference"]
    cl = np.where(closed)[0]
    starts = [cl[0]] + [int(i) for i in cl[1:] if ref[i] != ref[i - 1]]
    bounds = starts + [n]
    return [_step_summary(rec, a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def _last_timing_error(rec, closed, key):
    """The last closed-loop cycle's ``key`` ("opening"/"closing") error against its
    reference, ms (None without one)."""
    m_ = closed & np.isfinite(rec[f"{key}_reference"])
    e = (rec[key] - rec[f"{key}_reference"])[m_]
    return _f(e[-1], 1e3) if e.size else None


def _closed_summary(rec, closed, switch, n):
    """The summary entries of a run that switched: the estimates at the switch and at the
    end, the open-loop peak statistics, the steps and the timing errors."""
    summary = {}
    open_idx = np.arange(switch - 1)
    summary["c_f1"] = _f(rec["c_f1"][switch - 2]) if switch > 1 else None
    summary["c_f2"] = _f(rec["c_f2"][switch - 2]) if switch > 1 else None
    summary["c_f1_final"] = _f(rec["c_f1"][-1])
    summary["c_f2_final"] = _f(rec["c_f2"][-1])
    m, s3 = _stats(rec["peak"][open_idx])
    summary["open_loop_peak_mm"] = dict(
        mean=_f(np.nan if m is None else m, 1e3),
        three_sigma=_f(np.nan if s3 is None else s3, 1e3),
    )
    summary["steps"] = _steps(rec, closed, n)
    if rec["closing_reference"].size and np.isfinite(rec["closing_reference"]).any():
        summary["closing_error_last_ms"] = _last_timing_error(rec, closed, "closing")
    if rec["opening_reference"].size and np.isfinite(rec["opening_reference"]).any():
        summary["opening_error_last_ms"] = _last_timing_error(rec, closed, "opening")
    return summary


def summarize(rec, meta):
    """The JSON-ready result of a run.

    **Arguments:** `rec` the per-cycle records of :func:`~epvajax.intake.run_loop` (numpy
    arrays, SI); `meta` a dict of the run's settings, passed through.

    **Returns:** a dict of ``switch_cycle`` (1-based, None without a switch), ``meta``,
    ``cycles`` (one row per cycle in mm, ms, N s/m and um; the feedforward columns are the
    values that fed the cycle) and ``summary`` (the estimates at the switch and at the end,
    the open-loop peak statistics and, per reference step, cycles to within 0.5 mm, steady
    error and 3 sigma).
    """
    n = rec["closed"].shape[0]
    closed = rec["closed"].astype(bool)
    switch = _switch_cycle(closed)
    # the feedforward that fed each cycle was computed after the one before
    prev = [_previous(rec[k]) for k in ("delta1o_next", "delta1o_first_order", "delta2o_next",
                                        "delta2o_first_order")]
    rows = [_cycle_row(rec, k, closed, *prev) for k in range(n)]
    summary = dict(switch_cycle=switch, cycles=n)
    if switch is not None:
        summary.update(_closed_summary(rec, closed, switch, n))
    return dict(switch_cycle=switch, meta=meta, cycles=rows, summary=summary)
