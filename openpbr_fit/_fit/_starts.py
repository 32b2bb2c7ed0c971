"""Start values: estimates from the data, the values a candidate structure starts from, its free parameters, and
the multi-starts where the problem has known local minima."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .._bsdf import structure_of
from .._disable import irrelevant
from .._parameters import NUMERIC_PARAMETERS, PARAMETERS, defaults
from .._reparam import Partition
from ._config import StartsConfig
from .._aot import device_array
from ._problem import (FLOOR_COLUMN, Problem, as_dtype_values, floor_columns, floors, packed, prediction, residual_of,
                       weights)
from ._structure import LAYERS, LAYER_WEIGHT, Key, parse

__all__ = ["FIXED_BY_DEFAULT", "UNOBSERVABLE_PREFIXES", "Estimates", "Start", "FilmGrid", "FILM_GRID", "estimates",
           "clip_start", "started", "layer_values", "free_for", "free_and_structure", "base_starts", "layer_starts",
           "faint_start", "structure_starts", "film_starts", "ProblemSetup", "problem_at", "build_problem"]

FIXED_BY_DEFAULT = {
    "base_weight": "degenerate with base_color (only their product is observable)",
    "specular_weight": "degenerate with specular_ior for a dielectric; a metal base fits it",
    "emission_luminance": "degenerate with emission_color: estimated from the data, the colour is fitted",
    "coat_darkening": "barely observable in reflection; kept at its given value",
    "geometry_opacity": "not observable without a background behind the sample",
}
"""Held at their given values unless the user frees them, and why."""
UNOBSERVABLE_PREFIXES = ("transmission_", "subsurface_")
"""Reflection-only data say nothing about the interior: these are never fitted unless asked."""


class Estimates(NamedTuple):
    """What the data say before any solve (RGB each): the emission of unlit samples, a diffuse albedo from the
    low-specular ones, and a metal's F0 colour from the brightest highlights."""

    emission: np.ndarray
    albedo: np.ndarray
    f0: np.ndarray


def estimates(samples) -> Estimates:
    """Starting values from the data: albedo from low-specular samples, emission from unlit ones."""
    obs = np.asarray(samples.observed)
    ill = np.asarray(samples.illuminance)
    cos_i = np.clip(np.asarray(samples.wi)[..., 2], 0.0, None)
    irr = np.sum(ill * cos_i[..., None], axis=1)  # (N, 3)
    lit = irr.max(axis=1) > 0
    unlit = ~lit
    emission = np.zeros(3)
    if unlit.sum() >= 4:
        emission = np.median(obs[unlit] / np.asarray(samples.exposure)[unlit, None], axis=0)
    if not lit.any():
        return Estimates(emission, np.full(3, 0.5), np.full(3, 0.9))
    ratio = np.pi * (obs[lit] - emission) / np.maximum(irr[lit], 1e-9)
    albedo = np.clip(np.percentile(ratio, 30, axis=0), 0.02, 0.95)
    # a metal's highlight has the colour of its F0: the brightest 2 % of reflectance ratios
    top = ratio[np.sum(ratio, axis=1) >= np.percentile(np.sum(ratio, axis=1), 98)]
    tint = np.clip(np.mean(top, axis=0), 1e-3, None)
    return Estimates(emission, albedo, np.clip(0.9 * tint / tint.max(), 0.02, 0.95))


