"""Tests of the specular lobe math: microfacet.py, fresnel.py, albedo.py (+ its tables).

Reference data: tests/data/reference_iso_specular.npz is a subset of /work/shared/reference/bsdf_eval_public.npz
(values computed by Adobe's openpbr-bsdf, see the note inside the file).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit._lobes import albedo as A
from openpbr_fit._lobes import fresnel as F
from openpbr_fit._lobes import microfacet as M
from openpbr_fit._lobes import tables as T

DATA = pathlib.Path(__file__).with_name("data") / "reference_iso_specular.npz"


@pytest.fixture(autouse=True, scope="module")
def _x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


def _sphere_grid(n_theta: int, n_phi: int, upper: bool = True):
    """Midpoint grid on the hemisphere in (cos theta, phi): directions (N, 3) and solid-angle weights (N,)."""
    mu = (np.arange(n_theta) + 0.5) / n_theta
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    MU, PHI = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - MU**2)
    w = np.stack([s * np.cos(PHI), s * np.sin(PHI), MU if upper else -MU], -1).reshape(-1, 3)
    dw = np.full(w.shape[0], (1.0 / n_theta) * (2 * np.pi / n_phi))
    return jnp.asarray(w), jnp.asarray(dw)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------------------ microfacet


@pytest.mark.parametrize("r,a", [(0.3, 0.0), (0.6, 0.0), (0.5, 0.7), (0.8, 0.95)])
def test_ndf_normalisation(r, a):
    at, ab = M.alpha_from_roughness(r, a)
    # integrate D(h) h_z over the hemisphere in slope-friendly coordinates: theta = atan(alpha * tan(u))
    n = 400
    u = (np.arange(n) + 0.5) / n * (np.pi / 2)
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    U, PHI = np.meshgrid(u, phi, indexing="ij")
    am = float(max(at, ab))
    th = np.arctan(am * np.tan(U))
    dth = am / np.cos(U) ** 2 / (1 + (am * np.tan(U)) ** 2) * (np.pi / 2 / n)
    h = np.stack([np.sin(th) * np.cos(PHI), np.sin(th) * np.sin(PHI), np.cos(th)], -1)
    dw = np.sin(th) * dth * (2 * np.pi / (2 * n))
    total = float(jnp.sum(M.ggx_ndf(jnp.asarray(h), at, ab) * h[..., 2] * dw))
    assert abs(total - 1.0) < 2e-3


def test_alpha_mapping_and_floor():
    at, ab = M.alpha_from_roughness(0.5, 0.6)
    assert np.isclose(float(at**2 + ab**2), 2 * (0.25 + M.ALPHA_MIN) ** 2, rtol=1e-2)
    assert np.isclose(float(ab - M.ALPHA_MIN), 0.4 * float(at - M.ALPHA_MIN))
    at0, ab0 = M.alpha_from_roughness(0.0, 1.0)
    assert float(at0) == pytest.approx(M.ALPHA_MIN) and float(ab0) == pytest.approx(M.ALPHA_MIN)


@pytest.mark.parametrize("r,a,theta", [(0.4, 0.0, 30.0), (0.8, 0.0, 70.0), (0.6, 0.8, 60.0)])
def test_smith_g1_weak_white_furnace(r, a, theta):
    """int G1(wo) max(0, wo.h) D(h) dh / wo_z = 1 (Heitz 2014)."""
    at, ab = M.alpha_from_roughness(r, a)
    t = np.radians(theta)
    wo = jnp.asarray(_unit([np.sin(t) * 0.8, np.sin(t) * 0.6, np.cos(t)]))
    h, dw = _sphere_grid(1000, 400)
    val = M.smith_g1(wo, at, ab) * jnp.maximum(h @ wo, 0.0) * M.ggx_ndf(h, at, ab) / wo[2]
    assert abs(float(jnp.sum(val * dw)) - 1.0) < 1e-2


def test_g2_forms():
    at, ab = M.alpha_from_roughness(0.5, 0.3)
    wo = jnp.asarray(_unit([0.5, 0.2, 0.4]))
    wi = jnp.asarray(_unit([-0.3, 0.6, 0.5]))
    lo, li = M.smith_lambda(wo, at, ab), M.smith_lambda(wi, at, ab)
    assert np.isclose(float(M.smith_g2(wo, wi, at, ab)), float(1 / (1 + lo + li)))
    assert np.isclose(float(M.smith_g2_separable(wo, wi, at, ab)), float(1 / ((1 + lo) * (1 + li))))
    d = M.ggx_ndf(_unit(np.asarray(wo) + np.asarray(wi)), at, ab)
    v, _ = M.ggx_reflection(wo, wi, at, ab)
    assert np.isclose(float(v), float(d * M.smith_g2_separable(wo, wi, at, ab) / (4 * wo[2])))


def test_reflection_reciprocity():
    rng = np.random.default_rng(1)
    wo = jnp.asarray(_unit(rng.normal(size=(64, 3)) * [1, 1, 0] + [0, 0, 1.2]))
    wi = jnp.asarray(_unit(rng.normal(size=(64, 3)) * [1, 1, 0] + [0, 0, 1.0]))
    at, ab = M.alpha_from_roughness(0.45, 0.5)
    f0 = jnp.asarray([0.9, 0.6, 0.3])

    def f(a, b):
        v, c = M.ggx_reflection(a, b, at, ab)
        return (v / b[:, 2])[:, None] * F.metal_fresnel(c, f0, jnp.asarray([0.7, 1.0, 0.9]), 1.0) + 0 * F.fresnel_dielectric(c, 1.5)[:, None]

    np.testing.assert_allclose(np.asarray(f(wo, wi)), np.asarray(f(wi, wo)), rtol=1e-10)


def test_transmission_energy_matches_table():
    """Numerical integral of ggx_transmission*(1-F) + reflection*F over the sphere vs the tables."""
    at, ab = M.alpha_from_roughness(0.5, 0.0)
    mu0, eta = 0.6, 1.5
    wo = jnp.asarray([np.sqrt(1 - mu0**2), 0.0, mu0])
    wl, dw = _sphere_grid(500, 200, upper=False)
    vt, ct = M.ggx_transmission(wo, wl, at, ab, eta)
    e_t = float(jnp.sum(vt * (1 - F.fresnel_dielectric(ct, eta)) * dw))
    assert abs(e_t - float(A.dielectric_transmission_albedo(mu0, at, eta))) < 6e-3
    # radiance convention differs by eta^2
    vt2, _ = M.ggx_transmission(wo, wl, at, ab, eta, adjoint=False)
    assert np.isclose(float(jnp.sum(vt)), float(jnp.sum(vt2)) * eta**2)


# ------------------------------------------------------------------------------------------------ fresnel


def test_fresnel_dielectric_closed_forms():
    for eta in (1.2, 1.5, 2.5, 1 / 1.5):
        assert np.isclose(float(F.fresnel_dielectric(1.0, eta)), ((eta - 1) / (eta + 1)) ** 2, rtol=1e-6)
    # total internal reflection beyond the critical angle, eta = 1/1.5
    crit = np.sqrt(1 - (1 / 1.5) ** 2)
    assert float(F.fresnel_dielectric(crit * 0.99, 1 / 1.5)) == 1.0
    assert float(F.fresnel_dielectric(crit * 1.01, 1 / 1.5)) < 1.0
    # against the s/p textbook form at 45 degrees
    c, eta = np.cos(np.pi / 4), 1.5
    ct = np.sqrt(1 - (1 - c * c) / eta**2)
    rs = ((c - eta * ct) / (c + eta * ct)) ** 2
    rp = ((ct - eta * c) / (ct + eta * c)) ** 2
    assert np.isclose(float(F.fresnel_dielectric(c, eta)), 0.5 * (rs + rp), rtol=1e-10)
    assert float(F.fresnel_dielectric(0.0, 1.5)) == pytest.approx(1.0)
    assert float(F.fresnel_dielectric(0.7, 1.0)) == pytest.approx(0.0, abs=1e-12)


def test_ior_f0_and_specular_weight():
    assert np.isclose(float(F.ior_from_f0(F.f0_from_ior(1.7))), 1.7)
    for ior, w in ((1.5, 0.5), (1.5, 2.0), (1 / 1.5, 0.3), (1.5, 1.0)):
        e2 = F.specular_weighted_ior(ior, w)
        assert np.isclose(float(F.f0_from_ior(e2)), w * float(F.f0_from_ior(ior)), rtol=1e-6)
        assert (float(e2) - 1) * (ior - 1) >= 0
    assert float(F.specular_weighted_ior(1.5, 0.0)) == pytest.approx(1.0)
    assert float(F.f0_from_ior(F.specular_weighted_ior(3.0, 1e6))) == pytest.approx(F.F0_CAP, rel=1e-6)


def test_f82_tint():
    f0 = jnp.asarray([0.95, 0.64, 0.54])
    tint = jnp.asarray([0.6, 0.8, 1.0])
    f82 = tint * F.fresnel_schlick(F.MU_BAR, f0)
    np.testing.assert_allclose(np.asarray(F.fresnel_f82_tint(1.0, f0, f82)), np.asarray(f0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(F.fresnel_f82_tint(1 / 7, f0, f82)), np.asarray(f82), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(F.metal_fresnel(0.3, f0, jnp.ones(3), 1.0)),
                               np.asarray(F.fresnel_schlick(0.3, f0)), rtol=1e-12)
    # closed-form average vs quadrature
    x, w = np.polynomial.legendre.leggauss(64)
    mu = 0.5 * (x + 1)
    avg = 2 * np.sum(np.asarray(F.metal_fresnel(jnp.asarray(mu), f0, tint, 1.0)) * (mu * 0.5 * w)[:, None], 0)
    np.testing.assert_allclose(np.asarray(F.metal_average_fresnel(f0, tint)), avg, rtol=1e-6)


# ------------------------------------------------------------------------------------------------ tables


MASKINGS = [False, True]
MASKING_IDS = ["separable", "height_correlated"]


@pytest.mark.parametrize("hc", MASKINGS, ids=MASKING_IDS)
def test_lut_against_fresh_integration(hc):
    masking = M.MASKINGS[int(hc)]
    u1, u2 = T._samples(48, 7)
    mu = np.array([0.9, 0.45, 0.12, 0.5, 0.3])  # (eta < 1: away from the critical angle, where E_R steps)
    r = np.array([0.3, 0.55, 0.8, 0.15, 0.95])
    alpha = M.ALPHA_MIN + r**2
    eta = np.array([1.5, 2.2, 1.33, 1 / 1.4, 1 / 1.2])
    e1, _ = T._albedos(mu, alpha, None, u1, u2, masking)
    er, et = T._albedos(mu, alpha, eta, u1, u2, masking)
    np.testing.assert_allclose(np.asarray(A.ggx_albedo(mu, alpha, hc)), e1, atol=2e-3)
    np.testing.assert_allclose(np.asarray(A.dielectric_albedo(mu, alpha, eta, hc)), er, atol=3e-3)
    np.testing.assert_allclose(np.asarray(A.dielectric_transmission_albedo(mu, alpha, eta, hc)), et, atol=4e-3)


def test_masking_forms_have_their_own_tables():
    """The height-correlated G2 >= the separable one, so its albedos are higher (most at grazing views of rough
    lobes), equal at normal incidence with F = 1 (Lambda(wo) = 0 there), and the tables tell the two apart."""
    mu = np.array([0.05, 0.2, 0.5, 1.0])
    a = 0.7
    sep = np.asarray(A.ggx_albedo(mu, a, False))
    cor = np.asarray(A.ggx_albedo(mu, a, True))
    assert np.all(cor[:3] > sep[:3] + 5e-3), (sep, cor)
    assert abs(cor[3] - sep[3]) < 2e-4
    d_sep = np.asarray(A.dielectric_albedo(mu, a, 1.5, False))
    d_cor = np.asarray(A.dielectric_albedo(mu, a, 1.5, True))
    assert np.all(d_cor[:2] > d_sep[:2]), (d_sep, d_cor)


def test_metal_energy_loss_at_low_roughness_against_a_one_dimensional_integral():
    """The F = 1 table's 1 - E at normal incidence, where it is small (the multiple-scattering lobe's scale), against
    an independent integral: at normal incidence the distribution of visible normals is GGX's D(h) cos(theta_h), so
    tan^2(theta_h) = alpha^2 u / (1 - u) for u uniform, wi = reflect(wo, h) has theta_i = 2 theta_h, and the loss is
    E_u[1 - G1(wi)] (1 below the horizon).  Tolerances that are absolute (as above) cannot tell a table whose
    1 - E is half the truth at roughness 0.2 (about 1e-3 off)."""
    n = 2_000_000
    u = (np.arange(n) + 0.5) / n
    for r in (0.15, 0.2, 0.3, 0.5):
        a = M.ALPHA_MIN + r * r
        t2 = a * a * u / (1.0 - u)
        cos_i = 2.0 / (1.0 + t2) - 1.0
        above = cos_i > 0
        tan2_i = np.where(above, (1.0 - cos_i ** 2) / np.where(above, cos_i, 1.0) ** 2, 0.0)
        g1 = np.where(above, 2.0 / (1.0 + np.sqrt(1.0 + a * a * tan2_i)), 0.0)
        loss = float(np.mean(1.0 - g1))
        np.testing.assert_allclose(float(A.ggx_energy_complement(1.0, a)), loss, rtol=0.03, err_msg=f"r={r}")


@pytest.mark.parametrize("hc", MASKINGS, ids=MASKING_IDS)
def test_lut_against_brute_force_lobe(hc):
    """Table vs direct quadrature of ggx_reflection * Fresnel over wi (the lobe of the same masking form)."""
    wl, dw = _sphere_grid(600, 300)
    for mu0, r, eta in ((0.5, 0.5, 1.5), (0.85, 0.7, 1 / 1.3), (0.15, 0.8, 1.5)):
        a = M.ALPHA_MIN + r * r
        wo = jnp.asarray([np.sqrt(1 - mu0**2), 0.0, mu0])
        v, c = M.ggx_reflection(wo, wl, a, a, hc)
        e = float(jnp.sum(v * F.fresnel_dielectric(c, eta) * dw))
        assert abs(e - float(A.dielectric_albedo(mu0, a, eta, hc))) < 3e-3
        assert abs(float(jnp.sum(v * dw)) - float(A.ggx_albedo(mu0, a, hc))) < 3e-3


@pytest.mark.parametrize("hc", MASKINGS, ids=MASKING_IDS)
def test_white_furnace_metal(hc):
    """White metal (F0 = 1): single scattering + compensation lobe reflects 1 +- 1 %, with either masking form.

    The single-scattering albedo is integrated over wi by VNDF importance sampling (fresh seed, independent of
    the tables), the smooth compensation lobe by midpoint quadrature over wi.
    """
    masking = M.MASKINGS[int(hc)]
    u1, u2 = T._samples(64, 11)
    wl, dw = _sphere_grid(200, 64)
    f_white = jnp.ones(3)
    for r in (0.2, 0.4, 0.6, 0.8, 1.0):
        at, ab = M.alpha_from_roughness(r, 0.0)
        for theta in (0.0, 30.0, 60.0, 80.0):
            t = np.radians(theta)
            wo = jnp.asarray([np.sin(t), 0.0, np.cos(t)])
            e_ss, _ = T._albedos(np.array([np.cos(t)]), np.array([float(at)]), None, u1, u2, masking)
            e_ms = float(jnp.sum(A.ggx_ms_compensation(wo, wl, at, f_white, hc)[:, 0] * dw))
            assert abs(e_ss[0] + e_ms - 1.0) < 1e-2, (r, theta, e_ss, e_ms)
    # and the full lobe by brute-force quadrature where the peak is wide enough for the grid
    wl, dw = _sphere_grid(400, 160)
    at, ab = M.alpha_from_roughness(0.8, 0.0)
    wo = jnp.asarray([np.sin(0.7), 0.0, np.cos(0.7)])
    e = float(jnp.sum(A.metal_reflection(wo, wl, at, ab, f_white, f_white, 1.0, height_correlated=hc)[:, 0] * dw))
    assert abs(e - 1.0) < 1e-2


def test_compensation_fades_out_at_low_roughness():
    """Below roughness 0.03 the compensation lobe is 0 (at grazing pairs its table ratio would saturate the clamp,
    1/pi, where the true lobe is ~0); it fades in continuously and is untouched from 0.05 on."""
    wo = jnp.asarray(_unit([0.99, 0.0, 0.029]))
    wi = jnp.asarray(_unit([-0.99, 0.1, 0.0043]))
    white = jnp.ones(3)
    vals = []
    for r in (0.0, 0.01, 0.02, 0.029, 0.035, 0.04, 0.045, 0.05, 0.06):
        at, _ = M.alpha_from_roughness(r, 0.0)
        vals.append(float(A.ggx_ms_compensation(wo, wi, at, white)[0]))
    assert vals[:4] == [0.0] * 4
    assert all(0.0 < v for v in vals[4:])
    assert all(b >= a for a, b in zip(vals[3:-1], vals[4:]))  # monotone fade-in at this pair
    fade = [float(A.ms_fade(r)) for r in (0.03, 0.04, 0.05, 0.2)]
    assert fade == [0.0, 0.5, 1.0, 1.0]
    d = jax.grad(lambda r: A.ms_fade(r))
    assert float(d(0.03001)) < 0.5 and float(d(0.04999)) < 0.5 and float(d(0.04)) > 50.0  # C1 at both ends


# ------------------------------------------------------------------------------------------------ numerics


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_finite_values_and_derivatives(dtype):
    wos = jnp.asarray([[0, 0, 1.0], [1.0, 0, 0], _unit([0.3, 0.2, 0.9]), _unit([0.99, 0, 0.01])], dtype)
    wis = jnp.asarray([[0, 0, 1.0], [0, 1.0, 0], _unit([-0.3, -0.2, 0.9]), _unit([-0.99, 0, 0.01])], dtype)

    flip = jnp.asarray([1, 1, -1], dtype)
    f0 = jnp.asarray([0.9, 0.5, 0.2], dtype)

    def total(p):
        r, a, eta, mu = p[0], p[1], p[2], p[3]
        at, ab = M.alpha_from_roughness(r, a)
        v, c = M.ggx_reflection(wos, wis, at, ab)
        vt, ct = M.ggx_transmission(wos, wis * flip, at, ab, eta)
        a_iso = M.isotropic_alpha(at, ab)
        out = [v * F.fresnel_dielectric(c, eta), vt * (1 - F.fresnel_dielectric(ct, eta)),
               A.metal_reflection(wos, wis, at, ab, f0, jnp.ones(3, dtype), 1.0).ravel(),
               M.smith_lambda(wos, at, ab), M.smith_g2(wos, wis, at, ab)]
        out += [jnp.stack([A.ggx_albedo(mu, a_iso), A.ggx_average_albedo(a_iso), A.dielectric_albedo(mu, a_iso, eta),
                           A.dielectric_albedo(mu, a_iso, 1 / eta), A.dielectric_transmission_albedo(mu, a_iso, eta),
                           A.dielectric_diffuse_compensation(mu, 0.5, a_iso, eta), F.specular_weighted_ior(eta, r * 2),
                           F.ior_from_f0(mu * 0.5), A.ggx_energy_compensation(mu, mu, a_iso)])]
        return jnp.concatenate([jnp.asarray(o, dtype).ravel() for o in out])

    @jax.jit
    def all_at(p):  # one compile: values and forward Jacobian
        return total(p), jax.jacfwd(total)(p), jnp.zeros(())

    def dms(p):
        return A.dielectric_ms_compensation(wos, wis * flip, p[0] * p[0], p[1]) + M.ggx_reflection(
            wos, wis, *M.alpha_from_roughness(p[0], 1.0))[0]

    for p in ([0.0, 1.0001], [1.0, 1 / 1.5]):
        g = jax.grad(lambda q: jnp.sum(dms(q)))(jnp.asarray(p, dtype))
        assert bool(jnp.all(jnp.isfinite(g))) and bool(jnp.all(jnp.isfinite(dms(jnp.asarray(p, dtype)))))

    for p in ([0.0, 0.0, 1.0001, 0.0], [1.0, 1.0, 1.0001, 1.0], [0.0, 1.0, 1.5, 0.0], [1.0, 0.0, 1 / 1.5, 0.5],
              [0.3, 0.5, 1.0, 0.0]):
        v, j, g = all_at(jnp.asarray(p, dtype))
        assert v.dtype == dtype
        for x in (v, j, g):
            assert bool(jnp.all(jnp.isfinite(x))), (p, x)


# ------------------------------------------------------------------------------------------------ reference


def _ref():
    z = np.load(DATA)
    pn = list(z["param_names"])

    def par(i, k):
        return float(z["params"][i][pn.index(k)])

    def col(i, k):
        return np.array([par(i, k + c) for c in (".r", ".g", ".b")])

    return z, par, col


_metal_jit = jax.jit(A.metal_reflection)


@jax.jit
def _dielectric_spec(wo, wi, at, ab, eta, tint):
    v, c = M.ggx_reflection(wo, wi, at, ab)
    return (v * F.fresnel_dielectric(c, eta))[:, None] * tint


def _rel_err(ours, ref):
    keep = ref.max(axis=1) < 1e3
    return (np.abs(ours - ref) / np.maximum(ref, 1e-3))[keep].ravel()


def test_reference_metal_and_dielectric_specular():
    z, par, col = _ref()
    pooled = {"metal": [], "dielectric": []}
    for i, name in enumerate(z["material_names"]):
        name = str(name)
        wo, wi, ref = jnp.asarray(z["wo"][i]), jnp.asarray(z["wi"][i]), z["value"][i]
        at, ab = M.alpha_from_roughness(par(i, "specular_roughness"), par(i, "specular_roughness_anisotropy"))
        if "metal" in name:
            val = _metal_jit(wo, wi, at, ab, col(i, "base_color") * par(i, "base_weight"),
                                     col(i, "specular_color"), par(i, "specular_weight"))
            kind = "metal"
        else:
            eta = F.specular_weighted_ior(par(i, "specular_ior"), par(i, "specular_weight"))
            val = _dielectric_spec(wo, wi, at, ab, eta, jnp.asarray(col(i, "specular_color")))
            kind = "dielectric"
        rel = _rel_err(np.asarray(val), ref)
        pooled[kind].append(rel)
        med, p95 = np.median(rel), np.percentile(rel, 95)
        print(f"{name:34s} median {med:.2e}  p95 {p95:.2e}")
        r = par(i, "specular_roughness")
        if kind == "dielectric" or r >= 0.4:
            assert med <= 1e-2 and p95 <= 5e-2, name
        else:
            # roughness 0.05 / 0.2: the compensation lobe is a small absolute value (~1e-3) that depends on the
            # exact 1 - E values of Adobe's own table, which we cannot reproduce; see albedo.py.
            assert med <= 5e-2 and p95 <= 0.35, name
    for kind, rels in pooled.items():
        a = np.concatenate(rels)
        print(f"pooled {kind}: median {np.median(a):.2e}  p95 {np.percentile(a, 95):.2e}")
        assert np.median(a) <= 1e-2
