"""What a fit returns: every candidate it tried, and the result with everything needed to judge it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import _aot
from .._bsdf import MASKINGS, Structure
from .._material import Material
from ._config import FitConfig
from ._noise import Whiteness
from ._problem import MIXED_SHARE

__all__ = ["Candidate", "FitResult", "metrics", "compile_time"]


@dataclass
class Candidate:
    """One structure the fit tried, and its score."""

    base: str
    layers: Tuple[str, ...]
    cost: float
    k: int
    bic: float
    converged: bool
    iterations: int
    seconds: float
    stop_reason: str = ""
    """Why the solver stopped unconverged, where it says (stock optimistix solvers), else ''."""
    whiteness: Optional[Whiteness] = None
    """Its residual's noise test: over the noise test's samples where that ran, else on the search's subset
    (None where the samples have no neighbours)."""
    within_rounding: Optional[float] = None
    """The share of the observed values it reproduces to within their code values' rounding (None for
    float data)."""
    rounding_excess: Optional[float] = None
    """The share of its residual's squares beyond the rounding (None for float data)."""
    ends_search: bool = False
    """It passed the noise test or the rounding test over the noise test's samples (see ``._noise``)."""
    chroma: Optional[float] = None
    """The chromatic share of its residual on the search's subset, which orders the layer round that extends it
    (None where it has no smooth part, or for the refine)."""
    grazing_excess: Optional[float] = None
    """How much brighter the data are than it at grazing views, on the search's subset, which orders the layer
    round after it."""
    heldout_cost: Optional[float] = None
    """½‖r‖² over the held-out samples at its solution (None where none are held out): a layer is kept only where
    it lowers this by ``SearchConfig.heldout_gain``."""
    heldout_m: int = 0
    """The number of held-out residuals."""
    m: int = 0
    """The number of residuals it was solved on."""
    implausible: str = ""
    """Why the layer it adds does not do what its name says, where it does not (see ``._plausible``): such a
    candidate is not kept."""
    released: Tuple[str, ...] = ()
    """Parameters the held-out samples took beyond their norm range (see ``._release``)."""

    @property
    def label(self) -> str:
        return "+".join((self.base,) + self.layers)

    @property
    def train_rmse(self) -> Optional[float]:
        """RMS of its residuals on the samples it was solved on."""
        return math.sqrt(2.0 * self.cost / self.m) if self.m else None

    @property
    def heldout_rmse(self) -> Optional[float]:
        """RMS of its residuals on the held-out samples."""
        return None if self.heldout_cost is None else math.sqrt(2.0 * self.heldout_cost / max(self.heldout_m, 1))


