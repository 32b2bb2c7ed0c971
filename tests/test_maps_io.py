"""Spatially varying materials on disk: MaterialMaps.save / load, material JSON version 2, its map files and
its MaterialX document (openpbr_fit._maps)."""

import json
import os

import numpy as np
import pytest

from openpbr_fit import Material, MaterialFileError, ParameterError, PARAMETERS, validate_mtlx_string
from openpbr_fit import _colour
from openpbr_fit._maps import (ACESCG_TAGS, NORMAL_MAP, MaterialMaps, _write_image, is_maps_folder,
                               load_material)

H, W = 6, 8  # texels: rows, columns


def _read(path):
    """(pixels (H, W, C) in their own type, spec) of an image file."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    data = inp.read_image(0, 0, 0, spec.nchannels, spec.format)
    inp.close()
    return np.asarray(data).reshape(spec.height, spec.width, spec.nchannels), spec


def _normals(rng):
    n = np.stack([rng.normal(0, 0.3, (H, W)), rng.normal(0, 0.3, (H, W)), np.ones((H, W))], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _maps(seed=0, **extra):
    """A small MaterialMaps: a colour, a [0, 1] float and an IOR map, normals, coverage and standard errors."""
    rng = np.random.default_rng(seed)
    maps = {"base_color": rng.uniform(0.05, 0.95, (H, W, 3)), "specular_roughness": rng.uniform(0, 1, (H, W)),
            "specular_ior": rng.uniform(1.1, 2.9, (H, W)), NORMAL_MAP: _normals(rng)}
    maps["specular_ior"][2, 3] = 2.0  # (its preview: 1..3 -> 0..255, so 128)
    coverage = rng.uniform(size=(H, W)) > 0.25
    means = {k: (tuple(v[coverage].mean(0)) if v.ndim == 3 else float(v[coverage].mean()))
             for k, v in maps.items() if k != NORMAL_MAP}
    material = Material({**means, "coat_weight": 0.25}, name="tile")
    std = {"base_color": rng.uniform(0, 0.01, (H, W, 3)), "specular_roughness": rng.uniform(0, 0.02, (H, W)),
           NORMAL_MAP: rng.uniform(0, 2.0, (H, W))}  # (the normal's: an angle in degrees)
    args = dict(coverage=coverage, std_errors=std, fit={"solver": "lm", "converged": True})
    args.update(extra)
    return MaterialMaps(material, maps, **args)


@pytest.fixture
def saved(tmp_path):
    mm = _maps()
    return mm, mm.save(tmp_path / "tile")


def _edit_json(folder, change):
    path = folder / "material.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------------------ round trip

def test_round_trip_keeps_every_map_to_float32_precision(saved):
    mm, folder = saved
    back = MaterialMaps.load(folder)
    assert back.shape == (H, W) and back.name == "tile" and set(back.maps) == set(mm.maps)
    for name in mm.mapped:
        np.testing.assert_array_equal(back.maps[name], mm.maps[name].astype(np.float32))
    np.testing.assert_allclose(back.maps[NORMAL_MAP], mm.maps[NORMAL_MAP], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(back.maps[NORMAL_MAP], axis=-1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(back.coverage, mm.coverage)
    assert set(back.std_errors) == {"base_color", "specular_roughness", NORMAL_MAP}
    for name, err in mm.std_errors.items():
        np.testing.assert_array_equal(back.std_errors[name], err.astype(np.float32))
    assert back.material == mm.material and back.fit == mm.fit
    assert back.material["coat_weight"] == 0.25


def test_the_json_is_version_2_with_every_parameter_and_the_map_keys(saved):
    mm, folder = saved
    doc = json.loads((folder / "material.json").read_text())
    assert doc["format"] == "openpbr-material" and doc["version"] == 2 and doc["texels"] == [H, W]
    assert list(doc["parameters"]) == [n for n, s in PARAMETERS.items() if s.type != "vector3"]
    assert doc["parameters"]["base_color"] == {"map": "maps/base_color.exr",
                                               "mean": list(mm.material["base_color"])}
    assert doc["parameters"]["coat_weight"] == 0.25
    assert doc["normal_map"] == {"map": "maps/geometry_normal.exr", "encoding": "tangent_space_0_1"}
    assert doc["coverage"] == "maps/coverage.png"
    assert doc["std_errors"] == {"base_color": "maps/base_color_stderr.exr",
                                 "specular_roughness": "maps/specular_roughness_stderr.exr",
                                 NORMAL_MAP: "maps/geometry_normal_stderr.exr"}
    assert doc["fit"] == mm.fit and doc == mm.to_json()


def test_a_material_without_coverage_std_errors_or_normals_leaves_their_keys_out(tmp_path):
    mm = _maps(coverage=None, std_errors=None, fit=None)
    mm = MaterialMaps(mm.material, {k: v for k, v in mm.maps.items() if k != NORMAL_MAP})
    doc = json.loads((mm.save(tmp_path / "m") / "material.json").read_text())
    assert not {"coverage", "std_errors", "normal_map", "fit"} & set(doc)
    back = MaterialMaps.load(tmp_path / "m" / "material.json")
    assert back.coverage is None and not back.has_normals and back.std_errors == {}


def test_load_material_reads_either_version(saved, tmp_path):
    _, folder = saved
    v1 = Material({"base_metalness": 1.0}).save(tmp_path / "plain.json")
    assert isinstance(load_material(folder), MaterialMaps)
    assert isinstance(load_material(folder / "material.json"), MaterialMaps)
    assert load_material(v1) == Material({"base_metalness": 1.0})
    with pytest.raises(MaterialFileError, match=r"plain\.json: key 'version' is 1.*Material\.load"):
        MaterialMaps.load(v1)
    with pytest.raises(MaterialFileError, match=r"version' must be 1, got 2"):
        Material.load(folder / "material.json")  # (version 1 stays exactly as it was)


# ------------------------------------------------------------------------------------------------ the files

def test_map_files_have_the_documented_encodings(saved):
    import OpenImageIO as oiio

    mm, folder = saved
    colour, spec = _read(folder / "maps" / "base_color.exr")
    assert colour.dtype == np.float32 and spec.nchannels == 3
    assert spec.get_string_attribute("oiio:ColorSpace") in ACESCG_TAGS
    rough, spec = _read(folder / "maps" / "specular_roughness.exr")
    assert spec.nchannels == 1 and spec.format == oiio.FLOAT
    np.testing.assert_array_equal(rough[..., 0], mm.maps["specular_roughness"].astype(np.float32))
    normal, _ = _read(folder / "maps" / "geometry_normal.exr")
    np.testing.assert_allclose(normal, mm.maps[NORMAL_MAP] * 0.5 + 0.5, atol=1e-7)
    cov, spec = _read(folder / "maps" / "coverage.png")
    assert spec.nchannels == 1 and cov.dtype == np.uint8
    np.testing.assert_array_equal(cov[..., 0], np.where(mm.coverage, 255, 0))
    stderr, spec = _read(folder / "maps" / "base_color_stderr.exr")
    assert spec.nchannels == 3 and stderr.dtype == np.float32


def test_previews_are_8bit_srgb(saved):
    mm, folder = saved
    colour, _ = _read(folder / "previews" / "base_color.png")
    rec709 = mm.maps["base_color"] @ np.linalg.inv(_colour.matrix_to_acescg("lin_rec709")).T
    expected = np.clip(_colour.srgb_encode(rec709), 0, 1) * 255
    assert colour.dtype == np.uint8 and np.abs(colour - expected).max() <= 0.51
    ior, _ = _read(folder / "previews" / "specular_ior.png")
    assert ior.shape == (H, W, 1) and ior[2, 3, 0] == 128  # IOR 2 in its norm range [1, 3]
    normal, _ = _read(folder / "previews" / "geometry_normal.png")
    assert np.abs(normal / 255.0 - (mm.maps[NORMAL_MAP] * 0.5 + 0.5)).max() <= 0.5 / 255 + 1e-9


def test_the_mtlx_validates_and_its_images_read_relative_paths_that_exist(saved):
    import MaterialX as mx

    mm, folder = saved
    text = (folder / "material.mtlx").read_text()
    ok, message = validate_mtlx_string(text)
    assert ok, message
    doc = mx.createDocument()
    mx.readFromXmlString(doc, text)
    graph = doc.getNodeGraphs()[0]
    images = {n.getName(): n for n in graph.getNodes("image")}
    assert set(images) == {f"{k}_image" for k in mm.maps}
    for node in images.values():
        value = node.getInput("file").getValueString()
        assert value.startswith("maps/") and not os.path.isabs(value) and (folder / value).is_file()
    assert images["base_color_image"].getType() == "color3"
    assert images["base_color_image"].getInput("file").getColorSpace() == "acescg"
    assert images["specular_ior_image"].getType() == "float"
    assert images["specular_ior_image"].getInput("file").getColorSpace() == ""
    shader = doc.getNode("tile_shader")
    assert shader.getInput("specular_ior").getOutputString() == "specular_ior_output"
    assert shader.getInput("specular_ior").getValueString() == ""
    assert shader.getInput("coat_weight").getValue() == pytest.approx(0.25)
    normal_out = graph.getOutput(shader.getInput("geometry_normal").getOutputString())
    normalmap = graph.getNode(normal_out.getNodeName())
    assert normalmap.getCategory() == "normalmap"
    assert normalmap.getInput("in").getNodeName() == "geometry_normal_image"


# ------------------------------------------------------------------------------------------------ bad input

def _remove(folder, rel):
    (folder / rel).unlink()


def _image(rel, pixels, attributes=None):
    return lambda folder: _write_image(folder / rel, np.asarray(pixels, dtype=np.float32), attributes or {})


def _roughness_with(value):
    a = np.full((H, W, 1), 0.5, np.float32)
    a[4, 5] = value
    return _image("maps/specular_roughness.exr", a)


def _encoded_normals(z):
    return _image("maps/geometry_normal.exr", np.broadcast_to([0.5, 0.5, z], (H, W, 3)))


def _json(change):
    return lambda folder: _edit_json(folder, change)


BAD = {
    "missing map file": (lambda f: _remove(f, "maps/specular_roughness.exr"),
                         "maps/specular_roughness.exr", "parameters.specular_roughness.map", r"file not found"),
    "wrong size": (_image("maps/specular_roughness.exr", np.zeros((H, W - 1, 1))), "maps/specular_roughness.exr",
                   "parameters.specular_roughness.map", r"7 x 6 \(width x height\); expected 8 x 6"),
    "wrong channel count": (_image("maps/base_color.exr", np.zeros((H, W, 1))), "maps/base_color.exr",
                            "parameters.base_color.map", r"1 channel\(s\); expected 3"),
    "value out of range": (_roughness_with(1.5), "maps/specular_roughness.exr", "parameters.specular_roughness.map",
                           r"1 texel\(s\) outside the range \[0, 1\] of specular_roughness .*row 4, column 5: 1\.5"),
    "open bound": (_image("maps/specular_ior.exr", np.zeros((H, W, 1))), "maps/specular_ior.exr",
                   "parameters.specular_ior.map", r"48 texel\(s\) outside the range \(0, inf\)"),
    "non-finite texel": (_roughness_with(np.nan), "maps/specular_roughness.exr",
                         "parameters.specular_roughness.map", r"not finite; the first at row 4, column 5"),
    "normal not unit": (_encoded_normals(0.9), "maps/geometry_normal.exr", "normal_map.map", r"not unit vectors"),
    "normal below the surface": (_encoded_normals(0.0), "maps/geometry_normal.exr", "normal_map.map",
                                 r"not above the surface"),
    "colour map in another space": (_image("maps/base_color.exr", np.full((H, W, 3), 0.5),
                                           {"oiio:ColorSpace": "lin_rec709"}),
                                    "maps/base_color.exr", "parameters.base_color.map", r"expected ACEScg"),
    "negative std error": (_image("maps/specular_roughness_stderr.exr", -np.ones((H, W, 1))),
                           "maps/specular_roughness_stderr.exr", "std_errors.specular_roughness", r"below 0"),
    "coverage not 0 or 255": (lambda f: _write_image(f / "maps/coverage.png", np.full((H, W, 1), 7, np.uint8), {}),
                              "maps/coverage.png", "coverage", r"neither 0 nor 255"),
    "unknown key": (_json(lambda d: d.update(extras=1)), "material.json", "extras", r"unknown key\(s\) extras"),
    "unknown key in a map": (_json(lambda d: d["parameters"]["base_color"].update(gain=2)), "material.json",
                             "parameters.base_color", r"unknown key\(s\) gain"),
    "missing mean": (_json(lambda d: d["parameters"]["base_color"].pop("mean")), "material.json",
                     "parameters.base_color", r"missing key\(s\) mean"),
    "mean out of range": (_json(lambda d: d["parameters"]["specular_roughness"].update(mean=2.0)), "material.json",
                          "parameters.specular_roughness.mean", r"outside its range \[0, 1\]"),
    "boolean as a map": (_json(lambda d: d["parameters"].update(geometry_thin_walled={"map": "x", "mean": True})),
                         "material.json", "parameters.geometry_thin_walled", r"only float and color3"),
    "wrong texels type": (_json(lambda d: d.update(texels=[6.0, 8])), "material.json", "texels", r"two integers"),
    "map outside the folder": (_json(lambda d: d["parameters"]["base_color"].update(map="../elsewhere.exr")),
                               "material.json", "parameters.base_color.map", r"outside the material's folder"),
    "unknown encoding": (_json(lambda d: d["normal_map"].update(encoding="object_space")), "material.json",
                         "normal_map.encoding", r"tangent_space_0_1"),
    "std error of no map": (_json(lambda d: d["std_errors"].update(coat_ior="maps/coverage.png")), "material.json",
                            "std_errors.coat_ior", r"not one of the maps"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_input_names_the_file_and_the_key(saved, case):
    change, rel, key, match = BAD[case]
    _, folder = saved
    change(folder)
    with pytest.raises(MaterialFileError, match=match) as info:
        MaterialMaps.load(folder)
    message = str(info.value)
    assert message.startswith(f"{folder / rel}: "), message
    assert f": {key}: " in message or f": unknown key(s) {key};" in message, message


def test_a_normal_within_the_tolerance_is_renormalised(saved):
    _, folder = saved
    _encoded_normals((1.0 + 5e-4) * 0.5 + 0.5)(folder)
    n = MaterialMaps.load(folder).maps[NORMAL_MAP]
    np.testing.assert_allclose(n, np.broadcast_to([0.0, 0.0, 1.0], (H, W, 3)), atol=1e-12)


# ------------------------------------------------------------------------------------------------ outputs

def test_save_refuses_an_existing_folder_without_overwrite_and_leaves_it_untouched(saved):
    _, folder = saved
    before = _snapshot(folder)
    with pytest.raises(FileExistsError, match=r"exists; pass overwrite=True"):
        _maps(seed=1).save(folder)
    assert _snapshot(folder) == before
    assert [p.name for p in folder.parent.iterdir()] == ["tile"]  # (nothing staged left beside it)
    _maps(seed=1).save(folder, overwrite=True)
    np.testing.assert_array_equal(MaterialMaps.load(folder).maps["specular_roughness"],
                                  _maps(seed=1).maps["specular_roughness"].astype(np.float32))


def test_overwrite_replaces_only_a_material_folder(tmp_path):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.jpg").write_bytes(b"mine")
    assert not is_maps_folder(other) and is_maps_folder(tmp_path / "nonexistent") is False
    with pytest.raises(ValueError, match=r"holds other files"):
        _maps().save(other, overwrite=True)
    assert _snapshot(other) == {other.joinpath("keep.jpg").relative_to(other): b"mine"}


def test_save_checks_the_maps_before_writing_anything(tmp_path):
    mm = _maps()
    mm.maps["specular_roughness"][0, 1] = -0.25
    with pytest.raises(ParameterError, match=r"specular_roughness.*row 0, column 1: -0.25"):
        mm.save(tmp_path / "bad")
    assert list(tmp_path.iterdir()) == []
