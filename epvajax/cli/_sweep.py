"""``epvajax sweep GRID.toml``: solve an operating-matrix grid, write one CSV row per point."""

from __future__ import annotations

import json
import os
import sys

import jax

from epvajax import EpvaError, save_figure
from epvajax.sweeps import load_grid, plot_sweep, sweep

from ._common import add_quiet_arg, check_output_path, use_agg


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="solve a grid of operating points (TOML) in vmapped chunks; CSV of metrics",
        description=(
            "Solve every point of GRID.toml (a product of axes, explicit points and "
            "parameter variations; format in docs/SWEEP.md) in jitted, vmapped chunks and "
            "write one CSV row per point with its inputs, metrics and solver status. "
            "Interrupted sweeps resume from the chunks already written."
        ),
    )
    p.add_argument("grid", metavar="GRID.toml", help="the grid (TOML)")
    p.add_argument(
        "--out",
        metavar="CSV",
        help="results CSV (default: the grid's name with .csv, in the current directory)",
    )
    p.add_argument("--plot", metavar="FILE", help="write lift and timing maps (PNG, PDF, SVG)")
    p.add_argument(
        "--devices", type=int, default=1, metavar="N",
        help="shard each chunk over N local devices (CPU: needs "
        "XLA_FLAGS=--xla_force_host_platform_device_count=N)",
    )
    p.add_argument("--chunk-size", type=int, metavar="K",
                   help="points per vmapped solve (default: the grid's, else chosen for memory)")
    p.add_argument("--restart", action="store_true",
                   help="discard results already written to --out and start again")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_quiet_arg(p, "--no-progress")
    mh = p.add_argument_group("multi-host (jax.distributed; see docs/SWEEP.md)")
    mh.add_argument("--coordinator", metavar="HOST:PORT",
                    help="coordinator address of jax.distributed.initialize")
    mh.add_argument("--num-processes", type=int, metavar="P",
                    help="number of processes of the sweep (one per host)")
    mh.add_argument("--process-id", type=int, metavar="I",
                    help="this process's index, 0 .. P-1 (process 0 writes the CSV)")
    p.set_defaults(func=run)


_DIST_ENV = "EPVAJAX_DISTRIBUTED_READY"

# jax.distributed.initialize must run before JAX's backend starts, and importing epvajax
# may start it; so the CLI starts a fresh interpreter that initialises first.
_BOOT = """
import os
import sys
# Native libraries (Gloo) print to fd 1; keep stdout for the command's own output.
_out = os.dup(1)
os.dup2(2, 1)
sys.stdout = os.fdopen(_out, "w", buffering=1)
import jax
try:
    jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=int(sys.argv[2]),
                               process_id=int(sys.argv[3]), initialization_timeout=120)
except Exception as e:
    msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
    print(f"epvajax: error: jax.distributed.initialize failed: {msg}", file=sys.stderr)
    sys.exit(2)
from epvajax.cli import main
sys.exit(main(sys.argv[4:]))
"""


def _reexec_distributed(args) -> None:
    """Re-run this command in a fresh interpreter that initialises ``jax.distributed``
    first (see ``_BOOT``); does not return."""
    if ":" not in args.coordinator:
        raise EpvaError(f"--coordinator must be HOST:PORT, got {args.coordinator!r}")
    if args.num_processes < 1:
        raise EpvaError(f"--num-processes must be >= 1, got {args.num_processes}")
    if not 0 <= args.process_id < args.num_processes:
        raise EpvaError(
            f"--process-id must be in [0, {args.num_processes}), got {args.process_id}"
        )
    argv = ["sweep", args.grid, "--devices", str(args.devices),
            "--coordinator", args.coordinator, "--num-processes", str(args.num_processes),
            "--process-id", str(args.process_id)]
    for flag, value in (("--out", args.out), ("--plot", args.plot),
                        ("--chunk-size", args.chunk_size)):
        if value is not None:
            argv += [flag, str(value)]
    for flag, on in (("--restart", args.restart), ("--json", args.json),
                     ("--quiet", args.quiet)):
        if on:
            argv.append(flag)
    env = dict(os.environ)
    env[_DIST_ENV] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, "-c", _BOOT, args.coordinator,
                               str(args.num_processes), str(args.process_id), *argv], env)


def default_out(grid_path) -> str:
    """The results CSV of a sweep given no ``--out``: the grid's name with ``.csv``, in the
    current directory."""
    return os.path.splitext(os.path.basename(grid_path))[0] + ".csv"


def check_store(out) -> None:
    """Refuse, before any work, a results path whose store cannot be used: the CSV itself
    (:func:`check_output_path`), its parts folder ``<out>.parts`` (a folder, if present) and
    its record ``<out>.sweep.json`` (a file, if present), all in the CSV's directory."""
    check_output_path(out, "--out")
    parts, record = out + ".parts", out + ".sweep.json"
    if os.path.exists(parts) and not os.path.isdir(parts):
        raise EpvaError(f"--out {out}: {parts} (the sweep's parts folder) is not a directory")
    if os.path.isdir(record):
        raise EpvaError(f"--out {out}: {record} (the sweep's record) is a directory")


def run(args) -> int:
    out = args.out or default_out(args.grid)
    check_store(out)  # before anything is solved (or the processes started)
    dist = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in dist):
        if any(v is None for v in dist):
            raise EpvaError("--coordinator, --num-processes and --process-id go together")
        if os.environ.get(_DIST_ENV) != "1":
            _reexec_distributed(args)  # does not return

    grid = load_grid(args.grid)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise EpvaError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    res = sweep(
        None,
        grid,
        out=out,
        chunk_size=args.chunk_size,
        n_devices=args.devices,
        progress=False if args.quiet else None,
        restart=args.restart,
    )
    if jax.process_index() != 0:
        return 0
    plot = None
    if args.plot:
        use_agg()
        plot = save_figure(plot_sweep(res), args.plot)
    summary = res.summary()
    summary["plot"] = plot
    if args.json:
        json.dump(summary, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        pps = summary["points_per_s"]
        rate = f", {pps:g} points/s" if pps else ""
        print(
            f"sweep: {summary['points']} points ({summary['ok']} ok, {summary['failed']} "
            f"failed, {summary['invalid']} invalid) -> {out}; chunks of {res.chunk_size} on "
            f"{res.n_devices} device(s), {res.chunks_run} solved, {res.chunks_resumed} "
            f"resumed{rate}, compile {res.compile_s:.1f} s"
        )
        for f in summary["first_failures"][:5]:
            print(f"  point {f['point']}: {f['status']}: {f['reason']}")
        if plot:
            print(f"plot: {plot}")
    return 0
