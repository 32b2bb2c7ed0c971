"""Is a residual noise?  The statistics that end the search, order its rounds, and warn of a misfit.

A layer changes the prediction smoothly across the pixels of a smooth surface, so whatever it could still fit
is correlated between neighbouring pixels; measurement noise is not.  If the residual r = n + s is noise n plus
a smooth misfit s, its neighbour correlation is about var(s) / var(r): the largest share of the cost that any
layer could remove.  The noise test (:attr:`Whiteness.white`) asks that this share be shown below
``NoiseConfig.correlation`` -- the least gain for which a layer is kept -- by ``z`` standard errors over at
least ``min_pairs`` neighbour pairs, and that the largest residuals not be isolated (their squares at most
``isolation`` times their neighbours'), so that a misfit confined to single pixels (a highlight narrower than a
pixel) does not pass as noise.  Gaussian noise gives an isolation of 4-7, noise whose level varies across the
image less (2.2 on a noisy copper capture), and 20 spikes of 100 times the noise among 7000 samples 60-80.  On 1 %
noise the right structure's residual measured |z| < 2.5 over every sample, and every structure without a layer
the data need z > 50.  Noise-free, even the right structure's float32 residual is correlated, and the floor
decides there.  Data without images (MERL, tables) have no neighbours: the test does not apply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from ._config import NoiseConfig, SearchConfig
from ._structure import LAYERS

__all__ = ["MISFIT", "Whiteness", "neighbour_pairs", "direction_pairs", "joined_pairs", "search_subset", "whiteness", "rounding", "chroma",
           "grazing_excess", "layer_order", "misfit_warning"]

MISFIT = "the fit leaves a misfit that is not noise"
"""How the warning of :func:`misfit_warning` begins (what scripts look for in ``fit.warnings``)."""


def neighbour_pairs(samples, sel: np.ndarray) -> Optional[np.ndarray]:
    """(k, 2) positions in ``sel`` of pairs of neighbouring samples: for a capture's images, horizontally or
    vertically adjacent pixels of one image; for samples without images (tables, MERL), each sample and its
    nearest neighbour in direction space (:func:`direction_pairs`).  None where there are too few samples."""
    width, height = samples.meta.width, samples.meta.height
    if samples.meta.source != "capture" or width <= 0 or height <= 0:
        return direction_pairs(np.asarray(samples.wo, np.float64)[sel], np.asarray(samples.wi, np.float64)[sel, 0])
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


def direction_pairs(wo: np.ndarray, wi: np.ndarray) -> Optional[np.ndarray]:
    """(k, 2) pairs of each sample and its two nearest neighbours among the others, by the distance between their
    (wo, wi) direction pairs (6-D; each pair once; two, as a pixel has two neighbours to its right and below).  A BRDF's misfit changes smoothly with the directions, so
    it correlates between such neighbours as it does between neighbouring pixels; noise does not.  None for
    fewer than 3 samples."""
    from scipy.spatial import cKDTree  # (scipy comes with jax)

    n = len(wo)
    if n < 3:
        return None
    points = np.concatenate([wo, wi], axis=1)
    _, idx = cKDTree(points).query(points, k=3)
    pairs = np.sort(np.stack([np.repeat(np.arange(n), 2), idx[:, 1:].ravel()], axis=1), axis=1)
    return np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)


def search_subset(n: int, pairs: Optional[np.ndarray], cfg: SearchConfig = SearchConfig()) -> np.ndarray:
    """The search's fixed subset of ``cfg.samples`` of ``n`` samples (sorted indices): drawn at random; where
    that holds fewer than ``cfg.pairs`` neighbour pairs (of ``pairs``, :func:`neighbour_pairs` over all
    samples) -- a capture much larger than the subset -- that many random pairs are drawn first and the rest
    at random."""
    rng = np.random.default_rng(0)
    subset = np.sort(rng.choice(n, cfg.samples, replace=False))
    if pairs is None or len(pairs) < cfg.pairs:
        return subset
    inside = np.zeros(n, bool)
    inside[subset] = True
    if np.count_nonzero(inside[pairs[:, 0]] & inside[pairs[:, 1]]) >= cfg.pairs:
        return subset
    chosen = np.unique(pairs[rng.choice(len(pairs), cfg.pairs, replace=False)].ravel())
    rest = np.setdiff1d(np.arange(n), chosen)
    return np.sort(np.concatenate([chosen, rng.choice(rest, cfg.samples - len(chosen), replace=False)]))


@dataclass(frozen=True)
class Whiteness:
    """How much a residual looks like noise: ``correlation`` between the residuals of neighbouring pixels
    (per channel, pooled; 0 for white noise, near 1 for a smooth misfit), its standard ``error``,
    ``isolation`` (the largest 1 % of the squared residuals over their neighbours', summed;
    about 5 for noise, large for a misfit in single pixels) and the number of neighbour ``pairs``; ``noise``:
    the thresholds its verdicts use."""

    correlation: float
    error: float
    isolation: float
    pairs: int
    noise: NoiseConfig = field(default=NoiseConfig(), repr=False, compare=False)

    @property
    def z(self) -> float:
        """The correlation over its standard error."""
        return self.correlation / self.error if self.error > 0 else (math.inf if self.correlation > 0 else 0.0)

    @property
    def white(self) -> bool:
        """The search's noise test (see the module): the correlation is shown to be below the threshold (at
        ``z`` standard errors), and the largest residuals are not isolated."""
        c = self.noise
        return (self.pairs >= c.min_pairs and self.correlation + c.z * self.error <= c.correlation
                and self.isolation <= c.isolation)

    @property
    def plausible(self) -> bool:
        """Not contradicted: the correlation is not shown to be above the threshold (the subset's screen before
        the test over more samples)."""
        c = self.noise
        return self.correlation - c.z * self.error <= c.correlation and self.isolation <= c.isolation

    def as_dict(self) -> Dict[str, Any]:
        return {"neighbour_correlation": round(self.correlation, 4), "error": round(self.error, 5),
                "isolation": round(self.isolation, 2), "pairs": self.pairs}


def whiteness(residual, pairs: Optional[np.ndarray], noise: NoiseConfig = NoiseConfig()) -> Optional[Whiteness]:
    """:class:`Whiteness` of residuals (n, channels) at neighbour ``pairs`` of :func:`neighbour_pairs`; None
    without pairs, or for a residual that is 0 or not finite.

    The correlation is rho = sum r_i r_j / sum (r_i^2 + r_j^2)/2 over pairs and channels (the lag-one
    autocorrelation that the Durbin-Watson statistic, d ~ 2(1 - rho), measures along a series); its standard
    error is the delta method's for a ratio of sums, from the spread of r_i r_j - rho (r_i^2 + r_j^2)/2, so that
    noise whose level varies between pixels is judged by its own spread."""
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
    return Whiteness(rho, se, isolation, int(len(pairs)), noise)


def rounding(residual: np.ndarray, bound: np.ndarray) -> Tuple[float, float]:
    """(share of the residuals within their rounding bound, share of the squares beyond it)."""
    r = np.abs(np.asarray(residual, dtype=float))
    total = float(np.sum(r * r))
    beyond = float(np.sum(np.maximum(r - bound, 0.0) ** 2))
    return float(np.mean(r <= bound)), (beyond / total if total > 0 else 0.0)


def chroma(residual, pairs: Optional[np.ndarray]) -> Optional[float]:
    """The chromatic share of residuals (n, 3): sum c_i.c_j / sum r_i.r_j over neighbour ``pairs`` (c = r minus
    its mean over the channels), so that noise, uncorrelated between neighbours, drops out of both sums
    and the share is that of the smooth misfit; without pairs (data without images) sum |c|^2 / sum |r|^2.  None
    when the residual has no smooth part (or is not finite).

    A film's interference shifts the hue of the specular reflection with angle, which no base can follow, while
    a coat or fuzz mostly adds or removes light of one colour (``experiments/layer_order.py``: 0.57-0.89 under a
    thin film, 0.00-0.25 under a coat or fuzz)."""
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


def grazing_excess(residual, wo, cfg: SearchConfig = SearchConfig()) -> Optional[float]:
    """How much brighter the data are than a candidate at grazing views: the mean of -r over the samples with
    cos theta_o < ``cfg.grazing_view_cos`` (residuals r (n, 3) = (predicted - observed) x the fit's weights, which
    make them relative), or None without such samples.  Noise averages out of the mean.  The fuzz lobe
    brightens the surface towards grazing views, which a base fitted without it leaves too dark there."""
    r = np.asarray(residual, dtype=float)
    cos_o = np.asarray(wo, dtype=float).reshape(-1, 3)[:, 2]
    if r.ndim != 2 or r.shape != (cos_o.shape[0], 3) or not np.all(np.isfinite(r)):
        return None
    grazing = cos_o < cfg.grazing_view_cos
    if not np.any(grazing):
        return None
    return float(-np.mean(r[grazing]))


def layer_order(parent_chroma: Optional[float], layers: Sequence[str] = LAYERS,
                parent_grazing: Optional[float] = None, cfg: SearchConfig = SearchConfig()) -> Tuple[str, ...]:
    """The order in which a layer round queues ``layers`` on a parent: the thin film first on a chromatic residual
    (``cfg.film_first_chroma``), the fuzz before the coat on one too dark at grazing views
    (``cfg.fuzz_first_excess``), else as given.  With 2 cores a round runs two candidates at a time, and the
    first one that reaches the floor or the noise ends the ones queued after it, so the one queued first decides
    how long the round takes; the order changes which candidate is chosen only where two reach the floor or
    the noise in one round."""
    order = list(layers)
    if (parent_grazing is not None and parent_grazing > cfg.fuzz_first_excess and "fuzz" in order
            and "coat" in order):
        order.remove("fuzz")
        order.insert(order.index("coat"), "fuzz")
    if parent_chroma is not None and parent_chroma > cfg.film_first_chroma and "thin_film" in order:
        order.remove("thin_film")
        order.insert(0, "thin_film")
    return tuple(order)


def misfit_warning(residual: np.ndarray, observed: np.ndarray, white: Optional[Whiteness], relative_rmse: float,
                   within_rounding: Optional[float], floor: float, significance: float,
                   noise: NoiseConfig = NoiseConfig(), images: bool = True) -> Optional[str]:
    """The warning for a final residual shown not to be noise, or None.

    Shown: above the significance floor, not reproducing an integer image to within its rounding
    (``noise.rounding_share``), and contradicting the noise test (:attr:`Whiteness.plausible` false: neighbours
    correlated beyond the threshold by ``z`` standard errors, or the largest residuals isolated).  ``images``:
    the neighbours are pixels of a capture's images, else samples nearest in direction space (tables, MERL).
    Where most of the squared residual, and at least twice their share
    of the values, lies in the values below the weights' floor (``floor`` times their channel's mean), the
    warning says so: there a small absolute difference weighs as much as a highlight's relative one."""
    if white is None or white.pairs < noise.min_pairs or white.plausible:
        return None
    if not relative_rmse > significance or (within_rounding is not None and within_rounding >= noise.rounding_share):
        return None
    near, data = ("pixels", "images") if images else ("directions", "measured values")
    how = (f"its largest residuals are at isolated {near}" if white.isolation > noise.isolation else
           f"the residuals of neighbouring {near} correlate {white.correlation:.3f} ± {white.error:.3f}, "
           "noise gives about 0")
    cause = ("another renderer's approximations, or an error in the capture's lights, geometry or colour space"
             if images else "or an error in the measurement's directions or calibration")
    text = (f"{MISFIT} (relative RMSE {relative_rmse:.3g}; {how}): these "
            f"parameters do not reproduce the {data} to within their noise (an effect outside the fitted "
            f"structure or outside OpenPBR, {cause}), and the standard errors, which treat the residual as noise, "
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


def joined_pairs(pairs: Optional[np.ndarray], more: Optional[np.ndarray], offset: int) -> Optional[np.ndarray]:
    """Two sets of neighbour pairs over concatenated samples (the second's indices shifted by ``offset``)."""
    if more is None or len(more) == 0:
        return pairs
    return more + offset if pairs is None else np.concatenate([pairs, more + offset])


MAPS_HINT = "the residual has the same pattern under every light"
"""The start of the warning that a capture's misfit looks spatial (:func:`maps_hint`)."""


def maps_hint(samples, residual: np.ndarray, noise: NoiseConfig = NoiseConfig()) -> Optional[str]:
    """A warning that a capture's residual is a per-pixel pattern, the same under every light (a texture the
    homogeneous material cannot hold), suggesting ``--maps``; or None.

    The share of the squared residual in the pixels' mean residuals (over their images) is about 1/K for noise
    over K images per pixel; the hint is given where it exceeds both ``noise.maps_share`` and three times that."""
    if samples.meta.source != "capture":
        return None
    pixel = np.asarray(samples.pixel)
    r = np.asarray(residual, dtype=float).reshape(len(pixel), -1)
    total = float(np.sum(r * r))
    if total <= 0 or len(pixel) == 0:
        return None
    index, inverse, counts = np.unique(pixel, return_inverse=True, return_counts=True)
    if np.median(counts) < 4:
        return None
    sums = np.zeros((len(index), r.shape[1]))
    np.add.at(sums, inverse, r)
    share = float(np.sum(sums * sums / counts[:, None]) / total)
    chance = float(np.mean(1.0 / counts))
    if share < max(noise.maps_share, 3.0 * chance):
        return None
    return (f"{MAPS_HINT}: {100 * share:.0f} % of the squared residual is each pixel's own offset, the same in "
            f"all its images (noise would put about {100 * chance:.0f} % there); the sample's material varies over "
            "its surface: fit texture maps with --maps OUTDIR (openpbr_fit.fit_maps)")
