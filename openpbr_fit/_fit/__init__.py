"""Fitting OpenPBR materials to BRDF samples: :func:`fit`, a pipeline of stages.

Data flow: samples -> residuals -> solver -> material.  The stages, in order, one module each:

* ``_data``: the options checked, the samples loaded and prepared (the search's subset, chunks of every sample,
  the noise tests' pairs), the starting point;
* ``_search``: the structure search -- each candidate's problem (``_problem``, ``_starts``) solved from its starts
  (``_solve``), scored, and kept while the information criterion says the data need it; its rounds run in turn
  or side by side (``_rounds``);
* ``_refine``: the chosen structure refined on every sample, polished in float64 where float32 cannot resolve it;
  ``_release``: a base's IOR on the top of its norm range solved again beyond it, kept where the held-out
  samples demand it;
* ``_solution``: values tidied onto their bounds and without unneeded layers (``_tidy``), their uncertainty
  (``_uncertainty``), the material;
* the report: metrics, the final noise test (``_noise``), warnings, :class:`FitResult` (``_result``).

Every threshold and budget is a field of :class:`FitConfig` (``_config``).  The algorithm is described in
``docs/fitting.md``.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Optional, Sequence

import jax
import numpy as np

from .._bsdf import MASKINGS, structure_of
from ._config import FitConfig, NoiseConfig, RefineConfig, SearchConfig, StartsConfig, UncertaintyConfig
from ._data import (WEIGHT_FLOOR, FitData, FitOptions, Log, Split, check_options, load, origin, prepare, resolved,
                    split)
from ._noise import (MAPS_HINT, MISFIT, Whiteness, chroma, direction_pairs, grazing_excess, joined_pairs,
                     layer_order, maps_hint, misfit_warning, neighbour_pairs, rounding, search_subset, whiteness)
from ._plausible import base_problem, layer_problem, warnings_for
from ._problem import (MIXED_SHARE, RESIDUALS, Chunks, Problem, Step, as_dtype_values, curvature, dx_du, floors,
                       lm_run, normal_equations, prediction, residual_of, residual_weighted, summed_curvature,
                       summed_normal_equations, weights)
from ._refine import Precise, ResultKernels, polish_if_unresolved, refine
from ._release import on_norm_top, release
from ._result import Candidate, FitResult, compile_time, metrics
from ._rounds import Round, Seat, SequentialRunner, ThreadedRunner, gather, runner
from ._search import Search, floor_verdict
from ._solution import Solution, solution
from ._solve import Run, SolveOptions, Trial, halving, prepare_solve, solve_in_pieces
from ._starts import FIXED_BY_DEFAULT, FilmGrid, ProblemSetup, Start, build_problem, layer_starts
from ._structure import LAYER_WEIGHT, LAYERS, Key
from ._uncertainty import covariance

__all__ = [
    # the fit, its result and its settings
    "fit", "FitResult", "Candidate", "FitConfig", "SearchConfig", "StartsConfig", "NoiseConfig", "RefineConfig",
    "UncertaintyConfig", "WEIGHT_FLOOR", "RESIDUALS", "MIXED_SHARE", "MISFIT", "LAYERS", "LAYER_WEIGHT",
    "FIXED_BY_DEFAULT",
    # the data and the problem
    "split", "Split", "build_problem", "ProblemSetup", "Start", "FilmGrid", "layer_starts", "Problem", "Chunks",
    "normal_equations", "weights", "floors", "residual_of", "as_dtype_values",
    # the noise tests, the order of a round, the checks of a layer, the report's measures
    "whiteness", "Whiteness", "MAPS_HINT", "maps_hint", "neighbour_pairs", "direction_pairs", "joined_pairs",
    "search_subset", "rounding", "chroma",
    "grazing_excess", "layer_order", "misfit_warning", "layer_problem", "base_problem", "warnings_for", "metrics",
    # the kernels and the solve's pieces
    "lm_run", "Step", "curvature", "prediction", "dx_du", "summed_curvature", "summed_normal_equations",
    "residual_weighted", "solve_in_pieces", "prepare_solve", "halving", "SolveOptions", "Run", "Trial", "covariance",
    "floor_verdict", "release", "on_norm_top", "fall_back", "Search",
    # the runners
    "Round", "Seat", "SequentialRunner", "ThreadedRunner", "gather",
]


def fit(
    data,
    *,
    solver: str = "lm",
    init: Optional[Any] = None,
    freeze: Optional[Mapping[str, Any]] = None,
    free: Sequence[str] = (),
    structure: str = "auto",
    dtype: str = "float32",
    max_steps: int = 100,
    rtol: Optional[float] = None,
    atol: Optional[float] = None,
    multistart: bool = True,
    max_samples: Optional[int] = None,
    weight_floor: float = WEIGHT_FLOOR,
    masking: str = MASKINGS[0],
    residual: str = RESIDUALS[0],
    progress: Optional[Callable[[str], None]] = None,
    config: Optional[FitConfig] = None,
) -> FitResult:
    """Fit an OpenPBR material to ``data`` (a capture folder, MERL/table file, or :class:`~openpbr_fit.Samples`).

    * ``solver``: one of ``lm`` (default), ``optx-lm``, ``gauss-newton``, ``dogleg``, ``bfgs``.
    * ``init``: a Material, a mapping of values, or a ``.json``/``.mtlx`` path to start from.
    * ``freeze``: ``{name: value}`` held fixed; ``free``: names to fit that would otherwise be held.
    * ``structure``: ``"auto"`` (the search, see ``docs/fitting.md``), or a string like ``"metal+coat"`` /
      ``"dielectric+fuzz+emission"`` to fit exactly that structure.
    * ``dtype``: ``float32`` (fast) or ``float64``.  ``max_steps``: solver steps per start; ``rtol`` / ``atol``:
      the solver's tolerances (None: the dtype's defaults); ``multistart``: several starts where the problem has
      known local minima; ``max_samples``: a random subset of at most this many samples.
    * ``weight_floor``: the share of each channel's mean added to every value's magnitude in its residual's
      weight (default 0.01): larger weighs the dim values less.  The search's and the covariance's thresholds
      are in units of these weighted residuals, so they move with it; the reported ``relative_rmse`` does not.
    * ``masking``: the Smith masking-shadowing form of the model's microfacet lobes, ``"separable"`` (default)
      or ``"height_correlated"`` (see :func:`~openpbr_fit.evaluate_bsdf`); fit with the form of the renderer
      the material is for.
    * ``residual``: what the fit minimises: ``"mixed"`` (its square is a weighted mean of the relative and the
      log-compressed residual's squares, ``MIXED_SHARE`` the relative one's weight), ``"relative"`` or
      ``"log"``-compressed residuals, all with the same floor; ``"auto"`` (default): mixed for tables and MERL
      files, relative for captures (see ``docs/fitting.md``, where measured tables chose it).
    * ``progress``: called with a line of text as the fit goes; ``config``: the fit's thresholds and budgets
      (:class:`FitConfig`; None: the defaults).
    """
    log = Log(progress)
    cfg = config if config is not None else FitConfig()
    o = check_options(FitOptions(solver, dtype, max_steps, rtol, atol, multistart, max_samples, weight_floor,
                                 masking, residual))
    samples = load(data, o)
    o = resolved(o, samples)  # residual="auto": mixed for tables, relative for captures
    parts = split(samples, cfg)  # the samples held out of every solve, to judge the candidates
    start = origin(parts.training, init, freeze, free)
    with jax.enable_x64(o.dtype == "float64"):
        d = prepare(parts.training, o, cfg, parts.heldout)
        run = runner(cfg.workers)
        kernels = ResultKernels(d, o, cfg, run)
        search = Search(d, start, o, cfg, log, run, kernels.prebuild)
        try:
            chosen = search.run(structure)
            candidates = search.candidates()
        except BaseException:
            kernels.chosen.append(None)  # prebuilds still queued or running stop
            raise
        finally:
            run.close()
        key = Key.of(chosen.base, chosen.layers)
        ready = kernels.start(search, key)  # the results' functions, built beside the refine
        chosen, refined = refine(search, key, chosen, ready, kernels)
        chosen = release(search, key, chosen)  # a base's IOR beyond its norm range where the data demand it
        while structure == "auto" and (back := fall_back(search, key, log)) is not None:
            ready.result()  # a layer that the refine made implausible: the structure it extended instead
            key, ready = back, kernels.start(search, back)
            chosen, refined = refine(search, key, search.seen[key], ready, kernels)
            chosen = release(search, key, chosen)
            candidates = search.candidates()  # (with the reason it fell back)
        refined = refined or bool(chosen.released)  # (its JᵀJ is then over every sample)
        ready.result()
        precise = Precise(d, cfg)
        chosen, in_float64 = polish_if_unresolved(search, key, chosen, refined, precise)
        answer = solution(search, key, chosen, precise, in_float64)
    return report(answer, candidates, d, parts, samples, o, cfg, log)


def fall_back(search: Search, key: Key, log: Log) -> Optional[Key]:
    """The structure to fall back to where a layer of ``key`` does not do what its name says at the refined values
    (the search checks its candidates on its subset only; the refine can take a fuzz's weight over the line):
    ``key`` without that layer, where the search fitted it (else None, and the warnings say so).  A layer's IOR
    that the refine takes to the solver's limit is warned of instead: black obsidian's coat did, and without the
    coat its held-out error rose from 0.14 to 0.22."""
    values = search.values_of(key)
    for layer in key.layers:
        why = layer_problem(values, layer)
        under = key.without(layer)
        if why and under in search.seen and under in search.fitted:
            search.refuse(key, why + " (after the refine)")
            log.say(f"{key.label:40s} after the refine, {why}: back to {under.label}")
            return under
    return None


def report(answer: Solution, candidates, d: FitData, parts: Split, samples, o: FitOptions, cfg: FitConfig,
           log: Log) -> FitResult:
    """The :class:`FitResult` of a solution: its metrics over every sample and over the held-out ones, the final
    residual's noise test over every sample, and a warning where the material does not reproduce the
    data to within their noise."""
    pred = np.zeros((len(samples), 3))
    pred[parts.train_index] = answer.predicted
    if d.heldout is not None:
        pred[parts.heldout_index] = answer.heldout_predicted
    overall, per_image = metrics(samples, np.asarray(samples.observed, dtype=float), pred)
    if d.heldout is not None:
        overall["heldout"] = metrics(d.heldout.samples, d.heldout.observed, answer.heldout_predicted)[0]
    # the final noise test over every sample, the held-out ones with their own neighbours and rounding bounds
    obs, r_final, pairs, bound = d.observed, d.residual(answer.predicted), d.pairs_all, d.rounding_all
    h = d.heldout
    if h is not None:
        pairs = joined_pairs(pairs, h.pairs, len(r_final))
        bound = None if bound is None or h.rounding is None else np.concatenate([bound, h.rounding])
        obs = np.concatenate([obs, h.observed])
        r_final = np.concatenate([r_final, h.residual(answer.heldout_predicted)])
    white = whiteness(r_final, pairs, cfg.noise)
    within = rounding(r_final, bound)[0] if bound is not None else None
    warnings = list(answer.warnings)
    misfit = misfit_warning(r_final, obs, white, overall["relative_rmse"], within, o.weight_floor,
                            cfg.search.significance, cfg.noise, images=samples.meta.source == "capture")
    if misfit:
        warnings.append(misfit)
        residual = (pred - np.asarray(samples.observed, dtype=float)) / (
            np.abs(np.asarray(samples.observed, dtype=float)) + o.weight_floor * np.mean(
                np.abs(np.asarray(samples.observed, dtype=float)), axis=0))
        hint = maps_hint(samples, residual, cfg.noise)
        if hint:
            warnings.append(hint)
    values = answer.material.parameters
    best = answer.candidate
    result = FitResult(
        material=answer.material, structure=structure_of(values).with_masking(o.masking), candidate=best,
        candidates=candidates, free=answer.free, frozen=answer.fitted.frozen_why, disabled=tuple(sorted(answer.off)),
        undetermined=answer.undetermined, std_errors=answer.std, correlations=answer.correlations, metrics=overall,
        per_image=per_image, samples_used=len(samples), samples_dropped=samples.dropped.as_dict(),
        solver=o.solver, iterations=best.iterations, converged=best.converged,
        wall_time=time.perf_counter() - log.t_start, compile_time=compile_time(log.compile_spans, log.t_start), history=log.history,
        warnings=warnings, predicted=pred, samples=samples, whiteness=white, within_rounding=within,
        weight_floor=o.weight_floor, residual=o.residual, config=cfg)
    answer.material.fit = result.fit_section()
    return result
