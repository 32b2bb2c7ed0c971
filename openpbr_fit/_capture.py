"""Measurement data -> flat, JAX-ready BRDF samples.

Readers
-------
- :func:`load_capture` reads a *capture folder* exactly as ``shared/formats/capture.md`` (version 1)
  describes it: ``capture.json``, images (any format OpenImageIO reads), optional mask; sphere /
  plane / maps geometry; orthographic / perspective camera; directional / point lights.
- :func:`load_merl` reads a MERL ``.binary`` isotropic BRDF (Matusik et al. 2003) and
  :func:`write_merl` writes one from a BRDF function (used by the tests).
- :func:`load_table` reads gonioreflectometer tables (``.npz`` or ``.csv``).
- :func:`load_samples` dispatches on the path.

``load_capture(folder, rows=(y0, y1))`` reads one band of image rows, y0 .. y1 - 1, of every image, of
the mask and of the geometry maps, and builds the per-pixel geometry for those rows only, so that a
process holds only its share of a large capture (``read_capture_description(folder).camera.height`` is
the number of rows). A band's samples are exactly the full load's samples at the band's pixels, in the
same order and with the same (global) ``pixel`` indices; joining the bands gives the full load. A band
may hold no usable or lit pixel: the checks that concern the whole capture (no usable pixel, no light,
no signal, an image that is all NaN, the share of negative values) and their warnings are left out, and
such a band gives zero samples.

Every reader returns a :class:`Samples`; every invalid input raises :class:`CaptureError`
(a ``ValueError``) whose message names the file, the key / column and what was expected.

The measurement model (``Samples`` layout)
------------------------------------------
One sample is one (pixel, image) pair, or one table row / MERL bin. Directions are in the local
shading frame (n = +z, t = +x, b = +y); ``wo`` points from the surface to the viewer, ``wi`` from
the surface to a light. All lights of an image are kept along a light axis ``L`` (the largest
number of lights of any image; at least 1); unused slots are padding with ``wi = (0, 0, 1)``,
``illuminance = 0`` and ``light = -1``. The model that the data obey is::

    observed[s] = sum_l value(wo[s], wi[s, l]) * illuminance[s, l] + exposure[s] * emission(wo[s])

where ``value = f * |cos theta_i|`` is what the project's BSDF evaluates (``evaluate_bsdf``) and
``emission`` is the emitted radiance (``evaluate_emission``). Hence

    illuminance[s, l] = exposure_k * E_l(x)     if n . wi_l > 0,   else 0

is the light's illuminance *on a surface facing the light* (the cosine is already part of
``value``), converted to ACEScg and multiplied by the image's exposure. The irradiance that the
surface receives from light l is ``illuminance * wi.z`` (:meth:`Samples.irradiance`), to be used
with f itself (without cosine). :func:`openpbr_fit.predicted` (the measurement model, in
:mod:`openpbr_fit._model`; readers only read) evaluates the right-hand side. Lights below the
horizon keep their true ``wi`` but contribute nothing; samples lit by no light are kept (they
constrain the emission).

All colours are linear ACEScg (``lin_ap1``) in a ``Samples``. Conversions use colour-science:
``matrix_RGB_to_RGB(sRGB, ACEScg, "Bradford")`` for ``lin_rec709`` and ``srgb_texture`` (Bradford
is the adaptation used by the OpenColorIO ACES configs and MaterialX's ``lin_rec709`` to
``acescg`` transform), after the IEC 61966-2-1 sRGB EOTF for ``srgb_texture``. Light colours in
capture.json are linear quantities: for ``srgb_texture`` they are taken as linear Rec.709 (only
the pixel values are decoded).

``quantum[s]`` bounds the rounding of an integer image's code values in the units of ``observed``:
half a code step, decoded at the pixel's code value (the larger of ``decode(v + h) - decode(v)`` and
``decode(v) - decode(v - h)``, with ``h = 0.5 / code_max``) and carried through the colour matrix by its
absolute values: the largest error that rounding each Rec.709 channel can give an ACEScg channel.  It is 0
for float images and for MERL and table data.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Union

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import _colour
from ._colour import COLOR_SPACES
from ._json import JSONProblem, read_json

__all__ = [
    "CaptureError",
    "CaptureWarning",
    "DropCounts",
    "SamplesMeta",
    "Samples",
    "Camera",
    "SphereGeometry",
    "PlaneGeometry",
    "MapsGeometry",
    "DirectionalLight",
    "PointLight",
    "ImageEntry",
    "CaptureDescription",
    "PixelGeometry",
    "read_capture_description",
    "compute_geometry",
    "light_at",
    "load_capture",
    "COLOR_SPACES",
    "canonical_color_space",
    "srgb_eotf",
    "rgb_to_acescg_matrix",
    "MERL_SHAPE",
    "MERL_SCALE",
    "merl_bin_directions",
    "load_merl",
    "write_merl",
    "TABLE_CSV_HEADER",
    "load_table",
    "write_table",
    "load_samples",
    "input_files",
    "check_range",
    "capture_bytes",
]


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------


class CaptureError(ValueError):
    """Invalid measurement input. ``file`` is the offending file, ``key`` the key / column."""

    def __init__(self, file: Union[str, os.PathLike, None], key: str | None, message: str):
        self.file = None if file is None else str(file)
        self.key = key
        self.detail = message
        parts = [p for p in (self.file, key) if p]
        super().__init__(": ".join(parts + [message]))


class CaptureWarning(UserWarning):
    """Suspicious but valid input (e.g. an image whose lights reach no visible pixel)."""


# ------------------------------------------------------------------------------------------------
# Samples
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DropCounts:
    """How many samples a reader dropped, by reason (each dropped sample is counted once, under
    the first reason in this order). For captures the unit is a (pixel, image) pair.

    miss: the pixel's ray misses the sample / hits it from behind / maps normal (0,0,0);
    masked: mask value 0; nonfinite: NaN or inf in a colour channel; clipped: some channel at or
    above the maximum code value of an 8/16-bit integer image; below_horizon: (MERL) a direction
    below the horizon; invalid: (MERL) a negative (unmeasured) value.
    """

    miss: int = 0
    masked: int = 0
    nonfinite: int = 0
    clipped: int = 0
    below_horizon: int = 0
    invalid: int = 0

    @property
    def total(self) -> int:
        return sum(dataclasses.astuple(self))

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class SamplesMeta:
    """Static description of where samples came from (hashable: a static field under jit).

    source: "capture", "merl", "table" or "arrays"; path: the folder / file read;
    color_space: the colour space the input was written in (values here are always lin_ap1);
    files: image files (capture, relative to the folder, index = ``Samples.image``);
    width / height: image size (capture; ``pixel = row * width + column``), else 0;
    lights_per_image: number of lights of each image.
    """

    source: str = "arrays"
    path: str = ""
    color_space: str = "lin_ap1"
    files: tuple[str, ...] = ()
    width: int = 0
    height: int = 0
    lights_per_image: tuple[int, ...] = ()


class Samples(eqx.Module):
    """Flat BRDF samples (a pytree). N samples, L light slots per sample; see the module docstring.

    wo (N, 3), wi (N, L, 3): local frame, unit. illuminance (N, L, 3): exposure * light
    illuminance (ACEScg) for lights above the horizon, 0 for lights below it and for padding.
    exposure (N,). observed (N, 3): ACEScg pixel value (or table value). pixel (N,): flat pixel
    index ``row * width + column`` (MERL: flat bin index; table: row). image (N,): image index.
    light (N, L): index of the light in its image's ``lights`` list, -1 for padding.
    quantum (N, 3): bound on the rounding of an integer image's code values, in observed units (see the
    module docstring; 0 for float data).  dropped, meta: static.
    """

    wo: Any
    wi: Any
    illuminance: Any
    exposure: Any
    observed: Any
    pixel: Any
    image: Any
    light: Any
    quantum: Any
    dropped: DropCounts = eqx.field(static=True, default=DropCounts())
    meta: SamplesMeta = eqx.field(static=True, default=SamplesMeta())

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_arrays(
        cls,
        wo,
        wi,
        observed,
        illuminance=None,
        exposure=None,
        *,
        pixel=None,
        image=None,
        light=None,
        color_space: str = "lin_ap1",
        dropped: DropCounts = DropCounts(),
        meta: SamplesMeta | None = None,
        unit_tolerance: float = 1e-3,
        quantum=None,
    ) -> "Samples":
        """Validated construction from arrays (e.g. gonioreflectometer data).

        wi may be (N, 3) (one light) or (N, L, 3). illuminance defaults to 1 (so that
        ``observed = value(wo, wi)``); it may be a scalar, (N,), (N, 3) (RGB; only when L = 1),
        (N, L) (grey per light) or (N, L, 3).
        observed and (when given) illuminance are converted from ``color_space`` to ACEScg
        (linear spaces only); the default unit illuminance stays exactly 1 (white).
        Directions must be unit within ``unit_tolerance`` and are renormalised.
        ``quantum`` (N, 3) or (N,), >= 0, in ``color_space``: a bound on the rounding of each observed value
        (default 0: exact values), carried to ACEScg by the colour matrix's absolute values.
        """
        file = None if meta is None else (meta.path or None)
        space = canonical_color_space(color_space, file=file, key="color_space")
        if space == "srgb_texture":
            raise CaptureError(file, "color_space", "srgb_texture is an image encoding; BRDF values and "
                               "illuminances must be linear: use lin_ap1 or lin_rec709")
        wo = np.asarray(wo, dtype=np.float64)
        wi = np.asarray(wi, dtype=np.float64)
        observed = np.asarray(observed, dtype=np.float64)
        if wo.ndim != 2 or wo.shape[1] != 3 or wo.shape[0] == 0:
            raise CaptureError(file, "wo", f"expected shape (N, 3) with N > 0, got {wo.shape}")
        n = wo.shape[0]
        if wi.ndim == 2:
            wi = wi[:, None, :]
        if wi.ndim != 3 or wi.shape[0] != n or wi.shape[2] != 3:
            raise CaptureError(file, "wi", f"expected shape ({n}, 3) or ({n}, L, 3), got {wi.shape}")
        n_l = wi.shape[1]
        if observed.shape != (n, 3):
            raise CaptureError(file, "observed", f"expected shape ({n}, 3), got {observed.shape}")
        convert_illuminance = illuminance is not None
        if illuminance is None:
            illuminance = np.ones((n, n_l, 3))
        illuminance = np.asarray(illuminance, dtype=np.float64)
        if illuminance.ndim == 1 and illuminance.shape[0] == n:
            illuminance = illuminance[:, None, None]
        elif illuminance.ndim == 2 and illuminance.shape == (n, 3) and n_l == 1:
            illuminance = illuminance[:, None, :]  # (N, 3): RGB of the only light
        elif illuminance.ndim == 2 and illuminance.shape == (n, n_l):
            illuminance = illuminance[:, :, None]  # (N, L): grey per light
        try:
            illuminance = np.broadcast_to(illuminance, (n, n_l, 3)).copy()
        except ValueError:
            raise CaptureError(file, "illuminance", f"cannot broadcast shape {illuminance.shape} to "
                               f"({n}, {n_l}, 3)") from None
        exposure = np.ones(n) if exposure is None else np.asarray(exposure, dtype=np.float64)
        try:
            exposure = np.broadcast_to(exposure, (n,)).copy()
        except ValueError:
            raise CaptureError(file, "exposure", f"expected shape ({n},), got {exposure.shape}") from None
        quantum = np.zeros((n, 3)) if quantum is None else np.asarray(quantum, dtype=np.float64)
        if quantum.ndim == 1 and quantum.shape[0] == n:
            quantum = np.repeat(quantum[:, None], 3, axis=1)
        if quantum.shape != (n, 3):
            raise CaptureError(file, "quantum", f"expected shape ({n}, 3) or ({n},), got {quantum.shape}")
        for name, arr in (("wo", wo), ("wi", wi), ("observed", observed), ("illuminance", illuminance),
                          ("exposure", exposure), ("quantum", quantum)):
            bad = ~np.isfinite(arr)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise CaptureError(file, name, f"{int(bad.reshape(n, -1).any(axis=1).sum())} rows are not finite "
                                   f"(first: row {row}); expected finite numbers")
        wo = _check_unit_rows(wo, file, "wo", unit_tolerance)
        wi = _check_unit_rows(wi.reshape(-1, 3), file, "wi", unit_tolerance).reshape(n, n_l, 3)
        if (illuminance < 0).any():
            raise CaptureError(file, "illuminance", "expected illuminance >= 0")
        if (exposure <= 0).any():
            raise CaptureError(file, "exposure", "expected exposure > 0")
        if (quantum < 0).any():
            raise CaptureError(file, "quantum", "expected quantum >= 0 (a bound on the rounding of observed)")
        facing = (wo[:, 2] > 0) & (wi[..., 2] > 0).any(axis=1)
        if not facing.any():
            raise CaptureError(file, "wi", "every sample has its view (wo) or all its lights (wi) at or below the "
                               "horizon (z <= 0); expected directions above the surface, in the local frame n = +z")
        negative = _negative_values(observed, file, "observed", "observed values")
        lit = facing[:, None] & (wi[..., 2] > 0) & (illuminance > 0).any(-1)
        if not ((observed > 0).any(-1) & lit.any(-1)).any():
            raise CaptureError(file, "observed", "no lit sample has a positive value (every value is 0 or "
                               "negative where a light above the horizon shines); expected a measurement")
        _warn_negative(file or "samples", negative, observed.size, "observed values")
        m = rgb_to_acescg_matrix(space)
        observed = observed @ m.T
        quantum = quantum @ np.abs(m).T
        if convert_illuminance:
            illuminance = illuminance @ m.T

        def index(arr, shape, default):
            if arr is None:
                return np.broadcast_to(np.asarray(default, dtype=np.int32), shape).copy()
            return np.broadcast_to(np.asarray(arr, dtype=np.int32), shape).copy()

        pixel = index(pixel, (n,), np.arange(n, dtype=np.int32))
        image = index(image, (n,), 0)
        light = index(light, (n, n_l), np.arange(n_l, dtype=np.int32)[None, :])
        if meta is None:
            meta = SamplesMeta(source="arrays", color_space=color_space)
        return cls(wo=wo, wi=wi, illuminance=illuminance, exposure=exposure, observed=observed,
                   pixel=pixel, image=image, light=light, quantum=quantum, dropped=dropped, meta=meta)

    # -- helpers -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(np.shape(self.wo)[0])

    @property
    def n_lights(self) -> int:
        """Size L of the light axis."""
        return int(np.shape(self.wi)[1])

    def irradiance(self):
        """(N, L, 3) irradiance illuminance * max(0, wi.z), for use with f (no cosine)."""
        xp = jnp if isinstance(self.wi, jnp.ndarray) else np
        return self.illuminance * xp.maximum(self.wi[..., 2], 0.0)[..., None]

    def select(self, index) -> "Samples":
        """Samples at ``index`` (boolean mask or integer indices along N); counts/meta kept."""
        def take(a):
            return a[index]
        return dataclasses.replace(self, wo=take(self.wo), wi=take(self.wi), illuminance=take(self.illuminance),
                                   exposure=take(self.exposure), observed=take(self.observed),
                                   pixel=take(self.pixel), image=take(self.image), light=take(self.light),
                                   quantum=take(self.quantum))

    def subsample(self, max_samples: int, seed: int = 0) -> "Samples":
        """At most ``max_samples`` samples drawn without replacement (sorted, reproducible)."""
        n = len(self)
        if max_samples >= n:
            return self
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_samples, replace=False))
        return self.select(idx)

    def to_jax(self, dtype=None) -> "Samples":
        """Copy with jax arrays; floats in ``dtype`` (default: jax's default float, i.e. float32
        unless x64 is enabled), indices int32."""
        if dtype is None:
            dtype = jnp.result_type(float)
        f = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
        i = lambda a: jnp.asarray(a, dtype=jnp.int32)  # noqa: E731
        return dataclasses.replace(self, wo=f(self.wo), wi=f(self.wi), illuminance=f(self.illuminance),
                                   exposure=f(self.exposure), observed=f(self.observed),
                                   pixel=i(self.pixel), image=i(self.image), light=i(self.light),
                                   quantum=f(self.quantum))


def _check_unit_rows(v: np.ndarray, file, key: str, tol: float) -> np.ndarray:
    length = np.linalg.norm(v, axis=-1)
    bad = np.abs(length - 1.0) > tol
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise CaptureError(file, key, f"{int(bad.sum())} of {len(v)} rows are not unit vectors "
                           f"(first: row {row}, length {length[row]:.6g}); expected |length - 1| <= {tol:g}")
    return v / length[..., None]


# ------------------------------------------------------------------------------------------------
# Colour spaces
# ------------------------------------------------------------------------------------------------

def canonical_color_space(name: Any, *, file=None, key: str = "color_space") -> str:
    try:
        return _colour.canonical(name)
    except ValueError as exc:
        raise CaptureError(file, key, str(exc)) from None


srgb_eotf = _colour.srgb_decode


def rgb_to_acescg_matrix(color_space: str) -> np.ndarray:
    """3x3 matrix M with rgb_acescg = M @ rgb_linear, for a canonical or alias name
    (``srgb_texture``: after decoding). See :mod:`openpbr_fit._colour`."""
    canonical_color_space(color_space)
    return _colour.matrix_to_acescg(color_space)


# ------------------------------------------------------------------------------------------------
# capture.json description
# ------------------------------------------------------------------------------------------------

Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Camera:
    type: str  # "orthographic" | "perspective"
    position: Vec3
    look_at: Vec3
    up: Vec3
    width: int
    height: int
    ortho_height: float | None = None
    fov_y_deg: float | None = None


@dataclasses.dataclass(frozen=True)
class SphereGeometry:
    center: Vec3
    radius: float
    tangent_axis: Vec3 = (0.0, 1.0, 0.0)


@dataclasses.dataclass(frozen=True)
class PlaneGeometry:
    point: Vec3
    normal: Vec3  # unit
    tangent: Vec3  # unit, perpendicular to normal


@dataclasses.dataclass(frozen=True)
class MapsGeometry:
    position: Path  # resolved paths
    normal: Path
    tangent: Path | None = None


Geometry = Union[SphereGeometry, PlaneGeometry, MapsGeometry]


@dataclasses.dataclass(frozen=True)
class DirectionalLight:
    direction: Vec3  # unit, surface -> light
    illuminance: Vec3  # RGB, in the capture's colour space


@dataclasses.dataclass(frozen=True)
class PointLight:
    position: Vec3
    intensity: Vec3  # RGB radiant intensity, in the capture's colour space


Light = Union[DirectionalLight, PointLight]


@dataclasses.dataclass(frozen=True)
class ImageEntry:
    file: str  # as written in capture.json
    path: Path  # resolved
    exposure: float
    lights: tuple[Light, ...]


@dataclasses.dataclass(frozen=True)
class CaptureDescription:
    folder: Path
    json_path: Path
    color_space: str  # as written (default lin_ap1)
    camera: Camera
    geometry: Geometry
    mask: Path | None
    images: tuple[ImageEntry, ...]

    @property
    def canonical_color_space(self) -> str:
        return COLOR_SPACES[self.color_space]


_UNIT_TOL = 1e-3
MAX_SIDE = 65536
"""Largest camera.width or camera.height accepted."""
MAX_PIXELS = 1 << 28
"""Largest camera.width x camera.height accepted (a 16K x 16K image)."""


class _Reader:
    """Validation helpers that know the file name for error messages."""

    def __init__(self, file: Path):
        self.file = file

    def error(self, key: str | None, message: str) -> CaptureError:
        return CaptureError(self.file, key, message)

    def obj(self, value, key: str, required: Sequence[str], optional: Sequence[str] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.error(key, f"expected a JSON object, got {_json_type(value)}")
        allowed = list(required) + list(optional)
        for k in value:
            if k not in allowed:
                raise self.error(_join(key, k), f"unknown key; allowed keys here: {', '.join(allowed)}")
        for k in required:
            if k not in value:
                raise self.error(_join(key, k), "missing required key")
        return value

    def number(self, value, key: str, *, minimum: float | None = None, strict_min: bool = False,
               maximum: float | None = None, strict_max: bool = False, what: str = "a finite number") -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"expected {what}, got {value!r}")
        v = float(value)
        if minimum is not None and (v < minimum or (strict_min and v == minimum)):
            raise self.error(key, f"expected {what} {'>' if strict_min else '>='} {minimum:g}, got {v:g}")
        if maximum is not None and (v > maximum or (strict_max and v == maximum)):
            raise self.error(key, f"expected {what} {'<' if strict_max else '<='} {maximum:g}, got {v:g}")
        return v

    def integer(self, value, key: str, minimum: int = 1, maximum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.error(key, f"expected an integer >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"expected an integer <= {maximum}, got {value!r}")
        return int(value)

    def vec3(self, value, key: str, what: str = "3 finite numbers [x, y, z]", minimum: float | None = None) -> Vec3:
        if not isinstance(value, list) or len(value) != 3:
            raise self.error(key, f"expected {what}, got {value!r}")
        return tuple(self.number(c, f"{key}[{i}]", minimum=minimum) for i, c in enumerate(value))  # type: ignore

    def direction(self, value, key: str, what: str) -> Vec3:
        v = np.asarray(self.vec3(value, key))
        length = float(np.linalg.norm(v))
        if length == 0.0:
            raise self.error(key, f"zero vector; expected {what}")
        if abs(length - 1.0) > _UNIT_TOL:
            raise self.error(key, f"length {length:.6g} is not 1 (|length - 1| > {_UNIT_TOL:g}); expected {what}")
        return tuple(float(c) for c in v / length)  # type: ignore

    def axis(self, value, key: str) -> Vec3:
        v = np.asarray(self.vec3(value, key))
        length = float(np.linalg.norm(v))
        if length == 0.0:
            raise self.error(key, "zero vector; expected a non-zero direction")
        return tuple(float(c) for c in v / length)  # type: ignore

    def string(self, value, key: str, what: str = "a string") -> str:
        if not isinstance(value, str) or not value or "\x00" in value:
            raise self.error(key, f"expected {what}, got {value!r}")
        return value

    def choice(self, value, key: str, allowed: Sequence[str]) -> str:
        if not isinstance(value, str) or value not in allowed:
            raise self.error(key, f"unknown value {value!r}; allowed: {', '.join(allowed)}")
        return value


def _join(prefix: str, key: str) -> str:
    return key if not prefix else f"{prefix}.{key}"


def _json_type(value) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), "a number")


def read_capture_description(folder: Union[str, os.PathLike], *, check_images: bool = True) -> CaptureDescription:
    """Read and validate ``folder/capture.json`` (format version 1), or a capture description file of any
    name (its folder is the capture folder). Checks every key, that the referenced files exist and lie
    inside the capture folder once links are resolved (images are not read here). Raises
    :class:`CaptureError`.

    ``check_images=False`` accepts image entries whose files do not exist yet (a *scene* to be
    rendered, see :func:`openpbr_fit.render_capture`)."""
    folder = Path(folder)
    if folder.is_file():
        json_path, folder = folder, folder.parent
    else:
        json_path = folder / "capture.json"
        if not folder.is_dir():
            raise CaptureError(folder, None, "not found (expected a capture folder holding capture.json, or a "
                               "capture description .json)")
        if not json_path.is_file():
            raise CaptureError(json_path, None, "file not found (a capture folder must hold capture.json)")
    r = _Reader(json_path)
    try:
        data = read_json(json_path)
    except JSONProblem as exc:
        raise r.error(None, str(exc)) from None
    except OSError as exc:
        raise r.error(None, f"cannot read it ({exc.strerror or exc})") from None

    top = r.obj(data, "", required=("format", "version", "camera", "geometry", "images"),
                optional=("color_space", "mask"))
    if top["format"] != "openpbr-capture":
        raise r.error("format", f"expected \"openpbr-capture\", got {top['format']!r}")
    version = top["version"]
    if isinstance(version, bool) or not isinstance(version, (int, float)) or version != 1:
        raise r.error("version", f"expected 1 (the only version this reader knows), got {version!r}")
    color_space = top.get("color_space", "lin_ap1")
    canonical_color_space(color_space, file=json_path, key="color_space")

    camera = _camera(r, top["camera"])
    geometry = _geometry(r, top["geometry"], folder, json_path)
    mask = None
    if "mask" in top:
        name = r.string(top["mask"], "mask", "an image path relative to the capture folder")
        mask = _existing(_within(folder, name, r, "mask"), json_path, "mask", "a single-channel mask image")
    images = _images(r, top["images"], folder, json_path, check_images)
    return CaptureDescription(folder, json_path, color_space, camera, geometry, mask, images)


def _camera(r: _Reader, cam) -> Camera:
    """capture.json's ``camera``."""
    if isinstance(cam, dict) and "type" in cam:
        cam_type = r.choice(cam["type"], "camera.type", ("orthographic", "perspective"))
        extra = ("ortho_height",) if cam_type == "orthographic" else ("fov_y_deg",)
    else:
        cam_type, extra = None, ()
    cam = r.obj(cam, "camera", required=("type", "position", "look_at", "up", "width", "height") + extra)
    position = r.vec3(cam["position"], "camera.position")
    look_at = r.vec3(cam["look_at"], "camera.look_at")
    forward = np.subtract(look_at, position)
    if np.linalg.norm(forward) == 0.0:
        raise r.error("camera.look_at", "equals camera.position; expected a point the camera looks at")
    up = r.axis(cam["up"], "camera.up")
    if np.linalg.norm(np.cross(forward / np.linalg.norm(forward), up)) < 1e-6:
        raise r.error("camera.up", "is parallel to look_at - position; expected a direction not along the view")
    width = r.integer(cam["width"], "camera.width", maximum=MAX_SIDE)
    height = r.integer(cam["height"], "camera.height", maximum=MAX_SIDE)
    if width * height > MAX_PIXELS:
        raise r.error("camera", f"{width} x {height} pixels; expected at most {MAX_PIXELS} pixels per image")
    ortho_height = fov = None
    if cam_type == "orthographic":
        ortho_height = r.number(cam["ortho_height"], "camera.ortho_height", minimum=0.0, strict_min=True)
    else:
        fov = r.number(cam["fov_y_deg"], "camera.fov_y_deg", minimum=0.0, strict_min=True, maximum=180.0,
                       strict_max=True, what="a full vertical field of view in degrees")
    return Camera(cam_type, position, look_at, up, width, height, ortho_height, fov)  # type: ignore


