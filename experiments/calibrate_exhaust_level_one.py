"""Calibrate the exhaust preset's level-one actuator to Fig 4.19.

Open-loop single cycles of the level-one exhaust plant (``epvajax.exhaust.level_one_open_loop``:
``level_one_derivatives`` with ``f_ext = -F_b`` of a chamber held at 60 psi gauge before
opening, plus its gas mass), 120 psi supply, 600 rpm: solenoid 1 at t = 0, solenoid 2 at
the lag. Measured per cycle: the peak lift, and the delays of the air force on the piston
``(P_p - P_atm) A_p`` (Eq. 2.23): ``dt1`` from the solenoid-1 command to half its maximum
(rising), ``dt2`` from the solenoid-2 command to half its maximum (falling), the same
definitions as the controller's equivalent pulse (``epvajax.exhaust.identify_level_one``'s
starting point).

Calibration: least squares (``scipy.optimize.least_squares``) of the lifts at the Fig 4.19
lags 3.8 / 4.1 / 4.8 ms against 6 / 8 / 10 mm over a few level-one parameters, with all
cycles of one residual evaluation as lanes of one vmapped diffrax solve. Then the lag table
(lag for each lift, by interpolation on a lag sweep) and the delays are printed.

Usage: ``python experiments/calibrate_exhaust_level_one.py [--fit] [--json FILE]``
(without ``--fit``: only the table of the current ``exhaust`` preset).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import epvajax as ep
from epvajax.exhaust import chamber_gas, chamber_settings, default_settings, level_one_open_loop
from epvajax.level_one import LIFT_INDEX, STATE_INDEX
from epvajax.units import MS, P_ATM, PSI

jax.config.update("jax_enable_x64", True)

SUPPLY_PSI = 120.0
BACK_PSI = 60.0
RPM = 600.0
T_END = 12.0 * MS  # the peak of a 10 mm cycle is at ~7 ms
N_SAVE = 301  # 40 us samples over T_END
LAGS_FIG419 = np.array([3.8, 4.1, 4.8]) * MS
LIFTS_FIG419 = np.array([6.0, 8.0, 10.0]) * 1e-3


def setup():
    s = chamber_settings(default_settings(), BACK_PSI)
    period = 120.0 / RPM
    drive = ep.Drive(
        supply=jnp.asarray(P_ATM + SUPPLY_PSI * PSI),
        oil=jnp.asarray(P_ATM + SUPPLY_PSI * PSI),
        period=jnp.asarray(period),
        on_time=jnp.asarray(float(s.duty) * period),
        lag=jnp.asarray(4.0 * MS),
    )
    return s, drive


def open_loop(params, lag, s, drive):
    """One open-loop cycle: (peak lift m, dt1 s, dt2 s)."""
    gas = chamber_gas(params, s, 2.0 * jnp.pi / drive.period)
    m0 = (params.p_atm + BACK_PSI * PSI) * s.chamber_volume / (params.gas_r * s.chamber_temp)
    ts = jnp.linspace(0.0, T_END, N_SAVE)
    y = level_one_open_loop("chamber", params, drive, gas, s, m0, lag, ts, T_END)
    x = y[:, LIFT_INDEX]
    f = (y[:, STATE_INDEX["p_p"]] - params.p_atm) * params.a_p
    half = 0.5 * jnp.max(f)
    i_on = jnp.argmax(f >= half)
    t_on = _cross(ts, f, half, i_on)
    after = (ts > jnp.maximum(lag, ts[i_on])) & (f < half)
    i_off = jnp.argmax(after)
    t_off = _cross(ts, f, half, i_off)
    # the solenoid delays (electro-magnetic and mechanical, Sec. 5: below 2 ms with the
    # peak-and-hold driver): command to the inlet port valve half open (solenoid 1, via
    # spool 1 and the inlet cup's blow-down) and half shut again (solenoid 2)
    w = y[:, STATE_INDEX["w"]] - 0.5 * params.w_max
    i_wo = jnp.argmax(w > 0.0)
    i_wc = jnp.argmax((ts > jnp.maximum(lag, ts[i_wo])) & (w < 0.0))
    d_open = _cross(ts, w, 0.0, i_wo)
    d_shut = _cross(ts, w, 0.0, i_wc) - lag
    return jnp.max(x), t_on, t_off - lag, d_open, d_shut


def _cross(ts, f, level, i):
    i = jnp.maximum(i, 1)
    f0, f1 = f[i - 1], f[i]
    return ts[i - 1] + (level - f0) / (f1 - f0) * (ts[i] - ts[i - 1])


def batch(s, drive):
    """jit(vmap) over (params, lag) lanes."""
    return jax.jit(jax.vmap(lambda p, lag: open_loop(p, lag, s, drive)))


def stack(ps):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)


def lag_table(params, run, lags_ms=np.arange(2.5, 6.51, 0.25)):
    lags = np.asarray(lags_ms) * MS
    n = lags.size
    pk, d1, d2, dop, dsh = run(stack([params] * n), jnp.asarray(lags))
    pk = np.asarray(pk)
    ok = pk > 1e-3
    out = []
    for target in LIFTS_FIG419:
        out.append(float(np.interp(target, pk, lags)) if np.all(np.diff(pk) > 0) else float("nan"))
    med = lambda a: float(np.median(np.asarray(a)[ok])) / MS  # noqa: E731
    return dict(
        lags_ms=[float(v) for v in lags_ms],
        peaks_mm=[float(v) for v in pk * 1e3],
        force_on_ms=med(d1),
        force_half_after_sol2_ms=med(d2),
        inlet_open_delay_ms=med(dop),
        inlet_shut_delay_ms=med(dsh),
        lag_for_6_8_10_ms=[v / MS for v in out],
    )


# Fitted (log scale, bounded to plausible hardware): the inlet port valve's travel (sets
# the curtain area 2 pi r1 w of the supply path), the chamber inlet discharge coefficient
# and the cup volume (sets Delta t_1 - Delta t_2). The driver (sol_v, sol_r) and the cup
# port are fixed by argument (see the exhaust preset's comments), not fitted.
FIT_NAMES = ("w_max", "cd_in", "cup_volume")
FIT_LO = (0.2e-3, 0.55, 0.02e-6)
FIT_HI = (1.5e-3, 0.85, 0.5e-6)
MAX_DELAY = 2.0 * MS  # Sec. 5: total solenoid delay below 2 ms (a one-sided residual)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fit", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--set", action="append", default=[], help="name=value overrides")
    a = ap.parse_args()
    s, drive = setup()
    params = ep.default_params("exhaust")
    for kv in a.set:
        k, v = kv.split("=")
        params = ep.replace_params(params, **{k: float(v)})
    run = batch(s, drive)
    t0 = time.perf_counter()
    res = {"start": lag_table(params, run)}
    print("start", json.dumps(res["start"]), f"{time.perf_counter() - t0:.1f} s", flush=True)
    if a.fit:
        from scipy.optimize import least_squares

        x0 = np.log([float(getattr(params, n)) for n in FIT_NAMES])

        def resid(z):
            p = ep.replace_params(params, **{n: float(np.exp(v)) for n, v in zip(FIT_NAMES, z)})
            pk, _, _, dop, dsh = run(stack([p] * 3), jnp.asarray(LAGS_FIG419))
            over = np.maximum(np.max([np.asarray(dop), np.asarray(dsh)], axis=0) - MAX_DELAY, 0.0)
            r = np.concatenate([(np.asarray(pk) - LIFTS_FIG419) / 1e-3, over / (0.1 * MS)])
            trial = {n: float(np.exp(v)) for n, v in zip(FIT_NAMES, z)}
            print(" ", trial, np.round(np.asarray(pk) * 1e3, 3), flush=True)
            return r

        x0 = np.clip(x0, np.log(FIT_LO) + 1e-9, np.log(FIT_HI) - 1e-9)
        sol = least_squares(
            resid,
            x0,
            bounds=(np.log(FIT_LO), np.log(FIT_HI)),
            diff_step=1e-3,
            max_nfev=25,
            xtol=1e-4,
        )
        best = {n: float(np.exp(v)) for n, v in zip(FIT_NAMES, sol.x)}
        params = ep.replace_params(params, **best)
        res["fit"] = best
        res["final"] = lag_table(params, run)
        print("fit", json.dumps(best), "\nfinal", json.dumps(res["final"]), flush=True)
    if a.json:
        ep.atomic_write_text(a.json, json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
