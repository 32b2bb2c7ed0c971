"""Materials: a container of OpenPBR parameter values, read and written as material JSON
(``shared/formats/capture.md``, format ``openpbr-material`` version 1) or MaterialX.

JSON is strict (it is our own format): an unknown name, a wrong type or arity, a
non-finite value or a value outside its range is an error naming the parameter and its
range.  MaterialX files come from other tools, so reading them is lenient where real files
need it: out-of-range values are clamped into range and each clamp is reported as a
warning; connected (textured) inputs and inputs the table does not know are skipped with a
warning.  Every output is written atomically (a temporary file renamed into place), and an
existing file is replaced only with ``overwrite=True``.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple

import jax
import numpy as np

from . import _colour
from ._errors import MaterialFileError, ParameterError
from ._json import JSONProblem, read_json
from ._outputs import write_text
from ._parameters import MATERIAL_PARAMETERS, PARAMETERS, defaults

FORMAT = "openpbr-material"
VERSION = 1
OPENPBR_VERSION = "1.1"
SHADER_CATEGORY = "open_pbr_surface"


class MaterialWarning(UserWarning):
    """A value in a file was changed or ignored on reading (clamped, connected, unknown)."""


# ----------------------------------------------------------------------------- validation

def _describe(name: str) -> str:
    spec = PARAMETERS[name]
    return f"{name} ({spec.type}, range {spec.range_text()})"


def check_value(name: str, value: Any, where: str = "") -> Any:
    """The value as a Python float / 3-tuple / bool, or ParameterError naming ``name`` and its range."""
    prefix = f"{where}: " if where else ""
    if name not in PARAMETERS:
        raise ParameterError(f"{prefix}unknown parameter {name!r}; run `openpbr-fit params` for the allowed names")
    spec = PARAMETERS[name]
    if spec.type == "vector3":
        raise ParameterError(f"{prefix}{name} is a geometry vector3 input, not a material constant")
    if spec.type == "boolean":
        if not isinstance(value, (bool, np.bool_)):
            raise ParameterError(f"{prefix}{_describe(name)} must be true or false, got {value!r}")
        return bool(value)
    if spec.type == "float":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ParameterError(f"{prefix}{_describe(name)} must be a number, got {value!r}")
        channels = [float(value)]
    else:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
            raise ParameterError(f"{prefix}{_describe(name)} must be a list of 3 numbers, got {value!r}")
        if any(isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, float, np.integer, np.floating))
               for c in value):
            raise ParameterError(f"{prefix}{_describe(name)} must be a list of 3 numbers, got {value!r}")
        channels = [float(c) for c in value]
    for i, c in enumerate(channels):
        chan = f" channel {i}" if spec.type == "color3" else ""
        if not math.isfinite(c):
            raise ParameterError(f"{prefix}{_describe(name)}{chan} is not finite ({c})")
        if not spec.contains(c):
            raise ParameterError(f"{prefix}{_describe(name)}{chan} = {c:g} is outside its range {spec.range_text()}")
    return channels[0] if spec.type == "float" else tuple(channels)


def clamp_value(name: str, value: Any) -> Tuple[Any, bool]:
    """Clamp a float / 3-tuple into the parameter's range; returns (value, changed)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range
    lo_open, hi_open = spec.range_open
    lo_eff = lo + 1e-6 if lo_open else lo
    hi_eff = hi - 1e-6 if hi_open and math.isfinite(hi) else hi
    vals = [value] if spec.type == "float" else list(value)
    out = [min(max(float(v), lo_eff), hi_eff) for v in vals]
    changed = any(o != float(v) for o, v in zip(out, vals))
    return (out[0] if spec.type == "float" else tuple(out)), changed


# ------------------------------------------------------------------------------ Material

