"""Tests of openpbr_fit._capture: capture folders, MERL files and sample tables -> Samples.

Small captures are written into tmp_path with OpenImageIO; expected pixel counts, frames,
illuminances and colour conversions are computed by hand in the tests (loops over pixels with the
formulas of shared/formats/capture.md), independently of the module's vectorised code.
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import OpenImageIO as oiio

from openpbr_fit import predicted
from openpbr_fit._capture import (
    MERL_SCALE,
    MERL_SHAPE,
    CaptureError,
    DropCounts,
    Samples,
    load_capture,
    load_merl,
    load_samples,
    load_table,
    read_capture_description,
    rgb_to_acescg_matrix,
    srgb_eotf,
    write_merl,
    write_table,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import colour

DATA = Path(__file__).parent / "data" / "captures"
SHARED = Path("/work/shared/reference/captures")


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def write_image(path: Path, array: np.ndarray, fmt: str) -> None:
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[..., None]
    h, w, c = array.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    spec = oiio.ImageSpec(w, h, c, fmt)
    assert out.open(str(path), spec), out.geterror()
    np_type = {"uint8": np.uint8, "uint16": np.uint16, "float": np.float32, "half": np.float16}[fmt]
    assert out.write_image(np.ascontiguousarray(array.astype(np_type))), out.geterror()
    out.close()


def cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def unit(a):
    n = math.sqrt(dot(a, a))
    return [x / n for x in a]


W = H = 16
OH = 2.4
CENTER = (0.1, -0.05, 0.0)
RADIUS = 0.9


def pixel_xy(i, j, w=W, h=H, oh=OH):
    """World x, y of pixel (column i, row j) of the orthographic camera at +z looking down -z."""
    s = oh / h
    return (i + 0.5 - w / 2) * s, (h / 2 - (j + 0.5)) * s


def hand_sphere_pixels(w=W, h=H, oh=OH, center=CENTER, radius=RADIUS):
    """{flat pixel: normal} for pixel centres strictly inside the sphere's disc."""
    out = {}
    for j in range(h):
        for i in range(w):
            x, y = pixel_xy(i, j, w, h, oh)
            dx, dy = x - center[0], y - center[1]
            if dx * dx + dy * dy < radius * radius:
                nz = math.sqrt(radius * radius - dx * dx - dy * dy)
                out[j * w + i] = [dx / radius, dy / radius, nz / radius]
    return out


LIGHTS_3 = [
    {"type": "directional", "direction": unit([0.3, 0.2, 0.9]), "illuminance": [3.0, 2.5, 2.0]},
    {"type": "directional", "direction": unit([-0.6, 0.1, 0.4]), "illuminance": [1.0, 1.0, 1.0]},
    {"type": "point", "position": [0.5, 1.5, 2.0], "intensity": [8.0, 9.0, 10.0]},
]


def base_description(images=2, fmt_ext="exr", **over):
    d = {
        "format": "openpbr-capture",
        "version": 1,
        "color_space": "lin_ap1",
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": W, "height": H, "ortho_height": OH},
        "geometry": {"type": "sphere", "center": list(CENTER), "radius": RADIUS, "tangent_axis": [0.0, 1.0, 0.0]},
        "images": [],
    }
    for k in range(images):
        lights = copy.deepcopy(LIGHTS_3) if k == 0 else [copy.deepcopy(LIGHTS_3[0])]
        d["images"].append({"file": f"images/{k:03d}.{fmt_ext}", "exposure": 1.0 + k, "lights": lights})
    d.update(over)
    return d


