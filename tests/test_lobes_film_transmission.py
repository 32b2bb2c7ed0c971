"""Tests of openpbr_fit._lobes.thin_film and openpbr_fit._lobes.transmission.

Independent checks: an Abeles characteristic-matrix thin-film solver in numpy complex arithmetic (s and p),
closed forms (film index-matched to either side, Gulbrandsen's normal-incidence identity, Cauchy/Abbe
relations, geometric series of the thin sheet), generalised reciprocity and hemispherical quadrature of the rough
dielectric, and reference values of Adobe's openpbr-bsdf (tests/data/reference_thin_film.npz, rows copied from
/work/shared/reference/bsdf_eval_public.npz).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit._lobes.albedo import dielectric_ms_compensation
from openpbr_fit._lobes.diffuse import eon_albedo
from openpbr_fit._lobes.fresnel import fresnel_dielectric, metal_fresnel
from openpbr_fit._lobes.microfacet import alpha_from_roughness, ggx_reflection
from openpbr_fit._lobes.thin_film import (
    WAVELENGTHS_NM,
    gulbrandsen_complex_ior,
    thin_film_conductor,
    thin_film_dielectric,
    thin_film_presence,
)
from openpbr_fit._lobes.transmission import (
    FRAUNHOFER_C_NM,
    FRAUNHOFER_D_NM,
    FRAUNHOFER_F_NM,
    cauchy_ior,
    diffuse_transmission,
    dispersion_iors,
    mirror_z,
    rough_dielectric_transmission,
    thin_walled_fresnel,
    thin_walled_specular_transmission,
    thin_walled_subsurface_albedos,
    thin_walled_transmittance,
)

DATA = Path(__file__).parent / "data" / "reference_thin_film.npz"

# jit once per module (fixed shapes below)
_tf_diel = jax.jit(thin_film_dielectric)
_tf_cond = jax.jit(thin_film_conductor)


# ----------------------------------------------------------------------------------------------
# independent thin-film solver: Abeles characteristic matrix (Macleod, "Thin-Film Optical Filters")
# ----------------------------------------------------------------------------------------------


def _abeles(cos1, n1, n2, d_nm, n3, lam_nm):
    """(R, T) unpolarised of ambient n1 | film n2 (thickness d) | substrate n3 (complex, N = n - ik convention)."""
    n1 = complex(n1)
    n2 = complex(n2)
    n3 = complex(n3)
    s1 = math.sqrt(max(0.0, 1.0 - cos1 * cos1))
    kx = n1 * s1  # conserved n sin(theta)

    def cos_in(n):
        c = np.sqrt(1.0 - (kx / n) ** 2 + 0j)
        # physical root for N = n - ik: Im(N cos) <= 0 (decaying), Re(N cos) >= 0
        if (n * c).imag > 0.0 or ((n * c).imag == 0.0 and (n * c).real < 0.0):
            c = -c
        return c

    c1, c2, c3 = complex(cos1), cos_in(n2), cos_in(n3)
    delta = 2.0 * math.pi * n2 * d_nm * c2 / lam_nm
    out_r, out_t = [], []
    for pol in ("s", "p"):
        if pol == "s":
            y1, y2, y3 = n1 * c1, n2 * c2, n3 * c3
        else:
            y1, y2, y3 = n1 / c1, n2 / c2, n3 / c3
        m = np.array([[np.cos(delta), 1j * np.sin(delta) / y2], [1j * y2 * np.sin(delta), np.cos(delta)]])
        b, c = m @ np.array([1.0, y3])
        r = (y1 * b - c) / (y1 * b + c)
        t = 4.0 * y1.real * y3.real / abs(y1 * b + c) ** 2
        out_r.append(abs(r) ** 2)
        out_t.append(t)
    return 0.5 * sum(out_r), 0.5 * sum(out_t)


def _gulbrandsen_np(f0, g):
    r = min(max(f0, 0.0), 0.99)
    n_min = (1 - r) / (1 + r)
    n_max = (1 + math.sqrt(r)) / (1 - math.sqrt(r))
    n = g * n_min + (1 - g) * n_max
    k2 = ((n + 1) ** 2 * r - (n - 1) ** 2) / (1 - r)
    return n, math.sqrt(max(k2, 0.0))


COS = np.array([1.0, 0.85, 0.6, 0.35, 0.12, 0.02])


@pytest.mark.parametrize(
    "film_ior,thickness_um,base_ior",
    [(1.4, 0.5, 1.5), (1.8, 0.2, 1.5), (1.3, 0.8, 2.4), (2.2, 0.35, 1.3), (1.2, 1.7, 1.0)],
)
def test_dielectric_film_matches_characteristic_matrix_and_conserves_energy(film_ior, thickness_um, base_ior):
    with jax.enable_x64(True):
        got = np.asarray(_tf_diel(jnp.asarray(COS), film_ior, thickness_um, base_ior))
    for k, c in enumerate(COS):
        for ch, lam in enumerate(WAVELENGTHS_NM):
            r_ref, t_ref = _abeles(float(c), 1.0, film_ior, thickness_um * 1000.0, base_ior, lam)
            assert abs(r_ref + t_ref - 1.0) < 1e-9  # the brute-force solver itself
            assert got[k, ch] == pytest.approx(r_ref, abs=1e-9)
            # energy: our R plus the independent T
            assert got[k, ch] + t_ref == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("f0,f82,film_ior,thickness_um", [(0.8, 1.0, 1.5, 0.2), (0.95, 0.6, 1.4, 0.5), (0.3, 0.9, 2.0, 0.8)])
def test_conductor_film_matches_characteristic_matrix(f0, f82, film_ior, thickness_um):
    n, k = _gulbrandsen_np(f0, f82)
    with jax.enable_x64(True):
        got = np.asarray(
            _tf_cond(jnp.asarray(COS), film_ior, thickness_um, jnp.full((3,), f0), jnp.full((3,), f82))
        )
    for i, c in enumerate(COS):
        for ch, lam in enumerate(WAVELENGTHS_NM):
            r_ref, _ = _abeles(float(c), 1.0, film_ior, thickness_um * 1000.0, complex(n, -k), lam)
            assert got[i, ch] == pytest.approx(r_ref, abs=1e-9)


def test_film_tir_at_base_matches_characteristic_matrix():
    # base IOR below the film's: total internal reflection at the base (complex r23) at grazing angles
    with jax.enable_x64(True):
        got = np.asarray(_tf_diel(jnp.asarray(COS), 2.0, 0.4, 1.2))
    for i, c in enumerate(COS):
        for ch, lam in enumerate(WAVELENGTHS_NM):
            r_ref, _ = _abeles(float(c), 1.0, 2.0, 400.0, 1.2, lam)
            assert got[i, ch] == pytest.approx(r_ref, abs=1e-9)


def test_gulbrandsen_reproduces_f0_at_normal_incidence():
    for g in (0.0, 0.5, 1.0):
        with jax.enable_x64(True):
            f0 = jnp.asarray([0.0, 0.04, 0.3, 0.6, 0.9, 0.98], dtype=jnp.float64)
            n, k = gulbrandsen_complex_ior(f0, jnp.full_like(f0, g))
            r = ((n - 1) ** 2 + k**2) / ((n + 1) ** 2 + k**2)
            np.testing.assert_allclose(np.asarray(r), np.asarray(f0), atol=1e-12)


def test_thickness_zero_and_fade_equal_plain_fresnel():
    c = jnp.linspace(0.0, 1.0, 11)
    f = np.asarray(fresnel_dielectric(c, 1.5))
    r0 = np.asarray(_tf_diel(c, 1.8, 0.0, 1.5))
    np.testing.assert_allclose(r0, np.broadcast_to(f[:, None], r0.shape), rtol=1e-6, atol=1e-7)
    # far below the 30 nm fade the film is invisible
    r_tiny = np.asarray(_tf_diel(c, 1.8, 1e-4, 1.5))
    np.testing.assert_allclose(r_tiny, np.broadcast_to(f[:, None], r0.shape), atol=1e-5)
    f0, f82 = jnp.asarray([0.8, 0.6, 0.3]), jnp.asarray([1.0, 0.9, 0.7])
    m0 = np.asarray(_tf_cond(c, 1.5, 0.0, f0, f82))
    # film-free part = the metal lobe's own Fresnel: F82-tint with target specular_color * F_Schlick(1/7)
    np.testing.assert_allclose(m0, np.asarray(metal_fresnel(c, f0, f82, 1.0)), rtol=1e-6, atol=1e-7)
    schlick = f0 + (1.0 - f0) * (1.0 - c[:, None]) ** 5
    target = f82 * (f0 + (1.0 - f0) * (6.0 / 7.0) ** 5)
    np.testing.assert_allclose(np.asarray(_tf_cond(jnp.asarray([1.0 / 7.0]), 1.5, 0.0, f0, f82))[0], target,
                               rtol=1e-5)  # the F82 target is met at mu = 1/7
    # with specular_color = 1 the film-free metal is plain Schlick (spec "Metal")
    np.testing.assert_allclose(np.asarray(_tf_cond(c, 1.5, 0.0, f0, jnp.ones(3))), schlick, rtol=1e-5, atol=1e-6)
    # presence: smoothstep(0, 30 nm)
    np.testing.assert_allclose(np.asarray(thin_film_presence(jnp.asarray([0.0, 0.015, 0.03, 0.5]))), [0, 0.5, 1, 1])
    # half-way through the fade: the mean of plain Fresnel and the (30+ nm style) Airy value at 15 nm
    with jax.enable_x64(True):
        r15 = np.asarray(_tf_diel(jnp.asarray(COS), 1.8, 0.015, 1.5))
        plain_all = np.asarray(fresnel_dielectric(jnp.asarray(COS), 1.5))
    for i, cc in enumerate(COS):
        for ch, lam in enumerate(WAVELENGTHS_NM):
            airy, _ = _abeles(float(cc), 1.0, 1.8, 15.0, 1.5, lam)
            plain = float(plain_all[i])
            assert r15[i, ch] == pytest.approx(0.5 * (airy + plain), abs=1e-9)


@pytest.mark.parametrize("thickness_um", [0.1, 0.5, 2.0])
def test_index_matched_film_is_invisible(thickness_um):
    with jax.enable_x64(True):
        c = jnp.linspace(0.0, 1.0, 21, dtype=jnp.float64)
        # film_ior == base_ior: plain Fresnel of the base
        np.testing.assert_allclose(
            np.asarray(_tf_diel(c, 1.5, thickness_um, 1.5)),
            np.broadcast_to(np.asarray(fresnel_dielectric(c, 1.5))[:, None], (21, 3)),
            atol=1e-12,
        )
        # film_ior == outside_ior: plain Fresnel of the base too
        np.testing.assert_allclose(
            np.asarray(_tf_diel(c, 1.0, thickness_um, 1.5)),
            np.broadcast_to(np.asarray(fresnel_dielectric(c, 1.5))[:, None], (21, 3)),
            atol=1e-12,
        )


def test_dielectric_film_reflectance_in_unit_interval():
    rng = np.random.default_rng(3)
    n = 4096
    c = jnp.asarray(rng.uniform(0.0, 1.0, n))
    film = jnp.asarray(rng.uniform(0.5, 3.0, n))
    thick = jnp.asarray(rng.uniform(0.0, 3.0, n))
    base = jnp.asarray(rng.uniform(0.5, 3.0, (n, 3)))
    outside = jnp.asarray(rng.uniform(1.0, 2.0, n))
    r = np.asarray(jax.jit(thin_film_dielectric)(c, film, thick, base, outside))
    assert np.all(np.isfinite(r)) and r.min() >= 0.0 and r.max() <= 1.0
    # TIR at the outer interface (film_ior < outside_ior) -> 1
    r_tir = np.asarray(_tf_diel(jnp.asarray([0.05, 0.2]), 0.7, 0.5, 1.5))
    np.testing.assert_array_equal(r_tir, 1.0)


def _reference():
    ref = np.load(DATA)
    names = [str(s) for s in ref["material_names"]]
    pn = [str(s) for s in ref["param_names"]]
    return ref, names, pn


def test_thin_film_against_adobe_reference():
    """Single-scattering GGX x film Fresnel vs the reference values of the iso_thinfilm_* materials.

    The reference also contains grey additive lobes the film does not colour (metal multiple scattering; the dark
    diffuse base under the dielectric), so only pairs where the single-scattering value exceeds 10 are compared, and
    separately the residual's colour (deviation from grey), which isolates the interference.
    Measured (float64, pairs with value > 10): median relative error 5e-5 (metal) and 6e-4..1.5e-3 (dielectric: its
    diffuse base), max 1.6e-3 / 2.9e-2; the non-grey part of the residual is < 5e-5 of the value.
    """
    ref, names, pn = _reference()
    with jax.enable_x64(True):
        for m, name in enumerate(names):
            if not name.startswith("iso_thinfilm"):
                continue
            p = dict(zip(pn, ref["params"][m]))
            wo, wi, val = ref["wo"][m], ref["wi"][m], ref["value"][m]
            at, ab = alpha_from_roughness(p["specular_roughness"], p["specular_roughness_anisotropy"])
            v, cos_d = ggx_reflection(jnp.asarray(wo), jnp.asarray(wi), at, ab)
            if p["base_metalness"] == 1.0:
                f0 = np.array([p["base_color.r"], p["base_color.g"], p["base_color.b"]]) * p["base_weight"]
                sc = np.array([p["specular_color.r"], p["specular_color.g"], p["specular_color.b"]])
                fr = thin_film_conductor(cos_d, p["thin_film_ior"], p["thin_film_thickness"], f0, sc)
                med_tol, max_tol = 2e-4, 3e-2
            else:
                fr = thin_film_dielectric(cos_d, p["thin_film_ior"], p["thin_film_thickness"], p["specular_ior"])
                med_tol, max_tol = 3e-3, 5e-2
            ours = np.asarray(v)[:, None] * np.asarray(fr)
            sel = np.asarray(v) > 10.0  # near the specular peak (peak D ~ 200 at roughness 0.2)
            assert sel.sum() > 30
            rel = np.abs(ours[sel] - val[sel]) / val[sel]
            assert np.median(rel) < med_tol, (name, np.median(rel))
            assert rel.max() < max_tol, (name, rel.max())
            resid = val[sel] - ours[sel]
            chroma = np.abs(resid - resid.mean(axis=1, keepdims=True)) / val[sel]
            assert chroma.max() < 3e-3, (name, chroma.max())
            # the film really changes the colour here: plain Fresnel would fail the chroma test
            assert np.ptp(np.asarray(fr)[sel], axis=1).max() > 0.02


# ----------------------------------------------------------------------------------------------
# dispersion
# ----------------------------------------------------------------------------------------------


def test_dispersion_iors():
    with jax.enable_x64(True):
        ior = jnp.asarray([1.33, 1.5, 1.52, 2.4])
        scale = jnp.asarray([1.0, 0.5, 1.0, 0.3])
        abbe = jnp.asarray([55.78, 20.0, 64.0, 9.0])
        n_d = cauchy_ior(ior, scale, abbe, FRAUNHOFER_D_NM)
        np.testing.assert_allclose(np.asarray(n_d), np.asarray(ior), rtol=1e-14)
        n_f = cauchy_ior(ior, scale, abbe, FRAUNHOFER_F_NM)
        n_c = cauchy_ior(ior, scale, abbe, FRAUNHOFER_C_NM)
        np.testing.assert_allclose(np.asarray((n_d - 1) / (n_f - n_c)), np.asarray(abbe / scale), rtol=1e-12)
        rgb = np.asarray(dispersion_iors(ior, scale, abbe))
        assert rgb.shape == (4, 3)
        assert np.all(rgb[:, 0] < np.asarray(ior)) and np.all(rgb[:, 2] > rgb[:, 1])
        # closed form at 540 nm (green): n_d + (n_d - 1) / V_d * (540^-2 - 587.6^-2) / (486.1^-2 - 656.3^-2)
        k = (540.0**-2 - 587.6**-2) / (486.1**-2 - 656.3**-2)
        np.testing.assert_allclose(rgb[:, 1], np.asarray(ior + (ior - 1) * scale / abbe * k), rtol=1e-12)
        # no dispersion: scale 0, or Abbe number 0 (Adobe's convention)
        np.testing.assert_array_equal(np.asarray(dispersion_iors(1.5, 0.0, 20.0)), [1.5, 1.5, 1.5])
        np.testing.assert_array_equal(np.asarray(dispersion_iors(1.5, 1.0, 0.0)), [1.5, 1.5, 1.5])
        # IOR below 1 (seen from the dense side) disperses as the reciprocal
        np.testing.assert_allclose(
            np.asarray(dispersion_iors(1.0 / 1.5, 1.0, 20.0)), 1.0 / np.asarray(dispersion_iors(1.5, 1.0, 20.0))
        )


# ----------------------------------------------------------------------------------------------
# rough dielectric transmission
# ----------------------------------------------------------------------------------------------


def _sph(theta, phi):
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def test_rough_transmission_generalised_reciprocity():
    rng = np.random.default_rng(7)
    n = 512
    wo = _sph(np.arccos(rng.uniform(0.05, 1.0, n)), rng.uniform(0, 2 * np.pi, n))
    wi = _sph(np.pi - np.arccos(rng.uniform(0.05, 1.0, n)), rng.uniform(0, 2 * np.pi, n))
    with jax.enable_x64(True):
        for eta in (1.5, 1.0 / 1.33, 2.4):
            at, ab = alpha_from_roughness(0.5, 0.4)
            fwd = np.asarray(rough_dielectric_transmission(jnp.asarray(wo), jnp.asarray(wi), at, ab, eta))
            # swapped roles (mirrored through the surface so the new view is above): eta -> 1 / eta
            bwd = np.asarray(
                rough_dielectric_transmission(jnp.asarray(mirror_z(wi)), jnp.asarray(mirror_z(wo)), at, ab, 1.0 / eta)
            )
            f_fwd = fwd / np.abs(wi[:, 2])  # f(wo -> wi), light in the medium of index eta (wo side: 1)
            f_bwd = bwd / np.abs(wo[:, 2])
            assert np.count_nonzero(f_fwd) > 50
            np.testing.assert_allclose(f_fwd / eta**2, f_bwd, rtol=1e-9, atol=1e-12)


_NT, _NP = 360, 360


def _sphere_grid():
    # midpoint rule in (cos theta, phi) on each hemisphere, finer near the pole
    u = (np.arange(_NT) + 0.5) / _NT
    mu = 1.0 - u * u  # dmu = 2u du
    w_mu = 2.0 * u / _NT
    phi = (np.arange(_NP) + 0.5) / _NP * 2 * np.pi
    mu_g, phi_g = np.meshgrid(mu, phi, indexing="ij")
    st = np.sqrt(1 - mu_g**2)
    up = np.stack([st * np.cos(phi_g), st * np.sin(phi_g), mu_g], -1).reshape(-1, 3)
    w = (np.broadcast_to(w_mu[:, None], mu_g.shape) * (2 * np.pi / _NP)).reshape(-1)
    return up, w


@pytest.fixture(scope="module")
def sphere_grid():
    return _sphere_grid()


def _albedo_reflect_transmit(wo, alpha, eta, up, w):
    wo_b = jnp.broadcast_to(jnp.asarray(wo), up.shape)
    at = ab = alpha
    v_r, cd = ggx_reflection(wo_b, jnp.asarray(up), at, ab)
    refl = float(jnp.sum(v_r * fresnel_dielectric(cd, eta) * w))
    trans = float(jnp.sum(rough_dielectric_transmission(wo_b, jnp.asarray(mirror_z(up)), at, ab, eta) * w))
    return refl, trans


@pytest.mark.parametrize("eta", [1.5, 1.0 / 1.5])
def test_rough_dielectric_energy(sphere_grid, eta):
    up, w = sphere_grid
    with jax.enable_x64(True):
        # lower bounds: single-scattering loss (larger for rough surfaces and, seen from the dense side, past the
        # critical angle where the light stays in the medium after many TIR-like bounces)
        for roughness, lo in ((0.3, 0.97 if eta > 1 else 0.95), (0.6, 0.85 if eta > 1 else 0.65)):
            alpha = float(alpha_from_roughness(roughness)[0])
            for theta_o in (0.0, 0.6, 1.1):
                wo = np.array([np.sin(theta_o), 0.0, np.cos(theta_o)])
                refl, trans = _albedo_reflect_transmit(wo, alpha, eta, up, w)
                total = refl + trans
                assert lo < total <= 1.0 + 2e-3, (roughness, theta_o, refl, trans)
                below_critical = eta > 1 or math.sin(theta_o) < eta
                if roughness == 0.3:
                    assert (trans > 0.3) if below_critical else (trans < 0.1)


@pytest.mark.parametrize("height_correlated", [False, True], ids=["separable", "height_correlated"])
def test_rough_dielectric_with_its_compensation_conserves_energy(sphere_grid, height_correlated):
    """White furnace of a clear rough interface seen from either side: reflection + transmission + the
    compensation lobe of albedo.dielectric_ms_compensation integrate to 1 (+- 1 %) with either masking form,
    so the tables of each form match its lobes (the other form's tables miss by up to 2 % here)."""
    up, w = sphere_grid
    hc = height_correlated
    with jax.enable_x64(True):
        upj, down, wj = jnp.asarray(up), jnp.asarray(mirror_z(up)), jnp.asarray(w)

        @jax.jit
        def total(theta_o, eta, a):
            wo = jnp.broadcast_to(jnp.stack([jnp.sin(theta_o), 0.0 * theta_o, jnp.cos(theta_o)]), up.shape)
            v_r, cd = ggx_reflection(wo, upj, a, a, hc)
            refl = jnp.sum(v_r * fresnel_dielectric(cd, eta) * wj)
            trans = jnp.sum(rough_dielectric_transmission(wo, down, a, a, eta, hc) * wj)
            ms = jnp.sum((dielectric_ms_compensation(wo, upj, a, eta, hc)
                          + dielectric_ms_compensation(wo, down, a, eta, hc)) * wj)
            return jnp.stack([refl, trans, ms])

        for eta in (1.5, 1.0 / 1.5):
            for roughness in (0.4, 0.8):
                a = float(alpha_from_roughness(roughness)[0])
                for theta_o in (0.2, 0.9):
                    parts = np.asarray(total(theta_o, eta, a))
                    assert abs(parts.sum() - 1.0) <= 0.01, (eta, roughness, theta_o, parts)


def test_rough_transmission_against_adobe_reference():
    """Refraction lobe of subsurface materials (untinted rough dielectric transmission in the reference).

    The reference adds a weak multiple-scattering transmission lobe; pairs with our value > 1 agree to ~0.5 %.
    """
    ref, names, pn = _reference()
    with jax.enable_x64(True):
        for name in ("ex_skin_i", "ex_snow"):
            m = names.index(name)
            p = dict(zip(pn, ref["params"][m]))
            wo, wi, val = ref["wo"][m, 236:], ref["wi"][m, 236:], ref["value"][m, 236:]
            at, ab = alpha_from_roughness(p["specular_roughness"], p["specular_roughness_anisotropy"])
            ours = np.asarray(rough_dielectric_transmission(jnp.asarray(wo), jnp.asarray(wi), at, ab, p["specular_ior"]))
            sel = ours > 1.0
            assert sel.sum() >= 4
            rel = np.abs(val[sel, 0] - ours[sel]) / val[sel, 0]
            assert rel.max() < 1e-2, (name, rel.max())


# ----------------------------------------------------------------------------------------------
# thin-walled variants
# ----------------------------------------------------------------------------------------------


def test_thin_walled_window_geometric_series():
    with jax.enable_x64(True):
        c = jnp.linspace(0.0, 1.0, 9, dtype=jnp.float64)
        for eta in (1.33, 1.5, 2.4):
            r = np.asarray(fresnel_dielectric(c, eta))
            # brute-force ladder of inter-reflections (non-absorbing): R + (1-R)^2 sum R^(2k+1), T = (1-R)^2 sum R^(2k)
            k = np.arange(200)
            r_series = r + (1 - r) ** 2 * np.sum(r[:, None] ** (2 * k + 1), axis=1)
            t_series = (1 - r) ** 2 * np.sum(r[:, None] ** (2 * k), axis=1)
            np.testing.assert_allclose(np.asarray(thin_walled_fresnel(c, eta)), r_series, atol=1e-12)
            t_white = np.asarray(thin_walled_transmittance(c, eta, jnp.ones((9, 3))))
            np.testing.assert_allclose(t_white, np.broadcast_to(t_series[:, None], (9, 3)), atol=1e-12)
            # absorption along the refracted path: tint^(1/cos_t)
            tint = jnp.asarray([0.5, 0.8, 1.0])
            t_col = np.asarray(thin_walled_transmittance(c, eta, jnp.broadcast_to(tint, (9, 3))))
            cos_t = np.sqrt(1 - (1 - np.asarray(c) ** 2) / eta**2)
            np.testing.assert_allclose(
                t_col, t_series[:, None] * np.asarray(tint)[None, :] ** (1 / cos_t[:, None]), rtol=1e-12
            )


def test_thin_walled_specular_transmission_is_mirrored_reflection(sphere_grid):
    up, w = sphere_grid
    with jax.enable_x64(True):
        at, ab = alpha_from_roughness(0.4, 0.5)
        wo = np.array([0.5, 0.2, np.sqrt(1 - 0.29)])
        wo_b = jnp.broadcast_to(jnp.asarray(wo), up.shape)
        low = jnp.asarray(mirror_z(up))
        t = np.asarray(thin_walled_specular_transmission(wo_b, low, at, ab))
        r = np.asarray(ggx_reflection(wo_b, jnp.asarray(up), at, ab)[0])
        np.testing.assert_allclose(t, r, rtol=1e-12)
        assert np.all(np.asarray(thin_walled_specular_transmission(wo_b, jnp.asarray(up), at, ab)) == 0.0)
        # peak straight through (wi = -wo), not in the mirror direction
        k = int(np.argmax(t))
        assert np.dot(np.asarray(low[k]), -wo) > 0.995
        # energy of the unit-albedo lobe = GGX directional albedo <= 1
        e = float(np.sum(t * w))
        assert 0.9 < e <= 1.0 + 2e-3


def test_thin_walled_subsurface_split_and_diffuse_transmission(sphere_grid):
    up, w = sphere_grid
    s = jnp.asarray([0.8, 0.5, 0.2])
    refl, trans = thin_walled_subsurface_albedos(s, 0.3)
    np.testing.assert_allclose(np.asarray(refl + trans), np.asarray(s), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(trans), np.asarray(s) * 0.65, rtol=1e-6)
    with jax.enable_x64(True):
        for roughness in (0.0, 0.7):
            wo = np.array([0.6, 0.0, 0.8])
            wo_b = jnp.broadcast_to(jnp.asarray(wo), up.shape)
            albedo = jnp.asarray([0.9, 0.5, 0.1])
            vt = np.asarray(diffuse_transmission(wo_b, jnp.asarray(mirror_z(up)), albedo, roughness))
            e = np.sum(vt * w[:, None], axis=0)
            np.testing.assert_allclose(e, np.asarray(eon_albedo(0.8, albedo, roughness)), rtol=2e-3)
            assert np.all(np.asarray(diffuse_transmission(wo_b, jnp.asarray(up), albedo, roughness)) == 0.0)


# ----------------------------------------------------------------------------------------------
# finiteness of values and derivatives at the edges of the domain, float32 and float64
# ----------------------------------------------------------------------------------------------

_FILM_EDGES = [
    # cos, film_ior, thickness_um, base_ior, outside_ior
    (0.0, 1.4, 0.5, 1.5, 1.0),
    (1.0, 1.4, 0.5, 1.5, 1.0),
    (0.0, 1.0, 0.0, 1.0, 1.0),
    (1.0, 1.0, 0.0, 1.0, 1.0),
    (0.5, 1.5, 3.0, 1.5, 1.0),
    (0.0, 1.5, 3.0, 1.5, 1.0),
    (0.3, 1.0, 0.2, 1.5, 1.0),
    (0.0, 0.7, 0.5, 1.5, 1.0),  # TIR at the outer interface
    (0.2, 2.0, 0.03, 1.2, 1.0),  # TIR at the base, end of the fade
    (0.5, 1.4, 1e-9, 1.5, 1.0),
    (0.4, 1.4, 0.5, 1.5, 1.4),  # film index-matched to the outside
]

_METAL_EDGES = [
    # cos, film_ior, thickness, f0, f82
    (0.0, 1.5, 0.5, 0.8, 1.0),
    (1.0, 1.5, 0.0, 0.0, 0.0),
    (0.5, 1.0, 3.0, 1.0, 1.0),
    (0.0, 1.0, 0.0, 0.99, 0.0),
    (1.0, 1.4, 3.0, 0.0, 1.0),
]


def _film_fn(x):
    return thin_film_dielectric(x[0], x[1], x[2], x[3], x[4])


def _metal_fn(x):
    return thin_film_conductor(x[0], x[1], x[2], jnp.full((3,), x[3]), jnp.full((3,), x[4]))


def _disp_fn(x):
    return dispersion_iors(x[0], x[1], x[2])


def _lobes_fn(x, o, i):
    at, ab = alpha_from_roughness(x[0], x[1])
    eta = x[2]
    col = jnp.stack([x[3], x[3], x[3]])
    return jnp.concatenate(
        [
            rough_dielectric_transmission(o, i, at, ab, eta)[None],
            thin_walled_specular_transmission(o, i, at, ab)[None],
            thin_walled_fresnel(o[2], eta)[None],
            thin_walled_transmittance(o[2], eta, col),
            diffuse_transmission(o, i, col, x[0]),
        ]
    )


def _all_derivs(fn):
    """jit(vmap) of value, jacfwd and grad of sum: one compile per dtype."""
    return jax.jit(
        jax.vmap(lambda *a: (fn(*a), jax.jacfwd(fn)(*a), jax.grad(lambda *b: jnp.sum(fn(*b)))(*a)))
    )


_FILM_D, _METAL_D, _DISP_D, _LOBES_D = (_all_derivs(f) for f in (_film_fn, _metal_fn, _disp_fn, _lobes_fn))


@pytest.mark.parametrize("x64", [False, True])
def test_values_and_derivatives_finite(x64):
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        for name, fn, edges in (("film", _FILM_D, _FILM_EDGES), ("metal", _METAL_D, _METAL_EDGES)):
            vals, jf, gr = fn(jnp.asarray(edges, dtype=dtype))
            for a in (vals, jf, gr):
                assert a.dtype == dtype
                assert np.all(np.isfinite(np.asarray(a))), (name, np.asarray(a))
            assert np.all(np.asarray(vals) >= 0.0) and np.all(np.asarray(vals) <= 1.0)

        dx = jnp.asarray([[1.5, 0.0, 20.0], [1.5, 1.0, 9.0], [1.0, 1.0, 20.0], [0.7, 0.5, 0.0], [3.0, 1.0, 91.0]], dtype)
        for a in _DISP_D(dx):
            assert a.dtype == dtype and np.all(np.isfinite(np.asarray(a)))

        # rough / thin-walled transmission at grazing, straight through, roughness 0 and 1, eta ~ 1, eta < 1
        s = math.sqrt(0.5)
        wo = np.asarray([[0, 0, 1], [1, 0, 0], [s, 0, s], [0, 0, 1], [s, 0, s]])
        wi = np.asarray([[0, 0, -1], [-1, 0, 0], [-s, 0, -s], [s, 0, -s], [0, 0, -1]])
        params = np.asarray(
            [[0.0, 0.0, 1.5, 0.0], [1.0, 1.0, 1.5, 1.0], [0.3, 0.0, 1.0001, 0.5], [0.5, 0.5, 1.0, 0.0],
             [0.0, 1.0, 1 / 1.5, 1.0]]
        )
        # every (parameter row, direction pair) combination in one batch
        pp = jnp.asarray(np.repeat(params, len(wo), axis=0), dtype)
        oo = jnp.asarray(np.tile(wo, (len(params), 1)), dtype)
        ii = jnp.asarray(np.tile(wi, (len(params), 1)), dtype)
        for a in _LOBES_D(pp, oo, ii):
            assert a.dtype == dtype and np.all(np.isfinite(np.asarray(a))), np.asarray(a)


def test_float32_cos_sin_accuracy_and_derivative():
    """The film's phase factor uses _safe.cos_sin (a float32 range reduction and polynomials): within
    2e-7 of float64 cos/sin over the phases a film can have (and far beyond), exact derivative rule."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from openpbr_fit._lobes._safe import cos_sin

    rng = np.random.default_rng(7)
    x32 = np.concatenate([np.linspace(-10.0, 10.0, 20001), rng.uniform(-1e5, 1e5, 200000),
                          np.arange(-64, 65) * (np.pi / 4)]).astype(np.float32)
    c, s = jax.jit(cos_sin)(jnp.asarray(x32))
    x64 = x32.astype(np.float64)  # the float32 argument, exactly
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(x64))) < 2e-7
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(x64))) < 2e-7
    # derivatives: d cos = -sin, d sin = cos
    dc = jax.vmap(jax.grad(lambda t: cos_sin(t)[0]))(jnp.asarray(x32[:2000]))
    ds = jax.vmap(jax.grad(lambda t: cos_sin(t)[1]))(jnp.asarray(x32[:2000]))
    np.testing.assert_allclose(np.asarray(dc), -np.asarray(s[:2000]), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(ds), np.asarray(c[:2000]), rtol=0, atol=1e-7)
    # huge arguments stay bounded and finite
    big = jax.jit(cos_sin)(jnp.asarray([1e9, -3e12, 3.4e38], jnp.float32))
    assert all(np.all(np.isfinite(np.asarray(v))) and np.all(np.abs(np.asarray(v)) <= 1.0 + 1e-6) for v in big)
    # float64 arguments use jnp.cos / jnp.sin exactly
    with jax.enable_x64(True):
        c64, s64 = cos_sin(jnp.asarray(x64[:1000]))
        np.testing.assert_array_equal(np.asarray(c64), np.cos(x64[:1000]))
