"""LUT-backed microfacet albedos and the multiple-scattering energy compensation (differentiable).

Tables: ``data/ggx_albedo.npz`` and ``data/dielectric_albedo.npz``, made by ``python -m openpbr_fit._lobes.tables``
(our own integrals of the lobes in microfacet.py, separable Smith G2), and their ``*_height_correlated.npz`` twins
for lobes with the height-correlated G2: every function here takes ``height_correlated`` (a static Python flag,
default False), which must match the lobes' own (``microfacet.ggx_reflection(..., height_correlated)``) for the
energy balance to hold.  Lookups are piecewise
(bi/tri)linear in jnp: values and jacfwd/grad are finite everywhere; outside the grid the coordinates are clamped
(derivative 0 there).  Roughness coordinate r = sqrt(alpha); alpha is the effective isotropic alpha
(``microfacet.isotropic_alpha(alpha_t, alpha_b)`` = roughness^2 for the OpenPBR mapping).

Multiple-scattering compensation.  Same scheme as Adobe's openpbr-bsdf (impl/openpbr_microfacet_multiple_scattering
_lobes.h, "MetalMicrofacetMultipleScatteringLobe"): a Kulla & Conty 2017 compensation lobe

    f_ms cos_i = scale * min( Ec(mu_o) Ec(mu_i) / Ec_avg, 1 / mu_i ) * mu_i / pi,
    Ec(mu) = 1 - E(mu) (GGX, F = 1),  Ec_avg = 1 - E_avg,

with scale = F_avg^2 for a metal (F_avg = hemispherical average of the F82-tint Fresnel; Adobe's comment: the colour
is squared for the minimum of one extra absorption event), times specular_weight (and base_metalness in the
aggregate).  The min(., 1/mu_i) clamp is Adobe's.  With F = 1 it integrates to exactly Ec(mu_o), so
E + E_ms = 1 (white furnace).  Below roughness 0.05 the lobe fades out (``ms_fade``; Adobe switches it off below
0.04), where it carries < 5e-5 of the energy and its table ratio is unreliable at grazing angles.  Adobe uses
the isotropic alpha = roughness^2 (before anisotropy).

Dielectric specular.  Adobe adds *no* compensation lobe to the opaque dielectric specular reflection: the diffuse
lobe under it is scaled by the Kulla-Conty-style factor (1 - E_R(mu_o)) (1 - E_R(mu_i)) / (1 - E_R_avg) where
E_R = E[f_R] is the directional albedo of the single-scattering GGX reflection with exact dielectric Fresnel at the
specular_weight-modulated IOR (no specular_color tint), "opaque dielectric energy reflected" in Adobe's code
(``dielectric_diffuse_compensation`` below).  For transmissive dielectrics Adobe adds a compensation lobe built
from Ec = 1 - E_R - E_T (``dielectric_ms_compensation`` below).
"""

from __future__ import annotations

import functools
import importlib.resources

import jax
import jax.numpy as jnp
import numpy as np

from ._safe import jvp_by_partials_per_flag, materialise, safe_sqrt
from .fresnel import metal_average_fresnel, metal_fresnel
from .microfacet import MASKINGS, ggx_reflection, isotropic_alpha, masking_flag

__all__ = [
    "ggx_albedo",
    "ggx_average_albedo",
    "ggx_energy_complement",
    "ggx_average_energy_complement",
    "dielectric_albedo",
    "dielectric_average_albedo",
    "dielectric_transmission_albedo",
    "dielectric_average_transmission_albedo",
    "ggx_energy_compensation",
    "ggx_ms_compensation",
    "metal_reflection",
    "dielectric_diffuse_compensation",
    "dielectric_ms_compensation",
]

_INV_PI = 0.31830988618379067
_EC_AVG_FLOOR = 1e-7
_UNORM = 65535.0


