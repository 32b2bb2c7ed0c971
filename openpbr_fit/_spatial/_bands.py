"""The texels of a fit as bands of image rows, each read from the capture when a pass over the texels needs it.

A capture of 2048 x 2048 texels under 16 lights is about 9 GB of samples and 8 GB of texel arrays in float64:
more than a process should hold.  :class:`TexelBands` cuts this process's share of the image rows
(:func:`._distributed.row_share`) into bands whose samples and texel arrays fit the fit's memory budget
(:class:`MemoryBudget`).  Where every band's texel arrays fit together, they are read once and kept; otherwise
each pass over the texels (an inner solve, a sum of the normal equations) reads its bands again, one at a time,
and only the texels' unknowns and costs stay in memory.

The weights' floors (a share of each channel's mean over every sample) need every sample; the first pass over
the bands sums them (and their count) across the processes before any band's texels are built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from .._capture import (NO_LIGHT, NO_SIGNAL, CaptureError, _available_memory, capture_bytes, load_capture,
                        read_capture_description)
from ._distributed import LOCAL, Collective, row_share
from ._layout import Texels, texels_of

__all__ = ["TexelBands", "MemoryBudget", "parse_bytes"]

MIN_BYTES = 64 * 2 ** 20
UNITS = {"": 1, "b": 1, "k": 2 ** 10, "kb": 2 ** 10, "m": 2 ** 20, "mb": 2 ** 20, "g": 2 ** 30, "gb": 2 ** 30,
         "t": 2 ** 40, "tb": 2 ** 40}


def parse_bytes(text, what: str = "--memory-budget") -> int:
    """A size like ``4G``, ``512M``, ``1.5GB`` or a number of bytes."""
    s = str(text).strip().lower().replace("ib", "b")
    num = s.rstrip("kmgtb")
    unit = s[len(num):]
    try:
        value = float(num) * UNITS[unit]
    except (ValueError, KeyError):
        raise ValueError(f"{what}: {text!r} is not a size; expected a number of bytes with an optional unit "
                         "K, M, G or T (powers of 1024), e.g. 4G") from None
    if not np.isfinite(value):
        raise ValueError(f"{what}: {text!r} is not a finite size; expected e.g. 4G")
    if value < MIN_BYTES:
        raise ValueError(f"{what}: {text!r} is below 64 MiB; expected at least 64M")
    return int(value)


@dataclass(frozen=True)
class MemoryBudget:
    """How a fit's memory is spent (bytes; the default: half the memory available when the fit starts)."""

    total: Optional[int] = None
    kept: float = 0.5
    """The share of the budget that the kept bands' texel arrays may take (the rest: one band being read, a
    tile's work on the device, the texels' unknowns and the outputs)."""
    reading: float = 0.15
    """The share that one band's reading (its samples and their texel arrays) may take."""
    device: float = 0.1
    """The share that one tile's work on the device may take (:meth:`tile`)."""
    band_rows: Optional[int] = None
    """Rows per band, where given (otherwise from the budget)."""
    keep: Optional[bool] = None
    """Whether every band is kept, where given (otherwise from the budget)."""

    def __post_init__(self):
        if self.total is not None and not (np.isfinite(self.total) and self.total >= MIN_BYTES):
            raise ValueError(f"memory budget: {self.total!r} bytes; expected at least {MIN_BYTES} (64 MiB)")
        for name in ("kept", "reading", "device"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"memory budget: {name} {v!r}; expected a share in (0, 1]")
        if self.band_rows is not None and int(self.band_rows) < 1:
            raise ValueError(f"memory budget: band_rows {self.band_rows!r}; expected at least 1")

    def bytes(self) -> int:
        if self.total is not None:
            return int(self.total)
        have = _available_memory()
        return int(0.5 * have) if have else 4 * 2 ** 30

    def plan(self, rows: int, width: int, slots: int, lights: int, read_bytes_per_row: float) -> Tuple[int, bool]:
        """(rows per band, whether every band is kept) for a share of ``rows`` image rows of ``width`` texels."""
        budget = self.bytes()
        kept_per_row = width * texel_bytes(slots, lights)
        # (kept: the first pass holds every band's samples until its texels are built, so both count)
        keep = rows * (kept_per_row + read_bytes_per_row) <= self.kept * budget if self.keep is None else self.keep
        per_row = read_bytes_per_row + kept_per_row
        band = int(self.reading * budget // max(per_row, 1)) if self.band_rows is None else self.band_rows
        return max(1, min(rows, band)), keep

    def tile(self, slots: int, lights: int, unknowns: int, wanted: int) -> int:
        """The texels per tile (at most ``wanted``) whose work on the device takes at most ``device`` of the
        budget (:data:`TILE_BYTES` per texel, slot, light and unknown)."""
        per_texel = TILE_BYTES * slots * max(lights, 1) * (unknowns + 1)
        return int(max(16, min(wanted, self.device * self.bytes() // per_texel)))


TILE_BYTES = 160
"""A tile's device memory per texel, per slot, light and unknown (plus one), in bytes: XLA's memory analysis of the
texel steps and the bordered terms (arguments and temporaries; ``experiments/tile_memory.py``) gave 112-134 B for
tiles of 128 and 512 texels of 16 slots and one light, with 7 and 9 unknowns; the rest is headroom."""


def _check_whole(desc, collective: Collective, count: float, lit: np.ndarray, signal: np.ndarray, mine: bool,
                 share: Tuple[int, int]) -> None:
    """The whole capture's checks, over every band and process (a band alone may be masked or dark): a usable
    pixel, a light that reaches one, a positive value where it does, a pixel in every process's share; a warning
    for each image that no light reaches."""
    import warnings

    from .._capture import CaptureWarning

    if count == 0:
        raise CaptureError(desc.json_path, "geometry", "no usable pixel in any image (the camera's rays miss the "
                           "sample, or the mask or non-finite values drop every pixel); expected the sample in view")
    if not lit.any():
        raise CaptureError(desc.json_path, "images", NO_LIGHT)
    if not signal.any():
        raise CaptureError(desc.json_path, "images", NO_SIGNAL)
    if not collective.all(mine):
        raise CaptureError(desc.json_path, "images", f"a process's share of the rows has no usable pixel (this "
                           f"process's: rows {share[0]}..{share[1]}); expected fewer processes, or the sample in "
                           "view in every share")
    for k in np.flatnonzero(lit == 0):
        if desc.images[k].lights:
            warnings.warn(f"{desc.json_path}: images[{k}]: no light of this image reaches a used pixel (all below "
                          "the horizon or zero); light directions point from the surface towards the light",
                          CaptureWarning, stacklevel=3)


def texel_bytes(slots: int, lights: int) -> int:
    """The bytes of one texel's arrays (:class:`._layout.Texels`, float64) and the fit's per-texel state (its
    unknowns, starts, costs and the tests' statistics: about 160 float64)."""
    return 8 * slots * (3 + 3 * lights + 3 * lights + 1 + 3 + 3) + 9 * slots + 8 * 160


class TexelBands:
    """This process's texels, in bands of consecutive texels (in the order of the capture's pixels), each
    loaded by ``loader(i)`` (kept after its first load where ``keep``)."""

    def __init__(self, index: np.ndarray, shape: tuple, slots: int, bounds: Sequence[Tuple[int, int]],
                 loader: Callable[[int], Texels], keep: bool, residuals: int,
                 collective: Collective = LOCAL, folder: Optional[str] = None, lights: int = 1):
        self.index, self.shape, self.slots, self.lights = np.asarray(index), tuple(shape), int(slots), int(lights)
        self.bounds = [tuple(b) for b in bounds]
        self._loader, self.keep, self._kept = loader, keep, {}
        self.residuals = int(residuals)
        """The residuals (weighted channels of present samples) of this process's texels."""
        self.collective, self.folder = collective, folder
        self._total: Optional[int] = None

    @classmethod
    def of(cls, texels: Texels) -> "TexelBands":
        """Texels already in memory, as one band."""
        m = int(np.sum(texels.arrays["weight"] > 0))
        bands = cls(texels.index, texels.shape, texels.slots, [(0, texels.count)], lambda i: texels, True, m,
                    lights=texels.arrays["wi"].shape[2])
        bands._kept[0] = texels
        return bands

    @classmethod
    def of_capture(cls, folder, weight_floor: float, budget: MemoryBudget = MemoryBudget(),
                   collective: Collective = LOCAL, log: Callable[[str], None] = lambda line: None) -> "TexelBands":
        """This process's share of a capture folder's rows (see the module)."""
        desc = read_capture_description(folder)
        w, h = desc.camera.width, desc.camera.height
        y0, y1 = row_share(h, collective)
        slots = len(desc.images)
        lights = max([1] + [len(e.lights) for e in desc.images])
        read_per_row = capture_bytes(desc, rows=(0, 1)) if h else 0
        band, keep = budget.plan(y1 - y0, w, slots, lights, read_per_row)
        edges = list(range(y0, y1, band)) + [y1]
        rows = [(a, b) for a, b in zip(edges[:-1], edges[1:])]
        index, used, sums, count, kept = [], [], np.zeros(3), 0, {}
        lit, signal = np.zeros(slots), np.zeros(slots)  # (per image: samples a light reaches, and bright ones)
        for r in rows:  # (the first pass: the texels, and the sums of the weights' floors)
            s = load_capture(folder, rows=r)
            if not len(s.pixel):
                continue  # (a band with no usable pixel: masked, or off the sample)
            obs = np.asarray(s.observed, dtype=float)
            sums, count = sums + np.abs(obs).sum(axis=0), count + len(obs)
            reached = np.any(np.asarray(s.illuminance) > 0, axis=(1, 2))
            image = np.asarray(s.image, dtype=np.int64)
            lit += np.bincount(image[reached], minlength=slots)
            signal += np.bincount(image[reached & np.any(obs > 0, axis=1)], minlength=slots)
            index.append(np.unique(np.asarray(s.pixel, dtype=np.int64)))
            used.append(r)
            if keep:
                kept[len(used) - 1] = s
        _check_whole(desc, collective, collective.total(count), collective.sum(lit), collective.sum(signal),
                     len(index) > 0, (y0, y1))
        residuals = 3 * count  # (every present sample's three channels have a positive weight)
        sums, count = collective.sum(sums), int(collective.total(count))
        rows = used
        floor = weight_floor * sums / count + 1e-6
        sizes = np.cumsum([0] + [len(x) for x in index])
        bounds = [(int(a), int(b)) for a, b in zip(sizes[:-1], sizes[1:])]

        def loader(i: int) -> Texels:
            samples = kept.pop(i) if i in kept else load_capture(folder, rows=rows[i])
            return texels_of(samples, weight_floor, floor=floor, slots=slots)

        log(f"texels: rows {y0}..{y1} of {h} in {len(rows)} bands of {band} rows"
            f" ({'kept' if keep else 'read again on every pass'})")
        return cls(np.concatenate(index), (h, w), slots, bounds, loader, keep, residuals, collective,
                   str(desc.folder), lights)

    def __len__(self) -> int:
        return len(self.bounds)

    @property
    def count(self) -> int:
        return len(self.index)

    def rows(self, i: int) -> slice:
        return slice(*self.bounds[i])

    def texels(self, i: int) -> Texels:
        """Band ``i``'s texels (read now unless kept)."""
        if i in self._kept:
            return self._kept[i]
        t = self._loader(i)
        if len(t.index) != self.bounds[i][1] - self.bounds[i][0]:
            raise RuntimeError(f"band {i} of {self.folder}: {len(t.index)} texels read where the first pass found "
                               f"{self.bounds[i][1] - self.bounds[i][0]} (the capture changed during the fit)")
        if self.keep:
            self._kept[i] = t
        return t

    def take(self, positions: np.ndarray) -> Texels:
        """The texels at ``positions`` (sorted, in this process's order) as one :class:`Texels`."""
        parts = []
        for i, (a, b) in enumerate(self.bounds):
            sel = positions[(positions >= a) & (positions < b)] - a
            if len(sel):
                parts.append(self.texels(i).subset(sel))
        if not parts:  # (none here: an empty band of the arrays' shapes)
            return self.texels(0).subset(np.zeros(0, dtype=np.int64))
        return concatenate(parts, self.shape)

    def gathered(self, positions: np.ndarray) -> Texels:
        """The texels at global ``positions`` (sorted; over every process's texels in process order), gathered
        into every process."""
        c = self.collective
        offset = int(np.sum(c.gather(np.asarray([self.count]))[:c.index]))
        mine = positions[(positions >= offset) & (positions < offset + self.count)] - offset
        local = self.take(mine)
        if c.count == 1:
            return local
        arrays = {k: c.gather(v) for k, v in local.arrays.items()}
        present = c.gather(local.present)
        return Texels(c.gather(local.index), self.shape, arrays, present, np.full(present.shape, -1, np.int64))

    def total_count(self) -> int:
        """The texels of every process (summed once, in every process alike)."""
        if self._total is None:
            self._total = int(self.collective.total(self.count))
        return self._total


def concatenate(parts: List[Texels], shape: tuple) -> Texels:
    if len(parts) == 1:
        return parts[0]
    arrays = {k: np.concatenate([p.arrays[k] for p in parts]) for k in parts[0].arrays}
    return Texels(np.concatenate([p.index for p in parts]), shape, arrays,
                  np.concatenate([p.present for p in parts]), np.concatenate([p.sample for p in parts]))
