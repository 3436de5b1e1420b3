"""``epvajax identify FILE.csv``: C_f1, C_f2 from a bench recording (thesis Sec. 3.4.3).

As the thesis does on its bench data (Figs 3.11-3.16): the MIT rule cycle by cycle
(``--method mit``, the default) or an offline least-squares fit of the same windows
(``--method gradient``). The rest of the level-two model comes from the model reduction of
the recording's first cycle; the windows and delays are detected on the data. Prints the
per-cycle estimates and where they converged (both within 5 % of their final value from
that cycle on).
"""

from __future__ import annotations

import math

import numpy as np

from epvajax import EpvaError

from ._common import add_param_args, add_quiet_arg, busy, print_json, resolve_params
from ._inputs import add_channels_arg, read_recordings


def add_parser(sub):
    p = sub.add_parser("identify", help="identify C_f1, C_f2 on a bench recording (MIT rule)",
                       description="Level-two identification of C_f1 and C_f2 on a bench "
                       "recording: the thesis's MIT rule or an offline gradient fit.")
    p.add_argument("file", metavar="FILE", help="bench recording (.csv, .csv.gz, .mat, .mf4)")
    add_channels_arg(p)
    p.add_argument("--method", choices=("mit", "gradient"), default="mit",
                   help="the MIT rule cycle by cycle (default) or an offline gradient fit of "
                   "the same windows")
    p.add_argument("--closing-start-mm", type=float, default=1.0,
                   help="start the closing window this far into the return, from the measured "
                   "state (default 1 mm; 0 = at the return point from rest)")
    add_param_args(p, default_preset="bench")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="plot the estimates per cycle")
    add_quiet_arg(p)
    p.set_defaults(func=run)


def _f(x, scale=1.0, nd=6):
    x = float(x)
    return round(x * scale, nd) if math.isfinite(x) else None


def run(args):
    if not (0.0 <= args.closing_start_mm < 5.0):
        raise EpvaError(f"--closing-start-mm must be in [0, 5), got {args.closing_start_mm}")
    if args.plot and args.method != "mit":
        raise EpvaError("--plot draws the per-cycle estimates of --method mit; the gradient "
                        "method has none")
    with busy(args, f"identifying C_f1, C_f2 ({args.method})"):
        out = _identify(args)
    if args.plot:
        _plot(out, args.plot)
    _print(out, args)
    return 0


def _identify(args) -> dict:
    """The identification's result document (model reduction, per-cycle or final values)."""
    import jax.numpy as jnp

    from epvajax.intake import (
        IntakeSettings,
        cycles_from_recording,
        identify_gradient,
        identify_mit,
        reduction_start,
        solenoid_delay,
    )
    from epvajax.level_two import reduce_level_one

    (rec,), (meta,) = read_recordings([args.file], args)
    params = resolve_params(args)
    cd = cycles_from_recording(rec)
    # the sensor's offset: the seated level at the end of each cycle
    base = jnp.median(cd.lift[:, -50:], axis=1, keepdims=True)
    import equinox as eqx

    cd = eqx.tree_at(lambda c: c.lift, cd, cd.lift - base)
    drive = rec.op.drive()
    drive = eqx.tree_at(lambda d: (d.lag, d.on_time), drive,
                        (cd.lag[0], cd.t_off1[0] - cd.t_on1[0]))
    t0 = cd.t - cd.t_on1[0]
    red = reduce_level_one(params, drive, t0, cd.lift[0],
                           init=reduction_start(params, t0, cd.lift[0], drive.on_time))
    model = red.params(params, drive)
    extra = 0.0
    if cd.has_current:
        d2, _ = solenoid_delay(cd.t, cd.i2[0], cd.t_on1[0] + cd.lag[0])
        extra = float(red.dt2 - d2)
    settings = IntakeSettings(pulse_end_extra=extra,
                              close_start_drop=args.closing_start_mm * 1e-3)
    out = dict(file=args.file, method=args.method, cycles=int(cd.lift.shape[0]),
               operating_point=rec.op.as_dict(),
               model_reduction=dict(c_f1=_f(red.c_f1), c_f2=_f(red.c_f2),
                                    air_fraction=_f(red.air_fraction), rms_mm=_f(red.rms, 1e3)))
    if args.method == "mit":
        r = {k: np.asarray(v) for k, v in identify_mit(model, settings, cd).items()}
        c1, c2 = r["c_f1"], r["c_f2"]
        conv = _converged(c1, c2)
        out["per_cycle"] = [dict(cycle=k + 1, c_f1=_f(c1[k]), c_f2=_f(c2[k]),
                                 rms_error_open_um=_f(r["rms_open"][k], 1e6, 2),
                                 rms_error_close_um=_f(r["rms_close"][k], 1e6, 2),
                                 delta1o_ms=_f(r["delta1o_measured"][k], 1e3),
                                 delta2o_ms=_f(r["delta2o_measured"][k], 1e3))
                            for k in range(c1.shape[0])]
        out.update(c_f1=_f(c1[-1]), c_f2=_f(c2[-1]), converged_cycle=conv,
                   delta1o_ms=_f(np.median(r["delta1o_measured"][-20:]), 1e3),
                   delta2o_ms=_f(np.median(r["delta2o_measured"][-20:]), 1e3))
    else:
        c1, c2, s1, s2, rms, steps = identify_gradient(model, settings, cd)
        out.update(c_f1=_f(c1), c_f2=_f(c2), stderr_c_f1=_f(s1), stderr_c_f2=_f(s2),
                   rms_error_um=_f(rms, 1e6, 2), steps=int(steps))
    return out


def _print(out, args) -> None:
    """The result on stdout: JSON (``--json``) or the per-cycle table and the values."""
    if args.json:
        print_json(out)
    else:
        if args.method == "mit":
            for row in out["per_cycle"]:
                print(f"cycle {row['cycle']:4d}: C_f1 {row['c_f1']:8.3f}  C_f2 {row['c_f2']:8.3f}"
                      f"  rms {row['rms_error_open_um']} / {row['rms_error_close_um']} um")
            print(f"converged (within 5 % of the final values) from cycle {out['converged_cycle']}")
            print(f"delta1o {out['delta1o_ms']} ms, delta2o {out['delta2o_ms']} ms")
        print(f"C_f1 = {out['c_f1']}, C_f2 = {out['c_f2']} N s/m ({args.method})")


def _converged(c1, c2, tol=0.05):
    ok = (np.abs(c1 - c1[-1]) <= tol * abs(c1[-1])) & (np.abs(c2 - c2[-1]) <= tol * abs(c2[-1]))
    bad = np.flatnonzero(~ok)
    if not ok[-1]:
        return None
    return int(bad[-1]) + 2 if bad.size else 1


def _plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from epvajax import save_figure

    rows = out["per_cycle"]
    k = [r["cycle"] for r in rows]
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax[0].plot(k, [r["c_f1"] for r in rows], label="C_f1")
    ax[0].plot(k, [r["c_f2"] for r in rows], label="C_f2")
    ax[0].set_ylabel("N s/m")
    ax[1].plot(k, [r["delta1o_ms"] for r in rows], label="delta1o")
    ax[1].plot(k, [r["delta2o_ms"] for r in rows], label="delta2o")
    ax[1].set_ylabel("ms")
    ax[1].set_xlabel("cycle")
    for a in ax:
        a.legend()
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
