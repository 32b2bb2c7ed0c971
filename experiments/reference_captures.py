"""Our renders and our fits of the independent implementation's captures (shared/reference/captures).

    python experiments/reference_captures.py [--captures DIR] [--no-fit] [--out DIR]

1. Render each capture's ground truth with our BSDF and compare with its images; target <= 2 % each.
2. Fit each capture with the default settings of `openpbr-fit fit` (structure search included) and
   record the fitted parameters beside the truth and the fitted images' errors.

Two measures of an image error, over the used pixels of all images:
* image rel. RMSE, sqrt(sum (ours - ref)^2 / sum ref^2): dominated by the brightest pixels;
* per-pixel rel. RMSE, the fit's own ``relative_rmse`` (each pixel's error divided by its value plus
  1 % of the image mean, see ``openpbr_fit.fitting.weights``): every pixel counts alike, which is what the fit
  minimises at the default weight floor.
A renderer difference confined to dim pixels shows in the second only, and a fit that trades the
highlight for the dim pixels shows in the first.  "misfit reported": whether the fit's warnings say that
its residual is not noise (above the significance floor and correlated between neighbouring pixels; the
residual's neighbour correlation in brackets).

3. Fit each capture whose default fit misses 2 % again with larger residual weight floors
   (``weight_floor``, FLOORS), which weigh the dim values less.

Writes experiments/results/reference_captures.md and the docs section (experiments/_docs.py)s `reference-render` and
`reference-fit`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from _docs import replace_section  # noqa: E402
from openpbr_fit.fitting import MISFIT, metrics  # noqa: E402  (metrics: the fit's own measures)

DEFAULT = ROOT.parent / "shared" / "reference" / "captures"
SHOWN = ("base_metalness", "base_color", "base_diffuse_roughness", "specular_color", "specular_roughness",
         "specular_roughness_anisotropy", "specular_ior", "coat_weight", "coat_roughness", "coat_ior",
         "fuzz_weight", "fuzz_color", "fuzz_roughness", "thin_film_weight", "thin_film_thickness", "thin_film_ior")


def _fmt(v):
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{c:.3f}" for c in v) + ")"
    if isinstance(v, bool):
        return str(v).lower()
    return f"{v:.3f}"


def image_rmse(predicted, observed):
    """sqrt(sum (ours - ref)^2 / sum ref^2)."""
    return float(np.sqrt(np.sum((predicted - observed) ** 2) / np.sum(observed ** 2)))


def render_table(folders):
    rows = ["| capture | used pixels x images | image rel. RMSE of our render | per-pixel rel. RMSE | "
            "image rel. RMSE within 2 % |", "|---|---|---|---|---|"]
    for folder in folders:
        truth = opf.Material.load(folder / "ground_truth.json")
        ours = opf.render_capture(truth, folder)
        samples = opf.load_capture(folder)
        obs = np.asarray(samples.observed, dtype=float)
        pred = np.zeros_like(obs)
        for k in range(len(samples.meta.files)):
            sel = samples.image == k
            pred[sel] = ours["images"][k].reshape(-1, 3)[samples.pixel[sel]]
        rel = image_rmse(pred, obs)
        per_pixel = metrics(samples, obs, pred)[0]["relative_rmse"]
        rows.append(f"| {folder.name} | {len(samples)} | {100 * rel:.3f} % | {100 * per_pixel:.3f} % | "
                    f"{'yes' if rel <= 0.02 else 'NO'} |")
        print(rows[-1], flush=True)
    return "\n".join(rows)


FLOORS = (0.03, 0.05, 0.1)


def fit_table(folders):
    rows = ["Fitted one after the other in one process, with a compilation cache that starts empty.", "",
            "| capture | structure | image rel. RMSE | per-pixel rel. RMSE | misfit reported | wall (compile) | "
            "parameter: fitted / truth |", "|---|---|---|---|---|---|---|"]
    missed = []
    for folder in folders:
        truth = opf.Material.load(folder / "ground_truth.json").parameters
        t0 = time.perf_counter()
        r = opf.fit(folder)
        wall = time.perf_counter() - t0
        diffs = []
        for name in SHOWN:
            if name in r.free or truth[name] != r.parameters[name]:
                diffs.append(f"{name} {_fmt(r.parameters[name])} / {_fmt(truth[name])}")
        rel = image_rmse(r.predicted, np.asarray(r.samples.observed, dtype=float))
        misfit = "yes" if any(w.startswith(MISFIT) for w in r.warnings) else "no"
        rows.append(f"| {folder.name} | {r.candidate.label} | {100 * rel:.3f} % | "
                    f"{100 * r.metrics['relative_rmse']:.3f} % | {misfit}"
                    f"{f' ({r.whiteness.correlation:.2f})' if r.whiteness is not None else ''} | "
                    f"{wall:.0f} s ({r.compile_time:.0f} s) | {'; '.join(diffs)} |")
        print(rows[-1], flush=True)
        if rel > 0.02:
            missed.append(folder)
    for folder in missed:
        rows += ["", f"{folder.name} again with larger weight floors (`--weight-floor`; the default is 0.01):", "",
                 "| weight floor | structure | image rel. RMSE | per-pixel rel. RMSE | wall | "
                 "parameter: fitted / truth |", "|---|---|---|---|---|---|"]
        truth = opf.Material.load(folder / "ground_truth.json").parameters
        for floor in FLOORS:
            t0 = time.perf_counter()
            r = opf.fit(folder, weight_floor=floor)
            wall = time.perf_counter() - t0
            rel = image_rmse(r.predicted, np.asarray(r.samples.observed, dtype=float))
            diffs = [f"{n} {_fmt(r.parameters[n])} / {_fmt(truth[n])}" for n in SHOWN
                     if n in r.free or truth[n] != r.parameters[n]]
            rows.append(f"| {floor:g} | {r.candidate.label} | {100 * rel:.3f} % | "
                        f"{100 * r.metrics['relative_rmse']:.3f} % | {wall:.0f} s | {'; '.join(diffs)} |")
            print(rows[-1], flush=True)
    return "\n".join(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", default=str(DEFAULT))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--no-fit", action="store_true")
    args = ap.parse_args(argv)
    folders = sorted(p for p in Path(args.captures).iterdir() if (p / "capture.json").exists())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # a cache that starts empty, so that the wall times are those of a first run (later captures reuse in
    # memory and on disk what earlier ones compiled, as a user's run of several would)
    cache = tempfile.TemporaryDirectory(prefix="openpbr_fit_reference_")
    opf.enable_compilation_cache(cache.name)
    text = "### Our renders of the reference captures\n\n" + render_table(folders)
    replace_section("reference-render", text)
    if not args.no_fit:
        ft = fit_table(folders)
        replace_section("reference-fit", ft)
        text += "\n\n### Fits of the reference captures (default settings)\n\n" + ft
    (out / "reference_captures.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
