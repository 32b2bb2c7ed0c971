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
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from .._capture import Samples, load_samples
from .._fit._config import UncertaintyConfig
from .._fit._starts import estimates
from .._fit._uncertainty import parameter_width
from .._maps import NORMAL_MAP, MaterialMaps
from .._material import Material, check_value
from .._parameters import PARAMETERS
from .._reparam import as_python, to_constrained
from ._candidate import (DEFAULT_MAPS, CandidateFit, SpatialKey, TexelStarts, heldout_costs, shared_free,
                         solve_candidate, solve_split)
from ._determined import Undetermined, probes_of, range_scan, shared_inverse, texel_inverses, undetermined
from ._bands import MemoryBudget, TexelBands
from ._distributed import LOCAL, Collective
from ._layout import Texels, texels_of
from ._search import SEARCH_LAYERS, SpatialSearch
from ._select import Evidence, MapTest, noise_variance, score, wald
from ._smooth import Smoothing
from ._solver import SpatialSolver
from ._starts import highlight_normals, photometric_stereo

__all__ = ["fit_maps", "MapsResult", "MapsConfig", "SpatialKey", "SpatialSearch", "SpatialSolver", "MapTest",
           "Evidence", "Smoothing", "MemoryBudget", "Collective", "SEARCH_LAYERS", "DEFAULT_MAPS"]


MAX_UNKNOWNS = 16
"""The unknowns of a texel's Jacobian that a tile's size allows for (a mixed base with a coat and fitted normals has
about 12)."""


