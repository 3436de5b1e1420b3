"""Valid parameter values: every parameter's range and the relations between parameters,
the presets inside them, and the checks at every boundary (replace_params,
params_from_dict, simulate*, parameter files, grid files, the CLI), each a one-line error
naming the parameter, its value and its range; traced values pass under jit, grad and vmap.
The fit's boundary (start values, frozen base, bounds) is in tests/test_fit_standin.py."""

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epvajax as e
from epvajax import EpvaError, ParamRange
from epvajax.bench import load_params_file, params_file_preset
from epvajax.cli import main as cli_main
from epvajax.level_one import _simulate
from epvajax.sweeps._grid import expand

P = e.default_params("bench")
OP = e.OperatingPoint(80, 24, 0.25, 5, 90)


def _with(params, **values):
    """``params`` with leaves replaced unchecked (as a user building a Params by hand)."""
    names = list(values)
    return eqx.tree_at(lambda p: [getattr(p, n) for n in names], params,
                       [jnp.asarray(v, dtype=jnp.float64) for v in values.values()])


def _fresh(params):
    """A new Params object with the same leaves (not known valid yet)."""
    return e.Params(**{n: getattr(params, n) for n in e.PARAM_NAMES})


# ----------------------------------------------------------------- the ranges themselves


@pytest.mark.parametrize("preset", list(e.PRESETS))
def test_every_preset_is_inside_the_ranges_and_relations(preset):
    p = _fresh(e.default_params(preset))
    assert e.check_params(p, preset) is p
    for n in e.PARAM_NAMES:
        assert e.param_range(n, p).contains(float(getattr(p, n))), n


def test_ranges_by_kind():
    """Discharge coefficients (0, 1]; heat-loss factors [1/gas_k, 1]; gas_k (1, 5/3];
    preloads, the cup volume and the delays may be 0; masses, stiffnesses, dampings,
    areas, volumes and the temperature may not."""
    info = e.PARAM_INFO
    for n in e.PARAM_NAMES:
        if n.startswith("cd_"):
            assert info[n].range == ParamRange(0.0, 1.0, high_closed=True), n
    assert e.param_range("alpha_p", P) == ParamRange(1 / 1.4, 1.0, True, True)
    assert e.param_range("alpha_l", _with(P, gas_k=5 / 3)).low == pytest.approx(0.6)
    assert info["gas_k"].range == ParamRange(1.0, 5 / 3, high_closed=True)
    for n in ("spool_delta", "delta_cl", "delta_p", "cup_volume", "dt1", "dt2", "sol_r_off"):
        assert info[n].range == ParamRange(0.0, math.inf, low_closed=True), n
    for n in ("mass", "spool_m", "m_cr", "k_p", "k_seat", "c_f", "c_seat", "cup_port_area",
              "v_dead_p", "v_dead_l", "t_atm", "p_atm", "r1", "r2", "r_p"):
        assert info[n].range == ParamRange(0.0, math.inf), n
    assert e.param_range("r2", P) == ParamRange(float(P.r1), math.inf)


def test_range_ends_and_text():
    cd = ParamRange(0.0, 1.0, high_closed=True)
    assert cd.contains(1.0) and not cd.contains(0.0) and not cd.contains(math.nan)
    assert cd.describe() == "(0, 1]"
    pre = ParamRange(0.0, math.inf, low_closed=True)
    assert pre.contains(0.0) and not pre.contains(math.inf) and not pre.contains(-1e-300)
    assert pre.describe() == "[0, inf)"
    assert pre.contains(np.array([0.0, 2.0])) and not pre.contains(np.array([1.0, -1.0]))


# ----------------------------------------------------------------- one-line messages

BAD = [
    (dict(c_f=-3.0), "c_f = -3 N s/m is outside its range (0, inf)"),
    (dict(cd_in=1.2), "cd_in = 1.2 is outside its range (0, 1]"),
    (dict(mass=0.0), "mass = 0 kg is outside its range (0, inf)"),
    (dict(delta_p=-1e-3), "delta_p = -0.001 m is outside its range [0, inf)"),
    (dict(gas_k=1.0), "gas_k = 1 is outside its range (1, 1.66667]"),
    (dict(t_atm=math.nan), "t_atm = nan is not finite"),
    (dict(r1=7e-3), "r2 > r1 does not hold: r2 = 0.006 m, r1 = 0.007 m (the port valves' "
                    "annulus pi (r2^2 - r1^2) of Eqs. (2.33)-(2.34))"),
    (dict(alpha_p=0.7), "alpha_p >= 1/gas_k does not hold: alpha_p = 0.7, gas_k = 1.4 (the "
                        "isothermal limit of Eq. (2.20))"),
    (dict(r_cap=0.0201), "r_p > r_cap + damper_clearance does not hold: r_p = 0.020107 m, "
                         "r_cap = 0.0201 m, damper_clearance = 2e-05 m (a positive piston "
                         "area A_p, Eq. (2.23))"),
    (dict(spool_travel=1e-3), "spool_travel <= sol_gap0 does not hold"),
]


