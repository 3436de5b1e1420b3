"""The bench's real-time exhaust scheme against the predictive feedforward (Secs. 4.5, 5.4).

The thesis ran no prediction on the bench: an offline lag table, computed in simulation
with the predictive strategy at the chamber's nominal pressure, gave the feedforward lag
for each set point, and a low-gain PI trimmed it (L1513, L1829). Here both schemes run on
the same level-two plant, seeds and PI gains, 600 rpm, 120 psi:

- chamber (Sec. 5.4): 8 -> 6 -> 10 -> 8 mm, 25 / 50 / 50 / 25 cycles, the chamber's
  pressure up to 14.5 psi lower cycle to cycle, and once with no variation;
- blowdown (Sec. 4.4): 11 -> 6 -> 8 -> 11 mm, 20 cycles each;
- each case again with the closing timing set by a predetermined delta_2 per lift (L987):
  solenoid 1 off delta_2(reference) before the wanted closing time (``CLOSING_MS``).

The thesis's chamber result (L1831): 6 mm in 2 cycles, 10 and 8 mm in 1, every error
under 0.7 mm, steady under 1 mm. Also the open-loop lift against the back pressure at a
fixed lag, the sensitivity a table cannot follow within a cycle.

``--plant level_one``: the same comparison on the level-one exhaust plant (the chapter-2
actuator with the back pressure; the controller's model identified from its open-loop lift
response, once per back-pressure case and shared by both schemes); the table is then
computed by the predictive controller on that plant. A level-one cycle costs about 1 s:
``--steps`` and ``--runs`` shorten it, and the closing time defaults to 2.8 ms before that
plant's own nominal 8 mm closing (``--closing-ms``).

Run: .venv/bin/python experiments/ch5_exhaust_realtime.py [--out DIR]  (about 8 minutes)
     .venv/bin/python experiments/ch5_exhaust_realtime.py --plant level_one --out DIR
Writes DIR/ch5_exhaust_realtime.json (level one: ch5_exhaust_realtime_level_one.json, written
after every run).
"""

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from epvajax import atomic_write_text, default_params
from epvajax.exhaust import (
    control_exhaust,
    default_settings,
    make_config,
    nominal_chamber_mass,
    realtime_table,
    replace_settings,
    run,
    run_single_cycles,
    summarize,
    with_closing,
    with_settings,
)
from epvajax.units import MM, MS, PSI

CASES = {
    "chamber": dict(back_pressure="chamber", reference_mm=[8, 6, 10, 8],
                    cycles_per_step=[25, 50, 50, 25]),
    "blowdown": dict(back_pressure="blowdown", reference_mm=[11, 6, 8, 11], cycles_per_step=20),
}
#: The wanted closing time of the closing-timing runs, ms from the solenoid-1 command: 2.8
#: ms before the nominal 8 mm cycle closes (58.8 ms, solenoid 1 off at the 25 % duty, 50
#: ms), so that every set point's delta_2 fits.
CLOSING_MS = 56.0
THESIS_CHAMBER = dict(cycles_to_track={6: 2, 10: 1, 8: 1}, transient_error_below_mm=0.7,
                      steady_state_below_mm=1.0, line="L1831")


def _row(result):
    s = result["summary"]
    return dict(
        steps=[dict(reference_mm=p["reference_mm"], first_cycle_error_mm=p["first_cycle_error_mm"],
                    cycles_to_0_5_mm=p["cycles_to_0_5_mm"],
                    steady_state_max_abs_error_mm=p["steady_state_max_abs_error_mm"])
               for p in s["steps"]],
        steady_state_max_abs_error_mm=s["steady_state_max_abs_error_mm"],
        max_abs_error_mm=s["max_abs_error_mm"],
        closing_ms_range=[p["closing_ms_range"] for p in s["steps"]],
    )


