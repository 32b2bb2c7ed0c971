"""Wall time of `openpbr-fit fit` on every data_synthetic capture, cold and with a warm compilation cache.

    python experiments/bench_fit.py [--only NAME ...] [--quick] [--out DIR]

Each capture is fitted twice in fresh processes with the CLI's default settings: first with an empty
cache (cold: tracing and compiling included), then again (warm: JAX's persistent compilation cache and
the fitter's stored executables, see openpbr_fit/_aot.py).  A warm run whose result differs from the
cold one's is marked in the table.  A third pass fits every capture once more, in the table's order,
with one cache shared by all of them (a user fitting one capture after another): the compiled
functions do not depend on a capture's size, so a capture whose structures an earlier one compiled
runs warm.  The table gives the
chosen structure against the true one (from ground_truth.json), the relative RMSE of the fitted
images, the wall and compile times.  A second table does the same (cold and warm) for noisy variants of
the captures with a metal base or a layer: each rendered again from its ground_truth.json in its own
scene with 1 % multiplicative noise (``write_capture(..., noise=0.01, seed=1)``), where the search ends
at the noise instead of the floor.  Writes experiments/results/bench_fit.md and the docs section (experiments/_docs.py)
`fit-timing`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from _docs import replace_section  # noqa: E402

LAYER_OF = {"coat_weight": "coat", "fuzz_weight": "fuzz", "thin_film_weight": "thin_film",
            "emission_luminance": "emission", "specular_roughness_anisotropy": "anisotropic"}


def true_structure(gt: dict) -> str:
    p = gt["parameters"]
    base = "metal" if p.get("base_metalness", 0.0) == 1.0 else "dielectric"
    layers = sorted(layer for k, layer in LAYER_OF.items() if p.get(k, 0.0) > 0)
    return "+".join([base] + layers)


def run(folder: Path, cache: Path, out: Path) -> dict:
    env = dict(os.environ, XDG_CACHE_HOME=str(cache))
    out.unlink(missing_ok=True)  # a failed run must not leave the previous run's result behind
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "openpbr_fit", "fit", str(folder), "-o", str(out), "--quiet"],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3) or not out.exists():  # (3: complete outputs of a fit that did not converge)
        raise RuntimeError(f"{folder}: fit failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
    fit = json.loads(out.read_text())["fit"]
    structure = fit["structure"] + ("" if fit["converged"] else " (not converged)")
    return {"wall": wall, "compile": fit["compile_time_s"], "structure": structure,
            "rel_rmse": fit["metrics"]["relative_rmse"], "rc": proc.returncode}


NOISE = 0.01
NOISY_VARIANTS = ("anisotropic_metal", "coated", "emissive", "fuzzy_fabric", "metal", "thin_film")


def noisy_variant(folder: Path, out: Path) -> Path:
    """The capture at ``folder`` rendered again from its ground truth, in its scene, with 1 % noise."""
    import openpbr_fit as opf

    material = opf.Material.load(folder / "ground_truth.json")
    return opf.write_capture(out, material, folder, noise=NOISE, seed=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "data_synthetic"))
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--quick", action="store_true", help="only the plastic capture, cold")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = ap.parse_args(argv)
    # the captures of one material (a ground_truth.json; the spatially varying ones have a ground_truth/ folder)
    names = sorted(p.name for p in Path(args.data).iterdir() if (p / "ground_truth.json").exists())
    if args.quick:
        names = ["plastic"]
    elif args.only:
        names = [n for n in names if n in args.only]
    rows = ["| capture | true structure | chosen | relative RMSE | cold wall (compile) | warm wall | "
            "after the ones above (shared cache) |",
            "|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        shared = {}
        for name in names if not args.quick else ():  # the shared-cache pass (first: nothing else is running)
            shared[name] = run(Path(args.data) / name, Path(tmp) / "shared", Path(tmp) / f"{name}.json")
            print(f"{name}: {shared[name]['wall']:.1f} s with the shared cache", flush=True)
        for name in names:
            folder = Path(args.data) / name
            gt = json.loads((folder / "ground_truth.json").read_text())
            cache = Path(tmp) / name
            cold = run(folder, cache, Path(tmp) / f"{name}.json")
            warm = None if args.quick else run(folder, cache, Path(tmp) / f"{name}.json")
            truth = true_structure(gt)
            ok = "" if cold["structure"].split(" ")[0] == truth else " (differs)"
            warm_text = "-" if warm is None else f"{warm['wall']:.1f} s"
            if warm is not None and (warm["structure"] != cold["structure"]
                                     or abs(warm["rel_rmse"] - cold["rel_rmse"]) > 1e-6 * max(cold["rel_rmse"], 1e-9)):
                warm_text += f" (differs: {warm['structure']}, {warm['rel_rmse']:.2e})"
            sh = shared.get(name)
            sh_text = "-" if sh is None else f"{sh['wall']:.1f} s" + (
                "" if sh["structure"] == cold["structure"] else f" (differs: {sh['structure']})")
            rows.append(f"| {name} | {truth} | {cold['structure']}{ok} | {cold['rel_rmse']:.2e} | "
                        f"{cold['wall']:.1f} s ({cold['compile']:.1f} s) | {warm_text} | {sh_text} |")
            print(rows[-1], flush=True)
        noisy_rows = ["| capture, 1 % noise | true structure | chosen | relative RMSE | cold wall (compile) | "
                      "warm wall |", "|---|---|---|---|---|---|"]
        for name in [n for n in NOISY_VARIANTS if n in names] if not args.quick else ():
            folder = noisy_variant(Path(args.data) / name, Path(tmp) / "noisy" / name)
            truth = true_structure(json.loads((Path(args.data) / name / "ground_truth.json").read_text()))
            cache = Path(tmp) / f"noisy_{name}"
            cold = run(folder, cache, Path(tmp) / f"noisy_{name}.json")
            warm = run(folder, cache, Path(tmp) / f"noisy_{name}.json")
            ok = "" if cold["structure"].split(" ")[0] == truth else " (differs)"
            noisy_rows.append(f"| {name} | {truth} | {cold['structure']}{ok} | {cold['rel_rmse']:.2e} | "
                              f"{cold['wall']:.1f} s ({cold['compile']:.1f} s) | {warm['wall']:.1f} s |")
            print(noisy_rows[-1], flush=True)
    text = (f"{os.cpu_count()} CPU cores; `openpbr-fit fit FOLDER` with default settings, each run a fresh process.\n\n"
            + "\n".join(rows))
    if len(noisy_rows) > 2:
        text += ("\n\nThe same captures with 1 % noise, rendered again from their ground truth by this script:\n\n"
                 + "\n".join(noisy_rows))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / ("bench_fit_quick.md" if args.quick else "bench_fit.md")).write_text(text + "\n")
    if not args.quick and not args.only:
        replace_section("fit-timing", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