@pytest.mark.parametrize("values, message", BAD, ids=[m[:18] for _, m in BAD])
def test_check_params_names_parameter_value_and_range(values, message):
    with pytest.raises(EpvaError) as err:
        e.check_params(_with(P, **values), "here")
    assert str(err.value).startswith("here: " + message)
    assert "\n" not in str(err.value)
    with pytest.raises(EpvaError, match="^replace_params: "):
        e.replace_params(P, **values)
    with pytest.raises(EpvaError, match="^my.json: "):
        e.params_from_dict(values, P, where="my.json")


def test_batched_leaves_are_checked_element_by_element():
    bad = _with(P, c_f=[70.0, -3.0])
    with pytest.raises(EpvaError, match=r"^x: c_f\[1\] = -3 N s/m is outside"):
        e.check_params(bad, "x")
    with pytest.raises(EpvaError, match=r"^x: r2 > r1 does not hold: .*\(point 1\)"):
        e.check_params(_with(P, r1=[5e-3, 7e-3]), "x")
    assert e.check_params(_with(P, c_f=[70.0, 80.0]), "x") is not None


def test_simulate_boundaries_reject_before_solving():
    bad = _with(P, c_f=-3.0)
    msg = r": c_f = -3 N s/m is outside its range \(0, inf\)$"
    with pytest.raises(EpvaError, match="^simulate" + msg):
        e.simulate(bad, OP)
    with pytest.raises(EpvaError, match="^simulate_matrix" + msg):
        e.simulate_matrix(bad, [OP])
    drives = e.stack_drives([OP.drive(), OP.drive()])
    with pytest.raises(EpvaError, match=r"^simulate_batch: c_f\[1\] = -3 N s/m"):
        e.simulate_batch(_with(P, c_f=[70.0, -3.0]), drives, n_samples=4)
    y0 = e.rest_state(P, OP.drive())
    with pytest.raises(EpvaError, match="^simulate_cycle" + msg):
        e.simulate_cycle(bad, OP.drive(), y0, 4)
    with pytest.raises(EpvaError, match="^simulate_with_steps" + msg):
        e.level_one.simulate_with_steps(bad, OP.drive(), y0, 1, 4)


# ----------------------------------------------------------------- traced values pass


def test_traced_values_pass_under_jit_grad_and_vmap():
    """Out-of-range values that are traced are not checked (the model decides): the
    checks never break a transformation, and they do not change the values."""
    def f(c):
        return e.check_params(e.replace_params(P, c_f=c), "traced").c_f * 2.0

    assert float(jax.jit(f)(-3.0)) == -6.0
    assert float(jax.grad(f)(-3.0)) == 2.0
    np.testing.assert_array_equal(jax.vmap(f)(jnp.array([-3.0, 70.0])), [-6.0, 140.0])


def test_simulate_boundaries_pass_traced_values(monkeypatch):
    """``simulate`` and ``simulate_batch`` under jit and grad with traced parameters reach
    their solve (a stub here; the level-one solve under both is the slow test below)."""
    def stub(params, *args):
        return params.c_f * 2.0, None, None

    monkeypatch.setattr(_simulate, "_simulate_drive", stub)
    monkeypatch.setattr(_simulate, "_traces_batch_jit", stub)

    def one(c):
        return e.simulate(e.replace_params(P, c_f=c), OP)

    drives = e.stack_drives([OP.drive(), OP.drive()])

    def batch(c):
        return jnp.mean(e.simulate_batch(e.replace_params(P, c_f=c), drives, n_samples=4)[0])

    for fn in (one, batch):
        assert float(jax.jit(fn)(-3.0)) == -6.0
        assert float(jax.grad(fn)(-3.0)) == 2.0


@pytest.mark.slow
def test_level_one_simulate_under_jit_and_grad():
    """The real solve: jit and reverse-mode grad of the lift with respect to c_f."""
    def peak(c):
        return jnp.max(e.simulate(e.replace_params(P, c_f=c), OP).lift)

    ref = float(peak(70.0))
    assert float(jax.jit(peak)(70.0)) == pytest.approx(ref, rel=1e-5)  # solve tolerance
    assert float(jax.grad(peak)(70.0)) < 0  # more damping, less lift


# ----------------------------------------------------------------- parameter files