def make_capture(folder: Path, desc: dict, images: dict | None = None, fmt: str = "float", fill=0.25) -> Path:
    """Write capture.json and (unless given) constant images of the camera's size."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "capture.json").write_text(json.dumps(desc, indent=1))
    images = images or {}
    w, h = desc["camera"]["width"], desc["camera"]["height"]
    for entry in desc["images"]:
        arr = images.get(entry["file"])
        if arr is None:
            if fmt in ("uint8", "uint16"):
                arr = np.full((h, w, 3), 100, dtype=np.int64)
            else:
                arr = np.full((h, w, 3), fill, dtype=np.float32)
        write_image(folder / entry["file"], arr, fmt)
    return folder


def hand_frame(n, axis=(0.0, 1.0, 0.0)):
    t = unit(cross(list(axis), n))
    b = cross(n, t)
    return t, b


def to_local(v, t, b, n):
    return [dot(v, t), dot(v, b), dot(v, n)]


# ------------------------------------------------------------------------------------------------
# sphere, orthographic: counts and frames
# ------------------------------------------------------------------------------------------------


def test_sphere_pixel_count_matches_hand_count(tmp_path):
    folder = make_capture(tmp_path / "c", base_description(images=2))
    s = load_capture(folder)
    hand = hand_sphere_pixels()
    assert abs(len(hand) - math.pi * RADIUS**2 / (OH / H) ** 2) < 8  # ~ disc area / pixel area
    assert len(s) == 2 * len(hand)
    assert s.dropped == DropCounts(miss=2 * (W * H - len(hand)))
    for k in range(2):
        assert sorted(s.pixel[s.image == k].tolist()) == sorted(hand)
    assert s.wi.shape == (len(s), 3, 3) and s.illuminance.shape == (len(s), 3, 3) and s.light.shape == (len(s), 3)
    assert s.meta.width == W and s.meta.height == H and s.meta.files == ("images/000.exr", "images/001.exr")
    assert s.meta.lights_per_image == (3, 1)
    # image 1 has one light: slots 1 and 2 are padding
    one = s.image == 1
    assert np.all(s.light[one, 1:] == -1) and np.all(s.illuminance[one, 1:] == 0)
    assert np.allclose(s.wi[one, 1:], [0.0, 0.0, 1.0])
    assert np.all(s.light[~one] == [0, 1, 2])
    assert np.allclose(s.exposure[one], 2.0) and np.allclose(s.exposure[~one], 1.0)
    assert np.allclose(s.observed, 0.25)


@pytest.mark.parametrize("axis", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.6, 0.8)])
def test_local_frames_by_hand(tmp_path, axis):
    desc = base_description(images=2)
    desc["geometry"]["tangent_axis"] = list(axis)
    s = load_capture(make_capture(tmp_path / "c", desc))
    hand = hand_sphere_pixels()
    rows = {(int(p), int(k)): r for r, (p, k) in enumerate(zip(s.pixel, s.image))}
    checked = 0
    for (i, j) in [(8, 8), (4, 7), (12, 5), (6, 12), (10, 3), (3, 8)]:
        p = j * W + i
        if p not in hand:
            continue
        n = hand[p]
        t, b = hand_frame(n, axis)
        r = rows[(p, 0)]
        wo = to_local([0.0, 0.0, 1.0], t, b, n)
        assert np.allclose(s.wo[r], wo, atol=1e-12)
        assert math.isclose(s.wo[r][2], n[2], abs_tol=1e-12)  # wo.z = n . v
        x = [CENTER[c] + RADIUS * n[c] for c in range(3)]
        for l_idx, light in enumerate(LIGHTS_3):
            if light["type"] == "directional":
                wi_w, e = light["direction"], light["illuminance"]
            else:
                d = [light["position"][c] - x[c] for c in range(3)]
                d2 = dot(d, d)
                wi_w, e = unit(d), [c / d2 for c in light["intensity"]]
            wi = to_local(wi_w, t, b, n)
            assert np.allclose(s.wi[r, l_idx], wi, atol=1e-12)
            expected = e if wi[2] > 0 else [0.0, 0.0, 0.0]
            assert np.allclose(s.illuminance[r, l_idx], expected, rtol=1e-12)
        # image 1: exposure 2 multiplies the illuminance
        r1 = rows[(p, 1)]
        e0 = LIGHTS_3[0]["illuminance"]
        wi0 = to_local(LIGHTS_3[0]["direction"], t, b, n)
        assert np.allclose(s.illuminance[r1, 0], [2.0 * c for c in e0] if wi0[2] > 0 else [0, 0, 0])
        checked += 1
    assert checked == 6
    # orthonormal right-handed frames everywhere: |wo| = 1 and t x b = n is implied by wo.z = n.v
    assert np.allclose(np.linalg.norm(s.wo, axis=-1), 1.0)
    assert np.allclose(np.linalg.norm(s.wi, axis=-1), 1.0)


def test_degenerate_tangent_axis_gives_perpendicular_unit_tangent(tmp_path):
    desc = base_description(images=1)
    desc["camera"].update(width=15, height=15)
    desc["geometry"].update(center=[0.0, 0.0, 0.0], tangent_axis=[0.0, 0.0, 1.0])
    s = load_capture(make_capture(tmp_path / "c", desc))
    centre = 7 * 15 + 7  # its normal is exactly (0, 0, 1) = tangent_axis
    r = int(np.flatnonzero(s.pixel == centre)[0])
    assert np.all(np.isfinite(s.wo[r])) and np.allclose(s.wo[r], [0, 0, 1])
    # wi of a light along (0.3, 0.2, 0.9): its local z must equal n . l and its length 1
    assert math.isclose(s.wi[r, 0, 2], LIGHTS_3[0]["direction"][2], abs_tol=1e-12)
    assert math.isclose(float(np.linalg.norm(s.wi[r, 0])), 1.0, abs_tol=1e-12)


# ------------------------------------------------------------------------------------------------
# plane, perspective
# ------------------------------------------------------------------------------------------------

TAN_ALPHA = 0.3  # camera looks down by alpha below the horizontal


def plane_description(normal=(0.0, 0.0, 1.0)):
    return {
        "format": "openpbr-capture", "version": 1,
        "camera": {"type": "perspective", "position": [0.0, 0.0, 1.0], "look_at": [0.0, 1.0, 1.0 - TAN_ALPHA],
                   "up": [0.0, 0.0, 1.0], "width": 12, "height": 16, "fov_y_deg": 90.0},
        "geometry": {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": list(normal), "tangent": [1.0, 0.0, 0.0]},
        "images": [{"file": "images/a.exr", "lights": [
            {"type": "point", "position": [0.3, 2.0, 0.5], "intensity": [2.0, 2.0, 2.0]}]}],
    }


def test_plane_perspective_pixel_count_and_frames(tmp_path):
    s = load_capture(make_capture(tmp_path / "c", plane_description()))
    # By hand: fov 90 deg -> pixel size 2/16 at unit distance. The ray of row j has
    # z-component proportional to -tan(alpha) + sy * 2/16 with sy = 8 - (j + 0.5): it goes down
    # (hits the plane z = 0 in front of the camera) iff sy < 2.4, i.e. rows 6..15: 10 rows x 12.
    rows_hit = [j for j in range(16) if (8 - (j + 0.5)) * 2 / 16 < TAN_ALPHA]
    assert rows_hit == list(range(6, 16))
    assert len(s) == 10 * 12
    assert s.dropped.miss == 6 * 12
    # frame and point light at pixel (column 2, row 11), by hand
    i, j = 2, 11
    f = unit([0.0, 1.0, -TAN_ALPHA])
    r_ = unit(cross(f, [0.0, 0.0, 1.0]))
    u = cross(r_, f)
    sx, sy = i + 0.5 - 6, 8 - (j + 0.5)
    d = unit([f[c] + (sx * r_[c] + sy * u[c]) * 2 / 16 for c in range(3)])
    t_hit = -1.0 / d[2]
    x = [0.0 + t_hit * d[0], t_hit * d[1], 1.0 + t_hit * d[2]]
    assert abs(x[2]) < 1e-12
    row = int(np.flatnonzero(s.pixel == j * 12 + i)[0])
    n, t, b = [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    assert np.allclose(s.wo[row], to_local([-c for c in d], t, b, n), atol=1e-12)
    lp = [0.3, 2.0, 0.5]
    dl = [lp[c] - x[c] for c in range(3)]
    assert np.allclose(s.wi[row, 0], unit(dl), atol=1e-12)
    assert np.allclose(s.illuminance[row, 0], 2.0 / dot(dl, dl), rtol=1e-12)


def test_plane_seen_from_behind_is_unused(tmp_path):
    folder = make_capture(tmp_path / "c", plane_description(normal=(0.0, 0.0, -1.0)))
    with pytest.raises(CaptureError, match="no usable pixel") as e:
        load_capture(folder)
    assert "capture.json" in str(e.value) and "geometry" in str(e.value)


# ------------------------------------------------------------------------------------------------
# maps geometry == sphere geometry
# ------------------------------------------------------------------------------------------------


def test_maps_geometry_matches_sphere(tmp_path):
    desc = base_description(images=1)
    sphere = load_capture(make_capture(tmp_path / "sphere", desc))
    hand = hand_sphere_pixels()
    pos = np.zeros((H, W, 3), np.float32)
    nrm = np.zeros((H, W, 3), np.float32)
    tan = np.zeros((H, W, 3), np.float32)
    for p, n in hand.items():
        j, i = divmod(p, W)
        pos[j, i] = [CENTER[c] + RADIUS * n[c] for c in range(3)]
        nrm[j, i] = n
        tan[j, i] = hand_frame(n)[0]
    nrm[8, 8] = 0.0  # (0,0,0) normal: unused
    desc_m = copy.deepcopy(desc)
    desc_m["geometry"] = {"type": "maps", "position": "p.exr", "normal": "n.exr", "tangent": "t.exr"}
    folder = make_capture(tmp_path / "maps", desc_m)
    write_image(folder / "p.exr", pos, "float")
    write_image(folder / "n.exr", nrm, "float")
    write_image(folder / "t.exr", tan, "float")
    maps = load_capture(folder)
    assert len(maps) == len(sphere) - 1 and maps.dropped.miss == sphere.dropped.miss + 1
    keep = sphere.pixel != 8 * W + 8
    assert np.array_equal(maps.pixel, sphere.pixel[keep])
    assert np.allclose(maps.wo, sphere.wo[keep], atol=1e-6)
    assert np.allclose(maps.wi, sphere.wi[keep], atol=1e-6)
    assert np.allclose(maps.illuminance, sphere.illuminance[keep], rtol=1e-5, atol=1e-6)
    # without a tangent map the default tangent axis (0, 1, 0) is used, as for the sphere
    desc_m["geometry"].pop("tangent")
    (folder / "capture.json").write_text(json.dumps(desc_m))
    maps2 = load_capture(folder)
    assert np.allclose(maps2.wo, sphere.wo[keep], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# measurement model: multiple lights, exposure, emission
# ------------------------------------------------------------------------------------------------


def test_multi_light_lambert_render_matches_predicted(tmp_path):
    """Render a Lambert + emission sphere lit by 3 lights by hand; predicted(...) must reproduce it."""
    albedo = np.array([0.6, 0.4, 0.2])
    emission = np.array([0.05, 0.02, 0.01])
    desc = base_description(images=2)
    hand = hand_sphere_pixels()
    images = {}
    for entry in desc["images"]:
        img = np.zeros((H, W, 3))
        for p, n in hand.items():
            j, i = divmod(p, W)
            x = [CENTER[c] + RADIUS * n[c] for c in range(3)]
            total = np.zeros(3)
            for light in entry["lights"]:
                if light["type"] == "directional":
                    l_dir, e = light["direction"], np.array(light["illuminance"])
                else:
                    d = [light["position"][c] - x[c] for c in range(3)]
                    l_dir, e = unit(d), np.array(light["intensity"]) / dot(d, d)
                total += albedo / math.pi * e * max(0.0, dot(n, l_dir))
            img[j, i] = entry["exposure"] * (total + emission)
        images[entry["file"]] = img
    s = load_capture(make_capture(tmp_path / "c", desc, images=images))

    def lambert(wo, wi):
        return albedo / math.pi * np.maximum(wi[..., 2:3], 0.0) * np.ones_like(wo)

    pred = predicted(s, lambert, lambda wo: np.broadcast_to(emission, wo.shape))
    assert np.allclose(pred, s.observed, rtol=1e-6, atol=1e-7)  # float32 EXR
    # emission-only samples (every light below the horizon) are kept
    unlit = np.all(s.illuminance == 0, axis=(1, 2))
    assert unlit.any() and np.allclose(s.observed[unlit], s.exposure[unlit, None] * emission, rtol=1e-6)
    # irradiance() = illuminance * cos: f-based form of the same model
    f_pred = np.sum((albedo / math.pi) * s.irradiance(), axis=1) + s.exposure[:, None] * emission
    assert np.allclose(f_pred, s.observed, rtol=1e-6, atol=1e-7)
    # the same under jit with jax arrays (float32)
    import equinox as eqx
    import jax.numpy as jnp

    sj = s.to_jax()
    fn = eqx.filter_jit(lambda ss: predicted(ss, lambda wo, wi: jnp.asarray(albedo, jnp.float32) / math.pi
                                             * jnp.maximum(wi[..., 2:3], 0.0),
                                             lambda wo: jnp.broadcast_to(jnp.asarray(emission, jnp.float32), wo.shape)))
    out = fn(sj)
    assert out.dtype == jnp.float32 and np.allclose(np.asarray(out), s.observed, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# colour spaces, integer images, clipping, NaN, mask
# ------------------------------------------------------------------------------------------------


def test_srgb_decode_and_rec709_matrix_equal_colour_science():
    codes = np.arange(256) / 255.0
    assert np.allclose(srgb_eotf(codes), colour.models.eotf_sRGB(codes), rtol=1e-12, atol=1e-15)
    m = rgb_to_acescg_matrix("lin_rec709")
    ref = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["sRGB"], colour.RGB_COLOURSPACES["ACEScg"],
                                   chromatic_adaptation_transform="Bradford")
    assert np.allclose(m, ref, rtol=0, atol=1e-15)
    assert np.array_equal(rgb_to_acescg_matrix("srgb_texture"), m)
    # published Rec.709 -> AP1 (Bradford) matrix of the OpenColorIO ACES configs / MaterialX, 4 decimals
    published = [[0.6131, 0.3395, 0.0474], [0.0702, 0.9164, 0.0134], [0.0206, 0.1096, 0.8698]]
    assert np.allclose(m, published, atol=1.5e-4)
    assert np.allclose(m.sum(axis=1), 1.0, atol=2e-4)  # white stays white (ACES white is only ~D60)
    for alias in ("lin_ap1", "acescg", "ACEScg"):
        assert np.array_equal(rgb_to_acescg_matrix(alias), np.eye(3))


def test_png_8bit_srgb_decoded_converted_and_clipped_dropped(tmp_path):
    desc = base_description(images=1, fmt_ext="png", color_space="srgb_texture")
    desc["images"][0]["lights"] = [{"type": "directional", "direction": [0.0, 0.0, 1.0],
                                    "illuminance": [1.0, 0.5, 0.25]}]
    hand = hand_sphere_pixels()
    img = np.zeros((H, W, 3), dtype=np.int64)
    rng = np.random.default_rng(1)
    img[...] = rng.integers(1, 255, size=img.shape)  # 1..254: never clipped
    clipped = [p for p in list(hand)[::7]]
    for q, p in enumerate(clipped):
        j, i = divmod(p, W)
        img[j, i, q % 3] = 255
    img[0, 0] = 255  # outside the sphere: a miss, not a clip
    assert 0 not in hand
    folder = make_capture(tmp_path / "c", desc, images={"images/000.png": img}, fmt="uint8")
    s = load_capture(folder)
    assert s.dropped.clipped == len(clipped) and len(s) == len(hand) - len(clipped)
    assert not set(clipped) & set(s.pixel.tolist())
    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["sRGB"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    for r in range(0, len(s), 11):
        j, i = divmod(int(s.pixel[r]), W)
        expected = m @ colour.models.eotf_sRGB(img[j, i] / 255.0)
        assert np.allclose(s.observed[r], expected, rtol=1e-10, atol=1e-14)
        # the code values' rounding (half a step), decoded there and carried by |M|: every value between
        # the neighbouring half-codes lies within it
        half = colour.models.eotf_sRGB((img[j, i] + 0.5) / 255.0) - colour.models.eotf_sRGB(img[j, i] / 255.0)
        assert np.allclose(s.quantum[r], np.abs(m) @ half, rtol=1e-9)  # (the EOTF is convex: upwards is larger)
        for step in (-0.5, 0.5):
            assert np.all(np.abs(m @ colour.models.eotf_sRGB((img[j, i] + step) / 255.0) - s.observed[r])
                          <= s.quantum[r] * (1 + 1e-9))
    # light colours are converted too (linear Rec.709 primaries)
    assert np.allclose(s.illuminance[:, 0], m @ np.array([1.0, 0.5, 0.25]), rtol=1e-12)
    assert s.meta.color_space == "srgb_texture"


def test_tiff_16bit_lin_rec709_and_clipping(tmp_path):
    desc = base_description(images=1, fmt_ext="tif", color_space="lin_rec709")
    hand = hand_sphere_pixels()
    img = np.full((H, W, 3), 40000, dtype=np.int64)
    img[..., 1] = 65534  # one below the maximum code: kept
    p_clip = sorted(hand)[:3]
    for p in p_clip:
        j, i = divmod(p, W)
        img[j, i, 2] = 65535
    s = load_capture(make_capture(tmp_path / "c", desc, images={"images/000.tif": img}, fmt="uint16"))
    assert s.dropped.clipped == 3 and len(s) == len(hand) - 3
    m = rgb_to_acescg_matrix("lin_rec709")
    assert np.allclose(s.observed, m @ np.array([40000, 65534, 40000]) / 65535.0, rtol=1e-12)
    assert np.allclose(s.quantum, np.abs(m) @ np.full(3, 0.5 / 65535.0), rtol=1e-12)


def test_jpeg_half_exr_and_hdr_are_read(tmp_path):
    desc = base_description(images=2, fmt_ext="jpg")
    folder = make_capture(tmp_path / "c", desc, fmt="uint8")  # constant code 100
    s = load_capture(folder)
    assert len(s) == 2 * len(hand_sphere_pixels())
    assert np.allclose(s.observed, 100 / 255.0, atol=2 / 255.0)
    desc = base_description(images=1)
    img = np.full((H, W, 3), 7.5, np.float32)  # float images: large values are not clipped
    s = load_capture(make_capture(tmp_path / "h", desc, images={"images/000.exr": img}, fmt="half"))
    assert s.dropped.clipped == 0 and np.allclose(s.observed, 7.5)
    assert not np.any(s.quantum)  # float values carry no code rounding
    desc = base_description(images=1, fmt_ext="hdr")
    s = load_capture(make_capture(tmp_path / "r", desc, fill=3.0))  # Radiance RGBE: 8-bit mantissas
    assert len(s) == len(hand_sphere_pixels()) and np.allclose(s.observed, 3.0, rtol=1e-2)


def test_nonfinite_pixels_dropped_and_counted(tmp_path):
    desc = base_description(images=2)
    hand = sorted(hand_sphere_pixels())
    img = np.full((H, W, 3), 0.5, np.float32)
    bad = hand[::9]
    for q, p in enumerate(bad):
        j, i = divmod(p, W)
        img[j, i, q % 3] = [np.nan, np.inf, -np.inf][q % 3]
    s = load_capture(make_capture(tmp_path / "c", desc, images={"images/000.exr": img}))
    assert s.dropped.nonfinite == len(bad)
    assert not set(bad) & set(s.pixel[s.image == 0].tolist())
    assert np.all(np.isfinite(s.observed)) and len(s) == 2 * len(hand) - len(bad)


def test_mask_honoured(tmp_path):
    desc = base_description(images=2, mask="mask.png")
    folder = make_capture(tmp_path / "c", desc)
    mask = np.full((H, W), 255, dtype=np.int64)
    mask[:, : W // 2] = 0
    mask[3, 12] = 0
    write_image(folder / "mask.png", mask, "uint8")
    s = load_capture(folder)
    hand = hand_sphere_pixels()
    masked = {p for p in hand if (p % W) < W // 2 or p == 3 * W + 12}
    assert s.dropped.masked == 2 * len(masked)
    assert s.dropped.miss == 2 * (W * H - len(hand))  # a miss is counted as a miss even if masked
    assert set(s.pixel.tolist()) == set(hand) - masked


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------


def _set(path, value):
    def mutate(d):
        obj = d
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value
    return mutate


def _delete(path):
    def mutate(d):
        obj = d
        for k in path[:-1]:
            obj = obj[k]
        del obj[path[-1]]
    return mutate


def _all_lights_from_behind(d):
    for img in d["images"]:
        img["lights"] = [{"type": "directional", "direction": [0.0, 0.0, -1.0], "illuminance": [1.0, 1.0, 1.0]}
                         for _ in img["lights"]]


BAD_JSON = [
    # (id, mutation, substrings expected in the message besides capture.json)
    ("unknown_top_key", _set(["colour"], "x"), ["colour", "unknown key"]),
    ("unknown_camera_key", _set(["camera", "focal"], 1.0), ["camera.focal", "allowed"]),
    ("fov_on_orthographic", _set(["camera", "fov_y_deg"], 40.0), ["camera.fov_y_deg", "unknown key"]),
    ("unknown_camera_type", _set(["camera", "type"], "fisheye"), ["camera.type", "orthographic, perspective"]),
    ("bad_width", _set(["camera", "width"], 0), ["camera.width", "integer"]),
    ("unknown_geometry_key", _set(["geometry", "normal"], [0, 0, 1]), ["geometry.normal", "unknown key"]),
    ("unknown_geometry_type", _set(["geometry", "type"], "cube"), ["geometry.type", "sphere, plane, maps"]),
    ("zero_radius", _set(["geometry", "radius"], 0.0), ["geometry.radius", "> 0"]),
    ("zero_tangent_axis", _set(["geometry", "tangent_axis"], [0, 0, 0]), ["geometry.tangent_axis", "zero"]),
    ("unknown_image_key", _set(["images", 1, "gain"], 2.0), ["images[1].gain", "unknown key"]),
    ("unknown_light_key", _set(["images", 0, "lights", 1, "color"], [1, 1, 1]), ["images[0].lights[1].color"]),
    ("unknown_light_type", _set(["images", 0, "lights", 0, "type"], "spot"),
     ["images[0].lights[0].type", "directional, point"]),
    ("non_unit_direction", _set(["images", 0, "lights", 1, "direction"], [0.0, 0.0, 1.01]),
     ["images[0].lights[1].direction", "unit"]),
    ("zero_direction", _set(["images", 1, "lights", 0, "direction"], [0.0, 0.0, 0.0]),
     ["images[1].lights[0].direction", "zero"]),
    ("negative_illuminance", _set(["images", 0, "lights", 0, "illuminance"], [1.0, -0.1, 1.0]),
     ["images[0].lights[0].illuminance[1]", ">= 0"]),
    ("negative_intensity", _set(["images", 0, "lights", 2, "intensity"], [-1.0, 1.0, 1.0]),
     ["images[0].lights[2].intensity[0]"]),
    ("illuminance_not_rgb", _set(["images", 0, "lights", 0, "illuminance"], 3.0),
     ["images[0].lights[0].illuminance", "RGB"]),
    ("missing_direction", _delete(["images", 0, "lights", 0, "direction"]),
     ["images[0].lights[0].direction", "missing"]),
    ("unknown_color_space", _set(["color_space"], "srgb"), ["color_space", "lin_ap1", "srgb_texture"]),
    ("wrong_format", _set(["format"], "openpbr-material"), ["format", "openpbr-capture"]),
    ("wrong_version", _set(["version"], 2), ["version", "1"]),
    ("bool_version", _set(["version"], True), ["version"]),
    ("zero_exposure", _set(["images", 1, "exposure"], 0.0), ["images[1].exposure", "> 0"]),
    ("missing_images", _delete(["images"]), ["images", "missing"]),
    ("empty_images", _set(["images"], []), ["images", "non-empty"]),
    ("lights_not_list", _set(["images", 0, "lights"], {}), ["images[0].lights", "array"]),
    ("up_parallel", _set(["camera", "up"], [0.0, 0.0, 1.0]), ["camera.up", "parallel"]),
    ("lights_never_reach", lambda d: _all_lights_from_behind(d),
     ["images", "no light reaches"]),
]


@pytest.fixture()
def good_capture(tmp_path):
    return make_capture(tmp_path / "good", base_description(images=2))


def test_good_capture_loads(good_capture):
    assert len(load_capture(good_capture)) > 0
    assert read_capture_description(good_capture).camera.width == W


@pytest.mark.parametrize("name,mutate,expected", BAD_JSON, ids=[b[0] for b in BAD_JSON])
def test_bad_description_raises_capture_error(good_capture, name, mutate, expected):
    d = json.loads((good_capture / "capture.json").read_text())
    mutate(d)
    (good_capture / "capture.json").write_text(json.dumps(d))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CaptureError) as e:
            load_capture(good_capture)
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    assert str(good_capture / "capture.json") in msg, msg
    for sub in expected:
        assert sub in msg, msg


def test_perspective_without_fov(good_capture):
    d = json.loads((good_capture / "capture.json").read_text())
    d["camera"]["type"] = "perspective"
    d["camera"].pop("ortho_height")
    (good_capture / "capture.json").write_text(json.dumps(d))
    with pytest.raises(CaptureError, match=r"camera\.fov_y_deg: missing required key"):
        load_capture(good_capture)


def test_missing_capture_json_and_invalid_json(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="capture.json.*not found"):
        load_capture(tmp_path / "empty")
    (tmp_path / "empty" / "capture.json").write_text('{"format": "openpbr-capture", "version": 1,')
    with pytest.raises(CaptureError, match="capture.json.*not valid JSON"):
        load_capture(tmp_path / "empty")
    (tmp_path / "empty" / "capture.json").write_text('{"format": "openpbr-capture", "format": "x"}')
    with pytest.raises(CaptureError, match="duplicate key"):
        load_capture(tmp_path / "empty")


def test_missing_image_file(good_capture):
    (good_capture / "images" / "001.exr").unlink()
    with pytest.raises(CaptureError) as e:
        load_capture(good_capture)
    assert "images/001.exr" in str(e.value) and "images[1].file" in str(e.value) and "not found" in str(e.value)


def test_wrong_image_size(good_capture):
    write_image(good_capture / "images" / "001.exr", np.zeros((H, W + 1, 3)), "float")
    with pytest.raises(CaptureError) as e:
        load_capture(good_capture)
    msg = str(e.value)
    assert "images/001.exr" in msg and "images[1].file" in msg and f"expected {W}x{H}" in msg


def test_unreadable_image(good_capture):
    (good_capture / "images" / "000.exr").write_bytes(b"not an image")
    with pytest.raises(CaptureError, match=r"000\.exr: images\[0\]\.file: OpenImageIO cannot read"):
        load_capture(good_capture)


def test_nan_only_image(good_capture):
    write_image(good_capture / "images" / "001.exr", np.full((H, W, 3), np.nan), "float")
    with pytest.raises(CaptureError) as e:
        load_capture(good_capture)
    assert "images/001.exr" in str(e.value) and "NaN" in str(e.value)


def test_mask_errors(good_capture):
    d = json.loads((good_capture / "capture.json").read_text())
    d["mask"] = "mask.png"
    (good_capture / "capture.json").write_text(json.dumps(d))
    with pytest.raises(CaptureError, match=r"mask\.png: mask: file not found"):
        load_capture(good_capture)
    write_image(good_capture / "mask.png", np.full((H - 1, W), 255), "uint8")
    with pytest.raises(CaptureError, match=r"mask\.png: mask: image is"):
        load_capture(good_capture)
    write_image(good_capture / "mask.png", np.full((H, W, 3), 255), "uint8")
    with pytest.raises(CaptureError, match="single-channel"):
        load_capture(good_capture)


def test_image_whose_lights_miss_warns(good_capture):
    d = json.loads((good_capture / "capture.json").read_text())
    d["images"][1]["lights"][0]["direction"] = [0.0, 0.0, -1.0]
    (good_capture / "capture.json").write_text(json.dumps(d))
    with pytest.warns(UserWarning, match=r"images\[1\]"):
        s = load_capture(good_capture)
    assert np.all(s.illuminance[s.image == 1] == 0)


# ------------------------------------------------------------------------------------------------
# reference captures (independent implementation)
# ------------------------------------------------------------------------------------------------


def _reference_folders():
    out = [DATA / "plastic_red"] if (DATA / "plastic_red").is_dir() else []
    if SHARED.is_dir():
        out += sorted(p for p in SHARED.iterdir() if (p / "capture.json").is_file())
    return out


@pytest.mark.parametrize("folder", _reference_folders(), ids=lambda p: f"{p.parent.parent.name}/{p.name}")
def test_reference_capture(folder):
    s = load_capture(folder)
    desc = json.loads((folder / "capture.json").read_text())
    n_img = len(desc["images"])
    assert n_img == 12
    assert len(np.unique(s.pixel)) == 5980 and len(s) == 5980 * n_img
    assert s.dropped.total == (96 * 96 - 5980) * n_img
    for k in range(n_img):
        assert np.sum(s.image == k) == 5980
    # frame convention of the README, by hand, at a few pixels
    for r in range(0, len(s), 997):
        j, i = divmod(int(s.pixel[r]), 96)
        x, y = (i + 0.5 - 48) * 2.2 / 96, (48 - (j + 0.5)) * 2.2 / 96
        n = [x, y, math.sqrt(1 - x * x - y * y)]
        t, b = hand_frame(n, (0.0, 1.0, 0.0))
        assert np.allclose(s.wo[r], to_local([0.0, 0.0, 1.0], t, b, n), atol=1e-12)
        light = desc["images"][int(s.image[r])]["lights"][0]
        wi = to_local(light["direction"], t, b, n)
        assert np.allclose(s.wi[r, 0], wi, atol=1e-12)
        assert np.allclose(s.illuminance[r, 0], light["illuminance"] if wi[2] > 0 else 0.0)
    # independent data: where a light is below our horizon the (non-emissive) sample is black,
    # where it is above it reflects light -> our normals and light directions agree with theirs
    gt = json.loads((folder / "ground_truth.json").read_text())["parameters"]
    if gt.get("emission_luminance", 0.0) == 0.0:
        lit = s.illuminance[:, 0].max(-1) > 0
        assert lit.sum() > 0.5 * len(s) and (~lit).sum() > 0.1 * len(s)
        assert np.all(s.observed[~lit] == 0.0)
        assert np.all(s.observed[lit].max(-1) > 0.0)
    if folder.name == "aluminum_brushed":
        # anisotropy 0.9: alpha_t > alpha_b, so in image 000 (light along the view) the highlight
        # extends along t: samples whose wo tilts towards t are brighter than those tilting to b
        m = s.image == 0
        wo, o = s.wo[m], s.observed[m].mean(-1)
        band = np.abs(wo[:, 2] - 0.95) < 0.01
        along_t = band & (np.abs(wo[:, 0]) > 3 * np.abs(wo[:, 1]))
        along_b = band & (np.abs(wo[:, 1]) > 3 * np.abs(wo[:, 0]))
        assert along_t.sum() > 10 and along_b.sum() > 10
        assert o[along_t].mean() > 100 * o[along_b].mean()


# ------------------------------------------------------------------------------------------------
# MERL
# ------------------------------------------------------------------------------------------------

KD = np.array([0.5, 0.4, 0.3])
KS = np.array([0.3, 0.35, 0.4])
BLINN_E = 40.0


def analytic_brdf(wo, wi):
    """Lambert 0.5/pi-ish + normalised Blinn-Phong lobe, f in 1/sr."""
    h = wo + wi
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    lobe = (BLINN_E + 2) / (8 * math.pi) * np.clip(h[..., 2], 0, None) ** BLINN_E
    return KD / math.pi + KS * lobe[..., None]


@pytest.fixture(scope="module")
def merl_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("merl") / "analytic.binary"
    write_merl(path, analytic_brdf)
    return path


def merl_index(wo, wi):
    """Standard MERL lookup (half/difference angles) of one direction pair, written from the paper."""
    h = unit([wo[c] + wi[c] for c in range(3)])
    theta_h = math.acos(max(-1.0, min(1.0, h[2])))
    phi_h = math.atan2(h[1], h[0])
    # d = R_y(-theta_h) R_z(-phi_h) wi
    c, s_ = math.cos(-phi_h), math.sin(-phi_h)
    v = [c * wi[0] - s_ * wi[1], s_ * wi[0] + c * wi[1], wi[2]]
    c, s_ = math.cos(-theta_h), math.sin(-theta_h)
    d = [c * v[0] + s_ * v[2], v[1], -s_ * v[0] + c * v[2]]
    theta_d = math.acos(max(-1.0, min(1.0, d[2])))
    phi_d = math.atan2(d[1], d[0])
    if phi_d < 0:
        phi_d += math.pi
    i = min(89, max(0, int(math.sqrt(theta_h / (math.pi / 2)) * 90)))
    j = min(89, max(0, int(theta_d / (math.pi / 2) * 90)))
    k = min(179, max(0, int(phi_d / math.pi * 180)))
    return (i * 90 + j) * 180 + k


def test_merl_round_trip(merl_file):
    assert merl_file.stat().st_size == 12 + 3 * 90 * 90 * 180 * 8
    s = load_merl(merl_file, step=(3, 3, 6), color_space="lin_ap1")
    expected = analytic_brdf(s.wo, s.wi[:, 0]) * s.wi[:, 0, 2:3]
    assert np.allclose(s.observed, expected, rtol=1e-12, atol=0)
    assert np.all(s.wo[:, 2] > 0) and np.all(s.wi[:, 0, 2] > 0)
    assert np.all(s.illuminance == 1.0) and s.meta.source == "merl"
    n_sel = 30 * 30 * 30
    assert len(s) + s.dropped.below_horizon == n_sel and s.dropped.below_horizon > 0
    assert s.dropped.invalid == 0
    # bin centres: theta_h follows the sqrt mapping of the bin index
    i = s.pixel // (90 * 180)
    h = s.wo + s.wi[:, 0]
    theta_h = np.arccos(h[:, 2] / np.linalg.norm(h, axis=-1))
    assert np.allclose(theta_h, ((i + 0.5) / 90) ** 2 * (math.pi / 2), atol=1e-9)
    # the standard forward lookup of each returned direction pair lands in its own bin
    for r in range(0, len(s), 499):
        assert merl_index(s.wo[r], s.wi[r, 0]) == s.pixel[r]


def test_merl_file_layout_by_standard_lookup(merl_file):
    """Read raw doubles at the bin found by the standard lookup of random directions."""
    raw = np.fromfile(merl_file, dtype="<f8", offset=12).reshape(3, -1)
    header = np.fromfile(merl_file, dtype="<i4", count=3)
    assert tuple(header) == MERL_SHAPE
    rng = np.random.default_rng(3)
    for _ in range(40):
        # random pair from random bin-centre angles (theta_h, theta_d, phi_d), then rotated in azimuth
        i, j, k = rng.integers(0, 60), rng.integers(0, 60), rng.integers(0, 180)
        th, td, pd = ((i + 0.5) / 90) ** 2 * math.pi / 2, (j + 0.5) * math.pi / 180, (k + 0.5) * math.pi / 180
        d = [math.sin(td) * math.cos(pd), math.sin(td) * math.sin(pd), math.cos(td)]
        rot = lambda v: [math.cos(th) * v[0] + math.sin(th) * v[2], v[1], -math.sin(th) * v[0] + math.cos(th) * v[2]]  # noqa: E731
        wi, wo = rot(d), rot([-d[0], -d[1], d[2]])
        if wi[2] <= 0 or wo[2] <= 0:
            continue
        phi = rng.uniform(0, 2 * math.pi)  # isotropy: any azimuth gives the same bin
        rz = lambda v: [math.cos(phi) * v[0] - math.sin(phi) * v[1], math.sin(phi) * v[0] + math.cos(phi) * v[1], v[2]]  # noqa: E731
        idx = merl_index(rz(wo), rz(wi))
        assert idx == (i * 90 + j) * 180 + k
        f = raw[:, idx] * np.asarray(MERL_SCALE)
        assert np.allclose(f, analytic_brdf(np.array(wo), np.array(wi)), rtol=1e-12)


def test_merl_colour_subsample_invalid_and_errors(merl_file, tmp_path):
    a = load_merl(merl_file, step=(6, 6, 12), color_space="lin_ap1")
    b = load_merl(merl_file, step=(6, 6, 12))  # default lin_rec709
    assert np.allclose(b.observed, a.observed @ rgb_to_acescg_matrix("lin_rec709").T, rtol=1e-12)
    c = load_merl(merl_file, step=(6, 6, 12), max_samples=100, seed=1)
    assert len(c) == 100 and set(c.pixel.tolist()) <= set(b.pixel.tolist())
    # negative (unmeasured) values are skipped and counted
    path = tmp_path / "neg.binary"
    write_merl(path, lambda wo, wi: np.where((wo[:, 2:3] < 0.5), -1.0, analytic_brdf(wo, wi)))
    s = load_merl(path, step=(6, 6, 12), color_space="lin_ap1")
    assert s.dropped.invalid > 0 and np.all(s.wo[:, 2] >= 0.5)
    assert len(s) + s.dropped.invalid + s.dropped.below_horizon == 15 * 15 * 15
    # errors
    bad = tmp_path / "bad.binary"
    bad.write_bytes(np.asarray([90, 90, 90], "<i4").tobytes() + b"\0" * 64)
    with pytest.raises(CaptureError, match=r"bad\.binary: header: dimensions \(90, 90, 90\)"):
        load_merl(bad)
    bad.write_bytes(np.asarray(MERL_SHAPE, "<i4").tobytes() + b"\0" * 64)
    with pytest.raises(CaptureError, match=r"bad\.binary: file has 76 bytes"):
        load_merl(bad)
    with pytest.raises(CaptureError, match="not found"):
        load_merl(tmp_path / "none.binary")


# ------------------------------------------------------------------------------------------------
# tables, from_arrays, dispatch
# ------------------------------------------------------------------------------------------------


def _table_arrays(n=50, seed=0):
    rng = np.random.default_rng(seed)
    wi = rng.normal(size=(n, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2])
    wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
    return wo, wi, rng.uniform(0, 1, size=(n, 3))


@pytest.mark.parametrize("ext", ["npz", "csv"])
def test_table_round_trip(tmp_path, ext):
    wo, wi, value = _table_arrays()
    path = tmp_path / f"t.{ext}"
    write_table(path, wo, wi, value)
    s = load_table(path)
    assert np.allclose(s.wo, wo, rtol=1e-15) and np.allclose(s.wi[:, 0], wi, rtol=1e-15)
    assert np.allclose(s.observed, value, rtol=1e-15) and np.all(s.illuminance == 1.0)
    assert np.array_equal(s.pixel, np.arange(50)) and s.meta.source == "table"
    s2 = load_table(path, color_space="lin_rec709")
    assert np.allclose(s2.observed, value @ rgb_to_acescg_matrix("lin_rec709").T)
    assert np.allclose(predicted(s, lambda a, b: np.broadcast_to(value[:, None], b.shape)), s.observed)


def test_table_npz_color_space_and_errors(tmp_path):
    wo, wi, value = _table_arrays()
    p = tmp_path / "a.npz"
    write_table(p, wo, wi, value, color_space="lin_rec709")
    assert np.allclose(load_table(p).observed, value @ rgb_to_acescg_matrix("lin_rec709").T)
    np.savez(p, wi=wi, wo=wo, value=value, weight=np.ones(50))
    with pytest.raises(CaptureError, match=r"a\.npz: weight: unknown array"):
        load_table(p)
    np.savez(p, wi=wi, wo=wo[:49], value=value)
    with pytest.raises(CaptureError, match="same N"):
        load_table(p)
    np.savez(p, wi=wi[:, :2], wo=wo, value=value)
    with pytest.raises(CaptureError, match=r"a\.npz: wi: expected a numeric array of shape \(N, 3\)"):
        load_table(p)
    wi2 = wi.copy()
    wi2[7] *= 1.01
    np.savez(p, wi=wi2, wo=wo, value=value)
    with pytest.raises(CaptureError, match=r"a\.npz: wi: 1 of 50 rows are not unit vectors \(first: row 7"):
        load_table(p)
    np.savez(p, wi=wi, wo=wo, value=value, color_space=np.asarray("srgb"))
    with pytest.raises(CaptureError, match="color_space"):
        load_table(p)


def test_table_csv_errors(tmp_path):
    wo, wi, value = _table_arrays(5)
    p = tmp_path / "a.csv"
    write_table(p, wo, wi, value)
    lines = p.read_text().splitlines()
    p.write_text("\n".join([lines[0].replace("wo_x", "wox")] + lines[1:]))
    with pytest.raises(CaptureError, match=r"a\.csv: header: .*expected wi_x,wi_y,wi_z,wo_x,wo_y,wo_z,r,g,b"):
        load_table(p)
    bad = lines[3].split(",")
    bad[7] = "nan"
    p.write_text("\n".join(lines[:3] + [",".join(bad)] + lines[4:]))
    with pytest.raises(CaptureError, match=r"a\.csv: g: 1 non-finite rows \(first: data row 2\)"):
        load_table(p)
    bad[7] = "abc"
    p.write_text("\n".join(lines[:3] + [",".join(bad)] + lines[4:]))
    with pytest.raises(CaptureError, match=r"a\.csv: line 4, column g: 'abc' is not a number"):
        load_table(p)
    bad = lines[2].split(",")
    bad[3] = "0.9"
    bad[4] = "0.9"
    p.write_text("\n".join(lines[:2] + [",".join(bad)] + lines[3:]))
    with pytest.raises(CaptureError, match=r"a\.csv: wo_x,wo_y,wo_z: 1 of 5 rows are not unit"):
        load_table(p)


def test_from_arrays_and_dispatch(tmp_path, merl_file):
    wo, wi, value = _table_arrays(20)
    wi3 = np.stack([wi, wi[::-1], wi], axis=1)
    s = Samples.from_arrays(wo, wi3, value, illuminance=np.ones((20, 3)) * [1.0, 0.5, 0.0])
    assert s.wi.shape == (20, 3, 3) and np.allclose(s.illuminance[:, 1], 0.5)
    assert np.array_equal(s.light[0], [0, 1, 2]) and len(s.select(s.pixel < 5)) == 5
    with pytest.raises(CaptureError, match="wi"):
        Samples.from_arrays(wo, wi[:, :2], value)
    with pytest.raises(CaptureError, match="not unit"):
        Samples.from_arrays(wo * 2, wi, value)
    with pytest.raises(CaptureError, match="illuminance"):
        Samples.from_arrays(wo, wi, value, illuminance=-np.ones(20))
    # a bound on the values' rounding: >= 0, per sample (and channel), carried to ACEScg by |M|
    assert not np.any(s.quantum) and s.quantum.shape == (20, 3)
    q = Samples.from_arrays(wo, wi, value, quantum=np.full(20, 1e-3), color_space="lin_rec709")
    assert np.allclose(q.quantum, np.abs(rgb_to_acescg_matrix("lin_rec709")).sum(axis=1) * 1e-3)
    assert np.array_equal(q.select(q.pixel < 5).quantum, q.quantum[:5])
    with pytest.raises(CaptureError, match=r"quantum: expected quantum >= 0"):
        Samples.from_arrays(wo, wi, value, quantum=-np.ones(20))
    with pytest.raises(CaptureError, match=r"quantum: expected shape \(20, 3\)"):
        Samples.from_arrays(wo, wi, value, quantum=np.ones((20, 2)))
    # dispatch
    write_table(tmp_path / "t.csv", wo, wi, value)
    assert load_samples(tmp_path / "t.csv").meta.source == "table"
    assert load_samples(merl_file, step=10).meta.source == "merl"
    folder = make_capture(tmp_path / "c", base_description(images=1))
    assert load_samples(folder).meta.source == "capture"
    assert load_samples(folder / "capture.json").meta.source == "capture"
    with pytest.raises(CaptureError, match="unknown sample source"):
        (tmp_path / "x.txt").write_text("")
        load_samples(tmp_path / "x.txt")
    with pytest.raises(CaptureError, match="capture.json"):
        load_samples(tmp_path)
