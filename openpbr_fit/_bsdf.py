"""The aggregate OpenPBR Surface 1.1 BSDF: the lobes composed as in the specification.

Reference: OpenPBR 1.1.1, "Reduction to a mixture of lobes" (the boxed summary), with the Coat
("Darkening", "View-dependent absorption", "Roughening", "Total internal reflection"), Emission,
Opacity and Thin-walled sections.  In the notation of the spec (alpha = geometry_opacity, F = fuzz_weight,
C = coat_weight, M = base_metalness, T = transmission_weight, S = subsurface_weight)::

    f_PBR             = alpha f_surface                                   (+ (1 - alpha) delta, not evaluated)
    f_surface         = F fuzz_color f_fuzz + (1 - F E_fuzz(wo)) f_coated-base
    f_coated-base     = C f_coat + lerp(1, T_coat (1 - E_coat(wo)), C) lerp(1, Delta, C delta) f_base-substrate
    f_base-substrate  = lerp(f_dielectric-base, f_conductor, M)
    f_dielectric-base = specular_color f^R_spec + T f^T_spec
                        + (1 - T) N(wo, wi) [(1 - S) base_weight f_diffuse(base_color) + S f_SSS]
    L_e               = alpha lerp(1, T_coat(wo), C) (1 - F E_fuzz(wo)) emission_luminance emission_color

Choices (all inside what the specification allows):

* Glossy-diffuse energy balance: the reciprocal Kulla-Conty/Kelemen form the spec names as the reciprocal
  alternative, N = (1 - E_s(mu_o)) (1 - E_s(mu_i)) / (1 - <E_s>), with E_s the *untinted* directional albedo
  of the base specular lobe (specular_color tints only the reflection, the spec's "Dielectric base").  For a
  Lambertian base this satisfies the albedo constraint E_diffuse = (1 - E_spec) base_color exactly.
* The translucent base uses the physical rough-dielectric BTDF with its (1 - F) factor (helper
  ``rough_dielectric_transmission``), tinted by transmission_color when transmission_depth = 0 (with a
  volume, depth > 0, the interior medium is the renderer's business and the BTDF is untinted).
* Subsurface in a local BSDF (spec "Flexibility of implementation" permits this): non-thin-walled, the
  subsurface slab is a diffuse-like EON lobe with albedo subsurface_color under the same dielectric
  interface; thin-walled, it is the spec's diffuse reflection 1/2 S (1 - g) f_+ plus diffuse transmission
  1/2 S (1 + g) f_- (EON lobes of albedo 1, f_- mirrored into the lower hemisphere), g =
  subsurface_scatter_anisotropy, S = subsurface_color.
* Coat: the IOR ratio of the base under the coat is lerp(n_b, eta_bc, C) with the TIR fix
  (eta_bc = n_c/n_b when n_c > n_b), then specular_weight modulates that ratio (eq. modulated_ior); the base
  roughness is roughened with the spec's factor 2; K = lerp(F(mu_o, n_c), K_r, r_b) with the directional coat
  Fresnel; E_b is the normal-incidence albedo of the base (metal xi F0, glossy-diffuse lerp(F0, 1, colour),
  translucent 1).  Emission gets the one-way coat absorption but no darkening (the spec's L_e).
* Thin-walled mode: the view is always taken from the top (wo and wi are mirrored through the surface
  when wo.z < 0), coat and fuzz act on the top side only.
* Masking: the Smith masking-shadowing form of every microfacet lobe, and of the albedo tables behind the energy
  balance, is a model option (``masking``, ``Structure.height_correlated``): separable G1(wo) G1(wi) by default,
  or height-correlated; the specification leaves it open (see ``_lobes/microfacet.py``).
* geometry_opacity scales the whole non-delta BSDF and the emission (the transparent delta lobe is not
  part of a BSDF evaluation at fixed directions).

Derivatives (performance; values are unaffected).  The fitter differentiates in forward mode with a jvp
batched over all P free parameters (``jax.jacfwd``).  Done naively every per-sample primitive would carry a
P-wide tangent.  Instead the lobes are wrapped with ``_lobes._safe.jvp_by_partials``: each lobe computes its
partial derivatives with respect to its few per-material inputs once, and the P columns are formed by a few
multiply-adds.  The per-material constants (:func:`_prepare`) and a few per-sample intermediates are passed
through ``materialise`` / ``materialise_primal`` so that XLA does not recompute them once per Jacobian column.

Static specialisation: :class:`Structure` records which lobes are present.  It is decided on the host from
concrete values by :func:`structure_of` and is a static (hashable) argument, so switched-off lobes are
absent from the traced computation, e.g. ``jax.jit(evaluate_bsdf, static_argnames="structure")``; the masking
form travels in it too (``structure.with_masking("height_correlated")``; a ``masking`` string argument would have
to be static as well).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._disable import by_rules
from ._parameters import PARAMETERS, defaults
from ._lobes._safe import jvp_by_partials, lerp, materialise, materialise_primal
from ._lobes import coat as _coat
from ._lobes.albedo import (
    dielectric_albedo,
    dielectric_average_albedo,
    dielectric_ms_compensation,
    ggx_ms_compensation,
)
from ._lobes.diffuse import eon_diffuse
from ._lobes.fresnel import (
    f0_from_ior,
    fresnel_dielectric,
    metal_average_fresnel,
    metal_fresnel,
    specular_weighted_ior,
)
from ._lobes.fuzz import fuzz_albedo, fuzz_reflection_and_albedo
from ._lobes.microfacet import MASKINGS, alpha_from_roughness, ggx_reflection, isotropic_alpha, masking_flag
from ._lobes.thin_film import thin_film_conductor, thin_film_dielectric
from ._lobes import transmission as _tr

__all__ = ["Structure", "FULL_OPAQUE", "MASKINGS", "masking_flag", "structure_of", "full_structure", "evaluate_bsdf",
           "evaluate_emission", "resolve_parameters"]


@dataclass(frozen=True)
class Structure:
    """Which lobes a material has (decided on the host; static under jit).

    metal: conductor lobe (base_metalness > 0).  dielectric: dielectric base (base_metalness < 1).
    specular: dielectric specular reflection (specular_weight > 0).  diffuse: glossy-diffuse lobe
    (base_weight > 0 and the opaque base not wholly subsurface/translucent).  subsurface, transmission: those
    slabs.  transmission_tint: transmission_depth = 0 (transmission_color tints the BTDF).  dispersion:
    per-channel IOR of the BTDF.  coat, fuzz, thin_film, emission: those layers.  thin_walled: the
    boolean.  anisotropic / coat_anisotropic: non-zero roughness anisotropy.  opacity: geometry_opacity < 1.
    height_correlated: not a lobe but the masking form of every microfacet lobe and of the albedo tables behind
    the energy balance (``masking`` ``"height_correlated"``; default False, ``"separable"``: see
    ``_lobes/microfacet.py``); it is not derived from the parameters.  any_depth: transmission_depth is not known
    on the host (traced parameters, :func:`full_structure`): the BTDF's tint is chosen in the traced code.
    """

    metal: bool = False
    dielectric: bool = True
    specular: bool = True
    diffuse: bool = True
    subsurface: bool = False
    transmission: bool = False
    transmission_tint: bool = True
    dispersion: bool = False
    coat: bool = False
    fuzz: bool = False
    thin_film: bool = False
    emission: bool = False
    thin_walled: bool = False
    anisotropic: bool = False
    coat_anisotropic: bool = False
    opacity: bool = False
    height_correlated: bool = False
    any_depth: bool = False

    @property
    def masking(self) -> str:
        """The masking form by name (one of ``MASKINGS``)."""
        return MASKINGS[int(self.height_correlated)]

    def with_masking(self, masking: Optional[str]) -> "Structure":
        """This structure with the masking form ``masking`` (a name of ``MASKINGS``; None keeps it)."""
        if masking is None:
            return self
        return replace(self, height_correlated=masking_flag(masking))

    def __post_init__(self):
        if not isinstance(self.height_correlated, bool):  # a masking *name* here would silently mean True
            raise TypeError(f"Structure.height_correlated must be a bool, got {self.height_correlated!r} "
                            f"(use with_masking({self.height_correlated!r}) for a masking name)")

    def on(self) -> tuple:
        """Names of the flags that are set."""
        return tuple(f.name for f in fields(self) if getattr(self, f.name))


#: Every opaque lobe on (metal, dielectric specular + diffuse, coat, fuzz, thin film, emission, anisotropy).
FULL_OPAQUE = Structure(
    metal=True, dielectric=True, specular=True, diffuse=True, coat=True, fuzz=True, thin_film=True,
    emission=True, anisotropic=True, coat_anisotropic=True,
)

_FLOATS = tuple(n for n, p in PARAMETERS.items() if p.type == "float")
_COLOURS = tuple(n for n, p in PARAMETERS.items() if p.type == "color3")


# ----------------------------------------------------------------------------------------------------------
# Parameters and structure
# ----------------------------------------------------------------------------------------------------------


def _unsettled(depth: np.ndarray) -> bool:
    """Whether a depth is neither known to be 0 nor known not to be (traced: NaN; or mixed over an array's
    entries): the BTDF's tint is then chosen per entry in the traced code (``Structure.any_depth``)."""
    known = np.isfinite(depth)
    return not (bool(np.all(known & (depth == 0.0))) or bool(np.all(known & (depth != 0.0))))


