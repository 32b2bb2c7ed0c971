"""Least-squares solvers for the fit, as optimistix solvers.

:class:`NormalLevenbergMarquardt` is the default.  It is an ordinary optimistix
``AbstractLeastSquaresSolver`` (so ``optimistix.least_squares`` drives it, with its usual
``max_steps``, ``throw`` and result codes), built for what the fit needs (see
``shared/notes/solver-calibration.md`` for the measurements that motivated it):

* one dense forward-mode Jacobian ``J`` (a vmapped ``jax.jvp``) per trial point, with the residual
  from the same pass, and the normal equations ``JᵀJ`` (P×P) and ``Jᵀr`` formed right away, behind
  an ``optimization_barrier`` so that XLA does not fuse the Jacobian into the products (on a
  rejected step that Jacobian is wasted: rare with Nielsen's damping, and the model is traced once);
* Marquardt damping ``(JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr`` solved by Cholesky, with Nielsen's
  (1999) update of λ from the gain ratio ρ (actual / predicted decrease of the cost);
* a termination test that fits float32: stop on an accepted step whose relative cost
  decrease is below ``rtol`` and whose predicted decrease is below that too, or when the cost
  reaches the dtype's precision floor, or when the gradient
  ``Jᵀr`` vanishes, or when λ has grown past ``lambda_max`` (no descent direction is left at this
  precision).

The solution's ``stats`` hold the last accepted point's cost, ``JᵀJ``, ``Jᵀr``, damping and residual
vector (flattened; the fit's structure search tests it for spatial whiteness).

Its arithmetic is a pair of pure functions (:func:`lm_proposal`, :func:`lm_judgement`), which
:func:`solve_summed` also drives from the host for normal equations summed over sample chunks.

The stock optimistix solvers (``LevenbergMarquardt``, ``GaussNewton``, ``Dogleg``, and
``BFGS`` on ½‖r‖²) remain available by name through :func:`make_solver`.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._aot import cached_jit, device_array

SOLVERS = ("lm", "optx-lm", "gauss-newton", "dogleg", "bfgs")
"""Names accepted by :func:`make_solver` (and ``openpbr-fit fit --solver``)."""


class _LMState(eqx.Module):
    cost: Float[Array, ""]
    jtj: Float[Array, "p p"]
    jtr: Float[Array, " p"]
    lam: Float[Array, ""]
    nu: Float[Array, ""]
    terminate: Bool[Array, ""]
    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    residual: Float[Array, " m"]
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


DIAG_FLOOR = 1e-12
"""Marquardt's scaling diag(JᵀJ) is floored at this fraction of its largest entry (plus one)."""


# The LM's arithmetic, as pure functions of the normal equations: the traced solver below and the
# host-driven :func:`solve_summed` (normal equations summed over sample chunks) both use them.

def lm_proposal(y, jtj, jtr, lam, box, max_step: float, diag_floor: float = DIAG_FLOOR):
    """The damped step from y: ``(JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr`` by Cholesky, each coordinate clipped to
    ``±max_step``; with ``box = (lo, hi)`` an active set holds the coordinates on a limit whose descent
    points outwards, and the rest is projected onto the box.  Returns (δ, y + δ, Cholesky succeeded)."""
    dtype, p = jtj.dtype, y.shape[0]
    diag = jnp.diagonal(jtj)
    scale = jnp.maximum(diag, jnp.asarray(diag_floor, dtype) * (1.0 + jnp.max(diag)))
    a = jtj + lam * jnp.diag(scale)
    rhs = jtr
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
    delta = jnp.clip(delta, -max_step, max_step)
    if box is not None:  # projection of the rest onto the box
        y_try = jnp.clip(y + delta, box[0], box[1])
        delta = y_try - y
    else:
        y_try = y + delta
    return delta, y_try, chol_ok