def _sensitivity(kind, lag_s=4.32e-3, plant="level_two"):
    """Open-loop peak lift (mm) against the back pressure at a fixed lag."""
    p, s = default_params("exhaust"), default_settings()
    cfg = make_config(p, s, rpm=600, supply_psi=120, kind=kind, closed=False, plant=plant,
                      fit=plant == "level_two")
    if kind == "chamber":
        back = np.array([0.0, 7.25, 14.5])  # the drop below the recovered pressure
    else:
        back = 55.0 + np.array([-14.5, 0.0, 14.5])  # EVO pressure
    peaks, _ = run_single_cycles(cfg, jnp.zeros(3), jnp.full(3, lag_s),
                                 nominal_chamber_mass(cfg), jnp.asarray(back * PSI))
    peaks = np.asarray(peaks) / MM
    return dict(lag_ms=lag_s * 1e3, back_psi=back.tolist(), peak_mm=peaks.tolist(),
                mm_per_psi=float((peaks[-1] - peaks[0]) / (back[-1] - back[0])))


def _refs(case, steps=None):
    """The per-cycle references (m) and the cycles per step of ``case`` (``steps``: a
    shorter schedule, one count per reference)."""
    c = CASES[case]
    per = c["cycles_per_step"]
    per = [per] * len(c["reference_mm"]) if isinstance(per, int) else list(per)
    if steps is not None:
        per = [int(v) for v in steps]
    return np.repeat(np.asarray(c["reference_mm"], float) * MM, per), per


#: The level-one runs, in the order they are made (``--runs``).
LEVEL_ONE_RUNS = ("table", "predictive", "table/closing", "predictive/closing",
                  "no_variation/table", "no_variation/predictive")


def _level_one_cfgs(case, cached=None, noise_mm=0.1):
    """The level-one configuration of ``case`` (the controller's model identified once) and
    its table variant, with the table itself (lift mm, lag ms, delta_2 ms); ``cached``: a
    table of an earlier run of this script (the same deterministic computation) to reuse."""
    s = replace_settings(default_settings(), noise=noise_mm * MM)
    cfg = make_config(default_params("exhaust"), s, rpm=600, supply_psi=120,
                      kind=CASES[case]["back_pressure"], plant="level_one")
    if cached is None:
        lifts, lags, delta2 = realtime_table(cfg)
        cached = dict(lift_mm=(lifts / MM).tolist(), lag_ms=(lags / MS).tolist(),
                      delta2_ms=(delta2 / MS).tolist())
    arr = {k: jnp.asarray(cached[v]) * u for k, v, u in (
        ("table_lift", "lift_mm", MM), ("table_lag", "lag_ms", MS),
        ("table_delta2", "delta2_ms", MS))}
    # with_table(cfg) with the table given (it would recompute it: ~10 min here)
    cfg_t = dataclasses.replace(cfg, closed=True, feedforward="table", **arr)
    return cfg, cfg_t, cached


def _closing_default(table, on_time_ms):
    """2.8 ms before the nominal 8 mm cycle closes (the level-two runs' rule), ms."""
    d2 = float(np.interp(8.0, table["lift_mm"], table["delta2_ms"]))
    return round(on_time_ms + d2 - 2.8, 2)


def _variant(name, cfg, cfg_t, closing):
    """The configuration of run ``name`` (LEVEL_ONE_RUNS): both closing runs on the same
    delta_2 table, the chamber's drop switched off for ``no_variation``."""
    table = "table" in name
    base = cfg_t if table else cfg
    if name.endswith("closing"):
        return with_closing(cfg_t if table else dataclasses.replace(
            cfg_t, feedforward="predictive"), closing)
    if name.startswith("no_variation"):
        return with_settings(base, replace_settings(base.settings, chamber_var=0.0))
    return base


def _write_merged(path, out):
    """Write ``out`` over the file as it is now (another run may have added runs)."""
    now = json.load(open(path)) if os.path.exists(path) else {}
    for k in ("runs", "tables"):
        out[k] = {**now.get(k, {}), **out[k]}
    atomic_write_text(path, json.dumps({**now, **out}, indent=1))


