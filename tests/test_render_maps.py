"""Rendering spatially varying materials (MaterialMaps): every hit pixel is a texel with its own values and
shading normal; the results are checked against plain Materials and against frames rotated by hand."""

import json
import math

import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit._cli import main
from openpbr_fit._maps import MaterialMaps
from openpbr_fit._render import render_capture, write_capture

W, H = 16, 12
BASE = {"base_color": (0.6, 0.3, 0.2), "specular_roughness": 0.35, "coat_weight": 0.5, "coat_roughness": 0.25}
LIGHTS = [
    {"type": "point", "position": [0.3, -0.2, 2.0], "intensity": [4.0, 3.0, 2.0]},
    {"type": "directional", "direction": [0.6, 0.0, 0.8], "illuminance": [2.0, 2.0, 2.0]},
    {"type": "point", "position": [-1.5, 1.0, 1.0], "intensity": [3.0, 3.0, 3.0]},
    {"type": "point", "position": [6.0, 0.0, -0.5], "intensity": [40.0, 40.0, 40.0]},  # below the plane
]


def _scene(geometry, lights=LIGHTS, color_space="lin_ap1", width=W, height=H):
    return {
        "format": "openpbr-capture", "version": 1, "color_space": color_space,
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": width, "height": height, "ortho_height": 2.0},
        "geometry": geometry,
        "images": [{"file": f"images/{k:03d}.exr", "exposure": 0.5 + 0.25 * k, "lights": [light]}
                   for k, light in enumerate(lights)],
    }


def _plane(tangent=(1.0, 0.0, 0.0)):
    return {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0], "tangent": list(tangent)}


def _write(tmp_path, scene, name="scene.json"):
    path = tmp_path / name
    path.write_text(json.dumps(scene))
    return path


@pytest.fixture
def plane_scene(tmp_path):
    return _write(tmp_path, _scene(_plane()))


@pytest.fixture
def sphere_scene(tmp_path):
    """A sphere that misses the image's corners, in linear Rec.709 (a colour conversion on the way)."""
    return _write(tmp_path, _scene({"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.9},
                                   color_space="lin_rec709"))


def _uniform_maps(material, names):
    """Maps holding ``material``'s own values of ``names`` at every texel."""
    maps = {n: np.broadcast_to(np.asarray(material[n], dtype=float), (H, W) + np.shape(material[n])) for n in names}
    return MaterialMaps(material, maps)


def _tilted_normals(max_deg=30.0, seed=3):
    """Unit normals (H, W, 3) at random tilts up to ``max_deg`` from +z, random azimuths."""
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(5.0, max_deg, (H, W)))
    phi = rng.uniform(0.0, 2.0 * math.pi, (H, W))
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


def _pixel_positions(scene):
    """World positions (H, W, 3) of the pixel centres on the plane z = 0 under the test's orthographic camera."""
    s = scene["camera"]["ortho_height"] / H
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return np.stack([(cols - W / 2) * s, (H / 2 - rows) * s, np.zeros_like(cols)], axis=-1)


def _towards_light(light, x):
    """(unit direction towards the light, illuminance) at world points x (..., 3)."""
    if light["type"] == "directional":
        return np.broadcast_to(light["direction"], x.shape), np.broadcast_to(light["illuminance"], x.shape)
    d = np.asarray(light["position"]) - x
    d2 = np.sum(d * d, -1, keepdims=True)
    return d / np.sqrt(d2), np.asarray(light["intensity"]) / d2


def _rotation_to(n):
    """Rotation matrices (..., 3, 3) taking +z to the unit vectors n by the shortest arc (Rodrigues:
    I + sin(a) K + (1 - cos(a)) K^2 with K the cross-product matrix of the unit axis z x n)."""
    axis = np.stack([-n[..., 1], n[..., 0], np.zeros_like(n[..., 0])], axis=-1)
    sin = np.linalg.norm(axis, axis=-1)[..., None, None]
    cos = n[..., 2][..., None, None]
    kx, ky, kz = np.moveaxis(axis / np.linalg.norm(axis, axis=-1, keepdims=True), -1, 0)
    zero = np.zeros_like(kx)
    k = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1), np.stack([-ky, kx, zero], -1)], -2)
    return np.eye(3) + sin * k + (1.0 - cos) * (k @ k)


