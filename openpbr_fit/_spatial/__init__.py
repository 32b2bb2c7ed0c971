"""Spatially varying fits: OpenPBR texture maps from a multi-light capture (:func:`fit_maps`).

The pipeline, one module each, data flowing one way (capture -> texels -> solves -> maps):

* ``_layout``: the samples grouped by texel (a texel is a pixel of the capture's images), held-out images split
  off;
* ``_starts``: photometric-stereo normals and albedos, and the half vectors of the brightest highlights;
* ``_search``: the structure (base and layers), each candidate a spatially varying fit of a subset of texels
  (``_candidate``) judged on the held-out images;
* ``_solver`` over ``_problem``: the chosen structure on every texel, every image: texels in batch with their
  own damping and convergence, the shared parameters by Schur complement;
* ``_select``: which parameters are maps and which are shared, by Wald and score tests against the noise level;
* the result: the maps, their standard errors and coverage, the evidence, as a :class:`MapsResult`.

The algorithm and its measurements are described in ``docs/maps.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .._capture import Samples, load_samples
from .._fit._starts import estimates
from .._maps import NORMAL_MAP, MaterialMaps
from .._material import Material, check_value
from .._parameters import PARAMETERS
from .._reparam import as_python, to_constrained
from ._candidate import DEFAULT_MAPS, CandidateFit, SpatialKey, TexelStarts, heldout_cost, solve_candidate
from ._layout import Texels, texels_of
from ._search import SEARCH_LAYERS, SpatialSearch
from ._select import Evidence, MapTest, noise_variance, score, wald
from ._solver import SpatialSolver
from ._starts import highlight_normals, photometric_stereo

__all__ = ["fit_maps", "MapsResult", "MapsConfig", "SpatialKey", "SpatialSearch", "SpatialSolver", "MapTest",
           "Evidence", "SEARCH_LAYERS", "DEFAULT_MAPS"]


@dataclass(frozen=True)
class MapsConfig:
    """The settings of a spatially varying fit."""

    solver: SpatialSolver = field(default_factory=SpatialSolver)
    search_solver: SpatialSolver = field(default_factory=lambda: SpatialSolver(outer_steps=10, restarts=1))
    """The search's candidates' solve (fewer shared steps: the search ranks them; the chosen one is solved again
    with ``solver``)."""
    search: SpatialSearch = field(default_factory=SpatialSearch)
    test: MapTest = field(default_factory=MapTest)
    heldout_every: int = 5
    """Every this many images (from the third) are held out of the search's solves; none with fewer than
    ``2 * heldout_every`` images."""
    significance: float = 1e-3
    """The floor of the residuals' standard deviation (as the homogeneous fit's ``SearchConfig.significance``)."""
    final_shared_steps: int = 3
    """Shared steps over every texel after the subset's fit (see :func:`fit_maps`)."""
    misfit: float = 0.02
    """A relative RMSE above this, over every sample, is warned of."""
    seed: int = 1


@dataclass
class MapsResult:
    """A spatially varying fit: the material with its maps, and how it was decided."""

    material: MaterialMaps
    structure: str
    decisions: Dict[str, Evidence]
    """Every free parameter's test: ``map`` or ``shared``, with its statistic."""
    candidates: List[Dict[str, Any]]
    """The search's candidates: structure, training and held-out cost."""
    metrics: Dict[str, float]
    warnings: List[str]
    wall_time: float
    texels: int
    converged: float
    """The share of texels whose own solve converged."""

    def fit_section(self) -> Dict[str, Any]:
        return {"kind": "maps", "structure": self.structure, "texels": self.texels,
                "converged_share": self.converged, "metrics": self.metrics,
                "decisions": {k: e.as_dict() for k, e in self.decisions.items()},
                "candidates": self.candidates, "warnings": list(self.warnings), "wall_time": self.wall_time}

    def save(self, outdir, *, overwrite: bool = False):
        """The maps folder (:meth:`MaterialMaps.save`) with this fit's section."""
        return self.material.save(outdir, overwrite=overwrite)


def _split_images(k: int, every: int) -> np.ndarray:
    """Which of K image slots are held out (bool (K,)): every ``every``-th from the third."""
    held = np.zeros(k, dtype=bool)
    if k >= 2 * every:
        held[2::every] = True
    return held


def _starts(texels: Texels) -> TexelStarts:
    normals, albedo, _ = photometric_stereo(texels)
    return TexelStarts(normals, highlight_normals(texels, normals), albedo)


