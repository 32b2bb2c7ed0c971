"""The fitter on small captures rendered by our own renderer (noise-free and noisy), and the CLI.

All fits here share one scene (24x24 sphere, 8 lights), so that JAX compiles each structure's
solver once and the tests reuse it.
"""

import json

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit._cli import main
from tests._scenes import sphere_scene, write_scene

PLASTIC = {"base_color": (0.7, 0.12, 0.08), "specular_roughness": 0.25, "specular_ior": 1.5}
GLOSSY = {"base_color": (0.2, 0.4, 0.6), "specular_roughness": 0.05, "specular_ior": 1.45}
GOLD = {"base_metalness": 1.0, "base_color": (0.93, 0.79, 0.37), "specular_color": (0.99, 0.98, 0.9),
        "specular_roughness": 0.3}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene"), sphere_scene())


def _capture(tmp_path_factory, scene, material, name, **kw):
    out = tmp_path_factory.mktemp("cap") / name
    opf.write_capture(out, opf.Material(material), scene, **kw)
    return out


@pytest.fixture(scope="module")
def plastic(tmp_path_factory, scene):
    return _capture(tmp_path_factory, scene, PLASTIC, "plastic")


@pytest.fixture(scope="module")
def plastic_fit(plastic):
    return opf.fit(plastic, structure="dielectric")


def _check_recovered(result, truth):
    for name, value in truth.items():
        got = result.parameters[name]
        if name.endswith("_ior"):
            assert abs(got - value) <= 0.02 * value, (name, got, value)
        elif isinstance(value, tuple):
            assert np.max(np.abs(np.subtract(got, value))) <= 0.01, (name, got, value)
        else:
            assert abs(got - value) <= 0.01, (name, got, value)


def test_noise_free_dielectric_is_recovered(plastic_fit):
    r = plastic_fit
    assert r.converged
    assert r.metrics["relative_rmse"] <= 1e-4
    _check_recovered(r, PLASTIC)
    # truths on a closed bound come back on the bound
    assert r.parameters["base_diffuse_roughness"] <= 1e-3
    assert min(r.parameters["specular_color"]) >= 1 - 1e-3
    assert r.parameters["base_metalness"] == 0.0


def test_result_reports_what_the_contract_asks(plastic_fit, tmp_path):
    r = plastic_fit
    sec = r.fit_section()
    for key in ("solver", "free", "frozen", "disabled", "iterations", "wall_time_s", "compile_time_s", "metrics",
                "per_image", "samples_used", "samples_dropped", "std_errors", "strongest_correlations",
                "candidates", "undetermined", "residual_whiteness"):
        assert key in sec, key
    # the capture's pixels have neighbours: the final residual's noise test covers every sample's pairs
    assert sec["residual_whiteness"]["pairs"] == r.whiteness.pairs > len(r.samples)
    assert "within_rounding" not in sec  # an EXR capture: its values carry no code rounding
    assert len(sec["per_image"]) == 8 and all(row["relative_rmse"] < 1e-3 for row in sec["per_image"])
    assert sec["samples_used"] == r.samples_used > 0 and sec["samples_dropped"]["miss"] > 0
    # transmission cannot be seen in reflection: reported, not invented
    assert "transmission_weight" in r.undetermined and r.parameters["transmission_weight"] == 0.0
    assert "coat_weight" in r.frozen or "coat_weight" in r.disabled
    se = r.std_errors["specular_roughness"]
    assert se is not None and 0 < se < 1e-3
    path = tmp_path / "m.json"
    r.material.save(path)
    doc = json.loads(path.read_text())
    assert doc["format"] == "openpbr-material" and doc["fit"]["structure"] == "dielectric"
    assert opf.Material.load(path).parameters["specular_ior"] == pytest.approx(r.parameters["specular_ior"])
    text = repr(r)
    assert "specular_roughness" in text and "relative RMSE" in text


@pytest.fixture(scope="module")
def plastic_as_metal(plastic):
    """A red plastic fitted as a metal (which it cannot be)."""
    return opf.fit(plastic, structure="metal", multistart=False)


def test_a_misfit_that_is_not_noise_is_reported(plastic_fit, plastic_as_metal):
    """The smooth misfit is warned of, as is what it means for the standard errors; the exact fit of the
    right structure warns of nothing."""
    assert not plastic_fit.warnings, plastic_fit.warnings
    r = plastic_as_metal
    assert r.metrics["relative_rmse"] > 0.01 and not r.whiteness.plausible
    from openpbr_fit.fitting import MISFIT

    misfit = [w for w in r.warnings if w.startswith(MISFIT)]
    assert len(misfit) == 1 and "understate the uncertainty" in misfit[0], r.warnings
    assert f"{r.whiteness.correlation:.3f}" in misfit[0]
    assert "darker than 1 %" not in misfit[0]  # the misfit is in the lit values, not in the dim ones
    assert misfit[0] in r.fit_section()["warnings"]


