"""(Re)generate the small synthetic captures in data_synthetic/ from OpenPBR example materials.

    python experiments/make_synthetic.py [--out data_synthetic] [--examples DIR]

    python experiments/make_synthetic.py --only sv_inlays sv_relief   # some of them (either kind)

Each capture is rendered with the project's own BSDF (openpbr_fit.write_capture): 64x64 pixels,
12 lights, a ground_truth.json beside it.  The example materials are read from the copy of the
specification's examples in tests/data/openpbr_spec/examples (Apache-2.0, ASWF OpenPBR).
Where a capture needs a layer that no opaque example has (thin film), the change to the example
is stated in CAPTURES below and written into the capture's ground truth.

The spatially varying captures (SPATIAL, names sv_*) are materials with maps (openpbr_fit._maps.MaterialMaps)
whose maps are written procedurally here (numpy, deterministic): 128x128 texels on the plane z = 0, which
spans [-1, 1]^2, seen by an orthographic camera straight down (at (0, 0, 10), up +y, ortho_height 2: texel
(row, column) is the pixel, image x = world +x = the plane's tangent, image up = +y = its bitangent), no mask.
They are lit by 16 point lights, one per image, on a dome of radius 3 around the origin (DOME: angle from the
view axis and azimuth in degrees, intensity 27, i.e. illuminance 3 at the dome's centre): four lights within
15 degrees of the view axis, whose mirror highlights fall on the plane (at 0 to 0.78 from its centre), and
twelve at 22 to 80 degrees from it, at azimuths 137.5 degrees apart.  For a flat normal, the image nearest the
mirror direction has its half vector within 10.7 degrees of the normal at every texel (median 4): the peak of a
lobe of roughness 0.4 is seen everywhere, that of roughness 0.2 at about 60 % of the texels (half-vector tangent
within 2 alpha), of 0.15 at about a quarter.  Each capture's ground truth is the maps folder ground_truth/.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from openpbr_fit import Material  # noqa: E402
from openpbr_fit._maps import MaterialMaps  # noqa: E402
from openpbr_fit._render import write_capture  # noqa: E402

SIZE = 64

# 12 directional lights: angle from the view axis (deg), azimuth (deg), illuminance
_LIGHTS = [
    (0, 0, (3.0, 3.0, 3.0)), (20, 30, (3.0, 3.0, 3.0)), (25, 200, (3.6, 3.0, 2.4)), (35, 110, (3.0, 3.0, 3.0)),
    (40, 300, (2.4, 3.0, 3.6)), (50, 60, (3.0, 3.0, 3.0)), (50, 240, (3.0, 3.3, 2.7)), (55, 150, (3.0, 3.0, 3.0)),
    (60, 330, (3.0, 3.0, 3.0)), (65, 20, (3.0, 3.0, 3.0)), (75, 180, (3.0, 3.0, 3.0)), (80, 270, (3.0, 3.0, 3.0)),
]


def _direction(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def sphere_scene(exposure=1.0, color_space="lin_ap1"):
    return {
        "format": "openpbr-capture", "version": 1, "color_space": color_space,
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": SIZE, "height": SIZE, "ortho_height": 2.2},
        "geometry": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "tangent_axis": [0.0, 1.0, 0.0]},
        "images": [{"file": f"images/{k:03d}.exr", "exposure": exposure,
                    "lights": [{"type": "directional", "direction": _direction(t, p), "illuminance": list(e)}]}
                   for k, (t, p, e) in enumerate(_LIGHTS)],
    }


def plane_scene():
    """A flat sample under a perspective camera, lit by point lights (directions vary over the plane)."""
    lights = []
    for k in range(12):
        phi = 2 * math.pi * k / 12
        r = 0.5 + 1.5 * (k % 3) / 2
        lights.append({"type": "point", "position": [r * math.cos(phi), r * math.sin(phi), 1.2 + 0.4 * (k % 2)],
                       "intensity": [4.0, 4.0, 4.0]})
    return {
        "format": "openpbr-capture", "version": 1, "color_space": "lin_ap1",
        "camera": {"type": "perspective", "position": [0.0, -2.2, 2.2], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 0.0, 1.0], "width": SIZE, "height": SIZE, "fov_y_deg": 40.0},
        "geometry": {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0], "tangent": [1.0, 0.0, 0.0]},
        "images": [{"file": f"images/{k:03d}.exr", "lights": [light]} for k, light in enumerate(lights)],
    }


# name: (example stem, changes to the example, scene, options)
CAPTURES = {
    "plastic": ("toner_black", {}, sphere_scene(), {}),
    "metal": ("copper", {"specular_roughness": 0.15}, sphere_scene(), {}),
    "anisotropic_metal": ("aluminum_brushed", {}, sphere_scene(), {}),
    "coated": ("carpaint", {}, sphere_scene(), {}),
    "fuzzy_fabric": ("velvet", {}, sphere_scene(), {}),
    "thin_film": ("titanium", {"specular_roughness": 0.2, "thin_film_weight": 1.0, "thin_film_thickness": 0.35,
                               "thin_film_ior": 2.0}, sphere_scene(), {}),
    "emissive": ("lcd_display_6500k", {}, sphere_scene(exposure=0.01), {}),
    "noisy": ("brick", {}, sphere_scene(), {"noise": 0.01, "seed": 7}),
    "srgb_png": ("gray_card", {}, sphere_scene(exposure=0.5, color_space="srgb_texture"), {"fmt": "png"}),
    "plane_perspective": ("office_paper", {}, plane_scene(), {}),
}
"""The metal's roughness is raised from 0.02 to 0.15 so that its highlight spans more than one pixel
at 64x64; the thin-film case is anodised titanium (a TiO2-like film of IOR 2.0, 350 nm, on the
titanium example with roughness 0.2): no opaque example material has a thin film."""


# ---------------------------------------------------------------------------------------------------------
# Spatially varying captures
# ---------------------------------------------------------------------------------------------------------

SV_SIZE = 128

DOME_RADIUS = 3.0
DOME = [(0, 0), (9, 45), (12, 165), (15, 285)] + [(22 + 58 * k / 11, (137.5 * k + 20) % 360) for k in range(12)]
"""The 16 point lights of the spatially varying captures: (angle from the view axis, azimuth), degrees."""


def dome_scene():
    """The plane under an orthographic camera straight down, one point light of DOME per image."""
    lights = [[DOME_RADIUS * c for c in _direction(t, p)] for t, p in DOME]
    return {
        "format": "openpbr-capture", "version": 1, "color_space": "lin_ap1",
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": SV_SIZE, "height": SV_SIZE, "ortho_height": 2.0},
        "geometry": {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0], "tangent": [1.0, 0.0, 0.0]},
        "images": [{"file": f"images/{k:03d}.exr", "lights": [{"type": "point", "position": position,
                                                                "intensity": [27.0, 27.0, 27.0]}]}
                   for k, position in enumerate(lights)],
    }


def texel_coordinates(n=SV_SIZE):
    """World (x, y) (n, n) of the texel centres: column -> x in [-1, 1], row 0 at the top (y = +1)."""
    c = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    return np.meshgrid(c, -c)


def with_maps(shared, maps, name):
    """A MaterialMaps of ``shared`` values and ``maps``; a mapped parameter's shared value is its map's mean."""
    means = {k: (float(v.mean()) if v.ndim == 2 else tuple(float(c) for c in v.reshape(-1, 3).mean(0)))
             for k, v in maps.items() if k != "geometry_normal"}
    return MaterialMaps(Material({**shared, **means}, name=name), maps)


def inlays():
    """Gold discs and copper lines (a ring and a bar) inlaid in a painted dielectric: metalness exactly 0 or 1
    per texel; metal roughness 0.2, paint 0.45."""
    x, y = texel_coordinates()
    centres = (-0.5, 0.0, 0.5)
    disc = np.zeros(x.shape, bool)
    for cx in centres:
        for cy in centres:
            disc |= (x - cx) ** 2 + (y - cy) ** 2 < 0.14 ** 2
    r = np.hypot(x, y)
    ring = (np.abs(r - 0.93) < 0.04) | ((np.abs(y - 0.25) < 0.035) & (r < 0.8))
    metal = disc | ring
    paint = np.stack([0.10 + 0.35 * (x + 1) / 2, 0.18 + 0.08 * np.sin(3.0 * y), 0.45 - 0.30 * (x + 1) / 2], -1)
    gold, copper = np.array([1.0, 0.76, 0.33]), np.array([0.93, 0.60, 0.48])
    colour = np.where(disc[..., None], gold, np.where(ring[..., None], copper, paint))
    maps = {"base_metalness": metal.astype(float), "base_color": colour,
            "specular_roughness": np.where(metal, 0.2, 0.45)}
    return with_maps({"specular_ior": 1.5}, maps, "sv_inlays")


def _bumps(x, y):
    """A height field of smooth Gaussian bumps and its gradient (h, dh/dx, dh/dy)."""
    h, hx, hy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    for cx, cy, s, a in [(-0.5, 0.5, 0.25, 1.0), (0.45, 0.35, 0.18, -0.8), (0.0, -0.45, 0.3, 1.2),
                         (-0.55, -0.6, 0.15, 0.7), (0.6, -0.5, 0.2, -1.0), (0.1, 0.1, 0.12, 0.6)]:
        g = a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
        h += g
        hx -= g * (x - cx) / (s * s)
        hy -= g * (y - cy) / (s * s)
    return h, hx, hy


def relief(max_tilt_deg=25.0):
    """A dielectric with rings of roughness between 0.2 and 0.6 and a normal map of smooth bumps whose
    steepest slope is ``max_tilt_deg`` from the geometric normal; its colour varies mildly."""
    x, y = texel_coordinates()
    _, hx, hy = _bumps(x, y)
    scale = math.tan(math.radians(max_tilt_deg)) / np.hypot(hx, hy).max()
    normal = np.stack([-scale * hx, -scale * hy, np.ones_like(x)], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    rough = 0.4 - 0.2 * np.cos(2 * math.pi * np.hypot(x, y) / 0.35)
    colour = np.array([0.55, 0.36, 0.22]) * (1.0 + 0.12 * np.stack([np.sin(2 * x), np.cos(3 * y), np.sin(x + y)], -1))
    maps = {"base_color": colour, "specular_roughness": rough, "geometry_normal": normal}
    return with_maps({"specular_ior": 1.5}, maps, "sv_relief")


def coated():
    """A clear-coated dielectric (shared coat of roughness 0.15, IOR 1.5) on a base whose colour is an 8 x 8
    checker of two hues, each shaded by a gradient; the base roughness varies mildly (within 0.35 to 0.45)."""
    x, y = texel_coordinates()
    check = ((np.floor((x + 1) * 4) + np.floor((y + 1) * 4)) % 2).astype(bool)
    t = ((x + y) / 4 + 0.5)[..., None]
    warm = (1 - t) * np.array([0.70, 0.20, 0.10]) + t * np.array([0.85, 0.65, 0.15])
    cool = (1 - t) * np.array([0.08, 0.25, 0.55]) + t * np.array([0.10, 0.50, 0.35])
    rough = 0.4 + 0.05 * np.sin(2 * x) * np.cos(2 * y)
    maps = {"base_color": np.where(check[..., None], warm, cool), "specular_roughness": rough}
    shared = {"coat_weight": 1.0, "coat_roughness": 0.15, "coat_ior": 1.5, "specular_ior": 1.5}
    return with_maps(shared, maps, "sv_coated")


# name: (maps builder, scene, options)
SPATIAL = {
    "sv_inlays": (inlays, dome_scene, {}),
    "sv_relief": (relief, dome_scene, {}),
    "sv_coated": (coated, dome_scene, {}),
}


def _render(out: Path, material, scene, options) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        scene_path = Path(tmp) / "scene.json"
        scene_path.write_text(json.dumps(scene))
        write_capture(out, material, scene_path, overwrite=True, **options)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "data_synthetic"))
    ap.add_argument("--examples", default=str(ROOT / "tests" / "data" / "openpbr_spec" / "examples"))
    ap.add_argument("--only", nargs="*", help="names of captures to regenerate (of CAPTURES or SPATIAL)")
    args = ap.parse_args(argv)
    unknown = sorted(set(args.only or ()) - set(CAPTURES) - set(SPATIAL))
    if unknown:
        ap.error(f"unknown capture(s) {', '.join(unknown)}; known: {', '.join([*CAPTURES, *SPATIAL])}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, (stem, changes, scene, options) in CAPTURES.items():
        if args.only and name not in args.only:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # example files clamp a few out-of-range colours
            base = Material.load(Path(args.examples) / f"open_pbr_{stem}.mtlx")
        material = Material({**base.parameters, **changes}, name=f"{stem}")
        _render(out / name, material, scene, options)
        print(f"{name:20s} <- open_pbr_{stem}.mtlx {changes or ''}")
    for name, (build, scene, options) in SPATIAL.items():
        if args.only and name not in args.only:
            continue
        maps = build()
        _render(out / name, maps, scene(), options)
        print(f"{name:20s} <- {build.__name__}(): maps {', '.join(maps.maps)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
