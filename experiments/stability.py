"""Stiff and extreme cases: finiteness, convergence and conditioning of the fit at the edges of the domain.

    python experiments/stability.py [--quick] [--only NAME ...] [--size PX] [--out DIR]

Each case of :data:`CASES` is a true material and a capture set-up (a sphere under an orthographic camera
with 8 directional lights, one light only, or a plane seen at 45 degrees with 8 lights 80 to 89.9 degrees
from its normal).  The capture is rendered with ``openpbr_fit.write_capture`` and fitted with a fixed
structure (the true one; the structure search is not run) in float32 and in float64.  For every
(case, dtype) the script records

* non-finite (NaN/Inf) BSDF values over the capture's samples, evaluated at the true values with the
  structure that the fit traces;
* non-finite entries of the Jacobian of the weighted residuals (``jax.jacfwd`` of
  ``openpbr_fit.fitting.build_problem``'s problem, with respect to the unconstrained vector) at every multi-start start
  and at the solution;
* non-finite values in the solve's outcome (fitted values, their unconstrained vector, the cost,
  the predicted pixels);
* the convergence flag and iterations;
* the 2-norm condition number of the column-scaled Jacobian at the solution (columns divided by their
  norms, singular values by SVD; infinite when a column is exactly zero);
* the largest error over the free parameters: absolute for parameters with range [0, 1], relative to
  max(|truth|, 1) otherwise (IORs, thickness, emission), with the parameter it occurs in.

A case is *hard* when, in either dtype, something is non-finite, the fit does not converge, the condition
number exceeds 1e8 or the parameter error exceeds 0.01.  Writes DIR/stability.md, DIR/stability.csv and the
README section ``stability`` (``--quick``: three cases in float32, DIR/stability_quick.md/.csv, no README).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import openpbr_fit as opf  # noqa: E402
from openpbr_fit import fitting  # noqa: E402
from openpbr_fit._bsdf import evaluate_bsdf  # noqa: E402
from openpbr_fit._parameters import PARAMETERS  # noqa: E402
from openpbr_fit._reparam import SNAP_TOLERANCE  # noqa: E402
from _docs import replace_section  # noqa: E402

COND_LIMIT = 1e8
ERROR_LIMIT = 0.01
DTYPES = ("float32", "float64")

# ------------------------------------------------------------------------------------------ scenes

# directional lights of the sphere scene: (angle from the view axis, azimuth) in degrees
SPHERE_LIGHTS = [(0, 0), (20, 40), (30, 200), (40, 110), (50, 300), (60, 20), (70, 160), (80, 250)]
SINGLE_LIGHT = [(30, 40)]
# grazing scene: (angle from the plane's normal, azimuth) in degrees, all in [80, 89.9]
GRAZING_LIGHTS = [(80, 0), (82, 45), (84, 100), (86, 150), (88, 200), (89, 250), (89.5, 300), (89.9, 330)]


def _direction(theta_deg: float, phi_deg: float) -> List[float]:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def sphere_scene(size: int, lights: Sequence[Tuple[float, float]]) -> dict:
    """A unit sphere under an orthographic camera on +z, one directional light per image."""
    return {
        "format": "openpbr-capture", "version": 1, "color_space": "lin_ap1",
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": size, "height": size, "ortho_height": 2.2},
        "geometry": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0},
        "images": [{"file": f"images/{k:03d}.exr", "exposure": 1.0,
                    "lights": [{"type": "directional", "direction": _direction(t, p),
                                "illuminance": [3.0, 3.0, 3.0]}]}
                   for k, (t, p) in enumerate(lights)],
    }


def grazing_scene(size: int) -> dict:
    """A plane (normal +z) under a perspective camera 45 degrees up; every light 80-89.9 degrees from the normal."""
    return {
        "format": "openpbr-capture", "version": 1, "color_space": "lin_ap1",
        "camera": {"type": "perspective", "position": [0.0, -2.5, 2.5], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 0.0, 1.0], "width": size, "height": size, "fov_y_deg": 40.0},
        "geometry": {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0],
                     "tangent": [1.0, 0.0, 0.0]},
        "images": [{"file": f"images/{k:03d}.exr", "exposure": 1.0,
                    "lights": [{"type": "directional", "direction": _direction(t, p),
                                "illuminance": [20.0, 20.0, 20.0]}]}
                   for k, (t, p) in enumerate(GRAZING_LIGHTS)],
    }


def scene_for(kind: str, size: int) -> dict:
    if kind == "sphere":
        return sphere_scene(size, SPHERE_LIGHTS)
    if kind == "single":
        return sphere_scene(size, SINGLE_LIGHT)
    if kind == "grazing":
        return grazing_scene(size)
    raise ValueError(f"unknown scene {kind!r}")


# ------------------------------------------------------------------------------------------ cases

@dataclass(frozen=True)
class Case:
    name: str
    what: str
    truth: Dict[str, Any]
    structure: str
    scene: str = "sphere"
    free: Tuple[str, ...] = ()
    remedy: str = ""


STARTS, SEARCH = fitting.StartsConfig(), fitting.SearchConfig()
_MS = ", ".join(f"{r:g}" for r in STARTS.roughness)


def _film_grid() -> str:
    """The film's grid of starts (the fit's constants)."""
    ts = STARTS.film_grid_thickness
    return (f"a grid of thin_film_ior ({', '.join(f'{n:g}' for n in STARTS.film_grid_ior)}) x thin_film_thickness "
            f"({len(ts)} values, {min(ts):g}-{max(ts):g} um)")


def _layer_starts(layer: str) -> str:
    starts = fitting.layer_starts(layer, STARTS)
    starts = starts if isinstance(starts, list) else []
    return "; ".join(", ".join(f"{k} {v:g}" for k, v in s.values.items()) for s in starts if s.values) or "no starts"


def _variance_floor() -> str:
    return f"max(16 eps, {SEARCH.significance:g})^2"
_BOUND = (f"bounded parameters are sigmoid/softplus images of the unconstrained vector, so a bound is approached "
          f"geometrically and a value within {SNAP_TOLERANCE:g} of a closed bound is snapped onto it when the cost "
          f"does not grow (its standard error is then reported as one-sided; it is still reported as undetermined "
          f"when moving it across its range changes no pixel by 0.1 %)")
_METAL = ("the base is a discrete choice: base_metalness is fixed at 0 (dielectric) or 1 (metal) by the structure, "
          "so the solver never has to reach these bounds")
_UNDET = ("a free parameter whose Gauss-Newton standard error (judged at no less than a 0.1 % residual) spans "
          "more than half its range, or whose whole range changes no pixel by 0.1 %, is reported in "
          "`fit.undetermined` instead of being trusted")

CASES: List[Case] = [
    Case("roughness_0", "specular_roughness 0 (mirror dielectric)",
         {"base_color": (0.4, 0.3, 0.2), "specular_roughness": 0.0}, "dielectric", remedy=_BOUND),
    Case("roughness_1", "specular_roughness 1",
         {"base_color": (0.4, 0.3, 0.2), "specular_roughness": 1.0}, "dielectric", remedy=_BOUND),
    Case("anisotropy_1", "metal, specular_roughness_anisotropy 1",
         {"base_metalness": 1.0, "base_color": (0.9, 0.6, 0.4), "specular_roughness": 0.3,
          "specular_roughness_anisotropy": 1.0}, "metal+anisotropic",
         remedy=f"the anisotropy starts at {dict(STARTS.layer_weights)['specular_roughness_anisotropy']:g} and can reach 1 "
                f"only through the sigmoid; " + _BOUND),
    Case("ior_1.0001", "specular_ior 1.0001 (no visible specular)",
         {"base_color": (0.3, 0.3, 0.3), "specular_roughness": 0.3, "specular_ior": 1.0001}, "dielectric",
         remedy="the IOR is exp-reparameterised (never reaches its open bound 0); " + _UNDET),
    Case("ior_1.01", "specular_ior 1.01",
         {"base_color": (0.3, 0.3, 0.3), "specular_roughness": 0.3, "specular_ior": 1.01}, "dielectric",
         remedy="the IOR is exp-reparameterised (never reaches its open bound 0); " + _UNDET),
    Case("ior_3", "specular_ior 3",
         {"base_color": (0.3, 0.3, 0.3), "specular_roughness": 0.3, "specular_ior": 3.0}, "dielectric",
         remedy=_UNDET),
    Case("ior_5", "specular_ior 5",
         {"base_color": (0.3, 0.3, 0.3), "specular_roughness": 0.3, "specular_ior": 5.0}, "dielectric",
         remedy=_UNDET),
    Case("metalness_0", "base_metalness exactly 0 (dielectric base; metalness fixed by the base)",
         {"base_color": (0.5, 0.4, 0.3), "specular_roughness": 0.3}, "dielectric", remedy=_METAL),
    Case("metalness_1", "base_metalness exactly 1 (metal base; metalness fixed by the base)",
         {"base_metalness": 1.0, "base_color": (0.9, 0.7, 0.5), "specular_roughness": 0.3}, "metal",
         remedy=_METAL),
    Case("metalness_1_free", "base_metalness exactly 1 and fitted (free) on a metal base",
         {"base_metalness": 1.0, "base_color": (0.9, 0.7, 0.5), "specular_roughness": 0.3}, "metal",
         free=("base_metalness",),
         remedy=_METAL + "; a fixed base traces only its own lobe (the structure comes from the start, whose "
                "metalness is exactly 0 or 1), so a freed base_metalness has no effect on the residuals: it stays "
                "at its start clipped 2 % inside the range and is reported undetermined"),
    Case("colour_0", "base_color 0 (black dielectric)",
         {"base_color": (0.0, 0.0, 0.0), "specular_roughness": 0.3}, "dielectric",
         remedy=_BOUND + "; starting colours are clipped 2 % inside [0, 1]"),
    Case("colour_1", "base_color 1 (white dielectric)",
         {"base_color": (1.0, 1.0, 1.0), "specular_roughness": 0.3}, "dielectric",
         remedy=_BOUND + "; starting colours are clipped 2 % inside [0, 1]"),
    Case("metal_colour_0_1", "metal, base_color (1, 0, 1), specular_color (0, 1, 0)",
         {"base_metalness": 1.0, "base_color": (1.0, 0.0, 1.0), "specular_color": (0.0, 1.0, 0.0),
          "specular_roughness": 0.3}, "metal",
         remedy=_BOUND + "; the multi-start varies only specular_roughness, so a colour channel that runs into the "
                "saturated end of its sigmoid early keeps a vanishing gradient there"),
    Case("grazing_only", "lights 80-89.9 degrees from the normal (plane, 45 degree view)",
         {"base_color": (0.5, 0.4, 0.3), "specular_roughness": 0.4}, "dielectric", scene="grazing",
         remedy=_UNDET),
    Case("highlight_1e4", "base_color 1e-4 under a glossy (roughness 0.15) highlight",
         {"base_color": (1e-4, 1e-4, 1e-4), "specular_roughness": 0.15}, "dielectric",
         remedy="residuals are relative with a floor of 1 % of the mean |observed| per channel, so the highlight "
                "weighs no more than the diffuse floor; " + _UNDET),
    Case("emission_1000", "emission 1000 nits beside a 1 % albedo",
         {"base_color": (0.01, 0.01, 0.01), "specular_roughness": 0.3, "emission_luminance": 1000.0,
          "emission_color": (1.0, 0.9, 0.8)}, "dielectric+emission",
         remedy="emission_luminance is frozen at the unlit-pixel estimate and only the colour is fitted (then "
                "renormalised); the BIC floors the residual variance at " + _variance_floor() + " so that "
                "rounding noise cannot buy a layer; " + _UNDET),
    Case("film_0", "thin film weight 1, thickness 0",
         {"base_color": (0.4, 0.3, 0.2), "specular_roughness": 0.3, "thin_film_weight": 1.0,
          "thin_film_thickness": 0.0, "thin_film_ior": 2.0}, "dielectric+thin_film",
         remedy="a film of thickness 0 has no effect, so its weight and IOR are arbitrary: a fit that can set "
                "the weight to 0 at no cost removes the layer, and its thickness and IOR are then reported as "
                "disabled (the same material); " + _BOUND + "; " + _UNDET),
    Case("film_3um", "thin film weight 1, thickness 3 um",
         {"base_color": (0.4, 0.3, 0.2), "specular_roughness": 0.3, "thin_film_weight": 1.0,
          "thin_film_thickness": 3.0, "thin_film_ior": 2.0}, "dielectric+thin_film",
         remedy=(f"a fixed structure, like the search, fits the structure without the film first, then starts "
                 f"the film at the best optical thicknesses of {_film_grid()}; a 3 um film lies beyond the grid, "
                 f"and its oscillating cost has many narrow local minima")),
    Case("coat_tir", "coat_ior 2.0 over specular_ior 1.3 (the spec's TIR fix)",
         {"base_color": (0.2, 0.4, 0.6), "specular_roughness": 0.3, "specular_ior": 1.3, "coat_weight": 1.0,
          "coat_roughness": 0.1, "coat_ior": 2.0}, "dielectric+coat",
         remedy=f"a fixed structure multi-starts specular_roughness ({_MS}) and, combined with it, the coat "
                f"({_layer_starts('coat')}); under a coat of higher IOR the spec's TIR fix uses the inverted ratio, "
                f"so specular_ior 1.3 (ratio 1.3/2.0, inverted 1.54) and about 3.1 (ratio 1.54) give nearly the "
                f"same base reflection: two minima the images barely tell apart; " + _UNDET),
    Case("single_light", "a capture with a single light",
         {"base_color": (0.5, 0.3, 0.2), "specular_roughness": 0.3}, "dielectric", scene="single",
         remedy=f"multi-start over specular_roughness ({_MS}); " + _UNDET),
    Case("degenerate", "specular_weight and specular_ior both free",
         {"base_color": (0.3, 0.3, 0.3), "specular_roughness": 0.3}, "dielectric", free=("specular_weight",),
         remedy=f"by default specular_weight is frozen ({fitting.FIXED_BY_DEFAULT['specular_weight']}); "
                + _UNDET),
]
QUICK = ("roughness_0", "ior_1.0001", "grazing_only")
"""Quick cases: all of them fit the same structure with the same free parameters on the same number of
samples, so that they share one compilation."""


# ------------------------------------------------------------------------------------------ measuring

@eqx.filter_jit
def _jacobian(problem, u):
    return jax.jacfwd(problem)(u)


@eqx.filter_jit
def _bsdf_values(values, structure_holder, wo, wi):
    return evaluate_bsdf(values, wo, wi, structure_holder.structure)


class _S(eqx.Module):
    structure: Any = eqx.field(static=True)


def _nonfinite(a) -> int:
    a = np.asarray(a, dtype=float)
    return int(a.size - np.count_nonzero(np.isfinite(a)))


def _param_error(name: str, fitted, true) -> float:
    f = np.atleast_1d(np.asarray(fitted, dtype=float))
    t = np.atleast_1d(np.asarray(true, dtype=float))
    if not np.all(np.isfinite(f)):
        return float("inf")
    if PARAMETERS[name].range == (0.0, 1.0):
        return float(np.max(np.abs(f - t)))
    return float(np.max(np.abs(f - t) / np.maximum(np.abs(t), 1.0)))


def _condition(jac: np.ndarray) -> float:
    j = np.asarray(jac, dtype=float).reshape(-1, jac.shape[-1])
    if not np.all(np.isfinite(j)):
        return float("nan")
    norms = np.linalg.norm(j, axis=0)
    if j.shape[1] == 0:
        return 1.0
    if np.any(norms == 0.0):
        return float("inf")
    s = np.linalg.svd(j / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def _setup(samples, case: Case, dtype: str):
    """The fit's problem and its multi-start starting vectors (one per roughness start), as the fitter builds
    them (``fitting.build_problem``)."""
    setups = [fitting.build_problem(samples, case.structure, free=case.free, dtype=dtype,
                                    start={"specular_roughness": r}) for r in STARTS.roughness]
    problem = setups[-1].problem
    return problem, [s.u0 for s in setups], problem.partition.free, problem.structure


def measure(samples, case: Case, dtype: str) -> Dict[str, Any]:
    """Fit ``samples`` (of ``case``'s capture) in ``dtype`` and measure finiteness, convergence, conditioning."""
    truth = opf.Material(case.truth).parameters
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = opf.fit(samples, structure=case.structure, dtype=dtype, free=list(case.free))
    fit_time = time.perf_counter() - t0
    with jax.enable_x64(dtype == "float64"):
        jdt = jnp.float64 if dtype == "float64" else jnp.float32
        problem, starts, free, structure = _setup(samples, case, dtype)
        # a layer the fit removed (its weight set to 0 at no cost) leaves its inputs disabled, not free
        dropped = [k for k in free if k not in result.free]
        if set(result.free) - set(free) or not set(dropped) <= set(result.disabled):
            raise RuntimeError(f"{case.name}: the fit's free parameters {result.free} differ from the set-up's {free}")
        # BSDF at the truth, with the structure the fit traces
        tv = fitting.as_dtype_values(truth, jdt)
        bsdf = _bsdf_values(tv, _S(structure), jnp.asarray(samples.wo[:, None, :], jdt), jnp.asarray(samples.wi, jdt))
        jac_start = sum(_nonfinite(_jacobian(problem, u0)) for u0 in starts)
        fitted = result.parameters
        u = problem.partition.pack(fitting.as_dtype_values(fitted, jdt), dtype=jdt)
        jac = np.asarray(_jacobian(problem, u))
        r = np.asarray(problem(u), dtype=float)
        cost = 0.5 * float(np.sum(r * r))
    jac = jac.reshape(-1, jac.shape[-1])
    keep = [lab.split("[")[0] not in dropped for lab in problem.partition.labels()]
    jac_fit = jac[:, keep]  # the conditioning of what the fit still solves for
    solve_bad = (_nonfinite(u) + _nonfinite([result.candidate.cost, cost]) + _nonfinite(result.predicted)
                 + sum(_nonfinite(fitted[k]) for k in free))
    # ... and the weight of a removed layer is arbitrary too (the layer without effect, e.g. a film of thickness 0)
    removed = {w for layer, w in fitting.LAYER_WEIGHT.items()
               if getattr(structure, layer) and not getattr(result.structure, layer)}
    errors = {k: _param_error(k, fitted[k], truth[k]) for k in free if k not in dropped and k not in removed}
    worst = max(errors, key=errors.get) if errors else ""
    obs = np.asarray(samples.observed, dtype=float)
    lum = obs.mean(axis=1)
    lit = lum > 0
    dyn = float(lum.max() / np.median(lum[lit])) if lit.any() else float("nan")
    return {
        "case": case.name, "dtype": dtype, "what": case.what, "structure": case.structure,
        "samples": len(samples), "free": len(jac[0]) if jac.size else 0,
        "dynamic_range": dyn,
        "bsdf_nonfinite": _nonfinite(bsdf), "bsdf_values": int(np.asarray(bsdf).size),
        "jac_start_nonfinite": jac_start, "jac_solution_nonfinite": _nonfinite(jac), "jac_entries": int(jac.size),
        "solve_nonfinite": solve_bad, "converged": bool(result.converged), "iterations": int(result.iterations),
        "cost": cost, "relative_rmse": float(result.metrics["relative_rmse"]),
        "condition": _condition(jac_fit), "max_error": errors.get(worst, 0.0), "worst": worst,
        "worst_fitted": fitted.get(worst), "worst_true": truth.get(worst),
        "undetermined": ";".join(k for k in result.undetermined if k in free),
        "dropped": ";".join(dropped),
        "misfit": ("-" if result.whiteness is None or result.whiteness.pairs < fitting.NoiseConfig().min_pairs else
                   "yes" if any(w.startswith(fitting.MISFIT) for w in result.warnings) else "no"),
        "fit_time": fit_time,
    }


def hard_reasons(row: Dict[str, Any]) -> List[str]:
    out = []
    bad = row["bsdf_nonfinite"] + row["jac_start_nonfinite"] + row["jac_solution_nonfinite"] + row["solve_nonfinite"]
    if bad:
        out.append(f"{bad} non-finite values")
    if not row["converged"]:
        out.append(f"not converged in {row['iterations']} iterations")
    c = row["condition"]
    if not (c <= COND_LIMIT):
        out.append("condition number " + ("infinite (a column of J is zero)" if c == float("inf") else
                                          "NaN" if c != c else f"{c:.1e}"))
    if not (row["max_error"] <= ERROR_LIMIT):
        u = f" (undetermined: {row['undetermined'].replace(';', ', ')})" if row["undetermined"] else ""
        fit = (f", at a fit of relative RMSE {row['relative_rmse']:.2g}" if row["relative_rmse"] > 1e-3 else
               f", although the fit's relative RMSE is {row['relative_rmse']:.1g}")
        out.append(f"error {row['max_error']:.2g} in {row['worst']}{u}{fit}")
    return out


# ------------------------------------------------------------------------------------------ output

def _fmt_value(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{c:.3g}" for c in v) + ")"
    return f"{float(v):.4g}"


def table(rows: List[Dict[str, Any]]) -> str:
    lines = ["| case | dtype | structure (free entries) | non-finite BSDF / J start / J solution / solve | converged (iter.) "
             "| relative RMSE | cond(J) | max error (parameter: fitted / true) | undetermined | misfit reported "
             "| fit time |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        err = (f"{r['max_error']:.2g} ({r['worst']}: {_fmt_value(r['worst_fitted'])} / {_fmt_value(r['worst_true'])})"
               if r["worst"] else "-")
        lines.append(
            f"| {r['case']} | {r['dtype']} | {r['structure']} ({r['free']}) | {r['bsdf_nonfinite']} / "
            f"{r['jac_start_nonfinite']} / {r['jac_solution_nonfinite']} / {r['solve_nonfinite']} | "
            f"{'yes' if r['converged'] else 'NO'} ({r['iterations']}) | {r['relative_rmse']:.1e} | "
            f"{r['condition']:.1e} | {err} | "
            f"{r['undetermined'].replace(';', ', ') or '-'} | {r['misfit']} | {r['fit_time']:.1f} s |")
    return "\n".join(lines)


def summary(rows: List[Dict[str, Any]], cases: Sequence[Case]) -> str:
    by_case = {c.name: c for c in cases}
    hard, easy = [], []
    for name in dict.fromkeys(r["case"] for r in rows):
        reasons = {r["dtype"]: hard_reasons(r) for r in rows if r["case"] == name}
        if any(reasons.values()):
            hard.append((name, reasons))
        else:
            easy.append(name)
    total_bad = sum(r["bsdf_nonfinite"] + r["jac_start_nonfinite"] + r["jac_solution_nonfinite"]
                    + r["solve_nonfinite"] for r in rows)
    n_values = sum(r["bsdf_values"] for r in rows)
    n_jac = sum(r["jac_entries"] for r in rows)
    out = [f"Over all {len(rows)} fits ({len(set(r['case'] for r in rows))} cases x "
           f"{len(set(r['dtype'] for r in rows))} dtypes), {total_bad} non-finite values were found "
           f"({n_values} BSDF values at the truth, {n_jac} Jacobian entries at the solutions, plus the Jacobians "
           f"at {len(STARTS.roughness)} starts per fit). A case is hard when a value is non-finite, the fit "
           f"does not converge, cond(J) > {COND_LIMIT:.0e} or the largest parameter error exceeds {ERROR_LIMIT}."]
    above = [r for r in rows if r["relative_rmse"] > SEARCH.significance]
    out[0] += (f" Of the {len(above)} fits that end above a relative RMSE of {SEARCH.significance:g}, "
               f"{sum(r['misfit'] == 'yes' for r in above)} report in their warnings a misfit that is not noise "
               f"(\"misfit reported\"; '-': too few neighbouring pixels in the subset to tell; below it none can).")
    if easy:
        out.append(f"Not hard in either dtype: {', '.join(easy)}.")
    if hard:
        out.append(f"Hard ({len(hard)} of {len(hard) + len(easy)}):")
        for name, reasons in hard:
            parts = "; ".join(f"{dt}: {', '.join(rs) if rs else 'fine'}" for dt, rs in reasons.items())
            out.append(f"* **{name}** ({by_case[name].what}) — {parts}. What the fitter does: "
                       f"{by_case[name].remedy}.")
    return "\n".join(out[:2]) + ("\n\n" + "\n".join(out[2:]) if len(out) > 2 else "")


def write_outputs(rows, cases, out: Path, stem: str, size: int, n_samples: int) -> str:
    out.mkdir(parents=True, exist_ok=True)
    head = (f"Written by `python experiments/stability.py`: {size}x{size}-pixel captures rendered with our BSDF "
            f"(sphere with {len(SPHERE_LIGHTS)} directional lights unless stated; a random subset of at most "
            f"{n_samples} samples of each), each fitted with its true "
            f"structure (`opf.fit(samples, structure=..., dtype=...)`, default solver and multi-start). "
            f"Non-finite counts: BSDF values at the truth over the samples / entries of the residual Jacobian at "
            f"the {len(STARTS.roughness)} starts / at the solution / in the solve's outcome. cond(J): 2-norm "
            f"condition number of the column-scaled Jacobian at the solution. Error: absolute for [0, 1] "
            f"parameters, relative to max(|truth|, 1) otherwise, the largest over the free parameters.")
    cases_text = "\n".join(f"* `{c.name}`: {c.what}; structure {c.structure}"
                           + (f", also free: {', '.join(c.free)}" if c.free else "")
                           + (f"; scene: {c.scene}" if c.scene != "sphere" else "")
                           + f"; max/median pixel {next(r['dynamic_range'] for r in rows if r['case'] == c.name):.3g}"
                           for c in cases)
    text = f"{head}\n\n{cases_text}\n\n{table(rows)}\n\n{summary(rows, cases)}\n"
    (out / f"{stem}.md").write_text(text, encoding="utf-8")
    keys = list(rows[0].keys())
    with open(out / f"{stem}.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (_fmt_value(v) if isinstance(v, tuple) else v) for k, v in r.items()})
    plot(rows, out / f"{stem}.png")
    return text


def plot(rows: List[Dict[str, Any]], path: Path) -> None:
    """Per case and dtype: the largest parameter error and cond(J), with the limits that make a case hard."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["case"] for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.35 * len(names)), 5.5), sharex=True)
    for dtype, marker in (("float32", "o"), ("float64", "x")):
        sel = [r for r in rows if r["dtype"] == dtype]
        xs = [names.index(r["case"]) for r in sel]
        err = [min(max(float(r["max_error"]), 1e-8), 1e2) for r in sel]
        cond = [min(float(r["condition"]), 1e18) if float(r["condition"]) == float(r["condition"]) else 1e18
                for r in sel]
        axes[0].scatter(xs, err, marker=marker, label=dtype)
        axes[1].scatter(xs, cond, marker=marker, label=dtype)
    axes[0].axhline(ERROR_LIMIT, color="k", lw=0.8)
    axes[1].axhline(COND_LIMIT, color="k", lw=0.8)
    axes[0].set_ylabel("max parameter error")
    axes[1].set_ylabel("cond(J) (inf drawn at 1e18)")
    for ax in axes:
        ax.set_yscale("log")
    axes[0].legend()
    axes[1].set_xticks(range(len(names)))
    axes[1].set_xticklabels(names, rotation=90, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)} in float32; README untouched")
    ap.add_argument("--only", nargs="*", help="run only these cases (README untouched)")
    ap.add_argument("--size", type=int, default=None, help="capture size in pixels (default 24, quick 16)")
    ap.add_argument("--samples", type=int, default=None,
                    help="random subset of this many samples per capture (default 2400, quick 1200)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--replot", action="store_true", help="only redraw DIR/stability.png from DIR/stability.csv")
    args = ap.parse_args(argv)
    if args.replot:
        with open(Path(args.out) / "stability.csv", encoding="utf-8") as fh:
            plot(list(csv.DictReader(fh)), Path(args.out) / "stability.png")
        return 0
    cases = [c for c in CASES if (not args.quick or c.name in QUICK) and (not args.only or c.name in args.only)]
    if not cases:
        raise SystemExit(f"no case selected; cases: {', '.join(c.name for c in CASES)}")
    dtypes = ("float32",) if args.quick else DTYPES
    size = args.size or (16 if args.quick else 24)
    n_samples = args.samples or (1200 if args.quick else 2400)
    rows: List[Dict[str, Any]] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="openpbr-stability-") as tmp:
        for case in cases:
            scene = Path(tmp) / f"{case.name}.scene.json"
            scene.write_text(json.dumps(scene_for(case.scene, size)))
            folder = Path(tmp) / case.name
            opf.write_capture(folder, opf.Material(case.truth), scene)
            # a fixed number of samples per capture: cases of one structure share their compilations
            samples = opf.load_samples(folder).subsample(n_samples)
            for dt in dtypes:
                row = measure(samples, case, dt)
                rows.append(row)
                print(f"{case.name:18s} {dt}  bad {row['bsdf_nonfinite']}/{row['jac_start_nonfinite']}/"
                      f"{row['jac_solution_nonfinite']}/{row['solve_nonfinite']}  conv {row['converged']} "
                      f"({row['iterations']})  cond {row['condition']:.2e}  err {row['max_error']:.2g} "
                      f"{row['worst']}  {row['fit_time']:.1f} s  [{time.perf_counter() - t0:.0f} s]", flush=True)
    stem = "stability_quick" if args.quick else "stability"
    text = write_outputs(rows, cases, Path(args.out), stem, size, n_samples)
    if not args.quick and not args.only:
        replace_section("stability", text)
    print(f"wrote {Path(args.out) / (stem + '.md')} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
