"""Recordings from anywhere: dSPACE MAT (v5, v7.3), ASAM MDF and foreign CSV files, channel
maps, and the one validating constructor they all go through.

Every format is written here with a real writer (``scipy.io.savemat``, ``h5py`` with the
MATLAB 7.3 header, ``asammdf``'s MDF writer, plain text) from one small hand-made
recording (2 cycles at 25 kHz), read back, and compared with the same recording read from
the bench CSV; then every kind of bad input, per format, must be one line naming the file
and the channel, with the file untouched and nothing written.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys

import numpy as np
import pytest

from epvajax import EpvaError
from epvajax.bench import (
    ChannelMap,
    Recording,
    read_bench_csv,
    read_channel_map,
    read_recording,
    recording_from_arrays,
    write_bench_csv,
)
from epvajax.units import P_ATM, PSI

h5py = pytest.importorskip("h5py")
scipy_io = pytest.importorskip("scipy.io")
asammdf = pytest.importorskip("asammdf")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT = 40e-6
N_PER = 600  # 24 ms at 25 kHz
N_CYCLES = 2
FORMATS = ("mat5", "mat73", "mdf", "csv")
BINARY = ("mat5", "mat73", "mdf")
SUFFIX = {"mat5": ".mat", "mat73": ".mat", "mdf": ".mf4", "csv": ".csv"}


# ----------------------------------------------------------------------------- writers


_MAT_FIELDS = [("Name", "O"), ("Type", "O"), ("Data", "O"), ("Unit", "O")]


def write_mat_v5(path, axis, channels, *, var="Measurement_1", drop_field=None):
    """A dSPACE ControlDesk export: one struct, X = the time axis, Y = the channels."""
    fields = [f for f in _MAT_FIELDS if f[0] != drop_field]
    x = np.zeros((1, 1), dtype=_MAT_FIELDS)
    x[0, 0] = (axis[0], "Time", np.asarray(axis[1])[None, :], axis[2])
    y = np.zeros((1, len(channels)), dtype=fields)
    for k, (name, data, unit) in enumerate(channels):
        row = {"Name": name, "Type": "Signal", "Data": np.asarray(data)[None, :], "Unit": unit}
        y[0, k] = tuple(row[f] for f, _ in fields)
    scipy_io.savemat(path, {var: {"X": x, "Y": y, "Description": "epvajax test"}},
                     do_compression=True)


def _h5_char(parent, name, text):
    if not text:  # MATLAB's empty char: the dimensions, flagged empty
        ds = parent.create_dataset(name, data=np.array([0, 0], dtype=np.uint64))
        ds.attrs["MATLAB_empty"] = np.uint8(1)
    else:
        codes = np.array([ord(c) for c in text], dtype=np.uint16).reshape(-1, 1)
        ds = parent.create_dataset(name, data=codes)
        ds.attrs["MATLAB_int_decode"] = np.int32(2)
    ds.attrs["MATLAB_class"] = np.bytes_("char")
    return ds


def _h5_double(parent, name, x):
    ds = parent.create_dataset(name, data=np.asarray(x, dtype=np.float64).reshape(-1, 1))
    ds.attrs["MATLAB_class"] = np.bytes_("double")
    return ds


def write_mat_v73(path, axis, channels, *, var="Measurement_1", drop_field=None):
    """The same layout as MATLAB 7.3 writes it: HDF5 after a 512-byte header; the 1x1 struct
    X a group, the struct array Y a group of object-reference datasets into ``#refs#``."""
    with h5py.File(path, "w", userblock_size=512) as f:
        refs = f.create_group("#refs#")
        g = f.create_group(var)
        g.attrs["MATLAB_class"] = np.bytes_("struct")
        x = g.create_group("X")
        x.attrs["MATLAB_class"] = np.bytes_("struct")
        _h5_char(x, "Name", axis[0])
        _h5_double(x, "Data", axis[1])
        _h5_char(x, "Unit", axis[2])
        y = g.create_group("Y")
        y.attrs["MATLAB_class"] = np.bytes_("struct")
        for field in ("Name", "Data", "Unit"):
            if field == drop_field:
                continue
            out = []
            for k, (name, data, unit) in enumerate(channels):
                key = f"{field}{k}"
                ds = (_h5_double(refs, key, data) if field == "Data"
                      else _h5_char(refs, key, name if field == "Name" else unit))
                out.append(ds.ref)
            y.create_dataset(field, data=np.array(out, dtype=h5py.ref_dtype).reshape(-1, 1))
        _h5_char(g, "Description", "epvajax test")
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Dec 17 00:00:00 2026 " \
             b"HDF5 schema 1.00 ."
    with open(path, "r+b") as f:
        f.write(header.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM")


def write_mdf(path, groups):
    """An MDF 4.10 file, one channel group per ``(times, channels)``."""
    mdf = asammdf.MDF(version="4.10")
    for t, channels in groups:
        mdf.append([asammdf.Signal(np.asarray(d), np.asarray(t), name=n, unit=u)
                    for n, d, u in channels])
    mdf.save(path, overwrite=True)
    mdf.close()


def write_csv(path, axis, channels):
    names = [axis[0]] + [n for n, _, _ in channels]
    cols = [np.asarray(axis[1])] + [np.asarray(d) for _, d, _ in channels]
    lines = [",".join(names)]
    lines += [",".join(repr(float(c[k])) for c in cols) for k in range(cols[0].size)]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def write(fmt, path, axis, channels, **kw):
    """Write ``channels`` (``(name, values, unit)``) on the time ``axis`` (``(name, values,
    unit)``) as ``fmt``."""
    if fmt == "mat5":
        write_mat_v5(path, axis, channels, **kw)
    elif fmt == "mat73":
        write_mat_v73(path, axis, channels, **kw)
    elif fmt == "mdf":
        write_mdf(path, [(axis[1], channels)])
    else:
        write_csv(path, axis, channels)
    return str(path)


# ----------------------------------------------------------------------------- the data


def _arrays():
    """A hand-made 2-cycle recording, SI: commands on whole samples, a lift bump, 80 psi
    supply with ripple, currents."""
    n = N_PER * N_CYCLES
    t = np.arange(n) * DT
    ph = np.arange(n) % N_PER
    s1 = (ph < 150).astype(float)
    s2 = ((ph >= 125) & (ph < 275)).astype(float)
    phase = ph * DT
    lift = 9e-3 * np.clip(np.sin(np.pi * (phase - 2.5e-3) / 12e-3), 0, None) * (phase < 14.5e-3)
    lift = np.round(lift * 1e6) * 1e-6  # whole micrometres
    supply = P_ATM + 80 * PSI + np.round(100.0 * np.sin(2 * np.pi * t / 5e-3))
    return dict(t=t, lift=lift, sol1_cmd=s1, sol2_cmd=s2, sol1_current=2.0 * s1,
                sol2_current=2.0 * s2, supply=supply)


META = {"supply_psi": 80.0, "oil_psi": 90.0}


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The recording as the bench CSV gives it (written and read back)."""
    a = _arrays()
    rec, _ = recording_from_arrays(a["t"], a["lift"], a["sol1_cmd"], a["sol2_cmd"],
                                   source="ref", metadata=META, sol1_current=a["sol1_current"],
                                   sol2_current=a["sol2_current"], supply=a["supply"])
    p = tmp_path_factory.mktemp("ref") / "ref.csv"
    write_bench_csv(p, rec)
    return read_bench_csv(p)[0]


def foreign(rec: Recording, extra=True):
    """The recording's channels under other names and units: lift in um, commands 0/5 V,
    currents mA, supply bar gauge, and an extra oil temperature channel."""
    ch = [
        ("Hub", rec.lift * 1e6, "um"),
        ("SV1", rec.sol1_cmd * 5.0, "V"),
        ("SV2", rec.sol2_cmd * 5.0, "V"),
        ("I_SV1", rec.sol1_current * 1e3, "mA"),
        ("I_SV2", rec.sol2_current * 1e3, "mA"),
        ("p_Versorgung", (rec.supply - P_ATM) / 1e5, "bar"),
    ]
    if extra:
        ch.append(("T_Oel", np.full(rec.n_samples, 60.0), "degC"))
    return ch


def conventional(rec: Recording, extra=True):
    """The recording's channels named as the bench CSV's columns."""
    ch = [
        ("lift_mm", rec.lift / 1e-3, "mm"),  # as write_bench_csv does: exact round trip
        ("sol1_cmd", rec.sol1_cmd, ""),
        ("sol2_cmd", rec.sol2_cmd, ""),
        ("sol1_current_a", rec.sol1_current, "A"),
        ("sol2_current_a", rec.sol2_current, "A"),
        ("supply_pa", rec.supply - P_ATM, "Pa"),
    ]
    if extra:
        ch.append(("T_Oel", np.full(rec.n_samples, 60.0), "degC"))
    return ch


MAP = """\
# channel map of the test bench (docs/FORMATS.md)
[lift]
channel = "Hub"
unit = "um"

[sol1_cmd]
channel = "SV1"
unit = "V"
threshold = 2.5

[sol2_cmd]
channel = "SV2"
unit = "V"
threshold = 2.5

[sol1_current]
channel = "I_SV1"
unit = "mA"

[sol2_current]
channel = "I_SV2"
unit = "mA"

[supply]
channel = "p_Versorgung"
unit = "bar"
reference = "gauge"

[metadata]
supply_psi = 80.0
oil_psi = 90.0
preset = "bench"
"""

CSV_TIME = '\n[time]\nchannel = "Zeit"\nunit = "ms"\n'


def write_map(tmp_path, fmt, text=MAP):
    p = tmp_path / "map.toml"
    p.write_text(text + (CSV_TIME if fmt == "csv" else ""))
    return str(p)


def axis_of(fmt, rec):
    return ("Zeit", rec.t * 1e3, "ms") if fmt == "csv" else ("Zeit", rec.t, "s")


def assert_same(rec, ref, exact):
    fields = ("t", "lift", "sol1_cmd", "sol2_cmd", "cycle", "sol1_current", "sol2_current",
              "supply")
    for f in fields:
        a, b = getattr(rec, f), getattr(ref, f)
        if exact or f in ("sol1_cmd", "sol2_cmd", "cycle"):
            np.testing.assert_array_equal(a, b, err_msg=f)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-18, err_msg=f)
    assert rec.oil is None and rec.chamber is None and rec.cylinder is None
    assert rec.op == ref.op


# ----------------------------------------------------------------------------- reading


@pytest.mark.parametrize("fmt", FORMATS)
def test_foreign_names_with_a_map_read_as_the_csv(tmp_path, ref, fmt, capsys):
    path = write(fmt, tmp_path / f"run{SUFFIX[fmt]}", axis_of(fmt, ref), foreign(ref))
    rec, meta = read_recording(path, channels=write_map(tmp_path, fmt))
    assert_same(rec, ref, exact=False)
    assert rec.source == path
    assert meta["preset"] == "bench" and meta["cycles"] == N_CYCLES
    assert meta["lift_column"] == "Hub"
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"epvajax: {path}: ignoring 1 {'column' if fmt == 'csv' else 'channel'} "
                   "not in the channel map: T_Oel"]


@pytest.mark.parametrize("fmt", BINARY)
def test_csv_names_need_no_map(tmp_path, ref, fmt, capsys):
    """Channels named as the CSV's columns: no map; the metadata from a JSON sidecar; the
    values exactly the CSV's."""
    path = write(fmt, tmp_path / f"run{SUFFIX[fmt]}", ("time", ref.t, "s"), conventional(ref))
    (tmp_path / "run.json").write_text(json.dumps(META))
    rec, meta = read_recording(path)
    assert_same(rec, ref, exact=fmt != "csv")
    assert meta["lift_column"] == "lift_mm" and meta["oil_psi"] == 90.0
    assert "ignoring 1 channel not named as bench CSV columns: T_Oel" in capsys.readouterr().err


def test_mdf_resamples_onto_the_lift_master(tmp_path, ref, capsys):
    """A supply channel at a fifth of the rate, in its own channel group: resampled
    (linearly) onto the lift's time base, and said so."""
    ch = conventional(ref, extra=False)
    slow_t = ref.t[::5]
    supply = ("supply_pa", (ref.supply - P_ATM)[::5], "Pa")
    path = str(tmp_path / "two.mf4")
    write_mdf(path, [(ref.t, ch[:5]), (slow_t, [supply])])
    (tmp_path / "two.json").write_text(json.dumps(META))
    rec, meta = read_recording(path)
    keep = ref.t <= slow_t[-1]
    np.testing.assert_array_equal(rec.t, ref.t[keep])
    np.testing.assert_array_equal(rec.lift, ref.lift[keep])
    np.testing.assert_array_equal(rec.sol2_cmd, ref.sol2_cmd[keep])
    np.testing.assert_allclose(rec.supply, np.interp(ref.t[keep], slow_t, ref.supply[::5]),
                               rtol=1e-14)
    assert meta["resampled_onto"] == "lift_mm"
    err = capsys.readouterr().err
    assert "resampled supply_pa onto the time base of lift channel 'lift_mm'" in err


def test_units_offsets_and_absolute_pressure(tmp_path, ref):
    """inch lift with an offset; absolute kPa; a sample rate instead of a time channel."""
    text = """
[time]
sample_rate_hz = 25000
[lift]
channel = "x_in"
unit = "in"
scale = 2.0
offset = -0.5
[sol1_cmd]
channel = "c1"
[sol2_cmd]
channel = "c2"
[supply]
channel = "p"
unit = "kPa"
reference = "absolute"
"""
    m = tmp_path / "m.toml"
    m.write_text(text)
    ch = [("x_in", (ref.lift / 0.0254 + 0.5) / 2.0, ""), ("c1", ref.sol1_cmd, ""),
          ("c2", ref.sol2_cmd, ""), ("p", ref.supply / 1e3, "")]
    path = tmp_path / "u.csv"
    lines = ["x_in,c1,c2,p,note"] + [",".join(repr(float(c[1][k])) for c in ch) + ",ok"
                                     for k in range(ref.n_samples)]  # an unused text column
    path.write_text("\n".join(lines) + "\n")
    rec, meta = read_recording(path, channels=m)
    np.testing.assert_allclose(rec.t, np.arange(ref.n_samples) / 25000.0, rtol=0, atol=0)
    np.testing.assert_allclose(rec.lift, ref.lift, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rec.supply, ref.supply, rtol=1e-14)
    assert rec.op.supply_psi == pytest.approx(80.0, abs=0.01)
    assert meta["lift_column"] == "x_in"


def test_magic_bytes_decide_an_unknown_suffix(tmp_path, ref):
    write("mdf", tmp_path / "run.mf4", ("t", ref.t, "s"), conventional(ref, False))
    path = tmp_path / "run.dat"
    os.rename(tmp_path / "run.mf4", path)
    (tmp_path / "run.dat.json").write_text(json.dumps(META))
    assert_same(read_recording(path)[0], ref, exact=True)
    m5 = write("mat5", tmp_path / "export", ("t", ref.t, "s"), conventional(ref, False))
    (tmp_path / "export.json").write_text(json.dumps(META))
    assert_same(read_recording(m5)[0], ref, exact=True)


def test_shipped_example_map_is_valid():
    cm = read_channel_map(os.path.join(ROOT, "data", "channels_example.toml"))
    assert isinstance(cm, ChannelMap)
    assert {"lift", "sol1_cmd", "sol2_cmd", "supply"} <= set(cm.specs)
    assert cm.specs["lift"].unit in ("m", "mm", "um", "in")


# ----------------------------------------------------------------------------- the constructor


def test_recording_from_arrays_names_sample_and_channel(ref):
    a = _arrays()
    rec, meta = recording_from_arrays(a["t"], a["lift"], a["sol1_cmd"], a["sol2_cmd"],
                                      source="script", metadata=META, supply=a["supply"])
    assert rec.op == ref.op and meta["cycles"] == N_CYCLES and rec.sol1_current is None
    cases = [
        (dict(lift=np.where(np.arange(a["t"].size) == 7, np.nan, a["lift"])),
         "script: sample 7, channel 'lift': value 'nan' is not finite"),
        (dict(t=np.where(np.arange(a["t"].size) == 9, a["t"][3], a["t"])),
         "script: sample 9, channel 't': time 0.00012 s goes backwards"),
        (dict(sol2_cmd=np.where(np.arange(a["t"].size) == 11, 0.5, a["sol2_cmd"])),
         "script: sample 11, channel 'sol2_cmd': '0.5' is not 0 or 1"),
        (dict(lift=a["lift"] * 1e3),
         "script: sample 63, channel 'lift': 0.047 cannot be a valve lift (|lift| > 30 mm)"),
        (dict(supply=a["supply"][:-1]), "script: channel 'supply' has 1199 samples"),
    ]
    for change, msg in cases:
        kw = {**{k: a[k] for k in ("t", "lift", "sol1_cmd", "sol2_cmd", "supply")}, **change}
        with pytest.raises(EpvaError) as ei:
            recording_from_arrays(kw.pop("t"), kw.pop("lift"), kw.pop("sol1_cmd"),
                                  kw.pop("sol2_cmd"), source="script", metadata=META, **kw)
        assert str(ei.value).startswith(msg), str(ei.value)
    with pytest.raises(EpvaError, match=r"script: channel 'lift': largest \|lift\| is 0.009 mm; "
                       r"the values look like a larger unit"):
        recording_from_arrays(a["t"], a["lift"] * 1e-3, a["sol1_cmd"], a["sol2_cmd"],
                              source="script", metadata=META, lift_unit="mm")
    with pytest.raises(TypeError, match="unknown channel 'pressure'"):
        recording_from_arrays(a["t"], a["lift"], a["sol1_cmd"], a["sol2_cmd"], source="s",
                              pressure=a["supply"])


# ----------------------------------------------------------------------------- bad input


def _untouched(tmp_path):
    """A snapshot of the folder: names and contents."""
    return {p: hashlib.sha256((tmp_path / p).read_bytes()).hexdigest()
            for p in sorted(os.listdir(tmp_path))}


def _one_line(exc_info, start):
    msg = str(exc_info.value)
    assert "\n" not in msg and msg.startswith(start + ": "), msg
    return msg


def _lift_index(channels):
    return next(i for i, c in enumerate(channels) if c[0] == "Hub")


def _bad_file(fmt, case, tmp_path, rec):
    """Write a file with one defect; the pattern its message must match, and where the
    message starts (the file or the map)."""
    ch = foreign(rec)
    axis = axis_of(fmt, rec)
    path = str(tmp_path / f"bad{SUFFIX[fmt]}")
    tname = {"csv": "column 'Zeit'", "mdf": "channel 'time'"}.get(fmt, "channel 'Zeit'")
    at = (lambda k: f"line {k + 2}") if fmt == "csv" else (lambda k: f"sample {k}")
    lift = "column 'Hub'" if fmt == "csv" else "channel 'Hub'"
    if case == "unmapped channel":
        del ch[_lift_index(ch)]
        write(fmt, path, axis, ch)
        return path, "map", (r"\[lift\] channel 'Hub' is not a (channel|column) of "
                             + re.escape(path))
    if case == "wrong unit":
        ch[_lift_index(ch)] = ("Hub", rec.lift * 1e3, "mm")
        write(fmt, path, axis, ch)
        return path, "file", (r"channel 'Hub' has unit 'mm' in the file; expected 'um' "
                              r"\(.*map.toml \[lift\]\)")
    if case == "time backwards":
        t = axis[1].copy()
        t[300] = t[100]
        write(fmt, path, (axis[0], t, axis[2]), ch)
        return path, "file", rf"{at(300)}, {tname}: time 0?\.?0?04( s)? goes backwards"
    if case == "not finite":
        ch[_lift_index(ch)] = ("Hub", np.where(np.arange(rec.n_samples) == 40, np.inf,
                                               rec.lift * 1e6), "um")
        write(fmt, path, axis, ch)
        return path, "file", rf"{at(40)}, {lift}: value 'inf' is not finite"
    if case == "truncated":
        write(fmt, path, axis, ch)
        data = open(path, "rb").read()
        cut = data.index(b",", len(data) // 2) if fmt == "csv" else len(data) // 2
        with open(path, "wb") as f:
            f.write(data[:cut])
        pattern = r"line \d+ has \d+ fields" if fmt == "csv" else r"damaged or truncated"
        return path, "file", pattern
    if case == "missing channel (no map)":
        conv = [c for c in conventional(rec, extra=fmt != "csv") if c[0] != "sol2_cmd"]
        write(fmt, path, ("time_s", rec.t, "s"), conv)
        what = "column" if fmt == "csv" else "channel"
        return path, "file", rf"missing required {what} 'sol2_cmd'"
    raise AssertionError(case)


CASES = ("unmapped channel", "wrong unit", "time backwards", "not finite", "truncated",
         "missing channel (no map)")


@pytest.mark.parametrize("fmt, case", [(f, c) for f in FORMATS for c in CASES
                                       if not (f == "csv" and c == "wrong unit")])
def test_bad_input_one_line_naming_file_and_channel(tmp_path, ref, fmt, case):
    """(A CSV states no units: its "wrong unit" is a misnamed column, test_bench_csv.py.)"""
    mapped = case != "missing channel (no map)"
    m = write_map(tmp_path, fmt) if mapped else None
    path, where, pattern = _bad_file(fmt, case, tmp_path, ref)
    before = _untouched(tmp_path)
    with pytest.raises(EpvaError) as ei:
        read_recording(path, channels=m)
    msg = _one_line(ei, m if where == "map" else path)
    assert re.search(pattern, msg), msg
    assert _untouched(tmp_path) == before


@pytest.mark.parametrize("fmt", ("mat5", "mat73"))
def test_wrong_struct_layout(tmp_path, ref, fmt):
    ch = conventional(ref, extra=False)
    p = str(tmp_path / "a.mat")
    write(fmt, p, ("time", ref.t, "s"), ch, drop_field="Data")
    with pytest.raises(EpvaError) as ei:
        read_recording(p)
    assert "wrong struct layout" in _one_line(ei, p)
    assert "Y(1) has no field 'Data'" in str(ei.value)
    if fmt == "mat5":  # two measurements in one file; no struct at all
        scipy_io.savemat(p, {"a": {"X": 1, "Y": 2}, "b": {"X": 1, "Y": 2}})
        with pytest.raises(EpvaError, match=r"several \(variables a, b\): export one per file"):
            read_recording(p)
        scipy_io.savemat(p, {"lift": ref.lift})
        with pytest.raises(EpvaError, match=r"no such struct among the variables \(lift\)"):
            read_recording(p)
    else:
        with open(p, "r+b") as f:
            f.write(b"NOT A MATLAB HEADER")
            f.seek(512)
            f.write(b"garbage!")
        with pytest.raises(EpvaError, match=r"a.mat: not a MAT-file"):
            read_recording(p)


def test_thresholded_command_keeps_a_nan(tmp_path, ref):
    """A 0/5 V command with a NaN is an error at its line, not an 'off' sample."""
    ch = foreign(ref)
    ch[1] = ("SV1", np.where(np.arange(ref.n_samples) == 5, np.nan, ref.sol1_cmd * 5.0), "V")
    p = write("csv", tmp_path / "f.csv", axis_of("csv", ref), ch)
    with pytest.raises(EpvaError, match=r"f.csv: line 7, column 'SV1': value 'nan' is not finite"):
        read_recording(p, channels=write_map(tmp_path, "csv"))


def test_csv_unknown_column_without_a_map_suggests_one(tmp_path, ref):
    p = write("csv", tmp_path / "f.csv", ("time_s", ref.t, "s"), conventional(ref))
    with pytest.raises(EpvaError) as ei:
        read_recording(p)
    msg = _one_line(ei, p)
    assert "unknown column 'T_Oel' (column 8)" in msg and "--channels MAP.toml" in msg


@pytest.mark.parametrize("module, fmt, extra", [("asammdf", "mdf", "mdf"),
                                                ("h5py", "mat73", "mat"),
                                                ("scipy", "mat5", "mat")])
def test_missing_optional_reader_names_the_extra(tmp_path, ref, monkeypatch, module, fmt,
                                                 extra):
    path = write(fmt, tmp_path / f"x{SUFFIX[fmt]}", ("time", ref.t, "s"), conventional(ref))
    monkeypatch.setitem(sys.modules, module, None)
    if module == "scipy":
        monkeypatch.setitem(sys.modules, "scipy.io", None)
    with pytest.raises(EpvaError) as ei:
        read_recording(path)
    assert str(ei.value) == (f"reading {path} needs {module}: "
                             f"pip install 'epvajax[{extra}]'")


# ----------------------------------------------------------------------------- bad maps


BAD_MAPS = {
    "unknown section": ("[lfit]\nchannel = 'a'\n", r"unknown section \[lfit\]"),
    "unknown key": ("[lift]\nchanel = 'Hub'\n", r"\[lift\] unknown key 'chanel'"),
    "unknown unit": ("[lift]\nchannel = 'Hub'\nunit = 'mmm'\n",
                     r"\[lift\] unit = 'mmm': unknown unit; allowed for a length: m, mm, um, in"),
    "unit of another quantity": ("[supply]\nchannel = 'p'\nunit = 'mm'\n",
                                 r"\[supply\] unit = 'mm': unknown unit; allowed for a pressure"),
    "no unit": ("[lift]\nchannel = 'Hub'\n", r"\[lift\] needs a unit"),
    "nan scale": ("[lift]\nchannel = 'Hub'\nunit = 'um'\nscale = nan\n",
                  r"\[lift\] scale = nan is not finite"),
    "zero scale": ("[lift]\nchannel = 'Hub'\nunit = 'um'\nscale = 0\n",
                   r"\[lift\] scale = 0 must not be 0"),
    "text threshold": ("[sol1_cmd]\nchannel = 'SV1'\nthreshold = 'half'\n",
                       r"\[sol1_cmd\] threshold must be a number, got 'half'"),
    "bad reference": ("[supply]\nchannel = 'p'\nunit = 'bar'\nreference = 'relative'\n",
                      r"\[supply\] reference = 'relative': choose 'gauge' or 'absolute'"),
    "rate and channel": ("[time]\nchannel = 't'\nsample_rate_hz = 1e4\n",
                         r"\[time\] give either channel"),
    "zero rate": ("[time]\nsample_rate_hz = 0\n", r"\[time\] sample_rate_hz = 0 must be > 0"),
    "inf metadata": ("[metadata]\nsupply_psi = inf\n", r"\[metadata\] supply_psi = inf is not"),
    "duty out of range": ("[metadata]\nduty = 25\n",
                          r"\[metadata\] duty = 25 is out of range \(0, 1\]"),
    "unknown preset": ("[metadata]\npreset = 'bnech'\n", r"preset = 'bnech': unknown preset"),
    "mapped twice": ("[cylinder]\nchannel = 'Hub'\nunit = 'bar'\n",
                     r"\[cylinder\] channel 'Hub' is already mapped by \[lift\]"),
    "not a section": ("lift = 'Hub'\n", r"lift must be a section \[lift\]"),
    "invalid toml": ("[lift\n", r"not valid TOML \("),
}


def _map_text(case):
    """:data:`MAP` with the case's text replacing the section it names, or added."""
    text, _ = BAD_MAPS[case]
    sections = re.split(r"(?m)^(?=\[)", MAP)
    head = re.match(r"\[?(\w+)", text.lstrip()).group(1)
    kept = [s for s in sections if not s.startswith(f"[{head}]")]
    if case == "not a section":
        return text + "".join(kept)
    return "".join(kept) + text


@pytest.mark.parametrize("case", list(BAD_MAPS))
def test_bad_map_one_line_naming_map_and_key(tmp_path, case):
    m = tmp_path / "map.toml"
    m.write_text(_map_text(case))
    with pytest.raises(EpvaError) as ei:
        read_channel_map(m)
    msg = _one_line(ei, str(m))
    assert re.search(BAD_MAPS[case][1], msg), msg


def test_map_file_missing_and_required_sections(tmp_path):
    with pytest.raises(EpvaError, match=r"nope.toml: no such channel map file"):
        read_channel_map(tmp_path / "nope.toml")
    m = tmp_path / "m.toml"
    m.write_text(MAP.replace("[sol2_cmd]", "[sol2_cmd_x]"))
    with pytest.raises(EpvaError, match=r"unknown section \[sol2_cmd_x\]"):
        read_channel_map(m)
    m.write_text('[lift]\nchannel = "Hub"\nunit = "um"\n')
    with pytest.raises(EpvaError, match=r"m.toml: missing section \[sol1_cmd\]"):
        read_channel_map(m)


def test_csv_with_a_map_needs_a_time(tmp_path, ref):
    p = write("csv", tmp_path / "f.csv", ("Zeit", ref.t, "s"), foreign(ref))
    m = write_map(tmp_path, "mdf")  # no [time]
    with pytest.raises(EpvaError, match=r"map.toml: no \[time\] section, and .*f.csv has no "
                       r"time axis"):
        read_recording(p, channels=m)


# ----------------------------------------------------------------------------- CLI


def test_cli_bad_map_exits_2_with_one_line(tmp_path, ref, capsys):
    from epvajax.cli import main

    path = write("mdf", tmp_path / "x.mf4", ("time", ref.t, "s"), foreign(ref))
    m = tmp_path / "map.toml"
    m.write_text(MAP.replace('unit = "um"', 'unit = "furlong"'))
    before = _untouched(tmp_path)
    out = tmp_path / "out.json"
    rc = main(["fit", path, "--channels", str(m), "--free", "c_f", "--max-cycles", "1",
               "--out", str(out), "--no-compile-cache", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith(f"epvajax: error: {m}: [lift] unit = 'furlong'")
    assert _untouched(tmp_path) == before


# ----------------------------------------------------------------------------- slow: fits


@pytest.mark.slow
def test_every_format_fits_as_the_csv(tmp_path):
    """The same 2 cycles of the shipped 5000 rpm recording, from every format (foreign
    names and units, a channel map), fit to the same values (1e-6 relative) as from the
    bench CSV. (CSV-named MAT/MDF files read back bit-equal: the fast tests.)"""
    from epvajax import default_params, fitting

    full, meta = read_bench_csv(os.path.join(ROOT, "data", "bench_5000rpm_80psi.csv.gz"))
    n = 2 * N_PER
    cut, _ = recording_from_arrays(
        full.t[:n], full.lift[:n], full.sol1_cmd[:n], full.sol2_cmd[:n], source="cut",
        metadata={k: meta[k] for k in ("supply_psi", "oil_psi", "preset")},
        **{k: v[:n] for k, v in full.channels().items()})
    csv_path = tmp_path / "cut.csv"
    write_bench_csv(csv_path, cut, {"preset": "bench"})
    ref = read_bench_csv(csv_path)[0]
    recs = {"csv": ref}
    for fmt in FORMATS:
        d = tmp_path / fmt
        d.mkdir()
        p = write(fmt, d / f"cut{SUFFIX[fmt]}", axis_of(fmt, ref), foreign(ref))
        recs[f"{fmt}+map"] = read_recording(p, channels=write_map(d, fmt))[0]
    settings = fitting.FitSettings(free=("c_f",), max_cycles=1, max_iter=3)
    params = default_params("bench")
    fits = {k: fitting.fit([r], params, settings, labels=["cut"]).values()
            for k, r in recs.items()}
    base = fits["csv"]
    assert base["c_f"] != pytest.approx(float(params.c_f), rel=1e-4)  # the fit moved c_f
    for k, v in fits.items():
        assert set(v) == set(base), k
        for name in base:
            assert v[name] == pytest.approx(base[name], rel=1e-6, abs=1e-12), (k, name)
