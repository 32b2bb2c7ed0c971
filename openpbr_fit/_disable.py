"""Which parameters the current values make irrelevant.

Two functions, for two uses:

* :func:`disabled` is exactly the specification's recommended logic for which controls a UI may disable (the
  parameter reference's pseudocode, ``disable_rules.md``): a layer's inputs without the layer, but never a
  layer's own weight, so that an artist can switch the layer on.
* :func:`irrelevant` adds the fitter's own rules (:data:`RULES`), which freeze every parameter in whose direction
  the cost cannot change, so that the solver never sees one: zero roughness makes its anisotropy irrelevant, zero
  luminance the emission colour, zero ``transmission_depth`` the volume's scattering, zero dispersion scale the
  Abbe number, zero film thickness the film's IOR, zero opacity everything; a fully metallic base leaves nothing
  of the dielectric's transmission and subsurface (their weights included), a fully translucent one nothing of
  the subsurface and diffuse; thin-walled mode has no interior medium (spec "Thin-walled mode").  The BSDF's
  specialisation (:func:`openpbr_fit.structure_of`) uses it too: a lobe it removes is absent from the trace.

A prefix rule disables every parameter whose identifier starts with one of its prefixes, except those it skips.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence, Tuple, Union

from ._parameters import PARAMETERS

__all__ = ["disabled", "irrelevant", "by_rules", "RULES", "Rule"]

ALL = ("",)  # the empty prefix matches every identifier


def _full(values: Mapping[str, Any] | None) -> dict:
    full = {name: spec.default for name, spec in PARAMETERS.items()}
    if values:
        unknown = [k for k in values if k not in PARAMETERS]
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(sorted(unknown))}; see `openpbr-fit params`")
        full.update(values)
    return full


def _matching(prefixes: Union[str, Sequence[str]], skip: Union[str, Sequence[str]] = ()) -> set:
    """The identifiers that start with one of ``prefixes``, except those that start with one of ``skip`` (the
    pseudocode's ``disable(P, skip)``)."""
    prefixes = (prefixes,) if isinstance(prefixes, str) else tuple(prefixes)
    skip = (skip,) if isinstance(skip, str) else tuple(skip)
    return {name for name in PARAMETERS
            if any(name.startswith(p) for p in prefixes) and not any(name.startswith(s) for s in skip)}


def disabled(values: Mapping[str, Any] | None = None) -> frozenset:
    """The identifiers a UI may disable at ``values``: the specification's recommended logic, line for line
    (OpenPBR parameter reference, "UI"; see the module).

    ``values`` may be partial: missing entries take the specification defaults.  Only the scalar (float /
    boolean) inputs are read; they must be concrete numbers.
    """
    p = _full(values)
    out: set = set()

    def disable(prefixes, skip=()):
        out.update(_matching(prefixes, skip))

    has_fuzz = float(p["fuzz_weight"]) > 0.0
    has_coat = float(p["coat_weight"]) > 0.0
    has_metal = float(p["base_metalness"]) > 0.0
    has_dielectric = float(p["base_metalness"]) < 1.0
    has_dielectric_transp = has_dielectric and float(p["transmission_weight"]) > 0.0
    has_dielectric_opaque = has_dielectric and float(p["transmission_weight"]) < 1.0
    has_subsurface = has_dielectric_opaque and float(p["subsurface_weight"]) > 0.0
    has_diffuse = has_dielectric_opaque and float(p["subsurface_weight"]) < 1.0
    if not has_fuzz:
        disable("fuzz", skip="fuzz_weight")
    if not has_coat:
        disable("coat", skip="coat_weight")
        disable("geometry_coat_tangent")
    if not has_dielectric:
        disable("specular_ior")
    if not has_dielectric_transp:
        disable("transmission", skip="transmission_weight")
    if not has_diffuse and not has_metal:
        disable(["base_weight", "base_color"])
    if not has_subsurface:
        disable("subsurface", skip="subsurface_weight")
    if not has_diffuse:
        disable("base_diffuse_roughness")
    if float(p["specular_weight"]) == 0:
        disable("specular", skip="specular_weight")
    if float(p["thin_film_weight"]) == 0:
        disable("thin_film", skip="thin_film_weight")
    if bool(p["geometry_thin_walled"]):  # the medium is infinitesimally thin: its mean free path is irrelevant
        disable("transmission", skip=["transmission_weight", "transmission_color"])
        disable("subsurface_radius")  # (also subsurface_radius_scale)
    return frozenset(out)


@dataclass(frozen=True)
class Rule:
    """One of the fitter's rules: when every (identifier, value) of ``when`` holds, the identifiers starting
    with ``prefixes`` (but not those in ``skip``) are irrelevant."""

    when: Tuple[Tuple[str, Any], ...]
    prefixes: Tuple[str, ...]
    skip: Tuple[str, ...] = ()

    def fires(self, values: Mapping[str, Any]) -> bool:
        return all(_equals(values[name], target) for name, target in self.when)

    def targets(self) -> frozenset:
        return frozenset(
            name for name in PARAMETERS
            if any(name.startswith(p) for p in self.prefixes) and name not in self.skip
        )


def _equals(value, target) -> bool:
    if isinstance(target, bool):
        return bool(value) is target
    return float(value) == float(target)


RULES: Tuple[Rule, ...] = (
    Rule((("geometry_opacity", 0.0),), ALL, skip=("geometry_opacity",)),
    Rule((("base_weight", 0.0),), ("base_color", "base_diffuse_roughness")),
    Rule((("base_metalness", 1.0),), ("base_diffuse_roughness", "specular_ior", "transmission_", "subsurface_")),
    Rule((("specular_weight", 0.0),), ("specular_",), skip=("specular_weight",)),
    Rule((("specular_roughness", 0.0),), ("specular_roughness_anisotropy",)),
    Rule((("transmission_weight", 0.0),), ("transmission_",), skip=("transmission_weight",)),
    Rule((("transmission_weight", 1.0),), ("subsurface_", "base_diffuse_roughness")),
    Rule((("transmission_weight", 1.0), ("base_metalness", 0.0)), ("base_color",)),
    Rule((("transmission_depth", 0.0),), ("transmission_scatter",)),
    Rule((("transmission_dispersion_scale", 0.0),), ("transmission_dispersion_abbe_number",)),
    Rule((("subsurface_weight", 0.0),), ("subsurface_",), skip=("subsurface_weight",)),
    Rule((("subsurface_weight", 1.0), ("geometry_thin_walled", False)), ("base_diffuse_roughness",)),
    Rule((("subsurface_weight", 1.0), ("base_metalness", 0.0)), ("base_color",)),
    Rule((("coat_weight", 0.0),), ("coat_",), skip=("coat_weight",)),
    Rule((("coat_roughness", 0.0),), ("coat_roughness_anisotropy",)),
    Rule((("fuzz_weight", 0.0),), ("fuzz_",), skip=("fuzz_weight",)),
    Rule((("emission_luminance", 0.0),), ("emission_color",)),
    Rule((("thin_film_weight", 0.0),), ("thin_film_",), skip=("thin_film_weight",)),
    Rule((("thin_film_thickness", 0.0),), ("thin_film_ior",)),
    Rule(
        (("geometry_thin_walled", True),),
        ("transmission_depth", "transmission_scatter", "transmission_dispersion_", "subsurface_radius"),
    ),
)
"""The fitter's irrelevance rules (see the module); :func:`irrelevant` applies them beside the specification's."""


def by_rules(values: Mapping[str, Any] | None = None) -> frozenset:
    """The identifiers the fitter's :data:`RULES` alone make irrelevant at ``values``.  A rule needs exact
    values: one that is not known (NaN: traced, or differing between the entries of an array of materials)
    fires none, so this is what the BSDF's specialisation (:func:`openpbr_fit.structure_of`) asks."""
    full = _full(values)
    out: set = set()
    for rule in RULES:
        if rule.fires(full):
            out |= rule.targets()
    return frozenset(out)


def irrelevant(values: Mapping[str, Any] | None = None) -> frozenset:
    """:func:`disabled` and every identifier the fitter's :data:`RULES` make irrelevant at ``values`` (partial
    values take the specification defaults): what the fitter freezes."""
    return disabled(values) | by_rules(values)
