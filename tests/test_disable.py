"""The parameters the values make irrelevant: ``disabled()`` against the specification's own pseudocode, run as
written, and ``irrelevant()`` against a literal, imperative transcription of the fitter's rules.

The specification's recommended logic (``tests/data/openpbr_spec/disable_rules.md``, a copy of the parameter
reference's UI section) is executed as it stands, with the parameter values as its variables; the fitter's
transcription below is written independently of ``openpbr_fit._disable.RULES``, as the nested conditions the
fitter evaluates.  Both must agree on thousands of random and boundary sets.
"""

import random
import re
from pathlib import Path

import pytest

from openpbr_fit import PARAMETERS, disabled, irrelevant

NAMES = list(PARAMETERS)
PSEUDOCODE = re.search(r"```python\n(.*?)```",
                       (Path(__file__).parent / "data" / "openpbr_spec" / "disable_rules.md").read_text(),
                       re.S).group(1)


def specification(v):
    """The specification's pseudocode, run with the values ``v``: ``disable(P, skip)`` disables every parameter
    whose name starts with a prefix of P, except those that start with one of skip."""
    off = set()

    def disable(prefixes, skip=()):
        prefixes = [prefixes] if isinstance(prefixes, str) else prefixes
        skip = [skip] if isinstance(skip, str) else skip
        off.update(n for n in NAMES if any(n.startswith(p) for p in prefixes)
                   and not any(n.startswith(s) for s in skip))

    exec(PSEUDOCODE, {"disable": disable, **v})  # noqa: S102 - the specification's own text, copied into the repo
    return frozenset(off)


def _starting(prefix, skip=()):
    return {n for n in NAMES if n.startswith(prefix) and n not in skip}


def fitter_transcription(v):
    """Literal transcription of the fitter's own irrelevance rules (beside the specification's)."""
    off = set()
    if v["geometry_opacity"] == 0:
        return frozenset(n for n in NAMES if n != "geometry_opacity")
    if v["base_weight"] == 0:
        off |= {"base_color", "base_diffuse_roughness"}
    if v["base_metalness"] == 1:
        off |= {"base_diffuse_roughness", "specular_ior"}
        off |= _starting("transmission_") | _starting("subsurface_")
    if v["specular_weight"] == 0:
        off |= _starting("specular_", skip=("specular_weight",))
    if v["specular_roughness"] == 0:
        off.add("specular_roughness_anisotropy")
    if v["transmission_weight"] == 0:
        off |= _starting("transmission_", skip=("transmission_weight",))
    if v["transmission_weight"] == 1:
        off |= _starting("subsurface_") | {"base_diffuse_roughness"}
        if v["base_metalness"] == 0:
            off.add("base_color")
    if v["transmission_depth"] == 0:
        off |= {"transmission_scatter", "transmission_scatter_anisotropy"}
    if v["transmission_dispersion_scale"] == 0:
        off.add("transmission_dispersion_abbe_number")
    if v["subsurface_weight"] == 0:
        off |= _starting("subsurface_", skip=("subsurface_weight",))
    if v["subsurface_weight"] == 1:
        if not v["geometry_thin_walled"]:
            off.add("base_diffuse_roughness")
        if v["base_metalness"] == 0:
            off.add("base_color")
    if v["coat_weight"] == 0:
        off |= _starting("coat_", skip=("coat_weight",))
    if v["coat_roughness"] == 0:
        off.add("coat_roughness_anisotropy")
    if v["fuzz_weight"] == 0:
        off |= _starting("fuzz_", skip=("fuzz_weight",))
    if v["emission_luminance"] == 0:
        off.add("emission_color")
    if v["thin_film_weight"] == 0:
        off |= _starting("thin_film_", skip=("thin_film_weight",))
    if v["thin_film_thickness"] == 0:
        off.add("thin_film_ior")
    if v["geometry_thin_walled"]:
        off |= {"transmission_depth", "transmission_scatter", "transmission_scatter_anisotropy",
                "transmission_dispersion_scale", "transmission_dispersion_abbe_number",
                "subsurface_radius", "subsurface_radius_scale"}
    return frozenset(off)


def _random_value(rng, spec):
    if spec.type == "boolean":
        return rng.random() < 0.5
    if spec.type == "vector3":
        return None
    lo, hi = spec.range
    hi_eff = spec.norm[1] if spec.norm else hi
    lo_eff = 1e-3 if spec.range_open[0] else lo
    r = rng.random()
    if spec.type == "color3":
        return tuple(rng.uniform(lo_eff, min(hi_eff, 1.0)) for _ in range(3))
    if r < 0.3 and not spec.range_open[0]:
        return lo  # exactly on the lower bound (weights exactly 0, ...)
    if r < 0.5 and hi_eff == hi:
        return hi  # exactly on the upper bound (weights exactly 1)
    return rng.uniform(lo_eff, hi_eff)


