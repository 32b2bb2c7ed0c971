"""The spatially varying structure search: which base and layers the sample has, judged on held-out images.

A homogeneous fit of a varying sample mistakes the variation for layers (the relief capture's came out as
dielectric+coat+thin_film at 51 % error), so the structure is chosen with the maps in place: every candidate is
a spatially varying fit (:func:`._candidate.solve_candidate`) of a random subset of texels on the training
images, and is judged by its cost on the held-out images of the same texels.  The bases (dielectric, metal,
mixed) are fitted first; a mixed base (a metalness map) must beat the better pure one.  Then layers are added one
at a time, each candidate started from the structure it extends, the one that lowers the held-out cost most
first, while it beats that structure.

A candidate beats another when it lowers the held-out cost by ``margin`` (the homogeneous search's held-out rule,
``SearchConfig.heldout_gain``), and the training cost as much (its ``layer_min_gain``: a structure that extends
another and fits its training images worse has only been solved worse), *and* the share of texels that gain significantly, less the share that lose, is
at least ``min_share``: a texel gains where its held-out cost falls by more than ½ σ² χ²₁(0.999) (σ² from the
other's training texels, :func:`._select.noise_variance`, floored at the significance), and loses where it rises
by as much.  A sum alone is carried by the few texels that a solve leaves in a poor minimum: on the noise-free
coated capture, whose coat's fit already sat at the significance floor, such texels made a film look 94 % better
and a fuzz 82 %.  A real layer, or a metal inlay, gains at many texels and loses at few; a solve's poor minima
come and go between candidates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from ._candidate import CandidateFit, SpatialKey
from ._select import CHI2_999, noise_variance

__all__ = ["SpatialSearch", "SEARCH_LAYERS"]

SEARCH_LAYERS = ("coat", "fuzz", "thin_film")
"""The layers the search tries (shared parameters over every texel)."""


@dataclass(frozen=True)
class SpatialSearch:
    """Settings of the search (see the module)."""

    texels: int = 1024
    """The random subset of texels every candidate is fitted on."""
    margin: float = 0.02
    """The share of the other's held-out cost a base or layer must save."""
    min_share: float = 0.02
    """The share of texels that must gain significantly (net of those that lose)."""
    layers: Tuple[str, ...] = SEARCH_LAYERS

    def beats(self, c: CandidateFit, other: CandidateFit, floor: float) -> Tuple[bool, float]:
        """Whether ``c`` beats ``other`` (see the module), and the share of texels that gain significantly less
        the share that lose."""
        m = other.parts.residuals()
        sigma2 = noise_variance(other.solution.cost, m / max(len(other.solution.cost), 1) - other.partition.p_size,
                                floor)
        gain = other.heldout_texels - c.heldout_texels
        level = 0.5 * sigma2 * CHI2_999[1]
        share = float(np.mean(gain > level) - np.mean(gain < -level)) if len(gain) else 0.0
        lower = c.cost < (1.0 - self.margin) * other.cost and c.heldout_cost < (1.0 - self.margin) * other.heldout_cost
        return lower and share >= self.min_share, share

    def run(self, fit: Callable[[SpatialKey, Optional[CandidateFit]], CandidateFit], say: Callable[[str], None],
            floor: float) -> Tuple[SpatialKey, Dict[SpatialKey, CandidateFit]]:
        """The chosen structure and every candidate fitted (``fit(key, parent)``: a candidate's fit, started from
        the one it extends, with its held-out costs); ``floor``: the residuals' variance floor."""
        seen: Dict[SpatialKey, CandidateFit] = {}

        def judged(key: SpatialKey, parent: Optional[CandidateFit] = None) -> CandidateFit:
            if key not in seen:
                seen[key] = fit(key, parent)
                say(f"{key.label:32s} training {seen[key].cost:.4g}  held-out {seen[key].heldout_cost:.4g}")
            return seen[key]

        def versus(c: CandidateFit, other: CandidateFit) -> bool:
            ok, share = self.beats(c, other, floor)
            c.comparison = {"against": other.key.label, "improved_share": share, "kept": ok}
            say(f"  {c.key.label} against {other.key.label}: held-out cost {c.heldout_cost:.4g} against "
                f"{other.heldout_cost:.4g}, {100 * share:.1f} % of texels gain (net): {'kept' if ok else 'not kept'}")
            return ok

        pure = min((judged(SpatialKey(b)) for b in ("dielectric", "metal")), key=lambda c: c.heldout_cost)
        mixed = judged(SpatialKey("mixed"))
        best = mixed if versus(mixed, pure) else pure
        while True:
            tried: List[CandidateFit] = [judged(best.key.plus(layer), best) for layer in self.layers
                                         if layer not in best.key.layers]
            if not tried:
                break
            better = min(tried, key=lambda c: c.heldout_cost)
            if not versus(better, best):
                break
            best = better
        return best.key, seen
