"""Chapter 2 (L508): why a shorter period cuts the 5 ms-lag lift, and the damper onset.

At 30 psi, 30 % duty and a 5 ms lag (chapter2 preset) for the 100, 40 and 24 ms periods:
the peak lift and its time, when the valve starts to return (velocity below -0.05 m/s
after solenoid 1 goes off, or after the peak), and when the lift falls through the damper
onset ``damper_p1`` (the thesis: "The hydraulic damper is initiated at 3.7ms").

Run: .venv/bin/python experiments/ch2_release_and_damper.py   (a few seconds)
"""

import numpy as np

import epvajax as e


def main():
    p = e.default_params("chapter2")
    p1 = float(p.damper_p1)
    for period in (100.0, 40.0, 24.0):
        op = e.OperatingPoint(supply_psi=30, period_ms=period, duty=0.30, lag_ms=5)
        tr = e.simulate(p, op)
        t, y, v = (np.asarray(a) for a in (tr.t, tr.lift, tr.velocity))
        ipk = int(np.argmax(y))
        off = 0.30 * period * 1e-3
        after = np.maximum(off, t[ipk])
        k_ret = int(np.flatnonzero((t > after) & (v < -0.05))[0])
        k_damp = ipk + int(np.flatnonzero(y[ipk:] < p1)[0])
        print(f"{period:5.0f} ms: peak {y[ipk] * 1e3:.2f} mm at {t[ipk] * 1e3:.2f} ms; "
              f"solenoid 1 off {off * 1e3:.2f} ms; return from {t[k_ret] * 1e3:.2f} ms; "
              f"lift through {p1 * 1e3:.0f} mm (damper onset) {(t[k_damp] - t[k_ret]) * 1e3:.2f} "
              "ms after the return starts")


if __name__ == "__main__":
    main()
