"""The default fit (``epvajax fit`` with no file: both shipped recordings, default settings),
in process, no persistent cache: its values and standard errors, iterations, and the CPU
and wall time of the first evaluation (compilation included) and of the rest."""

import time

from epvajax import fitting

from ._default_model import read_shipped

#: a reference result of the default fit (value, standard error), for comparison
REFERENCE = {"cd_in": (0.66819, 0.00197), "cd_out": (0.84211, 0.00153),
             "alpha_p": (0.87375, 0.00152), "c_f": (82.801, 0.043)}

recs = read_shipped()
c0, w0 = time.process_time(), time.perf_counter()
cpu_first = []
res = fitting.fit(recs, callback=lambda *a: cpu_first.append(time.process_time() - c0)
                  if not cpu_first else None)
c1, w1 = time.process_time(), time.perf_counter()
print(f"{res.iterations} iterations, {res.reason}")
print(f"total {c1 - c0:.1f} CPU s ({w1 - w0:.1f} wall); first evaluation incl. compile "
      f"{cpu_first[0]:.1f} CPU s ({res.compile_time_s:.1f} wall); after it "
      f"{c1 - c0 - cpu_first[0]:.1f} CPU s ({w1 - w0 - res.compile_time_s:.1f} wall)")
for k, p in res.parameters.items():
    ref, se = REFERENCE[k]
    print(f"{k}: {p.value:.6g} +- {p.stderr:.3g} (reference {ref} +- {se}; "
          f"difference {(p.value - ref) / se:+.3f} standard errors)")