@dataclass(frozen=True)
class MapsConfig:
    """The settings of a spatially varying fit."""

    solver: SpatialSolver = field(default_factory=SpatialSolver)
    search_solver: SpatialSolver = field(default_factory=lambda: SpatialSolver(outer_steps=10, restarts=1,
                                                                               outer_rtol=1e-3))
    """The search's candidates' solve: fewer shared steps, each stopping where it gains less than 0.1 % (the
    search ranks candidates by 2 % margins; the chosen one is solved again with ``solver``).  On the relief
    capture the search took 146 s instead of 184 s (the shared steps' 91 s fell to 58 s), with the same choice."""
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
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    """The shared values' covariance: the homogeneous fit's cut of the directions the data do not resolve."""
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
    shared_std_errors: Dict[str, Any]
    """Each shared free parameter's standard error (its maps' are ``material.std_errors``)."""
    undetermined: Dict[str, str]
    """The parameters the data leave undetermined (a map's: at how many texels), with why (:mod:`._determined`)."""

    def fit_section(self) -> Dict[str, Any]:
        """The fit's record, as written into the material JSON."""
        return dict(self.material.fit)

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
             smooth: Union[None, float, Mapping[str, float], Smoothing] = None, dtype: str = "float32",
             weight_floor: float = 0.01, masking: str = "separable",
             memory: Union[None, int, MemoryBudget] = None, collective: Optional[Collective] = None,
             progress: Optional[Callable[[str, int, int], None]] = None, log: Optional[Callable[[str], None]] = None,
             config: Optional[MapsConfig] = None) -> MapsResult:
    """Fit a spatially varying OpenPBR material to a capture (a folder or its :class:`~openpbr_fit.Samples`).

    * ``structure``: ``"auto"`` (the search, :mod:`._search`) or a structure like ``"dielectric+coat"`` /
      ``"mixed"`` (a metalness map: each texel dielectric or metal).
    * ``normals``: fit the shading normal per texel (None: yes, unless the capture's geometry is per-pixel
      ``maps``, whose normals are kept).
    * ``freeze``: ``{name: value}`` shared values held fixed.
    * ``smooth``: a smoothness prior on the maps (:mod:`._smooth`; not the default): the expected difference
      between neighbouring texels' values, one for every map and the normal's slopes, or ``{name: τ}``.
    * ``memory``: the memory budget in bytes (or a :class:`MemoryBudget`; default half the memory available): a
      capture folder is read in bands of rows that fit it, kept where they all do, and read again on every pass
      where they do not (:mod:`._bands`).
    * ``collective``: the processes that share the fit (:func:`._distributed.initialise`): each fits its share of
      a capture folder's rows, and every process returns the whole result.
    * ``progress(stage, done, total)``: called as texels converge; ``log(line)``: the search's lines.
    """
    t0 = time.perf_counter()
    cfg = config if config is not None else MapsConfig()
    say = log or (lambda line: None)
    every = collective if collective is not None else LOCAL
    fixed = {k: check_value(k, v, where="freeze (--freeze)") for k, v in (freeze or {}).items()}
    smoothing = smooth if isinstance(smooth, Smoothing) or smooth is None else Smoothing(smooth)
    budget = memory if isinstance(memory, MemoryBudget) else MemoryBudget(memory)
    bands, path = _bands_of(data, weight_floor, budget, every, say)
    tile = int(np.min(every.gather(np.asarray([budget.tile(bands.slots, bands.lights, MAX_UNKNOWNS,
                                                            cfg.solver.tile)]))))  # (one size in every process)
    if tile < cfg.solver.tile:  # (the search's tiles as the fit's: the fit reuses the executables it compiled)
        cfg = replace(cfg, solver=replace(cfg.solver, tile=tile), search_solver=replace(cfg.search_solver, tile=tile))
        say(f"tiles of {tile} texels (the memory budget's)")
    if smoothing is not None and (not bands.keep or every.count > 1):
        why = f"shared by {every.count} processes" if every.count > 1 else "read again on every pass"
        raise ValueError(f"--smooth: the smoothness prior needs every texel in one process's memory; this capture "
                         f"is {why} (raise --memory-budget, or fit without --distributed)")
    if smoothing is not None and len(bands) > 1:  # (kept bands joined: the prior's neighbours cross their edges)
        bands = TexelBands.of(bands.take(np.arange(bands.count)))
    if normals is None:
        normals = not _has_normal_maps(path)
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    held = _split_images(bands.slots, cfg.heldout_every)
    with jax.enable_x64(dtype == "float64"):
        rng = np.random.default_rng(cfg.seed)
        total = bands.total_count()
        sub = np.sort(rng.choice(total, min(cfg.search.texels, total), replace=False))
        whole = bands.gathered(sub)  # (the subset on every image, in every process)
        est = _estimates(whole)
        sub_train = whole.slots_only(~held) if held.any() else whole
        sub_held = whole.slots_only(held)
        sub_starts = _starts(sub_train)

        def candidate(key: SpatialKey, parent: Optional[CandidateFit] = None) -> CandidateFit:
            c = solve_candidate(key, sub_train, sub_starts, est, cfg.search_solver, normals, jdt, masking, fixed,
                                parent=parent)
            c.heldout_texels = heldout_costs(c, sub_held, cfg.solver) if held.any() else c.solution.cost
            c.heldout_cost = float(np.sum(c.heldout_texels))
            return c

        whole_starts = sub_starts if not held.any() else _starts(whole)
        if structure == "auto":
            key, seen = cfg.search.run(candidate, say, cfg.significance ** 2)
            # the chosen structure's subset on every image, from the search's shared values, with every step
            first = solve_candidate(key, whole, whole_starts, est, cfg.solver, normals, jdt, masking, fixed,
                                    shared_start=seen[key].solution.q)
        else:  # a given structure: its subset fitted on every image (nothing to judge on held-out ones)
            key = SpatialKey.parse(structure)
            first = solve_candidate(key, whole, whole_starts, est, cfg.solver, normals, jdt, masking, fixed)
            seen = {key: first}
        if every.count > 1:  # (every process searched alike; should their arithmetic differ, process 0's holds)
            label = every.first_text(key.label)
            if not every.all(label == key.label):
                raise RuntimeError(f"the processes' searches chose different structures ({label} in process 0, "
                                   f"{key.label} in process {every.index}); expected the same hosts' arithmetic")
            first.solution = first.solution._replace(q=every.first(first.solution.q))
        candidates = [{"structure": k.label, "training_cost": c.cost, "heldout_cost": c.heldout_cost,
                       **({"comparison": c.comparison} if c.comparison else {})} for k, c in seen.items()]

        def bar(done, total):  # (a texel's solve from each of its starts counts)
            if progress is not None:
                progress("texel solves", done, total)

        if len(sub) == total and every.count == 1:
            final = first  # (the subset is every texel)
        else:
            # every texel at the subset's shared values, then a few shared steps over every texel (coarse to
            # fine: the shared steps' texel solves are the cost of a fit, and a subset determines a few values)
            final_solver = replace(cfg.solver, outer_steps=cfg.final_shared_steps, restarts=0)
            final = solve_candidate(key, bands, _starts, est, final_solver, normals, jdt, masking, fixed,
                                    progress=bar, shared_start=first.solution.q)
        precision = "float64" if dtype == "float64" else "float32"
        final, decisions, found = _decide(final, _starts, est, cfg, normals, precision, masking, fixed, bar, say)
        smoothed = None
        if smoothing is not None:
            final, smoothed = _smoothed(final, smoothing, cfg, found.sigma2)
            say(f"smoothness prior: {len(smoothed.history) - 1} sweeps, cost {smoothed.history[0]:.4g} -> "
                f"{smoothed.history[-1]:.4g} (its prior's part {smoothed.prior_cost:.4g})")
            found = _found(final, cfg, precision)
        maps, std, values, coverage = _maps_of(final, found)
    rmse = float(np.sqrt(2.0 * final.cost / max(found.m, 1)))
    warnings = _undetermined_warnings(found, final.partition)
    if rmse > cfg.misfit:
        warnings.append(f"the maps do not reproduce the capture: relative RMSE {rmse:.3g} over every sample "
                        f"(> {cfg.misfit:g}); a layer or an effect the structure {key.label} lacks, or a capture "
                        f"the measurement model does not describe")
    texel_count = final.parts.bands.total_count()
    converged = final.parts.collective.total(final.solution.converged.sum()) / max(texel_count, 1)
    fit = {"kind": "maps", "structure": key.label, "texels": texel_count, "converged_share": converged,
           "metrics": {"relative_rmse": rmse, "sigma": float(np.sqrt(found.sigma2)), "cost": final.cost,
                       "shared_steps": final.solution.outer,
                       "texel_steps": int(final.parts.collective.total(final.solution.steps))},
           "decisions": {k: e.as_dict() for k, e in decisions.items()},
           "shared_std_errors": dict(found.test.shared_std), "undetermined": _undetermined_of(found),
           "candidates": candidates, "warnings": warnings, "wall_time": time.perf_counter() - t0}
    if every.count > 1:
        fit["processes"] = every.count
    if smoothed is not None:
        fit["smoothing"] = {**smoothing.as_dict(), "sweeps_run": len(smoothed.history) - 1,
                            "cost_history": smoothed.history, "prior_cost": smoothed.prior_cost}
    material = Material(values, name=Path(path).name if path else "material")
    material.fit = fit
    return MapsResult(MaterialMaps(material, maps, coverage=coverage, std_errors=std, fit=fit),
                      key.label, decisions, candidates, fit["metrics"], warnings, fit["wall_time"], texel_count,
                      converged, found.test.shared_std, _undetermined_of(found))


