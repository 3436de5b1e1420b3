"""Sweep throughput: points per second against points and chunk size, vs SciPy, vs devices.

    .venv/bin/python benchmarks/sweep.py                   # full run (10,000 points included)
    .venv/bin/python benchmarks/sweep.py --max-points 1000 # shorter

What it measures (level-one model, chapter-2 preset, one solenoid period per point from
rest, default tolerances rtol = atol = 1e-6 on the scaled state):

1. ``epvajax.sweep`` at N = 1, 10, 100, 1000, 10000 points (automatic chunk size) and, at
   1000 points, at chunk sizes 16, 64, 256: solve time and points per second, with the
   compile time of each chunk shape reported apart (compiled once, reused).
2. The SciPy baseline in the same run, on the first points of the same list, one point at a
   time: ``solve_ivp`` (LSODA, BDF, Radau) on ``epvajax.export_ode(...)`` with its jitted
   right-hand side and Jacobian, restarted at every solenoid edge
   (``epvajax.solve_ivp_restarting``), same tolerances. The ratio is sweep points/s over
   SciPy points/s; peak lifts are compared to show the accuracy is matched.
3. Scaling with forced CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count``),
   each in a fresh subprocess: the same points sharded over 1, 2, 4 devices.
4. Paired: in one subprocess per device count, 1,000 sweep points (five blocks of 200)
   interleaved with 50 LSODA points (ten from each block), so that the varying load of a
   shared machine affects both sides alike; the ratio of their throughputs.

Points: a seeded random sample of valid operating points (supply 30-60 psi, 1200-5000 rpm,
duty 0.25-0.35, lag 2-6 ms), sorted by period and supply as a product grid would be, so
that each chunk holds points of similar stiffness. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(BENCH)
# Run as a script, only this folder is on sys.path: the repository root is added for the
# subprocess harness the tests share (tests/helpers/subprocess.py, which needs no pytest).
sys.path.insert(0, ROOT)

from tests.helpers.subprocess import device_env, run_json  # noqa: E402


def make_points(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        supply = float(np.round(rng.uniform(30, 60), 1))
        rpm = float(np.round(rng.uniform(1200, 5000), -1))
        duty = float(np.round(rng.uniform(0.25, 0.35), 3))
        lag = float(np.round(rng.uniform(2.0, 6.0), 2))
        period_ms = 120e3 / rpm
        if lag >= duty * period_ms or lag + duty * period_ms > period_ms:
            continue
        pts.append(dict(supply_psi=supply, period_ms=period_ms, duty=duty, lag_ms=lag))
    pts.sort(key=lambda p: (-p["period_ms"], p["supply_psi"], p["duty"], p["lag_ms"]))
    return pts


def grid_of(points, chunk_size=None):
    import epvajax

    return epvajax.Grid(points=tuple(points), chunk_size=chunk_size, source="benchmark")


def run_sweep(points, chunk_size=None, n_devices=1):
    import epvajax

    res = epvajax.sweep(None, grid_of(points, chunk_size), n_devices=n_devices, progress=False)
    ok = int((res.table["status"] == "ok").sum())
    return dict(
        points=len(points),
        chunk=res.chunk_size,
        devices=n_devices,
        compile_s=res.compile_s,
        solve_s=res.solve_s,
        points_per_s=res.points_per_s,
        ok=ok,
        peak_lift_mm=[float(x) for x in res.table["peak_lift_mm"]],
    )


def run_scipy(points, method):
    import epvajax

    params = epvajax.default_params()
    times, peaks, nfev = [], [], []
    # warm the jitted RHS and Jacobian once (shared by every point: same shapes)
    op0 = epvajax.OperatingPoint(**points[0])
    ode0 = epvajax.export_ode(params, op0)
    epvajax.solve_ivp_restarting(ode0, np.arange(5) * 40e-6, method=method)
    for p in points:
        op = epvajax.OperatingPoint(**p)
        ode = epvajax.export_ode(params, op)
        n = int(np.floor(op.period_ms * 1e-3 / 40e-6 + 1e-9))
        t_eval = np.arange(n) * 40e-6
        t0 = time.perf_counter()
        y, nf = epvajax.solve_ivp_restarting(ode, t_eval, method=method, rtol=1e-6, atol=1e-6)
        times.append(time.perf_counter() - t0)
        peaks.append(float(np.max(y[ode.lift_index])) * 1e3)
        nfev.append(nf)
    return dict(method=method, points=len(points), solve_s=float(np.sum(times)),
                points_per_s=len(points) / float(np.sum(times)), mean_nfev=float(np.mean(nfev)),
                peak_lift_mm=peaks)


# The children find this module (``sweep``) and the package on PYTHONPATH (device_env).
_DEVICE_CHILD = """
import json, sys
from sweep import make_points, run_sweep
n_dev, n, chunk = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
r = run_sweep(make_points(n), chunk, n_dev)
r.pop("peak_lift_mm")
print(json.dumps(r))
"""


_PAIRED_CHILD = """
import json, sys, time
import numpy as np
from sweep import make_points, run_sweep, run_scipy
n_dev, reps, per_rep, scipy_per_rep = (int(a) for a in sys.argv[1:5])
pts = make_points(reps * per_rep)
# compile outside the timing (same chunk shape as the timed runs)
run_sweep(pts[:per_rep], None, n_dev)
run_scipy(pts[:1], "LSODA")
sw_t = sw_n = sp_t = sp_n = 0.0
for r in range(reps):
    a = run_sweep(pts[r * per_rep:(r + 1) * per_rep], None, n_dev)
    sw_t += a["solve_s"]; sw_n += per_rep
    idx = np.linspace(r * per_rep, (r + 1) * per_rep - 1, scipy_per_rep).astype(int)
    b = run_scipy([pts[i] for i in idx], "LSODA")
    sp_t += b["solve_s"]; sp_n += scipy_per_rep
