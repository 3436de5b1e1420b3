"""``epvajax synth``: write a synthetic bench recording (level-one model + bench imperfections)."""

from __future__ import annotations

import math

from epvajax import OperatingPoint
from epvajax.bench import synthesize, write_bench_csv
from epvajax.units import MM, MS, PSI

from ._common import add_param_args, add_quiet_arg, busy, resolve_params, resolve_preset


def add_parser(sub):
    p = sub.add_parser(
        "synth",
        help="write a synthetic bench recording (CSV) from the level-one model",
        description="Synthetic bench recording from the level-one model with stated true "
        "parameters. Every imperfection is off unless its flag asks for it.",
    )
    p.add_argument("--supply-psi", type=float, required=True, help="air supply, psi gauge")
    p.add_argument("--period-ms", type=float, required=True, help="solenoid period, ms")
    p.add_argument("--duty", type=float, required=True, help="solenoid duty, fraction (0, 1)")
    p.add_argument("--lag-ms", type=float, required=True, help="solenoid 1 to 2 lag, ms")
    p.add_argument("--oil-psi", type=float, default=None,
                   help="oil supply, psi gauge (default: = air)")
    p.add_argument("--cycles", type=int, default=1, help="solenoid periods (default 1)")
    add_param_args(p, default_preset="bench")  # --preset, --params, --set (true values, SI)
    p.add_argument("--noise-mm", type=float, default=None, help="lift sensor noise (std), mm")
    p.add_argument("--resolution-mm", type=float, default=None, help="lift quantisation step, mm")
    p.add_argument("--offset-mm", type=float, default=None, help="lift sensor offset, mm")
    p.add_argument("--ripple-psi", type=float, default=None,
                   help="cycle-to-cycle supply ripple (std), psi")
    p.add_argument("--jitter-ms", type=float, default=None, help="solenoid delay jitter (std), ms")
    p.add_argument("--supply-error-psi", type=float, default=None,
                   help="true mean supply minus the stated one, psi")
    p.add_argument("--no-supply-channel", action="store_true",
                   help="do not record the supply_pa column")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the imperfections (default 0)")
    p.add_argument("--out", required=True, help="output FILE.csv or FILE.csv.gz")
    add_quiet_arg(p)
    p.set_defaults(func=run)


def _opt(v, scale):
    """``v * scale`` (an option to SI), or ``None`` where the option is not given."""
    return None if v is None else v * scale


def run(args):
    op = OperatingPoint(args.supply_psi, args.period_ms, args.duty, args.lag_ms, args.oil_psi)
    params = resolve_params(args)
    with busy(args, f"simulating {args.cycles} cycle(s)"):
        rec, meta = synthesize(
            params, op, args.cycles,
            noise=_opt(args.noise_mm, MM), resolution=_opt(args.resolution_mm, MM),
            offset=_opt(args.offset_mm, MM), ripple=_opt(args.ripple_psi, PSI),
            jitter=_opt(args.jitter_ms, MS), supply_error=_opt(args.supply_error_psi, PSI),
            seed=args.seed, supply_channel=not args.no_supply_channel,
        )
    meta["preset"] = resolve_preset(args)
    if args.params:
        meta["params_file"] = args.params
    if args.resolution_mm:
        decimals = max(0, math.ceil(-math.log10(args.resolution_mm) - 1e-9))
    else:
        decimals = 6
    write_bench_csv(args.out, rec, meta, lift_decimals=decimals, pressure_decimals=0,
                    current_decimals=4)
    print(f"wrote {args.out}: {args.cycles} cycle(s) at {op.supply_psi:g} psi, "
          f"{op.period_ms:g} ms, duty {op.duty:g}, lag {op.lag_ms:g} ms (synthetic)")
    return 0