def _random_sets(n, seed=0):
    rng = random.Random(seed)
    for _ in range(n):
        v = {name: _random_value(rng, spec) for name, spec in PARAMETERS.items() if spec.type != "vector3"}
        if rng.random() < 0.1:
            v["geometry_opacity"] = 1.0
        yield v


def test_disabled_is_the_specification_on_random_and_boundary_sets():
    sets = list(_random_sets(12000))
    hits = {"specular_weight_zero": 0, "thin_walled": 0, "metal": 0, "dielectric_transparent": 0,
            "subsurface_one": 0, "coat_zero": 0}
    for v in sets:
        assert disabled(v) == specification(v), v
        hits["specular_weight_zero"] += v["specular_weight"] == 0
        hits["thin_walled"] += v["geometry_thin_walled"]
        hits["metal"] += v["base_metalness"] == 1
        hits["dielectric_transparent"] += v["base_metalness"] < 1 and v["transmission_weight"] == 1
        hits["subsurface_one"] += v["subsurface_weight"] == 1
        hits["coat_zero"] += v["coat_weight"] == 0
    # the random sets really do reach every boundary the rules test
    assert all(count > 100 for count in hits.values()), hits


def test_irrelevant_is_the_specification_and_the_fitters_rules():
    for v in _random_sets(6000, seed=1):
        assert irrelevant(v) == specification(v) | fitter_transcription(v), v


def test_the_specification_keeps_layer_weights_and_disables_the_coat_tangent():
    off = disabled({"base_metalness": 1.0})
    assert "subsurface_weight" in irrelevant({"base_metalness": 1.0})
    assert "subsurface_weight" not in off and "transmission_weight" not in off  # a UI can switch them on
    assert "geometry_coat_tangent" in disabled({}) and "geometry_coat_tangent" not in disabled({"coat_weight": 0.5})
    assert "base_weight" in disabled({"transmission_weight": 1.0})  # neither diffuse nor metal
    assert "base_diffuse_roughness" in disabled({"geometry_thin_walled": True, "subsurface_weight": 1.0})
    for extra in ("emission_color", "transmission_scatter", "transmission_dispersion_abbe_number",
                  "coat_roughness_anisotropy"):
        assert extra not in disabled({"coat_weight": 0.5, "transmission_weight": 0.5}), extra
        assert extra in irrelevant({"coat_weight": 0.5, "transmission_weight": 0.5}), extra


def test_defaults_disable_the_unused_layers():
    off = disabled({})
    for layer in ("coat_color", "fuzz_color", "thin_film_ior", "transmission_color", "subsurface_color",
                  "coat_roughness_anisotropy"):
        assert layer in off
    assert "emission_color" in irrelevant({}) and "emission_color" not in off
    for live in ("base_color", "base_weight", "specular_roughness", "specular_ior", "coat_weight", "fuzz_weight"):
        assert live not in off and live not in irrelevant({})


def test_partial_values_take_defaults():
    full = {k: s.default for k, s in PARAMETERS.items() if s.type != "vector3"}
    for fn in (disabled, irrelevant):
        assert fn({"coat_weight": 0.5}) == fn({**full, "coat_weight": 0.5})
        assert "coat_color" not in fn({"coat_weight": 0.5})
    assert "coat_roughness_anisotropy" in irrelevant({"coat_weight": 0.5})  # coat roughness 0 by default
    assert "coat_roughness_anisotropy" not in disabled({"coat_weight": 0.5})


def test_metal_and_thin_walled_rules():
    off = irrelevant({"base_metalness": 1.0})
    assert {"specular_ior", "base_diffuse_roughness", "transmission_weight", "subsurface_color"} <= off
    assert "base_color" not in off and "specular_color" not in off
    off = irrelevant({"geometry_thin_walled": True, "subsurface_weight": 1.0, "transmission_weight": 0.5})
    assert "subsurface_radius" in off and "transmission_depth" in off
    assert "subsurface_scatter_anisotropy" not in off


def test_unknown_name_is_an_error():
    for fn in (disabled, irrelevant):
        with pytest.raises(ValueError, match="bogus"):
            fn({"bogus": 1.0})
