"""``epvajax tune``: controller settings tuned by gradients through the closed loop.

``tune intake`` tunes the intake loop on the chapter-5 reference sequence
(:func:`epvajax.tune.tune_intake`) and writes one gains file (``--out``) for the speed and
valve; ``epvajax control intake --gains FILE`` runs with it. ``tune exhaust`` calls
:func:`epvajax.tune.tune_exhaust`. See docs/TUNING.md.
"""

from __future__ import annotations

import json
import sys

from epvajax import EpvaError, save_figure

from ._common import add_quiet_arg, use_agg


def _common_args(q, valve):
    q.add_argument("--rpm", type=float, default=None,
                   help="engine speed, rpm (default 1200 intake, the exhaust settings' own)")
    q.add_argument("--plant", choices=("level_one", "level_two"), default="level_one",
                   help="the plant the gains are for (default level_one)")
    q.add_argument("--tune-plant", choices=("level_one", "level_two"), default="level_two",
                   help="the plant the cost runs on (default level_two: for a level-one "
                   "--plant the level-two stand-in of its model reduction, seconds per "
                   "cycle less)")
    q.add_argument("--runs", type=int, default=8, help="disturbance draws per cost (8)")
    q.add_argument("--cycles", type=int, default=10,
                   help="closed-loop cycles per reference step (10)")
    q.add_argument("--iters", type=int, default=40, help="Adam iterations (40)")
    q.add_argument("--lr", type=float, default=0.05,
                   help="Adam's learning rate in log space (0.05)")
    q.add_argument("--out", metavar="GAINS.json", help=f"write the {valve} gains file here")
    q.add_argument("--plot", metavar="FILE.png", help="cost against iteration")
    q.add_argument("--json", action="store_true", help="print the result as JSON")
    add_quiet_arg(q)


def add_parser(sub):
    p = sub.add_parser("tune", help="tune controller settings by gradients through the loop",
                       description="Tune a valve controller's settings by gradients of a "
                       "batch-averaged closed-loop cost (docs/TUNING.md).")
    vs = p.add_subparsers(dest="tune_command", metavar="VALVE")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    q = vs.add_parser("intake", help="the intake loop on the chapter-5 sequence 9-6-10-7-9 mm",
                      description="Tune the intake loop (MIT gains, lift PI, step transfer, "
                      "switch thresholds) on the chapter-5 reference sequence.")
    _common_args(q, "intake")
    q.add_argument("--free", metavar="A,B", default=None,
                   help="comma-separated settings to tune (default tune.LIFT_TUNABLE); on "
                   "the level-one plant each name is one forward-mode tangent")
    q.add_argument("--open-cycles", type=int, default=None,
                   help="cycles allowed before the switch (default min_open_cycles + 10)")
    q.add_argument("--slope-rounds", type=int, default=0,
                   help="first calibrate the step transfer's prior mean slope (slope_mean) "
                   "on the tuning plant, this many hard-loop rounds (0: no); with --iters 0 "
                   "no gradient is taken")
    q.set_defaults(func=run_intake)
    e = vs.add_parser("exhaust", help="the exhaust loop (epvajax.tune.tune_exhaust)",
                      description="Tune the exhaust loop (epvajax.tune.tune_exhaust).")
    _common_args(e, "exhaust")
    e.set_defaults(func=run_exhaust)


def _check(args):
    args.rpm_given = args.rpm is not None
    if args.rpm is None:
        args.rpm = 1200.0
    for name in ("runs", "iters"):
        if getattr(args, name) < (0 if name == "iters" else 1):
            raise EpvaError(f"--{name} must be >= {0 if name == 'iters' else 1}, got "
                            f"{getattr(args, name)}")
    if args.cycles < 2:
        raise EpvaError(f"--cycles must be >= 2, got {args.cycles}")


def _finish(args, res):
    """Write the gains file and the plot of a :class:`epvajax.tune.TuneResult`, print the
    summary (what was tuned on what)."""
    valve, rpm, plant = res.valve, res.rpm, res.plant
    if args.out:
        res.write(args.out)
    if args.plot:
        use_agg()
        save_figure(res.plot(), args.plot)
    tp = res.tuned_for.get("tune_plant", plant)
    doc = dict(valve=valve, rpm=rpm, plant=plant, tune_plant=tp, settings=res.values,
               hand=res.hand, cost_before=res.cost_before, cost_after=res.cost_after,
               out=args.out)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    note = "" if tp == plant else f" (tuned on the {tp} stand-in)"
    print(f"{valve} gains for the {plant} plant at {rpm:g} rpm{note}: cost "
          f"{res.cost_before:.4g} -> {res.cost_after:.4g}")
    for k, v in res.values.items():
        print(f"  {k:>14} {res.hand[k]:>12.5g} -> {v:.5g}")
    if args.out:
        print(f"written: {args.out}")
    return 0


def run_intake(args):
    from epvajax.tune import IntakeTuneSettings, tune_intake

    _check(args)
    free = None if args.free is None else tuple(n for n in args.free.split(",") if n)
    ts = IntakeTuneSettings(rpm=args.rpm, plant=args.plant, tune_plant=args.tune_plant,
                            runs=args.runs, cycles_per_step=args.cycles, iters=args.iters,
                            learning_rate=args.lr, free=free, open_cycles=args.open_cycles,
                            slope_rounds=args.slope_rounds)
    if args.plant != args.tune_plant:
        print(f"epvajax tune intake: tuning on the {args.tune_plant} plant for the "
              f"{args.plant} plant", file=sys.stderr)
    res = tune_intake(ts, progress=False if args.quiet else None)
    return _finish(args, res)


def run_exhaust(args):
    from epvajax.tune import ExhaustTuneSettings, tune_exhaust

    _check(args)
    kw = dict(plant=args.plant, cycles_per_step=args.cycles, seeds=tuple(range(args.runs)),
              iters=args.iters, learning_rate=args.lr)
    if args.rpm_given:
        kw["rpm"] = args.rpm
    ts = ExhaustTuneSettings(**kw)
    res = tune_exhaust(ts, progress=False if args.quiet else None)
    return _finish(args, res)
