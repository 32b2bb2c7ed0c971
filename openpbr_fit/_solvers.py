"""Least-squares solvers for the fit, as optimistix solvers.

:class:`NormalLevenbergMarquardt` is the default.  It is an ordinary optimistix
``AbstractLeastSquaresSolver`` (so ``optimistix.least_squares`` drives it, with its usual
``max_steps``, ``throw`` and result codes), built for what the fit needs (see
``shared/notes/solver-calibration.md`` for the measurements that motivated it):

* one dense forward-mode Jacobian ``J`` (``jax.jacfwd``) per *accepted* step — never on
  rejected ones — and the normal equations ``JᵀJ`` (P×P) and ``Jᵀr`` formed right away, behind
  an ``optimization_barrier`` so that XLA does not fuse the Jacobian into the products;
* Marquardt damping ``(JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr`` solved by Cholesky, with Nielsen's
  (1999) update of λ from the gain ratio ρ (actual / predicted decrease of the cost);
* a termination test that fits float32: stop on an accepted step whose relative cost
  decrease is below ``rtol`` *and* whose step is below ``atol + rtol·|y|`` (∞-norm), or when
  the gradient ``Jᵀr`` vanishes, or when λ has grown past ``lambda_max`` (no descent
  direction is left at this precision).

The stock optimistix solvers (``LevenbergMarquardt``, ``GaussNewton``, ``Dogleg``, and
``BFGS`` on ½‖r‖²) remain available by name through :func:`make_solver`.
"""

from __future__ import annotations

from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

SOLVERS = ("lm", "optx-lm", "gauss-newton", "dogleg", "bfgs")
"""Names accepted by :func:`make_solver` (and ``openpbr-fit fit --solver``)."""


class _LMState(eqx.Module):
    residual: Float[Array, " m"]
    cost: Float[Array, ""]
    jtj: Float[Array, "p p"]
    jtr: Float[Array, " p"]
    lam: Float[Array, ""]
    nu: Float[Array, ""]
    terminate: Bool[Array, ""]
    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    aux: Any


def _normal_equations(fn, y, args):
    """r, ½‖r‖², JᵀJ, Jᵀr and aux at y (r flattened to one vector), from one forward-mode pass.

    The residual and the dense Jacobian come out of the same vmapped ``jvp`` (the primal is
    shared), so the model is traced once for both.
    """

    def flat(y_):
        r, aux = fn(y_, args)
        return jnp.ravel(r), aux

    basis = jnp.eye(y.shape[0], dtype=y.dtype)
    (r, aux), jac_t = jax.vmap(lambda t: jax.jvp(flat, (y,), (t,)), out_axes=((None, None), 0))(basis)
    jac_t = jac_t[0]  # (p, m)
    jac_t, r = jax.lax.optimization_barrier((jac_t, r))
    jtj = jac_t @ jac_t.T
    jtr = jac_t @ r
    return r, 0.5 * jnp.sum(r * r), jtj, jtr, aux


def _normal_equations_chunked(fn, y, chunks: int, m: int):
    """:func:`_normal_equations` summed over ``chunks`` chunks of the residual (one ``lax.scan``).

    ``fn(y, i)`` gives the residuals of chunk ``i``, all chunks of one size; the full residual of
    length ``m`` is the chunks in order, where the last one may overlap the one before it (its
    overlapping part must then be 0, and is left out here).  Only one chunk's Jacobian exists at a time.
    """
    p = y.shape[0]

    def body(carry, i):
        jtj, jtr, cost = carry
        r_i, cost_i, jtj_i, jtr_i, aux_i = _normal_equations(fn, y, i)
        return (jtj + jtj_i, jtr + jtr_i, cost + cost_i), (r_i, aux_i)

    zero = (jnp.zeros((p, p), y.dtype), jnp.zeros((p,), y.dtype), jnp.zeros((), y.dtype))
    (jtj, jtr, cost), (rs, auxs) = jax.lax.scan(body, zero, jnp.arange(chunks))
    size = rs.shape[1]
    tail = m - (chunks - 1) * size  # the last chunk's entries that no other chunk holds
    r = jnp.concatenate([jnp.ravel(rs[:-1]), rs[-1, size - tail:]])
    aux = jax.tree_util.tree_map(lambda a: a[-1], auxs)
    return r, cost, jtj, jtr, aux


class NormalLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt on the normal equations with Cholesky (see the module docstring).

    ``y`` must be a 1-D array (the fit's unconstrained parameter vector).
    """

    rtol: float = 1e-6
    atol: float = 1e-8
    lambda_init: float = 1e-3
    lambda_max: float = 1e10
    gtol: float = 1e-12
    max_step: float = 2.0
    norm: Callable = optx.max_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        # Nothing is evaluated here: the first step evaluates at y itself (its step is 0 because
        # Jᵀr = 0, and it is accepted because the cost starts at +inf), so that the model and its
        # Jacobian are traced once, in ``step``.
        dtype = jax.tree_util.tree_leaves(f_struct)[0].dtype
        m = sum(int(np.prod(l.shape)) for l in jax.tree_util.tree_leaves(f_struct))
        p = y.shape[0]
        aux = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), aux_struct)
        return _LMState(
            residual=jnp.zeros((m,), dtype), cost=jnp.asarray(jnp.inf, dtype),
            jtj=jnp.zeros((p, p), dtype), jtr=jnp.zeros((p,), dtype),
            lam=jnp.asarray((options or {}).get("lambda_init", self.lambda_init), dtype), nu=jnp.asarray(2.0, dtype),
            terminate=jnp.array(False), num_steps=jnp.array(0), num_accepted=jnp.array(0), aux=aux,
        )

    def step(self, fn, y, args, options, state: _LMState, tags):
        dtype = state.cost.dtype
        p = y.shape[0]
        diag = jnp.diagonal(state.jtj)
        scale = jnp.maximum(diag, jnp.asarray(1e-12, dtype) * (1.0 + jnp.max(diag)))
        a = state.jtj + state.lam * jnp.diag(scale)
        rhs = state.jtr
        box = (options or {}).get("box")
        if box is not None:
            # active set: a coordinate on its box limit whose descent direction points outwards is held
            # there (its row and column of the system become the identity, its step 0)
            active = ((y <= box[0]) & (rhs > 0)) | ((y >= box[1]) & (rhs < 0))
            a = jnp.where(active[:, None] | active[None, :], jnp.zeros_like(a), a) + jnp.diag(
                jnp.where(active, jnp.ones_like(diag), jnp.zeros_like(diag)))
            rhs = jnp.where(active, jnp.zeros_like(rhs), rhs)
        chol = jnp.linalg.cholesky(a)
        chol_ok = jnp.all(jnp.isfinite(chol))
        chol = jnp.where(chol_ok, chol, jnp.eye(p, dtype=dtype))
        delta = -jax.scipy.linalg.cho_solve((chol, True), rhs)
        delta = jnp.where(chol_ok, delta, jnp.zeros_like(delta))
        # no coordinate moves by more than ``max_step`` per step: early long steps would otherwise throw
        # parameters onto their bounds (where the sigmoid's flat tail makes the Gauss-Newton step huge)
        delta = jnp.clip(delta, -self.max_step, self.max_step)
        if box is not None:  # projection of the rest onto the box
            y_try = jnp.clip(y + delta, box[0], box[1])
            delta = y_try - y
        else:
            y_try = y + delta
        first = ~jnp.isfinite(state.cost)
        # One forward-mode pass gives the trial residual and its Jacobian; on a rejected step the
        # Jacobian is wasted, which is rare with Nielsen's damping and keeps a single trace.
        chunks = (options or {}).get("chunks")
        if chunks is not None:  # the residual comes in chunks: (chunk_fn, count), chunk_fn(y, i) (see ``solve``)
            chunk_fn, count = chunks
            r_try, cost_try, jtj_try, jtr_try, aux_try = _normal_equations_chunked(
                lambda y_, i: (chunk_fn(y_, i), None), y_try, count, state.residual.shape[0])
        else:
            r_try, cost_try, jtj_try, jtr_try, aux_try = _normal_equations(fn, y_try, args)
        predicted = -(delta @ state.jtr) - 0.5 * (delta @ (state.jtj @ delta))
        actual = state.cost - cost_try
        rho = actual / jnp.where(predicted > 0, predicted, jnp.asarray(1.0, dtype))
        accept = first | (chol_ok & jnp.isfinite(cost_try) & (predicted > 0) & (rho > 1e-4))
        shrink = jnp.where(first, 1.0, jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3))
        pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        y_new = pick(y_try, y)
        r, cost, jtj, jtr = pick(r_try, state.residual), pick(cost_try, state.cost), pick(jtj_try, state.jtj), \
            pick(jtr_try, state.jtr)
        aux = jax.tree_util.tree_map(pick, aux_try, state.aux)
        lam = pick(state.lam * shrink, state.lam * state.nu)
        nu = pick(jnp.asarray(2.0, dtype), 2.0 * state.nu)
        # MINPACK-style: stop when an accepted step changed the cost by less than rtol (relative)
        # and the local model predicts no more than that either; or when the residual is at the
        # precision floor of the dtype; or when the gradient vanishes; or when damping ran away.
        rel_actual = jnp.abs(actual) <= self.rtol * state.cost
        rel_predicted = predicted <= self.rtol * state.cost
        converged = accept & ~first & rel_actual & rel_predicted
        eps = jnp.finfo(dtype).eps
        at_floor = cost <= 0.5 * r.shape[0] * (16.0 * eps) ** 2
        stalled = lam > self.lambda_max
        flat_gradient = self.norm(jtr) <= self.gtol * (1.0 + cost)
        state = _LMState(
            residual=r, cost=cost, jtj=jtj, jtr=jtr, lam=lam, nu=nu,
            terminate=converged | at_floor | stalled | flat_gradient,
            num_steps=state.num_steps + 1, num_accepted=state.num_accepted + jnp.where(accept, 1, 0), aux=aux,
        )
        return y_new, state, aux

    def terminate(self, fn, y, args, options, state: _LMState, tags):
        # ``options["step_budget"]`` (an integer array, so a traced value: changing it does not
        # recompile) stops the solve early, e.g. for the short runs that screen multi-starts.
        budget = (options or {}).get("step_budget")
        done = state.terminate if budget is None else state.terminate | (state.num_steps >= budget)
        return done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state: _LMState, tags, result):
        return y, aux, {"num_accepted": state.num_accepted, "cost": state.cost, "lambda": state.lam,
                        "jtj": state.jtj}


_RANK_SAFE = lx.AutoLinearSolver(well_posed=False)
"""Linear solver of the stock Gauss-Newton and Dogleg steps: SVD least squares (the default QR needs full
rank, and a saturated sigmoid's column of J is exactly 0 in float32: the step is then non-finite)."""


def make_solver(name: str = "lm", rtol: float = 1e-6, atol: float = 1e-8):
    """A solver by name: ``lm`` (:class:`NormalLevenbergMarquardt`), ``optx-lm``, ``gauss-newton``,
    ``dogleg`` (least squares) or ``bfgs`` (a minimiser of ½‖r‖²; :func:`solve` wraps it)."""
    if name == "lm":
        return NormalLevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "optx-lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss-newton":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=_RANK_SAFE)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=_RANK_SAFE)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"unknown solver {name!r}; allowed: {', '.join(SOLVERS)}")


