"""The spatially varying structure search: which base and layers the sample has, judged on held-out images.

A homogeneous fit of a varying sample mistakes the variation for layers (the relief capture's came out as
dielectric+coat+thin_film at 51 % error), so the structure is chosen with the maps in place: every candidate is
a spatially varying fit (:func:`._candidate.solve_candidate`) of a random subset of texels on the training
images, and is judged by its cost on the held-out images of the same texels.  The bases (dielectric, metal,
mixed) are fitted first; a mixed base (a metalness map) must beat the better pure one by the margin.  Then
layers are added one at a time, the one that lowers the held-out cost most first, while it lowers it by at least
the margin of the best structure's (the homogeneous search's held-out rule, ``SearchConfig.heldout_gain``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Tuple

from ._candidate import CandidateFit, SpatialKey

__all__ = ["SpatialSearch", "SEARCH_LAYERS"]

SEARCH_LAYERS = ("coat", "fuzz", "thin_film")
"""The layers the search tries (shared parameters over every texel)."""


@dataclass(frozen=True)
class SpatialSearch:
    """Settings of the search (see the module)."""

    texels: int = 1024
    """The random subset of texels every candidate is fitted on."""
    margin: float = 0.02
    """The share of the best held-out cost a base or layer must save to be kept."""
    layers: Tuple[str, ...] = SEARCH_LAYERS

    def run(self, fit: Callable[[SpatialKey], CandidateFit], say: Callable[[str], None]) -> Tuple[
            SpatialKey, Dict[SpatialKey, CandidateFit]]:
        """The chosen structure and every candidate fitted (``fit``: a candidate's fit with its held-out cost)."""
        seen: Dict[SpatialKey, CandidateFit] = {}

        def judged(key: SpatialKey) -> CandidateFit:
            if key not in seen:
                seen[key] = fit(key)
                say(f"{key.label:32s} training {seen[key].cost:.4g}  held-out {seen[key].heldout_cost:.4g}")
            return seen[key]

        pure = min((judged(SpatialKey(b)) for b in ("dielectric", "metal")), key=lambda c: c.heldout_cost)
        mixed = judged(SpatialKey("mixed"))
        best = mixed if mixed.heldout_cost < (1.0 - self.margin) * pure.heldout_cost else pure
        while True:
            tried: List[CandidateFit] = [judged(best.key.plus(layer)) for layer in self.layers
                                         if layer not in best.key.layers]
            if not tried:
                break
            better = min(tried, key=lambda c: c.heldout_cost)
            if better.heldout_cost >= (1.0 - self.margin) * best.heldout_cost:
                break
            best = better
        return best.key, seen
