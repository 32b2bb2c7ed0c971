"""The measurement model per texel: a material whose parameters vary over the surface, and a shading normal.

A spatially varying material gives every texel its own values of some parameters (the *mapped* ones) and a
*shading normal* in the tangent frame of the capture's geometry (``(0, 0, 1)``: the geometric normal).  The
BSDF is evaluated in the shading frame: directions given in the geometry's local frame (``n = +z``, tangent
``+x``) are re-expressed in the frame of the shading normal, whose tangent is the geometry's tangent made
perpendicular to it (Gram-Schmidt), as a renderer's normal map does (MaterialX ``normalmap``).  The geometric
horizon still decides which lights reach a texel (the samples' illuminance is 0 below it); the shading
normal's cosine is the BSDF's own ``|cos theta_i|``.

Normals are parameterised by their slopes: ``n = normalize(a, b, 1)``, two unconstrained numbers per texel that
cover the open upper hemisphere without a singularity (:func:`normal_from_slopes`, :func:`slopes_from_normal`).
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp

from ._bsdf import Structure
from ._model import predict

__all__ = ["normal_from_slopes", "slopes_from_normal", "shading_directions", "texel_prediction", "MAX_SLOPE"]

MAX_SLOPE = 20.0
"""Slopes are kept within this (a normal at most ~87 degrees from the geometric one)."""


def normal_from_slopes(slopes):
    """The unit normal normalize(a, b, 1) of slopes (..., 2)."""
    a, b = slopes[..., 0], slopes[..., 1]
    inv = jax.lax.rsqrt(1.0 + a * a + b * b)
    return jnp.stack([a * inv, b * inv, inv], axis=-1)


def slopes_from_normal(n, floor: float = 1.0 / MAX_SLOPE):
    """The slopes (..., 2) of unit normals (..., 3) in the upper hemisphere (z is floored at ``floor``)."""
    z = jnp.maximum(n[..., 2], floor)
    return jnp.stack([n[..., 0] / z, n[..., 1] / z], axis=-1)


def shading_directions(normal, w):
    """Directions ``w`` (..., 3) of the geometry's local frame in the frame of the unit shading ``normal``
    (3,) of that frame: (w.t, w.b, w.n) with t = the tangent +x made perpendicular to n and b = n x t.  For
    ``normal = (0, 0, 1)`` this is the identity."""
    nx, ny, nz = normal[0], normal[1], normal[2]
    # t = normalize(x - nx n): |x - nx n|^2 = 1 - nx^2 = ny^2 + nz^2 > 0 for a normal in the upper hemisphere
    inv = jax.lax.rsqrt(jnp.maximum(ny * ny + nz * nz, 1e-12))
    t = jnp.stack([1.0 - nx * nx, -nx * ny, -nx * nz]) * inv
    b = jnp.stack([ny * t[2] - nz * t[1], nz * t[0] - nx * t[2], nx * t[1] - ny * t[0]])
    return jnp.stack([w @ t, w @ b, w @ normal], axis=-1)


class _Texel:
    """One texel's samples as the measurement model reads them."""

    def __init__(self, wo, wi, illuminance, exposure):
        self.wo, self.wi, self.illuminance, self.exposure = wo, wi, illuminance, exposure


def texel_prediction(values: Mapping[str, Any], structure: Structure, wo, wi, illuminance, exposure,
                     normal: Optional[Any] = None):
    """The model's values (K, 3) of one texel's K samples (``wo`` (K, 3), ``wi``/``illuminance`` (K, L, 3),
    ``exposure`` (K,), in the geometry's local frame) for the material ``values`` (one texel's) with the unit
    shading ``normal`` (3,) (None: the geometric normal).  Map it over texels with ``jax.vmap``."""
    if normal is not None:
        wo = shading_directions(normal, wo)
        wi = shading_directions(normal, wi)
    return predict(_Texel(wo, wi, illuminance, exposure), values, structure)


def texels_prediction(values: Mapping[str, Any], mapped: Sequence[str], structure: Structure, wo, wi,
                      illuminance, exposure, normals=None):
    """:func:`texel_prediction` of T texels at once (every array with a leading T axis; the ``mapped`` entries
    of ``values`` too, the others shared), (T, K, 3)."""
    shared = {k: v for k, v in values.items() if k not in mapped}
    per = {k: values[k] for k in mapped}

    def one(p, wo_t, wi_t, e_t, x_t, n_t):
        return texel_prediction({**shared, **p}, structure, wo_t, wi_t, e_t, x_t, n_t)

    if normals is None:
        return jax.vmap(lambda p, a, b, c, d: one(p, a, b, c, d, None))(per, wo, wi, illuminance, exposure)
    return jax.vmap(one)(per, wo, wi, illuminance, exposure, normals)
