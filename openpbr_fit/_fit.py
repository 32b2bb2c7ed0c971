"""Fitting OpenPBR materials to BRDF samples.

Data flow: samples -> residuals -> solver -> material.  For each candidate *structure* (which
lobes exist: dielectric or metal base, coat, fuzz, thin film, emission, anisotropy) the BSDF is
specialised on the host (absent lobes are not traced) and the free parameters of that structure
are solved for in the unconstrained space of :mod:`openpbr_fit._reparam` with an optimistix
least-squares solver (default: :class:`~openpbr_fit._solvers.NormalLevenbergMarquardt`).

Residuals are *relative with a floor*::

    r = (predicted - observed) / (|observed| + floor_c),   floor_c = w * mean_s |observed_c| + 1e-6

per sample and RGB channel, so that a highlight 1000x brighter than the diffuse floor weighs no
more than it, while near-black pixels cannot dominate either.  ``w`` is ``weight_floor`` (default
``WEIGHT_FLOOR``, 1 %); a larger one weighs the dim values less, which helps where they are the least
trustworthy (stray light, a black level, another renderer's approximations in the tails of a highlight).

Structure choice: the two bases (dielectric, metal; each with anisotropy, and with emission when
unlit pixels glow) are fitted first, then layers are added greedily, one at a time, each
warm-started from the current best fit, while the Bayesian information criterion

    BIC = m * log(max(2 * cost / m, s_min^2)) + k * log(m)   (m residuals, k free parameters,
                                                              cost = ½‖r‖²)

decreases by more than ``BIC_MARGIN`` and the cost by more than ``LAYER_MIN_GAIN`` (the first round
extends both bases unless one is ``BASE_RATIO`` times worse; a candidate that a round has not started
when another reaches the floor below, or fits to the noise, is skipped).  A structure whose residual is
spatially white -- uncorrelated between neighbouring pixels, as noise is and a missing layer's misfit is
not -- ends the search too (see ``WHITE_Z``).  ``s_min = max(16 eps, SIGNIFICANCE)`` (eps of the dtype):
a fit already below it is not improved by more structure, so the search stops there.  Every
candidate and its score is recorded.  A layer whose weight ends on 0 is removed from the chosen
structure (its inputs are then disabled).  Where the problem has known local minima the
candidate starts from several points (``specular_roughness`` for the bases, the coat's and
fuzz's roughness, the film's thickness and IOR); each start runs ``SCREEN_STEPS`` steps and only
the best goes on to convergence.

Coarse to fine: the search runs on a fixed random subset of ``SEARCH_SAMPLES`` samples; the chosen
structure is then refined on every sample, whose normal equations are summed over chunks of the
subset's size, each evaluated by the search's own compiled solve (see :class:`_Chunks` and
:func:`~openpbr_fit._solvers.solve_summed`).  So a capture of any size compiles each structure's
solve once, its memory is that of one chunk's Jacobian, and the compiled functions serve every
capture.  Compiled solves
are kept on disk by :mod:`openpbr_fit._aot` once :func:`openpbr_fit.enable_compilation_cache` is on
(the CLI turns it on unless ``--no-cache``).

Parameters a reflection-only capture cannot determine are never invented: transmission,
subsurface, opacity and the thin-walled flag keep their given (default) values and are
reported as undetermined; free parameters whose Gauss–Newton standard error (at a residual of
at least 0.1 %) spans most of their range, or that load on a combination of parameters that JᵀJ
does not resolve, are reported likewise.  The standard errors given are the sandwich estimator's
(see ``_covariance`` and the fit's covariance).
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._bsdf import MASKINGS, Structure, evaluate_bsdf, evaluate_emission, masking_flag, structure_of
from ._capture import Samples, check_range, load_samples, predicted
from ._disable import disabled
from ._material import Material, check_value
from ._parameters import NUMERIC_PARAMETERS, PARAMETERS, defaults
from ._reparam import Partition, as_python, near_bound
from ._solvers import SOLVERS, _normal_equations, prepare_summed, solve, solve_summed
from . import _aot
from ._aot import cached_jit, device_array

LAYERS = ("coat", "fuzz", "thin_film", "emission", "anisotropic")
"""Optional layers the structure search may add to a base."""

LAYER_WEIGHT = {"coat": "coat_weight", "fuzz": "fuzz_weight", "thin_film": "thin_film_weight",
                "emission": "emission_luminance", "anisotropic": "specular_roughness_anisotropy"}
LAYER_START = {"coat_weight": 0.5, "fuzz_weight": 0.5, "thin_film_weight": 0.7,
               "specular_roughness_anisotropy": 0.3}

FIXED_BY_DEFAULT = {
    "base_weight": "degenerate with base_color (only their product is observable)",
    "specular_weight": "degenerate with specular_ior for a dielectric and with the colours for a metal",
    "emission_luminance": "degenerate with emission_color: estimated from the data, the colour is fitted",
    "coat_darkening": "barely observable in reflection; kept at its given value",
    "geometry_opacity": "not observable without a background behind the sample",
}
UNOBSERVABLE_PREFIXES = ("transmission_", "subsurface_")
"""Reflection-only data say nothing about the interior: these are never fitted unless asked."""

MISFIT = "the fit leaves a misfit that is not noise"
"""How the warning of :func:`_misfit_warning` begins (what scripts look for in ``fit.warnings``)."""
WEIGHT_FLOOR = 0.01
"""Default share of each channel's mean added to every value's magnitude in its residual's weight (see
the module docstring).  The reported ``relative_rmse`` always uses 1 %, whatever the fit's floor."""
BIC_MARGIN = 10.0
SIGNIFICANCE = 1e-3
"""Relative RMSE below which a better fit is not evidence for more structure: the BIC's residual
variance is floored at ``SIGNIFICANCE²`` (and at the dtype's rounding level), so differences between
renderers or tabulated lobes of this size never buy a layer, and the layer search stops as soon as
a structure fits this well."""
LIKELY_SHARE = 0.05
"""A layer round's first candidate (in queue order: the layer that the round's order expects) whose cost
falls to this share of its parent's has the results' functions built beside its solve (``prebuild``), as one
at the floor has: with noise no candidate reaches the floor, and the prediction's build (about 1 s cold)
would otherwise begin only once the search has chosen.  (On the coated and fuzzy_fabric captures, clean and
with 1 % noise, the layer that wins falls to 2.1-2.9 % (coat) and below 0.3 % (fuzz) of its parent's cost at
its fourth start, the film on thin_film only in its successive halving; the layers that lose stay at 7.6 %
or more of theirs, except a metal's coat on the reference carpaint capture, 0.7 %, queued later in its
round.)"""
BASE_RATIO = 10.0
"""The first layer round extends both bases unless one's cost is more than this factor above the other's."""
LAYER_MIN_GAIN = 0.02
"""A layer is added only when it lowers the cost by at least this fraction (besides the BIC), and a
layer of the chosen structure whose weight can be set to 0 at less than this rise in cost is
removed.  Fitting noise with a few more parameters gains ~k/m of the cost; a layer that the data
need gains orders of magnitude more.  Without it, 1 % noise gave metals a film, a coat or
anisotropy (experiments/recovery.py)."""
SEARCH_SAMPLES = 6000
"""Structure search and multi-start run on a fixed random subset of at most this many samples; the
chosen structure is then refined on all samples from the search's result (coarse to fine)."""
REFINE_BELOW = 1e-5
"""The search's subset fit is not refined on all samples when it already reaches this relative RMSE on
all of them (noise-free data fitted exactly: more samples cannot move it by anything that matters),
and the refine stops once it reaches it (the coated capture's refine took 60 steps, 35 of them from
5e-6 to 4e-6)."""
REFINE_DIAG_FLOOR = 1e-5
"""The refine's Marquardt scaling diag(JᵀJ) is floored at this fraction of its largest entry (the
search's at ``_solvers.DIAG_FLOOR``).  At the search's optimum the directions that the data barely
determine (e.g. a base lobe under a coat of the same IOR) have Jacobian columns of float32 rounding
noise; scaled by their own tiny diagonal, the steps along them were large and every step was rejected
(unfloored, the coated capture's refine stopped at 7e-5 relative RMSE; with this floor it reaches 3e-6;
floored so in the search too, at 1e-6, the thin-film capture's search chose a wrong structure)."""
# The search's noise test (:func:`_whiteness`, :meth:`Whiteness.white`).  A structure whose residual is shown
# to be spatially white ends its layer round and the search, as a fit below the floor does.  A layer changes
# the prediction smoothly across the pixels of a smooth surface, so whatever it could still fit is correlated
# between neighbouring pixels; measurement noise is not.  If the residual r = n + s is noise n plus a smooth
# misfit s, its neighbour correlation is about var(s) / var(r): the largest share of the cost that any layer
# could remove.  So the test asks that this share be shown below LAYER_MIN_GAIN, the least gain for which a
# layer is kept: correlation + WHITE_Z standard errors <= WHITE_CORRELATION, over at least WHITE_MIN_PAIRS
# neighbour pairs.  The search's subset has too few pairs to show that (its error is about 0.013 at 6000
# samples), so the test runs over up to NOISE_TEST_SAMPLES samples of every chunk, with the search's own
# compiled solve (one evaluation per chunk; the refine then reuses those normal equations).  It runs only for
# a candidate whose subset residual does not contradict it and that would be kept over its parent.  The
# largest residuals must also not be isolated: their squares at most WHITE_ISOLATION times their
# neighbours'.  That keeps a misfit confined to single pixels (a highlight narrower than a pixel, which no
# neighbour sees) from passing as noise.  Gaussian noise gives 4-7 (its top 1 % against average neighbours),
# noise whose level varies across the image less (2.2 on a noisy copper capture), and 20 spikes of 100 times
# the noise among 7000 samples 60-80.  On 1 % noise the right structure's residual measured |z| < 2.5 over
# every sample, and every structure without a layer the data need z > 50 (coat, fuzz, thin film,
# anisotropy).  Noise-free, even the right structure's float32 residual is correlated, and the floor decides
# there.  Data without images (MERL, tables) have no neighbours, so the test does not apply.
WHITE_Z = 3.0
WHITE_CORRELATION = LAYER_MIN_GAIN
WHITE_ISOLATION = 15.0
WHITE_MIN_PAIRS = 200
NOISE_TEST_SAMPLES = 60000
SCREEN_STEPS = 8
"""Multi-start: every start runs this many LM steps; the best quarter of them (at least two) runs
twice as many more, and only the lowest-cost one goes on to convergence (successive halving)."""
ROUGHNESS_STARTS = (0.02, 0.1, 0.25, 0.5, 0.8)
ANISOTROPY_STARTS = (0.3,)
"""Anisotropy starts tried at every roughness start when anisotropy is free (the bases).  A second
start at 0.85 did not help the brushed aluminium reference capture (its misfit is a difference
between renderers in the dim tails of the highlight) and made the fuzzy capture's base worse."""
LAYER_STARTS = {
    "coat": [{"coat_roughness": r} for r in (0.03, 0.2, 0.5)],
    "fuzz": [{"fuzz_roughness": r} for r in (0.3, 0.7)],
    # thin film: see _film_starts (a grid search of the film's optical thickness first)
    "thin_film": "film grid",
}


# ------------------------------------------------------------------------------------------ problem

class _Problem(eqx.Module):
    """Weighted residuals of one structure over one set of samples (a pytree; static parts hashed)."""

    partition: Partition
    structure: Structure = eqx.field(static=True)
    wo: jax.Array
    wi: jax.Array
    illuminance: jax.Array
    exposure: jax.Array
    observed: jax.Array
    weight: jax.Array

    def values(self, u):
        return self.partition.unpack(u)

    def predict(self, values):
        _aot.check_cancelled()  # (called while tracing: a build that is no longer wanted stops here)
        s = self.structure
        samples = _SampleView(self.wo, self.wi, self.illuminance, self.exposure)
        emission = (lambda wo: evaluate_emission(values, wo, s)) if s.emission else None
        return predicted(samples, lambda wo, wi: evaluate_bsdf(values, wo, wi, s), emission)

    def __call__(self, u, args=None):
        """Weighted residuals (N, 3)."""
        return (self.predict(self.values(u)) - self.observed) * self.weight


@dataclass(frozen=True)
class _SampleView:
    wo: Any
    wi: Any
    illuminance: Any
    exposure: Any


