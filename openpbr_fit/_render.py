"""Rendering captures with the project's own BSDF: the inverse of reading one.

:func:`render_capture` evaluates the measurement model of ``shared/formats/capture.md`` at every
pixel of a capture description (same camera, geometry and lights)::

    pixel_k(x) = exposure_k * [ sum_lights f(wi, wo) E_light max(0, n.wi) + L_emit(wo) ]

and :func:`write_capture` writes a complete capture folder from it (``capture.json``, images,
``mask.png`` and ``ground_truth.json``), atomically: everything is written into a temporary
folder beside the output and renamed into place (:mod:`openpbr_fit._outputs`).  An existing output
folder is replaced only with ``overwrite=True``, and only where it is a capture folder (it holds a
``capture.json``) or empty; never the description's own folder or one that holds it.

A spatially varying material (:class:`~openpbr_fit._maps.MaterialMaps`) renders texel by texel: the
texel of a pixel is the pixel itself (the maps have the camera's height x width), its mapped values replace
the shared ones and its shading normal tilts the BSDF's frame (:mod:`openpbr_fit._texels`); the geometric
horizon still decides which lights reach it.  Its ground truth is written as a maps folder ``ground_truth/``.

Noise (``noise=sigma``) is multiplicative Gaussian, seeded: ``pixel * (1 + sigma * N(0, 1))``,
i.e. a relative noise level of sigma, matching the fitter's relative residuals.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot, _colour
from ._bsdf import MASKINGS, evaluate_bsdf, evaluate_emission, masking_flag, structure_of
from ._capture import (CaptureDescription, MapsGeometry, compute_geometry, light_at, read_capture_description,
                       rgb_to_acescg_matrix)
from ._maps import MaterialMaps, load_material
from ._material import Material
from ._outputs import Outputs, fill_text
from ._texels import texels_prediction

FORMATS = ("exr", "png")


def _material(material):
    """A Material or a MaterialMaps from one of them, a material file (.json of either version, .mtlx), a maps
    folder, or a mapping of parameter values."""
    if isinstance(material, (Material, MaterialMaps)):
        return material
    if isinstance(material, (str, os.PathLike)):
        return load_material(material)
    return Material(material)


def _shared(material) -> Material:
    """The Material of shared values (a Material itself)."""
    return material.material if isinstance(material, MaterialMaps) else material


def material_masking(material: Material, masking: Optional[str] = None) -> str:
    """``masking`` if given (checked), else the form recorded in the material's ``fit`` section, else the default."""
    if masking is None:
        masking = (material.fit or {}).get("masking", MASKINGS[0])
        where = "the material's fit.masking"
    else:
        where = "masking"
    try:
        masking_flag(masking)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return masking


def render_capture(material, description, *, chunk: int = 65536, masking: Optional[str] = None) -> Dict[str, Any]:
    """Render every image of a capture description (a folder, a capture.json path or a
    :class:`CaptureDescription`) with ``material`` (a :class:`Material`, a
    :class:`~openpbr_fit._maps.MaterialMaps` whose maps have the camera's height x width, or a file or folder
    of either).  ``masking``: the microfacet lobes' masking form (see :func:`~openpbr_fit.evaluate_bsdf`);
    None: the form recorded in the material's ``fit`` section (a fitted material renders as it was fitted),
    else ``"separable"``.  ``chunk``: BSDF evaluations per compiled call.

    Returns ``{"images": [(H, W, 3) float64 arrays in the description's linear colour space,
    after exposure], "hit": (H, W) bool}``.  For ``srgb_texture`` captures the images are linear
    Rec.709 here; :func:`write_capture` encodes them.
    """
    mat = _material(material)
    masking = material_masking(_shared(mat), masking)
    desc = _describe(description)
    if isinstance(mat, MaterialMaps):
        return _render_maps(mat, desc, chunk, masking)
    params = mat.parameters
    structure = structure_of(params).with_masking(masking)
    cam = desc.camera
    w, h = cam.width, cam.height
    hit = _HitPixels(desc)
    geom, idx, local, wo = hit.geom, hit.idx, hit.local, hit.wo
    to_acescg = rgb_to_acescg_matrix(desc.canonical_color_space)
    from_acescg = np.linalg.inv(to_acescg)

    with jax.enable_x64(True):
        values = {k: (jnp.asarray(v, jnp.float64) if not isinstance(v, bool) else v) for k, v in params.items()}
        bsdf = _aot.jit(lambda a, b: evaluate_bsdf(values, a, b, structure))
        emis = _aot.jit(lambda a: evaluate_emission(values, a, structure))

        def chunked(fn, *arrays):
            out = [np.asarray(fn(*(jnp.asarray(a[i:i + chunk]) for a in arrays))) for i in range(0, len(arrays[0]), chunk)]
            return np.concatenate(out, axis=0) if out else np.zeros((0, 3))

        emission = chunked(emis, wo) if structure.emission else np.zeros((len(idx), 3))
        images = []
        for entry in desc.images:
            radiance = emission.copy()
            x = geom.position[idx]
            for light in entry.lights:
                wi_world, e = light_at(light, x)
                wi = local(wi_world)
                e_acescg = e @ to_acescg.T
                above = wi[:, 2] > 0
                value = chunked(bsdf, wo, wi)
                radiance += np.where(above[:, None], value * e_acescg, 0.0)
            pixels = np.zeros((h * w, 3))
            pixels[idx] = entry.exposure * (radiance @ from_acescg.T)
            images.append(pixels.reshape(h, w, 3))
    return {"images": images, "hit": geom.hit.reshape(h, w)}


