"""``epvajax fit``: identify level-one parameters from bench recordings (default: shipped data)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import epvajax
from epvajax import (
    PARAM_INFO,
    PARAM_NAMES,
    PRESETS,
    EpvaError,
    Progress,
    atomic_write_text,
    default_params,
    fitting,
    save_figure,
)
from epvajax.bench import load_params_file, params_file_preset

from ._common import add_quiet_arg, note_preset_mismatch, use_agg
from ._inputs import add_channels_arg, read_recordings

#: Exit status of a fit that stopped without converging (its result is still written).
EXIT_NOT_CONVERGED = 3

_EPILOG = ("exit status: 0 the fit converged; 3 it stopped without converging (--max-iter "
           "reached, or an optimiser without a stopping rule of its own): the result is "
           'still written (--out, --json), marked "converged": false, with one line on '
           "stderr; 2 bad input (one line on stderr).")

#: The shipped recordings ``epvajax fit`` uses when given no file (data/README.md).
DEFAULT_DATA = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


def data_dir() -> str:
    """The folder of the recordings shipped with the package (:func:`epvajax.shipped_data`)."""
    return os.fspath(epvajax.shipped_data())


def add_parser(sub):
    p = sub.add_parser(
        "fit",
        help="fit model parameters to bench recordings (no file: the shipped data)",
        description="Fit level-one parameters to one or more bench CSV recordings jointly, "
        "with standard errors and 95% intervals. With no file, fits the shipped synthetic "
        "bench recordings (1200 and 5000 rpm at 80 psi).",
        epilog=_EPILOG,
    )
    p.add_argument("files", nargs="*", metavar="FILE",
                   help="bench recordings (.csv, .csv.gz, .mat, .mf4; none: the shipped data)")
    add_channels_arg(p)
    p.add_argument("--free", default=None, help="comma-separated parameters to fit "
                   "(default c_f,cd_in,cd_out,alpha_p)")
    p.add_argument("--bounds", default=None, metavar="NAME=LO:HI,...",
                   help="bounds on free parameters, SI units (e.g. c_f=10:200,cd_in=0.3:0.9)")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="parameters to start from and hold (default: the --params file's "
                   "preset, else the files' metadata, else bench)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="start from a fit result / flat JSON (SI), its values applied over "
                   "the preset")
    p.add_argument("--model", default="level_one", choices=["level_one"],
                   help="the model fitted (level_one: the chapter-2 model)")
    p.add_argument("--nuisance", default="offset",
                   help="per-recording nuisance parameters: offset, supply, both "
                   "(comma-separated) or none (default offset)")
    p.add_argument("--cycle-nuisance", default="shift,lag",
                   help="per-cycle nuisance parameters, absorbing solenoid delay jitter: "
                   "shift (delay of the whole response), lag (solenoid 2's lag), both "
                   "comma-separated, or none (default shift,lag)")
    p.add_argument("--method", default="lm", choices=["lm", "optimistix", "adam", "sgd"],
                   help="optimiser: lm (Levenberg-Marquardt, default), optimistix, or the "
                   "optax first-order methods adam and sgd")
    p.add_argument("--max-cycles", default="5",
                   help="cycles per recording, evenly spaced (default 5; 'all')")
    p.add_argument("--warmup", default="recording", choices=["recording", "cycle", "rest"],
                   help="initial state of each cycle: recording (warm-up at the recording's "
                   "drive, default), cycle (at the cycle's own drive) or rest")
    p.add_argument("--loss", default="l2", choices=["l2", "huber"],
                   help="l2 (least squares, default) or huber (robust to outliers)")
    p.add_argument("--robust-scale-mm", type=float, default=0.05, help="Huber threshold, mm")
    p.add_argument("--covariance", default="gauss-newton", choices=["gauss-newton", "cluster"],
                   help="standard errors from the Gauss-Newton matrix (default) or "
                   "cluster-robust with cycles as clusters")
    p.add_argument("--intervals", default="gauss-newton", choices=["gauss-newton", "profile"],
                   help="95%% intervals: gauss-newton (value +- 1.96 standard errors, default) "
                   "or profile (profile likelihood beside them: each physical parameter held "
                   "along a search while the others are re-fitted; several times the fit's "
                   "time)")
    p.add_argument("--max-iter", type=int, default=50,
                   help="most iterations (default 50); stopping there exits with status 3")
    p.add_argument("--out", default=None, help="write the result JSON here (atomically)")
    p.add_argument("--plot", default=None, help="write the report figure here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_quiet_arg(p)
    p.add_argument("--lead-periods", type=int, default=None,
                   help="unrecorded periods the valve ran before each recording's first cycle "
                   "(default: the files' metadata warmup_cycles, else 1; 3 or more: a valve "
                   "long in periodic operation)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not keep compiled programs in " + _CACHE_HINT + " (JAX's persistent "
                   "compilation cache; a repeated fit then skips most of its compilation)")
    p.set_defaults(func=run)


#: Where ``epvajax fit`` keeps JAX's persistent compilation cache (``$XDG_CACHE_HOME`` or
#: ``~/.cache``): most of a cold fit's start is XLA compilation of the LM driver's program,
#: which the cache turns into a load; tracing is not cached (docs/FITTING.md).
_CACHE_HINT = "$XDG_CACHE_HOME/epvajax/jax"


def compile_cache_dir() -> str:
    """The directory of JAX's persistent compilation cache for ``epvajax fit``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "epvajax", "jax")