def lm_judgement(first, chol_ok, delta, cost, jtj, jtr, cost_try, jtr_try, lam, nu, m: int, *,
                 rtol: float, gtol: float, lambda_max: float, norm: Callable = optx.max_norm):
    """Accept or reject the trial point of :func:`lm_proposal`, and update the damping (Nielsen 1999: from
    the gain ratio ρ of actual to predicted decrease).  ``first``: the start point's own evaluation (always
    accepted); ``m``: residual entries.  Returns (accept, λ, ν, terminate), where terminate means:

    * MINPACK-style, an accepted step changed the cost by less than ``rtol`` (relative) and the local model
      predicts no more than that either; or
    * the cost is at the dtype's precision floor (½·m·(16 eps)²); or
    * the gradient Jᵀr vanishes; or the damping ran away past ``lambda_max`` (no descent direction is left).
    """
    dtype = jtj.dtype
    predicted = -(delta @ jtr) - 0.5 * (delta @ (jtj @ delta))
    actual = cost - cost_try
    rho = actual / jnp.where(predicted > 0, predicted, jnp.asarray(1.0, dtype))
    accept = first | (chol_ok & jnp.isfinite(cost_try) & (predicted > 0) & (rho > 1e-4))
    shrink = jnp.where(first, 1.0, jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3))
    lam_new = jnp.where(accept, lam * shrink, lam * nu)
    nu_new = jnp.where(accept, jnp.asarray(2.0, dtype), 2.0 * nu)
    rel_actual = jnp.abs(actual) <= rtol * cost
    rel_predicted = predicted <= rtol * cost
    converged = accept & ~first & rel_actual & rel_predicted
    cost_new = jnp.where(accept, cost_try, cost)
    jtr_new = jnp.where(accept, jtr_try, jtr)
    eps = jnp.finfo(dtype).eps
    at_floor = cost_new <= 0.5 * m * (16.0 * eps) ** 2
    stalled = lam_new > lambda_max
    flat_gradient = norm(jtr_new) <= gtol * (1.0 + cost_new)
    return accept, lam_new, nu_new, converged | at_floor | stalled | flat_gradient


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
        p = y.shape[0]
        m = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(f_struct))
        aux = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), aux_struct)
        return _LMState(
            cost=jnp.asarray(jnp.inf, dtype), jtj=jnp.zeros((p, p), dtype), jtr=jnp.zeros((p,), dtype),
            lam=jnp.asarray((options or {}).get("lambda_init", self.lambda_init), dtype), nu=jnp.asarray(2.0, dtype),
            terminate=jnp.array(False), num_steps=jnp.array(0), num_accepted=jnp.array(0),
            residual=jnp.zeros((m,), dtype), aux=aux,
        )

    def step(self, fn, y, args, options, state: _LMState, tags):
        options = options or {}
        delta, y_try, chol_ok = lm_proposal(y, state.jtj, state.jtr, state.lam, options.get("box"), self.max_step)
        first = ~jnp.isfinite(state.cost)
        # the first step evaluates at y itself, even outside the box: a one-step run is an evaluation at any u
        # (the fit's released parameters are evaluated beyond the box its compiled solves were built with)
        delta, y_try = jnp.where(first, jnp.zeros_like(delta), delta), jnp.where(first, y, y_try)
        # One forward-mode pass gives the trial residual and its Jacobian; on a rejected step the
        # Jacobian is wasted, which is rare with Nielsen's damping and keeps a single trace.
        r_try, cost_try, jtj_try, jtr_try, aux_try = _normal_equations(fn, y_try, args)
        accept, lam, nu, terminate = lm_judgement(
            first, chol_ok, delta, state.cost, state.jtj, state.jtr, cost_try, jtr_try, state.lam, state.nu,
            r_try.shape[0], rtol=self.rtol, gtol=self.gtol, lambda_max=self.lambda_max,
            norm=self.norm)
        pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        state = _LMState(
            cost=pick(cost_try, state.cost), jtj=pick(jtj_try, state.jtj), jtr=pick(jtr_try, state.jtr), lam=lam,
            nu=nu, terminate=terminate, num_steps=state.num_steps + 1,
            num_accepted=state.num_accepted + jnp.where(accept, 1, 0), residual=pick(r_try, state.residual),
            aux=jax.tree_util.tree_map(pick, aux_try, state.aux),
        )
        return pick(y_try, y), state, state.aux

    def terminate(self, fn, y, args, options, state: _LMState, tags):
        # ``options["step_budget"]`` (an integer array, so a traced value: changing it does not
        # recompile) stops the solve early, e.g. for the short runs that screen multi-starts.
        budget = (options or {}).get("step_budget")
        done = state.terminate if budget is None else state.terminate | (state.num_steps >= budget)
        return done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state: _LMState, tags, result):
        return y, aux, {"num_accepted": state.num_accepted, "cost": state.cost, "lambda": state.lam,
                        "jtj": state.jtj, "jtr": state.jtr, "residual": state.residual}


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
          atol: float = 1e-8, step_budget=None, lambda_init=None, box=None):
    """Minimise ½‖residual_fn(y, args)‖² from y0 with the named solver; returns the optimistix Solution.

    ``residual_fn(y, args) -> r`` (any shape).  Does not raise when the solver fails; inspect
    ``solution.result`` (``optimistix.RESULTS.successful`` or not).  ``lm`` only, both may be traced
    values (changing them does not recompile): ``step_budget`` ends the solve after that many steps,
    below ``max_steps``; ``lambda_init`` replaces the solver's initial damping; ``box = (lo, hi)``
    keeps every iterate within those limits (projected steps).
    """
    opt = make_solver(solver, rtol=rtol, atol=atol)
    if isinstance(opt, optx.AbstractMinimiser):
        def objective(y, a):
            r = jnp.ravel(residual_fn(y, a))
            return 0.5 * jnp.sum(r * r)

        return optx.minimise(objective, opt, y0, args, max_steps=max_steps, throw=False)
    options = None
    if solver == "lm":
        options = {k: v for k, v in (("step_budget", step_budget), ("lambda_init", lambda_init), ("box", box))
                   if v is not None}
    return optx.least_squares(residual_fn, opt, y0, args, options, max_steps=max_steps, throw=False)


