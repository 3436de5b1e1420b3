"""Fit level-one parameters to bench recordings: the driver, covariance and diagnostics."""

from __future__ import annotations

import dataclasses
import math
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from epvajax import EpvaError, Params, default_params
from epvajax.bench import Recording
from epvajax.units import MM, PSI

from epvajax.lsq import lm_init, lm_propose, lm_update
from ._problem import (
    CYCLE_NUISANCE_BIJECTOR,
    CYCLE_NUISANCE_KINDS,
    LAG_FD_STEP,
    NUISANCE_KINDS,
    NUISANCE_SCALE,
    WARMUPS,
    build_groups,
    delay_offset,
    group_lift,
    group_lift_raw,
    huber,
    label_of,
    select_cycles,
)
from ._properties import (
    DEFAULT_FREE,
    default_properties,
    from_unconstrained,
    to_unconstrained,
    trainable_names,
)
from ._result import FitResult, ParamEstimate

METHODS = ("lm", "optimistix", "adam", "sgd")
Z95 = 1.959963984540054  # two-sided 95% point of the standard normal
#: LM gives up on improving after this many rejected steps in a row. The loss is only
#: piecewise smooth in the per-cycle shift (linear interpolation on the sample grid) and
#: noisy at the ODE tolerance, so a few rejections happen near the optimum; measured on
#: 3 cycles of the shipped 24 ms data, 3 rejections left it 0.3 s^2 above the optimum
#: ("stalled"), 10 reached a step below 0.01 standard errors.
MAX_REJECTIONS = 10


def gauss_newton_distance(jac, r, n_obs: int) -> tuple[float, np.ndarray]:
    """Distance from the current point to the optimum of the local Gauss-Newton model, in
    standard errors (Mahalanobis), and the standard errors themselves (optimiser units).

    With g = J^T r and A = J^T J the Gauss-Newton step is d = -A^-1 g and the covariance of
    the estimate s^2 A^-1 (s^2 = SSR / (N - P)), so ``sqrt(d^T A d / s^2) =
    sqrt(g^T A^-1 g / s^2)`` is how many standard errors (in the metric of the confidence
    ellipsoid) the point lies from where the linearised problem has its minimum; the
    loss there is lower by ``s^2 / 2`` times its square.
    """
    jac = np.asarray(jac)
    r = np.asarray(r)
    a = jac.T @ jac
    g = jac.T @ r
    a_pinv = np.linalg.pinv(a)
    s2 = float(r @ r) / max(n_obs - jac.shape[1], 1)
    d2 = float(g @ a_pinv @ g) / max(s2, 1e-300)
    se = np.sqrt(np.maximum(s2 * np.diag(a_pinv), 1e-300))
    return math.sqrt(max(d2, 0.0)), se


def gauss_newton_step(jac, r):
    """The undamped Gauss-Newton step ``-(J^T J)^+ J^T r`` (optimiser units)."""
    jac = np.asarray(jac)
    return jnp.asarray(-np.linalg.pinv(jac.T @ jac) @ (jac.T @ np.asarray(r)))


