"""The fit's model: the unconstrained vector ``u`` to the residuals (mm) of every fitted cycle,
and the Jacobian the LM driver steps on (forward-mode columns, per-cycle nuisance columns
scattered into their cycles' rows, the ``lag`` columns by central differences)."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from epvajax import Params
from epvajax.units import MM

from ._problem import (
    CYCLE_NUISANCE_BIJECTOR,
    LAG_FD_STEP,
    NUISANCE_SCALE,
    delay_offset,
    group_lift,
    group_lift_raw,
    huber,
)
from ._properties import from_unconstrained


class FitModel(eqx.Module):
    """Unconstrained vector -> residuals (mm), with everything else closed over.

    Layout of ``u``: the physical parameters (``n_phys``), the per-recording nuisances
    (``nuis_index``), then per-cycle nuisances, kind-major (``cycle_kinds`` x ``n_cycles``).

    The residual of sample ``i`` of cycle ``c`` is ``(y_model(t_i - shift_c) + offset -
    y_meas(t_i)) / MM`` (mm; the Huber transform on top with ``loss="huber"``), ``y_model``
    the lift of the level-one model (chapter 2 of the dissertation) over one period from
    the cycle's warm-up state, or of any model in its place (``lift_fn``).
    """

    base: Params
    props: Params
    groups: tuple
    n_rec: int = eqx.field(static=True)
    n_phys: int = eqx.field(static=True)
    nuis_index: tuple = eqx.field(static=True)  # ((kind, rec), ...) in u order
    cycle_kinds: tuple = eqx.field(static=True)
    n_cycles: int = eqx.field(static=True)
    warmup: str = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    robust_scale_mm: float = eqx.field(static=True)
    rtol: float | None = eqx.field(static=True, default=None)
    #: ``lag`` columns by central differences (True) or forward mode (False; needs a model
    #: solve that propagates derivatives with respect to ``drive.lag``).
    lag_fd: bool = eqx.field(static=True, default=True)
    #: ODE step budget per period (None: the model's; tight rtol needs more)
    max_steps: int | None = eqx.field(static=True, default=None)
    #: "batch": the cycles as lanes of epvajax.simulate_batch (forward-differentiable in
    #: the lag too); "diffrax": diffrax's Tsit5 in forward mode, vmapped over the cycles
    solver: str = eqx.field(static=True, default="batch")
    #: The model behind the residuals (batched solver): ``lift_fn(params, group, supply_dp,
    #: warmup, dlag, rtol, max_steps) -> (lift (K, C, n) m, result (K, C) int)`` for ``K``
    #: variants ``dlag`` (K, C) s of the lag correction, before shift and offset, as
    #: :func:`group_lift_raw` (the level-one model, the default) computes it
    lift_fn: object = eqx.field(static=True, default=group_lift_raw)

    @property
    def n_global(self):
        """Entries of ``u`` before the per-cycle nuisances (physical + per-recording)."""
        return self.n_phys + len(self.nuis_index)

    def split(self, u):
        """Scatter ``u`` into its parts: ``(params, offsets (n_rec,) m, supply corrections
        (n_rec,) Pa, {"shift": (n_cycles,) s, "lag": (n_cycles,) s})``; physical leaves
        through their bijectors, per-recording nuisances by ``NUISANCE_SCALE``, per-cycle
        nuisances through ``CYCLE_NUISANCE_BIJECTOR`` (kinds not fitted are zero)."""
        params = from_unconstrained(u[: self.n_phys], self.base, self.props)
        off = jnp.zeros(self.n_rec)
        dp = jnp.zeros(self.n_rec)
        for j, (kind, r) in enumerate(self.nuis_index):
            v = u[self.n_phys + j] * NUISANCE_SCALE[kind]
            if kind == "offset":
                off = off.at[r].set(v)
            else:
                dp = dp.at[r].set(v)
        per_cycle = {k: jnp.zeros(self.n_cycles) for k in ("shift", "lag")}
        for j, kind in enumerate(self.cycle_kinds):
            a = self.n_global + j * self.n_cycles
            per_cycle[kind] = CYCLE_NUISANCE_BIJECTOR[kind].forward(u[a : a + self.n_cycles])
        return params, off, dp, per_cycle

    def raw(self, u, adjoint=None):
        """Per group the residual block (C, n) mm and the solver results (C,) at ``u``
        (``adjoint``: "forward" for the batched solver's ``lift_fn``, else a diffrax adjoint
        for the per-cycle diffrax route; default by ``solver``)."""
        if adjoint is None:
            adjoint = "forward" if self.solver == "batch" else diffrax.ForwardMode()
        params, off, dp, per_cycle = self.split(u)
        out, results = [], []
        c0 = 0
        for g in self.groups:
            c = g.meas.shape[0]
            shift = per_cycle["shift"][c0 : c0 + c]
            dlag = per_cycle["lag"][c0 : c0 + c]
            c0 += c
            if adjoint == "forward":
                lift, res = self.lift_fn(params, g, dp, self.warmup, dlag[None], self.rtol,
                                         self.max_steps)
                lift, res = delay_offset(g, lift[0], shift, off), res[0]
            else:
                lift, res = group_lift(params, g, off, dp, self.warmup, adjoint, shift, dlag,
                                       self.rtol, self.max_steps)
            out.append(_block(g, lift))
            results.append(res)
        return out, results

    def residuals(self, u, adjoint=None):
        """The residual vector (N,) mm at ``u`` (Huber-transformed with ``loss="huber"``)."""
        return self.evaluate(u, adjoint)[0]

    def evaluate(self, u, adjoint=None):
        """``(residual vector, per-group residuals, per-group solver results)``: one
        primal function for the fit's residuals and its report (one compilation)."""
        out, results = self.raw(u, adjoint)
        r = jnp.concatenate([o.reshape(-1) for o in out])
        if self.loss == "huber":
            r = huber(r, self.robust_scale_mm)
        return r, out, results

    def row_cycle(self):
        """Global cycle index of every residual row (host array)."""
        rows, c0 = [], 0
        for g in self.groups:
            c, n = g.meas.shape
            rows.append(np.repeat(np.arange(c0, c0 + c), n))
            c0 += c
        return np.concatenate(rows)

    def _ad_tangents(self, u):
        """The forward-mode tangents of :meth:`jacobian`: one per global parameter, then one
        per forward-mode per-cycle nuisance kind (ones over all its cycles)."""
        ng = self.n_global
        eye = jnp.eye(u.shape[0], dtype=u.dtype)
        tangents = [eye[i] for i in range(ng)]
        for kind in self._ad_kinds():
            a = ng + self.cycle_kinds.index(kind) * self.n_cycles
            tangents.append(jnp.zeros_like(u).at[a : a + self.n_cycles].set(1.0))
        return jnp.stack(tangents)

    def _ad_kinds(self):
        """The per-cycle kinds whose columns are forward mode (all but an FD ``lag``)."""
        return [k for k in self.cycle_kinds if k != "lag" or not self.lag_fd]

    def ad_columns(self, u):
        """The forward-mode columns, (len(tangents), N) (no finite differences)."""
        return jax.vmap(lambda t: jax.jvp(self.residuals, (u,), (t,))[1])(self._ad_tangents(u))

    def lag_fd_step(self, u):
        """The ``lag`` central-difference perturbation of ``u`` (all cycles at once)."""
        a = self.n_global + self.cycle_kinds.index("lag") * self.n_cycles
        return jnp.zeros_like(u).at[a : a + self.n_cycles].set(LAG_FD_STEP)

    def assemble(self, cols, lag_col=None):
        """The Jacobian from :meth:`ad_columns` and the ``lag`` central difference (the
        residual difference over ``2 LAG_FD_STEP``; ``None`` without FD lag columns)."""
        ng = self.n_global
        jac_g = cols[:ng].T
        if not self.cycle_kinds:
            return jac_g
        per_kind = {k: cols[ng + j] for j, k in enumerate(self._ad_kinds())}
        if lag_col is not None:
            per_kind["lag"] = lag_col
        onehot = jnp.asarray(self.row_cycle()[:, None] == np.arange(self.n_cycles)[None, :])
        blocks = [jnp.where(onehot, per_kind[k][:, None], 0.0) for k in self.cycle_kinds]
        return jnp.concatenate([jac_g] + blocks, axis=1)

    @property
    def uses_lag_fd(self):
        """Whether the ``lag`` columns are a central difference."""
        return "lag" in self.cycle_kinds and self.lag_fd

    def jacobian(self, u):
        """The Jacobian, (N, len(u)): one forward-mode tangent per global parameter and one
        per forward-mode per-cycle nuisance kind (cycles are independent experiments, so a
        tangent of ones over all cycles gives every cycle's own column at once, scattered
        afterwards); the ``lag`` kind by one central difference over all cycles at once
        (``lag_fd``, the default: cheaper and, at the tolerances used, more accurate than
        the solver's forward-mode switching-time derivative; docs/FITTING.md).

        One traceable function (for the custom JVP of :meth:`residuals_ad`); the LM driver
        builds the same matrix in one program (:meth:`evaluate_jacobian`)."""
        lag_col = None
        if self.uses_lag_fd:
            e = self.lag_fd_step(u)
            # both sides in one vmapped evaluation: one copy of the solve to compile
            plus, minus = jax.vmap(self.residuals)(jnp.stack([u + e, u - e]))
            lag_col = (plus - minus) / (2.0 * LAG_FD_STEP)
        return self.assemble(self.ad_columns(u), lag_col)

    def residuals_ad(self, u):
        """:meth:`residuals` whose JAX derivative with respect to ``u`` is :meth:`jacobian`
        (a ``custom_jvp``), so optimistix and optax get the same derivatives as the LM
        driver."""
        return _residuals_ad(self, u)

    def _solve_tangents(self):
        """Indices (into :meth:`_ad_tangents`) of the tangents that reach the ODE solve: the
        physical parameters, the supply corrections, and a forward-mode ``lag`` kind. The
        offsets and the per-cycle shift act on the solve's output only."""
        idx = list(range(self.n_phys))
        idx += [self.n_phys + j for j, (kind, _) in enumerate(self.nuis_index)
                if kind == "supply"]
        idx += [self.n_global + j for j, k in enumerate(self._ad_kinds()) if k == "lag"]
        return tuple(idx)

    def _raw_lifts(self, u, fd: bool):
        """Per group the lift before shift and offset, (K, C, n) m, and the solve results
        (K, C): K = 3 lag variants (u, u + and u - the lag step) with ``fd``, else 1."""
        params, _, dp, per_cycle = self.split(u)
        lag = per_cycle["lag"]
        if fd:
            a = self.n_global + self.cycle_kinds.index("lag") * self.n_cycles
            e = jnp.zeros_like(u).at[a : a + self.n_cycles].set(LAG_FD_STEP)
            lag = jnp.stack([lag, self.split(u + e)[3]["lag"], self.split(u - e)[3]["lag"]])
        else:
            lag = lag[None]
        lifts, results, c0 = [], [], 0
        for g in self.groups:
            c = g.meas.shape[0]
            lift, res = self.lift_fn(params, g, dp, self.warmup, lag[:, c0 : c0 + c],
                                     self.rtol, self.max_steps)
            c0 += c
            lifts.append(lift)
            results.append(res)
        return lifts, results

    def _post(self, u, lifts):
        """The residual vectors (K, N) of raw lifts (K variants) with the offsets and shifts
        of ``u``, and (aux) the per-group residual blocks of variant 0."""
        _, off, _, per_cycle = self.split(u)
        rows, blocks, c0 = [], [], 0
        for g, lift in zip(self.groups, lifts):
            c = g.meas.shape[0]
            shift = per_cycle["shift"][c0 : c0 + c]
            c0 += c
            b = jax.vmap(lambda x, g=g, sh=shift: _block(g, delay_offset(g, x, sh, off)))(lift)
            blocks.append(b[0])
            rows.append(b.reshape(b.shape[0], -1))
        r = jnp.concatenate(rows, axis=1)
        if self.loss == "huber":
            r = huber(r, self.robust_scale_mm)
        return r, blocks

    def evaluate_jacobian(self, u):
        """``(residuals, Jacobian, per-group residual blocks, per-group solver results)`` at
        ``u`` in one traceable function (batched solver only): the solve's values for every
        lane variant (``u`` and, for the ``lag`` central difference, ``u`` plus and minus
        the lag step); its forward-mode derivative along :meth:`_solve_tangents` for the
        ``u`` variant only (the difference lanes need no tangents); the offset and shift
        columns through the post-processing. Equal to :meth:`residuals` and
        :meth:`jacobian` (``tests/test_fit.py``)."""
        fd = self.uses_lag_fd
        tangents = self._ad_tangents(u)
        idx = np.asarray(self._solve_tangents(), dtype=int)
        lifts, results = self._raw_lifts(u, fd)
        if idx.size:
            dl0 = jax.vmap(
                lambda t: jax.jvp(lambda v: self._raw_lifts(v, False)[0], (u,), (t,))[1]
            )(tangents[idx])
            # the difference lanes' tangents are unused (only variant 0's columns are kept)
            dl = [jnp.zeros((tangents.shape[0],) + x.shape, x.dtype).at[idx, :1].set(d)
                  for x, d in zip(lifts, dl0)]
        else:  # no tangent reaches the solve (only offsets, shifts, a lag difference)
            dl = [jnp.zeros((tangents.shape[0],) + x.shape, x.dtype) for x in lifts]
        if tangents.shape[0]:
            rv, cols, blocks = jax.vmap(
                lambda t, d: jax.jvp(lambda v, lf: self._post(v, lf), (u, lifts), (t, d),
                                     has_aux=True),
                out_axes=(None, 0, None),
            )(tangents, dl)
        else:  # nothing to differentiate
            rv, blocks = self._post(u, lifts)
            cols = jnp.zeros((0,) + rv.shape, rv.dtype)
        lag_col = (rv[1] - rv[2]) / (2.0 * LAG_FD_STEP) if fd else None
        results = [jnp.max(x, axis=0) for x in results]
        return rv[0], self.assemble(cols[:, 0], lag_col), blocks, results