@dataclass
class FitResult:
    """What a fit returns: the material and everything needed to judge it."""

    material: Material
    structure: Structure
    candidate: Candidate
    candidates: List[Candidate]
    free: Tuple[str, ...]
    frozen: Dict[str, str]
    disabled: Tuple[str, ...]
    undetermined: Dict[str, str]
    std_errors: Dict[str, Any]
    correlations: List[Tuple[str, str, float]]
    metrics: Dict[str, Any]
    per_image: List[Dict[str, Any]]
    samples_used: int
    samples_dropped: Dict[str, int]
    solver: str
    iterations: int
    converged: bool
    wall_time: float
    compile_time: float
    history: List[Tuple[float, float, str]]
    warnings: List[str]
    predicted: np.ndarray = field(repr=False, default=None)
    samples: Any = field(repr=False, default=None)
    whiteness: Optional[Whiteness] = None
    """The final residual's noise test over every sample (see :class:`Whiteness`): a neighbour correlation
    near 0 says that what the material does not reproduce is noise; near 1, a smooth misfit that these
    OpenPBR parameters cannot fit (None where the samples are not pixels of images)."""
    within_rounding: Optional[float] = None
    """The share of every observed value that the fit reproduces to within its code value's rounding
    (``Samples.quantum``; None for float data)."""
    weight_floor: float = 0.01
    """The residuals' weight floor the fit used (see ``._problem``)."""
    residual: str = "relative"
    """What the fit minimised: relative or log-compressed residuals (see ``._problem``)."""
    config: FitConfig = field(repr=False, default=FitConfig())
    """The settings the fit ran with."""

    @property
    def parameters(self) -> Dict[str, Any]:
        return self.material.parameters

    def criterion(self) -> str:
        """The search's rule, in words, with this fit's settings."""
        s, n = self.config.search, self.config.noise
        return (f"BIC = m log(max(2 cost / m, max(16 eps, {s.significance})^2)) + k log m, layer kept "
                f"when BIC falls by > {s.bic_margin}, the cost by {s.layer_min_gain:.0%} and the cost over the "
                f"{s.heldout_share:.0%} of the samples held out of every solve by {s.heldout_gain:.0%}, every "
                f"layer doing what its name says; search on <= {s.samples} samples (multi-starts "
                f"screened by {self.config.starts.screen_steps}-step lm runs), refined on all unless the search's "
                f"fit is already at the dtype's rounding level or reproduces every sample to "
                f"{self.config.refine.below:g}; the search also ends at a structure kept over its parent whose "
                f"residual, over up to {n.samples} samples, is spatially white (neighbour correlation + {n.z} "
                f"standard errors <= {n.correlation}, >= {n.min_pairs} pairs, the top 1 % of squared residuals <= "
                f"{n.isolation} times their neighbours') or reproduces >= {n.rounding_share:.0%} of an integer "
                f"image's values to within their rounding with <= {n.correlation} of its squares beyond it")

    def residual_formula(self) -> str:
        """What the fit minimised, as a formula (s_c: each channel's floor)."""
        s_c = f"s_c = {self.weight_floor:g} mean|obs_c| + 1e-6"
        return {"relative": f"relative: e = (pred - obs) / (|obs| + {s_c[6:]})",
                "log": f"log: l = ln(pred+ + s_c) - ln(obs+ + s_c), {s_c}",
                "mixed": f"mixed: l sqrt({1 - MIXED_SHARE:g} + {MIXED_SHARE:g} (e/l)^2), "
                         "l = ln(pred+ + s_c) - ln(obs+ + s_c), "
                         f"e = exp(l) - 1, {s_c}"}[self.residual]

    def fit_section(self) -> dict:
        """The ``fit`` section of the material JSON."""
        return {
            "solver": self.solver,
            "structure": self.candidate.label,
            **({"released": list(self.candidate.released)} if self.candidate.released else {}),
            "masking": self.structure.masking,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": round(self.wall_time, 3),
            "compile_time_s": round(self.compile_time, 3),
            "free": list(self.free),
            "frozen": dict(self.frozen),
            "disabled": list(self.disabled),
            "undetermined": dict(self.undetermined),
            "metrics": self.metrics,
            "per_image": self.per_image,
            "samples_used": self.samples_used,
            "samples_dropped": self.samples_dropped,
            "std_errors": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.std_errors.items()},
            "strongest_correlations": [[a, b, round(c, 4)] for a, b, c in self.correlations],
            "candidates": [_candidate_row(c) for c in self.candidates],
            "criterion": self.criterion(),
            "residual": self.residual_formula(),
            **({"residual_whiteness": self.whiteness.as_dict()} if self.whiteness is not None else {}),
            **({"within_rounding": round(self.within_rounding, 5)} if self.within_rounding is not None else {}),
            "warnings": list(self.warnings),
        }

    def __repr__(self) -> str:
        m = self.metrics
        lines = [
            f"FitResult({self.candidate.label}"
            f"{'' if self.structure.masking == MASKINGS[0] else ', ' + self.structure.masking + ' masking'}, "
            f"{'converged' if self.converged else 'NOT converged'}, "
            f"{self.iterations} iterations, {self.wall_time:.2f} s (compile {self.compile_time:.2f} s))",
            f"  relative RMSE {m['relative_rmse']:.3g}, RMSE {m['rmse']:.3g}, PSNR {m['psnr_db']:.1f} dB, "
            f"{self.samples_used} samples",
        ]
        if self.whiteness is not None:
            w = self.whiteness
            verdict = ("white: what is left is noise" if w.white else
                       "below the significance floor" if m["relative_rmse"] <= self.config.search.significance else
                       "correlated between neighbours: a smooth misfit is left")
            lines.append(f"  residual neighbour correlation {w.correlation:.4f} ± {w.error:.4f}: {verdict}")
        for k in self.free:
            if k in self.undetermined:
                continue
            lines.append(f"  {k:32s} {_value_text(self.material.parameters[k], self.std_errors.get(k))}")
        for k, why in self.undetermined.items():
            lines.append(f"  {k:32s} undetermined: {why}")
        return "\n".join(lines)


