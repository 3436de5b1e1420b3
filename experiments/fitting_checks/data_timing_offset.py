"""Is the shipped file = the current model's noise-free synth + white noise? (argv[1]: the
index of the bench point in ``experiments/make_bench_data.py``, default 1: 5000 rpm)"""

import os
import sys

import numpy as np

from epvajax.bench import read_bench_csv, synthesize
from experiments.make_bench_data import BENCH_CYCLES, BENCH_POINTS, IMPERFECTIONS, true_params

from ._default_model import DATA_DIR

k = int(sys.argv[1]) if len(sys.argv) > 1 else 1
name, op = list(BENCH_POINTS.items())[k]
rec, meta = read_bench_csv(os.path.join(DATA_DIR, name))
imp = dict(IMPERFECTIONS)
imp.pop("noise")
imp.pop("resolution")
clean, _ = synthesize(true_params("bench"), op, BENCH_CYCLES, seed=2000 + k, **imp)
d = rec.lift - clean.lift
print(name, "diff mean um", d.mean() * 1e6, "std um", d.std() * 1e6, "(expect ~15.07)")
# regress diff on -dlift/dt (timing) per cycle
dl = np.gradient(clean.lift, rec.dt)
n = int(round(op.period_ms * 1e-3 / rec.dt))
tau = []
for c in range(BENCH_CYCLES):
    s = slice(c * n, (c + 1) * n)
    x = -dl[s]
    tau.append(np.dot(x, d[s]) / np.dot(x, x))
tau = np.asarray(tau) * 1e6
print(
    "per-cycle timing offset (us): mean",
    tau.mean(),
    "sd",
    tau.std(),
    "se of mean",
    tau.std() / np.sqrt(len(tau)),
)
print("lag1 autocorr of diff", np.corrcoef(d[:-1], d[1:])[0, 1])
