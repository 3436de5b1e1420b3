"""``epvajax fit``: identify level-one parameters from bench recordings (default: shipped data)."""

from __future__ import annotations

import argparse
import json
import os
import sys

from epvajax import PRESETS, EpvaError, atomic_write_text, default_params, fitting, save_figure
from epvajax.bench import load_params_file, read_bench_csv

from ._common import use_agg

#: The shipped recordings ``epvajax fit`` uses when given no file (data/README.md).
DEFAULT_DATA = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


def data_dir() -> str:
    """The ``data/`` folder of the source checkout this package runs from."""
    return os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(__file__))), "data")


def add_parser(sub):
    p = sub.add_parser(
        "fit",
        help="fit model parameters to bench recordings (no file: the shipped data)",
        description="Fit level-one parameters to one or more bench CSV recordings jointly, "
        "with standard errors and 95%% intervals. With no file, fits the shipped synthetic "
        "bench recordings (1200 and 5000 rpm at 80 psi).",
    )
    p.add_argument("files", nargs="*", metavar="FILE.csv")
    p.add_argument("--free", default=None, help="comma-separated parameters to fit "
                   "(default c_f,cd_in,cd_out,alpha_p)")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="parameters to start from and hold (default: the files' metadata, "
                   "else bench)")
    p.add_argument("--params", default=None, help="start from a fit result / flat JSON (SI)")
    p.add_argument("--model", default="level_one", choices=["level_one"])
    p.add_argument("--nuisance", default="offset",
                   help="per-recording nuisance parameters: offset, supply, both "
                   "(comma-separated) or none (default offset)")
    p.add_argument("--cycle-nuisance", default="shift,lag",
                   help="per-cycle nuisance parameters, absorbing solenoid delay jitter: "
                   "shift (delay of the whole response), lag (solenoid 2's lag), both "
                   "comma-separated, or none (default shift,lag)")
    p.add_argument("--method", default="lm", choices=["lm", "optimistix", "adam", "sgd"])
    p.add_argument("--max-cycles", default="5",
                   help="cycles per recording, evenly spaced (default 5; 'all')")
    p.add_argument("--warmup", default="recording", choices=["recording", "cycle", "rest"])
    p.add_argument("--loss", default="l2", choices=["l2", "huber"])
    p.add_argument("--robust-scale-mm", type=float, default=0.05, help="Huber threshold, mm")
    p.add_argument("--covariance", default="gauss-newton", choices=["gauss-newton", "cluster"])
    p.add_argument("--max-iter", type=int, default=50)
    p.add_argument("--out", default=None, help="write the result JSON here (atomically)")
    p.add_argument("--plot", default=None, help="write the report figure here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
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


def _progress(stream):
    """A fit callback that shows the iteration, loss and values on one line of ``stream``."""
    def cb(it, loss, values):
        vals = "  ".join(f"{k}={v:.5g}" for k, v in values.items())
        stream.write(f"\r\x1b[2Kiter {it:3d}  loss {loss:.4e}  {vals}")
        stream.flush()

    return cb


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
    """``--preset``, else the one preset the files' metadata name, else ``bench``."""
    preset = args.preset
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


def _settings(args, metas):
    """The :class:`epvajax.fitting.FitSettings` of the options (and the files' metadata)."""
    if args.free:
        free = tuple(x.strip() for x in args.free.split(",") if x.strip())
    else:
        free = fitting.DEFAULT_FREE
    nuisance = _names(args.nuisance, ("offset", "supply"))
    cycle_nuisance = _names(args.cycle_nuisance, ())
    max_cycles = _max_cycles(args.max_cycles)
    lead = _lead_periods(args, metas)
    return fitting.FitSettings(
        free=free, nuisance=nuisance, cycle_nuisance=cycle_nuisance, method=args.method,
        max_cycles=max_cycles, warmup=args.warmup, loss=args.loss,
        robust_scale=args.robust_scale_mm * 1e-3, covariance=args.covariance,
        max_iter=args.max_iter, lead_periods=lead,
    )


def run(args):
    if not getattr(args, "no_compile_cache", False):
        enable_compile_cache()  # before anything is compiled
    files = list(args.files) or _default_files()
    recs, metas = [], []
    for f in files:
        r, m = read_bench_csv(f)
        recs.append(r)
        metas.append(m)
    preset = _choose_preset(args, metas, files)
    params = default_params(preset)
    if args.params:
        params = load_params_file(args.params, params)
    settings = _settings(args, metas)
    show = sys.stderr.isatty() and not args.quiet
    cb = _progress(sys.stderr) if show else None
    result = fitting.fit(recs, params, settings, callback=cb)
    if show:
        sys.stderr.write("\n")
    doc = result.to_json()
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
    return 0


def _print_summary(result, files, preset):
    """Print the fit's outcome, estimates with standard errors and intervals, residuals."""
    print(f"fit of {len(files)} recording(s), preset {preset}: "
          f"{'converged' if result.converged else 'NOT converged'} ({result.reason}), "
          f"{result.iterations} iterations, {result.wall_time_s:.1f} s")
    print(f"{'parameter':28s} {'value':>12s} {'std err':>10s}   95% interval")
    for n, e in list(result.parameters.items()) + list(result.nuisance.items()):
        print(f"{n:28s} {e.value:12.6g} {e.stderr:10.3g}   [{e.ci95[0]:.6g}, {e.ci95[1]:.6g}]")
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
        files=[], free=None, preset=None, params=None, model="level_one", nuisance="offset",
        cycle_nuisance="shift,lag",
        method="lm", max_cycles="5", warmup="recording", loss="l2", robust_scale_mm=0.05,
        covariance="gauss-newton", max_iter=50, json=False, quiet=quiet, lead_periods=None,
        no_compile_cache=False,
        out=os.path.join(out_dir, "fit_result.json"),
        plot=os.path.join(out_dir, "fit_report.png"),
    )
    return run(args)
