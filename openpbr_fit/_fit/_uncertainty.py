"""How well the data determine each fitted parameter: standard errors, the strongest correlations, and the
parameters the data leave undetermined.

The standard errors are the sandwich estimator's, (JᵀJ)⁻¹ Jᵀdiag(r²)J (JᵀJ)⁻¹ at u over every sample, mapped to
parameter space: the residuals' variance differs between samples (a highlight's relative noise against the dim
pixels' residuals, which the weight's floor keeps small), and one pooled variance σ²(JᵀJ)⁻¹ would take the dim
pixels' for the highlight's parameters.  A parameter is undetermined where its standard error at a residual of
``significance`` (0.1 %) spans most of its range, where its whole range changes no sample by that much, or where
it loads on a combination of parameters that JᵀJ does not resolve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Tuple

import numpy as np

from .._parameters import PARAMETERS
from .._reparam import Partition
from ._config import FitConfig, UncertaintyConfig
from ._problem import dx_du

__all__ = ["Curvature", "Uncertainty", "covariance", "parameter_width", "unresolved_in_float32", "uncertainty"]


def covariance(jtj: np.ndarray, rcond: float, loading: float = 0.1) -> Tuple[np.ndarray, np.ndarray]:
    """(JᵀJ)⁻¹ through the correlation form D^-½ JᵀJ D^-½ (D its diagonal), so that which directions count
    as resolved does not depend on the parameters' units: a narrow highlight's roughness has a curvature
    10¹¹ times a colour's, and a pseudo-inverse cut relative to it would give the colours zero variance.

    Returns (the inverse over the resolved eigen-directions, the entries that load on an unresolved one by
    more than ``loading``: their variance is not known, and far larger than the first part says)."""
    d = np.sqrt(np.clip(np.diag(jtj), 0.0, None))
    d = np.where(d > 0, d, 1.0)
    w, v = np.linalg.eigh(jtj / np.outer(d, d))
    ok = w > rcond * max(float(w.max()), 0.0)
    inv = (v[:, ok] / w[ok]) @ v[:, ok].T
    unresolved = np.any(np.abs(v[:, ~ok]) > loading, axis=1) if (~ok).any() else np.zeros(len(d), bool)
    return inv / np.outer(d, d), unresolved


def parameter_width(name: str, values: Mapping[str, Any]) -> float:
    """The span the undetermined test measures a parameter against: its range, or its magnitude (at least 1)
    where the range is open above."""
    lo, hi = PARAMETERS[name].range
    return (hi - lo) if math.isfinite(hi) else max(1.0, abs(float(np.max(values[name]))))


def _strong(partition: Partition, values: Mapping[str, Any], jtj_x: np.ndarray, m: int,
            significance: float) -> np.ndarray:
    """Per entry of u: whether its parameter passes the linear screen of the undetermined test (moving it by
    half its range changes the relative residual by ``significance`` RMS or more, over m residuals; ``jtj_x``:
    JᵀJ in parameter space)."""
    col_norm = np.sqrt(np.clip(np.diag(jtj_x), 0.0, None))
    out, i = [], 0
    for name in partition.free:
        c = PARAMETERS[name].channels
        reach = col_norm[i:i + c] * 0.5 * parameter_width(name, values) / math.sqrt(m)
        out += [bool(np.any(reach >= significance))] * c
        i += c
    return np.array(out, dtype=bool)


def _in_parameter_space(jtj: np.ndarray, dxdu: np.ndarray, live: Optional[np.ndarray] = None):
    """(JᵀJ-like matrix in parameter space, the entries ``live`` that can be mapped: dx/du > 0 and finite):
    A_x = A_u / (dx/du ⊗ dx/du), zero elsewhere."""
    if live is None:
        live = (np.abs(dxdu) > 1e-30) & np.all(np.isfinite(jtj), axis=0)
    out = np.zeros_like(jtj)
    out[np.ix_(live, live)] = jtj[np.ix_(live, live)] / np.outer(dxdu[live], dxdu[live])
    return out, live


def _unresolved_among(jtj_x: np.ndarray, keep: np.ndarray, cfg: UncertaintyConfig) -> bool:
    """Whether float32's JᵀJ (parameter space) leaves a direction among the entries ``keep`` unresolved."""
    sub = np.ix_(keep, keep)
    return bool(keep.any()) and bool(covariance(jtj_x[sub], cfg.rcond_float32, cfg.loading)[1].any())


