"""PDC and ICP (Secs. 4.3.1-4.3.2) against numerical integration, in every case."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from epvajax.exhaust import peak_displacement, predict_state

N_RANDOM = 70


def _random_cases(seed, n=N_RANDOM):
    """(M, C, K, F, x0, v0) covering: under, critical (exact and +-1e-9, 1e-6), over, K = 0
    exactly, K = +-1e-7 N/m, K < 0."""
    rng = np.random.default_rng(seed)
    rows = []
    kinds = ["under", "critical", "near_crit", "over", "k0", "k_tiny", "k_neg"]
    for i in range(n):
        kind = kinds[i % len(kinds)]
        m = rng.uniform(0.05, 0.3)
        if kind in ("under", "critical", "near_crit", "over"):
            k = rng.uniform(2e3, 5e4)
            cc = 2.0 * np.sqrt(m * k)
            zeta = {
                "under": rng.uniform(0.05, 0.95),
                "critical": 1.0,
                "near_crit": 1.0 + rng.choice([-1e-9, 1e-9, -1e-6, 1e-6, -1e-3, 1e-3]),
                "over": rng.uniform(1.05, 4.0),
            }[kind]
            c = zeta * cc
        else:
            k = {"k0": 0.0, "k_tiny": rng.choice([-1e-7, 1e-7]), "k_neg": rng.uniform(-3e4, -10)}[kind]
            c = rng.uniform(5.0, 200.0)
        f = rng.uniform(-700.0, 700.0)
        rows.append((m, c, k, f, rng.uniform(0.0, 0.012), rng.uniform(0.05, 4.0), kind))
    return rows


def _integrate(m, c, k, f, x0, v0, t, **kw):
    def rhs(_, y):
        return [y[1], (-f - c * y[1] - k * y[0]) / m]

    return solve_ivp(rhs, (0.0, t), [x0, v0], method="DOP853", rtol=1e-12, atol=1e-15, **kw)


def test_predict_state_matches_integration_in_every_case():
    rows = _random_cases(0)
    rng = np.random.default_rng(1)
    ts = rng.uniform(0.0, 0.02, len(rows))
    cols = [np.array([r[i] for r in rows]) for i in range(6)]
    x, v = predict_state(*cols, ts)  # one elementwise call over all cases
    assert x.shape == (len(rows),)
    for i, r in enumerate(rows):
        sol = _integrate(*r[:6], ts[i])
        xr, vr = sol.y[0, -1], sol.y[1, -1]
        assert abs(float(x[i]) - xr) <= 1e-9 * (1e-3 + abs(xr)), (r, ts[i])
        assert abs(float(v[i]) - vr) <= 1e-9 * (1e-2 + abs(vr)), (r, ts[i])


def test_peak_displacement_matches_integration_in_every_case():
    rows = _random_cases(2)
    checked = set()
    cols = [np.array([r[i] for r in rows]) for i in range(6)]
    xp, tp = peak_displacement(*cols)
    for i, r in enumerate(rows):
        m, c, k, f, x0, v0, kind = r
        t_i = float(tp[i])
        if not np.isfinite(t_i):
            continue
        a = c / (2 * m)
        if a * t_i > 20 or t_i > 0.5:  # velocity below rounding long before the stop
            continue

        def ev(_, y):
            return y[1]

        ev.terminal = True
        ev.direction = -1
        sol = _integrate(m, c, k, f, x0, v0, 2.0 * t_i + 1e-3, events=ev)
        assert len(sol.t_events[0]) == 1, r
        te, xe = sol.t_events[0][0], sol.y_events[0][0][0]
        assert abs(t_i - te) <= 1e-8 * te + 1e-12, (r, t_i, te)
        assert abs(float(xp[i]) - xe) <= 1e-9 * (1e-3 + abs(xe)), (r, float(xp[i]), xe)
        checked.add(kind)
    assert checked == {"under", "critical", "near_crit", "over", "k0", "k_tiny", "k_neg"}


def test_peak_when_not_moving_and_when_never_stopping():
    x, t = peak_displacement(0.1, 80.0, 2e4, 300.0, 0.004, -0.5)
    assert float(t) == 0.0 and float(x) == pytest.approx(0.004)
    x, t = peak_displacement(0.1, 80.0, 2e4, 300.0, 0.004, 0.0)
    assert float(t) == 0.0 and float(x) == pytest.approx(0.004)
    # K < 0 with enough velocity: runs away
    x, t = peak_displacement(0.1, 20.0, -2e4, 10.0, 0.004, 5.0)
    assert np.isinf(float(t)) and np.isinf(float(x))
    # over-damped, still pushed up towards a distant equilibrium
    x, t = peak_displacement(0.1, 400.0, 1e3, -300.0, 0.0, 0.5)
    assert np.isinf(float(t)) and np.isinf(float(x))


@pytest.mark.parametrize("which", ["zeta", "k"])
def test_continuous_across_case_boundaries(which):
    m, x0, v0, f = 0.1, 0.003, 2.5, 250.0
    if which == "zeta":
        k = 2e4
        cc = 2 * np.sqrt(m * k)
        vals = [(m, cc * (1 + e), k) for e in (-1e-4, -1e-8, 0.0, 1e-8, 1e-4)]
    else:
        vals = [(m, 80.0, e) for e in (-1e-2, -1e-8, 0.0, 1e-8, 1e-2)]
    xs = np.array([[float(z) for z in peak_displacement(mm, c, k, f, x0, v0)] for mm, c, k in vals])
    ps = np.array(
        [[float(z) for z in predict_state(mm, c, k, -f, x0, v0, 4e-3)] for mm, c, k in vals]
    )
    for arr in (xs, ps):
        assert np.all(np.isfinite(arr))
        # neighbours differ only by the tiny parameter change (smooth, no jump at the boundary)
        assert np.max(np.abs(np.diff(arr[1:4], axis=0)) / np.abs(arr[2])) < 1e-7
        assert np.max(np.abs(arr[0] - arr[4]) / np.abs(arr[2])) < 1e-2


CASES = {
    "under": (0.1, 40.0, 2e4, 200.0, 0.003, 2.0),
    "critical": (0.1, 2 * np.sqrt(0.1 * 2e4), 2e4, 200.0, 0.003, 2.0),
    "over": (0.1, 150.0, 1e4, 200.0, 0.003, 2.0),
    "k_zero": (0.1, 80.0, 0.0, 200.0, 0.003, 2.0),
    "k_neg": (0.1, 80.0, -5e3, 300.0, 0.003, 2.0),
}


def _fx(a):
    return peak_displacement(*a)[0]


def _fs(a):
    x, v = predict_state(a[0], a[1], a[2], -a[3], a[4], a[5], 3e-3)
    return x + 1e-3 * v


@pytest.mark.slow  # 8-15 s of compilation: past the fast tier's margin
def test_gradients_match_central_differences():
    """Every case at once: one compile of vmap(grad) and of vmap(f)."""
    args = np.array(list(CASES.values()), dtype=np.float64)  # (cases, 6)
    for f in (_fx, _fs):
        g = np.asarray(jax.jit(jax.vmap(jax.grad(f)))(jnp.asarray(args)))
        fb = jax.jit(jax.vmap(f))
        for i in range(6):
            h = 1e-6 * np.maximum(np.abs(args[:, i]), 1e-3)
            e = np.zeros_like(args)
            e[:, i] = h
            fd = (np.asarray(fb(jnp.asarray(args + e))) - np.asarray(fb(jnp.asarray(args - e)))) / (2 * h)
            np.testing.assert_allclose(g[:, i], fd, rtol=2e-5, atol=1e-9, err_msg=f"{f.__name__} {i}")


def test_jit_and_vmap():
    rows = _random_cases(3, 21)
    cols = [jnp.asarray([r[i] for r in rows]) for i in range(6)]
    xj, tj = jax.jit(peak_displacement)(*cols)
    xv, tv = jax.vmap(peak_displacement)(*cols)
    np.testing.assert_allclose(np.asarray(xj), np.asarray(xv), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(tj), np.asarray(tv), rtol=1e-12)
