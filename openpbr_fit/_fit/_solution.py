"""The chosen structure's solution made final: its values tidied (:mod:`._tidy`), their uncertainty
(:mod:`._uncertainty`), the parameters the data cannot determine, the warnings, and the material with its
prediction of every sample."""

from __future__ import annotations

from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from .._disable import irrelevant
from .._material import Material
from .._parameters import NUMERIC_PARAMETERS, PARAMETERS
from ._plausible import warnings_for
from ._problem import as_dtype_values, residual_weighted, summed_curvature, summed_normal_equations
from ._refine import Precise
from ._result import Candidate
from ._search import Fitted, Search
from ._starts import UNOBSERVABLE_PREFIXES
from ._structure import Key
from ._tidy import tidy
from ._uncertainty import Curvature, uncertainty

__all__ = ["Solution", "solution"]


class Solution(NamedTuple):
    """The fit's answer before its report: the candidate, the material, its free / held / irrelevant parameters,
    standard errors, correlations, undetermined parameters, warnings and the prediction of every sample."""

    candidate: Candidate
    fitted: Fitted
    material: Material
    free: Tuple[str, ...]
    off: frozenset
    std: Dict[str, Any]
    correlations: List[Tuple[str, str, float]]
    undetermined: Dict[str, str]
    warnings: List[str]
    predicted: np.ndarray
    """The prediction of every training sample."""
    heldout_predicted: Optional[np.ndarray]
    """The prediction of every held-out sample (None where none are)."""


def _curvature(search: Search, f: Fitted, precise: Precise, in_float64: bool) -> Curvature:
    """½‖r‖², JᵀJ and Jᵀdiag(r²)J at u over every sample: from float64 where the polish ran, else one evaluation per
    chunk by the search's own compiled solve (``lm``), twice, or by the curvature kernel (the stock solvers)."""
    d, o = search.data, search.o
    if in_float64:
        return Curvature(*precise.curvature(f.partition, f.structure, f.u), True)
    problems = d.chunks.problems(f.partition, f.structure)
    if o.solver == "lm":
        cost, jtj, _, rs = summed_normal_equations(problems, f.u, "lm", o.max_steps, o.tol_r, o.tol_a, residuals=True)
        meat = summed_normal_equations(residual_weighted(problems, rs, d.host), f.u, "lm", o.max_steps, o.tol_r,
                                       o.tol_a)[1]
    else:
        cost, jtj, _, rs = summed_curvature(problems, f.u)
        meat = summed_curvature(residual_weighted(problems, rs, d.host), f.u)[1]
    return Curvature(cost, np.asarray(jtj, dtype=float), np.asarray(meat, dtype=float), None, False)


def solution(search: Search, key: Key, best: Candidate, precise: Precise, in_float64: bool) -> Solution:
    """The chosen candidate's :class:`Solution` (see the module)."""
    d, o, cfg = search.data, search.o, search.cfg
    f = search.fitted[key]
    part = f.partition

    def residuals_of(vals):
        return d.residual(d.chunks.predict(f.structure, as_dtype_values(vals, o.jdt)))

    def cost_of(vals):
        return 0.5 * float(np.sum(residuals_of(vals) ** 2))

    def heldout_of(vals):
        return 0.5 * float(np.sum(d.heldout.residual(d.heldout.chunks.predict(f.structure,
                                                                              as_dtype_values(vals, o.jdt))) ** 2))

    tidied = tidy(search.values_of(key), part, best, cost_of, 0.5 * d.m * d.variance_floor,
                  cfg.search.layer_min_gain, heldout_of if d.heldout is not None else None, cfg.search.heldout_gain)
    values, best = tidied.values, tidied.candidate
    unc = uncertainty(part, f.u, values, tidied.at_bound, _curvature(search, f, precise, in_float64), d.m, cfg,
                      o.dtype, residuals_of, lambda: Curvature(*precise.curvature(part, f.structure, f.u), True),
                      search.log.say, best.label)
    std, undetermined = unc.std, unc.undetermined
    off = irrelevant({k: x for k, x in values.items() if PARAMETERS[k].type != "color3"})
    for n in NUMERIC_PARAMETERS:
        if n.startswith(UNOBSERVABLE_PREFIXES) and n in f.frozen_why and n not in off:
            undetermined.setdefault(n, "not observable in reflection-only data; left at its given value")
    warnings: List[str] = []
    if not best.converged:
        warnings.append(f"the {o.solver} solver stopped before meeting its tolerance: {best.stop_reason}"
                        if best.stop_reason else f"the solver did not meet its tolerance within {o.max_steps} steps")
    # the inputs of a layer removed by tidy are irrelevant now: they are no longer fitted values (they keep the
    # fit's start, which renders the same) and are reported as disabled, not free
    free = tuple(n for n in part.free if n not in off)
    for name in set(part.free) - set(free):
        values[name] = search.origin.start[name]
        std.pop(name, None)
        undetermined.pop(name, None)
    # (pairs with a parameter on its bound left out too: its uncertainty is one-sided; and those with one whose
    # standard error is not known)
    unknown = {n for n in part.free if std.get(n) is None}
    correlations = [c for c in unc.correlations
                    if not {c[0].split("[")[0], c[1].split("[")[0]} & (off | tidied.at_bound | unknown)][:5]
    warnings += [f"{name} is undetermined by these data" for name in undetermined if name in free]
    warnings += warnings_for(values, free, f.released)
    material = Material(values, name="fitted")
    on_device = as_dtype_values(values, o.jdt)
    predicted = d.chunks.predict(f.structure, on_device)
    held = None if d.heldout is None else d.heldout.chunks.predict(f.structure, on_device)
    return Solution(best, f, material, free, off, std, correlations, undetermined, warnings, predicted, held)
