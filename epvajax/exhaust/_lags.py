"""The offline feedforward table of Sec. 4.5 (Fig 4.19): lag between the solenoids against
the reference lift, at a fixed supply and back pressure.

The thesis computed it in simulation, on the identified exhaust-valve model with the
measured chamber pressure (60 psi at opening), to save real-time throughput. Here:

- ``lag_ms`` (the table): one cycle of the predictive controller (PDC + ICP on the known,
  noise-free state) on the chamber plant opening at exactly ``back_psi`` — the lag at which
  it commands solenoid 2;
- ``open_loop_lag_ms``: the fixed lag that gives the lift on the same plant, interpolated
  from a fine open-loop sweep (0.05 ms spacing) — what the predictive lag should be if the
  model were perfect.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._errors import EpvaError
from ..units import MM, MS, PSI
from ._config import ExhaustConfig, with_fields
from ._identify import fit_model
from ._loop import nominal_chamber_mass, run_single_cycles
from ._make import make_config
from ._settings import ExhaustSettings, replace_settings

#: The open-loop lags (ms) of the sweep the open-loop lag is interpolated on.
LAG_SWEEP_MS = np.arange(2.6, 8.0 + 1e-9, 0.05)
#: The lifts (m) of the real-time scheme's offline table (:func:`realtime_table`).
TABLE_LIFTS = np.arange(4.0, 13.0 + 1e-9, 0.25) * MM


def lag_table(params, settings: ExhaustSettings, lifts, *, supply_psi=120.0, back_psi=60.0,
              rpm=600.0):  # fmt: skip
    """Lags (s) between the solenoid commands for each lift (m) in ``lifts`` (Fig 4.19).

    **Arguments:** `params` the actuator (:class:`epvajax.Params`), `settings`, `lifts` (m),
    `supply_psi` (psi gauge), `back_psi` the chamber's pressure at opening (psi gauge),
    `rpm`.

    **Returns:** dict with ``lift`` (m), ``lag`` (s, the predictive controller's),
    ``open_loop_lag`` (s, from the open-loop sweep), ``peak`` (m, the lift the predictive
    lag gave).
    """
    lifts = np.asarray(lifts, dtype=np.float64)
    if lifts.ndim != 1 or lifts.size == 0 or np.any(~np.isfinite(lifts)) or np.any(lifts <= 0):
        raise EpvaError("lifts must be a non-empty list of positive numbers")
    if not (0.0 < back_psi < supply_psi):
        raise EpvaError(f"back_psi must be in (0, supply_psi), got {back_psi}")
    s = replace_settings(settings, chamber_var=0.0, chamber_supply=back_psi * PSI + 5.0 * PSI)
    base = dict(rpm=rpm, supply_psi=supply_psi, kind="chamber", full_cycle=False,
                scale_pressure=False)  # fmt: skip
    ol = make_config(params, s, closed=False, use_icp=False, source="true", fit=False, **base)
    m0 = (params.p_atm + back_psi * PSI) * s.chamber_volume / (params.gas_r * s.chamber_temp)
    model, _, _ = fit_model(ol)
    lags = jnp.asarray(LAG_SWEEP_MS * MS)
    peaks, _ = run_single_cycles(ol, jnp.zeros_like(lags), lags, m0)
    peaks = np.asarray(peaks)
    ok = np.all(np.diff(peaks) > 0)
    if not ok:  # keep the monotone part (lift rises with the lag until saturation)
        stop = int(np.argmax(np.diff(peaks) <= 0)) + 1
        peaks_m, lags_m = peaks[:stop], LAG_SWEEP_MS[:stop] * MS
    else:
        peaks_m, lags_m = peaks, LAG_SWEEP_MS * MS
    ol_lag = np.where(
        (lifts >= peaks_m[0]) & (lifts <= peaks_m[-1]), np.interp(lifts, peaks_m, lags_m), np.nan
    )
    cl = make_config(params, s, closed=True, use_icp=True, source="true", model=model,
                     **base)  # fmt: skip
    lag_max = jnp.full(lifts.shape, float(s.lag_max))
    pk, lag = run_single_cycles(cl, jnp.asarray(lifts), lag_max, m0)
    return dict(lift=lifts, lag=np.asarray(lag), open_loop_lag=ol_lag, peak=np.asarray(pk))


def _nominal_cycles(cfg: ExhaustConfig, lifts):
    """One noise-free predictive cycle per lift (true state, no PI, nominal back pressure,
    solenoid 1 off at ``on_time``): the solenoid-2 lags and the closing times, s."""
    s = cfg.settings
    nominal = with_fields(cfg, closed=True, feedforward="predictive", source="true",
                          closing_ref=None)  # fmt: skip
    n = lifts.shape[0]
    draws = jnp.full((n,), s.p_evo) if cfg.kind == "blowdown" else jnp.zeros((n,))
    _, lags, closing = run_single_cycles(nominal, lifts, jnp.full((n,), s.lag_max),
                                         nominal_chamber_mass(cfg), draws, closing=True)
    return np.asarray(lags), np.asarray(closing)


def realtime_table(cfg: ExhaustConfig, lifts=TABLE_LIFTS):
    """The offline tables of the bench's real-time scheme (Secs. 4.5, 5.4; L987).

    The thesis ran no prediction in real time: "the developed strategy was used to
    calculate the lag between the activation of the first and the second solenoid for
    different lift set points in simulation" (Sec. 4.5), and the closing timing comes from
    "de-activating solenoid #1 by time delta_2 before exhaust valve closing", delta_2
    "predetermined from the different valve lift set points" (Sec. 4.2). So here: for each
    lift, one cycle of the predictive controller (PDC + ICP on the noise-free state, no PI)
    on ``cfg``'s plant at its nominal back pressure (blowdown: ``p_evo``; chamber: the
    recovered pressure, no drop): the lag at which it commands solenoid 2, and delta_2 =
    the closing time (:func:`closing_time`) less the solenoid-1 off command.

    **Returns:** ``(lifts, lags, delta2)`` (m, s, s) over the lifts the predictor reached
    before ``lag_max`` (lifts rising; delta2 NaN where the rest of the period is not
    simulated), for :func:`epvajax.exhaust.with_table`.
    """
    lifts = jnp.asarray(lifts, dtype=jnp.float64)
    lags, closing = _nominal_cycles(cfg, lifts)
    ok = np.isfinite(lags) & (lags < float(cfg.settings.lag_max) - 1e-9)
    if ok.sum() < 2:
        raise EpvaError("the predictive controller reached fewer than two of the table's lifts")
    delta2 = closing - float(cfg.on_time)
    return np.asarray(lifts)[ok], lags[ok], delta2[ok]


def with_table(cfg: ExhaustConfig, lifts=TABLE_LIFTS, *, closing_ms=None) -> ExhaustConfig:
    """``cfg`` with the real-time scheme's feedforward: the lag of :func:`realtime_table`
    for the trimmed reference, looked up before each cycle, and the per-cycle PI; with
    ``closing_ms`` (ms from the solenoid-1 command) also its closing timing: solenoid 1 off
    delta_2(reference) before that time."""
    table_lift, table_lag, delta2 = realtime_table(cfg, lifts)
    cfg = with_fields(cfg, closed=True, feedforward="table",
                      table_lift=jnp.asarray(table_lift), table_lag=jnp.asarray(table_lag),
                      table_delta2=jnp.asarray(delta2))  # fmt: skip
    return with_closing(cfg, closing_ms) if closing_ms is not None else cfg


def with_closing(cfg: ExhaustConfig, closing_ms, lifts=TABLE_LIFTS) -> ExhaustConfig:
    """``cfg`` with closing-timing control by a predetermined delta_2 per lift (L987):
    solenoid 1 is commanded off delta_2(reference) before ``closing_ms`` (ms from the
    solenoid-1 command). The delta_2 table is :func:`realtime_table`'s (computed here
    unless ``cfg`` has one). Full cycles only; on the level-one plant solenoid 1 must go
    off after the controlled window (the window holds it on)."""
    if not cfg.full_cycle:
        raise EpvaError("closing-timing control needs full cycles")
    closing = float(closing_ms) * MS
    if not (np.isfinite(closing) and float(cfg.settings.window) < closing < float(cfg.period)):
        raise EpvaError(f"closing_ms must lie between the controlled window "
                        f"({float(cfg.settings.window) / MS:g} ms) and the period "
                        f"({float(cfg.period) / MS:g} ms), got {closing_ms}")
    if cfg.table_delta2 is None:
        table_lift, _, delta2 = realtime_table(cfg, lifts)
        cfg = with_fields(cfg, table_lift=jnp.asarray(table_lift),
                          table_delta2=jnp.asarray(delta2))
    if cfg.plant == "level_one" and closing - float(np.nanmax(cfg.table_delta2)) \
            <= float(cfg.settings.window):
        raise EpvaError(f"closing_ms {closing_ms}: solenoid 1 would go off inside the "
                        f"controlled window for the longest delta_2 of the table")
    return with_fields(cfg, closing_ref=jnp.asarray(closing))