@dataclasses.dataclass
class FitSettings:
    """How to fit (all fields have working defaults)."""

    free: tuple[str, ...] = DEFAULT_FREE
    nuisance: tuple[str, ...] = ("offset",)
    cycle_nuisance: tuple[str, ...] = ("shift", "lag")
    method: str = "lm"
    max_cycles: int | None = 5
    warmup: str = "recording"
    #: unrecorded periods the valve ran (from rest, nominal drive) before each recording's
    #: first cycle: 1 for ``epvajax synth`` and the shipped data (their metadata's
    #: ``warmup_cycles``); 3 or more (``WARMUP_PERIODS``) for a valve long in periodic
    #: operation
    lead_periods: int = 1
    loss: str = "l2"
    robust_scale: float = 0.05e-3  # m, Huber threshold
    covariance: str = "gauss-newton"
    max_iter: int = 50
    xtol: float = 1e-8  # stop when the step is below this relative to |u|
    ftol: float = 1e-10  # ... or the loss fell by less than this fraction in a step
    se_tol: float = 0.01  # ... or the step is below this many standard errors
    gn_tol: float = 0.1  # ... or the Gauss-Newton optimum is within this many (Mahalanobis)
    settle_tol: float = 0.1  # no step accepted any more: converged if the last one was
    # below this many standard errors in every parameter, or if the Gauss-Newton optimum
    # is within stall_gn_tol standard errors (Mahalanobis)
    stall_gn_tol: float = 0.5
    learning_rate: float = 0.02  # optax methods, in unconstrained units
    rtol: float | None = None  # ODE tolerance (rtol = atol, scaled state); None: the model's
    #: ODE step budget per period; None: the model's (4096, enough to rtol ~1e-9; a 24 ms
    #: bench cycle takes ~7,000 steps at 1e-11)
    max_steps: int | None = None


def _validate(s: FitSettings):
    if s.method not in METHODS:
        raise EpvaError(f"unknown method {s.method!r}; choose one of {', '.join(METHODS)}")
    if s.warmup not in WARMUPS:
        raise EpvaError(f"unknown warmup {s.warmup!r}; choose one of {', '.join(WARMUPS)}")
    if s.loss not in ("l2", "huber"):
        raise EpvaError(f"unknown loss {s.loss!r}; choose 'l2' or 'huber'")
    if s.covariance not in ("gauss-newton", "cluster"):
        raise EpvaError(f"unknown covariance {s.covariance!r}; choose 'gauss-newton' or 'cluster'")
    for k in s.nuisance:
        if k not in NUISANCE_KINDS:
            raise EpvaError(f"unknown nuisance parameter {k!r}; "
                            f"choose from {', '.join(NUISANCE_KINDS)}")
    for k in s.cycle_nuisance:
        if k not in CYCLE_NUISANCE_KINDS:
            raise EpvaError(f"unknown per-cycle nuisance {k!r}; "
                            f"choose from {', '.join(CYCLE_NUISANCE_KINDS)}")
    if s.max_cycles is not None and s.max_cycles < 1:
        raise EpvaError(f"max_cycles must be >= 1, got {s.max_cycles}")
    if not s.free:
        raise EpvaError("nothing to fit: the free set is empty")


