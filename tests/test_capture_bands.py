"""Tests of load_capture(folder, rows=(y0, y1)): a capture read one band of image rows at a time.

A band's samples must be exactly the full load's samples at the band's pixels (same order, same global
pixel indices, same meta), and the bands together must give the full load. Small captures are written
into tmp_path with the helpers of tests/test_capture.py.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import warnings

import numpy as np
import pytest

import OpenImageIO as oiio

from openpbr_fit._capture import (
    CaptureError,
    DropCounts,
    capture_bytes,
    load_capture,
    load_samples,
    read_capture_description,
)
from tests.test_capture import (
    CENTER,
    RADIUS,
    H,
    W,
    base_description,
    hand_frame,
    hand_sphere_pixels,
    make_capture,
    plane_description,
    write_image,
)

FIELDS = ("wo", "wi", "illuminance", "exposure", "observed", "pixel", "image", "light", "quantum")


def random_images(desc: dict, seed: int, low=0.05, high=2.0) -> dict:
    """A float image of random values for every image of ``desc``."""
    rng = np.random.default_rng(seed)
    h, w = desc["camera"]["height"], desc["camera"]["width"]
    return {e["file"]: rng.uniform(low, high, (h, w, 3)).astype(np.float32) for e in desc["images"]}


def bands_of(height: int, cuts: tuple[int, ...]) -> list[tuple[int, int]]:
    """The bands (0, c0), (c0, c1), ..., (c_last, height)."""
    edges = [0, *cuts, height]
    return list(zip(edges[:-1], edges[1:]))


def assert_same(a, b) -> None:
    for name in FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert np.array_equal(x, y), name
    assert a.meta == b.meta


def assert_bands_match_full(folder, cuts: tuple[int, ...]) -> list:
    """Each band equals the full load at its pixels; the bands' drop counts add up to the full load's; the
    bands joined (and sorted by image, then pixel) equal the full load. Returns the bands' samples."""
    full = load_capture(folder)
    width = full.meta.width
    height = read_capture_description(folder, check_images=False).camera.height
    assert height == full.meta.height
    parts = []
    for y0, y1 in bands_of(height, cuts):
        band = load_capture(folder, rows=(y0, y1))
        row = np.asarray(full.pixel) // width
        assert_same(band, full.select((row >= y0) & (row < y1)))
        parts.append(band)
    counts = {k: sum(getattr(p.dropped, k) for p in parts) for k in DropCounts().as_dict()}
    assert DropCounts(**counts) == full.dropped
    joined = {name: np.concatenate([np.asarray(getattr(p, name)) for p in parts]) for name in FIELDS}
    order = np.lexsort((joined["pixel"], joined["image"]))
    joined = dataclasses.replace(full, **{name: a[order] for name, a in joined.items()})
    assert_same(joined, full)
    return parts


def test_plane_perspective_bands(tmp_path):
    desc = plane_description()
    desc["color_space"] = "lin_rec709"  # a colour matrix that is not the identity
    folder = make_capture(tmp_path / "c", desc, images=random_images(desc, 0))
    parts = assert_bands_match_full(folder, (3, 7))
    # rows 0..5 look above the horizon (see tests/test_capture.py): the first band is all misses
    assert len(parts[0]) == 0 and parts[0].dropped == DropCounts(miss=3 * 12)
    assert parts[0].wi.shape == (0, 1, 3) and parts[0].illuminance.shape == (0, 1, 3)


