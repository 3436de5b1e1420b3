"""Exhaust control benchmark (Sec. 4): CPU, float64.

1. Per-sample cost of the predictive step (Kalman update + ICP over dt2 + piecewise PDC),
   jitted, against the 40 us real-time budget: timed over a lax.scan of many samples
   (per-sample throughput) and as one jitted call per sample (latency incl. dispatch).
2. A Monte-Carlo of cycle-to-cycle back-pressure variation: N independent closed-loop
   cycles (blowdown, Kalman + ICP + PDC, sensor noise), vmapped in chunks; the spread of
   the true peak lift with the predictive feedforward against the fixed-lag open loop.

Compile times are reported separately. Run: .venv/bin/python benchmarks/exhaust.py [--cycles N]
"""

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epvajax as ep
from epvajax.units import MM, MS
from epvajax.exhaust import (
    default_settings,
    draw_p_evo,
    kalman_step,
    make_config,
    predict_peak,
    predict_pulse_end,
    run_single_cycles,
)


def predictive_step(cfg, xhat, y, ref, parts=("kalman", "icp", "pdc"), sampled=True):
    """One sample of the real-time loop: Kalman update, ICP over dt2, PDC, firing test
    (``sampled``: the per-segment one-sample transitions the loop uses; else the closed
    forms with the break crossings)."""
    c = cfg if sampled else dataclasses.replace(cfg, predictor="closed_form")
    m = cfg.model
    xhat = kalman_step(c, m, cfg.observers, xhat, y, True)
    xq, vq = xhat[0], xhat[1]
    if "icp" in parts:  # the transitions are per cycle in the loop; constant-folded here
        xq, vq = predict_pulse_end(c, m, xq, vq)
    xp = xq
    if "pdc" in parts:
        xp = predict_peak(c, m, xq, vq)
    return xhat, xp >= ref


