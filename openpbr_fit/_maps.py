"""Spatially varying materials: shared values and per-texel maps (:class:`MaterialMaps`).

The texels are the pixels of a capture's images (image space: row 0 is the top row, ``texel = row * width +
column``).  For a plane seen by an orthographic camera looking down its normal this is the plane's texture
space.  A parameter is either *shared* (one value, in :attr:`MaterialMaps.material`) or a *map* (a value per
texel, in :attr:`MaterialMaps.maps`); the shading normal is the map ``geometry_normal``: unit vectors in the
tangent frame of the capture's geometry (x: its tangent, y: its bitangent = normal x tangent, z: its normal).

On disk a MaterialMaps is a folder (:meth:`MaterialMaps.save`, :meth:`MaterialMaps.load`, :func:`load_material`):
``material.json`` (material JSON version 2: a parameter's value may name a map), the maps as float EXR
under ``maps/``, 8-bit sRGB previews under ``previews/`` and a MaterialX document ``material.mtlx`` whose
``image`` nodes read the maps.  ``docs/formats.md`` ("Material JSON with maps (version 2)") describes it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np

from . import _colour
from ._errors import MaterialFileError, ParameterError
from ._material import (FORMAT, OPENPBR_VERSION, SHADER_CATEGORY, Material, check_value, material_from_json,
                        read_material_doc)
from ._outputs import Outputs, fill_text
from ._parameters import PARAMETERS

__all__ = ["MaterialMaps", "NORMAL_MAP", "MAPS_VERSION", "NORMAL_ENCODING", "load_material", "is_maps_folder"]

NORMAL_MAP = "geometry_normal"
"""The map of the shading normal (tangent space, unit vectors (H, W, 3))."""


class MaterialMaps:
    """A spatially varying OpenPBR material.

    * ``material``: every parameter's value (a :class:`~openpbr_fit.Material`); a mapped parameter holds its
      map's mean over the covered texels there (what a renderer without the maps would use).
    * ``maps``: parameter name -> (H, W) for a float, (H, W, 3) for a colour, and :data:`NORMAL_MAP` -> (H, W, 3)
      unit tangent-space normals; every map has the same H x W.
    * ``coverage``: (H, W) bool, the texels the data determined (None: all of them); the others hold values
      filled in by the fit's stated rule.
    * ``std_errors``: parameter name -> a map of the standard error of each texel's value (same shapes; for
      :data:`NORMAL_MAP` (H, W), the normal's standard error as an angle in degrees).
    * ``fit``: the fit's diagnostics (as :attr:`Material.fit`).
    """

    def __init__(self, material: Material, maps: Mapping[str, Any], *, coverage: Optional[np.ndarray] = None,
                 std_errors: Optional[Mapping[str, Any]] = None, fit: Optional[dict] = None):
        if not isinstance(material, Material):
            material = Material(material)
        self.material = material
        self.maps: Dict[str, np.ndarray] = {}
        shape: Optional[Tuple[int, int]] = None
        for name, value in maps.items():
            a = np.asarray(value, dtype=float)
            if name != NORMAL_MAP and (name not in PARAMETERS or not PARAMETERS[name].is_numeric):
                raise ValueError(f"map {name!r}: not a float or color3 OpenPBR parameter (nor {NORMAL_MAP})")
            channels = 3 if name == NORMAL_MAP else PARAMETERS[name].channels
            if a.ndim != (2 if channels == 1 else 3) or (channels == 3 and a.shape[-1] != 3):
                raise ValueError(f"map {name!r}: shape {a.shape}, expected (H, W)" + (", 3)" if channels == 3 else ")"))
            if shape is not None and a.shape[:2] != shape:
                raise ValueError(f"map {name!r}: {a.shape[:2]} texels, the other maps {shape}")
            shape = a.shape[:2]
            self.maps[name] = a
        if shape is None:
            raise ValueError("a MaterialMaps needs at least one map (else it is a Material)")
        self.shape: Tuple[int, int] = shape
        self.coverage = None if coverage is None else np.asarray(coverage, dtype=bool)
        if self.coverage is not None and self.coverage.shape != shape:
            raise ValueError(f"coverage map: shape {self.coverage.shape}, the maps {shape}")
        self.std_errors = {k: np.asarray(v, dtype=float) for k, v in (std_errors or {}).items()}
        self.fit = fit

    @property
    def name(self) -> str:
        return self.material.name

    @property
    def mapped(self) -> Tuple[str, ...]:
        """The mapped material parameters, in table order (the normal map is not one of them)."""
        return tuple(n for n in PARAMETERS if n in self.maps and n != NORMAL_MAP)

    @property
    def has_normals(self) -> bool:
        return NORMAL_MAP in self.maps

    def texel_values(self, texels: np.ndarray) -> Tuple[Dict[str, np.ndarray], Optional[np.ndarray]]:
        """The mapped parameters' values at flat texel indices ``texels`` (T,) (``row * width + column``):
        {name: (T,) or (T, 3)}, and the texels' unit shading normals (T, 3) (None without a normal map)."""
        idx = np.asarray(texels, dtype=np.int64)
        h, w = self.shape
        if idx.size and (idx.min() < 0 or idx.max() >= h * w):
            raise ValueError(f"texel index outside the maps' {h} x {w} texels")
        values = {n: self.maps[n].reshape(h * w, -1)[idx].reshape((-1,) + self.maps[n].shape[2:])
                  for n in self.mapped}
        normals = self.maps[NORMAL_MAP].reshape(h * w, 3)[idx] if self.has_normals else None
        return values, normals

    # -- files
    def to_json(self) -> dict:
        """The material JSON version 2 document of this material (the map files named as :meth:`save` writes
        them; see ``docs/formats.md``)."""
        return _to_json(self)

    def to_mtlx_string(self) -> str:
        """A MaterialX document: an ``open_pbr_surface`` whose mapped inputs are fed by ``image`` nodes (in a
        nodegraph) reading the map files by their paths relative to the folder :meth:`save` writes."""
        return _to_mtlx_string(self)

    def save(self, outdir, *, overwrite: bool = False) -> Path:
        """Write the folder ``outdir`` (material.json, maps/, previews/, material.mtlx) atomically; an existing
        folder is replaced only with ``overwrite``, and only where it holds a material.json or is empty."""
        return _save(self, Path(outdir), overwrite)

    @classmethod
    def load(cls, path) -> "MaterialMaps":
        """Read a folder :meth:`save` wrote (``path``: the folder or its material.json); strict, like
        :func:`~openpbr_fit._material.material_from_json`: every error is a MaterialFileError naming the file
        and the key."""
        json_path = _json_path(Path(path))
        if json_path.suffix.lower() != ".json":
            raise MaterialFileError(f"{json_path}: not a material folder or a material.json; expected the folder "
                                    "MaterialMaps.save wrote, or its material.json")
        doc = _read_doc(json_path)
        if type(doc.get("version")) is int and doc["version"] == 1:
            raise MaterialFileError(f"{json_path}: key 'version' is 1, a material without maps; read it with "
                                    "openpbr_fit.Material.load (load_material reads either version)")
        return _from_json(doc, json_path)

    def __repr__(self) -> str:
        maps = ", ".join(self.maps)
        return f"MaterialMaps({self.name!r}, {self.shape[0]}x{self.shape[1]} texels, maps: {maps})"


