"""The least-squares problem of one structure, and its compiled kernels.

Three residuals share a floor per RGB channel, floor_c = w * mean_s |observed_c| + 1e-6 (:func:`weights`).
*Relative* (``residual="relative"``)::

    e = (predicted - observed) / (|observed| + floor_c)

per sample and channel, so that a highlight 1000x brighter than the diffuse floor weighs
no more than it, while near-black pixels cannot dominate either.  ``w`` is the fit's ``weight_floor`` (1 % by
default); a larger one weighs the dim values less.  Or *log-compressed* with the same floor (``residual="log"``,
:func:`residual_of`): ln(predicted + floor_c) - ln(observed + floor_c), which equals the relative residual to
first order, and which costs as much for overshooting a highlight by a factor as for missing it by that factor
(the relative residual costs at most 1 for missing it, and without bound for overshooting).  Or *mixed*
(``residual="mixed"``, the default for tables): the square root of a weighted mean of the two squares,
:data:`MIXED_SHARE` of the relative one's, so that the fit minimises a blend of both costs and is judged well in
both metrics (``docs/fitting.md`` has the measurements that chose it and its share: on measured tables the
relative fit missed highlights, the log fit overshot the dim values).

A :class:`Problem` is a pytree of one structure's samples and partition.  :class:`Chunks` cuts every sample
into chunks of one shape (the search subset's), so that the kernels compiled for the search serve every
sample of any capture: the same shapes, the same executables (in memory and on disk, :mod:`openpbr_fit._aot`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _threads
from .._aot import cached_jit, device_array
from .._bsdf import Structure
from .._model import predict
from .._parameters import PARAMETERS
from .._reparam import Partition
from .._solvers import _normal_equations, solve

__all__ = ["RESIDUALS", "MIXED_SHARE", "FLOOR_COLUMN", "floor_columns", "Problem", "Chunks", "Step", "floors",
           "weights", "residual_of", "as_dtype_values", "NO_PARTITION", "lm_run", "curvature", "prediction",
           "packed", "unpacked", "dx_du", "summed_curvature", "summed_normal_equations", "residual_weighted",
           "normal_equations"]


RESIDUALS = ("auto", "mixed", "relative", "log")
"""The residuals a fit can minimise (see the module); ``auto``: mixed for tables and MERL files, relative for
captures (:func:`openpbr_fit._fit._data.resolved`)."""


MIXED_SHARE = 0.5
"""The relative residual's share of the mixed residual's square (the log residual has the rest).  Other shares
trade one metric for the other on measured tables without a share that serves them all (``docs/fitting.md``)."""

FLOOR_COLUMN = {"relative": None, "log": "shift", "mixed": "blend"}  # ("auto" is resolved first)
"""The problem's column that holds the floors of each residual (none for relative residuals)."""


def floors(observed: np.ndarray, share: float) -> np.ndarray:
    """Every channel's floor share * mean |observed| + 1e-6, broadcast to ``observed``'s shape."""
    return np.broadcast_to(share * np.mean(np.abs(observed), axis=0) + 1e-6, observed.shape)


def floor_columns(floors_of: np.ndarray, residual: str) -> Dict[str, np.ndarray]:
    """The problem's column of the channels' floors (N, 3) that ``residual`` needs (none for relative ones)."""
    column = FLOOR_COLUMN[residual]
    return {} if column is None else {column: np.ascontiguousarray(floors_of)}


def weights(observed: np.ndarray, share: float) -> np.ndarray:
    """Every value's residual weight 1 / (|observed| + share * its channel's mean |observed| + 1e-6)."""
    return 1.0 / (np.abs(observed) + floors(observed, share))


