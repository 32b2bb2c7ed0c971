"""Rendering captures: render -> load round trips, the CLI, and agreement with the independent
implementation's capture (tests/data/captures/plastic_red, rendered by Adobe's openpbr-bsdf)."""

import json
from pathlib import Path

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit._cli import main
from openpbr_fit import predicted
from tests._scenes import sphere_scene, write_scene

REFERENCE = Path(__file__).parent / "data" / "captures" / "plastic_red"
MATERIAL = {"base_color": (0.6, 0.3, 0.2), "specular_roughness": 0.35, "coat_weight": 0.5, "coat_roughness": 0.1}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene"), sphere_scene(size=20, lights=[(0, 0), (45, 30), (70, 200)]))


def _model(samples, material):
    import jax

    params = opf.Material(material).parameters
    s = opf.structure_of(params)
    with jax.enable_x64(True):
        return np.asarray(predicted(samples.to_jax(),
                                    lambda wo, wi: opf.evaluate_bsdf(params, wo, wi, s),
                                    lambda wo: opf.evaluate_emission(params, wo, s)))


def test_exr_round_trip_reproduces_the_model(tmp_path, scene):
    out = opf.write_capture(tmp_path / "cap", opf.Material(MATERIAL), scene)
    assert sorted(p.name for p in out.iterdir()) == ["capture.json", "ground_truth.json", "images", "mask.png"]
    samples = opf.load_capture(out)
    assert samples.meta.width == 20 and len(samples) > 0
    expected = _model(samples, MATERIAL)
    np.testing.assert_allclose(samples.observed, expected, rtol=2e-6, atol=1e-9)  # float32 EXR
    assert opf.Material.load(out / "ground_truth.json") == opf.Material(MATERIAL)


def test_written_capture_folder_gets_the_umask(tmp_path, scene):
    """The capture folder is built in a private temporary directory (0700) and renamed: it then gets what
    ``mkdir`` would give under the umask."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        out = opf.write_capture(tmp_path / "shared", opf.Material(MATERIAL), scene)
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o755


def test_srgb_png_round_trip_within_quantisation(tmp_path, scene):
    out = opf.write_capture(tmp_path / "png", opf.Material(MATERIAL), scene, fmt="png")
    doc = json.loads((out / "capture.json").read_text())
    assert doc["color_space"] == "srgb_texture" and doc["images"][0]["file"].endswith(".png")
    samples = opf.load_capture(out)
    expected = _model(samples, MATERIAL)
    # half an 8-bit code step in the sRGB encoding, mapped back through the decoding (and the
    # Rec.709 -> ACEScg matrix, whose rows sum to 1)
    enc = opf._colour.srgb_encode(np.clip(expected, 0, 1))
    step = np.abs(opf._colour.srgb_decode(np.clip(enc + 0.5 / 255, 0, 1)) - opf._colour.srgb_decode(enc))
    assert np.all(np.abs(samples.observed - expected) <= 1.5 * step.max(axis=1, keepdims=True) + 1e-7)


def test_noise_is_seeded_and_relative(tmp_path, scene):
    a = opf.load_capture(opf.write_capture(tmp_path / "a", opf.Material(MATERIAL), scene, noise=0.05, seed=3))
    b = opf.load_capture(opf.write_capture(tmp_path / "b", opf.Material(MATERIAL), scene, noise=0.05, seed=3))
    c = opf.load_capture(opf.write_capture(tmp_path / "c", opf.Material(MATERIAL), scene))
    np.testing.assert_array_equal(a.observed, b.observed)
    lit = c.observed.min(axis=1) > 1e-4
    rel = a.observed[lit] / c.observed[lit] - 1
    assert 0.04 < rel.std() < 0.06 and abs(rel.mean()) < 0.01


def test_render_refuses_to_overwrite(tmp_path, scene):
    out = opf.write_capture(tmp_path / "x", opf.Material(MATERIAL), scene)
    with pytest.raises(FileExistsError):
        opf.write_capture(out, opf.Material(MATERIAL), scene)
    marker = out / "images" / "000.exr"
    stamp = marker.stat().st_mtime_ns
    opf.write_capture(out, opf.Material(MATERIAL), scene, overwrite=True)
    assert marker.exists() and marker.stat().st_mtime_ns != stamp
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_cli_render_like_and_scene(tmp_path, scene, capsys):
    mat = tmp_path / "m.json"
    opf.Material(MATERIAL).save(mat)
    assert main(["render", str(mat), "--scene", str(scene), "-o", str(tmp_path / "s")]) == 0
    assert main(["render", str(mat), "--like", str(tmp_path / "s"), "-o", str(tmp_path / "l"), "--noise", "0.01"]) == 0
    a, b = opf.load_capture(tmp_path / "s"), opf.load_capture(tmp_path / "l")
    assert len(a) == len(b)
    assert 0 < np.abs(a.observed - b.observed).max() < 0.1 * a.observed.max()
    assert main(["render", str(mat), "-o", str(tmp_path / "z")]) == 2
    assert "--like" in capsys.readouterr().err


def test_independent_reference_capture_agrees():
    """Our render of the reference capture's ground truth vs the other implementation's images."""
    truth = opf.Material.load(REFERENCE / "ground_truth.json")
    ours = opf.render_capture(truth, REFERENCE)
    samples = opf.load_capture(REFERENCE)
    w = samples.meta.width
    num = den = 0.0
    for k in range(len(samples.meta.files)):
        sel = samples.image == k
        pix = samples.pixel[sel]
        mine = ours["images"][k].reshape(-1, 3)[pix]
        num += np.sum((mine - samples.observed[sel]) ** 2)
        den += np.sum(samples.observed[sel] ** 2)
    assert w == 96
    assert np.sqrt(num / den) <= 0.02
