"""Coverage of the fit's 95 % intervals over many synthetic recordings of the default problem.

Each recording is made as the shipped data are (``experiments/make_bench_data.py``: the
bench preset with the four default free parameters moved off by ``TRUE_FACTORS``, every
bench imperfection: 15 um sensor noise, 5 um quantisation, 40 um offset, 0.3 psi supply
ripple, 0.05 ms solenoid delay jitter on each solenoid), each with its own seed (so its
own noise, ripple and jitter draws), and fitted as ``epvajax fit`` fits (default free set,
nuisances offset + per-cycle shift and lag, start at the bench preset). Per fitted
quantity with a known truth (the four physical parameters and the sensor offset) it
tabulates how often the Gauss-Newton 95 % interval holds the truth, and the mean and
spread of the standardised errors ``z = (estimate - truth) / stderr`` (unit spread if the
standard errors are right); with ``--profile`` the profile-likelihood intervals
(:func:`epvajax.fitting.profile_intervals`) as well.

Sized to run on a shared 2-core machine: one operating point (``--rpm``, default the
24 ms cycle of 5000 rpm), ``--cycles`` cycles per recording (default 1). Every fit has the
same shapes, so the programs compile once. Results go to ``--out`` (JSON, rewritten
atomically after every fit, so an interrupted run leaves what it had).

Run: ``.venv/bin/python -m experiments.fitting_checks.coverage [--fits 100] [--cycles 1]
[--rpm 5000] [--first-seed 1000] [--profile] [--out out/coverage.json]``; several runs over
disjoint seed ranges in parallel, then ``--merge a.json b.json ...`` tabulates them together.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

import epvajax
from epvajax import atomic_write_text, fitting
from epvajax.bench import synthesize
from experiments.make_bench_data import BENCH_POINTS, IMPERFECTIONS, true_params

TRUE = true_params("bench")
POINTS = {1200: BENCH_POINTS["bench_1200rpm_80psi.csv.gz"],
          5000: BENCH_POINTS["bench_5000rpm_80psi.csv.gz"]}


def binomial_range(n: int, p: float = 0.95, mass: float = 0.95) -> tuple[int, int]:
    """The central range of covered counts out of ``n`` holding ``mass`` of the binomial
    (n, p) distribution (each tail at most (1 - mass) / 2)."""
    k = np.arange(n + 1)
    pmf = np.array([math.comb(n, int(i)) * p**i * (1 - p) ** (n - i) for i in k])
    cdf = np.cumsum(pmf)
    tail = (1 - mass) / 2
    lo = int(k[np.searchsorted(cdf, tail, side="right")])
    hi = int(k[np.searchsorted(cdf, 1 - tail, side="left")])
    return lo, hi


def one_fit(seed: int, op, cycles: int, settings, profile: bool) -> dict:
    """Synthesize recording ``seed`` and fit it: per quantity value, stderr, both intervals."""
    rec, _ = synthesize(TRUE, op, cycles, seed=seed, **IMPERFECTIONS)
    t0 = time.perf_counter()
    res = fitting.fit([rec], epvajax.default_params("bench"), settings, labels=["r"])
    out = dict(seed=seed, converged=bool(res.converged), iterations=res.iterations,
               fit_s=time.perf_counter() - t0, quantities={})
    truth = {n: float(getattr(TRUE, n)) for n in res.parameters}
    truth["nuisance.r.offset"] = IMPERFECTIONS["offset"]
    est = dict(res.parameters, **res.nuisance)
    prof = {}
    if profile:
        t1 = time.perf_counter()
        prof = fitting.profile_intervals(res)
        out["profile_s"] = time.perf_counter() - t1
    for n, true_value in truth.items():
        e = est[n]
        q = dict(truth=true_value, value=e.value, stderr=e.stderr, ci95=list(e.ci95))
        if n in prof:
            q["profile95"] = list(prof[n].interval)
        out["quantities"][n] = q
    return out


def table(fits: list[dict]) -> list[dict]:
    """Per quantity: fits, intervals holding the truth (Gauss-Newton; profile where run),
    mean and spread of z."""
    rows = []
    for n in fits[0]["quantities"]:
        qs = [f["quantities"][n] for f in fits]
        z = np.array([(q["value"] - q["truth"]) / q["stderr"] for q in qs])
        gn = sum(q["ci95"][0] <= q["truth"] <= q["ci95"][1] for q in qs)
        row = dict(quantity=n, fits=len(qs), covered=int(gn), coverage=gn / len(qs),
                   z_mean=float(np.mean(z)), z_sd=float(np.std(z, ddof=1)),
                   z_max_abs=float(np.max(np.abs(z))))
        if all("profile95" in q for q in qs):
            pr = sum(q["profile95"][0] <= q["truth"] <= q["profile95"][1] for q in qs)
            row.update(profile_covered=int(pr), profile_coverage=pr / len(qs))
        rows.append(row)
    return rows


def print_table(rows, n_fits):
    lo, hi = binomial_range(n_fits)
    print(f"{n_fits} fits; at a true coverage of 95 % the count lies in {lo}..{hi} with "
          "probability 0.95")
    print(f"{'quantity':20s} {'covered':>8s} {'profile':>8s} {'z mean':>8s} {'z sd':>6s}"
          f" {'max|z|':>7s}")
    for r in rows:
        pr = f"{r['profile_covered']}/{r['fits']}" if "profile_covered" in r else "-"
        print(f"{r['quantity']:20s} {r['covered']:>4d}/{r['fits']:<3d} {pr:>8s} "
              f"{r['z_mean']:+8.3f} {r['z_sd']:6.3f} {r['z_max_abs']:7.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--cycles", type=int, default=1)
    ap.add_argument("--rpm", type=int, default=5000, choices=sorted(POINTS))
    ap.add_argument("--profile", action="store_true", help="profile intervals too")
    ap.add_argument("--out", default="out/coverage.json")
    ap.add_argument("--merge", nargs="+", metavar="JSON",
                    help="no fits: tabulate the fits of these result files (runs in parallel "
                    "over seed ranges, --first-seed), each seed once")
    args = ap.parse_args(argv)
    if args.merge:
        fits = {}
        for path in args.merge:
            with open(path) as f:
                fits.update({d["seed"]: d for d in json.load(f)["fits"]})
        rows = table(list(fits.values()))
        print_table(rows, len(fits))
        bad = [s for s, d in fits.items() if not d["converged"]]
        print(f"seeds {min(fits)}..{max(fits)}; not converged: {bad or 'none'}; iterations "
              f"median {np.median([d['iterations'] for d in fits.values()]):.0f}")
        return
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    settings = fitting.FitSettings(max_cycles=args.cycles)
    fits, t0 = [], time.perf_counter()
    for k in range(args.fits):
        fits.append(one_fit(args.first_seed + k, POINTS[args.rpm], args.cycles, settings,
                            args.profile))
        f = fits[-1]
        print(f"seed {f['seed']}: {'converged' if f['converged'] else 'NOT converged'}, "
              f"{f['iterations']} it, {f['fit_s']:.1f} s", flush=True)
        doc = dict(args=vars(args), fits=fits, table=table(fits),
                   wall_s=time.perf_counter() - t0)
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    print_table(table(fits), len(fits))
    print(f"{time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
