"""The command line as users expect it: exit codes, output paths checked before any work,
progress (on a terminal or in a notebook only, ``--quiet`` everywhere), ``fit --bounds``,
the preset of a ``--params`` file, help texts, ``--version``.

All fast and in-process: the commands here fail (or are stopped) before anything is
compiled; the fit's outcome comes from a stand-in of :func:`epvajax.fitting.fit`. One slow
test runs a real one-iteration fit.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import types

import numpy as np
import pytest

import epvajax
from epvajax import _progress, fitting
from epvajax.bench import Recording, split_cycles, write_bench_csv
from epvajax.cli import (
    _common,
    _control,
    _control_exhaust,
    _demo,
    _design,
    _fit,
    _identify,
    _matrix,
    _simulate,
    _sweep,
    _synth,
    _tune,
    _validate,
    build_parser,
    main,
)

SIM = ["simulate", "--supply-psi", "30", "--period-ms", "24", "--duty", "0.3", "--lag-ms", "5"]
SYNTH = ["synth", "--supply-psi", "80", "--period-ms", "24", "--duty", "0.25", "--lag-ms", "5"]


class _Tty(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self):
        return True


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("epvajax: error: "), err
    return lines[0]


def _leaf_parsers(parser=None, path=("epvajax",)):
    """``(path, parser)`` of the top-level parser and every (sub)command's parser."""
    parser = parser or build_parser()
    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from _leaf_parsers(sp, (*path, name))


def _is_leaf(parser) -> bool:
    return not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions)


# ------------------------------------------------------------------ help, version, --quiet


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"epvajax {epvajax.__version__}\n"


def test_every_option_has_help_and_no_doubled_percent():
    missing, doubled = [], []
    for path, parser in _leaf_parsers():
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                missing += [f"{' '.join(path)} {c.dest}" for c in a._choices_actions
                            if not c.help]
            elif not a.help or a.help == argparse.SUPPRESS:
                missing.append(f"{' '.join(path)} {'/'.join(a.option_strings) or a.dest}")
        if "%%" in parser.format_help():
            doubled.append(" ".join(path))
    assert not missing, f"options without a help text: {missing}"
    assert not doubled, f"help printing '%%': {doubled}"
    fit_help = dict(_leaf_parsers())[("epvajax", "fit")].format_help()
    assert "95% intervals" in fit_help and "exit status" in fit_help and " 3 " in fit_help


def test_every_command_takes_quiet():
    lacking = [" ".join(path) for path, p in _leaf_parsers()
               if path != ("epvajax",) and _is_leaf(p)
               and not any("--quiet" in a.option_strings for a in p._actions)]
    assert not lacking, f"commands without --quiet: {lacking}"
    p = build_parser()
    for flag in ("--quiet", "--no-progress"):  # the sweep's old flag is an alias
        assert p.parse_args(["sweep", "g.toml", flag]).quiet is True
    assert p.parse_args(["sweep", "g.toml"]).quiet is False


# ------------------------------------------------------------------ output paths


def _stop_work(monkeypatch):
    """Make every command's work raise AssertionError (not caught by main): a test that
    reaches it failed to refuse its output path before the work."""
    def boom(*a, **k):
        raise AssertionError("the command started its work before checking its outputs")

    for mod, name in ((_simulate, "run"), (_matrix, "run"), (_synth, "run"), (_fit, "run"),
                      (_demo, "run"), (_control, "run_intake"),
                      (_control_exhaust, "_run_exhaust"), (_identify, "run"),
                      (_validate, "run"), (_sweep, "load_grid"), (_tune, "run_intake"),
                      (_tune, "run_exhaust"), (_design, "run")):
        monkeypatch.setattr(mod, name, boom)


#: (argv before the output option, the option, the file name it gets): every command's
#: every output path.
OUTPUTS = [
    (SIM, "--out", "t.csv"),
    (SIM, "--plot", "t.png"),
    (["matrix"], "--plot", "m.png"),
    (SYNTH, "--out", "r.csv"),
    (["fit"], "--out", "r.json"),
    (["fit"], "--plot", "r.png"),
    (["control", "intake"], "--plot", "i.png"),
    (["control", "exhaust"], "--plot", "e.png"),
    (["identify", "rec.csv"], "--plot", "id.png"),
    (["sweep", "grid.toml"], "--out", "s.csv"),
    (["sweep", "grid.toml"], "--plot", "s.png"),
    (["validate", "rec.csv", "--params", "fit.json"], "--out", "v.csv"),
    (["validate", "rec.csv", "--params", "fit.json"], "--plot", "v.png"),
    (["tune", "intake"], "--out", "g.json"),
    (["tune", "intake"], "--plot", "c.png"),
    (["tune", "exhaust"], "--out", "g.json"),
    (["tune", "exhaust"], "--plot", "c.png"),
    (["design", "grid.toml", "--budget", "4"], "--out", "plan.csv"),
]


