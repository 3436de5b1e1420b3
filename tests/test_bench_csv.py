"""The bench CSV format: round trip, cycle splitting, and every kind of bad input."""

import gzip
import hashlib
import json
import os

import numpy as np
import pytest

from epvajax import EpvaError, OperatingPoint, default_params, get_param
from epvajax.bench import (
    Recording,
    load_params_file,
    read_bench_csv,
    split_cycles,
    write_bench_csv,
)
from epvajax.units import P_ATM, PSI

DT = 40e-6
PERIOD_MS, DUTY, LAG_MS = 24.0, 0.25, 5.0
N_CYCLES = 3


def _recording(n_cycles=N_CYCLES, offset_samples=0, with_channels=True):
    """A hand-made 3-cycle recording at 25 kHz with a plausible lift bump."""
    n_per = int(round(PERIOD_MS * 1e-3 / DT))
    n = n_per * n_cycles + offset_samples
    t = np.arange(n) * DT
    k = np.arange(n) - offset_samples
    ph = np.mod(k, n_per)  # integer sample phase: edges exactly on samples
    started = k >= 0
    s1 = ((ph < int(DUTY * n_per)) & started).astype(float)
    lag = int(round(LAG_MS * 1e-3 / DT))
    s2 = (ph >= lag) & (ph < lag + int(DUTY * n_per)) & started
    phase = ph * DT
    lift = 9e-3 * np.clip(np.sin(np.pi * (phase - 2.5e-3) / 12e-3), 0, None) * (phase < 14.5e-3)
    lift = lift * started
    ch = {}
    if with_channels:
        ch = dict(
            supply=P_ATM + 80 * PSI + 100.0 * np.sin(2 * np.pi * t / 5e-3),
            sol1_current=2.0 * s1,
            sol2_current=2.0 * s2.astype(float),
        )
    return Recording(
        t=t,
        lift=lift,
        sol1_cmd=s1,
        sol2_cmd=s2.astype(float),
        cycle=split_cycles(s1),
        op=OperatingPoint(80.0, PERIOD_MS, DUTY, LAG_MS, oil_psi=90.0),
        **ch,
    )