def unresolved_in_float32(part: Partition, u, jtj: np.ndarray, values: Mapping[str, Any], m: int,
                          cfg: FitConfig) -> bool:
    """Whether float32's JᵀJ at u (over every sample) leaves a direction unresolved among the parameters that
    pass the undetermined test's linear screen."""
    jtj_x, live = _in_parameter_space(np.asarray(jtj, dtype=float), np.asarray(dx_du(part, u), dtype=float))
    return _unresolved_among(jtj_x, live & _strong(part, values, jtj_x, m, cfg.search.significance), cfg.uncertainty)


def _flat_over_range(name: str, values: Mapping[str, Any], residuals_of, r_now: np.ndarray,
                     significance: float) -> bool:
    """Whether setting ``name`` to each of its range's ends and middle (all channels at once; the
    normalised range where the range is open) changes every relative residual by less than
    ``significance``: no sample can then tell its values apart (a maximum, not an RMS, so that a
    parameter seen only in a few highlight or grazing pixels still counts as determined)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range if math.isfinite(spec.range[1]) else spec.norm
    lo = max(lo, spec.range[0])
    for x in (lo, 0.5 * (lo + hi), hi):
        trial = dict(values)
        trial[name] = (x,) * 3 if spec.type == "color3" else x
        if not np.max(np.abs(residuals_of(trial) - r_now)) < significance:
            return False
    return True


class Curvature(NamedTuple):
    """What the uncertainty is computed from, at u over every sample: ½‖r‖², JᵀJ, Jᵀdiag(r²)J (the sandwich's
    middle), dx/du (None: computed when needed), and whether they are float64's."""

    cost: float
    jtj: np.ndarray
    meat: np.ndarray
    dxdu: Optional[np.ndarray]
    precise: bool


@dataclass
class Uncertainty:
    """Standard errors (None: on a bound, or not known), the strongest correlations (all pairs of different
    parameters, strongest first) and the undetermined parameters with why."""

    std: Dict[str, Any]
    correlations: List[Tuple[str, str, float]]
    undetermined: Dict[str, str]


def _covariance_x(part: Partition, u, values, c: Curvature, m: int, cfg: FitConfig, dtype: str,
                  float64: Callable[[], Curvature], say: Callable[[str], None], label: str):
    """(the sandwich covariance in parameter space, diag((JᵀJ)⁻¹), the entries on an unresolved direction, those
    of float32 among weak parameters only (for the range scan), the linear screen's verdicts).  A float32 JᵀJ that
    leaves a direction among the strong parameters unresolved is evaluated again in float64 (``float64()``)."""
    k = part.size
    dof = max(m - k, 1)
    dxdu = np.asarray(dx_du(part, u), dtype=float) if c.dxdu is None else c.dxdu
    jtj_x, live = _in_parameter_space(c.jtj, dxdu)
    cov_x, pooled = np.zeros_like(c.jtj), np.zeros(k)
    unresolved, cut_weak = np.zeros(k, bool), np.zeros(k, bool)
    strong = _strong(part, values, jtj_x, m, cfg.search.significance)
    meat = c.meat
    if live.any():
        sub = np.ix_(live, live)
        uc = cfg.uncertainty
        cov_l, bad = covariance(jtj_x[sub], uc.rcond("float64" if c.precise else dtype), uc.loading)
        if dtype == "float32" and not c.precise and bad.any():
            if _unresolved_among(jtj_x, live & strong, uc):  # JᵀJ again in float64 (compiled for this only)
                say(f"{label:40s} covariance in float64: float32 leaves a direction unresolved")
                c64 = float64()
                meat, dxdu = c64.meat, c64.dxdu
                jtj_x, _ = _in_parameter_space(c64.jtj, dxdu, live)
                cov_l, bad = covariance(jtj_x[sub], uc.rcond_float64, uc.loading)
            else:  # among weak parameters only: float32 cannot tell, and the range scan judges them
                cut_weak[live], bad = bad, np.zeros_like(bad)
        meat_x, _ = _in_parameter_space(meat, dxdu, live)
        cov_x[sub] = cov_l @ meat_x[sub] @ cov_l * (m / dof)  # (with the small-sample factor m / (m - k))
        pooled[live] = np.clip(np.diag(cov_l), 0.0, None)
        unresolved[live] = bad
    return cov_x, pooled, unresolved, cut_weak, strong