# ------------------------------------------------------------------------------------------ the folder

MAPS_VERSION = 2
"""The material JSON version of a material with maps (version 1, without maps, is :class:`Material`'s)."""
NORMAL_ENCODING = "tangent_space_0_1"
"""How the normal map's file holds a unit tangent-space normal n: channels n * 0.5 + 0.5 (MaterialX ``normalmap``)."""
JSON_FILE = "material.json"
MTLX_FILE = "material.mtlx"
COVERAGE_FILE = "maps/coverage.png"
MAX_SIDE = 65536
"""Most texels along either side (as a capture's camera.width and height)."""
MAX_TEXELS = 1 << 28
UNIT_TOLERANCE = 1e-3
"""How far a decoded normal's length may be from 1 (it is then renormalised)."""
ACESCG_TAGS = ("ACEScg", "acescg", "lin_ap1", "lin_ap1_scene")
"""Colour-space tags (OpenImageIO's ``oiio:ColorSpace``) a colour map may carry; an untagged map is ACEScg too."""
AP1_CHROMATICITIES = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)
"""ACEScg's primaries and white (x, y of red, green, blue, white): the colour maps' EXR ``chromaticities``."""
_KEYS = ("format", "version", "openpbr_version", "color_space", "name", "texels", "parameters", "normal_map",
         "coverage", "std_errors", "fit")


