"""Sharded sweeps equal unsharded ones; two jax.distributed processes equal one.

Both run in subprocesses (``tests/helpers/subprocess.py``): forced CPU devices need
``XLA_FLAGS`` before JAX starts, and a multi-process run needs processes. The distributed
run talks over 127.0.0.1 only.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import textwrap

import numpy as np
import pytest

from epvajax.sweeps import grid_from_dict, sweep
from tests.helpers.subprocess import free_port, last_json, python_processes, run_json, run_together
from tests.helpers.sweep import SHARDING_GRID, oscillator_model, standin_params

N_DEVICES = 4

_PRELUDE = """
import json, sys
import jax
jax.config.update("jax_numpy_rank_promotion", "raise")
"""


SHARDED = _PRELUDE + textwrap.dedent(
    """
    import numpy as np
    import epvajax
    from epvajax.sweeps import grid_from_dict, sweep
    from epvajax._sharding import shard_map_batch
    from tests.helpers.sweep import (SHARDING_GRID, oscillator_model, oscillator_point_fn,
                                     standin_params)

    assert len(jax.devices()) == 4, jax.devices()
    g = grid_from_dict(SHARDING_GRID)
    p = standin_params()
    out = {}
    for n_dev in (1, 4):
        r = sweep(p, g, model=oscillator_model(), chunk_size=10, n_devices=n_dev)
        out[n_dev] = dict(
            chunk=r.chunk_size,
            peak=[None if np.isnan(x) else float(x) for x in r.table["peak_lift_mm"]],
            status=list(r.table["status"]),
        )
    # the helper on its own: the first 5 points over 4 devices (padded to 8)
    point = oscillator_point_fn(1, 40e-6, 40e-3)
    fn = jax.vmap(lambda batch: point(*batch))
    ops = [epvajax.OperatingPoint(30, 24, 0.25, 3), epvajax.OperatingPoint(30, 24, 0.25, 5.5),
           epvajax.OperatingPoint(30, 24, 0.3, 3), epvajax.OperatingPoint(30, 24, 0.3, 5.5),
           epvajax.OperatingPoint(30, 40, 0.25, 3)]
    drives = epvajax.stack_drives(ops)
    params = jax.tree_util.tree_map(lambda x: jax.numpy.full((5,), x), p)
    a = shard_map_batch(fn, (params, drives), 4)
    out["helper"] = dict(shape=list(a["peak_lift"].shape),
                         sharded=[float(x) * 1e3 for x in a["peak_lift"]])
    print(json.dumps(out))
    """
)


# ~12 s (the level-one model compiled for several devices): slow tier; the sharding
# logic itself is covered by the stand-in tests above.
@pytest.mark.slow
def test_sharded_sweep_equals_unsharded():
    out = run_json(SHARDED, n_devices=N_DEVICES, what="sharded sweep")
    one, four = out["1"], out["4"]
    # 72 points: chunks of 10 on one device; rounded up to 12 (a multiple of 4) on four
    assert one["chunk"] == 10 and four["chunk"] == 12
    assert one["status"] == four["status"]
    assert [one["status"].count(s) for s in ("ok", "failed", "invalid")] == [40, 20, 12]
    # independent points on identical CPU devices: bit-for-bit the same
    assert one["peak"] == four["peak"]
    h = out["helper"]
    assert h["shape"] == [5]
    # grid order: supply 30, period 24, duty 0.25 lags 3, 5.5, 8; duty 0.3 ...; period 40
    assert h["sharded"] == [one["peak"][i] for i in (0, 1, 3, 4, 6)]


DISTRIBUTED = _PRELUDE + textwrap.dedent(
    """
    port, pid, out_csv = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    # before importing epvajax: an import that creates an array initialises the backend
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=pid, initialization_timeout=120)
    import epvajax
    from epvajax.sweeps import _run, grid_from_dict, sweep
    from tests.helpers.sweep import SHARDING_GRID, oscillator_model, standin_params

    solved = []
    real = _run._solve_chunk
    def counting(compiled, batched, table, base, run_idx, n_dev):
        solved.append(int(run_idx[0]) // 8)
        return real(compiled, batched, table, base, run_idx, n_dev)
    _run._solve_chunk = counting
    r = sweep(standin_params(), grid_from_dict(SHARDING_GRID), model=oscillator_model(),
              chunk_size=8, out=out_csv, progress=False)
    print(json.dumps(dict(pid=jax.process_index(), n=jax.process_count(), chunks=solved,
                          total=r.chunks_total, points=r.n_points,
                          ok=int((r.table["status"] == "ok").sum()))))
    """
)


@pytest.mark.slow
def test_two_process_distributed_sweep(tmp_path):
    out_csv = str(tmp_path / "dist.csv")
    port = str(free_port())
    outs = python_processes(DISTRIBUTED, [[port, str(pid), out_csv] for pid in (0, 1)],
                            what="distributed sweep")
    r0, r1 = sorted((last_json(so) for so in outs), key=lambda r: r["pid"])
    assert r0["n"] == r1["n"] == 2 and r0["total"] == 9
    assert r0["chunks"] == [0, 2, 4, 6, 8] and r1["chunks"] == [1, 3, 5, 7]
    assert r0["points"] == r1["points"] == 72 and r0["ok"] == r1["ok"] == 40
    assert not os.path.exists(out_csv + ".parts")

    # the assembled CSV equals a one-process sweep of the same grid
    ref = sweep(standin_params(), grid_from_dict(SHARDING_GRID), model=oscillator_model(),
                chunk_size=8)
    with open(out_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["point"]) for r in rows] == list(range(72))
    assert [r["status"] for r in rows] == list(ref.table["status"])
    np.testing.assert_array_equal(
        [float(r["peak_lift_mm"]) for r in rows], ref.table["peak_lift_mm"]
    )


@pytest.mark.slow
def test_cli_two_process_sweep(tmp_path):
    """``epvajax sweep --coordinator ...`` in two processes, level-one model, loopback."""
    grid = tmp_path / "g.toml"
    grid.write_text(
        "[sweep]\nchunk_size = 1\n"
        "[[points]]\nsupply_psi = 30\nperiod_ms = 24\nduty = 0.3\nlag_ms = 3\n"
        "[[points]]\nsupply_psi = 40\nperiod_ms = 24\nduty = 0.3\nlag_ms = 5\n"
        "[[points]]\nsupply_psi = 30\nperiod_ms = 24\nduty = 0.25\nlag_ms = 6.5\n"
    )
    out = str(tmp_path / "r.csv")
    port = str(free_port())
    cmd = [sys.executable, "-m", "epvajax", "sweep", str(grid), "--out", out, "--json",
           "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id"]
    outs = run_together([cmd + [str(pid)] for pid in (0, 1)], what="distributed CLI sweep")
    summary = json.loads(outs[0])
    assert summary["processes"] == 2 and summary["points"] == 3 and summary["chunks"] == 3
    assert summary["ok"] == 2 and summary["invalid"] == 1
    assert outs[1].strip() == ""  # only process 0 reports
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "ok", "invalid"]
    assert float(rows[1]["peak_lift_mm"]) > float(rows[0]["peak_lift_mm"]) > 1.0