def enable_compile_cache() -> str | None:
    """Turn on JAX's persistent compilation cache in :func:`compile_cache_dir`, unless the
    user set a cache directory of their own (``JAX_COMPILATION_CACHE_DIR``). The cache is
    trusted code (JAX's documentation: whoever can write to it can run code in this
    process), so it is used only if the directory is this user's and writable by no one
    else; otherwise, or if it cannot be created, the fit runs without it. Returns the
    directory in use, or None."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = compile_cache_dir()
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.stat(path)
    except OSError:
        return None
    if st.st_uid != os.getuid() or st.st_mode & 0o022:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    return path


#: Seconds the first evaluation of the default fit (tracing, XLA compilation, one
#: evaluation) takes on the 2-core machine of docs/RESULTS.md ("Fitting: compile time"),
#: with an empty compile cache (tracing 6-7 s, compilation about 37 s, evaluation 1.2 s)
#: and with a warm one (compilation about 2 s: a load). Larger problems take longer.
FIRST_EVALUATION_COLD_S = 45
FIRST_EVALUATION_WARM_S = 10


def _cache_is_warm(cache_dir) -> bool:
    """Whether the compile cache directory holds any compiled program (a previous fit's)."""
    try:
        with os.scandir(cache_dir) as it:
            return any(e.is_file() for e in it)
    except OSError:
        return False


def compile_note(cache_dir) -> str:
    """The progress line shown before a fit's first evaluation: what it waits for and
    about how long, from the state of the compile cache `cache_dir` (``None``: none in use).
    The cache holds programs by a hash: any entry counts as warm (a fit of another shape
    still compiles cold)."""
    if cache_dir and _cache_is_warm(cache_dir):
        return f"compiling the model (about {FIRST_EVALUATION_WARM_S} s, warm compile cache)"
    if cache_dir:
        return (f"compiling the model (first run only, about {FIRST_EVALUATION_COLD_S} s, "
                "cold compile cache)")
    return f"compiling the model (about {FIRST_EVALUATION_COLD_S} s, no compile cache)"


def _braces(text: str) -> str:
    """`text` safe inside a ``str.format`` template."""
    return text.replace("{", "{{").replace("}", "}}")


def fit_progress(settings, cache_dir, enabled=None):
    """The fit's progress display (:class:`epvajax.Progress`): the :func:`compile_note`
    line with its elapsed time until the first evaluation, then the iteration, loss and
    current values. Returns ``(progress, callback)``; the callback is ``None`` when the
    display is off (nothing to call)."""
    line = Progress("fit", "{desc}: " + _braces(compile_note(cache_dir)) + " ... {elapsed}",
                    total=settings.max_iter, enabled=enabled, tick=True)
    if not line.on:
        return line, None
    started = []

    def cb(it, loss, values):
        if not started:
            started.append(True)
            line.set_format("{desc}: iteration {n} (at most {total}), {elapsed}{postfix}")
        vals = "  ".join(f"{k}={v:.5g}" for k, v in values.items())
        line.update(it, f"loss {loss:.4e}  {vals}")

    return line, cb


def _default_files() -> list[str]:
    """The shipped recordings (:data:`DEFAULT_DATA` in :func:`data_dir`), checked present."""
    d = data_dir()
    files = [os.path.join(d, f) for f in DEFAULT_DATA]
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise EpvaError(f"{missing[0]}: the shipped bench data is missing (run "
                        "experiments/make_bench_data.py, or give FILE.csv)")
    return files


def _choose_preset(args, metas, files) -> str:
    """``--preset``, else the preset the ``--params`` file records, else the one preset the
    files' metadata name, else ``bench``. An explicit ``--preset`` that differs from the
    ``--params`` file's wins (the file's values go over it), with a note on stderr."""
    preset = args.preset
    if preset is None and getattr(args, "params", None):
        preset = params_file_preset(args.params)
    elif getattr(args, "params", None):
        note_preset_mismatch(preset, args.params)
    if preset is None:
        named = {m.get("preset") for m in metas if m.get("preset")}
        if len(named) > 1:
            raise EpvaError(f"the files name different presets ({', '.join(sorted(named))}); "
                            "choose one with --preset")
        preset = named.pop() if named else "bench"
        if preset not in PRESETS:
            raise EpvaError(f"{files[0]}: metadata preset {preset!r} is unknown; use --preset")
    return preset


def _names(text: str, both: tuple[str, ...]) -> tuple[str, ...]:
    """A comma-separated option as a tuple of names: ``none``/empty -> ``()``, ``both`` ->
    ``both`` (where given)."""
    text = text.strip()
    if text in ("none", ""):
        return ()
    if both and text == "both":
        return both
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _max_cycles(text: str):
    """``--max-cycles``: a whole number, or ``None`` for ``all``."""
    if text == "all":
        return None
    try:
        return int(text)
    except ValueError:
        raise EpvaError(f"--max-cycles must be a whole number or 'all', got {text!r}") from None


def _lead_periods(args, metas) -> int:
    """``--lead-periods``, else the one ``warmup_cycles`` the files' metadata state, else 1."""
    lead = getattr(args, "lead_periods", None)
    if lead is None:
        stated = {m["warmup_cycles"] for m in metas if m.get("warmup_cycles") is not None}
        if len(stated) > 1:
            raise EpvaError("the files state different warm-up periods (metadata warmup_cycles: "
                            f"{', '.join(sorted(map(str, stated)))}); choose one with "
                            "--lead-periods")
        lead = stated.pop() if stated else 1
    if isinstance(lead, bool) or not isinstance(lead, int) or lead < 0:
        raise EpvaError(f"lead periods must be a whole number >= 0, got {lead!r}")
    return lead


def parse_bounds(text: str, free) -> dict[str, tuple[float, float]]:
    """``--bounds NAME=LO:HI,...`` (SI) as ``{NAME: (LO, HI)}``: each name a parameter in
    the free set `free`, at most once, both bounds finite and ``LO < HI``; one-line errors."""
    out = {}
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        name, sep, rng = (x.strip() for x in item.partition("="))
        if not sep or ":" not in rng:
            raise EpvaError(f"--bounds {item!r}: expected NAME=LO:HI (SI units)")
        if name not in PARAM_INFO:
            raise EpvaError(f"--bounds: unknown parameter {name!r}; valid names: "
                            f"{', '.join(sorted(PARAM_NAMES))}")
        if name not in free:
            raise EpvaError(f"--bounds {name}: not a free parameter (free: {', '.join(free)}); "
                            "add it to --free")
        if name in out:
            raise EpvaError(f"--bounds {name}: given twice")
        lo_text, _, hi_text = rng.partition(":")
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise EpvaError(f"--bounds {name}: {rng!r} is not LO:HI (two numbers)") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise EpvaError(f"--bounds {name}: bounds must be finite, got {rng!r}")
        if lo >= hi:
            raise EpvaError(f"--bounds {name}: the lower bound {lo:g} must be below the "
                            f"upper {hi:g}")
        out[name] = (lo, hi)
    if not out:
        raise EpvaError(f"--bounds {text!r}: expected NAME=LO:HI[,NAME=LO:HI...]")
    return out


def _bounds_kw(args, free) -> dict:
    """``{"bounds": ...}`` for :class:`epvajax.fitting.FitSettings` when ``--bounds`` is
    given, else ``{}``."""
    text = getattr(args, "bounds", None)
    if text is None:
        return {}
    return {"bounds": parse_bounds(text, free)}


def _free(args) -> tuple[str, ...]:
    """``--free`` as a tuple of names (default :data:`epvajax.fitting.DEFAULT_FREE`)."""
    if args.free:
        return tuple(x.strip() for x in args.free.split(",") if x.strip())
    return fitting.DEFAULT_FREE


def _settings(args, metas):
    """The :class:`epvajax.fitting.FitSettings` of the options (and the files' metadata)."""
    free = _free(args)
    nuisance = _names(args.nuisance, ("offset", "supply"))
    cycle_nuisance = _names(args.cycle_nuisance, ())
    max_cycles = _max_cycles(args.max_cycles)
    lead = _lead_periods(args, metas)
    return fitting.FitSettings(
        free=free, nuisance=nuisance, cycle_nuisance=cycle_nuisance, method=args.method,
        max_cycles=max_cycles, warmup=args.warmup, loss=args.loss,
        robust_scale=args.robust_scale_mm * 1e-3, covariance=args.covariance,
        max_iter=args.max_iter, lead_periods=lead,
        intervals=getattr(args, "intervals", "gauss-newton"), **_bounds_kw(args, free),
    )


def run(args):
    _bounds_kw(args, _free(args))  # options first: a bad one fails before any file is read
    _max_cycles(args.max_cycles)
    if args.max_iter < 1:
        raise EpvaError(f"--max-iter must be >= 1, got {args.max_iter}")
    cache_dir = None
    if not getattr(args, "no_compile_cache", False):
        cache_dir = enable_compile_cache()  # before anything is compiled
    files = list(args.files) or _default_files()
    recs, metas = read_recordings(files, args)
    preset = _choose_preset(args, metas, files)
    params = default_params(preset)
    if args.params:
        params = load_params_file(args.params, params)
    settings = _settings(args, metas)
    line, cb = fit_progress(settings, cache_dir, enabled=False if args.quiet else None)
    with line:
        result = fitting.fit(recs, params, settings, callback=cb)
    doc = result.to_json()
    doc["converged"] = bool(result.converged)
    doc["preset"] = preset
    doc["files"] = files
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")
    if args.plot:
        use_agg()
        save_figure(fitting.report_figure(result), args.plot)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        _print_summary(result, files, preset)
        if args.out:
            print(f"wrote {args.out}")
        if args.plot:
            print(f"wrote {args.plot}")
    if not result.converged:
        where = f'; {args.out} is marked "converged": false' if args.out else ""
        print(f"epvajax: fit: stopped without converging after {result.iterations} "
              f"iteration(s) ({result.reason}){where}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def _end(value, at_bound):
    return f"{value:.6g}" + (" (bound)" if at_bound else "")


def interval_table(result) -> list[str]:
    """The estimates table of the text summary: value, standard error, the Gauss-Newton
    95 % interval, and with profile intervals the profile one beside it where it differs
    (each end at a bound marked ``(bound)``)."""
    prof = result.profile is not None
    head = f"{'parameter':28s} {'value':>12s} {'std err':>10s}   95% interval"
    lines = [head + ("   (Gauss-Newton; profile likelihood)" if prof else "")]
    for n, e, p in result.interval_rows():
        line = f"{n:28s} {e.value:12.6g} {e.stderr:10.3g}   [{e.ci95[0]:.6g}, {e.ci95[1]:.6g}]"
        if p is not None:
            same = all(f"{a:.3g}" == f"{b:.3g}" for a, b in zip(p.interval, e.ci95))
            line += ("; profile the same" if same and not any(p.at_bound) else
                     f"; profile [{_end(p.interval[0], p.at_bound[0])}, "
                     f"{_end(p.interval[1], p.at_bound[1])}]")
        lines.append(line)
    return lines


def _print_summary(result, files, preset):
    """Print the fit's outcome, estimates with standard errors and intervals, residuals."""
    print(f"fit of {len(files)} recording(s), preset {preset}: "
          f"{'converged' if result.converged else 'NOT converged'} ({result.reason}), "
          f"{result.iterations} iterations, {result.wall_time_s:.1f} s")
    for line in interval_table(result):
        print(line)
    st = result.residual_stats
    print(f"residual RMSE {st['rmse_mm'] * 1e3:.2f} um "
          f"(noise estimate {st['sigma_mm'] * 1e3:.2f} um) over {st['n_samples']} samples; "
          f"lag-1 autocorrelation {st['lag1_autocorrelation']:.2f}")
    for w in result.warnings:
        print(f"warning: {w}")


def demo(out_dir: str, quiet: bool = False) -> int:
    """The fit step of ``epvajax demo``: the default fit, result JSON and report in out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    args = argparse.Namespace(
        files=[], free=None, bounds=None, preset=None, params=None, model="level_one",
        nuisance="offset",
        cycle_nuisance="shift,lag",
        method="lm", max_cycles="5", warmup="recording", loss="l2", robust_scale_mm=0.05,
        covariance="gauss-newton", intervals="gauss-newton", max_iter=50, json=False,
        quiet=quiet, lead_periods=None,
        no_compile_cache=False,
        out=os.path.join(out_dir, "fit_result.json"),
        plot=os.path.join(out_dir, "fit_report.png"),
    )
    return run(args)