def map_file(name: str) -> str:
    """The path, relative to the folder, of the map of parameter ``name`` (or of :data:`NORMAL_MAP`)."""
    return f"maps/{name}.exr"


def stderr_file(name: str) -> str:
    """The path, relative to the folder, of the standard-error map of ``name``."""
    return f"maps/{name}_stderr.exr"


def preview_file(name: str) -> str:
    """The path, relative to the folder, of the 8-bit sRGB preview of ``name``'s map."""
    return f"previews/{name}.png"


def is_maps_folder(folder) -> bool:
    """Whether ``folder`` holds a material.json or is empty: what ``save(..., overwrite=True)`` may replace."""
    try:
        return (Path(folder) / JSON_FILE).is_file() or not any(os.scandir(folder))
    except OSError:
        return False


# ------------------------------------------------------------------------------------- checking maps

def _fmt(value) -> str:
    v = np.atleast_1d(np.asarray(value, dtype=float))
    return f"{v[0]:g}" if v.size == 1 else "(" + ", ".join(f"{c:g}" for c in v) + ")"


def _first(mask: np.ndarray) -> Tuple[int, int]:
    """(row, column) of the first true texel of a (H, W) mask."""
    r, c = np.unravel_index(int(np.argmax(mask)), mask.shape)
    return int(r), int(c)


def _texels(bad: np.ndarray) -> np.ndarray:
    """A per-channel mask (H, W[, C]) reduced to one per texel (H, W)."""
    return bad if bad.ndim == 2 else bad.any(axis=-1)


def _outside(name: str, a: np.ndarray) -> np.ndarray:
    """Where the values ``a`` lie outside parameter ``name``'s range (open sides excluded), per channel."""
    spec = PARAMETERS[name]
    lo, hi = spec.range
    lo_open, hi_open = spec.range_open
    below = a <= lo if lo_open else a < lo
    above = a >= hi if hi_open else a > hi
    return below | above


def _bad_texels(a: np.ndarray, bad: np.ndarray, what: str) -> Optional[str]:
    """A sentence on the texels of ``a`` that ``bad`` marks (their count, the first one and its value)."""
    texels = _texels(bad)
    if not texels.any():
        return None
    r, c = _first(texels)
    return f"{int(texels.sum())} texel(s) {what}; the first at row {r}, column {c}: {_fmt(a[r, c])}"


def _value_problem(name: str, a: np.ndarray) -> Optional[str]:
    """What is wrong with parameter ``name``'s map ``a`` (non-finite texels, values outside the range), or None."""
    spec = PARAMETERS[name]
    finite = np.isfinite(a)
    return (_bad_texels(a, ~finite, "not finite")
            or _bad_texels(a, _outside(name, np.where(finite, a, 0.0)) & finite,
                           f"outside the range {spec.range_text()} of {name} ({spec.type})"))


def _normal_problem(n: np.ndarray) -> Optional[str]:
    """What is wrong with a map of tangent-space normals (H, W, 3): not finite, not unit, not above the surface."""
    finite = np.isfinite(n).all(axis=-1)
    length = np.linalg.norm(np.where(finite[..., None], n, 0.0), axis=-1)
    return (_bad_texels(n, ~finite, "not finite")
            or _bad_texels(n, np.abs(length - 1.0) > UNIT_TOLERANCE, f"not unit vectors (within {UNIT_TOLERANCE:g})")
            or _bad_texels(n, n[..., 2] <= 0.0, "not above the surface (z <= 0)"))


def _stderr_problem(a: np.ndarray) -> Optional[str]:
    """What is wrong with a standard-error map: texels that are not finite or below 0."""
    finite = np.isfinite(a)
    return _bad_texels(a, ~finite, "not finite") or _bad_texels(a, finite & (a < 0), "below 0")


def _unit(n: np.ndarray) -> np.ndarray:
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------- writing

