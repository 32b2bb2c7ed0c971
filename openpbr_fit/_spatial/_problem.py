"""The spatially varying least-squares problem and its compiled kernels, one tile of texels at a time.

The residual of texel t is r_t(p_t, q) (its K samples' relative residuals, (K * 3,)): p_t its own unknowns, q
the shared ones.  Its Jacobian is [A_t | B_t] (with respect to p_t and q), so the normal equations of the whole
problem are block-diagonal in the texels (A_tᵀA_t), bordered by the shared parameters (A_tᵀB_t, Σ B_tᵀB_t).
The kernels here work on a tile of texels of one shape:

* :func:`texel_steps`: a number of Levenberg-Marquardt steps on every texel's p_t at fixed q, each texel with its
  own damping and its own convergence (a converged texel stops moving; the host compacts the texels still
  moving into full tiles between calls, :mod:`._solver`);
* :func:`bordered_terms`: each texel's share of the Schur complement of the texel blocks,
  S = Σ (B_tᵀB_t - B_tᵀA_t (A_tᵀA_t)⁻¹ A_tᵀB_t) and b = Σ (B_tᵀr_t - B_tᵀA_t (A_tᵀA_t)⁻¹ A_tᵀr_t), and the
  texels' sensitivities dp_t/dq = -(A_tᵀA_t)⁻¹ A_tᵀB_t;
* :func:`range_changes`: each texel's largest change of a residual when a parameter is moved across its range
  (the undetermined test, :mod:`._determined`).

Each kernel is a plain function (``*_of``) and its compiled form; :mod:`._devices` runs the plain ones on a share
of the tile per device.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp

from .._aot import cached_jit
from .._bsdf import Structure
from .._texels import texel_prediction
from ._params import TexelPartition

__all__ = ["TexelProblem", "TexelSteps", "Bordered", "texel_steps", "bordered_terms", "range_changes",
           "texel_steps_of", "bordered_terms_of", "range_changes_of", "JITTER"]

JITTER = 1e-9
"""Added to the diagonal of every texel block (relative to its trace) so that an undetermined direction (a
normal's slope where no light reaches) gives a finite, damped solve (at least 16 ulp of the dtype's precision in
the bordered terms)."""


class TexelProblem(eqx.Module):
    """The residuals of a tile of texels (a pytree; the structure and the partition's split are static)."""

    partition: TexelPartition
    structure: Structure = eqx.field(static=True)
    wo: jax.Array
    wi: jax.Array
    illuminance: jax.Array
    exposure: jax.Array
    observed: jax.Array
    weight: jax.Array
    p_lo: jax.Array
    p_hi: jax.Array
    prior_target: Optional[jax.Array] = None
    """(B, P) where a smoothness prior pulls each texel's values (:meth:`TexelPartition.texel_x`), or None."""
    prior_weight: Optional[jax.Array] = None
    """(B, P) the prior residual's weight per entry (:mod:`._smooth`)."""

    def residual(self, p, q, t):
        """Texel ``t``'s residuals (K * 3,) at its p (P,) and the shared q (Q,) (``t``: its row in the tile), and
        with a prior its P prior residuals after them."""
        values, normal = self.partition.texel_values(p, q)
        pred = texel_prediction(values, self.structure, self.wo[t], self.wi[t], self.illuminance[t],
                                self.exposure[t], normal)
        r = jnp.ravel((pred - self.observed[t]) * self.weight[t])
        if self.prior_target is None:
            return r
        return jnp.concatenate([r, self.prior_weight[t] * (self.partition.texel_x(p) - self.prior_target[t])])


class TexelSteps(NamedTuple):
    p: jax.Array
    damping: jax.Array
    cost: jax.Array
    converged: jax.Array


def _solve_damped(h, g, damping):
    """δ = -(H + λ (diag H + ε tr H / P)) ⁻¹ g for a batch of blocks (B, P, P)."""
    d = jnp.diagonal(h, axis1=-2, axis2=-1)
    scale = jnp.sum(d, axis=-1, keepdims=True) / d.shape[-1]
    a = h + jnp.eye(d.shape[-1], dtype=h.dtype) * (damping[:, None] * (d + 1e-6 * scale) + JITTER * scale
                                                   + jnp.finfo(h.dtype).tiny)[:, :, None]
    return -jnp.linalg.solve(a, g[..., None])[..., 0]


def texel_steps_of(problem: TexelProblem, p, q, damping, converged, steps, rtol: float) -> TexelSteps:
    """``steps`` (traced: 0 gives the costs at p from the same executable) Levenberg-Marquardt steps on every
    texel's p at fixed q (see the module).  A texel converges when an accepted step lowers its cost by less than
    ``rtol`` of it, or the Gauss-Newton model promises less (or its cost is 0); it then keeps its p."""
    rows = jnp.arange(p.shape[0])

    def res(pt, t):
        return problem.residual(pt, q, t)

    def lin(pt, t):
        r = res(pt, t)
        j = jax.jacfwd(res)(pt, t)
        return r, j

    def step(_, state):
        p, lam, conv = state
        r, j = jax.vmap(lin)(p, rows)
        cost = 0.5 * jnp.sum(r * r, axis=-1)
        h = jnp.einsum("bki,bkj->bij", j, j)
        g = jnp.einsum("bki,bk->bi", j, r)
        trial = jnp.clip(p + _solve_damped(h, g, lam), problem.p_lo, problem.p_hi)
        delta = trial - p
        predicted = -(jnp.sum(g * delta, -1) + 0.5 * jnp.einsum("bi,bij,bj->b", delta, h, delta))
        r_new = jax.vmap(res)(trial, rows)
        new = 0.5 * jnp.sum(r_new * r_new, axis=-1)
        ok = jnp.isfinite(new) & (new < cost) & ~conv
        # converged: an accepted step that gained less than rtol of the cost, or a Gauss-Newton model that
        # promises less than that (where float32 cannot tell the costs apart, every step would be rejected)
        small = ((cost - new) <= rtol * cost) | (predicted <= rtol * cost)
        conv = conv | (cost <= 0.0) | (ok & small) | (small & (lam <= 1e-2))
        p = jnp.where(ok[:, None], trial, p)
        lam = jnp.where(ok, jnp.maximum(lam / 3.0, 1e-7), jnp.minimum(lam * 4.0, 1e10))
        conv = conv | (lam >= 1e10)
        return p, lam, conv

    p, damping, converged = jax.lax.fori_loop(0, steps, step, (p, damping, converged))
    r = jax.vmap(res)(p, rows)
    return TexelSteps(p, damping, 0.5 * jnp.sum(r * r, axis=-1), converged)


class Bordered(NamedTuple):
    cost: jax.Array
    """½‖r_t‖² (B,)."""
    schur: jax.Array
    """This tile's share of S (Q, Q)."""
    gradient: jax.Array
    """This tile's share of b (Q,)."""
    sensitivity: jax.Array
    """dp_t/dq (B, P, Q)."""
    block_inverse: jax.Array
    """(A_tᵀA_t)⁻¹ (B, P, P) (with the jitter)."""
    shared_gradient: jax.Array
    """B_tᵀr_t (B, Q): each texel's gradient of its cost in q (the score of a shared parameter made a map)."""
    shared_curvature: jax.Array
    """diag(B_tᵀB_t - B_tᵀA_t (A_tᵀA_t)⁻¹ A_tᵀB_t) (B, Q): each texel's curvature in q given its own p_t."""
    block: jax.Array
    """A_tᵀA_t (B, P, P) (without the jitter)."""
    border: jax.Array
    """A_tᵀB_t (B, P, Q)."""
    texel_gradient: jax.Array
    """A_tᵀr_t (B, P)."""
    shared_block: jax.Array
    """This tile's share of Σ B_tᵀB_t (Q, Q)."""


def bordered_terms_of(problem: TexelProblem, p, q) -> Bordered:
    """Each texel's terms of the bordered normal equations at (p, q) (see the module)."""
    rows = jnp.arange(p.shape[0])
    n_p = p.shape[1]

    def res(x, t):
        return problem.residual(x[:n_p], x[n_p:], t)

    def lin(pt, t):
        x = jnp.concatenate([pt, q])
        return res(x, t), jax.jacfwd(res)(x, t)

    r, j = jax.vmap(lin)(p, rows)
    a, b = j[..., :n_p], j[..., n_p:]
    h = jnp.einsum("bki,bkj->bij", a, a)
    d = jnp.diagonal(h, axis1=-2, axis2=-1)
    scale = jnp.sum(d, axis=-1, keepdims=True) / max(n_p, 1)
    # (in float32 a jitter below its precision left a texel with fewer residuals than unknowns singular: its
    # inverse's infinities made S non-finite, and the shared steps stopped)
    jitter = max(JITTER, 16.0 * float(jnp.finfo(h.dtype).eps))
    hinv = jnp.linalg.inv(h + jnp.eye(n_p, dtype=h.dtype) * (jitter * scale + jnp.finfo(h.dtype).tiny)[:, :, None])
    c = jnp.einsum("bki,bkj->bij", a, b)  # A_tᵀB_t (B, P, Q)
    sens = -jnp.einsum("bij,bjq->biq", hinv, c)
    bb = jnp.einsum("bki,bkj->bij", b, b)
    reduced = bb + jnp.einsum("biq,bir->bqr", c, sens)  # B_tᵀB_t - C_tᵀ H⁻¹ C_t
    gq = jnp.einsum("bkq,bk->bq", b, r)
    gp = jnp.einsum("bki,bk->bi", a, r)
    grad = gq + jnp.einsum("biq,bi->bq", sens, gp)
    return Bordered(0.5 * jnp.sum(r * r, axis=-1), jnp.sum(reduced, axis=0), jnp.sum(grad, axis=0), sens, hinv,
                    gq, jnp.diagonal(reduced, axis1=-2, axis2=-1), h, c, gp, jnp.sum(bb, axis=0))


texel_steps = cached_jit(texel_steps_of)
bordered_terms = cached_jit(bordered_terms_of)


def range_changes_of(problem: TexelProblem, p, q, probes, masks):
    """Each texel's largest change of any of its residuals (B, J) when the entries ``masks[j]`` (J, P + Q) of
    its unknowns (p_t, q) are set to ``probes[j, k]`` (J, K, P + Q), the largest over the K probes."""
    rows = jnp.arange(p.shape[0])
    n_p = p.shape[1]

    def texel(pt, t):
        x = jnp.concatenate([pt, q])
        r0 = problem.residual(pt, q, t)

        def change(probe, mask):
            y = jnp.where(mask, probe, x)
            return jnp.max(jnp.abs(problem.residual(y[:n_p], y[n_p:], t) - r0))

        return jax.vmap(lambda pr, m: jnp.max(jax.vmap(change, in_axes=(0, None))(pr, m)))(probes, masks)

    return jax.vmap(texel)(p, rows)


range_changes = cached_jit(range_changes_of)