def _traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _concrete(name, value) -> bool:
    if _traced(value):
        raise TypeError(f"{name!r} is traced: the thin-walled mode decides which model is evaluated, so it must be "
                        "a Python bool (or pass structure= explicitly)")
    return bool(np.any(np.asarray(value)))


def full_structure(thin_walled: bool = False) -> Structure:
    """Every lobe of the model for the given thin-walled mode: what :func:`evaluate_bsdf` evaluates when the
    parameters are traced (under jit, grad, jacfwd or vmap), where no lobe can be left out on the host.  Its
    transmission tint follows ``transmission_depth`` in the traced code (``any_depth``).  Slower than a
    material's own structure (``structure=``, the fast path); the values are the same."""
    return Structure(metal=True, dielectric=True, specular=True, diffuse=True, subsurface=True, transmission=True,
                     transmission_tint=True, dispersion=not thin_walled, coat=True, fuzz=True, thin_film=True,
                     emission=True, thin_walled=bool(thin_walled), anisotropic=True, coat_anisotropic=True,
                     opacity=True, any_depth=not thin_walled)


def structure_of(parameters: Optional[Mapping[str, Any]] = None) -> Structure:
    """The :class:`Structure` of a material from concrete parameter values.

    A lobe is off when its weight is exactly 0 (all entries, for arrays of materials) or when
    :func:`openpbr_fit._disable.by_rules` lists its weight parameter.  For arrays, a lobe is on when any
    entry needs it.  A traced value (under jit, grad, jacfwd or vmap) is not known on the host: every lobe it
    could switch on is on (all traced: :func:`full_structure`, the full model for the thin-walled mode), while
    the concrete values still leave out what they switch off.
    """
    full = defaults()
    if parameters:
        unknown = [k for k in parameters if k not in PARAMETERS]
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(sorted(unknown))}")
        full.update(parameters)
    # a traced value is not known here: NaN, which fires no rule and counts as non-zero (its lobe stays on)
    v = {k: (np.full(np.shape(x), np.nan) if _traced(x) else np.asarray(x, dtype=np.float64))
         for k, x in full.items() if k in _FLOATS or k in _COLOURS}
    thin_walled = _concrete("geometry_thin_walled", full["geometry_thin_walled"])

    # Arrays whose entries differ get NaN, which fires no rule (a rule needs an exact value).
    scalar = {k: (float(v[k].flat[0]) if np.all(v[k] == v[k].flat[0]) else float("nan")) for k in _FLOATS}
    off = by_rules({k: x for k, x in scalar.items()} | {"geometry_thin_walled": thin_walled})

    def anynz(name):
        return name not in off and bool(np.any(v[name] != 0.0))

    def anyne(name, target):
        return name not in off and bool(np.any(v[name] != target))

    xi = anynz("specular_weight")
    metal = anynz("base_metalness")
    dielectric = bool(np.any(v["base_metalness"] != 1.0))
    transmission = dielectric and anynz("transmission_weight")
    subsurface = dielectric and anynz("subsurface_weight") and bool(np.any(v["transmission_weight"] != 1.0))
    opaque_diffuse = bool(np.any((1.0 - v["transmission_weight"]) * (1.0 - v["subsurface_weight"]) != 0.0))
    diffuse = dielectric and anynz("base_weight") and opaque_diffuse
    coat = anynz("coat_weight")
    fuzz = anynz("fuzz_weight")
    thin_film = anynz("thin_film_weight") and anynz("thin_film_thickness")
    emission = anynz("emission_luminance") and bool(np.any(v["emission_color"] != 0.0))
    dispersion = (
        transmission and not thin_walled and anynz("transmission_dispersion_scale")
    )
    return Structure(
        metal=metal and xi,
        dielectric=dielectric,
        specular=dielectric and xi,
        diffuse=diffuse,
        subsurface=subsurface,
        transmission=transmission,
        transmission_tint=bool(thin_walled or np.all(v["transmission_depth"] == 0.0)),
        any_depth=transmission and not thin_walled and _unsettled(v["transmission_depth"]),
        dispersion=dispersion,
        coat=coat,
        fuzz=fuzz,
        thin_film=thin_film and (metal or dielectric),
        emission=emission,
        thin_walled=thin_walled,
        anisotropic=anyne("specular_roughness_anisotropy", 0.0) and anynz("specular_roughness"),
        coat_anisotropic=coat and anyne("coat_roughness_anisotropy", 0.0) and anynz("coat_roughness"),
        opacity=bool(np.any(v["geometry_opacity"] != 1.0)),
    )


