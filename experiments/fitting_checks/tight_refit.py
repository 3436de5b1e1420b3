# ruff: noqa: E501  (diagnostic script)
"""Refit the default problem at rtol 1e-9 from a result JSON (argv[1], e.g. r.json of `epvajax fit --out r.json`)."""

import json
import sys
import time

import epvajax
from epvajax import fitting

from ._default_model import read_shipped

recs = read_shipped()
d = json.load(open(sys.argv[1]))
start = epvajax.replace_params(
    epvajax.default_params("bench"), **{k: v["value"] for k, v in d["parameters"].items()}
)
t0 = time.perf_counter()
res = fitting.fit(recs, start, fitting.FitSettings(rtol=1e-9, max_steps=16384))
print("rtol 1e-9:", res.converged, res.iterations, res.reason, f"{time.perf_counter()-t0:.0f} s")
for k, e in res.parameters.items():
    e0 = d["parameters"][k]
    print(
        f"  {k} {e.value:.5f} +- {e.stderr:.5f}; default-tol fit {e0['value']:.5f}: diff {(e.value - e0['value']) / e.stderr:+.2f} se"
    )
for h in res.history:
    print("  ", h["iteration"], round(h["loss"], 5), h.get("step_se"), h.get("gn_distance_se"))
