"""Colour-space names and conversion to ACEScg (lin_ap1), the space the project works in.

Names follow OpenColorIO / MaterialX.  Matrices come from colour-science (its sRGB / Rec.709 and
ACEScg colourspace definitions) with the Bradford chromatic adaptation between their white points,
as in the OpenColorIO ACES configs and MaterialX's ``lin_rec709`` -> ``acescg`` transform.

The matrix is computed by colour-science once and kept as data (``data/colour_matrices.json``): importing
colour-science takes about 0.9 s here (its package imports its plotting module, and with it matplotlib),
which every sRGB or Rec.709 capture paid in each process.  ``python -m openpbr_fit._colour`` computes it
again and rewrites the file; the tests compare the stored matrix with colour-science's.
"""

from __future__ import annotations

import json
import warnings
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

MATRICES_FILE = Path(__file__).parent / "data" / "colour_matrices.json"

COLOR_SPACES: Mapping[str, str] = MappingProxyType({
    "lin_ap1": "lin_ap1",
    "acescg": "lin_ap1",
    "ACEScg": "lin_ap1",
    "lin_rec709": "lin_rec709",
    "srgb_texture": "srgb_texture",
})
"""Accepted names -> canonical name."""

ACESCG_NAMES = tuple(k for k, v in COLOR_SPACES.items() if v == "lin_ap1")
LINEAR_NAMES = ACESCG_NAMES + ("lin_rec709",)


def _colour():
    """colour-science, imported quietly (it warns about optional plotting packages)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def canonical(name: Any) -> str:
    """``lin_ap1``, ``lin_rec709`` or ``srgb_texture``; ValueError for a name it does not know."""
    if not isinstance(name, str) or name not in COLOR_SPACES:
        raise ValueError(f"unknown colour space {name!r}; allowed: {', '.join(COLOR_SPACES)}")
    return COLOR_SPACES[name]


def compute_rec709_to_acescg() -> np.ndarray:
    """Linear Rec.709 / sRGB -> ACEScg, computed by colour-science (Bradford adaptation D65 -> ACES white)."""
    colour = _colour()
    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["sRGB"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    return np.asarray(m, dtype=np.float64)


@lru_cache(maxsize=None)
def matrix_to_acescg(name: str) -> np.ndarray:
    """3x3 matrix M with rgb_acescg = M @ rgb_linear; ``srgb_texture`` means its linear (decoded) values."""
    if canonical(name) == "lin_ap1":
        return np.eye(3)
    m = np.asarray(json.loads(MATRICES_FILE.read_text())["rec709_to_acescg"], dtype=np.float64)
    m.setflags(write=False)
    return m


def write_matrices(path: Path = MATRICES_FILE) -> Path:
    """Compute the stored matrices with colour-science and write them (atomically) to ``path``."""
    from ._outputs import write_text

    data = {"format": 1, "source": f"colour-science {_colour().__version__}: matrix_RGB_to_RGB(sRGB, ACEScg, "
                                   "chromatic_adaptation_transform='Bradford')",
            "rec709_to_acescg": compute_rec709_to_acescg().tolist()}
    write_text(path, json.dumps(data, indent=1) + "\n", overwrite=True)
    return path


def srgb_decode(v) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding (encoded -> linear), odd-extended to negative values."""
    v = np.asarray(v, dtype=np.float64)
    a = np.abs(v)
    lin = np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
    return np.sign(v) * lin


def srgb_encode(x) -> np.ndarray:
    """The inverse of :func:`srgb_decode` for x >= 0 (values below 0 are clipped)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


if __name__ == "__main__":  # python -m openpbr_fit._colour: recompute data/colour_matrices.json
    print(write_matrices())