def fit_maps(data, *, structure: str = "auto", normals: Optional[bool] = None, freeze: Optional[Mapping] = None,
             dtype: str = "float32", weight_floor: float = 0.01, masking: str = "separable",
             progress: Optional[Callable[[str, int, int], None]] = None, log: Optional[Callable[[str], None]] = None,
             config: Optional[MapsConfig] = None) -> MapsResult:
    """Fit a spatially varying OpenPBR material to a capture (a folder or its :class:`~openpbr_fit.Samples`).

    * ``structure``: ``"auto"`` (the search, :mod:`._search`) or a structure like ``"dielectric+coat"`` /
      ``"mixed"`` (a metalness map: each texel dielectric or metal).
    * ``normals``: fit the shading normal per texel (None: yes, unless the capture's geometry is per-pixel
      ``maps``, whose normals are kept).
    * ``freeze``: ``{name: value}`` shared values held fixed.
    * ``progress(stage, done, total)``: called as texels converge; ``log(line)``: the search's lines.
    """
    t0 = time.perf_counter()
    cfg = config if config is not None else MapsConfig()
    say = log or (lambda line: None)
    samples = data if isinstance(data, Samples) else load_samples(data)
    fixed = {k: check_value(k, v, where="freeze (--freeze)") for k, v in (freeze or {}).items()}
    if normals is None:
        normals = not _has_normal_maps(samples)
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    texels = texels_of(samples, weight_floor)
    held = _split_images(texels.slots, cfg.heldout_every)
    est = estimates(samples)
    with jax.enable_x64(dtype == "float64"):
        train = texels.slots_only(~held) if held.any() else texels
        rng = np.random.default_rng(cfg.seed)
        sub = np.sort(rng.choice(texels.count, min(cfg.search.texels, texels.count), replace=False))
        sub_train, sub_held = train.subset(sub), texels.slots_only(held).subset(sub)
        sub_starts = _starts(sub_train)

        def candidate(key: SpatialKey) -> CandidateFit:
            c = solve_candidate(key, sub_train, sub_starts, est, cfg.search_solver, normals, jdt, masking, fixed)
            c.heldout_cost = heldout_cost(c, sub_held, cfg.solver) if held.any() else c.cost
            return c

        whole = texels.subset(sub)  # (the subset on every image)
        whole_starts = sub_starts if not held.any() else _starts(whole)
        if structure == "auto":
            key, seen = cfg.search.run(candidate, say)
            # the chosen structure's subset on every image, from the search's shared values, with every step
            first = solve_candidate(key, whole, whole_starts, est, cfg.solver, normals, jdt, masking, fixed,
                                    shared_start=seen[key].solution.q)
        else:  # a given structure: its subset fitted on every image (nothing to judge on held-out ones)
            key = SpatialKey.parse(structure)
            first = solve_candidate(key, whole, whole_starts, est, cfg.solver, normals, jdt, masking, fixed)
            seen = {key: first}
        candidates = [{"structure": k.label, "training_cost": c.cost, "heldout_cost": c.heldout_cost}
                      for k, c in seen.items()]

        def bar(done, total):  # (a texel's solve from each of its starts counts)
            if progress is not None:
                progress("texel solves", done, total)

        every_start = _starts(texels)
        if len(sub) == texels.count:
            final = first  # (the subset is every texel)
        else:
            # every texel at the subset's shared values, then a few shared steps over every texel (coarse to
            # fine: the shared steps' texel solves are the cost of a fit, and a subset determines a few values)
            every = replace(cfg.solver, outer_steps=cfg.final_shared_steps, restarts=0)
            final = solve_candidate(key, texels, every_start, est, every, normals, jdt, masking, fixed,
                                    progress=bar, shared_start=first.solution.q)
        final, decisions = _decide(final, texels, every_start, est, cfg, normals, jdt, masking, fixed, bar, say)
        maps, std, values, sigma2, m = _maps_of(final, texels, cfg)
    cost = final.cost
    rmse = float(np.sqrt(2.0 * cost / max(m, 1)))
    warnings = []
    if rmse > cfg.misfit:
        warnings.append(f"the maps do not reproduce the capture: relative RMSE {rmse:.3g} over every sample "
                        f"(> {cfg.misfit:g}); a layer or an effect the structure {key.label} lacks, or a capture "
                        f"the measurement model does not describe")
    unconverged = 1.0 - float(final.solution.converged.mean())
    coverage = np.zeros(texels.shape[0] * texels.shape[1], dtype=bool)
    coverage[texels.index] = True
    result = MapsResult(
        material=None, structure=key.label, decisions=decisions, candidates=candidates,
        metrics={"relative_rmse": rmse, "sigma": float(np.sqrt(sigma2)), "cost": cost,
                 "shared_steps": final.solution.outer, "texel_steps": final.solution.steps},
        warnings=warnings, wall_time=0.0, texels=texels.count, converged=1.0 - unconverged)
    result.wall_time = time.perf_counter() - t0
    material = Material(values, name=_name_of(samples))
    material.fit = result.fit_section()
    result.material = MaterialMaps(material, maps, coverage=coverage.reshape(texels.shape), std_errors=std,
                                   fit=material.fit)
    return result


