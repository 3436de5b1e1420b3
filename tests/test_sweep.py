"""Sweeps: grid files, expansion, chunked solves, failure reporting, resume, CLI, plots.

The machinery is tested against the stand-in oscillator of ``tests/helpers/sweep.py``
(fast to compile, exact solution known); ``test_sweep_level_one.py`` runs the real model.
"""

from __future__ import annotations

import csv
import json
import os

import jax
import numpy as np
import pytest

import epvajax
from epvajax.cli import main
from epvajax.sweeps import (
    Grid,
    _grid,
    _models,
    _run,
    expand,
    grid_from_dict,
    load_grid,
    plot_sweep,
    sweep,
)
from tests.helpers.sweep import (
    TRACES,
    exact_lift,
    oscillator_model,
    oscillator_point_fn,
    standin_params,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "experiments", "sweep_example.toml")

# A small grid: 2 x 2 x 2 x 3 = 24 points, of which the lag 8 ms ones with a 6 ms or
# 7.2 ms on-time (period 24 ms) are invalid; times 2 variations.
SMALL = {
    "axes": {
        "supply_psi": [30, 40],
        "period_ms": [24, 40],
        "duty": [0.25, 0.3],
        "lag_ms": {"start": 3, "stop": 8, "num": 3},
    },
    "variations": [{"name": "base"}, {"name": "soft", "k_p": 12000.0}],
}
CHUNK = 8
P0 = standin_params()


