"""Which parameters vary: each free parameter is either shared by every texel or a map, by a test against the
noise level.

With σ² the residuals' variance (:func:`noise_variance`: from the texels' median cost, so that the few texels a
solve leaves in a poor minimum do not inflate it; floored at the search's significance), each texel's statistic
follows a χ² law with one degree of freedom per channel where the parameter does not vary:

* a map that could be shared (the *Wald* statistic, Wald 1943): w_t = (x_t - x̄)² / (σ² v_t), the texel's
  deviation from the precision-weighted mean x̄ in units of its variance v_t (the diagonal of the texel block's
  inverse); the geometric normal is the shared alternative of the normal map (its slopes against 0);
* a shared parameter that could be a map (the *score* statistic, Rao 1948): u_t = g_t² / (σ² c_t), the texel's
  gradient g_t = B_tᵀr_t of its cost in the parameter over its curvature c_t given its own unknowns.

A parameter is a map where at least ``min_share`` of the texels have a statistic above the χ² law's
``1 - 1e-3`` quantile (0.1 % would by chance) and the cost those texels stand for (σ² w_t / 2 or σ² u_t / 2, what
the map gains them to first order) is at least ``min_gain`` of the total cost.  A sum over every texel would let
the few texels in a poor minimum, whose gradients are large in every parameter, make each parameter a map.  A map's
test counts only the texels whose value the data determine (:mod:`._determined`): a base's roughness under a coat
of the same IOR takes any value at every texel, and its scatter is no pattern.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

__all__ = ["Evidence", "MapTest", "wald", "score", "noise_variance", "CHI2_999"]


CHI2_999 = {1: 10.828, 2: 13.816, 3: 16.266}
"""The 0.999 quantiles of the χ² laws of 1-3 degrees of freedom (standard tables)."""


@dataclass(frozen=True)
class Evidence:
    """One parameter's test: its name, the share of texels whose statistic exceeds the quantile (and the share
    the decision needs), the cost those texels stand for and the total cost, the decision (``"map"`` or
    ``"shared"``), and a map's share of texels left out as undetermined."""

    test: str
    share: float
    min_share: float
    gain: float
    total: float
    decision: str
    undetermined: float = 0.0

    def as_dict(self) -> Dict[str, object]:
        return {"test": self.test, "share_significant": self.share, "min_share": self.min_share, "gain": self.gain,
                "total_cost": self.total, "decision": self.decision,
                "undetermined_share": self.undetermined}


@dataclass(frozen=True)
class MapTest:
    """Settings of the tests (see the module)."""

    min_share: float = 0.02
    """The share of texels whose statistic must exceed the quantile."""
    min_gain: float = 0.01
    """The share of the total cost the map must stand for."""

    def decide(self, test: str, per_texel: np.ndarray, channels: int, sigma2: float, total: float) -> Evidence:
        """The decision on per-texel statistics (T,) of ``channels`` degrees of freedom each."""
        over = per_texel > CHI2_999[channels]
        share = float(np.mean(over)) if len(per_texel) else 0.0
        gain = 0.5 * sigma2 * float(np.sum(per_texel[over]))
        on = share >= self.min_share and gain >= self.min_gain * max(total, 1e-300)
        return Evidence(test, share, self.min_share, gain, float(total), "map" if on else "shared")


def noise_variance(costs: np.ndarray, residuals_per_texel: float, floor: float) -> float:
    """σ² from the texels' costs ½‖r_t‖² (each σ² χ²(k)/2 with k residuals per texel, less their unknowns): twice
    their median over the median of χ²(k) (≈ k - 2/3), floored."""
    k = max(residuals_per_texel, 1.0)
    return max(2.0 * float(np.median(costs)) / max(k - 2.0 / 3.0, 1.0 / 3.0), floor)


def wald(x: np.ndarray, variance: np.ndarray, sigma2: float, centre: Optional[np.ndarray] = None) -> np.ndarray:
    """Each texel's (x_t - x̄)² / (σ² v_t), summed over its channels (x, variance (T,) or (T, C)); ``centre``:
    the shared alternative (default: the precision-weighted mean)."""
    if not len(x):
        return np.zeros(0)
    x = x.reshape(len(x), -1)
    v = np.maximum(variance.reshape(len(x), -1), 1e-300)
    if centre is None:
        centre = np.sum(x / v, axis=0) / np.sum(1.0 / v, axis=0)
    return np.sum((x - centre) ** 2 / v, axis=1) / sigma2


def score(gradient: np.ndarray, curvature: np.ndarray, sigma2: float) -> np.ndarray:
    """Each texel's g_t² / (σ² c_t), summed over its channels (gradient, curvature (T,) or (T, C))."""
    g = gradient.reshape(len(gradient), -1)
    c = np.maximum(curvature.reshape(len(gradient), -1), 1e-300)
    return np.sum(g * g / c, axis=1) / sigma2