@pytest.mark.parametrize("doc, message", [
    ({"c_f": -3}, "c_f = -3 N s/m is outside its range (0, inf)"),
    ({"parameters": {"cd_in": {"value": 1.3, "stderr": 0.1}}},
     "cd_in = 1.3 is outside its range (0, 1]"),
    ({"model_parameters": {"c_f": 70.0}}, "'model_parameters' misses 59 parameter(s), "
                                          "first 'p_atm'"),
    ({"r1": 0.007}, "r2 > r1 does not hold: r2 = 0.006 m, r1 = 0.007 m"),
    ({"preset": "bench", "alpha_p": 0.5}, "alpha_p >= 1/gas_k does not hold"),
])
def test_parameter_file_values_out_of_range(tmp_path, doc, message):
    f = tmp_path / "p.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(EpvaError) as err:
        load_params_file(f, P)
    assert str(err.value).startswith(f"{f}: {message}")
    assert json.loads(f.read_text()) == doc  # the user's file is untouched


def test_params_file_preset(tmp_path):
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"preset": "exhaust", "c_f": 70.0}))
    assert params_file_preset(f) == "exhaust"
    assert float(load_params_file(f, P).c_f) == 70.0  # the "preset" key is not a parameter
    f.write_text(json.dumps({"c_f": 70.0}))
    assert params_file_preset(f) is None
    for bad in ("chapter9", 3):
        f.write_text(json.dumps({"preset": bad, "c_f": 70.0}))
        with pytest.raises(EpvaError, match=rf"^{f}: 'preset' {bad!r} is unknown; valid "
                                            "presets: chapter2, bench, exhaust$"):
            params_file_preset(f)
    with pytest.raises(EpvaError, match="no such file"):
        params_file_preset(tmp_path / "none.json")


def test_model_parameters_replace_every_leaf(tmp_path):
    """A complete ``model_parameters`` gives the same model whatever the base."""
    values = e.params_to_dict(e.default_params("exhaust"))
    f = tmp_path / "fit.json"
    f.write_text(json.dumps({"parameters": {"c_f": {"value": 1.0}}, "model_parameters": values}))
    for base in (e.default_params("chapter2"), P):
        assert e.params_to_dict(load_params_file(f, base)) == values


# ----------------------------------------------------------------- grid files

GRID = """[axes]
supply_psi = [30, 40]
{extra}
[fixed]
period_ms = 100
duty = 0.25
lag_ms = 5
"""


@pytest.mark.parametrize("extra, message", [
    ("c_f = [50, -3]", "[axes].c_f[1]: c_f = -3 N s/m is outside its range (0, inf)"),
    ("[params]\ncd_in = 1.5", "[params].cd_in: cd_in = 1.5 is outside its range (0, 1]"),
    ("[[variations]]\nname = 'soft'\nk_p = -1.0",
     "[[variations]] #1.k_p: k_p = -1 N/m is outside its range (0, inf)"),
])
def test_grid_file_parameter_out_of_range(tmp_path, extra, message):
    f = tmp_path / "grid.toml"
    f.write_text(GRID.format(extra=extra) if not extra.startswith("[") else
                 GRID.format(extra="") + extra + "\n")
    with pytest.raises(EpvaError) as err:
        e.load_grid(f)
    assert str(err.value) == f"{f}: {message}"


def test_grid_relations_and_invalid_operating_points(tmp_path):
    """A point whose parameters break a relation is an error naming the row; an
    impossible operating point stays an invalid row."""
    f = tmp_path / "grid.toml"
    f.write_text(GRID.format(extra="r1 = [5e-3, 7e-3]"))
    with pytest.raises(EpvaError, match=rf"^{f}: row 2 \(variation 'base'\): r2 > r1 does "
                                        "not hold: r2 = 0.006 m, r1 = 0.007 m"):
        expand(e.load_grid(f), P)
    f.write_text(GRID.format(extra="duty = [0.25, 1.5]").replace("duty = 0.25\n", ""))
    table = expand(e.load_grid(f), P)
    assert list(table.valid) == [True, False, True, False]
    assert "duty" in table.reason[1]


def test_cli_reports_bad_files_in_one_line(tmp_path, capsys):
    """The CLI prints the boundary's message as ``epvajax: error: ...`` and exits 2."""
    f = tmp_path / "grid.toml"
    f.write_text(GRID.format(extra="c_f = [-3]"))
    assert cli_main(["sweep", str(f), "--out", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err
    assert err == f"epvajax: error: {f}: [axes].c_f[0]: c_f = -3 N s/m is outside its range " \
                  "(0, inf)\n"
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"cd_out": 0.0}))
    assert cli_main(["simulate", "--params", str(p), "--supply-psi", "80", "--period-ms",
                     "24", "--duty", "0.25", "--lag-ms", "5"]) == 2
    assert capsys.readouterr().err == \
        f"epvajax: error: {p}: cd_out = 0 is outside its range (0, 1]\n"
