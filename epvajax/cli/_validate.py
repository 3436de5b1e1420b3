"""``epvajax validate``: check a fit against recordings it did not see.

The parameters come from a fit result (``--params fit.json``, on the preset the file
records); the nuisances re-estimated by default are the ones the fit estimated (its
``settings``), and the noise estimate tested against is the fit's
(``residuals.sigma_mm``). Exit status 0 once the validation is complete, whatever its
verdict (the verdict is in the report); 2 on bad input, before anything is simulated.
"""

from __future__ import annotations

import argparse
import json
import math
import os

from epvajax import PRESETS, EpvaError, default_params, fitting, save_figure
from epvajax.bench import load_params_file, params_file_preset

from ._common import add_quiet_arg, busy, check_output_path, print_json, use_agg
from ._fit import _choose_preset, _lead_periods, _max_cycles, enable_compile_cache
from ._inputs import add_channels_arg, read_recordings

#: Nuisance kinds ``--nuisance`` takes: per recording, and per cycle.
_RECORDING_KINDS = ("offset", "supply")
_CYCLE_KINDS = ("shift", "lag")
#: ``FitSettings`` fields taken over from the fit file's ``settings`` (with their types).
_FROM_FIT = {"nuisance": tuple, "cycle_nuisance": tuple, "warmup": str, "rtol": float,
             "max_steps": int, "max_iter": int}


