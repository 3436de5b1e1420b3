# ruff: noqa: E402, E501  (diagnostic script: x64 is enabled before the imports)
"""Compile time of each program of the default fit (lower + compile), process and wall time."""

import os
import time

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
if os.environ.get("CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import fitting
import fitting._fit as F
from epvajax import default_params
from epvajax._bench_csv import read_bench_csv
from epvajax.cli._fit import DEFAULT_DATA, data_dir
from fitting._problem import build_groups, select_cycles
from fitting._properties import default_properties, to_unconstrained

print(fitting.__file__)
recs = [read_bench_csv(os.path.join(data_dir(), f))[0] for f in DEFAULT_DATA]
s = fitting.FitSettings()
params = default_params("bench")
sels = [select_cycles(r, 5, f"r{k}") for k, r in enumerate(recs)]
groups = build_groups(sels)
props = default_properties(s.free)
m = F._Model(
    base=params,
    props=props,
    groups=groups,
    n_rec=2,
    n_phys=4,
    nuis_index=(("offset", 0), ("offset", 1)),
    cycle_kinds=("shift", "lag"),
    n_cycles=10,
    warmup="recording",
    loss="l2",
    robust_scale_mm=0.05,
)
u = jnp.concatenate([to_unconstrained(params, props), jnp.zeros(22)])
progs = [("eval", F._EVAL_JIT, (m, u))]
if hasattr(F, "_COLS_JIT"):
    progs.append(("ad_columns", F._COLS_JIT, (m, u)))
else:
    progs.append(("jacobian", F._JAC_JIT, (m, u)))
for name, fn, args in progs:
    c0, w0 = time.process_time(), time.perf_counter()
    low = fn.lower(*args)
    c1, w1 = time.process_time(), time.perf_counter()
    comp = low.compile()
    c2, w2 = time.process_time(), time.perf_counter()
    out = comp(*args) if False else fn(*args)
    jax.block_until_ready(out)
    c3, w3 = time.process_time(), time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    c4, w4 = time.process_time(), time.perf_counter()
    txt = low.as_text()
    print(
        f"{name}: trace+lower {c1-c0:.1f} cpu-s ({w1-w0:.1f} wall); XLA compile {c2-c1:.1f} cpu-s "
        f"({w2-w1:.1f} wall); first call {w3-w2:.1f} wall; second call {c4-c3:.2f} cpu-s ({w4-w3:.2f} wall); "
        f"while loops in HLO {txt.count('stablehlo.while')}",
        flush=True,
    )