def test_sphere_bands_with_missing_pixels(tmp_path):
    desc = base_description(images=2, color_space="lin_rec709")
    folder = make_capture(tmp_path / "c", desc, images=random_images(desc, 1))
    parts = assert_bands_match_full(folder, (3, 7))
    assert all(p.dropped.miss > 0 for p in parts) and all(len(p) > 0 for p in parts)
    one = load_capture(folder, rows=(5, 6))  # a single row, through load_samples too
    assert_same(load_samples(folder, rows=(5, 6)), one)
    assert set(np.asarray(one.pixel) // W) == {5}


def test_masked_8bit_clipped_bands(tmp_path):
    desc = base_description(images=2, fmt_ext="png", color_space="srgb_texture", mask="mask.png")
    rng = np.random.default_rng(2)
    images = {e["file"]: rng.integers(1, 255, size=(H, W, 3)) for e in desc["images"]}
    clipped = sorted(hand_sphere_pixels())[::5]
    for q, p in enumerate(clipped):
        j, i = divmod(p, W)
        images["images/000.png"][j, i, q % 3] = 255
    folder = make_capture(tmp_path / "c", desc, images=images, fmt="uint8")
    mask = np.full((H, W), 255, dtype=np.int64)
    mask[:, :6] = 0
    mask[9, 7] = 0
    write_image(folder / "mask.png", mask, "uint8")
    parts = assert_bands_match_full(folder, (3, 7, 8))
    unmasked = [p for p in clipped if p % W >= 6 and p != 9 * W + 7]
    assert sum(p.dropped.clipped for p in parts) == len(unmasked) > 0
    assert all(p.dropped.masked > 0 for p in parts[1:])
    assert np.any(np.asarray(parts[1].quantum) > 0)


def test_band_with_one_used_pixel(tmp_path):
    """A product of one row takes another path through BLAS than a product of many rows: a pixel's colour
    conversion and light illuminance must not depend on how many pixels are converted with it."""
    desc = base_description(images=2, color_space="lin_rec709", mask="mask.png")
    folder = make_capture(tmp_path / "c", desc, images=random_images(desc, 4))
    mask = np.full((H, W), 255, dtype=np.int64)
    mask[5] = 0
    mask[5, 8] = 255
    write_image(folder / "mask.png", mask, "uint8")
    parts = assert_bands_match_full(folder, (5, 6))
    assert len(parts[1]) == 2 and set(parts[1].pixel.tolist()) == {5 * W + 8}


def test_all_masked_band_gives_no_samples_without_errors_or_warnings(tmp_path):
    desc = base_description(images=2, mask="mask.png")
    folder = make_capture(tmp_path / "c", desc)
    mask = np.full((H, W), 255, dtype=np.int64)
    mask[:8] = 0
    write_image(folder / "mask.png", mask, "uint8")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        band = load_capture(folder, rows=(2, 6))
    assert len(band) == 0 and band.dropped.masked > 0
    assert band.dropped.masked + band.dropped.miss == 2 * 4 * W
    assert band.wo.shape == (0, 3) and band.wi.shape == (0, 3, 3) and band.illuminance.shape == (0, 3, 3)
    assert band.light.shape == (0, 3) and band.quantum.shape == (0, 3) and band.meta.height == H
    # the same rows of a capture masked everywhere: the full load refuses it, the band does not
    write_image(folder / "mask.png", np.zeros((H, W), dtype=np.int64), "uint8")
    with pytest.raises(CaptureError, match="no usable pixel"):
        load_capture(folder)
    assert len(load_capture(folder, rows=(2, 6))) == 0


def write_tiled(path, array: np.ndarray, tile: int) -> None:
    """A tiled float EXR (OpenImageIO reads no scanlines from a tiled file)."""
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(array.shape[1], array.shape[0], array.shape[2], "float")
    spec.tile_width = spec.tile_height = tile
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(np.ascontiguousarray(array, dtype=np.float32)), out.geterror()
    out.close()


def test_maps_geometry_bands(tmp_path):
    desc = base_description(images=2, color_space="lin_rec709")
    desc["camera"].update(type="perspective", fov_y_deg=20.0)  # wo from the camera position to the hit point
    del desc["camera"]["ortho_height"]
    desc["geometry"] = {"type": "maps", "position": "p.exr", "normal": "n.exr", "tangent": "t.exr"}
    folder = make_capture(tmp_path / "c", desc, images=random_images(desc, 3))
    pos, nrm, tan = (np.zeros((H, W, 3), np.float32) for _ in range(3))
    for p, n in hand_sphere_pixels().items():
        j, i = divmod(p, W)
        pos[j, i] = [CENTER[c] + RADIUS * n[c] for c in range(3)]
        nrm[j, i] = n
        tan[j, i] = hand_frame(n)[0]
    nrm[8, 8] = 0.0  # (0, 0, 0) normal: unused
    write_image(folder / "p.exr", pos, "float")
    write_tiled(folder / "n.exr", nrm, 4)  # bands that do not start or end on a tile boundary
    write_tiled(folder / "t.exr", tan, 4)
    parts = assert_bands_match_full(folder, (3, 7))
    assert sum(len(p) for p in parts) > 0 and 8 * W + 8 not in np.concatenate([p.pixel for p in parts])
    # without a tangent map, too
    d = copy.deepcopy(desc)
    del d["geometry"]["tangent"]
    (folder / "capture.json").write_text(json.dumps(d))
    assert_bands_match_full(folder, (5, 11))


@pytest.mark.parametrize("rows", [(-1, 3), (3, 3), (5, 2), (0, H + 1), (0.0, 3), (True, 3), (1, 2, 3), "0:3"])
def test_rows_out_of_range_raise(tmp_path, rows):
    folder = make_capture(tmp_path / "c", base_description(images=1))
    with pytest.raises(CaptureError, match=rf"rows: .*0 <= y0 < y1 <= {H}") as e:
        load_capture(folder, rows=rows)
    assert e.value.key == "rows" and e.value.file.endswith("capture.json")


def test_capture_bytes_of_a_band(tmp_path):
    desc = read_capture_description(make_capture(tmp_path / "c", base_description(images=2)))
    assert capture_bytes(desc, (0, H)) == capture_bytes(desc)
    assert 4 * capture_bytes(desc, (4, 8)) == capture_bytes(desc)
