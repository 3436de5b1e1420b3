"""Operating points (the thesis's units, validated) and their SI drive pytree.

An :class:`OperatingPoint` is what a user types: supply pressure in psi (gauge), solenoid
period in ms, duty as a fraction, lag between the solenoids in ms. Validation happens
here, in Python, with a message naming the field. :class:`Drive` is the same thing in SI
as a pytree of float64 arrays, so that many points can be vmapped.

Solenoid timing within one period (Fig 2.6, Sec. 3.3.1): solenoid 1 is on over
``[0, duty * period)``; solenoid 2 "runs on the same frequency and the same duty cycle as
solenoid 1 with a time delay", so it is on over ``[lag, lag + duty * period)``.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp

from .units import MS, PSI, P_ATM


@dataclasses.dataclass(frozen=True)
class OperatingPoint:
    """One operating point of the actuator, in the thesis's units.

    **Arguments:**

    - `supply_psi`: air supply pressure, psi gauge (> 0).
    - `period_ms`: solenoid period, ms (1200 rpm <-> 100 ms).
    - `duty`: solenoid on-time as a fraction of the period, in (0, 1).
    - `lag_ms`: delay from solenoid 1 on to solenoid 2 on, ms; 0 <= lag < on-time, and
      solenoid 2 must switch off within the period (lag + on-time <= period).
    - `oil_psi`: oil supply pressure, psi gauge; ``None`` means equal to the air supply
      (chapter 2: "The oil supply pressure is the same as the air supply pressure").
    """

    supply_psi: float
    period_ms: float
    duty: float
    lag_ms: float
    oil_psi: float | None = None

    def __post_init__(self):
        for name in ("supply_psi", "period_ms", "duty", "lag_ms"):
            _check_number(name, getattr(self, name))
        if self.oil_psi is not None:
            _check_number("oil_psi", self.oil_psi)
            if self.oil_psi < 0:
                raise ValueError(f"oil_psi must be >= 0 psi gauge, got {self.oil_psi}")
        if self.supply_psi <= 0:
            raise ValueError(f"supply_psi must be > 0 psi gauge, got {self.supply_psi}")
        if self.supply_psi > 300:
            raise ValueError(f"supply_psi must be <= 300 psi, got {self.supply_psi}")
        if self.period_ms <= 0:
            raise ValueError(f"period_ms must be > 0 ms, got {self.period_ms}")
        if not (0.0 < self.duty < 1.0):
            raise ValueError(f"duty must be in (0, 1) (a fraction, not percent), got {self.duty}")
        if self.lag_ms < 0:
            raise ValueError(f"lag_ms must be >= 0 ms, got {self.lag_ms}")
        on_ms = self.duty * self.period_ms
        if self.lag_ms >= on_ms:
            raise ValueError(
                f"lag_ms ({self.lag_ms} ms) must be shorter than the on-time duty*period "
                f"({on_ms:g} ms)"
            )
        if self.lag_ms + on_ms > self.period_ms:
            raise ValueError(
                f"lag_ms + on-time ({self.lag_ms + on_ms:g} ms) must not exceed period_ms "
                f"({self.period_ms} ms): solenoid 2 must switch off within the period"
            )

    @property
    def oil_psi_effective(self) -> float:
        return self.supply_psi if self.oil_psi is None else self.oil_psi

    @property
    def on_ms(self) -> float:
        return self.duty * self.period_ms

    def drive(self) -> Drive:
        """This point in SI units, as a :class:`Drive` pytree."""
        return Drive(
            supply=_f64(P_ATM + self.supply_psi * PSI),
            oil=_f64(P_ATM + self.oil_psi_effective * PSI),
            period=_f64(self.period_ms * MS),
            on_time=_f64(self.on_ms * MS),
            lag=_f64(self.lag_ms * MS),
        )

    def as_dict(self) -> dict:
        return dict(
            supply_psi=self.supply_psi,
            period_ms=self.period_ms,
            duty=self.duty,
            lag_ms=self.lag_ms,
            oil_psi=self.oil_psi_effective,
        )


def _f64(x):
    return jnp.asarray(float(x), dtype=jnp.float64)


def _check_number(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be finite, got {value!r}")


class Drive(eqx.Module):
    """An operating point in SI units (absolute pressures), as a pytree of arrays.

    ``supply`` and ``oil`` are absolute pressures, Pa; ``period``, ``on_time`` and ``lag``
    are seconds. Solenoid 1 is on over [0, on_time), solenoid 2 over [lag, lag + on_time)
    in every period.
    """

    supply: jnp.ndarray
    oil: jnp.ndarray
    period: jnp.ndarray
    on_time: jnp.ndarray
    lag: jnp.ndarray


def stack_drives(ops) -> Drive:
    """Stack many operating points into one :class:`Drive` with a leading points axis."""
    ds = [op.drive() if isinstance(op, OperatingPoint) else op for op in ops]
    return Drive(*(jnp.stack([getattr(d, f) for d in ds]) for f in Drive.__dataclass_fields__))