def _geometry(r: _Reader, geo, folder: Path, json_path: Path) -> Geometry:
    """capture.json's ``geometry``."""
    if not isinstance(geo, dict):
        raise r.error("geometry", f"expected a JSON object, got {_json_type(geo)}")
    if "type" not in geo:
        raise r.error("geometry.type", "missing required key; allowed: sphere, plane, maps")
    geo_type = r.choice(geo["type"], "geometry.type", ("sphere", "plane", "maps"))
    geometry: Geometry
    if geo_type == "sphere":
        geo = r.obj(geo, "geometry", required=("type", "center", "radius"), optional=("tangent_axis",))
        geometry = SphereGeometry(
            r.vec3(geo["center"], "geometry.center"),
            r.number(geo["radius"], "geometry.radius", minimum=0.0, strict_min=True),
            r.axis(geo.get("tangent_axis", [0.0, 1.0, 0.0]), "geometry.tangent_axis"))
    elif geo_type == "plane":
        geo = r.obj(geo, "geometry", required=("type", "point", "normal", "tangent"))
        normal = r.direction(geo["normal"], "geometry.normal", "a unit normal")
        tangent = r.direction(geo["tangent"], "geometry.tangent", "a unit tangent")
        if abs(float(np.dot(normal, tangent))) > _UNIT_TOL:
            raise r.error("geometry.tangent", f"not perpendicular to geometry.normal (dot = "
                          f"{float(np.dot(normal, tangent)):.4g}); expected a tangent in the plane")
        t = np.asarray(tangent) - np.dot(normal, tangent) * np.asarray(normal)
        t /= np.linalg.norm(t)
        geometry = PlaneGeometry(r.vec3(geo["point"], "geometry.point"), normal, tuple(float(c) for c in t))
    else:
        geo = r.obj(geo, "geometry", required=("type", "position", "normal"), optional=("tangent",))
        paths = {}
        for k in ("position", "normal", "tangent"):
            if k in geo:
                name = r.string(geo[k], f"geometry.{k}", "an image path relative to the capture folder")
                paths[k] = _existing(_within(folder, name, r, f"geometry.{k}"), json_path, f"geometry.{k}",
                                     "a 3-channel float image")
        geometry = MapsGeometry(paths["position"], paths["normal"], paths.get("tangent"))
    return geometry