def _to_json(mm: MaterialMaps) -> dict:
    """The version 2 document (see :meth:`MaterialMaps.to_json`)."""
    params = {}
    for name, value in mm.material.parameters.items():
        value = [float(c) for c in value] if isinstance(value, tuple) else value
        params[name] = {"map": map_file(name), "mean": value} if name in mm.mapped else value
    doc = {"format": FORMAT, "version": MAPS_VERSION, "openpbr_version": OPENPBR_VERSION, "color_space": "lin_ap1",
           "name": mm.name, "texels": [int(mm.shape[0]), int(mm.shape[1])], "parameters": params}
    if mm.has_normals:
        doc["normal_map"] = {"map": map_file(NORMAL_MAP), "encoding": NORMAL_ENCODING}
    if mm.coverage is not None:
        doc["coverage"] = COVERAGE_FILE
    if mm.std_errors:
        doc["std_errors"] = {name: stderr_file(name) for name in _stderr_order(mm)}
    if mm.fit is not None:
        doc["fit"] = mm.fit
    return doc


def _stderr_order(mm: MaterialMaps) -> Tuple[str, ...]:
    """The names of the standard-error maps: the mapped parameters' in table order, the normal map's, then any
    other (which :meth:`MaterialMaps.save` refuses)."""
    known = tuple(n for n in (*mm.mapped, NORMAL_MAP) if n in mm.std_errors)
    return known + tuple(sorted(set(mm.std_errors) - set(known)))


def _to_mtlx_string(mm: MaterialMaps) -> str:
    """The MaterialX document (see :meth:`MaterialMaps.to_mtlx_string`): Material.to_mtlx_string's shader
    with its mapped inputs connected to a nodegraph's outputs."""
    import MaterialX as mx

    doc = mx.createDocument()
    mx.readFromXmlString(doc, mm.material.to_mtlx_string())
    shader = next(n for n in doc.getNodes() if n.getCategory() == SHADER_CATEGORY)
    graph = doc.addNodeGraph(f"NG_{doc.getMaterialNodes()[0].getName()}")
    for name in mm.mapped:
        spec = PARAMETERS[name]
        image = _image_node(graph, name, spec.type, "acescg" if spec.type == "color3" else None)
        _connect(shader.getInput(name), graph, _graph_output(graph, name, spec.type, image))
    if mm.has_normals:
        image = _image_node(graph, NORMAL_MAP, "vector3", None)
        normal = graph.addNode("normalmap", f"{NORMAL_MAP}_normalmap", "vector3")
        normal.addInput("in", "vector3").setNodeName(image.getName())
        _connect(shader.addInput(NORMAL_MAP, "vector3"), graph, _graph_output(graph, NORMAL_MAP, "vector3", normal))
    return mx.writeToXmlString(doc)


def _image_node(graph, name: str, type_: str, colorspace: Optional[str]):
    """An ``image`` node of ``type_`` reading ``name``'s map by its relative path (tagged ``colorspace``)."""
    node = graph.addNode("image", f"{name}_image", type_)
    file = node.addInput("file", "filename")
    file.setValueString(map_file(name))
    if colorspace:
        file.setColorSpace(colorspace)
    return node


def _graph_output(graph, name: str, type_: str, node):
    output = graph.addOutput(f"{name}_output", type_)
    output.setNodeName(node.getName())
    return output


def _connect(inp, graph, output) -> None:
    """Connect a shader input to a nodegraph's output (its constant value dropped)."""
    inp.removeAttribute("value")
    inp.setNodeGraphString(graph.getName())
    inp.setOutputString(output.getName())


