"""The fitted values made what an artist expects: values next to a closed bound put on it, layers that the fit
does not need left out, and emission as a colour of maximum 1 times a luminance.

A truth on a closed bound is approached by a factor of about e per Gauss–Newton step through the
reparameterisation; values within ``SNAP_TOLERANCE`` of a bound are put on it when the cost does not grow, so
that metalness 1, roughness 0 or a coat weight 0 are reported exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Set

import numpy as np

from .._parameters import PARAMETERS
from .._reparam import Partition, near_bound
from ._result import Candidate
from ._structure import LAYER_WEIGHT

__all__ = ["Tidied", "tidy"]


class Tidied(NamedTuple):
    """The tidied values, the parameters on a bound, and the candidate without the layers left out."""

    values: Dict[str, Any]
    at_bound: Set[str]
    candidate: Candidate


def tidy(values: Dict[str, Any], part: Partition, best: Candidate, cost_of: Callable[[Dict[str, Any]], float],
         floor_cost: float, layer_min_gain: float, heldout_of: Optional[Callable[[Dict[str, Any]], float]] = None,
         heldout_gain: float = 0.0) -> Tidied:
    """Snaps every free parameter that ended next to a closed bound onto it when the cost does not grow; leaves out
    a layer whose weight is 0, whose removal keeps the cost within ``layer_min_gain`` (or the floor, e.g.
    anisotropy of a base lobe the coat's IOR hides), or raises the held-out cost (``heldout_of(values)``) by less
    than ``heldout_gain``; renormalises luminance x colour so that max(colour) = 1."""
    cost_now = cost_of(values)
    at_bound: Set[str] = set()
    for name in part.free:
        spec = PARAMETERS[name]
        chans = values[name] if spec.type == "color3" else (values[name],)
        snapped = tuple(near_bound(name, c) if near_bound(name, c) is not None else c for c in chans)
        if snapped == tuple(chans):
            if any(near_bound(name, c, tol=0.0) is not None for c in chans):
                at_bound.add(name)  # the solver already reached the bound exactly
            continue
        trial = dict(values)
        trial[name] = snapped if spec.type == "color3" else snapped[0]
        c = cost_of(trial)
        if c <= cost_now * (1.0 + 1e-4) + 1e-12:
            values, cost_now = trial, min(c, cost_now)
            at_bound.add(name)
    held_now = heldout_of(values) if heldout_of is not None else None
    for layer in best.layers:
        w = LAYER_WEIGHT[layer]
        if float(values[w]) == 0.0:
            continue
        trial = dict(values)
        trial[w] = 0.0
        c = cost_of(trial)
        held = heldout_of(trial) if held_now is not None else None
        if c <= max(cost_now * (1.0 + layer_min_gain), floor_cost) or (
                held is not None and held <= held_now * (1.0 + heldout_gain)):
            values, cost_now, held_now = trial, c, held
    dropped = tuple(layer for layer in best.layers if float(values[LAYER_WEIGHT[layer]]) == 0.0)
    if dropped:
        best = dataclasses.replace(best, layers=tuple(layer for layer in best.layers if layer not in dropped))
    if "emission" in best.layers:
        col = np.asarray(values["emission_color"], dtype=float)
        mx = float(col.max())
        if mx > 0:
            values["emission_luminance"] = float(values["emission_luminance"]) * mx
            values["emission_color"] = tuple(float(c) for c in col / mx)
    return Tidied(values, at_bound, best)