def clip_start(name: str, x):
    """Keep starting values off the closed bounds (where the reparameterisation saturates)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range
    a = np.asarray(x, dtype=float)
    if spec.range_open[0] or not math.isfinite(hi):
        lo_m = lo + 1e-3 if not spec.range_open[0] else max(lo, 1e-3)
        return np.maximum(a, lo_m if lo == 0.0 else lo)
    width = hi - lo
    return np.clip(a, lo + 0.02 * width, hi - 0.02 * width)


def layer_values(key: Key, start: Mapping[str, Any], est: Estimates, from_data: bool,
                 cfg: StartsConfig = StartsConfig()) -> Dict[str, Any]:
    """The values a candidate of structure ``key`` starts from: ``start`` with the base's metalness, each layer of
    the structure switched on (at its start weight, or the emission estimated from unlit samples) and every other
    layer off; ``from_data``: the base colour from the data too (no user start)."""
    layer_weights = dict(cfg.layer_weights)
    v = dict(start)
    v["base_metalness"] = 1.0 if key.base == "metal" else 0.0
    if from_data:
        v["base_color"] = tuple(float(c) for c in (est.f0 if key.base == "metal" else est.albedo))
    for layer in LAYERS:
        w = LAYER_WEIGHT[layer]
        if layer in key.layers:
            if layer == "emission":
                e = np.asarray(est.emission)
                lum = float(max(e.max(), 1e-3)) if e.max() > 0 else max(float(v.get(w, 0.0)), 1.0)
                if float(v.get(w, 0.0)) == 0.0:
                    v[w] = lum
                    v["emission_color"] = tuple(np.clip(e / lum, 0.0, None) + 1e-3)
            elif float(v.get(w, 0.0)) == 0.0:
                v[w] = layer_weights[w]
        else:
            v[w] = 0.0
    return v


def free_for(values: Mapping[str, Any], base: str, user_free: Sequence[str], user_fixed: Sequence[str]):
    """(the free parameters of a candidate at ``values``, {held parameter: why}): every numeric parameter that
    the values do not make irrelevant (:func:`openpbr_fit._disable.irrelevant`), unless the user or the fitter's
    defaults hold it."""
    off = irrelevant({k: x for k, x in values.items() if PARAMETERS[k].type != "color3"})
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
        elif n == "specular_weight" and base == "metal":
            free.append(n)  # scales F82(mu) as a whole: with base_color it sets the Fresnel curve's shape
        elif n in FIXED_BY_DEFAULT:
            frozen[n] = FIXED_BY_DEFAULT[n]
        elif n.startswith(UNOBSERVABLE_PREFIXES):
            frozen[n] = "not observable in reflection-only data"
        elif n in LAYER_WEIGHT.values() and float(values[n]) == 0.0:
            frozen[n] = "structure: layer absent"
        else:
            free.append(n)
    return tuple(free), frozen


# ------------------------------------------------------------------------------------------ multi-starts

@dataclass(frozen=True)
class Start:
    """One start of a candidate: values that override its start values (only those of its free parameters
    count), and ``fresh``: from the data, like a base, rather than warm from its parent."""

    values: Mapping[str, float] = field(default_factory=dict)
    fresh: bool = False

    def keep(self, free: Sequence[str]) -> "Start":
        return Start({k: x for k, x in self.values.items() if k in free}, self.fresh)

    @property
    def ident(self) -> Tuple:
        return tuple(sorted(self.values.items())) + ((("fresh", True),) if self.fresh else ())


@dataclass(frozen=True)
class FilmGrid:
    """The starts of a thin film come from a grid of its cost (:func:`film_starts`), made when it is solved."""


FILM_GRID = FilmGrid()
Starts = Union[Sequence[Start], FilmGrid]


def base_starts(cfg: StartsConfig, multistart: bool) -> List[Start]:
    """A base's starts: every ``roughness`` with every ``anisotropy`` start."""
    if not multistart:
        return [Start()]
    return [Start({"specular_roughness": r, "specular_roughness_anisotropy": a})
            for r in cfg.roughness for a in cfg.anisotropy]


def _own_starts(layer: str, cfg: StartsConfig) -> Optional[List[Start]]:
    if layer == "coat":
        return [Start({"coat_roughness": r}) for r in cfg.coat_roughness]
    if layer == "fuzz":
        return [Start({"fuzz_roughness": r}) for r in cfg.fuzz_roughness]
    return None


def layer_starts(layer: str, cfg: StartsConfig, multistart: bool = True) -> Starts:
    """The starts of a candidate that adds ``layer``: warm from its parent, and for coat and fuzz also fresh
    from the data (a parent fitted without the layer can sit in a valley that the layer's fit then only crawls
    out of); the film's from its grid."""
    if not multistart:
        return [Start()]
    if layer == "thin_film":
        return FILM_GRID
    own = _own_starts(layer, cfg)
    if own is None:
        return [Start()]
    return own + [Start(dict(s.values, specular_roughness=r), fresh=True) for s in own for r in cfg.fresh_roughness]