def test_misfit_warning_conditions():
    from openpbr_fit.fitting import SearchConfig, Whiteness, misfit_warning

    significance = SearchConfig().significance

    def warning(r, obs, white, rel, within, floor=0.01):
        return misfit_warning(r, obs, white, rel, within, floor, significance)

    rng = np.random.default_rng(3)
    obs = np.concatenate([np.full((900, 3), 1.0), np.full((100, 3), 1e-4)])  # 10 % of the values dim
    smooth, noise = Whiteness(0.9, 0.001, 1.2, 5000), Whiteness(0.001, 0.002, 4.0, 5000)
    r = rng.normal(0.0, 0.05, obs.shape)
    assert warning(r, obs, noise, 0.05, None) is None  # noise
    assert warning(r, obs, smooth, 0.5 * significance, None) is None  # below the significance floor
    assert warning(r, obs, smooth, 0.05, 0.995) is None  # an integer image within its rounding
    assert warning(r, obs, None, 0.05, None) is None  # samples without neighbours cannot show it
    assert warning(r, obs, Whiteness(0.9, 0.001, 1.2, 50), 0.05, None) is None  # too few pairs
    text = warning(r, obs, smooth, 0.05, None)
    assert text and "0.900 ± 0.001" in text and "darker than" not in text
    assert "isolated pixels" in warning(r, obs, Whiteness(0.0, 0.001, 40.0, 5000), 0.05, None)
    # most of the misfit in the dim 10 % of the values: said, with its shares
    r_dim = np.where(obs < 0.01, 1.0, 0.1)  # squares: 100 x 1 against 900 x 0.01
    text = warning(r_dim, obs, smooth, 0.05, None)
    assert "92 % of the squared residual is in the 10 % of values darker than 1 %" in text, text
    assert "--weight-floor" in text  # and what weighs them less
    assert "darker than 5 %" in warning(r_dim, obs, smooth, 0.05, None, floor=0.05)


def test_the_weight_floor_is_an_option(plastic, plastic_fit, plastic_as_metal, tmp_path, capsys):
    from openpbr_fit.fitting import weights as _weights

    obs = np.array([[0.0, 1.0, 2.0], [2.0, 3.0, 0.0]])
    np.testing.assert_allclose(_weights(obs, 0.1), 1.0 / (obs + 0.1 * obs.mean(axis=0) + 1e-6))
    # an exact fit stays exact, and the result names its floor
    r = opf.fit(plastic, structure="dielectric", multistart=False, weight_floor=0.1)
    assert r.metrics["relative_rmse"] <= 1e-4
    _check_recovered(r, PLASTIC)
    assert " 0.1 mean|obs_c|" in r.fit_section()["residual"]
    assert " 0.01 mean|obs_c|" in plastic_fit.fit_section()["residual"]
    # the solve minimised the new weights' cost: under them its prediction beats the default floor's
    m = opf.fit(plastic, structure="metal", multistart=False, weight_floor=0.1)
    obs = np.asarray(m.samples.observed, dtype=float)
    w = _weights(obs, 0.1)
    cost = [float(np.sum(((np.asarray(x.predicted) - obs) * w) ** 2)) for x in (m, plastic_as_metal)]
    assert cost[0] < 0.98 * cost[1], cost
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x"):
        with pytest.raises(ValueError, match="weight_floor"):
            opf.fit(plastic, weight_floor=bad)
    out = tmp_path / "m.json"
    assert main(["fit", str(plastic), "-o", str(out), "--weight-floor", "0", "--no-cache"]) == 2
    assert "--weight-floor" in capsys.readouterr().err and not out.exists()


def test_glossy_truth_escapes_the_broad_lobe_minimum(tmp_path_factory, scene, plastic_fit):
    cap = _capture(tmp_path_factory, scene, GLOSSY, "glossy")
    start = {"specular_roughness": 0.3}  # the default start; multi-start must find 0.05
    r = opf.fit(cap, structure="dielectric", init=start)
    assert abs(r.parameters["specular_roughness"] - 0.05) <= 0.01
    assert r.metrics["relative_rmse"] <= 1e-3
    single = opf.fit(cap, structure="dielectric", init=start, multistart=False)
    assert single.candidate.cost >= r.candidate.cost  # one start is never better than the search


def test_metal_is_recovered(tmp_path_factory, scene):
    cap = _capture(tmp_path_factory, scene, GOLD, "gold")
    r = opf.fit(cap, structure="metal")
    assert r.parameters["base_metalness"] == 1.0
    assert r.metrics["relative_rmse"] <= 1e-4
    _check_recovered(r, {k: v for k, v in GOLD.items() if k != "base_metalness"})


