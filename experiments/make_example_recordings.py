"""Make the tutorial's input (data/examples/): shipped bench recordings as a foreign
data-acquisition system would export them, and the channel map that reads them.

The tutorial (docs/tutorial.md) shows how to fit the model to recordings whose columns are
not named by the bench CSV convention. Its input is the first cycles of the two shipped
synthetic 80 psi recordings (data/README.md), rewritten as a typical DAQ export: time in
milliseconds, the lift as the laser sensor's voltage (2 mm/V), the solenoid commands as
0/5 V digital outputs, the supply pressure in absolute bar, and an unused thermocouple
column; one channel map (``bench_daq.toml``) says which column is which. Only the names
and units change: values are the shipped ones, to the sensors' resolution.

    .venv/bin/python experiments/make_example_recordings.py     # a few seconds
"""

from __future__ import annotations

import argparse
import gzip
import os

import numpy as np

import epvajax
from epvajax.units import MM, MS

#: Shipped recording -> example name, cycles kept (a tutorial fits 2 and keeps 1 spare).
SOURCES = {
    "bench_1200rpm_80psi.csv.gz": ("daq_1200rpm.csv.gz", 3),
    "bench_5000rpm_80psi.csv.gz": ("daq_5000rpm.csv.gz", 3),
}
#: The laser sensor's calibration: mm of lift per volt of output.
LASER_MM_PER_V = 2.0
#: The digital outputs' high level, V.
DO_HIGH_V = 5.0
#: Columns of the export, in order (the names the channel map uses).
HEADER = ("Time [ms]", "Laser [V]", "DO1 [V]", "DO2 [V]", "P_supply [bar abs]",
          "T_oil [degC]")

CHANNEL_MAP = f"""\
# Channel map of the bench DAQ export (data/examples/daq_*.csv.gz), read by
# epvajax.bench.read_recording(path, channels="bench_daq.toml"); format: docs/FORMATS.md.
# Columns it does not name (T_oil [degC]) are ignored.

[time]
channel = "Time [ms]"
unit = "ms"

[lift]
channel = "Laser [V]"
unit = "mm"
scale = {LASER_MM_PER_V}        # laser sensor calibration, mm per volt

[sol1_cmd]
channel = "DO1 [V]"
unit = "V"
threshold = {DO_HIGH_V / 2}    # digital output, 0 / {DO_HIGH_V:g} V

[sol2_cmd]
channel = "DO2 [V]"
unit = "V"
threshold = {DO_HIGH_V / 2}

[supply]
channel = "P_supply [bar abs]"
unit = "bar"
reference = "absolute"

[metadata]
preset = "bench"
oil_psi = 90.0
warmup_cycles = 1      # the valve ran one unrecorded period before each recording
"""


def rows(rec, n_cycles: int, rng) -> list[str]:
    """The export's data rows: the first ``n_cycles`` cycles of ``rec``."""
    keep = (rec.cycle >= 0) & (rec.cycle < n_cycles)
    t = rec.t[keep] / MS
    laser = rec.lift[keep] / MM / LASER_MM_PER_V
    do1 = rec.sol1_cmd[keep] * DO_HIGH_V
    do2 = rec.sol2_cmd[keep] * DO_HIGH_V
    bar = rec.supply[keep] / 1e5
    t_oil = 41.0 + 0.2 * rng.standard_normal(t.size)  # not used by the fit
    return [f"{a:.3f},{b:.4f},{c:.0f},{d:.0f},{e:.5f},{f:.1f}"
            for a, b, c, d, e, f in zip(t, laser, do1, do2, bar, t_oil)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.normpath(os.path.join(here, "..", "data",
                                                                   "examples")))
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(7)
    for src, (name, n) in SOURCES.items():
        rec, meta = epvajax.read_bench_csv(epvajax.shipped_data(src))
        text = "\n".join([",".join(HEADER), *rows(rec, n, rng)]) + "\n"
        path = os.path.join(args.out, name)
        # mtime 0: the same input gives the same bytes
        epvajax.atomic_write_bytes(path, gzip.compress(text.encode(), mtime=0))
        print(f"wrote {path} ({n} cycles of {src}; truth: {meta['true_factors']})")
    path = os.path.join(args.out, "bench_daq.toml")
    epvajax.atomic_write_text(path, CHANNEL_MAP)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