def level_one(a):
    """Both schemes on the level-one plant; the JSON is rewritten after every run."""
    path = os.path.join(a.out, "ch5_exhaust_realtime_level_one.json")
    out = json.load(open(path)) if os.path.exists(path) else {}
    out.update(thesis_chamber=THESIS_CHAMBER, plant="level_one")
    out.setdefault("runs", {})
    out.setdefault("tables", {})
    for case in a.cases:
        t0 = time.time()
        cached = out["tables"].get(case)
        cfg, cfg_t, table = _level_one_cfgs(case, cached)
        closing = a.closing_ms or _closing_default(table, float(cfg.on_time) / MS)
        if cached is None:
            out["tables"][case] = dict(table, wall_s=time.time() - t0)
        out["tables"][case]["closing_ms"] = closing
        _write_merged(path, out)
        refs, per = _refs(case, a.steps)
        for name in a.runs:
            if name.startswith("no_variation") and case != "chamber":
                continue
            t0 = time.time()
            c = _variant(name, cfg, cfg_t, closing)
            r = summarize(run(c, refs, jax.random.PRNGKey(a.seed)), per)
            key = f"{case}/{name}" + (f"_{closing:g}ms" if name.endswith("closing") else "")
            key += "" if a.steps is None else "/steps_" + "_".join(str(v) for v in per)
            out["runs"][key] = dict(_row(r), steps_cycles=per, wall_s=time.time() - t0,
                                    summary=r["summary"], kalman=r["kalman"],
                                    cycles=r["cycles"])
            print(key, json.dumps(_row(r)), f"{time.time() - t0:.0f} s", flush=True)
            _write_merged(path, out)
    if a.sensitivity:
        out["sensitivity"] = {k: _sensitivity(k, a.sensitivity * MS, "level_one")
                              for k in CASES}
        print(json.dumps(out["sensitivity"]), flush=True)
        _write_merged(path, out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant", default="level_two", choices=("level_two", "level_one"))
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES),
                    help="level one: the back-pressure cases to run")
    ap.add_argument("--runs", nargs="*", default=list(LEVEL_ONE_RUNS), choices=LEVEL_ONE_RUNS,
                    help="level one: the runs to make")
    ap.add_argument("--steps", default=None,
                    help="level one: cycles per reference, comma list (default the case's)")
    ap.add_argument("--closing-ms", type=float, default=None,
                    help="level one: wanted closing time, ms (default from the table)")
    ap.add_argument("--sensitivity", type=float, default=0.0, metavar="LAG_MS",
                    help="level one: also the open-loop lift against back pressure at LAG_MS")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if a.plant == "level_one":
        a.steps = None if a.steps is None else a.steps.split(",")
        return level_one(a)
    out = dict(thesis_chamber=THESIS_CHAMBER, runs={}, sensitivity={})
    quiet = replace_settings(default_settings(), chamber_var=0.0)
    runs = [(c, ff, None, None) for c in CASES for ff in ("predictive", "table")]
    runs += [("chamber", ff, quiet, None) for ff in ("predictive", "table")]
    runs += [(c, ff, None, CLOSING_MS) for c in CASES for ff in ("predictive", "table")]
    for case, ff, settings, closing in runs:
        t0 = time.time()
        r, _ = control_exhaust(rpm=600, supply_psi=120, seed=a.seed, feedforward=ff,
                               settings=settings, closing_ms=closing, **CASES[case])
        key = (f"{case}{'' if settings is None else '_no_variation'}/{ff}"
               f"{'' if closing is None else f'/closing_{closing:g}ms'}")
        out["runs"][key] = dict(_row(r), wall_s=time.time() - t0)
        print(key, json.dumps(out["runs"][key]), flush=True)
    for kind in CASES:
        out["sensitivity"][kind] = _sensitivity(kind)
        print(kind, json.dumps(out["sensitivity"][kind]), flush=True)
    atomic_write_text(os.path.join(a.out, "ch5_exhaust_realtime.json"), json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