class _HitPixels:
    """The pixels of a description whose ray hits the sample: ``geom`` (every pixel's geometry), ``idx`` (the
    hit pixels' flat indices, row * width + column), ``local`` (world vectors (N, 3) of those pixels -> their
    local frame, n = +z, tangent +x) and ``wo`` (their unit view directions in it)."""

    def __init__(self, desc: CaptureDescription):
        self.geom = compute_geometry(desc.camera, desc.geometry)
        self.idx = np.flatnonzero(self.geom.hit)
        self._frame = (self.geom.tangent[self.idx], self.geom.bitangent[self.idx], self.geom.normal[self.idx])
        wo = self.local(self.geom.wo[self.idx])
        self.wo = wo / np.linalg.norm(wo, axis=-1, keepdims=True)

    def local(self, v):
        t, b, n = self._frame
        return np.stack([np.sum(v * t, -1), np.sum(v * b, -1), np.sum(v * n, -1)], axis=-1)


def _check_map_size(maps: MaterialMaps, desc: CaptureDescription) -> None:
    """ValueError unless the maps have one texel per pixel of the description's camera."""
    cam = desc.camera
    if tuple(maps.shape) != (cam.height, cam.width):
        raise ValueError(f"the material's maps have {maps.shape[0]} x {maps.shape[1]} texels (height x width), the "
                         f"camera {cam.height} x {cam.width} pixels: a map needs one texel per pixel")


def _light_samples(desc: CaptureDescription, pixels: _HitPixels, to_acescg: np.ndarray):
    """Every hit pixel's samples in the layout of :func:`~openpbr_fit._texels.texels_prediction`: light
    directions ``wi`` (N, K, L, 3) in the local frame and ``illuminance`` (N, K, L, 3) in ACEScg, times the
    image's exposure and 0 below the geometric horizon, for K images of at most L lights (an image with fewer
    is padded with unlit ones), and ``exposure`` (N, K)."""
    n, k = len(pixels.idx), len(desc.images)
    most = max([len(entry.lights) for entry in desc.images] + [1])
    wi = np.zeros((n, k, most, 3))
    wi[..., 2] = 1.0
    illuminance = np.zeros((n, k, most, 3))
    x = pixels.geom.position[pixels.idx]
    for j, entry in enumerate(desc.images):
        for m, light in enumerate(entry.lights):
            wi_world, e = light_at(light, x)
            wi[:, j, m] = pixels.local(wi_world)
            above = wi[:, j, m, 2:] > 0
            illuminance[:, j, m] = np.where(above, entry.exposure * (e @ to_acescg.T), 0.0)
    exposure = np.broadcast_to(np.asarray([entry.exposure for entry in desc.images], dtype=float), (n, k))
    return wi, illuminance, exposure


