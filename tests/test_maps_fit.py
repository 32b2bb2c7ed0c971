"""Spatially varying fits (openpbr_fit.fit_maps): maps recovered from the synthetic captures.

Every fit here is of a 24 x 24-texel window of a 128 x 128 capture in data_synthetic/ (576 texels: one tile, so
that the fits share their compiled kernels); the structure is given, but for the inlays, where the search chooses
among the bases.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import openpbr_fit as opf
from openpbr_fit._maps import NORMAL_MAP, MaterialMaps
from openpbr_fit._spatial import MapsConfig, SpatialSearch

DATA = Path(__file__).resolve().parents[1] / "data_synthetic"
SIZE = 24


def window(name: str, row: int, col: int, noise: float = 0.0, seed: int = 3) -> opf.Samples:
    """The samples of a SIZE x SIZE window of a capture (optionally with multiplicative Gaussian noise)."""
    samples = opf.load_samples(DATA / name)
    w = samples.meta.width
    pixel = np.asarray(samples.pixel)
    r, c = pixel // w, pixel % w
    sel = np.flatnonzero((r >= row) & (r < row + SIZE) & (c >= col) & (c < col + SIZE))
    part = samples.select(sel)
    if noise:
        rng = np.random.default_rng(seed)
        obs = np.asarray(part.observed) * (1.0 + noise * rng.standard_normal(np.shape(part.observed)))
        part = opf.Samples.from_arrays(part.wo, part.wi, obs, part.illuminance, part.exposure, pixel=part.pixel,
                                       image=part.image, meta=part.meta)
    return part


def truth(name: str) -> MaterialMaps:
    return MaterialMaps.load(DATA / name / "ground_truth")


def errors(result, gt: MaterialMaps, name: str) -> np.ndarray:
    """Each covered texel's largest channel error of map ``name`` (the normal's: its angle in degrees)."""
    cov = result.material.coverage
    a, b = result.material.maps[name][cov], gt.maps[name][cov]
    if name == NORMAL_MAP:
        return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))
    return np.abs(a - b).reshape(len(a), -1).max(axis=1)


def determined(result, name: str, limit: float) -> np.ndarray:
    """The covered texels whose standard error of ``name`` is below ``limit`` (the ones the data determine)."""
    cov = result.material.coverage
    return result.material.std_errors[name][cov].reshape(int(cov.sum()), -1).max(axis=1) < limit


@pytest.fixture(scope="module")
def relief():
    return fit_window("sv_relief", 48, 48, "dielectric")


def fit_window(name, row, col, structure, **kwargs):
    return opf.fit_maps(window(name, row, col, kwargs.pop("noise", 0.0)), structure=structure, **kwargs)


def test_relief_maps_are_recovered_where_the_data_determine_them(relief):
    gt = truth("sv_relief")
    assert relief.structure == "dielectric"
    for name in ("base_color", "specular_roughness"):
        det = determined(relief, name, 0.005)
        assert det.mean() > 0.9, f"{name}: only {det.mean():.1%} of texels determined"
        assert np.mean(errors(relief, gt, name)[det] <= 0.01) >= 0.99, name
    assert np.mean(errors(relief, gt, NORMAL_MAP) <= 1.0) >= 0.99
    assert relief.metrics["relative_rmse"] < 0.01 and not relief.warnings and not relief.undetermined
    # the texels outside the window have no samples: uncovered, and filled with the covered texels' mean
    cov = relief.material.coverage
    assert cov.sum() == SIZE * SIZE
    colour = relief.material.maps["base_color"]
    np.testing.assert_allclose(colour[~cov], np.broadcast_to(colour[cov].mean(0), colour[~cov].shape), atol=1e-12)
    assert np.all(relief.material.maps[NORMAL_MAP][~cov] == [0.0, 0.0, 1.0])


def test_texels_the_data_do_not_determine_hold_the_determined_mean():
    # the window's top four rows keep one image only: three residuals for six unknowns per texel
    part = window("sv_relief", 48, 48)
    row = np.asarray(part.pixel) // part.meta.width - 48
    starved = row < 4
    result = opf.fit_maps(part.select(np.flatnonzero(~starved | (np.asarray(part.image) == 0))),
                          structure="dielectric")
    cov = result.material.coverage
    rough, sd = result.material.maps["specular_roughness"][cov], result.material.std_errors["specular_roughness"][cov]
    top = (np.arange(SIZE * SIZE) // SIZE < 4)  # (the covered texels in image order: the window's rows)
    filled = sd == 1.0  # (a range-wide standard error: the range [0, 1])
    assert filled[top].mean() > 0.9 and not filled[~top].any()
    np.testing.assert_allclose(rough[filled], rough[~filled].mean(), rtol=1e-6)
    assert result.decisions["specular_roughness"].decision == "map"
    assert abs(result.decisions["specular_roughness"].undetermined - filled.mean()) < 1e-9
    assert any(w.startswith("specular_roughness: the data do not determine it at") for w in result.warnings)


def test_relief_decisions_map_what_varies_and_share_the_rest(relief):
    d = relief.decisions
    assert {n: d[n].decision for n in ("base_color", "specular_roughness", NORMAL_MAP)} == dict.fromkeys(
        ("base_color", "specular_roughness", NORMAL_MAP), "map")
    assert d["specular_ior"].decision == "shared"
    assert abs(relief.material.material["specular_ior"] - 1.5) < 0.01
    assert set(relief.material.maps) == {"base_color", "specular_roughness", NORMAL_MAP}


def test_search_finds_the_inlays_mixed_base_and_its_metalness_map():
    # the search over the bases alone (its layers are tested by the coated sample's fit): dielectric, metal and
    # mixed, each judged on held-out images; the mixed base's metalness map then holds each texel's base
    cfg = MapsConfig(search=SpatialSearch(layers=()))
    result = opf.fit_maps(window("sv_inlays", 40, 40), config=cfg)
    judged = {c["structure"]: c["heldout_cost"] for c in result.candidates}
    assert set(judged) == {"dielectric", "metal", "mixed"}
    assert result.structure == "mixed" and judged["mixed"] < 0.98 * min(judged["dielectric"], judged["metal"])
    gt = truth("sv_inlays")
    metal = gt.maps["base_metalness"][result.material.coverage]
    assert 0.2 < metal.mean() < 0.8  # (the window holds both bases)
    assert np.mean(errors(result, gt, "base_metalness") <= 0.01) >= 0.99
    assert np.mean(errors(result, gt, "base_color") <= 0.01) >= 0.99
    assert np.mean(errors(result, gt, "specular_roughness") <= 0.01) >= 0.99
    assert result.decisions[NORMAL_MAP].decision == "shared"  # the inlays are flat: no normal map
    assert NORMAL_MAP not in result.material.maps


def test_coated_base_colour_and_shared_coat_and_the_hidden_roughness_undetermined():
    result = fit_window("sv_coated", 40, 40, "dielectric+coat")  # (its weight held at 1, FULL_LAYERS)
    gt = truth("sv_coated")
    assert np.mean(errors(result, gt, "base_color") <= 0.01) >= 0.99
    shared = result.material.material
    assert abs(shared["coat_roughness"] - 0.15) < 0.01 and abs(shared["coat_ior"] - 1.5) < 0.02
    assert shared["coat_weight"] == 1.0 and result.decisions["coat_ior"].decision == "shared"
    # the coat and the base have one IOR: the base's highlight vanishes, and its roughness is no measurement at
    # any texel; its map is dropped, and the shared value is reported undetermined, with a warning
    rough = result.decisions["specular_roughness"]
    assert rough.undetermined == 1.0 and rough.decision == "shared"
    assert "specular_roughness" not in result.material.maps and "specular_roughness" in result.undetermined
    assert any(w.startswith("specular_roughness:") for w in result.warnings)
    assert set(result.undetermined) == {"specular_roughness"}  # (the coat's values and the colours are measured)
    assert result.material.fit["undetermined"] == result.undetermined
    assert result.shared_std_errors["coat_ior"] < 0.01


@pytest.fixture(scope="module")
def noisy():
    return window("sv_relief", 48, 48, 0.01), fit_window("sv_relief", 48, 48, "dielectric", noise=0.01)


def test_standard_errors_cover_the_truth_at_one_percent_noise(noisy):
    _, result = noisy
    gt = truth("sv_relief")
    cov = result.material.coverage
    z = (result.material.maps["base_color"][cov] - gt.maps["base_color"][cov]) / np.maximum(
        result.material.std_errors["base_color"][cov], 1e-12)
    inside = np.mean(np.abs(z) <= 1.96)
    assert 0.85 <= inside <= 0.99, inside  # nominal 95 %
    assert 0.005 < result.metrics["sigma"] < 0.02


def test_smoothness_prior_lowers_the_noisy_colour_error_and_its_cost_falls_every_sweep(noisy):
    from openpbr_fit._spatial._smooth import neighbours

    samples, plain = noisy
    gt = truth("sv_relief")  # (its base colour is smooth: neighbours differ by 0.0003 at the median)
    smooth = opf.fit_maps(samples, structure="dielectric", smooth={"base_color": 0.003})

    def rms(result):
        return float(np.sqrt(np.mean(errors(result, gt, "base_color") ** 2)))

    assert rms(smooth) < 0.8 * rms(plain), (rms(smooth), rms(plain))
    record = smooth.material.fit["smoothing"]
    history = record["cost_history"]
    assert len(history) >= 2 and all(b <= a * (1 + 1e-6) for a, b in zip(history, history[1:]))
    assert record["scales"] == {"base_color": 0.003} and record["prior_cost"] > 0
    # the prior costs the data little: the residuals stay at the noise level
    assert smooth.metrics["relative_rmse"] < 1.05 * plain.metrics["relative_rmse"]
    # (the roughness is not smoothed: it stays the plain fit's, within its own noise)
    assert np.median(np.abs(smooth.material.maps["specular_roughness"] - plain.material.maps["specular_roughness"])
                     ) < 0.003
    # the grid: a texel's neighbours, -1 outside the covered texels
    nb = neighbours(np.array([0, 1, 3]), (2, 2))  # texels (0, 0), (0, 1), (1, 1)
    assert nb.tolist() == [[-1, -1, -1, 1], [-1, 2, 0, -1], [1, -1, -1, -1]]
    with pytest.raises(ValueError, match="--smooth base_colour: unknown parameter"):
        opf.fit_maps(samples, smooth={"base_colour": 0.01})
    with pytest.raises(ValueError, match="expected neighbour difference > 0"):
        opf.fit_maps(samples, smooth=0.0)


def test_maps_fit_of_a_table_is_refused():
    table = opf.Samples.from_arrays(np.tile([0.0, 0.0, 1.0], (8, 1)), np.tile([0.0, 0.0, 1.0], (8, 1)),
                                    np.full((8, 3), 0.1))
    with pytest.raises(ValueError, match="image space"):
        opf.fit_maps(table)


def test_result_saves_a_maps_folder_that_loads_and_validates(relief, tmp_path):
    out = relief.save(tmp_path / "maps")
    back = opf.load_material(out)
    assert isinstance(back, MaterialMaps) and set(back.maps) == set(relief.material.maps)
    doc = json.loads((out / "material.json").read_text())
    assert doc["version"] == 2 and doc["fit"]["structure"] == "dielectric"
    assert doc["fit"]["decisions"]["specular_ior"]["decision"] == "shared"
    ok, message = opf.validate_mtlx_string((out / "material.mtlx").read_text())
    assert ok, message


def _window_scene() -> dict:
    """The relief capture's description, its camera cut to the SIZE x SIZE centre window, without a mask."""
    doc = json.loads((DATA / "sv_relief" / "capture.json").read_text())
    scale = SIZE / doc["camera"]["width"]
    doc["camera"].update(width=SIZE, height=SIZE, ortho_height=doc["camera"]["ortho_height"] * scale)
    doc.pop("mask", None)
    return doc