def _images(r: _Reader, imgs, folder: Path, json_path: Path, check_images: bool) -> tuple[ImageEntry, ...]:
    """capture.json's ``images``, with their lights."""
    if not isinstance(imgs, list) or not imgs:
        raise r.error("images", "expected a non-empty array of images")
    images = []
    for k, entry in enumerate(imgs):
        key = f"images[{k}]"
        entry = r.obj(entry, key, required=("file", "lights"), optional=("exposure",))
        name = r.string(entry["file"], f"{key}.file", "an image path relative to the capture folder")
        path = _within(folder, name, r, f"{key}.file")
        if check_images:
            _existing(path, json_path, f"{key}.file", "an image file")
        exposure = r.number(entry.get("exposure", 1.0), f"{key}.exposure", minimum=0.0, strict_min=True)
        lights_json = entry["lights"]
        if not isinstance(lights_json, list):
            raise r.error(f"{key}.lights", f"expected an array of lights, got {_json_type(lights_json)}")
        lights: list[Light] = []
        for l_idx, lj in enumerate(lights_json):
            lkey = f"{key}.lights[{l_idx}]"
            if not isinstance(lj, dict):
                raise r.error(lkey, f"expected a JSON object, got {_json_type(lj)}")
            if "type" not in lj:
                raise r.error(f"{lkey}.type", "missing required key; allowed: directional, point")
            l_type = r.choice(lj["type"], f"{lkey}.type", ("directional", "point"))
            if l_type == "directional":
                lj = r.obj(lj, lkey, required=("type", "direction", "illuminance"))
                lights.append(DirectionalLight(
                    r.direction(lj["direction"], f"{lkey}.direction", "a unit vector from the surface towards the light"),
                    r.vec3(lj["illuminance"], f"{lkey}.illuminance", "RGB illuminance [r, g, b], each >= 0", minimum=0.0)))
            else:
                lj = r.obj(lj, lkey, required=("type", "position", "intensity"))
                lights.append(PointLight(
                    r.vec3(lj["position"], f"{lkey}.position"),
                    r.vec3(lj["intensity"], f"{lkey}.intensity", "RGB radiant intensity [r, g, b], each >= 0", minimum=0.0)))
        images.append(ImageEntry(name, path, exposure, tuple(lights)))

    return tuple(images)