def _to_8bit(v: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (clipped) as 8-bit codes (H, W, C)."""
    v = np.clip(v, 0.0, 1.0)
    codes = (v * 255.0 + 0.5).astype(np.uint8)
    return codes if codes.ndim == 3 else codes[..., None]


def _preview(name: str, a: np.ndarray) -> np.ndarray:
    """The 8-bit sRGB preview of parameter ``name``'s map: colours ACEScg -> linear Rec.709, sRGB-encoded;
    floats as grey, their norm range (else their range) mapped to [0, 1]."""
    spec = PARAMETERS[name]
    if spec.type == "color3":
        rec709 = a @ np.linalg.inv(_colour.matrix_to_acescg("lin_rec709")).T
        return _to_8bit(_colour.srgb_encode(rec709))
    lo, hi = spec.norm or spec.range
    return _to_8bit((a - lo) / (hi - lo))


def _checked_values(name: str, a: np.ndarray) -> np.ndarray:
    """Parameter ``name``'s map as the float32 it is written in; ParameterError where a texel is not allowed."""
    a32 = a.astype(np.float32)
    problem = _value_problem(name, a32.astype(np.float64))
    if problem:
        raise ParameterError(f"map {name!r}: {problem}; not written")
    return a32


def _checked_normals(n: np.ndarray) -> np.ndarray:
    problem = _normal_problem(n)
    if problem:
        raise ParameterError(f"map {NORMAL_MAP!r}: {problem}; not written")
    return _unit(n)


def std_error_shape(shape: Tuple[int, ...], name: str) -> Tuple[int, ...]:
    """The shape of a standard-error map: its map's, but (H, W) for the normal map (an angle in degrees)."""
    return tuple(shape[:2]) if name == NORMAL_MAP else tuple(shape)


def _checked_stderr(mm: MaterialMaps, name: str) -> np.ndarray:
    a = mm.std_errors[name]
    if name not in mm.maps:
        raise ValueError(f"std_errors {name!r}: not one of the maps ({', '.join(mm.maps)}); not written")
    if a.shape != std_error_shape(mm.maps[name].shape, name):
        raise ValueError(f"std_errors {name!r}: shape {a.shape}, expected {std_error_shape(mm.maps[name].shape, name)}"
                         f"; not written")
    problem = _stderr_problem(a)
    if problem:
        raise ValueError(f"std_errors {name!r}: {problem}; not written")
    return a.astype(np.float32)


def _channels(a: np.ndarray) -> np.ndarray:
    """A map (H, W) or (H, W, C) as an image (H, W, C)."""
    return a if a.ndim == 3 else a[..., None]


_COLOUR_ATTRIBUTES = {"oiio:ColorSpace": "ACEScg", "chromaticities": AP1_CHROMATICITIES}


def _image_files(mm: MaterialMaps) -> Dict[str, Tuple[np.ndarray, dict]]:
    """Every image of the folder: relative path -> (pixels (H, W, C) float32 or uint8, attributes), the maps
    checked first (nothing is written for a map a reader would refuse)."""
    files: Dict[str, Tuple[np.ndarray, dict]] = {}
    for name in mm.mapped:
        values = _checked_values(name, mm.maps[name])
        colour = PARAMETERS[name].type == "color3"
        files[map_file(name)] = (_channels(values), _COLOUR_ATTRIBUTES if colour else {})
        files[preview_file(name)] = (_preview(name, values.astype(np.float64)), {})
    if mm.has_normals:
        encoded = (_checked_normals(mm.maps[NORMAL_MAP]) * 0.5 + 0.5).astype(np.float32)
        files[map_file(NORMAL_MAP)] = (encoded, {})
        files[preview_file(NORMAL_MAP)] = (_to_8bit(encoded.astype(np.float64)), {})
    for name in mm.std_errors:
        files[stderr_file(name)] = (_channels(_checked_stderr(mm, name)), {})
    if mm.coverage is not None:
        files[COVERAGE_FILE] = (_to_8bit(mm.coverage.astype(np.float64)), {})
    return files


def _write_image(path: Path, pixels: np.ndarray, attributes: Mapping[str, Any]) -> None:
    """Write (H, W, C) pixels with OpenImageIO: float32 as a zip-compressed float EXR, uint8 as 8-bit PNG."""
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT if pixels.dtype == np.float32 else oiio.UINT8)
    if pixels.dtype == np.float32:
        spec.attribute("compression", "zip")
    for key, value in attributes.items():
        if isinstance(value, tuple):
            spec.attribute(key, oiio.TypeDesc(f"float[{len(value)}]"), value)
        else:
            spec.attribute(key, value)
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write image ({oiio.geterror()})")
    ok = out.write_image(np.ascontiguousarray(pixels))
    if not (out.close() and ok):
        raise OSError(f"{path}: cannot write image ({out.geterror() or oiio.geterror()})")


MAPS_FOLDER = "a material folder (one holding material.json) or an empty one"
"""What ``overwrite`` (``--force``) may replace (:func:`is_maps_folder`)."""