class _Model(eqx.Module):
    """Unconstrained vector -> residuals (mm), with everything else closed over.

    Layout of ``u``: the physical parameters (``n_phys``), the per-recording nuisances
    (``nuis_index``), then per-cycle nuisances, kind-major (``cycle_kinds`` x ``n_cycles``).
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

    @property
    def n_global(self):
        return self.n_phys + len(self.nuis_index)

    def split(self, u):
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
            lift, res = group_lift(params, g, off, dp, self.warmup, adjoint, shift, dlag,
                                   self.rtol, self.max_steps)
            out.append(_block(g, lift))
            results.append(res)
        return out, results

    def residuals(self, u, adjoint=None):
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
        return "lag" in self.cycle_kinds and self.lag_fd

    def jacobian(self, u):
        """The Jacobian, (N, len(u)): one forward-mode tangent per global parameter and one
        per forward-mode per-cycle nuisance kind (cycles are independent experiments, so a
        tangent of ones over all cycles gives every cycle's own column at once, scattered
        afterwards); the ``lag`` kind by one central difference over all cycles at once
        (``lag_fd``, the default: cheaper and, at the tolerances used, more accurate than
        the solver's forward-mode switching-time derivative; docs/FITTING.md).

        One traceable function (for the custom JVP of :meth:`residuals_ad`); the LM driver
        builds the same matrix from separately compiled pieces (:func:`_jacobian`)."""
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
            lift, res = group_lift_raw(params, g, dp, self.warmup, lag[:, c0 : c0 + c],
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
        ``u`` in one traceable function, so one compiled program holds one copy of the ODE
        solve for all of them (batched solver only): the solve's forward-mode derivative
        along :meth:`_solve_tangents` only, the offset and shift columns through the
        post-processing, the ``lag`` central difference as two more lane variants of the
        same solve. Equal to :meth:`residuals` and :meth:`jacobian` (``tests/test_fit.py``)."""
        fd = self.uses_lag_fd
        tangents = self._ad_tangents(u)
        idx = np.asarray(self._solve_tangents())

        def solve_part(v):
            return self._raw_lifts(v, fd)

        lifts, dl, results = jax.vmap(
            lambda t: jax.jvp(solve_part, (u,), (t,), has_aux=True), out_axes=(None, 0, None)
        )(tangents[idx])
        dl = [jnp.zeros((tangents.shape[0],) + x.shape[1:], x.dtype).at[idx].set(x) for x in dl]
        rv, cols, blocks = jax.vmap(
            lambda t, d: jax.jvp(lambda v, lf: self._post(v, lf), (u, lifts), (t, d),
                                 has_aux=True),
            out_axes=(None, 0, None),
        )(tangents, dl)
        lag_col = (rv[1] - rv[2]) / (2.0 * LAG_FD_STEP) if fd else None
        results = [jnp.max(x, axis=0) for x in results]
        return rv[0], self.assemble(cols[:, 0], lag_col), blocks, results


def _block(g, lift):
    """A group's residual block (C, n), mm, from its model lift (C, n), m (0 where masked)."""
    return jnp.where(g.mask, (jnp.where(g.mask, lift, 0.0) - g.meas) / MM, 0.0)


@jax.custom_jvp
def _residuals_ad(model: _Model, u):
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
# program with the solve in it, _FULL_JIT: residuals, Jacobian (the lag central
# differences as lane variants of the same solve), residual blocks and solver results at
# once, used at every trial point (a rejected step's Jacobian is wasted: cheaper than a
# second compiled solve). Before, a residual program and a forward-mode columns program
# each held their own copies (of the warm-up solve and the cycles' solve).
#
# XLA options: none. The CPU backend's older code generation
# (``xla_cpu_use_fusion_emitters=False``) compiles the solve's loop body about twice as
# fast at the same run time (default fit: forward-mode program 31 -> 16 CPU s), but its
# arithmetic differs enough to bias a fit: on noise-free synthetic data
# (tests/test_fit_recovery.py, all imperfections) cd_in came out 6.4e-4 low and every
# per-cycle shift 0.2 us early, against 5e-5 and 0.03 us with the default code generation
# that made the data. The optimisation-level and LLVM options did not pay
# (docs/FITTING.md, compile time).
_EVAL_JIT = eqx.filter_jit(lambda m, u: m.evaluate(u))
_COLS_JIT = eqx.filter_jit(lambda m, u: m.ad_columns(u))
_FULL_JIT = eqx.filter_jit(lambda m, u: m.evaluate_jacobian(u))
_ASSEMBLE_JIT = eqx.filter_jit(lambda m, cols, lag_col: m.assemble(cols, lag_col))
_LAG_COL_JIT = eqx.filter_jit(lambda p, q: (p - q) / (2.0 * LAG_FD_STEP))


def _RES_JIT(m, u):  # noqa: N802 (a jitted function, named as the others)
    return _EVAL_JIT(m, u)[0]


def _RAW_JIT(m, u):  # noqa: N802
    return _EVAL_JIT(m, u)[1:]


def _JAC_JIT(m, u):  # noqa: N802
    """``m.jacobian(u)`` from two compiled programs with the solve (the lag columns by two
    primal evaluations with the residuals' own program): the route of the diffrax solver,
    whose forward-mode solve cannot take the lag variants as lanes."""
    lag_col = None
    if m.uses_lag_fd:
        e = m.lag_fd_step(u)
        lag_col = _LAG_COL_JIT(_RES_JIT(m, u + e), _RES_JIT(m, u - e))
    return _ASSEMBLE_JIT(m, _COLS_JIT(m, u), lag_col)


def _FULL(m, u):  # noqa: N802
    """``(r, J, residual blocks, solver results)`` at ``u``: one program (batched solver) or
    the separate residual and Jacobian programs (diffrax)."""
    if m.solver == "batch":
        return _FULL_JIT(m, u)
    r, blocks, results = _EVAL_JIT(m, u)
    return r, _JAC_JIT(m, u), blocks, results


def _jit_fns(model: _Model):
    return _RES_JIT, _JAC_JIT, _RAW_JIT


def fit(
    recordings: list[Recording],
    params: Params | None = None,
    settings: FitSettings | None = None,
    *,
    labels: list[str] | None = None,
    callback=None,
) -> FitResult:
    """Fit the free parameters (and nuisance parameters) to bench recordings jointly.

    **Arguments:**

    - `recordings`: one or more :class:`epvajax._bench_csv.Recording` (e.g. from
      :func:`epvajax.read_bench_csv`), at any operating points.
    - `params`: start values and the frozen parameters (default ``default_params("bench")``).
    - `settings`: a :class:`FitSettings` (free set, nuisance set, method, cycles, ...).
    - `labels`: a name per recording (default: the file names).
    - `callback`: called after each iteration with ``(iteration, loss, values)``, ``values``
      a dict of the current physical parameter values (for a progress display).

    **Returns:** a :class:`FitResult` (values, standard errors, 95% intervals,
    correlations, warnings, residual statistics, history).
    """
    s = settings or FitSettings()
    _validate(s)
    if not recordings:
        raise EpvaError("fit needs at least one recording")
    params = default_params("bench") if params is None else params
    labels = labels or [label_of(r, k) for k, r in enumerate(recordings)]
    if len(set(labels)) != len(labels):
        labels = [f"{lab}#{k}" for k, lab in enumerate(labels)]
    sels = [select_cycles(r, s.max_cycles, lab) for r, lab in zip(recordings, labels)]
    groups = build_groups(sels, s.lead_periods)
    props = default_properties(s.free)
    phys_names = trainable_names(props)
    nuis_index = tuple((kind, r) for r in range(len(sels)) for kind in s.nuisance)
    model = _Model(
        base=params,
        props=props,
        groups=groups,
        n_rec=len(sels),
        n_phys=len(phys_names),
        nuis_index=nuis_index,
        cycle_kinds=tuple(s.cycle_nuisance),
        n_cycles=sum(int(g.meas.shape[0]) for g in groups),
        warmup=s.warmup,
        loss=s.loss,
        robust_scale_mm=s.robust_scale / MM,
        rtol=s.rtol,
        max_steps=s.max_steps,
    )
    n_cyc_par = len(s.cycle_nuisance) * model.n_cycles
    n_rows = sum(int(g.meas.size) for g in groups)
    if n_rows * (model.n_global + n_cyc_par) > 6e7:
        raise EpvaError(
            f"the Jacobian would have {n_rows} x {model.n_global + n_cyc_par} entries: "
            "fit fewer cycles (--max-cycles) or no per-cycle nuisances (--cycle-nuisance none)"
        )
    u0 = jnp.concatenate([to_unconstrained(params, props), jnp.zeros(len(nuis_index) + n_cyc_par)])
    res_fn, _, _ = _jit_fns(model)
    recent = []  # the last two (u, _FULL(u)): the LM driver's final point was evaluated

    def full_fn(v):
        for w, out in recent:
            if np.array_equal(w, np.asarray(v)):
                return out
        out = _FULL(model, v)
        recent[:] = recent[-1:] + [(np.asarray(v), out)]
        return out
    t_start = time.perf_counter()

    def values_of(u):
        p = model.split(u)[0]
        return {n: float(getattr(p, n)) for n in phys_names}

    history = []

    def record(it, loss, u, extra=None):
        vals = values_of(u)
        history.append(dict(iteration=it, loss=float(loss), values=vals,
                            time_s=time.perf_counter() - t_start, **(extra or {})))
        if callback is not None:
            callback(it, float(loss), vals)

    t_compile = 0.0
    if s.method == "lm":
        t0 = time.perf_counter()
        r0, jac0, _, _ = full_fn(u0)
        jax.block_until_ready(jac0)
        t_compile = time.perf_counter() - t0  # includes the first evaluation
        state = lm_init(u0, r0, jac0)
        record(0, 0.5 * jnp.sum(r0**2), u0, dict(lam=float(state.lam)))
        converged, reason, rejections = False, "max_iter", 0
        n_obs = int(sum(int(np.asarray(g.mask).sum()) for g in groups))
        it = 0
        eval_mode = False  # state.r from the residual program (after the first rejection)
        while it < s.max_iter:
            it += 1
            # Trial points: until the first rejected step, the residuals and the Jacobian
            # in one call of the one program with the solve; from then on (LM near its
            # optimum: the next trials are likely rejected too) the residuals alone, from
            # the residual program (compiled then, if ever), the current point's re-taken
            # from it once, and the Jacobian from the one program only where a step is
            # accepted. All residuals compared are thus from one program: the two round
            # differently at the solve's tolerance, which on noise-free data is more than
            # the loss changes near the optimum (measured: an accepted step whose loss by
            # the other program rose 4x).
            step, pred = lm_propose(state)
            if eval_mode:
                r_new, jac_new = res_fn(model, state.u + step), state.jac
            else:
                r_new, jac_new, _, _ = full_fn(state.u + step)
            loss_old = float(0.5 * jnp.sum(state.r**2))
            state, rho = lm_update(state, step, pred, r_new, jac_new)
            accepted = bool(rho > 1e-4)
            if accepted:
                rejections = 0
                if eval_mode:  # r_new from the residual program: the Jacobian alone
                    state = state._replace(jac=full_fn(state.u)[1])
                loss_new = float(0.5 * jnp.sum(state.r**2))
                d_gn, se_u = gauss_newton_distance(state.jac, state.r, n_obs)
                step_se = float(np.max(np.abs(np.asarray(step)) / se_u))
                record(it, loss_new, state.u, dict(lam=float(state.lam), rho=float(rho),
                                                   step_se=step_se, gn_distance_se=d_gn))
                u_max = float(jnp.max(jnp.abs(state.u)))
                small_step = float(jnp.max(jnp.abs(step))) <= s.xtol * (u_max + s.xtol)
                # the trial's loss, from the same program as loss_old
                loss_trial = float(0.5 * jnp.sum(r_new**2))
                small_f = (loss_old - loss_trial) <= s.ftol * max(loss_old, 1e-300)
                if step_se <= s.se_tol or d_gn <= s.gn_tol or small_step or small_f:
                    converged = True
                    reason = (f"step below {s.se_tol:g} standard errors" if step_se <= s.se_tol
                              else f"Gauss-Newton optimum within {s.gn_tol:g} standard errors"
                              if d_gn <= s.gn_tol else "small step" if small_step
                              else "small loss change")
                    break
            else:
                rejections += 1
                if not eval_mode:
                    state = state._replace(r=res_fn(model, state.u))
                    loss_old = float(0.5 * jnp.sum(state.r**2))
                    eval_mode = True
                # No step makes progress: either the predicted gain is below the ODE
                # solve's own noise, or MAX_REJECTIONS steps in a row failed. The point is
                # an optimum if the local Gauss-Newton model agrees (within stall_gn_tol
                # standard errors); otherwise the fit stalled, and says so.
                if float(pred) <= 1e-7 * max(loss_old, 1e-300) or rejections >= MAX_REJECTIONS:
                    d_gn, _ = gauss_newton_distance(state.jac, state.r, n_obs)
                    # Noise-free data: the residuals are the ODE solve's own error, which
                    # is not smooth in u, so no point is within gn_tol of a Gauss-Newton
                    # optimum; a loss a millionfold below its start is that resolution.
                    tiny = loss_old <= 1e-6 * history[0]["loss"]
                    # The Gauss-Newton model can be wrong where LM rejects its steps (the
                    # sensitivities are not error-controlled, docs/FITTING.md): a fit whose
                    # last accepted step moved every parameter by under settle_tol of its
                    # standard error has settled on the scale that matters.
                    last_se = history[-1].get("step_se", float("inf"))
                    settled = last_se <= s.settle_tol
                    refuted, gn_rise = False, 0.0
                    if not (d_gn <= s.stall_gn_tol or tiny or settled):
                        # Test the Gauss-Newton model itself: evaluate the loss at its
                        # optimum (the undamped step). A lower loss there is progress: take
                        # it and go on. A loss that does not fall refutes the model's
                        # distance (its sensitivities are off, docs/FITTING.md): no step
                        # along the damped path down to steepest descent, nor the model's
                        # optimum, lowers the loss, which is then flat to its resolution.
                        step_gn = gauss_newton_step(state.jac, state.r)
                        r_gn = res_fn(model, state.u + step_gn)  # as the rejected trials
                        loss_gn = float(0.5 * jnp.sum(r_gn**2))
                        if np.isfinite(loss_gn) and loss_gn < loss_old:
                            state = state._replace(u=state.u + step_gn, r=r_gn,
                                                   jac=full_fn(state.u + step_gn)[1])
                            d_new, se_u = gauss_newton_distance(state.jac, state.r, n_obs)
                            step_se = float(np.max(np.abs(np.asarray(step_gn)) / se_u))
                            record(it, loss_gn, state.u,
                                   dict(lam=float(state.lam), rho=float("nan"),
                                        step_se=step_se, gn_distance_se=d_new,
                                        gauss_newton_step=True))
                            rejections = 0
                            continue
                        refuted, gn_rise = bool(np.isfinite(loss_gn)), loss_gn - loss_old
                    converged = d_gn <= s.stall_gn_tol or tiny or settled or refuted
                    reason = (f"no further step accepted; Gauss-Newton optimum {d_gn:.2g} "
                              "standard errors away"
                              if d_gn <= s.stall_gn_tol else
                              "at the ODE solver's resolution (loss a millionfold below its start)"
                              if tiny else
                              f"settled: last step {last_se:.2g} standard errors, no further "
                              f"step accepted (Gauss-Newton estimate {d_gn:.2g} standard errors)"
                              if settled else
                              f"at the loss's resolution: no damped step and not the "
                              f"Gauss-Newton optimum ({d_gn:.2g} standard errors away by its "
                              f"model, loss {gn_rise:+.3g} there) lowers the loss"
                              if refuted else
                              f"stalled {d_gn:.2g} standard errors from the Gauss-Newton optimum")
                    break
        u = state.u
        iterations = it
    elif s.method == "optimistix":
        import optimistix as optx

        solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
        t0 = time.perf_counter()
        record(0, 0.5 * jnp.sum(res_fn(model, u0) ** 2), u0)
        sol = optx.least_squares(
            lambda u, m: m.residuals_ad(u), solver, u0, args=model, throw=False,
            max_steps=s.max_iter,
        )
        u = sol.value
        iterations = int(sol.stats["num_steps"])
        converged = bool(sol.result == optx.RESULTS.successful)
        reason = "optimistix: " + ("converged" if converged else "did not converge")
        record(iterations, 0.5 * jnp.sum(res_fn(model, u) ** 2), u)
        t_compile = 0.0
    else:
        opt = optax.adam(s.learning_rate) if s.method == "adam" else optax.sgd(s.learning_rate)
        vg = eqx.filter_jit(
            lambda m, u: jax.value_and_grad(lambda v: 0.5 * jnp.sum(m.residuals_ad(v) ** 2))(u)
        )
        u = u0
        ostate = opt.init(u)
        t0 = time.perf_counter()
        loss, g = vg(model, u)
        t_compile = time.perf_counter() - t0
        record(0, loss, u)
        converged, reason, best = False, "max_iter", float(loss)
        calm = 0
        iterations = 0
        for it in range(1, s.max_iter + 1):
            upd, ostate = opt.update(g, ostate, u)
            u = optax.apply_updates(u, upd)
            loss, g = vg(model, u)
            iterations = it
            record(it, loss, u)
            calm = calm + 1 if abs(best - float(loss)) <= 1e-6 * best else 0
            best = min(best, float(loss))
            if calm >= 10:
                converged, reason = True, "loss settled"
                break
    wall = time.perf_counter() - t_start

    # ---- statistics at the optimum
    r, jac_u, lifts_raw, results = full_fn(u)
    r, jac_u = np.asarray(r), np.asarray(jac_u)
    if any(np.any(np.asarray(x) != 0) for x in results):
        raise EpvaError("the level-one solve failed at the fitted parameters")
    mask = np.concatenate([np.asarray(g.mask).reshape(-1) for g in groups])
    n_obs = int(mask.sum())
    n_par = u.shape[0]
    dof = max(n_obs - n_par, 1)
    ssr = float(np.sum(r**2))
    s2 = ssr / dof
    # d(value)/d(u): physical leaves through their bijectors, nuisances by their units
    dx = []
    for i, n in enumerate(phys_names):
        b = getattr(props, n).bijector
        dx.append(float(jax.grad(b.forward)(u[i])))
    for kind, _ in nuis_index:
        dx.append(NUISANCE_SCALE[kind])
    for j, kind in enumerate(s.cycle_nuisance):
        a = model.n_global + j * model.n_cycles
        dfwd = jax.vmap(jax.grad(CYCLE_NUISANCE_BIJECTOR[kind].forward))
        dx.extend(float(v) for v in dfwd(u[a : a + model.n_cycles]))
    dxdu = np.asarray(dx)
    jac_x = jac_u / dxdu[None, :]
    a = jac_x.T @ jac_x
    scale = 1.0 / np.sqrt(np.maximum(np.diag(a), 1e-300))
    c = a * scale[:, None] * scale[None, :]
    evals, evecs = np.linalg.eigh(c)
    cond = float(evals[-1] / max(evals[0], 1e-300))  # over all fitted quantities
    inv_c = (evecs / np.maximum(evals, evals[-1] * 1e-14)) @ evecs.T
    a_inv = inv_c * scale[:, None] * scale[None, :]
    if s.covariance == "gauss-newton":
        cov = s2 * a_inv
    else:  # cluster-robust (sandwich) over cycles
        meat = np.zeros_like(a)
        ofs = 0
        n_clusters = 0
        for gr in groups:
            cyc, n = gr.meas.shape
            for k in range(cyc):
                sl = slice(ofs + k * n, ofs + (k + 1) * n)
                gk = jac_x[sl].T @ r[sl]
                meat += np.outer(gk, gk)
                n_clusters += 1
            ofs += cyc * n
        corr_f = n_clusters / max(n_clusters - 1, 1)
        cov = corr_f * a_inv @ meat @ a_inv
    se_all = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ng = model.n_global
    se = se_all[:ng]
    corr = cov[:ng, :ng] / np.maximum(np.outer(se, se), 1e-300)
    per_cycle = {}
    for j, kind in enumerate(s.cycle_nuisance):
        a = ng + j * model.n_cycles
        fwd = CYCLE_NUISANCE_BIJECTOR[kind].forward
        per_cycle[kind] = dict(
            unit="s",
            values=[float(v) for v in np.asarray(fwd(u[a : a + model.n_cycles]))],
            stderr=[float(v) for v in se_all[a : a + model.n_cycles]],
        )

    values = np.asarray(
        [float(getattr(model.split(u)[0], n)) for n in phys_names]
        + [float(u[len(phys_names) + j]) * NUISANCE_SCALE[k] for j, (k, _) in enumerate(nuis_index)]
    )
    names = list(phys_names) + [f"nuisance.{sels[rr].label}.{k}" for k, rr in nuis_index]
    estimates = {}
    for i, n in enumerate(names):
        estimates[n] = ParamEstimate(
            value=float(values[i]), stderr=float(se[i]),
            ci95=(float(values[i] - Z95 * se[i]), float(values[i] + Z95 * se[i])),
        )

    warnings = []
    if cond > 1e10:
        warnings.append(
            f"J^T J is near-singular (condition number {cond:.3g} of its correlation form): "
            "some combination of the free parameters is not identifiable from these data"
        )
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > 0.95:
                warnings.append(
                    f"{names[i]} and {names[j]} are correlated {corr[i, j]:+.3f}: the data "
                    "do not tell them apart (fix one, or add operating points)"
                )
    for i, n in enumerate(phys_names):
        if se[i] > abs(values[i]):
            warnings.append(f"{n} is not identifiable from these data (standard error "
                            f"{se[i]:.3g} exceeds its value {values[i]:.3g})")
    if not converged:
        warnings.append(f"the fit did not converge ({reason}) in {iterations} iterations")

    # residual statistics (mm), overall and per recording
    rr_all = r[mask]
    per_rec = {}
    ofs = 0
    rec_of_sample = []
    for gr in groups:
        cyc, n = gr.meas.shape
        rec_of_sample.append(np.repeat(np.asarray(gr.rec), n))
        ofs += cyc * n
    rec_of_sample = np.concatenate(rec_of_sample)
    for k, sel in enumerate(sels):
        m = mask & (rec_of_sample == k)
        per_rec[sel.label] = dict(
            rmse_mm=float(np.sqrt(np.mean(r[m] ** 2))), cycles=len(sel.cycles),
            samples=int(m.sum()), op=sel.recording.op.as_dict(), source=sel.recording.source,
        )
    lag1 = float(np.corrcoef(rr_all[:-1], rr_all[1:])[0, 1]) if rr_all.size > 2 else float("nan")
    stats = dict(
        rmse_mm=float(np.sqrt(np.mean(rr_all**2))),
        mean_mm=float(np.mean(rr_all)),
        max_abs_mm=float(np.max(np.abs(rr_all))),
        sigma_mm=math.sqrt(s2),
        n_samples=n_obs,
        n_parameters=n_par,
        dof=dof,
        lag1_autocorrelation=lag1,
        per_recording=per_rec,
    )
    return FitResult(
        parameters={n: estimates[n] for n in phys_names},
        nuisance={n: estimates[n] for n in names[len(phys_names):]},
        cycle_nuisance=per_cycle,
        correlation=corr,
        names=names,
        converged=converged,
        reason=reason,
        iterations=iterations,
        history=history,
        residual_stats=stats,
        warnings=warnings,
        condition_number=cond,
        wall_time_s=wall,
        compile_time_s=t_compile,
        settings=dataclasses.asdict(s),
        selections=sels,
        params=model.split(u)[0],
        _model=model,
        _u=u,
        _raw_fn=lambda m, v: _FULL(m, v)[2:],
    )


def nuisance_psi(result: FitResult) -> dict:
    """Supply corrections in psi (for display)."""
    return {k: v.value / PSI for k, v in result.nuisance.items() if k.endswith(".supply")}