def _bands_of(data, weight_floor: float, budget: MemoryBudget, every: Collective, say) -> Tuple[TexelBands, str]:
    """(the fit's texels, the capture's folder or ''): a capture folder in bands (:mod:`._bands`), samples in
    memory as one band."""
    if not isinstance(data, Samples) and Path(data).is_dir() and (Path(data) / "capture.json").is_file():
        return TexelBands.of_capture(data, weight_floor, budget, every, say), str(data)
    if every.count > 1:
        raise ValueError(f"a fit over {every.count} processes reads its share of a capture folder; expected a "
                         f"capture folder, got {data if not isinstance(data, Samples) else 'samples in memory'}")
    samples = data if isinstance(data, Samples) else load_samples(data)
    return TexelBands.of(texels_of(samples, weight_floor)), samples.meta.path or ""


def _estimates(texels: Texels):
    """The homogeneous fit's starting estimates (:func:`~openpbr_fit._fit._starts.estimates`) from the texels'
    present samples."""
    a, keep = texels.arrays, texels.present
    return estimates(SimpleNamespace(observed=a["observed"][keep], illuminance=a["illuminance"][keep],
                                     wi=a["wi"][keep], exposure=a["exposure"][keep]))


def _has_normal_maps(path: str) -> bool:
    """Whether the capture's geometry is per-pixel maps (their normals are kept unless asked)."""
    if not path or not (Path(path) / "capture.json").is_file():
        return False
    from .._capture import MapsGeometry, read_capture_description

    return isinstance(read_capture_description(path, check_images=False).geometry, MapsGeometry)


