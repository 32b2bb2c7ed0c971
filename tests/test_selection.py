"""Model selection under mismatch: samples held out of every solve, layers that must earn their place there and
mean what they say, values on the solver's limit warned of, and tables judged like captures (direction-space
neighbours, the report's slices and spheres)."""

import json

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit import fitting
from openpbr_fit._cli import main

GREY = {"base_color": (0.45, 0.35, 0.25), "specular_roughness": 0.35, "specular_ior": 1.5}


def _directions(n, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, n, 3))
    v[..., 2] = np.abs(v[..., 2]) + 0.15
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return v[0], v[1]


def _table(tmp_path, name, values, n=4000, seed=0, darken=0.0, noise=0.0):
    """A table of ``values`` rendered with our BSDF, times (cos theta_o)^darken: a grazing darkening that no
    OpenPBR layer makes (a mismatch), with relative noise."""
    wo, wi = _directions(n, seed)
    f = np.asarray(opf.evaluate_bsdf(opf.Material(values).parameters, wo, wi), dtype=float)
    f = f * wo[:, 2:3] ** darken * (1.0 + noise * np.random.default_rng(seed + 1).normal(size=f.shape))
    path = tmp_path / f"{name}.npz"
    opf.write_table(path, wo, wi, f)
    return path


def test_samples_are_held_out_by_image_or_at_random():
    from openpbr_fit._capture import SamplesMeta

    cfg = fitting.FitConfig()
    many = cfg.search.heldout_images  # a capture of this many images holds out whole ones
    meta = SamplesMeta(source="capture", width=20, height=20, lights_per_image=(1,) * many)
    samples = opf.Samples.from_arrays(*_samples_like(400 * many), image=np.repeat(np.arange(many), 400), meta=meta)
    parts = fitting.split(samples, cfg)
    held_images = np.unique(np.asarray(parts.heldout.image))
    assert list(held_images) == list(range(2, many, 5))  # every fifth image from the third: other lights, whole
    assert len(parts.training) + len(parts.heldout) == len(samples)
    assert set(parts.train_index) | set(parts.heldout_index) == set(range(len(samples)))
    few = SamplesMeta(source="capture", width=40, height=40, lights_per_image=(1,) * 8)  # 8 images: pixels
    parts = fitting.split(opf.Samples.from_arrays(*_samples_like(), image=np.repeat(np.arange(8), 1000), meta=few),
                          cfg)
    assert len(np.unique(np.asarray(parts.heldout.image))) == 8 and 0.15 < len(parts.heldout) / 8000 < 0.25
    table = opf.Samples.from_arrays(*_samples_like())
    rows = fitting.split(table, cfg)
    assert 0.15 < len(rows.heldout) / len(table) < 0.25  # a fifth at random
    small = table.select(np.arange(600))
    assert fitting.split(small, cfg).heldout is None  # too few to hold any out
    assert fitting.split(table, fitting.FitConfig(search=fitting.SearchConfig(heldout_share=0.0))).heldout is None


def _samples_like(n=8000):
    wo, wi = _directions(n, 3)
    return wo, wi, np.full((n, 3), 0.1)