def _save(mm: MaterialMaps, outdir: Path, overwrite: bool) -> Path:
    """See :meth:`MaterialMaps.save`."""
    with Outputs(force=overwrite, force_hint="overwrite=True (CLI: --force)") as outputs:
        fill_folder(mm, outputs.folder(outdir, "--maps", is_maps_folder, MAPS_FOLDER))
        outputs.commit()
    return outdir


def fill_folder(mm: MaterialMaps, staged: Path) -> None:
    """Write the maps folder's files into ``staged`` (a folder staged by :class:`~openpbr_fit._outputs.Outputs`;
    every map is checked before the first file is written)."""
    images = _image_files(mm)
    json_text = json.dumps(_to_json(mm), indent=2) + "\n"
    mtlx_text = _to_mtlx_string(mm)
    for rel, (pixels, attributes) in images.items():
        _write_image(staged / rel, pixels, attributes)
    fill_text(staged / JSON_FILE, json_text)
    fill_text(staged / MTLX_FILE, mtlx_text)


# ---------------------------------------------------------------------------------------- reading

def _error(file, key: str, message: str) -> MaterialFileError:
    return MaterialFileError(f"{file}: {key}: {message}" if key else f"{file}: {message}")


def _json_path(path: Path) -> Path:
    """The material.json of a folder, or ``path`` itself."""
    return path / JSON_FILE if path.is_dir() else path


def _read_doc(path: Path) -> dict:
    """The decoded JSON object at ``path`` (strict JSON); MaterialFileError naming the file."""
    doc = read_material_doc(path)
    if not isinstance(doc, dict):
        raise MaterialFileError(f"{path}: a material file must hold a JSON object")
    return doc


def load_material(path) -> Union[Material, MaterialMaps]:
    """A material file of any kind: a :class:`Material` for material JSON version 1 or a ``.mtlx``, a
    :class:`MaterialMaps` for version 2 (``path``: its material.json or the folder holding it)."""
    path = Path(path)
    json_path = _json_path(path)
    if json_path.suffix.lower() != ".json":
        return Material.load(path)  # (.mtlx; anything else is refused there, naming the allowed types)
    doc = _read_doc(json_path)
    if type(doc.get("version")) is int and doc["version"] == 1:
        return material_from_json(doc, source=str(json_path), name=json_path.stem)
    return _from_json(doc, json_path)


def _from_json(doc: dict, path: Path) -> MaterialMaps:
    """Validate a decoded version 2 document (strict), read its maps and build the MaterialMaps."""
    _check_header(doc, path)
    shape = _shape(doc.get("texels"), path)
    values, mapped = _parameters(doc.get("parameters", {}), path)
    folder = path.parent
    maps = {name: _read_value_map(folder, rel, name, shape, path) for name, rel in mapped.items()}
    if "normal_map" in doc:
        maps[NORMAL_MAP] = _read_normal_map(folder, doc["normal_map"], shape, path)
    if not maps:
        raise _error(path, "parameters", "no parameter is a map and there is no normal_map; a version 2 material "
                     "has at least one map (a material without maps is version 1)")
    coverage = _read_coverage(folder, doc["coverage"], shape, path) if "coverage" in doc else None
    std_errors = _read_std_errors(folder, doc.get("std_errors", {}), maps, path)
    name = doc.get("name", folder.name or path.stem)
    material = Material(values, name=name)
    return MaterialMaps(material, maps, coverage=coverage, std_errors=std_errors, fit=doc.get("fit"))


def _check_header(doc: dict, path: Path) -> None:
    """The document's own keys: format, version 2, no unknown key, ACEScg, and the types of name and fit."""
    if doc.get("format") != FORMAT:
        raise _error(path, "format", f"must be {FORMAT!r}, got {doc.get('format')!r}")
    if type(doc.get("version")) is not int or doc["version"] != MAPS_VERSION:
        raise _error(path, "version", f"must be {MAPS_VERSION} (a material with maps; 1: without), "
                     f"got {doc.get('version')!r}")
    extra = sorted(set(doc) - set(_KEYS))
    if extra:
        raise _error(path, "", f"unknown key(s) {', '.join(extra)}; allowed: {', '.join(_KEYS)}")
    space = doc.get("color_space", "lin_ap1")
    if space not in _colour.ACESCG_NAMES:
        raise _error(path, "color_space", f"is {space!r}; material files are ACEScg: allowed "
                     f"{', '.join(_colour.ACESCG_NAMES)}")
    for key, kind, what in (("openpbr_version", str, "a string"), ("name", str, "a string"),
                            ("fit", dict, "an object (the fit's diagnostics)")):
        if key in doc and not isinstance(doc[key], kind):
            raise _error(path, key, f"must be {what}, got {doc[key]!r}")