def table_file(stem: str, masking: str = MASKINGS[0]) -> str:
    """File name of a table: ``ggx_albedo`` / ``dielectric_albedo`` for one masking form."""
    return f"{stem}_{masking}.npz" if masking_flag(masking) else f"{stem}.npz"


@functools.lru_cache(maxsize=None)
def _load(stem: str, height_correlated: bool = False) -> dict[str, np.ndarray]:
    """The table file ``stem`` (``ggx_albedo`` / ``dielectric_albedo``) of one masking form, decoded."""
    ref = importlib.resources.files(__package__).joinpath("data", table_file(stem, MASKINGS[int(height_correlated)]))
    with ref.open("rb") as fh, np.load(fh) as z:
        out = {}
        for k in z.files:
            a = z[k]
            if a.dtype == np.uint16:
                a = a.astype(np.float64) / _UNORM
            out[k] = a
        return out


_DEVICE_TABLES: dict = {}


def _table(tab: np.ndarray, dtype):
    """The table as a jnp array of dtype, converted once per (table, dtype)."""
    key = (id(tab), jnp.dtype(dtype).name)
    t = _DEVICE_TABLES.get(key)
    if t is None:
        with jax.ensure_compile_time_eval():
            t = _DEVICE_TABLES[key] = jnp.asarray(tab, dtype)
    return t


def _dtype(*xs):
    return jnp.result_type(*[jnp.asarray(x) for x in xs])


def _cell(t, n: int):
    """Fractional grid coordinate t (in units of cells, may be outside [0, n-1]) -> (i0, w) with i0 in [0, n-2]."""
    t = jnp.clip(t, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(t), 0, n - 2).astype(jnp.int32)
    return i0, t - i0


def _uniform(u, n: int):
    """Cell of a coordinate u in [0, 1] on a uniform grid of n nodes."""
    return _cell(u * (n - 1.0), n)


def _sqrt_axis(x, n: int):
    """Cell of x in [0, 1] on nodes x_k = k/(n-1), weight linear in x^2 (interpolation linear in F0 = x^2)."""
    x = jnp.clip(x, 0.0, 1.0)
    i0, _ = _cell(x * (n - 1.0), n)
    x0 = i0 / (n - 1.0)
    x1 = (i0 + 1) / (n - 1.0)
    w = (x * x - x0 * x0) / (x1 * x1 - x0 * x0)
    return i0, jnp.clip(w, 0.0, 1.0)


def _corners(tab, coords, dtype, offset=None):
    """Multilinear interpolation: all 2^d corner values in ONE gather from the flattened table.

    (A separate fancy-index per corner costs a dozen small ops each; one ``take`` of precomputed
    flat offsets keeps the traced graph, and so compile time, small.)  ``coords`` give (i0, w) for the
    trailing axes of ``tab``; ``offset`` (int array, optional) is added to the flat index, to pick one of
    several stacked tables.  The corners are combined by nested lerps along each axis, written
    element-wise: a ``sum`` over the corner axis would be a separate reduction fusion on XLA CPU, several
    times slower (and far slower in forward-mode Jacobians).
    """
    flat = _table(tab, dtype).reshape(-1)
    nd = len(coords)
    shape = tab.shape[tab.ndim - nd:]  # coords index the trailing axes; ``offset`` selects a leading block
    strides = [int(np.prod(shape[d + 1:])) for d in range(nd)]
    base = sum(i * st for (i, _), st in zip(coords, strides))
    if offset is not None:
        base = base + offset
    corners = np.array(np.meshgrid(*[[0, 1]] * nd, indexing="ij")).reshape(nd, -1).T  # (2^d, d)
    offsets = jnp.asarray(corners @ np.asarray(strides), dtype=jnp.int32)
    values = jnp.take(flat, base[..., None] + offsets, mode="clip")
    # Corner k has bit d (most significant first) = its offset along axis d; lerp away the last axis first.
    vals = [values[..., k] for k in range(2 ** nd)]
    for d in reversed(range(nd)):
        w = coords[d][1]
        vals = [lo + (hi - lo) * w for lo, hi in zip(vals[0::2], vals[1::2])]
    return vals[0]


