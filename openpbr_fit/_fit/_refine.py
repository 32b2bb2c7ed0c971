"""After the search: the chosen structure refined on every sample, and polished in float64 where float32 cannot
resolve it.

The refine's normal equations are summed over chunks of the search subset's shape, each from the search's own
compiled solve, and its LM steps are taken on the host (:func:`openpbr_fit._solvers.solve_summed`); the stock
solvers take one residual function of every sample instead.  The functions the results need (the prediction of
a chunk, dx/du, the values at u, the refine's two compiled steps) are built beside the refine, or earlier, as
soon as a candidate looks chosen (:class:`ResultKernels`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Any, Callable, List, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _threads
from .._aot import device_array
from .._bsdf import Structure
from .._reparam import Partition
from .._solvers import prepare_summed, solve_summed
from ._config import FitConfig
from ._data import FitData, FitOptions
from ._problem import (NO_PARTITION, Chunks, as_dtype_values, dx_du, prediction, residual_weighted, summed_curvature,
                       summed_normal_equations, unpacked)
from ._result import Candidate
from ._search import Search
from ._solve import solve_starts
from ._starts import Start
from ._structure import Key
from ._uncertainty import unresolved_in_float32

__all__ = ["ResultKernels", "refine", "Precise", "polish_if_unresolved"]


class ResultKernels:
    """Builds the functions that the results need for a structure: its prediction over a chunk, dx/du and the
    values at u, and (when a refine follows) the refine's two compiled LM steps -- in threads of their own beside
    the search (:meth:`prebuild`, for a candidate that looks chosen; one that the search does not choose stops
    between the stages of its build) or beside the refine (:meth:`start`)."""

    def __init__(self, data: FitData, o: FitOptions, cfg: FitConfig, runner):
        self.data, self.o, self.cfg, self.runner = data, o, cfg, runner
        self.chosen: List[Optional[Key]] = []  # set once the search has chosen (None: it failed)
        self.no_refine = threading.Event()  # set once the search's result needs no refine

    def build(self, part: Partition, s: Structure, v: Mapping[str, Any], u) -> None:
        o, d = self.o, self.data
        with jax.enable_x64(o.dtype == "float64"):  # (thread-local)
            def refine_steps():
                with _threads.also_cancel_when(self.no_refine.is_set):
                    prepare_summed(u, rtol=o.tol_r, box=part.box(o.jdt), diag_floor=self.cfg.refine.diag_floor)

            def small():
                dx_du(part, u)
                unpacked(part, u)

            if d.coarse and o.solver == "lm" and not self.no_refine.is_set():
                self.runner.beside(refine_steps)
            side = self.runner.beside(small)
            prediction(d.chunks.problems(NO_PARTITION, s)[0], as_dtype_values(v, o.jdt))
            side.result()

    def prebuild(self, key: Key, s: Structure, part: Partition, v: Mapping[str, Any], u) -> None:
        def job():
            try:
                with _threads.cancel_when(lambda: bool(self.chosen) and self.chosen[0] != key):
                    self.build(part, s, v, u)
            except _threads.Cancelled:
                pass

        self.runner.prebuild(key, job)

    def start(self, search: Search, key: Key):
        """The chosen structure's results' functions, built beside what follows (after its prebuild, if any:
        what that built is then in memory); returns a future."""
        self.chosen.append(key)
        early = self.runner.prebuilt(key)
        f = search.fitted[key]

        def job():
            if early is not None:
                early.result()
            self.build(f.partition, f.structure, search.values_of(key), f.u)

        return self.runner.beside(job)


def _normal_of(data: FitData, o: FitOptions, part: Partition, s: Structure) -> Callable:
    """u -> (½‖r‖², JᵀJ, Jᵀr) over every sample: summed over the chunks, each evaluated by the search's own
    compiled solve (one step: an evaluation at u)."""
    problems = data.chunks.problems(part, s)
    return lambda u: summed_normal_equations(problems, u, o.solver, o.max_steps, o.tol_r, o.tol_a)


def refine(search: Search, key: Key, best: Candidate, ready, kernels: ResultKernels) -> Tuple[Candidate, bool]:
    """(the chosen candidate refined on every sample, whether it was).  The refine is skipped where the search's
    subset fit is already at the dtype's rounding level (more samples cannot change what it found), or where
    its values already fit every sample to ``RefineConfig.below`` (noise-free data)."""
    d, o, cfg = search.data, search.o, search.cfg
    f = search.fitted[key]
    refined = d.coarse and 2.0 * best.cost / d.m_search > (16.0 * float(jnp.finfo(o.jdt).eps)) ** 2
    at_u = None
    if refined:
        if o.solver == "lm":  # the normal equations at u over all samples: also the refine's first step
            at_u = f.normal_at_u or _normal_of(d, o, f.partition, f.structure)(f.u)
            cost_all = at_u[0]
        else:
            ready.result()  # the prediction is being built beside: not a second build of it here
            r_full = d.residual(d.chunks.predict(f.structure, as_dtype_values(search.values_of(key), o.jdt)))
            cost_all = 0.5 * float(np.sum(r_full ** 2))
        refined = not 2.0 * cost_all / d.m <= cfg.refine.below ** 2
    if not refined:
        kernels.no_refine.set()  # the refine's steps are not built any further
        return best, False
    out = _lm_refine(search, key, best, at_u) if o.solver == "lm" else _stock_refine(search, key, best)
    return dataclasses.replace(out, bic=best.bic), True


def _lm_refine(search: Search, key: Key, cand: Candidate, at_u) -> Candidate:
    """The chosen structure's ``lm`` solve on every sample, from the search's optimum (``at_u``: the normal
    equations there, when already evaluated); the LM steps are taken on the host."""
    d, o, cfg, log = search.data, search.o, search.cfg, search.log
    f0 = search.fitted[key]
    label = cand.label + " (all samples)"
    t0 = time.perf_counter()

    def progress(n, cost):
        if n % cfg.refine.progress_steps == 0:
            log.say(f"  {label}: step {n}, cost {cost:.4g}, {time.perf_counter() - t0:.1f} s")

    u, cost, ok, steps, jtj, _, _ = solve_summed(
        _normal_of(d, o, f0.partition, f0.structure), f0.u, d.m, steps=o.max_steps, rtol=o.tol_r,
        box=f0.partition.box(o.jdt), progress=progress, diag_floor=cfg.refine.diag_floor, at_y0=at_u,
        stop_cost=0.5 * d.m * cfg.refine.below ** 2)
    why = "" if math.isfinite(cost) else "non-finite cost"
    out = Candidate(cand.base, cand.layers, cost, f0.partition.size, cand.bic, ok and not why, steps,
                    time.perf_counter() - t0, why)
    search.fitted[key] = dataclasses.replace(f0, u=u, jtj=jtj)
    log.cost(cost, label)
    log.say(f"{label:40s} cost {cost:.4g}  {steps} steps  {out.seconds:.1f} s")
    return out


def _stock_refine(search: Search, key: Key, cand: Candidate) -> Candidate:
    """The stock solvers' refine: one solve of every sample at once, from the search's optimum."""
    d, o, log = search.data, search.o, search.log
    f0 = search.fitted[key]
    t0 = time.perf_counter()
    with jax.enable_x64(o.dtype == "float64"):
        plan = search.plan(key, search.values_of(key), [Start()], False, d.arrays_of(np.arange(len(d.samples))))
        u_start = f0.u if plan.free == f0.partition.free else None
        best = solve_starts(plan.setups, search.so, label=cand.label + " (all samples)", say=log.say,
                            cancelled=lambda: False, on_cost=lambda c: None, at_floor=None,
                            first_call=log.first_call, u_start=u_start)
    r, setup = best.run, best.setup
    out = Candidate(key.base, key.layers, r.cost, setup.problem.partition.size, 0.0, r.converged, r.steps,
                    time.perf_counter() - t0, r.why)
    search.fitted[key] = dataclasses.replace(f0, u=r.u, partition=setup.problem.partition, problem=setup.problem,
                                             frozen_why=plan.frozen_why, structure=plan.structure, jtj=r.jtj,
                                             start=setup.values, normal_at_u=None)
    log.cost(r.cost, out.label + " (all samples)")
    log.say(f"{out.label + ' (all samples)':40s} cost {r.cost:.4g}  {r.steps} steps  {out.seconds:.1f} s")
    return out


class Precise:
    """float64 over every sample, for a float32 fit whose JᵀJ leaves a direction unresolved: the samples as
    float64 chunks (built once, when first needed), its curvature, and the polish (LM steps in float64)."""

    def __init__(self, data: FitData, cfg: FitConfig):
        self.data, self.cfg = data, cfg
        self._chunks: List[Chunks] = []

    def _in_float64(self, part: Partition, u):
        if not self._chunks:
            self._chunks.append(Chunks(self.data.columns, self.data.chunks.size,
                                       lambda a: device_array(a, jnp.float64)))
        part64 = Partition(part.free, as_dtype_values(part.frozen, jnp.float64))
        return self._chunks[0], part64, device_array(np.asarray(u, dtype=float), jnp.float64)

    def curvature(self, part: Partition, s: Structure, u):
        """½‖r‖², JᵀJ, Jᵀdiag(r²)J over every sample and dx/du at u, evaluated in float64."""
        with jax.enable_x64(True):
            ch, part64, u64 = self._in_float64(part, u)
            problems = ch.problems(part64, s)
            cost, jtj, _, rs = summed_curvature(problems, u64)
            meat = summed_curvature(residual_weighted(problems, rs, lambda a: device_array(a, jnp.float64)), u64)[1]
            return cost, jtj, meat, np.asarray(dx_du(part64, u64), dtype=float)

    def polish(self, part: Partition, s: Structure, u, released: Tuple[str, ...] = ()):
        """LM steps in float64 over every sample from u: (u, ½‖r‖² there, ½‖r‖² at the start, steps, converged).
        Along a direction that float32's JᵀJ cannot resolve, its solve stops wherever its steps became too small
        to measure."""
        with jax.enable_x64(True):
            ch, part64, u64 = self._in_float64(part, u)
            normal = lambda y_: ch.curvature(part64, s, y_)[:3]  # noqa: E731
            at0 = normal(u64)
            y, cost, ok, n, _, _, _ = solve_summed(normal, u64, self.data.m, steps=self.cfg.refine.polish_steps,
                                                   rtol=1e-10, box=part64.box(jnp.float64, released), at_y0=at0)
            return np.asarray(y, dtype=float), cost, float(at0[0]), n, ok


def polish_if_unresolved(search: Search, key: Key, best: Candidate, refined: bool,
                         precise: Precise) -> Tuple[Candidate, bool]:
    """(the candidate, whether its covariance must come from float64): a float32 ``lm`` fit whose JᵀJ (over every
    sample) leaves a direction unresolved among the parameters that pass the undetermined test's linear screen
    is polished by float64 LM steps (the others, such as a base's lobe hidden under a coat, are judged by the
    range scan); the polished u is kept where its cost is no higher.  A misfit that is not noise is not polished
    (``RefineConfig.polish_misfit``), though its covariance comes from float64."""
    d, o, log = search.data, search.o, search.log
    f = search.fitted[key]
    part, u = f.partition, f.u
    # (f.jtj is over every sample once refined, else over the search's subset)
    jtj_all = None if f.jtj is None else np.asarray(f.jtj, dtype=float) * (
        1.0 if refined or not d.coarse else d.m / d.m_search)
    if not (o.dtype == "float32" and o.solver == "lm" and jtj_all is not None and part.size and unresolved_in_float32(
            part, u, jtj_all, search.values_of(key), d.m, search.cfg)):
        return best, False
    c, m = search.seen.get(key), (d.m if refined else d.m_search)
    if c is not None and not c.ends_search and 2.0 * best.cost / m > search.cfg.refine.polish_misfit ** 2:
        log.say(f"{best.label + ' (float64)':40s} not polished: a misfit that is not noise bounds the values")
        return best, True
    tp = time.perf_counter()
    u64, cost64, cost_start, n64, ok64 = precise.polish(part, f.structure, u, f.released)
    if math.isfinite(cost64) and cost64 <= cost_start:
        search.fitted[key] = dataclasses.replace(f, u=device_array(u64, o.jdt))
        best = dataclasses.replace(best, cost=cost64, iterations=best.iterations + n64)
        log.cost(cost64, best.label + " (float64)")
        log.say(f"{best.label + ' (float64)':40s} cost {cost64:.4g}  {n64} steps  "
                f"{time.perf_counter() - tp:.1f} s" + ("" if ok64 else "  (not converged)"))
    return best, True