def _texel_inputs(maps: MaterialMaps, idx: np.ndarray):
    """The mapped values {name: (N,) or (N, 3)} of the texels ``idx`` and their unit shading normals (N, 3)
    (None without a normal map)."""
    values, normals = maps.texel_values(idx)
    if normals is not None:
        normals = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    return values, normals


def _texel_chunks(fn, arrays, size: int):
    """``fn(*arrays)`` over the leading (texel) axis of every array leaf, ``size`` texels per call (the last
    call padded to that size, so that one compiled function serves them all), concatenated."""
    leaves, tree = jax.tree_util.tree_flatten(arrays)
    n = len(leaves[0])
    out = []
    for start in range(0, n, size):
        part = [leaf[start:start + size] for leaf in leaves]
        short = size - len(part[0])
        part = [np.concatenate([p, np.repeat(p[-1:], short, axis=0)]) if short else p for p in part]
        result = fn(*jax.tree_util.tree_unflatten(tree, [jnp.asarray(p) for p in part]))
        out.append(np.asarray(result)[:size - short])
    return np.concatenate(out, axis=0)


def _render_maps(maps: MaterialMaps, desc: CaptureDescription, chunk: int, masking: str) -> Dict[str, Any]:
    """:func:`render_capture` of a spatially varying material: every hit pixel is its own texel."""
    _check_map_size(maps, desc)
    cam = desc.camera
    w, h = cam.width, cam.height
    pixels = _HitPixels(desc)
    to_acescg = rgb_to_acescg_matrix(desc.canonical_color_space)
    from_acescg = np.linalg.inv(to_acescg)
    values, normals = _texel_inputs(maps, pixels.idx)
    shared = {k: v for k, v in maps.material.parameters.items() if k not in values}
    structure = structure_of({**shared, **values}).with_masking(masking)  # every lobe any texel needs
    wi, illuminance, exposure = _light_samples(desc, pixels, to_acescg)
    n, k = exposure.shape
    wo = np.broadcast_to(pixels.wo[:, None, :], (n, k, 3))
    images = np.zeros((k, h * w, 3))
    if n:
        per_texel = max(1, chunk // (k * wi.shape[2]))
        with jax.enable_x64(True):
            fixed = {name: (v if isinstance(v, bool) else jnp.asarray(v, jnp.float64)) for name, v in shared.items()}
            mapped = tuple(values)

            def predict(per, a, b, c, d, e):
                return texels_prediction({**fixed, **per}, mapped, structure, a, b, c, d, e)

            out = _texel_chunks(_aot.jit(predict), (values, wo, wi, illuminance, exposure, normals),
                                min(per_texel, n))
        images[:, pixels.idx] = np.swapaxes(out, 0, 1) @ from_acescg.T
    return {"images": list(images.reshape(k, h, w, 3)), "hit": pixels.geom.hit.reshape(h, w)}


def _describe(description) -> CaptureDescription:
    """A description from a CaptureDescription, a capture folder, or a scene .json file of any name."""
    if isinstance(description, CaptureDescription):
        return description
    return read_capture_description(description, check_images=False)


def _write_image(path: Path, data: np.ndarray, fmt: str) -> None:
    import OpenImageIO as oiio

    h, w, c = data.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "exr":
        spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
        spec.attribute("compression", "zip")
        pixels = data.astype(np.float32)
    else:
        spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
        pixels = data
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write image ({oiio.geterror()})")
    ok = out.write_image(pixels)
    if not (out.close() and ok):
        raise OSError(f"{path}: cannot write image ({out.geterror() or oiio.geterror()})")


def is_capture_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a ``capture.json`` or is empty: what ``overwrite`` (``--force``) may replace."""
    try:
        return (Path(folder) / "capture.json").is_file() or not any(os.scandir(folder))
    except OSError:
        return False


def write_capture(out, material, description, *, noise: float = 0.0, seed: int = 0, fmt: str = "exr",
                  overwrite: bool = False, masking: Optional[str] = None) -> Path:
    """Render ``material`` like ``description`` and write a complete capture folder at ``out``.

    ``fmt="exr"`` writes float EXR in the description's colour space (``srgb_texture`` becomes
    ``lin_rec709`` for EXR); ``fmt="png"`` writes 8-bit sRGB PNG (``color_space`` becomes
    ``srgb_texture``; values above 1 clip, and the reader drops clipped pixels).  ``masking``: as in
    :func:`render_capture`.  The ground truth is ``ground_truth.json`` for a Material, the maps folder
    ``ground_truth/`` (:meth:`~openpbr_fit._maps.MaterialMaps.save`) for a MaterialMaps.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: allowed {', '.join(FORMATS)}")
    if noise < 0 or not np.isfinite(noise):
        raise ValueError(f"noise {noise}: expected a relative noise level >= 0")
    mat = _material(material)
    masking = material_masking(_shared(mat), masking)  # a bad name fails before anything is rendered or written
    desc = _describe(description)
    if isinstance(mat, MaterialMaps):
        _check_map_size(mat, desc)
    with Outputs(force=overwrite, inputs=(desc.folder, desc.json_path),
                 force_hint="overwrite=True (CLI: --force)") as outputs:
        # the output is checked (and staged) before the render: see openpbr_fit._outputs
        tmp = outputs.folder(out, "", is_capture_folder, "a capture folder (one holding capture.json) or an empty one")
        rendered = render_capture(mat, desc, masking=masking)
        rng = np.random.default_rng(seed)
        with open(desc.json_path, encoding="utf-8") as fh:
            doc = json.load(fh)
        space = desc.canonical_color_space
        if fmt == "png":
            out_space = "srgb_texture"
        else:
            out_space = "lin_rec709" if space == "srgb_texture" else desc.color_space
        doc["color_space"] = out_space
        m_in = rgb_to_acescg_matrix(space)
        m_out = rgb_to_acescg_matrix(out_space)
        convert = np.linalg.inv(m_out) @ m_in  # description space -> output linear space
        # light colours are given in the description's space: re-express them in the output space
        for entry in doc["images"]:
            for light in entry["lights"]:
                key = "illuminance" if "illuminance" in light else "intensity"
                light[key] = [float(v) for v in convert @ np.asarray(light[key], dtype=float)]
        hit = rendered["hit"]
        for k, (entry, img) in enumerate(zip(doc["images"], rendered["images"])):
            img = img @ convert.T
            if noise > 0:
                img = img * (1.0 + noise * rng.standard_normal(img.shape))
            img = np.where(hit[..., None], img, 0.0)
            name = f"images/{k:03d}.{fmt}"
            entry["file"] = name
            if fmt == "png":
                data = (np.clip(_colour.srgb_encode(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            else:
                data = img
            _write_image(tmp / name, data, fmt)
        mask = (hit.astype(np.uint8) * 255)[..., None]
        _write_image(tmp / "mask.png", mask, "png")
        doc["mask"] = "mask.png"
        _copy_geometry_maps(desc, doc, tmp)
        fill_text(tmp / "capture.json", json.dumps(doc, indent=2) + "\n")
        _write_ground_truth(tmp, mat)
        outputs.commit()
    return Path(out)


def _copy_geometry_maps(desc, doc: dict, folder: Path) -> None:
    """A ``maps`` geometry's position, normal and tangent images copied into the capture folder (``geometry/``),
    the description's paths pointing at the copies: the capture stands on its own."""
    if not isinstance(desc.geometry, MapsGeometry):
        return
    for key in ("position", "normal", "tangent"):
        src = getattr(desc.geometry, key)
        if src is not None:
            name = f"geometry/{key}{Path(src).suffix}"
            (folder / "geometry").mkdir(exist_ok=True)
            shutil.copyfile(src, folder / name)
            doc["geometry"][key] = name


def _write_ground_truth(folder: Path, material) -> None:
    """The material that rendered a capture, without fit diagnostics: ``ground_truth.json`` (a Material) or
    the maps folder ``ground_truth/`` (a MaterialMaps) in ``folder``."""
    if isinstance(material, MaterialMaps):
        plain = Material(material.material.parameters, name=material.name)
        MaterialMaps(plain, material.maps, coverage=material.coverage).save(folder / "ground_truth")
        return
    gt = material.to_json()
    gt.pop("fit", None)
    fill_text(folder / "ground_truth.json", json.dumps(gt, indent=2) + "\n")