def _write(tmp_path, text, name="grid.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# ----------------------------------------------------------------- grid and TOML


def test_example_grid_loads_and_expands():
    g = load_grid(EXAMPLE)
    assert g.n_points > 100
    t = expand(g, epvajax.default_params(g.preset))
    assert t.n == g.n_points
    assert t.valid.sum() > 0.8 * t.n
    # the SI drive of a point equals OperatingPoint.drive()
    i = int(np.nonzero(t.valid)[0][3])
    params, drive = _grid.drives_and_params(t, epvajax.default_params(), np.array([i]))
    op = epvajax.OperatingPoint(
        t.inputs["supply_psi"][i], t.inputs["period_ms"][i], t.inputs["duty"][i],
        t.inputs["lag_ms"][i], t.inputs["oil_psi"][i],
    )
    ref = op.drive()
    for f in ("supply", "oil", "period", "on_time", "lag"):
        np.testing.assert_allclose(getattr(drive, f)[0], getattr(ref, f), rtol=1e-15)


def test_expand_order_points_variations_and_rpm():
    g = grid_from_dict(
        {
            "axes": {"rpm": [1200, 3000], "lag_ms": [3, 5]},
            "fixed": {"supply_psi": 40, "duty": 0.3, "oil_psi": 35},
            "points": [{"supply_psi": 30, "period_ms": 24, "duty": 0.3, "lag_ms": 3}],
            "variations": [{"name": "a", "c_f": 50.0}, {"name": "b", "c_f": 70.0}],
        }
    )
    t = expand(g, epvajax.default_params())
    assert t.n == 10 and g.n_points == 10
    np.testing.assert_allclose(t.inputs["period_ms"][:5], [100, 100, 40, 40, 24])
    np.testing.assert_allclose(t.inputs["lag_ms"][:5], [3, 5, 3, 5, 3])  # last axis fastest
    # [fixed] fills the explicit points too
    np.testing.assert_allclose(t.inputs["oil_psi"][:5], [35, 35, 35, 35, 35])
    assert list(t.variation) == ["a"] * 5 + ["b"] * 5
    np.testing.assert_allclose(t.param_columns["c_f"], [50.0] * 5 + [70.0] * 5)


def test_invalid_points_are_flagged_not_raised():
    t = expand(grid_from_dict(SMALL), epvajax.default_params())
    bad = ~t.valid
    assert bad.sum() == 2 * 4  # lag 8 ms at period 24 ms (on 6 and 7.2 ms), per variation
    assert np.all(t.inputs["lag_ms"][bad] == 8.0) and np.all(t.inputs["period_ms"][bad] == 24)
    assert all("must be shorter than the on-time" in r for r in t.reason[bad])


BAD_GRIDS = [
    ("[axes\nsupply_psi = [30]", "invalid TOML"),
    ("[axis]\nsupply_psi = [30]", "unknown section [axis]"),
    ("[axes]\nsuply_psi = [30]", "unknown input 'suply_psi'"),
    ("[axes]\nsupply_psi = []", "at least one value"),
    ("[axes]\nsupply_psi = {start = 1, stop = 2}", "{start, stop, num}"),
    ("[axes]\nsupply_psi = ['a']", "[axes].supply_psi[0]: must be a number"),
    ("[axes]\nsupply_psi = [30]\nduty = [0.3]\nlag_ms = [3]", "period_ms or rpm is neither"),
    ("[axes]\nsupply_psi = [30]\n[fixed]\nsupply_psi = 40", "[fixed].supply_psi: is also an axis"),
    ("[sweep]\ncycles = 0\n[axes]\nsupply_psi = [30]", "[sweep].cycles: must be a whole number"),
    ("[sweep]\npreset = 'nope'\n[axes]\nsupply_psi = [30]", "unknown preset 'nope'"),
    ("[sweep]\nchunk = 3\n[axes]\nsupply_psi = [30]", "unknown key 'chunk'"),
    ("[params]\nc_ff = 3\n[axes]\nsupply_psi = [30]", "unknown parameter 'c_ff'"),
    ("[[variations]]\nk_p = 1.0\n[axes]\nsupply_psi = [30]", "needs a name"),
    ("[sweep]\n", "the grid is empty"),
]


@pytest.mark.parametrize("text,expect", BAD_GRIDS)
def test_toml_errors_are_one_line(tmp_path, text, expect, capsys):
    path = _write(tmp_path, text)
    with pytest.raises(epvajax.EpvaError) as e:
        load_grid(path)
    msg = str(e.value)
    assert "\n" not in msg and expect in msg and path in msg
    # the CLI prints it as one line and exits 2
    assert main(["sweep", path, "--out", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("epvajax: error: ") and expect in err[0]


def test_cli_missing_file_is_one_line(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No such file" in err[0]


def test_too_many_devices_is_one_line():
    with pytest.raises(epvajax.EpvaError, match="only 1 cpu device"):
        sweep(P0, grid_from_dict(SMALL), model=oscillator_model(), n_devices=2)


# ----------------------------------------------------------------- solving


@pytest.fixture(scope="module")
def small_result():
    return sweep(P0, grid_from_dict(SMALL), model=oscillator_model(), chunk_size=CHUNK)


def test_chunked_sweep_equals_exact_and_single_point_solves(small_result):
    res = small_result
    t = res.table
    assert res.n_points == 48 and res.chunk_size == CHUNK and res.chunks_total == 6
    ok = t["status"] == "ok"
    assert ok.sum() == 40 and (t["status"] == "invalid").sum() == 8
    p0 = P0
    single = jax.jit(oscillator_point_fn(1, 40e-6, 40e-3))
    for i in np.nonzero(ok)[0][::5]:
        p = epvajax.replace_params(p0, k_p=t["k_p"][i]) if "k_p" in t else p0
        op = epvajax.OperatingPoint(t["supply_psi"][i], t["period_ms"][i], t["duty"][i],
                                    t["lag_ms"][i])
        ref = single(p, op.drive())
        np.testing.assert_allclose(t["peak_lift_mm"][i], float(ref["peak_lift"]) * 1e3,
                                   rtol=1e-12)
        d = op.drive()
        ts = np.arange(int(round(float(d.period) / 40e-6))) * 40e-6
        force = float((d.supply - p.p_atm) * np.pi * p.r_p**2)
        x = exact_lift(ts, float(p.mass), float(p.c_f), float(p.k_p), force, float(d.on_time))
        np.testing.assert_allclose(t["peak_lift_mm"][i], x.max() * 1e3, rtol=1e-6)
    soft = t["variation"] == "soft"
    # a softer spring lifts further at the same point
    assert np.all(t["peak_lift_mm"][soft & ok] > t["peak_lift_mm"][~soft & ok])


def test_failing_points_are_reported_and_the_rest_goes_on():
    g = grid_from_dict(
        {
            "axes": {"supply_psi": [30, 40], "period_ms": [40], "duty": [0.3], "lag_ms": [3]},
            "variations": [
                {"name": "base"},
                {"name": "stiff", "k_p": 1e10},  # Tsit5 runs out of max_steps
                {"name": "massless", "mass": 1e-9},  # eqx.error_if raises for the chunk
            ],
        }
    )
    res = sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK)
    t = res.table
    by = {v: (t["status"][t["variation"] == v], t["reason"][t["variation"] == v])
          for v in ("base", "stiff", "massless")}
    assert list(by["base"][0]) == ["ok", "ok"]
    assert list(by["stiff"][0]) == ["failed", "failed"]
    assert all("maximum number of solver steps" in r for r in by["stiff"][1])
    assert np.all(t["solver_result"][t["variation"] == "stiff"] == 1)
    assert list(by["massless"][0]) == ["failed", "failed"]
    assert all(r == "error: mass must be >= 1 mg" for r in by["massless"][1])
    # the base points share the chunk with raising points, and are still right
    base = t["variation"] == "base"
    ref = sweep(P0, grid_from_dict(g_dict_base()), model=oscillator_model(), chunk_size=CHUNK)
    np.testing.assert_allclose(t["peak_lift_mm"][base], ref.table["peak_lift_mm"], rtol=1e-12)


def g_dict_base():
    return {"axes": {"supply_psi": [30, 40], "period_ms": [40], "duty": [0.3], "lag_ms": [3]}}


def test_second_sweep_does_not_recompile():
    g1 = grid_from_dict({"axes": {"supply_psi": [31, 32, 33], "period_ms": [40], "duty": [0.3],
                                  "lag_ms": [3]}})
    g2 = grid_from_dict({"axes": {"supply_psi": [41, 42, 43], "period_ms": [40], "duty": [0.3],
                                  "lag_ms": [3]}, "params": {"c_f": 45.0}})
    sweep(P0, g1, model=oscillator_model(), chunk_size=CHUNK)
    n_traces = len(TRACES)
    r2 = sweep(P0, g2, model=oscillator_model(), chunk_size=CHUNK)
    assert len(TRACES) == n_traces and r2.compile_s == 0.0
    assert r2.table["status"].tolist() == ["ok"] * 3
    np.testing.assert_array_equal(r2.table["c_f"], 45.0)


def test_memory_budget_shrinks_the_chunk():
    # 8 points: the automatic chunk is 8; a 1-byte budget shrinks it to one point
    g = grid_from_dict({"axes": {"supply_psi": [30, 40], "period_ms": [24, 40],
                                 "duty": [0.25, 0.3], "lag_ms": [3]}})
    big = sweep(P0, g, model=oscillator_model())
    assert big.chunk_size == 8 and big.chunks_total == 1
    res = sweep(P0, g, model=oscillator_model(), memory_budget=1)
    assert res.chunk_size == 1 and res.chunks_total == 8
    np.testing.assert_allclose(res.table["peak_lift_mm"], big.table["peak_lift_mm"], rtol=1e-12)


# ----------------------------------------------------------------- files and resume


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_resume_skips_written_chunks(tmp_path, monkeypatch, small_result):
    out = str(tmp_path / "res.csv")
    g = grid_from_dict(SMALL)
    real = _run._solve_chunk
    calls = []

    def interrupted(*a, **k):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(_run, "_solve_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK, out=out)
    assert not os.path.exists(out)
    parts = sorted(os.listdir(out + ".parts"))
    assert parts == ["chunk_000000.csv", "chunk_000001.csv", "chunk_000002.csv"]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]

    counted = []
    monkeypatch.setattr(_run, "_solve_chunk", lambda *a, **k: counted.append(1) or real(*a, **k))
    res = sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK, out=out)
    assert len(counted) == 3 and res.chunks_run == 3 and res.chunks_resumed == 3
    assert not os.path.exists(out + ".parts")
    rows = _read(out)
    assert len(rows) == 48
    np.testing.assert_allclose([float(r["peak_lift_mm"]) for r in rows],
                               small_result.table["peak_lift_mm"], rtol=1e-15, equal_nan=True)
    assert [r["status"] for r in rows] == list(small_result.table["status"])
    for c in res.columns:
        assert res.table[c].tolist() == small_result.table[c].tolist() or np.allclose(
            np.asarray(res.table[c], float), np.asarray(small_result.table[c], float),
            rtol=1e-15, equal_nan=True)

    # a finished sweep started again solves nothing
    counted.clear()
    again = sweep(P0, g, model=oscillator_model(), out=out)
    assert not counted and again.chunks_resumed == 6 and again.n_points == 48
    # a different grid refuses to mix into it, until restarted
    other = grid_from_dict({**SMALL, "params": {"c_f": 65.0}})
    with pytest.raises(epvajax.EpvaError, match="different sweep"):
        sweep(P0, other, model=oscillator_model(), out=out)
    res2 = sweep(P0, other, model=oscillator_model(), out=out, restart=True, chunk_size=48)
    assert res2.chunks_run == 1 and len(_read(out)) == 48


def test_cli_sweep_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(_models.MODELS, "level_one", oscillator_model)
    text = """
[sweep]
chunk_size = 8
[axes]
supply_psi = [30, 40]
period_ms = [24, 30, 40]
duty = [0.25, 0.3]
lag_ms = [3, 5]
"""
    grid = _write(tmp_path, text)
    out, png = str(tmp_path / "r.csv"), str(tmp_path / "maps.png")
    assert main(["sweep", grid, "--out", out, "--plot", png, "--json", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == 24 and summary["ok"] == 24 and summary["chunks"] == 3
    assert summary["out"] == out and summary["plot"] == png
    rows = _read(out)
    assert len(rows) == 24 and set(rows[0]) >= {"supply_psi", "period_ms", "duty", "lag_ms",
                                                 "peak_lift_mm", "status", "reason"}
    assert os.path.getsize(png) > 10_000
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def _svg_text(fig, path):
    return open(epvajax.save_figure(fig, path)).read()


def test_plot_sweep_holds_other_axes(tmp_path, small_result):
    fig = plot_sweep(small_result, x="lag_ms", y="supply_psi")
    text = _svg_text(fig, tmp_path / "m.svg")
    assert "period_ms=24" in text and "duty=0.25" in text and "variation=base" in text
    # default: x the last numeric axis (lag_ms), y the first (supply_psi)
    text = _svg_text(plot_sweep(small_result), tmp_path / "d.svg")
    assert "period_ms=24, duty=0.25, variation=base" in text and "supply_psi=" not in text


def test_plot_sweep_draws_into_a_given_figure(small_result):
    import matplotlib.figure

    fig = matplotlib.figure.Figure()
    assert plot_sweep(small_result, fig=fig) is fig
    # three metric columns of the stand-in: three heat maps, each with its colour bar
    assert len([ax for ax in fig.axes if ax.get_visible()]) == 6


def test_grid_dataclass_rejects_bad_values():
    with pytest.raises(epvajax.EpvaError, match="dt_us"):
        Grid(axes={"supply_psi": (30.0,)}, points=(), dt=-1.0)


def test_progress_only_when_asked_or_on_a_terminal(capsys):
    g = grid_from_dict(SMALL)
    sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK, progress=True)
    err = capsys.readouterr().err
    assert "\rsweep: 48/48 points (100%)" in err and "[chunk 6/6]" in err
    sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK)  # stderr is not a terminal here
    assert capsys.readouterr().err == ""


def test_parts_without_a_record_are_not_reused(tmp_path):
    out = str(tmp_path / "r.csv")
    g = grid_from_dict(SMALL)
    os.makedirs(out + ".parts")
    with open(out + ".parts/chunk_000000.csv", "w") as f:
        f.write("point,chunk\n0,0\n")  # not of this sweep: no record beside it
    res = sweep(P0, g, model=oscillator_model(), chunk_size=CHUNK, out=out)
    assert res.chunks_run == 6 and res.chunks_resumed == 0 and len(_read(out)) == 48