def _shape(texels: Any, path: Path) -> Tuple[int, int]:
    """``texels`` [H, W]: two integers in 1..MAX_SIDE, at most MAX_TEXELS in all."""
    ok = (isinstance(texels, list) and len(texels) == 2
          and all(type(v) is int and 1 <= v <= MAX_SIDE for v in texels))
    if not ok or texels[0] * texels[1] > MAX_TEXELS:
        raise _error(path, "texels", f"must be [rows, columns] of the maps, two integers in 1..{MAX_SIDE} "
                     f"(at most 2^28 texels in all), got {texels!r}")
    return texels[0], texels[1]


def _checked(name: str, value: Any, path: Path, key: str) -> Any:
    """``check_value`` with its ParameterError as a MaterialFileError naming the file and the key."""
    try:
        return check_value(name, value, where=f"{path}: {key}")
    except ParameterError as e:
        raise MaterialFileError(str(e)) from None


def _parameters(params: Any, path: Path) -> Tuple[Dict[str, Any], Dict[str, str]]:
    """The values of ``parameters`` (a map's mean for a mapped one) and {mapped name: its map's path}."""
    if not isinstance(params, dict):
        raise _error(path, "parameters", "must be an object of name: value (or name: {map, mean})")
    values: Dict[str, Any] = {}
    mapped: Dict[str, str] = {}
    for name, value in params.items():
        key = f"parameters.{name}"
        if isinstance(value, dict):
            values[name], mapped[name] = _map_entry(name, value, path, key)
        else:
            values[name] = _checked(name, value, path, key)
    return values, mapped


def _entry(value: dict, path: Path, key: str, keys: Tuple[str, ...]) -> None:
    """An object with exactly the keys ``keys``."""
    extra = sorted(set(value) - set(keys))
    missing = [k for k in keys if k not in value]
    if extra or missing:
        found = f"unknown key(s) {', '.join(extra)}" if extra else f"missing key(s) {', '.join(missing)}"
        raise _error(path, key, f"{found}; a map is an object with keys {', '.join(keys)}")


def _map_entry(name: str, value: dict, path: Path, key: str) -> Tuple[Any, str]:
    """(mean, map path) of a mapped parameter's {"map": ..., "mean": ...}."""
    if name not in PARAMETERS or not PARAMETERS[name].is_numeric:
        what = "not an OpenPBR parameter" if name not in PARAMETERS else f"a {PARAMETERS[name].type}"
        raise _error(path, key, f"{what}; only float and color3 parameters may be maps")
    _entry(value, path, key, ("map", "mean"))
    return _checked(name, value["mean"], path, f"{key}.mean"), value["map"]


def _resolve(folder: Path, rel: Any, path: Path, key: str) -> Path:
    """The file a relative path in the document names: inside the document's folder, and existing."""
    if not isinstance(rel, str) or not rel:
        raise _error(path, key, f"must be a file's path relative to {folder}, got {rel!r}")
    if os.path.isabs(rel):
        raise _error(path, key, f"{rel!r} is an absolute path; expected a path relative to the material's folder")
    file = folder / rel
    real, top = os.path.realpath(file), os.path.realpath(folder)
    if not (real == top or real.startswith(top.rstrip(os.sep) + os.sep)):
        raise _error(path, key, f"{rel!r} points to {real}, outside the material's folder {top}")
    if not file.is_file():
        raise _error(file, key, f"file not found (named by {path}); expected a map image")
    return file


