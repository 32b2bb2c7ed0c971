"""Tests of the EON diffuse lobe and the Zeltner LTC fuzz lobe (openpbr_fit._lobes.diffuse / .fuzz).

Reference rows in tests/data/reference_iso_diffuse_fuzz.npz were copied from
/work/shared/reference/bsdf_eval_public.npz (Adobe's openpbr-bsdf, Apache-2.0; see the file's
``source`` entry): materials iso_diffuse_white_r0, iso_diffuse_r0, iso_diffuse_r0.5,
iso_diffuse_r1, iso_fuzz_r0.2/0.5/0.9 and iso_emission_fuzz.
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit._lobes.diffuse import eon_albedo, eon_diffuse
from openpbr_fit._lobes import fuzz_table
from openpbr_fit._lobes.fuzz import fuzz_albedo, fuzz_ltc_coefficients, fuzz_ltc_pdf, fuzz_reflection

DATA = pathlib.Path(__file__).parent / "data" / "reference_iso_diffuse_fuzz.npz"

# jit once at module scope (eager evaluation compiles op by op, which is slow)
_eon = jax.jit(eon_diffuse)
_eon_alb = jax.jit(eon_albedo)
_fuzz = jax.jit(fuzz_reflection)
_fuzz_alb = jax.jit(fuzz_albedo)


# ----------------------------------------------------------------------------- helpers


def _dir(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def _random_upper(rng, n):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    return v


def _hemisphere_quadrature(n_theta, n_phi):
    """Gauss-Legendre in theta in [0, pi/2] x midpoint rule in phi; weights include sin(theta)."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    theta = (x + 1.0) * np.pi / 4.0
    w_theta = w * np.pi / 4.0 * np.sin(theta)
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2.0 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)
    weights = w_theta[:, None] * np.full(n_phi, 2.0 * np.pi / n_phi)[None, :]
    return dirs.reshape(-1, 3), weights.reshape(-1)


_QUAD_DIRS, _QUAD_W = _hemisphere_quadrature(160, 192)
_QD = jnp.asarray(_QUAD_DIRS, jnp.float32)
_QW = jnp.asarray(_QUAD_W, jnp.float32)


@jax.jit
def _eon_numerical_albedo(wo, rho, r):
    """(V, 3) views x (3,) albedo x scalar roughness -> (V, 3) integral of value over wi."""
    v = eon_diffuse(wo[:, None, :], _QD[None], rho, r)
    return jnp.einsum("vkc,k->vc", v, _QW)


@jax.jit
def _fuzz_numerical_albedo(wo, r):
    v = fuzz_reflection(wo[:, None, :], _QD[None], r)
    return v @ _QW


@jax.jit
def _fuzz_pdf_integral(wo, r):
    return fuzz_ltc_pdf(wo[:, None, :], _QD[None], r) @ _QW


_VIEW_DEG = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0])
_VIEWS = jnp.asarray(np.stack([_dir(t, 37.0) for t in _VIEW_DEG]), jnp.float32)


# ----------------------------------------------------------------------------- EON


def test_eon_roughness_zero_is_lambert():
    rng = np.random.default_rng(1)
    wo = jnp.asarray(_random_upper(rng, 200), jnp.float32)
    wi = jnp.asarray(_random_upper(rng, 200), jnp.float32)
    rho = jnp.asarray(rng.uniform(0.0, 1.0, size=(200, 3)), jnp.float32)
    got = _eon(wo, wi, rho, jnp.zeros(200, jnp.float32))
    want = rho / jnp.pi * wi[:, 2:3]
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-7, atol=0.0)
    # and the albedo is rho exactly
    np.testing.assert_allclose(np.asarray(_eon_alb(wo[:, 2], rho, 0.0)), np.asarray(rho), rtol=1e-7)


def test_eon_below_horizon_is_zero():
    wo = jnp.asarray([_dir(30.0, 0.0), _dir(120.0, 0.0), _dir(30.0, 0.0)], jnp.float32)
    wi = jnp.asarray([_dir(100.0, 10.0), _dir(30.0, 0.0), _dir(90.0, 40.0)], jnp.float32)
    wi = wi.at[2, 2].set(0.0)
    v = _eon(wo, wi, jnp.ones(3), 0.7)
    assert np.all(np.asarray(v) == 0.0)


