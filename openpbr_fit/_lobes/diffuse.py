"""Energy-preserving Oren-Nayar (EON) diffuse lobe of OpenPBR 1.1.

The specification's "Glossy-diffuse" section defines the base diffuse BRDF as

    f_diffuse = f_FON + f_comp,

the Fujii (2012) form of Oren-Nayar plus the analytic, reciprocal energy compensation of
Portsmouth, Kutz & Hill, "EON: A practical energy-preserving rough diffuse BRDF",
arXiv:2410.18026 (2024) (JCGT 2025):

    f_FON(wi, wo) = rho/pi * A(r) * (1 + r * s/t),     A(r) = 1 / (1 + c1 r),
        s = wi.wo - mu_i mu_o,  t = max(mu_i, mu_o) if s > 0 else 1,
    f_comp(wi, wo) = rho_ms/pi * (1 - E_F(mu_i)) (1 - E_F(mu_o)) / (1 - <E_F>),
    rho_ms = rho^2 <E_F> / (1 - rho (1 - <E_F>)),
    <E_F>  = A(r) (1 + c2 r),     c1 = 1/2 - 2/(3 pi),   c2 = 2/3 - 28/(15 pi),

with E_F the directional albedo of f_FON at white rho, for which the paper gives the cheap
approximation (its Listing 1, "E_FON_approx"; the same four published coefficients are used by
Adobe's openpbr-bsdf, impl/openpbr_diffuse_lobe.h, ``openpbr_E_FON_approx``)

    E_F(mu) ~= (1 + r G(mu)) / (1 + c1 r),
    G(mu)  = m (g1 + m (g2 + m (g3 + m g4))),  m = 1 - mu,
    g1..g4 = 0.0571085289, 0.491881867, -0.332181442, 0.0714429953.

Note: the specification's displayed formula for rho_ms carries an extra 1/pi and an explicit
1/(1 - <E>) factor folded into rho_ms; we follow the paper / reference code, whose white-furnace
result is exactly 1 (checked numerically in tests/test_lobes_diffuse_fuzz.py).

Roughness 0 reduces to Lambert exactly: the compensation term is written in the factored form
(1 - E_F(mu)) = r (c1 - G(mu)) / (1 + c1 r) and 1 - <E_F> = r (c1 - c2) / (1 + c1 r), so that

    (1 - E_F(mu_i)) (1 - E_F(mu_o)) / (1 - <E_F>) = r (c1 - G_i)(c1 - G_o) / ((1 + c1 r)(c1 - c2)),

which is 0 at r = 0 with no 0/0.  (c1 - G) is clamped at 0: the fitted G exceeds c1 by 5e-4 at
exact grazing, where the reference code clamps similarly.

Directions are in the local shading frame (n = +z); "value" means f * |cos theta_i|.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from ._safe import dot, jvp_by_partials

__all__ = ["eon_diffuse", "eon_albedo", "fon_albedo"]

# Published constants (Portsmouth, Kutz & Hill 2024, arXiv:2410.18026, Listing 1).
_C1 = 0.5 - 2.0 / (3.0 * math.pi)  # FON A-coefficient constant
_C2 = 2.0 / 3.0 - 28.0 / (15.0 * math.pi)  # constant of the FON average albedo
_G1 = 0.0571085289
_G2 = 0.491881867
_G3 = -0.332181442
_G4 = 0.0714429953
_INV_PI = 1.0 / math.pi


def _g_over_pi(mu):
    """The paper's polynomial fit G(mu) (= G_exact(mu)/pi) in m = 1 - mu."""
    m = 1.0 - mu
    return m * (_G1 + m * (_G2 + m * (_G3 + m * _G4)))


def _one_minus_fon_albedo(mu, roughness):
    """1 - E_F(mu) of white FON, factored so that it is exactly r * (...) (>= 0)."""
    return roughness * jnp.maximum(_C1 - _g_over_pi(mu), 0.0) / (1.0 + _C1 * roughness)