def faint_start(layer: str, cfg: StartsConfig, multistart: bool = True) -> Optional[Start]:
    """The start of a coat or fuzz candidate at a faint weight of its layer, warm from its parent: nearly the
    parent's own fit, so that a solve from it ends at most at the parent's cost (``StartsConfig.faint_weight``);
    None for the other layers."""
    own = _own_starts(layer, cfg) if multistart else None
    if own is None:
        return None
    return Start(dict(own[len(own) // 2].values, **{LAYER_WEIGHT[layer]: cfg.faint_weight}))


def structure_starts(key: Key, cfg: StartsConfig, multistart: bool) -> List[Start]:
    """The starts of a structure fitted as given (not searched): a base's, combined with every layer's own (the
    film's grid comes after, from a fit without the film)."""
    starts = base_starts(cfg, multistart)
    for layer in key.layers if multistart else ():
        own = _own_starts(layer, cfg)
        if own is not None:
            starts = [Start({**a.values, **c.values}) for a in starts for c in own]
    return starts


def film_starts(problem: Problem, values: Mapping[str, Any], dtype, neutral: Mapping[str, Any],
                cfg: StartsConfig) -> List[Start]:
    """Starts for a thin film: its cost depends on the optical thickness n·d in narrow basins (one per
    interference order) and on the IOR in wider ones, so the optical thickness comes from a grid of
    the cost (forward evaluations only, the film at full weight), and the LM starts at the best
    optical thicknesses with several IORs each.  The grid and the starts take the parent's values
    but for ``neutral`` (the start's ``cfg.film_neutral``: a parent fitted without the film bends its specular
    colour and IOR to mimic the film's tint and brightness, which moves the grid's minimum off the true optical
    thickness).  ``problem``: the search's samples with :data:`NO_PARTITION` (the grid runs on
    :func:`prediction`, the function that the results need if the film is chosen)."""
    grid = np.array([(n, d) for n in cfg.film_grid_ior for d in cfg.film_grid_thickness])
    v = as_dtype_values({**values, **neutral, "thin_film_weight": 1.0}, dtype)
    rows = [prediction(problem, {**v, "thin_film_ior": device_array(n, dtype),
                                 "thin_film_thickness": device_array(d, dtype)})
            for n, d in grid]  # all dispatched, then read
    obs, weight = np.asarray(problem.observed, dtype=float), np.asarray(problem.weight, dtype=float)
    floored = {k: np.asarray(getattr(problem, k), dtype=float) for k in FLOOR_COLUMN.values()
               if k is not None and getattr(problem, k) is not None}
    costs = np.array([0.5 * np.sum(residual_of(np.asarray(r, dtype=float), obs, weight, **floored) ** 2)
                      for r in rows])
    optical = grid[:, 0] * grid[:, 1]
    best: List[float] = []
    for i in np.argsort(np.where(np.isfinite(costs), costs, np.inf)):
        if all(abs(optical[i] - b) > 0.05 for b in best):
            best.append(float(optical[i]))
        if len(best) == cfg.film_optical_starts:
            break
    return [Start({**neutral, "thin_film_ior": n, "thin_film_thickness": nd / n})
            for nd in best for n in cfg.film_start_ior]


# ------------------------------------------------------------------------------------------ a problem at a start

class ProblemSetup(NamedTuple):
    """A candidate's least-squares problem at one start: the start values (free ones kept off their bounds),
    the problem, and its unconstrained start vector."""

    values: Dict[str, Any]
    problem: Problem
    u0: Any


def started(values: Mapping[str, Any], free: Sequence[str]) -> Dict[str, Any]:
    """``values`` as a solve starts from them: the ``free`` parameters kept off their closed bounds
    (:func:`clip_start`), the others exactly as given."""
    return {k: (x if k not in free else tuple(clip_start(k, x)) if PARAMETERS[k].type == "color3"
                else float(clip_start(k, x))) for k, x in values.items()}


def free_and_structure(values: Mapping[str, Any], base: str, user_free: Sequence[str], user_fixed: Sequence[str],
                       masking: str):
    """(free parameters, {held parameter: why}, structure) of a candidate at ``values`` (:func:`free_for`).  The
    structure is that of the values its solves start from.  A parameter the user frees at a value that switches
    its lobe off (``base_metalness`` 1 on a metal base, 0 on a dielectric one; a layer's weight 0) starts off
    that bound, so its lobe is built, and the parameters which that lobe makes relevant are freed with it.
    Without this, a freed metalness stayed exactly at its start: the lobe that would let it move was left out of
    the model, so its Jacobian column was 0."""
    free, why = free_for(values, base, user_free, user_fixed)
    if any(n in user_free for n in free):
        free, why = free_for(started(values, free), base, user_free, user_fixed)
    return free, why, structure_of(started(values, free)).with_masking(masking)


def problem_at(values: Mapping[str, Any], free: Sequence[str], structure, arrays: Mapping[str, Any],
               dtype) -> ProblemSetup:
    """The problem of ``structure`` over ``arrays`` (``wo, wi, illuminance, exposure, observed, weight`` as device
    arrays) at ``values``, the ``free`` parameters kept off their bounds (the others stay exactly as given)."""
    v = started(values, free)
    on_device = as_dtype_values(v, dtype)
    part = Partition(tuple(free), {k: x for k, x in on_device.items() if k not in free})
    u0 = packed(part, {n: x for n, x in on_device.items() if n in free}, np.dtype(dtype).name)
    return ProblemSetup(v, Problem(part, structure, **arrays), u0)


def build_problem(samples, structure: str, *, start: Optional[Mapping[str, Any]] = None, free: Sequence[str] = (),
                  dtype: str = "float32", weight_floor: float = 0.01, masking: str = "separable",
                  residual: str = "relative", config: StartsConfig = StartsConfig()) -> ProblemSetup:
    """The fitter's least-squares problem of ``structure`` (e.g. ``"dielectric+coat"``) over every one of
    ``samples``, at its data-driven start: the base colour from the data, the layers at their start weights,
    ``start`` (parameter values; the specification defaults elsewhere) for the rest, the free parameters those the
    fitter would free (plus ``free``), kept off their bounds.  For experiments that drive the fitter's problem
    with solvers of their own; :func:`openpbr_fit.fit` builds the same problem for each candidate."""
    import jax.numpy as jnp

    key = parse(structure)
    values0 = defaults()
    values0.update(start or {})
    v = layer_values(key, values0, estimates(samples), from_data=True, cfg=config)
    free_names, _, s = free_and_structure(v, key.base, tuple(free), (), masking)
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    obs = np.asarray(samples.observed, dtype=float)
    arrays = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                  observed=obs, weight=weights(obs, weight_floor),
                  **floor_columns(floors(obs, weight_floor), residual))
    arrays = {k: device_array(np.asarray(a), jdt) for k, a in arrays.items()}
    return problem_at(v, free_names, s, arrays, jdt)
