"""Kalman state estimator of the exhaust valve, Eqs. (4.29)-(4.30) (Sec. 4.3.3).

Model: $\\dot{\\mathbf x} = A\\mathbf x + B u + G w$, $y = C\\mathbf x + v$ with
$A = [[0, 1], [-K/M, -C_f/M]]$, $C = [1, 0]$, $G = I$, and the input $u$ a force, so
$B = [0, 1/M]^T$ (the print's $B = [0, 1]^T$ is right only for u = force / M:
THESIS-NOTES). The observer gain $L = P C^T V^{-1}$ (4.30) comes from the filter algebraic
Riccati equation $AP + PA^T + GWG^T - PC^TV^{-1}CP = 0$ (4.29).

The ARE is solved **in JAX** (matrix sign function of the Hamiltonian, a fixed number of
determinant-scaled Newton iterations, after a diagonal change of state units that makes
P of order one). Why JAX and not SciPy at set-up time: SciPy is only a test dependency of
this package, and a JAX solve keeps the whole controller differentiable in the model
parameters (C_f, K, the noise levels), jittable and vmappable over plants. The test
suite checks it against ``scipy.linalg.solve_continuous_are``.

The continuous estimator $\\dot{\\hat x} = A\\hat x + Bu + L(y - C\\hat x)$ is discretised
exactly at the 40 us sample period for inputs held over the sample (zero-order hold):
$\\hat x_{k+1} = \\Phi\\hat x_k + \\Gamma_u u_k + \\Gamma_y y_k$ with
$[\\Phi, \\Gamma_u, \\Gamma_y]$ from one matrix exponential of
$[[A - LC, B, L], [0, 0, 0]]\\,dt$.

Noise levels: a sampled white sensor noise of standard deviation sigma at period dt is
the continuous white noise of spectral density $V = \\sigma^2 dt$.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

_SIGN_ITERS = 60


def _sign(h):
    """Matrix sign function by the determinant-scaled Newton iteration (fixed count)."""
    n = h.shape[0]

    def body(_, z):
        zi = jnp.linalg.inv(z)
        _, logdet = jnp.linalg.slogdet(z)
        c = jnp.exp(logdet / n)
        return 0.5 * (z / c + c * zi)

    return jax.lax.fori_loop(0, _SIGN_ITERS, body, h)


@jax.jit
def solve_filter_are(a, c, w, v):
    """Stabilising solution P of A P + P A^T + W - P C^T V^-1 C P = 0 (Eq. 4.29), in JAX.

    **Arguments:** `a` (n, n), `c` (p, n), `w` (n, n) >= 0, `v` (p, p) > 0.

    **Returns:** P (n, n), symmetric positive definite when (C, A) is observable.
    """
    n = a.shape[0]
    # Diagonal change of units x = S z chosen so that the scaled P is of order one.
    p_guess = jnp.diag(jnp.abs(jnp.diag(w))) + jnp.eye(n) * 1e-300
    s = _scales(a, c, w, v, p_guess)
    si = 1.0 / s
    az = a * si[:, None] * s[None, :]
    cz = c * s[None, :]
    wz = w * si[:, None] * si[None, :]
    vi = jnp.linalg.inv(v)
    ham = jnp.block([[az.T, -cz.T @ vi @ cz], [-wz, -az]])
    z = _sign(ham)
    z11, z12 = z[:n, :n], z[:n, n:]
    z21, z22 = z[n:, :n], z[n:, n:]
    lhs = jnp.concatenate([z12, z22 + jnp.eye(n)], axis=0)
    rhs = -jnp.concatenate([z11 + jnp.eye(n), z21], axis=0)
    pz = jnp.linalg.lstsq(lhs, rhs)[0]
    pz = 0.5 * (pz + pz.T)
    return pz * s[:, None] * s[None, :]


def _scales(a, c, w, v, _p_guess):
    """State scales for the 2-state valve model: the double-integrator Kalman variances."""
    r = v[0, 0]
    q = jnp.maximum(w[1, 1], 1e-30)
    sx = jnp.sqrt(jnp.sqrt(2.0) * r**0.75 * q**0.25)
    sv = jnp.sqrt(jnp.sqrt(2.0) * r**0.25 * q**0.75)
    n = a.shape[0]
    return jnp.stack([sx, sv]) if n == 2 else jnp.ones(n)


class DiscreteObserver(eqx.Module):
    """The estimator discretised at dt: x_{k+1} = phi x_k + gam_u u_k + gam_y y_k."""

    phi: jnp.ndarray  # (2, 2)
    gam_u: jnp.ndarray  # (2,)
    gam_y: jnp.ndarray  # (2,)
    gain: jnp.ndarray  # (2,), continuous L of Eq. (4.30)


def valve_matrices(mass, damping, stiffness):
    """A, B, C of Sec. 4.3.3 for M x'' + C_f x' + K x = u (u a force, N)."""
    z = 0.0 * mass
    a = jnp.stack([jnp.stack([z, 1.0 + z]), jnp.stack([-stiffness / mass, -damping / mass])])
    b = jnp.stack([z, 1.0 / mass])
    c = jnp.stack([1.0 + z, z])[None, :]
    return a, b, c


@jax.jit
def design_observer(mass, damping, stiffness, sigma, dt, qx, qv) -> DiscreteObserver:
    """Kalman observer of Eqs. (4.29)-(4.30) for one linear segment, discretised at dt.

    **Arguments:** `mass` (kg), `damping` C_f (N s/m), `stiffness` K = K_p + p (N/m),
    `sigma` sensor noise standard deviation at period dt (m), `dt` (s), `qx`, `qv`
    process-noise spectral densities of the displacement and velocity equations
    (m^2/s, m^2/s^3).
    """
    a, b, c = valve_matrices(mass, damping, stiffness)
    w = jnp.diag(jnp.stack([qx, qv]))
    v = (sigma**2 * dt).reshape(1, 1)
    p = solve_filter_are(a, c, w, v)
    gain = (p @ c.T / v[0, 0])[:, 0]
    acl = a - gain[:, None] * c
    top = jnp.concatenate([acl, b[:, None], gain[:, None]], axis=1)
    big = jnp.concatenate([top, jnp.zeros((2, 4))], axis=0)
    e = jsl.expm(big * dt)
    return DiscreteObserver(phi=e[:2, :2], gam_u=e[:2, 2], gam_y=e[:2, 3], gain=gain)


def observer_step(obs: DiscreteObserver, xhat, u, y):
    """One sample of the discretised estimator (inputs held over the sample)."""
    return obs.phi @ xhat + obs.gam_u * u + obs.gam_y * y
