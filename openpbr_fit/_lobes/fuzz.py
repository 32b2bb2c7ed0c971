"""Fuzz (sheen) lobe of OpenPBR 1.1: Zeltner, Burley & Chiang 2022 LTC sheen.

"Practical Multiple-Scattering Sheen Using Linearly Transformed Cosines" (SIGGRAPH 2022 talk;
reference code github.com/tizian/ltc-sheen). The specification's "Fuzz" section writes

    mu_i f_fuzz(wi, wo) = F * E_fuzz(mu_o, a) * D(wi | mu_o, a),

with F = fuzz_color (white here: the caller multiplies by the tint), a = fuzz_roughness and D an
LTC lobe (a normalised pdf over the hemisphere, cosine included):

    D(w) = D_o(M^-1 w / |M^-1 w|) |M^-1| / |M^-1 w|^3,   D_o(w) = max(w.z, 0)/pi,
    M^-1 = [[A, 0, B], [0, A, 0], [0, 0, 1]]           =>  D(w) = max(w.z, 0)/pi (A / |M^-1 w|^2)^2,

evaluated in the frame rotated about n so that wo lies in the +x half of the x-z plane (this is
how the LTC was fitted; Adobe's openpbr-bsdf rotates wi by -phi_o before evaluating,
MaterialX builds X = normalize(wo - n mu_o): the same frame).

The authors tabulated (A, B, E_fuzz) on a 32x32 (mu_o, a) grid fitted to a volumetric SGGX fibre
layer ("Volume" table, which Adobe's openpbr-bsdf interpolates bilinearly).  We do not copy that table:
``data/fuzz_ltc.npz`` is our own, made by ``python -m openpbr_fit._lobes.fuzz_table`` (a random-walk
simulation of the same volumetric layer -- unit density and thickness, albedo 1, fibre SGGX with
sigma = a^2, 16 bounces -- and an L3 LTC fit per node; see that module).  Grid nodes mu_k = k/31,
a_j = j/31 (the first row/column simulated at 0.01); lookups are bilinear in (mu_o, a), clamped to the
grid (values and jacfwd/grad finite everywhere, derivative 0 outside [0, 1]).

Before this table the published closed-form fits of MaterialX (mx_microfacet_sheen.glsl, "adapted from
tizian/ltc-sheen") were used; they depart from the volumetric model at low roughness (E_fuzz too high by
~50 % at a = 0.2, grazing views), giving p95 errors of 46 % / 17 % against the reference at a = 0.2 / 0.5.

Directions are in the local shading frame (n = +z); "value" means f * |cos theta_i|.
"""

from __future__ import annotations

import functools
import importlib.resources
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["fuzz_reflection", "fuzz_albedo", "fuzz_reflection_and_albedo", "fuzz_ltc_pdf", "fuzz_ltc_coefficients",
           "FUZZ_MIN_ROUGHNESS"]

FUZZ_MIN_ROUGHNESS = 0.0  # the table covers roughness 0 (simulated at 0.01); kept for API compatibility
_INV_PI = 1.0 / math.pi
_TABLE = "fuzz_ltc.npz"


@functools.lru_cache(maxsize=None)
def _load() -> dict[str, np.ndarray]:
    ref = importlib.resources.files(__package__).joinpath("data", _TABLE)
    with ref.open("rb") as fh, np.load(fh) as z:
        # [mu, alpha] -> stacked (3, N_MU, N_ALPHA): A, B, R
        return {"abr": np.stack([z["A"], z["B"], z["R"]]).astype(np.float64), "shape": z["A"].shape}


_DEVICE: dict = {}


def _table(dtype):
    key = jnp.dtype(dtype).name
    t = _DEVICE.get(key)
    if t is None:
        with jax.ensure_compile_time_eval():
            t = _DEVICE[key] = jnp.asarray(_load()["abr"], dtype)
    return t


def _cell(u, n: int):
    t = jnp.clip(u, 0.0, 1.0) * (n - 1.0)
    i0 = jnp.clip(jnp.floor(t), 0, n - 2).astype(jnp.int32)
    return i0, t - i0


