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
from ..units import MS, PSI
from ._identify import fit_model
from ._loop import run_single_cycles
from ._make import make_config
from ._settings import ExhaustSettings, replace_settings

#: The open-loop lags (ms) of the sweep the open-loop lag is interpolated on.
LAG_SWEEP_MS = np.arange(2.6, 8.0 + 1e-9, 0.05)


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
