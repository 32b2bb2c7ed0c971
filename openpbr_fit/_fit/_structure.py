"""What the fitter calls a structure: a base (dielectric or metal) and a set of layers, each switched on by one
parameter (its weight)."""

from __future__ import annotations

from typing import NamedTuple, Tuple

__all__ = ["LAYERS", "LAYER_WEIGHT", "BASES", "Key", "parse"]

BASES = ("dielectric", "metal")
LAYERS = ("coat", "fuzz", "thin_film", "emission", "anisotropic")
"""Optional layers the structure search may add to a base."""
LAYER_WEIGHT = {"coat": "coat_weight", "fuzz": "fuzz_weight", "thin_film": "thin_film_weight",
                "emission": "emission_luminance", "anisotropic": "specular_roughness_anisotropy"}
"""The parameter whose value 0 removes each layer."""


class Key(NamedTuple):
    """A structure: its base and its layers (sorted)."""

    base: str
    layers: Tuple[str, ...]

    @classmethod
    def of(cls, base: str, layers) -> "Key":
        return cls(base, tuple(sorted(layers)))

    @property
    def label(self) -> str:
        return "+".join((self.base,) + self.layers)

    def plus(self, layer: str) -> "Key":
        return Key.of(self.base, self.layers + (layer,))

    def without(self, layer: str) -> "Key":
        return Key(self.base, tuple(x for x in self.layers if x != layer))


def parse(text: str) -> Key:
    """A structure from ``"metal+coat"``-like text (a base, then ``+layer`` from :data:`LAYERS`)."""
    parts = str(text).split("+")
    base, layers = parts[0], parts[1:]
    if base not in BASES or any(layer not in LAYERS for layer in layers):
        raise ValueError(f"structure {text!r}: expected 'dielectric' or 'metal' followed by "
                         f"'+layer' from {', '.join(LAYERS)}")
    return Key.of(base, layers)
