"""A cheap stand-in for the fit's model: an analytic lift in place of the level-one solve.

``standin_lift`` has the signature of ``epvajax.fitting.group_lift_raw`` (the ``lift_fn`` of
``FitModel``), so the fit's residuals, nuisance scattering, Jacobian assembly and LM driver
run unchanged on it in milliseconds. Each cycle's lift is

    y(t) = 1e-8 cd_in (p_s + dp) (1 - exp(-10 c_f t)) sigmoid((t_on + lag + dlag - t) / W)

(m; ``p_s`` the cycle's supply in Pa, ``dp`` the recording's supply correction, ``t_on``
the on-time and ``lag`` the drive's lag, ``dlag`` the per-cycle lag correction), a rise
with rate set by ``c_f`` and a closing at solenoid 2's switching time.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epvajax
from epvajax import Drive, fitting
from epvajax.units import MM, PSI

W = 0.5e-3  # s, closing width of the stand-in
TRUE = epvajax.default_params("bench")
FREE = ("c_f", "cd_in")
#: recordings of the stand-in problem: (cycles, samples per cycle, samples in the last
#: cycle, sample period s, supply Pa)
RECORDINGS = ((3, 60, 60, 2e-4, 80 * PSI), (2, 60, 50, 2e-4, 70 * PSI),
              (2, 100, 100, 1e-4, 90 * PSI))


def standin_lift(params, group, supply_dp, warmup, dlag, rtol=None, max_steps=None):
    """The stand-in lift ``(K, C, n)`` m and solver results ``(K, C)`` (all 0) of a group's
    cycles for ``K`` lag variants ``dlag`` (K, C) s (``warmup``, ``rtol`` and
    ``max_steps`` are ignored)."""
    t = (jnp.arange(group.n, dtype=jnp.float64) * group.dt)[None, None, :]
    supply = group.drive.supply + supply_dp[group.rec]
    amp = (1e-8 * params.cd_in * supply)[None, :, None]
    rise = 1.0 - jnp.exp(-10.0 * params.c_f * t)
    t_close = (group.drive.on_time + group.drive.lag)[None, :] + dlag
    fall = jax.nn.sigmoid((t_close[..., None] - t) / W)
    lift = amp * rise * fall
    return lift, jnp.zeros(dlag.shape, dtype=jnp.int32)


def _group(items, rec_ids):
    """A ``fitting.Group`` of cycles ``items`` [(n_valid, n, dt, supply)] (one dt)."""
    n = max(it[1] for it in items)
    dt = items[0][2]
    c = len(items)
    mask = np.zeros((c, n), dtype=bool)
    for k, it in enumerate(items):
        mask[k, : it[0]] = True
    supply = np.asarray([it[3] for it in items])
    drive = Drive(jnp.asarray(supply), jnp.full(c, 90 * PSI), jnp.full(c, n * dt),
                  jnp.full(c, 0.25 * n * dt), jnp.full(c, 0.2 * n * dt))
    warm_rec = sorted(set(rec_ids))
    first = np.asarray([rec_ids.index(r) for r in warm_rec])
    warm = jax.tree.map(lambda x: x[first], drive)
    return fitting.Group(
        meas=jnp.zeros((c, n)), mask=jnp.asarray(mask), drive=drive,
        rec=jnp.asarray(np.asarray(rec_ids, dtype=np.int32)), warm_drive=warm,
        warm_rec=jnp.asarray(np.asarray(warm_rec, dtype=np.int32)),
        warm_lane=jnp.asarray(np.asarray([warm_rec.index(r) for r in rec_ids], np.int32)),
        warm_periods=jnp.zeros(c, dtype=jnp.int32),
        n_cycle=jnp.asarray(np.asarray([it[0] for it in items], dtype=np.int32)), n=n, dt=dt,
    )


def standin_groups(recordings=RECORDINGS):
    """Groups of the stand-in problem (one per sample period), measured lift zero."""
    by_dt: dict = {}
    for r, (cycles, n, n_last, dt, supply) in enumerate(recordings):
        for k in range(cycles):
            by_dt.setdefault(dt, []).append(((n_last if k == cycles - 1 else n), n, dt,
                                             supply, r))
    return tuple(_group([it[:4] for it in items], [it[4] for it in items])
                 for items in by_dt.values())


def standin_model(nuisance=("offset", "supply"), cycle_kinds=("shift", "lag"), lag_fd=True,
                  recordings=RECORDINGS, groups=None):
    """A ``fitting.FitModel`` over the stand-in lift (free ``FREE``, start ``TRUE``)."""
    groups = standin_groups(recordings) if groups is None else groups
    n_rec = len(recordings)
    return fitting.FitModel(
        base=TRUE, props=fitting.default_properties(FREE), groups=groups, n_rec=n_rec,
        n_phys=len(FREE), nuis_index=tuple((k, r) for r in range(n_rec) for k in nuisance),
        cycle_kinds=tuple(cycle_kinds), n_cycles=sum(int(g.meas.shape[0]) for g in groups),
        warmup="recording", loss="l2", robust_scale_mm=0.05, lag_fd=lag_fd,
        lift_fn=standin_lift,
    )


def true_point(model, seed=0):
    """A point ``u`` with every nuisance nonzero: the physical parameters 5-10 % off the
    bench preset, offsets ~0.02 mm, supply corrections ~0.5 psi, shifts ~20 us, lag
    corrections ~30 us (all scaled by standard normal draws)."""
    rng = np.random.default_rng(seed)
    phys = epvajax.replace_params(TRUE, c_f=float(TRUE.c_f) * 1.1,
                                  cd_in=float(TRUE.cd_in) * 0.95)
    parts = [np.asarray(fitting.to_unconstrained(phys, model.props))]
    for kind, _ in model.nuis_index:
        parts.append([0.02 * (1 + 0.3 * rng.standard_normal()) if kind == "offset"
                      else 0.5 * rng.standard_normal()])
    for kind in model.cycle_kinds:
        b = fitting.CYCLE_NUISANCE_BIJECTOR[kind]
        scale = 20e-6 if kind == "shift" else 30e-6
        parts.append(np.asarray(b.inverse(jnp.asarray(scale * rng.standard_normal(
            model.n_cycles)))))
    return jnp.asarray(np.concatenate([np.ravel(p) for p in parts]))


def with_data_at(model, u):
    """``model`` with its measured lift replaced by its own lift at ``u`` (noise-free)."""
    _, blocks, _ = eqx.filter_jit(lambda m, v: m.evaluate(v))(model, u)
    groups = tuple(eqx.tree_at(lambda x: x.meas, g, jnp.where(g.mask, b * MM, 0.0))
                   for g, b in zip(model.groups, blocks))
    return eqx.tree_at(lambda m: m.groups, model, groups)