@jax.tree_util.register_pytree_node_class
class Material:
    """Every float, color3 and boolean OpenPBR parameter of one material.

    ``parameters`` is a plain dict of Python values (floats, 3-tuples, bools) in table
    order; missing values given to the constructor take the specification defaults.
    ``fit`` optionally holds the diagnostics a fit wrote.  As a JAX pytree its leaves are
    the float and colour values (booleans are static), so a Material can pass through jit.
    """

    def __init__(self, parameters: Optional[Mapping[str, Any]] = None, *, fit: Optional[dict] = None,
                 name: str = "material", validate: bool = True):
        values = defaults()
        for k, v in (parameters or {}).items():
            values[k] = check_value(k, v) if validate else v
        self.parameters: Dict[str, Any] = values
        self.fit = fit
        self.name = name

    # -- pytree
    def tree_flatten(self):
        numeric = tuple(n for n in MATERIAL_PARAMETERS if PARAMETERS[n].type != "boolean")
        booleans = tuple((n, self.parameters[n]) for n in MATERIAL_PARAMETERS if PARAMETERS[n].type == "boolean")
        return tuple(self.parameters[n] for n in numeric), (numeric, booleans, self.name)

    @classmethod
    def tree_unflatten(cls, aux, children):
        numeric, booleans, name = aux
        obj = cls.__new__(cls)
        obj.parameters = {**dict(zip(numeric, children)), **dict(booleans)}
        obj.parameters = {n: obj.parameters[n] for n in MATERIAL_PARAMETERS}
        obj.fit = None
        obj.name = name
        return obj

    def __getitem__(self, name: str):
        return self.parameters[name]

    def replace(self, **values) -> "Material":
        return Material({**self.parameters, **values}, name=self.name)

    def non_default(self) -> Dict[str, Any]:
        """The parameters whose value differs from the specification default."""
        return {k: v for k, v in self.parameters.items() if v != PARAMETERS[k].default}

    def __repr__(self) -> str:
        changed = self.non_default()
        body = ", ".join(f"{k}={_fmt(v)}" for k, v in changed.items())
        return f"Material({self.name!r}, {body or 'all defaults'})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Material) and self.parameters == other.parameters

    # -- files
    @classmethod
    def load(cls, path) -> "Material":
        """Read a ``.json`` material file or a ``.mtlx`` document."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".json":
            return _read_json(path)
        if suffix == ".mtlx":
            return _read_mtlx(path)
        raise MaterialFileError(f"{path}: unknown material file type {path.suffix!r}; allowed: .json, .mtlx")

    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write ``.json`` (every parameter, plus ``fit`` if present) or ``.mtlx``, atomically; an existing
        file is replaced only with ``overwrite``, and the folder must exist."""
        path = Path(path)
        write_text(path, self.to_text(path), overwrite=overwrite)
        return path

    def to_text(self, path) -> str:
        """The file's text for a ``.json`` or ``.mtlx`` name (see :meth:`save`)."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".json":
            return json.dumps(self.to_json(), indent=2) + "\n"
        if suffix == ".mtlx":
            return self.to_mtlx_string()
        raise MaterialFileError(f"{path}: unknown material file type {path.suffix!r}; allowed: .json, .mtlx")

    def to_json(self) -> dict:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "openpbr_version": OPENPBR_VERSION,
            "color_space": "lin_ap1",
            "parameters": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.parameters.items()},
        }
        if self.fit is not None:
            doc["fit"] = self.fit
        return doc

    def to_mtlx_string(self) -> str:
        import MaterialX as mx

        doc = mx.createDocument()
        doc.setColorSpace("acescg")
        shader = doc.addNode(SHADER_CATEGORY, _mx_name(self.name) + "_shader", "surfaceshader")
        for k, v in self.parameters.items():
            spec = PARAMETERS[k]
            inp = shader.addInput(k, spec.type)
            if spec.type == "boolean":
                inp.setValue(bool(v))
            elif spec.type == "color3":
                inp.setValue(mx.Color3(*[float(c) for c in v]))
            else:
                inp.setValue(float(v))
        material = doc.addMaterialNode(_mx_name(self.name), shader)
        assert material is not None
        return mx.writeToXmlString(doc)


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{c:.4g}" for c in v) + ")"
    if isinstance(v, float):
        return f"{v:.4g}"
    return repr(v)


def _mx_name(name: str) -> str:
    import MaterialX as mx

    return mx.createValidName(name or "material")


# ----------------------------------------------------------------------------- JSON

def read_material_doc(path: Path) -> Any:
    """The decoded JSON of a material file (strict JSON); MaterialFileError naming the file."""
    try:
        return read_json(path)
    except JSONProblem as e:
        raise MaterialFileError(f"{path}: {e}") from None
    except OSError as e:
        raise MaterialFileError(f"{path}: cannot read material file ({e.strerror or e})") from None


def _read_json(path: Path) -> Material:
    return material_from_json(read_material_doc(path), source=str(path), name=path.stem)


def material_from_json(doc: Any, source: str = "<material>", name: str = "material") -> Material:
    """Validate a decoded material JSON document (strict) and build the Material."""
    if not isinstance(doc, dict):
        raise MaterialFileError(f"{source}: a material file must hold a JSON object")
    if doc.get("format") != FORMAT:
        raise MaterialFileError(f"{source}: key 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    if type(doc.get("version")) is not int or doc.get("version") != VERSION:  # (true == 1 in Python)
        raise MaterialFileError(f"{source}: key 'version' must be {VERSION}, got {doc.get('version')!r}")
    allowed = {"format", "version", "openpbr_version", "color_space", "parameters", "fit", "name"}
    extra = sorted(set(doc) - allowed)
    if extra:
        raise MaterialFileError(f"{source}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}")
    space = doc.get("color_space", "lin_ap1")
    if space not in _colour.ACESCG_NAMES:
        raise MaterialFileError(
            f"{source}: key 'color_space' is {space!r}; material files are ACEScg: "
            f"allowed {', '.join(_colour.ACESCG_NAMES)}")
    params = doc.get("parameters", {})
    if not isinstance(params, dict):
        raise MaterialFileError(f"{source}: key 'parameters' must be an object of name: value")
    values = {k: check_value(k, v, where=source) for k, v in params.items()}
    fit = doc.get("fit")
    if fit is not None and not isinstance(fit, dict):
        raise MaterialFileError(f"{source}: key 'fit' must be an object (the fit's diagnostics), got {type(fit).__name__}")
    if not isinstance(doc.get("name", name), str):
        raise MaterialFileError(f"{source}: key 'name' must be a string, got {doc['name']!r}")
    return Material(values, fit=fit, name=doc.get("name", name))


# -------------------------------------------------------------------------- MaterialX

def _standard_library():
    import MaterialX as mx

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def validate_mtlx_string(text: str) -> Tuple[bool, str]:
    """MaterialX's own ``validate()`` of a document, with the standard libraries loaded."""
    import MaterialX as mx

    doc = mx.createDocument()
    doc.importLibrary(_standard_library())
    mx.readFromXmlString(doc, text)
    return doc.validate()


