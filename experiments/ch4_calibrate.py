"""Calibrate the exhaust preset's actuator to the Fig 4.19 lag table (Sec. 4.5).

Targets: lags of 3.8, 4.1 and 4.8 ms between the solenoid commands for 6, 8 and 10 mm at
120 psi supply (air and oil) and 60 psi back pressure (the bench's chamber at opening).
Free parameters: the piston radius r_p (air force), the spring rate k_p, its preload
compression delta_p and the opening damping c_f1 (the thesis identified the damping ratio from open-loop responses, Fig 4.17).
The lag is the open-loop one (sweep at 0.05 ms, interpolated) on the level-two chamber
plant; ``epvajax control exhaust-lags`` then reports the predictive controller's lags.

Run: .venv/bin/python experiments/ch4_calibrate.py   (a few minutes on 2 shared cores)
"""

import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

import epvajax as ep
from epvajax.units import MS, PSI
from epvajax.exhaust import (
    LAG_SWEEP_MS,
    default_settings,
    make_config,
    replace_settings,
    run_single_cycles,
)

TARGET_MS = np.array([3.8, 4.1, 4.8])
LIFTS = np.array([6e-3, 8e-3, 10e-3])
BACK_PSI, SUPPLY_PSI = 60.0, 120.0


def main():
    base = ep.default_params("exhaust")
    s = replace_settings(default_settings(), chamber_var=0.0, chamber_supply=(BACK_PSI + 5) * PSI)
    cfg = make_config(base, s, supply_psi=SUPPLY_PSI, kind="chamber", closed=False,
                      use_icp=False, source="true", fit=False, full_cycle=False,
                      scale_pressure=False)  # fmt: skip
    m0 = (base.p_atm + BACK_PSI * PSI) * s.chamber_volume / (base.gas_r * s.chamber_temp)
    lags = jnp.asarray(LAG_SWEEP_MS * MS)
    r_oil = float(base.r_cap + base.damper_clearance)
    dp = SUPPLY_PSI * PSI

    def lags_ms(theta):
        r_p, k_p, c_f1, d_p = theta
        f_air = np.pi * ((r_p * 1e-3) ** 2 - r_oil**2) * dp
        c2 = eqx.tree_at(lambda c: (c.p2.f_air, c.p2.k_p, c.p2.c_f1, c.p2.delta_p), cfg,
                         (jnp.asarray(f_air), jnp.asarray(k_p * 1e3), jnp.asarray(c_f1),
                          jnp.asarray(d_p * 1e-3)))  # fmt: skip
        peaks, _ = run_single_cycles(c2, jnp.zeros_like(lags), lags, m0)
        peaks = np.maximum.accumulate(np.asarray(peaks))
        out = np.interp(LIFTS, peaks, LAG_SWEEP_MS, left=np.nan, right=np.nan)
        return np.where(np.isfinite(out), out, 20.0)

    x0 = np.array([float(base.r_p) * 1e3, float(base.k_p) * 1e-3, float(base.c_f1),
                   float(base.delta_p) * 1e3])  # fmt: skip
    print("start", x0, lags_ms(x0))
    t0 = time.time()
    res = least_squares(lambda th: lags_ms(th) - TARGET_MS, x0, diff_step=1e-3,
                        bounds=([12.0, 5.0, 20.0, 0.5], [30.0, 80.0, 300.0, 20.0]), max_nfev=60)  # fmt: skip
    print(f"fit in {time.time() - t0:.0f} s: r_p = {res.x[0]:.4f} mm, k_p = {res.x[1]:.4f} kN/m,"
          f" c_f1 = {res.x[2]:.3f} N s/m, delta_p = {res.x[3]:.4f} mm")  # fmt: skip
    print("lags (ms):", np.round(lags_ms(res.x), 3), "targets", TARGET_MS)
    print("preload (N):", res.x[1] * res.x[3])


if __name__ == "__main__":
    main()