def _value_text(v, se) -> str:
    if isinstance(v, tuple):
        return ("(" + ", ".join(f"{c:.4g}" for c in v) + ")"
                + (" (on its bound)" if se is None else " ± (" + ", ".join(f"{c:.2g}" for c in se) + ")"))
    return f"{v:.4g}" + (" (on its bound)" if se is None else f" ± {se:.2g}")


def _candidate_row(c: Candidate) -> dict:
    return dict({"structure": c.label, "cost": c.cost, "free_parameters": c.k, "bic": c.bic,
                 "converged": c.converged, "iterations": c.iterations, "seconds": round(c.seconds, 3)},
                **({"train_rmse": c.train_rmse} if c.train_rmse is not None else {}),
                **({"heldout_rmse": c.heldout_rmse} if c.heldout_rmse is not None else {}),
                **({"implausible": c.implausible} if c.implausible else {}),
                **({"released": list(c.released)} if c.released else {}),
                **({"residual_whiteness": c.whiteness.as_dict()} if c.whiteness is not None else {}),
                **({"within_rounding": round(c.within_rounding, 5), "rounding_excess": round(c.rounding_excess, 5)}
                   if c.within_rounding is not None else {}),
                **({"residual_chroma": round(c.chroma, 4)} if c.chroma is not None else {}),
                **({"grazing_excess": round(c.grazing_excess, 4)} if c.grazing_excess is not None else {}),
                ends_search=c.ends_search)


def compile_time(first_calls: Sequence[Tuple[float, float]], t_start: float) -> float:
    """Seconds spent building (tracing, lowering, compiling) or loading compiled functions: measured by
    the on-disk store when it is on, else estimated by the first calls of each candidate's solve
    (which include their compile)."""
    if _aot.folder() is not None:
        return _union([(a, b) for a, b, _ in _aot.spans(t_start)])
    return _union(first_calls)


def _union(spans: Sequence[Tuple[float, float]]) -> float:
    """Total length of a set of (possibly overlapping) time intervals."""
    total, end = 0.0, -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def metrics(samples, obs: np.ndarray, pred: np.ndarray):
    """(RMSE, relative RMSE, PSNR and sample count overall, the same per image)."""
    def block(o, p):
        err = p - o
        rmse = float(np.sqrt(np.mean(err ** 2)))
        rel = float(np.sqrt(np.mean((err / (np.abs(o) + 0.01 * np.mean(np.abs(o)) + 1e-12)) ** 2)))
        peak = float(np.max(np.abs(o))) if o.size else 0.0
        psnr = float(20 * math.log10(peak / rmse)) if rmse > 0 and peak > 0 else float("inf")
        return {"rmse": rmse, "relative_rmse": rel, "psnr_db": psnr, "samples": int(o.shape[0])}

    overall = block(obs, pred)
    per = []
    image = np.asarray(samples.image)
    files = samples.meta.files
    for k in np.unique(image):
        sel = image == k
        row = block(obs[sel], pred[sel])
        row["image"] = int(k)
        if files and int(k) < len(files):
            row["file"] = files[int(k)]
        per.append(row)
    return overall, per