class _Chunks:
    """Every sample, as chunks of one size (the search subset's): chunk i holds samples
    [i·size, (i+1)·size), the last one the last ``size`` samples, with weight 0 on those the chunk before
    it already holds.  Functions compiled for the search's problems then serve every sample of any
    capture (the same shapes: the same executables, in memory and on disk)."""

    def __init__(self, arrays: Mapping[str, np.ndarray], size: int, host: Callable):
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

    def problems(self, partition: Partition, structure: Structure) -> List[_Problem]:
        return [_Problem(partition, structure, **d) for d in self.data]

    def join(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        """Per-chunk rows (size, ...) back to the samples' order (n, ...)."""
        last = parts[-1][(len(self.starts) - 1) * self.size - self.starts[-1]:]
        return np.concatenate([np.asarray(p) for p in parts[:-1]] + [np.asarray(last)], axis=0)

    def predict(self, structure: Structure, values) -> np.ndarray:
        """The model's values of every sample (n, 3) at ``values`` (every parameter's)."""
        outs = [_prediction(p, values) for p in self.problems(_NO_PARTITION, structure)]  # dispatched, then read
        return self.join([np.asarray(o, dtype=float) for o in outs])

    def curvature(self, partition: Partition, structure: Structure, u):
        """½‖r‖², JᵀJ and Jᵀr at u over every sample (summed over the chunks), and each chunk's residuals
        (size, 3)."""
        return _summed_curvature(self.problems(partition, structure), u)


def _summed_curvature(problems: Sequence[_Problem], u):
    """(½‖r‖², JᵀJ, Jᵀr) at u summed over ``problems`` by :func:`_curvature`, and each one's residuals (size, 3)."""
    outs = [_curvature(p, u) for p in problems]  # all dispatched, then read
    return (sum(float(o[0]) for o in outs),) + tuple(
        np.sum([np.asarray(o[j], dtype=float) for o in outs], axis=0) for j in (1, 2)) + (
        [np.asarray(o[3], dtype=float).reshape(-1, 3) for o in outs],)


def _residual_weighted(problems: Sequence[_Problem], residuals: Sequence[np.ndarray], host: Callable) -> List[_Problem]:
    """The problems with each residual's weight multiplied by |r| (its value at the fitted u): their JᵀJ is
    Jᵀdiag(r²)J, the middle of the sandwich covariance, from the same compiled functions (the weights are data)."""
    return [eqx.tree_at(lambda q: q.weight, p, host(np.asarray(p.weight, dtype=float) * np.abs(r)))
            for p, r in zip(problems, residuals)]


@cached_jit
def _run(problem: _Problem, u0, budget, damping, solver: str, max_steps: int, rtol: float, atol: float):
    """One solve of at most ``budget`` steps (a traced integer: ``lm`` only; the others run to
    ``max_steps``) from the initial damping ``damping`` (traced; ``lm`` only); returns
    (u, cost, the optimistix result, steps, JᵀJ at u or None, final damping, Jᵀr at u or None, the
    residual vector at u, flattened).
    With ``budget`` 1 the ``lm`` solve only evaluates ½‖r‖², JᵀJ and Jᵀr at u0 (its first step), which
    the fit's refine uses to sum the normal equations of any number of samples over chunks of one
    shape (the same executable as the search's)."""
    sol = solve(problem, u0, solver=solver, max_steps=max_steps, rtol=rtol, atol=atol, step_budget=budget,
                lambda_init=damping, box=problem.partition.box(u0.dtype))
    if solver == "lm":  # the solver's own state holds the cost, JᵀJ and damping of its last accepted point
        st = sol.stats
        return sol.value, st["cost"], sol.result, st["num_steps"], st["jtj"], st["lambda"], st["jtr"], st["residual"]
    r = jnp.ravel(problem(sol.value))
    return sol.value, 0.5 * jnp.sum(r * r), sol.result, sol.stats["num_steps"], None, damping, None, r


def _summed_normal_equations(problems: Sequence[_Problem], u, solver: str, max_steps: int, rtol: float,
                             atol: float, residuals: bool = False):
    """(½‖r‖², JᵀJ, Jᵀr) at u summed over ``problems`` (chunks of one shape), each from ``_run`` with a
    budget of one step: the same executable as the search's solve of that shape (``lm``).  ``residuals``:
    also the list of every chunk's residuals (size, 3); otherwise they are dropped as they come."""
    one, lam0 = device_array(1, np.int32), device_array(1e-3, u.dtype)
    outs = [_run(p, u, one, lam0, solver, max_steps, rtol, atol)[:8 if residuals else 7]
            for p in problems]  # all dispatched, then read
    summed = (sum(float(o[1]) for o in outs), np.sum([np.asarray(o[4], dtype=float) for o in outs], axis=0),
              np.sum([np.asarray(o[6], dtype=float) for o in outs], axis=0))
    if not residuals:
        return summed
    return summed + ([np.asarray(o[7], dtype=float).reshape(-1, 3) for o in outs],)


def _stop_reason(result) -> str:
    """optimistix's message for a result, first sentence only ('' for success)."""
    return optx.RESULTS[result].split(". ")[0].split("\n")[0].rstrip(".")


def _layer_starts(layer: str):
    """The starts of a candidate that adds ``layer``: warm from its parent, and for coat and fuzz
    also fresh from the data (a parent fitted without the layer can sit in a valley that the layer's
    fit then only crawls out of)."""
    starts = LAYER_STARTS.get(layer, [{}])
    if isinstance(starts, str):
        return starts
    if layer not in ("coat", "fuzz"):
        return list(starts)
    return list(starts) + [dict(x, _fresh=True, specular_roughness=r) for x in starts for r in FRESH_ROUGHNESS]


FRESH_ROUGHNESS = (0.25, 0.8)
"""specular_roughness of the fresh (from the data) starts of a coat or fuzz candidate."""

FILM_GRID_IOR = (1.3, 1.6, 2.0, 2.5)
FILM_GRID_THICKNESS = tuple(float(t) for t in np.linspace(0.05, 1.0, 48))
"""(µm) from above the 30 nm where the film fades out: a vanishing film would merely win the grid
back for the warm start, which was fitted without one."""
FILM_START_IOR = (1.4, 2.0, 2.6)
FILM_OPTICAL_STARTS = 2
"""The LM starts at this many of the grid's best optical thicknesses (0.05 µm apart), each with the IORs
of :data:`FILM_START_IOR`."""
FILM_NEUTRAL = ("specular_color", "specular_ior")
"""Taken from the fit's start (by default white and 1.5), not from the parent, for a film's grid and
starts: a parent fitted without the film bends its specular colour and IOR to mimic the film's tint
and brightness, which moves the grid's minimum off the true optical thickness."""


def _film_starts(problem: "_Problem", values: Mapping[str, Any], dtype,
                 neutral: Mapping[str, Any]) -> List[Dict[str, Any]]:
    """Starts for a thin film: its cost depends on the optical thickness n·d in narrow basins (one per
    interference order) and on the IOR in wider ones, so the optical thickness comes from a grid of
    the cost (forward evaluations only, the film at full weight), and the LM starts at the best
    optical thicknesses with several IORs each.  The grid and the starts take the parent's values
    but for ``neutral`` (see :data:`FILM_NEUTRAL`).  ``problem``: the search's samples with
    :data:`_NO_PARTITION` (the grid runs on :func:`_prediction`)."""
    grid = np.array([(n, d) for n in FILM_GRID_IOR for d in FILM_GRID_THICKNESS])
    v = _as_dtype_values({**values, **neutral, "thin_film_weight": 1.0}, dtype)
    # the rows are evaluated by the structure's compiled prediction, the function that the results need
    # if the film is chosen (a vmapped grid of its own took 2.3 s to build on the thin_film capture, beside
    # the coat's build; the prediction about 1 s)
    rows = [_prediction(problem, {**v, "thin_film_ior": device_array(n, dtype), "thin_film_thickness":
                                  device_array(d, dtype)}) for n, d in grid]  # all dispatched, then read
    obs, weight = np.asarray(problem.observed, dtype=float), np.asarray(problem.weight, dtype=float)
    costs = np.array([0.5 * np.sum(((np.asarray(r, dtype=float) - obs) * weight) ** 2) for r in rows])
    optical = grid[:, 0] * grid[:, 1]
    best: List[float] = []
    for i in np.argsort(np.where(np.isfinite(costs), costs, np.inf)):
        if all(abs(optical[i] - b) > 0.05 for b in best):
            best.append(float(optical[i]))
        if len(best) == FILM_OPTICAL_STARTS:
            break
    return [{**neutral, "thin_film_ior": n, "thin_film_thickness": nd / n} for nd in best for n in FILM_START_IOR]


PROGRESS_STEPS = 15
"""A long solve runs in pieces of this many steps (continuing with the damping it had reached),
with a progress line after each."""


def _solve_in_pieces(problem: _Problem, u0, steps: int, solver: str, max_steps: int, rtol: float, atol: float,
                     dtype, label: Optional[str], say: Callable[[str], None], damping: float = 1e-3,
                     cancelled: Callable[[], bool] = lambda: False, on_cost: Callable[[float], None] = lambda c: None):
    """Up to ``steps`` solver steps from u0; returns (u, cost, converged, steps, JᵀJ or None, damping, why, r)
    (why: '' or the reason the solver stopped unconverged, for the stock solvers; r: the residuals at u,
    flattened).

    ``lm`` runs in pieces of :data:`PROGRESS_STEPS` steps (one compiled function: the budget and the
    damping are traced) and reports each piece through ``say`` when ``label`` is given; converged
    means that the solver stopped on its own tolerances before the budget ran out.  ``cancelled()``
    is asked between pieces: when it says so the solve ends there, unconverged; ``on_cost(cost)`` is
    told the cost after every piece.
    """
    if solver != "lm":
        u, cost, result, n, jtj, _, _, r = _run(problem, u0, device_array(max_steps + 1, np.int32),
                                                device_array(damping, dtype), solver, max_steps, rtol, atol)
        on_cost(float(cost))
        return (u, float(cost), bool(result == optx.RESULTS.successful), int(n), jtj, damping, _stop_reason(result),
                r)
    done, u, t0 = 0, u0, time.perf_counter()
    while True:
        budget = min(PROGRESS_STEPS if label else steps, steps - done)
        u, cost, _, n, jtj, lam, _, r = _run(problem, u, device_array(budget, np.int32),
                                             device_array(damping, dtype), solver, max_steps, rtol, atol)
        done, cost, damping = done + int(n), float(cost), float(lam)
        on_cost(cost)
        finished = int(n) < budget
        if finished or done >= steps or not math.isfinite(cost) or cancelled():
            why = "" if math.isfinite(cost) else "non-finite cost"
            return u, cost, finished and not why, done, jtj, damping, why, r
        say(f"  {label}: step {done}, cost {cost:.4g}, {time.perf_counter() - t0:.1f} s")


def _halving(runs: Sequence[Tuple], go_on: Callable[[Tuple], Tuple], at_floor: Optional[float]) -> List[Tuple]:
    """The second stage of successive halving: ``runs`` (each ``(solve result, ...)``, the result's [1] its
    cost and [2] whether it converged) sorted by cost; the best quarter of them (at least two) go on
    (``go_on(run)``, unless converged already), in order, and come back sorted by cost.

    Once one of them ends at or below ``at_floor`` (the subset's cost at the floor, when a refine on every
    sample follows), the rest are not run: no start can beat it by the BIC's margin there, and the refine
    goes on from it.  (On the clean coated capture the coat's second start took 16 steps after the first
    had reached the floor.)"""
    kept: List[Tuple] = []
    for run in runs[:max(2, len(runs) // 4)]:
        if at_floor is not None and any(k[0][1] <= at_floor for k in kept):
            break
        kept.append(run if run[0][2] else go_on(run))
    return sorted(kept, key=_run_cost)


def _run_cost(run: Tuple) -> float:
    """The sort key of a start's ``(solve result, ...)``: its cost, a non-finite one last."""
    return run[0][1] if math.isfinite(run[0][1]) else math.inf


def _prepare_solve(problem: _Problem, u0, solver: str, max_steps: int, rtol: float, atol: float, dtype) -> None:
    """Builds the ``_run`` that :func:`_solve_in_pieces` with these arguments calls (its budget and damping
    are traced: any values), without running it (``CachedJit.prepare``)."""
    _run.prepare(problem, u0, device_array(1, np.int32), device_array(1e-3, dtype), solver, max_steps, rtol, atol)


@cached_jit
def _curvature(problem: _Problem, u):
    r, cost, jtj, jtr, _ = _normal_equations(lambda y, a: (problem(y), None), u, None)
    return cost, jtj, jtr, r


@cached_jit
def _prediction(problem: _Problem, values):
    """The model's values of ``problem``'s samples (N, 3); call it on a problem with :data:`_NO_PARTITION`."""
    return problem.predict(values)


_NO_PARTITION = Partition((), {})
"""The partition of every problem given to :func:`_prediction`, which does not use it: one executable per
structure and shape then serves the film's grid and the results, whatever their partitions."""


@cached_jit(light=True)
def _packed(partition: Partition, values, dtype: str):
    """``partition.pack`` compiled (host-side eager calls would compile each primitive anew per process)."""
    return partition.pack(values, dtype=jnp.dtype(dtype))


@cached_jit(light=True)
def _unpacked(partition: Partition, u):
    return partition.unpack(u)


@cached_jit(light=True)
def _dx_du(partition: Partition, u):
    """The diagonal of d(parameter values)/du (each entry of u maps to one value)."""
    def flat(y):
        v = partition.unpack(y)
        return jnp.concatenate([jnp.ravel(jnp.asarray(v[n])) for n in partition.free])
    return jnp.diag(jax.jacfwd(flat)(u))


# ------------------------------------------------------------------------------------------ noise test

def _neighbour_pairs(samples: Samples, sel: np.ndarray) -> Optional[np.ndarray]:
    """(k, 2) positions in ``sel`` of pairs of samples from horizontally or vertically adjacent pixels of
    one image; None for samples that are not pixels of a capture's images."""
    width, height = samples.meta.width, samples.meta.height
    if samples.meta.source != "capture" or width <= 0 or height <= 0:
        return None
    pixel = np.asarray(samples.pixel, np.int64)[sel]
    key = np.asarray(samples.image, np.int64)[sel] * (width * height) + pixel
    order = np.argsort(key, kind="stable")
    ordered = key[order]
    out = []
    for offset, inside in ((1, pixel % width != width - 1), (width, pixel < width * (height - 1))):
        target = key + offset
        at = np.minimum(np.searchsorted(ordered, target), len(ordered) - 1)
        hit = inside & (ordered[at] == target)
        out.append(np.stack([np.nonzero(hit)[0], order[at[hit]]], axis=1))
    return np.concatenate(out)


ROUNDING_SHARE = 0.99
"""A structure that reproduces at least this share of the observed values to within their image's rounding
(``Samples.quantum``: half a code step of an 8/16-bit image, decoded), and whose residual beyond the rounding
holds at most LAYER_MIN_GAIN of its squares, ends its round and the search, as the floor does: what is left
for a layer to fit is less than the least gain for which a layer is kept.  Judged, like the noise test,
over up to NOISE_TEST_SAMPLES samples, for a candidate whose subset does not contradict it.  Float data
have no such bound."""
ROUNDING_SCREEN = 0.01
"""The search's subset screens a candidate for the rounding test over more samples at ROUNDING_SHARE less this:
the binomial standard error of a 0.99 share over the subset's 18 000 values is 0.07 %, so a candidate whose
share over every sample could reach ROUNDING_SHARE passes the screen."""


def _rounding(residual: np.ndarray, bound: np.ndarray) -> Tuple[float, float]:
    """(share of the residuals within their rounding bound, share of the squares beyond it)."""
    r = np.abs(np.asarray(residual, dtype=float))
    total = float(np.sum(r * r))
    beyond = float(np.sum(np.maximum(r - bound, 0.0) ** 2))
    return float(np.mean(r <= bound)), (beyond / total if total > 0 else 0.0)


def _misfit_warning(residual: np.ndarray, observed: np.ndarray, whiteness: Optional[Whiteness],
                    relative_rmse: float, within_rounding: Optional[float],
                    floor: float = WEIGHT_FLOOR) -> Optional[str]:
    """The warning for a final residual shown not to be noise, or None.

    Shown: above the significance floor (``SIGNIFICANCE``), not reproducing an integer image to within its
    rounding (``ROUNDING_SHARE``), and contradicting the noise test (:attr:`Whiteness.plausible` false:
    neighbours correlated beyond ``WHITE_CORRELATION`` by ``WHITE_Z`` standard errors, or the largest
    residuals isolated).  Data without neighbours (tables, MERL) cannot show it.  Where most of the squared
    residual, and at least twice their share of the values, lies in the values below the weights' floor
    (``floor`` times their channel's mean, see :func:`_weights`), the warning says so: there a small absolute
    difference weighs as much as a highlight's relative one."""
    if whiteness is None or whiteness.pairs < WHITE_MIN_PAIRS or whiteness.plausible:
        return None
    if not relative_rmse > SIGNIFICANCE or (within_rounding is not None and within_rounding >= ROUNDING_SHARE):
        return None
    how = ("its largest residuals are in isolated pixels" if whiteness.isolation > WHITE_ISOLATION else
           f"neighbouring pixels' residuals correlate {whiteness.correlation:.3f} ± {whiteness.error:.3f}, "
           "noise gives about 0")
    text = (f"{MISFIT} (relative RMSE {relative_rmse:.3g}; {how}): these "
            "parameters do not reproduce the images to within their noise (an effect outside the fitted "
            "structure or outside OpenPBR, another renderer's approximations, or an error in the capture's "
            "lights, geometry or colour space), and the standard errors, which treat the residual as noise, "
            "understate the uncertainty")
    r2 = np.square(np.asarray(residual, dtype=float))
    obs = np.abs(np.asarray(observed, dtype=float))
    dim = obs < floor * np.mean(obs, axis=0)
    share, fraction = (float(np.sum(r2[dim]) / np.sum(r2)) if np.sum(r2) > 0 else 0.0), float(np.mean(dim))
    if share > 0.5 and share >= 2.0 * fraction:
        text += (f"; {100 * share:.0f} % of the squared residual is in the {100 * fraction:.0f} % of values "
                 f"darker than {100 * floor:g} % of their channel's mean (a larger weight_floor, "
                 "--weight-floor, weighs them less)")
    return text


SEARCH_PAIRS = 1000
"""The search's subset holds at least this many neighbour pairs for the noise test's screen (where the data
have them)."""


def _search_subset(n: int, pairs: Optional[np.ndarray]) -> np.ndarray:
    """The search's fixed subset of SEARCH_SAMPLES of ``n`` samples (sorted indices): drawn at random; where
    that holds fewer than SEARCH_PAIRS neighbour pairs (of ``pairs``, :func:`_neighbour_pairs` over all
    samples) -- a capture much larger than the subset -- SEARCH_PAIRS random pairs are drawn first and
    the rest at random."""
    rng = np.random.default_rng(0)
    subset = np.sort(rng.choice(n, SEARCH_SAMPLES, replace=False))
    if pairs is None or len(pairs) < SEARCH_PAIRS:
        return subset
    inside = np.zeros(n, bool)
    inside[subset] = True
    if np.count_nonzero(inside[pairs[:, 0]] & inside[pairs[:, 1]]) >= SEARCH_PAIRS:
        return subset
    chosen = np.unique(pairs[rng.choice(len(pairs), SEARCH_PAIRS, replace=False)].ravel())
    rest = np.setdiff1d(np.arange(n), chosen)
    return np.sort(np.concatenate([chosen, rng.choice(rest, SEARCH_SAMPLES - len(chosen), replace=False)]))


@dataclass(frozen=True)
class Whiteness:
    """How much a residual looks like noise: ``correlation`` between the residuals of neighbouring pixels
    (per channel, pooled; 0 for white noise, near 1 for a smooth misfit), its standard ``error``,
    ``isolation`` (the largest 1 % of the squared residuals over their neighbours', summed;
    about 5 for noise, large for a misfit in single pixels) and the number of neighbour ``pairs``."""

    correlation: float
    error: float
    isolation: float
    pairs: int

    @property
    def z(self) -> float:
        """The correlation over its standard error."""
        return self.correlation / self.error if self.error > 0 else (math.inf if self.correlation > 0 else 0.0)

    @property
    def white(self) -> bool:
        """The search's noise test (see the notes above WHITE_Z): the correlation is shown to be below
        WHITE_CORRELATION (at WHITE_Z standard errors), and the largest residuals are not isolated."""
        return (self.pairs >= WHITE_MIN_PAIRS and self.correlation + WHITE_Z * self.error <= WHITE_CORRELATION
                and self.isolation <= WHITE_ISOLATION)

    @property
    def plausible(self) -> bool:
        """Not contradicted: the correlation is not shown to be above WHITE_CORRELATION (the subset's
        screen before the test over more samples)."""
        return self.correlation - WHITE_Z * self.error <= WHITE_CORRELATION and self.isolation <= WHITE_ISOLATION

    def as_dict(self) -> Dict[str, Any]:
        return {"neighbour_correlation": round(self.correlation, 4), "error": round(self.error, 5),
                "isolation": round(self.isolation, 2), "pairs": self.pairs}


def _whiteness(residual, pairs: Optional[np.ndarray]) -> Optional[Whiteness]:
    """:class:`Whiteness` of residuals (n, channels) at neighbour ``pairs`` of :func:`_neighbour_pairs`; None
    without pairs, or for a residual that is 0 or not finite.

    The correlation is ρ = Σ r_i r_j / Σ (r_i² + r_j²)/2 over pairs and channels (the lag-one
    autocorrelation that the Durbin–Watson statistic, d ≈ 2(1 − ρ), measures along a series); its
    standard error is the delta method's for a ratio of sums, from the spread of r_i r_j − ρ (r_i² + r_j²)/2,
    so that noise whose level varies between pixels is judged by its own spread."""
    if pairs is None or len(pairs) == 0:
        return None
    r = np.asarray(residual, dtype=float)
    r = r.reshape(len(r), -1)
    if not np.all(np.isfinite(r)):
        return None
    a = (r[pairs[:, 0]] * r[pairs[:, 1]]).ravel()
    b = (0.5 * (r[pairs[:, 0]] ** 2 + r[pairs[:, 1]] ** 2)).ravel()
    total = float(b.sum())
    if not total > 0:
        return None
    rho = float(a.sum()) / total
    se = float(np.std(a - rho * b)) / float(b.mean()) / math.sqrt(a.size)
    # isolation of the largest residuals: over the top 1 % of the samples that have a neighbour (by their squared
    # residual summed over channels), the sum of their squares over the sum of their neighbours' mean squares
    q = np.sum(r * r, axis=1)
    i, j = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    count = np.bincount(i, minlength=len(q))
    near = np.bincount(i, weights=q[j], minlength=len(q)) / np.maximum(count, 1)
    paired = np.nonzero(count > 0)[0]
    top = paired[np.argsort(q[paired])[::-1][:max(1, len(paired) // 100)]]
    isolation = float(q[top].sum() / max(float(near[top].sum()), 1e-300))
    return Whiteness(rho, se, isolation, int(len(pairs)))


FILM_FIRST_CHROMA = 0.4
"""A layer round queues the thin film first on a parent whose residual's chromatic share (:func:`_chroma`)
exceeds this, and otherwise in the order of :data:`LAYERS` (after the coat and the fuzz).  A film's
interference shifts the hue of the specular reflection with angle, which no base can follow, while a coat
or fuzz mostly adds or removes light of one colour.  With 2 cores a round runs two candidates at a time,
and the first one that reaches the floor or the noise ends the ones queued after it, so the one queued
first decides how long the round takes.  ``experiments/layer_order.py`` measures the better base's share
on 26 captures (13 layered materials, clean and with 1 % noise): 0.57-0.89 under a thin film, on metals
and dielectrics, and 0.00-0.25 under a coat or fuzz, tinted ones included.  The order changes which
candidate is chosen only where two reach the floor or the noise in one round."""


def _chroma(residual, pairs: Optional[np.ndarray]) -> Optional[float]:
    """The chromatic share of residuals (n, 3): Σ c_i·c_j / Σ r_i·r_j over neighbour ``pairs`` (c = r minus
    its mean over the channels), so that noise, uncorrelated between neighbours, drops out of both sums
    and the share is that of the smooth misfit; without pairs (data without images) Σ|c|² / Σ|r|².  None
    when the residual has no smooth part (or is not finite)."""
    r = np.asarray(residual, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3 or not np.all(np.isfinite(r)):
        return None
    c = r - r.mean(axis=1, keepdims=True)
    if pairs is None or len(pairs) == 0:
        num, den = float(np.sum(c * c)), float(np.sum(r * r))
    else:
        num = float(np.sum(c[pairs[:, 0]] * c[pairs[:, 1]]))
        den = float(np.sum(r[pairs[:, 0]] * r[pairs[:, 1]]))
    if not den > 0:
        return None
    return min(max(num / den, 0.0), 1.0)


FUZZ_FIRST_EXCESS = 0.06
"""A layer round queues the fuzz before the coat on a parent whose :func:`_grazing_excess` exceeds this.  The
fuzz lobe brightens the surface towards grazing views, which a base fitted without it leaves too dark there,
while a coat's misfit lies mostly at its highlight.  ``experiments/layer_order.py`` measures the better base's
excess on its captures (the coat and fuzz materials, clean and with 1 % noise); the order changes the chosen
structure only where two candidates reach the floor or the noise in one round."""
GRAZING_VIEW_COS = 0.5
"""Samples seen at more than 60° from the normal (cos θo below this) are the grazing views of
:func:`_grazing_excess`."""


def _grazing_excess(residual, wo) -> Optional[float]:
    """How much brighter the data are than a candidate at grazing views: the mean of −r over the samples with
    cos θo < :data:`GRAZING_VIEW_COS` (residuals r (n, 3) = (predicted − observed) × the fit's weights, which
    make them relative), or None without such samples.  Noise averages out of the mean."""
    r = np.asarray(residual, dtype=float)
    cos_o = np.asarray(wo, dtype=float).reshape(-1, 3)[:, 2]
    if r.ndim != 2 or r.shape != (cos_o.shape[0], 3) or not np.all(np.isfinite(r)):
        return None
    grazing = cos_o < GRAZING_VIEW_COS
    if not np.any(grazing):
        return None
    return float(-np.mean(r[grazing]))


def _layer_order(parent_chroma: Optional[float], layers: Sequence[str] = LAYERS,
                 parent_grazing: Optional[float] = None) -> Tuple[str, ...]:
    """The order in which a layer round queues ``layers`` on a parent (see :data:`FILM_FIRST_CHROMA` and
    :data:`FUZZ_FIRST_EXCESS`)."""
    order = list(layers)
    if parent_grazing is not None and parent_grazing > FUZZ_FIRST_EXCESS and "fuzz" in order and "coat" in order:
        order.remove("fuzz")
        order.insert(order.index("coat"), "fuzz")
    if parent_chroma is not None and parent_chroma > FILM_FIRST_CHROMA and "thin_film" in order:
        order.remove("thin_film")
        order.insert(0, "thin_film")
    return tuple(order)


# ------------------------------------------------------------------------------------------ result

@dataclass
class Candidate:
    base: str
    layers: Tuple[str, ...]
    cost: float
    k: int
    bic: float
    converged: bool
    iterations: int
    seconds: float
    stop_reason: str = ""
    """Why the solver stopped unconverged, where it says (stock optimistix solvers), else ''."""
    whiteness: Optional[Whiteness] = None
    """Its residual's noise test: over the noise test's samples where that ran, else on the search's subset
    (None where the samples have no neighbours)."""
    within_rounding: Optional[float] = None
    """The share of the observed values it reproduces to within their code values' rounding (None for
    float data)."""
    rounding_excess: Optional[float] = None
    """The share of its residual's squares beyond the rounding (None for float data)."""
    ends_search: bool = False
    """It passed the noise test or the rounding test over NOISE_TEST_SAMPLES (see the notes above WHITE_Z)."""
    chroma: Optional[float] = None
    """The chromatic share of its residual on the search's subset (:func:`_chroma`), which orders the layer
    round that extends it (None where it has no smooth part, or for the refine)."""
    grazing_excess: Optional[float] = None
    """How much brighter the data are than it at grazing views, on the search's subset (:func:`_grazing_excess`),
    which orders the layer round after it (see :data:`FUZZ_FIRST_EXCESS`)."""

    @property
    def label(self) -> str:
        return "+".join((self.base,) + self.layers)


@dataclass
class FitResult:
    """What a fit returns: the material and everything needed to judge it."""

    material: Material
    structure: Structure
    candidate: Candidate
    candidates: List[Candidate]
    free: Tuple[str, ...]
    frozen: Dict[str, str]
    disabled: Tuple[str, ...]
    undetermined: Dict[str, str]
    std_errors: Dict[str, Any]
    correlations: List[Tuple[str, str, float]]
    metrics: Dict[str, Any]
    per_image: List[Dict[str, Any]]
    samples_used: int
    samples_dropped: Dict[str, int]
    solver: str
    iterations: int
    converged: bool
    wall_time: float
    compile_time: float
    history: List[Tuple[float, float, str]]
    warnings: List[str]
    predicted: np.ndarray = field(repr=False, default=None)
    samples: Any = field(repr=False, default=None)
    whiteness: Optional[Whiteness] = None
    """The final residual's noise test over every sample (see :class:`Whiteness`): a neighbour correlation
    near 0 says that what the material does not reproduce is noise; near 1, a smooth misfit that these
    OpenPBR parameters cannot fit (None where the samples are not pixels of images)."""
    within_rounding: Optional[float] = None
    """The share of every observed value that the fit reproduces to within its code value's rounding
    (``Samples.quantum``; None for float data)."""
    weight_floor: float = WEIGHT_FLOOR
    """The residuals' weight floor the fit used (see the module docstring)."""

    @property
    def parameters(self) -> Dict[str, Any]:
        return self.material.parameters

    def fit_section(self) -> dict:
        """The ``fit`` section of the material JSON."""
        return {
            "solver": self.solver,
            "structure": self.candidate.label,
            "masking": self.structure.masking,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": round(self.wall_time, 3),
            "compile_time_s": round(self.compile_time, 3),
            "free": list(self.free),
            "frozen": dict(self.frozen),
            "disabled": list(self.disabled),
            "undetermined": dict(self.undetermined),
            "metrics": self.metrics,
            "per_image": self.per_image,
            "samples_used": self.samples_used,
            "samples_dropped": self.samples_dropped,
            "std_errors": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.std_errors.items()},
            "strongest_correlations": [[a, b, round(c, 4)] for a, b, c in self.correlations],
            "candidates": [
                dict({"structure": c.label, "cost": c.cost, "free_parameters": c.k, "bic": c.bic,
                      "converged": c.converged, "iterations": c.iterations, "seconds": round(c.seconds, 3)},
                     **({"residual_whiteness": c.whiteness.as_dict()} if c.whiteness is not None else {}),
                     **({"within_rounding": round(c.within_rounding, 5), "rounding_excess": round(c.rounding_excess, 5)}
                        if c.within_rounding is not None else {}),
                     **({"residual_chroma": round(c.chroma, 4)} if c.chroma is not None else {}),
                     **({"grazing_excess": round(c.grazing_excess, 4)} if c.grazing_excess is not None else {}),
                     ends_search=c.ends_search)
                for c in self.candidates
            ],
            "criterion": f"BIC = m log(max(2 cost / m, max(16 eps, {SIGNIFICANCE})^2)) + k log m, layer kept "
                         f"when BIC falls by > {BIC_MARGIN}; search on <= {SEARCH_SAMPLES} samples (multi-starts "
                         f"screened by {SCREEN_STEPS}-step lm runs), refined on all unless the search's fit is "
                         f"already at the dtype's rounding level or reproduces every sample to {REFINE_BELOW:g}; "
                         f"the search also ends at a structure kept over its parent whose residual, over up to "
                         f"{NOISE_TEST_SAMPLES} samples, is spatially white (neighbour correlation + {WHITE_Z} "
                         f"standard errors <= {WHITE_CORRELATION}, >= {WHITE_MIN_PAIRS} pairs, the top 1 % of "
                         f"squared residuals <= {WHITE_ISOLATION} times their neighbours') or reproduces >= "
                         f"{ROUNDING_SHARE:.0%} of an integer image's values to within their rounding with <= "
                         f"{WHITE_CORRELATION} of its squares beyond it",
            "residual": f"relative: (pred - obs) / (|obs| + {self.weight_floor:g} mean|obs_c| + 1e-6)",
            **({"residual_whiteness": self.whiteness.as_dict()} if self.whiteness is not None else {}),
            **({"within_rounding": round(self.within_rounding, 5)} if self.within_rounding is not None else {}),
            "warnings": list(self.warnings),
        }

    def __repr__(self) -> str:
        m = self.metrics
        lines = [
            f"FitResult({self.candidate.label}"
            f"{'' if self.structure.masking == MASKINGS[0] else ', ' + self.structure.masking + ' masking'}, "
            f"{'converged' if self.converged else 'NOT converged'}, "
            f"{self.iterations} iterations, {self.wall_time:.2f} s (compile {self.compile_time:.2f} s))",
            f"  relative RMSE {m['relative_rmse']:.3g}, RMSE {m['rmse']:.3g}, PSNR {m['psnr_db']:.1f} dB, "
            f"{self.samples_used} samples",
        ]
        if self.whiteness is not None:
            w = self.whiteness
            verdict = ("white: what is left is noise" if w.white else
                       "below the significance floor" if m["relative_rmse"] <= SIGNIFICANCE else
                       "correlated between neighbours: a smooth misfit is left")
            lines.append(f"  residual neighbour correlation {w.correlation:.4f} ± {w.error:.4f}: {verdict}")
        for k in self.free:
            v = self.material.parameters[k]
            se = self.std_errors.get(k)
            if k in self.undetermined:
                continue
            if isinstance(v, tuple):
                vs = "(" + ", ".join(f"{c:.4g}" for c in v) + ")"
                ss = " (on its bound)" if se is None else " ± (" + ", ".join(f"{c:.2g}" for c in se) + ")"
            else:
                vs = f"{v:.4g}"
                ss = " (on its bound)" if se is None else f" ± {se:.2g}"
            lines.append(f"  {k:32s} {vs}{ss}")
        for k, why in self.undetermined.items():
            lines.append(f"  {k:32s} undetermined: {why}")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------ helpers

def _weights(observed: np.ndarray, share: float = WEIGHT_FLOOR) -> np.ndarray:
    floor = share * np.mean(np.abs(observed), axis=0) + 1e-6
    return 1.0 / (np.abs(observed) + floor)


def _initial_values(samples: Samples, start: Mapping[str, Any]) -> Dict[str, Any]:
    """Starting values from the data: albedo from low-specular samples, emission from unlit ones."""
    v = dict(start)
    obs = np.asarray(samples.observed)
    ill = np.asarray(samples.illuminance)
    cos_i = np.clip(np.asarray(samples.wi)[..., 2], 0.0, None)
    irr = np.sum(ill * cos_i[..., None], axis=1)  # (N, 3)
    lit = irr.max(axis=1) > 0
    unlit = ~lit
    emission = np.zeros(3)
    if unlit.sum() >= 4:
        emission = np.median(obs[unlit] / np.asarray(samples.exposure)[unlit, None], axis=0)
    v["_emission_estimate"] = emission
    if lit.any():
        ratio = np.pi * (obs[lit] - emission) / np.maximum(irr[lit], 1e-9)
        albedo = np.percentile(ratio, 30, axis=0)
        v["_albedo_estimate"] = np.clip(albedo, 0.02, 0.95)
        # a metal's highlight has the colour of its F0: the brightest 2 % of reflectance ratios
        top = ratio[np.sum(ratio, axis=1) >= np.percentile(np.sum(ratio, axis=1), 98)]
        chroma = np.clip(np.mean(top, axis=0), 1e-3, None)
        v["_f0_estimate"] = np.clip(0.9 * chroma / chroma.max(), 0.02, 0.95)
    else:
        v["_albedo_estimate"] = np.full(3, 0.5)
        v["_f0_estimate"] = np.full(3, 0.9)
    return v


def _clip_start(name: str, x):
    """Keep starting values off the closed bounds (where the reparameterisation saturates)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range
    a = np.asarray(x, dtype=float)
    if spec.range_open[0] or not math.isfinite(hi):
        lo_m = lo + 1e-3 if not spec.range_open[0] else max(lo, 1e-3)
        return np.maximum(a, lo_m if lo == 0.0 else lo)
    width = hi - lo
    return np.clip(a, lo + 0.02 * width, hi - 0.02 * width)


def _layer_values(base: str, layers: Sequence[str], start: Mapping[str, Any], est: Mapping[str, Any],
                  from_data: bool = False):
    v = {k: x for k, x in start.items() if not k.startswith("_")}
    v["base_metalness"] = 1.0 if base == "metal" else 0.0
    if from_data:  # no user start: colours from the data
        key = "_f0_estimate" if base == "metal" else "_albedo_estimate"
        v["base_color"] = tuple(float(c) for c in est[key])
    for layer in LAYERS:
        w = LAYER_WEIGHT[layer]
        if layer in layers:
            if layer == "emission":
                e = np.asarray(est["_emission_estimate"])
                lum = float(max(e.max(), 1e-3)) if e.max() > 0 else max(float(v.get(w, 0.0)), 1.0)
                if float(v.get(w, 0.0)) == 0.0:
                    v[w] = lum
                    v["emission_color"] = tuple(np.clip(e / lum, 0.0, None) + 1e-3)
            elif float(v.get(w, 0.0)) == 0.0:
                v[w] = LAYER_START[w]
        else:
            v[w] = 0.0
    return v


def _free_for(values: Mapping[str, Any], base: str, user_free: Sequence[str], user_fixed: Sequence[str]):
    off = disabled({k: x for k, x in values.items() if PARAMETERS[k].type != "color3"})
    frozen: Dict[str, str] = {}
    free = []
    for n in NUMERIC_PARAMETERS:
        if n in user_fixed:
            frozen[n] = "fixed by the user"
        elif n in off:
            continue
        elif n in user_free:
            free.append(n)
        elif n == "base_metalness":
            frozen[n] = f"structure: {base} base"
        elif n in FIXED_BY_DEFAULT:
            frozen[n] = FIXED_BY_DEFAULT[n]
        elif n.startswith(UNOBSERVABLE_PREFIXES):
            frozen[n] = "not observable in reflection-only data"
        elif n in LAYER_WEIGHT.values() and float(values[n]) == 0.0:
            frozen[n] = "structure: layer absent"
        else:
            free.append(n)
    return tuple(free), frozen


def _as_dtype_values(values: Mapping[str, Any], dtype) -> Dict[str, Any]:
    out = {}
    for k, x in values.items():
        if PARAMETERS[k].type == "boolean":
            out[k] = bool(x)
        else:
            out[k] = device_array(x, dtype)  # converted on the host: no XLA call
    return out


# ------------------------------------------------------------------------------------------ fit

def fit(
    data,
    *,
    solver: str = "lm",
    init: Optional[Any] = None,
    freeze: Optional[Mapping[str, Any]] = None,
    free: Sequence[str] = (),
    structure: Any = "auto",
    dtype: str = "float32",
    max_steps: int = 100,
    rtol: Optional[float] = None,
    atol: Optional[float] = None,
    multistart: bool = True,
    max_samples: Optional[int] = None,
    weight_floor: float = WEIGHT_FLOOR,
    masking: str = MASKINGS[0],
    progress: Optional[Callable[[str], None]] = None,
) -> FitResult:
    """Fit an OpenPBR material to ``data`` (a capture folder, MERL/table file, or :class:`Samples`).

    * ``solver``: one of ``lm`` (default), ``optx-lm``, ``gauss-newton``, ``dogleg``, ``bfgs``.
    * ``init``: a Material, a mapping of values, or a ``.json``/``.mtlx`` path to start from.
    * ``freeze``: ``{name: value}`` held fixed; ``free``: names to fit that would otherwise be held.
    * ``structure``: ``"auto"`` (search, see the module docstring), or a string like
      ``"metal+coat"`` / ``"dielectric+fuzz+emission"`` to fit exactly that structure.
    * ``dtype``: ``float32`` (fast) or ``float64``.
    * ``weight_floor``: the share of each channel's mean added to every value's magnitude in its
      residual's weight (default 0.01; see the module docstring): larger weighs the dim values less.  The
      search's and the covariance's thresholds (``SIGNIFICANCE``, ``REFINE_BELOW``, the undetermined test)
      are in units of these weighted residuals, so they move with it; the reported ``relative_rmse`` does not.
    * ``masking``: the Smith masking-shadowing form of the model's microfacet lobes, ``"separable"`` (default)
      or ``"height_correlated"`` (see :func:`~openpbr_fit.evaluate_bsdf`); fit with the form of the renderer
      the material is for.
    """
    t_start = time.perf_counter()
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; allowed: {', '.join(SOLVERS)}")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    try:
        floor_ok = math.isfinite(float(weight_floor)) and float(weight_floor) > 0.0
    except (TypeError, ValueError):
        floor_ok = False
    if not floor_ok:
        raise ValueError(f"weight_floor (--weight-floor) {weight_floor!r}: expected a finite number > 0 (the share "
                         f"of each channel's mean in every residual's weight; default {WEIGHT_FLOOR:g})")
    weight_floor = float(weight_floor)
    try:
        masking_flag(masking)
    except ValueError as e:
        raise ValueError(f"{e} (--masking)") from None
    for option, value in (("max_steps (--max-steps)", max_steps), ("max_samples (--max-samples)", max_samples)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ValueError(f"{option} {value!r}: expected a positive integer")
    say = progress or (lambda msg: None)
    samples = data if isinstance(data, Samples) else load_samples(data)
    check_range(samples, dtype)  # values the working precision cannot hold fail here, before the solve
    if max_samples is not None:
        samples = samples.subsample(max_samples)

    start = defaults()
    if init is not None:
        if isinstance(init, Material):
            start.update(init.parameters)
        elif isinstance(init, Mapping):
            start.update(Material(init).parameters)
        else:
            start.update(Material.load(init).parameters)
    freeze = dict(freeze or {})
    for k, x in freeze.items():
        start[k] = check_value(k, x, where="freeze (--freeze)")
    for k in free:
        if k not in PARAMETERS or not PARAMETERS[k].is_numeric:
            raise ValueError(f"--free {k}: not a float/color3 OpenPBR parameter; see `openpbr-fit params`")
    est = _initial_values(samples, start)
    colours_from_data = init is None and "base_color" not in freeze

    with jax.enable_x64(dtype == "float64"):
        jdt = jnp.float64 if dtype == "float64" else jnp.float32
        obs = np.asarray(samples.observed, dtype=float)
        weights_all = _weights(obs, weight_floor)

        def host(a):  # converted with numpy: an eager jnp conversion compiles an XLA call per process
            return device_array(a, jdt)

        columns = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                       observed=obs, weight=weights_all)

        def arrays_of(sel):
            return {k: host(np.asarray(a)[sel]) for k, a in columns.items()}

        everything = np.arange(len(samples))
        coarse = len(samples) > SEARCH_SAMPLES
        pairs_all = _neighbour_pairs(samples, everything)  # for the noise test (see WHITE_Z)
        subset = _search_subset(len(samples), pairs_all) if coarse else everything
        arrays_search = arrays_of(subset)
        pairs_search = _neighbour_pairs(samples, subset)
        quantum = np.asarray(samples.quantum, dtype=float)
        rounding_all = quantum * weights_all if np.any(quantum > 0) else None  # the bound, as residuals are
        rounding_search = rounding_all[subset] if rounding_all is not None else None
        # every sample in chunks of the search's shape: the refine, the predictions and the curvature
        # below reuse the search's compiled functions (see _Chunks); only one chunk's Jacobian at a time
        chunks = _Chunks({k: np.asarray(a) for k, a in columns.items()}, len(subset), host)
        # the noise and rounding tests' samples: every chunk's, up to NOISE_TEST_SAMPLES (see WHITE_Z)
        n_test = min(len(chunks.starts), max(1, NOISE_TEST_SAMPLES // chunks.size))
        full_test = n_test == len(chunks.starts)
        test_sel = everything if full_test else np.arange(n_test * chunks.size)
        pairs_test = pairs_all if full_test or pairs_all is None else _neighbour_pairs(samples, test_sel)
        rounding_test = rounding_all[test_sel] if rounding_all is not None else None

        def noise_test(part: Partition, structure: Structure, u):
            """(Whiteness, share within the rounding, share of the squares beyond it, and the normal equations
            over every sample or None) of the residual at u over the tests' samples: one evaluation per chunk
            by the search's own compiled solve."""
            problems = chunks.problems(part, structure)[:n_test]
            cost, jtj, jtr, rs = _summed_normal_equations(problems, u, "lm", max_steps, tol_r, tol_a, residuals=True)
            r = chunks.join(rs) if full_test else np.concatenate(rs)
            white = _whiteness(r, pairs_test)
            within, excess = _rounding(r, rounding_test) if rounding_test is not None else (None, None)
            return white, within, excess, ((cost, jtj, jtr) if full_test else None)
        variance_floor = max(16.0 * float(jnp.finfo(jdt).eps), SIGNIFICANCE) ** 2
        tol_r = rtol if rtol is not None else (1e-5 if dtype == "float32" else 1e-9)
        tol_a = atol if atol is not None else (1e-6 if dtype == "float32" else 1e-10)
        m = int(obs.size)
        compile_spans: List[Tuple[float, float]] = []  # first calls (compile included), maybe overlapping
        history: List[Tuple[float, float, str]] = []
        seen: Dict[Tuple, Candidate] = {}
        fitted: Dict[Tuple, Dict[str, Any]] = {}
        record_lock = threading.Lock()
        search_over = threading.Event()  # set when the search has chosen: later candidates record nothing

        def run_candidate(base: str, layers: Tuple[str, ...], *args, **kwargs):
            with jax.enable_x64(dtype == "float64"):  # a thread-local setting: worker threads need it too
                seat = kwargs.get("round_over")
                if seat is None:
                    return fit_candidate(base, layers, *args, **kwargs)
                # a round's candidate stops as soon as one queued before it reaches the floor: before its
                # next compiled call, and between the stages of a build (its trace, lowering and compile);
                # a build of its waits while one queued before it is solving (see _Round.hold_build), and
                # traces after the builds of those queued before it that wait to trace too (_aot.urgency) or
                # have not yet asked (_aot.announced)
                seat.begin()
                try:
                    with _aot.cancel_when(seat.is_set, seat.hold_build), _aot.urgency(1 + seat.index), \
                            _aot.announced(kwargs.pop("announced")):
                        return fit_candidate(base, layers, *args, **kwargs)
                except _aot.Cancelled:
                    say(f"{'+'.join((base,) + tuple(layers)):40s} stopped: a candidate queued before it reached "
                        "the floor or the noise")
                    return None
                finally:
                    seat.end()

        def fit_candidate(base: str, layers: Tuple[str, ...], warm: Mapping[str, Any], starts: Sequence[Dict],
                          from_data: bool = False, data=None, final: bool = False, u_start=None,
                          round_over: Optional[_Seat] = None, parent: Optional[Candidate] = None):
            """One candidate structure; ``round_over``: its seat in its layer round (None for the bases and
            the final refine; see :class:`_Round`); ``parent``: the structure it extends (a round's candidate)."""
            data = arrays_search if data is None else data
            m_data = int(np.prod(data["observed"].shape))
            key = (base, tuple(sorted(layers)))
            if key in seen and not final:
                return seen[key]
            if not final and round_over is not None and round_over.is_set():
                # a candidate queued before it already fits below the floor or to the noise: not even compiled
                say(f"{'+'.join((base,) + tuple(layers)):40s} skipped: a candidate queued before it reached the "
                    "floor or the noise")
                return None
            t0 = time.perf_counter()
            values0 = _layer_values(base, layers, warm, est, from_data=from_data and colours_from_data)
            for k, x in freeze.items():
                values0[k] = start[k]
            fr, frozen_why = _free_for(values0, base, free, tuple(freeze))
            s = structure_of(values0).with_masking(masking)

            def problem_at(v: Mapping[str, Any]):
                """(values, partition, problem, u0) of a start at the values v, the free parameters kept off
                their bounds (frozen values stay exactly as given)."""
                v = {k: (x if k not in fr else tuple(_clip_start(k, x)) if PARAMETERS[k].type == "color3"
                         else float(_clip_start(k, x))) for k, x in v.items()}
                part = Partition(fr, {k: x for k, x in _as_dtype_values(v, jdt).items() if k not in fr})
                u0 = _packed(part, {n: x for n, x in _as_dtype_values(v, jdt).items() if n in fr},
                             np.dtype(jdt).name)
                return v, part, _Problem(part, s, **data), u0

            if starts == "film grid":
                # the film's solve is built beside its grid (that build depends only on the structure, the free
                # parameters and the shapes, not on the starts), unless a candidate queued before it is still
                # running: two builds of its own would then slow that one, which decides the round first
                solve_built = None
                if round_over is None or round_over.leads():
                    _, _, film_problem, film_u0 = problem_at(values0)
                    solve_built = _aot.beside(_prepare_solve, film_problem, film_u0, "lm", max_steps, tol_r, tol_a,
                                              jdt)
                starts = _film_starts(_Problem(_NO_PARTITION, s, **data), values0, jdt,
                                      {k: start[k] for k in FILM_NEUTRAL})
                if solve_built is not None:
                    solve_built.result()
            # the overrides that apply to this candidate's free parameters, each once
            unique: Dict[Tuple, Dict] = {}
            for extra in starts or [{}]:
                eff = {k: x for k, x in extra.items() if k in fr or k == "_fresh"}
                unique.setdefault(tuple(sorted(eff.items())), eff)
            starts = list(unique.values())
            # several starts are screened by the lm solver's short runs (successive halving, below), whatever
            # the solver: the stock ones run each solve to their own tolerance (a multi-start of full solves
            # took 150 s on the plastic capture with gauss-newton); the named solver then solves from the best
            screen = len(starts) > 1
            screener = "lm" if screen else solver
            label = "+".join((base,) + tuple(layers)) + (" (all samples)" if final else "")
            cancelled = (lambda: False) if final or round_over is None else round_over.is_set
            floor_cost = 0.5 * m_data * variance_floor  # the subset's cost at the floor
            # (the halving stops there when a refine on every sample follows a coarse search's choice)
            at_floor = floor_cost if coarse and not final else None
            normal_all = None  # the normal equations at u over every sample, when the noise test computed them

            shapes = []  # (partition, values, u) of this candidate's first start: what its results' functions take

            def floor_watch(c: float) -> None:
                # below the floor no other candidate of this round can beat this one by the margin; a solve
                # only lowers its cost, so a start at the floor already decides the round (every cost of
                # this candidate's solves comes through here)
                if final or not math.isfinite(c):
                    return
                if c > floor_cost:
                    if (shapes and parent is not None and round_over is not None and round_over.index == 0
                            and c <= LIKELY_SHARE * parent.cost):
                        prebuild(key, s, *shapes[0])  # likely the chosen one, though not at the floor (yet)
                    return
                if round_over is not None:
                    round_over.set()
                if shapes:  # likely the chosen one: its results' functions are built beside its solve
                    prebuild(key, s, *shapes[0])

            runs = []
            for j, extra in enumerate(starts):
                if j and cancelled():
                    break
                v = dict(values0)
                if extra.get("_fresh"):  # not warm-started: from the data, like a base
                    v = _layer_values(base, layers, start, est, from_data=colours_from_data)
                    v.update({k: start[k] for k in freeze})
                v.update({k: x for k, x in extra.items() if k in fr})
                v, part, problem, u0 = problem_at(v)
                if not shapes:
                    shapes.append((part, v, u0))
                if u_start is not None and u_start[0] == fr:
                    u0 = u_start[1]  # the search's own optimum (not clipped off the bounds again)
                tc = time.perf_counter()
                run = _solve_in_pieces(problem, u0, SCREEN_STEPS if screen else max_steps, screener, max_steps,
                                       tol_r, tol_a, jdt, None if screen else label, say, cancelled=cancelled,
                                       on_cost=floor_watch)
                if j == 0:
                    compile_spans.append((tc, time.perf_counter()))  # the first call includes the compile
                runs.append((run, part, problem, v))
            # successive halving: the best quarter (at least two) of the screened starts run 2 x SCREEN_STEPS
            # more steps, then the best of those goes on to convergence
            runs.sort(key=_run_cost)
            if screen and len(runs) > 2 and not cancelled():
                def go_on(entry):
                    run, part, problem, v = entry
                    u, cost, ok, n, jtj, lam, _, _ = run
                    more = _solve_in_pieces(problem, u, 2 * SCREEN_STEPS, screener, max_steps, tol_r, tol_a,
                                            jdt, None, say, lam, cancelled, floor_watch)
                    return (more[:3] + (n + more[3],) + more[4:], part, problem, v)

                runs = _halving(runs, go_on, at_floor)
            (u, cost, ok, steps, jtj, lam, why, resid), part, problem, v_start = runs[0]
            if screen and (not ok or solver != screener) and not cancelled():
                # the best screened start goes on to convergence, with the named solver
                u, cost, ok, more, jtj, lam, why, resid = _solve_in_pieces(
                    problem, u, max_steps - steps, solver, max_steps, tol_r, tol_a, jdt, label, say, lam, cancelled,
                    floor_watch)
                steps += more
            if not final and search_over.is_set():
                return None  # a straggler of a finished round (see _gather_round): its result is not used
            k = part.size
            # the residual variance is floored at the dtype's rounding level: below it, a better fit only
            # fits rounding noise and must not buy a layer
            bic = m_data * math.log(max(2.0 * cost / m_data, variance_floor)) + k * math.log(m_data)
            searched = not final and data is arrays_search
            r_search = np.asarray(resid, dtype=float).reshape(-1, 3) if searched else None
            white = _whiteness(r_search, pairs_search) if searched else None
            within, excess = (_rounding(r_search, rounding_search) if searched and rounding_search is not None
                              else (None, None))
            ends = False
            # the noise and rounding tests over more samples, for a candidate that the subset does not
            # contradict and that would be kept over its parent (a layer round's candidates; see WHITE_Z)
            kept = parent is None or (cost < parent.cost * (1.0 - LAYER_MIN_GAIN) and bic < parent.bic - BIC_MARGIN)
            if searched and kept and (solver == "lm" or screen) and not cancelled() and (
                    (white is not None and white.plausible) or (within is not None and within >= ROUNDING_SHARE - ROUNDING_SCREEN)):
                # (a subset of every sample is already the tests' samples: its residual decides)
                white_t, within_t, excess_t, normal_all = noise_test(part, s, u) if coarse else (white, within, excess,
                                                                                                 None)
                white = white_t if white_t is not None else white
                within, excess = (within_t, excess_t) if within_t is not None else (within, excess)
                ends = bool((white_t is not None and white_t.white)
                            or (within_t is not None and within_t >= ROUNDING_SHARE and excess_t <= LAYER_MIN_GAIN))
            if ends and round_over is not None:
                round_over.set()  # as at the floor: no later candidate of the round can gain a layer's worth
            if ends:
                prebuild(key, s, part, v_start, u)
            cand = Candidate(base, tuple(layers), cost, k, bic, ok, steps, time.perf_counter() - t0, why, white,
                             within, excess, ends, _chroma(r_search, pairs_search) if searched else None,
                             _grazing_excess(r_search, data["wo"]) if searched else None)
            if final:
                fitted[key] = dict(u=u, part=part, problem=problem, frozen_why=frozen_why, structure=s, jtj=jtj,
                                   start=v_start)
                history.append((time.perf_counter() - t_start, cost, cand.label + " (all samples)"))
                say(f"{cand.label + ' (all samples)':40s} cost {cost:.4g}  {steps} steps  {cand.seconds:.1f} s")
                return cand
            with record_lock:
                if search_over.is_set():
                    return None
                seen[key] = cand
                fitted[key] = dict(u=u, part=part, problem=problem, frozen_why=frozen_why, structure=s, jtj=jtj,
                                   start=v_start, normal_at_u=normal_all if ends else None)
                history.append((time.perf_counter() - t_start, cost, cand.label))
            say(f"{cand.label:40s} cost {cost:.4g}  BIC {bic:.1f}  {steps} steps  {cand.seconds:.1f} s")
            return cand

        # the functions that the results below need for the chosen structure (its prediction over a chunk,
        # and dx/du) are built as soon as a candidate looks chosen (it reached the floor or the noise),
        # in a thread of their own beside the rest of the search; one that the search does not choose
        # stops between the stages of its build
        prebuilt: Dict[Tuple, Any] = {}
        chosen_key: List[Optional[Tuple]] = []  # set once the search has chosen (None: it failed)
        prebuilder = ThreadPoolExecutor(max_workers=1)

        no_refine = threading.Event()  # set once the search's result needs no refine

        def build_results_functions(part: Partition, s: Structure, v: Mapping[str, Any], u) -> None:
            with jax.enable_x64(dtype == "float64"):  # thread-local, as in run_candidate
                # beside the prediction's build: the refine's two compiled LM steps (on the host's normal
                # equations over every sample), which the refine waits for if it comes, and which stop between
                # build stages if it does not; and the small ones of the partition that the results need,
                # dx/du and the values at u, which do not wait behind those (on thin_film no refine follows)
                def refine_steps():
                    with _aot.also_cancel_when(no_refine.is_set):
                        prepare_summed(u, rtol=tol_r, box=part.box(jdt), diag_floor=REFINE_DIAG_FLOOR)

                def small():
                    _dx_du(part, u)
                    _unpacked(part, u)

                if coarse and solver == "lm" and not no_refine.is_set():
                    _aot.beside(refine_steps)
                side = _aot.beside(small)
                _prediction(chunks.problems(_NO_PARTITION, s)[0], _as_dtype_values(v, jdt))
                side.result()

        def prebuild(key: Tuple, s: Structure, part: Partition, v: Mapping[str, Any], u) -> None:
            def job():
                try:
                    with _aot.cancel_when(lambda: bool(chosen_key) and chosen_key[0] != key):
                        build_results_functions(part, s, v, u)
                except _aot.Cancelled:
                    pass

            with record_lock:
                if key not in prebuilt and not search_over.is_set():
                    prebuilt[key] = prebuilder.submit(job)

        def values_of(key):
            """Fitted values; the frozen ones exactly as given (not rounded through the solver's dtype)."""
            f = fitted[key]
            out = as_python(_unpacked(f["part"], f["u"]))
            out.update({k: x for k, x in f["start"].items() if k not in f["part"].free})
            return out

        def normal_of(key):
            """u -> (½‖r‖², JᵀJ, Jᵀr) over every sample for the structure ``key`` (its partition): summed over
            the chunks, each evaluated by the search's own compiled solve (one step: an evaluation at u)."""
            problems = chunks.problems(fitted[key]["part"], fitted[key]["structure"])
            return lambda u: _summed_normal_equations(problems, u, solver, max_steps, tol_r, tol_a)

        float64_chunks: List[_Chunks] = []  # every sample as float64 chunks, built once when first needed

        def in_float64(part: Partition, u):
            """(every sample's float64 chunks, the partition with float64 frozen values, u in float64)."""
            if not float64_chunks:
                float64_chunks.append(_Chunks({k: np.asarray(a) for k, a in columns.items()}, chunks.size,
                                              lambda a: device_array(a, jnp.float64)))
            part64 = Partition(part.free, _as_dtype_values(part.frozen, jnp.float64))
            return float64_chunks[0], part64, device_array(np.asarray(u, dtype=float), jnp.float64)

        def precise_curvature(part: Partition, s: Structure, u):
            """½‖r‖², JᵀJ, Jᵀdiag(r²)J over every sample and dx/du at u, evaluated in float64 (for a
            covariance that float32 cannot resolve; see COVARIANCE_RCOND)."""
            with jax.enable_x64(True):
                ch, part64, u64 = in_float64(part, u)
                problems = ch.problems(part64, s)
                cost, jtj, _, rs = _summed_curvature(problems, u64)
                meat = _summed_curvature(_residual_weighted(problems, rs, lambda a: device_array(a, jnp.float64)),
                                         u64)[1]
                return cost, jtj, meat, np.asarray(_dx_du(part64, u64), dtype=float)

        def unresolved_in_float32(part: Partition, u, jtj, values: Mapping[str, Any]) -> bool:
            """Whether float32's JᵀJ at u (over every sample) leaves a direction unresolved among the parameters
            that pass the undetermined test's linear screen (see COVARIANCE_RCOND; the others, such as a base's
            lobe hidden under a coat, are judged by the range scan)."""
            jtj_x, live = _in_parameter_space(np.asarray(jtj, dtype=float), np.asarray(_dx_du(part, u), dtype=float))
            return _unresolved_among(jtj_x, live & _strong(part, values, jtj_x, m))

        def polish(part: Partition, s: Structure, u):
            """LM steps in float64 over every sample from u: (u, ½‖r‖² there, ½‖r‖² at the start, steps,
            converged).  Along a direction that float32's JᵀJ cannot resolve, its solve stops wherever its steps
            became too small to measure."""
            with jax.enable_x64(True):
                ch, part64, u64 = in_float64(part, u)
                normal = lambda y_: ch.curvature(part64, s, y_)[:3]  # noqa: E731
                at0 = normal(u64)
                y, cost, ok, n, _, _, _ = solve_summed(normal, u64, m, steps=POLISH_STEPS, rtol=1e-10,
                                                       box=part64.box(jnp.float64), at_y0=at0)
                return np.asarray(y, dtype=float), cost, float(at0[0]), n, ok

        def refine_summed(key, cand: Candidate, at_u=None) -> Candidate:
            """The chosen structure's ``lm`` solve on every sample, from the search's optimum (``at_u``: the
            normal equations there, when already evaluated); the LM steps are taken on the host
            (``solve_summed``)."""
            f0 = fitted[key]
            normal = normal_of(key)
            label = cand.label + " (all samples)"
            t0 = time.perf_counter()

            def progress(n, cost):
                if n % PROGRESS_STEPS == 0:
                    say(f"  {label}: step {n}, cost {cost:.4g}, {time.perf_counter() - t0:.1f} s")

            u, cost, ok, steps, jtj, _, _ = solve_summed(
                normal, f0["u"], m, steps=max_steps, rtol=tol_r, box=f0["part"].box(jdt), progress=progress,
                diag_floor=REFINE_DIAG_FLOOR, at_y0=at_u, stop_cost=0.5 * m * REFINE_BELOW ** 2)
            why = "" if math.isfinite(cost) else "non-finite cost"
            out = Candidate(cand.base, cand.layers, cost, f0["part"].size, cand.bic, ok and not why, steps,
                            time.perf_counter() - t0, why)
            fitted[key] = dict(f0, u=u, jtj=jtj)
            history.append((time.perf_counter() - t_start, cost, label))
            say(f"{label:40s} cost {cost:.4g}  {steps} steps  {out.seconds:.1f} s")
            return out

        rough_starts = ([{"specular_roughness": r, "specular_roughness_anisotropy": a} for r in ROUGHNESS_STARTS
                         for a in ANISOTROPY_STARTS] if multistart else [{}])
        emitting = bool(np.any(est["_emission_estimate"] > 0))  # unlit pixels that are not black
        pool = ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 2)))
        try:  # the pool is shut down on every path (its idle workers would keep the process alive)
            # in a layer round the first candidate (in queue order) that reaches the floor ends the later ones'
            # solves (see _Round; the bases always run to the end: a metal must beat the dielectric by the margin)
            if structure == "auto":
                # anisotropy is part of each base (an isotropic truth ends on its bound 0 and is dropped
                # below), and so is emission when unlit pixels glow
                base_layers = ("anisotropic",) + (("emission",) if emitting else ())
                # candidates of one round are independent: they run in threads, so that their builds (most of
                # a cold fit's time) overlap: one's trace (which holds the GIL, see _aot.urgency) beside another's
                # XLA compile
                bases = list(pool.map(lambda b: run_candidate(b, tuple(sorted(base_layers)), start, rough_starts,
                                                              from_data=True), ("dielectric", "metal")))
                # metalness 0 is the specification's default: a metal must score better by the margin, and
                # a dielectric that already fits below the floor is kept
                below = [2.0 * b.cost / arrays_search["observed"].size <= variance_floor for b in bases]
                best = bases[1] if bases[1].bic < bases[0].bic - BIC_MARGIN and not below[0] else bases[0]
                # the first layer round extends both bases (a metal under a thin film or coat can look less
                # like a bare metal than like a dielectric); later rounds extend the best structure only
                parents = sorted(bases, key=lambda c: c.bic)  # the better base's extensions are queued first
                # ... and the worse base is extended only when it is not far off (a metal under a film can
                # look like a dielectric, but a base BASE_RATIO times worse than the other is not that)
                parents = [c for c in parents if c.cost <= BASE_RATIO * parents[0].cost or c is parents[0]]

                def settled(c: Candidate) -> Optional[str]:
                    """Why no layer has enough left to fit (below the floor, or fitted to the noise or the
                    rounding), or None."""
                    if 2.0 * c.cost / arrays_search["observed"].size <= variance_floor:
                        return ""
                    if not c.ends_search:
                        return None
                    w = c.whiteness
                    return (f"residual is spatially white (neighbour correlation {w.correlation:.4f} ± "
                            f"{w.error:.4f}, {w.pairs} pairs)" if w is not None and w.white else
                            f"reproduces {100 * c.within_rounding:.1f} % of the values to within their code "
                            "values' rounding")

                while True:
                    why = settled(best)
                    if why is not None:
                        if why:
                            say(f"{best.label:40s} {why}: the search stops")
                        break
                    jobs = []
                    for parent in parents:
                        warm = values_of((parent.base, tuple(sorted(parent.layers))))
                        order = _layer_order(parent.chroma, parent_grazing=parent.grazing_excess)
                        jobs += [(parent, layer, warm) for layer in order
                                 if layer not in parent.layers and (layer != "emission" or emitting)]
                    rnd = _Round(len(jobs))
                    # each candidate's urgency is announced before any starts: a later one's first trace then
                    # waits for an earlier one's, whichever thread asks first (see _aot.announce)
                    tokens = [_aot.announce(1 + j) for j in range(len(jobs))]
                    futures = []
                    try:
                        for j, job in enumerate(jobs):
                            fut = pool.submit(run_candidate, job[0].base, tuple(sorted(job[0].layers + (job[1],))),
                                              job[2], _layer_starts(job[1]) if multistart else [{}],
                                              round_over=rnd.seat(j), parent=job[0], announced=tokens[j])
                            # (a candidate cancelled before it starts withdraws its announcement too)
                            fut.add_done_callback(lambda _, t=tokens[j]: t.withdraw())
                            futures.append(fut)
                    except BaseException:  # none may stay announced: it would hold this process's later builds
                        for token in tokens:
                            token.withdraw()
                        raise
                    trials = _gather_round(futures, rnd)
                    trials = [c for c in trials if c is not None]  # None: skipped once the round was over
                    # a layer must also lower the cost by LAYER_MIN_GAIN: with noise, a warm-started layer's
                    # longer solve alone can buy the BIC's margin
                    trials = [c for c in trials if c.cost < best.cost * (1.0 - LAYER_MIN_GAIN)]
                    challenger = min(trials, key=lambda c: c.bic) if trials else None
                    if challenger is None or challenger.bic >= best.bic - BIC_MARGIN:
                        break
                    best = challenger
                    parents = [best]
            else:
                parts = str(structure).split("+")
                base, layers = parts[0], tuple(sorted(parts[1:]))
                if base not in ("dielectric", "metal") or any(l not in LAYERS for l in layers):
                    raise ValueError(f"structure {structure!r}: expected 'dielectric' or 'metal' followed by "
                                     f"'+layer' from {', '.join(LAYERS)}")
                starts = rough_starts
                for layer in layers if multistart else ():  # the layers' own known minima (not the film's grid)
                    if isinstance(LAYER_STARTS.get(layer), list):
                        starts = [dict(a, **c) for a in starts for c in LAYER_STARTS[layer]]
                if multistart and "thin_film" in layers:
                    # as in the search: the structure without the film first, then the film from the grid of
                    # its optical thickness at that fit's values (from the default start alone, a film lands
                    # in one of its cost's many narrow basins)
                    under = tuple(l for l in layers if l != "thin_film")
                    run_candidate(base, under, start, starts, from_data=True)
                    best = run_candidate(base, layers, values_of((base, under)), _layer_starts("thin_film"))
                else:
                    best = run_candidate(base, layers, start, starts, from_data=True)

            with record_lock:
                search_over.set()
                candidates = list(seen.values())
        except BaseException:
            chosen_key.append(None)  # prebuilds still queued or running stop
            raise
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
            prebuilder.shutdown(wait=False)
        key = (best.base, tuple(sorted(best.layers)))
        chosen_key.append(key)
        m_search = int(arrays_search["observed"].size)
        # the results' functions of the chosen structure, unless already built (see prebuild), are built
        # in a thread beside the refine, whose time is spent in XLA with the GIL released
        f_chosen = fitted[key]
        early = prebuilt.get(key)

        def results_functions():
            if early is not None:
                early.result()  # (the prebuild first: what it built is then in memory)
            build_results_functions(f_chosen["part"], f_chosen["structure"], values_of(key), f_chosen["u"])

        builder = ThreadPoolExecutor(max_workers=1)  # not queued behind a prebuild of another structure
        ready = builder.submit(results_functions)
        builder.shutdown(wait=False)
        # refine the chosen structure on every sample, from the search's values -- unless the subset
        # fit is already at the dtype's rounding level (more samples cannot change what it found)
        refined = coarse and 2.0 * best.cost / m_search > (16.0 * float(jnp.finfo(jdt).eps)) ** 2
        at_u = None
        if refined:  # ... or unless its values already fit every sample to REFINE_BELOW (noise-free data)
            if solver == "lm":  # the normal equations at u over all samples: also the refine's first step
                at_u = fitted[key].get("normal_at_u") or normal_of(key)(fitted[key]["u"])
                cost_all = at_u[0]
            else:
                ready.result()  # the prediction is being built beside: not a second build of it here
                r_full = (chunks.predict(fitted[key]["structure"],
                                         _as_dtype_values(values_of(key), jdt)) - obs) * weights_all
                cost_all = 0.5 * float(np.sum(r_full ** 2))
            refined = not 2.0 * cost_all / m <= REFINE_BELOW ** 2
        if not refined:
            no_refine.set()  # the refine's steps are not built any further
        if refined:
            search_cost = best
            if solver == "lm":
                best = refine_summed(key, best, at_u)
            else:  # the stock solvers take one residual function: all samples at once
                best = run_candidate(best.base, best.layers, values_of(key), [{}], data=arrays_of(everything),
                                     final=True, u_start=(fitted[key]["part"].free, fitted[key]["u"]))
            best = dataclasses.replace(best, bic=search_cost.bic)
        ready.result()
        f = fitted[key]
        part, u = f["part"], f["u"]
        precise = False  # the covariance from float64's JᵀJ
        # (f["jtj"] is over every sample once refined, else over the search's subset)
        jtj_all = None if f["jtj"] is None else np.asarray(f["jtj"], dtype=float) * (1.0 if refined or not coarse
                                                                                       else m / m_search)
        if dtype == "float32" and solver == "lm" and jtj_all is not None and part.size and unresolved_in_float32(
                part, u, jtj_all, values_of(key)):
            tp = time.perf_counter()
            u64, cost64, cost_start, n64, ok64 = polish(part, f["structure"], u)
            precise = True
            if math.isfinite(cost64) and cost64 <= cost_start:
                u = device_array(u64, jdt)
                fitted[key] = f = dict(f, u=u)
                best = dataclasses.replace(best, cost=cost64, iterations=best.iterations + n64)
                history.append((time.perf_counter() - t_start, cost64, best.label + " (float64)"))
                say(f"{best.label + ' (float64)':40s} cost {cost64:.4g}  {n64} steps  "
                    f"{time.perf_counter() - tp:.1f} s" + ("" if ok64 else "  (not converged)"))
        values = values_of(key)
        warnings_out: List[str] = []

        weight = weights_all

        def residuals_of(vals):
            return (chunks.predict(f["structure"], _as_dtype_values(vals, jdt)) - obs) * weight

        def cost_of(vals):
            return 0.5 * float(np.sum(residuals_of(vals) ** 2))

        # snap values that ended next to a closed bound onto it, when the cost does not grow
        cost_now = cost_of(values)
        r_values = None  # residuals at the final values, for the range scans below (computed once)
        at_bound = set()
        for name in part.free:
            spec = PARAMETERS[name]
            chans = values[name] if spec.type == "color3" else (values[name],)
            snapped = tuple(near_bound(name, c) if near_bound(name, c) is not None else c for c in chans)
            if snapped == tuple(chans):
                if any(near_bound(name, c, tol=0.0) is not None for c in chans):
                    at_bound.add(name)  # the solver already reached the bound exactly
                continue
            trial = dict(values)
            trial[name] = snapped if spec.type == "color3" else snapped[0]
            c = cost_of(trial)
            if c <= cost_now * (1.0 + 1e-4) + 1e-12:
                values, cost_now = trial, min(c, cost_now)
                at_bound.add(name)
        # a layer that the fit does not need is left out: when its weight is 0 already, or when switching
        # it off keeps the cost within the floor (e.g. anisotropy of a base lobe the coat's IOR hides)
        floor_cost = 0.5 * m * variance_floor
        for layer in best.layers:
            w = LAYER_WEIGHT[layer]
            if float(values[w]) == 0.0:
                continue
            trial = dict(values)
            trial[w] = 0.0
            c = cost_of(trial)
            if c <= max(cost_now * (1.0 + LAYER_MIN_GAIN), floor_cost):
                values, cost_now = trial, c
        dropped_layers = tuple(l for l in best.layers if float(values[LAYER_WEIGHT[l]]) == 0.0)
        if dropped_layers:
            best = dataclasses.replace(best, layers=tuple(l for l in best.layers if l not in dropped_layers))
        if "emission" in best.layers:  # renormalise luminance x colour so max(colour) = 1
            col = np.asarray(values["emission_color"], dtype=float)
            mx = float(col.max())
            if mx > 0:
                values["emission_luminance"] = float(values["emission_luminance"]) * mx
                values["emission_color"] = tuple(float(c) for c in col / mx)

        # the sandwich covariance (JᵀJ)⁻¹ Jᵀdiag(r²)J (JᵀJ)⁻¹ at u over every sample, mapped to parameter space:
        # the residuals' variance differs between samples (a highlight's relative noise against the dim
        # pixels' residuals, which the weight's floor keeps small), and one pooled variance σ²·(JᵀJ)⁻¹ would
        # take the dim pixels' for the highlight's parameters
        dxdu = None
        problems = chunks.problems(part, f["structure"])
        if precise:
            cost_u, jtj, meat, dxdu = precise_curvature(part, f["structure"], u)
        elif solver == "lm":  # one evaluation per chunk by the search's own compiled solve, twice
            cost_u, jtj, _, rs = _summed_normal_equations(problems, u, "lm", max_steps, tol_r, tol_a, residuals=True)
            meat = _summed_normal_equations(_residual_weighted(problems, rs, host), u, "lm", max_steps, tol_r, tol_a)[1]
        else:
            cost_u, jtj, _, rs = _summed_curvature(problems, u)
            meat = _summed_curvature(_residual_weighted(problems, rs, host), u)[1]
        jtj, meat = np.asarray(jtj, dtype=float), np.asarray(meat, dtype=float)
        k = part.size
        dof = max(m - k, 1)
        s2 = 2.0 * float(cost_u) / dof
        labels = part.labels()
        std: Dict[str, Any] = {}
        correlations: List[Tuple[str, str, float]] = []
        undetermined: Dict[str, str] = {}
        if k:
            dxdu = np.asarray(_dx_du(part, u), dtype=float) if dxdu is None else dxdu
            # curvature in parameter space: J_x = J_u / (dx/du), well scaled even next to a bound
            jtj_x, live = _in_parameter_space(jtj, dxdu)
            cov_x = np.zeros_like(jtj)
            pooled = np.zeros(k)  # diag((JᵀJ)⁻¹): the undetermined test's scale (below)
            unresolved = np.zeros(k, bool)  # on a direction that JᵀJ does not resolve
            cut_weak = np.zeros(k, bool)  # ... of float32 among weak parameters only: for the range scan
            strong = _strong(part, values, jtj_x, m)
            if live.any():
                sub = np.ix_(live, live)
                cov_l, bad = _covariance(jtj_x[sub], COVARIANCE_RCOND["float64" if precise else dtype])
                if dtype == "float32" and not precise and bad.any():
                    if _unresolved_among(jtj_x, live & strong):  # JᵀJ again in float64 (compiled for this only)
                        say(f"{best.label:40s} covariance in float64: float32 leaves a direction unresolved")
                        _, jtj, meat, dxdu = precise_curvature(part, f["structure"], u)
                        jtj_x, _ = _in_parameter_space(jtj, dxdu, live)
                        cov_l, bad = _covariance(jtj_x[sub], COVARIANCE_RCOND["float64"])
                    else:  # among weak parameters only: float32 cannot tell, and the range scan judges them
                        cut_weak[live], bad = bad, np.zeros_like(bad)
                meat_x, _ = _in_parameter_space(meat, dxdu, live)
                cov_x[sub] = cov_l @ meat_x[sub] @ cov_l * (m / dof)  # (with the small-sample factor m / (m - k))
                pooled[live] = np.clip(np.diag(cov_l), 0.0, None)
                unresolved[live] = bad
            sd = np.sqrt(np.clip(np.diag(cov_x), 0.0, None))
            i = 0
            for name in part.free:
                c = PARAMETERS[name].channels
                std[name] = tuple(float(x) for x in sd[i:i + c]) if c == 3 else float(sd[i])
                i += c
            var = np.clip(np.diag(cov_x), 0.0, None)
            denom = np.sqrt(np.outer(var, var))
            with np.errstate(invalid="ignore", divide="ignore"):
                corr = np.where(denom > 0, cov_x / denom, 0.0)
            pairs = [(labels[a], labels[b], float(corr[a, b])) for a in range(k) for b in range(a + 1, k)
                     if labels[a].split("[")[0] != labels[b].split("[")[0]]
            correlations = sorted(pairs, key=lambda t: -abs(t[2]))  # the top 5 are kept below
            slices, i = {}, 0
            for name in part.free:
                slices[name] = slice(i, i + PARAMETERS[name].channels)
                i += PARAMETERS[name].channels
            i = 0
            for name in part.free:
                c = PARAMETERS[name].channels
                width = _width(name, values)
                # judged at no less than the SIGNIFICANCE level of residual: on noise-free data every
                # parameter has a tiny standard error, also one that moves the images by < 0.1 % over its range
                # (the pooled form: the test asks what residuals at that level would leave undetermined, while
                # the sandwich's scale comes from where this fit's own residuals lie)
                sdv = np.sqrt(pooled[i:i + c] * max(s2, SIGNIFICANCE ** 2))
                # linear screen (loose, see _strong): the range scan then decides by the largest change of any
                # sample
                weak = not strong[i]
                if weak and r_values is None:
                    r_values = residuals_of(values)
                flat = np.any(sdv > 0.5 * width) or (weak and _flat_over_range(name, values, residuals_of,
                                                                                 r_values))
                tied = [n2 for n2 in part.free if n2 != name and unresolved[slices[n2]].any()]
                if unresolved[i:i + c].any():  # (its std from the resolved directions only would be far too small)
                    std[name] = None
                    undetermined[name] = ("it trades off against " + ", ".join(tied or ["itself"]) + " in a "
                                          "combination that the data do not resolve")
                elif name in at_bound:
                    std[name] = None  # one-sided: the value sits on its bound
                    if flat:  # ... and moving it off the bound would barely change the images
                        undetermined[name] = "on its bound, where the data barely constrain it"
                elif flat:
                    undetermined[name] = ("the data barely constrain it (its standard error at a residual of "
                                          "0.1 % spans its range, or its whole range changes no pixel by 0.1 %)")
                elif cut_weak[i:i + c].any():
                    std[name] = None  # on a direction float32 cannot resolve: its uncertainty is not known
                i += c
        for n in NUMERIC_PARAMETERS:
            if n.startswith(UNOBSERVABLE_PREFIXES) and n in f["frozen_why"] and n not in disabled(
                    {k2: x for k2, x in values.items() if PARAMETERS[k2].type != "color3"}):
                undetermined.setdefault(n, "not observable in reflection-only data; left at its given value")
        if not best.converged:
            warnings_out.append(f"the {solver} solver stopped before meeting its tolerance: {best.stop_reason}"
                                if best.stop_reason else
                                f"the solver did not meet its tolerance within {max_steps} steps")
        # the inputs of a layer removed above are disabled now: they are no longer fitted values (they
        # keep the candidate's start, which renders the same) and are reported as disabled, not free
        off = disabled({k2: x for k2, x in values.items() if PARAMETERS[k2].type != "color3"})
        free_out = tuple(n for n in part.free if n not in off)
        for name in set(part.free) - set(free_out):
            values[name] = start[name]
            std.pop(name, None)
            undetermined.pop(name, None)
        # (pairs with a parameter on its bound left out too: its uncertainty is one-sided; and those with one
        # whose standard error is not known)
        unknown = {n for n in part.free if std.get(n) is None}
        correlations = [c for c in correlations
                        if not {c[0].split("[")[0], c[1].split("[")[0]} & (off | at_bound | unknown)][:5]
        for name in undetermined:
            if name in free_out:
                warnings_out.append(f"{name} is undetermined by these data")

        material = Material(values, name="fitted")
        pred = chunks.predict(f["structure"], _as_dtype_values(values, jdt))

    metrics, per_image = _metrics(samples, obs, pred)
    r_final = (pred - obs) * weights_all
    whiteness = _whiteness(r_final, pairs_all)
    within_rounding = _rounding(r_final, rounding_all)[0] if rounding_all is not None else None
    misfit = _misfit_warning(r_final, obs, whiteness, metrics["relative_rmse"], within_rounding, weight_floor)
    if misfit:
        warnings_out.append(misfit)
    wall = time.perf_counter() - t_start
    result = FitResult(
        material=material, structure=structure_of(values).with_masking(masking), candidate=best, candidates=candidates,
        free=free_out, frozen=f["frozen_why"], disabled=tuple(sorted(off)), undetermined=undetermined,
        std_errors=std, correlations=correlations, metrics=metrics, per_image=per_image,
        samples_used=len(samples), samples_dropped=samples.dropped.as_dict(), solver=solver,
        iterations=best.iterations, converged=best.converged, wall_time=wall, compile_time=_compile_time(compile_spans, t_start),
        history=history, warnings=warnings_out, predicted=pred, samples=samples,
        whiteness=whiteness, within_rounding=within_rounding, weight_floor=weight_floor,
    )
    material.fit = result.fit_section()
    return result


class _Round:
    """Which candidates of a layer round, by queue position, fit below the floor (or, once solved, to the
    noise: see :data:`WHITE_Z`; "reaches the floor" below means either).

    The first candidate in queue order that reaches the floor decides the round: a candidate queued
    after it is skipped before it starts and stopped between solver pieces (it is not considered), while
    the ones queued before it run to their end, never stopped.  Whether each of those reaches the floor
    is therefore fixed, and so is the outcome: it does not depend on which thread happened to be faster."""

    def __init__(self, n: int):
        self._reached = [False] * n
        self._threads: Dict[int, int] = {}  # queue position -> ident of the thread fitting it now
        self._cold = False  # a candidate of this round has begun a build
        self._lock = threading.Lock()

    def seat(self, j: int) -> "_Seat":
        return _Seat(self, j)

    def begin(self, j: int) -> None:
        with self._lock:
            self._threads[j] = threading.get_ident()

    def end(self, j: int) -> None:
        with self._lock:
            self._threads.pop(j, None)

    def running_before(self, j: int) -> bool:
        """Whether a candidate queued before ``j`` is running now."""
        with self._lock:
            return any(k < j for k in self._threads)

    def solving_before(self, j: int) -> bool:
        """Whether a candidate queued before ``j`` is running and not building a compiled function."""
        with self._lock:
            idents = [t for k, t in self._threads.items() if k < j]
        return any(not _aot.is_building(t) for t in idents)

    def hold_build(self, j: int, poll: float = 0.02) -> None:
        """Called before candidate ``j`` begins a build: raise :class:`_aot.Cancelled` once one queued before
        it has reached the floor; in a round that has built nothing yet, wait while one queued before it is
        solving.

        In a warm process every candidate loads its executables from disk and the round's solves end
        within a second or two: a later candidate whose executable is missing (a cold run stopped it
        before it was built) would otherwise trace and compile it beside those solves and slow them, and
        then likely be stopped.  In a cold round nothing waits here; the builds themselves take turns by
        queue position (``_aot.urgency``: one trace at a time)."""
        while True:
            if self.reached_before(j):
                raise _aot.Cancelled()
            if self._cold or not self.solving_before(j):
                self._cold = True  # (a plain flag: only ever set, read without the lock)
                return
            time.sleep(poll)

    def reached_before(self, j: int) -> bool:
        with self._lock:
            return any(self._reached[:j])

    def mark(self, j: int) -> None:
        with self._lock:
            self._reached[j] = True

    def first(self) -> Optional[int]:
        with self._lock:
            return next((j for j, r in enumerate(self._reached) if r), None)


@dataclass(frozen=True)
class _Seat:
    """A candidate's view of its round, like a ``threading.Event``: ``is_set()`` once a candidate queued
    before it reached the floor, ``set()`` when it reaches the floor itself."""

    round: _Round
    index: int

    def is_set(self) -> bool:
        return self.round.reached_before(self.index)

    def set(self) -> None:
        self.round.mark(self.index)

    def begin(self) -> None:
        self.round.begin(self.index)

    def end(self) -> None:
        self.round.end(self.index)

    def hold_build(self) -> None:
        self.round.hold_build(self.index)

    def leads(self) -> bool:
        """Whether no candidate queued before this one is running (its work is on the round's critical path)."""
        return not self.round.running_before(self.index)


def _gather_round(futures, rnd: _Round, poll: float = 0.05) -> list:
    """The results of a layer round's candidates (futures, in queue order; see :class:`_Round`).  Once the
    first candidate that reached the floor and every one before it have finished, the round is decided:
    later candidates that have not started are cancelled, and later ones still running are not waited for:
    they stop before their next compiled call or build stage (``_aot.cancel_when``), but an XLA compile
    cannot be interrupted, so a straggler inside one finishes it in its thread, overlapping the refine,
    and records nothing."""
    while True:
        first = rnd.first()
        keep = futures if first is None else futures[:first + 1]
        if all(fut.done() for fut in keep):
            if rnd.first() == first:  # (one may have reached the floor since ``first`` was read)
                break
            continue
        wait([fut for fut in keep if not fut.done()], timeout=poll, return_when=FIRST_COMPLETED)
    for fut in futures[len(keep):]:
        fut.cancel()
    return [fut.result() for fut in keep if not fut.cancelled()]


COVARIANCE_RCOND = {"float32": 1e-5, "float64": 1e-12}
"""Eigenvalues of JᵀJ's correlation form below this fraction of the largest are not resolved at the
dtype's precision.  (A copper capture at roughness 0.02 with 1 % noise has one at 2.1e-7 in float64,
1.0e-7 from float32's JᵀJ: its F0 trades against its roughness and F82 tint.)"""
LOADING = 0.1
"""A parameter takes part in an unresolved direction when its component of the (unit) eigenvector exceeds this."""
POLISH_STEPS = 100
"""float64 LM steps, at most, of a float32 fit whose JᵀJ leaves a direction unresolved (see the fit's polish)."""


def _covariance(jtj: np.ndarray, rcond: float) -> Tuple[np.ndarray, np.ndarray]:
    """(JᵀJ)⁻¹ through the correlation form D^-½ JᵀJ D^-½ (D its diagonal), so that which directions count
    as resolved does not depend on the parameters' units: a narrow highlight's roughness has a curvature
    10¹¹ times a colour's, and a pseudo-inverse cut relative to it would give the colours zero variance.

    Returns (the inverse over the resolved eigen-directions, the entries that load on an unresolved one by
    more than :data:`LOADING`: their variance is not known, and far larger than the first part says)."""
    d = np.sqrt(np.clip(np.diag(jtj), 0.0, None))
    d = np.where(d > 0, d, 1.0)
    w, v = np.linalg.eigh(jtj / np.outer(d, d))
    ok = w > rcond * max(float(w.max()), 0.0)
    inv = (v[:, ok] / w[ok]) @ v[:, ok].T
    unresolved = np.any(np.abs(v[:, ~ok]) > LOADING, axis=1) if (~ok).any() else np.zeros(len(d), bool)
    return inv / np.outer(d, d), unresolved


def _width(name: str, values: Mapping[str, Any]) -> float:
    """The span the undetermined test measures a parameter against: its range, or its magnitude (at least 1)
    where the range is open above."""
    lo, hi = PARAMETERS[name].range
    return (hi - lo) if math.isfinite(hi) else max(1.0, abs(float(np.max(values[name]))))


def _strong(partition: Partition, values: Mapping[str, Any], jtj_x: np.ndarray, m: int) -> np.ndarray:
    """Per entry of u: whether its parameter passes the linear screen of the undetermined test (moving it by
    half its range changes the relative residual by SIGNIFICANCE RMS or more, over m residuals; ``jtj_x``:
    JᵀJ in parameter space)."""
    col_norm = np.sqrt(np.clip(np.diag(jtj_x), 0.0, None))
    out, i = [], 0
    for name in partition.free:
        c = PARAMETERS[name].channels
        out += [bool(np.any(col_norm[i:i + c] * 0.5 * _width(name, values) / math.sqrt(m) >= SIGNIFICANCE))] * c
        i += c
    return np.array(out, dtype=bool)


def _in_parameter_space(jtj: np.ndarray, dxdu: np.ndarray, live: Optional[np.ndarray] = None):
    """(JᵀJ-like matrix in parameter space, the entries ``live`` that can be mapped: dx/du > 0 and finite):
    A_x = A_u / (dx/du ⊗ dx/du), zero elsewhere."""
    if live is None:
        live = (np.abs(dxdu) > 1e-30) & np.all(np.isfinite(jtj), axis=0)
    out = np.zeros_like(jtj)
    out[np.ix_(live, live)] = jtj[np.ix_(live, live)] / np.outer(dxdu[live], dxdu[live])
    return out, live


def _unresolved_among(jtj_x: np.ndarray, keep: np.ndarray) -> bool:
    """Whether float32's JᵀJ (parameter space) leaves a direction among the entries ``keep`` unresolved."""
    sub = np.ix_(keep, keep)
    return bool(keep.any()) and bool(_covariance(jtj_x[sub], COVARIANCE_RCOND["float32"])[1].any())


def _flat_over_range(name: str, values: Mapping[str, Any], residuals_of, r_now: np.ndarray) -> bool:
    """Whether setting ``name`` to each of its range's ends and middle (all channels at once; the
    normalised range where the range is open) changes every relative residual by less than
    SIGNIFICANCE: no sample can then tell its values apart (a maximum, not an RMS, so that a
    parameter seen only in a few highlight or grazing pixels still counts as determined)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range if math.isfinite(spec.range[1]) else spec.norm
    lo = max(lo, spec.range[0])
    for x in (lo, 0.5 * (lo + hi), hi):
        trial = dict(values)
        trial[name] = (x,) * 3 if spec.type == "color3" else x
        if not np.max(np.abs(residuals_of(trial) - r_now)) < SIGNIFICANCE:
            return False
    return True


def _compile_time(first_calls: Sequence[Tuple[float, float]], t_start: float) -> float:
    """Seconds spent building (tracing, lowering, compiling) or loading compiled functions: measured by
    the on-disk store when it is on, else estimated by the first calls of each candidate's solve
    (which include their compile)."""
    if _aot.folder() is not None:
        return _union([(a, b) for a, b, _ in _aot.spans(t_start)])
    return _union(first_calls)


def _union(spans: Sequence[Tuple[float, float]]) -> float:
    """Total length of a set of (possibly overlapping) time intervals."""
    total, end = 0.0, -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _metrics(samples: Samples, obs: np.ndarray, pred: np.ndarray):
    def block(o, p):
        err = p - o
        rmse = float(np.sqrt(np.mean(err ** 2)))
        rel = float(np.sqrt(np.mean((err / (np.abs(o) + 0.01 * np.mean(np.abs(o)) + 1e-12)) ** 2)))
        peak = float(np.max(np.abs(o))) if o.size else 0.0
        psnr = float(20 * math.log10(peak / rmse)) if rmse > 0 and peak > 0 else float("inf")
        return {"rmse": rmse, "relative_rmse": rel, "psnr_db": psnr, "samples": int(o.shape[0])}

    overall = block(obs, pred)
    per = []
    image = np.asarray(samples.image)
    files = samples.meta.files
    for k in np.unique(image):
        sel = image == k
        row = block(obs[sel], pred[sel])
        row["image"] = int(k)
        if files and int(k) < len(files):
            row["file"] = files[int(k)]
        per.append(row)
    return overall, per
