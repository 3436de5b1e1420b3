"""The bench design (epvajax.design, ``epvajax design``): the exchange algorithm on
information matrices whose D-optimum is known, the plan's CSV, the CLI's errors, and (slow)
the real design on a small grid with its information checked against finite differences."""

import types

import numpy as np
import pytest

import epvajax as e
from epvajax import design
from epvajax.cli import main

X = np.linspace(-1.0, 1.0, 11)  # candidate design points of the regression tests


def _regression_info(degree):
    """One-observation information f(x) f(x)^T of polynomial regression, f = (1, x, ..)."""
    f = np.stack([X**k for k in range(degree + 1)], axis=1)
    return np.einsum("ij,ik->ijk", f, f)


def test_straight_line_puts_equal_weight_on_the_two_ends():
    # y = a + b x on [-1, 1]: the D-optimal design is half the runs at -1, half at +1
    counts = design.d_optimal_counts(_regression_info(1), 10)
    assert counts[0] == 5 and counts[-1] == 5 and counts.sum() == 10
    assert design.d_efficiency_bound(_regression_info(1), counts) == pytest.approx(1.0)


def test_quadratic_puts_a_third_at_each_end_and_the_centre():
    counts = design.d_optimal_counts(_regression_info(2), 9)
    assert list(np.flatnonzero(counts)) == [0, 5, 10]
    assert list(counts[[0, 5, 10]]) == [3, 3, 3]


def test_exchange_repairs_a_bad_start():
    # all runs near the centre (singular-ish but not singular): exchange must reach the ends
    start = np.zeros(11, dtype=int)
    start[[4, 6]] = 4
    counts, moves = design.exchange(_regression_info(1), start)
    assert counts[0] == 4 and counts[-1] == 4 and moves == 8
    # the uniform plan is feasible but not optimal: the equivalence bound says so
    assert design.d_efficiency_bound(_regression_info(1), np.ones(11)) < 0.9


def test_the_criterion_is_invariant_to_parameter_units():
    # rescaling a parameter (mm -> m) must not change the chosen plan
    m = _regression_info(2)
    s = np.array([1.0, 1e3, 1e-4])
    scaled = m * s[None, :, None] * s[None, None, :]
    assert np.array_equal(design.d_optimal_counts(m, 7), design.d_optimal_counts(scaled, 7))


def test_budget_below_the_parameter_count_is_refused():
    with pytest.raises(e.EpvaError, match="budget"):
        design.d_optimal_counts(_regression_info(2), 2)


def test_an_unidentifiable_parameter_is_refused():
    m = _regression_info(1)
    m[:, 1, :] = 0.0
    m[:, :, 1] = 0.0
    with pytest.raises(e.EpvaError, match="not identifiable"):
        design.d_optimal_counts(m, 4)


def test_spread_and_stderr():
    assert list(design.spread_counts(18, 18)) == [1] * 18
    c = design.spread_counts(18, 20)
    assert c.sum() == 20 and c.max() == 2 and c[0] == 2 and c[-1] == 2
    # straight line, 5 + 5 at the ends: var(a) = var(b) = 1/10
    se = design.plan_stderr(_regression_info(1), design.d_optimal_counts(_regression_info(1), 10))
    np.testing.assert_allclose(se, [np.sqrt(0.1)] * 2)


def _result(points, counts):
    return types.SimpleNamespace(candidates=points, counts=np.asarray(counts),
                                 point=np.arange(len(points)) + 3)