def residual_of(pred, observed, weight, shift=None, blend=None):
    """The residual of predicted values (numpy or jax): relative, ``(pred - observed) * weight``; or, with the
    channels' floors ``shift``, log-compressed, ``ln(pred+ + shift) - ln(observed+ + shift)`` (x+ = max(x, 0)),
    times ``weight * (|observed| + shift)`` (1, or 0 for a sample that a chunk masks), which equals the relative
    residual to first order: the two agree on a good fit, and the log residual stays bounded over a highlight
    the model overshoots.  With the floors ``blend`` instead: the mixed residual ``l sqrt(1 - m + m (e/l)^2)``
    of the log residual l and the relative one e = exp(l) - 1 (both of the floored values), m =
    :data:`MIXED_SHARE`, whose square is ``m e^2 + (1 - m) l^2``; it too equals the relative residual to first
    order."""
    if shift is None and blend is None:
        return (pred - observed) * weight
    xp = jnp if isinstance(pred, jax.Array) else np
    s = shift if shift is not None else blend
    scale = weight * (xp.abs(observed) + s)
    log = xp.log(xp.maximum(pred, 0.0) + s) - xp.log(xp.maximum(observed, 0.0) + s)
    if blend is None:
        return scale * log
    small = xp.abs(log) < 1e-3
    safe = xp.where(small, 1.0, log)
    ratio = xp.where(small, 1.0 + 0.5 * log, xp.expm1(xp.minimum(safe, 30.0)) / safe)  # e / l, 1 at l = 0
    return scale * log * xp.sqrt((1.0 - MIXED_SHARE) + MIXED_SHARE * ratio * ratio)


def as_dtype_values(values: Mapping[str, Any], dtype) -> Dict[str, Any]:
    """Parameter values as device arrays of ``dtype`` (booleans stay Python bools), converted on the host (an
    eager jnp conversion compiles an XLA call per process)."""
    return {k: (bool(x) if PARAMETERS[k].type == "boolean" else device_array(x, dtype)) for k, x in values.items()}


@dataclass(frozen=True)
class _SampleView:
    wo: Any
    wi: Any
    illuminance: Any
    exposure: Any


class Problem(eqx.Module):
    """Weighted residuals of one structure over one set of samples (a pytree; the structure is static).

    ``problem(u)`` is the (N, 3) residual at the unconstrained vector u of ``partition``; ``predict(values)``
    the model's values at parameter values."""

    partition: Partition
    structure: Structure = eqx.field(static=True)
    wo: jax.Array
    wi: jax.Array
    illuminance: jax.Array
    exposure: jax.Array
    observed: jax.Array
    weight: jax.Array
    shift: Optional[jax.Array] = None
    """The channels' floors (N, 3) for log-compressed residuals; None: relative residuals."""
    blend: Optional[jax.Array] = None
    """The channels' floors (N, 3) for mixed residuals (see :func:`residual_of`); None: not those."""

    def values(self, u):
        return self.partition.unpack(u)

    def predict(self, values):
        _threads.check_cancelled()  # (called while tracing: a build that is no longer wanted stops here)
        return predict(_SampleView(self.wo, self.wi, self.illuminance, self.exposure), values, self.structure)

    def __call__(self, u, args=None):
        """Weighted residuals (N, 3) (see :func:`residual_of`)."""
        return residual_of(self.predict(self.values(u)), self.observed, self.weight, self.shift, self.blend)


_ARRAYS = ("wo", "wi", "illuminance", "exposure", "observed", "weight", "shift", "blend")

NO_PARTITION = Partition((), {})
"""The partition of every problem given to :func:`prediction`, which does not use it: one executable per
structure and shape then serves the film's grid and the results, whatever their partitions."""


