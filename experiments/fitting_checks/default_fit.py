# ruff: noqa: E402  (diagnostic script: x64 is enabled before the imports)
"""The default fit (``epvajax fit`` with no file: both shipped recordings, default settings),
in process, no persistent cache: its values and standard errors, iterations, and the CPU
and wall time of the first evaluation (compilation included) and of the rest."""

import os
import time

import jax

jax.config.update("jax_enable_x64", True)
from epvajax import fitting
from epvajax.bench._csv import read_bench_csv
from epvajax.cli._fit import DEFAULT_DATA, data_dir

#: the default fit before the one-program change (commit 0a73938), for comparison
REFERENCE = {"cd_in": (0.66819, 0.00197), "cd_out": (0.84211, 0.00153),
             "alpha_p": (0.87375, 0.00152), "c_f": (82.801, 0.043)}

recs = [read_bench_csv(os.path.join(data_dir(), f))[0] for f in DEFAULT_DATA]
c0, w0 = time.process_time(), time.perf_counter()
cpu_first = []
res = fitting.fit(recs, callback=lambda *a: cpu_first.append(time.process_time() - c0)
                  if not cpu_first else None)
c1, w1 = time.process_time(), time.perf_counter()
print(f"load average {os.getloadavg()[0]:.1f}; {res.iterations} iterations, {res.reason}")
print(f"total {c1 - c0:.1f} CPU s ({w1 - w0:.1f} wall); first evaluation incl. compile "
      f"{cpu_first[0]:.1f} CPU s ({res.compile_time_s:.1f} wall); after it "
      f"{c1 - c0 - cpu_first[0]:.1f} CPU s ({w1 - w0 - res.compile_time_s:.1f} wall)")
for k, p in res.parameters.items():
    ref, se = REFERENCE[k]
    print(f"{k}: {p.value:.6g} +- {p.stderr:.3g} (reference {ref} +- {se}; "
          f"difference {(p.value - ref) / se:+.3f} standard errors)")