def resolve_parameters(parameters: Optional[Mapping[str, Any]], dtype) -> dict:
    """Float and colour parameters as arrays of ``dtype`` (missing entries take the spec defaults).

    Floats have shape (...), colours (..., 3).  Booleans are dropped (geometry_thin_walled is structural).
    """
    full = defaults()
    if parameters:
        full.update(parameters)
    out = {}
    for k in _FLOATS:
        out[k] = jnp.asarray(full[k], dtype=dtype)
    for k in _COLOURS:
        c = jnp.asarray(full[k], dtype=dtype)
        if c.ndim == 0:
            c = jnp.broadcast_to(c, (3,))
        out[k] = c
    return out


def _array_values(parameters):
    """The array-valued (not python-scalar) float / colour entries: they take part in the dtype decision."""
    if not parameters:
        return ()
    return tuple(v for k, v in parameters.items()
                 if (k in _FLOATS or k in _COLOURS) and hasattr(v, "dtype")
                 and jnp.issubdtype(v.dtype, jnp.floating))


def _dtype_of(*xs):
    dt = jnp.result_type(*xs)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


# ----------------------------------------------------------------------------------------------------------
# Shared quantities
# ----------------------------------------------------------------------------------------------------------

def _flip_z(w):
    return w * jnp.asarray([1.0, 1.0, -1.0], dtype=w.dtype)


