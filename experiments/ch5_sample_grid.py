"""The 40 us control sample grid and the once-per-event PI at 5000 rpm (L931, L1590, L1810).

Does the loop already sample at 40 us? The plants return the lift and the coil currents on
the bench's 40 us grid (``BENCH_DT``), so detection and the MIT windows run at 40 us; but
the commands the loop computes (solenoid-1 on and off, the lag of solenoid 2) are real
numbers that the plant applies exactly. Here a wrapper plant makes them take effect only
on the grid (the next 40 us instant: CPU #2 turns the DefA/DefB pulses into solenoid pulses
at its sample rate, L1590), and optionally applies each cycle's command one cycle late
(the PI runs on CPU #1 once per combustion event, L931: modelled as the correction reaching
the valve one engine cycle after the cycle it was computed from).

Plant: the single-actuator level-one plant (``LevelOnePlant``, ~0.1 s a cycle at 24 ms), 80
psi, 90 psi oil, 25 % duty, with ``calibrate_variation``'s 5000 rpm drift, jitter and sensor
noise and its white plenum term removed (``--plenum-white`` keeps it). For each of the four
cases: closed loop at 9 mm for ``--stats`` cycles after the switch, the open loop with the
same random numbers at the 9 mm lag, 3 sigma of peak and lift integral and the reduction.

Run: .venv/bin/python experiments/ch5_sample_grid.py [--stats 200] [--groups 1]
Writes experiments/out/ch5_sample_grid.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epvajax as ej
from epvajax.intake import (
    Command,
    LevelOnePlant,
    Schedule,
    calibrate_variation,
    level_one_model,
    level_one_settings,
    run_loop,
)

OUT = os.path.join(os.path.dirname(__file__), "out")
RPM = 5000.0
GRID = 40e-6  # s, CPU #2's sample period (L1590)
CASES = (("continuous, PI per cycle", 0.0, False), ("40 us grid, PI per cycle", GRID, False),
         ("continuous, PI one cycle late", 0.0, True), ("40 us grid, PI one cycle late", GRID,
                                                         True))


def on_grid(t, grid):
    """The first grid instant at or after ``t`` (s); ``grid`` 0: ``t`` itself."""
    g = jnp.maximum(grid, 1e-300)
    q = jnp.ceil(t / g - 1e-6) * g
    return jnp.where(grid > 0, q, t)


class GridPlant(eqx.Module):
    """A plant whose commands take effect on a sample grid, optionally one cycle late."""

    plant: object
    grid: float
    late: bool = eqx.field(static=True)

    @property
    def n_samples(self):
        return self.plant.n_samples

    @property
    def dt(self):
        return self.plant.dt

    def init(self, key):
        nan = jnp.float64(jnp.nan)
        return (self.plant.init(key), Command(t_on1=nan, lag=nan, t_off1=nan))

    def step(self, state, cmd, key):
        inner, prev = state
        use = prev if self.late else cmd
        use = jax.tree_util.tree_map(lambda a, b: jnp.where(jnp.isfinite(a), a, b), use, cmd)
        on1 = on_grid(use.t_on1, self.grid)
        on2 = on_grid(use.t_on1 + use.lag, self.grid)
        applied = Command(t_on1=on1, lag=on2 - on1, t_off1=on_grid(use.t_off1, self.grid))
        inner, meas = self.plant.step(inner, applied, key)
        return (inner, cmd), meas


def _stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(3 * np.std(x, ddof=1))


def case(pl, model, settings, s_open, on_time, n_stats, seed):
    """Closed loop at 9 mm and the open loop, same draws: 3 sigma and reductions."""
    sched = Schedule(lift=jnp.array([9e-3]), opening=jnp.array([jnp.nan]),
                     closing=jnp.array([jnp.nan]), per=jnp.asarray(n_stats),
                     open_lift=jnp.float64(9e-3))
    run = eqx.filter_jit(run_loop)
    key = jax.random.PRNGKey(seed)
    n = 60 + n_stats
    rc = {k: np.asarray(v) for k, v in run(pl, model, settings, sched, key, on_time, n).items()}
    cl = rc["closed"].astype(bool)
    ro = {k: np.asarray(v) for k, v in run(pl, model, s_open, sched, key, on_time, n).items()}
    out = {}
    for name, r in (("open", ro), ("closed", rc)):
        pk = r["peak"][cl][-n_stats:]
        li = r["lift_integral"][cl][-n_stats:]
        out[name] = dict(peak_mean_mm=_stats(pk)[0] * 1e3, peak_three_sigma_mm=_stats(pk)[1] * 1e3,
                         integral_three_sigma_pct=_stats(li / np.nanmean(li))[1] * 100)
    out["cycles"] = int(min(cl.sum(), n_stats))
    out["reduction_pct"] = 100 * (1 - out["closed"]["peak_three_sigma_mm"]
                                  / out["open"]["peak_three_sigma_mm"])
    out["reduction_integral_pct"] = 100 * (1 - out["closed"]["integral_three_sigma_pct"]
                                           / out["open"]["integral_three_sigma_pct"])
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stats", type=int, default=200)
    ap.add_argument("--groups", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plenum-white", action="store_true")
    a = ap.parse_args()
    t0 = time.time()
    p = ej.default_params("bench")
    var, vinfo = calibrate_variation(p, RPM)
    if not a.plenum_white:
        var = eqx.tree_at(lambda v: v.plenum_sigma, var, jnp.float64(0.0))
    lag = vinfo["lag"]
    model, minfo = level_one_model(p, RPM, 80.0, 90.0, 0.25, lag * 1e3)
    settings = level_one_settings(minfo, lag_init=lag)
    s_open = level_one_settings(minfo, lag_init=lag, min_open_cycles=10**6)
    drive = ej.OperatingPoint(80.0, 24.0, 0.25, lag * 1e3, oil_psi=90.0).drive()
    base = LevelOnePlant(params=p, drive=drive, variation=var, n_samples=600, dt=40e-6)
    res = dict(plenum_white=a.plenum_white, stats=a.stats, cases={})
    for name, grid, late in CASES:
        pl = GridPlant(plant=base, grid=grid, late=late)
        grp = [case(pl, model, settings, s_open, drive.on_time, a.stats, a.seed + 2 + 10 * k)
               for k in range(a.groups)]
        res["cases"][name] = dict(groups=grp, reduction_mean_pct=float(np.mean(
            [g["reduction_pct"] for g in grp])), reduction_integral_mean_pct=float(np.mean(
                [g["reduction_integral_pct"] for g in grp])))
        print(name, json.dumps(res["cases"][name]), flush=True)
    res["wall_s"] = time.time() - t0
    os.makedirs(OUT, exist_ok=True)
    tag = "_white" if a.plenum_white else ""
    ej.atomic_write_text(os.path.join(OUT, f"ch5_sample_grid{tag}.json"),
                         json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
