"""Cost of the default fit (``epvajax fit`` on the shipped data), the LM driver's host side
as it is against as it was, in one run.

"before" runs the driver's per-iteration linear algebra as it used to: ``lm_propose`` and
``lm_update`` op by op (their unjitted functions), ``J^T J`` and ``J^T r`` of the stopping
rules in NumPy, and the recorded values by an op-by-op split of ``u``; "after" is the code
as it is. Both fit the same problem in one process, alternating, after one fit that
compiles the model's programs (so both time the iterations, not XLA compilation); per fit:
wall and CPU seconds, iterations, calls and time of the model's programs (residuals and
Jacobian; residuals alone) and the rest (the driver's host side), and the largest relative
difference of every fitted value and standard error between the two.

``--cli`` instead times ``epvajax fit --quiet --out ... --plot ...`` in fresh processes,
each variant with a JAX persistent compilation cache of its own in a temporary directory:
cold (the cache empty), then warm (as filled by the cold run), ``--repeats`` times.

Run: ``.venv/bin/python tests/helpers/fit_cost_ab.py [--repeats 2] [--cli]`` (here, not in
benchmarks/: the "before" variant patches private modules of epvajax.fitting).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

import epvajax as e
from epvajax import fitting
from epvajax.bench import read_bench_csv

DEFAULT_DATA = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


def use_before():
    """Patch the driver back to its former host side (module docstring)."""
    import epvajax.fitting._driver as drv
    import epvajax.fitting._fit as fit_mod
    import epvajax.fitting._stopping as stop

    drv.lm_propose = drv.lm_propose.__wrapped__
    drv.lm_update = drv.lm_update.__wrapped__

    def normal_equations(jac, r):
        jac, r = np.asarray(jac), np.asarray(r)
        return jac.T @ jac, jac.T @ r, float(r @ r)

    stop.normal_equations = normal_equations

    def phys_values(m, u, names):
        p = m.split(u)[0]
        return np.asarray([float(getattr(p, n)) for n in names])

    fit_mod.PHYS_VALUES = phys_values


def _counted():
    """Wrap the model's programs in ``fitting._fit`` with timers; returns the counters."""
    import epvajax.fitting._fit as fit_mod

    counts = {"full": [0, 0.0], "res": [0, 0.0]}

    def wrap(fn, key):
        def g(*a):
            t = time.perf_counter()
            out = jax.block_until_ready(fn(*a))
            counts[key][0] += 1
            counts[key][1] += time.perf_counter() - t
            return out
        return g

    fit_mod.evaluate_full = wrap(fit_mod.evaluate_full, "full")
    fit_mod._RES_JIT = wrap(fit_mod._RES_JIT, "res")
    return counts


def _values(res):
    est = dict(res.parameters, **res.nuisance)
    return {k: (v.value, v.stderr) for k, v in est.items()}


def in_process(repeats: int):
    recs = [read_bench_csv(os.path.join(e.shipped_data(), f))[0] for f in DEFAULT_DATA]
    counts = _counted()
    import epvajax.fitting._driver as drv
    import epvajax.fitting._fit as fit_mod
    import epvajax.fitting._stopping as stop

    after = (drv.lm_propose, drv.lm_update, stop.normal_equations, fit_mod.PHYS_VALUES)
    use_before()
    before = (drv.lm_propose, drv.lm_update, stop.normal_equations, fit_mod.PHYS_VALUES)

    def set_variant(v):
        drv.lm_propose, drv.lm_update, stop.normal_equations, fit_mod.PHYS_VALUES = v

    t0 = time.perf_counter()
    set_variant(after)
    fitting.fit(recs)  # compiles the model's programs (not timed)
    print(f"compile fit: {time.perf_counter() - t0:.1f} s wall", flush=True)
    rows, vals = [], {}
    for rep in range(repeats):
        for name, variant in (("before", before), ("after", after)):
            set_variant(variant)
            for c in counts.values():
                c[:] = [0, 0.0]
            c0, w0 = time.process_time(), time.perf_counter()
            res = fitting.fit(recs)
            res.predicted()  # as the report figure asks for
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            model_s = counts["full"][1] + counts["res"][1]
            rows.append(dict(variant=name, rep=rep, wall_s=wall, cpu_s=cpu,
                             iterations=res.iterations, full=list(counts["full"]),
                             res=list(counts["res"]), host_s=wall - model_s))
            vals[name] = _values(res)
            print(json.dumps(rows[-1]), flush=True)
    diff = max(max(abs(a[0] - b[0]) / max(abs(b[0]), 1e-300),
                   abs(a[1] - b[1]) / max(abs(b[1]), 1e-300))
               for a, b in zip(vals["after"].values(), vals["before"].values()))
    print(f"largest relative difference of a fitted value or standard error, after vs "
          f"before: {diff:.3g}")
    for name in ("before", "after"):
        sel = [r for r in rows if r["variant"] == name]
        print(f"{name}: median wall {np.median([r['wall_s'] for r in sel]):.1f} s, CPU "
              f"{np.median([r['cpu_s'] for r in sel]):.1f} s, host side "
              f"{np.median([r['host_s'] for r in sel]):.1f} s, model programs "
              f"{np.median([r['wall_s'] - r['host_s'] for r in sel]):.1f} s")


def _cli_once(variant, cache, out):
    env = dict(os.environ, XDG_CACHE_HOME=cache)
    cmd = [sys.executable, os.path.abspath(__file__), "--run-cli", variant, out]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=False, env=env)
    return time.perf_counter() - t0


def cli(repeats: int):
    tmp = tempfile.mkdtemp(prefix="epvajax-fit-cost-")
    try:
        for rep in range(repeats):
            for variant in ("before", "after"):
                cache = os.path.join(tmp, f"{variant}-{rep}")
                os.makedirs(cache)
                for kind in ("cold", "warm"):
                    out = os.path.join(tmp, f"{variant}-{rep}-{kind}")
                    wall = _cli_once(variant, cache, out)
                    with open(out + ".json") as f:
                        doc = json.load(f)
                    print(json.dumps(dict(variant=variant, rep=rep, cache=kind, wall_s=wall,
                                          iterations=doc["iterations"],
                                          values={k: v["value"] for k, v in
                                                  doc["parameters"].items()})), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_cli(variant, out):
    if variant == "before":
        use_before()
    from epvajax.cli import main

    main(["fit", "--quiet", "--out", out + ".json", "--plot", out + ".png"])


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--run-cli":
        run_cli(sys.argv[2], sys.argv[3])
        sys.exit(0)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cli", action="store_true")
    a = ap.parse_args()
    print(f"# {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}", flush=True)
    (cli if a.cli else in_process)(a.repeats)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
