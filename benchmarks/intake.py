"""Intake loop benchmark: closed-loop cycles on the level-two plant, vmapped Monte Carlo, and
the per-sample cost of the MRAS update against the bench's 40 us real-time budget.

Run: .venv/bin/python benchmarks/intake.py [--cycles 2500] [--runs 1000] [--mc-cycles 200]
[--chunk 100] [--max-s 300]
Compile time is reported apart from run time; each timing is the best of ``--repeat``. The
Monte Carlo runs ``--runs`` in vmapped chunks of ``--chunk`` runs (one compiled function,
called once per chunk) and stops after the chunk that passes ``--max-s`` seconds: the
report gives the runs done, the time per chunk and, when stopped early, the time the rest
would take at that rate (chunks are sequential, so it scales linearly).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp

import epvajax as ej
from epvajax.intake import (
    CurrentShape,
    IntakeSettings,
    LevelTwoPlant,
    Schedule,
    Variation,
    bench_air_fraction,
    mit_window,
    run_loop,
)
from epvajax.level_two import level_two_params


def _setup(noise=0.0):
    p = ej.default_params("bench")
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    fr = bench_air_fraction(p)
    p2 = level_two_params(p, d, air_fraction=fr)
    # noise-free, as the thesis's simulation: the detector switches to closed loop (with
    # sensor noise or supply variation the identification error stays above its
    # tolerance, see docs/CONTROL.md; the compute per cycle is the same). The Monte-Carlo
    # runs differ by their keys only through the (zero) variation draws.
    var = Variation(noise=jnp.float64(noise))
    plant = LevelTwoPlant(p2=p2, a_p=p.a_p, air_fraction=jnp.float64(fr), variation=var,
                          shape=CurrentShape(), n_samples=2500, dt=40e-6)
    refs = jnp.array([9e-3, 6e-3, 10e-3, 7e-3, 9e-3])
    nan = jnp.full(5, jnp.nan)
    sched = Schedule(lift=refs, opening=nan, closing=nan, per=jnp.asarray(0),
                     open_lift=jnp.float64(9e-3))
    return plant, p2, sched, d.on_time


def _time(f, *args, repeat=1):
    t0 = time.perf_counter()
    out = f(*args)
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return first - best, best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=2500)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--mc-cycles", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--max-s", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "intake.json"))
    a = ap.parse_args()
    plant, p2, sched, on = _setup()
    settings = IntakeSettings()
    res = dict(device=str(jax.devices()[0]), jax=jax.__version__)

    # 1. one long closed-loop run
    f = eqx.filter_jit(lambda k: run_loop(plant, p2, settings, sched, k, on, a.cycles))
    comp, run, rec = _time(f, jax.random.PRNGKey(0), repeat=a.repeat)
    res["single_run"] = dict(cycles=a.cycles, compile_s=comp, run_s=run,
                             us_per_cycle=run / a.cycles * 1e6,
                             real_time_ratio=(a.cycles * 0.1) / run,
                             switch_cycle=int(jnp.argmax(rec["closed"])) + 1
                             if bool(jnp.any(rec["closed"])) else None)
    print(json.dumps(res["single_run"]))

    # 2. vmapped Monte Carlo, in chunks of one compiled vmapped function
    g = eqx.filter_jit(jax.vmap(
        lambda k: run_loop(plant, p2, settings, sched, k, on, a.mc_cycles)["peak"]))
    chunk = min(a.chunk, a.runs)
    n_chunks = -(-a.runs // chunk)
    keys = jax.random.split(jax.random.PRNGKey(1), n_chunks * chunk).reshape(n_chunks, chunk, 2)
    comp, first_run, peaks = _time(g, keys[0], repeat=a.repeat)
    times, finite = [first_run], bool(jnp.all(jnp.isfinite(peaks)))
    t_mc = time.perf_counter()
    for i in range(1, n_chunks):
        if time.perf_counter() - t_mc + first_run > a.max_s:
            break
        t0 = time.perf_counter()
        peaks = jax.block_until_ready(g(keys[i]))
        times.append(time.perf_counter() - t0)
        finite = finite and bool(jnp.all(jnp.isfinite(peaks)))
    done = len(times) * chunk
    per_chunk = sum(times) / len(times)
    res["monte_carlo"] = dict(runs_requested=a.runs, runs_done=done, chunk=chunk,
                              cycles=a.mc_cycles, compile_s=comp, run_s=sum(times),
                              chunk_s=times, us_per_cycle=per_chunk / (chunk * a.mc_cycles) * 1e6,
                              all_runs_s_estimated=per_chunk * n_chunks, finite=finite)
    print(json.dumps(res["monte_carlo"]))

    # 3. the MRAS update per 40 us sample: one opening window of 400 samples, and 10000
    #    windows vmapped (the per-sample cost on a vector machine)
    t = jnp.arange(2500) * 40e-6
    lift = jnp.zeros(2500)

    def win(c, lift):
        return mit_window(t, lift, t0=2.5e-3, t_end=2.5e-3 + 400 * 40e-6, t_pulse_end=7e-3,
                          y0=0.0, c0=c, gamma=1e11, mass=p2.mass, k_p=p2.k_p,
                          f_pulse=p2.f_pulse, f_free=p2.f_free, n_window=400).c

    w1 = jax.jit(win)
    comp, run, _ = _time(w1, jnp.float64(60.0), lift, repeat=max(a.repeat, 5))
    res["mras_single_window"] = dict(samples=400, compile_s=comp, run_s=run,
                                     us_per_sample=run / 400 * 1e6, budget_us=40.0)
    wv = jax.jit(jax.vmap(win, in_axes=(0, None)))
    cs = jnp.linspace(40.0, 120.0, 10000)
    comp, run, _ = _time(wv, cs, lift, repeat=max(a.repeat, 2))
    res["mras_vmapped"] = dict(windows=10000, samples=400, compile_s=comp, run_s=run,
                               ns_per_sample=run / (10000 * 400) * 1e9)
    print(json.dumps(res["mras_single_window"]))
    print(json.dumps(res["mras_vmapped"]))
    with open(a.out + ".tmp", "w") as fh:
        json.dump(res, fh, indent=2)
    os.replace(a.out + ".tmp", a.out)


if __name__ == "__main__":
    main()