def test_masking_option_fits_a_capture_of_that_form(tmp_path_factory, scene, tmp_path, capsys):
    """A rough metal rendered with the height-correlated masking (`render --masking`) is reproduced and recovered
    by a fit with the same form (`fit --masking`), recorded in the fit section; the default separable form
    cannot reproduce it as well.  A wrong form is refused before anything is written."""
    truth = dict(GOLD, specular_roughness=0.6)
    cap = tmp_path_factory.mktemp("cap") / "gold_hc"
    assert main(["render", _material_file(tmp_path, truth), "--like", str(scene),
                 "-o", str(cap), "--masking", "height_correlated"]) == 0
    r = opf.fit(cap, structure="metal", masking="height_correlated")
    assert r.material.fit["masking"] == "height_correlated" and "height_correlated masking" in repr(r)
    assert r.metrics["relative_rmse"] <= 1e-4
    _check_recovered(r, {k: v for k, v in truth.items() if k != "base_metalness"})
    # a fitted material renders with the form it was fitted with, unless told otherwise
    as_fitted = opf.render_capture(r.material, scene)["images"][3]
    np.testing.assert_array_equal(as_fitted, opf.render_capture(r.material, scene, masking="height_correlated")["images"][3])
    assert np.max(np.abs(as_fitted - opf.render_capture(r.material, scene, masking="separable")["images"][3])) > 1e-3
    with pytest.raises(ValueError, match="fit.masking"):
        opf.render_capture(opf.Material(truth, fit={"masking": "smith"}), scene)
    other = opf.fit(cap, structure="metal")
    assert other.material.fit["masking"] == "separable"
    assert other.metrics["relative_rmse"] > 10 * max(r.metrics["relative_rmse"], 1e-5)
    out = tmp_path / "m.json"
    with pytest.raises(SystemExit) as stop:  # argparse's choices
        main(["fit", str(cap), "-o", str(out), "--masking", "smith", "--no-cache"])
    assert stop.value.code == 2
    assert "--masking" in capsys.readouterr().err and not out.exists()
    with pytest.raises(ValueError, match="height_correlated"):
        opf.fit(cap, masking="smith")


def _material_file(folder, values):
    path = folder / "truth.json"
    opf.Material(values).save(path)
    return str(path)


def test_glossy_gold_from_the_independent_renderer(tmp_path):
    """tests/data/captures/gold: Adobe's openpbr-bsdf render of a gold sphere at roughness 0.02 (96x96, 12
    lights).  Its highlights are a few pixels; elsewhere the values are ~0 and a spurious grazing lobe of ours
    (the compensation lobe's table ratio at low roughness) once made a dark, broad metal the better fit."""
    from pathlib import Path

    folder = Path(__file__).parent / "data" / "captures" / "gold"
    truth = opf.Material.load(folder / "ground_truth.json").parameters
    r = opf.fit(folder)
    assert r.candidate.label == "metal"
    obs = np.asarray(r.samples.observed)
    image_rmse = float(np.sqrt(np.sum((r.predicted - obs) ** 2) / np.sum(obs ** 2)))
    assert image_rmse <= 0.02
    assert abs(r.parameters["specular_roughness"] - truth["specular_roughness"]) <= 0.005
    assert np.max(np.abs(np.subtract(r.parameters["base_color"], truth["base_color"]))) <= 0.05


def test_structure_search_picks_dielectric_for_plastic(plastic, plastic_fit):
    r = opf.fit(plastic)
    assert r.candidate.label == "dielectric"
    labels = [c.label for c in r.candidates]
    assert any(l.startswith("metal") for l in labels)  # the alternative base was fitted and scored
    # the dielectric base reproduces the noise-free capture below the significance floor, so the search
    # stops there: no layer candidate was tried
    assert sorted(labels) == ["dielectric+anisotropic", "metal+anisotropic"]
    best = min(r.candidates, key=lambda c: c.bic)
    assert best.base == "dielectric"
    # anisotropy was free in the base and ended on its bound 0, so the structure drops it
    assert r.parameters["specular_roughness_anisotropy"] == 0.0 and not r.structure.anisotropic


def test_noisy_capture_reaches_the_noise_floor_and_errors_cover_truth(tmp_path_factory, scene, plastic_fit):
    sigma = 0.01
    covered, total, ratios = 0, 0, []
    for seed in range(6):
        cap = _capture(tmp_path_factory, scene, PLASTIC, f"noisy{seed}", noise=sigma, seed=seed)
        r = opf.fit(cap, structure="dielectric", multistart=False, init=PLASTIC)
        # residuals are relative, so the relative RMSE against the noisy data estimates sigma
        obs = np.asarray(r.samples.observed)
        rel = (r.predicted - obs) / np.abs(obs).clip(1e-6)
        ratios.append(float(np.sqrt(np.mean(rel ** 2))) / sigma)
        for name in ("specular_roughness", "specular_ior"):
            se = r.std_errors[name]
            total += 1
            covered += abs(r.parameters[name] - PLASTIC[name]) <= 2.0 * se
    assert max(ratios) <= 1.05
    assert covered / total >= 0.7  # 2-sigma intervals: nominal 95 %


