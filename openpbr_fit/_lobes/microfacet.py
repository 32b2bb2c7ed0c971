"""Anisotropic GGX (Trowbridge-Reitz) microfacet lobes with Smith masking (separable or height-correlated).

OpenPBR 1.1 spec, section "Microfacet model": alpha = r^2 with the anisotropy mapping

    alpha_t = r^2 sqrt(2 / (1 + (1 - a)^2)),   alpha_b = (1 - a) alpha_t,

GGX NDF D(m) = 1 / (pi alpha_t alpha_b (m_x^2/alpha_t^2 + m_y^2/alpha_b^2 + m_z^2)^2), Smith masking
(Heitz 2014) and the Walter et al. 2007 BTDF.

Directions are unit vectors in the local frame (normal +z, tangent +x, bitangent +y); ``wo`` points to the
viewer, ``wi`` to the light. "value" means f * |cos theta_i| (no Fresnel factor in this module).

Alpha floor.  Each alpha is floored smoothly as ``ALPHA_MIN + alpha_raw`` with ``ALPHA_MIN = 1e-6``, the alpha
Adobe's openpbr-bsdf reaches with its roughness clamp at 1e-3.  It changes alpha by < 0.05 % for roughness
>= 0.05, keeps roughness 0 and anisotropy 1 finite (peak D = 1/(pi 1e-12) ~ 3e11, finite in float32), and has a
smooth derivative (d alpha / d r = 0 at r = 0).

Masking (``MASKINGS``): every lobe takes a static ``height_correlated`` flag.  The default (False) is the separable
Smith G2 = G1(wo) G1(wi), the form Adobe's openpbr-bsdf uses (it matches the reference data to ~2e-5); True is the
height-correlated G2 = 1 / (1 + Lambda(wo) + Lambda(wi)) (Heitz 2014, eq. 99; ``smith_g2``), more accurate for a
Smith microsurface, which the BTDF uses in the same form (as pbrt-v4 does).  The OpenPBR specification leaves the
choice open.  The albedo tables of albedo.py exist for both forms; the aggregate BSDF selects one per
evaluation (``Structure.height_correlated``, the ``masking`` option of the public API).

Numerics: the masking terms are written in the cancellation-free form

    Lambda(w) = (s - |w_z|) / (2 |w_z|),   s = sqrt(w_z^2 + alpha_t^2 w_x^2 + alpha_b^2 w_y^2),
    G2 = 1 / (1 + Lambda_o + Lambda_i) = 2 |z_o| |z_i| / (|z_i| s_o + |z_o| s_i),

so s >= ALPHA_MIN > 0 for unit w and the reflection value D G2 / (4 z_o) = D z_i / (2 (z_i s_o + z_o s_i)) never
divides by a bare cosine.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._safe import dot, jvp_by_partials_per_flag, safe_div

__all__ = [
    "ALPHA_MIN",
    "alpha_from_roughness",
    "ggx_ndf",
    "smith_lambda",
    "smith_g1",
    "smith_g2",
    "smith_g2_separable",
    "MASKINGS",
    "masking_flag",
    "ggx_reflection",
    "ggx_transmission",
    "isotropic_alpha",
]

#: The masking-shadowing forms of the lobes, by name; the first is the default (``height_correlated=False``).
MASKINGS = ("separable", "height_correlated")


def masking_flag(masking: str) -> bool:
    """``height_correlated`` for a masking name; ValueError naming the allowed values otherwise."""
    if masking not in MASKINGS:
        raise ValueError(f"masking {masking!r}: expected one of {', '.join(repr(m) for m in MASKINGS)}")
    return masking == MASKINGS[1]

#: Smooth additive floor of the GGX alphas (Adobe: roughness >= 1e-3, i.e. alpha >= 1e-6).
ALPHA_MIN = 1e-6

_INV_PI = 0.31830988618379067


def alpha_from_roughness(roughness, anisotropy=0.0):
    """(alpha_t, alpha_b) from OpenPBR roughness r in [0, 1] and anisotropy a in [0, 1].

    alpha_t = r^2 sqrt(2 / (1 + (1 - a)^2)), alpha_b = (1 - a) alpha_t (so alpha_t^2 + alpha_b^2 = 2 r^4),
    each floored smoothly by ``ALPHA_MIN``.  Inputs are clipped to [0, 1].
    """
    r = jnp.clip(roughness, 0.0, 1.0)
    a = jnp.clip(anisotropy, 0.0, 1.0)
    r, a = jnp.broadcast_arrays(r, a)
    one_minus_a = 1.0 - a
    # 1 + (1 - a)^2 is in [1, 2]: the sqrt is smooth.
    alpha_t_raw = r * r * jnp.sqrt(2.0 / (1.0 + one_minus_a * one_minus_a))
    alpha_b_raw = one_minus_a * alpha_t_raw
    return ALPHA_MIN + alpha_t_raw, ALPHA_MIN + alpha_b_raw


def isotropic_alpha(alpha_t, alpha_b):
    """Effective isotropic alpha sqrt((alpha_t^2 + alpha_b^2) / 2) (= r^2 for the OpenPBR mapping).

    Used to look up isotropic albedo tables for anisotropic lobes.
    """
    return jnp.sqrt(0.5 * (alpha_t * alpha_t + alpha_b * alpha_b))


def ggx_ndf(h, alpha_t, alpha_b):
    """Anisotropic GGX D(h) for a unit half vector h (local frame); 0 for h_z <= 0.

    Normalised so that the integral of D(h) h_z over the hemisphere is 1.
    """
    hx, hy, hz = h[..., 0], h[..., 1], h[..., 2]
    u = hx / alpha_t
    v = hy / alpha_b
    t = u * u + v * v + hz * hz
    # t >= min(1, 1/alpha^2) * |h|^2 for alpha <= 1; guard against h = 0 anyway.
    t = jnp.where(t > 1e-30, t, 1.0)
    d = _INV_PI / (alpha_t * alpha_b * t * t)
    return jnp.where(hz > 0.0, d, 0.0)


def _smith_s(w, alpha_t, alpha_b):
    """s = sqrt(w_z^2 + alpha_t^2 w_x^2 + alpha_b^2 w_y^2) (>= ALPHA_MIN |w| > 0 for w != 0)."""
    ax = alpha_t * w[..., 0]
    ay = alpha_b * w[..., 1]
    s2 = w[..., 2] * w[..., 2] + ax * ax + ay * ay
    ok = s2 > 1e-30
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s2, 1.0)), 0.0)


def smith_lambda(w, alpha_t, alpha_b):
    """Smith Lambda(w) for anisotropic GGX (Heitz 2014, eq. 86).

    Lambda = (sqrt(1 + (alpha_t^2 w_x^2 + alpha_b^2 w_y^2) / w_z^2) - 1) / 2, evaluated as
    sigma^2 / (2 |w_z| (s + |w_z|)).  At w_z = 0 it is large but finite (|w_z| is moved away from 0 by 1e-12).
    """
    ax = alpha_t * w[..., 0]
    ay = alpha_b * w[..., 1]
    sigma2 = ax * ax + ay * ay
    z = jnp.abs(w[..., 2])
    s = _smith_s(w, alpha_t, alpha_b)
    return safe_div(sigma2, 2.0 * z * (s + z))


def smith_g1(w, alpha_t, alpha_b):
    """Smith G1(w) = 1 / (1 + Lambda(w)) = 2 |w_z| / (|w_z| + s); 0 at grazing."""
    z = jnp.abs(w[..., 2])
    s = _smith_s(w, alpha_t, alpha_b)
    return safe_div(2.0 * z, z + s)


def smith_g2(wo, wi, alpha_t, alpha_b):
    """Height-correlated masking-shadowing G2 = 1 / (1 + Lambda(wo) + Lambda(wi)) (Heitz 2014, eq. 99).

    Written as 2 |z_o| |z_i| / (|z_i| s_o + |z_o| s_i); 0 when either direction is grazing.
    """
    zo = jnp.abs(wo[..., 2])
    zi = jnp.abs(wi[..., 2])
    so = _smith_s(wo, alpha_t, alpha_b)
    si = _smith_s(wi, alpha_t, alpha_b)
    return safe_div(2.0 * zo * zi, zi * so + zo * si)


def smith_g2_separable(wo, wi, alpha_t, alpha_b):
    """Separable (uncorrelated) masking-shadowing G2 = G1(wo) G1(wi).

    This is the form Adobe's openpbr-bsdf uses for its base/coat specular lobes (``openpbr_eval_aniso_smith_g2``
    in impl/openpbr_lobe_utils.h); it matches the reference data to ~2e-5 where the height-correlated form is off
    by up to 30 % (iso_dielectric_spec_* materials).
    """
    return smith_g1(wo, alpha_t, alpha_b) * smith_g1(wi, alpha_t, alpha_b)


def _reflection_half_vector(wo, wi):
    """(h, valid): h = normalize(wo + wi) where wo_z > 0 and wi_z > 0 (else +z), and that validity mask."""
    zo = wo[..., 2]
    zi = wi[..., 2]
    valid = (zo > 0.0) & (zi > 0.0)
    hv = wo + wi
    hv = jnp.where(valid[..., None], hv, jnp.asarray([0.0, 0.0, 1.0], dtype=hv.dtype))
    inv_len = 1.0 / jnp.sqrt(jnp.maximum(dot(hv, hv), 1e-30))
    return hv * inv_len[..., None], valid


def _ggx_reflection_value(wo, wi, h, alpha_t, alpha_b, height_correlated):
    """D G2 / (4 |wo_z|) with h = _reflection_half_vector(wo, wi)[0]; 0 unless wo_z > 0 and wi_z > 0."""
    zo = wo[..., 2]
    zi = wi[..., 2]
    valid = (zo > 0.0) & (zi > 0.0)
    d = ggx_ndf(h, alpha_t, alpha_b)
    zo_c = jnp.where(valid, zo, 1.0)
    zi_c = jnp.where(valid, zi, 1.0)
    so = _smith_s(wo, alpha_t, alpha_b)
    si = _smith_s(wi, alpha_t, alpha_b)
    if height_correlated:
        # D G2 / (4 zo) with G2 = 2 zo zi / (zi so + zo si)
        value = d * safe_div(zi_c, 2.0 * (zi_c * so + zo_c * si))
    else:
        # D G1o G1i / (4 zo) with G1 = 2 z / (z + s)
        value = d * safe_div(zi_c, (zo_c + so) * (zi_c + si))
    return jnp.where(valid, value, 0.0)


# Derivatives with respect to the alphas from per-input partials (see _safe.jvp_by_partials), one per masking form.
_GGX_REFLECTION = jvp_by_partials_per_flag("nnnss", "s", _ggx_reflection_value)


def ggx_reflection(wo, wi, alpha_t, alpha_b, height_correlated: bool = False):
    """GGX reflection without Fresnel: value = D(h) G2(wo, wi) / (4 |wo_z|) (= f |cos theta_i| with F = 1).

    G2 is the separable G1(wo) G1(wi) by default (as Adobe's reference); ``height_correlated=True`` selects
    1 / (1 + Lambda_o + Lambda_i) (static Python flag; albedo.py has tables for both forms).
    Returns (value, cos_d) with h = normalize(wo + wi) and cos_d = dot(wi, h) clipped to [0, 1] (the angle to
    use in the Fresnel factor).  value = 0 if wo_z <= 0 or wi_z <= 0.
    """
    lobe = _GGX_REFLECTION[bool(height_correlated)]
    h, _ = _reflection_half_vector(wo, wi)
    value = lobe(wo, wi, h, alpha_t, alpha_b)
    cos_d = jnp.clip(dot(wi, h), 0.0, 1.0)
    return value, cos_d


def ggx_transmission(wo, wi, alpha_t, alpha_b, eta, height_correlated: bool = False,
                     adjoint: bool = True):
    """Walter et al. 2007 GGX BTDF times |wi_z|, without the Fresnel factor (1 - F).

    Geometry: wo_z > 0 > wi_z; eta = n(wi side) / n(wo side), i.e. n_inside / n_outside for a viewer outside.
    With the generalised half vector h_t = -normalize(wo + eta wi) (oriented to h_z > 0) and
    (wo.h + eta wi.h)^2 = |wo + eta wi|^2:

        adjoint=True (default):  value = eta^2 |wi.h| |wo.h| D(h) G2 / (|wo_z| |wo + eta wi|^2)
        adjoint=False:           value =       |wi.h| |wo.h| D(h) G2 / (|wo_z| |wo + eta wi|^2)

    The default is Walter's eq. 21 with his incident direction i = wo (the view) and o = wi, which is what Adobe's
    openpbr-bsdf evaluates (its "other_terms" = eta^2 |i.h||o.h| / ((i.h + eta o.h)^2 i.n)); with it the
    hemispherical integral over wi of value is E_T(wo) = E_vndf[(1 - F) G2 / G1(wo)] (energy conservation seen from
    the view).  ``adjoint=False`` is the radiance BTDF for light arriving along wi (it differs by 1/eta^2).
    G2 is separable by default (see ggx_reflection).  Zero unless wo.h > 0 > wi.h.

    Returns (value, cos_d) with cos_d = |dot(wo, h_t)|.
    """
    zo = wo[..., 2]
    zi = wi[..., 2]
    eta = jnp.asarray(eta, dtype=jnp.result_type(wo))
    hv = -(wo + eta[..., None] * wi)
    len2 = dot(hv, hv)
    valid = (zo > 0.0) & (zi < 0.0) & (len2 > 1e-30)
    hv = jnp.where(valid[..., None], hv, jnp.asarray([0.0, 0.0, 1.0], dtype=hv.dtype))
    len2 = jnp.where(valid, len2, 1.0)
    h = hv / jnp.sqrt(len2)[..., None]
    h = jnp.where((h[..., 2] < 0.0)[..., None], -h, h)
    cos_o = dot(wo, h)
    cos_i = dot(wi, h)
    valid = valid & (cos_o > 0.0) & (cos_i < 0.0)
    d = ggx_ndf(h, alpha_t, alpha_b)
    if height_correlated:
        g2 = smith_g2(wo, wi, alpha_t, alpha_b)
    else:
        g2 = smith_g2_separable(wo, wi, alpha_t, alpha_b)
    zo_c = jnp.where(valid, zo, 1.0)
    value = jnp.abs(cos_i) * jnp.abs(cos_o) * d * g2 / (zo_c * len2)
    if adjoint:
        value = value * (eta * eta)
    value = jnp.where(valid, value, 0.0)
    return value, jnp.clip(jnp.abs(cos_o), 0.0, 1.0)