def _read_mtlx(path: Path) -> Material:
    import MaterialX as mx

    if not path.is_file():
        raise MaterialFileError(f"{path}: no such MaterialX file")
    doc = mx.createDocument()
    options = mx.XmlReadOptions()
    options.readXIncludeFunction = _includes_within(path.parent)
    try:
        mx.readFromXmlFile(doc, str(path), mx.FileSearchPath(str(path.parent)), options)
    except MaterialFileError:
        raise
    except Exception as e:  # MaterialX raises its own ExceptionParseError etc.
        raise MaterialFileError(f"{path}: not a readable MaterialX document ({e})") from None
    shaders = [n for n in doc.getNodes() if n.getCategory() == SHADER_CATEGORY]
    if not shaders:
        raise MaterialFileError(f"{path}: no {SHADER_CATEGORY} node found")
    shader = shaders[0]
    for m in doc.getMaterialNodes():  # prefer the shader the first material uses
        inp = m.getInput("surfaceshader")
        if inp is not None and inp.getNodeName():
            found = doc.getNode(inp.getNodeName())
            if found is not None and found.getCategory() == SHADER_CATEGORY:
                shader = found
                break
    if len(shaders) > 1:
        _warn(f"{path}: {len(shaders)} {SHADER_CATEGORY} nodes; reading {shader.getName()!r}")
    space = doc.getColorSpace() or "lin_rec709"  # MaterialX's default working space
    try:
        if space not in _colour.LINEAR_NAMES:
            raise ValueError(space)
        matrix = _colour.matrix_to_acescg(space)
    except ValueError:
        raise MaterialFileError(
            f"{path}: colorspace {space!r} not supported; allowed: {', '.join(_colour.LINEAR_NAMES)}") from None
    values: Dict[str, Any] = {}
    for inp in shader.getInputs():
        name = inp.getName()
        if name not in PARAMETERS:
            _warn(f"{path}: input {name!r} is not an OpenPBR parameter; ignored")
            continue
        spec = PARAMETERS[name]
        if spec.type == "vector3":
            continue
        if inp.getNodeName() or inp.getOutputString() or inp.getInterfaceName() or not inp.getValueString():
            _warn(f"{path}: input {name!r} is connected, not a constant; using the default")
            continue
        if inp.getType() != spec.type:
            raise MaterialFileError(f"{path}: input {name!r} has type {inp.getType()!r}; expected {spec.type!r}")
        v = inp.getValue()
        if v is None:  # MaterialX parses no value from the string
            raise MaterialFileError(f"{path}: input {_describe(name)} has value {inp.getValueString()!r}, which is "
                                    f"not a {spec.type}" + ("" if spec.type == "boolean" else " of finite numbers"))
        if spec.type == "boolean":
            values[name] = bool(v)
            continue
        if spec.type == "color3":
            v = tuple(_f32(c) for c in v.asTuple())
            in_space = inp.getColorSpace() or space
            if in_space != space:
                try:
                    if in_space not in _colour.LINEAR_NAMES:
                        raise ValueError(in_space)
                    m = _colour.matrix_to_acescg(in_space)
                except ValueError:
                    raise MaterialFileError(f"{path}: input {name!r} has unsupported colorspace {in_space!r}; "
                                            f"allowed: {', '.join(_colour.LINEAR_NAMES)}") from None
            else:
                m = matrix
            if name != "subsurface_radius_scale" and not np.allclose(m, np.eye(3)):
                v = tuple(float(c) for c in m @ np.asarray(v))
        else:
            v = _f32(v)
        if not all(math.isfinite(c) for c in (v if isinstance(v, tuple) else (v,))):
            raise MaterialFileError(f"{path}: input {_describe(name)} is not finite")
        clamped, changed = clamp_value(name, v)
        if changed:
            _warn(f"{path}: {name} = {_fmt(v)} is outside its range {spec.range_text()}; clamped to {_fmt(clamped)}")
        values[name] = clamped
    mat_name = doc.getMaterialNodes()[0].getName() if doc.getMaterialNodes() else path.stem
    return Material(values, name=mat_name)


def _includes_within(folder: Path):
    """A MaterialX XInclude reader that reads only files inside ``folder`` (once links are resolved)."""
    import MaterialX as mx

    top = os.path.realpath(folder)

    def read(doc, filename, search_path, options):
        name = filename.asString()
        real = os.path.realpath(os.path.join(top, name))
        if not (real == top or real.startswith(top.rstrip(os.sep) + os.sep)):
            raise MaterialFileError(f"{os.path.join(top, name)}: an XInclude of a MaterialX document reaches "
                                    f"{real}, outside the document's folder {top}; expected a file inside it")
        mx.readFromXmlFile(doc, real, search_path, options)

    return read


def _f32(x) -> float:
    """MaterialX holds float32: take the shortest decimal that rounds to the same float32."""
    return float(str(np.float32(x)))


def _warn(message: str) -> None:
    warnings.warn(message, MaterialWarning, stacklevel=4)