class _Base:
    """Quantities shared by the lobes of one evaluation (a plain namespace, not part of the API)."""


def _prepare(p, s: Structure):
    """Per-material constants of one evaluation: coat-dependent IOR ratio, roughness, alphas, Fresnel inputs.

    Everything here is independent of the directions.  It is computed once and materialised (see
    ``_safe.materialise``) so that, in a forward-mode Jacobian, the tangents of these constants are computed
    once per column instead of being fused into (and recomputed in) every per-sample operation.
    """
    b = _Base()
    cw = p["coat_weight"] if s.coat else None
    b.cw = cw
    n_b = p["specular_ior"]
    xi = p["specular_weight"]
    # IOR ratio of the base interface (spec eq. specular_ior_ratio with the TIR fix), then specular_weight.
    eta_unmod = _coat.coat_ior_ratio(n_b, p["coat_ior"], cw) if s.coat else n_b
    b.eta_unmod = eta_unmod
    b.eta = specular_weighted_ior(eta_unmod, xi)
    # Refraction into the base medium is relative to the ambient medium (the coat does not bend the ray here).
    b.eta_refr = specular_weighted_ior(n_b, xi)
    # Roughness of the base lobes, roughened by the coat.
    r = p["specular_roughness"]
    b.r = _coat.roughened_roughness(r, p["coat_roughness"], cw) if s.coat else r
    aniso = p["specular_roughness_anisotropy"] if s.anisotropic else 0.0
    b.alpha_t, b.alpha_b = alpha_from_roughness(b.r, aniso)
    b.alpha = isotropic_alpha(b.alpha_t, b.alpha_b)
    b.f0_metal = p["base_weight"][..., None] * p["base_color"]
    # Medium above the base (and its film): the coat where present.
    b.n_out = lerp(1.0, p["coat_ior"], cw) if s.coat else jnp.ones_like(p["specular_ior"])
    if s.metal:
        # Multiple-scattering compensation uses the average Fresnel of the (film-free) F82 lobe.
        b.f_avg = metal_average_fresnel(b.f0_metal, p["specular_color"])
    if s.dielectric and s.specular:
        b.e_avg = dielectric_average_albedo(b.alpha, b.eta, s.height_correlated)
        if s.thin_film:
            b.n_b_abs = b.eta * b.n_out
    if s.coat:
        ca = p["coat_roughness_anisotropy"] if s.coat_anisotropic else 0.0
        b.coat_alpha_t, b.coat_alpha_b = alpha_from_roughness(p["coat_roughness"], ca)
        b.coat_alpha = isotropic_alpha(b.coat_alpha_t, b.coat_alpha_b)
        b.base_roughness = _base_roughness_estimate(p, b)
        b.base_albedo = _base_normal_albedo(p, s, b)
    arrays = {k: v for k, v in b.__dict__.items() if v is not None and not isinstance(v, float)}
    b.__dict__.update(materialise(arrays))
    return b


