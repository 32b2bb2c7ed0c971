"""Small coat helpers of the OpenPBR 1.1 aggregate (spec "Coat" section).

Everything here is a pure function of cosines, IORs, roughnesses and colours:

* :func:`coat_ior_ratio`  -- the base specular IOR ratio eta_s under a partial coat with the TIR fix
  (eqs. specular_ior_ratio and specular_ior_ratio_with_tir_fix);
* :func:`refracted_cosine`, :func:`coat_transmittance`, :func:`coat_transmittance_one_way` -- view-dependent
  absorption T_coat^(1/mu_i^t + 1/mu_o^t) with T_coat^2 = coat_color ("View-dependent absorption");
* :func:`average_fresnel`, :func:`internal_reflection_coefficient`, :func:`darkening_factor`,
  :func:`modulated_darkening` -- the Delta/K darkening scheme ("Darkening", eqs. general_darkening_formula ..
  modulated_darkening_factor);
* :func:`roughened_roughness` -- the coat roughening of the base lobes ("Roughening").

The formulas follow the specification text (not Adobe's openpbr-bsdf, which uses a coat-IOR dependent
roughening factor and average rather than directional Fresnel factors in K).
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from ._safe import jvp_by_partials, lerp, safe_sqrt
from .fresnel import fresnel_dielectric

__all__ = [
    "coat_ior_ratio",
    "refracted_cosine",
    "coat_transmittance",
    "coat_transmittance_one_way",
    "average_fresnel",
    "internal_reflection_coefficient",
    "darkening_factor",
    "modulated_darkening",
    "roughened_roughness",
]

# Gauss-Legendre nodes on mu in [0, 1] for the hemispherical average 2 int F(mu) mu dmu.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_MU = tuple(float(x) for x in 0.5 * (_GL_X + 1.0))
_GL_WMU = tuple(float(w) for w in _GL_W * 0.5 * (_GL_X + 1.0))  # 0.5 (Jacobian) * 2 (average) * mu * w


def coat_ior_ratio(specular_ior, coat_ior, coat_weight, ambient_ior=1.0):
    """eta_s = lerp(n_b / n_a, eta_bc, C), the base IOR ratio under a coat of coverage C.

    eta_bc = n_b / n_c, replaced by n_c / n_b when n_c > n_b (the TIR fix of Kutz 2021 quoted by the spec).
    The specular_weight modulation (eq. modulated_ior) is applied to this ratio afterwards.
    """
    n_b = jnp.asarray(specular_ior)
    n_c = jnp.asarray(coat_ior, dtype=jnp.result_type(n_b))
    eta_bc = jnp.where(n_c > n_b, n_c / n_b, n_b / n_c)
    return lerp(n_b / ambient_ior, eta_bc, coat_weight)


def refracted_cosine(mu, eta, floor: float = 1e-4):
    """mu_t = sqrt(1 - (1 - mu^2) / eta^2): cosine of a ray with cosine mu refracted into a medium of ratio eta.

    Floored at ``floor`` (total internal reflection, possible only for eta < 1) so that 1 / mu_t stays finite.
    """
    mu = jnp.clip(jnp.abs(mu), 0.0, 1.0)
    s2 = (1.0 - mu * mu) / (eta * eta)
    return safe_sqrt(1.0 - s2, floor * floor)


def _colour_power(colour, p):
    """colour ** p for colour in [0, 1] and p >= 1, with finite value and derivatives at colour = 0."""
    ok = colour > 1e-30
    c = jnp.where(ok, colour, 1.0)
    return jnp.where(ok, jnp.exp(jnp.log(c) * p), 0.0)


@jvp_by_partials("sscs", "c")
def coat_transmittance(mu_i, mu_o, coat_color, coat_ior):
    """Two-way coat absorption T_coat^(1/mu_i^t + 1/mu_o^t) = coat_color^((1/mu_i^t + 1/mu_o^t) / 2) (RGB).

    Equals coat_color at normal incidence on both sides (spec: coat_color is the square of the normal
    transmittance).  mu_i, mu_o: (...) cosines outside the coat; coat_color (..., 3).
    """
    p = 0.5 * (1.0 / refracted_cosine(mu_i, coat_ior) + 1.0 / refracted_cosine(mu_o, coat_ior))
    return _colour_power(coat_color, p[..., None])


@jvp_by_partials("scs", "c")
def coat_transmittance_one_way(mu, coat_color, coat_ior):
    """One passage through the coat, T_coat^(1/mu^t) = coat_color^(1 / (2 mu^t)) (used for emission)."""
    p = 0.5 / refracted_cosine(mu, coat_ior)
    return _colour_power(coat_color, p[..., None])


def average_fresnel(eta):
    """Hemispherical average E_F(eta) = 2 int_0^1 F(mu, eta) mu dmu of the exact dielectric Fresnel (8-point Gauss-Legendre)."""
    eta = jnp.asarray(eta)
    # One Fresnel evaluation at all nodes (a small graph), summed node by node in the same order as a loop.
    f = fresnel_dielectric(jnp.asarray(_GL_MU, dtype=eta.dtype), eta[..., None])
    total = jnp.zeros_like(eta)
    for k, w in enumerate(_GL_WMU):
        total = total + w * f[..., k]
    return total


@jvp_by_partials("sss")
def internal_reflection_coefficient(mu_o, coat_eta, base_roughness):
    """K = lerp(K_s, K_r, r_b): K_s = F(mu_o, eta_c), K_r = 1 - (1 - E_F(eta_c)) / eta_c^2 (spec eqs. 66-68)."""
    k_s = fresnel_dielectric(mu_o, coat_eta)
    k_r = 1.0 - (1.0 - average_fresnel(coat_eta)) / (coat_eta * coat_eta)
    return lerp(k_s, k_r, jnp.clip(base_roughness, 0.0, 1.0))


def darkening_factor(base_albedo_rgb, k):
    """Delta(E_b, K) = (1 - K) / (1 - E_b K) (RGB); K is kept below 1 so that the ratio stays finite."""
    k = jnp.clip(jnp.asarray(k), 0.0, 1.0 - 1e-6)[..., None]
    e_b = jnp.clip(base_albedo_rgb, 0.0, 1.0)
    return (1.0 - k) / (1.0 - e_b * k)


def modulated_darkening(delta_rgb, coat_weight, coat_darkening):
    """lerp(1, Delta, C * delta): the factor applied to the whole base BSDF (eq. modulated_darkening_factor)."""
    t = (jnp.asarray(coat_weight) * coat_darkening)[..., None]
    return lerp(1.0, delta_rgb, t)


def roughened_roughness(base_roughness, coat_roughness, coat_weight):
    """r'_B = lerp(r_B, min(1, r_B^4 + 2 r_C^4)^(1/4), C) (spec "Roughening"); smooth at r_B = r_C = 0."""
    rb2 = base_roughness * base_roughness
    rc2 = coat_roughness * coat_roughness
    x = jnp.minimum(1.0, rb2 * rb2 + 2.0 * rc2 * rc2)
    # (x + tiny)^(1/4): finite derivative at x = 0 (where dx/dr = 0 as well).
    root = jnp.sqrt(jnp.sqrt(x + 1e-30))
    return lerp(base_roughness, root, coat_weight)