def fon_albedo(mu, roughness):
    """Directional albedo E_F(mu) of the white FON single-scattering term (paper's approximation)."""
    mu = jnp.clip(mu, 0.0, 1.0)
    return 1.0 - _one_minus_fon_albedo(mu, roughness)


def _average_fon_albedo(roughness):
    """<E_F> = A(r) (1 + c2 r): cosine-weighted average of the white FON albedo (exact)."""
    return (1.0 + _C2 * roughness) / (1.0 + _C1 * roughness)


def _rho_ms(albedo_rgb, roughness):
    """Multiple-scattering albedo factor rho^2 <E_F> / (1 - rho (1 - <E_F>)), RGB."""
    avg = _average_fon_albedo(roughness)[..., None]
    # 1 - <E_F> written as r (c1 - c2)/(1 + c1 r) keeps the denominator >= <E_F> > 0.8.
    one_minus_avg = (roughness * (_C1 - _C2) / (1.0 + _C1 * roughness))[..., None]
    return albedo_rgb * albedo_rgb * avg / (1.0 - albedo_rgb * one_minus_avg)


@jvp_by_partials("nncs", "c")
def eon_diffuse(wo, wi, albedo_rgb, roughness):
    """EON diffuse BRDF value f * |wi.z| (RGB).

    Args:
      wo: (..., 3) unit view direction (surface -> viewer), local frame.
      wi: (..., 3) unit light direction (surface -> light), local frame.
      albedo_rgb: (..., 3) the EON rho parameter (OpenPBR: base_weight * base_color).
      roughness: (...) base_diffuse_roughness in [0, 1].

    Returns:
      (..., 3) f_EON(wo, wi) * wi.z; 0 when wo.z <= 0 or wi.z <= 0. Roughness 0 gives exactly
      albedo/pi * wi.z (Lambert).
    """
    roughness = jnp.asarray(roughness)
    mu_o_raw = wo[..., 2]
    mu_i_raw = wi[..., 2]
    upper = (mu_o_raw > 0.0) & (mu_i_raw > 0.0)
    mu_o = jnp.clip(mu_o_raw, 0.0, 1.0)
    mu_i = jnp.clip(mu_i_raw, 0.0, 1.0)

    # Fujii single scattering: s/t with t = max(mu_i, mu_o) where s > 0 (else t = 1).
    s = dot(wi, wo) - mu_i * mu_o
    t = jnp.maximum(jnp.maximum(mu_i, mu_o), 1e-12)
    s_over_t = jnp.where(s > 0.0, s / t, s)
    a_f = 1.0 / (1.0 + _C1 * roughness)
    f_ss = (a_f * (1.0 + roughness * s_over_t))[..., None] * _INV_PI * albedo_rgb

    # Analytic energy compensation (reciprocal), in the factored form described above.
    comp = (
        roughness
        * jnp.maximum(_C1 - _g_over_pi(mu_i), 0.0)
        * jnp.maximum(_C1 - _g_over_pi(mu_o), 0.0)
        / ((1.0 + _C1 * roughness) * (_C1 - _C2))
    )
    f_ms = _rho_ms(albedo_rgb, roughness) * (_INV_PI * comp)[..., None]

    value = (f_ss + f_ms) * mu_i[..., None]
    return jnp.where(upper[..., None], value, 0.0)


def eon_albedo(mu, albedo_rgb, roughness):
    """Directional albedo of the EON lobe for view cosine mu (RGB).

    E_EON(mu) = rho E_F(mu) + rho_ms (1 - E_F(mu))  (Portsmouth et al. 2024), using the paper's
    approximation of E_F. With rho = 1 this is exactly 1 (energy preserving); at roughness 0 it
    is rho.
    """
    roughness = jnp.asarray(roughness)
    mu = jnp.clip(mu, 0.0, 1.0)
    one_minus_e = _one_minus_fon_albedo(mu, roughness)[..., None]
    return albedo_rgb * (1.0 - one_minus_e) + _rho_ms(albedo_rgb, roughness) * one_minus_e