def _within(folder: Path, name: str, r: _Reader, key: str) -> Path:
    """``folder / name``, where ``name`` is a relative path that stays inside the capture folder once links
    are resolved (the format's image paths are relative to it)."""
    if os.path.isabs(name):
        raise r.error(key, f"{name!r} is an absolute path; expected a path relative to the capture folder")
    path = folder / name
    real, top = os.path.realpath(path), os.path.realpath(folder)
    if not (real == top or real.startswith(top.rstrip(os.sep) + os.sep)):
        raise r.error(key, f"{name!r} points to {real}, outside the capture folder {top}; expected a path "
                      "inside the capture folder")
    return path


def _existing(path: Path, json_path: Path, key: str, what: str) -> Path:
    if not path.is_file():
        raise CaptureError(path, key, f"file not found (named by {json_path.name}); expected {what}")
    return path


# ------------------------------------------------------------------------------------------------
# Images
# ------------------------------------------------------------------------------------------------


def _read_image(path: Path, key: str, width: int, height: int, *, channels: str = "rgb",
                rows: tuple[int, int] | None = None):
    """Read an image with OpenImageIO. Returns (values float64 (R, W, C), clipped bool (R, W), half_step),
    where R is the number of rows read: all H rows, or rows y0 .. y1 - 1 for ``rows=(y0, y1)``.

    channels "rgb": 1 channel is replicated, >= 3 channels use the first three, 2 is an error.
    channels "one": exactly one channel. channels "xyz": at least 3, first three.
    Integer images are scaled to [0, 1]; ``clipped`` marks pixels at the maximum code value of an
    8/16-bit image in any used channel; ``half_step`` is half a code step on that [0, 1] scale (0 for a
    float image).
    """
    import OpenImageIO as oiio

    y0, y1 = _row_range(height, rows)
    inp = _open_image(path, key)
    try:
        spec = inp.spec()
        if spec.width != width or spec.height != height:
            raise CaptureError(path, key, f"image is {spec.width}x{spec.height}; expected {width}x{height} "
                               "(camera.width x camera.height)")
        nch = spec.nchannels
        if channels == "one" and nch != 1:
            raise CaptureError(path, key, f"image has {nch} channels; expected a single-channel image")
        if channels == "rgb" and nch == 2:
            raise CaptureError(path, key, "image has 2 channels; expected 1 (grey) or at least 3 (RGB)")
        if channels == "xyz" and nch < 3:
            raise CaptureError(path, key, f"image has {nch} channels; expected 3 (x, y, z)")
        base = spec.format.basetype
        int_max = {oiio.UINT8: 255, oiio.INT8: 127, oiio.UINT16: 65535, oiio.INT16: 32767}.get(base)
        data = _read_pixels(inp, spec, nch, spec.format if int_max is not None else "float", rows)
        if data is None:
            raise CaptureError(path, key, f"OpenImageIO failed to read the pixels ({inp.geterror().strip()})")
    finally:
        inp.close()
    data = np.asarray(data).reshape(y1 - y0, width, nch)
    if channels == "one":
        data = data[..., :1]
    elif nch >= 3:
        data = data[..., :3]
    else:
        data = np.repeat(data[..., :1], 3, axis=-1)
    if int_max is not None:
        clipped = (data >= int_max).any(axis=-1)
        values = data.astype(np.float64) / int_max
    else:
        clipped = np.zeros(data.shape[:2], dtype=bool)
        values = data.astype(np.float64)
    return values, clipped, (0.5 / int_max if int_max is not None else 0.0)


def _read_pixels(inp, spec, nch: int, fmt, rows: tuple[int, int] | None):
    """Channels 0 .. nch - 1 of an open image's rows (all, or y0 .. y1 - 1 of ``rows``) in ``fmt``, or None
    where OpenImageIO fails. Rows count from the top of the data window. A tiled file is read whole tiles
    at a time (OpenImageIO reads no scanlines from it): the rows of tiles that cover the band, then cut."""
    if rows is None:
        return inp.read_image(0, 0, 0, nch, fmt)
    y0, y1 = rows
    if not spec.tile_width:
        return inp.read_scanlines(0, 0, spec.y + y0, spec.y + y1, spec.z, 0, nch, fmt)
    th = spec.tile_height
    t0, t1 = y0 // th * th, min(-(-y1 // th) * th, spec.height)
    data = inp.read_tiles(0, 0, spec.x, spec.x + spec.width, spec.y + t0, spec.y + t1,
                          spec.z, spec.z + max(spec.depth, 1), 0, nch, fmt)
    if data is None:
        return None
    return np.asarray(data).reshape(t1 - t0, spec.width, nch)[y0 - t0:y1 - t0]


def _row_range(height: int, rows) -> tuple[int, int]:
    """(y0, y1) of a band of image rows y0 .. y1 - 1, or (0, height) for None; ValueError unless ``rows`` is
    two integers with 0 <= y0 < y1 <= height."""
    if rows is None:
        return 0, height
    expected = f"expected (y0, y1), integers with 0 <= y0 < y1 <= {height} (camera.height): image rows y0 .. y1 - 1"
    if not isinstance(rows, (tuple, list)) or len(rows) != 2 or not all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in rows):
        raise ValueError(f"got {rows!r}; {expected}")
    y0, y1 = int(rows[0]), int(rows[1])
    if not 0 <= y0 < y1 <= height:
        raise ValueError(f"got ({y0}, {y1}); {expected}")
    return y0, y1


