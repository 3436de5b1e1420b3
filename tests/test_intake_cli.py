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
