"""Recovery across the OpenPBR example materials: render every opaque example, fit it with the CLI's defaults.

    python experiments/recovery.py [--examples DIR] [--quick] [--limit N] [--jobs N] [--size PX]
                                   [--noise SIGMA] [--cache DIR] [--out DIR]

Every *opaque* example of the specification (transmission_weight 0, subsurface_weight 0 and
geometry_opacity 1 after ``Material.load``) is rendered with our BSDF into a capture (a sphere under an
orthographic camera, 64x64 pixels, 12 directional lights: the set-up of data_synthetic/), once clean and
once with 1 % multiplicative Gaussian noise (``write_capture(..., noise=0.01)``), and fitted with
``python -m openpbr_fit fit FOLDER -o out.json --force --quiet`` in a fresh process: the command line's
default settings (structure search, multi-start, float32, LM).  All fits of a run share one persistent
JAX compilation cache (``XDG_CACHE_HOME``; the CLI keeps it in ``$XDG_CACHE_HOME/openpbr-fit/jax``), a
temporary folder unless ``--cache DIR`` names one to keep.

Compared parameters: base_color, specular_roughness and specular_roughness_anisotropy always; for a
dielectric also base_diffuse_roughness, specular_color and specular_ior; for a metal specular_color;
every parameter of a layer the truth has (coat, fuzz, thin film, emission); the weight of a layer the
fit added; and whatever else the truth sets to a non-default value.  Tolerances: parameters with range
[0, 1] (weights, colours, roughness) within 0.01 absolute (0.03 with noise); IORs and the thin film's
thickness within 2 % relative; emission compared as the emitted radiance luminance x colour, within
2 % relative per channel.  A material is *recovered* when its structure is right and every compared
parameter is within tolerance; a compared parameter that the fit reports as undetermined (``fit.undetermined``:
the capture cannot tell its values apart) is shown but not held against it, and counted.  The summary also
counts the fits whose ``fit.warnings`` report a misfit that is not noise (with the right structure, on clean
data, below the significance floor, and on noisy data, white, a fit should not report one).

Writes DIR/recovery.md, DIR/recovery.csv and the docs section (experiments/_docs.py) ``recovery`` (not with ``--limit`` or
``--quick``; ``--quick``: 2 materials, clean only, 32 px, DIR/recovery_quick.md/.csv).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from openpbr_fit import irrelevant as disabled  # noqa: E402  (what the fitter freezes)
from openpbr_fit.fitting import MISFIT  # noqa: E402
from openpbr_fit._parameters import PARAMETERS, defaults  # noqa: E402
from _docs import replace_section  # noqa: E402

NOISE = 0.01
QUICK_MATERIALS = ("open_pbr_gray_card", "open_pbr_toner_black")
# 12 directional lights (angle from the view axis, azimuth, illuminance): the set-up of data_synthetic/
LIGHTS = [
    (0, 0, (3.0, 3.0, 3.0)), (20, 30, (3.0, 3.0, 3.0)), (25, 200, (3.6, 3.0, 2.4)), (35, 110, (3.0, 3.0, 3.0)),
    (40, 300, (2.4, 3.0, 3.6)), (50, 60, (3.0, 3.0, 3.0)), (50, 240, (3.0, 3.3, 2.7)), (55, 150, (3.0, 3.0, 3.0)),
    (60, 330, (3.0, 3.0, 3.0)), (65, 20, (3.0, 3.0, 3.0)), (75, 180, (3.0, 3.0, 3.0)), (80, 270, (3.0, 3.0, 3.0)),
]
LAYER_WEIGHT = {"coat": "coat_weight", "fuzz": "fuzz_weight", "thin_film": "thin_film_weight",
                "emission": "emission_luminance", "anisotropic": "specular_roughness_anisotropy"}
LAYER_PARAMETERS = {
    "coat": ("coat_weight", "coat_color", "coat_roughness", "coat_ior"),
    "fuzz": ("fuzz_weight", "fuzz_color", "fuzz_roughness"),
    "thin_film": ("thin_film_weight", "thin_film_thickness", "thin_film_ior"),
    "emission": ("emission",),
    "anisotropic": (),
}
ALWAYS = ("base_color", "specular_roughness", "specular_roughness_anisotropy")
BY_BASE = {"dielectric": ("base_diffuse_roughness", "specular_color", "specular_ior"),
           "metal": ("specular_color",)}
RELATIVE = ("specular_ior", "coat_ior", "thin_film_ior", "thin_film_thickness", "emission")
IGNORED = ("emission_luminance", "emission_color", "base_metalness", "geometry_thin_walled")
"""Not compared by themselves: emission as L x colour, metalness and thin-walled through the structure."""


# ------------------------------------------------------------------------------------------ inputs

def default_examples() -> Path:
    shared = ROOT.parent / "shared" / "openpbr-spec" / "examples"
    return shared if shared.is_dir() else ROOT / "tests" / "data" / "openpbr_spec" / "examples"


def opaque_examples(folder: Path) -> List[Tuple[str, Dict[str, Any]]]:
    """(stem, parameters) of every opaque example, in name order."""
    out = []
    for path in sorted(Path(folder).glob("*.mtlx")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = opf.Material.load(path).parameters
        if (values["transmission_weight"] == 0.0 and values["subsurface_weight"] == 0.0
                and values["geometry_opacity"] == 1.0):
            out.append((path.stem, values))
    return out


def _direction(theta_deg: float, phi_deg: float) -> List[float]:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def sphere_scene(size: int) -> dict:
    return {
        "format": "openpbr-capture", "version": 1, "color_space": "lin_ap1",
        "camera": {"type": "orthographic", "position": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0],
                   "up": [0.0, 1.0, 0.0], "width": size, "height": size, "ortho_height": 2.2},
        "geometry": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "tangent_axis": [0.0, 1.0, 0.0]},
        "images": [{"file": f"images/{k:03d}.exr", "exposure": 1.0,
                    "lights": [{"type": "directional", "direction": _direction(t, p), "illuminance": list(e)}]}
                   for k, (t, p, e) in enumerate(LIGHTS)],
    }


# ------------------------------------------------------------------------------------------ comparing

def layers_of(values: Dict[str, Any]) -> Tuple[str, ...]:
    s = opf.structure_of(values)
    return tuple(sorted(layer for layer in LAYER_WEIGHT if getattr(s, layer)))


def structure_label(values: Dict[str, Any]) -> str:
    base = "metal" if float(values["base_metalness"]) == 1.0 else "dielectric"
    return "+".join((base,) + layers_of(values))


def _as_array(v) -> np.ndarray:
    return np.atleast_1d(np.asarray(v, dtype=float))


def compared(truth: Dict[str, Any], fitted: Dict[str, Any]) -> List[str]:
    """The parameters to compare for this truth (and the weights of layers only the fit has)."""
    base = "metal" if float(truth["base_metalness"]) == 1.0 else "dielectric"
    names = list(ALWAYS) + list(BY_BASE[base])
    for layer in layers_of(truth):
        names += LAYER_PARAMETERS[layer]
    for layer in layers_of(fitted):
        if layer not in layers_of(truth):
            names.append("emission" if layer == "emission" else LAYER_WEIGHT[layer])
    d = defaults()
    off = disabled({k: v for k, v in truth.items() if PARAMETERS[k].type != "color3"})
    names += [k for k in PARAMETERS if k in truth and k not in off and k not in IGNORED
              and PARAMETERS[k].is_numeric and truth[k] != d[k]
              and not k.startswith(("transmission_", "subsurface_", "geometry_"))]
    names = list(dict.fromkeys(n for n in names if n == "emission" or n not in off))
    return names


def value_of(values: Dict[str, Any], name: str) -> np.ndarray:
    if name == "emission":
        return float(values["emission_luminance"]) * _as_array(values["emission_color"])
    return _as_array(values[name])


def error_of(name: str, fitted: np.ndarray, true: np.ndarray) -> float:
    """Absolute error for [0, 1] parameters, relative error for IORs, thickness and emission."""
    if not np.all(np.isfinite(fitted)):
        return float("inf")
    if name in RELATIVE:
        return float(np.max(np.abs(fitted - true) / np.maximum(np.abs(true), 1e-6)))
    return float(np.max(np.abs(fitted - true)))


def tolerance(name: str, noisy: bool) -> float:
    return 0.02 if name in RELATIVE else (0.03 if noisy else 0.01)


def _fmt(v: np.ndarray) -> str:
    return f"{v[0]:.3g}" if v.size == 1 else "(" + ", ".join(f"{c:.3g}" for c in v) + ")"


# ------------------------------------------------------------------------------------------ running

def fit_capture(folder: Path, out_json: Path, cache: Path) -> Dict[str, Any]:
    """`python -m openpbr_fit fit FOLDER -o OUT --force --quiet` in a fresh process with a shared cache."""
    env = dict(os.environ, XDG_CACHE_HOME=str(cache))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "openpbr_fit", "fit", str(folder), "-o", str(out_json), "--force",
                           "--quiet"], env=env, capture_output=True, text=True, cwd=str(ROOT))
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3) or not out_json.exists():
        return {"error": (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1], "wall": wall,
                "rc": proc.returncode}
    doc = json.loads(out_json.read_text(encoding="utf-8"))
    return {"doc": doc, "wall": wall, "rc": proc.returncode}


def evaluate(name: str, noise: float, truth: Dict[str, Any], run: Dict[str, Any]) -> Dict[str, Any]:
    noisy = noise > 0
    row: Dict[str, Any] = {"material": name, "noise": noise, "true_structure": structure_label(truth),
                           "wall_s": run["wall"]}
    if "error" in run:
        row.update(chosen="(failed)", structure_ok=False, relative_rmse=float("nan"), compile_s=float("nan"),
                   fit_s=float("nan"), converged=False, recovered=False, worst="", worst_error=float("inf"),
                   out_of_tolerance=run["error"], parameters="", se_count=0, se_within_2=0, se_within_3=0,
                   misfit=False)
        return row
    doc = run["doc"]
    fit = doc["fit"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitted = opf.Material(doc["parameters"]).parameters
    chosen = fit["structure"]
    names = compared(truth, fitted)
    details, bad, worst, worst_err = [], [], "", -1.0
    undetermined = set(fit.get("undetermined", {}))
    for n in names:
        f, t = value_of(fitted, n), value_of(truth, n)
        e = error_of(n, f, t)
        if n in undetermined:  # reported as not determined by the capture: not held against the fit
            details.append(f"{n} {_fmt(f)} / {_fmt(t)} (undetermined)")
            continue
        within = e <= tolerance(n, noisy)
        details.append(f"{n} {_fmt(f)} / {_fmt(t)}" + ("" if within else " ✗"))
        if not within:
            bad.append(n)
        # the worst relative to its tolerance
        if e / tolerance(n, noisy) > worst_err:
            worst, worst_err = n, e / tolerance(n, noisy)
    structure_ok = chosen == row["true_structure"]
    # the errors in units of the fit's own standard errors (compared values that have one, right structure)
    z: List[float] = []
    for n in names if structure_ok else ():
        se = fit.get("std_errors", {}).get(n)
        if n in undetermined or se is None:
            continue
        e = np.abs(np.atleast_1d(value_of(fitted, n) - value_of(truth, n)))
        z += [float(a / b) for a, b in zip(e, np.atleast_1d(np.asarray(se, dtype=float))) if b > 0]
    row.update(se_count=len(z), se_within_2=sum(x <= 2.0 for x in z), se_within_3=sum(x <= 3.0 for x in z))
    row.update(chosen=chosen, structure_ok=structure_ok, relative_rmse=float(fit["metrics"]["relative_rmse"]),
               compile_s=float(fit.get("compile_time_s", float("nan"))), fit_s=float(fit.get("wall_time_s", float("nan"))),
               converged=bool(fit.get("converged")), recovered=structure_ok and not bad, worst=worst,
               worst_error=error_of(worst, value_of(fitted, worst), value_of(truth, worst)) if worst else 0.0,
               out_of_tolerance=", ".join(bad), parameters="; ".join(details),
               misfit=any(w.startswith(MISFIT) for w in fit.get("warnings", ())))
    return row


# ------------------------------------------------------------------------------------------ output

def tables(rows: List[Dict[str, Any]]) -> Tuple[str, str]:
    short = ["| material | noise | true structure | chosen | relative RMSE | wall (fit, compile) | recovered | "
             "what is off |", "|---|---|---|---|---|---|---|---|"]
    full = ["| material | noise | chosen / true structure | parameters (fitted / true; ✗ out of tolerance) |",
            "|---|---|---|---|"]
    for r in rows:
        ch = r["chosen"] + ("" if r["structure_ok"] else " (differs)")
        short.append(f"| {r['material'].removeprefix('open_pbr_')} | {100 * r['noise']:.0f} % | {r['true_structure']} | "
                     f"{ch} | {r['relative_rmse']:.2e} | {r['wall_s']:.1f} s ({r['fit_s']:.1f} s, {r['compile_s']:.1f} s) "
                     f"| {'yes' if r['recovered'] else 'no'} | {why(r) or '-'} |")
        full.append(f"| {r['material'].removeprefix('open_pbr_')} | {100 * r['noise']:.0f} % | {ch} / "
                    f"{r['true_structure']} | {r['parameters']} |")
    return "\n".join(short), "\n".join(full)


def summary(rows: List[Dict[str, Any]]) -> str:
    lines = []
    for noisy in (False, True):
        sel = [r for r in rows if (r["noise"] > 0) == noisy]
        if not sel:
            continue
        tol = "0.03" if noisy else "0.01"
        label = f"with {100 * sel[0]['noise']:.0f} % noise" if noisy else "clean"
        counts: Dict[str, int] = {}
        for r in sel:
            for n in filter(None, (x.strip() for x in r["out_of_tolerance"].split(","))):
                counts[n] = counts.get(n, 0) + 1
        often = ", ".join(f"{n} ({c})" for n, c in sorted(counts.items(), key=lambda t: -t[1])[:6])
        n_undet = sum(r["parameters"].count("(undetermined)") for r in sel)
        lines.append(
            f"* {label}: {sum(r['recovered'] for r in sel)} of {len(sel)} materials recovered (structure right and "
            f"every compared parameter within tolerance: weights/colours/roughness {tol}, IORs, thickness and "
            f"emission 2 %); structure right for {sum(r['structure_ok'] for r in sel)} of {len(sel)}; "
            f"converged {sum(r['converged'] for r in sel)} of {len(sel)}"
            + (f"; most often out of tolerance: {often}" if often else "")
            + f"; compared parameters reported undetermined (not counted): {n_undet}"
            + f"; a misfit that is not noise reported for {sum(bool(r['misfit']) for r in sel)} of {len(sel)} "
              f"({sum(bool(r['misfit']) for r in sel if r['structure_ok'])} of "
              f"{sum(r['structure_ok'] for r in sel)} with the structure right)"
            + (f"; errors in units of the fit's standard errors (each channel of a compared value that has one, "
               f"structure right): {sum(int(r['se_within_2']) for r in sel)} of {sum(int(r['se_count']) for r in sel)} "
               f"within 2, {sum(int(r['se_within_3']) for r in sel)} within 3 (nominal 95 % and 99.7 %)"
               if noisy else "") + ".")
    walls = np.array([r["wall_s"] for r in rows])
    lines.append(f"* wall time per fit (fresh process, shared compilation cache): median {np.median(walls):.1f} s, "
                 f"max {walls.max():.1f} s, total {walls.sum():.0f} s for {len(rows)} fits.")
    return "\n".join(lines)


def write_outputs(rows, out: Path, stem: str, head: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    short, full = tables(rows)
    readme = f"{head}\n\n{summary(rows)}\n\n{short}\n"
    text = f"{readme}\nFitted against true values of the compared parameters:\n\n{full}\n"
    (out / f"{stem}.md").write_text(text, encoding="utf-8")
    with open(out / f"{stem}.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / f"{stem}.png")
    return readme


def plot(rows: List[Dict[str, Any]], path: Path) -> None:
    """Per material, the worst compared parameter's error over its tolerance (clean and noisy): 1 is the limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["material"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.22 * len(names)), 4.0))
    for noisy, marker, label in ((False, "o", "clean"), (True, "x", "with noise")):
        xs, ys = [], []
        for r in rows:
            if (float(r["noise"]) > 0) != noisy:
                continue
            worst, err = r["worst"], float(r["worst_error"])
            ratio = err / tolerance(worst, noisy) if worst else 0.0
            xs.append(names.index(r["material"]))
            ys.append(min(max(ratio, 1e-4), 1e3) if math.isfinite(ratio) else 1e3)
        if xs:
            ax.scatter(xs, ys, marker=marker, label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([n.replace("open_pbr_", "") for n in names], rotation=90, fontsize=6)
    ax.set_ylabel("worst parameter error / tolerance")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def why(row: Dict[str, Any]) -> str:
    """Why a material is not recovered, in words."""
    parts = ([] if row["structure_ok"] else ["structure"]) + ([row["out_of_tolerance"]] if row["out_of_tolerance"] else [])
    return ", ".join(parts)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", default=None, help="folder of OpenPBR example .mtlx files (default: "
                    "../shared/openpbr-spec/examples beside the repository, else tests/data/openpbr_spec/examples)")
    ap.add_argument("--quick", action="store_true", help=f"{len(QUICK_MATERIALS)} materials, clean, 32 px; no README")
    ap.add_argument("--limit", type=int, default=None, help="only the first N opaque materials (no README)")
    ap.add_argument("--readme", action="store_true", help="write the README section even for a --limit run")
    ap.add_argument("--jobs", type=int, default=1, help="fits run in parallel (default 1)")
    ap.add_argument("--size", type=int, default=None, help="capture size in pixels (default 64, quick 32)")
    ap.add_argument("--noise", type=float, default=NOISE, help="relative noise of the noisy captures (default 0.01)")
    ap.add_argument("--cache", default=None, help="compilation cache folder to keep (XDG_CACHE_HOME of the fits); "
                    "default: a temporary folder shared by this run's fits")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--replot", action="store_true", help="only redraw DIR/recovery.png from DIR/recovery.csv")
    args = ap.parse_args(argv)
    if args.replot:
        with open(Path(args.out) / "recovery.csv", encoding="utf-8") as fh:
            plot(list(csv.DictReader(fh)), Path(args.out) / "recovery.png")
        return 0
    examples = Path(args.examples) if args.examples else default_examples()
    materials = opaque_examples(examples)
    if not materials:
        raise SystemExit(f"{examples}: no opaque example materials")
    if args.quick:
        materials = [m for m in materials if m[0] in QUICK_MATERIALS]
    available = len(materials)
    if args.limit is not None:
        materials = materials[:args.limit]
    size = args.size or (32 if args.quick else 64)
    noises = (0.0,) if args.quick else (0.0, args.noise)
    t_start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="openpbr-recovery-"))
    cache = Path(args.cache) if args.cache else tmp / "cache"
    try:
        scene = tmp / "scene.json"
        scene.write_text(json.dumps(sphere_scene(size)), encoding="utf-8")
        jobs = []
        for i, (name, truth) in enumerate(materials):
            for noise in noises:
                folder = tmp / f"{name}_{int(round(noise * 1000)):03d}"
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    opf.write_capture(folder, opf.Material(truth), scene, noise=noise, seed=i)
                jobs.append((name, noise, truth, folder))

        def work(job):
            name, noise, truth, folder = job
            row = evaluate(name, noise, truth, fit_capture(folder, folder.with_suffix(".json"), cache))
            print(f"{name.removeprefix('open_pbr_'):22s} noise {noise:.2f}  {row['chosen']:40s} "
                  f"(true {row['true_structure']})  rel RMSE {row['relative_rmse']:.2e}  {row['wall_s']:.1f} s  "
                  f"{'recovered' if row['recovered'] else 'NOT recovered: ' + why(row)}", flush=True)
            return row

        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            rows = list(pool.map(work, jobs))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t_start
    subset = "" if len(materials) == available else f" (the first {len(materials)} of {available}: --limit)"
    head = (f"Written by `python experiments/recovery.py{'' if not subset else f' --limit {len(materials)} --readme'}`: "
            f"{len(materials)}{subset} opaque example materials of the "
            f"specification ({examples.name}/), each rendered with our BSDF into a {size}x{size} sphere capture "
            f"with {len(LIGHTS)} lights" + ("" if args.quick else f", clean and with {100 * args.noise:g} % noise")
            + f", and fitted by `openpbr-fit fit FOLDER` with its default settings in a fresh process "
            f"({args.jobs} at a time, {os.cpu_count()} CPU cores, one compilation cache for the run; "
            f"{total:.0f} s in all). Compared: base_color, specular_roughness and its anisotropy; a dielectric's "
            f"base_diffuse_roughness, specular_color and specular_ior; a metal's specular_color; the truth's "
            f"layers' parameters; the weight of a layer only the fit has; anything else the truth sets.")
    stem = "recovery_quick" if args.quick else "recovery"
    text = write_outputs(rows, Path(args.out), stem, head)
    if not args.quick and (args.limit is None or args.readme):
        replace_section("recovery", text)
    print(f"wrote {Path(args.out) / (stem + '.md')} in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