def _time_scan(cfg, parts, n=20_000, reps=3, sampled=True):
    ys = jnp.linspace(0.0, 8e-3, n)

    @eqx.filter_jit
    def many(cfg, ys):
        def body(xh, y):
            return predictive_step(cfg, xh, y, 10e-3, parts, sampled)

        return jax.lax.scan(body, jnp.zeros(2), ys)[1]

    t0 = time.perf_counter()
    jax.block_until_ready(many(cfg, ys))
    comp = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(many(cfg, ys))
        best = min(best, (time.perf_counter() - t0) / n)
    return best, comp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=10_000)
    ap.add_argument("--chunk", type=int, default=500)
    a = ap.parse_args()
    params = ep.default_params("exhaust")
    cfg = make_config(params, default_settings(), full_cycle=False)

    print("per-sample cost inside a lax.scan of 20,000 samples (best of 3), against 40 us:")
    for sampled in (True, False):
        print("  ICP/PDC " + ("by per-segment one-sample transitions (the loop's)" if sampled
                              else "in closed form with the break crossings"))  # fmt: skip
        for parts in (("kalman",), ("kalman", "icp"), ("kalman", "icp", "pdc")):
            per, comp = _time_scan(cfg, parts, sampled=sampled)
            print(f"    {' + '.join(parts):22s} {per * 1e6:7.2f} us = {per / 40e-6:.3f} of the "
                  f"budget (compile {comp:.1f} s)")  # fmt: skip
    one = eqx.filter_jit(predictive_step)
    xh = jnp.array([3e-3, 2.0])
    t0 = time.perf_counter()
    jax.block_until_ready(one(cfg, xh, jnp.asarray(3e-3), jnp.asarray(10e-3)))
    c_one = time.perf_counter() - t0
    k = 300
    t0 = time.perf_counter()
    for i in range(k):
        out = one(cfg, xh, jnp.asarray(3e-3 + 1e-6 * i), jnp.asarray(10e-3))
        jax.block_until_ready(out)
    per_call = (time.perf_counter() - t0) / k
    print(f"  as one jitted call per sample, configuration as an argument (pytree flattening "
          f"and Python dispatch included): {per_call * 1e6:.1f} us "
          f"= {per_call / 40e-6:.2f} of the budget (compile {c_one:.1f} s)")
    # the same with the configuration closed over (two small arrays in, dispatch only)
    closed = jax.jit(lambda xh, y: predictive_step(cfg, xh, y, 10e-3))
    jax.block_until_ready(closed(xh, jnp.asarray(3e-3)))
    t0 = time.perf_counter()
    for i in range(k):
        jax.block_until_ready(closed(xh, jnp.asarray(3e-3 + 1e-6 * i)))
    per_closed = (time.perf_counter() - t0) / k
    print(f"  as one jitted call with the configuration as constants: {per_closed * 1e6:.1f} us "
          f"= {per_closed / 40e-6:.2f} of the budget (Python dispatch of 2 arrays included)")

    # Monte-Carlo over back-pressure variation
    ncyc, ch = a.cycles, min(a.chunk, a.cycles)
    s = cfg.settings
    key = jax.random.PRNGKey(7)
    ol = make_config(params, s, full_cycle=False, closed=False, use_icp=False, source="true",
                     model=cfg.model, p_fit=float(cfg.p_fit), sens=cfg.sens)  # fmt: skip

    def bj(c, draws, noise, lags):
        refs = jnp.full(lags.shape, 10e-3)
        return run_single_cycles(c, refs, lags, 0.0, draws=draws, noise=noise)

    peaks_cl, peaks_ol, lags_cl = [], [], []
    t_compile = t_run = 0.0
    for i in range(0, ncyc, ch):
        key, k1, k2 = jax.random.split(key, 3)
        draws = draw_p_evo(k1, ch, s)
        noise = s.noise * jax.random.normal(k2, (ch, cfg.n_window))
        lags = jnp.full(ch, float(s.lag_max))
        t0 = time.perf_counter()
        pk, lg = jax.block_until_ready(bj(cfg, draws, noise, lags))
        dt_ = time.perf_counter() - t0
        if i == 0:
            t_compile = dt_
            t0 = time.perf_counter()
            pk, lg = jax.block_until_ready(bj(cfg, draws, noise, lags))
            dt_ = time.perf_counter() - t0
        t_run += dt_
        peaks_cl.append(np.asarray(pk))
        lags_cl.append(np.asarray(lg))
        if i == 0:  # the open loop at the mean predictive lag, for comparison
            lag_ol = float(np.median(np.asarray(lg)))
        pko, _ = bj(ol, draws, noise, jnp.full(ch, lag_ol))
        peaks_ol.append(np.asarray(pko))
    pc, po = np.concatenate(peaks_cl) / MM, np.concatenate(peaks_ol) / MM
    print(f"Monte-Carlo: {ncyc} cycles (10 mm reference, blowdown P_evo 55 +- 4.8 psi, noise "
          f"0.1 mm), vmapped in chunks of {ch}: {t_run:.1f} s run "
          f"({t_run / ncyc * 1e3:.2f} ms per cycle of {cfg.n_window} samples), compile "
          f"{t_compile - t_run / max(ncyc // ch, 1):.1f} s")  # fmt: skip
    print(f"  predictive feedforward: peak {pc.mean():.3f} mm, 3 sigma {3 * pc.std():.3f} mm, "
          f"max |err| {np.max(np.abs(pc - 10)):.3f} mm; lag {np.mean(lags_cl) / MS:.2f} +- "
          f"{np.std(np.concatenate(lags_cl)) / MS:.2f} ms")  # fmt: skip
    print(f"  fixed lag {lag_ol / MS:.2f} ms (open loop): peak {po.mean():.3f} mm, "
          f"3 sigma {3 * po.std():.3f} mm")


if __name__ == "__main__":
    main()
