"""``epvajax control``: closed-loop valve control; ``control intake`` (thesis Secs. 3.3-3.5, 5.3).

Defaults are the thesis's bench (Sec. 5.3): ``bench`` preset, 80 psi air, 90 psi oil, 25 %
duty, a 5 ms lag in the open-loop identification period. ``--set c_f1=..``/``c_f2=..`` set the
plant's true damping. ``--plant head`` runs the level-one head on its shared supply
(:class:`epvajax.intake.HeadPlant`, L1552, L1783); ``--plenum-l``, ``--upstream-psi``,
``--regulator-band-psi``, ``--regulator-tau-ms`` set its :class:`epvajax.level_one.Supply`
(defaults the API's; the set point is ``--supply-psi``). The exhaust engineer's ``control
exhaust`` subcommands are added from ``_control_exhaust.py`` when present.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from epvajax import EpvaError, save_figure
from epvajax.intake import (
    IntakeSettings,
    calibrate_variation,
    intake_run,
    level_one_model,
    level_one_settings,
    plot_run,
)
from epvajax.level_one import Supply, recovery_time
from epvajax.units import P_ATM, PSI

from ._common import (
    add_param_args,
    add_quiet_arg,
    busy,
    print_json,
    resolve_params,
    resolve_preset,
)


def _floats(text, what):
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise EpvaError(f"--{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise EpvaError(f"--{what}: expected finite numbers, got {text!r}")
    return vals


def add_parser(sub):
    p = sub.add_parser("control", help="closed-loop valve control (intake, exhaust)",
                       description="Closed-loop valve lift and timing control.")
    control_subparsers = p.add_subparsers(dest="control_command", metavar="VALVE")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    q = control_subparsers.add_parser(
        "intake",
        help="adaptive intake lift and timing control: MIT rule, feedforward, PI (ch. 3, 5)",
        description="Adaptive intake-valve lift and timing control (thesis Secs. 3.3-3.5, 5.3): "
        "open-loop MIT-rule identification of C_f1, C_f2, then feedforward plus PI.",
    )
    q.add_argument("--rpm", type=float, default=1200.0, help="engine speed, rpm (default 1200)")
    q.add_argument("--supply-psi", type=float, default=80.0, help="air supply, psi gauge (80)")
    q.add_argument("--oil-psi", type=float, default=90.0, help="oil supply, psi gauge (90)")
    q.add_argument("--duty", type=float, default=0.25, help="solenoid duty, fraction (0.25)")
    q.add_argument("--lag-ms", type=float, default=5.0,
                   help="solenoid lag in the open-loop period, ms (5)")
    q.add_argument("--reference", default="9,6,10,7,9", help="reference lifts, mm (comma list)")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--cycles-per-step", type=int, default=None,
                   help="closed-loop cycles per reference value (default 20)")
    g.add_argument("--cycles", type=int, default=None, help="total cycles (open loop included)")
    q.add_argument("--opening-ms", type=float, default=None,
                   help="reference opening time, ms after the cycle start (opening-timing loop)")
    q.add_argument("--closing-ms", type=float, default=None,
                   help="reference closing time, ms after the cycle start (closing-timing loop)")
    q.add_argument("--plant", choices=("level_two", "level_one", "head"), default="level_two",
                   help="plant model (default level_two; head: the level-one head of two "
                   "intake and one exhaust actuator on one plenum and regulator)")
    _add_supply_args(q)
    q.add_argument("--feedforward", choices=("exact", "first_order"), default="exact",
                   help="lift/closing feedforward: exact level-two solution or (3.19)-(3.21)")
    q.add_argument("--variation", choices=("none", "bench"), default=None,
                   help="cycle-to-cycle variation (default: none on level_two, bench on level_one "
                   "and head)")
    add_param_args(q, default_preset="bench")
    q.add_argument("--noise-mm", type=float, default=0.0, help="lift sensor noise, mm (1 sigma)")
    q.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    q.add_argument("--json", action="store_true", help="print the result as JSON")
    q.add_argument("--plot", metavar="FILE.png", help="plot lift, parameters and inputs")
    q.add_argument("--gains", metavar="GAINS.json",
                   help="settings from a gains file of `epvajax tune intake` (intake valve)")
    add_quiet_arg(q)
    q.set_defaults(func=run_intake)
    try:
        from epvajax.cli._control_exhaust import add_parsers as _add_exhaust

        _add_exhaust(control_subparsers)
    except ModuleNotFoundError:
        pass


#: ``--plant head`` supply options: (flag, Supply field, SI per unit, lower bound (excluded),
#: upper bound, help). The upstream pressure is gauge (absolute in the Supply).
SUPPLY_ARGS = (
    ("plenum-l", "volume", 1e-3, 0.0, 1e4, "plenum volume, L"),
    ("upstream-psi", "upstream", PSI, 0.0, 1000.0, "pressure ahead of the regulator, psi gauge"),
    ("regulator-band-psi", "band", PSI, 0.0, 200.0, "regulator droop shut to full open, psi"),
    ("regulator-tau-ms", "reg_tau", 1e-3, 0.0, 1e4, "regulator time constant, ms"),
)


def _add_supply_args(q):
    """The head's supply options (defaults: :class:`epvajax.level_one.Supply`'s)."""
    d = Supply()
    for flag, field, unit, _, _, text in SUPPLY_ARGS:
        default = float(getattr(d, field)) / unit
        if flag == "upstream-psi":
            default = (float(d.upstream) - P_ATM) / PSI
        q.add_argument(f"--{flag}", type=float, default=None,
                       help=f"--plant head: {text} (default {default:g})")


def _head_supply(args):
    """The :class:`Supply` of ``--plant head`` from the options (set point ``--supply-psi``),
    each checked; ``None`` for another plant (an option given there is refused)."""
    given = [f for f, *_ in SUPPLY_ARGS if getattr(args, f.replace("-", "_")) is not None]
    if args.plant != "head":
        if given:
            raise EpvaError(f"--{given[0]} applies to --plant head only")
        return None
    sup = Supply(set_point=jnp.float64(P_ATM + args.supply_psi * PSI))
    for flag, field, unit, lo, hi, _ in SUPPLY_ARGS:
        v = getattr(args, flag.replace("-", "_"))
        if v is None:
            continue
        if not (math.isfinite(v) and lo < v <= hi):
            raise EpvaError(f"--{flag} must be in ({lo:g}, {hi:g}], got {v:g}")
        si = P_ATM + v * PSI if flag == "upstream-psi" else v * unit
        sup = eqx.tree_at(lambda s, f=field: getattr(s, f), sup, jnp.float64(si))
    if float(sup.upstream) <= float(sup.set_point):
        raise EpvaError(f"--upstream-psi ({(float(sup.upstream) - P_ATM) / PSI:g}) must be "
                        f"above --supply-psi ({args.supply_psi:g}), the regulator's set point")
    return sup


def _supply_meta(sup, params):
    """The head's supply in the result's meta (thesis units)."""
    return dict(plenum_l=float(sup.volume) * 1e3,
                set_point_psi=(float(sup.set_point) - P_ATM) / PSI,
                upstream_psi=(float(sup.upstream) - P_ATM) / PSI,
                regulator_band_psi=float(sup.band) / PSI,
                regulator_tau_ms=float(sup.reg_tau) * 1e3,
                recovery_time_ms=float(jax.jit(recovery_time)(sup, params)) * 1e3)


def run_intake(args):
    refs = _floats(args.reference, "reference")
    for name in ("cycles_per_step", "cycles"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise EpvaError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if not (0.0 < args.duty < 1.0):
        raise EpvaError(f"--duty must be in (0, 1), got {args.duty}")
    level_one = args.plant in ("level_one", "head")
    variation_kind = args.variation or ("bench" if level_one else "none")
    if variation_kind == "bench" and not level_one:
        raise EpvaError("--variation bench is calibrated on the level-one plant; use "
                        "--plant level_one or head (the level-two plant takes --noise-mm)")
    supply = _head_supply(args)
    gains = _read_intake_gains(args.gains) if args.gains else None
    params = resolve_params(args)
    with busy(args, f"{args.plant} plant, {args.rpm:g} rpm"):
        result, meta = _run(args, params, refs, variation_kind, gains, supply)
    result["meta"].update(preset=resolve_preset(args), variation=variation_kind,
                          feedforward=args.feedforward, **meta)
    if args.plot:
        _plot(result, args.plot)
    if args.json:
        print_json(result)
    else:
        _print(result)
    return 0


def _read_intake_gains(path):
    """The settings of an intake gains file (refused, one line: another valve's file, or a
    setting :class:`IntakeSettings` does not have). **Returns** ``(overrides, meta)``."""
    from epvajax.tune import apply_gains, read_gains

    valve, overrides, meta = read_gains(path)
    apply_gains(IntakeSettings(), overrides, valve=valve, expected_valve="intake",
                source=f"--gains {path}")
    return overrides, dict(meta, path=str(path))


def _run(args, params, refs, variation_kind, gains=None, supply=None):
    """The closed-loop run of ``control intake``: ``(result, meta)``, ``meta`` the model
    reduction (level-one and head plants), the variation's calibration (bench variation),
    the head's supply and the gains file's record (``--gains``). On the head the bench
    variation's white ``plenum_sigma`` is removed: the supply's own sag takes its place
    (as ``experiments/ch5_shared_supply.py``)."""
    from epvajax.tune import apply_gains
    meta = {}
    settings = IntakeSettings(lag_init=args.lag_ms * 1e-3, feedforward=args.feedforward)
    variation = None
    if variation_kind == "bench":
        variation, meta["variation_calibration"] = calibrate_variation(
            params, args.rpm, supply_psi=args.supply_psi, oil_psi=args.oil_psi, duty=args.duty)
        if supply is not None:
            variation = eqx.tree_at(lambda v: v.plenum_sigma, variation, jnp.float64(0.0))
            meta["plenum_sigma_removed"] = True
    if supply is not None:
        meta["supply"] = _supply_meta(supply, params)
    model = None
    if args.plant in ("level_one", "head"):
        model, info = level_one_model(params, args.rpm, args.supply_psi, args.oil_psi,
                                      args.duty, args.lag_ms)
        meta["model_reduction"] = info
        settings = level_one_settings(info, lag_init=args.lag_ms * 1e-3,
                                      feedforward=args.feedforward)
    if gains is not None:
        settings = apply_gains(settings, gains[0], valve="intake", expected_valve="intake",
                               source=f"--gains {gains[1]['path']}")
        meta["gains"] = dict(gains[1], settings=gains[0])
    result, rec = intake_run(
        params, rpm=args.rpm, supply_psi=args.supply_psi, oil_psi=args.oil_psi,
        duty=args.duty, lag_ms=args.lag_ms, references_mm=refs,
        cycles_per_step=args.cycles_per_step, cycles=args.cycles,
        opening_ms=args.opening_ms, closing_ms=args.closing_ms, plant=args.plant,
        noise_mm=args.noise_mm, variation=variation, seed=args.seed, settings=settings,
        model=model, supply=supply,
    )
    return result, meta


def _plot(result, path):
    """Write the run's figure (:func:`epvajax.intake.plot_run`) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    save_figure(plot_run(result), path)