def _window_truth() -> MaterialMaps:
    gt = truth("sv_relief")
    lo = (gt.shape[0] - SIZE) // 2
    return MaterialMaps(gt.material, {k: v[lo:lo + SIZE, lo:lo + SIZE] for k, v in gt.maps.items()})


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    """A 24 x 24-pixel capture of a window of the relief's ground truth, under the relief's own lights."""
    folder = tmp_path_factory.mktemp("small")
    (folder / "scene.json").write_text(json.dumps(_window_scene()))
    opf.write_capture(folder / "capture", _window_truth(), folder / "scene.json")
    return folder / "capture"


@pytest.fixture(scope="module")
def maps_geometry_capture(tmp_path_factory):
    """The same window with ``maps`` geometry: per-pixel positions, and the plane's normal and tangent at
    every pixel (flat: the relief is in the material's normal map only)."""
    from openpbr_fit._capture import compute_geometry, read_capture_description

    folder = tmp_path_factory.mktemp("maps_geometry")
    doc = _window_scene()
    (folder / "plane.json").write_text(json.dumps(doc))
    desc = read_capture_description(folder / "plane.json", check_images=False)
    geom = compute_geometry(desc.camera, desc.geometry)
    for key, a in (("position", geom.position), ("normal", geom.normal), ("tangent", geom.tangent)):
        write_exr(folder / f"{key}.exr", np.asarray(a, dtype=np.float32).reshape(SIZE, SIZE, 3))
    doc["geometry"] = {"type": "maps", "position": "position.exr", "normal": "normal.exr", "tangent": "tangent.exr"}
    (folder / "scene.json").write_text(json.dumps(doc))
    return opf.write_capture(folder / "capture", _window_truth(), folder / "scene.json")