def test_the_output_table_covers_every_command():
    parsers = list(_leaf_parsers())
    with_outputs = {(path[1:], a.option_strings[0]) for path, p in parsers
                    for a in p._actions if a.dest in _common.OUTPUT_OPTIONS}
    commands = {name for path, _ in parsers for name in path}
    tested = {(tuple(x for x in argv if x in commands), option) for argv, option, _ in OUTPUTS}
    tested.add((("demo",), "--out"))  # an output folder: test_demo_output_folder
    assert with_outputs <= tested, f"output options not tested: {with_outputs - tested}"


def _bad_places(tmp_path, name):
    """``(path, expected words)``: a missing directory, a file as the directory, a
    directory as the file, and (Linux) a directory where nothing can be created."""
    (tmp_path / "a_file").write_text("x")
    (tmp_path / name).mkdir()
    places = [(tmp_path / "missing" / name, "does not exist"),
              (tmp_path / "a_file" / name, "is not a directory"),
              (tmp_path / name, "is a directory")]
    if sys.platform.startswith("linux"):
        places.append((f"/proc/{name}", "directory /proc"))
    return places


@pytest.mark.parametrize("argv, option, name", OUTPUTS,
                         ids=[f"{' '.join(a[:2])} {o}" for a, o, _ in OUTPUTS])
def test_unwritable_outputs_refused_before_any_work(argv, option, name, tmp_path, capsys,
                                                    monkeypatch):
    _stop_work(monkeypatch)
    monkeypatch.chdir(tmp_path)
    for path, words in _bad_places(tmp_path, name):
        assert main([*argv, option, str(path)]) == 2, path
        line = _one_error_line(capsys.readouterr().err)
        assert option in line and str(path) in line and words in line, line
    assert not (tmp_path / "missing").exists()  # a missing directory is never created


@pytest.mark.parametrize("argv, option, name", OUTPUTS[:3],
                         ids=[f"{a[0]} {o}" for a, o, _ in OUTPUTS[:3]])
def test_writable_outputs_reach_the_work(argv, option, name, tmp_path, monkeypatch):
    _stop_work(monkeypatch)
    with pytest.raises(AssertionError, match="started its work"):
        main([*argv, option, str(tmp_path / name)])
    assert os.listdir(tmp_path) == []  # the check leaves nothing behind


def test_demo_output_folder(tmp_path, capsys, monkeypatch):
    _stop_work(monkeypatch)
    (tmp_path / "a_file").write_text("x")
    for path, words in [(tmp_path / "missing" / "out", "does not exist"),
                        (tmp_path / "a_file", "is not a directory"),
                        (tmp_path / "a_file" / "out", "is not a directory")]:
        assert main(["demo", "--out", str(path)]) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert "--out" in line and words in line, line
    (tmp_path / "old" / "fit_result.json").mkdir(parents=True)  # a file it writes is a folder
    assert main(["demo", "--out", str(tmp_path / "old")]) == 2
    assert "fit_result.json is a directory" in _one_error_line(capsys.readouterr().err)
    # a new folder (its parent exists) and an existing one are accepted
    for ok in (tmp_path / "new", tmp_path):
        with pytest.raises(AssertionError, match="started its work"):
            main(["demo", "--out", str(ok)])


def test_output_is_not_an_input_nor_another_output(tmp_path, capsys, monkeypatch):
    _stop_work(monkeypatch)
    rec, odd = tmp_path / "rec.csv", tmp_path / "rec.png"  # an input named like a figure
    params = tmp_path / "p.json"
    for f in (rec, odd, params):
        f.write_text("precious")
    for argv in (["fit", str(rec), "--out", str(rec)],
                 ["identify", str(odd), "--plot", str(odd)],
                 [*SIM, "--params", str(params), "--out", str(params)]):
        assert main(argv) == 2
        assert "is an input of this command" in _one_error_line(capsys.readouterr().err)
    assert all(f.read_text() == "precious" for f in (rec, odd, params))
    out = str(tmp_path / "x.png")
    assert main([*SIM, "--out", out, "--plot", out]) == 2
    assert "the same file as --out" in _one_error_line(capsys.readouterr().err)