def _bilinear(tab, c0, c1, dtype):
    return _corners(tab, (c0, c1), dtype)


def _trilinear(tab, c0, c1, c2, dtype):
    return _corners(tab, (c0, c1, c2), dtype)


def _linear(tab, c0, dtype):
    t = _table(tab, dtype)
    i, a = c0
    return (1 - a) * t[i] + a * t[i + 1]


def _r_of_alpha(alpha):
    return safe_sqrt(alpha)


# ----------------------------------------------------------------------------------------------------------------
# GGX with F = 1
# ----------------------------------------------------------------------------------------------------------------


def ggx_albedo(mu, alpha, height_correlated: bool = False):
    """Directional albedo E(mu) of GGX reflection with F = 1, alpha = isotropic alpha."""
    return 1.0 - ggx_energy_complement(mu, alpha, height_correlated)


def ggx_energy_complement(mu, alpha, height_correlated: bool = False):
    """1 - ggx_albedo(mu, alpha), interpolated from the stored complement (precise where it is small)."""
    dt = _dtype(mu, alpha)
    z = _load("ggx_albedo", height_correlated)
    n_r, n_mu = z["Ec"].shape
    mu = jnp.abs(jnp.asarray(mu, dt))
    c_r = materialise(_uniform(_r_of_alpha(jnp.asarray(alpha, dt)), n_r))  # once, not per gathered corner
    return _bilinear(z["Ec"], c_r, _uniform(mu, n_mu), dt)


def ggx_average_albedo(alpha, height_correlated: bool = False):
    """E_avg = 2 int_0^1 E(mu) mu dmu of GGX reflection with F = 1."""
    return 1.0 - ggx_average_energy_complement(alpha, height_correlated)


def ggx_average_energy_complement(alpha, height_correlated: bool = False):
    """1 - ggx_average_albedo(alpha)."""
    alpha = jnp.asarray(alpha)
    dt = _dtype(alpha)
    z = _load("ggx_albedo", height_correlated)
    return _linear(z["Ec_avg"], _uniform(_r_of_alpha(alpha.astype(dt)), z["Ec_avg"].shape[0]), dt)


# ----------------------------------------------------------------------------------------------------------------
# Dielectric (exact Fresnel), eta = n_t / n_i on either side
# ----------------------------------------------------------------------------------------------------------------


def _dielectric_coords(alpha, eta, dt, hc):
    z = _load("dielectric_albedo", hc)
    n_x, n_r = z["E_R_avg_outside"].shape
    eta = jnp.asarray(eta, dt)
    outside = eta >= 1.0
    eta_o = jnp.where(outside, eta, 1.0)
    x = (eta_o - 1.0) / (eta_o + 1.0)  # sqrt(F0), in [0, 1)
    eta_i = jnp.clip(jnp.where(outside, 0.5, eta), 0.0, 1.0)
    q = safe_sqrt((1.0 - eta_i) * (1.0 + eta_i))  # sqrt(1 - eta^2)
    c_r = _uniform(_r_of_alpha(jnp.asarray(alpha, dt)), n_r)
    return z, outside, _sqrt_axis(x, n_x), _uniform(q, n_x), c_r


_SIDES: dict = {}


def _sides(kind: str, hc: bool) -> np.ndarray:
    """The outside and inside tables of ``kind`` stacked, (2, n, n_r, n_mu) (one array, made once)."""
    t = _SIDES.get((kind, hc))
    if t is None:
        z = _load("dielectric_albedo", hc)
        t = _SIDES[(kind, hc)] = np.stack([z[f"{kind}_outside"], z[f"{kind}_inside"]])
    return t


