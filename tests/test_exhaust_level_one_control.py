"""The exhaust closed loop on the level-one plant: the creeping PDC, the box-bounded
Levenberg-Marquardt of the identification, and the loop tracking a step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epvajax import default_params
from epvajax.exhaust import SegmentModel, control_exhaust, default_settings
from epvajax.exhaust._config import (
    LEVEL_ONE_WINDOW,
    assemble_config,
    operating_drive,
    peak_window,
)
from epvajax.exhaust._identify import least_squares_box
from epvajax.exhaust._piecewise import pdc_creep, pdc_sampled, transitions
from epvajax.level_two import level_two_params

# Level-one loop tolerance on every cycle of the 11 -> 6 mm step (an equivalent-rectangle
# model of the pulse is off by ~5 mm at 11 mm)
TOL_MM = 1.0


def _overdamped():
    # one segment (breaks beyond reach), c/K = 30 ms: an overdamped valve creeping up to
    # its equilibrium x_eq = (f_oil - K_p delta_p - q) / (K_p + p) = 5 mm
    return SegmentModel(
        mass=jnp.asarray(0.1), c_f=jnp.asarray(300.0), k_p=jnp.asarray(10000.0),
        delta_p=jnp.asarray(0.0), f_air=jnp.asarray(300.0), f_oil=jnp.asarray(50.0),
        p=jnp.zeros(3), q=jnp.zeros(3), breaks=jnp.array([1.0, 2.0]),
    )  # fmt: skip


def test_creeping_pdc_is_the_lift_at_the_horizon_not_inf():
    m = _overdamped()
    tr = transitions(m, 40e-6)
    x0, v0 = jnp.array([1e-3, 4.9e-3]), jnp.array([0.01, 0.001])
    assert np.all(np.isinf(np.asarray(pdc_sampled(tr, m, x0, v0, 1000))))  # never stops
    xp = np.asarray(pdc_creep(tr, m, x0, v0, 1000))
    # 40 ms of creep: below the 5 mm equilibrium, approached as exp(-t K / c)
    assert np.all(xp < 5e-3) and np.all(xp > x0)
    assert abs(xp[1] - 5e-3) < 0.05e-3 and 3.5e-3 < xp[0] < 4.5e-3
    # a valve that stops inside the horizon: the sampled PDC's peak unchanged
    fast = SegmentModel(**{**{f: getattr(m, f) for f in m.__dataclass_fields__},
                           "c_f": jnp.asarray(20.0)})  # fmt: skip
    trf = transitions(fast, 40e-6)
    assert np.allclose(np.asarray(pdc_creep(trf, fast, x0, v0 + 1.0, 1000)),
                       np.asarray(pdc_sampled(trf, fast, x0, v0 + 1.0, 1000)))  # fmt: skip


def test_levenberg_marquardt_recovers_a_bounded_fit():
    t = np.linspace(0.0, 1.0, 30)
    y = 2.0 * np.exp(-1.5 * t) + 0.3

    def res(z):
        return z[0] * np.exp(-z[1] * t) + z[2] - y

    z0 = np.array([1.0, 0.5, 0.0])
    z, cost = least_squares_box(res, z0, np.array([0.0, 0.0, -1.0]), np.full(3, 5.0))
    assert cost < 1e-16 and np.allclose(z, [2.0, 1.5, 0.3], atol=1e-6)
    # a bound that excludes the optimum is respected
    zb, _ = least_squares_box(res, z0, np.zeros(3), np.array([5.0, 5.0, 0.1]))
    assert zb[2] <= 0.1 + 1e-12


@pytest.mark.slow
def test_level_one_closed_loop_tracks_a_step():
    """Blowdown back pressure, 0.1 mm sensor noise, 600 rpm, 120 psi: a step 11 -> 6 mm;
    the identified model predicts the peak within ~0.5 mm."""
    res, out = control_exhaust(reference_mm=[11.0, 6.0], cycles_per_step=3, plant="level_one",
                               seed=0)  # fmt: skip
    summ = res["summary"]
    assert summ["solver_failures"] == 0
    # every cycle fired by the prediction, later for the higher reference
    assert summ["fired_by_prediction"] == 6
    lag = np.asarray(out.lag)
    assert np.min(lag[:3]) > np.max(lag[3:])
    err = np.array([c["error_mm"] for c in res["cycles"]])
    assert np.max(np.abs(err)) < TOL_MM, err
    assert res["kalman"]["max_abs_error_mm"] < 0.4


def _unstable_middle(k_off=None):
    # breaks at 2 and 8 mm; the middle segment's F_b slope -30 kN/m beats the 10 kN/m
    # spring (K_p + p_2 = -20 kN/m), as in the identified level-one model (-13 kN/m):
    # an unstable equilibrium at (q_2 - f_oil) / 20 kN/m = 6 mm; continuous F_b (q_1 at
    # 2 mm, q_3 at 8 mm), stable again above 8 mm (equilibrium 9 mm)
    return SegmentModel(
        mass=jnp.asarray(0.1), c_f=jnp.asarray(150.0), k_p=jnp.asarray(10000.0),
        delta_p=jnp.asarray(0.0), f_air=jnp.asarray(400.0), f_oil=jnp.asarray(60.0),
        p=jnp.array([0.0, -30000.0, 30000.0]), q=jnp.array([120.0, 180.0, -300.0]),
        breaks=jnp.array([2e-3, 8e-3]), k_off=None if k_off is None else jnp.asarray(k_off),
    )  # fmt: skip


def test_post_pulse_stiffness_defaults_to_k_p_and_acts_only_after_the_pulse():
    from epvajax.exhaust._piecewise import pdc

    base = _unstable_middle()
    same = _unstable_middle(k_off=10000.0)
    tr_b, tr_s = transitions(base, 40e-6), transitions(same, 40e-6)
    for a, b in zip(jax.tree_util.tree_leaves(tr_b), jax.tree_util.tree_leaves(tr_s)):
        assert np.array_equal(np.asarray(a), np.asarray(b))  # k_off = k_p: bit for bit
    stiff = _unstable_middle(k_off=40000.0)
    tr_k = transitions(stiff, 40e-6)
    # the ICP's pulse-on transitions are untouched
    assert np.array_equal(np.asarray(tr_k.phi_on), np.asarray(tr_b.phi_on))
    assert np.array_equal(np.asarray(tr_k.gam_on), np.asarray(tr_b.gam_on))
    assert not np.allclose(np.asarray(tr_k.phi_off), np.asarray(tr_b.phi_off))
    x0, v0 = jnp.array([3e-3, 5e-3]), jnp.array([0.4, 0.8])
    # the closed-form PDC and the sampled one agree with k_off (both use it)
    xe, _ = pdc(stiff, x0, v0)
    xs = pdc_sampled(tr_k, stiff, x0, v0, 2000)
    assert np.allclose(np.asarray(xs), np.asarray(xe), atol=5e-6)


def test_stable_post_pulse_segments_remove_the_jump_at_the_break():
    """With K_p + p_2 < 0 the predicted peak jumps where the path crosses the 8 mm break
    (an unstable equilibrium: below it the valve turns back, above it runs to the break);
    with a post-pulse stiffness making every segment stable the peak moves continuously
    with the pulse-end velocity."""
    v0 = jnp.linspace(0.05, 1.2, 231)  # m/s at the pulse end, 5.5 mm
    x0 = jnp.full_like(v0, 5.5e-3)

    def max_step(m):
        xp = np.asarray(pdc_creep(transitions(m, 40e-6), m, x0, v0, 1000))
        assert np.all(np.diff(xp) >= -1e-9)  # higher for a faster pulse end
        return np.max(np.diff(xp)) / 1e-3, (xp[-1] - xp[0]) / 1e-3

    step_u, span_u = max_step(_unstable_middle())
    step_s, span_s = max_step(_unstable_middle(k_off=35000.0))  # K_off + p_2 = 5 kN/m
    # 230 steps; measured: 26x the mean step without k_off (5.94 -> 8.76 mm across the
    # 6 mm equilibrium), 1.5x with it (the deceleration grows with the velocity)
    assert step_u > 10.0 * span_u / 230
    assert step_s < 2.0 * span_s / 230


@pytest.mark.parametrize("rpm", [600.0, 6000.0])
def test_level_one_window_reaches_the_late_peak_within_the_period(rpm):
    """On the level-one plant the controlled window (whose largest estimate is the PI's
    measured peak) is widened to LEVEL_ONE_WINDOW, the valve's late peak, but never to
    within 2 ms of the period's end; the firing rule's window is the floor."""
    params, s = default_params("exhaust"), default_settings()
    drive = operating_drive(rpm, 120.0, None, s)
    p2 = level_two_params(params, drive, dt_off=s.dt_off)
    cfg = assemble_config(params, s, drive, p2, rpm=rpm, kind="chamber", plant="level_one",
                          predictor="sampled", source="kalman", use_icp=True, closed=True,
                          full_cycle=True, scale_pressure=True)
    dt = float(cfg.settings.dt)
    firing = float(cfg.settings.window)
    assert firing < LEVEL_ONE_WINDOW  # the firing rule alone stops before the late peak
    wide = peak_window(cfg)
    want = max(firing, min(LEVEL_ONE_WINDOW, cfg.n_cycle * dt - 2e-3))
    assert float(wide.settings.window) == pytest.approx(want, rel=1e-12)
    assert wide.n_window == round(want / dt)
    assert wide.n_window * dt <= cfg.n_cycle * dt - 2e-3 + 1e-12
    assert peak_window(wide) is wide  # already wide: unchanged
