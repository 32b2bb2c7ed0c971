"""Fresnel factors: exact dielectric, the OpenPBR specular_weight IOR modulation, and the F82-tint metal model.

References: OpenPBR 1.1.1 spec, sections "Dielectric base" (equations unmodulated_fresnel / modulated_ior) and
"Metal" (F82-tint of Kutz et al. 2021, "Novel aspects of the Adobe Standard Material").
"""

from __future__ import annotations

import jax.numpy as jnp

from ._safe import jvp_by_partials, safe_sqrt

__all__ = [
    "F0_CAP",
    "MU_BAR",
    "fresnel_dielectric",
    "f0_from_ior",
    "ior_from_f0",
    "specular_weighted_ior",
    "fresnel_schlick",
    "fresnel_f82_tint",
    "metal_fresnel",
    "f82_tint_average",
    "metal_average_fresnel",
]

#: Largest dielectric F0 produced by the specular_weight modulation (as in Adobe's openpbr-bsdf).
F0_CAP = 0.9999
#: Cosine of the F82-tint "edge" angle (about 81.8 degrees).
MU_BAR = 1.0 / 7.0


@jvp_by_partials("ss")
def fresnel_dielectric(cos_i, eta):
    """Exact unpolarised Fresnel reflectance of a dielectric interface.

    cos_i: cosine between the incident direction and the (micro)normal (its absolute value is used);
    eta = n_t / n_i (transmitted side over incident side), eta > 0.  Total internal reflection gives 1.

    Uses the form of Walter et al. 2007 (eq. 22) with g^2 = (eta^2 - 1) + c^2.
    """
    c = jnp.clip(jnp.abs(cos_i), 0.0, 1.0)
    eta = jnp.asarray(eta, dtype=jnp.result_type(c))
    g2 = (eta * eta - 1.0) + c * c
    tir = g2 <= 0.0
    g = jnp.sqrt(jnp.where(tir, 1.0, g2))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    f = 0.5 * a * a * (1.0 + b * b)
    return jnp.where(tir, 1.0, jnp.clip(f, 0.0, 1.0))


def f0_from_ior(eta):
    """Normal-incidence reflectance ((eta - 1) / (eta + 1))^2."""
    r = (eta - 1.0) / (eta + 1.0)
    return r * r


def ior_from_f0(f0):
    """IOR ratio eta >= 1 with f0_from_ior(eta) = f0; f0 is clipped to [0, F0_CAP]."""
    s = safe_sqrt(jnp.clip(f0, 0.0, F0_CAP))
    return (1.0 + s) / (1.0 - s)


def specular_weighted_ior(ior, specular_weight):
    """The spec's specular_weight modulation of the dielectric IOR ratio (eq. modulated_ior).

    F_s = ((eta_s - 1)/(eta_s + 1))^2 is scaled by xi_s = specular_weight (>= 0, may exceed 1), clamped so that
    xi_s F_s <= F0_CAP (the spec's clamp xi_s <= 1/F_s, with Adobe's cap F0 <= 0.9999), and
    eta'_s = (1 + eps) / (1 - eps) with eps = sgn(eta_s - 1) sqrt(xi_s F_s).  Computed as
    eps = ((eta_s - 1)/(eta_s + 1)) sqrt(xi_eff), smooth through eta_s = 1 (eta'_s = 1 there).
    ior: eta_s > 0 (ratio to the surrounding medium); works for eta_s < 1 too (eta'_s < 1).
    """
    ior = jnp.asarray(ior)
    xi = jnp.maximum(jnp.asarray(specular_weight, dtype=jnp.result_type(ior)), 0.0)
    r = (ior - 1.0) / (ior + 1.0)
    fs = r * r
    over = xi * fs > F0_CAP
    xi_eff = jnp.where(over, F0_CAP / jnp.where(over, fs, 1.0), xi)
    eps = r * safe_sqrt(xi_eff)
    return (1.0 + eps) / (1.0 - eps)


def fresnel_schlick(mu, f0):
    """Schlick's F0 + (1 - F0)(1 - mu)^5 (mu clipped to [0, 1]); broadcasts mu[..., None] against RGB f0."""
    m = 1.0 - jnp.clip(mu, 0.0, 1.0)
    m2 = m * m
    return f0 + (1.0 - f0) * (m2 * m2 * m)


def fresnel_f82_tint(mu, f0_rgb, f82_rgb):
    """Kutz et al. 2021 F82-tint Fresnel: F0 at mu = 1 and exactly ``f82_rgb`` at mu = 1/7.

    F(mu) = F_Schlick(mu) - mu (1 - mu)^6 / (mu_bar (1 - mu_bar)^6) (F_Schlick(mu_bar) - F82), mu_bar = 1/7.
    mu: (...) cosines; f0_rgb, f82_rgb: (..., 3).  Returns (..., 3), clipped to [0, 1] (the correction can make
    it slightly negative for dark F0 with a dark F82 tint).
    """
    mu = jnp.clip(jnp.asarray(mu), 0.0, 1.0)[..., None]
    f_s = fresnel_schlick(mu, f0_rgb)
    f_s_bar = fresnel_schlick(MU_BAR, f0_rgb)
    m = 1.0 - mu
    m3 = m * m * m
    norm = 1.0 / (MU_BAR * (1.0 - MU_BAR) ** 6)
    f = f_s - (mu * m3 * m3 * norm) * (f_s_bar - f82_rgb)
    return jnp.clip(f, 0.0, 1.0)


@jvp_by_partials("sccs", "c")
def metal_fresnel(mu, f0_rgb, specular_color, specular_weight):
    """OpenPBR metal Fresnel F_metal(mu) = specular_weight * F82(mu) (spec "Metal" section).

    f0_rgb = base_weight * base_color; the F82 target is specular_color * F_Schlick(1/7); specular_weight
    multiplies the result (values > 1 are kept, as in Adobe's openpbr-bsdf).
    """
    f82 = specular_color * fresnel_schlick(MU_BAR, f0_rgb)
    w = jnp.asarray(specular_weight)[..., None]
    return w * fresnel_f82_tint(mu, f0_rgb, f82)


def f82_tint_average(f0_rgb, f82_rgb):
    """Cosine-weighted hemispherical average 2 int_0^1 F(mu) mu dmu of fresnel_f82_tint (closed form).

    2 int mu (1 - mu)^5 dmu = 1/21 and 2 int mu^2 (1 - mu)^6 dmu = 1/126, so
    F_avg = F0 + (1 - F0)/21 - b/126 with b = (F_Schlick(mu_bar) - F82) / (mu_bar (1 - mu_bar)^6) (ignoring the
    per-angle clip of fresnel_f82_tint, as Adobe's openpbr-bsdf does); clipped to [0, 1].
    """
    norm = 1.0 / (MU_BAR * (1.0 - MU_BAR) ** 6)
    b = (fresnel_schlick(MU_BAR, f0_rgb) - f82_rgb) * norm
    return jnp.clip(f0_rgb + (1.0 - f0_rgb) * (1.0 / 21.0) - b * (1.0 / 126.0), 0.0, 1.0)


def metal_average_fresnel(f0_rgb, specular_color):
    """Average of the OpenPBR metal F82-tint Fresnel (without specular_weight): f82_tint_average with the target
    F82 = specular_color * F_Schlick(1/7)."""
    return f82_tint_average(f0_rgb, specular_color * fresnel_schlick(MU_BAR, f0_rgb))
