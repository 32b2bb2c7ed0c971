"""openpbr-fit: recover OpenPBR Surface 1.1 material parameters from captures and measured BRDF samples.

Public API (everything else lives in private ``_`` modules):

* :data:`PARAMETERS`, :class:`ParameterSpec`, :func:`defaults` — the parameter table.
* :func:`disabled` — the specification's disable logic (what a UI may grey out); :func:`irrelevant` — that and the
  fitter's own rules (what the fitter freezes and the BSDF leaves out).
* :class:`Partition`, :func:`to_constrained`, :func:`to_unconstrained` — reparameterisation.
* :class:`Material` — material values, JSON and MaterialX I/O.
* :func:`evaluate_bsdf`, :func:`evaluate_emission`, :class:`Structure`, :func:`structure_of` — the BSDF;
  ``MASKINGS`` — its masking forms.
* :func:`load_capture`, :func:`load_merl`, :func:`load_table`, :func:`load_samples`, :class:`Samples` — data.
* :func:`render_capture`, :func:`write_capture` — synthetic captures from a material.
* :func:`fit`, :class:`FitResult`, :class:`FitConfig` — the fitter and its settings; :mod:`openpbr_fit.fitting`
  — its stages, for experiments; :func:`compiler_options` — the XLA options it compiles with (pass them to
  ``jax.jit(..., compiler_options=...)`` to compile the BSDF as the fitter does).
* :func:`predicted` — the measurement model (samples and a BSDF -> predicted values).
* :func:`fit_maps`, :class:`MapsResult`, :class:`MapsConfig` — spatially varying fits (texture maps from a
  capture); :class:`MaterialMaps`, :func:`load_material` — a material with maps, and reading either kind.
"""

from ._aot import compiler_options
from ._bsdf import MASKINGS, Structure, evaluate_bsdf, evaluate_emission, full_structure, structure_of
from ._capture import (
    CaptureError,
    CaptureWarning,
    Samples,
    load_capture,
    load_merl,
    load_samples,
    load_table,
    read_capture_description,
    write_merl,
    write_table,
)
from ._cache import CacheWarning, enable_compilation_cache
from ._disable import RULES, disabled, irrelevant
from ._errors import MaterialFileError, ParameterError
from ._outputs import OutputError
from . import fitting
from ._fit import FitConfig, FitResult, fit
from ._model import predicted
from ._maps import MaterialMaps, load_material
from ._material import Material, MaterialWarning, validate_mtlx_string
from ._parameters import MATERIAL_PARAMETERS, NUMERIC_PARAMETERS, PARAMETERS, ParameterSpec, defaults
from ._render import render_capture, write_capture
from ._reparam import Partition, to_constrained, to_unconstrained
from ._solvers import SOLVERS, NormalLevenbergMarquardt
from ._spatial import MapsConfig, MapsResult, fit_maps

__version__ = "0.1.0"

__all__ = [
    "PARAMETERS", "MATERIAL_PARAMETERS", "NUMERIC_PARAMETERS", "ParameterSpec", "defaults",
    "disabled", "irrelevant", "RULES",
    "Partition", "to_constrained", "to_unconstrained",
    "Material", "MaterialWarning", "MaterialFileError", "ParameterError", "validate_mtlx_string",
    "Structure", "structure_of", "full_structure", "evaluate_bsdf", "evaluate_emission", "MASKINGS", "predicted",
    "Samples", "CaptureError", "CaptureWarning", "load_capture", "load_merl", "load_table", "load_samples",
    "read_capture_description", "write_merl", "write_table",
    "render_capture", "write_capture",
    "fit", "FitResult", "FitConfig", "fitting", "compiler_options", "SOLVERS", "NormalLevenbergMarquardt", "enable_compilation_cache",
    "CacheWarning", "OutputError",
    "fit_maps", "MapsResult", "MapsConfig", "MaterialMaps", "load_material",
]