def _dielectric_3d(kind: str, mu, alpha, eta, hc: bool):
    """Trilinear lookup in the outside (eta >= 1) or inside table: ONE gather from the two stacked tables.

    The side is chosen per element on the coordinates (index, weight and table offset), so the value is the
    selected table's interpolation exactly, without evaluating both.
    """
    dt = _dtype(mu, alpha, eta)
    z, outside, c_x, c_q, c_r = _dielectric_coords(alpha, eta, dt, hc)
    tab = _sides(kind, hc)
    c_mu = _uniform(jnp.abs(jnp.asarray(mu, dt)), tab.shape[3])
    c_side = (jnp.where(outside, c_x[0], c_q[0]), jnp.where(outside, c_x[1], c_q[1]))
    offset = jnp.where(outside, 0, int(np.prod(tab.shape[1:]))).astype(jnp.int32)
    # The (alpha, eta) coordinates are usually per material: computed once, not once per gathered corner.
    c_side, c_r, offset = materialise((c_side, c_r, offset))
    return _corners(tab, (c_side, c_r, c_mu), dt, offset)


def _dielectric_2d(kind: str, alpha, eta, hc: bool):
    dt = _dtype(alpha, eta)
    z, outside, c_x, c_q, c_r = _dielectric_coords(alpha, eta, dt, hc)
    v_out = _bilinear(z[f"{kind}_avg_outside"], c_x, c_r, dt)
    v_in = _bilinear(z[f"{kind}_avg_inside"], c_q, c_r, dt)
    return jnp.where(outside, v_out, v_in)


def _dielectric_reflection_albedo(mu, alpha, eta, hc):
    return _dielectric_3d("E_R", mu, alpha, eta, hc)


_DIELECTRIC_ALBEDO = jvp_by_partials_per_flag("sss", "s", _dielectric_reflection_albedo)


def dielectric_albedo(mu, alpha, eta, height_correlated: bool = False):
    """E_R(mu): directional albedo of GGX reflection with exact dielectric Fresnel F(wo.h, eta).

    eta = n_t / n_i > 0 (eta < 1: seen from the denser side, with total internal reflection); any eta is covered
    (eta -> inf or 0 tends to ggx_albedo).  This is E[f_R] of the spec's albedo scaling.
    """
    return _DIELECTRIC_ALBEDO[bool(height_correlated)](mu, alpha, eta)


def dielectric_average_albedo(alpha, eta, height_correlated: bool = False):
    """2 int_0^1 dielectric_albedo(mu) mu dmu."""
    return _dielectric_2d("E_R", alpha, eta, bool(height_correlated))


def dielectric_transmission_albedo(mu, alpha, eta, height_correlated: bool = False):
    """E_T(mu): view-side albedo of ggx_transmission(adjoint=True) * (1 - F), i.e. E_vndf[(1 - F) G2 / G1(wo)]."""
    return _dielectric_3d("E_T", mu, alpha, eta, bool(height_correlated))


def dielectric_average_transmission_albedo(alpha, eta, height_correlated: bool = False):
    """2 int_0^1 dielectric_transmission_albedo(mu) mu dmu."""
    return _dielectric_2d("E_T", alpha, eta, bool(height_correlated))


# ----------------------------------------------------------------------------------------------------------------
# Compensation lobes
# ----------------------------------------------------------------------------------------------------------------


def _kc_value(ec_o, ec_i, ec_avg, mu_i):
    """min(ec_o ec_i / ec_avg, 1/mu_i) mu_i / pi, for mu_i > 0 (0 otherwise)."""
    t = ec_o * ec_i * mu_i / jnp.maximum(ec_avg, _EC_AVG_FLOOR)
    return jnp.where(mu_i > 0.0, jnp.minimum(t, 1.0), 0.0) * _INV_PI