def test_figure_format_checked_before_any_work(tmp_path, capsys, monkeypatch):
    _stop_work(monkeypatch)
    assert main(["matrix", "--plot", str(tmp_path / "m.xyz")]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "unknown figure format .xyz" in line and ".png" in line and ".svg" in line


def test_sweep_store_and_default_output_checked(tmp_path, capsys, monkeypatch):
    _stop_work(monkeypatch)
    out = tmp_path / "s.csv"
    (tmp_path / "s.csv.parts").write_text("not a folder")
    assert main(["sweep", "grid.toml", "--out", str(out)]) == 2
    assert "parts folder" in _one_error_line(capsys.readouterr().err)
    os.remove(tmp_path / "s.csv.parts")
    (tmp_path / "s.csv.sweep.json").mkdir()
    assert main(["sweep", "grid.toml", "--out", str(out)]) == 2
    assert "record" in _one_error_line(capsys.readouterr().err)
    # no --out: the grid's name with .csv in the current directory, checked the same way
    monkeypatch.chdir(tmp_path)
    (tmp_path / "grid.csv").mkdir()
    assert main(["sweep", str(tmp_path / "sub" / "grid.toml")]) == 2
    assert "grid.csv: is a directory" in _one_error_line(capsys.readouterr().err)


# ------------------------------------------------------------------ fit: exit codes


def _tiny_recording(tmp_path, preset="bench") -> str:
    """A two-cycle bench CSV (square lift; read, never simulated)."""
    t = np.arange(0, 0.048, 40e-6)
    c1 = ((t % 0.024) < 0.006).astype(float)
    c2 = (((t % 0.024) > 0.005) & ((t % 0.024) < 0.011)).astype(float)
    rec = Recording(t=t, lift=1e-3 * c1, sol1_cmd=c1, sol2_cmd=c2, cycle=split_cycles(c1),
                    op=epvajax.OperatingPoint(80, 24, 0.25, 5))
    path = str(tmp_path / "rec.csv")
    write_bench_csv(path, rec, {"synthetic": True, "preset": preset})
    return path


class _Estimate:
    value, stderr, ci95 = 80.0, 1.0, (78.0, 82.0)


def _stand_in_fit(converged: bool, calls: list):
    """A stand-in of :func:`epvajax.fitting.fit`: records its call, reports two iterations
    to the callback, returns a result of the given outcome."""
    def fit(recs, params, settings, callback=None):
        calls.append(dict(recs=recs, params=params, settings=settings))
        for it in (0, 1):
            if callback is not None:
                callback(it, 1.0 / (it + 1), {"c_f": 80.0 + it})
        doc = {"parameters": {"c_f": {"value": 80.0}}, "converged": converged,
               "stop_reason": "loss settled" if converged else "max_iter"}
        return types.SimpleNamespace(
            converged=converged, reason=doc["stop_reason"], iterations=1, wall_time_s=0.1,
            parameters={"c_f": _Estimate()}, nuisance={}, warnings=[],
            residual_stats=dict(rmse_mm=0.01, sigma_mm=0.01, n_samples=10,
                                lag1_autocorrelation=0.0),
            profile=None, interval_rows=lambda: [("c_f", _Estimate(), None)],
            to_json=lambda: dict(doc))

    return fit


@pytest.mark.parametrize("converged, rc", [(True, 0), (False, 3)])
def test_fit_exit_status_and_result(converged, rc, tmp_path, capsys, monkeypatch):
    calls = []
    monkeypatch.setattr(fitting, "fit", _stand_in_fit(converged, calls))
    rec, out = _tiny_recording(tmp_path), tmp_path / "r.json"
    assert main(["fit", rec, "--out", str(out), "--max-iter", "1", "--no-compile-cache",
                 "--quiet"]) == rc
    doc = json.loads(out.read_text())  # written either way
    assert doc["converged"] is converged and doc["preset"] == "bench"
    assert calls[0]["settings"].max_iter == 1
    err = capsys.readouterr().err.strip().splitlines()
    if converged:
        assert err == []
    else:  # one line, naming the reason and the marked file
        assert len(err) == 1 and "without converging" in err[0] and "max_iter" in err[0]
        assert str(out) in err[0] and '"converged": false' in err[0]


def test_fit_progress_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(fitting, "fit", _stand_in_fit(True, []))
    rec = _tiny_recording(tmp_path)
    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["fit", rec, "--no-compile-cache"]) == 0
    text = tty.getvalue()
    assert "fit: compiling the model" in text and "no compile cache" in text
    assert "iteration 1 (at most 50)" in text and "c_f=81" in text
    for argv in (["fit", rec, "--no-compile-cache", "--quiet"],):  # silenced
        tty.seek(0)
        tty.truncate()
        assert main(argv) == 0 and tty.getvalue() == ""
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal: nothing
    assert main(["fit", rec, "--no-compile-cache"]) == 0
    assert sys.stderr.getvalue() == ""