def _specular_albedos(s: Structure, b, mu_o, mu_i):
    """E_s(mu_o), E_s(|mu_i|) and <E_s> of the untinted dielectric specular lobe."""
    mu_o, mu_i = jnp.broadcast_arrays(mu_o, jnp.abs(mu_i))
    # one table lookup for both cosines
    e = dielectric_albedo(jnp.stack([mu_o, mu_i]), b.alpha, b.eta, s.height_correlated)
    return e[0], e[1], b.e_avg


def _diffuse_weight(e_o, e_i, e_avg):
    """N = (1 - E(mu_o)) (1 - E(mu_i)) / (1 - <E>) (reciprocal glossy-diffuse energy balance)."""
    return (1.0 - e_o) * (1.0 - e_i) / jnp.maximum(1.0 - e_avg, 1e-6)


def _base_substrate(p, s: Structure, b, wo, wi):
    """f_base-substrate value (RGB, ...x3)."""
    mu_o = jnp.clip(wo[..., 2], 0.0, 1.0)
    mu_i = wi[..., 2]
    dtype = wo.dtype
    M = p["base_metalness"]
    total = jnp.zeros(jnp.broadcast_shapes(wo.shape, wi.shape), dtype)
    need_refl = s.metal or s.specular
    if need_refl:
        spec_val, cos_d = ggx_reflection(wo, wi, b.alpha_t, b.alpha_b, s.height_correlated)
    film_w = p["thin_film_weight"][..., None] if s.thin_film else None
    n_out = b.n_out

    if s.metal:
        f_metal = metal_fresnel(cos_d, b.f0_metal, p["specular_color"], p["specular_weight"])
        if s.thin_film:
            film = _film_conductor(cos_d, p["thin_film_ior"], p["thin_film_thickness"], b.f0_metal,
                                   p["specular_color"], n_out)
            f_metal = lerp(f_metal, p["specular_weight"][..., None] * film, film_w)
        f_metal = materialise_primal(f_metal)
        metal = f_metal * spec_val[..., None]
        # Multiple-scattering compensation with the average Fresnel of the (film-free) F82 lobe.
        metal = metal + p["specular_weight"][..., None] * ggx_ms_compensation(wo, wi, b.alpha, b.f_avg,
                                                                              s.height_correlated)
        metal = materialise_primal(metal)
        total = total + M[..., None] * metal if s.dielectric else metal

    if s.dielectric:
        diel = jnp.zeros_like(total)
        T = p["transmission_weight"] if s.transmission else None
        if s.specular:
            if s.thin_film:
                # One Fresnel and one film evaluation for the three cosines: the microfacet angle of the
                # specular lobe, and the view / light angles of the film ratio below.
                cd, mo, mi = jnp.broadcast_arrays(cos_d, mu_o, jnp.abs(mu_i))
                cos3 = jnp.stack([cd, mo, mi])
                F3 = fresnel_dielectric(cos3, b.eta)
                film3 = _film_dielectric(cos3, p["thin_film_ior"], p["thin_film_thickness"], b.n_b_abs, n_out)
                F = F3[0][..., None]
            else:
                F = fresnel_dielectric(cos_d, b.eta)[..., None]
            if s.transmission and s.thin_walled:
                # The translucent part is a thin sheet: its reflection includes the back face and all the
                # internal bounces, 2R / (1 + R).
                F = lerp(F, _tr.thin_walled_fresnel(cos_d, b.eta)[..., None], T[..., None])
            if s.thin_film:
                F = lerp(F, film3[0], film_w)
            F = materialise_primal(F)
            diel = diel + p["specular_color"] * F * spec_val[..., None]
            e_o, e_i, e_avg = _specular_albedos(s, b, mu_o, mu_i)
            if s.thin_film:
                # The film changes the specular albedo; scale it by the ratio of film to plain Fresnel at
                # the view / light angle so that the diffuse keeps the energy balance (approximation).
                ratio = _film_ratio(p, F3[1:], film3[1:])
                e_o = e_o[..., None] * ratio[0]
                e_i = e_i[..., None] * ratio[1]
                e_o, e_i = jnp.clip(e_o, 0.0, 1.0), jnp.clip(e_i, 0.0, 1.0)
                e_avg = e_avg[..., None]
            n_w = materialise_primal(_diffuse_weight(e_o, e_i, e_avg))
            if not s.thin_film:
                n_w = n_w[..., None]
        else:
            n_w = None
        opaque = jnp.zeros_like(total)
        rd = p["base_diffuse_roughness"]
        if s.diffuse:
            d = eon_diffuse(wo, wi, p["base_color"], rd) * p["base_weight"][..., None]
            opaque = opaque + (d * (1.0 - p["subsurface_weight"])[..., None] if s.subsurface else d)
        if s.subsurface:
            S = p["subsurface_weight"][..., None]
            sc = p["subsurface_color"]
            if s.thin_walled:
                g = p["subsurface_scatter_anisotropy"][..., None]
                ones = jnp.ones_like(sc)
                refl = eon_diffuse(wo, wi, ones, rd) * (0.5 * (1.0 - g)) * sc
                trans = _tr.diffuse_transmission(wo, wi, ones, rd) * (0.5 * (1.0 + g)) * sc
                sss = refl + trans
            else:
                sss = eon_diffuse(wo, wi, sc, rd)
            opaque = opaque + S * sss
        if s.diffuse or s.subsurface:
            if n_w is not None:
                opaque = materialise_primal(opaque) * n_w
            diel = diel + (opaque * (1.0 - T)[..., None] if s.transmission else opaque)
        if s.transmission:
            diel = diel + T[..., None] * _transmission(p, s, b, wo, wi)
            if not s.thin_walled:
                # Multiple scattering between the microfacets of the rough interface (reflection tinted like
                # the specular, transmission like the BTDF), as the translucent slab has no diffuse to absorb it.
                ms = dielectric_ms_compensation(wo, wi, b.alpha, b.eta_refr, s.height_correlated)[..., None]
                ms_tint = jnp.where((wi[..., 2] > 0.0)[..., None], p["specular_color"], _btdf_tint(p, s))
                diel = diel + T[..., None] * ms_tint * ms
        diel = materialise_primal(diel)
        total = total + (1.0 - M)[..., None] * diel if s.metal else total + diel
    return total


