"""The level-two model (thesis Sec. 3.2.2, Eqs. 3.1-3.6): closed-form stage solutions.

Coordinates: ``y`` is the lift from the seat (m), as in the level-one model (Eq. 2.23);
the spring force is ``K_p (y + delta_p)``. (Eq. 3.9 starts from ``y(0) = -delta_p``,
measuring from the unloaded spring: we do not; see ``docs/CONTROL.md``.)

Times are relative to the solenoid-1 command (``t = 0``). Solenoid 2 is commanded at
``lag`` (the thesis's delta_1 hat) and solenoid 1 released at ``on_time``.

Stages:

- I, opening, Eq. (3.1): air force ``f_air = A_p (P_supply - P_atm)`` during the pulse
  ``[dt1, lag + dt2)`` (pulse width ``delta_1 = lag + dt2 - dt1``, Sec. 3.3.1), the oil on the
  cap ``f_oil = A_cap (P_oil - P_atm)`` throughout, damping ``C_f1``; after the pulse the
  valve coasts to its first peak (the latch engages there).
- II, dwell, Eqs. (3.2)-(3.4): the oil lock ``P_lock = P_i ((y_i + h_0)/(y + h_0))^c``,
  damping ``C_dwell``, from the peak to the release of solenoid 1 (``on_time + dt_off``).
  The closed form linearises the lock about its exact equilibrium; the diffrax path
  (``_integrate.py``) keeps it nonlinear.
- III-1, free return, Eq. (3.5), damping ``C_f2``, from the return point to the damper
  onset ``y = p_1``;
- III-2, hydraulic damping, Eq. (3.6) with (2.30)-(2.32): the extra restriction of the
  closing passage (no closed form: a fixed-step RK4 here, adaptive diffrax in
  ``_integrate.py``) down to the seat.

The three cases of Sec. 3.3.1 follow from the timing: case 1 (with holding) when the
release comes after the peak, case 2 (without holding) when it comes before it, case 3
(solenoid 1 only) when solenoid 2 never ends the pulse (``lag + dt2 >= on_time + dt_off``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._stage import stage_state, time_to_peak

#: Default release delay of solenoid 1 (S1 off command to the start of the return), s.
#: Source: the level-one solenoid's ~0.5 ms release (``sol_r_off`` in ``PARAM_INFO``);
#: identified from level-one traces by :func:`epvajax.level_two.reduce_level_one`.
DEFAULT_DT_OFF = 0.5e-3

# Fixed-step integration of stage III-2 (no closed form): step and number of steps.
DAMPER_STEP = 10e-6
DAMPER_STEPS = 1500
# Search grid for the damper-onset time in stage III-1.
_ONSET_GRID = 256
_ONSET_SPAN = 30e-3
_BISECT = 48
# Newton iterations for the lock equilibrium.
_LOCK_NEWTON = 30


class LevelTwoParams(eqx.Module):
    """Parameters of the level-two model, SI units (scalars or batched arrays).

    Build with :func:`level_two_params` from the level-one :class:`epvajax.Params` and a
    :class:`epvajax.Drive`, so that the quantities that are the same physical thing in the
    two models (mass, spring, areas, oil, damper geometry) are taken from one place.
    """

    mass: jnp.ndarray  # kg, M
    k_p: jnp.ndarray  # N/m, K_p
    delta_p: jnp.ndarray  # m, spring preload compression
    c_f1: jnp.ndarray  # N s/m, opening-stage damping
    c_f2: jnp.ndarray  # N s/m, closing-stage damping
    c_dwell: jnp.ndarray  # N s/m, dwell damping
    dt1: jnp.ndarray  # s, solenoid-1 delay (command to pulse start)
    dt2: jnp.ndarray  # s, solenoid-2 delay (command to pulse end)
    dt_off: jnp.ndarray  # s, solenoid-1 release delay (off command to return)
    f_air: jnp.ndarray  # N, A_p (P_supply - P_atm)
    f_oil: jnp.ndarray  # N, A_cap (P_oil - P_atm)
    a_cap: jnp.ndarray  # m^2
    p_oil: jnp.ndarray  # Pa abs, oil supply (P_i of Eq. 3.4)
    p_atm: jnp.ndarray  # Pa abs
    oil_c: jnp.ndarray  # -, exponent c of Eq. (3.3)
    oil_h0: jnp.ndarray  # m, oil column at y = 0 (V = A_cap (y + h0))
    rho_oil: jnp.ndarray  # kg/m^3
    cd_oil_out: jnp.ndarray  # -
    r_pass: jnp.ndarray  # m
    damper_p1: jnp.ndarray  # m, damper onset lift p_1
    a_leak: jnp.ndarray  # m^2, A_oil - A_cap

    @property
    def f_pulse(self):
        """Constant force of the pulse stage, N: f_air + f_oil - K_p delta_p (Eq. 3.1)."""
        return self.f_air + self.f_oil - self.k_p * self.delta_p

    @property
    def f_free(self):
        """Constant force outside the pulse, N: f_oil - K_p delta_p (Eqs. 3.1, 3.5)."""
        return self.f_oil - self.k_p * self.delta_p


def level_two_params(
    params, drive, *, dt_off=DEFAULT_DT_OFF, air_fraction=1.0, **overrides
) -> LevelTwoParams:
    """Level-two parameters from the level-one ``params`` and a ``drive``.

    ``c_f1``, ``c_f2``, ``c_dwell``, ``dt1``, ``dt2`` come from ``params``; the air force
    uses ``drive.supply`` and the oil force ``drive.oil`` (absolute pressures). Keyword
    ``overrides`` replace any field (SI).

    ``air_fraction`` (-, default 1) scales the pulse's air force: Eq. (3.1) takes the
    chamber at the supply pressure for the whole pulse (``P_p = P_supply``); a real chamber
    fills through a restriction and its air expands, so the effective pulse force is a
    fraction of that. It is identified from level-one traces by
    :func:`reduce_level_one` or set with :func:`air_fraction_for_lift`.
    """
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    values = dict(
        mass=params.mass,
        k_p=params.k_p,
        delta_p=params.delta_p,
        c_f1=params.c_f1,
        c_f2=params.c_f2,
        c_dwell=params.c_dwell,
        dt1=params.dt1,
        dt2=params.dt2,
        dt_off=f64(dt_off),
        f_air=air_fraction * params.a_p * (drive.supply - params.p_atm),
        f_oil=params.a_cap * (drive.oil - params.p_atm),
        a_cap=params.a_cap,
        p_oil=drive.oil,
        p_atm=params.p_atm,
        oil_c=params.oil_c,
        oil_h0=params.oil_h0,
        rho_oil=params.rho_oil,
        cd_oil_out=params.cd_oil_out,
        r_pass=params.r_pass,
        damper_p1=params.damper_p1,
        a_leak=params.a_leak,
    )
    for k, v in overrides.items():
        if k not in values:
            raise ValueError(f"level_two_params: unknown field {k!r}")
        values[k] = f64(v)
    return LevelTwoParams(**{k: f64(v) for k, v in values.items()})


# --------------------------------------------------------------------------- forces
def damper_area(p2: LevelTwoParams, y):
    """Oil exit area A(y) of Eqs. (2.31)-(2.32), m^2, continuous at y = p_1.

    ``A = 2 pi r_pass^2 (min(y, p_1)/p_1)^2 + (A_oil - A_cap)``: the printed law
    ``2 pi (y/2)^2`` is this when ``p_1 = 2 r_pass``; scaling by ``p_1`` keeps it continuous
    for any preset (see docs/CONTROL.md).
    """
    s = jnp.clip(y, 0.0, p2.damper_p1) / p2.damper_p1
    return 2.0 * jnp.pi * p2.r_pass**2 * s * s + p2.a_leak


def damper_excess_force(p2: LevelTwoParams, y, v):
    """Extra damper force of stage III-2 over III-1, N (positive = opening direction).

    From (2.30): ``A_cap (P_oil - P_supply) = rho A_cap^3 v^2 / (C_d A)^2`` against the
    motion. The part with the full passage area (y >= p_1) is lumped into ``C_f2`` (Eq. 3.5
    is a free return), so III-2 adds only the excess ``1/A(y)^2 - 1/A(p_1)^2``: zero at the
    onset, so the force is continuous there.
    """
    a = damper_area(p2, y)
    a_full = damper_area(p2, p2.damper_p1)
    g = p2.rho_oil * p2.a_cap**3 / p2.cd_oil_out**2 * (1.0 / (a * a) - 1.0 / (a_full * a_full))
    return -g * v * jnp.abs(v)


def lock_force(p2: LevelTwoParams, y, y_i):
    """Oil-lock force on the cap in the dwell, N: A_cap (P_lock - P_atm), Eqs. (3.2)-(3.4).

    ``P_lock = P_i ((y_i + h_0)/(y + h_0))^c`` with ``P_i`` the oil supply pressure (the oil
    is at rest at the peak, so Eq. 2.26 gives ``P_oil = P_supply,oil`` there).
    """
    ratio = (y_i + p2.oil_h0) / (y + p2.oil_h0)
    return p2.a_cap * (p2.p_oil * jnp.exp(p2.oil_c * jnp.log(ratio)) - p2.p_atm)


def lock_equilibrium(p2: LevelTwoParams, y_i):
    """Exact equilibrium lift of the dwell and the lock stiffness there (Newton).

    Solves ``K_p (y + delta_p) = A_cap (P_lock(y) - P_atm)``; returns ``(y_L, k_L)`` with
    ``k_L = K_p + c A_cap P_lock(y_L) / (y_L + h_0)`` the linearised total stiffness.
    """

    def g(y):
        return p2.k_p * (y + p2.delta_p) - lock_force(p2, y, y_i)

    def dg(y):
        p_lock = lock_force(p2, y, y_i) / p2.a_cap + p2.p_atm
        return p2.k_p + p2.oil_c * p2.a_cap * p_lock / (y + p2.oil_h0)

    def body(_, y):
        return y - g(y) / dg(y)

    # g is increasing and concave (the lock force is convex in y), so from y_i (g > 0 when
    # the spring outweighs the oil there) the first step lands left of the root and the
    # iterates then rise monotonically to it.
    y_l = jax.lax.fori_loop(0, _LOCK_NEWTON, body, y_i)
    return y_l, dg(y_l)


# --------------------------------------------------------------------------- one cycle
class LevelTwoCycle(eqx.Module):
    """Event times and states of one level-two cycle (closed form; III-2 by fixed-step RK4).

    Times in s from the solenoid-1 command, lifts in m, velocities in m/s.
    """

    t_start: jnp.ndarray  # pulse start (valve leaves the seat), point 1
    t_pulse_end: jnp.ndarray  # pulse end
    y_pulse_end: jnp.ndarray
    v_pulse_end: jnp.ndarray
    t_peak: jnp.ndarray  # first peak, point 2
    y_max: jnp.ndarray
    t_release: jnp.ndarray  # solenoid-1 release (on_time + dt_off)
    t_return: jnp.ndarray  # return point 3
    y_return: jnp.ndarray
    v_return: jnp.ndarray
    y_lock: jnp.ndarray  # dwell equilibrium
    k_lock: jnp.ndarray  # linearised dwell stiffness
    t_damper: jnp.ndarray  # damper onset, point 5 (y = p_1)
    v_damper: jnp.ndarray
    t_seat: jnp.ndarray  # valve seated
    v_seat: jnp.ndarray  # seating velocity (<= 0)
    case: jnp.ndarray  # 1 with holding, 2 without holding, 3 solenoid 1 only
    damper_y: jnp.ndarray  # III-2 trajectory on its fixed grid (lift)
    damper_v: jnp.ndarray  # III-2 trajectory (velocity)

    @property
    def pulse_width(self):
        """delta_1, s."""
        return self.t_pulse_end - self.t_start

    @property
    def return_time(self):
        """Return point to seat, s (the 'closing duration' of Sec. 3.3.3)."""
        return self.t_seat - self.t_return


def _closing_accel(p2, y, v):
    return (p2.f_free - p2.c_f2 * v - p2.k_p * y + damper_excess_force(p2, y, v)) / p2.mass


def _rk4_damper(p2, y0, v0):
    """Stage III-2 from the damper onset, fixed RK4 step; frozen at the seat (y = 0)."""
    h = DAMPER_STEP

    def f(s):
        return jnp.stack([s[1], _closing_accel(p2, s[0], s[1])])

    def step(s, _):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        new = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        seated = s[0] <= 0.0
        new = jnp.where(seated, s, new)
        return new, new

    s0 = jnp.stack([y0, v0])
    _, traj = jax.lax.scan(step, s0, None, length=DAMPER_STEPS)
    traj = jnp.concatenate([s0[None, :], traj], axis=0)
    return traj[:, 0], traj[:, 1]


def _first_crossing(ys, level):
    """Index i of the first sample with ys[i] <= level (len(ys) if none), branch-free."""
    below = ys <= level
    idx = jnp.argmax(below)
    return jnp.where(jnp.any(below), idx, ys.shape[0])


def closing_stage(p2: LevelTwoParams, y_r, v_r):
    """Stage III from the return point ``(y_r, v_r)``: III-1 in closed form, III-2 by RK4.

    **Returns:** ``(t5, v5, damper_y, damper_v, t_seat, v_seat)``: time from the return
    point to the damper onset ``y = p_1`` and the velocity there, the III-2 trajectory on its
    fixed grid, the time from the onset to the seat and the seating velocity.
    """
    m, k = p2.mass, p2.k_p
    # Stage III-1: free return to the damper onset y = p_1 (grid search, then bisection).
    p1 = p2.damper_p1
    grid = jnp.linspace(0.0, _ONSET_SPAN, _ONSET_GRID)
    ys, _ = stage_state(m, p2.c_f2, k, p2.f_free, y_r, v_r, grid)
    i = jnp.clip(_first_crossing(ys, p1), 1, _ONSET_GRID - 1)
    lo, hi = grid[i - 1], grid[i]

    def bisect(_, bounds):
        a, b = bounds
        mid = 0.5 * (a + b)
        ym, _ = stage_state(m, p2.c_f2, k, p2.f_free, y_r, v_r, mid)
        above = ym > p1
        return jnp.where(above, mid, a), jnp.where(above, b, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECT, bisect, (lo, hi))
    t5_rel = jnp.where(y_r > p1, 0.5 * (lo + hi), 0.0)
    y5, v5 = stage_state(m, p2.c_f2, k, p2.f_free, y_r, v_r, t5_rel)
    y5 = jnp.where(y_r > p1, y5, y_r)
    v5 = jnp.where(y_r > p1, v5, v_r)
    # Stage III-2: damper, fixed-step RK4 to the seat.
    dy, dv = _rk4_damper(p2, y5, v5)
    j = _first_crossing(dy, 0.0)
    j = jnp.clip(j, 1, DAMPER_STEPS)
    ya, yb = dy[j - 1], dy[j]
    frac = jnp.clip(ya / jnp.where(ya - yb > 0, ya - yb, 1.0), 0.0, 1.0)
    t_seat_rel = (j - 1 + frac) * DAMPER_STEP
    v_seat = dv[j - 1] + frac * (dv[j] - dv[j - 1])
    return t5_rel, v5, dy, dv, t_seat_rel, v_seat


def peak_after_pulse(p2: LevelTwoParams, width):
    """Peak lift (m) and its time from the pulse start (s) for a pulse of ``width`` (s).

    Stage I in closed form: the pulse from rest, then the coast to the first peak.
    """
    m, k = p2.mass, p2.k_p
    y_pe, v_pe = stage_state(m, p2.c_f1, k, p2.f_pulse, 0.0, 0.0, width)
    t_pk = time_to_peak(m, p2.c_f1, k, p2.f_free, y_pe, v_pe)
    y_max, _ = stage_state(m, p2.c_f1, k, p2.f_free, y_pe, v_pe, t_pk)
    return jnp.maximum(y_max, 0.0), width + t_pk


def level_two_cycle(p2: LevelTwoParams, lag, on_time) -> LevelTwoCycle:
    """Solve one cycle of the level-two model in closed form (stage III-2 by RK4).

    **Arguments:**

    - `p2`: :class:`LevelTwoParams` (scalars).
    - `lag`: solenoid-2 command time after solenoid 1, s (delta_1 hat, Sec. 3.3.1).
    - `on_time`: solenoid-1 release command time, s.

    **Returns:** a :class:`LevelTwoCycle`. jit-, vmap- and grad-compatible.
    """
    lag = jnp.asarray(lag, dtype=jnp.float64)
    on_time = jnp.asarray(on_time, dtype=jnp.float64)
    m, k = p2.mass, p2.k_p
    t_start = p2.dt1
    t_release = on_time + p2.dt_off
    t_pe = jnp.maximum(jnp.minimum(lag + p2.dt2, t_release), t_start)
    width = t_pe - t_start
    # Stage I: pulse from rest (y = 0, v = 0), Eq. (3.1).
    y_pe, v_pe = stage_state(m, p2.c_f1, k, p2.f_pulse, 0.0, 0.0, width)
    # Stage I: coasting to the first peak, closed form.
    t_pk_rel = time_to_peak(m, p2.c_f1, k, p2.f_free, y_pe, v_pe)
    y_max, _ = stage_state(m, p2.c_f1, k, p2.f_free, y_pe, v_pe, t_pk_rel)
    lifted = y_max > 0.0
    y_max = jnp.where(lifted, y_max, 0.0)
    t_peak = t_pe + t_pk_rel
    # Stage II: dwell, linearised about the exact lock equilibrium.
    y_l, k_l = lock_equilibrium(p2, y_max)
    hold = t_release > t_peak
    t_dw = jnp.maximum(t_release - t_peak, 0.0)
    y_d, v_d = stage_state(m, p2.c_dwell, k_l, k_l * y_l, y_max, 0.0, t_dw)
    t_ret = jnp.maximum(t_peak, t_release)
    y_r = jnp.where(hold, y_d, y_max)
    v_r = jnp.where(hold, v_d, 0.0)
    t5_rel, v5, dy, dv, t_seat_rel, v_seat = closing_stage(p2, y_r, v_r)
    t_damper = t_ret + t5_rel
    t_seat = t_damper + t_seat_rel
    case = jnp.where(lag + p2.dt2 >= t_release, 3, jnp.where(hold, 1, 2))
    return LevelTwoCycle(
        t_start=t_start,
        t_pulse_end=t_pe,
        y_pulse_end=y_pe,
        v_pulse_end=v_pe,
        t_peak=t_peak,
        y_max=y_max,
        t_release=t_release,
        t_return=t_ret,
        y_return=y_r,
        v_return=v_r,
        y_lock=y_l,
        k_lock=k_l,
        t_damper=t_damper,
        v_damper=v5,
        t_seat=t_seat,
        v_seat=v_seat,
        case=case,
        damper_y=dy,
        damper_v=dv,
    )


def _hermite(ys, vs, h, t):
    """Cubic Hermite interpolation of a fixed-step trajectory at times t >= 0."""
    n = ys.shape[0]
    s = jnp.clip(t / h, 0.0, n - 1.0 - 1e-9)
    i = jnp.floor(s).astype(jnp.int32)
    u = s - i
    y0, y1 = ys[i], ys[i + 1]
    m0, m1 = vs[i] * h, vs[i + 1] * h
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    y = h00 * y0 + h10 * m0 + h01 * y1 + h11 * m1
    dh00 = (6 * u**2 - 6 * u) / h
    dh10 = (3 * u**2 - 4 * u + 1) / h
    dh01 = (-6 * u**2 + 6 * u) / h
    dh11 = (3 * u**2 - 2 * u) / h
    v = dh00 * y0 + dh10 * m0 + dh01 * y1 + dh11 * m1
    return y, v


def cycle_trace(p2: LevelTwoParams, cyc: LevelTwoCycle, t):
    """Lift and velocity of a solved cycle at times ``t`` (s from the S1 command).

    Each stage's closed form is evaluated at every time and the right one selected with
    ``where``; the valve is seated (0, 0) before the start and after seating.
    """
    t = jnp.asarray(t, dtype=jnp.float64)
    m, k = p2.mass, p2.k_p
    lifted = cyc.y_max > 0.0
    y1, v1 = stage_state(m, p2.c_f1, k, p2.f_pulse, 0.0, 0.0, jnp.maximum(t - cyc.t_start, 0.0))
    yc, vc = stage_state(
        m, p2.c_f1, k, p2.f_free, cyc.y_pulse_end, cyc.v_pulse_end,
        jnp.maximum(t - cyc.t_pulse_end, 0.0),
    )
    yd, vd = stage_state(
        m, p2.c_dwell, cyc.k_lock, cyc.k_lock * cyc.y_lock, cyc.y_max, 0.0,
        jnp.maximum(t - cyc.t_peak, 0.0),
    )
    yr, vr = stage_state(
        m, p2.c_f2, k, p2.f_free, cyc.y_return, cyc.v_return,
        jnp.maximum(t - cyc.t_return, 0.0),
    )
    yh, vh = _hermite(cyc.damper_y, cyc.damper_v, DAMPER_STEP, jnp.maximum(t - cyc.t_damper, 0.0))
    y = jnp.where(t < cyc.t_pulse_end, y1, yc)
    v = jnp.where(t < cyc.t_pulse_end, v1, vc)
    y = jnp.where(t >= cyc.t_peak, yd, y)
    v = jnp.where(t >= cyc.t_peak, vd, v)
    y = jnp.where(t >= cyc.t_return, yr, y)
    v = jnp.where(t >= cyc.t_return, vr, v)
    y = jnp.where(t >= cyc.t_damper, yh, y)
    v = jnp.where(t >= cyc.t_damper, vh, v)
    off = (t < cyc.t_start) | (t >= cyc.t_seat) | ~lifted
    y = jnp.where(off, 0.0, jnp.maximum(y, 0.0))
    v = jnp.where(off, 0.0, v)
    return y, v


def simulate_level_two(p2: LevelTwoParams, lag, on_time, t):
    """Solve a cycle and sample it: ``(LevelTwoCycle, lift, velocity)`` at times ``t``."""
    cyc = level_two_cycle(p2, lag, on_time)
    y, v = cycle_trace(p2, cyc, t)
    return cyc, y, v


@eqx.filter_jit
def air_fraction_for_lift(params, drive, lift, *, lag=None, on_time=None, dt_off=DEFAULT_DT_OFF):
    """The ``air_fraction`` at which the level-two peak lift at ``drive`` equals ``lift`` (m).

    Bisection on (0, 4] (the peak lift rises monotonically with the pulse force). Used to
    calibrate a level-two plant to a stated operating point, e.g. Table 5.1's 9 mm target
    at 80 psi and a 5 ms lag.
    """
    lag = drive.lag if lag is None else lag
    on_time = drive.on_time if on_time is None else on_time

    def peak(fr):
        return level_two_cycle(
            level_two_params(params, drive, dt_off=dt_off, air_fraction=fr), lag, on_time
        ).y_max

    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        low = peak(mid) < lift
        return jnp.where(low, mid, lo), jnp.where(low, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, body, (jnp.float64(0.0), jnp.float64(4.0)))
    return 0.5 * (lo + hi)
