"""One structure's spatially varying fit: its unknowns, where its texels start, and its solve.

A structure is a base and layers, as the homogeneous search's (:class:`~openpbr_fit._fit._structure.Key`), with a
third base, ``mixed``: both lobes built and the metalness a map (each texel dielectric or metal).  The mapped
parameters are :data:`DEFAULT_MAPS` (with the metalness for a mixed base) and the shading normal where it is
fitted; every other parameter that the homogeneous fit would free is shared (:func:`shared_free`).

Each texel starts from several points and keeps its best (:meth:`~._solver.SpatialSolver.multistart`): the
photometric-stereo normal and albedo at two roughnesses, and the half vector of its brightest highlight at two
lower ones (a narrow highlight between the lights is otherwise out of reach); a mixed base adds the metal starts
(the albedo's hue as F0).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import jax.numpy as jnp
import numpy as np

from .._bsdf import Structure, structure_of
from .._fit._starts import Estimates, free_for, layer_values, started
from .._fit._structure import Key
from .._parameters import defaults
from .._reparam import as_python
from ._bands import TexelBands
from ._devices import Devices
from ._layout import Texels
from ._params import TexelPartition
from ._solver import Parts, SpatialSolution, SpatialSolver, Tiles

__all__ = ["DEFAULT_MAPS", "SpatialKey", "TexelStarts", "CandidateFit", "shared_free", "solve_candidate", "solve_split",
           "heldout_costs"]

DEFAULT_MAPS = ("base_color", "specular_roughness")
"""Mapped in every structure (besides the normal and a mixed base's metalness); the tests of :mod:`._select`
may share them again."""

NOT_SHARED = ("specular_roughness_anisotropy", "coat_roughness_anisotropy", "base_metalness",
              "base_diffuse_roughness", "coat_color", "fuzz_color", "coat_weight", "thin_film_weight")
"""Held at their start (the specification's default, or ``freeze``) rather than shared: an anisotropic lobe is not
searched in maps, the metalness is the base's (0, 1, or a map), and the others are barely determined beside the
maps: free, a coated sample's solve took its diffuse roughness to 0 and its specular colour to (0.5, 0, 0.03)
(the coat hides the base's own highlight), leaving the shared solve at twice the cost of the truth."""
DIELECTRIC_HELD = ("specular_color",)
"""Also held for a dielectric or mixed base (a metal's specular colour is its edge tint, shared)."""


FULL_LAYERS = ("coat_weight", "thin_film_weight")
"""Held at 1 (the layer covers the sample) unless the user freezes another value: seen from above under a dome,
a coat's weight and its IOR both scale its highlight, and a free weight ended at 0.49 with an IOR of 1.79 where
the sample's coat has weight 1 and IOR 1.5 (its base colours then 0.03 off)."""
LAYER_STARTS = {"coat_roughness": 0.1}
"""Where a layer's shared parameter starts when its value (the default) would stall the solve: a coat of roughness
0 is a mirror whose highlight no texel sees, so its roughness had no gradient (the coated sample's cost stayed at
9200, its coat roughness at 0)."""


SHARED_GRID = {
    "coat": {"coat_roughness": (0.05, 0.15, 0.35), "coat_ior": (1.4, 1.6)},
    "fuzz": {"fuzz_roughness": (0.3, 0.7), "fuzz_weight": (0.2, 0.6)},
    "thin_film": {"thin_film_thickness": (0.2, 0.35, 0.5), "thin_film_ior": (1.5, 2.0)},
}
"""Each layer's grid of shared starts: the texels are solved briefly (``GRID_STEPS``, from one start each) at every
point, and the cheapest point starts the solve.  From one start, a coat whose highlight is narrower or placed
otherwise than the sample's leaves every texel chasing it with its normal and roughness: the coated sample's
texels stayed at a median cost 50 times the noise, and the shared steps never recovered."""
GRID_STEPS = 8


class SpatialKey(NamedTuple):
    """A spatially varying structure: ``base`` ``dielectric``, ``metal`` or ``mixed``, and layers (sorted)."""

    base: str
    layers: Tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return "+".join((self.base,) + self.layers)

    def plus(self, layer: str) -> "SpatialKey":
        return SpatialKey(self.base, tuple(sorted(self.layers + (layer,))))

    @classmethod
    def parse(cls, text: str) -> "SpatialKey":
        from .._fit._structure import parse

        parts = str(text).split("+")
        if parts[0] == "mixed":
            return cls("mixed", parse("+".join(["dielectric"] + parts[1:])).layers)
        key = parse(text)
        return cls(key.base, key.layers)


class TexelStarts(NamedTuple):
    """What the data say about each texel before any solve (photometric stereo, :mod:`._starts`)."""

    normals: np.ndarray
    highlight_normals: np.ndarray
    albedo: np.ndarray

    def subset(self, rows: np.ndarray) -> "TexelStarts":
        return TexelStarts(self.normals[rows], self.highlight_normals[rows], self.albedo[rows])


def base_values(key: SpatialKey, start: Mapping[str, Any], est: Estimates,
                start_given: Sequence[str] = ()) -> Dict[str, Any]:
    """The shared values a structure starts from (``start`` with its layers switched on, every other off; a coat's
    or film's weight 1 unless ``start_given`` names it)."""
    v = layer_values(Key.of("metal" if key.base == "metal" else "dielectric", key.layers), start, est, False)
    for name, value in LAYER_STARTS.items():
        if name.split("_")[0] in key.layers and float(v[name]) == 0.0:
            v[name] = value
    for name in FULL_LAYERS:
        if v[name] != 0.0 and name not in start_given:
            v[name] = 1.0
    if key.base == "mixed":
        v["base_metalness"] = 0.5  # (builds both lobes; the texels' own metalness replaces it)
    return v


def shared_free(values: Mapping[str, Any], key: SpatialKey, mapped: Sequence[str], user_fixed: Sequence[str],
                user_free: Sequence[str] = ()) -> Tuple[str, ...]:
    """The shared free parameters of a structure: those the homogeneous fit would free at ``values``
    (:func:`~openpbr_fit._fit._starts.free_for`), less the mapped ones, :data:`NOT_SHARED` and (unless metal)
    :data:`DIELECTRIC_HELD`, unless ``user_free`` names them."""
    base = "metal" if key.base == "metal" else "dielectric"
    free, _ = free_for(values, base, tuple(user_free), tuple(user_fixed))
    held = NOT_SHARED + (DIELECTRIC_HELD if key.base != "metal" else ())
    return tuple(n for n in free if n not in mapped and (n not in held or n in user_free))


def _metal_colour(albedo: np.ndarray) -> np.ndarray:
    """A metal's F0 start from an albedo: its hue at a bright level."""
    top = np.maximum(albedo.max(axis=1, keepdims=True), 1e-6)
    return np.clip(0.9 * albedo / top, 0.05, 0.95)


def texel_starts(partition: TexelPartition, key: SpatialKey, starts: TexelStarts,
                 values: Mapping[str, Any]) -> List[np.ndarray]:
    """Each texel's start vectors for a structure (see the module); a mapped parameter that the starts do not
    set starts at its shared value in ``values`` at every texel."""
    t = len(starts.normals)
    others = {n: np.broadcast_to(np.asarray(values[n], dtype=float), (t,) + np.shape(values[n]))
              for n in partition.mapped}
    colour = np.clip(starts.albedo, 0.02, 0.95)
    plans = [(0.3, starts.normals, 0.0), (0.6, starts.normals, 0.0), (0.15, starts.highlight_normals, 0.0),
             (0.35, starts.highlight_normals, 0.0)]
    if key.base == "metal":
        plans = [(r, n, 1.0) for r, n, _ in plans]
    elif key.base == "mixed":
        plans += [(0.3, starts.normals, 1.0), (0.2, starts.highlight_normals, 1.0)]
    out = []
    for roughness, normals, metal in plans:
        values = {**others, "base_color": _metal_colour(colour) if metal else colour,
                  "specular_roughness": np.full(t, roughness), "base_metalness": np.full(t, metal)}
        out.append(partition.pack_texels(values, normals))
    return out


@dataclass
class CandidateFit:
    """One structure's fit over a set of texels."""

    key: SpatialKey
    partition: TexelPartition
    structure: Structure
    values: Dict[str, Any]
    """The shared values it started from (every parameter)."""
    solution: SpatialSolution
    parts: Parts
    heldout_cost: Optional[float] = None
    """½‖r‖² over the held-out images' samples (None: none held out)."""
    heldout_texels: Optional[np.ndarray] = None
    """(T,) each texel's share of ``heldout_cost``."""
    comparison: Optional[Dict[str, Any]] = None
    """The search's judgement against the structure it was compared with (:mod:`._search`)."""

    @property
    def cost(self) -> float:
        """½‖r‖² over every texel (of every process)."""
        return self.parts.collective.total(self.solution.cost.sum())


Starts = Union[TexelStarts, Callable[[Texels], TexelStarts]]
"""Where the texels start: their :class:`TexelStarts`, or how to compute them from a band's texels."""


def solve_candidate(key: SpatialKey, texels: Union[Texels, TexelBands], starts: Starts, est: Estimates,
                    solver: SpatialSolver,
                    normals: bool, dtype, masking: str, fixed: Mapping[str, Any] = {},
                    extra_maps: Sequence[str] = (), progress=None, shared_start: Optional[np.ndarray] = None,
                    parent: Optional[CandidateFit] = None) -> CandidateFit:
    """The fit of structure ``key`` over ``texels`` (in memory, or bands of a capture) from the texels'
    ``starts`` (see the module);
    ``shared_start``: the shared unknowns q to start from (another fit's of the same structure); ``parent``: the
    fit of a structure that ``key`` extends by a layer, whose shared values start the ones they share (the grid
    of shared starts then spans the new layer's parameters only)."""
    values = base_values(key, {**defaults(), **fixed}, est, tuple(fixed))
    mapped = DEFAULT_MAPS + (("base_metalness",) if key.base == "mixed" else ()) + tuple(extra_maps)
    free = shared_free(values, key, mapped, tuple(fixed))
    if parent is not None:
        fitted = as_python(parent.partition.shared.unpack(jnp.asarray(parent.solution.q)))
        values.update({n: fitted[n] for n in parent.partition.shared.free if n in free})
    bands = texels if isinstance(texels, TexelBands) else TexelBands.of(texels)
    partition, structure, parts, begin = _set_up(values, mapped, free, bands, solver, normals, dtype, masking)
    starts_of = _starts_of(partition, key, bands, starts, begin)
    if shared_start is not None:
        q0 = np.asarray(shared_start, dtype=float)
    else:
        new_layers = tuple(k for k in key.layers if parent is None or k not in parent.key.layers)
        tiles = parts.single()
        q0 = _best_on_grid(new_layers, partition, begin, free, tiles, starts_of(tiles.texels)[0], solver)
    box = tuple(np.asarray(b, dtype=float) for b in partition.shared.box())
    sol = solver.solve(parts, starts_of, q0, box, progress)
    return CandidateFit(key, partition, structure, values, sol, parts)


def solve_split(fit: CandidateFit, values: Mapping[str, Any], mapped: Sequence[str], free: Sequence[str],
                starts: Starts, solver: SpatialSolver, normals: bool, masking: str,
                progress=None) -> CandidateFit:
    """``fit``'s structure over its texels with another split (the ``mapped`` parameters, the shared ``free``
    ones, ``normals`` fitted or not), from the shared ``values`` (every parameter)."""
    bands = fit.parts.bands
    partition, structure, parts, begin = _set_up(values, mapped, free, bands, solver, normals, fit.parts.dtype,
                                                 masking)
    q0 = np.asarray(partition.shared.pack(begin), dtype=float)
    box = tuple(np.asarray(b, dtype=float) for b in partition.shared.box())
    sol = solver.solve(parts, _starts_of(partition, fit.key, bands, starts, begin), q0, box, progress)
    return CandidateFit(fit.key, partition, structure, dict(values), sol, parts)


def _set_up(values, mapped, free, bands: TexelBands, solver: SpatialSolver, normals: bool, dtype, masking: str):
    """(partition, structure, parts, the start values with ``free`` switched on) of a split."""
    begin = started(values, free)
    partition = TexelPartition.create(begin, mapped, free, normals)
    structure = structure_of(begin).with_masking(masking)
    parts = Parts(bands, partition, structure, solver.tile, dtype, Devices.of(solver.devices))
    return partition, structure, parts, begin


def _starts_of(partition: TexelPartition, key: SpatialKey, bands: TexelBands, starts: Starts, begin):
    """A band's start vectors from its texels (:func:`texel_starts`), from given starts (one band) or computed."""
    if isinstance(starts, TexelStarts):
        if len(bands) != 1:
            raise ValueError("the texels' starts are given for one band; expected how to compute them per band")
        given = texel_starts(partition, key, starts, begin)
        return lambda texels: given
    return lambda texels: texel_starts(partition, key, starts(texels), begin)


def _best_on_grid(layers: Sequence[str], partition: TexelPartition, values: Mapping[str, Any], free: Sequence[str],
                  tiles: Tiles, start: np.ndarray, solver: SpatialSolver) -> np.ndarray:
    """The shared start of :data:`SHARED_GRID` (its points over the free parameters of ``layers``) whose brief
    texel solve costs least; the plain start without a grid.  (Over every layer of a structure at once the grid
    was their product: 144 points for coat, fuzz and film, 6 minutes of a coated capture's search.)"""
    axes = {n: vals for layer in layers for n, vals in SHARED_GRID.get(layer, {}).items() if n in free}
    plain = np.asarray(partition.shared.pack(values), dtype=float)
    if not axes:
        return plain
    best, best_cost = plain, np.inf
    for point in itertools.product(*axes.values()):
        q = np.asarray(partition.shared.pack({**values, **dict(zip(axes, point))}), dtype=float)
        _, cost, _, _ = solver.inner(tiles, start, q, max_steps=GRID_STEPS)
        total = float(np.sum(np.where(np.isfinite(cost), cost, np.inf)))
        if total < best_cost:
            best, best_cost = q, total
    return best


def heldout_costs(fit: CandidateFit, heldout: Texels, solver: SpatialSolver) -> np.ndarray:
    """Each texel's ½‖r_t‖² over its held-out slots at the fit's unknowns (the same texels, their other images)."""
    tiles = Tiles(heldout, fit.partition, fit.structure, solver.tile, fit.parts.dtype, fit.parts.devices)
    return solver.costs(tiles, fit.solution.p, fit.solution.q)
