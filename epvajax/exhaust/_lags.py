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
from ._identify import fit_model
from ._config import ExhaustConfig, with_fields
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


def realtime_table(cfg: ExhaustConfig, lifts=TABLE_LIFTS):
    """The offline feedforward table of the bench's real-time scheme (Secs. 4.5, 5.4).

    The thesis ran no prediction in real time: "the developed strategy was used to
    calculate the lag between the activation of the first and the second solenoid for
    different lift set points in simulation" (Sec. 4.5). So here: for each lift, one cycle
    of the predictive controller (PDC + ICP on the noise-free state, no PI) on ``cfg``'s
    plant at its nominal back pressure (blowdown: ``p_evo``; chamber: the recovered
    pressure, no drop), and the lag at which it commands solenoid 2.

    **Returns:** ``(lifts, lags)`` (m, s) over the lifts the predictor reached before
    ``lag_max`` (lifts rising), for :func:`epvajax.exhaust.with_table`.
    """
    lifts = jnp.asarray(lifts, dtype=jnp.float64)
    s = cfg.settings
    nominal = with_fields(cfg, closed=True, feedforward="predictive", source="true")
    n = lifts.shape[0]
    draws = jnp.full((n,), s.p_evo) if cfg.kind == "blowdown" else jnp.zeros((n,))
    _, lags = run_single_cycles(nominal, lifts, jnp.full((n,), s.lag_max),
                                nominal_chamber_mass(cfg), draws)  # fmt: skip
    lags = np.asarray(lags)
    ok = np.isfinite(lags) & (lags < float(s.lag_max) - 1e-9)
    if ok.sum() < 2:
        raise EpvaError("the predictive controller reached fewer than two of the table's lifts")
    return np.asarray(lifts)[ok], lags[ok]


def with_table(cfg: ExhaustConfig, lifts=TABLE_LIFTS) -> ExhaustConfig:
    """``cfg`` with the real-time scheme's feedforward: the lag of :func:`realtime_table`
    for the trimmed reference, looked up before each cycle, and the per-cycle PI."""
    table_lift, table_lag = realtime_table(cfg, lifts)
    return with_fields(cfg, closed=True, feedforward="table",
                       table_lift=jnp.asarray(table_lift), table_lag=jnp.asarray(table_lag))
