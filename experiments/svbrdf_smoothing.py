"""The smoothness prior (``fit_maps(..., smooth=...)``, ``--smooth``) against the plain fit on noisy captures.

    python experiments/svbrdf_smoothing.py [--quick] [--out DIR] [--no-docs]

The capture is a window of ``data_synthetic/sv_relief`` (a dielectric whose base colour varies slowly, with a
roughness pattern and a normal-map relief; 32 x 32 texels at rows and columns 48..80, ``--quick`` 24 x 24) with
multiplicative Gaussian noise of 1 % and 3 % per sample (seed 3), fitted with ``structure="dielectric"``
(float32) without a prior and with each prior of :data:`PRIORS`.  For each the table gives the RMS error over the
texels of the base colour (largest channel), the roughness and the normal (degrees) against the ground truth,
the residuals' relative RMSE, the sweeps the prior ran and the wall time of the fit (its compiles shared with the
runs before it).

Writes DIR/svbrdf_smoothing.md and .csv, and the docs section ``svbrdf-smoothing`` (docs/maps.md) unless
``--quick`` or ``--no-docs``.
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from _docs import arguments, publish  # noqa: E402
from openpbr_fit._maps import NORMAL_MAP, MaterialMaps  # noqa: E402

CAPTURE = "sv_relief"
SECTION = "svbrdf-smoothing"
NOISES = (0.01, 0.03)
PRIORS = (
    None,
    {"base_color": 0.003},
    {"base_color": 0.003, "specular_roughness": 0.03, NORMAL_MAP: 0.03},
    0.01,
)


def window(size: int, at: int, noise: float, seed: int = 3) -> opf.Samples:
    samples = opf.load_samples(ROOT / "data_synthetic" / CAPTURE)
    w = samples.meta.width
    pixel = np.asarray(samples.pixel)
    r, c = pixel // w, pixel % w
    part = samples.select(np.flatnonzero((r >= at) & (r < at + size) & (c >= at) & (c < at + size)))
    rng = np.random.default_rng(seed)
    obs = np.asarray(part.observed) * (1.0 + noise * rng.standard_normal(np.shape(part.observed)))
    return opf.Samples.from_arrays(part.wo, part.wi, obs, part.illuminance, part.exposure, pixel=part.pixel,
                                   image=part.image, meta=part.meta)


def rms_error(result, gt: MaterialMaps, name: str) -> float:
    cov = result.material.coverage
    a, b = result.material.maps[name][cov], gt.maps[name][cov]
    if name == NORMAL_MAP:
        e = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))
    else:
        e = np.abs(a - b).reshape(len(a), -1).max(axis=1)
    return float(np.sqrt(np.mean(e ** 2)))


def label(prior) -> str:
    if prior is None:
        return "none"
    if isinstance(prior, float):
        return f"τ = {prior:g} (every map)"
    return ", ".join(f"{k} {v:g}" for k, v in prior.items())


def main(argv=None) -> int:
    args = arguments(__doc__).parse_args(argv)
    size, at = (24, 52) if args.quick else (32, 48)
    gt = MaterialMaps.load(ROOT / "data_synthetic" / CAPTURE / "ground_truth")
    rows = []
    for noise in NOISES:
        samples = window(size, at, noise)
        for prior in PRIORS:
            t0 = time.perf_counter()
            result = opf.fit_maps(samples, structure="dielectric", smooth=prior)
            wall = time.perf_counter() - t0
            record = result.material.fit.get("smoothing", {})
            row = {"noise": noise, "prior": label(prior),
                   "colour": rms_error(result, gt, "base_color"),
                   "roughness": rms_error(result, gt, "specular_roughness"),
                   "normal": rms_error(result, gt, NORMAL_MAP),
                   "rmse": result.metrics["relative_rmse"], "sweeps": record.get("sweeps_run", 0), "wall": wall}
            rows.append(row)
            print(row, file=sys.stderr, flush=True)
    lines = ["| noise | prior (τ) | colour error | roughness error | normal error | relative RMSE | sweeps | wall |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {100 * r['noise']:g} % | {r['prior']} | {r['colour']:.4f} | {r['roughness']:.4f} | "
                     f"{r['normal']:.3f}° | {r['rmse']:.4f} | {r['sweeps']} | {r['wall']:.1f} s |")
    text = "\n".join(lines) + (
        f"\n\n`{CAPTURE}`, the {size} × {size} window at rows and columns {at}..{at + size}, with multiplicative "
        "Gaussian noise per sample; errors are RMS over the texels against the ground truth (the colour's largest "
        "channel; the normal's angle); wall time of each fit on this machine (2 CPU cores, float32), its compiles "
        "shared with the fits above it. Written by `experiments/svbrdf_smoothing.py`.")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "svbrdf_smoothing.md").write_text(text + "\n", encoding="utf-8")
    with open(out / "svbrdf_smoothing.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    publish(SECTION, text, docs=not (args.quick or args.no_docs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