def test_cli_fit_writes_outputs_atomically_and_refuses_to_overwrite(plastic, tmp_path, capsys):
    out = tmp_path / "fitted.json"
    mtlx = tmp_path / "fitted.mtlx"
    args = ["fit", str(plastic), "-o", str(out), "--mtlx", str(mtlx), "--structure", "dielectric", "--no-cache",
            "--report", str(tmp_path / "report")]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "dielectric" in err and "wrote" in err
    doc = json.loads(out.read_text())
    assert doc["fit"]["converged"] is True
    assert opf.validate_mtlx_string(mtlx.read_text())[0]
    assert opf.Material.load(mtlx).parameters["specular_roughness"] == pytest.approx(
        doc["parameters"]["specular_roughness"], abs=1e-6)
    pngs = sorted(p.name for p in (tmp_path / "report").iterdir())
    assert "cost_vs_time.png" in pngs and "image_000.png" in pngs and "report.json" in pngs
    before = out.read_text()
    assert main(args) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err
    assert out.read_text() == before


def test_bad_capture_fails_before_the_solve(tmp_path, capsys):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "capture.json").write_text(json.dumps({**sphere_scene(), "colour_space": "lin_ap1"}))
    out = tmp_path / "m.json"
    assert main(["fit", str(folder), "-o", str(out), "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert "capture.json" in err and "colour_space" in err
    assert not out.exists()


def test_freeze_and_free_options(plastic, plastic_fit):
    r = opf.fit(plastic, structure="dielectric", freeze={"specular_ior": 1.6}, multistart=False)
    assert r.parameters["specular_ior"] == 1.6 and "specular_ior" not in r.free
    assert r.frozen["specular_ior"] == "fixed by the user"
    with pytest.raises(ValueError, match="bogus"):
        opf.fit(plastic, free=["bogus"])
    with pytest.raises(ValueError, match="solver"):
        opf.fit(plastic, solver="newton")


def test_frozen_colour_is_kept_exactly(plastic, plastic_fit):
    r = opf.fit(plastic, structure="dielectric", freeze={"specular_color": (1.0, 1.0, 1.0)}, multistart=False)
    assert r.parameters["specular_color"] == (1.0, 1.0, 1.0) and "specular_color" not in r.free
    assert r.parameters["fuzz_color"] == (1.0, 1.0, 1.0)  # an absent layer's inputs are left as given


def test_stock_gauss_newton_runs_finite_and_says_why_it_stopped(plastic):
    """The stock solvers' steps use an SVD least-squares solve: a column of J that a saturated sigmoid zeroes
    no longer makes the step non-finite.  A stop short of the tolerance is reported with optimistix's reason."""
    r = opf.fit(plastic, solver="gauss-newton", structure="dielectric", max_steps=3, multistart=False)
    assert not r.converged
    assert np.isfinite(r.metrics["relative_rmse"])
    assert any("gauss-newton solver stopped" in w and "maximum number of steps" in w for w in r.warnings), r.warnings
    d = opf.fit(plastic, solver="dogleg", structure="dielectric", max_steps=60, multistart=False)
    assert np.isfinite(d.metrics["relative_rmse"]) and d.metrics["relative_rmse"] < 0.05


def test_stock_solver_multistart_is_screened_by_lm_then_solved_by_it(plastic, plastic_fit):
    """With several starts, a stock solver's candidate is screened by short lm runs (each start's full
    solve took minutes), and the named solver then solves from the best start."""
    from openpbr_fit.fitting import StartsConfig

    starts = StartsConfig()
    r = opf.fit(plastic, solver="gauss-newton", structure="dielectric")
    # every start screened (as many lm steps), the best quarter halved (twice as many more), the best solved on
    first = r.candidates[0]
    assert first.iterations > 3 * starts.screen_steps  # screened, halved, then the named solver's own steps
    assert r.solver == "gauss-newton" and r.metrics["relative_rmse"] < 1e-3
    assert r.fit_section()["solver"] == "gauss-newton"
    _check_recovered(r, PLASTIC)
    # one start only: the named solver from the start (no screening)
    one = opf.fit(plastic, solver="gauss-newton", structure="dielectric", multistart=False, max_steps=2)
    assert one.candidates[0].iterations <= 2
