"""The configuration of an exhaust run (Secs. 4.3-4.5, 5.4): :class:`ExhaustConfig`, the
operating point and the assembly of a configuration from a given controller model.

:func:`assemble_config` builds a configuration around a given actuator model (no fitting);
:func:`epvajax.exhaust.make_config` (in :mod:`._make`) adds the back-pressure fit and, on
the level-one plant, the identification of the controller's model.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from .._operating import Drive
from ..level_two import LevelTwoParams
from ..units import MS, P_ATM, PSI, rpm_to_period_s
from ._cylinder import KINDS
from ._kalman import DiscreteObserver, design_observer
from ._piecewise import BREAKS, SegmentModel
from ._settings import ExhaustSettings, replace_settings

EPS_T = 1e-9  # s: tolerance of the comparisons of sample times with switching times
N_SUB = 2  # plant RK4 substeps per 40 us sample (20 us)
PLANTS = ("level_two", "level_one")
PREDICTORS = ("sampled", "closed_form")
FEEDFORWARDS = ("predictive", "table")
SOURCES = ("kalman", "true")
PDC_HORIZON = 10e-3  # s: a valve still rising this long after the pulse "never stops"
#: s: the controlled window's least length on the level-one plant while the loop runs
#: (:func:`peak_window`). Its largest Kalman estimate is the PI's measured peak, so the
#: window must reach the peak, and the level-one valve is still rising long after the
#: level-two model's: at 6 mm in the chamber case at 600 rpm its peak comes 20-25 ms after
#: solenoid 1 on. The firing rule's 17 ms window read that peak up to 1.5 mm low (the PI
#: then trimmed the lift 0.5-0.9 mm high, and the next step's first cycle missed by up to
#: 1.4 mm); docs/EXHAUST.md, docs/RESULTS.md.
LEVEL_ONE_WINDOW = 30e-3
# level-one plant: its identified model is overdamped and peaks up to ~12 ms after the
# pulse (the level-one valve peaks 11-15 ms after solenoid 1); 40 ms is past any peak
PDC_HORIZON_L1 = 40e-3  # s


class ExhaustConfig(eqx.Module):
    """Everything one run needs (a pytree; the static fields choose the variant)."""

    params: object  # epvajax.Params
    p2: LevelTwoParams  # the level-two plant, and the controller's model of the actuator
    drive: Drive  # operating point (the level-one plant's supply, oil and on-time)
    settings: ExhaustSettings
    model: SegmentModel
    observers: DiscreteObserver  # stacked over the three segments (leading axis 3)
    period: jnp.ndarray
    on_time: jnp.ndarray
    omega: jnp.ndarray
    p_fit: jnp.ndarray  # Pa gauge: mean back pressure at t = 0 of the fitting cycles
    sens: jnp.ndarray  # (2, 3): d(p, q)/d(P_0/p_fit) of the fit (proportional: (p, q))
    kind: str = eqx.field(static=True)
    plant: str = eqx.field(static=True)  # "level_two" | "level_one"
    predictor: str = eqx.field(static=True)  # "sampled" | "closed_form" ICP and PDC
    source: str = eqx.field(static=True)  # "kalman" | "true"
    use_icp: bool = eqx.field(static=True)
    closed: bool = eqx.field(static=True)  # predictive firing (False: fixed lag)
    n_window: int = eqx.field(static=True)
    n_cycle: int = eqx.field(static=True)
    full_cycle: bool = eqx.field(static=True)
    scale_pressure: bool = eqx.field(static=True)  # scale F_b fit by this cycle's pressure
    n_dt1: int = eqx.field(static=True)  # samples to the first sample at or after dt1
    n_dt2: int = eqx.field(static=True)  # dt2 in samples
    n_pdc: int = eqx.field(static=True)  # PDC horizon in samples (sampled predictor)
    #: the offline lag table of the ``"table"`` feedforward (Sec. 4.5): lifts (m, rising)
    #: and the solenoid-2 lags (s) that give them; unused by the predictive feedforward
    table_lift: jnp.ndarray | None = None
    table_lag: jnp.ndarray | None = None
    #: ``"predictive"``: solenoid 2 fired when the PDC of the ICP reaches the reference
    #: (Secs. 4.3-4.4); ``"table"``: at the table's lag for the trimmed reference, no
    #: prediction in the cycle (the bench's real-time scheme, Secs. 4.5 and 5.4)
    feedforward: str = eqx.field(static=True, default="predictive")
    #: closing timing by a predetermined delta_2 per lift (L987): the wanted closing time
    #: (s from the solenoid-1 command) and, per ``table_lift``, the time the valve takes
    #: from the solenoid-1 off command to closing; ``None``: solenoid 1 off at ``on_time``
    closing_ref: jnp.ndarray | None = None
    table_delta2: jnp.ndarray | None = None
    #: the loop's hard decisions smoothed so that it is differentiable in its settings
    #: (``docs/TUNING.md``, "Exhaust"): the predictive firing time
    #: interpolated between the two samples whose predicted peaks bracket the threshold,
    #: the table's lag not rounded to the grid, the air pulse and the solenoid-2 command
    #: as the fraction of each substep or sample they cover, the level-one solves in
    #: forward mode. False (the default): the real-time loop, firing on the 40 us grid.
    smooth: bool = eqx.field(static=True, default=False)
    #: the chamber opens every cycle from its recovered pressure (:func:`nominal_chamber_mass`,
    #: less the cycle's drop) instead of from what the simulated refill over the rest of the
    #: last period left: with ``full_cycle`` False, a cheap stand-in of the chamber plant for
    #: tuning (the window alone is simulated). False (the default): the refill as simulated.
    chamber_recovered: bool = eqx.field(static=True, default=False)


def with_fields(cfg: ExhaustConfig, **fields) -> ExhaustConfig:
    """A copy of ``cfg`` with the named fields (static ones included) replaced."""
    return dataclasses.replace(cfg, **fields)


def with_settings(cfg: ExhaustConfig, settings: ExhaustSettings) -> ExhaustConfig:
    """``cfg`` run with ``settings`` (the gains, the estimator's noise densities, the
    feedforward's correction): the Kalman observers redesigned for them (Eqs. 4.29-4.30).
    The model, the operating point and the lag tables stay ``cfg``'s. Traceable: the
    settings may carry tangents."""
    cfg = eqx.tree_at(lambda c: c.settings, cfg, settings)
    return eqx.tree_at(lambda c: c.observers, cfg, observers_for(cfg.model, settings))


def open_loop_variant(cfg: ExhaustConfig, full_cycle: bool) -> ExhaustConfig:
    """``cfg`` as an open-loop, fixed-lag configuration on the true states, the back-pressure
    fit unscaled (the cycles the fit and the identification are made from)."""
    return with_fields(cfg, closed=False, use_icp=False, source="true", scale_pressure=False,
                       full_cycle=full_cycle)  # fmt: skip


def observers_for(model: SegmentModel, s: ExhaustSettings) -> DiscreteObserver:
    """The Kalman observers (4.29)-(4.30) of the three segments (pulse-on stiffness),
    stacked on a leading axis of 3."""
    ks = [model.k_p + model.p[j] for j in range(3)]
    obs = [
        # designed for at least 1 um of sensor noise, so a noise-free run stays well posed
        design_observer(model.mass, model.c_f, k, jnp.maximum(s.noise, 1e-6), s.dt,
                        s.kf_qx, s.kf_qv)
        for k in ks
    ]  # fmt: skip
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *obs)


def select_observer(obs: DiscreteObserver, j) -> DiscreteObserver:
    """The observer of segment ``j`` (an index array) out of the stacked three."""
    return jax.tree_util.tree_map(lambda a: a[j], obs)


def blank_model(p2: LevelTwoParams, p, q) -> SegmentModel:
    """The segment model (4.10) of the actuator ``p2`` with the F_b fit coefficients p, q."""
    return SegmentModel(
        mass=p2.mass, c_f=p2.c_f1, k_p=p2.k_p, delta_p=p2.delta_p, f_air=p2.f_air,
        f_oil=p2.f_oil, p=p, q=q, breaks=jnp.asarray(BREAKS),
    )  # fmt: skip


def check_options(*, kind, plant, predictor, source, rpm, supply_psi) -> None:
    """Raise :class:`EpvaError` for an unknown variant or an operating point out of range."""
    if kind not in KINDS:
        raise EpvaError(f"back pressure {kind!r} unknown; valid: {', '.join(KINDS)}")
    if plant not in PLANTS:
        raise EpvaError(f"plant {plant!r} unknown; valid: {', '.join(PLANTS)}")
    if predictor not in PREDICTORS:
        raise EpvaError(f"predictor {predictor!r} unknown; valid: {', '.join(PREDICTORS)}")
    if source not in SOURCES:
        raise EpvaError(f"state source {source!r} unknown; valid: kalman, true")
    if not (rpm > 0 and np.isfinite(rpm)):
        raise EpvaError(f"rpm must be > 0, got {rpm}")
    if not (0 < supply_psi <= 300):
        raise EpvaError(f"supply_psi must be in (0, 300] psi, got {supply_psi}")


def check_window(s: ExhaustSettings, rpm) -> None:
    """Raise when the controlled window is not shorter than the period at ``rpm``."""
    period = rpm_to_period_s(rpm)
    dt = float(s.dt)
    if int(round(float(s.window) / dt)) >= int(round(period / dt)):
        raise EpvaError(f"rpm {rpm}: the period ({period / MS:g} ms) is shorter than the "
                        f"controlled window ({float(s.window) / MS:g} ms)")  # fmt: skip


def check_level_two_grid(params, s: ExhaustSettings) -> None:
    """The level-two plant's delays must lie on its substep grid (dt2 on the sample grid)
    and leave the window room for lag_max + dt2 + 2 ms."""
    dt = float(s.dt)
    if float(s.lag_max) + float(params.dt2) + 2 * MS > float(s.window):
        raise EpvaError("settings: window must exceed lag_max + dt2 + 2 ms")
    if abs(float(params.dt2) / dt - round(float(params.dt2) / dt)) > 1e-6:
        raise EpvaError(f"params.dt2 must be a multiple of the {dt * 1e6:g} us sample period")
    for name in ("dt1", "dt2"):
        val = float(getattr(params, name)) / (dt / N_SUB)
        if abs(val - round(val)) > 1e-6:
            raise EpvaError(f"params.{name} must be a multiple of {dt / N_SUB * 1e6:g} us")


def operating_drive(rpm, supply_psi, oil_psi, s: ExhaustSettings) -> Drive:
    """The operating point: supply and oil (psi gauge -> Pa abs), the period at ``rpm``
    (4-stroke: 120 / rpm s) and solenoid 1 on for ``duty`` of it."""
    period = rpm_to_period_s(rpm)
    oil = supply_psi if oil_psi is None else oil_psi
    return Drive(
        supply=jnp.asarray(P_ATM + supply_psi * PSI),
        oil=jnp.asarray(P_ATM + oil * PSI),
        period=jnp.asarray(period),
        on_time=jnp.asarray(float(s.duty) * period),
        lag=jnp.asarray(4.0 * MS),
    )


def _level_one_delays(p2: LevelTwoParams, s: ExhaustSettings, n_cycle: int, rpm):
    """The level-one plant's controller delays rounded to the sample grid, and the settings
    with the window widened to lag_max + dt2 + 3 ms where it is shorter than + 2 ms."""
    dt = float(s.dt)
    p2 = eqx.tree_at(lambda m: (m.dt1, m.dt2), p2,
                     (jnp.round(p2.dt1 / dt) * dt, jnp.round(p2.dt2 / dt) * dt))  # fmt: skip
    if float(s.lag_max) + float(p2.dt2) + 2 * MS > float(s.window):
        s = replace_settings(s, window=float(s.lag_max + p2.dt2) + 3 * MS)
        if int(round(float(s.window) / dt)) >= n_cycle:
            raise EpvaError(f"rpm {rpm}: the period is shorter than the controlled window")
    return p2, s


def peak_window(cfg: ExhaustConfig) -> ExhaustConfig:
    """``cfg`` with the controlled window widened to :data:`LEVEL_ONE_WINDOW` (where it is
    shorter and the period leaves 2 ms beyond it), so that the Kalman estimate runs through
    the level-one valve's late peak. The model's identification keeps the firing rule's
    window (lag_max + dt2 + 3 ms): the prediction uses the model up to the firing only."""
    dt = float(cfg.settings.dt)
    window = min(LEVEL_ONE_WINDOW, cfg.n_cycle * dt - 2 * MS)
    if window <= float(cfg.settings.window):
        return cfg
    # the observers depend on the model and the noise densities, not on the window
    return with_fields(cfg, settings=replace_settings(cfg.settings, window=window),
                       n_window=int(round(window / dt)))


def assemble_config(
    params, s: ExhaustSettings, drive: Drive, p2: LevelTwoParams, *, rpm, kind, plant,
    predictor, source, use_icp, closed, full_cycle, scale_pressure, model=None, p_fit=None,
    sens=None,
) -> ExhaustConfig:  # fmt: skip
    """The configuration around the controller's actuator model ``p2`` (no fitting).

    **Arguments:** `params` (:class:`epvajax.Params`, the plant), `s` the settings, `drive`
    from :func:`operating_drive` at `rpm`, `p2` the controller's (and the level-two plant's)
    actuator; the variant flags of :class:`ExhaustConfig`; `model` the segment model (by
    default :func:`blank_model` of `p2` with a zero F_b fit), `p_fit` the gauge back
    pressure (Pa) it belongs to (default 1), `sens` its pressure sensitivity (default the
    proportional (p, q)). On the level-one plant dt1 and dt2 are rounded to the sample grid
    and the window widened if lag_max + dt2 + 2 ms does not fit.

    **Returns:** the :class:`ExhaustConfig`.
    """
    period = rpm_to_period_s(rpm)
    dt = float(s.dt)
    on_time = float(s.duty) * period
    n_cycle = int(round(period / dt))
    if plant == "level_one":
        p2, s = _level_one_delays(p2, s, n_cycle, rpm)
    if model is None:
        model = blank_model(p2, jnp.zeros(3), jnp.zeros(3))
    return ExhaustConfig(
        params=params, p2=p2, drive=drive, plant=plant, predictor=predictor, settings=s,
        model=model, observers=observers_for(model, s), period=jnp.asarray(period),
        on_time=jnp.asarray(on_time), omega=jnp.asarray(4.0 * np.pi / period),
        p_fit=jnp.asarray(1.0 if p_fit is None else p_fit),
        sens=jnp.stack([model.p, model.q]) if sens is None else sens, kind=kind, source=source,
        use_icp=use_icp, closed=closed, n_window=int(round(float(s.window) / dt)),
        n_cycle=n_cycle, full_cycle=full_cycle, scale_pressure=scale_pressure,
        n_dt1=int(np.ceil(float(p2.dt1) / dt - 1e-9)),
        n_dt2=int(round(float(p2.dt2) / dt)),
        n_pdc=int(round((PDC_HORIZON_L1 if plant == "level_one" else PDC_HORIZON) / dt)),
    )  # fmt: skip


def chamber_settings(settings: ExhaustSettings, back_psi) -> ExhaustSettings:
    """Settings of a chamber that opens at exactly ``back_psi`` (psi gauge) every cycle: no
    cycle-to-cycle drop, supplied at ``back_psi + 5`` psi (Sec. 5.2.1)."""
    return replace_settings(settings, chamber_var=0.0, chamber_supply=(back_psi + 5.0) * PSI)