class _Found(NamedTuple):
    """What a fit's standard errors and tests are computed from: S (the shared block of the normal equations,
    over every texel), σ² and the number of residuals, each mapped parameter's variance per texel in its own units
    (T, C) (the normal's: its angle's, in rad², (T, 1)), the undetermined test (:mod:`._determined`), and per
    texel the Wald test's variances (the diagonal of each block's inverse, (T, P)) and the score test's gradients
    and curvatures in q (T, Q)."""

    schur: np.ndarray
    sigma2: float
    m: int
    variance: Dict[str, np.ndarray]
    test: Undetermined
    wald_variance: np.ndarray
    shared_gradient: np.ndarray
    shared_curvature: np.ndarray


PER_TEXEL = ("block", "sensitivity", "block_inverse", "shared_gradient", "shared_curvature")


def _found(fit: CandidateFit, cfg: MapsConfig, precision: str) -> _Found:
    """The fit's :class:`_Found`: S summed over every part and process first (its inverse enters every texel's
    covariance), then each part's own terms and its undetermined scan, in one pass."""
    parts, p, q = fit.parts, fit.solution.p, fit.solution.q
    m = parts.residuals()
    costs = parts.collective.gather(fit.solution.cost)
    sigma2 = noise_variance(costs, m / max(len(costs), 1) - fit.partition.p_size, cfg.significance ** 2)
    rcond, loading = cfg.uncertainty.rcond(precision), cfg.uncertainty.loading
    eq, _ = cfg.solver.sums(parts, p, q)
    inverse, unresolved = shared_inverse(eq.schur, rcond, loading)
    _, probes, masks = probes_of(fit.partition, q)
    each = {k: [] for k in ("var_u", "unresolved", "wald", "gq", "cq", "flat")}
    for i in range(len(parts)):
        tiles, rows = parts.tiles(i), parts.rows(i)
        e = cfg.solver.bordered(tiles, p[rows], q, PER_TEXEL)
        blocks, tu = texel_inverses(e.block, rcond, loading)
        cov = np.diagonal(blocks, axis1=1, axis2=2) + np.einsum("tpq,qr,tpr->tp", e.sensitivity, inverse,
                                                                 e.sensitivity)
        each["var_u"].append(sigma2 * np.maximum(cov, 0.0))
        each["unresolved"].append(tu)
        each["wald"].append(np.diagonal(e.block_inverse, axis1=1, axis2=2))
        each["gq"].append(e.shared_gradient)
        each["cq"].append(e.shared_curvature)
        each["flat"].append(range_scan(tiles, p[rows], q, probes, masks) < cfg.significance)
    joined = {k: np.concatenate(v) for k, v in each.items()}
    var_u = joined["var_u"]
    variance = {}
    for n, sl in _columns(fit.partition.mapped).items():
        u = p[:, sl]
        dxdu = np.asarray(jax.jvp(lambda a: to_constrained(n, a), (jnp.asarray(u),), (jnp.ones_like(u),))[1])
        variance[n] = var_u[:, sl] * dxdu ** 2
    if fit.partition.normals:
        sl = slice(fit.partition.p_size - 2, fit.partition.p_size)
        slopes = p[:, sl]
        variance[NORMAL_MAP] = (var_u[:, sl].sum(1) / (1.0 + np.sum(slopes ** 2, axis=1)) ** 2)[:, None]
    test = undetermined(fit.partition, parts.collective, joined["flat"], p, q, inverse, unresolved, variance,
                        joined["unresolved"], sigma2, cfg.significance)
    return _Found(eq.schur, sigma2, m, variance, test, joined["wald"], joined["gq"], joined["cq"])