def test_layers_that_do_not_mean_what_they_say():
    base = opf.Material(GREY).parameters
    assert fitting.layer_problem({**base, "fuzz_weight": 1.0, "fuzz_color": (0.01, 0.0, 0.02)}, "fuzz")
    assert not fitting.layer_problem({**base, "fuzz_weight": 1.0, "fuzz_color": (0.5, 0.4, 0.3)}, "fuzz")
    assert fitting.layer_problem({**base, "fuzz_weight": 0.11, "fuzz_color": (0.0, 0.0, 0.0)}, "fuzz")
    assert not fitting.layer_problem({**base, "fuzz_weight": 0.03, "fuzz_color": (0.0, 0.0, 0.0)}, "fuzz")
    assert "too thin" in fitting.layer_problem({**base, "thin_film_weight": 1.0, "thin_film_thickness": 0.03},
                                               "thin_film")
    # a layer's IOR on the solver's limit is warned of, not refused
    assert not fitting.layer_problem({**base, "coat_weight": 1.0, "coat_ior": 3.0}, "coat")
    on_top = fitting.warnings_for({**base, "coat_weight": 1.0, "coat_ior": 3.0}, ["coat_ior"])
    assert len(on_top) == 1 and "coat_ior ends at 3" in on_top[0] and "top" in on_top[0]
    assert not fitting.warnings_for({**base, "coat_weight": 1.0, "coat_ior": 1.6}, ["coat_ior"])
    assert "thin_film_ior ends at 3" in " ".join(fitting.warnings_for(
        {**base, "thin_film_weight": 1.0, "thin_film_thickness": 0.4, "thin_film_ior": 3.0}, ["thin_film_ior"]))
    # a metal that reflects a few percent is a black surface's faint reflection (black obsidian's table)
    metal = {**base, "base_metalness": 1.0, "base_color": (0.98, 0.94, 1.0)}
    assert "near-black metal" in fitting.base_problem({**metal, "specular_weight": 0.002}, "metal")
    assert not fitting.base_problem({**metal, "specular_weight": 0.2}, "metal")  # MERL nickel's
    assert not fitting.base_problem({**base, "specular_weight": 0.002}, "dielectric")
    # the final material's values that call for a warning
    warned = fitting.warnings_for({**base, "specular_ior": 3.0, "thin_film_thickness": 1.4,
                                   "fuzz_weight": 0.8, "fuzz_color": (0.0, 0.01, 0.0)},
                                  ("specular_ior", "thin_film_thickness", "fuzz_color"))
    assert any("specular_ior ends at 3, the top of the range the solver allows [1.02, 3]" in w for w in warned)
    released = fitting.warnings_for({**base, "specular_ior": 4.2}, ("specular_ior",), released=("specular_ior",))
    assert len(released) == 1 and "specular_ior = 4.2 is outside its norm range [1, 3]" in released[0]
    assert "ends at 6" in fitting.warnings_for({**base, "specular_ior": 6.0}, ("specular_ior",), ("specular_ior",))[0]
    assert any("thin_film_thickness = 1.4 is outside its norm range [0, 1]" in w for w in warned)
    assert any("the fuzz is near black" in w for w in warned)
    assert not fitting.warnings_for(base, ("specular_ior", "base_color"))


def test_a_mismatch_gets_no_layer_that_stands_in_for_it(tmp_path):
    """A dielectric whose values darken towards grazing views, as no OpenPBR layer makes them: the old rule (the
    BIC and a 2 % gain, which every parameter buys when the residual is not noise) took a near-black fuzz for a
    layer (at e51262d: dielectric+coat+fuzz+thin_film, fuzz weight 1, and no misfit warning).  Now the layer must lower the held-out cost and mean what it says; the fit keeps the dielectric, and
    says that the material does not reproduce the data."""
    path = _table(tmp_path, "darkened", GREY, darken=0.6)
    r = opf.fit(path)
    rows = r.fit_section()["candidates"]
    assert all("train_rmse" in c and "heldout_rmse" in c for c in rows)
    fuzz = [c for c in r.candidates if "fuzz" in c.layers]
    assert fuzz and any(c.implausible for c in fuzz), [(c.label, c.implausible) for c in fuzz]
    assert "fuzz" not in r.candidate.layers, r.candidate.label
    assert any(w.startswith(fitting.MISFIT) for w in r.warnings), r.warnings
    _no_layer_fits_worse_than_its_parent(r)
    assert r.metrics["heldout"]["samples"] > 0.15 * r.samples_used


def test_a_real_layer_earns_its_place_on_held_out_samples(tmp_path):
    coated = dict(GREY, coat_weight=1.0, coat_roughness=0.05, coat_ior=1.6)
    r = opf.fit(_table(tmp_path, "coated", coated, noise=0.01))
    assert r.candidate.label in ("dielectric+coat", "dielectric+anisotropic+coat"), r.candidate.label
    chosen = next(c for c in r.candidates if "coat" in c.layers and c.heldout_cost is not None and not c.implausible)
    parent = next(c for c in r.candidates if c.label == "dielectric+anisotropic")
    assert chosen.heldout_cost < (1 - fitting.SearchConfig().heldout_gain) * parent.heldout_cost
    assert not any(w.startswith(fitting.MISFIT) for w in r.warnings), r.warnings  # a table's noise is noise
    _no_layer_fits_worse_than_its_parent(r)


def _no_layer_fits_worse_than_its_parent(r):
    """A coat or fuzz candidate starts once at a faint weight of the layer, warm from its parent (nearly the
    parent's own fit), so its cost ends at most at its parent's (chrome's metal+coat had ended at twice it)."""
    by_label = {c.label: c for c in r.candidates}
    pairs = 0
    for c in r.candidates:
        for layer in set(c.layers) & {"coat", "fuzz"}:
            parent = by_label.get("+".join([c.base] + [x for x in c.layers if x != layer]))
            if parent is not None and c.converged:
                pairs += 1
                assert c.cost <= 1.001 * parent.cost, (c.label, c.cost, parent.label, parent.cost)
    assert pairs, [c.label for c in r.candidates]