@cached_jit(light=True)
def _proposal(y, jtj, jtr, lam, box, max_step: float, diag_floor: float):
    return lm_proposal(y, jtj, jtr, lam, box, max_step, diag_floor)


@cached_jit(light=True)
def _judgement(first, chol_ok, delta, cost, jtj, jtr, cost_try, jtr_try, lam, nu, m,
               rtol: float, gtol: float, lambda_max: float):
    return lm_judgement(first, chol_ok, delta, cost, jtj, jtr, cost_try, jtr_try, lam, nu, m,
                        rtol=rtol, gtol=gtol, lambda_max=lambda_max)


def prepare_summed(y0, *, rtol: Optional[float] = None, box=None, diag_floor: float = DIAG_FLOOR,
                   solver: NormalLevenbergMarquardt = NormalLevenbergMarquardt()) -> None:
    """Builds (see ``CachedJit.prepare``) the two compiled steps that :func:`solve_summed` with these
    arguments and y0's shape and dtype will call, without running them: e.g. in a thread while the solve's
    normal equations are still being fitted elsewhere."""
    dtype, p = y0.dtype, y0.shape[0]
    scalar, vector = device_array(0.0, dtype), device_array(np.zeros((p,)), dtype)
    square, flag = device_array(np.zeros((p, p)), dtype), device_array(True)
    _proposal.prepare(y0, square, vector, scalar, box, solver.max_step, diag_floor)
    _judgement.prepare(flag, flag, vector, scalar, square, vector, scalar, vector, scalar, scalar, scalar,
                       solver.rtol if rtol is None else rtol, solver.gtol, solver.lambda_max)


def solve_summed(normal: Callable, y0, m: int, *, steps: int, rtol: Optional[float] = None, lambda_init: float = 1e-3,
                 box=None, progress: Optional[Callable[[int, float], None]] = None,
                 diag_floor: float = DIAG_FLOOR, solver: NormalLevenbergMarquardt = NormalLevenbergMarquardt(),
                 at_y0=None, stop_cost: Optional[float] = None):
    """:class:`NormalLevenbergMarquardt`, driven from the host, for normal equations that come from
    ``normal(y) -> (½‖r‖², JᵀJ, Jᵀr)`` -- e.g. summed over chunks of samples, each chunk evaluated by
    one compiled function of a fixed shape (so that any number of samples reuses it, and only one
    chunk's Jacobian exists at a time).  The arithmetic is the solver's own (:func:`lm_proposal`,
    :func:`lm_judgement`), step for step: the first step evaluates at y0.  ``m``: residual entries;
    ``progress(step, cost)`` is called after every step; ``rtol`` None: the solver's; ``at_y0``: ``normal(y0)``
    when the caller has it already (the first step's evaluation, at y0 itself, is then not repeated);
    ``stop_cost``: the solve also stops (converged) once an accepted point's cost is at or below it.

    Returns (y, cost, converged, steps, JᵀJ, Jᵀr, λ); converged: stopped on the solver's own tests, or at
    ``stop_cost``, within ``steps`` steps.
    """
    dtype = y0.dtype
    y = y0
    p = y0.shape[0]
    # host values go to the compiled steps through device_array (no eager XLA calls in the loop)
    cost = device_array(np.inf, dtype)
    jtj, jtr = device_array(np.zeros((p, p)), dtype), device_array(np.zeros((p,)), dtype)
    lam, nu = device_array(lambda_init, dtype), device_array(2.0, dtype)
    m_arr = device_array(m, dtype)
    done, n = False, 0
    while not done and n < steps:
        first = device_array(n == 0)
        delta, y_try, chol_ok = _proposal(y, jtj, jtr, lam, box, solver.max_step, diag_floor)
        if n == 0:  # the first step is an evaluation at y0 itself, as in the compiled solver
            delta, y_try = jnp.zeros_like(delta), y
        known = (at_y0 if n == 0 and at_y0 is not None and np.array_equal(np.asarray(y_try), np.asarray(y0))
                 else None)
        cost_try, jtj_try, jtr_try = (device_array(x, dtype) for x in (known if known is not None else normal(y_try)))
        accept, lam, nu, terminate = _judgement(first, chol_ok, delta, cost, jtj, jtr, cost_try, jtr_try, lam, nu,
                                                m_arr, solver.rtol if rtol is None else rtol, solver.gtol,
                                                solver.lambda_max)
        if bool(accept):
            y, cost, jtj, jtr = y_try, cost_try, jtj_try, jtr_try
        n += 1
        done = bool(terminate) or (stop_cost is not None and float(cost) <= stop_cost)
        if progress is not None:
            progress(n, float(cost))
    return y, float(cost), done and bool(np.isfinite(float(cost))), n, jtj, jtr, float(lam)