def _lookup(mu, roughness):
    """Bilinear (A, B, R) at (mu, roughness) on the uniform k/(n-1) grid, each of the broadcast shape."""
    dtype = jnp.result_type(jnp.asarray(mu), jnp.asarray(roughness), float)
    mu, roughness = jnp.broadcast_arrays(jnp.asarray(mu, dtype), jnp.asarray(roughness, dtype))
    tab = _table(dtype)
    n_mu, n_a = tab.shape[1], tab.shape[2]
    i, wi = _cell(mu, n_mu)
    j, wj = _cell(roughness, n_a)
    flat = tab.reshape(3, n_mu * n_a)
    base = i * n_a + j
    c00 = jnp.take(flat, base, axis=1)
    c01 = jnp.take(flat, base + 1, axis=1)
    c10 = jnp.take(flat, base + n_a, axis=1)
    c11 = jnp.take(flat, base + n_a + 1, axis=1)
    v = (c00 * (1.0 - wj) + c01 * wj) * (1.0 - wi) + (c10 * (1.0 - wj) + c11 * wj) * wi
    return v[0], v[1], v[2]


def fuzz_ltc_coefficients(mu, roughness):
    """(A, B) of the inverse LTC matrix M^-1 = [[A,0,B],[0,A,0],[0,0,1]] for view cosine mu."""
    a_inv, b_inv, _ = _lookup(mu, roughness)
    return a_inv, b_inv


def fuzz_albedo(mu, roughness):
    """E_fuzz(mu_o, roughness): directional reflectance of the white fuzz lobe, in [0, 1]."""
    return jnp.clip(_lookup(mu, roughness)[2], 0.0, 1.0)


def fuzz_ltc_pdf(wo, wi, roughness):
    """The LTC lobe D(wi | wo, roughness) (a pdf over the hemisphere of wi, cosine included).

    Evaluated in the frame rotated about n that puts wo in the +x half of the x-z plane.
    0 when wo.z <= 0 or wi.z <= 0.
    """
    mu_o = jnp.clip(wo[..., 2], 0.0, 1.0)
    a_inv, b_inv = fuzz_ltc_coefficients(mu_o, roughness)
    return _ltc_pdf(wo, wi, a_inv, b_inv)


def _ltc_pdf(wo, wi, a_inv, b_inv):
    """fuzz_ltc_pdf with the inverse LTC coefficients (A, B) at wo already looked up."""
    mu_o_raw = wo[..., 2]
    mu_i_raw = wi[..., 2]
    upper = (mu_o_raw > 0.0) & (mu_i_raw > 0.0)

    # Rotate wi about n by -phi_o so that wo lies in the +x half of the x-z plane.
    r2 = wo[..., 0] * wo[..., 0] + wo[..., 1] * wo[..., 1]
    ok = r2 > 1e-12
    inv_r = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    cos_phi = jnp.where(ok, wo[..., 0] * inv_r, 1.0)
    sin_phi = jnp.where(ok, wo[..., 1] * inv_r, 0.0)
    x = cos_phi * wi[..., 0] + sin_phi * wi[..., 1]
    y = cos_phi * wi[..., 1] - sin_phi * wi[..., 0]
    z = jnp.maximum(mu_i_raw, 0.0)

    # D(w) = max(w.z, 0)/pi * (A / |M^-1 w|^2)^2, with M^-1 w = (A x + B z, A y, z).
    ox = a_inv * x + b_inv * z
    oy = a_inv * y
    len2 = ox * ox + oy * oy + z * z
    len2 = jnp.where(len2 > 1e-20, len2, 1e-20)
    ratio = a_inv / len2
    d = (z * ratio) * ratio * _INV_PI
    return jnp.where(upper, d, 0.0)


def fuzz_reflection(wo, wi, roughness):
    """White fuzz lobe value f_fuzz * |wi.z| = E_fuzz(mu_o) * D_LTC(wi | wo) (scalar).

    Args:
      wo: (..., 3) unit view direction, local frame (its azimuth orients the LTC).
      wi: (..., 3) unit light direction, local frame.
      roughness: (...) fuzz_roughness in [0, 1].

    Returns:
      (...) value; 0 when wo.z <= 0 or wi.z <= 0. Not reciprocal (the LTC is conditioned on wo).
    """
    return fuzz_reflection_and_albedo(wo, wi, roughness)[0]


def fuzz_reflection_and_albedo(wo, wi, roughness):
    """(fuzz_reflection(wo, wi, r), fuzz_albedo(wo.z, r)) from one table lookup (the same values)."""
    a_inv, b_inv, r = _lookup(jnp.clip(wo[..., 2], 0.0, 1.0), roughness)
    e = jnp.clip(r, 0.0, 1.0)
    return e * _ltc_pdf(wo, wi, a_inv, b_inv), e