def test_an_ior_beyond_its_norm_range_only_where_the_held_out_samples_demand_it(tmp_path):
    """The solver's box holds IORs in their norm range [1, 3]; a base IOR on its top is solved again with the
    released box and kept there only where the held-out cost falls by the layers' margin, with a warning."""
    bright = dict(GREY, specular_ior=4.5, specular_roughness=0.2)
    r = opf.fit(_table(tmp_path, "bright", bright, seed=4), structure="dielectric", multistart=False)
    assert r.candidate.released == ("specular_ior",)
    assert r.parameters["specular_ior"] == pytest.approx(4.5, rel=0.01)
    assert r.metrics["relative_rmse"] < 1e-3
    assert any("specular_ior = 4.5" in w and "held-out samples demand it" in w for w in r.warnings), r.warnings
    assert r.fit_section()["released"] == ["specular_ior"]
    plain = opf.fit(_table(tmp_path, "plain", GREY, seed=4), structure="dielectric", multistart=False)
    assert plain.candidate.released == () and plain.parameters["specular_ior"] == pytest.approx(1.5, rel=0.01)
    assert not any("specular_ior" in w for w in plain.warnings), plain.warnings


def test_direction_space_neighbours_tell_noise_from_a_smooth_misfit():
    wo, wi = _directions(12000, 5)  # as many as a measured table holds
    pairs = fitting.direction_pairs(wo, wi)
    assert len(pairs) > 12000 and np.all(pairs[:, 0] < pairs[:, 1])
    d = np.linalg.norm(np.concatenate([wo, wi], 1)[pairs[:, 0]] - np.concatenate([wo, wi], 1)[pairs[:, 1]], axis=1)
    assert np.median(d) < 0.25  # neighbours: a few degrees apart in each direction
    noise = np.random.default_rng(0).normal(size=(12000, 3))
    assert fitting.whiteness(0.01 * noise, pairs).white
    smooth = np.sin(4.0 * wo[:, :1]) * np.cos(3.0 * wi[:, 1:2]) * np.ones((1, 3))
    assert not fitting.whiteness(0.01 * noise + 0.01 * smooth, pairs).white


def test_log_and_mixed_residuals_agree_with_relative_ones_to_first_order():
    obs = np.array([[1.0, 0.1, 10.0], [0.0, 2.0, 0.5]])
    weight = fitting.weights(obs, 0.01)
    shift = fitting.floors(obs, 0.01)
    relative = lambda p: fitting.residual_of(p, obs, weight)
    log = lambda p: fitting.residual_of(p, obs, weight, shift)
    mixed = lambda p: fitting.residual_of(p, obs, weight, blend=shift)
    for near in (obs * (1 + 1e-4), obs * (1 - 3e-3), obs):  # both sides of the mixed residual's series
        np.testing.assert_allclose(log(near), relative(near), rtol=2e-3, atol=1e-9)
        np.testing.assert_allclose(mixed(near), relative(near), rtol=2e-3, atol=1e-9)
    far = obs * 100.0  # overshooting a highlight a hundredfold costs ln(100), not 99
    assert np.all(log(far)[obs > 0.1] < 5.0)
    # the mixed residual's square is the weighted mean of the two squares, for misses and overshoots alike
    for p in (far, obs * 0.01, obs * 3.0):
        lit = obs > 0.1
        e = (p - obs) / (obs + shift)
        l = np.log(p + shift) - np.log(obs + shift)
        m = fitting.MIXED_SHARE
        np.testing.assert_allclose(mixed(p)[lit] ** 2, (m * e ** 2 + (1 - m) * l ** 2)[lit], rtol=1e-9)
    # finite, with a finite derivative, from zero to far beyond the data, in float32 under jax
    import jax
    import jax.numpy as jnp

    def one(x):
        return fitting.residual_of(jnp.full((1, 3), x), jnp.asarray(obs[:1], jnp.float32),
                                   jnp.asarray(weight[:1], jnp.float32), blend=jnp.asarray(shift[:1], jnp.float32))
    for x in (0.0, 1e-8, 1.0, 1.0001, 1e6, 1e30):
        assert np.all(np.isfinite(one(jnp.float32(x)))) and np.all(np.isfinite(jax.jacfwd(one)(jnp.float32(x))))
    table = opf.load_table(_table_path_plastic())
    for residual, name in (("log", "log:"), ("mixed", "mixed:")):
        r = opf.fit(table, structure="dielectric", residual=residual, multistart=False)
        assert r.metrics["relative_rmse"] < 1e-4 and name in r.fit_section()["residual"]


def _table_path_plastic():
    import tempfile
    from pathlib import Path

    return _table(Path(tempfile.mkdtemp()), "plastic", GREY, n=3000, seed=9)


