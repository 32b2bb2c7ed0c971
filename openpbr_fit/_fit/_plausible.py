"""What a fitted material may rely on only with a warning: a value held on the solver's limit, a value outside the
specification's norm range, and a layer that does not do what its name says (a black fuzz darkening grazing views,
a black coat absorbing, a film too thin to interfere).  Such values fit the data, often by standing in for an
effect outside the fitted structure; an artist should know before trusting them."""

from __future__ import annotations

import math
from typing import Any, List, Mapping, Sequence

import numpy as np

from .._parameters import PARAMETERS
from .._reparam import range_kind, to_constrained, u_limits

__all__ = ["warnings_for", "layer_problem", "base_problem", "DARK", "DARK_WEIGHT", "THIN_FILM"]

DARK = 0.05
"""A colour whose largest channel is at most this is black for the layer checks."""
DARK_WEIGHT = 0.05
"""A near-black fuzz or coat at this weight or more changes the appearance by a few percent (the reference carpaint
capture, another renderer's, gained a black fuzz at weight 0.11 that darkened its grazing views)."""
THIN_FILM = 0.05
"""A film thinner than this (µm) barely interferes in the visible (its first order lies in the ultraviolet)."""


def _limits(name: str, released: bool = False):
    """The solver's limits of a parameter where they are narrower than its range (the IORs'), else None."""
    spec = PARAMETERS[name]
    if range_kind(spec) != "positive" or not spec.norm:
        return None
    lo, hi = u_limits(name, released)
    return float(to_constrained(name, lo)), float(to_constrained(name, hi))


def warnings_for(values: Mapping[str, Any], free: Sequence[str], released: Sequence[str] = ()) -> List[str]:
    """The warnings the free parameters' values call for (see the module); ``released``: parameters whose box the
    fit released beyond their norm range (``._release``)."""
    out: List[str] = []
    for name in free:
        spec, v = PARAMETERS[name], values[name]
        chans = list(v) if isinstance(v, (tuple, list)) else [v]
        lim = _limits(name, name in released)
        outside = bool(spec.norm) and any(c < spec.norm[0] or c > spec.norm[1] for c in chans)
        side = None
        if lim is not None:
            for c in chans:
                side = ("top" if math.isclose(c, lim[1], rel_tol=1e-4) else
                        "bottom" if math.isclose(c, lim[0], rel_tol=1e-4) and lim[0] > spec.range[0] else None)
                if side:
                    what = "(released beyond its norm range)" if name in released else "(its norm range)"
                    out.append(f"{name} ends at {c:.4g}, the {side} of the range the solver allows "
                               f"[{lim[0]:g}, {lim[1]:g}] {what}: the data call for a value beyond it, and "
                               "the rest of the material may compensate")
                    break
        if outside and not side:
            why = (": the held-out samples demand it (the fit's release of its norm range lowered their error by "
                   "more than the margin a layer must earn); few dielectrics have such a value, and it may stand in "
                   "for an effect OpenPBR does not model, such as a metal's reflectance measured as a dielectric's"
                   if name in released else "")
            out.append(f"{name} = {_text(v)} is outside its norm range [{spec.norm[0]:g}, {spec.norm[1]:g}]{why}")
    out += _layer_warnings(values, free)
    return out


def layer_problem(values: Mapping[str, Any], layer: str) -> str:
    """Why ``layer`` at ``values`` does not do what its name says ('' where it does): a fuzz or a coat that is
    near black at a weight of :data:`DARK_WEIGHT` or more (a darkening or an absorber, not a sheen or a clear
    layer), or a film thinner than :data:`THIN_FILM` (no interference).  The search does not keep such a layer:
    it stands in for an effect the structure does not have, and the fit then says that the material does not
    reproduce the data instead (``misfit``).  A layer's IOR on the solver's limit (the top of its norm range) is
    warned of (:func:`warnings_for`), not refused: MERL nickel's coat at an IOR of 3 lowered the held-out error
    from 0.17 to 0.14 (measured.py)."""
    if layer == "fuzz" and float(values["fuzz_weight"]) >= DARK_WEIGHT and max(values["fuzz_color"]) <= DARK:
        return "a near-black fuzz (it darkens grazing views)"
    if layer == "coat":
        if float(values["coat_weight"]) >= DARK_WEIGHT and max(values["coat_color"]) <= DARK:
            return "a near-black coat (it absorbs what it covers)"
    if layer == "thin_film" and float(values["thin_film_weight"]) > 0.0:
        if float(values["thin_film_thickness"]) < THIN_FILM:
            return "a film too thin to interfere"
    return ""


def base_problem(values: Mapping[str, Any], base: str) -> str:
    """Why the ``base`` at ``values`` is not what its name says ('' where it is): a metal that reflects at most
    :data:`DARK` at normal incidence (specular_weight x base_weight x base_color) is a black surface's faint
    reflection, not a metal's (black obsidian's table took a metal of weight 0.002 under a coat)."""
    if base == "metal":
        f0 = float(values["specular_weight"]) * float(values["base_weight"]) * max(values["base_color"])
        if f0 <= DARK:
            return f"a near-black metal (it reflects {100 * f0:.2g} % at normal incidence)"
    return ""


def _layer_warnings(values: Mapping[str, Any], free: Sequence[str]) -> List[str]:
    out = []
    fuzz, coat, film = (float(values["fuzz_weight"]), float(values["coat_weight"]), float(values["thin_film_weight"]))
    if fuzz >= DARK_WEIGHT and max(values["fuzz_color"]) <= DARK and "fuzz_color" in free:
        out.append(f"the fuzz is near black at weight {fuzz:.3g} (fuzz_color {_text(values['fuzz_color'])}): it "
                   "darkens grazing views instead of adding a sheen, standing in for an effect the structure "
                   "does not have")
    if coat >= DARK_WEIGHT and max(values["coat_color"]) <= DARK and "coat_color" in free:
        out.append(f"the coat is near black at weight {coat:.3g} (coat_color {_text(values['coat_color'])}): it "
                   "absorbs what it covers instead of tinting it")
    if film > 0.0 and float(values["thin_film_thickness"]) < THIN_FILM and "thin_film_thickness" in free:
        out.append(f"the thin film is {1000 * float(values['thin_film_thickness']):.0f} nm thick, too thin to "
                   "interfere in the visible: it only rescales the specular reflection")
    return out


def _text(v) -> str:
    if isinstance(v, (tuple, list, np.ndarray)):
        return "(" + ", ".join(f"{float(c):.3g}" for c in v) + ")"
    return f"{float(v):.4g}"