def _decide(fit: CandidateFit, starts, est, cfg: MapsConfig, normals: bool, precision: str, masking: str, fixed,
            bar, say) -> Tuple[CandidateFit, Dict[str, Evidence], _Found]:
    """The tests of :mod:`._select` on the fit: a default map that the data do not need is shared again, a
    shared parameter that the data demand becomes a map; solved again where either changed."""
    found = _found(fit, cfg, precision)
    decisions = _tests(fit, found, cfg)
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
        mean = {n: _mean_value(fit, n, found.test.texels.get(n)) for n in drop}
        fit = _shared_again(fit, drop, mean, add, starts, cfg, normals and not flat, masking, fixed, bar)
        found = _found(fit, cfg, precision)
    return fit, decisions, found


def _smoothed(fit: CandidateFit, smoothing: Smoothing, cfg: MapsConfig, sigma2: float):
    """The fit with its texels at the smoothness prior's minimum (:mod:`._smooth`), their costs the data's."""
    s = smoothing.run(cfg.solver, fit.parts.single(), fit.solution.p, fit.solution.q, sigma2)
    solution = fit.solution._replace(p=s.p, cost=s.data_cost, steps=fit.solution.steps + s.texel_steps)
    return replace(fit, solution=solution), s


def _mean_value(fit: CandidateFit, name: str, undetermined_at: Optional[np.ndarray]):
    """A map's mean over the texels (of every process) that determine it (the specification's default where none
    does)."""
    values, _ = fit.partition.mapped_values(fit.solution.p)
    keep = ~undetermined_at if undetermined_at is not None else np.ones(len(values[name]), dtype=bool)
    every = fit.parts.collective
    count = every.total(keep.sum())
    if not count:
        return np.asarray(PARAMETERS[name].default, dtype=float)
    return every.sum(np.sum(values[name][keep], axis=0)) / count


def _shared_again(fit, drop, mean, add, starts, cfg, normals, masking, fixed, bar):
    """The fit with the maps ``drop`` shared (started at their texels' mean) and ``add`` mapped (started at their
    shared value), from the fit's shared values; a few shared steps over every texel, as the final fit."""
    values = {**fit.values, **as_python(fit.partition.shared.unpack(jnp.asarray(fit.solution.q)))}
    values.update({n: (tuple(float(c) for c in v) if np.ndim(v) else float(v)) for n, v in mean.items()})
    mapped = tuple(n for n in fit.partition.mapped if n not in drop) + tuple(add)
    free = tuple(sorted(set(shared_free(values, fit.key, mapped, tuple(fixed))) | set(drop),
                        key=list(PARAMETERS).index))
    every = replace(cfg.solver, outer_steps=cfg.final_shared_steps, restarts=0)
    return solve_split(fit, values, mapped, free, starts, every, normals, masking, bar)


def _columns(names) -> Dict[str, slice]:
    out, i = {}, 0
    for n in names:
        c = PARAMETERS[n].channels
        out[n] = slice(i, i + c)
        i += c
    return out


def _tests(fit: CandidateFit, found: _Found, cfg: MapsConfig) -> Dict[str, Evidence]:
    """Every free parameter's test at the fit (see :mod:`._select`); a map's over the texels that determine it.
    The statistics are each texel's; a map's Wald centre sums over every process, and the decision sees every
    process's texels."""
    sigma2, every = found.sigma2, fit.parts.collective
    gq, cq, var = found.shared_gradient, found.shared_curvature, found.wald_variance
    total = fit.cost
    out: Dict[str, Evidence] = {}
    p = fit.solution.p

    def decide(test, stat, channels):
        return cfg.test.decide(test, every.gather(stat), channels, sigma2, total)

    for n, sl in _columns(fit.partition.mapped).items():
        if n != "base_metalness":  # (the base's choice: decided by the search)
            und = found.test.texels[n]
            x, v = p[~und, sl], np.maximum(var[~und, sl], 1e-300)
            weight = every.sum(np.sum(1.0 / v, axis=0))
            centre = every.sum(np.sum(x / v, axis=0)) / np.where(weight > 0, weight, 1.0)
            e = decide("wald", wald(x, v, sigma2, centre=centre), sl.stop - sl.start)
            out[n] = replace(e, undetermined=found.test.shares[n])
    if fit.partition.normals:
        sl = slice(fit.partition.p_size - 2, fit.partition.p_size)
        out[NORMAL_MAP] = decide("wald", wald(p[:, sl], var[:, sl], sigma2, centre=np.zeros(2)), 2)
    for n, sl in _columns(fit.partition.shared.free).items():
        out[n] = decide("score", score(gq[:, sl], cq[:, sl], sigma2), sl.stop - sl.start)
    return out