def test_compile_note_from_the_cache_state(tmp_path):
    assert "first run only" in _fit.compile_note(str(tmp_path))  # empty: cold
    assert "cold compile cache" in _fit.compile_note(str(tmp_path))
    assert f"about {_fit.FIRST_EVALUATION_COLD_S} s" in _fit.compile_note(str(tmp_path))
    (tmp_path / "jit_x-cache").write_bytes(b"x")
    warm = _fit.compile_note(str(tmp_path))
    assert f"about {_fit.FIRST_EVALUATION_WARM_S} s" in warm and "warm" in warm
    assert "no compile cache" in _fit.compile_note(None)
    assert _fit.FIRST_EVALUATION_WARM_S < _fit.FIRST_EVALUATION_COLD_S


@pytest.mark.check
def test_fit_stopped_at_max_iter_exits_3_real_fit(tmp_path, capsys):
    """A real fit (one shipped recording, one cycle, two free parameters from the bench
    preset, which is not the data's truth) cannot converge in one iteration."""
    rec = os.path.join(_fit.data_dir(), _fit.DEFAULT_DATA[0])
    out = tmp_path / "r.json"
    rc = main(["fit", rec, "--free", "c_f,cd_in", "--max-cycles", "1", "--cycle-nuisance",
               "none", "--max-iter", "1", "--out", str(out), "--quiet"])
    assert rc == 3
    doc = json.loads(out.read_text())
    assert doc["converged"] is False and doc["iterations"] == 1 and doc["preset"] == "bench"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without converging" in err[0]


# ------------------------------------------------------------------ fit --bounds


def test_parse_bounds():
    free = ("c_f", "cd_in")
    assert _fit.parse_bounds("c_f=10:200, cd_in=0.3:0.9", free) == {
        "c_f": (10.0, 200.0), "cd_in": (0.3, 0.9)}
    for text, words in [("c_x=1:2", "unknown parameter 'c_x'"),
                        ("cd_out=0.1:0.9", "not a free parameter"),
                        ("c_f=200:10", "lower bound 200 must be below"),
                        ("c_f=10:10", "must be below"),
                        ("c_f=10:inf", "finite"), ("c_f=nan:3", "finite"),
                        ("c_f=10", "expected NAME=LO:HI"), ("c_f=a:b", "not LO:HI"),
                        ("c_f=1:2,c_f=3:4", "given twice"), (",", "expected NAME=LO:HI")]:
        with pytest.raises(epvajax.EpvaError, match=words.replace("(", r"\(")):
            _fit.parse_bounds(text, free)


def test_fit_bounds_reach_the_settings_or_fail_in_one_line(tmp_path, capsys, monkeypatch):
    calls = []
    monkeypatch.setattr(fitting, "fit", _stand_in_fit(True, calls))
    rec = _tiny_recording(tmp_path)
    assert main(["fit", rec, "--free", "c_f", "--bounds", "c_f=200:10", "--quiet"]) == 2
    assert "--bounds c_f" in _one_error_line(capsys.readouterr().err) and not calls
    rc = main(["fit", rec, "--free", "c_f", "--bounds", "c_f=10:200", "--quiet",
               "--no-compile-cache"])
    if hasattr(fitting.FitSettings(), "bounds"):
        assert rc == 0 and calls[0]["settings"].bounds == {"c_f": (10.0, 200.0)}
    else:  # fitting without bounds: refused, not ignored
        assert rc == 2 and "FitSettings.bounds" in capsys.readouterr().err
    calls.clear()
    assert main(["fit", rec, "--free", "c_f", "--quiet", "--no-compile-cache"]) == 0
    assert not getattr(calls[0]["settings"], "bounds", None)  # not given: not passed


# ------------------------------------------------------------------ presets of --params


