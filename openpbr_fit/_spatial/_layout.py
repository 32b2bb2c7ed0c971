"""The samples of a capture grouped by texel: the arrays of the spatially varying problem.

A texel is a pixel of the capture's images (``texel = row * width + column``, the samples' ``pixel``).  Every
texel gets K slots, one per image of the capture; a slot whose sample is missing (dropped, masked, or a light
below the horizon in every slot) has weight 0.  So the problem's arrays have one shape, (T, K, ...), and the
solver's kernels map over the texel axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

from .._capture import Samples
from .._fit._problem import floors

__all__ = ["Texels", "texels_of"]


@dataclass(frozen=True)
class Texels:
    """The samples as texels: ``index`` (T,) flat texel indices into the ``shape`` (H, W) image; ``arrays``:
    ``wo`` (T, K, 3), ``wi`` and ``illuminance`` (T, K, L, 3), ``exposure`` (T, K), ``observed`` and
    ``weight`` (T, K, 3); ``present`` (T, K) whether a slot holds a sample; ``sample`` (T, K) its row in the
    samples (-1: none)."""

    index: np.ndarray
    shape: tuple
    arrays: Dict[str, np.ndarray]
    present: np.ndarray
    sample: np.ndarray

    @property
    def count(self) -> int:
        return len(self.index)

    @property
    def slots(self) -> int:
        return self.present.shape[1]

    def take(self, rows: np.ndarray) -> Dict[str, np.ndarray]:
        """The arrays of texels ``rows`` (positions in ``index``)."""
        return {k: a[rows] for k, a in self.arrays.items()}

    def subset(self, rows: np.ndarray) -> "Texels":
        """The texels ``rows`` alone."""
        return Texels(self.index[rows], self.shape, self.take(rows), self.present[rows], self.sample[rows])

    def with_arrays(self, **extra: np.ndarray) -> "Texels":
        """The texels with more per-texel arrays (each (T, ...)), carried into their problems by name."""
        return Texels(self.index, self.shape, {**self.arrays, **extra}, self.present, self.sample)

    def slots_only(self, keep: np.ndarray) -> "Texels":
        """The texels with the weight of every slot outside ``keep`` (K,) bool set to 0 (held out)."""
        arrays = dict(self.arrays)
        arrays["weight"] = self.arrays["weight"] * np.asarray(keep, dtype=float)[None, :, None]
        return Texels(self.index, self.shape, arrays, self.present & np.asarray(keep)[None, :], self.sample)


def texels_of(samples: Samples, weight_floor: float, floor: Optional[np.ndarray] = None,
              slots: Optional[int] = None) -> Texels:
    """The :class:`Texels` of a capture's samples, with the fit's relative-residual weights
    1 / (|observed| + weight_floor * the channel's mean + 1e-6) (the channel means over every sample; ``floor``
    (3,): that floor where the samples are a band of the capture's, :mod:`._bands`).  ``slots``: one per image of
    the capture, a sample's slot its image (default: one per image that has a sample)."""
    meta = samples.meta
    if meta.width <= 0 or meta.height <= 0:
        raise ValueError(f"{meta.path or 'the samples'}: maps need a capture's images (texels are its pixels); "
                         f"a {meta.source} has no image space")
    pixel = np.asarray(samples.pixel, dtype=np.int64)
    image = np.asarray(samples.image, dtype=np.int64)
    index, texel = np.unique(pixel, return_inverse=True)
    slot_of = np.unique(image, return_inverse=True)[1] if slots is None else image
    t = len(index)
    k = slots if slots is not None else (int(slot_of.max()) + 1 if len(slot_of) else 0)
    sample = np.full((t, k), -1, dtype=np.int64)
    sample[texel, slot_of] = np.arange(len(pixel))
    present = sample >= 0
    take = np.where(present, sample, 0)
    obs = np.asarray(samples.observed, dtype=float)
    weight = 1.0 / (np.abs(obs) + (floors(obs, weight_floor) if floor is None else np.asarray(floor)[None, :]))
    columns = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                   observed=obs, weight=weight)
    arrays = {}
    for name, column in columns.items():
        a = np.asarray(column, dtype=float)[take]
        if name == "weight":
            a = np.where(present[..., None], a, 0.0)
        arrays[name] = a
    return Texels(index, (meta.height, meta.width), arrays, present, sample)
