"""Settings of the exhaust-valve models that :class:`epvajax.Params` does not hold.

Every value is SI; the unit and the source or reasoning of each is beside it (and in
``docs/EXHAUST.md``). The actuator itself (mass, spring, piston, damping, solenoid delays)
comes from the ``exhaust`` preset of :func:`epvajax.default_params`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from ..units import BENCH_DT, MM, MS, PSI

# name: (value SI, unit, source or reasoning)
SETTINGS_INFO: dict[str, tuple[float, str, str]] = {
    # --- engine geometry (thesis Sec. 4.2.2)
    "bore": (90.2e-3, "m", "thesis Sec. 4.2.2: bore 90.2 mm (Ford 5.4 L)"),
    "rod": (169.2e-3, "m", "thesis Sec. 4.2.2: connecting rod L = 169.2 mm"),
    "crank": (52.9e-3, "m", "thesis Sec. 4.2.2: crank radius r = stroke/2 = 52.9 mm"),
    "compression_ratio": (9.8, "-", "Ford 5.4 L 3V (2004-2010) published compression ratio 9.8:1 (THESIS-NOTES)"),
    # --- burned gas at exhaust valve opening (the thesis took k, R, T from WAVE)
    "gas_k": (1.3, "-", "burned stoichiometric gasoline mixture at 1000-1400 K: k = 1.28-1.32 (Heywood, ICE Fundamentals, Fig 4.9)"),
    "gas_r": (287.0, "J/(kg K)", "burned gas, mean molar mass ~28.9 g/mol (Heywood Sec. 4.2): R = 8314/28.9"),
    "t_evo": (1200.0, "K", "SI engine burned gas at exhaust valve opening, 1100-1300 K (Heywood Sec. 6.5)"),
    "theta_evo": (130.0 * math.pi / 180.0, "rad", "EVO 50 deg before BDC (130 deg ATDC firing), typical 2-valve/3-valve SI timing"),
    "p_evo": (55.0 * PSI, "Pa gauge", "mean cylinder pressure at EVO, ~4.8 bar abs, SI engine near full load; close to the 60 psi the bench's chamber imitates (Sec. 5.2.1)"),
    "p_evo_sigma": (14.5 / 3.0 * PSI, "Pa", "cycle-to-cycle standard deviation: the bench's 14.5 psi maximum variation (Sec. 4.5) taken as 3 sigma"),
    "p_evo_clip": (14.5 * PSI, "Pa", "truncation of the variation at +-14.5 psi (3 sigma)"),
    "cd_ex": (0.65, "-", "exhaust valve curtain-area discharge coefficient at low and mid lift, 0.6-0.7 (Heywood Sec. 6.3)"),
    # --- the bench's pressurised chamber (Sec. 5.2.1)
    "chamber_supply": (65.0 * PSI, "Pa gauge", "thesis Sec. 5.2.1: chamber supplied at 65 psi"),
    "chamber_volume": (0.5e-3, "m^3", "chosen: 0.5 litre, near the cylinder volume at EVO (0.6 l), so the pressure drops quickly when the valve opens (Sec. 5.2.1); Fig 5.3 gives no size"),
    "chamber_cd_area": (1.4e-5, "m^2", "supply restriction C_d A, calibrated: recovers to ~60 psi by the next opening at 600 rpm (Sec. 5.2.1); see docs/EXHAUST.md"),
    "chamber_temp": (295.0, "K", "supply air temperature, isothermal chamber (thesis T_atm = 295 K)"),
    "chamber_var": (14.5 * PSI, "Pa", "thesis Sec. 4.5: cycle-to-cycle variation as large as 14.5 psi; uniform draw in [0, 14.5] psi below the recovered pressure"),
    # --- actuator timing not in Params
    "dt_off": (0.5e-3, "s", "solenoid-1 release delay, as the level-two model (epvajax.level_two.DEFAULT_DT_OFF)"),
    "duty": (0.25, "-", "solenoid-1 on-time fraction of the period, as the bench's intake runs (Sec. 5.3)"),
    # --- sensor and estimator (Sec. 4.3.3)
    "noise": (0.1 * MM, "m", "sensor white noise sigma at the 40 us sample period (the default of --noise-mm)"),
    "dt": (BENCH_DT, "s", "sample period of the valve controller, 40 us (Sec. 5.2.2)"),
    "kf_qx": (1e-8, "m^2/s", "process-noise PSD on the displacement equation: small (kinematics are exact)"),
    "kf_qv": (40.0, "m^2/s^3", "process-noise PSD on the velocity equation: unmodelled force ~20 N (deviation of F_b from its piecewise fit) with ~1 ms correlation, (20 N / 0.1 kg)^2 * 1 ms"),
    # --- real-time loop
    "window": (16.0 * MS, "s", "length of the controlled opening window from solenoid 1 on (covers lag + dt2 + coast)"),
    "lag_max": (9.0 * MS, "s", "latest solenoid-2 command: fired there if the prediction never reaches the reference"),
    "kp": (0.2, "-", "per-cycle PI proportional gain on the peak-lift error (low, so the feedforward dominates: Sec. 5.4.1)"),
    "ki": (0.3, "-", "per-cycle PI integral gain"),
    "trim_max": (2.0 * MM, "m", "anti-windup clamp of the PI trim of the reference"),
    # --- affine correction of the feedforward's set point (0: none; found by tuning)
    "ff_offset": (0.0, "m", "offset added to the set point the feedforward fires for (the PDC threshold, or the table's lookup): none by hand; a tunable (epvajax.tune)"),
    "ff_slope": (0.0, "-", "correction of that set point per metre of reference above FF_PIVOT (8 mm): none by hand; a tunable (epvajax.tune)"),
}

#: m: the reference about which ``ff_slope`` turns the feedforward's set point (the middle
#: of the thesis's 6-11 mm references).
FF_PIVOT = 8.0 * MM


class ExhaustSettings(eqx.Module):
    """Exhaust-model settings (SI, float64 scalars); see :data:`SETTINGS_INFO`."""

    bore: jnp.ndarray
    rod: jnp.ndarray
    crank: jnp.ndarray
    compression_ratio: jnp.ndarray
    gas_k: jnp.ndarray
    gas_r: jnp.ndarray
    t_evo: jnp.ndarray
    theta_evo: jnp.ndarray
    p_evo: jnp.ndarray
    p_evo_sigma: jnp.ndarray
    p_evo_clip: jnp.ndarray
    cd_ex: jnp.ndarray
    chamber_supply: jnp.ndarray
    chamber_volume: jnp.ndarray
    chamber_cd_area: jnp.ndarray
    chamber_temp: jnp.ndarray
    chamber_var: jnp.ndarray
    dt_off: jnp.ndarray
    duty: jnp.ndarray
    noise: jnp.ndarray
    dt: jnp.ndarray
    kf_qx: jnp.ndarray
    kf_qv: jnp.ndarray
    window: jnp.ndarray
    lag_max: jnp.ndarray
    kp: jnp.ndarray
    ki: jnp.ndarray
    trim_max: jnp.ndarray
    ff_offset: jnp.ndarray
    ff_slope: jnp.ndarray

    @property
    def a_cyl(self):
        """Cylinder bore area, m^2: pi (bore/2)^2 = 6.39e-3 m^2 (the print's 0.0401 is wrong)."""
        return jnp.pi * (0.5 * self.bore) ** 2

    def ff_setpoint(self, r):
        """The set point (m) the feedforward fires for at the (PI-trimmed) reference r:
        ``r + ff_offset + ff_slope (r - FF_PIVOT)`` (r itself with the hand settings)."""
        return r + self.ff_offset + self.ff_slope * (r - FF_PIVOT)

    @property
    def v_clearance(self):
        """Clearance volume V_c = V_d / (CR - 1), m^3 (V_d = A_cyl 2 r)."""
        return self.a_cyl * 2.0 * self.crank / (self.compression_ratio - 1.0)


def default_settings(**values) -> ExhaustSettings:
    """The default exhaust settings, with named values replaced (SI units)."""
    out = {k: v[0] for k, v in SETTINGS_INFO.items()}
    for k, v in values.items():
        if k not in out:
            raise ValueError(f"unknown exhaust setting {k!r}; valid: {', '.join(SETTINGS_INFO)}")
        out[k] = v
    return ExhaustSettings(**{k: jnp.asarray(v, dtype=jnp.float64) for k, v in out.items()})


def replace_settings(s: ExhaustSettings, **values) -> ExhaustSettings:
    """A copy of ``s`` with the named settings replaced (SI)."""
    for k in values:
        if k not in SETTINGS_INFO:
            raise ValueError(f"unknown exhaust setting {k!r}; valid: {', '.join(SETTINGS_INFO)}")
    names = list(values)
    return eqx.tree_at(
        lambda t: [getattr(t, n) for n in names],
        s,
        [jnp.asarray(values[n], dtype=jnp.float64) for n in names],
    )