def write_exr(path: Path, a: np.ndarray) -> None:
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], "float"))
    assert out.write_image(np.ascontiguousarray(a))
    out.close()


def test_maps_geometry_normals_are_kept_unless_asked_and_refined_when_asked(maps_geometry_capture):
    # the capture stands on its own: its geometry maps were copied in
    assert (maps_geometry_capture / "geometry" / "normal.exr").is_file()
    kept = opf.fit_maps(maps_geometry_capture, structure="dielectric")  # (maps geometry: its normals kept)
    assert NORMAL_MAP not in kept.material.maps and NORMAL_MAP not in kept.decisions
    refined = opf.fit_maps(maps_geometry_capture, structure="dielectric", normals=True)
    gt = _window_truth()
    assert np.mean(errors(refined, gt, NORMAL_MAP) <= 1.0) >= 0.99
    det = determined(refined, "base_color", 0.005)
    assert det.mean() > 0.9 and np.mean(errors(refined, gt, "base_color")[det] <= 0.01) >= 0.99
    # the flat normals kept cannot place the relief's highlights
    assert kept.metrics["relative_rmse"] > 10 * refined.metrics["relative_rmse"]


def test_command_line_writes_a_maps_folder_and_keeps_it(small_capture, tmp_path):
    from openpbr_fit._cli import main

    out = tmp_path / "maps"
    assert main(["fit", str(small_capture), "--maps", str(out), "--structure", "dielectric", "--quiet",
                 "--smooth", "base_color=0.01", "--smooth", "geometry_normal=0.05"]) == 0
    back = opf.load_material(out)
    assert isinstance(back, MaterialMaps) and back.shape == (SIZE, SIZE)
    assert {"base_color", "specular_roughness", NORMAL_MAP} <= set(back.maps)
    assert back.fit["structure"] == "dielectric" and back.fit["metrics"]["relative_rmse"] < 0.01
    assert back.fit["smoothing"]["scales"] == {"base_color": 0.01, "geometry_normal": 0.05}
    # maps-only options without --maps, and a bad prior, are refused before anything is written
    assert main(["fit", str(small_capture), "-o", str(tmp_path / "y.json"), "--smooth", "0.01"]) == 2
    assert main(["fit", str(small_capture), "--maps", str(tmp_path / "m3"), "--smooth", "rough=0.1"]) == 2
    assert main(["fit", str(small_capture), "--maps", str(tmp_path / "m3"), "--smooth", "0.1", "--smooth",
                 "base_color=0.1"]) == 2
    assert not (tmp_path / "y.json").exists() and not (tmp_path / "m3").exists()
    before = (out / "material.json").read_bytes()
    assert main(["fit", str(small_capture), "--maps", str(out), "--structure", "dielectric", "--quiet"]) == 2
    assert (out / "material.json").read_bytes() == before  # (not replaced without --force)
    assert main(["fit", str(small_capture), "--maps", str(tmp_path / "m2"), "-o", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "m2").exists() and not (tmp_path / "x.json").exists()


def test_a_homogeneous_fit_hints_at_maps_where_its_residual_is_a_per_pixel_pattern():
    from types import SimpleNamespace

    from openpbr_fit._fit import MAPS_HINT, maps_hint

    rng = np.random.default_rng(0)
    pixels, images = 400, 16
    capture = SimpleNamespace(meta=SimpleNamespace(source="capture"),
                              pixel=np.repeat(np.arange(pixels), images))
    noise = 0.01 * rng.standard_normal((pixels * images, 3))
    texture = np.repeat(0.05 * rng.standard_normal((pixels, 3)), images, axis=0)  # the same under every light
    assert maps_hint(capture, noise) is None
    hint = maps_hint(capture, noise + texture)
    assert hint is not None and hint.startswith(MAPS_HINT) and "--maps" in hint
    table = SimpleNamespace(meta=SimpleNamespace(source="table"), pixel=capture.pixel)
    assert maps_hint(table, noise + texture) is None  # (a table has no pixels)


def test_progress_bar_counts_texels_and_their_rate():
    import io

    from openpbr_fit._progress import Bar

    out = io.StringIO()
    bar = Bar(out, every=0.0)
    bar.update("texels", 0, 1000)
    bar._t0 -= 1.0  # (as if a second went by)
    bar.update("texels", 250, 1000)
    bar.update("texels", 1000, 1000)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and "0/1000 (  0 %)" in lines[0] and "/s" not in lines[0]  # (no rate from an instant)
    assert "250/1000 ( 25 %)" in lines[1] and "left" in lines[1]
    rate = float(lines[1].split(" %) ")[1].split("/s")[0].replace(",", ""))
    assert 200 <= rate <= 250  # (250 texels in a little over a second)
    assert "1000/1000 (100 %)" in lines[2] and "left" not in lines[2] and "/s" in lines[2]