def test_eon_reciprocity():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        wo = jnp.asarray(_random_upper(rng, 300))
        wi = jnp.asarray(_random_upper(rng, 300))
        rho = jnp.asarray(rng.uniform(0.0, 1.0, size=(300, 3)))
        r = jnp.asarray(rng.uniform(0.0, 1.0, size=300))
        f_oi = _eon(wo, wi, rho, r) / wi[:, 2:3]
        f_io = _eon(wi, wo, rho, r) / wo[:, 2:3]
        np.testing.assert_allclose(np.asarray(f_oi), np.asarray(f_io), rtol=1e-12)
        # the rough lobe is not Lambertian (the test would pass trivially otherwise)
        assert float(jnp.max(jnp.abs(f_oi - rho / jnp.pi))) > 0.05


@pytest.mark.parametrize("roughness", [0.0, 0.25, 0.5, 0.75, 1.0])
def test_eon_directional_albedo_matches_quadrature_and_is_energy_preserving(roughness):
    rho = jnp.asarray([0.7, 0.45, 0.2], jnp.float32)
    num = np.asarray(_eon_numerical_albedo(_VIEWS, rho, roughness))
    ana = np.asarray(_eon_alb(_VIEWS[:, 2], rho, roughness))
    np.testing.assert_allclose(num, ana, rtol=0.01)
    white = np.asarray(_eon_numerical_albedo(_VIEWS, jnp.ones(3, jnp.float32), roughness))
    np.testing.assert_allclose(white, 1.0, rtol=0.01)
    np.testing.assert_allclose(np.asarray(_eon_alb(_VIEWS[:, 2], jnp.ones(3), roughness)), 1.0, rtol=1e-6)
    if roughness > 0.0:
        # coloured albedo darkens with roughness (multiple scattering), so the check is not trivial
        assert np.all(ana[:, 2] < 0.2)


# ----------------------------------------------------------------------------- fuzz


@pytest.mark.parametrize("roughness", [0.0, 0.01, 0.1, 0.3, 0.5, 0.7, 1.0])
def test_fuzz_ltc_normalised_and_albedo(roughness):
    # D is a pdf over the hemisphere: it integrates to 1 for every view and roughness ...
    np.testing.assert_allclose(np.asarray(_fuzz_pdf_integral(_VIEWS, roughness)), 1.0, rtol=2e-3)
    # ... so the numerical albedo of the lobe equals E_fuzz (tiny at low roughness, non-grazing)
    num = np.asarray(_fuzz_numerical_albedo(_VIEWS, roughness))
    ana = np.asarray(_fuzz_alb(_VIEWS[:, 2], roughness))
    np.testing.assert_allclose(num, ana, rtol=2e-3, atol=1e-7)


def test_fuzz_ltc_normalised_at_grazing_view():
    wo = jnp.asarray(np.stack([_dir(85.0, 200.0), _dir(88.0, -20.0)]), jnp.float32)
    for r in (0.05, 0.2, 0.6, 1.0):
        np.testing.assert_allclose(np.asarray(_fuzz_pdf_integral(wo, r)), 1.0, rtol=3e-3)
        e = np.asarray(_fuzz_alb(wo[:, 2], r))
        assert r < 0.2 or e.min() > 0.05
        np.testing.assert_allclose(np.asarray(_fuzz_numerical_albedo(wo, r)), e, rtol=3e-3)


def test_fuzz_albedo_range():
    mu = jnp.linspace(0.0, 1.0, 101)
    r = jnp.linspace(0.0, 1.0, 101)
    e = np.asarray(_fuzz_alb(mu[:, None], r[None, :]))
    assert np.all(np.isfinite(e)) and np.all(e >= 0.0) and np.all(e <= 1.0)
    assert e.max() > 0.5  # fibre sheen at grazing view is strong


def test_fuzz_rotation_invariance_about_normal():
    """Rotating wo and wi together about n leaves the lobe unchanged; the LTC is not isotropic."""
    rng = np.random.default_rng(3)
    wo = _random_upper(rng, 64)
    wi = _random_upper(rng, 64)
    a = 1.234
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    with jax.enable_x64(True):
        v0 = np.asarray(_fuzz(jnp.asarray(wo), jnp.asarray(wi), 0.4))
        v1 = np.asarray(_fuzz(jnp.asarray(wo @ rot.T), jnp.asarray(wi @ rot.T), 0.4))
        v2 = np.asarray(_fuzz(jnp.asarray(wo), jnp.asarray(wi @ rot.T), 0.4))
    np.testing.assert_allclose(v1, v0, rtol=1e-10)
    assert np.max(np.abs(v2 - v0)) > 1e-3


