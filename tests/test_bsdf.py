"""Tests of the aggregate OpenPBR BSDF (openpbr_fit._bsdf).

* agreement with a small subset of Adobe's openpbr-bsdf reference values (tests/data/reference_bsdf_subset.npz,
  copied from shared/reference/bsdf_eval_public.npz; see shared/reference/README.md), per group;
* white furnace (spec "White furnace testing"): directional albedo 1 +- 1 % by a fixed quadrature over wi;
* albedo <= 1.01 for random opaque materials; zero below the horizon for opaque materials;
* reciprocity without coat and fuzz; jacfwd against finite differences;
* finite values and Jacobians w.r.t. every float / colour parameter at the closed bounds and at 89.99 deg,
  float32 and float64;
* static specialisation: a diffuse-only material traces to a small fraction of the full opaque model.

Every evaluator is jitted once per structure at module scope and reused.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpbr_fit._bsdf import FULL_OPAQUE, Structure, evaluate_bsdf, evaluate_emission, structure_of
from openpbr_fit._parameters import from_columns, PARAMETERS, defaults

DATA = Path(__file__).parent / "data" / "reference_bsdf_subset.npz"
FLOATS = [n for n, p in PARAMETERS.items() if p.type == "float"]
COLOURS = [n for n, p in PARAMETERS.items() if p.type == "color3"]

# Per-group targets (median, p95) of |ours - ref| / max(ref, 1e-3); pairs with ref > 1e3 left out.
TARGETS = {"iso_": (0.01, 0.05), "ex_": (0.03, 0.10), "rand_": (0.03, 0.10)}


def _x64():
    return jax.enable_x64(True)


_JIT = {}


def evaluator(structure):
    """jit(evaluate_bsdf) for one structure (cached for the whole module)."""
    if structure not in _JIT:
        _JIT[structure] = jax.jit(lambda p, wo, wi: evaluate_bsdf(p, wo, wi, structure))
    return _JIT[structure]


def as_arrays(params, dtype):
    out = {}
    for k, v in params.items():
        if isinstance(v, bool):
            continue
        out[k] = jnp.asarray(v, dtype=dtype)
    return out


def direction(theta_deg, phi_deg=0.0):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


# ----------------------------------------------------------------------------------------------------------
# Quadrature over the upper hemisphere of wi, in half-vector coordinates around wo (dense near the mirror
# direction, where the narrow lobes are).  wi = reflect(wo, h), d omega_i = 4 |wo . h| d omega_h.
# ----------------------------------------------------------------------------------------------------------


def _gl(n, a, b):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * (b - a) * w


def hemisphere_rule(wo, alpha, n_theta=48, n_phi=64):
    """(wi (N, 3), weights (N,)) such that sum w g(wi) ~ int_{H+} g(wi) d omega_i for g smooth or peaked at
    the mirror of wo with width ~alpha; points with wi below the horizon get weight 0."""
    t1 = math.atan(6.0 * max(alpha, 1e-3))
    ta, wa = _gl(n_theta, 0.0, t1)
    tb, wb = _gl(n_theta, t1, 0.5 * math.pi)
    th = np.concatenate([ta, tb])
    wth = np.concatenate([wa, wb])
    ph = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    T, P = np.meshgrid(th, ph, indexing="ij")
    W = np.outer(wth, np.full(n_phi, 2 * math.pi / n_phi)) * np.sin(T)
    # frame with z' = n (h is measured from the normal)
    h = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    W = W.reshape(-1)
    woh = h @ wo
    wi = 2.0 * woh[:, None] * h - wo[None, :]
    jac = 4.0 * np.abs(woh)
    ok = (wi[:, 2] > 0.0) & (woh > 0.0)
    return wi, np.where(ok, W * jac, 0.0)


def albedo(params, structure, theta_deg, alpha, dtype=jnp.float64):
    wo = direction(theta_deg, 30.0)
    wi, w = hemisphere_rule(wo, alpha)
    f = evaluator(structure)(as_arrays(params, dtype), jnp.asarray(np.broadcast_to(wo, wi.shape), dtype),
                             jnp.asarray(wi, dtype))
    return np.asarray(f).T @ w  # RGB


# ----------------------------------------------------------------------------------------------------------
# Reference subset
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference():
    d = np.load(DATA)
    return {k: d[k] for k in d.files}


def _material(pnames, row):
    return from_columns(pnames, row)


@pytest.fixture(scope="module")
def reference_values(reference):
    """Our values for every subset material, all evaluated with the superset structure FULL_OPAQUE (one compile,
    vmapped over materials): lobes whose weight is 0 contribute exactly 0, so this equals the specialised result."""
    pnames = [str(x) for x in reference["param_names"]]
    mats = [_material(pnames, row) for row in reference["params"]]
    with _x64():
        stacked = {k: jnp.asarray(np.array([m[k] for m in mats], dtype=np.float64))
                   for k in FLOATS + COLOURS}
        f = jax.jit(jax.vmap(lambda p, wo, wi: evaluate_bsdf(p, wo, wi, FULL_OPAQUE)))
        val = np.asarray(f(stacked, jnp.asarray(reference["wo"]), jnp.asarray(reference["wi"])))
    return mats, val


@pytest.fixture(scope="module")
def reference_errors(reference, reference_values):
    _, val = reference_values
    errs = {g: [] for g in TARGETS}
    for m, name in enumerate(str(x) for x in reference["material_names"]):
        ref = reference["value"][m]
        keep = np.all(ref <= 1e3, axis=-1)
        e = (np.abs(val[m] - ref) / np.maximum(ref, 1e-3))[keep].ravel()
        errs[next(g for g in TARGETS if name.startswith(g))].append(e)
    return {g: np.concatenate(v) for g, v in errs.items() if v}


_RAND_XFAIL = pytest.mark.xfail(
    strict=False,
    reason="random materials combine every lobe (median ~4 %, p95 ~54 %): the differences by design named beside "
    "the table in docs/bsdf.md (spec coat roughening factor 2, spec darkening K, partial-coat lerps, the GGX albedo table, "
    "the film's diffuse ratio). The worst two, rand_pub_009 and rand_pub_004, have a nearly index-matched rough "
    "coat (coat_ior 1.005 / 1.091): the spec's factor 2 roughens their base lobes whatever the coat's IOR, Adobe's "
    "(1 - 1/eta_c) barely; without that roughening rand_pub_009's median falls from 124 % to 7 %",
)


@pytest.mark.parametrize("group", ["ex_", "iso_", pytest.param("rand_", marks=_RAND_XFAIL)])
def test_reference_agreement(reference_errors, group):
    e = reference_errors[group]
    med, p95 = np.median(e), np.percentile(e, 95)
    tm, tp = TARGETS[group]
    assert med <= tm and p95 <= tp, f"{group}: median {med:.4f}, p95 {p95:.4f}"


def test_reference_random_regression_guard(reference_errors):
    """Guard on the present level of the random materials (see the xfail above for the target)."""
    e = reference_errors["rand_"]
    assert np.median(e) <= 0.10 and np.percentile(e, 95) <= 0.70, (np.median(e), np.percentile(e, 95))


def test_specialised_equals_superset(reference, reference_values):
    """The static specialisation changes nothing but the traced graph: structure_of(material) gives the same
    values as the superset structure."""
    mats, val = reference_values
    with _x64():
        for m in (0, 4, 8, 12, 14, 19):
            s = structure_of(mats[m])
            assert s != FULL_OPAQUE
            v = np.asarray(evaluator(s)(as_arrays(mats[m], jnp.float64), jnp.asarray(reference["wo"][m]),
                                        jnp.asarray(reference["wi"][m])))
            np.testing.assert_allclose(v, val[m], rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# White furnace
# ----------------------------------------------------------------------------------------------------------

WHITE = (1.0, 1.0, 1.0)
FURNACE = {
    "white_metal": dict(base_metalness=1.0, base_color=WHITE, specular_color=WHITE),
    "white_diffuse_dielectric": dict(base_color=WHITE),
    "white_diffuse_coated": dict(base_color=WHITE, coat_weight=1.0, coat_roughness=0.3),
    "white_metal_coated": dict(base_metalness=1.0, base_color=WHITE, coat_weight=0.7, coat_roughness=0.5),
    "white_diffuse_fuzz": dict(base_color=WHITE, fuzz_weight=1.0, fuzz_roughness=0.5),
    "white_metal_thin_film": dict(base_metalness=1.0, base_color=WHITE, thin_film_weight=1.0,
                                  thin_film_thickness=0.4),
    "white_diffuse_thin_film": dict(base_color=WHITE, thin_film_weight=1.0, thin_film_thickness=0.4),
}


# The thin film over a white metal: the film model maps F0 = 1 to a conductor of reflectivity 0.99
# (Gulbrandsen's clamp in thin_film.py), so a little energy is absorbed; over a dielectric the diffuse balance uses
# an approximate film albedo.  Looser bounds there (measured values in the report).
FURNACE_TOL = {"white_metal_thin_film": 0.03, "white_diffuse_thin_film": 0.03}


# The configurations whose balance rests on the albedo tables (metal compensation, the diffuse under the specular,
# the coat): checked with the height-correlated masking form too.
FURNACE_BY_TABLES = ("white_metal", "white_diffuse_dielectric", "white_diffuse_coated", "white_metal_coated")


@pytest.mark.parametrize("name,masking", [(n, "separable") for n in sorted(FURNACE)]
                         + [(n, "height_correlated") for n in FURNACE_BY_TABLES])
def test_white_furnace(name, masking):
    with _x64():
        errs = []
        for r in (0.2, 0.5, 1.0):
            params = defaults() | FURNACE[name] | {"specular_roughness": r}
            s = structure_of(params).with_masking(masking)
            alpha = max(r * r, 0.02)
            if s.coat:
                alpha = min(alpha, max(params["coat_roughness"] ** 2, 0.02))
            for theta in (0.0, 40.0, 80.0):
                a = albedo(params, s, theta, alpha)
                errs.append((r, theta, float(np.max(np.abs(a - 1.0)))))
        worst = max(errs, key=lambda t: t[2])
        assert worst[2] <= FURNACE_TOL.get(name, 0.01), f"{name}: |albedo - 1| = {worst[2]:.4f} at roughness {worst[0]}, {worst[1]} deg"


def _random_opaque(rng):
    p = defaults()
    for ident in FLOATS + COLOURS:
        spec = PARAMETERS[ident]
        lo, hi = spec.norm if spec.norm else spec.range
        hi = hi if math.isfinite(hi) else 1.0
        n = 3 if spec.type == "color3" else 1
        v = rng.uniform(lo, hi, n)
        p[ident] = tuple(float(x) for x in v) if n == 3 else float(v[0])
    p.update(transmission_weight=0.0, subsurface_weight=0.0, geometry_opacity=1.0, emission_luminance=0.0,
             transmission_dispersion_scale=0.0)
    return p


def test_albedo_bounded_random_opaque():
    rng = np.random.default_rng(7)
    with _x64():
        worst = 0.0
        for _ in range(6):
            p = _random_opaque(rng)
            for theta in (10.0, 60.0, 85.0):
                alpha = max(min(p["specular_roughness"], p["coat_roughness"]) ** 2, 0.02)
                a = albedo(p, FULL_OPAQUE, theta, alpha)
                worst = max(worst, float(np.max(a)))
        assert worst <= 1.01, worst


# ----------------------------------------------------------------------------------------------------------
# Geometry: horizon, reciprocity
# ----------------------------------------------------------------------------------------------------------


def _pairs(n, seed, lower=False):
    rng = np.random.default_rng(seed)

    def hemi(k):
        v = rng.normal(size=(k, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v[:, 2] = np.abs(v[:, 2]) + 1e-3
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    wo, wi = hemi(n), hemi(n)
    if lower:
        wi[:, 2] *= -1.0
    return wo, wi


def test_zero_below_horizon():
    rng = np.random.default_rng(3)
    wo, wi = _pairs(64, 1, lower=True)
    with _x64():
        for _ in range(3):
            p = _random_opaque(rng)
            f = evaluator(FULL_OPAQUE)(as_arrays(p, jnp.float64), jnp.asarray(wo), jnp.asarray(wi))
            assert np.all(np.asarray(f) == 0.0)


@pytest.mark.parametrize("height_correlated", [False, True], ids=["separable", "height_correlated"])
def test_reciprocity_without_coat_and_fuzz(height_correlated):
    rng = np.random.default_rng(5)
    wo, wi = _pairs(64, 2)
    s = Structure(metal=True, dielectric=True, specular=True, diffuse=True, anisotropic=True,
                  height_correlated=height_correlated)
    with _x64():
        for _ in range(3):
            p = _random_opaque(rng) | dict(coat_weight=0.0, fuzz_weight=0.0, thin_film_weight=0.0)
            pa = as_arrays(p, jnp.float64)
            f = np.asarray(evaluator(s)(pa, jnp.asarray(wo), jnp.asarray(wi))) / wi[:, 2:3]
            g = np.asarray(evaluator(s)(pa, jnp.asarray(wi), jnp.asarray(wo))) / wo[:, 2:3]
            np.testing.assert_allclose(f, g, rtol=1e-6, atol=1e-9)


# ----------------------------------------------------------------------------------------------------------
# Derivatives
# ----------------------------------------------------------------------------------------------------------


def _flatten(params):
    return np.concatenate([np.atleast_1d(np.asarray(params[k], dtype=np.float64)) for k in FLOATS + COLOURS])


def _unflatten(x, dtype):
    out, i = {}, 0
    for k in FLOATS:
        out[k] = x[i].astype(dtype)
        i += 1
    for k in COLOURS:
        out[k] = x[i:i + 3].astype(dtype)
        i += 3
    return out


_JAC = {}


def jacobian_fn(structure):
    """(value(x, wo, wi), jvp(x, t, wo, wi), None), jitted once per structure."""
    if structure not in _JAC:
        def f(x, wo, wi):
            return evaluate_bsdf(_unflatten(x, x.dtype), wo, wi, structure)

        def jvp(x, t, wo, wi):
            return jax.jvp(lambda y: f(y, wo, wi), (x,), (t,))[1]

        _JAC[structure] = (jax.jit(f), jax.jit(jvp), None)
    return _JAC[structure]


def test_jacfwd_matches_finite_differences():
    p = defaults() | dict(base_metalness=0.3, coat_weight=0.6, coat_roughness=0.3, fuzz_weight=0.4,
                          specular_roughness=0.45, base_diffuse_roughness=0.3, thin_film_weight=0.5,
                          thin_film_thickness=0.35, specular_roughness_anisotropy=0.3, coat_color=(0.9, 0.7, 0.5))
    with _x64():
        wo = jnp.asarray(direction(35.0, 10.0))
        wi = jnp.asarray(direction(50.0, 170.0))
        f, jvp, _ = jacobian_fn(FULL_OPAQUE)
        x = jnp.asarray(_flatten(p))
        names = [k for k in FLOATS] + [f"{k}.{c}" for k in COLOURS for c in "rgb"]
        for name in ("base_metalness", "specular_roughness", "coat_weight", "coat_ior", "fuzz_roughness",
                     "base_color.g", "coat_color.r", "specular_ior", "thin_film_thickness"):
            i = names.index(name)
            h = 1e-6
            e = np.zeros(x.shape)
            e[i] = 1.0
            d = np.asarray(jvp(x, jnp.asarray(e), wo, wi))
            fd = (np.asarray(f(x + h * e, wo, wi)) - np.asarray(f(x - h * e, wo, wi))) / (2 * h)
            np.testing.assert_allclose(d, fd, rtol=1e-4, atol=1e-7, err_msg=name)


def _bound_materials():
    lo, hi = {}, {}
    for k in FLOATS + COLOURS:
        spec = PARAMETERS[k]
        a, b = spec.range
        a = a if not spec.range_open[0] else 1e-3
        b = b if math.isfinite(b) else (spec.norm[1] if spec.norm else 10.0)
        n = 3 if spec.type == "color3" else 1
        lo[k] = (a,) * 3 if n == 3 else a
        hi[k] = (b,) * 3 if n == 3 else b
    return [defaults() | lo, defaults() | hi]


THIN_TRANSLUCENT = Structure(metal=True, dielectric=True, specular=True, diffuse=True, subsurface=True,
                             transmission=True, coat=True, fuzz=True, thin_film=True, thin_walled=True,
                             anisotropic=True, coat_anisotropic=True, opacity=True)
BULK_TRANSLUCENT = Structure(metal=True, dielectric=True, specular=True, diffuse=True, subsurface=True,
                             transmission=True, transmission_tint=True, dispersion=True, coat=True, fuzz=True,
                             thin_film=True, anisotropic=True, coat_anisotropic=True, opacity=True)


@pytest.mark.parametrize(
    "structure,dtype",
    # thin_walled-f64 has every opaque lobe too, so the opaque model is covered in both dtypes.
    # The height-correlated masking form: every lobe of the bulk model in float32 (the riskier dtype).
    [(FULL_OPAQUE, "float32"), (BULK_TRANSLUCENT, "float32"), (THIN_TRANSLUCENT, "float64"),
     (BULK_TRANSLUCENT.with_masking("height_correlated"), "float32")],
    ids=["opaque-f32", "bulk_translucent-f32", "thin_walled-f64", "bulk_translucent-height_correlated-f32"],
)
def test_finite_values_and_jacobians_at_bounds(structure, dtype):
    """Values and Jacobians w.r.t. every float and colour parameter are finite at the closed bounds (all low, all
    high, defaults) and grazing directions.  The Jacobian is probed by a forward-mode product J t with a dense
    random tangent t (every entry in [0.5, 1.5]): a NaN or inf in any column of J shows up in J t.  (A full
    jacfwd of ~60 columns compiles for minutes on 2 cores.)"""
    grazing = direction(89.99, 0.0)
    dirs = [
        (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])),
        (grazing, direction(89.99, 180.0)),
        (direction(30.0, 0.0), grazing),
        (grazing, -direction(30.0, 0.0)),
        (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])),
        (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),  # exactly grazing view
    ]
    wo = np.stack([d[0] for d in dirs])
    wi = np.stack([d[1] for d in dirs])
    ctx = _x64() if dtype == "float64" else jax.enable_x64(False)
    with ctx:
        dt = jnp.float64 if dtype == "float64" else jnp.float32
        f, jvp, _ = jacobian_fn(structure)
        t = jnp.asarray(np.random.default_rng(11).uniform(0.5, 1.5, _flatten(defaults()).shape), dt)
        for p in _bound_materials() + [defaults()]:
            x = jnp.asarray(_flatten(p), dt)
            a, b = jnp.asarray(wo, dt), jnp.asarray(wi, dt)
            v = np.asarray(f(x, a, b))
            g = np.asarray(jvp(x, t, a, b))
            assert np.all(np.isfinite(v)), v
            assert np.all(np.isfinite(g)), np.argwhere(~np.isfinite(g))


def test_emission_finite_and_attenuated():
    p = defaults() | dict(emission_luminance=10.0, emission_color=(1.0, 0.5, 0.2))
    wo = jnp.asarray(np.stack([direction(t) for t in (0.0, 45.0, 89.99)]))
    with _x64():
        bare = np.asarray(evaluate_emission(p, wo))
        np.testing.assert_allclose(bare, np.broadcast_to([10.0, 5.0, 2.0], bare.shape), rtol=1e-12)
        coated = np.asarray(evaluate_emission(p | dict(coat_weight=1.0, coat_color=(0.81, 0.81, 0.25)), wo))
        # normal view: one pass through the coat = sqrt(coat_color)
        np.testing.assert_allclose(coated[0], bare[0] * np.sqrt([0.81, 0.81, 0.25]), rtol=1e-9)
        assert np.all(np.diff(coated[:, 2]) < 0.0)  # darker towards grazing
        fuzzy = np.asarray(evaluate_emission(p | dict(fuzz_weight=1.0), wo))
        assert np.all(fuzzy < bare) and np.all(fuzzy > 0.0)


# ----------------------------------------------------------------------------------------------------------
# Specialisation
# ----------------------------------------------------------------------------------------------------------


def _subjaxprs(eqn):
    for v in eqn.params.values():
        if hasattr(v, "jaxpr") and hasattr(v.jaxpr, "eqns"):
            yield v.jaxpr
        elif hasattr(v, "eqns"):
            yield v


def _equations(structure):
    p = as_arrays(defaults(), jnp.float32)
    wo = jnp.zeros((4, 3), jnp.float32)
    jaxpr = jax.make_jaxpr(lambda p, a, b: evaluate_bsdf(p, a, b, structure))(p, wo, wo)

    def count(j):
        n = 0
        for e in j.eqns:
            n += 1
            for sub in _subjaxprs(e):
                n += count(sub)
        return n

    return count(jaxpr.jaxpr)


def test_traced_parameters_evaluate_the_model_without_a_structure():
    """``jax.jacfwd(lambda p: evaluate_bsdf(p, wo, wi))(params)``, the first thing a notebook user tries, works:
    a traced value is not known on the host, so every lobe it could switch on is evaluated (all traced: the full
    model, :func:`full_structure`), while the concrete values still leave out what they switch off.  Its
    derivatives are those of the explicit full-structure call."""
    from openpbr_fit import full_structure

    fixed = defaults() | dict(base_metalness=0.25, transmission_weight=0.3, transmission_color=(0.9, 0.5, 0.2))
    traced = {"coat_weight": jnp.float32(0.4), "specular_roughness": jnp.float32(0.3),
              "transmission_depth": jnp.float32(0.5)}
    wo = jnp.asarray([direction(35.0, 10.0), direction(60.0, 100.0)], jnp.float32)
    wi = jnp.asarray([direction(50.0, 170.0), direction(120.0, 280.0)], jnp.float32)  # reflection, transmission
    seen = []

    def bsdf(q, structure=None):
        if structure is None:
            seen.append(structure_of({**fixed, **q}))
        return evaluate_bsdf({**fixed, **q}, wo, wi, structure)

    got = jax.jit(jax.jacfwd(bsdf))(traced)
    # the traced coat weight and depth switch the coat and the per-entry tint on; the concrete zeros (fuzz, film,
    # subsurface, dispersion) keep their lobes out
    assert seen[0].coat and seen[0].any_depth and not (seen[0].fuzz or seen[0].thin_film or seen[0].subsurface)
    full = jax.jit(jax.jacfwd(lambda q: bsdf(q, full_structure(False))))(traced)
    for name in traced:
        np.testing.assert_allclose(np.asarray(got[name]), np.asarray(full[name]), rtol=1e-5, atol=1e-8,
                                   err_msg=name)
    assert np.all(np.asarray(got["coat_weight"]) != 0.0)
    # the values are the material's own (specialised) evaluation's, with the tint that transmission_depth decides
    for depth in (0.5, 0.0):
        q = dict(traced, transmission_depth=jnp.float32(depth))
        concrete = {**fixed, **{k: float(v) for k, v in q.items()}}
        np.testing.assert_allclose(np.asarray(jax.jit(bsdf)(q)), np.asarray(evaluate_bsdf(concrete, wo, wi)),
                                   rtol=2e-6, atol=1e-8, err_msg=str(depth))
    emitted = jax.jit(lambda lum: evaluate_emission({"emission_luminance": lum}, wo))(jnp.float32(2.0))
    np.testing.assert_allclose(np.asarray(emitted), np.asarray(evaluate_emission({"emission_luminance": 2.0}, wo)),
                               rtol=1e-6)
    with pytest.raises(TypeError, match="thin-walled mode"):
        jax.vmap(lambda t: structure_of({"geometry_thin_walled": t}))(jnp.asarray([True, False]))


def test_static_specialisation():
    diffuse_only = structure_of(dict(specular_weight=0.0))
    assert diffuse_only == Structure(metal=False, dielectric=True, specular=False, diffuse=True)
    assert structure_of(dict(base_metalness=1.0)).dielectric is False
    assert structure_of(dict(coat_weight=0.5)).coat is True
    assert structure_of(dict(emission_luminance=0.0, fuzz_weight=0.0)).emission is False
    n_small, n_full = _equations(diffuse_only), _equations(FULL_OPAQUE)
    assert n_small < 0.25 * n_full, (n_small, n_full)


def test_masking_option():
    """evaluate_bsdf(..., masking=...) selects the lobes' masking form: the height-correlated G2 is larger where
    both directions are grazing (so is a rough metal's value there), equal at normal incidence up to the
    compensation lobe; the structure carries the choice; a wrong name is refused with the allowed values."""
    p = defaults() | dict(base_metalness=1.0, base_color=WHITE, specular_color=WHITE, specular_roughness=0.7)
    wo = np.stack([direction(80.0, 0.0), direction(0.0)])
    wi = np.stack([direction(80.0, 150.0), direction(0.0)])
    with _x64():
        s = structure_of(p)
        sep = np.asarray(evaluate_bsdf(p, jnp.asarray(wo), jnp.asarray(wi)))
        cor = np.asarray(evaluate_bsdf(p, jnp.asarray(wo), jnp.asarray(wi), masking="height_correlated"))
        via = np.asarray(evaluate_bsdf(p, jnp.asarray(wo), jnp.asarray(wi), s.with_masking("height_correlated")))
    np.testing.assert_array_equal(cor, via)
    assert s.masking == "separable" and s.with_masking("height_correlated").masking == "height_correlated"
    assert np.all(cor[0] > 1.05 * sep[0]), (sep, cor)
    np.testing.assert_allclose(cor[1], sep[1], rtol=0.02)
    with pytest.raises(ValueError, match="separable.*height_correlated"):
        evaluate_bsdf(p, jnp.asarray(wo), jnp.asarray(wi), masking="smith")
    with pytest.raises(TypeError, match="with_masking"):  # a name where the flag goes would mean True
        Structure(height_correlated="separable")
