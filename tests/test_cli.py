"""The CLI: simulate, matrix, errors as one line with exit status 2."""

import json
import os

import numpy as np
import pytest

from epvajax.bench import read_bench_csv
from epvajax.cli import main


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_simulate_json_and_outputs(capsys, tmp_path):
    csv = tmp_path / "trace.csv"
    png = tmp_path / "fig.png"
    rc, out, err = run(capsys, "simulate", "--supply-psi", "30", "--period-ms", "24",
                       "--duty", "0.30", "--lag-ms", "5", "--json", "--out", str(csv),
                       "--plot", str(png))
    assert rc == 0, err
    d = json.loads(out)
    for key in ("peak_lift_mm", "rise_time_ms", "opening_time_ms", "closing_time_ms",
                "seating_velocity_m_s"):
        assert isinstance(d[key], float), key
    assert 4.0 < d["peak_lift_mm"] < 7.0 and d["opening_time_ms"] < d["closing_time_ms"]
    rec, meta = read_bench_csv(str(csv))  # the trace is a valid bench recording
    assert rec.n_cycles == 1 and abs(rec.lift.max() * 1e3 - d["peak_lift_mm"]) < 1e-3
    assert meta["synthetic"] is True
    assert png.stat().st_size > 10_000


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_simulate_cycles_and_set(capsys):
    rc, out, _ = run(capsys, "simulate", "--supply-psi", "30", "--period-ms", "24",
                     "--duty", "0.3", "--lag-ms", "3", "--cycles", "2", "--json",
                     "--set", "c_f=90")
    d = json.loads(out)
    assert rc == 0 and [c["cycle"] for c in d["per_cycle"]] == [1, 2]
    assert d["peak_lift_mm"] == d["per_cycle"][0]["peak_lift_mm"]


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_matrix_json(capsys):
    rc, out, _ = run(capsys, "matrix", "--json")
    rows = json.loads(out)
    assert rc == 0 and len(rows) == 18
    for r in rows:
        assert {"supply_psi", "period_ms", "duty", "lag_ms", "peak_lift_mm",
                "rise_time_ms"} <= set(r)
    r = next(r for r in rows if (r["supply_psi"], r["period_ms"], r["lag_ms"]) == (30, 100, 5))
    assert r["thesis_peak_lift_mm"] == 6.0 and abs(r["peak_lift_mm"] - 6.0) < 0.6


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "40"], "lag_ms"),
        (["simulate", "--supply-psi", "-3", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "4"], "supply_psi"),
        (["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "4", "--set", "cf=3"], "valid names"),
        (["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "4", "--set", "c_f=abc"], "not a number"),
        (["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "4", "--out", "/nonexistent/dir/x.csv"], "does not exist"),
        (["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
          "--lag-ms", "4", "--params", "/nonexistent.json"], "no such file"),
    ],
)
def test_errors_are_one_line(capsys, argv, needle):
    rc, out, err = run(capsys, *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("epvajax: error:") and needle in lines[0]


def test_solver_failure_names_the_point(capsys):
    # A step budget far too small makes the solve fail: reported, named, no traceback.
    import epvajax as e

    op = e.OperatingPoint(30, 24, 0.3, 5)
    tr = e.simulate(e.default_params(), op, max_steps=50)
    assert int(tr.result) != 0
    with pytest.raises(e.EpvaError, match="30 psi"):
        e.check_trace(tr, label="30 psi, 24 ms")


def test_params_file_feeds_simulate(capsys, tmp_path):
    f = tmp_path / "fit.json"
    f.write_text(json.dumps({"parameters": {"c_f": {"value": 150.0, "stderr": 1.0}}}))
    base = ["simulate", "--supply-psi", "30", "--period-ms", "24", "--duty", "0.3",
            "--lag-ms", "5", "--json"]
    _, a, _ = run(capsys, *base)
    _, b, _ = run(capsys, *base, "--params", str(f))
    assert json.loads(b)["peak_lift_mm"] < json.loads(a)["peak_lift_mm"] - 0.1  # more damping
    assert np.isfinite(json.loads(b)["rise_time_ms"])
    assert os.path.exists(f)
