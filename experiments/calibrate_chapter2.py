"""Calibrate the level-one defaults to the responses described in thesis Sec. 2.4.2.

The thesis gives no hardware numbers; its figures are missing from the text, but the text
describes the responses (peak lift and rising time at 30 psi; peak lift and the 4-6 ms
range of rise times at 40 psi). This script fits a handful of the least-known parameters
(piston radius, spring rate and preload, damping, inlet discharge coefficient, the
solenoid clamp that sets the release delay) to those descriptions by least squares
(SciPy, finite differences over the vmapped 18-point matrix), starting from the values in
the preset, and prints the result with the achieved responses. The values it printed are
the ones written into ``epvajax/_params.py`` (``chapter2`` preset) or, with ``--preset
bench``, the bench preset's fit to Tables 5.1-5.3: the spool-port area of the port-valve
cups (which sets Delta t_1 - Delta t_2 and so the lift's fall with the lag), the valve
spring preload and the release clamp (the 5000 rpm point), with the cup volume fixed at
its geometric 1 cm^3. It also prints the level-one delays (solenoid command to the inlet
port valve opening, Delta t_1, and solenoid 2 command to its closing, Delta t_2).

Run: ``.venv/bin/python experiments/calibrate_chapter2.py [--preset chapter2|bench]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares

import epvajax as e
from epvajax.level_one import CH2_REPORTED, simulate_matrix, thesis_matrix, trace_metrics

FREE = ("r_p", "delta_p", "k_p", "c_f", "r1", "sol_r_off", "v_dead_p", "mass")

CH2_TARGETS = CH2_REPORTED  # Sec. 2.4.2 (epvajax.level_one.CH2_REPORTED)

# Bench (Tables 5.1-5.3): 80 psi air, 90 psi oil, 100 ms, 25 % duty: 5 ms lag -> ~9 mm
# (Table 5.1 means 8.83-9.55 mm), 3.4 ms lag -> ~3.2 mm (Table 5.3 means 2.68-3.51 mm); at
# 5000 rpm (24 ms, 25 %), 5 ms lag -> ~9 mm without holding (Table 5.2 means 8.59-9.14 mm).
BENCH_TARGETS = {
    (80.0, 100.0, 0.25, 5.0, 90.0): (9.0, None),
    (80.0, 100.0, 0.25, 3.4, 90.0): (3.2, None),
    (80.0, 24.0, 0.25, 5.0, 90.0): (8.9, None),
}
#: Relative weight of each bench target (all alike since the port-valve cups made the
#: 3.4 ms point reachable together with the 9 mm points; docs/MODEL.md).
BENCH_WEIGHTS = (1.0, 1.0, 1.0)
#: Free parameters of the bench fit (the cup volume stays at its geometric 1 cm^3: only
#: its ratio to the port area sets the blow-down time, so fitting both is degenerate).
BENCH_FREE = ("cup_port_area", "delta_p", "sol_r_off")


#: Search range of each free parameter: a factor e^BOUND either side of the preset (log space).
BOUND = 1.0


def _ops(targets):
    return [e.OperatingPoint(*k) for k in targets]


def responses(params, ops):
    tr = simulate_matrix(params, ops)
    m = trace_metrics(tr)
    return (
        np.asarray(m.peak_lift) * 1e3,
        np.asarray(m.rise_time) * 1e3,
        np.asarray(m.seating_velocity),
        np.asarray(tr.result),
    )


def residuals(logx, base, ops, targets, free, weights=None):
    vals = dict(zip(free, np.exp(logx)))
    params = e.replace_params(base, **vals)
    peak, rise, _, res = responses(params, ops)
    r = []
    weights = weights or (1.0,) * len(targets)
    for (pk_t, rise_t), pk, rs, ok, wt in zip(targets.values(), peak, rise, res, weights):
        bad = ok != 0 or not np.isfinite(pk)
        r.append(10.0 if bad else wt * (pk - pk_t) / pk_t / 0.05)  # 5 % lift ~ one unit
        if rise_t is not None:
            r.append(10.0 if bad or not np.isfinite(rs) else (rs - rise_t) / 0.5)  # 0.5 ms
        elif len(targets) > 3:  # 40 psi: rise time within 4-6 ms
            rs = 5.0 if not np.isfinite(rs) else rs
            r.append(max(0.0, abs(rs - 5.0) - 1.0) / 0.5)
    return np.array(r)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="chapter2", choices=["chapter2", "bench"])
    ap.add_argument("--max-nfev", type=int, default=60)
    args = ap.parse_args()
    base = e.default_params(args.preset)
    targets = CH2_TARGETS if args.preset == "chapter2" else BENCH_TARGETS
    free = FREE if args.preset == "chapter2" else BENCH_FREE
    weights = None if args.preset == "chapter2" else BENCH_WEIGHTS
    ops = _ops(targets)
    x0 = np.log([float(getattr(base, n)) for n in free])
    hi = x0 + BOUND
    if "r1" in free:  # r2 > r1 (epvajax.PARAM_RELATIONS): the port inside the valve's face
        k = list(free).index("r1")
        hi[k] = min(hi[k], np.log(float(base.r2)) - 1e-3)
    t0 = time.time()
    sol = least_squares(
        residuals, x0, args=(base, ops, targets, free, weights), diff_step=1e-3,
        max_nfev=args.max_nfev, bounds=(x0 - BOUND, hi),
    )
    print(f"least_squares: {sol.nfev} evaluations, cost {sol.cost:.4g}, {time.time() - t0:.0f} s")
    vals = dict(zip(free, np.exp(sol.x)))
    for n, v in vals.items():
        print(f"  {n} = {v:.6g} {e.PARAM_INFO[n][0]}")
    params = e.replace_params(base, **vals)
    all_ops = thesis_matrix() if args.preset == "chapter2" else ops
    peak, rise, vseat, _ = responses(params, all_ops)
    tgt = {k[:4]: v for k, v in targets.items()}
    for op, pk, rs, vs in zip(all_ops, peak, rise, vseat):
        key = (op.supply_psi, op.period_ms, op.duty, op.lag_ms)
        t = tgt.get(key, (None, None))
        print(
            f"  {op.supply_psi:4.0f} psi {op.period_ms:5.0f} ms {op.duty:4.2f} "
            f"lag {op.lag_ms:3.1f}: peak {pk:5.2f} mm (thesis {t[0]}), "
            f"rise {rs:4.2f} ms (thesis {t[1]}), seat {vs:4.2f} m/s"
        )
    if args.preset == "bench":
        print_delays(params, all_ops)


def print_delays(params, ops, open_at=0.05e-3):
    """Level-one Delta t_1 (solenoid 1 command -> inlet port valve open by ``open_at``) and
    Delta t_2 (solenoid 2 command -> inlet port valve shut again), ms, per point."""
    tr = simulate_matrix(params, ops)
    for k, op in enumerate(ops):
        t = np.asarray(tr.t[k])
        w = np.asarray(tr.inlet_valve[k])
        i_open = int(np.argmax(w > open_at))
        i_shut = i_open + int(np.argmax(w[i_open:] < open_at))
        dt1, dt2 = t[i_open] * 1e3, t[i_shut] * 1e3 - op.lag_ms
        print(
            f"  {op.period_ms:5.0f} ms lag {op.lag_ms:3.1f}: Delta t_1 {dt1:4.2f} ms,"
            f" Delta t_2 {dt2:4.2f} ms, Delta t_1 - Delta t_2 {dt1 - dt2:4.2f} ms"
        )


if __name__ == "__main__":
    main()