def uncertainty(part: Partition, u, values: Mapping[str, Any], at_bound, c: Curvature, m: int, cfg: FitConfig,
                dtype: str, residuals_of: Callable, float64: Callable[[], Curvature], say: Callable[[str], None],
                label: str) -> Uncertainty:
    """The standard errors, correlations and undetermined parameters of the free parameters of ``part`` at
    ``values`` (u), from the curvature ``c`` over every sample (m residuals); ``at_bound``: the parameters on a
    bound; ``residuals_of(values)``: the weighted residuals of every sample, for the range scan."""
    k = part.size
    std: Dict[str, Any] = {}
    undetermined: Dict[str, str] = {}
    if not k:
        return Uncertainty(std, [], undetermined)
    cov_x, pooled, unresolved, cut_weak, strong = _covariance_x(part, u, values, c, m, cfg, dtype, float64, say,
                                                                label)
    sd = np.sqrt(np.clip(np.diag(cov_x), 0.0, None))
    slices, i = {}, 0
    for name in part.free:
        n = PARAMETERS[name].channels
        slices[name] = slice(i, i + n)
        std[name] = tuple(float(x) for x in sd[i:i + n]) if n == 3 else float(sd[i])
        i += n
    s2 = 2.0 * float(c.cost) / max(m - k, 1)
    sig = cfg.search.significance
    r_values = None  # residuals at the values, for the range scans (computed once, when first needed)
    for name in part.free:
        sl, weak = slices[name], not strong[slices[name].start]
        width = parameter_width(name, values)
        # judged at no less than the significance level of residual: on noise-free data every parameter has a
        # tiny standard error, also one that moves the images by < 0.1 % over its range (the pooled form: the
        # test asks what residuals at that level would leave undetermined, while the sandwich's scale comes from
        # where this fit's own residuals lie)
        sdv = np.sqrt(pooled[sl] * max(s2, sig ** 2))
        if weak and r_values is None:
            r_values = residuals_of(values)
        # the linear screen (loose) first; the range scan then decides by the largest change of any sample
        flat = np.any(sdv > 0.5 * width) or (weak and _flat_over_range(name, values, residuals_of, r_values, sig))
        tied = [n2 for n2 in part.free if n2 != name and unresolved[slices[n2]].any()]
        if unresolved[sl].any():  # (its std from the resolved directions only would be far too small)
            std[name] = None
            undetermined[name] = ("it trades off against " + ", ".join(tied or ["itself"]) + " in a "
                                  "combination that the data do not resolve")
        elif name in at_bound:
            std[name] = None  # one-sided: the value sits on its bound
            if flat:  # ... and moving it off the bound would barely change the images
                undetermined[name] = "on its bound, where the data barely constrain it"
        elif flat:
            undetermined[name] = ("the data barely constrain it (its standard error at a residual of "
                                  "0.1 % spans its range, or its whole range changes no pixel by 0.1 %)")
        elif cut_weak[sl].any():
            std[name] = None  # on a direction float32 cannot resolve: its uncertainty is not known
    return Uncertainty(std, _correlations(part, cov_x), undetermined)


def _correlations(part: Partition, cov_x: np.ndarray) -> List[Tuple[str, str, float]]:
    labels = part.labels()
    k = len(labels)
    var = np.clip(np.diag(cov_x), 0.0, None)
    denom = np.sqrt(np.outer(var, var))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.where(denom > 0, cov_x / denom, 0.0)
    pairs = [(labels[a], labels[b], float(corr[a, b])) for a in range(k) for b in range(a + 1, k)
             if labels[a].split("[")[0] != labels[b].split("[")[0]]
    return sorted(pairs, key=lambda t: -abs(t[2]))