def _film_ratio(p, plain, film):
    """R_film(mu) / F(mu): how the film rescales the dielectric reflectance at cosine mu (RGB).

    plain: F(mu) (...), film: the film reflectance at mu (..., 3), both from the stacked evaluation.
    """
    plain = plain[..., None]
    film = lerp(plain, film, p["thin_film_weight"][..., None])
    return film / jnp.maximum(plain, 1e-6)


def _btdf_tint(p, s: Structure):
    """The bulk BTDF's tint (RGB): transmission_color where transmission_depth = 0 (no interior medium), else 1;
    decided on the host (``transmission_tint``), or per entry where the depth is not known there (``any_depth``)."""
    if s.any_depth:
        return jnp.where((p["transmission_depth"] == 0.0)[..., None], p["transmission_color"], 1.0)
    return p["transmission_color"] if s.transmission_tint else jnp.ones_like(p["transmission_color"])


def _transmission(p, s: Structure, b, wo, wi):
    """The translucent-base BTDF value f^T_spec (RGB), with its Fresnel, for wi below the surface."""
    eta_refr = b.eta_refr
    if s.thin_walled:
        # Thin sheet: unrefracted rough lobe times the sheet transmittance (1-R)/(1+R) and the absorption
        # transmission_color^(1/cos theta_t) (spec "Thin-walled mode").
        lobe = _tr.thin_walled_specular_transmission(wo, wi, b.alpha_t, b.alpha_b, s.height_correlated)
        mu_o = jnp.clip(wo[..., 2], 0.0, 1.0)
        return _tr.thin_walled_transmittance(mu_o, eta_refr, p["transmission_color"]) * lobe[..., None]
    tint = _btdf_tint(p, s)
    if s.dispersion:
        etas = _tr.dispersion_iors(eta_refr, p["transmission_dispersion_scale"],
                                   p["transmission_dispersion_abbe_number"])
        return tint * _tr.rough_dielectric_transmission_rgb(wo, wi, b.alpha_t, b.alpha_b, etas, s.height_correlated)
    return tint * _tr.rough_dielectric_transmission(wo, wi, b.alpha_t, b.alpha_b, eta_refr,
                                                    s.height_correlated)[..., None]


