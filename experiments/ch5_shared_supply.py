"""The shared supply of the 3-valve head in the 5000 rpm intake loop (Sec. 5.3.3, L1783, L1810).

The plant is the level-one head (two intake actuators in phase, the exhaust actuator 180
crank deg earlier, one plenum and regulator; ``epvajax.intake.HeadPlant``), 80 psi air, 90
psi oil, 24 ms, 25 % duty, bench preset. The variation is ``calibrate_variation``'s at 5000
rpm with its white ``plenum_sigma`` removed (the supply's own dynamics take its place): the
slow drift moves the regulator's set point, the solenoid jitter and the sensor noise stay.

1. ``--steps``: reference 9 -> 6 -> 10 -> 7 -> 9 mm, N cycles per step; the first closed-loop
   cycles after 10 -> 7 mm (thesis: 1.9 mm undershoot, then 0.5 mm, L1783), for the plenum
   volumes given (``--volumes-l``; 1000 L is the stiff plenum: the lines' own drop stays);
2. ``--groups G``: closed loop at 9 mm for ``--stats`` cycles after the switch, and the open
   loop with the same random numbers at the closed loop's mean lag; 3 sigma of the peak and
   of the lift integral and their reduction (thesis: 29 % and 19 %, L1810).

``--reg-tau-ms``, ``--band-psi``: a slower or softer regulator than the default (2 ms,
5 psi), the test of the thesis's "recovers slowly" (L1783); the result keys carry them.

Run: .venv/bin/python experiments/ch5_shared_supply.py --steps --volumes-l 0.5 1000
     .venv/bin/python experiments/ch5_shared_supply.py --groups 3 --volumes-l 0.5
     .venv/bin/python experiments/ch5_shared_supply.py --steps --per-step 10 --reg-tau-ms 100
Writes experiments/out/ch5_shared_supply.json (keys merged).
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
from epvajax.intake import calibrate_variation, intake_run, level_one_model, level_one_settings
from epvajax.level_one import Supply, recovery_time

OUT = os.path.join(os.path.dirname(__file__), "out")
RPM = 5000.0
THESIS = dict(undershoot_mm=(1.9, 0.5), reduction_pct=29.0, reduction_integral_pct=19.0)


def _stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(3 * np.std(x, ddof=1))


def setup(p, plenum_white=False):
    """The variation (white plenum term removed unless ``plenum_white``), the estimator's
    model and the settings at 5000 rpm (as experiments/ch5_intake.py)."""
    var, vinfo = calibrate_variation(p, RPM)
    if not plenum_white:
        var = eqx.tree_at(lambda v: v.plenum_sigma, var, jnp.float64(0.0))
    lag_ms = vinfo["lag"] * 1e3
    model, minfo = level_one_model(p, RPM, 80.0, 90.0, 0.25, lag_ms)
    settings = level_one_settings(minfo, lag_init=vinfo["lag"])
    return var, vinfo, model, minfo, settings


def make_supply(volume_l, reg_tau_ms=None, band_psi=None):
    """The head's Supply: plenum ``volume_l`` litres, the regulator's time constant (ms) and
    band (psi) where given, else the defaults."""
    kw = dict(volume=jnp.float64(volume_l * 1e-3))
    if reg_tau_ms is not None:
        kw["reg_tau"] = jnp.float64(reg_tau_ms * 1e-3)
    if band_psi is not None:
        kw["band"] = jnp.float64(band_psi * ej.units.PSI)
    return Supply(**kw)


def steps(p, volume_l, per_step, seed, ctx, plant="head", supply=None):
    """The reference steps on the head with a plenum of ``volume_l`` litres (or ``supply``):
    each step's first three closed-loop errors (reference minus peak, mm) and the mean
    port dip."""
    var, vinfo, model, _, settings = ctx
    sup = Supply(volume=jnp.float64(volume_l * 1e-3)) if supply is None else supply
    res, rec = intake_run(p, rpm=RPM, lag_ms=vinfo["lag"] * 1e3, plant=plant, variation=var,
                          model=model, settings=settings, seed=seed, supply=sup,
                          references_mm=[9, 6, 10, 7, 9], cycles_per_step=per_step)
    out = []
    for s in res["summary"].get("steps", []):
        a = s["first_cycle"] - 1
        err = (rec["reference"][a:a + 3] - rec["peak"][a:a + 3]) * 1e3
        out.append(dict(reference_mm=s["reference_mm"], first_errors_mm=[round(float(e), 3)
                                                                           for e in err],
                        cycles_to_0p5mm=s["cycles_to_0p5mm"],
                        max_abs_error_after_5_mm=s["max_abs_error_after_5_mm"],
                        supply_dev_psi=float(np.mean(rec["supply_dev"][a:a + per_step])
                                             / ej.units.PSI),
                        supply_dev_first_psi=[round(float(d) / ej.units.PSI, 3)
                                              for d in rec["supply_dev"][a:a + 3]]))
    return dict(volume_l=volume_l, plant=plant, switch_cycle=res["switch_cycle"], steps=out,
                reg_tau_ms=float(sup.reg_tau) * 1e3, band_psi=float(sup.band) / ej.units.PSI,
                recovery_time_ms=float(jax.jit(recovery_time)(sup, p)) * 1e3)


def group(p, volume_l, n_stats, seed, ctx, supply=None):
    """One data group: closed loop at 9 mm, then open loop at its mean lag, same draws."""
    var, vinfo, model, minfo, settings = ctx
    sup = Supply(volume=jnp.float64(volume_l * 1e-3)) if supply is None else supply
    common = dict(rpm=RPM, plant="head", variation=var, model=model, seed=seed, supply=sup)
    res, rc = intake_run(p, lag_ms=vinfo["lag"] * 1e3, references_mm=[9.0], settings=settings,
                         cycles_per_step=n_stats, **common)
    cl = rc["closed"].astype(bool)
    lag_ms = float(np.mean(rc["lag"][cl])) * 1e3
    s_open = level_one_settings(minfo, lag_init=lag_ms * 1e-3, min_open_cycles=10**6)
    _, ro = intake_run(p, lag_ms=lag_ms, references_mm=[9.0], settings=s_open,
                       cycles=int(cl.size), **common)
    g = dict(seed=seed, open_lag_ms=lag_ms, switch_cycle=res["switch_cycle"])
    for name, r in (("open", ro), ("closed", rc)):
        pk = r["peak"][cl]
        li = r["lift_integral"][cl] / np.nanmean(r["lift_integral"][cl])
        g[name] = dict(peak_mean_mm=_stats(pk)[0] * 1e3, peak_three_sigma_mm=_stats(pk)[1] * 1e3,
                       integral_three_sigma_pct=_stats(li)[1] * 100)
    g["reduction_pct"] = 100 * (1 - g["closed"]["peak_three_sigma_mm"]
                                / g["open"]["peak_three_sigma_mm"])
    g["reduction_integral_pct"] = 100 * (1 - g["closed"]["integral_three_sigma_pct"]
                                         / g["open"]["integral_three_sigma_pct"])
    return g


def summary(groups):
    """The thesis's measure: worst closed-loop group against worst open-loop group."""
    w = lambda side, k: max(g[side][k] for g in groups)  # noqa: E731
    return dict(
        reduction_of_worst_pct=100 * (1 - w("closed", "peak_three_sigma_mm")
                                      / w("open", "peak_three_sigma_mm")),
        reduction_of_worst_integral_pct=100 * (1 - w("closed", "integral_three_sigma_pct")
                                               / w("open", "integral_three_sigma_pct")),
        reduction_mean_pct=float(np.mean([g["reduction_pct"] for g in groups])),
        reduction_integral_mean_pct=float(np.mean([g["reduction_integral_pct"]
                                                   for g in groups])))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", action="store_true")
    ap.add_argument("--per-step", type=int, default=20)
    ap.add_argument("--groups", type=int, default=0)
    ap.add_argument("--stats", type=int, default=200)
    ap.add_argument("--volumes-l", type=float, nargs="+", default=[0.5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reg-tau-ms", type=float, default=None,
                    help="regulator time constant, ms (default Supply's, 2)")
    ap.add_argument("--band-psi", type=float, default=None,
                    help="regulator band, psi (default Supply's, 5)")
    ap.add_argument("--plenum-white", action="store_true",
                    help="keep the variation's white plenum term (default: removed)")
    a = ap.parse_args()
    p = ej.default_params("bench")
    ctx = setup(p, a.plenum_white)
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "ch5_shared_supply.json")
    results = json.load(open(path)) if os.path.exists(path) else {}
    tag = "_white" if a.plenum_white else ""
    tag += "" if a.reg_tau_ms is None else f"_tau{a.reg_tau_ms:g}ms"
    tag += "" if a.band_psi is None else f"_band{a.band_psi:g}psi"
    for v in a.volumes_l:
        t0 = time.time()
        sup = make_supply(v, a.reg_tau_ms, a.band_psi)
        if a.steps:
            r = steps(p, v, a.per_step, a.seed + 1, ctx, supply=sup)
            r["wall_s"] = time.time() - t0
            results[f"steps_{v:g}L{tag}"] = r
            print(json.dumps(r), flush=True)
        if a.groups:
            grp = []
            for k in range(a.groups):
                grp.append(group(p, v, a.stats, a.seed + 2 + 10 * k, ctx, supply=sup))
                print(json.dumps(grp[-1]), flush=True)
            r = dict(volume_l=v, groups=grp, **summary(grp), wall_s=time.time() - t0,
                     thesis=THESIS)
            results[f"groups_{v:g}L_{a.stats}{tag}"] = r
            print(json.dumps({k: r[k] for k in r if k != "groups"}), flush=True)
        # merge into the file as it is now (another run may have written it meanwhile)
        merged = json.load(open(path)) if os.path.exists(path) else {}
        merged.update(results)
        ej.atomic_write_text(path, json.dumps(merged, indent=2))


if __name__ == "__main__":
    main()
