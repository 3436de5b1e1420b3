# ruff: noqa: E501  (diagnostic script)
"""Compile time of each program of the default fit (lower + compile), process and wall time:
the LM driver's one program with the solve (``FitModel.evaluate_jacobian``: residuals,
Jacobian, blocks) and the residual program (``FitModel.evaluate``: trial points after a
rejected step, optimistix and optax), each jitted here as the fit jits them. ``CACHE=dir`` to use a persistent cache; ``BENCH=1`` for
the benchmark's problem (the 5000 rpm recording, 3 cycles)."""

import os
import time

import equinox as eqx
import jax

from ._default_model import DEFAULT_DATA, default_model

if os.environ.get("CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

PROGRAMS = (("full", eqx.filter_jit(lambda m, u: m.evaluate_jacobian(u))),
            ("eval", eqx.filter_jit(lambda m, u: m.evaluate(u))))
m, u = default_model(DEFAULT_DATA[1:], 3) if os.environ.get("BENCH") else default_model()
for name, fn in PROGRAMS:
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
