"""Translucent-base lobes: dispersion, rough dielectric transmission, and the thin-walled variants.

OpenPBR 1.1.1 spec, sections "Translucent base" (dispersion) and "Thin-walled mode".  Directions are unit
vectors in the local frame (normal +z); ``wo`` points to the viewer (wo_z > 0), ``wi`` to the light.  "value"
means f * |cos theta_i|.

Public functions
----------------
- ``cauchy_ior(ior, dispersion_scale, abbe_number, wavelength_nm)``: the spec's Cauchy-law IOR at one wavelength.
- ``dispersion_iors(ior, dispersion_scale, abbe_number)`` -> (..., 3): IORs at ``WAVELENGTHS_NM`` (R, G, B).
- ``rough_dielectric_transmission(wo, wi, alpha_t, alpha_b, eta, height_correlated=False)`` -> (...): Walter et al.
  2007 rough dielectric BTDF * |wi_z| * (1 - F(|wo.h_t|, eta)), wi below the horizon.
- ``rough_dielectric_transmission_rgb(wo, wi, alpha_t, alpha_b, eta_rgb, height_correlated=False)`` -> (..., 3): the
  same per channel (dispersion: one IOR per channel).
- ``thin_walled_fresnel(cos_i, eta)`` -> (...): reflectance 2R/(1+R) of a non-absorbing thin sheet (both faces and
  all internal bounces, R = single-interface Fresnel).
- ``thin_walled_transmittance(cos_i, eta, transmission_color)`` -> (..., 3): its transmittance
  (1-R)/(1+R) times the absorption transmission_color^(1/cos theta_t).
- ``thin_walled_specular_transmission(wo, wi, alpha_t, alpha_b, height_correlated=False)`` -> (...): the unrefracted,
  rough transmission lobe of a thin sheet, peaked at wi = -wo, without its albedo factor.

``height_correlated`` (static) selects the masking form of the microfacet lobes (see ``microfacet.py``).
- ``thin_walled_subsurface_albedos(subsurface_color, anisotropy)`` -> (reflection RGB, transmission RGB): the spec's
  split S(1-g)/2, S(1+g)/2 of thin-walled subsurface.
- ``diffuse_transmission(wo, wi, albedo_rgb, roughness)`` -> (..., 3): the diffuse transmission lobe f_- of
  thin-walled subsurface: the EON diffuse lobe flipped into the lower hemisphere.

Conventions chosen to match the reference implementation (Adobe openpbr-bsdf, impl/openpbr_dispersion_utils.h,
openpbr_comprehensive_microfacet_lobe.h, openpbr_thin_wall_*_lobe.h, openpbr_generic_flipped_lobe.h,
openpbr_lobe_utils.h; facts only, code written here) are noted in each docstring.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._safe import jvp_by_partials_per_flag, safe_sqrt
from .diffuse import eon_diffuse
from .fresnel import fresnel_dielectric
from .microfacet import ggx_reflection, ggx_transmission
from .thin_film import WAVELENGTHS_NM

__all__ = [
    "FRAUNHOFER_C_NM",
    "FRAUNHOFER_D_NM",
    "FRAUNHOFER_F_NM",
    "cauchy_ior",
    "dispersion_iors",
    "rough_dielectric_transmission",
    "rough_dielectric_transmission_rgb",
    "thin_walled_fresnel",
    "thin_walled_transmittance",
    "thin_walled_specular_transmission",
    "thin_walled_subsurface_albedos",
    "diffuse_transmission",
    "mirror_z",
]

#: Fraunhofer lines used by the spec's Abbe number V_d = (n_d - 1) / (n_F - n_C).
FRAUNHOFER_C_NM = 656.3
FRAUNHOFER_D_NM = 587.6  # helium d line: n(587.6 nm) = specular_ior
FRAUNHOFER_F_NM = 486.1

_INV_F2_MINUS_INV_C2 = 1.0 / FRAUNHOFER_F_NM**2 - 1.0 / FRAUNHOFER_C_NM**2
_MIN_DISPERSED_IOR = 1e-2


def cauchy_ior(ior, dispersion_scale, abbe_number, wavelength_nm):
    """IOR at ``wavelength_nm`` from the spec's Cauchy law n(lambda) = A + B / lambda^2.

    With V_d = abbe_number / dispersion_scale and n_d = ior at lambda_d = 587.6 nm:
    B = (n_d - 1) / (V_d (lambda_F^-2 - lambda_C^-2)), A = n_d - B / lambda_d^2, so
    n(lambda) = n_d + (n_d - 1) (dispersion_scale / abbe_number) (lambda^-2 - lambda_d^-2) / (lambda_F^-2 - lambda_C^-2).

    Conventions (as Adobe's openpbr-bsdf): dispersion_scale = 0 or abbe_number <= 0 gives no dispersion
    (the spec's V_d = 0 at abbe_number = 0 would mean infinite dispersion); an IOR below 1 (a relative IOR seen
    from the dense side) is dispersed as 1 / n(1/ior).  The result is floored at 0.01 to stay positive for
    extreme (unphysical) Abbe numbers.
    """
    ior = jnp.asarray(ior)
    scale = jnp.asarray(dispersion_scale, dtype=jnp.result_type(ior, float))
    abbe = jnp.asarray(abbe_number, dtype=scale.dtype)
    ok = abbe > 0.0
    inv_vd = jnp.where(ok, jnp.maximum(scale, 0.0) / jnp.where(ok, abbe, 1.0), 0.0)
    below = ior < 1.0
    n_d = jnp.where(below, 1.0 / jnp.where(below, ior, 1.0), ior)
    lam = jnp.asarray(wavelength_nm, dtype=scale.dtype)
    shape = (1.0 / (lam * lam) - 1.0 / FRAUNHOFER_D_NM**2) / _INV_F2_MINUS_INV_C2
    n = jnp.maximum(n_d + (n_d - 1.0) * inv_vd * shape, _MIN_DISPERSED_IOR)
    return jnp.where(below, 1.0 / n, n)


def dispersion_iors(ior, dispersion_scale, abbe_number):
    """RGB IORs (..., 3) at WAVELENGTHS_NM = (620, 540, 450) nm; see ``cauchy_ior``.

    Note: the spec pins n(587.6 nm) = ior, so no channel equals ``ior`` exactly when dispersion is on (the green
    channel is at 540 nm: n_G > ior, n_R < ior); with dispersion_scale = 0 all three equal ``ior``.
    """
    ior = jnp.asarray(ior)[..., None]
    scale = jnp.asarray(dispersion_scale)[..., None]
    abbe = jnp.asarray(abbe_number)[..., None]
    lam = jnp.asarray(WAVELENGTHS_NM, dtype=jnp.result_type(ior, scale, abbe, float))
    return cauchy_ior(ior, scale, abbe, lam)


def _rough_dielectric_transmission(wo, wi, alpha_t, alpha_b, eta, height_correlated):
    value, cos_d = ggx_transmission(wo, wi, alpha_t, alpha_b, eta, height_correlated)
    return value * (1.0 - fresnel_dielectric(cos_d, eta))


_ROUGH_TRANSMISSION = jvp_by_partials_per_flag("nnsss", "s", _rough_dielectric_transmission)


def rough_dielectric_transmission(wo, wi, alpha_t, alpha_b, eta, height_correlated: bool = False):
    """Rough dielectric transmission value (Walter et al. 2007, GGX), with its Fresnel factor.

    wo: (..., 3), wo_z > 0 (viewer side); wi: (..., 3), wi_z < 0 (otherwise 0); eta = n(wi side) / n(wo side)
    (n_inside / n_outside for a viewer outside; eta < 1 for a viewer inside).  Returns
    ggx_transmission(wo, wi, alpha_t, alpha_b, eta).value * (1 - fresnel_dielectric(|wo.h_t|, eta)),
    i.e. f_t * |wi_z| in the radiance convention of ``microfacet.ggx_transmission`` (generalised reciprocity
    f(wo, wi) / n_wi^2 = f(wi, wo) / n_wo^2).  The Fresnel angle |wo.h_t| and eta = n_t / n_i as seen from the
    viewer are those of Adobe's openpbr-bsdf.

    This convention matches the reference values of Adobe's openpbr-bsdf (the refraction lobe of its subsurface
    materials agrees to ~0.1-1 %, the rest being its multiple-scattering lobe; see
    ``tests/test_lobes_film_transmission.py``).  ``height_correlated``: the masking form (static), as in
    ``microfacet.ggx_transmission``.
    """
    return _ROUGH_TRANSMISSION[bool(height_correlated)](wo, wi, alpha_t, alpha_b, eta)


def rough_dielectric_transmission_rgb(wo, wi, alpha_t, alpha_b, eta_rgb, height_correlated: bool = False):
    """``rough_dielectric_transmission`` per colour channel: eta_rgb (..., 3) -> value (..., 3)."""
    eta_rgb = jnp.asarray(eta_rgb)
    return jnp.stack(
        [rough_dielectric_transmission(wo, wi, alpha_t, alpha_b, eta_rgb[..., c], height_correlated)
         for c in range(3)], axis=-1
    )


def thin_walled_fresnel(cos_i, eta):
    """Reflectance of a non-absorbing thin dielectric sheet: 2R / (1 + R), R = fresnel_dielectric(cos_i, eta).

    Sum of the geometric series R + (1-R)^2 R (1 + R^2 + R^4 + ...) over the two faces (unpolarised, as in
    Adobe's openpbr_thin_wall_fresnel); its transmittance is 1 - 2R/(1+R) = (1-R)/(1+R).
    """
    r = fresnel_dielectric(cos_i, eta)
    return 2.0 * r / (1.0 + r)


def thin_walled_transmittance(cos_i, eta, transmission_color):
    """Transmittance (..., 3) of a thin absorbing sheet: transmission_color^(1/cos theta_t) (1-R)/(1+R).

    cos_i: (...) |cosine| of the (unrefracted) view direction with the normal; eta: (...) sheet IOR ratio;
    transmission_color: (..., 3), the spec's transmittance through the sheet at normal incidence, raised to the
    path-length ratio 1/cos theta_t (Snell, inside the sheet).  As in Adobe's openpbr-bsdf the absorption is not
    folded into the inter-reflection series (exact with absorption a: T = (1-R)^2 a / (1 - R^2 a^2)); the two agree
    for a white transmission_color.  0 under total internal reflection (eta < 1 only).
    """
    c = jnp.clip(jnp.abs(jnp.asarray(cos_i)), 0.0, 1.0)
    eta = jnp.asarray(eta, dtype=jnp.result_type(c))
    sin2_t = (1.0 - c) * (1.0 + c) / (eta * eta)
    cos_t = safe_sqrt(1.0 - sin2_t)
    tir = sin2_t >= 1.0
    inv_cos_t = 1.0 / jnp.maximum(cos_t, 1e-6)
    tint = jnp.clip(jnp.asarray(transmission_color, dtype=c.dtype), 0.0, 1.0)
    pos = tint > 0.0
    # tint^p = tint * tint^(p - 1): finite value and derivative at tint = 0 (p >= 1).
    absorb = tint * jnp.exp((inv_cos_t[..., None] - 1.0) * jnp.log(jnp.where(pos, tint, 1.0)))
    r = fresnel_dielectric(c, eta)
    window = jnp.where(tir, 0.0, (1.0 - r) / (1.0 + r))
    return absorb * window[..., None]


def mirror_z(w):
    """Reflect directions through the tangent plane: (x, y, z) -> (x, y, -z)."""
    return w * jnp.asarray([1.0, 1.0, -1.0], dtype=jnp.result_type(w))


def thin_walled_specular_transmission(wo, wi, alpha_t, alpha_b, height_correlated: bool = False):
    """Unrefracted rough transmission of a thin-walled sheet, without its albedo: value (...).

    The spec ("Thin-walled mode") roughens the un-deflected refracted lobe (Kulla & Conty 2017); as in Adobe's
    openpbr-bsdf this is the GGX reflection lobe (same alphas, no Fresnel) mirrored into the lower hemisphere:
    value = D G2 / (4 wo_z) evaluated at (wo, mirror_z(wi)), peaked at wi = -wo; 0 for wi_z >= 0.  Multiply by
    the sheet's transmission albedo, e.g. weight * thin_walled_transmittance(wo_z, eta, transmission_color).
    No IOR-dependent narrowing of the lobe is applied (Adobe has none either).
    """
    value, _ = ggx_reflection(wo, mirror_z(wi), alpha_t, alpha_b, height_correlated)
    return jnp.where(wi[..., 2] < 0.0, value, 0.0)


def thin_walled_subsurface_albedos(subsurface_color, anisotropy):
    """Spec eq. thin_wall_subsurface: reflection S (1 - g) / 2 and transmission S (1 + g) / 2 (RGB each)."""
    s = jnp.asarray(subsurface_color)
    g = jnp.clip(jnp.asarray(anisotropy, dtype=jnp.result_type(s, float)), -1.0, 1.0)[..., None]
    return 0.5 * s * (1.0 - g), 0.5 * s * (1.0 + g)


def diffuse_transmission(wo, wi, albedo_rgb, roughness):
    """Diffuse transmission f_- of thin-walled subsurface: the EON lobe flipped into the lower hemisphere.

    value (..., 3) = eon_diffuse(wo, mirror_z(wi), albedo_rgb, roughness) for wi_z < 0, 0 otherwise (Adobe's
    openpbr-bsdf flips its diffuse lobe the same way: normal -n, view reflected through the surface).  Its
    hemispherical integral over wi is the EON albedo, so with albedo_rgb = S (1 + g) / 2 the spec's energy split
    holds.  Any coupling to the specular layer above (albedo scaling) is left to the caller.
    """
    value = eon_diffuse(wo, mirror_z(wi), albedo_rgb, roughness)
    return jnp.where((wi[..., 2] < 0.0)[..., None], value, 0.0)