def _times_matrix(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``v @ m.T`` for vectors v (..., 3) and a matrix m (K, 3), summed in a fixed order for every vector.
    A matrix product (BLAS) rounds a row differently by its place in the array and the array's size; this
    way a pixel's value does not depend on the other pixels, so that a band of rows gives exactly the full
    image's values."""
    return v[..., 0:1] * m[:, 0] + v[..., 1:2] * m[:, 1] + v[..., 2:3] * m[:, 2]


# ------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PixelGeometry:
    """Per-pixel world-space geometry, flattened in row-major order (P = height * width pixels, or the
    pixels of a band of rows: see :func:`compute_geometry`).

    hit (P,): the pixel's centre ray hits the front of the sample; position, normal, tangent,
    bitangent, wo (P, 3): hit point, shading frame (n, t, b = n x t) and the unit direction from
    the hit point towards the camera. Arrays are 0 (normal (0, 0, 1) frame) where hit is False.
    """

    hit: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    bitangent: np.ndarray
    wo: np.ndarray

    def to_local(self, v: np.ndarray) -> np.ndarray:
        """World vectors (P, ..., 3) -> local shading frame (t, b, n) components."""
        t, b, n = (a.reshape(a.shape[:1] + (1,) * (v.ndim - 2) + (3,)) for a in (self.tangent, self.bitangent, self.normal))
        return np.stack([np.sum(v * t, -1), np.sum(v * b, -1), np.sum(v * n, -1)], axis=-1)


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _tangent_from_axis(axis: np.ndarray, n: np.ndarray) -> np.ndarray:
    """normalize(cross(axis, n)); where degenerate (|cross| < 1e-6), a unit vector perpendicular
    to n (normalize(cross(e, n)) with e = x unless n is near x, then y)."""
    c = np.cross(np.broadcast_to(axis, n.shape), n)
    length = np.linalg.norm(c, axis=-1, keepdims=True)
    e = np.where(np.abs(n[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    fallback = _normalize(np.cross(e, n))
    return np.where(length > 1e-6, c / np.where(length > 0, length, 1.0), fallback)


def camera_rays(camera: Camera, rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(origins (P, 3), unit directions (P, 3)) of the pixel-centre rays, row-major, row 0 on top: of every
    row, or of rows y0 .. y1 - 1 for ``rows=(y0, y1)`` (then P = (y1 - y0) * W; ValueError unless
    0 <= y0 < y1 <= H).

    Camera basis: forward f = normalize(look_at - position), right r = normalize(f x up),
    true up u = r x f. Pixel (column i, row j) has offsets sx = i + 0.5 - W/2, sy = H/2 - (j + 0.5)
    in pixel units. Orthographic: origin = position + (sx r + sy u) * ortho_height / H, direction f.
    Perspective: origin = position, direction = normalize(f + (sx r + sy u) * 2 tan(fov_y/2) / H).
    """
    pos = np.asarray(camera.position, dtype=np.float64)
    f = _normalize(np.asarray(camera.look_at, dtype=np.float64) - pos)
    r = _normalize(np.cross(f, np.asarray(camera.up, dtype=np.float64)))
    u = np.cross(r, f)
    w, h = camera.width, camera.height
    y0, y1 = _row_range(h, rows)
    jj, ii = np.meshgrid(np.arange(y0, y1, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    sx = (ii + 0.5 - 0.5 * w).reshape(-1, 1)
    sy = (0.5 * h - (jj + 0.5)).reshape(-1, 1)
    if camera.type == "orthographic":
        s = camera.ortho_height / h
        origins = pos + (sx * r + sy * u) * s
        dirs = np.broadcast_to(f, origins.shape).copy()
    else:
        s = 2.0 * math.tan(math.radians(camera.fov_y_deg) / 2.0) / h
        dirs = _normalize(f + (sx * r + sy * u) * s)
        origins = np.broadcast_to(pos, dirs.shape).copy()
    return origins, dirs


def compute_geometry(camera: Camera, geometry: Geometry, rows: tuple[int, int] | None = None) -> PixelGeometry:
    """Intersect the camera's pixel-centre rays with the sample (see :func:`camera_rays`): at every pixel,
    or at the pixels of image rows y0 .. y1 - 1 for ``rows=(y0, y1)`` (only those rows of the maps are
    read); a pixel's geometry is the same either way.

    sphere: nearest intersection in front of the camera with a discriminant > 0 (rays tangent to
    the sphere, or starting inside it, miss); n = (x - c)/R, t = normalize(cross(tangent_axis, n)).
    plane: hit where the ray meets the plane in front of the camera from the normal's side
    (dot(d, n) < 0); t = the plane's tangent. maps: position / normal / optional tangent images;
    a pixel is unused where the normal is (0, 0, 0) or non-finite, the position non-finite, or the
    normal faces away from the camera (n . wo <= 0); the tangent is Gram-Schmidt-orthogonalised
    against n (default axis (0, 1, 0) as for the sphere where absent or degenerate).
    In every case b = cross(n, t).
    """
    origins, dirs = camera_rays(camera, rows)
    p = origins.shape[0]
    if isinstance(geometry, SphereGeometry):
        c = np.asarray(geometry.center)
        oc = origins - c
        b = np.sum(dirs * oc, -1)
        disc = b * b - (np.sum(oc * oc, -1) - geometry.radius ** 2)
        sq = np.sqrt(np.where(disc > 0, disc, 0.0))
        t_hit = -b - sq
        hit = (disc > 0) & (t_hit > 0)
        x = origins + np.where(hit, t_hit, 0.0)[:, None] * dirs
        n = _normalize(x - c)
        tangent = _tangent_from_axis(np.asarray(geometry.tangent_axis), n)
        wo = -dirs
    elif isinstance(geometry, PlaneGeometry):
        n0 = np.asarray(geometry.normal)
        denom = _times_matrix(dirs, n0[None])[:, 0]
        safe = np.where(denom < 0, denom, -1.0)
        t_hit = _times_matrix(np.asarray(geometry.point) - origins, n0[None])[:, 0] / safe
        hit = (denom < 0) & (t_hit > 0)
        x = origins + np.where(hit, t_hit, 0.0)[:, None] * dirs
        n = np.broadcast_to(n0, (p, 3)).copy()
        tangent = np.broadcast_to(np.asarray(geometry.tangent), (p, 3)).copy()
        wo = -dirs
    elif isinstance(geometry, MapsGeometry):
        w, h = camera.width, camera.height
        pos_img, _, _ = _read_image(geometry.position, "geometry.position", w, h, channels="xyz", rows=rows)
        nrm_img, _, _ = _read_image(geometry.normal, "geometry.normal", w, h, channels="xyz", rows=rows)
        x = pos_img.reshape(p, 3)
        n_raw = nrm_img.reshape(p, 3)
        ok = np.isfinite(x).all(-1) & np.isfinite(n_raw).all(-1) & (np.linalg.norm(
            np.where(np.isfinite(n_raw), n_raw, 0.0), axis=-1) > 0)
        x = np.where(ok[:, None], x, 0.0)
        n = _normalize(np.where(ok[:, None], n_raw, np.array([0.0, 0.0, 1.0])))
        if camera.type == "orthographic":
            wo = -dirs
        else:
            wo = _normalize(np.asarray(camera.position) - x)
        hit = ok & (np.sum(n * wo, -1) > 0)
        default_t = _tangent_from_axis(np.array([0.0, 1.0, 0.0]), n)
        if geometry.tangent is not None:
            tan_img, _, _ = _read_image(geometry.tangent, "geometry.tangent", w, h, channels="xyz", rows=rows)
            t_raw = tan_img.reshape(p, 3)
            t_raw = np.where(np.isfinite(t_raw), t_raw, 0.0)
            t_proj = t_raw - np.sum(t_raw * n, -1, keepdims=True) * n
            length = np.linalg.norm(t_proj, axis=-1, keepdims=True)
            tangent = np.where(length > 1e-6, t_proj / np.where(length > 0, length, 1.0), default_t)
        else:
            tangent = default_t
    else:  # pragma: no cover - the description reader only makes the three kinds
        raise TypeError(f"unknown geometry {geometry!r}")
    unused = ~hit
    x = np.where(unused[:, None], 0.0, x)
    n = np.where(unused[:, None], np.array([0.0, 0.0, 1.0]), n)
    tangent = np.where(unused[:, None], np.array([1.0, 0.0, 0.0]), tangent)
    bitangent = np.cross(n, tangent)
    return PixelGeometry(hit=hit, position=x, normal=n, tangent=tangent, bitangent=bitangent, wo=wo)


def light_at(light: Light, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wi world (P, 3), illuminance on a surface facing the light (P, 3), in the light's colour
    space) at world points. Point light: wi = normalize(p_light - x), E = intensity / d^2 (0 where
    d = 0)."""
    if isinstance(light, DirectionalLight):
        wi = np.broadcast_to(np.asarray(light.direction), position.shape).copy()
        e = np.broadcast_to(np.asarray(light.illuminance), position.shape).copy()
        return wi, e
    d = np.asarray(light.position) - position
    d2 = np.sum(d * d, -1, keepdims=True)
    ok = d2 > 0
    wi = np.where(ok, d / np.sqrt(np.where(ok, d2, 1.0)), np.array([0.0, 0.0, 1.0]))
    e = np.where(ok, np.asarray(light.intensity) / np.where(ok, d2, 1.0), 0.0)
    return wi, e


# ------------------------------------------------------------------------------------------------
# load_capture
# ------------------------------------------------------------------------------------------------


MAX_NEGATIVE_SHARE = 0.5
"""Largest share of negative values accepted in one image or table: noise around a subtracted black level
leaves some below 0; a measurement mostly below 0 has a wrong black level or sign."""


def _negative_values(values: np.ndarray, file, key: str | None, what: str) -> int:
    """The number of negative entries of ``values``; CaptureError where they are more than
    :data:`MAX_NEGATIVE_SHARE` of them."""
    n = int(np.count_nonzero(values < 0))
    if values.size and n > MAX_NEGATIVE_SHARE * values.size:
        raise CaptureError(file, key, f"{n / values.size:.0%} of the {what} are negative; expected measured "
                           "values >= 0 (noise around a black level may leave a small share below 0)")
    return n


def _warn_negative(file, negative: int, total: int, what: str) -> None:
    if negative:
        warnings.warn(f"{file}: {negative / total:.2%} of the {what} are negative (noise around a black "
                      "level?); kept as measured", CaptureWarning, stacklevel=3)


def _open_image(path: Path, key: str):
    """An OpenImageIO ImageInput of ``path`` (to be closed); CaptureError where OpenImageIO cannot read it."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise CaptureError(path, key, f"OpenImageIO cannot read it ({oiio.geterror().strip()}); "
                           "expected an image in a format OpenImageIO reads")
    return inp


def _image_header(path: Path, key: str):
    """(width, height, channels) from an image file's header."""
    inp = _open_image(path, key)
    try:
        spec = inp.spec()
        return spec.width, spec.height, spec.nchannels
    finally:
        inp.close()


def _capture_images(desc: CaptureDescription):
    """(path, key) of every image file a capture reads: the images, the mask and the geometry maps."""
    files = [(e.path, f"images[{k}].file") for k, e in enumerate(desc.images)]
    if desc.mask is not None:
        files.append((desc.mask, "mask"))
    if isinstance(desc.geometry, MapsGeometry):
        files += [(getattr(desc.geometry, k), f"geometry.{k}") for k in ("position", "normal", "tangent")
                  if getattr(desc.geometry, k) is not None]
    return files


def _check_headers(desc: CaptureDescription) -> None:
    """Every image's size against camera.width x camera.height, from the headers alone."""
    w, h = desc.camera.width, desc.camera.height
    for path, key in _capture_images(desc):
        iw, ih, _ = _image_header(path, key)
        if (iw, ih) != (w, h):
            raise CaptureError(path, key, f"image is {iw}x{ih}; expected {w}x{h} (camera.width x camera.height)")


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux's MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def capture_bytes(desc: CaptureDescription, rows: tuple[int, int] | None = None) -> int:
    """An upper estimate of the memory :func:`load_capture` needs: the per-pixel geometry and one image's
    working arrays, and every (pixel, image) sample twice (its parts and their concatenation); for the pixels
    of image rows y0 .. y1 - 1 only with ``rows=(y0, y1)``."""
    y0, y1 = _row_range(desc.camera.height, rows)
    p = desc.camera.width * (y1 - y0)
    n_l = max([1] + [len(e.lights) for e in desc.images])
    per_sample = 8 * (3 + 3 * n_l + 3 * n_l + 1 + 3 + 3) + 4 * (2 + n_l)
    return p * (8 * 3 * 8 + 8 * 3 * 6) + 2 * p * len(desc.images) * per_sample


def _check_memory(desc: CaptureDescription, rows: tuple[int, int] | None = None) -> None:
    need, have = capture_bytes(desc, rows), _available_memory()
    if have is not None and need > have:
        cam = desc.camera
        y0, y1 = _row_range(cam.height, rows)
        band = "" if rows is None else f"rows {y0} .. {y1 - 1} of "
        fewer = "fewer or smaller images" + ("" if rows is None else ", or a smaller band of rows")
        raise CaptureError(desc.json_path, "images", f"{band}{len(desc.images)} images of {cam.width} x {cam.height} "
                           f"pixels need about {need / 2**30:.1f} GiB to load, more than the {have / 2**30:.1f} GiB "
                           f"available; expected {fewer}")


def check_range(samples: "Samples", dtype) -> None:
    """CaptureError where the samples' values or illuminances are too large or too small for ``dtype`` (the
    fit's working precision): their magnitudes must lie within finfo.tiny^0.8 .. finfo.max^0.8 (about
    1e-31 .. 1e30 for float32), which leaves room for the model's peaks and the residuals' squares."""
    fin = np.finfo(np.dtype(dtype))
    lo, hi = float(fin.tiny) ** 0.8, float(fin.max) ** 0.8
    file = samples.meta.path or None
    for key, arr in (("observed", samples.observed), ("illuminance (exposure x light illuminance)",
                                                      samples.illuminance)):
        top = float(np.max(np.abs(np.asarray(arr, dtype=np.float64))))
        if top > hi or 0.0 < top < lo:
            raise CaptureError(file, key, f"values up to {top:.3g} {'overflow' if top > hi else 'underflow'} "
                               f"{np.dtype(dtype).name}; expected magnitudes within {lo:.0e} .. {hi:.0e} (scale the "
                               "exposure or the light intensities, or fit with --dtype float64)")


def _pixel_values(values: np.ndarray, half_step: float, space: str, m: np.ndarray):
    """(linear values, ACEScg values, their rounding bound in ACEScg) of used pixels' (P, 3) values: decoded for
    ``srgb_texture``, and the code values' rounding decoded at each value and carried through the matrix by its
    absolute values (see the module docstring)."""
    lin = srgb_eotf(values) if space == "srgb_texture" else values
    obs = _times_matrix(lin, m)
    if half_step <= 0:
        return lin, obs, np.zeros_like(obs)
    lo, hi = np.clip(values - half_step, 0.0, None), values + half_step
    if space == "srgb_texture":
        lo, hi = srgb_eotf(lo), srgb_eotf(hi)
    return lin, obs, _times_matrix(np.maximum(hi - lin, lin - lo), np.abs(m))


def _lights(desc: CaptureDescription, k: int, geom: PixelGeometry, idx: np.ndarray, n_l: int, m: np.ndarray):
    """(wi (Q, L, 3), illuminance (Q, L, 3), light index (Q, L)) of image k's lights at the used pixels ``idx``:
    local directions, and exposure x illuminance in ACEScg where the light is above the horizon (0 elsewhere and
    for padding; padding's wi is the normal and its index -1)."""
    entry, q = desc.images[k], idx.size
    wi = np.zeros((q, n_l, 3))
    wi[..., 2] = 1.0
    ill = np.zeros((q, n_l, 3))
    lig = np.full((q, n_l), -1, dtype=np.int32)
    x = geom.position[idx]
    frame = PixelGeometry(geom.hit[idx], x, geom.normal[idx], geom.tangent[idx], geom.bitangent[idx], geom.wo[idx])
    for l_idx, light in enumerate(entry.lights):
        wi_world, e = light_at(light, x)
        wi_l = frame.to_local(wi_world)
        e_acescg = _times_matrix(e, m) * entry.exposure
        if not np.isfinite(e_acescg).all():
            raise CaptureError(desc.json_path, f"images[{k}].lights[{l_idx}]", "exposure x illuminance "
                               "overflows a float64; expected a product below 1e300")
        wi[:, l_idx] = wi_l
        ill[:, l_idx] = np.where((wi_l[:, 2] > 0)[:, None], e_acescg, 0.0)
        lig[:, l_idx] = l_idx
    return wi, ill, lig


NO_LIGHT = ("no light reaches the visible surface: at every used pixel every light is below the horizon (n . wi <= 0) "
            "or has zero illuminance; expected light directions from the surface towards the light that face the "
            "camera side")
NO_SIGNAL = ("no lit pixel has a positive value (the images are black or negative where the lights reach the "
             "sample); expected a measurement")


def load_capture(folder: Union[str, os.PathLike], rows: tuple[int, int] | None = None) -> Samples:
    """Read a capture folder into :class:`Samples` (see the module docstring for the layout).

    Per image k and pixel: drop (and count) pixels whose ray misses, masked pixels (mask value 0),
    pixels with a non-finite channel and clipped pixels (8/16-bit image at its maximum code value
    in some channel). Pixel values are decoded (``srgb_texture``) and converted to ACEScg, and so
    are the light colours. Raises :class:`CaptureError` on any invalid input, including a capture
    where no light reaches any used pixel.

    ``rows=(y0, y1)`` (0 <= y0 < y1 <= camera.height) reads only image rows y0 .. y1 - 1: the samples
    are the full load's samples at those pixels (same order, global ``pixel`` indices, full-size
    ``meta``), the drop counts are the band's, and a band with no usable or lit pixel gives zero
    samples (the whole capture's checks and warnings are left out; see the module docstring).
    """
    desc = read_capture_description(folder)
    cam = desc.camera
    w, h = cam.width, cam.height
    try:
        y0, y1 = _row_range(h, rows)
    except ValueError as exc:
        raise CaptureError(desc.json_path, "rows", str(exc)) from None
    whole = rows is None  # else a band: only the band's rows are read
    band = None if whole else (y0, y1)
    space = desc.canonical_color_space
    m = rgb_to_acescg_matrix(space)
    _check_headers(desc)  # every image's size, before any per-pixel array is built
    _check_memory(desc, band)
    geom = compute_geometry(cam, desc.geometry, band)
    p = w * (y1 - y0)

    mask_ok = np.ones(p, dtype=bool)
    if desc.mask is not None:
        mvals, _, _ = _read_image(desc.mask, "mask", w, h, channels="one", rows=band)
        mvals = mvals.reshape(p)
        if not np.isfinite(mvals).all():
            raise CaptureError(desc.mask, "mask", "mask has non-finite values; expected 0 (ignore) or non-zero (use)")
        mask_ok = mvals != 0

    n_l = max([1] + [len(e.lights) for e in desc.images])
    wo_local = geom.to_local(geom.wo)
    # per-light local directions and illuminance at every pixel (independent of the image data)
    counts = dict(miss=0, masked=0, nonfinite=0, clipped=0)
    parts: dict[str, list] = {k: [] for k in ("wo", "wi", "ill", "exp", "obs", "pix", "img", "lig", "qua")}
    any_lit = any_signal = False
    negative = values_used = 0
    unlit_images: list[int] = []
    for k, entry in enumerate(desc.images):
        key = f"images[{k}].file"
        values, clipped, half_step = _read_image(entry.path, key, w, h, channels="rgb", rows=band)
        values = values.reshape(p, 3)
        clipped = clipped.reshape(p)
        finite = np.isfinite(values).all(-1)
        if whole and not finite.any():
            raise CaptureError(entry.path, key, "every pixel is NaN or infinite; expected finite pixel values")
        drop_miss = ~geom.hit
        drop_mask = ~drop_miss & ~mask_ok
        drop_nonfinite = ~drop_miss & ~drop_mask & ~finite
        drop_clip = ~drop_miss & ~drop_mask & ~drop_nonfinite & clipped
        keep = ~(drop_miss | drop_mask | drop_nonfinite | drop_clip)
        counts["miss"] += int(drop_miss.sum())
        counts["masked"] += int(drop_mask.sum())
        counts["nonfinite"] += int(drop_nonfinite.sum())
        counts["clipped"] += int(drop_clip.sum())
        idx = np.flatnonzero(keep)
        q = idx.size
        if whole:  # (a band's share of negative values is not the image's)
            negative += _negative_values(values[idx], entry.path, key, "used pixel values")
            values_used += values[idx].size
        lin, obs, quantum = _pixel_values(values[idx], half_step, space, m)
        wi, ill, lig = _lights(desc, k, geom, idx, n_l, m)
        image_lit = bool((ill > 0).any())
        if entry.lights and q > 0 and not image_lit:
            unlit_images.append(k)
        any_lit = any_lit or image_lit
        any_signal = any_signal or bool(((lin > 0).any(-1) & (ill > 0).any(axis=(1, 2))).any())
        parts["wo"].append(wo_local[idx])
        parts["wi"].append(wi)
        parts["ill"].append(ill)
        parts["exp"].append(np.full(q, entry.exposure))
        parts["obs"].append(obs)
        parts["qua"].append(quantum)
        parts["pix"].append((idx + y0 * w).astype(np.int32))  # flat index in the full image
        parts["img"].append(np.full(q, k, dtype=np.int32))
        parts["lig"].append(lig)

    total = sum(a.shape[0] for a in parts["wo"])
    if whole:  # the whole capture's checks: a band may legitimately hold no usable or lit pixel
        if total == 0:
            raise CaptureError(desc.json_path, "geometry", f"no usable pixel: dropped {counts} (miss = the camera "
                               "rays miss the sample or hit it from behind); expected the sample in view")
        if not any_lit:
            raise CaptureError(desc.json_path, "images", NO_LIGHT)
        if not any_signal:
            raise CaptureError(desc.json_path, "images", NO_SIGNAL)
        for k in unlit_images:
            warnings.warn(f"{desc.json_path}: images[{k}]: no light of this image reaches a used pixel "
                          "(all below the horizon or zero); light directions point from the surface "
                          "towards the light", CaptureWarning, stacklevel=2)
        _warn_negative(desc.folder, negative, values_used, "used pixel values")
    cat = {k: np.concatenate(v, axis=0) for k, v in parts.items()}
    wo_l = cat["wo"]
    # renormalise (numerical hygiene; the frames are orthonormal)
    wo_l = wo_l / np.linalg.norm(wo_l, axis=-1, keepdims=True)
    meta = SamplesMeta(source="capture", path=str(desc.folder), color_space=desc.color_space,
                       files=tuple(e.file for e in desc.images), width=w, height=h,
                       lights_per_image=tuple(len(e.lights) for e in desc.images))
    return Samples(wo=wo_l, wi=cat["wi"], illuminance=cat["ill"], exposure=cat["exp"], observed=cat["obs"],
                   pixel=cat["pix"], image=cat["img"], light=cat["lig"], quantum=cat["qua"],
                   dropped=DropCounts(**counts), meta=meta)


# ------------------------------------------------------------------------------------------------
# MERL
# ------------------------------------------------------------------------------------------------

#: (theta_h, theta_d, phi_d) bin counts of every MERL file
MERL_SHAPE = (90, 90, 180)
#: per-channel factors from stored doubles to BRDF values (1/sr), as published with the database
MERL_SCALE = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)


def merl_bin_directions(theta_h_idx=None, theta_d_idx=None, phi_d_idx=None):
    """Directions (wo, wi) (..., 3) at the centres of MERL bins, and their flat indices.

    Parametrisation (Rusinkiewicz half/difference angles, Matusik et al. 2003): a direction pair
    has half vector h (theta_h, phi_h = 0 here: isotropic) and difference vector d = wi expressed in
    the frame of h (theta_d, phi_d). Bins: theta_h index i = floor(sqrt(theta_h / (pi/2)) * 90)
    (so the bin centre is theta_h = ((i + 0.5)/90)^2 * pi/2), theta_d index j = floor(theta_d /
    (pi/2) * 90) (centre (j + 0.5) deg), phi_d index k = floor(phi_d / pi * 180) for phi_d in
    [0, pi) (centre (k + 0.5) deg; phi_d and phi_d + pi are the same by reciprocity).
    Flat index = (i * 90 + j) * 180 + k. wi = R_y(theta_h) d, wo = R_y(theta_h) (-d_x, -d_y, d_z).
    Arguments: 1-D index arrays (default: all); outputs have shape (I, J, K, 3) and (I, J, K).
    """
    i = np.arange(MERL_SHAPE[0]) if theta_h_idx is None else np.asarray(theta_h_idx).reshape(-1)
    j = np.arange(MERL_SHAPE[1]) if theta_d_idx is None else np.asarray(theta_d_idx).reshape(-1)
    k = np.arange(MERL_SHAPE[2]) if phi_d_idx is None else np.asarray(phi_d_idx).reshape(-1)
    ii, jj, kk = i[:, None, None], j[None, :, None], k[None, None, :]
    th = ((ii + 0.5) / MERL_SHAPE[0]) ** 2 * (np.pi / 2)
    td = (jj + 0.5) / MERL_SHAPE[1] * (np.pi / 2)
    pd = (kk + 0.5) / MERL_SHAPE[2] * np.pi
    dx, dy, dz = np.sin(td) * np.cos(pd), np.sin(td) * np.sin(pd), np.cos(td)
    ch, sh = np.cos(th), np.sin(th)
    shape = (ii.size, jj.size, kk.size, 3)
    wi = np.empty(shape)
    wo = np.empty(shape)
    # rotation about y by theta_h (h = (sin th, 0, cos th)); wo is d mirrored about h
    wi[..., 0] = ch * dx + sh * dz
    wi[..., 1] = dy
    wi[..., 2] = ch * dz - sh * dx
    wo[..., 0] = sh * dz - ch * dx
    wo[..., 1] = -dy
    wo[..., 2] = ch * dz + sh * dx
    flat = (ii * MERL_SHAPE[1] + jj) * MERL_SHAPE[2] + kk
    return wo, wi, flat


def write_merl(path: Union[str, os.PathLike], brdf: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
    """Write a MERL .binary file (always the full 90 x 90 x 180 shape) from ``brdf(wo, wi) -> (N, 3)``
    BRDF values f in 1/sr (no cosine), evaluated at the bin centres of :func:`merl_bin_directions`.
    Bins with a direction below the horizon or a non-finite value are written as -1 (unmeasured).
    Values are stored divided by :data:`MERL_SCALE`, channel blocks R, G, B, little-endian."""
    wo, wi, _ = merl_bin_directions()
    wo = wo.reshape(-1, 3)
    wi = wi.reshape(-1, 3)
    f = np.asarray(brdf(wo, wi), dtype=np.float64).reshape(-1, 3)
    bad = (wo[:, 2] <= 0) | (wi[:, 2] <= 0) | ~np.isfinite(f).all(-1)
    raw = np.where(bad[:, None], -1.0, f / np.asarray(MERL_SCALE))
    with open(path, "wb") as fh:
        fh.write(np.asarray(MERL_SHAPE, dtype="<i4").tobytes())
        fh.write(np.ascontiguousarray(raw.T, dtype="<f8").tobytes())


def load_merl(path: Union[str, os.PathLike], *, step: int | Sequence[int] = 1, color_space: str = "lin_rec709",
              max_samples: int | None = None, seed: int = 0) -> Samples:
    """Read a MERL isotropic BRDF (.binary) into samples with unit illuminance, i.e.
    ``observed = f(wo, wi) * cos theta_i`` at the bin centres (see :func:`merl_bin_directions`).

    Bins used: every ``step``-th bin along (theta_h, theta_d, phi_d) (an int applies to all three),
    minus bins with a direction at or below the horizon (counted as ``below_horizon``), bins with a
    negative value in any channel (unmeasured; ``invalid``) and non-finite ones (``nonfinite``).
    ``max_samples`` then keeps a reproducible random subset. ``pixel`` holds the flat bin index.
    ``color_space`` is the space of the stored RGB (MERL's camera RGB is usually taken as linear
    Rec.709, the default); values are converted to ACEScg.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(path, None, "file not found; expected a MERL .binary BRDF file")
    space = canonical_color_space(color_space, file=path, key="color_space")
    if space == "srgb_texture":
        raise CaptureError(path, "color_space", "MERL values are linear: use lin_rec709 or lin_ap1")
    steps = (step,) * 3 if isinstance(step, int) else tuple(int(s) for s in step)
    if len(steps) != 3 or any(s < 1 for s in steps):
        raise ValueError(f"step must be a positive int or 3 positive ints, got {step!r}")
    size = path.stat().st_size
    if size < 12:
        raise CaptureError(path, "header", f"file has {size} bytes; expected a 12-byte header (int32 theta_h, "
                           "theta_d, phi_d bin counts) and 3 x 90 x 90 x 180 float64 values")
    with open(path, "rb") as fh:
        header = np.frombuffer(fh.read(12), dtype="<i4")
        if header.size != 3 or tuple(int(x) for x in header) != MERL_SHAPE:
            raise CaptureError(path, "header", f"dimensions {tuple(int(x) for x in header)}; expected "
                               f"{MERL_SHAPE} (int32 theta_h, theta_d, phi_d bin counts of a MERL file)")
        n = int(np.prod(MERL_SHAPE))
        if size != 12 + 3 * n * 8:
            raise CaptureError(path, None, f"file has {size} bytes; expected {12 + 3 * n * 8} "
                               "(12-byte header + 3 x 90 x 90 x 180 float64 values)")
        raw = np.frombuffer(fh.read(), dtype="<f8").reshape(3, *MERL_SHAPE)
    sel = tuple(np.arange(0, MERL_SHAPE[a], steps[a]) for a in range(3))
    vals = raw[:, sel[0][:, None, None], sel[1][None, :, None], sel[2][None, None, :]]
    wo, wi, flat = merl_bin_directions(*sel)
    vals = np.moveaxis(vals, 0, -1).reshape(-1, 3) * np.asarray(MERL_SCALE)
    wo, wi, flat = wo.reshape(-1, 3), wi.reshape(-1, 3), flat.reshape(-1)
    below = (wo[:, 2] <= 0) | (wi[:, 2] <= 0)
    nonfinite = ~below & ~np.isfinite(vals).all(-1)
    invalid = ~below & ~nonfinite & (np.where(np.isfinite(vals), vals, 0.0) < 0).any(-1)
    keep = ~(below | nonfinite | invalid)
    if not keep.any():
        raise CaptureError(path, None, "no valid bin (all negative, non-finite or below the horizon)")
    obs = vals[keep] * wi[keep, 2:3]
    dropped = DropCounts(nonfinite=int(nonfinite.sum()), below_horizon=int(below.sum()), invalid=int(invalid.sum()))
    meta = SamplesMeta(source="merl", path=str(path), color_space=color_space)
    samples = Samples.from_arrays(wo[keep], wi[keep], obs, color_space=color_space, pixel=flat[keep],
                                  dropped=dropped, meta=meta)
    if max_samples is not None:
        samples = samples.subsample(max_samples, seed)
    return samples


# ------------------------------------------------------------------------------------------------
# Tables
# ------------------------------------------------------------------------------------------------

TABLE_CSV_HEADER = ("wi_x", "wi_y", "wi_z", "wo_x", "wo_y", "wo_z", "r", "g", "b")
_NPZ_KEYS = ("wi", "wo", "value", "color_space")


def load_table(path: Union[str, os.PathLike], *, color_space: str | None = None) -> Samples:
    """Read gonioreflectometer samples: ``observed = value = f * |cos theta_i|`` with unit illuminance.

    ``.npz``: arrays ``wi`` (N, 3), ``wo`` (N, 3), ``value`` (N, 3) and optionally ``color_space`` (a
    string); no other arrays. ``.csv``: header ``wi_x,wi_y,wi_z,wo_x,wo_y,wo_z,r,g,b`` then N rows of
    numbers (lines starting with ``#`` are comments). Directions are local-frame unit vectors
    (|length - 1| <= 1e-3, renormalised); all numbers finite. ``color_space`` (argument) overrides
    the file's (default ``lin_ap1``); values are converted to ACEScg.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(path, None, "file not found; expected a .npz or .csv sample table")
    suffix = path.suffix.lower()
    file_space = None
    if suffix == ".npz":
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
            raise CaptureError(path, None, f"not a readable .npz file ({exc})") from None
        with z:
            for k in z.files:
                if k not in _NPZ_KEYS:
                    raise CaptureError(path, k, f"unknown array; allowed: {', '.join(_NPZ_KEYS)}")
            arrays = {}
            for k in ("wi", "wo", "value"):
                if k not in z.files:
                    raise CaptureError(path, k, "missing required array (N, 3)")
                try:
                    a = z[k]
                except ValueError as exc:  # an object array (pickled Python objects) is not read
                    raise CaptureError(path, k, f"cannot be read without unpickling Python objects ({exc}); "
                                       "expected a numeric array of shape (N, 3)") from None
                if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
                    raise CaptureError(path, k, f"expected a numeric array of shape (N, 3), got {a.dtype} {a.shape}")
                arrays[k] = a.astype(np.float64)
            if "color_space" in z.files:
                try:
                    cs = z["color_space"]
                except ValueError:
                    cs = np.asarray(None, dtype=object)  # an object array: refused just below
                if cs.ndim != 0 or cs.dtype.kind not in "US":
                    raise CaptureError(path, "color_space", "expected a 0-d string array")
                file_space = str(cs)
        n = {k: a.shape[0] for k, a in arrays.items()}
        if len(set(n.values())) != 1 or n["wi"] == 0:
            raise CaptureError(path, "value", f"arrays wi, wo, value must have the same N > 0 rows, got {n}")
        wi, wo, value = arrays["wi"], arrays["wo"], arrays["value"]
        cols = {"wi": "wi", "wo": "wo", "value": "value"}
    elif suffix == ".csv":
        wi, wo, value = _read_csv(path)
        cols = {"wi": "wi_x,wi_y,wi_z", "wo": "wo_x,wo_y,wo_z", "value": "r,g,b"}
    else:
        raise CaptureError(path, None, "unknown table type; expected .npz or .csv")
    for key, arr in (("wi", wi), ("wo", wo), ("value", value)):
        bad = ~np.isfinite(arr)
        if bad.any():
            row, col = (int(c) for c in np.argwhere(bad)[0])
            raise CaptureError(path, cols[key].split(",")[col] if "," in cols[key] else f"{key}[:, {col}]",
                               f"{int(bad.any(-1).sum())} non-finite rows (first: data row {row}); expected finite numbers")
    for key, arr in (("wi", wi), ("wo", wo)):
        _check_unit_rows(arr, path, cols[key], _UNIT_TOL)
    space = color_space if color_space is not None else (file_space or "lin_ap1")
    canonical_color_space(space, file=path, key="color_space")
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    if below.all():
        raise CaptureError(path, cols["wi"], f"all {len(below)} rows have wi or wo at or below the horizon "
                           "(z <= 0); expected reflection directions in the local frame n = +z")
    if below.any():
        warnings.warn(f"{path}: {int(below.sum())} of {len(below)} rows have wi or wo at or below the horizon "
                      "(z <= 0); dropped (the fit models reflection)", CaptureWarning, stacklevel=2)
        wi, wo, value = wi[~below], wo[~below], value[~below]
    meta = SamplesMeta(source="table", path=str(path), color_space=space)
    return Samples.from_arrays(wo, wi, value, color_space=space, meta=meta,
                               dropped=DropCounts(below_horizon=int(below.sum())))


def _read_csv(path: Path):
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise CaptureError(path, f"line {line}", f"not UTF-8 text (byte {exc.start}: "
                           f"{data[exc.start:exc.start + 1]!r}); expected a UTF-8 (or ASCII) CSV file") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = [(no, ln) for no, ln in enumerate(text.splitlines(), start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise CaptureError(path, None, f"empty table; expected the header {','.join(TABLE_CSV_HEADER)}")
    header = [h.strip() for h in next(csv.reader([lines[0][1]]))]
    if tuple(header) != TABLE_CSV_HEADER:
        raise CaptureError(path, "header", f"got {','.join(header)}; expected {','.join(TABLE_CSV_HEADER)}")
    rows = lines[1:]
    if not rows:
        raise CaptureError(path, None, "no data rows after the header")
    data = np.empty((len(rows), 9))
    for r_idx, (no, ln) in enumerate(rows):
        fields = next(csv.reader([ln]))
        if len(fields) != 9:
            raise CaptureError(path, f"line {no}", f"{len(fields)} fields; expected 9 ({','.join(TABLE_CSV_HEADER)})")
        for c, field in enumerate(fields):
            try:
                data[r_idx, c] = float(field)
            except ValueError:
                raise CaptureError(path, f"line {no}, column {TABLE_CSV_HEADER[c]}",
                                   f"{field!r} is not a number") from None
    return data[:, 0:3], data[:, 3:6], data[:, 6:9]


def write_table(path: Union[str, os.PathLike], wo, wi, value, *, color_space: str | None = None) -> None:
    """Write a table (.npz or .csv) that :func:`load_table` reads (CSV: no colour space stored)."""
    path = Path(path)
    wo, wi, value = (np.asarray(a, dtype=np.float64) for a in (wo, wi, value))
    if path.suffix.lower() == ".npz":
        extra = {} if color_space is None else {"color_space": np.asarray(color_space)}
        np.savez(path, wi=wi, wo=wo, value=value, **extra)
    else:
        buf = io.StringIO()
        buf.write(",".join(TABLE_CSV_HEADER) + "\n")
        np.savetxt(buf, np.concatenate([wi, wo, value], axis=1), delimiter=",", fmt="%.17g")
        path.write_text(buf.getvalue(), encoding="utf-8")


# ------------------------------------------------------------------------------------------------
# Dispatch
# ------------------------------------------------------------------------------------------------


def input_files(path: Union[str, os.PathLike]) -> list[Path]:
    """The files :func:`load_samples` reads for ``path`` (a capture's description, images, mask and maps, or
    the table or MERL file itself); a capture's description is read and checked here."""
    path = Path(path)
    if path.is_dir() or path.name == "capture.json":
        desc = read_capture_description(path)
        return [desc.folder, desc.json_path] + [p for p, _ in _capture_images(desc)]
    return [path]


def load_samples(path: Union[str, os.PathLike], **kwargs) -> Samples:
    """Folder with capture.json (or the capture.json itself) -> :func:`load_capture`; ``.binary`` ->
    :func:`load_merl`; ``.npz`` / ``.csv`` -> :func:`load_table`. kwargs go to the reader."""
    path = Path(path)
    if path.is_dir():
        if not (path / "capture.json").is_file():
            raise CaptureError(path / "capture.json", None, "file not found; a folder of samples must be a "
                               "capture folder holding capture.json")
        return load_capture(path, **kwargs)
    if path.name == "capture.json":
        return load_capture(path.parent, **kwargs)
    suffix = path.suffix.lower()
    if suffix == ".binary":
        return load_merl(path, **kwargs)
    if suffix in (".npz", ".csv"):
        return load_table(path, **kwargs)
    if not path.exists():
        raise CaptureError(path, None, "file not found")
    raise CaptureError(path, None, "unknown sample source; expected a capture folder, a MERL .binary, or a "
                       ".npz / .csv table")