def _by_hand(scene, material, to_shading):
    """Every image of the plane scene computed pixel by pixel: ``to_shading(v)`` takes world vectors (H, W, 3)
    into each pixel's shading frame; a light below the geometric horizon (the plane z = 0) is dropped."""
    import jax

    x = _pixel_positions(scene)
    wo = to_shading(np.broadcast_to([0.0, 0.0, 1.0], x.shape))
    images = []
    with jax.enable_x64(True):
        bsdf = jax.jit(lambda a, b: opf.evaluate_bsdf(material.parameters, a, b))
        for entry in scene["images"]:
            wi_world, e = _towards_light(entry["lights"][0], x)
            wi = to_shading(wi_world)
            value = np.asarray(bsdf(wo, wi))
            above = (wi_world[..., 2] > 0)[..., None]
            images.append(entry["exposure"] * np.where(above, value * e, 0.0))
    return images


def test_uniform_maps_render_as_the_material(sphere_scene):
    material = opf.Material(BASE)
    plain = render_capture(material, sphere_scene)
    mapped = render_capture(_uniform_maps(material, ["base_color", "specular_roughness", "coat_weight"]),
                            sphere_scene)
    assert not plain["hit"].all() and plain["hit"].any()
    np.testing.assert_array_equal(mapped["hit"], plain["hit"])
    assert max(img.max() for img in plain["images"]) > 0.05
    for a, b in zip(mapped["images"], plain["images"]):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12)


