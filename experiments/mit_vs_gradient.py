"""Online MIT rule against an offline gradient fit of C_f1, C_f2, on the same recordings.

Recordings: the level-two plant (C_f1 = 80, C_f2 = 85, bench point, 5 ms lag, open loop)
with supply ripple (AR(1), 0.5 psi), 10 us solenoid jitter and sensor noise of 0, 15 or
50 um. (Model mismatch: ``epvajax identify data/bench_1200rpm_80psi.csv.gz --method mit``
and ``--method gradient`` on the shipped level-one recording; no true level-two values
exist there, so the two are compared with each other: see docs/CONTROL.md.)

- MIT (:func:`epvajax.intake.identify_mit`), normalised gains 0.2 and 0.6: the estimate
  after 5, 10, 20 and 40 cycles;
- gradient (:func:`epvajax.intake.identify_gradient`, Levenberg-Marquardt on forward
  sensitivities of the same window models): fitted on the first 5 and 20 cycles.

Compute: the MIT's cost per cycle (two windows, and the two energy passes) and the
gradient fit's total.

Tracking (``--tracking``): each feeds the same feedforward and PI on the same plant (level
two, C_f1 = 80, C_f2 = 85, the ripple and jitter above, 15 um noise), reference 9 -> 6 ->
10 -> 7 -> 9 mm, 20 closed-loop cycles a step, the switch after the same 20 open-loop
cycles: the MIT rule identifies online in those cycles (from 60 / 60) and keeps adapting
at the low closed-loop gain; the gradient fit is made on a 20-cycle open-loop recording of
the same plant (another noise realisation) and its values are held fixed. Per step: cycles
to within 0.5 mm, maximum steady error, 3 sigma.

``--tracking-level-one``: the same on the level-one plant at 1200 rpm (model mismatch), with
the bench-calibrated variation (docs/CONTROL.md), the estimator's model from the model
reduction, the gradient fit on a 20-cycle open-loop recording at the 9 mm lag. With ``--gains
FILE`` (an intake gains file of ``epvajax tune intake``) also the tuned MIT rule: the MIT rule
with the file's tuned adaptation gains (gamma1/gamma2, open and closed loop), the rest as the
hand MIT run: tuned adaptation against hand gains against the offline fit, same plant, seed.

Run: .venv/bin/python experiments/mit_vs_gradient.py [--tracking] [--tracking-level-one
[--gains FILE]]
(a few min each part).
Writes experiments/out/mit_vs_gradient.json and .png (accuracy), mit_vs_gradient_tracking.json
and .png (tracking), mit_vs_gradient_tracking_level_one.json.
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
from matplotlib.figure import Figure

import epvajax as ej
from epvajax.intake import (
    Command,
    CurrentShape,
    CycleData,
    IntakeSettings,
    LevelOnePlant,
    LevelTwoPlant,
    Variation,
    bench_air_fraction,
    calibrate_variation,
    identify_gradient,
    identify_mit,
    intake_run,
    level_one_model,
    level_one_settings,
)
from epvajax.level_two import level_two_params
from epvajax.tune import read_gains

OUT = os.path.join(os.path.dirname(__file__), "out")
K = 40


def _variation(noise):
    return Variation(supply_sigma=jnp.float64(0.5 * 6894.76), dt1_sigma=jnp.float64(10e-6),
                     dt2_sigma=jnp.float64(10e-6), noise=jnp.float64(noise),
                     current_noise=jnp.float64(0.005))


def recording(p2, p, fr, noise, seed):
    var = _variation(noise)
    plant = LevelTwoPlant(p2=p2, a_p=p.a_p, air_fraction=jnp.float64(fr), variation=var,
                          shape=CurrentShape(), n_samples=2500, dt=40e-6)
    cmd = Command(t_on1=jnp.float64(0.0), lag=jnp.float64(5e-3), t_off1=jnp.float64(25e-3))
    k0, k1 = jax.random.split(jax.random.PRNGKey(seed))

    def body(s, k):
        s, m = plant.step(s, cmd, k)
        return s, (m.lift, m.i1, m.i2)

    _, (lift, i1, i2) = jax.lax.scan(body, plant.init(k0), jax.random.split(k1, K))
    f = lambda x: jnp.full(K, x)  # noqa: E731
    return CycleData(t=jnp.arange(2500) * 40e-6, lift=lift, i1=i1, i2=i2, t_on1=f(0.0),
                     lag=f(5e-3), t_off1=f(25e-3), has_current=True)


def tracking(n_open=20, per_step=20, noise=15e-6, seed=3):
    """Tracking with the MIT rule and with the gradient fit feeding the same loop."""
    t00 = time.time()
    p = ej.replace_params(ej.default_params("bench"), c_f1=80.0, c_f2=85.0)
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    fr = bench_air_fraction(p)
    p2 = level_two_params(p, d, air_fraction=fr)
    est = eqx.tree_at(lambda q: (q.c_f1, q.c_f2), p2, (jnp.float64(60.0), jnp.float64(60.0)))
    refs = [9.0, 6.0, 10.0, 7.0, 9.0]
    cd = eqx.filter_jit(recording)(p2, p, fr, noise, seed + 100)
    t0 = time.perf_counter()
    g1, g2, *_ = jax.block_until_ready(identify_gradient(est, IntakeSettings(), cd, n_open))
    fit_s = time.perf_counter() - t0
    # the switch after n_open cycles for both (conv_rate 1: the estimates count as settled)
    runs = {
        "mit": IntakeSettings(min_open_cycles=n_open, conv_rate=1.0),
        "gradient": IntakeSettings(min_open_cycles=n_open, conv_rate=1.0,
                                   c1_init=float(g1), c2_init=float(g2), gamma1_open=0.0,
                                   gamma2_open=0.0, gamma1_closed=0.0, gamma2_closed=0.0),
    }
    out = dict(truth=dict(c_f1=80.0, c_f2=85.0), noise_um=noise * 1e6, n_open=n_open,
               per_step=per_step, gradient_fit=dict(c_f1=float(g1), c_f2=float(g2),
                                                    fit_s_with_compile=fit_s),
               methods={})
    traces = {}
    for name, s in runs.items():
        res, rec = intake_run(p, references_mm=refs, cycles_per_step=per_step, settings=s,
                              variation=_variation(noise), seed=seed, model=est,
                              air_fraction=fr)
        out["methods"][name] = _tracking_summary(res, rec)
        traces[name] = rec
        print(name, json.dumps(out["methods"][name]))
    out["wall_s"] = time.time() - t00
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "mit_vs_gradient_tracking.json")
    ej.atomic_write_text(path, json.dumps(out, indent=2))
    ej.save_figure(_plot_tracking(traces), os.path.join(OUT, "mit_vs_gradient_tracking.png"))
    return out


#: The MIT rule's adaptation gains a gains file's tuned values put in (``--gains``).
MIT_GAINS = ("gamma1_open", "gamma2_open", "gamma1_closed", "gamma2_closed")


def tuned_mit_gains(path):
    """The tuned MIT gains (``MIT_GAINS``) of an intake gains file of ``epvajax tune``."""
    valve, values, meta = read_gains(path)
    if valve != "intake":
        raise ej.EpvaError(f"{path}: gains for the {valve} valve, not the intake")
    return {k: values[k] for k in MIT_GAINS if k in values}, meta


def tracking_level_one(n_open=20, per_step=20, seed=1, gains=None):
    """The same comparison on the level-one plant (model mismatch), 1200 rpm, with the
    bench-calibrated variation; the estimator's model from the model reduction. With
    `gains` (a gains file of ``epvajax tune intake``) also ``mit_tuned``: the MIT rule with
    the tuned adaptation gains, everything else as ``mit``."""
    t00 = time.time()
    p = ej.default_params("bench")
    var, vinfo = calibrate_variation(p, 1200.0)
    lag = vinfo["lag"]
    model, minfo = level_one_model(p, 1200.0, 80.0, 90.0, 0.25, lag * 1e3)
    d = ej.OperatingPoint(80, 100, 0.25, lag * 1e3, oil_psi=90).drive()
    plant = LevelOnePlant(params=p, drive=d, variation=var, n_samples=2500, dt=40e-6)
    cmd = Command(t_on1=jnp.float64(0.0), lag=jnp.float64(lag), t_off1=d.on_time)
    k0, k1 = jax.random.split(jax.random.PRNGKey(seed + 100))

    @eqx.filter_jit
    def rec_fn(plant):
        def body(s_, k):
            s_, m = plant.step(s_, cmd, k)
            return s_, (m.lift, m.i1, m.i2)

        return jax.lax.scan(body, plant.init(k0), jax.random.split(k1, n_open))[1]

    lift, i1, i2 = rec_fn(plant)
    f = lambda x: jnp.full(n_open, x)  # noqa: E731
    cd = CycleData(t=jnp.arange(2500) * 40e-6, lift=lift, i1=i1, i2=i2, t_on1=f(0.0),
                   lag=f(lag), t_off1=f(float(d.on_time)), has_current=True)
    base = level_one_settings(minfo, lag_init=lag)
    g1, g2, *_ = jax.block_until_ready(identify_gradient(model, base, cd, n_open))
    runs = {
        "mit": level_one_settings(minfo, lag_init=lag, min_open_cycles=n_open, conv_rate=1.0),
        "gradient": level_one_settings(minfo, lag_init=lag, min_open_cycles=n_open,
                                       conv_rate=1.0, c1_init=float(g1), c2_init=float(g2),
                                       gamma1_open=0.0, gamma2_open=0.0, gamma1_closed=0.0,
                                       gamma2_closed=0.0),
    }
    if gains is not None:
        g, meta = tuned_mit_gains(gains)
        runs["mit_tuned"] = level_one_settings(minfo, lag_init=lag, min_open_cycles=n_open,
                                               conv_rate=1.0, **g)
    out = dict(plant="level_one", rpm=1200.0, n_open=n_open, per_step=per_step,
               model_reduction=dict(c_f1=minfo["c_f1"], c_f2=minfo["c_f2"]),
               gradient_fit=dict(c_f1=float(g1), c_f2=float(g2)), methods={})
    for name, st in runs.items():
        res, rec = intake_run(p, references_mm=[9.0, 6.0, 10.0, 7.0, 9.0],
                              cycles_per_step=per_step, settings=st, variation=var, seed=seed,
                              model=model, plant="level_one", lag_ms=lag * 1e3)
        out["methods"][name] = _tracking_summary(res, rec)
        print(name, json.dumps(out["methods"][name]), flush=True)
    if gains is not None:
        out.update(gains_file=gains, tuned_mit_gains=g, tuned_for_plant=meta["plant"])
    out["wall_s"] = time.time() - t00
    path = os.path.join(OUT, "mit_vs_gradient_tracking_level_one.json")
    ej.atomic_write_text(path, json.dumps(out, indent=2))
    return out


def _f(x):
    """A length in m as mm, rounded to 0.1 um."""
    return round(float(x) * 1e3, 4)


def _tracking_summary(res, rec):
    """The per-method row of a tracking comparison: estimates, RMS error, per-step figures."""
    sm = res["summary"]
    cl = rec["closed"].astype(bool)
    err = (rec["reference"] - rec["peak"])[cl]
    return dict(
        switch_cycle=res["switch_cycle"], c_f1_at_switch=sm["c_f1"],
        c_f2_at_switch=sm["c_f2"], c_f1_final=sm["c_f1_final"], c_f2_final=sm["c_f2_final"],
        rms_error_mm=float(np.sqrt(np.mean(err**2)) * 1e3),
        steps=[dict(reference_mm=x["reference_mm"], cycles_to_0p5mm=x["cycles_to_0p5mm"],
                    first_error_mm=_f(rec["reference"][x["first_cycle"] - 1]
                                      - rec["peak"][x["first_cycle"] - 1]),
                    max_abs_steady_error_mm=x["max_abs_steady_error_mm"],
                    peak_three_sigma_mm=x["peak_three_sigma_mm"]) for x in sm["steps"]],
    )


def _plot_tracking(traces):
    """Peak lift, tracking error and estimates per cycle of both methods; returns the Figure."""
    fig = Figure(figsize=(9, 8))
    ax = fig.subplots(3, 1, sharex=True)
    for name, ls in (("mit", "-"), ("gradient", "--")):
        r = traces[name]
        k = np.arange(1, r["peak"].size + 1)
        cl = r["closed"].astype(bool)
        ax[0].plot(k, r["peak"] * 1e3, ls, label=f"peak lift, {name}")
        ax[1].plot(k[cl], (r["reference"] - r["peak"])[cl] * 1e3, ls, label=name)
        ax[2].plot(k, r["c_f1"], ls, label=f"C_f1, {name}")
        ax[2].plot(k, r["c_f2"], ls, label=f"C_f2, {name}")
    r = traces["mit"]
    cl = r["closed"].astype(bool)
    ax[0].plot(np.arange(1, cl.size + 1)[cl], r["reference"][cl] * 1e3, "k:", label="reference")
    ax[0].set_ylabel("mm")
    ax[1].axhline(0.5, color="0.6", lw=0.5)
    ax[1].axhline(-0.5, color="0.6", lw=0.5)
    ax[1].set_ylabel("error, mm")
    ax[2].axhline(80, color="0.6", lw=0.5)
    ax[2].axhline(85, color="0.6", lw=0.5)
    ax[2].set_ylabel("N s/m")
    ax[2].set_xlabel("cycle")
    for a in ax:
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracking", action="store_true", help="only the tracking comparison")
    ap.add_argument("--tracking-level-one", action="store_true",
                    help="only the tracking comparison on the level-one plant")
    ap.add_argument("--gains", default=None,
                    help="an intake gains file (epvajax tune): adds the tuned MIT rule to "
                         "--tracking-level-one")
    a = ap.parse_args()
    if a.tracking or a.tracking_level_one:
        if a.tracking:
            tracking()
        if a.tracking_level_one:
            tracking_level_one(gains=a.gains)
        return
    t00 = time.time()
    p = ej.replace_params(ej.default_params("bench"), c_f1=80.0, c_f2=85.0)
    d = ej.OperatingPoint(80, 100, 0.25, 5.0, oil_psi=90).drive()
    fr = bench_air_fraction(p)
    p2 = level_two_params(p, d, air_fraction=fr)
    rec_fn = eqx.filter_jit(recording)
    rows = []
    for noise in (0.0, 15e-6, 50e-6):
        cd = rec_fn(p2, p, fr, noise, 7)
        for gain in (0.2, 0.6):
            s = IntakeSettings(gamma1_open=gain, gamma2_open=gain)
            identify_mit(p2, s, cd)  # compile
            t0 = time.perf_counter()
            r = jax.block_until_ready(identify_mit(p2, s, cd))
            dt = time.perf_counter() - t0
            for k in (5, 10, 20, 40):
                rows.append(dict(method="mit", noise_um=noise * 1e6, gain=gain, cycles=k,
                                 c_f1=float(r["c_f1"][k - 1]), c_f2=float(r["c_f2"][k - 1]),
                                 err_c_f1=abs(float(r["c_f1"][k - 1]) - 80.0),
                                 err_c_f2=abs(float(r["c_f2"][k - 1]) - 85.0),
                                 run_s_per_cycle=dt / K))
        for k in (5, 20):
            s = IntakeSettings()
            t0 = time.perf_counter()
            c1, c2, s1, s2, rms, steps = jax.block_until_ready(identify_gradient(p2, s, cd, k))
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(identify_gradient(p2, s, cd, k))
            run = time.perf_counter() - t0
            rows.append(dict(method="gradient", noise_um=noise * 1e6, gain=None, cycles=k,
                             c_f1=float(c1), c_f2=float(c2), stderr_c_f1=float(s1),
                             stderr_c_f2=float(s2), err_c_f1=abs(float(c1) - 80.0),
                             err_c_f2=abs(float(c2) - 85.0), steps=int(steps),
                             run_s_total=run, compile_s=first - run))
        print(json.dumps(rows[-1]))
    out = dict(rows=rows, wall_s=time.time() - t00)
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "mit_vs_gradient.json")
    ej.atomic_write_text(path, json.dumps(out, indent=2))
    ej.save_figure(_plot(rows), os.path.join(OUT, "mit_vs_gradient.png"))
    for r in rows:
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})


def _plot(rows):
    """Estimate errors against the cycles of data, MIT and gradient; returns the Figure."""
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots(1, 2)
    for j, key in enumerate(("err_c_f1", "err_c_f2")):
        for noise, mk in ((0.0, "o"), (15.0, "s"), (50.0, "^")):
            for gain, ls in ((0.2, ":"), (0.6, "-")):
                rr = [r for r in rows if r["method"] == "mit" and r["noise_um"] == noise
                      and r["gain"] == gain]
                ax[j].plot([r["cycles"] for r in rr], [max(r[key], 1e-4) for r in rr], ls,
                           marker=mk, label=f"MIT g={gain}, {noise:g} um")
            rr = [r for r in rows if r["method"] == "gradient" and r["noise_um"] == noise]
            ax[j].plot([r["cycles"] for r in rr], [max(r[key], 1e-4) for r in rr], "k--",
                       marker=mk, label=f"gradient, {noise:g} um")
        ax[j].set_yscale("log")
        ax[j].set_xlabel("cycles of data")
        ax[j].set_ylabel(f"|{key[4:]} - truth|, N s/m")
        ax[j].grid(alpha=0.3)
    ax[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