def _params_file(tmp_path, preset, **values):
    path = tmp_path / "fit.json"
    doc = {"parameters": {k: {"value": v} for k, v in values.items()}}
    if preset:
        doc["preset"] = preset
    path.write_text(json.dumps(doc))
    return str(path)


def test_params_file_preset_is_the_base(tmp_path, capsys):
    ns = argparse.Namespace(preset=None, params=_params_file(tmp_path, "bench", c_f=91.0),
                            set_values=[], preset_default="chapter2")
    assert _common.resolve_preset(ns) == "bench"
    got = _common.resolve_params(ns)
    want = epvajax.replace_params(epvajax.default_params("bench"), c_f=91.0)
    assert epvajax.params_to_dict(got) == epvajax.params_to_dict(want)
    assert capsys.readouterr().err == ""
    # an explicit, different --preset wins; the file's values go over it; a note says so
    ns.preset = "chapter2"
    got = _common.resolve_params(ns)
    want = epvajax.replace_params(epvajax.default_params("chapter2"), c_f=91.0)
    assert epvajax.params_to_dict(got) == epvajax.params_to_dict(want)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "note: --preset chapter2 differs from the preset bench" in err[0]
    # a file without a preset: the command's default
    ns.preset, ns.params = None, _params_file(tmp_path, None, c_f=91.0)
    assert _common.resolve_preset(ns) == "chapter2"


def test_fit_takes_the_params_files_preset(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(fitting, "fit", _stand_in_fit(True, calls))
    rec = _tiny_recording(tmp_path, preset="bench")  # the recording's metadata: bench
    pfile = _params_file(tmp_path, "chapter2", c_f=91.0)
    out = tmp_path / "r.json"
    assert main(["fit", rec, "--params", pfile, "--out", str(out), "--quiet",
                 "--no-compile-cache"]) == 0
    assert json.loads(out.read_text())["preset"] == "chapter2"
    want = epvajax.replace_params(epvajax.default_params("chapter2"), c_f=91.0)
    assert epvajax.params_to_dict(calls[0]["params"]) == epvajax.params_to_dict(want)


# ------------------------------------------------------------------ the progress module


def test_progress_enabled_rule(monkeypatch):
    assert not _progress.progress_enabled(None, io.StringIO())
    assert _progress.progress_enabled(None, _Tty())
    assert not _progress.progress_enabled(False, _Tty())
    assert _progress.progress_enabled(True, io.StringIO())
    kernel = types.SimpleNamespace(kernel=object())
    monkeypatch.setitem(sys.modules, "IPython",
                        types.SimpleNamespace(get_ipython=lambda: kernel))
    assert _progress.progress_enabled(None, io.StringIO())  # a notebook kernel
    monkeypatch.setitem(sys.modules, "IPython", types.SimpleNamespace(get_ipython=lambda: None))
    assert not _progress.progress_enabled(None, io.StringIO())  # plain python, IPython loaded


@pytest.mark.parametrize("tqdm", [True, False], ids=["tqdm", "plain"])
def test_progress_lines(tqdm, monkeypatch):
    if not tqdm:
        monkeypatch.setattr(_progress, "_tqdm_class", lambda: None)
    s = io.StringIO()
    with epvajax.Progress("sweep", "{desc}: {n}/{total} points ({percentage:.0f}%){postfix}",
                          total=8, enabled=True, stream=s) as p:
        p.update(4, "[chunk 1/2]")
        p.update(8, "[chunk 2/2]")
    text = s.getvalue()
    assert "\rsweep: 4/8 points (50%), [chunk 1/2]" in text and text.endswith("\n")
    assert "sweep: 8/8 points (100%), [chunk 2/2]" in text
    s = io.StringIO()
    with epvajax.Progress.status("epvajax matrix: simulating", enabled=True, stream=s):
        pass
    assert "epvajax matrix: simulating ..." in s.getvalue()
    assert s.getvalue().rstrip(" \x1b[K").endswith("\r")  # a transient line: erased
    s = io.StringIO()
    with epvajax.Progress("x", total=3, enabled=False, stream=s) as p:
        p.update(2, "y")
    assert s.getvalue() == ""


def test_set_out_of_range_is_one_line_naming_the_option(capsys):
    rc = main(["simulate", "--supply-psi", "30", "--period-ms", "100", "--duty", "0.3",
               "--lag-ms", "5", "--set", "c_f=-3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0] == "epvajax: error: --set: c_f = -3 N s/m is outside its range (0, inf)"
