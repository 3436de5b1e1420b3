"""``epvajax design GRID.toml --free ... --budget K``: the D-optimal choice of the cycles to
record on the bench (docs/DESIGN.md)."""

from __future__ import annotations

import math
import sys

from epvajax import EpvaError, default_params, design, fitting
from epvajax.bench import load_params_file
from epvajax.sweeps import load_grid
from epvajax.units import MM

from ._common import add_quiet_arg, busy, print_json


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "design",
        help="choose the K bench cycles that tell most about the free parameters (D-optimal)",
        description=(
            "From the operating points of GRID.toml (a sweep grid, docs/SWEEP.md: its preset "
            "and [params] are the parameters the sensitivities are taken at, its dt_us the "
            "recordings' sample period) choose --budget K recorded cycles (a point may be "
            "chosen more than once) maximising log det of the fit's Fisher information, "
            "and print each free parameter's expected standard error beside the same K "
            "cycles spread over the chapter-2 operating matrix (docs/DESIGN.md)."
        ),
    )
    p.add_argument("grid", metavar="GRID.toml", help="the candidate operating points (TOML)")
    p.add_argument("--free", default=",".join(fitting.DEFAULT_FREE),
                   help="comma-separated parameters the fit will free "
                   f"(default {','.join(fitting.DEFAULT_FREE)})")
    p.add_argument("--budget", type=int, required=True, metavar="K",
                   help="recorded cycles to choose (at least the number of free parameters)")
    p.add_argument("--out", metavar="CSV", help="write the plan (operating point, count) as CSV")
    p.add_argument("--sigma-mm", type=float, default=design.DEFAULT_SIGMA / MM,
                   help="lift sensor noise (standard deviation), mm "
                   f"(default {design.DEFAULT_SIGMA / MM:g}, the shipped recordings')")
    p.add_argument("--params", metavar="FILE",
                   help="take the sensitivities at a fit result's values (epvajax fit --out), "
                   "applied over the grid's preset")
    p.add_argument("--json", action="store_true", help="print the plan and its figures as JSON")
    add_quiet_arg(p)
    p.set_defaults(func=run)


def _free(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise EpvaError("--free: no parameter named")
    return names


def _table(r) -> str:
    lines = [f"{'supply psi':>10} {'oil psi':>8} {'period ms':>9} {'duty':>5} {'lag ms':>6} "
             f"{'cycles':>6}"]
    for op, n in r.chosen():
        lines.append(f"{op.supply_psi:10g} {op.oil_psi_effective:8g} {op.period_ms:9g} "
                     f"{op.duty:5g} {op.lag_ms:6g} {n:6d}")
    lines.append("")
    lines.append(f"{'parameter':>10} {'se (plan)':>12} {'se (ch2 matrix)':>16}")
    for name, a, b in zip(r.free, r.stderr, r.matrix_stderr):
        lines.append(f"{name:>10} {a:12.4g} {b:16.4g}")
    lines.append(f"det(cov) plan / matrix = {r.det_ratio:.3g} (ellipsoid volume ratio "
                 f"{r.volume_ratio:.3g}); D-efficiency >= {r.efficiency_bound:.3f}")
    return "\n".join(lines)


def run(args) -> int:
    free = _free(args.free)
    if args.budget < len(free):
        raise EpvaError(f"--budget {args.budget}: needs at least as many cycles as free "
                        f"parameters ({len(free)}: {', '.join(free)})")
    if not (math.isfinite(args.sigma_mm) and args.sigma_mm > 0):
        raise EpvaError(f"--sigma-mm must be > 0, got {args.sigma_mm:g}")
    grid = load_grid(args.grid)
    params = None
    if args.params:
        params = load_params_file(args.params, default_params(grid.preset))
    with busy(args, "sensitivities of every candidate (one batched solve)"):
        r = design.design_plan(grid, free, args.budget, params=params,
                               sigma=args.sigma_mm * MM)
    if args.out:
        design.write_plan(args.out, r)
    if args.json:
        print_json(r.summary())
    else:
        print(_table(r))
        if args.out:
            print(f"plan: {args.out}", file=sys.stderr)
    return 0