@pytest.mark.parametrize("name", ["run.csv", "run.csv.gz"])
def test_round_trip(tmp_path, name):
    rec = _recording()
    p = tmp_path / name
    write_bench_csv(p, rec, {"synthetic": True, "provenance": "test"})
    back, meta = read_bench_csv(p)
    np.testing.assert_allclose(back.t, rec.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.lift, rec.lift, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(back.sol1_cmd, rec.sol1_cmd)
    np.testing.assert_array_equal(back.sol2_cmd, rec.sol2_cmd)
    np.testing.assert_array_equal(back.cycle, rec.cycle)
    np.testing.assert_allclose(back.supply, rec.supply, rtol=1e-12)
    np.testing.assert_allclose(back.sol1_current, rec.sol1_current)
    assert back.oil is None and back.chamber is None
    assert back.op == rec.op
    assert meta["synthetic"] is True and meta["provenance"] == "test"
    assert meta["cycles"] == N_CYCLES
    assert meta["sample_rate_hz"] == pytest.approx(25000.0)
    assert back.n_cycles == N_CYCLES
    assert [s.stop - s.start for s in back.cycle_slices()] == [600] * N_CYCLES
    if name.endswith(".gz"):
        with open(p, "rb") as f:
            assert f.read(2) == b"\x1f\x8b"


def test_rounding_to_resolution(tmp_path):
    rec = _recording()
    p = tmp_path / "r.csv"
    write_bench_csv(p, rec, lift_decimals=3, pressure_decimals=0)
    back, _ = read_bench_csv(p)
    assert np.max(np.abs(back.lift - rec.lift)) <= 0.5e-6 + 1e-15
    assert np.all(np.mod(np.round(back.lift * 1e6, 6), 1.0) == 0.0)  # whole micrometres
    assert np.max(np.abs(back.supply - rec.supply)) <= 0.5 + 1e-9


def test_minimal_bench_export_no_metadata(tmp_path):
    """What a 25 kHz bench would export: four columns plus supply, no metadata at all."""
    rec = _recording()
    lines = ["time_s,lift_mm,sol1_cmd,sol2_cmd,supply_pa"]
    for k in range(rec.n_samples):
        lines.append(
            f"{rec.t[k]:.5f},{rec.lift[k] * 1e3:.3f},{int(rec.sol1_cmd[k])},"
            f"{int(rec.sol2_cmd[k])},{rec.supply[k] - P_ATM:.0f}"
        )
    p = tmp_path / "bench.csv"
    p.write_text("\n".join(lines) + "\n")
    back, meta = read_bench_csv(p)
    assert back.op.period_ms == pytest.approx(PERIOD_MS)
    assert back.op.duty == pytest.approx(DUTY)
    assert back.op.lag_ms == pytest.approx(LAG_MS)
    assert back.op.supply_psi == pytest.approx(80.0, abs=0.01)
    assert meta["cycles"] == N_CYCLES


def test_split_long_recording_with_lead_in(tmp_path):
    """Samples before the first sol1 edge are cycle -1; 40 cycles split exactly."""
    rec = _recording(n_cycles=40, offset_samples=37)
    assert rec.cycle[:37].tolist() == [-1] * 37
    p = tmp_path / "long.csv.gz"
    write_bench_csv(p, rec)
    back, meta = read_bench_csv(p)
    assert back.n_cycles == 40 and meta["cycles"] == 40
    sl = back.cycle_slices()
    assert sl[0].start == 37 and all(s.stop - s.start == 600 for s in sl)


def test_sidecar_metadata(tmp_path):
    rec = _recording()
    p = tmp_path / "s.csv"
    write_bench_csv(p, rec)
    (tmp_path / "s.json").write_text(json.dumps({"valve": "intake #1", "period_ms": PERIOD_MS}))
    _, meta = read_bench_csv(p)
    assert meta["valve"] == "intake #1"
    (tmp_path / "s.json").write_text(json.dumps({"period_ms": 30.0}))
    with pytest.raises(EpvaError, match="s.json.*period_ms.*contradicts"):
        read_bench_csv(p)


# ---------------------------------------------------------------- bad input


def _good_text(tmp_path):
    p = tmp_path / "good.csv"
    write_bench_csv(p, _recording(with_channels=False), {"synthetic": True})
    return p.read_text()


def _mutate(text, fn):
    lines = text.splitlines()
    hdr = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    fn(lines, hdr)
    return "\n".join(lines) + "\n"


def _set_cell(lines, hdr, row, col, value):
    cells = lines[hdr + 1 + row].split(",")
    cells[col] = value
    lines[hdr + 1 + row] = ",".join(cells)


BAD = {
    "empty": (lambda t, p: "", "empty file"),
    "header only": (
        lambda t, p: _mutate(t, lambda ls, h: ls.__delitem__(slice(h + 1, None))),
        "header but no data rows",
    ),
    "misnamed column": (
        lambda t, p: t.replace("lift_mm", "lift"),
        r"unknown column 'lift' \(column 2\)",
    ),
    "nan": (
        lambda t, p: _mutate(t, lambda ls, h: _set_cell(ls, h, 10, 1, "nan")),
        r"line \d+, column 'lift_mm': value 'nan' is not finite",
    ),
    "inf": (
        lambda t, p: _mutate(t, lambda ls, h: _set_cell(ls, h, 11, 0, "inf")),
        r"line \d+, column 'time_s': value 'inf' is not finite",
    ),
    "text": (
        lambda t, p: _mutate(t, lambda ls, h: _set_cell(ls, h, 12, 1, "abc")),
        r"line \d+, column 'lift_mm': 'abc' is not a number",
    ),
    "blank line inside": (
        lambda t, p: _mutate(t, lambda ls, h: ls.__setitem__(h + 25, "")),
        r"line \d+ has 0 fields, the header has 5",
    ),
    "short row": (
        lambda t, p: _mutate(t, lambda ls, h: ls.__setitem__(h + 20, "0.1,2")),
        r"line \d+ has 2 fields, the header has 5",
    ),
    "time backwards": (
        lambda t, p: _mutate(t, lambda ls, h: _set_cell(ls, h, 30, 0, "0.0001")),
        r"line \d+, column 'time_s': time 0.0001 goes backwards",
    ),
    "time repeats": (
        lambda t, p: _mutate(
            t, lambda ls, h: _set_cell(ls, h, 31, 0, ls[h + 1 + 30].split(",")[0])
        ),
        r"line \d+, column 'time_s': time .* repeats",
    ),
    "lift in metres named mm": (
        lambda t, p: t.replace("lift_mm", "lift_m"),
        r"column 'lift_m': \S+ cannot be a valve lift .*lift_mm",
    ),
    "lift in mm named m": (
        lambda t, p: _mutate(
            t,
            lambda ls, h: [ls.__setitem__(k, _scale_lift(ls[k])) for k in range(h + 1, len(ls))],
        ),
        r"look like metres",
    ),
    "command not 0/1": (
        lambda t, p: _mutate(t, lambda ls, h: _set_cell(ls, h, 40, 2, "0.5")),
        r"line \d+, column 'sol1_cmd': '0.5' is not 0 or 1",
    ),
    "metadata period contradicts": (
        lambda t, p: t.replace("# period_ms: 24.0", "# period_ms: 100.0"),
        r"metadata period_ms = 100 ms contradicts the sol1_cmd period in the data \(24 ms\)",
    ),
    "metadata lag contradicts": (
        lambda t, p: t.replace("# lag_ms: 5.0", "# lag_ms: 3.0"),
        r"metadata lag_ms = 3 ms contradicts",
    ),
    "metadata cycles contradicts": (
        lambda t, p: t.replace("# cycles: 3", "# cycles: 200"),
        r"metadata cycles = 200 contradicts the data \(3 cycles",
    ),
    "metadata sample rate contradicts": (
        lambda t, p: t.replace("# sample_rate_hz: 25000.0", "# sample_rate_hz: 1000"),
        r"sample_rate_hz = 1000 contradicts time_s",
    ),
    "metadata not a number": (
        lambda t, p: t.replace("# supply_psi: 80.0", '# supply_psi: "eighty"'),
        r"metadata 'supply_psi' must be a finite number",
    ),
    "no supply": (
        lambda t, p: t.replace("# supply_psi: 80.0\n", ""),
        r"no supply pressure",
    ),
}


def _scale_lift(line):
    c = line.split(",")
    c[1] = f"{float(c[1]) * 1e-3:.6f}"
    return ",".join(c)


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_rejected_one_line_file_untouched(tmp_path, case):
    make, pattern = BAD[case]
    text = make(_good_text(tmp_path), tmp_path)
    p = tmp_path / "bad.csv"
    p.write_text(text)
    digest = hashlib.sha256(p.read_bytes()).hexdigest()
    mtime = os.stat(p).st_mtime_ns
    with pytest.raises(EpvaError) as ei:
        read_bench_csv(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(str(p) + ": "), msg
    assert pattern.lower() in msg.lower() or __import__("re").search(pattern, msg), msg
    assert hashlib.sha256(p.read_bytes()).hexdigest() == digest
    assert os.stat(p).st_mtime_ns == mtime
    assert sorted(os.listdir(tmp_path)) == ["bad.csv", "good.csv"]


def test_missing_required_column(tmp_path):
    text = _good_text(tmp_path)
    lines = text.splitlines()
    out = []
    for line in lines:
        if line.startswith("#"):
            out.append(line)
        else:
            c = line.split(",")
            out.append(",".join(c[:3] + c[4:]))  # drop sol2_cmd (column 4)
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(out) + "\n")
    with pytest.raises(EpvaError, match=r"bad.csv: missing required column 'sol2_cmd'"):
        read_bench_csv(p)
    out = [
        line if line.startswith("#") else ",".join(line.split(",")[:1] + line.split(",")[2:])
        for line in lines
    ]
    p.write_text("\n".join(out) + "\n")
    with pytest.raises(EpvaError, match=r"missing required column 'lift_m' or 'lift_mm'"):
        read_bench_csv(p)


def test_binary_directory_missing_gzip(tmp_path):
    b = tmp_path / "b.csv"
    b.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(EpvaError, match=r"b.csv: binary file"):
        read_bench_csv(b)
    png = tmp_path / "img.csv"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\xff\xfe" * 50)
    with pytest.raises(EpvaError, match=r"img.csv: binary file"):
        read_bench_csv(png)
    with pytest.raises(EpvaError, match=r"is a directory"):
        read_bench_csv(tmp_path)
    with pytest.raises(EpvaError, match=r"nope.csv: no such file"):
        read_bench_csv(tmp_path / "nope.csv")
    g = tmp_path / "g.csv.gz"
    g.write_bytes(gzip.compress(b"time_s,lift_mm,sol1_cmd,sol2_cmd\n")[:-6])
    with pytest.raises(EpvaError, match=r"g.csv.gz: damaged gzip"):
        read_bench_csv(g)
    h = tmp_path / "h.csv.gz"
    h.write_text("time_s,lift_mm\n")
    with pytest.raises(EpvaError, match=r"h.csv.gz: named .gz but is not gzip"):
        read_bench_csv(h)


def test_cycle_column_must_agree(tmp_path):
    text = _good_text(tmp_path)

    def shift(ls, h):
        _set_cell(ls, h, 100, 4, "1")  # sample 100 is inside cycle 0

    p = tmp_path / "c.csv"
    p.write_text(_mutate(text, shift))
    with pytest.raises(EpvaError, match=r"column 'cycle': cycle 1 does not start at a rising edge"):
        read_bench_csv(p)


def test_atomic_write_leaves_no_temp(tmp_path):
    rec = _recording()
    p = tmp_path / "a.csv"
    write_bench_csv(p, rec)
    write_bench_csv(p, rec)  # overwrite
    assert os.listdir(tmp_path) == ["a.csv"]


# ---------------------------------------------------------------- parameter files


def test_load_params_file(tmp_path):
    base = default_params("bench")
    f = tmp_path / "fit.json"
    f.write_text(json.dumps({"parameters": {
        "c_f": {"value": 71.5, "stderr": 1.0, "ci95": [69.5, 73.5]},
        "nuisance.run.offset": {"value": 1e-5},
    }, "converged": True}))
    p = load_params_file(f, base)
    assert float(get_param(p, "c_f")) == 71.5
    assert float(get_param(p, "cd_in")) == float(get_param(base, "cd_in"))
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps({"cd_in": 0.7, "alpha_p": 0.95}))
    p = load_params_file(flat, base)
    assert float(p.cd_in) == 0.7 and float(p.alpha_p) == 0.95