def _base_normal_albedo(p, s: Structure, b):
    """E_b: normal-incidence albedo of the whole base beneath the coat (for the darkening factor), RGB."""
    M = p["base_metalness"][..., None]
    xi = p["specular_weight"][..., None]
    e_metal = jnp.clip(xi * b.f0_metal, 0.0, 1.0)
    f0 = f0_from_ior(b.eta)[..., None] if s.specular else 0.0
    gd = lerp(f0, 1.0, p["base_weight"][..., None] * p["base_color"])
    ss = lerp(f0, 1.0, p["subsurface_color"])
    S = p["subsurface_weight"][..., None]
    T = p["transmission_weight"][..., None]
    opaque = lerp(gd, ss, S)
    diel = lerp(opaque, 1.0, T)
    return lerp(diel, e_metal, M)


def _base_roughness_estimate(p, b):
    """r_b = lerp(r_d, r_m, M), r_d = lerp(1, r, clamp(xi F_s)), r_m = r (spec eqs. base/dielectric roughness)."""
    r = p["specular_roughness"]
    xi_fs = jnp.clip(f0_from_ior(b.eta), 0.0, 1.0)  # = xi_s F_s after the specular_weight modulation
    r_d = lerp(1.0, r, xi_fs)
    return lerp(r_d, r, p["base_metalness"])


def _coat_terms(p, s: Structure, b, wo, wi):
    """(f_coat value scalar, base scale RGB) of the coat layer."""
    mu_o = jnp.clip(wo[..., 2], 0.0, 1.0)
    mu_i = wi[..., 2]
    n_c = p["coat_ior"]
    C = p["coat_weight"]
    val, cos_d = ggx_reflection(wo, wi, b.coat_alpha_t, b.coat_alpha_b, s.height_correlated)
    f_coat = val * fresnel_dielectric(cos_d, n_c)
    e_coat = dielectric_albedo(mu_o, b.coat_alpha, n_c, s.height_correlated)
    t_coat = _coat.coat_transmittance(jnp.abs(mu_i), mu_o, p["coat_color"], n_c)
    scale = lerp(1.0, t_coat * (1.0 - e_coat)[..., None], C[..., None])
    k = _coat.internal_reflection_coefficient(mu_o, n_c, b.base_roughness)
    delta = _coat.darkening_factor(b.base_albedo, k)
    scale, delta = materialise_primal((scale, delta))
    scale = materialise_primal(scale * _coat.modulated_darkening(delta, C, p["coat_darkening"]))
    return f_coat, scale


def evaluate_bsdf(parameters: Optional[Mapping[str, Any]], wo, wi, structure: Optional[Structure] = None, *,
                  masking: Optional[str] = None):
    """OpenPBR BSDF value f(wo, wi) |cos theta_i| (RGB, shape (..., 3)).

    parameters: mapping identifier -> python float / bool / 3-tuple / jax array (floats (...), colours
    (..., 3)); missing entries take the spec defaults.  wo, wi: (..., 3) unit vectors in the local frame
    (n = +z).  structure: the static lobe set (the fast path: absent lobes are not traced); derived with
    :func:`structure_of` when None, which needs concrete parameter values for that, and gives the full model
    (:func:`full_structure`) for traced ones, so that ``jax.jacfwd(lambda p: evaluate_bsdf(p, wo, wi))(params)``
    works as written.  masking: ``"separable"`` (the default) or ``"height_correlated"``, the Smith
    masking-shadowing form of the microfacet lobes (None: the structure's, separable unless it says otherwise).
    dtype follows wo/wi and the parameters.
    """
    s = (structure_of(parameters) if structure is None else structure).with_masking(masking)
    wo = jnp.asarray(wo)
    wi = jnp.asarray(wi)
    dtype = _dtype_of(wo, wi, *_array_values(parameters))
    wo = wo.astype(dtype)
    wi = wi.astype(dtype)
    p = resolve_parameters(parameters, dtype)
    return _evaluate(s, p, wo, wi)