def _block(g, lift):
    """A group's residual block (C, n), mm, from its model lift (C, n), m (0 where masked)."""
    return jnp.where(g.mask, (jnp.where(g.mask, lift, 0.0) - g.meas) / MM, 0.0)


@jax.custom_jvp
def _residuals_ad(model: FitModel, u):
    return model.residuals(u)


@_residuals_ad.defjvp
def _residuals_ad_jvp(primals, tangents):
    # The model is an argument (not closed over, so no tracer leaks when an optimiser
    # traces it); its own tangent is ignored: only u is ever differentiated.
    model, u = primals
    _, du = tangents
    return model.residuals(u), model.jacobian(u) @ du


# Module-level jitted functions, so that fits of same-shaped problems (new data, new start
# values) reuse the compiled code: the model is an argument, its arrays dynamic.
#
# Compile time (docs/FITTING.md): every copy of the ODE solve in a compiled program costs
# its own XLA compilation, and the forward-mode copy (the solve's JVP, batched over the
# tangents) is the expensive one. The LM driver (batched solver) therefore compiles one
# program with the solve in it, _FULL_JIT (evaluate_full): residuals, Jacobian (the lag central
# differences as lane variants of the same solve), residual blocks and solver results at
# once, used at every trial point (a rejected step's Jacobian is wasted: cheaper than a
# second compiled solve).
#
# XLA options: none. The CPU backend's older code generation
# (``xla_cpu_use_fusion_emitters=False``) compiles the solve's loop body about twice as
# fast, but its arithmetic differs enough to bias a fit of noise-free synthetic data (cd_in
# 6.4e-4 low against 5e-5 with the default code generation that made the data); the
# optimisation-level and LLVM options do not pay (docs/FITTING.md, compile time).
_EVAL_JIT = eqx.filter_jit(lambda m, u: m.evaluate(u))
_COLS_JIT = eqx.filter_jit(lambda m, u: m.ad_columns(u))
_FULL_JIT = eqx.filter_jit(lambda m, u: m.evaluate_jacobian(u))
_ASSEMBLE_JIT = eqx.filter_jit(lambda m, cols, lag_col: m.assemble(cols, lag_col))
_LAG_COL_JIT = eqx.filter_jit(lambda p, q: (p - q) / (2.0 * LAG_FD_STEP))