def test_a_table_report_draws_slices_and_spheres(tmp_path, capsys):
    path = _table(tmp_path, "grey", GREY, n=3000, seed=11)
    out, report = tmp_path / "m.json", tmp_path / "report"
    assert main(["fit", str(path), "-o", str(out), "--report", str(report), "--structure", "dielectric",
                 "--no-cache", "--quiet"]) == 0
    import OpenImageIO as oiio

    for name in ("slices.png", "spheres.png", "cost_vs_time.png"):
        spec = oiio.ImageInput.open(str(report / name)).spec()
        assert spec.width > 300 and spec.height > 200, name
    assert json.loads((report / "report.json").read_text())["structure"] == "dielectric"


def test_a_metal_fits_its_specular_weight(tmp_path):
    """specular_weight scales a metal's whole F82 curve, so with base_color it sets the curve's shape: a bright
    F0 scaled down reflects about the same at every angle, as measured metals do, where a dark F0 rises to 1 at
    grazing.  A metal base fits it (held at 1 before, no metal fit could reproduce such a table)."""
    dim = {"base_metalness": 1.0, "base_color": (0.95, 0.8, 0.5), "specular_weight": 0.4,
           "specular_roughness": 0.3}
    r = opf.fit(_table(tmp_path, "dim-metal", dim, seed=6), structure="metal", multistart=False)
    assert "specular_weight" in r.free
    assert r.parameters["specular_weight"] == pytest.approx(0.4, rel=0.02)
    assert r.parameters["base_color"] == pytest.approx(dim["base_color"], rel=0.02)
    assert r.metrics["relative_rmse"] < 1e-3
    plastic = opf.fit(_table(tmp_path, "plain", GREY, seed=6), structure="dielectric", multistart=False)
    assert "specular_weight" not in plastic.free  # degenerate with specular_ior for a dielectric


def test_a_layer_the_refine_makes_implausible_falls_back_to_the_structure_it_extends(tmp_path):
    """The search judges a layer on its subset; where the values after the refine make the layer one that does not
    mean what it says (here a coat frozen black), the fit goes back to the structure without it and records why."""
    from openpbr_fit._fit import Search, SequentialRunner, Start, fall_back, split
    from openpbr_fit._fit._data import FitOptions, Log, check_options, origin, prepare, resolved
    from openpbr_fit._fit._structure import Key

    dark = dict(GREY, coat_weight=0.3, coat_color=(0.0, 0.0, 0.0), coat_roughness=0.1)
    samples = opf.load_samples(_table(tmp_path, "dark-coat", dark, n=2000, seed=7))
    cfg = fitting.FitConfig()
    o = resolved(check_options(FitOptions("lm", "float32", 100, None, None, False, None, 0.01, "separable", "auto")),
                 samples)
    parts = split(samples, cfg)
    start = origin(parts.training, None, {"coat_color": (0.0, 0.0, 0.0)}, ())
    lines = []
    search = Search(prepare(parts.training, o, cfg, parts.heldout), start, o, cfg, Log(lines.append),
                    SequentialRunner(), lambda *a: None)
    base = Key.of("dielectric", ())
    search.candidate(base, start.start, [Start()], from_data=True)
    coated = base.plus("coat")
    search.candidate(coated, search.values_of(base), [Start({"coat_weight": 0.3})])
    assert search.values_of(coated)["coat_weight"] >= 0.05
    assert fall_back(search, coated, Log(lines.append)) == base
    assert "near-black coat" in search.seen[coated].implausible and "after the refine" in search.seen[coated].implausible
    assert any("back to dielectric" in line for line in lines)
    assert fall_back(search, base, Log(None)) is None  # nothing left to fall back from


def test_a_freed_metalness_builds_both_lobes_and_is_recovered(tmp_path):
    """``free=("base_metalness",)`` on a fixed metal or dielectric structure: the metalness starts off its bound,
    so the fit builds the dielectric lobe beside the metal one and frees the parameters it makes relevant.  It
    used to stay exactly at its start (0.98 on a metal base, 0.02 on a dielectric one), with no word: the lobe
    that would have let it move was left out of the model."""
    truth = {"base_color": (0.8, 0.6, 0.3), "base_metalness": 0.5, "specular_roughness": 0.3}
    path = _table(tmp_path, "half_metal", truth, n=3000, seed=4)
    for structure in ("metal", "dielectric"):
        r = opf.fit(path, structure=structure, free=("base_metalness",), multistart=False)
        assert r.structure.metal and r.structure.dielectric, structure
        assert "base_metalness" in r.free and "specular_ior" in r.free, r.free
        assert abs(r.parameters["base_metalness"] - 0.5) < 1e-3, (structure, r.parameters["base_metalness"])
        assert r.metrics["relative_rmse"] < 1e-4, (structure, r.metrics)