# ----------------------------------------------------------------------------- numerics


def _edge_cases(dtype):
    n = np.array([0.0, 0.0, 1.0])
    g0 = np.array([1.0, 0.0, 0.0])  # cos exactly 0
    g7 = np.array([np.sqrt(1.0 - 1e-14), 0.0, 1e-7])  # cos 1e-7
    g7b = np.array([0.0, -np.sqrt(1.0 - 1e-14), 1e-7])
    mid = _dir(45.0, 30.0)
    pairs = [(n, n), (n, mid), (mid, n), (g0, mid), (mid, g0), (g7, mid), (mid, g7), (g7, g7), (g7, g7b),
             (g0, g0), (mid, mid), (-g7b, g7b)]
    wo = jnp.asarray(np.stack([p[0] for p in pairs]), dtype)
    wi = jnp.asarray(np.stack([p[1] for p in pairs]), dtype)
    return wo, wi


def _finite_tree(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _diffuse_sum(wo, wi, rho, r):
    return jnp.sum(_eon(wo, wi, rho, r))


def _fuzz_sum(wo, wi, r):
    return jnp.sum(_fuzz(wo, wi, r))


@jax.jit
def _values_and_derivatives(wo, wi, rho, r):
    mu = wo[:, 2]
    return {
        "values": (_eon(wo, wi, rho, r), _fuzz(wo, wi, r), _eon_alb(mu, rho, r), _fuzz_alb(mu, r)),
        "jac_diffuse": jax.jacfwd(_diffuse_sum, argnums=(0, 1, 2, 3))(wo, wi, rho, r),
        "grad_diffuse": jax.grad(_diffuse_sum, argnums=(0, 1, 2, 3))(wo, wi, rho, r),
        "jac_fuzz": jax.jacfwd(_fuzz_sum, argnums=(0, 1, 2))(wo, wi, r),
        "grad_fuzz": jax.grad(_fuzz_sum, argnums=(0, 1, 2))(wo, wi, r),
        "jac_eon_albedo": jax.jacfwd(lambda m, a: _eon_alb(m, rho, a), argnums=(0, 1))(mu, r),
        "jac_fuzz_albedo": jax.jacfwd(fuzz_albedo, argnums=(0, 1))(mu, r),
    }


@pytest.mark.parametrize("x64", [False, True])
def test_values_and_derivatives_finite_at_edges(x64):
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        wo, wi = _edge_cases(dtype)
        rho = jnp.asarray([0.9, 0.5, 0.1], dtype)
        for r in (0.0, 1.0, 0.5):
            out = _values_and_derivatives(wo, wi, rho, jnp.asarray(r, dtype))
            v, fz = out["values"][0], out["values"][1]
            assert v.dtype == dtype and fz.dtype == dtype
            for key, tree in out.items():
                assert _finite_tree(tree), f"non-finite {key} at roughness {r}, x64={x64}"
            # wi = wo = n: positive diffuse and fuzz values at normal incidence (at fuzz roughness 0 the fibres are
            # vertical needles and the layer reflects nothing measurable straight back: E_fuzz(1, 0) = 0)
            assert float(v[0, 0]) > 0.0 and (float(fz[0]) > 0.0 if r > 0.0 else float(fz[0]) >= 0.0)


@jax.jit
def _roughness_jacobians(wo, wi, rho, r):
    return (jax.jacfwd(lambda a: _eon(wo, wi, rho, a))(r), jax.jacfwd(lambda a: _fuzz(wo, wi, a))(r))


def test_roughness_derivative_matches_finite_difference():
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        wo = jnp.asarray(_random_upper(rng, 16))
        wi = jnp.asarray(_random_upper(rng, 16))
        rho = jnp.asarray([0.8, 0.4, 0.2])
        for r0 in (0.3, 0.8):
            h = 1e-6
            jd, jf = _roughness_jacobians(wo, wi, rho, jnp.asarray(r0))
            fd = (_eon(wo, wi, rho, r0 + h) - _eon(wo, wi, rho, r0 - h)) / (2 * h)
            np.testing.assert_allclose(np.asarray(jd), np.asarray(fd), rtol=1e-5, atol=1e-9)
            ff = (_fuzz(wo, wi, r0 + h) - _fuzz(wo, wi, r0 - h)) / (2 * h)
            np.testing.assert_allclose(np.asarray(jf), np.asarray(ff), rtol=1e-5, atol=1e-9)
            assert float(jnp.max(jnp.abs(jf))) > 1e-3  # the derivative is not trivially 0


# ----------------------------------------------------------------------------- reference data


@pytest.fixture(scope="module")
def ref():
    d = np.load(DATA)
    names = [str(s) for s in d["material_names"]]
    cols = [str(s) for s in d["param_names"]]
    return d, names, cols


def _param(ref, material, name):
    d, names, cols = ref
    return d["params"][names.index(material), cols.index(name)]


def _rel_err(ours, theirs):
    return np.abs(ours - theirs) / np.maximum(theirs, 1e-3)


@pytest.mark.parametrize("material", ["iso_diffuse_white_r0", "iso_diffuse_r0", "iso_diffuse_r0.5", "iso_diffuse_r1"])
def test_eon_matches_reference(ref, material):
    d, names, _ = ref
    i = names.index(material)
    rho = np.array([_param(ref, material, f"base_color.{c}") for c in "rgb"]) * _param(ref, material, "base_weight")
    r = _param(ref, material, "base_diffuse_roughness")
    ours = np.asarray(_eon(jnp.asarray(d["wo"][i]), jnp.asarray(d["wi"][i]), jnp.asarray(rho, jnp.float32), r))
    err = _rel_err(ours, d["value"][i])
    # measured: median ~1e-7, p95 <= 3.6e-4, max <= 1e-3
    assert np.median(err) <= 0.01
    assert np.percentile(err, 95) <= 0.05
    assert err.max() <= 0.01


# Measured (float64 evaluation in experiments/reference_compare.py) with our own LTC table data/fuzz_ltc.npz
# (python -m openpbr_fit._lobes.fuzz_table):         median / p95 (all pairs)
#   r=0.2: 0.07 % / 0.97 %     r=0.5: 0.35 % / 2.0 %     r=0.9: 0.88 % / 3.5 %
# (with the earlier MaterialX closed-form fits: 0.25 % / 46 %, 1.7 % / 17 %, 0.5 % / 4.3 %).
# The reference interpolates the authors' 32x32 "Volume" table; ours is an independent simulation + fit of the same
# volumetric model, so the residual is Monte Carlo / fitting noise of both tables.  Bounds: the project's iso_ targets.
_FUZZ_BOUNDS = {  # material: (median all, p95 all, median mu_o>0.2, p95 mu_o>0.2)
    "iso_fuzz_r0.2": (0.01, 0.05, 0.01, 0.05),
    "iso_fuzz_r0.5": (0.01, 0.05, 0.01, 0.05),
    "iso_fuzz_r0.9": (0.01, 0.05, 0.01, 0.05),
}


@pytest.mark.parametrize("material", sorted(_FUZZ_BOUNDS))
def test_fuzz_over_diffuse_matches_reference(ref, material):
    """f = F * fuzz + (1 - w E_fuzz(mu_o)) * diffuse (spec's fuzz layering, non-reciprocal default)."""
    d, names, _ = ref
    i = names.index(material)
    assert _param(ref, material, "specular_weight") == 0.0 and _param(ref, material, "coat_weight") == 0.0
    rho = np.array([_param(ref, material, f"base_color.{c}") for c in "rgb"]) * _param(ref, material, "base_weight")
    tint = np.array([_param(ref, material, f"fuzz_color.{c}") for c in "rgb"])
    w = _param(ref, material, "fuzz_weight")
    rf = _param(ref, material, "fuzz_roughness")
    wo, wi = jnp.asarray(d["wo"][i]), jnp.asarray(d["wi"][i])
    base = np.asarray(_eon(wo, wi, jnp.asarray(rho, jnp.float32), _param(ref, material, "base_diffuse_roughness")))
    fz = np.asarray(_fuzz(wo, wi, rf))
    e = np.asarray(_fuzz_alb(wo[:, 2], rf))
    ours = w * tint * fz[:, None] + (1.0 - w * e)[:, None] * base
    err = _rel_err(ours, d["value"][i])
    med_all, p95_all, med_hi, p95_hi = _FUZZ_BOUNDS[material]
    hi = d["wo"][i][:, 2] > 0.2
    assert np.median(err) <= med_all and np.percentile(err, 95) <= p95_all
    assert np.median(err[hi]) <= med_hi and np.percentile(err[hi], 95) <= p95_hi


def test_fuzz_albedo_matches_reference_emission_attenuation(ref):
    """Under fuzz the reference attenuates emission by (1 - w E_fuzz(mu_o)): recovers E_fuzz."""
    d, names, _ = ref
    material = "iso_emission_fuzz"
    i = names.index(material)
    lum = _param(ref, material, "emission_luminance") * _param(ref, material, "emission_color.r")
    w = _param(ref, material, "fuzz_weight")
    e_ref = (1.0 - d["emission"][i][:, 0] / lum) / w
    e = np.asarray(_fuzz_alb(jnp.asarray(d["wo"][i][:, 2]), _param(ref, material, "fuzz_roughness")))
    # measured: max |difference| 0.0034 with our table (0.0075 with the MaterialX fits; E ranges 0.019 .. 0.68)
    np.testing.assert_allclose(e, e_ref, atol=0.005)


# ----------------------------------------------------------------------------- fuzz table generator


def test_fuzz_table_sggx_sampler_matches_phase_function():
    """The SGGX visible-normal sampler of fuzz_table reproduces its phase function (density in small cones)."""
    rng = np.random.default_rng(11)
    sigma = 0.25
    wi = np.array([[0.6, 0.2, 0.5]]) / np.linalg.norm([0.6, 0.2, 0.5])
    n = 200000
    m = fuzz_table.sample_visible_normal(np.repeat(wi, n, 0), sigma, rng.random(n), rng.random(n))
    c = np.sum(m * wi, -1, keepdims=True)
    assert np.all(c >= -1e-12)  # visible normals face wi
    wo = 2.0 * c * m - wi
    v = rng.normal(size=(200000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    assert 4.0 * np.pi * fuzz_table.phase(np.repeat(wi, len(v), 0), v, sigma).mean() == pytest.approx(1.0, abs=0.01)
    for tgt in ([-0.6, -0.2, 0.5], [0.3, -0.8, -0.2]):
        tgt = np.asarray(tgt) / np.linalg.norm(tgt)
        ca = np.cos(0.15)
        dens = np.mean(wo @ tgt > ca) / (2.0 * np.pi * (1.0 - ca))
        cone = v[v @ tgt > ca]
        p = fuzz_table.phase(np.repeat(wi, len(cone), 0), cone, sigma).mean()
        assert dens == pytest.approx(p, rel=0.05)


@pytest.mark.parametrize("mu_i,alpha_j", [(6, 6), (20, 15), (3, 28)])
def test_fuzz_table_reproduces_from_generator(mu_i, alpha_j):
    """The shipped table is what fuzz_table.simulate gives at its nodes (R within Monte Carlo noise), and the
    interpolating lookup returns the node values exactly."""
    z = np.load(pathlib.Path(fuzz_table.__file__).with_name("data") / fuzz_table.OUT_NAME)
    mu, alpha = float(z["mu"][mu_i]), float(z["alpha"][alpha_j])
    r_sim, _ = fuzz_table.simulate(mu, alpha, 20000, np.random.default_rng(5))
    r_tab = float(z["R"][mu_i, alpha_j])
    assert abs(r_sim - r_tab) < 4.0 * np.sqrt(r_tab * (1.0 - r_tab) / 20000) + 1e-4
    with jax.enable_x64(True):
        mu_node, a_node = mu_i / 31.0, alpha_j / 31.0
        a, b = fuzz_ltc_coefficients(jnp.asarray(mu_node), jnp.asarray(a_node))
        assert float(a) == pytest.approx(float(z["A"][mu_i, alpha_j]), rel=1e-6)
        assert float(b) == pytest.approx(float(z["B"][mu_i, alpha_j]), rel=1e-6, abs=1e-7)
        assert float(fuzz_albedo(jnp.asarray(mu_node), jnp.asarray(a_node))) == pytest.approx(r_tab, rel=1e-6)