def ggx_energy_compensation(mu_o, mu_i, alpha, height_correlated: bool = False):
    """Kulla-Conty compensation value (f_ms |cos_i|) for GGX with F = 1:

    min((1 - E(mu_o)) (1 - E(mu_i)) / (1 - E_avg), 1/mu_i) mu_i / pi; 0 unless mu_o > 0 and mu_i > 0.
    Its integral over wi is 1 - E(mu_o) (up to Adobe's clamp, which only acts at grazing mu_i for low roughness).
    """
    ec_o = ggx_energy_complement(mu_o, alpha, height_correlated)
    ec_i = ggx_energy_complement(mu_i, alpha, height_correlated)
    ec_avg = ggx_average_energy_complement(alpha, height_correlated)
    mu_i = jnp.asarray(mu_i)
    fade = ms_fade(_r_of_alpha(jnp.asarray(alpha)))
    return jnp.where(jnp.asarray(mu_o) > 0.0, fade * _kc_value(ec_o, ec_i, ec_avg, mu_i), 0.0)


#: Roughness range over which the compensation lobe fades in (C1 smoothstep, 0 below, 1 above).
MS_FADE_ROUGHNESS = (0.03, 0.05)


def ms_fade(roughness):
    """Fade-in factor of the compensation lobe with roughness (see :data:`MS_FADE_ROUGHNESS`).

    Below roughness ~0.05 the lobe carries under 5e-5 of the energy (1 - E_avg), but the ratio
    Ec(mu_o) Ec(mu_i) / Ec_avg divides two table interpolations by a tiny average: at grazing pairs the
    64-node mu axis overestimates Ec (it falls from 1 at mu = 0 within mu ~ alpha, far below one cell), and
    the lobe saturates at its clamp, 1/pi, where the true lobe is ~0.  A gold sphere at roughness 0.02 then
    glows at the silhouette.  Adobe's openpbr-bsdf switches the lobe off below roughness 0.04; the fade does
    the same while keeping the BSDF and its derivatives continuous in roughness.
    """
    lo, hi = MS_FADE_ROUGHNESS
    t = jnp.clip((roughness - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _ggx_ms_compensation(wo, wi, alpha, f_avg_rgb, hc):
    c = ggx_energy_compensation(wo[..., 2], wi[..., 2], alpha, hc)
    return (f_avg_rgb * f_avg_rgb) * c[..., None]


_GGX_MS_COMPENSATION = jvp_by_partials_per_flag("nnsc", "c", _ggx_ms_compensation)


def ggx_ms_compensation(wo, wi, alpha, f_avg_rgb, height_correlated: bool = False):
    """Multiple-scattering compensation of a microfacet reflection lobe: RGB value (..., 3).

    = f_avg_rgb^2 * ggx_energy_compensation(wo_z, wi_z, alpha) (Adobe's metal scale; Kulla-Conty's exact coloured
    factor F_avg^2 E_avg / (1 - F_avg (1 - E_avg)) is *not* used, to agree with the reference).  alpha is the
    isotropic alpha.  White (f_avg = 1) lobes conserve energy: E + E_ms = 1.
    """
    return _GGX_MS_COMPENSATION[bool(height_correlated)](wo, wi, alpha, f_avg_rgb)


def metal_reflection(wo, wi, alpha_t, alpha_b, f0_rgb, specular_color, specular_weight, multiple_scattering=True,
                     height_correlated: bool = False):
    """Complete OpenPBR metal lobe value (..., 3): F82-tint GGX single scattering + compensation lobe.

    value = specular_weight * [ F82(cos_d) D G2 / (4 wo_z) + F_avg^2 f_ms(wo, wi, alpha_iso) ],
    f0_rgb = base_weight * base_color; the aggregate multiplies by base_metalness.
    """
    ss, cos_d = ggx_reflection(wo, wi, alpha_t, alpha_b, height_correlated)
    f = metal_fresnel(cos_d, f0_rgb, specular_color, specular_weight)
    value = f * ss[..., None]
    if multiple_scattering:
        f_avg = metal_average_fresnel(f0_rgb, specular_color)
        w = jnp.asarray(specular_weight)[..., None]
        value = value + w * ggx_ms_compensation(wo, wi, isotropic_alpha(alpha_t, alpha_b), f_avg, height_correlated)
    return value


def dielectric_diffuse_compensation(mu_o, mu_i, alpha, eta, height_correlated: bool = False):
    """Albedo-scaling factor of a diffuse lobe under a GGX dielectric interface (Adobe's form, reciprocal):

    (1 - E_R(mu_o)) (1 - E_R(mu_i)) / (1 - E_R_avg), E_R = dielectric_albedo (eta: specular_weight-modulated
    relative IOR).  Multiply the diffuse value by it.  Mean over the cosine-weighted hemisphere is 1 - E_R(mu_o).
    """
    ec_o = 1.0 - dielectric_albedo(mu_o, alpha, eta, height_correlated)
    ec_i = 1.0 - dielectric_albedo(mu_i, alpha, eta, height_correlated)
    ec_avg = jnp.maximum(1.0 - dielectric_average_albedo(alpha, eta, height_correlated), _EC_AVG_FLOOR)
    return ec_o * ec_i / ec_avg


def dielectric_ms_compensation(wo, wi, alpha, eta, height_correlated: bool = False):
    """Compensation lobe (scalar value f_ms |cos_i|) of a rough transmissive dielectric interface, wo_z > 0.

    Ec(mu; eta) = 1 - E_R - E_T.  Reflection (wi_z > 0):  ratio Ec(mu_o; eta) Ec(mu_i; eta) / Ec_avg(eta) mu_i/pi;
    transmission (wi_z < 0): (1 - ratio) Ec(mu_o; eta) Ec(|mu_i|; 1/eta) / Ec_avg(1/eta) |mu_i|/pi, with
    ratio = E_R_avg / (E_R_avg + E_T_avg) at (alpha, eta) and the clamp at 1/|mu_i|, following the structure of
    Adobe's DielectricMicrofacetMultipleScatteringLobe.  (Adobe tabulates its reflection ratio; our definition of
    the ratio is an assumption.)  eta = n_inside / n_outside for the viewer's side.
    """
    return _DIELECTRIC_MS_COMPENSATION[bool(height_correlated)](wo, wi, alpha, eta)


def _dielectric_ms_compensation(wo, wi, alpha, eta, hc):
    mu_o = wo[..., 2]
    mu_i = wi[..., 2]
    eta = jnp.asarray(eta)
    inv_eta = 1.0 / eta

    def ec(mu, e):
        return 1.0 - dielectric_albedo(mu, alpha, e, hc) - dielectric_transmission_albedo(mu, alpha, e, hc)

    def ec_avg(e):
        return 1.0 - dielectric_average_albedo(alpha, e, hc) - dielectric_average_transmission_albedo(alpha, e, hc)

    er = dielectric_average_albedo(alpha, eta, hc)
    et = dielectric_average_transmission_albedo(alpha, eta, hc)
    ratio = er / jnp.maximum(er + et, _EC_AVG_FLOOR)
    a_mu = jnp.abs(mu_i)
    ec_o = jnp.clip(ec(mu_o, eta), 0.0, 1.0)
    refl = ratio * _kc_value(ec_o, jnp.clip(ec(a_mu, eta), 0.0, 1.0), ec_avg(eta), a_mu)
    trans = (1.0 - ratio) * _kc_value(ec_o, jnp.clip(ec(a_mu, inv_eta), 0.0, 1.0), ec_avg(inv_eta), a_mu)
    return jnp.where(mu_o > 0.0, jnp.where(mu_i > 0.0, refl, jnp.where(mu_i < 0.0, trans, 0.0)), 0.0)


_DIELECTRIC_MS_COMPENSATION = jvp_by_partials_per_flag("nnss", "s", _dielectric_ms_compensation)