def _evaluate(s: Structure, p: dict, wo, wi):
    """evaluate_bsdf on resolved parameters (dtype-converted arrays, see :func:`resolve_parameters`)."""
    if s.thin_walled:
        below = wo[..., 2:3] < 0.0
        wo = jnp.where(below, _flip_z(wo), wo)
        wi = jnp.where(below, _flip_z(wi), wi)
    p = materialise(p)
    b = _prepare(p, s)
    value = _base_substrate(p, s, b, wo, wi)
    if s.coat:
        f_coat, scale = _coat_terms(p, s, b, wo, wi)
        value = p["coat_weight"][..., None] * f_coat[..., None] + scale * materialise_primal(value)
    if s.fuzz:
        F = p["fuzz_weight"]
        r_f = p["fuzz_roughness"]
        f_fuzz, e_fuzz = _fuzz_terms(wo, wi, r_f)  # one table lookup for the lobe and its albedo
        value = (F[..., None] * p["fuzz_color"]) * f_fuzz[..., None] + (1.0 - F * e_fuzz)[..., None] * value
    if s.opacity:
        value = p["geometry_opacity"][..., None] * value
    return value


# Lobes of modules this file does not own, with forward-mode derivatives from per-input partials (see
# _lobes._safe.jvp_by_partials): element-wise in their parameter arguments.
_film_conductor = jvp_by_partials("sssccs", "c")(
    lambda cos_i, film_ior, thickness, f0, f82, n_out: thin_film_conductor(cos_i, film_ior, thickness, f0, f82,
                                                                           n_out))
_film_dielectric = jvp_by_partials("sssss", "c")(
    lambda cos_i, film_ior, thickness, base_ior, n_out: thin_film_dielectric(cos_i, film_ior, thickness,
                                                                             base_ior, n_out))
_fuzz_terms = jvp_by_partials("nns", "ss")(lambda wo, wi, r: fuzz_reflection_and_albedo(wo, wi, r))
_fuzz_albedo = jvp_by_partials("ss")(lambda mu, r: fuzz_albedo(mu, r))


def evaluate_emission(parameters: Optional[Mapping[str, Any]], wo, structure: Optional[Structure] = None):
    """Emitted radiance (nits, RGB (..., 3)) towards wo: the spec's L_e, attenuated by coat and fuzz.

    L_e = opacity * lerp(1, T_coat(wo), C) * (1 - F E_fuzz(mu_o)) * emission_luminance * emission_color, with
    T_coat(wo) = coat_color^(1 / (2 mu_o^t)) the one-way absorption along the refracted view ray.
    """
    s = structure_of(parameters) if structure is None else structure
    wo = jnp.asarray(wo)
    dtype = _dtype_of(wo, *_array_values(parameters))
    wo = wo.astype(dtype)
    p = resolve_parameters(parameters, dtype)
    shape = wo.shape
    if not s.emission:
        return jnp.zeros(shape, dtype)
    mu_o = jnp.abs(wo[..., 2]) if s.thin_walled else jnp.clip(wo[..., 2], 0.0, 1.0)
    le = (p["emission_luminance"][..., None] * p["emission_color"]) * jnp.ones(shape, dtype)
    if s.coat:
        t1 = _coat.coat_transmittance_one_way(mu_o, p["coat_color"], p["coat_ior"])
        le = le * lerp(1.0, t1, p["coat_weight"][..., None])
    if s.fuzz:
        le = le * (1.0 - p["fuzz_weight"] * _fuzz_albedo(mu_o, p["fuzz_roughness"]))[..., None]
    if s.opacity:
        le = le * p["geometry_opacity"][..., None]
    if not s.thin_walled:
        le = jnp.where((wo[..., 2] > 0.0)[..., None], le, 0.0)
    return le
