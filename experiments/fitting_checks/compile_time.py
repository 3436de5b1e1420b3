# ruff: noqa: E402, E501  (diagnostic script: x64 is enabled before the imports)
"""Compile time of each program of the default fit (lower + compile), process and wall time:
the LM driver's one program with the solve (``_FULL_JIT``: residuals, Jacobian, blocks)
and the residual program (``_EVAL_JIT``: trial points after a rejected step, optimistix
and optax). ``CACHE=dir`` to use a persistent cache; ``BENCH=1`` for the benchmark's
problem (the 5000 rpm recording, 3 cycles)."""

import os
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _default_model import default_model  # enables x64

if os.environ.get("CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import epvajax.fitting._fit as F
from epvajax.cli._fit import DEFAULT_DATA

m, u = default_model(DEFAULT_DATA[1:], 3) if os.environ.get("BENCH") else default_model()
print(f"load average {os.getloadavg()[0]:.1f}")
for name, fn in (("full", F._FULL_JIT), ("eval", F._EVAL_JIT)):
    c0, w0 = time.process_time(), time.perf_counter()
    low = fn.lower(m, u)
    c1, w1 = time.process_time(), time.perf_counter()
    comp = low.compile()
    c2, w2 = time.process_time(), time.perf_counter()
    jax.block_until_ready(comp(m, u))
    c3, w3 = time.process_time(), time.perf_counter()
    jax.block_until_ready(comp(m, u))
    c4, w4 = time.process_time(), time.perf_counter()
    txt = low.as_text()
    print(
        f"{name}: trace+lower {c1-c0:.1f} cpu-s ({w1-w0:.1f} wall); XLA compile {c2-c1:.1f} cpu-s "
        f"({w2-w1:.1f} wall); first call {w3-w2:.1f} wall; second call {c4-c3:.2f} cpu-s ({w4-w3:.2f} wall); "
        f"while loops in HLO {txt.count('stablehlo.while')}",
        flush=True,
    )