class Chunks:
    """Every sample, as chunks of one size (the search subset's): chunk i holds samples
    [i·size, (i+1)·size), the last one the last ``size`` samples, with weight 0 on those the chunk before
    it already holds.  ``arrays``: ``wo, wi, illuminance, exposure, observed, weight`` of every sample;
    ``host(a)``: a host array as a device array of the fit's dtype; ``pad``: fewer samples than ``size`` make one
    chunk of that size all the same (padded with copies at weight 0), so that they reuse the executables of that
    shape."""

    def __init__(self, arrays: Mapping[str, np.ndarray], size: int, host: Callable, pad: bool = False):
        n = len(arrays["observed"])
        if pad and n < size:  # one chunk of exactly ``size``: the samples, then copies of them at weight 0
            take = np.arange(size) % n
            arrays = {k: np.asarray(a)[take] for k, a in arrays.items()}
            arrays["weight"] = np.where((np.arange(size) < n)[:, None], arrays["weight"], 0.0)
        self.n_samples = n
        n = len(arrays["observed"])
        self.n, self.size = n, min(size, n)
        self.starts = list(range(0, n - self.size, self.size)) + [n - self.size]
        self.data = []
        for i, s0 in enumerate(self.starts):
            chunk = {k: a[s0:s0 + self.size] for k, a in arrays.items()}
            if i and s0 < i * self.size:  # the last chunk overlaps the one before it
                fresh = (s0 + np.arange(self.size)) >= i * self.size
                chunk["weight"] = np.where(fresh[:, None], chunk["weight"], 0.0)
            self.data.append({k: host(a) for k, a in chunk.items()})

    @classmethod
    def of(cls, problem: Problem, size: int) -> "Chunks":
        """The samples of ``problem`` in chunks of ``size`` (its arrays' dtype)."""
        dtype = problem.observed.dtype
        arrays = {k: np.asarray(getattr(problem, k)) for k in _ARRAYS if getattr(problem, k) is not None}
        return cls(arrays, size, lambda a: device_array(a, dtype))

    def problems(self, partition: Partition, structure: Structure) -> List[Problem]:
        return [Problem(partition, structure, **d) for d in self.data]

    def join(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        """Per-chunk rows (size, ...) back to the samples' order (n, ...)."""
        last = parts[-1][(len(self.starts) - 1) * self.size - self.starts[-1]:]
        return np.concatenate([np.asarray(p) for p in parts[:-1]] + [np.asarray(last)], axis=0)[:self.n_samples]

    def predict(self, structure: Structure, values) -> np.ndarray:
        """The model's values of every sample (n, 3) at ``values`` (every parameter's)."""
        outs = [prediction(p, values) for p in self.problems(NO_PARTITION, structure)]  # dispatched, then read
        return self.join([np.asarray(o, dtype=float) for o in outs])

    def curvature(self, partition: Partition, structure: Structure, u):
        """½‖r‖², JᵀJ and Jᵀr at u over every sample (summed over the chunks), and each chunk's residuals
        (size, 3)."""
        return summed_curvature(self.problems(partition, structure), u)


class Step(NamedTuple):
    """What one compiled solve (:func:`lm_run`) returns."""

    u: Any
    cost: Any
    result: Any
    steps: Any
    jtj: Any
    """JᵀJ at u (``lm`` only, else None)."""
    damping: Any
    jtr: Any
    """Jᵀr at u (``lm`` only, else None)."""
    residual: Any
    """The residual vector at u, flattened."""


@cached_jit
def lm_run(problem: Problem, u0, budget, damping, solver: str, max_steps: int, rtol: float, atol: float) -> Step:
    """One solve of at most ``budget`` steps (a traced integer: ``lm`` only; the others run to
    ``max_steps``) from the initial damping ``damping`` (traced; ``lm`` only).
    With ``budget`` 1 the ``lm`` solve only evaluates ½‖r‖², JᵀJ and Jᵀr at u0 (its first step), which
    the fit's refine uses to sum the normal equations of any number of samples over chunks of one
    shape (the same executable as the search's)."""
    sol = solve(problem, u0, solver=solver, max_steps=max_steps, rtol=rtol, atol=atol, step_budget=budget,
                lambda_init=damping, box=problem.partition.box(u0.dtype))
    if solver == "lm":  # the solver's own state holds the cost, JᵀJ and damping of its last accepted point
        st = sol.stats
        return Step(sol.value, st["cost"], sol.result, st["num_steps"], st["jtj"], st["lambda"], st["jtr"],
                    st["residual"])
    r = jnp.ravel(problem(sol.value))
    return Step(sol.value, 0.5 * jnp.sum(r * r), sol.result, sol.stats["num_steps"], None, damping, None, r)


@cached_jit
def curvature(problem: Problem, u):
    """(½‖r‖², JᵀJ, Jᵀr, r) at u."""
    r, cost, jtj, jtr, _ = _normal_equations(lambda y, a: (problem(y), None), u, None)
    return cost, jtj, jtr, r


@cached_jit
def prediction(problem: Problem, values):
    """The model's values of ``problem``'s samples (N, 3); call it on a problem with :data:`NO_PARTITION`."""
    return problem.predict(values)


@cached_jit(light=True)
def packed(partition: Partition, values, dtype: str):
    """``partition.pack`` compiled (host-side eager calls would compile each primitive anew per process)."""
    return partition.pack(values, dtype=jnp.dtype(dtype))


@cached_jit(light=True)
def unpacked(partition: Partition, u):
    return partition.unpack(u)


@cached_jit(light=True)
def dx_du(partition: Partition, u):
    """The diagonal of d(parameter values)/du (each entry of u maps to one value)."""
    def flat(y):
        v = partition.unpack(y)
        return jnp.concatenate([jnp.ravel(jnp.asarray(v[n])) for n in partition.free])
    return jnp.diag(jax.jacfwd(flat)(u))


def summed_curvature(problems: Sequence[Problem], u):
    """(½‖r‖², JᵀJ, Jᵀr) at u summed over ``problems`` by :func:`curvature`, and each one's residuals (size, 3)."""
    outs = [curvature(p, u) for p in problems]  # all dispatched, then read
    return (sum(float(o[0]) for o in outs),) + tuple(
        np.sum([np.asarray(o[j], dtype=float) for o in outs], axis=0) for j in (1, 2)) + (
        [np.asarray(o[3], dtype=float).reshape(-1, 3) for o in outs],)


def residual_weighted(problems: Sequence[Problem], residuals: Sequence[np.ndarray], host: Callable) -> List[Problem]:
    """The problems with each residual's weight multiplied by |r| (its value at the fitted u): their JᵀJ is
    Jᵀdiag(r²)J, the middle of the sandwich covariance, from the same compiled functions (the weights are data)."""
    return [eqx.tree_at(lambda q: q.weight, p, host(np.asarray(p.weight, dtype=float) * np.abs(r)))
            for p, r in zip(problems, residuals)]


def summed_normal_equations(problems: Sequence[Problem], u, solver: str, max_steps: int, rtol: float,
                            atol: float, residuals: bool = False):
    """(½‖r‖², JᵀJ, Jᵀr) at u summed over ``problems`` (chunks of one shape), each from :func:`lm_run` with a
    budget of one step: the same executable as the search's solve of that shape (``lm``).  ``residuals``:
    also the list of every chunk's residuals (size, 3); otherwise they are dropped as they come."""
    one, lam0 = device_array(1, np.int32), device_array(1e-3, u.dtype)

    def run(p):
        out = lm_run(p, u, one, lam0, solver, max_steps, rtol, atol)
        return out if residuals else out._replace(residual=None)

    outs = [run(p) for p in problems]  # all dispatched, then read
    summed = (sum(float(o.cost) for o in outs), np.sum([np.asarray(o.jtj, dtype=float) for o in outs], axis=0),
              np.sum([np.asarray(o.jtr, dtype=float) for o in outs], axis=0))
    if not residuals:
        return summed
    return summed + ([np.asarray(o.residual, dtype=float).reshape(-1, 3) for o in outs],)


def normal_equations(problems: Sequence[Problem], u, max_steps: int = 100, rtol: float = 1e-5, atol: float = 1e-6):
    """(½‖r‖², JᵀJ, Jᵀr) at u summed over ``problems`` (e.g. ``Chunks.of(problem, size).problems(...)``), as the
    fit's refine sums them: each from the ``lm`` solve compiled for its shape (the defaults: a float32 fit's)."""
    return summed_normal_equations(problems, u, "lm", max_steps, rtol, atol)