def _name_of(samples: Samples) -> str:
    from pathlib import Path

    return Path(samples.meta.path).name if samples.meta.path else "material"


def _has_normal_maps(samples: Samples) -> bool:
    """Whether the capture's geometry is per-pixel maps (their normals are kept unless asked)."""
    if samples.meta.source != "capture" or not samples.meta.path:
        return False
    from .._capture import MapsGeometry, read_capture_description

    return isinstance(read_capture_description(samples.meta.path, check_images=False).geometry, MapsGeometry)


def _sigma2(fit: CandidateFit, texels: Texels, cfg: MapsConfig) -> Tuple[float, int]:
    """The residuals' variance (:func:`._select.noise_variance`) and the number of residuals."""
    m = int(np.sum(texels.arrays["weight"] > 0))
    k = m / max(texels.count, 1) - fit.partition.p_size
    return noise_variance(fit.solution.cost, k, cfg.significance ** 2), m


def _decide(fit: CandidateFit, texels: Texels, starts: TexelStarts, est, cfg: MapsConfig, normals: bool, jdt,
            masking: str, fixed, bar, say) -> Tuple[CandidateFit, Dict[str, Evidence]]:
    """The tests of :mod:`._select` on the fit: a default map that the data do not need is shared again, a
    shared parameter that the data demand becomes a map; solved again where either changed."""
    decisions = _tests(fit, texels, cfg)
    for n, e in decisions.items():
        say(f"  {n:28s} {e.test:5s} significant in {100 * e.share:6.2f} % of texels, gain {e.gain:.3g} of "
            f"{e.total:.3g}: {e.decision}")
    drop = tuple(n for n in fit.partition.mapped if n in decisions and decisions[n].decision == "shared"
                 and n in DEFAULT_MAPS)
    add = tuple(n for n in fit.partition.shared.free if decisions[n].decision == "map")
    flat = fit.partition.normals and decisions[NORMAL_MAP].decision == "shared"
    if drop or add or flat:
        say(f"maps: sharing {', '.join(drop + ((NORMAL_MAP,) if flat else ())) or '-'}; mapping "
            f"{', '.join(add) or '-'}; solving again")
        mean = {n: _mean_value(fit, n) for n in drop}
        fit = _shared_again(fit, drop, mean, add, texels, starts, est, cfg, normals and not flat, jdt, masking,
                            fixed, bar)
    return fit, decisions


def _mean_value(fit: CandidateFit, name: str):
    values, _ = fit.partition.mapped_values(fit.solution.p)
    return np.mean(values[name], axis=0)


def _shared_again(fit, drop, mean, add, texels, starts, est, cfg, normals, jdt, masking, fixed, bar):
    """The fit with the maps ``drop`` shared (started at their texels' mean) and ``add`` mapped (started at their
    shared value), from the fit's shared values; a few shared steps over every texel, as the final fit."""
    from ._candidate import shared_free, texel_starts
    from .._fit._starts import started
    from .._bsdf import structure_of
    from ._params import TexelPartition
    from ._solver import Tiles

    values = {**fit.values, **as_python(fit.partition.shared.unpack(jnp.asarray(fit.solution.q)))}
    values.update({n: (tuple(float(c) for c in v) if np.ndim(v) else float(v)) for n, v in mean.items()})
    mapped = tuple(n for n in fit.partition.mapped if n not in drop) + tuple(add)
    free = tuple(sorted(set(shared_free(values, fit.key, mapped, tuple(fixed))) | set(drop),
                        key=list(PARAMETERS).index))
    partition = TexelPartition.create(started(values, free), mapped, free, normals)
    structure = structure_of(started(values, free)).with_masking(masking)
    tiles = Tiles(texels, partition, structure, cfg.solver.tile, jdt)
    q0 = np.asarray(partition.shared.pack(started(values, free)), dtype=float)
    box = tuple(np.asarray(b, dtype=float) for b in partition.shared.box())
    every = replace(cfg.solver, outer_steps=cfg.final_shared_steps, restarts=0)
    sol = every.solve(tiles, texel_starts(partition, fit.key, starts, started(values, free)), q0, box, bar)
    return CandidateFit(fit.key, partition, structure, values, sol, tiles)