def _RES_JIT(m, u):  # noqa: N802 (a jitted function, named as the others)
    return _EVAL_JIT(m, u)[0]


def _JAC_JIT(m, u):  # noqa: N802
    """``m.jacobian(u)`` from two compiled programs with the solve (the lag columns by two
    primal evaluations with the residuals' own program): the route of the diffrax solver,
    whose forward-mode solve cannot take the lag variants as lanes."""
    lag_col = None
    if m.uses_lag_fd:
        e = m.lag_fd_step(u)
        lag_col = _LAG_COL_JIT(_RES_JIT(m, u + e), _RES_JIT(m, u - e))
    return _ASSEMBLE_JIT(m, _COLS_JIT(m, u), lag_col)


def evaluate_full(m: FitModel, u):
    """Residuals, Jacobian, residual blocks and solver results of the model ``m`` at ``u``.

    **Arguments:** `m` a :class:`FitModel`; `u` the point in optimiser units (P,).

    **Returns:** ``(r (N,) mm, J (N, P), per-group residual blocks (C, n) mm, per-group
    solver results (C,) int, nonzero where a solve ran out of steps)``, from one compiled
    program (batched solver, :meth:`FitModel.evaluate_jacobian`) or from the separate
    residual and Jacobian programs (diffrax). Compiled once per problem shape.
    """
    if m.solver == "batch":
        return _FULL_JIT(m, u)
    r, blocks, results = _EVAL_JIT(m, u)
    return r, _JAC_JIT(m, u), blocks, results