def _maps_of(fit: CandidateFit, found: _Found):
    """(maps, standard-error maps, every parameter's shared value (a mapped one: its mean over the texels),
    coverage) of a fit, assembled from every process's texels.  A texel where the data do not determine a map's
    value holds the mean of the texels that do (the specification's default where none does) and a standard
    error of the parameter's range's width; texels without samples take the mean of the others (the geometric
    normal for the normal map)."""
    every = fit.parts.collective
    bands = fit.parts.bands
    index = every.gather(bands.index)
    mapped, normal = fit.partition.mapped_values(fit.solution.p)
    values = as_python(fit.partition.shared.unpack(jnp.asarray(fit.solution.q)))
    h, w = bands.shape
    maps, std = {}, {}

    def image(x: np.ndarray, fill) -> np.ndarray:
        full = np.empty((h * w,) + x.shape[1:], dtype=np.float32)
        full[...] = fill
        full[index] = x
        return full.reshape((h, w) + x.shape[1:])

    for n in fit.partition.mapped:
        x, und = mapped[n].copy(), found.test.texels[n]
        sd = np.sqrt(found.variance[n]).reshape(x.shape)
        fill = _mean_value(fit, n, und)  # (in every process: a sum over all of them)
        x[und] = fill
        sd[und] = parameter_width(n, values)
        x, sd = every.gather(x.astype(np.float32)), every.gather(sd.astype(np.float32))
        mean = np.mean(x.astype(float), axis=0)
        maps[n] = image(x, mean)
        std[n] = image(sd, 0.0)
        values[n] = tuple(float(c) for c in mean) if x.ndim > 1 else float(mean)
    if normal is not None:
        maps[NORMAL_MAP] = image(every.gather(np.asarray(normal, dtype=np.float32)), np.array([0.0, 0.0, 1.0]))
        angle = np.degrees(np.sqrt(found.variance[NORMAL_MAP][:, 0]))
        std[NORMAL_MAP] = image(every.gather(angle.astype(np.float32)), 0.0)
    values = {k: check_value(k, v) for k, v in values.items()}
    coverage = np.zeros(h * w, dtype=bool)
    coverage[index] = True
    return maps, std, values, coverage.reshape(h, w)


def _undetermined_of(found: _Found) -> Dict[str, str]:
    """Every parameter the data leave undetermined (a map's: at how many of its texels), with why."""
    out = {n: f"at {100 * share:.1f} % of the texels, whose whole range changes no sample by 0.1 % (or "
              f"whose standard error at a residual of 0.1 % spans half its range)"
           for n, share in found.test.shares.items() if share > 0}
    out.update(found.test.shared)
    return out


def _undetermined_warnings(found: _Found, partition) -> List[str]:
    """A warning for each shared value the data do not determine and each map they do not determine at 1 % of
    its texels or more."""
    out = [f"{n}: {why}; its value is the solve's, not a measurement"
           for n, why in found.test.shared.items()]
    for n, share in found.test.shares.items():
        if share >= 0.01:
            filled = ("the mean of the texels that determine it" if share < 1.0 else
                      f"the specification's default {PARAMETERS[n].default}")
            out.append(f"{n}: the data do not determine it at {100 * share:.1f} % of the texels; those "
                       f"texels hold {filled}, and their standard error is its range's width")
    return out