def add_parser(sub):
    p = sub.add_parser(
        "validate",
        help="check a fit against held-out recordings",
        description="Simulate the cycles of held-out recordings with the parameters of a "
        "fit result and compare them with the measured lift: RMSE, peak and timing errors, "
        "residual autocorrelation, and a test of the residual variance against the fit's "
        "noise estimate (docs/FITTING.md, 'Validating a fit'). "
        "Exit status 0 after a completed validation (the verdict is in the report), 2 on "
        "bad input.",
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="held-out bench recordings")
    p.add_argument("--params", required=True, metavar="FIT.json",
                   help="the fit result (epvajax fit --out) whose parameters are validated")
    add_channels_arg(p)
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="base parameters (default: the fit file's preset, else the files' "
                   "metadata, else bench)")
    p.add_argument("--nuisance", default="fit",
                   help="nuisances re-estimated on the held-out data: 'fit' (default: the "
                   "ones the fit estimated), 'none', or a comma-separated list of offset, "
                   "supply, shift, lag")
    p.add_argument("--max-cycles", default="5",
                   help="cycles per recording, evenly spaced (default 5; 'all')")
    p.add_argument("--sigma-mm", type=float, default=None,
                   help="noise level to test against, mm (default: the fit's estimate)")
    p.add_argument("--lead-periods", type=int, default=None,
                   help="unrecorded periods before each recording's first cycle (default: "
                   "the files' metadata warmup_cycles, else 1)")
    p.add_argument("--plot", default=None, help="write the overlay figure here")
    p.add_argument("--out", default=None,
                   help="write the per-sample residuals here (CSV, atomically)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_quiet_arg(p)
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (see epvajax fit)")
    p.set_defaults(func=run)


def _read_fit_doc(path) -> dict:
    """The fit file's JSON object (its parameters already read by load_params_file)."""
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _fit_settings(doc: dict, path) -> fitting.FitSettings:
    """The :class:`FitSettings` of the fit file's ``settings`` (the fields of
    :data:`_FROM_FIT`; defaults where the file has none)."""
    raw = doc.get("settings") or {}
    if not isinstance(raw, dict):
        raise EpvaError(f"{path}: 'settings' must be an object")
    kw = {}
    for name, kind in _FROM_FIT.items():
        v = raw.get(name)
        if v is None:
            continue
        if kind is tuple:
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise EpvaError(f"{path}: settings.{name} must be a list of names, got {v!r}")
            v = tuple(v)
        elif kind is str and not isinstance(v, str):
            raise EpvaError(f"{path}: settings.{name} must be a string, got {v!r}")
        elif kind in (int, float) and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise EpvaError(f"{path}: settings.{name} must be a number, got {v!r}")
        kw[name] = kind(v) if kind in (int, float) else v
    return fitting.FitSettings(**kw)


def _nuisance(text: str, fit: fitting.FitSettings) -> tuple[tuple, tuple]:
    """``--nuisance`` as (per-recording kinds, per-cycle kinds)."""
    text = text.strip()
    if text == "fit":
        return tuple(fit.nuisance), tuple(fit.cycle_nuisance)
    if text in ("none", ""):
        return (), ()
    names = [x.strip() for x in text.split(",") if x.strip()]
    for n in names:
        if n not in _RECORDING_KINDS + _CYCLE_KINDS:
            raise EpvaError(f"--nuisance: unknown kind {n!r}; choose fit, none, or from "
                            f"{', '.join(_RECORDING_KINDS + _CYCLE_KINDS)}")
    if len(set(names)) != len(names):
        raise EpvaError(f"--nuisance: a kind is named twice in {text!r}")
    return (tuple(n for n in names if n in _RECORDING_KINDS),
            tuple(n for n in names if n in _CYCLE_KINDS))


def _number(v, path, key, low=0.0):
    """A number > ``low`` from the fit file, or a one-line error naming the key."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
            math.isfinite(v) and v > low):
        raise EpvaError(f"{path}: {key} must be a number > {low:g}, got {v!r}")
    return float(v)


def _noise(args, doc, path) -> tuple[float | None, float | None]:
    """The noise level tested against (m) and its degrees of freedom: ``--sigma-mm`` (taken
    as exact), else the fit's estimate (``residuals.sigma_mm``) with its ``dof`` reduced
    by its ``lag1_autocorrelation``, else None."""
    if args.sigma_mm is not None:
        if not (math.isfinite(args.sigma_mm) and args.sigma_mm > 0):
            raise EpvaError(f"--sigma-mm must be a finite value > 0, got {args.sigma_mm}")
        return args.sigma_mm * 1e-3, None
    stats = doc.get("residuals")
    if not isinstance(stats, dict) or stats.get("sigma_mm") is None:
        return None, None
    sigma = _number(stats["sigma_mm"], path, "residuals.sigma_mm") * 1e-3
    if stats.get("dof") is None:
        return sigma, None
    dof = _number(stats["dof"], path, "residuals.dof")
    rho = stats.get("lag1_autocorrelation")
    rho = 0.0 if rho is None else _number(rho, path, "residuals.lag1_autocorrelation", -1.0)
    return sigma, fitting.effective_samples(dof, min(rho, 0.999))


def _not_held_out(files, doc) -> list[str]:
    """Warnings for the files the fit itself used (its ``data`` sources)."""
    used = {}
    for d in doc.get("data", []) if isinstance(doc.get("data"), list) else []:
        if isinstance(d, dict) and isinstance(d.get("source"), str):
            used[os.path.realpath(d["source"])] = d.get("cycles_used")
    return [f"{f}: the fit used this recording (cycles {used[os.path.realpath(f)]}): it is "
            "not held out" for f in files if os.path.realpath(f) in used]


def _prepare(args):
    """Every input checked and read (outputs, options, fit file, recordings), before any
    simulation: ``(recordings, params, settings, (noise sigma, its dof), warnings,
    preset)``."""
    for path, what in ((args.out, "--out"), (args.plot, "--plot")):
        if path:
            check_output_path(path, what)
    max_cycles = _max_cycles(args.max_cycles)
    if max_cycles is not None and max_cycles < 1:
        raise EpvaError(f"--max-cycles must be >= 1 or 'all', got {args.max_cycles!r}")
    preset = args.preset or params_file_preset(args.params)
    load_params_file(args.params, default_params(preset or "bench"))  # checks the file
    doc = _read_fit_doc(args.params)
    fit_settings = _fit_settings(doc, args.params)
    nuisance, cycle_nuisance = _nuisance(args.nuisance, fit_settings)
    noise = _noise(args, doc, args.params)
    recs, metas = read_recordings(args.files, args)
    if preset is None:
        preset = _choose_preset(argparse.Namespace(preset=None), metas, args.files)
    params = load_params_file(args.params, default_params(preset))
    settings = fitting.FitSettings(**{
        **{k: getattr(fit_settings, k) for k in _FROM_FIT},
        "nuisance": nuisance, "cycle_nuisance": cycle_nuisance, "max_cycles": max_cycles,
        "lead_periods": _lead_periods(args, metas),
    })
    return recs, params, settings, noise, _not_held_out(args.files, doc), preset


def run(args):
    recs, params, settings, (sigma, dof), warnings, preset = _prepare(args)
    if not args.no_compile_cache:
        enable_compile_cache()
    with busy(args, f"simulating {len(recs)} recording(s)"):
        report = fitting.validate(recs, params, settings, noise_sigma=sigma, noise_dof=dof)
    report.warnings.extend(warnings)
    if args.out:
        report.write_residuals_csv(args.out)
    if args.plot:
        use_agg()
        save_figure(fitting.validation_figure(report), args.plot)
    if args.json:
        doc = report.to_json()
        doc.update(params_file=args.params, preset=preset, files=list(args.files))
        print_json(doc)
    else:
        _print_summary(report, args, preset, settings)
    return 0


def _fmt(x, spec, scale=1.0) -> str:
    """``x * scale`` formatted, or ``-`` where it is None or not finite."""
    if x is None or not math.isfinite(float(x)):
        return "-"
    return format(float(x) * scale, spec)


def _row(name, st) -> str:
    """One line of the summary table."""
    verdict = st.verdict or "-"
    return (f"{name[:28]:28s} {st.n_cycles:6d} {st.n_samples:8d} "
            f"{_fmt(st.rmse_mm, '9.2f', 1e3)} {_fmt(st.rmse_ratio, '6.2f')} "
            f"{_fmt(st.peak_error_mm, '+8.4f')} {_fmt(st.opening_error_ms, '+8.4f')} "
            f"{_fmt(st.closing_error_ms, '+8.4f')} {_fmt(st.lag1_autocorrelation, '6.2f')} "
            f"{_fmt(st.p_value, '8.2g')}  {verdict}")


def _print_summary(report, args, preset, settings):
    """The human summary: a table per recording and over all, the test, the warnings."""
    kinds = list(settings.nuisance) + list(settings.cycle_nuisance)
    print(f"validation of {args.params} (preset {preset}) on {len(report.recordings)} "
          f"recording(s); nuisances re-estimated: {', '.join(kinds) or 'none'}")
    print(f"{'recording':28s} {'cycles':>6s} {'samples':>8s} {'RMSE um':>9s} {'s/sig':>6s} "
          f"{'peak mm':>8s} {'open ms':>8s} {'close ms':>8s} {'lag-1':>6s} {'p':>8s}  verdict")
    for label, st in report.recordings.items():
        print(_row(label, st))
    if len(report.recordings) > 1:
        print(_row("all", report.overall))
    if report.noise_sigma_mm is not None:
        dof = "" if report.noise_dof is None else f" ({report.noise_dof:.0f} dof)"
        print(f"test: two-sided {report.overall.test} test of the residual variance against "
              f"the noise estimate {report.noise_sigma_mm * 1e3:.2f} um{dof} at level "
              f"{report.level:g}, effective samples from the lag-1 autocorrelation; timing "
              f"at {report.timing_fraction:.0%} of each measured peak")
    for w in report.warnings:
        print(f"warning: {w}")
    for path in (args.out, args.plot):
        if path:
            print(f"wrote {path}")