print(json.dumps(dict(devices=n_dev, sweep_points=sw_n, sweep_points_per_s=sw_n / sw_t,
                      scipy_points=sp_n, scipy_points_per_s=sp_n / sp_t,
                      ratio=(sw_n / sw_t) / (sp_n / sp_t), chunk=a["chunk"])))
"""


def run_paired(n_dev, reps, per_rep, scipy_per_rep):
    """Sweep and SciPy LSODA interleaved in one process, so machine load hits both alike."""
    args = [str(v) for v in (n_dev, reps, per_rep, scipy_per_rep)]
    return run_json(_PAIRED_CHILD, *args, env=device_env(n_dev, paths=[BENCH]), timeout=3600,
                    what=f"paired run on {n_dev} device(s)")


def run_devices(n_dev, n, chunk):
    """:func:`run_sweep` of ``n`` points in a fresh process with ``n_dev`` forced CPU devices."""
    return run_json(_DEVICE_CHILD, str(n_dev), str(n), str(chunk),
                    env=device_env(n_dev, paths=[BENCH]), timeout=1800,
                    what=f"sweep on {n_dev} device(s)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-points", type=int, default=10_000)
    ap.add_argument("--chunks", default="16,64,256", help="chunk sizes at 1000 points")
    ap.add_argument("--scipy-points", type=int, default=100, help="LSODA points")
    ap.add_argument("--scipy-slow-points", type=int, default=10,
                    help="points for BDF and Radau (several seconds each)")
    ap.add_argument("--devices", default="1,2,4")
    ap.add_argument("--device-points", type=int, default=256)
    ap.add_argument("--paired-devices", default="1,2",
                    help="interleaved sweep/LSODA runs at 1,000 points on these device counts")
    ap.add_argument("--paired-reps", type=int, default=5)
    ap.add_argument("--only-paired", action="store_true", help="run only the paired section")
    ap.add_argument("--json", default="", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    import epvajax  # noqa: F401  (x64 on)

    report = dict(machine=dict(cpus=os.cpu_count(), load_at_start=os.getloadavg()[0]))
    if not args.only_paired:
        sections_1_to_3(args, report)
    # 4. interleaved: the 50x criterion measured with load drift cancelled
    paired = []
    reps = args.paired_reps
    for n_dev in [int(d) for d in args.paired_devices.split(",") if d]:
        r = run_paired(n_dev, reps, 1000 // reps, 10)
        print(f"paired devices={n_dev}: sweep {r['sweep_points']:.0f} points at "
              f"{r['sweep_points_per_s']:.1f} points/s (chunk {r['chunk']}), LSODA "
              f"{r['scipy_points']:.0f} points at {r['scipy_points_per_s']:.2f} points/s, "
              f"ratio {r['ratio']:.1f}x", flush=True)
        paired.append(r)
    report["paired"] = paired
    report["machine"]["load_at_end"] = os.getloadavg()[0]
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(report, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
        print(f"wrote {args.json}")


def sections_1_to_3(args, report):
    all_points = make_points(max(args.max_points, 1000))

    # 1a. points per second against the number of points (automatic chunk size)
    curve = []
    for n in [1, 10, 100, 1000, 10_000]:
        if n > args.max_points:
            break
        r = run_sweep(all_points[:n])
        print(f"sweep N={n:6d} chunk={r['chunk']:4d}: compile {r['compile_s']:6.1f} s, "
              f"solve {r['solve_s']:7.2f} s, {r['points_per_s']:7.1f} points/s, "
              f"{r['ok']}/{n} ok", flush=True)
        curve.append(r)
    report["points_curve"] = [{k: v for k, v in r.items() if k != "peak_lift_mm"} for r in curve]

    # 1b. chunk size at 1000 points
    chunks = []
    for cs in [int(c) for c in args.chunks.split(",") if c]:
        r = run_sweep(all_points[:1000], cs)
        print(f"sweep N=1000 chunk={cs:4d}: compile {r['compile_s']:6.1f} s, "
              f"solve {r['solve_s']:7.2f} s, {r['points_per_s']:7.1f} points/s", flush=True)
        chunks.append(r)
    report["chunk_curve"] = [{k: v for k, v in r.items() if k != "peak_lift_mm"} for r in chunks]

    # 2. SciPy, point by point, on the first points of the same list
    ref1000 = next((r for r in curve if r["points"] == 1000), chunks[0] if chunks else None)
    scipy = []
    for method, n in (("LSODA", args.scipy_points), ("BDF", args.scipy_slow_points),
                      ("Radau", args.scipy_slow_points)):
        if n <= 0:
            continue
        s = run_scipy(all_points[:n], method)
        ours = np.array(ref1000["peak_lift_mm"][:n]) if ref1000 else None
        dev = (float(np.max(np.abs(np.array(s["peak_lift_mm"]) - ours) / ours))
               if ours is not None else None)
        s["max_rel_peak_lift_diff_vs_sweep"] = dev
        ratio = ref1000["points_per_s"] / s["points_per_s"] if ref1000 else None
        s["sweep_1000_over_scipy"] = ratio
        print(f"scipy {method:5s} N={n:4d}: solve {s['solve_s']:7.2f} s, "
              f"{s['points_per_s']:6.2f} points/s, mean nfev {s['mean_nfev']:.0f}; "
              f"sweep(1000)/scipy = {ratio:.1f}x; peak lift max rel diff {dev:.1e}", flush=True)
        s.pop("peak_lift_mm")
        scipy.append(s)
    report["scipy"] = scipy

    # 3. forced CPU devices
    devs = []
    for n_dev in [int(d) for d in args.devices.split(",") if d]:
        chunk = 32 * n_dev
        r = run_devices(n_dev, args.device_points, chunk)
        print(f"devices={n_dev}: N={args.device_points} chunk={r['chunk']} compile "
              f"{r['compile_s']:.1f} s, solve {r['solve_s']:.2f} s, "
              f"{r['points_per_s']:.1f} points/s", flush=True)
        devs.append(r)
    report["devices"] = devs


if __name__ == "__main__":
    main()
