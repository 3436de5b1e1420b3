"""`epvajax control intake`: JSON shape, switch and tracking; bad input in one line."""

import json

import pytest

from epvajax.cli import main


def test_control_intake_rejects_bad_input(capsys):
    for argv in (
        ["control", "intake", "--reference", "9,x"],
        ["control", "intake", "--reference", "9", "--duty", "1.5"],
        ["control", "intake", "--cycles-per-step", "0"],
        ["control", "intake", "--set", "nope=1"],
        ["control", "intake", "--plot", "/nonexistent/dir/x.png"],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("epvajax: error:"), err


@pytest.mark.slow
def test_control_intake_level_two_json(capsys, tmp_path):
    plot = tmp_path / "run.png"
    rc = main(["control", "intake", "--plant", "level_two", "--reference", "9,6",
               "--cycles-per-step", "3", "--set", "c_f1=80", "--set", "c_f2=85",
               "--json", "--plot", str(plot)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    sw = out["switch_cycle"]
    assert sw is not None and sw < 12
    rows = out["cycles"]
    assert len(rows) == sw - 1 + 2 * 3
    assert rows[0]["cycle"] == 1 and rows[0]["mode"] == "open"
    assert rows[sw - 1]["mode"] == "closed" and rows[sw - 1]["reference_mm"] == 9.0
    for key in ("peak_lift_mm", "measured_peak_lift_mm", "opening_ms", "closing_ms", "c_f1",
                "c_f2", "delta1_hat_ms", "delta2_ms"):
        assert key in rows[0]
    # tracking in one cycle at each new reference, 6 mm from the second step on
    steps = out["summary"]["steps"]
    assert [s["reference_mm"] for s in steps] == [9.0, 6.0]
    assert all(s["in_one_cycle"] for s in steps)
    assert abs(rows[-1]["peak_lift_mm"] - 6.0) < 0.05
    assert plot.stat().st_size > 1000


def test_control_intake_head_rejects_bad_supply(capsys):
    """The head's supply options: out of range, not finite, on another plant, an
    upstream pressure at or below the set point: one line each, exit 2."""
    for argv, word in (
        (["--plant", "head", "--plenum-l", "0"], "--plenum-l"),
        (["--plant", "head", "--plenum-l", "nan"], "--plenum-l"),
        (["--plant", "head", "--regulator-tau-ms", "-2"], "--regulator-tau-ms"),
        (["--plant", "head", "--regulator-band-psi", "0"], "--regulator-band-psi"),
        (["--plant", "head", "--upstream-psi", "80"], "--upstream-psi"),
        (["--plant", "level_one", "--plenum-l", "1"], "--plant head only"),
    ):
        assert main(["control", "intake", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], (argv, err)


def test_control_intake_head_passes_its_supply(capsys, monkeypatch):
    """``--plant head`` hands intake_run the head plant and the Supply of the options in SI
    (set point at --supply-psi), the bench variation without its white plenum term and
    the estimator's reduced level-one model; the run's meta records the supply."""
    import jax.numpy as jnp

    import epvajax.cli._control as ctl
    from epvajax.intake import Variation
    from epvajax.units import P_ATM, PSI

    seen = {}

    def fake_run(params, **kw):
        seen.update(kw)
        return dict(switch_cycle=None, meta={}, cycles=[], summary={}), {}

    monkeypatch.setattr(ctl, "intake_run", fake_run)
    monkeypatch.setattr(ctl, "level_one_model", lambda *a: ("model", {"rms": 0.0}))
    monkeypatch.setattr(ctl, "level_one_settings", lambda info, **kw: ctl.IntakeSettings())
    monkeypatch.setattr(ctl, "calibrate_variation", lambda *a, **k: (
        Variation(plenum_sigma=jnp.float64(1000.0), supply_sigma=jnp.float64(500.0)), {}))
    rc = main(["control", "intake", "--plant", "head", "--rpm", "5000", "--supply-psi", "70",
               "--plenum-l", "2", "--upstream-psi", "110", "--regulator-tau-ms", "50",
               "--regulator-band-psi", "4", "--json"])
    assert rc == 0
    sup = seen["supply"]
    assert seen["plant"] == "head" and seen["model"] == "model"
    assert abs(float(sup.volume) - 2e-3) < 1e-15
    assert abs(float(sup.set_point) - (P_ATM + 70 * PSI)) < 1e-6
    assert abs(float(sup.upstream) - (P_ATM + 110 * PSI)) < 1e-6
    assert abs(float(sup.reg_tau) - 0.05) < 1e-15 and abs(float(sup.band) - 4 * PSI) < 1e-9
    assert float(seen["variation"].plenum_sigma) == 0.0
    assert float(seen["variation"].supply_sigma) == 500.0
    meta = json.loads(capsys.readouterr().out)["meta"]
    assert meta["supply"]["plenum_l"] == 2.0 and meta["plenum_sigma_removed"] is True
    # 4 times the default plenum and a 4/5 band: the recovery time scales as V * band
    assert meta["supply"]["recovery_time_ms"] > 15.0
