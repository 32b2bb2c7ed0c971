"""Thin-film iridescence: Fresnel reflectance of a smooth dielectric film over a base.

OpenPBR 1.1.1, section "Thin-film iridescence": the film (``thin_film_ior``, ``thin_film_thickness``
in micrometres) sits on the base, is smooth and thinner than the microfacets, so it only replaces the
Fresnel factor of the base microfacet lobes (evaluated at the microfacet angle ``cos_i = dot(wi, h)``).
The film is non-absorbing, so a dielectric base transmits ``1 - R`` (the spec's energy statement).

Model (the exact Airy sum, Belcour & Barla 2017, "A Practical Extension to Microfacet Theory for the
Modeling of Varying Iridescence", eq. 3, per polarisation, without their spectral integration):

    r = r12 + t12 t21 r23 e^{i phi} / (1 - r21 r23 e^{i phi}),   R = (|r_s|^2 + |r_p|^2) / 2,
    phi = 2 pi * (2 n2 d cos theta_2) / lambda,

with medium 1 = outside (real ``outside_ior``), 2 = film (real), 3 = base (real dielectric IOR or the
complex IOR ``n + i k`` of a metal); r, t are the Fresnel amplitude coefficients, r21 = -r12 and
t12 t21 = 1 - r12^2 (Stokes relations), and r23 is complex (metal, or total internal reflection at
the base) so it carries the base phase shift.  The transmitted angle into the base uses the decaying
branch Im(n3 cos theta_3) >= 0, consistent with the e^{+i phi} propagation factor.

Choices matching the reference implementation (Adobe openpbr-bsdf,
impl/openpbr_thin_film_iridescence_utils.h and impl/openpbr_reflection_transmission_coefficient.h; facts
only, code written here):

- interference at exactly the three RGB wavelengths ``WAVELENGTHS_NM`` = (620, 540, 450) nm, no
  spectral averaging (no desaturation either: that is a rasteriser-only path there);
- total internal reflection at the outer interface (film_ior < outside_ior) gives R = 1;
- the film fades in smoothly below 30 nm: the result is ``lerp(F_plain, R_airy, smoothstep(0, 30 nm, d))``
  where F_plain is the base Fresnel without film (exact dielectric Fresnel, or the spec's metal F82-tint
  Fresnel with target specular_color * F_Schlick(1/7), exactly the film-free metal lobe's), so
  thickness 0 is exactly the film-free Fresnel.  The ``thin_film_weight`` blend (another lerp with F_plain)
  is left to the caller;
- the metal's complex IOR comes from its F82-tint colours by Gulbrandsen 2014 ("Artist Friendly
  Metallic Fresnel", JCGT 3(4)) with reflectivity r = clamp(f0, 0, 0.99) and edge tint g = f82:
  n = g n_min + (1 - g) n_max, n_min = (1 - r)/(1 + r), n_max = (1 + sqrt r)/(1 - sqrt r),
  k^2 = ((n + 1)^2 r - (n - 1)^2) / (1 - r).

Complex numbers are carried as explicit (real, imaginary) pairs so that every square root and division
can be guarded; values and jacfwd/grad derivatives are finite for cos_i in [0, 1] (0 included), any
thickness >= 0, film_ior = outside_ior, film_ior = base_ior, in float32 and float64.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._safe import cos_sin, materialise, safe_sqrt
from .fresnel import fresnel_dielectric, metal_fresnel

__all__ = [
    "WAVELENGTHS_NM",
    "FADE_THICKNESS_NM",
    "thin_film_dielectric",
    "thin_film_conductor",
    "thin_film_presence",
    "gulbrandsen_complex_ior",
    "airy_reflectance",
]

#: Wavelengths (nm) at which the R, G, B channels are evaluated (Adobe's OpenPBR_BaseRgbWavelengths_nm).
WAVELENGTHS_NM = (620.0, 540.0, 450.0)

#: Below this thickness (nm) the film fades out smoothly (smoothstep from 0 to this value).
FADE_THICKNESS_NM = 30.0

# Guard for squared magnitudes of complex denominators (Adobe uses 1e-9 on the magnitude).
_TINY2 = 1e-18
# Guard for real denominators.
_TINY = 1e-12


# ---------------------------------------------------------------------------------------------
# tiny complex helpers on (re, im) pairs
# ---------------------------------------------------------------------------------------------


def _cmul(a_re, a_im, b_re, b_im):
    return a_re * b_re - a_im * b_im, a_re * b_im + a_im * b_re


def _cdiv(a_re, a_im, b_re, b_im):
    """a / b with |b|^2 floored at _TINY2 (a/b -> a conj(b) / tiny, i.e. ~0 where both vanish)."""
    den = b_re * b_re + b_im * b_im
    den = jnp.where(den > _TINY2, den, _TINY2)
    num_re = a_re * b_re + a_im * b_im
    num_im = a_im * b_re - a_re * b_im
    return num_re / den, num_im / den


def _csqrt(z_re, z_im):
    """Principal square root (Re >= 0), finite derivatives everywhere (0 at the branch points)."""
    mag = safe_sqrt(z_re * z_re + z_im * z_im)
    re = safe_sqrt(0.5 * (mag + z_re))
    im_abs = safe_sqrt(0.5 * (mag - z_re))
    im = jnp.where(z_im < 0.0, -im_abs, im_abs)
    return re, im


@jax.custom_jvp
def _phasor(phi):
    """(cos phi, sin phi): the phase factor e^{i phi} of the Airy sum.

    Performance only (forward-mode derivatives): the derivative of the Airy sum reads e^{i phi} in many
    places, and XLA would duplicate the cos / sin into every fusion that reads them (about ten in the
    partials of the BSDF's film); under jvp they are computed into buffers of their own
    (:func:`._safe.materialise`) that the tangent reuses (d cos = -sin dphi, d sin = cos dphi).  The plain
    value is left to fuse, which is faster there.
    """
    return cos_sin(phi)


@_phasor.defjvp
def _phasor_jvp(primals, tangents):
    phi, t = primals[0], tangents[0]
    c, s = materialise(cos_sin(phi))
    return (c, s), (-s * t, c * t)


def _safe_rdiv(a, b):
    b = jnp.where(jnp.abs(b) > _TINY, b, jnp.where(b < 0.0, -_TINY, _TINY))
    return a / b


def smoothstep(edge0: float, edge1: float, x):
    t = jnp.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def thin_film_presence(thickness_um):
    """Fade-in factor of the film, smoothstep(0, 30 nm, thickness): 0 at thickness 0, 1 above 30 nm."""
    return smoothstep(0.0, FADE_THICKNESS_NM, jnp.asarray(thickness_um) * 1000.0)


# ---------------------------------------------------------------------------------------------
# Airy summation
# ---------------------------------------------------------------------------------------------


def airy_reflectance(cos_i, n1, n2, n3_re, n3_im, thickness_nm, wavelengths_nm):
    """Unpolarised reflectance of a smooth film (medium 2) between medium 1 and a base (medium 3).

    cos_i: cosine of incidence in medium 1, in [0, 1]; n1, n2: real IORs of the outside and the film;
    n3 = n3_re + i n3_im: base IOR (n3_im >= 0; None for a real IOR, a dielectric: the same values as 0, by a
    shorter path); thickness_nm: film thickness;
    wavelengths_nm: wavelength(s).  All arguments broadcast together (RGB: pass (..., 3) arrays or
    (..., 1) scalars against a (3,) wavelength array).  Returns the broadcast shape.
    """
    c1 = jnp.clip(cos_i, 0.0, 1.0)
    s1_sq = (1.0 - c1) * (1.0 + c1)

    # outer interface 1 -> 2 (real): total internal reflection when sin^2(theta_2) >= 1
    ratio12 = n1 / n2
    s2_sq = ratio12 * ratio12 * s1_sq
    tir = s2_sq >= 1.0
    c2 = safe_sqrt(1.0 - s2_sq)

    a1 = n1 * c1  # n1 cos1
    b1 = n2 * c1  # n2 cos1
    a2 = n2 * c2  # n2 cos2
    b2 = n1 * c2  # n1 cos2
    r12_s = _safe_rdiv(a1 - a2, a1 + a2)
    r12_p = _safe_rdiv(b1 - b2, b1 + b2)

    # inner interface 2 -> 3: cos3^2 = 1 - (n2/n3)^2 sin2^2
    s2_sq_c = jnp.clip(s2_sq, 0.0, 1.0)
    if n3_im is None:
        # real n3 (a dielectric base): cos3 is real, or purely imaginary beyond total internal reflection
        # at the base; the decaying branch Im(n3 cos3) >= 0 is the one with Im(cos3) >= 0.  The same
        # values as the complex path with n3_im = 0, in fewer operations.
        ratio23 = _safe_rdiv(n2, n3_re)
        x = 1.0 - ratio23 * ratio23 * s2_sq_c
        c3_re = safe_sqrt(jnp.maximum(x, 0.0))
        c3_im = safe_sqrt(jnp.maximum(-x, 0.0))
        n3c3_re, n3c3_im = n3_re * c3_re, n3_re * c3_im
        n3c2_re, n3c2_im = n3_re * c2, 0.0
    else:
        inv_re, inv_im = _cdiv(n2, jnp.zeros_like(n3_re), n3_re, n3_im)  # n2 / n3
        q_re, q_im = _cmul(inv_re, inv_im, inv_re, inv_im)
        c3_re, c3_im = _csqrt(1.0 - q_re * s2_sq_c, -q_im * s2_sq_c)
        # decaying branch: Im(n3 cos3) >= 0
        flip = (n3_re * c3_im + n3_im * c3_re) < 0.0
        c3_re = jnp.where(flip, -c3_re, c3_re)
        c3_im = jnp.where(flip, -c3_im, c3_im)
        n3c3_re, n3c3_im = _cmul(n3_re, n3_im, c3_re, c3_im)
        n3c2_re, n3c2_im = n3_re * c2, n3_im * c2

    # s: (n2 c2 - n3 c3) / (n2 c2 + n3 c3)
    r23_s = _cdiv(a2 - n3c3_re, -n3c3_im, a2 + n3c3_re, n3c3_im)
    # p: (n3 c2 - n2 c3) / (n3 c2 + n2 c3)
    n2c3_re, n2c3_im = n2 * c3_re, n2 * c3_im
    r23_p = _cdiv(n3c2_re - n2c3_re, n3c2_im - n2c3_im, n3c2_re + n2c3_re, n3c2_im + n2c3_im)

    phi = (4.0 * math.pi) * n2 * thickness_nm * c2 / wavelengths_nm
    e_re, e_im = _phasor(phi)

    def one(r12, r23):
        # r = (r12 + z) / (1 + r12 z), z = r23 e (r12 real), so |r|^2 = |r12 + z|^2 / |1 + r12 z|^2: one real
        # division.  |1 + r12 z| >= 1 - |r12| |z| > 0 except where |r12| = 1 (grazing incidence) and z = -1/r12,
        # where |r| = 1: a vanishing denominator gives 1 (its limit), through a safe division
        z_re, z_im = _cmul(r23[0], r23[1], e_re, e_im)
        a_re, b_re, b_im = r12 + z_re, 1.0 + r12 * z_re, r12 * z_im
        den = b_re * b_re + b_im * b_im
        ok = den > _TINY2
        return jnp.where(ok, (a_re * a_re + z_im * z_im) / jnp.where(ok, den, 1.0), 1.0)

    reflectance = 0.5 * (one(r12_s, r23_s) + one(r12_p, r23_p))
    return jnp.where(tir, 1.0, jnp.clip(reflectance, 0.0, 1.0))


def _wavelengths(dtype):
    return jnp.asarray(WAVELENGTHS_NM, dtype=dtype)


def _dtype(*xs):
    return jnp.result_type(*[jnp.asarray(x) for x in xs], float)


def gulbrandsen_complex_ior(f0, f82):
    """Complex IOR (n, k) of a conductor from its F82-tint colours (Gulbrandsen 2014).

    f0 = reflectivity at normal incidence, f82 = edge tint (OpenPBR specular_color); element-wise.
    r is clamped to [0, 0.99] as in the paper; k^2 is clamped at 0.
    """
    r = jnp.clip(f0, 0.0, 0.99)
    g = jnp.clip(f82, 0.0, 1.0)
    sqrt_r = safe_sqrt(r)
    n_min = (1.0 - r) / (1.0 + r)
    n_max = (1.0 + sqrt_r) / (1.0 - sqrt_r)
    n = g * n_min + (1.0 - g) * n_max
    k_sq = ((n + 1.0) ** 2 * r - (n - 1.0) ** 2) / (1.0 - r)
    k = safe_sqrt(k_sq)
    return n, k


def thin_film_dielectric(cos_i, film_ior, thickness_um, base_ior, outside_ior=1.0):
    """RGB reflectance of a dielectric base under a thin film, at WAVELENGTHS_NM.

    cos_i: (...) cosine between the incident direction and the (micro)normal, in [0, 1];
    film_ior, thickness_um (micrometres), outside_ior: (...); base_ior: (...) (grey) or (..., 3)
    (per channel, e.g. with dispersion) -- it is taken as RGB when it has more dimensions than the
    broadcast of the other arguments.  Returns (..., 3):
    lerp(fresnel_dielectric(cos_i, base_ior/outside_ior), Airy reflectance, thin_film_presence(thickness)).
    The transmittance of the film + base interface is 1 - result.
    """
    dtype = _dtype(cos_i, film_ior, thickness_um, base_ior, outside_ior)
    cos_i, film_ior, thickness_um, outside_ior = (
        jnp.asarray(x, dtype) for x in (cos_i, film_ior, thickness_um, outside_ior)
    )
    base_ior = jnp.asarray(base_ior, dtype)
    ndim = jnp.broadcast_shapes(cos_i.shape, film_ior.shape, thickness_um.shape, outside_ior.shape)
    rgb_base = base_ior.ndim > len(ndim)
    base3 = base_ior if rgb_base else base_ior[..., None]

    c = cos_i[..., None]
    n1 = outside_ior[..., None]
    n2 = film_ior[..., None]
    d_nm = thickness_um[..., None] * 1000.0
    airy = airy_reflectance(c, n1, n2, base3, None, d_nm, _wavelengths(dtype))
    plain = fresnel_dielectric(jnp.clip(c, 0.0, 1.0), base3 / n1)
    w = thin_film_presence(thickness_um)[..., None]
    out = plain + (airy - plain) * w
    return jnp.broadcast_to(out, jnp.broadcast_shapes(out.shape, (3,)))


def thin_film_conductor(cos_i, film_ior, thickness_um, f0_rgb, f82_rgb, outside_ior=1.0):
    """RGB reflectance of a metal (F82-tint colours f0_rgb, f82_rgb) under a thin film.

    cos_i, film_ior, thickness_um, outside_ior: (...); f0_rgb, f82_rgb: (..., 3) (f0 = OpenPBR
    base_weight * base_color, f82 = specular_color, the edge *tint*; the specular_weight / metalness factor
    is the caller's).  The metal's complex IOR per channel is gulbrandsen_complex_ior(f0, f82) (edge tint
    g = specular_color, as Adobe's openpbr-bsdf).  Returns (..., 3):
    lerp(F_metal(cos_i), Airy reflectance, thin_film_presence(thickness)), with the film-free
    F_metal = metal_fresnel(cos_i, f0, specular_color, 1) = F82-tint with target specular_color * F_Schlick(1/7)
    (the spec's metal Fresnel, identical to the metal lobe without a film).
    ``outside_ior`` (an extension of API.md's signature) is the medium above the film (1, or the coat).
    """
    dtype = _dtype(cos_i, film_ior, thickness_um, f0_rgb, f82_rgb, outside_ior)
    cos_i, film_ior, thickness_um, outside_ior, f0_rgb, f82_rgb = (
        jnp.asarray(x, dtype) for x in (cos_i, film_ior, thickness_um, outside_ior, f0_rgb, f82_rgb)
    )
    n3, k3 = gulbrandsen_complex_ior(f0_rgb, f82_rgb)
    c = cos_i[..., None]
    d_nm = thickness_um[..., None] * 1000.0
    airy = airy_reflectance(
        c, outside_ior[..., None], film_ior[..., None], n3, k3, d_nm, _wavelengths(dtype)
    )
    # Film-free part: the OpenPBR metal Fresnel (spec "Metal"), i.e. F82-tint with the target reflectance
    # F(1/7) = specular_color * F_Schlick(1/7) -- the same convention as the metal lobe without a film
    # (specular_weight is the caller's).  f82_rgb is the specular_color *tint*, not an absolute F(1/7).
    one = jnp.ones_like(cos_i)
    plain = metal_fresnel(jnp.clip(cos_i, 0.0, 1.0), f0_rgb, f82_rgb, one)
    w = thin_film_presence(thickness_um)[..., None]
    return plain + (airy - plain) * w