def _read_pixels(file: Path, key: str, shape: Tuple[int, int], channels: int, *,
                 floats: bool = True) -> Tuple[np.ndarray, str]:
    """The pixels (H, W, C) float64 of an image of ``shape`` texels and ``channels`` channels, and its colour-
    space tag ('' if none); ``floats``: only a float (half, float) image is accepted."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(file))
    if inp is None:
        raise _error(file, key, f"OpenImageIO cannot read it ({oiio.geterror().strip()}); expected an image")
    try:
        spec = inp.spec()
        h, w = shape
        if (spec.height, spec.width) != (h, w):
            raise _error(file, key, f"image is {spec.width} x {spec.height} (width x height); expected {w} x {h}, "
                         f"as 'texels' [{h}, {w}] says")
        if spec.nchannels != channels:
            raise _error(file, key, f"image has {spec.nchannels} channel(s); expected {channels}")
        if floats and spec.format.basetype not in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE):
            raise _error(file, key, f"image holds {spec.format} values; expected a float image (EXR)")
        data = inp.read_image(0, 0, 0, channels, "float")
        if data is None:
            raise _error(file, key, f"OpenImageIO failed to read the pixels ({inp.geterror().strip()})")
        tag = spec.get_string_attribute("oiio:ColorSpace")
    finally:
        inp.close()
    return np.asarray(data, dtype=np.float64).reshape(h, w, channels), tag


def _read_value_map(folder: Path, rel: Any, name: str, shape, path: Path) -> np.ndarray:
    """Parameter ``name``'s map (H, W) or (H, W, 3), every texel checked against its range."""
    key = f"parameters.{name}.map"
    file = _resolve(folder, rel, path, key)
    spec = PARAMETERS[name]
    data, tag = _read_pixels(file, key, shape, spec.channels)
    if spec.type == "color3" and tag and tag not in ACESCG_TAGS:
        raise _error(file, key, f"image is tagged colour space {tag!r}; expected ACEScg "
                     f"({', '.join(ACESCG_TAGS)}) or no tag, as the material's color_space")
    a = data if spec.type == "color3" else data[..., 0]
    problem = _value_problem(name, a)
    if problem:
        raise _error(file, key, problem)
    return a


def _read_normal_map(folder: Path, entry: Any, shape, path: Path) -> np.ndarray:
    """The unit tangent-space normals (H, W, 3) of ``normal_map`` ({"map", "encoding"}), renormalised."""
    if not isinstance(entry, dict):
        raise _error(path, "normal_map", f"must be an object with keys map, encoding, got {entry!r}")
    _entry(entry, path, "normal_map", ("map", "encoding"))
    if entry["encoding"] != NORMAL_ENCODING:
        raise _error(path, "normal_map.encoding", f"must be {NORMAL_ENCODING!r} (channels n * 0.5 + 0.5), "
                     f"got {entry['encoding']!r}")
    file = _resolve(folder, entry["map"], path, "normal_map.map")
    data, _ = _read_pixels(file, "normal_map.map", shape, 3)
    n = data * 2.0 - 1.0
    problem = _normal_problem(n)
    if problem:
        raise _error(file, "normal_map.map", f"{problem} (decoded as 2 * value - 1)")
    return _unit(n)


def _read_coverage(folder: Path, rel: Any, shape, path: Path) -> np.ndarray:
    """The coverage map (H, W) bool: a single-channel image of 0 (not covered) and its top code (covered)."""
    file = _resolve(folder, rel, path, "coverage")
    data, _ = _read_pixels(file, "coverage", shape, 1, floats=False)
    v = data[..., 0]
    problem = _bad_texels(v, ~((v == 0.0) | (v == 1.0)), "neither 0 nor 255 (1.0 in a float image)")
    if problem:
        raise _error(file, "coverage", problem)
    return v == 1.0


def _read_std_errors(folder: Path, entry: Any, maps: Mapping[str, np.ndarray], path: Path) -> Dict[str, np.ndarray]:
    """The standard-error maps of ``std_errors`` ({name: path}), each shaped as its map, finite and >= 0."""
    if not isinstance(entry, dict):
        raise _error(path, "std_errors", f"must be an object of name: map path, got {entry!r}")
    out = {}
    for name, rel in entry.items():
        key = f"std_errors.{name}"
        if name not in maps:
            raise _error(path, key, f"{name!r} is not one of the maps; allowed: {', '.join(maps)}")
        file = _resolve(folder, rel, path, key)
        shape = std_error_shape(maps[name].shape, name)
        data, _ = _read_pixels(file, key, shape[:2], 1 if len(shape) == 2 else shape[2])
        a = data[..., 0] if len(shape) == 2 else data
        problem = _stderr_problem(a)
        if problem:
            raise _error(file, key, problem)
        out[name] = a
    return out
