"""Residual at the exact truth on noise-free synthetic data, under model variants."""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from epvajax import Drive
from epvajax.fitting import build_groups, select_cycles
from epvajax.level_one import STATE_SCALE, rest_state, simulate_batch, simulate_cycle
from epvajax.units import BENCH_DT, MM, PSI

from ._truth import OP, TRUE, report, synthetic

NC = int(sys.argv[1]) if len(sys.argv) > 1 else 3
rec, rip_unit, j1, j2 = synthetic(NC)
rip = 0.3 * PSI * rip_unit
dlag = j2 - j1
sel = select_cycles(rec, None, "x")
groups = build_groups([sel])
g = groups[0]
print("cycles", sel.cycles, "n", g.n)


# chained warm-up states, as synth does
d1 = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), OP.drive())
_, y = simulate_cycle(TRUE, d1, rest_state(TRUE, d1), g.n, BENCH_DT)
ys = []
nd = OP.drive()
for k in range(NC):
    ys.append(y)
    dk = Drive(
        jnp.asarray(float(nd.supply) + rip[k]),
        jnp.asarray(float(nd.oil)),
        jnp.asarray(float(nd.period)),
        jnp.asarray(float(nd.on_time)),
        jnp.asarray(float(np.clip(float(nd.lag) + dlag[k], 0, float(nd.on_time) - BENCH_DT))),
    )
    _, y = simulate_cycle(TRUE, dk, y, g.n, BENCH_DT)
ys = jnp.stack(ys)
names = [
    "x1",
    "x2",
    "i1",
    "i2",
    "w",
    "z",
    "?",
    "?",
    "p_p",
    "m_p",
    "p_l",
    "m_l",
    "y",
    "yd",
    "y_lock",
    "m_in",
    "p_cup_r",
    "p_cup_l",
]
print("state diff chained vs first warm-up (scaled):")
for k in range(NC):
    d = np.asarray((ys[k] - ys[0]) / jnp.asarray(STATE_SCALE))
    print(k, " ".join(f"{i}:{d[i]:+.2e}" for i in np.argsort(-np.abs(d))[:5]))
# model lift from the chained states with batch solver, at truth
grid = jnp.arange(g.n) * g.dt
for rtol in (1e-6, 1e-10):
    drives = g.drive
    lag = jnp.clip(drives.lag + jnp.asarray(dlag), 0.0, drives.on_time - g.dt)
    cd = Drive(drives.supply, drives.oil, drives.period, drives.on_time, lag)
    tr, _ = simulate_batch(
        TRUE, cd, ys, n_samples=g.n, dt=g.dt, rtol=rtol, atol=rtol, max_steps=40000
    )
    lift = (
        jax.vmap(lambda sh, x: jnp.interp(grid - sh, grid, x))(jnp.asarray(j1), tr.lift)
        + 0.040 * MM
    )
    r = np.asarray((lift - g.meas) / MM)
    report(f"chained y0, batch rtol={rtol}", r)
# nominal K-period warm-ups (no ripple/jitter memory)
for K in (1, 2, 3):
    y = rest_state(TRUE, d1)
    for _ in range(K):
        _, y = simulate_cycle(TRUE, d1, y, g.n, BENCH_DT)
    y0s = jnp.stack([ys[0]] + [y] * (NC - 1))
    tr, _ = simulate_batch(TRUE, cd, y0s, n_samples=g.n, dt=g.dt)
    lift = (
        jax.vmap(lambda sh, x: jnp.interp(grid - sh, grid, x))(jnp.asarray(j1), tr.lift)
        + 0.040 * MM
    )
    r = np.asarray((lift - g.meas) / MM)
    report(f"cycle 0 from 1 period, others from {K} nominal periods", r)