def test_flat_normal_map_changes_nothing(sphere_scene):
    material = opf.Material(BASE)
    colours = np.random.default_rng(1).uniform(0.1, 0.9, (H, W, 3))
    without = render_capture(MaterialMaps(material, {"base_color": colours}), sphere_scene)
    flat = np.broadcast_to([0.0, 0.0, 1.0], (H, W, 3))
    with_flat = render_capture(MaterialMaps(material, {"base_color": colours, "geometry_normal": flat}),
                               sphere_scene)
    for a, b in zip(with_flat["images"], without["images"]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    # the colour map itself is used: its texels differ from the shared colour's rendering
    shared = render_capture(material, sphere_scene)
    assert not np.allclose(without["images"][0], shared["images"][0], rtol=1e-3)


def test_tilted_normals_match_a_frame_rotated_by_hand(tmp_path):
    """Isotropic material: any frame with the shading normal gives the BSDF's value, here the shortest-arc
    rotation of +z onto it.  The light below the plane lights nothing although it is above the shading horizon
    of the texels tilted towards it."""
    scene = _scene(_plane())
    path = _write(tmp_path, scene)
    material = opf.Material(BASE)
    normals = _tilted_normals()
    rendered = render_capture(MaterialMaps(material, {"geometry_normal": normals}), path)
    rot = _rotation_to(normals)
    expected = _by_hand(scene, material, lambda v: np.einsum("...ji,...j->...i", rot, v))
    flat = render_capture(material, path)
    for k, (a, b) in enumerate(zip(rendered["images"], expected)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f"image {k}")
    assert not np.allclose(rendered["images"][0], flat["images"][0], rtol=1e-2)
    assert np.all(rendered["images"][3] == 0.0)
    wi_low = _towards_light(LIGHTS[3], _pixel_positions(scene))[0]
    assert np.any(np.sum(wi_low * normals, -1) > 0.05)  # some texels face the light below the plane


def test_tilted_normals_keep_the_geometry_tangent(tmp_path):
    """Anisotropic material: the shading tangent is the geometry's tangent made perpendicular to the normal,
    and the normal map's x, y, z are the geometry's tangent, bitangent (n x t) and normal."""
    tangent = np.array([0.0, 1.0, 0.0])
    scene = _scene(_plane(tangent))
    path = _write(tmp_path, scene)
    material = opf.Material({**BASE, "specular_roughness_anisotropy": 0.7})
    normals = _tilted_normals(seed=5)
    rendered = render_capture(MaterialMaps(material, {"geometry_normal": normals}), path)
    frame = np.stack([tangent, np.cross([0.0, 0.0, 1.0], tangent), [0.0, 0.0, 1.0]])  # rows: t, b, n (world)
    n_world = normals @ frame
    t_world = tangent - np.sum(n_world * tangent, -1, keepdims=True) * n_world
    t_world /= np.linalg.norm(t_world, axis=-1, keepdims=True)
    b_world = np.cross(n_world, t_world)
    shading = np.stack([t_world, b_world, n_world], axis=-2)  # (H, W, 3 rows, 3)
    expected = _by_hand(scene, material, lambda v: np.einsum("...ij,...j->...i", shading, v))
    for k, (a, b) in enumerate(zip(rendered["images"], expected)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f"image {k}")
    # a tangent turned by 90 degrees gives another highlight: the test sees the tangent
    turned = _by_hand(scene, material,
                      lambda v: np.einsum("...ij,...j->...i", shading[..., [1, 0, 2], :], v))
    assert not np.allclose(turned[0], expected[0], rtol=1e-3)


def test_texels_switching_lobes_render_as_their_own_materials(plane_scene):
    """Metal and dielectric texels side by side: the lobe set covers both, each texel renders as its material."""
    paint = opf.Material({"base_color": (0.2, 0.5, 0.3), "specular_roughness": 0.5})
    gold = paint.replace(base_metalness=1.0, base_color=(1.0, 0.75, 0.35), specular_roughness=0.2)
    metal = np.zeros((H, W))
    metal[:, : W // 2] = 1.0
    colour = np.where(metal[..., None] == 1.0, gold["base_color"], paint["base_color"])
    rough = np.where(metal == 1.0, 0.2, 0.5)
    maps = MaterialMaps(paint, {"base_metalness": metal, "base_color": colour, "specular_roughness": rough})
    rendered = render_capture(maps, plane_scene)
    each = {1.0: render_capture(gold, plane_scene), 0.0: render_capture(paint, plane_scene)}
    for k, img in enumerate(rendered["images"]):
        expected = np.where(metal[..., None] == 1.0, each[1.0]["images"][k], each[0.0]["images"][k])
        np.testing.assert_allclose(img, expected, rtol=1e-9, atol=1e-12)
    assert not np.allclose(each[1.0]["images"][0], each[0.0]["images"][0], rtol=1e-2)


def test_maps_of_another_size_are_refused(tmp_path, plane_scene):
    material = opf.Material(BASE)
    maps = MaterialMaps(material, {"specular_roughness": np.full((W, H), 0.3)})
    with pytest.raises(ValueError, match=rf"{W} x {H} texels.*{H} x {W} pixels"):
        render_capture(maps, plane_scene)
    with pytest.raises(ValueError, match=rf"{W} x {H} texels"):
        write_capture(tmp_path / "out", maps, plane_scene)
    assert not (tmp_path / "out").exists()


def _read_exr(path):
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    data = inp.read_image("float")
    inp.close()
    return np.asarray(data, dtype=float)


def _varied_maps():
    material = opf.Material(BASE, name="varied")
    rng = np.random.default_rng(2)
    maps = {"base_color": rng.uniform(0.1, 0.9, (H, W, 3)), "specular_roughness": rng.uniform(0.2, 0.6, (H, W)),
            "geometry_normal": _tilted_normals(20.0)}
    return MaterialMaps(material, maps)


def _check_ground_truth(folder, maps):
    assert not (folder / "ground_truth.json").exists()
    back = MaterialMaps.load(folder / "ground_truth")
    assert set(back.maps) == set(maps.maps)
    for name, value in maps.maps.items():
        np.testing.assert_allclose(back.maps[name], value, rtol=1e-6, atol=1e-6, err_msg=name)
    for name, value in maps.material.parameters.items():
        if name not in maps.maps:
            assert back.material[name] == value, name


def test_write_capture_writes_a_ground_truth_maps_folder(tmp_path, plane_scene):
    maps = _varied_maps()
    out = write_capture(tmp_path / "cap", maps, plane_scene)
    _check_ground_truth(out, maps)
    rendered = render_capture(maps, plane_scene)
    for k, img in enumerate(rendered["images"]):
        np.testing.assert_allclose(_read_exr(out / f"images/{k:03d}.exr"), img, rtol=1e-6, atol=1e-9)
    with pytest.warns(opf.CaptureWarning, match=r"images\[3\]: no light"):  # the light below the plane
        assert opf.load_capture(out).meta.width == W


def test_render_command_reads_a_maps_folder(tmp_path, plane_scene):
    maps = _varied_maps()
    like = write_capture(tmp_path / "like", opf.Material(BASE), plane_scene)
    folder = maps.save(tmp_path / "maps")
    out = tmp_path / "out"
    assert main(["render", str(folder / "material.json"), "--like", str(like), "-o", str(out)]) == 0
    _check_ground_truth(out, maps)
    expected = render_capture(maps, plane_scene)["images"][1]
    np.testing.assert_allclose(_read_exr(out / "images/001.exr"), expected, rtol=1e-6, atol=1e-9)
