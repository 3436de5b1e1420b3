"""`epvajax identify`: recovery of C_f1, C_f2 from a level-two recording, both methods."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax.bench._csv import Recording, split_cycles, write_bench_csv
from epvajax.cli import main
from epvajax.intake import solenoid_current
from epvajax.level_two import cycle_trace, level_two_cycle
from tests.helpers.intake import BENCH_OP, bench_level_two


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Ten cycles of the noise-free level-two plant (C_f1 = 80, C_f2 = 85) as a bench CSV."""
    _, d, _, p2 = bench_level_two()
    op = BENCH_OP
    n, k = 2500, 10
    t = np.arange(n) * 40e-6
    cyc = jax.jit(level_two_cycle)(p2, d.lag, d.on_time)
    y, _ = jax.jit(cycle_trace)(p2, cyc, jnp.asarray(t))
    i1 = np.asarray(solenoid_current(t, 0.0, 25e-3, float(p2.dt1)))
    i2 = np.asarray(solenoid_current(t, 5e-3, 30e-3, float(p2.dt2)))
    s1 = (t < 25e-3).astype(float)
    s2 = ((t >= 5e-3) & (t < 30e-3)).astype(float)
    tt = np.concatenate([t + j * 0.1 for j in range(k)])
    cmd1 = np.tile(s1, k)
    rec = Recording(t=tt, lift=np.tile(np.asarray(y), k), sol1_cmd=cmd1, sol2_cmd=np.tile(s2, k),
                    cycle=split_cycles(cmd1), op=op, sol1_current=np.tile(i1, k),
                    sol2_current=np.tile(i2, k))
    path = tmp_path_factory.mktemp("rec") / "l2.csv"
    write_bench_csv(str(path), rec, {"synthetic": True, "source": "level-two plant, test"})
    return str(path)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mit", "gradient"])
def test_identify_recovers_the_plant_damping(recording, method, capsys):
    rc = main(["identify", recording, "--method", method, "--closing-start-mm", "0", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["c_f1"] == pytest.approx(80.0, rel=1e-2)
    assert out["c_f2"] == pytest.approx(85.0, rel=1e-2)


def test_identify_bad_file(tmp_path, capsys):
    bad = tmp_path / "empty.csv"
    bad.write_text("")
    assert main(["identify", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("epvajax: error:")
