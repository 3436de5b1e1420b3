"""Kalman estimator (4.29)-(4.30): the JAX ARE against SciPy, and the discretised observer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from epvajax.exhaust._kalman import design_observer, observer_step, solve_filter_are, valve_matrices

SIGMA, DT, QX, QV = 1e-4, 40e-6, 1e-8, 40.0


@pytest.mark.parametrize("stiffness", [2.5e4, 1e3, 0.0, -8e3])
def test_are_matches_scipy_and_has_zero_residual(stiffness):
    a, _, c = valve_matrices(jnp.asarray(0.1), jnp.asarray(80.0), jnp.asarray(stiffness))
    w = jnp.diag(jnp.array([QX, QV]))
    v = jnp.array([[SIGMA**2 * DT]])
    p = np.asarray(solve_filter_are(a, c, w, v))
    a, c, w, v = (np.asarray(z) for z in (a, c, w, v))
    ps = solve_continuous_are(a.T, c.T, w, v)
    np.testing.assert_allclose(p, ps, rtol=1e-6)
    quad = p @ c.T @ np.linalg.inv(v) @ c @ p
    res = a @ p + p @ a.T + w - quad
    assert np.max(np.abs(res) / np.abs(quad)) < 1e-10
    assert np.all(np.linalg.eigvalsh(p) > 0)


def test_are_is_differentiable():
    def p11(cf):
        a, _, c = valve_matrices(jnp.asarray(0.1), cf, jnp.asarray(2e4))
        return solve_filter_are(a, c, jnp.diag(jnp.array([QX, QV])), jnp.array([[SIGMA**2 * DT]]))[0, 0]

    p11 = jax.jit(p11)
    g = float(jax.grad(p11)(jnp.asarray(80.0)))
    h = 1e-3
    fd = (float(p11(jnp.asarray(80.0 + h))) - float(p11(jnp.asarray(80.0 - h)))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-5)


def test_observer_tracks_a_noisy_linear_valve():
    m, cf, k = 0.1, 80.0, 2e4
    obs = design_observer(*(jnp.asarray(z) for z in (m, cf, k, SIGMA, DT, QX, QV)))
    assert np.all(np.abs(np.linalg.eigvals(np.asarray(obs.phi))) < 1.0)
    # exact discrete linear plant under a constant force, measured with noise
    a, b, _ = (np.asarray(z) for z in valve_matrices(m, cf, k))
    from scipy.linalg import expm

    big = np.zeros((3, 3))
    big[:2, :2], big[:2, 2] = a, b
    e = expm(big * DT)
    n = 400
    rng = np.random.default_rng(0)
    u = 300.0
    xs = np.zeros((n + 1, 2))
    for i in range(n):
        xs[i + 1] = e[:2, :2] @ xs[i] + e[:2, 2] * u
    ys = xs[:n, 0] + SIGMA * rng.standard_normal(n)

    def body(xh, y):
        return observer_step(obs, xh, u, y), xh

    _, xh = jax.lax.scan(body, jnp.zeros(2), jnp.asarray(ys))
    ex = (np.asarray(xh[:, 0]) - xs[:n, 0])[100:]
    ev = (np.asarray(xh[:, 1]) - xs[:n, 1])[100:]
    # the estimate is far better than the raw sensor and the velocity is usable
    assert np.std(ex) < 0.6 * SIGMA
    assert abs(np.mean(ex)) < 0.2 * SIGMA
    assert np.std(ev) < 0.2
