"""Regenerate the shipped synthetic bench data in data/ (see data/README.md).

    .venv/bin/python experiments/make_bench_data.py [--out data] [--only chapter2|bench]

Everything is synthetic: the level-one model with stated true parameters plus a bench's
imperfections. The true parameters are the preset's values with the four default fit
parameters moved off the defaults (TRUE_FACTORS), so that `epvajax fit` (which starts from
the defaults) has something to find; each file's metadata records every true value.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import epvajax
from epvajax.bench import synthesize, write_bench_csv
from epvajax.level_one import thesis_matrix
from epvajax.units import MM, MS, PSI

#: True value = preset value * factor, for the parameters `epvajax fit` frees by default.
TRUE_FACTORS = {"c_f": 1.10, "cd_in": 0.95, "cd_out": 1.05, "alpha_p": 0.97}

#: The bench's imperfections in the shipped files (data/README.md gives the reasoning).
IMPERFECTIONS = dict(
    noise=0.015 * MM,  # laser sensor noise, 15 um std (10-20 um class)
    resolution=0.005 * MM,  # 12-bit converter over a 20 mm span: 4.9 um -> 5 um steps
    offset=0.040 * MM,  # mis-zeroed sensor
    ripple=0.3 * PSI,  # cycle-to-cycle supply ripple, std
    jitter=0.05 * MS,  # solenoid delay jitter, std, each solenoid
)

BENCH_POINTS = {
    # chapter 5 (Tables 5.1, 5.2): 80 psi air, 90 psi oil, 25 % duty, 5 ms lag
    "bench_1200rpm_80psi.csv.gz": epvajax.OperatingPoint(80.0, 100.0, 0.25, 5.0, oil_psi=90.0),
    "bench_5000rpm_80psi.csv.gz": epvajax.OperatingPoint(80.0, 24.0, 0.25, 5.0, oil_psi=90.0),
}
BENCH_CYCLES = 200


def true_params(preset: str) -> epvajax.Params:
    p = epvajax.default_params(preset)
    return epvajax.replace_params(
        p, **{k: float(epvajax.get_param(p, k)) * f for k, f in TRUE_FACTORS.items()}
    )


def _write(path, rec, meta, preset):
    meta = dict(meta, preset=preset, true_factors=TRUE_FACTORS,
                made_by="experiments/make_bench_data.py")
    write_bench_csv(path, rec, meta, lift_decimals=3, pressure_decimals=0, current_decimals=3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "data"))
    ap.add_argument("--only", choices=["chapter2", "bench"], default=None)
    args = ap.parse_args(argv)
    os.makedirs(os.path.join(args.out, "chapter2"), exist_ok=True)
    t0 = time.perf_counter()
    if args.only in (None, "chapter2"):
        p = true_params("chapter2")
        for k, op in enumerate(thesis_matrix()):
            name = (f"ch2_{op.supply_psi:g}psi_{op.period_ms:g}ms_duty{round(op.duty * 100)}"
                    f"_lag{op.lag_ms:g}ms.csv")
            rec, meta = synthesize(p, op, 1, seed=1000 + k, **IMPERFECTIONS)
            _write(os.path.join(args.out, "chapter2", name), rec, meta, "chapter2")
            print(f"  {name}", file=sys.stderr)
    if args.only in (None, "bench"):
        p = true_params("bench")
        for k, (name, op) in enumerate(BENCH_POINTS.items()):
            rec, meta = synthesize(p, op, BENCH_CYCLES, seed=2000 + k, **IMPERFECTIONS)
            _write(os.path.join(args.out, name), rec, meta, "bench")
            print(f"  {name}", file=sys.stderr)
    print(f"done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