def _print(result):
    s = result["summary"]
    m = result["meta"]
    print(f"intake control, {m['plant']} plant, {m['rpm']:g} rpm, "
          f"{m['operating_point']['supply_psi']:g} psi air, reference {m['references_mm']} mm")
    print(f"{'cycle':>5} {'mode':>6} {'ref':>6} {'peak':>7} {'C_f1':>7} {'C_f2':>7} "
          f"{'d1hat':>6} {'d2':>6}  (mm, N s/m, ms)")
    for r in result["cycles"]:
        ref = "" if r["reference_mm"] is None else f"{r['reference_mm']:.2f}"
        print(f"{r['cycle']:5d} {r['mode']:>6} {ref:>6} {r['peak_lift_mm'] or float('nan'):7.3f} "
              f"{r['c_f1']:7.2f} {r['c_f2']:7.2f} {r['delta1_hat_ms']:6.3f} "
              f"{r['delta2_ms'] if r['delta2_ms'] is not None else float('nan'):6.3f}")
    if s.get("switch_cycle") is None:
        print("the identification did not converge: no switch to closed loop")
        return
    print(f"switch to closed loop at cycle {s['switch_cycle']}: C_f1 = {s['c_f1']}, "
          f"C_f2 = {s['c_f2']}")
    for st in s.get("steps", []):
        print(f"  {st['reference_mm']:.2f} mm from cycle {st['first_cycle']}: within 0.5 mm "
              f"after {st['cycles_to_0p5mm']} cycle(s); max |steady error| "
              f"{st['max_abs_steady_error_mm']} mm; peak 3 sigma {st['peak_three_sigma_mm']} mm")