@pytest.mark.parametrize(
    "content, pattern",
    [
        ("{", r"not valid JSON \(line 1"),
        ("[1, 2]", "expected a JSON object"),
        ('{"c_ff": 1}', "unknown parameter 'c_ff'"),
        ('{"c_f": "abc"}', "'c_f': value 'abc' is not a number"),
        ('{"c_f": NaN}', "'c_f': value nan is not finite"),
        ('{"parameters": {"c_f": {"stderr": 1}}}', "'c_f' has no 'value'"),
        ("{}", "no parameters"),
    ],
)
def test_load_params_file_bad(tmp_path, content, pattern):
    f = tmp_path / "p.json"
    f.write_text(content)
    with pytest.raises(EpvaError, match=pattern) as ei:
        load_params_file(f, default_params())
    assert str(ei.value).startswith(str(f))
    with pytest.raises(EpvaError, match="no such file"):
        load_params_file(tmp_path / "none.json", default_params())


def test_numeric_reader_equals_cell_reader(tmp_path):
    """The fast reader of all-number rows (NumPy's) gives the same doubles as the cell by
    cell one, over number spellings a bench export may use; a quoted cell, which it
    declines, is read by the cell reader."""
    from epvajax.bench._csv import _numeric_columns, _read_cells

    header = ["a", "b", "c"]
    body = [" 1.5,+2,1e-3", ".5,-0.0,3.000000000000001", "1E+2, 7 ,0.1", "", ""]
    fast = _numeric_columns(header, body)
    slow = _read_cells("x.csv", header, body, 2)
    for h in header:
        ref = np.asarray(slow[h], dtype=np.float64)
        assert np.array_equal(fast[h], ref) and fast[h].tobytes() == ref.tobytes(), h
    assert _numeric_columns(header, ['"1",2,3']) is None
    assert _numeric_columns(header, ["1,2,3", "", "4,5,6"]) is None
    assert _numeric_columns(header, ["1,2"]) is None
    text = _good_text(tmp_path)
    quoted = _mutate(text, lambda ls, h: _set_cell(ls, h, 5, 1, '"0.5"'))
    (tmp_path / "q.csv").write_text(quoted)
    r_q, _ = read_bench_csv(tmp_path / "q.csv")
    r_0, _ = read_bench_csv(tmp_path / "good.csv")
    assert r_q.lift[5] == 0.5e-3 and np.array_equal(np.delete(r_q.lift, 5), np.delete(r_0.lift, 5))