def _columns(partition, names) -> Dict[str, slice]:
    out, i = {}, 0
    for n in names:
        c = PARAMETERS[n].channels
        out[n] = slice(i, i + c)
        i += c
    return out


def _tests(fit: CandidateFit, texels: Texels, cfg: MapsConfig) -> Dict[str, Evidence]:
    """Every free parameter's test at the fit (see :mod:`._select`)."""
    sigma2, _ = _sigma2(fit, texels, cfg)
    eq = cfg.solver.bordered(fit.tiles, fit.solution.p, fit.solution.q)
    gq, cq = eq.shared_gradient, eq.shared_curvature
    total = fit.cost
    var = np.diagonal(eq.block_inverse, axis1=1, axis2=2)
    out: Dict[str, Evidence] = {}
    p = fit.solution.p
    for n, sl in _columns(fit.partition, fit.partition.mapped).items():
        if n != "base_metalness":  # (the base's choice: decided by the search)
            out[n] = cfg.test.decide("wald", wald(p[:, sl], var[:, sl], sigma2), sl.stop - sl.start, sigma2, total)
    if fit.partition.normals:
        sl = slice(fit.partition.p_size - 2, fit.partition.p_size)
        out[NORMAL_MAP] = cfg.test.decide("wald", wald(p[:, sl], var[:, sl], sigma2, centre=np.zeros(2)), 2,
                                          sigma2, total)
    for n, sl in _columns(fit.partition, fit.partition.shared.free).items():
        out[n] = cfg.test.decide("score", score(gq[:, sl], cq[:, sl], sigma2), sl.stop - sl.start, sigma2, total)
    return out


def _maps_of(fit: CandidateFit, texels: Texels, cfg: MapsConfig):
    """(maps, standard-error maps, every parameter's shared value (a mapped one: its mean over the texels), σ²,
    the number of residuals) of a fit; texels without samples take the mean of the others (the geometric
    normal for the normal map)."""
    sigma2, m = _sigma2(fit, texels, cfg)
    eq = cfg.solver.bordered(fit.tiles, fit.solution.p, fit.solution.q)
    sens, s = eq.sensitivity, eq.schur
    cov = eq.block_inverse + (np.einsum("tpq,qr,tsr->tps", sens, np.linalg.pinv(s), sens) if s.size else 0.0)
    var_u = sigma2 * np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)
    mapped, normal = fit.partition.mapped_values(fit.solution.p)
    values = as_python(fit.partition.shared.unpack(jnp.asarray(fit.solution.q)))
    h, w = texels.shape
    maps, std = {}, {}

    def image(x: np.ndarray, fill) -> np.ndarray:
        full = np.empty((h * w,) + x.shape[1:])
        full[...] = fill
        full[texels.index] = x
        return full.reshape((h, w) + x.shape[1:])

    for n, sl in _columns(fit.partition, fit.partition.mapped).items():
        x = mapped[n]
        u = fit.solution.p[:, sl]
        dxdu = np.asarray(jax.jvp(lambda a: to_constrained(n, a), (jnp.asarray(u),), (jnp.ones_like(u),))[1])
        sd = np.sqrt(var_u[:, sl]) * np.abs(dxdu)
        mean = np.mean(x, axis=0)
        maps[n] = image(x, mean)
        std[n] = image(sd[:, 0] if x.ndim == 1 else sd, 0.0)
        values[n] = tuple(float(c) for c in mean) if x.ndim > 1 else float(mean)
    if normal is not None:
        sl = slice(fit.partition.p_size - 2, fit.partition.p_size)
        slopes = fit.solution.p[:, sl]
        angle = np.degrees(np.sqrt(var_u[:, sl].sum(1)) / (1.0 + np.sum(slopes ** 2, axis=1)))
        maps[NORMAL_MAP] = image(normal, np.array([0.0, 0.0, 1.0]))
        std[NORMAL_MAP] = image(angle, 0.0)
    values = {k: check_value(k, v) for k, v in values.items()}
    return maps, std, values, sigma2, m
