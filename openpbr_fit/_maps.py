"""Spatially varying materials: shared values and per-texel maps (:class:`MaterialMaps`).

The texels are the pixels of a capture's images (image space: row 0 is the top row, ``texel = row * width +
column``).  For a plane seen by an orthographic camera looking down its normal this is the plane's texture
space.  A parameter is either *shared* (one value, in :attr:`MaterialMaps.material`) or a *map* (a value per
texel, in :attr:`MaterialMaps.maps`); the shading normal is the map ``geometry_normal``: unit vectors in the
tangent frame of the capture's geometry (x: its tangent, y: its bitangent = normal x tangent, z: its normal).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from ._material import Material
from ._parameters import PARAMETERS

__all__ = ["MaterialMaps", "NORMAL_MAP"]

NORMAL_MAP = "geometry_normal"
"""The map of the shading normal (tangent space, unit vectors (H, W, 3))."""


class MaterialMaps:
    """A spatially varying OpenPBR material.

    * ``material``: every parameter's value (a :class:`~openpbr_fit.Material`); a mapped parameter holds its
      map's mean over the covered texels there (what a renderer without the maps would use).
    * ``maps``: parameter name -> (H, W) for a float, (H, W, 3) for a colour, and :data:`NORMAL_MAP` -> (H, W, 3)
      unit tangent-space normals; every map has the same H x W.
    * ``coverage``: (H, W) bool, the texels the data determined (None: all of them); the others hold values
      filled in by the fit's stated rule.
    * ``std_errors``: parameter name -> a map of the standard error of each texel's value (same shapes).
    * ``fit``: the fit's diagnostics (as :attr:`Material.fit`).
    """

    def __init__(self, material: Material, maps: Mapping[str, Any], *, coverage: Optional[np.ndarray] = None,
                 std_errors: Optional[Mapping[str, Any]] = None, fit: Optional[dict] = None):
        if not isinstance(material, Material):
            material = Material(material)
        self.material = material
        self.maps: Dict[str, np.ndarray] = {}
        shape: Optional[Tuple[int, int]] = None
        for name, value in maps.items():
            a = np.asarray(value, dtype=float)
            if name != NORMAL_MAP and (name not in PARAMETERS or not PARAMETERS[name].is_numeric):
                raise ValueError(f"map {name!r}: not a float or color3 OpenPBR parameter (nor {NORMAL_MAP})")
            channels = 3 if name == NORMAL_MAP else PARAMETERS[name].channels
            if a.ndim != (2 if channels == 1 else 3) or (channels == 3 and a.shape[-1] != 3):
                raise ValueError(f"map {name!r}: shape {a.shape}, expected (H, W)" + (", 3)" if channels == 3 else ")"))
            if shape is not None and a.shape[:2] != shape:
                raise ValueError(f"map {name!r}: {a.shape[:2]} texels, the other maps {shape}")
            shape = a.shape[:2]
            self.maps[name] = a
        if shape is None:
            raise ValueError("a MaterialMaps needs at least one map (else it is a Material)")
        self.shape: Tuple[int, int] = shape
        self.coverage = None if coverage is None else np.asarray(coverage, dtype=bool)
        if self.coverage is not None and self.coverage.shape != shape:
            raise ValueError(f"coverage map: shape {self.coverage.shape}, the maps {shape}")
        self.std_errors = {k: np.asarray(v, dtype=float) for k, v in (std_errors or {}).items()}
        self.fit = fit

    @property
    def name(self) -> str:
        return self.material.name

    @property
    def mapped(self) -> Tuple[str, ...]:
        """The mapped material parameters, in table order (the normal map is not one of them)."""
        return tuple(n for n in PARAMETERS if n in self.maps and n != NORMAL_MAP)

    @property
    def has_normals(self) -> bool:
        return NORMAL_MAP in self.maps

    def texel_values(self, texels: np.ndarray) -> Tuple[Dict[str, np.ndarray], Optional[np.ndarray]]:
        """The mapped parameters' values at flat texel indices ``texels`` (T,) (``row * width + column``):
        {name: (T,) or (T, 3)}, and the texels' unit shading normals (T, 3) (None without a normal map)."""
        idx = np.asarray(texels, dtype=np.int64)
        h, w = self.shape
        if idx.size and (idx.min() < 0 or idx.max() >= h * w):
            raise ValueError(f"texel index outside the maps' {h} x {w} texels")
        values = {n: self.maps[n].reshape(h * w, -1)[idx].reshape((-1,) + self.maps[n].shape[2:])
                  for n in self.mapped}
        normals = self.maps[NORMAL_MAP].reshape(h * w, 3)[idx] if self.has_normals else None
        return values, normals

    def __repr__(self) -> str:
        maps = ", ".join(self.maps)
        return f"MaterialMaps({self.name!r}, {self.shape[0]}x{self.shape[1]} texels, maps: {maps})"