def test_plan_csv_round_trip_and_atomic(tmp_path):
    pts = [e.OperatingPoint(40, 100, 0.3, 3), e.OperatingPoint(60, 24, 0.25, 5, oil_psi=50),
           e.OperatingPoint(30, 40, 0.3, 5)]
    path = tmp_path / "plan.csv"
    design.write_plan(path, _result(pts, [2, 0, 16]))
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(design.PLAN_COLUMNS)
    assert lines[1] == "3,40,40,100,1200,0.3,3,2"  # oil defaults to the supply
    assert lines[2] == "5,30,30,40,3000,0.3,5,16"  # zero counts are left out
    back = design.read_plan(path)
    assert [(op.as_dict(), n) for op, n in back] == [(pts[0].as_dict(), 2),
                                                     (pts[2].as_dict(), 16)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.csv"]  # no temporary left


def test_read_plan_names_a_bad_row(tmp_path):
    path = tmp_path / "plan.csv"
    path.write_text(",".join(design.PLAN_COLUMNS) + "\n0,40,40,100,1200,0.3,3,zero\n")
    with pytest.raises(e.EpvaError, match="row 2"):
        design.read_plan(path)


GRID = """[sweep]
preset = "chapter2"
[axes]
supply_psi = [30, 40]
period_ms = [24]
duty = [0.3]
lag_ms = [3.0]
"""


def _one_error_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("epvajax: error: "), err
    return lines[0]


@pytest.mark.parametrize("argv, text, needle", [
    (["--budget", "4"], "[axes\n", "invalid TOML"),
    (["--budget", "4"], GRID.replace("supply_psi", "suply_psi"), "unknown input"),
    (["--budget", "4"], GRID + "k_p = [2e4, 3e4]\n", "parameter axis"),
    (["--budget", "3", "--free", "c_f,cd_in,cd_out,alpha_p"], GRID, "--budget 3"),
    (["--budget", "4", "--free", "c_f,cd_inn"], GRID, "unknown parameter 'cd_inn' in the free"),
    (["--budget", "4", "--sigma-mm", "0"], GRID, "--sigma-mm"),
])
def test_cli_errors_are_one_line_exit_2(tmp_path, capsys, argv, text, needle):
    grid = tmp_path / "grid.toml"
    grid.write_text(text)
    out = tmp_path / "plan.csv"
    assert main(["design", str(grid), "--out", str(out), "--quiet", *argv]) == 2
    assert needle in _one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_cli_missing_grid_file(tmp_path, capsys):
    assert main(["design", str(tmp_path / "nope.toml"), "--budget", "4", "--quiet"]) == 2
    assert "nope.toml" in _one_error_line(capsys.readouterr().err)


@pytest.mark.slow
def test_real_design_on_a_small_grid_matches_finite_differences(tmp_path):
    # Two 24 ms candidates, c_f and cd_in free, no nuisances: the plan, and each
    # candidate's information against central differences of the noise-free synthetic lift
    # (one warm-up period from rest, as the design's).
    params = e.default_params("chapter2")
    free = ("c_f", "cd_in")
    r = design.design_plan(e.grid_from_dict(_grid_tables()), free, 3, params=params,
                           nuisance=(), cycle_nuisance=(), matrix=False)
    assert r.counts.sum() == 3 and np.all(np.isfinite(r.stderr)) and np.isnan(r.det_ratio)
    # the chosen plan is the best of the four plans of 3 cycles on 2 points
    dets = [np.linalg.det(k * r.info[0] + (3 - k) * r.info[1]) for k in range(4)]
    assert np.linalg.det(np.einsum("i,ijk->jk", r.counts, r.info)) == pytest.approx(max(dets))
    for op, m in zip(r.candidates, r.info):
        cols = []
        for name in free:
            h = 1e-2 * float(getattr(params, name))  # 1e-3: the adaptive steps add 3 % noise
            lift = [e.bench.synthesize(e.replace_params(params, **{name: float(
                getattr(params, name)) + s}), op)[0].lift for s in (h, -h)]
            cols.append((lift[0] - lift[1]) / (2 * h) / 1e-3)  # mm per SI unit
        jac = np.stack(cols, axis=1)
        m_fd = jac.T @ jac / (design.DEFAULT_SIGMA / 1e-3) ** 2
        sc = 1.0 / np.sqrt(np.diag(m_fd))  # compare in correlation units
        np.testing.assert_allclose(m * np.outer(sc, sc), m_fd * np.outer(sc, sc), atol=0.03)
    path = tmp_path / "plan.csv"
    design.write_plan(path, r)
    assert sum(n for _, n in design.read_plan(path)) == 3


def _grid_tables():
    return {"sweep": {"preset": "chapter2"},
            "axes": {"supply_psi": [30.0, 40.0], "period_ms": [24.0], "duty": [0.3],
                     "lag_ms": [3.0]}}
