"""An optional smoothness prior on the maps (``--smooth``): a Gaussian Markov random field over the texel grid.

With σ the residuals' noise level and τ_j the expected difference of entry j (a mapped value, or a normal's
slope) between neighbouring texels, the cost becomes

    ½ Σ_t ‖r_t‖² + ½ Σ_{t~s} Σ_j (σ / τ_j)² (x_tj - x_sj)²

over the 4-neighbour pairs t~s of covered texels: the negative log posterior of the data and a prior under
which neighbours differ by N(0, τ_j²).  The coupling breaks the texel blocks apart, so the stage minimises it by
block coordinate descent on a checkerboard: the texels of one colour have neighbours of the other colour only,
so with those held each texel's part of the cost is its own,

    ½ ‖r_t‖² + ½ Σ_j deg_t (σ / τ_j)² (x_tj - x̄_tj)²        (x̄_t: the mean of its neighbours),

solved exactly by the texel solve (:meth:`~._solver.SpatialSolver.inner`) with the prior as extra residuals.  Each
half sweep lowers the cost (Gauss-Seidel on the red and black texels), and the sweeps stop when one gains less
than ``rtol`` of it.  The shared values stay where the fit put them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Mapping, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from .._maps import NORMAL_MAP
from .._parameters import PARAMETERS
from ._params import TexelPartition
from ._solver import SpatialSolver, Tiles

__all__ = ["Smoothing", "Smoothed", "neighbours"]


class Smoothed(NamedTuple):
    p: np.ndarray
    data_cost: np.ndarray
    """(T,) ½‖r_t‖² of each texel's data residuals at p."""
    prior_cost: float
    history: List[float]
    """The total cost before the first sweep and after each."""
    texel_steps: int


def neighbours(index: np.ndarray, shape) -> np.ndarray:
    """(T, 4) the rows of each texel's up, down, left and right neighbours among the texels (-1: none)."""
    h, w = shape
    row_of = np.full(h * w, -1, dtype=np.int64)
    row_of[index] = np.arange(len(index))
    r, c = index // w, index % w
    out = np.full((len(index), 4), -1, dtype=np.int64)
    for k, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        out[inside, k] = row_of[(rr * w + cc)[inside]]
    return out


@dataclass(frozen=True)
class Smoothing:
    """The prior's settings (see the module): ``scales`` the expected neighbour difference τ of every mapped
    value and the normal's slopes (one number), or per name (``geometry_normal`` for the slopes; names not given
    are not smoothed)."""

    scales: Union[float, Mapping[str, float]]
    sweeps: int = 12
    rtol: float = 1e-4

    def __post_init__(self):
        items = self.scales.items() if isinstance(self.scales, Mapping) else [("--smooth", self.scales)]
        for name, tau in items:
            if name != "--smooth" and name not in PARAMETERS and name != NORMAL_MAP:
                raise ValueError(f"--smooth {name}: unknown parameter; see `openpbr-fit params`")
            if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
                raise ValueError(f"--smooth {name}={tau!r}: expected an expected neighbour difference > 0")

    def tau(self, partition: TexelPartition) -> np.ndarray:
        """τ per entry of p (P,) (inf: not smoothed)."""
        out: List[float] = []
        for n in partition.mapped + ((NORMAL_MAP,) if partition.normals else ()):
            c = 2 if n == NORMAL_MAP else PARAMETERS[n].channels
            tau = self.scales.get(n, math.inf) if isinstance(self.scales, Mapping) else self.scales
            out += [float(tau)] * c
        return np.asarray(out, dtype=float)

    def as_dict(self) -> Dict[str, object]:
        return {"scales": dict(self.scales) if isinstance(self.scales, Mapping) else float(self.scales),
                "sweeps": self.sweeps, "rtol": self.rtol}

    def run(self, solver: SpatialSolver, tiles: Tiles, p: np.ndarray, q: np.ndarray, sigma2: float) -> Smoothed:
        """The prior's minimum from the fit's (p, q), q held (see the module)."""
        texels = tiles.texels
        nb = neighbours(texels.index, texels.shape)
        deg = np.sum(nb >= 0, axis=1)
        w = texels.index % texels.shape[1]
        colour = (texels.index // texels.shape[1] + w) % 2
        coef = sigma2 / self.tau(tiles.partition) ** 2  # (σ/τ_j)², 0 where not smoothed
        x_of = jax.jit(jax.vmap(tiles.partition.texel_x))
        p = p.copy()
        data = solver.costs(tiles, p, q)
        history = [float(data.sum()) + _prior_cost(np.asarray(x_of(jnp.asarray(p))), nb, coef)]
        steps = 0
        for _ in range(self.sweeps):
            for c in (0, 1):
                rows = np.flatnonzero((colour == c) & (deg > 0))
                if not len(rows):
                    continue
                x = np.asarray(x_of(jnp.asarray(p)), dtype=float)
                total = np.where(nb[..., None] >= 0, x[np.maximum(nb, 0)], 0.0).sum(axis=1)
                mean = total / np.maximum(deg, 1)[:, None]
                weight = np.sqrt(deg[:, None] * coef[None, :])
                sub = tiles.with_prior(mean, weight).of(rows)
                p_r, _, _, more = solver.inner(sub, p[rows], q)
                p[rows] = p_r
                steps += more
            data = solver.costs(tiles, p, q)
            history.append(float(data.sum()) + _prior_cost(np.asarray(x_of(jnp.asarray(p))), nb, coef))
            if history[-2] - history[-1] <= self.rtol * history[-2]:
                break
        prior = history[-1] - float(data.sum())
        return Smoothed(p, data, prior, history, steps)


def _prior_cost(x: np.ndarray, nb: np.ndarray, coef: np.ndarray) -> float:
    """½ Σ_{t~s} Σ_j coef_j (x_tj - x_sj)² over each pair once (the down and right neighbours)."""
    total = 0.0
    for k in (1, 3):
        has = nb[:, k] >= 0
        d = x[has] - x[nb[has, k]]
        total += 0.5 * float(np.sum(d * d * coef[None, :]))
    return total