def solve(residual_fn, y0, args=None, solver: str = "lm", max_steps: int = 200, rtol: float = 1e-6,
          atol: float = 1e-8, step_budget=None, lambda_init=None, box=None, chunks=None):
    """Minimise ½‖residual_fn(y, args)‖² from y0 with the named solver; returns the optimistix Solution.

    ``residual_fn(y, args) -> r`` (any shape).  Does not raise when the solver fails; inspect
    ``solution.result`` (``optimistix.RESULTS.successful`` or not).  ``lm`` only, both may be traced
    values (changing them does not recompile): ``step_budget`` ends the solve after that many steps,
    below ``max_steps``; ``lambda_init`` replaces the solver's initial damping; ``box = (lo, hi)``
    keeps every iterate within those limits (projected steps); ``chunks = (chunk_fn, count)`` sums the
    normal equations over ``count`` (a Python int) chunks of the residual, ``chunk_fn(y, i)`` giving
    chunk ``i`` of ``residual_fn(y, args)`` (the chunks in order; see ``_normal_equations_chunked``).
    """
    opt = make_solver(solver, rtol=rtol, atol=atol)
    if isinstance(opt, optx.AbstractMinimiser):
        def objective(y, a):
            r = jnp.ravel(residual_fn(y, a))
            return 0.5 * jnp.sum(r * r)

        return optx.minimise(objective, opt, y0, args, max_steps=max_steps, throw=False)
    options = None
    if solver == "lm":
        options = {k: v for k, v in (("step_budget", step_budget), ("lambda_init", lambda_init), ("box", box),
                                     ("chunks", chunks)) if v is not None}
    return optx.least_squares(residual_fn, opt, y0, args, options, max_steps=max_steps, throw=False)

