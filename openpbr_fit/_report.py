"""``--report DIR``: PNG pictures a person can judge a fit by, written into a folder that the command line has
staged (see :mod:`openpbr_fit._outputs`: the report appears whole, with the other outputs, or not at all).

* ``image_KKK.png`` per image of a capture: measured | fitted | error (x10), side by side, tone-mapped with one
  exposure per image (the 99th percentile of the measured values maps to 1) and sRGB-encoded.
* ``slices.png`` for a table or MERL file (samples without images): measured and fitted f cos(theta_i) against the
  half-vector angle theta_h, in slices of the difference angle theta_d (Rusinkiewicz 1998), as BRDF plots show them.
* ``spheres.png`` for a table or MERL file: a sphere under three lights, measured (each pixel's value looked up
  in the table by the nearest direction pair in (sqrt(theta_h), theta_d, phi_d)) over fitted.
* ``cost_vs_time.png``: the cost of each candidate structure against elapsed time.
* ``report.json``: the fit section, for scripts.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from . import _colour


_OWN = re.compile(r"image_\d{3,}\.png|slices\.png|spheres\.png|cost_vs_time\.png|report\.json")
"""The names of the files a report holds."""


def is_report_folder(folder: Path) -> bool:
    """Whether ``folder`` is empty or holds only files a report writes (what ``--force`` may replace)."""
    try:
        return all(e.is_file(follow_symlinks=False) and _OWN.fullmatch(e.name) for e in os.scandir(folder))
    except OSError:
        return False


def _encode(x: np.ndarray) -> np.ndarray:
    return _colour.srgb_encode(np.clip(x, 0.0, 1.0))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import OpenImageIO as oiio

    h, w, _ = rgb.shape
    data = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"{path}: cannot create a PNG writer ({oiio.geterror()})")
    if not out.open(str(path), oiio.ImageSpec(w, h, 3, oiio.UINT8)):
        raise OSError(f"{path}: cannot write ({out.geterror() or oiio.geterror()})")
    ok = out.write_image(data)
    ok = out.close() and ok
    if not ok:
        raise OSError(f"{path}: cannot write ({out.geterror() or oiio.geterror()})")


def write_report(result, folder) -> list:
    """Write the report pictures of a :class:`~openpbr_fit._fit.FitResult` into ``folder`` (which exists: the
    command line stages it, see :mod:`openpbr_fit._outputs`)."""
    folder = Path(folder)
    written = []
    samples = result.samples
    obs = np.asarray(samples.observed, dtype=float)
    pred = np.asarray(result.predicted, dtype=float)
    w, h = samples.meta.width, samples.meta.height
    image = np.asarray(samples.image)
    pixel = np.asarray(samples.pixel)
    if w and h:
        for k in np.unique(image):
            sel = image == k
            scale = float(np.percentile(obs[sel], 99)) or 1.0
            tiles = []
            for data in (obs[sel], pred[sel], 10.0 * np.abs(pred[sel] - obs[sel])):
                tile = np.zeros((h * w, 3))
                tile[pixel[sel]] = data / scale
                tiles.append(_encode(tile.reshape(h, w, 3)))
            gap = np.ones((h, 2, 3))
            strip = np.concatenate([tiles[0], gap, tiles[1], gap, tiles[2]], axis=1)
            path = folder / f"image_{int(k):03d}.png"
            _write_png(path, strip)
            written.append(path)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not (w and h):
        written += [_slices(samples, obs, pred, folder / "slices.png", plt),
                    _spheres(result, folder / "spheres.png", plt)]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for t, c, label in result.history:
        ax.scatter([t], [max(c, 1e-30)], s=18)
        ax.annotate(label, (t, max(c, 1e-30)), fontsize=6)
    ts = [t for t, _, _ in result.history]
    cs = [max(c, 1e-30) for _, c, _ in result.history]
    ax.plot(ts, cs, lw=0.8, color="0.5")
    ax.set_yscale("log")
    ax.set_xlabel("elapsed time (s)")
    ax.set_ylabel("cost ½‖r‖² (relative residuals)")
    ax.set_title(f"structure search: chosen {result.candidate.label}")
    fig.tight_layout()
    path = folder / "cost_vs_time.png"
    fig.savefig(path)
    plt.close(fig)
    written.append(path)
    path = folder / "report.json"
    path.write_text(json.dumps(result.fit_section(), indent=2), encoding="utf-8")
    written.append(path)
    return written


# ------------------------------------------------------------------------------------------ tables

def rusinkiewicz(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """(theta_h, theta_d, phi_d) (radians; phi_d in [0, pi)) of direction pairs (..., 3): the half vector's polar
    angle, and wi's angles in the half vector's frame (Rusinkiewicz 1998; isotropic: phi_h is left out)."""
    h = wo + wi
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    th = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    ph = np.arctan2(h[..., 1], h[..., 0])
    c, s = np.cos(-ph), np.sin(-ph)
    x1, y1, z1 = c * wi[..., 0] - s * wi[..., 1], s * wi[..., 0] + c * wi[..., 1], wi[..., 2]
    c, s = np.cos(-th), np.sin(-th)
    x2, z2 = c * x1 + s * z1, -s * x1 + c * z1
    return np.stack([th, np.arccos(np.clip(z2, -1.0, 1.0)), np.mod(np.arctan2(y1, x2), np.pi)], axis=-1)


def lookup_key(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """A space in which the nearest table row to a direction pair is a fair stand-in for it:
    (sqrt(theta_h / 90 deg), theta_d / 90 deg, phi_d / 180 deg), the MERL table's own axes."""
    r = rusinkiewicz(wo, wi)
    return np.stack([np.sqrt(r[..., 0] / (np.pi / 2)), r[..., 1] / (np.pi / 2), r[..., 2] / np.pi], axis=-1)


def sphere_pairs(size: int, light: np.ndarray):
    """(pixels inside the disk (size, size) bool, wo (P, 3), wi (P, 3), lit (P,)) of an orthographic sphere seen
    from +z under a directional light, in each pixel's local frame (n = +z, tangent from the y axis)."""
    ys, xs = np.mgrid[0:size, 0:size]
    u, v = (xs + 0.5) / size * 2.0 - 1.0, 1.0 - (ys + 0.5) / size * 2.0
    inside = u * u + v * v < 1.0
    n = np.stack([u, v, np.sqrt(np.clip(1.0 - u * u - v * v, 0.0, 1.0))], axis=-1)[inside]
    t = np.cross([0.0, 1.0, 0.0], n)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    wo = np.stack([t[:, 2], b[:, 2], n[:, 2]], axis=-1)
    wi = np.stack([t @ light, b @ light, n @ light], axis=-1)
    return inside, wo, wi, (wi[:, 2] > 0.0) & (wo[:, 2] > 0.0)


def model_values(parameters, structure, wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """f cos(theta_i) (P, 3) of a material at direction pairs, evaluated in float64."""
    import jax

    from . import _aot
    from ._bsdf import evaluate_bsdf

    with jax.enable_x64(True):
        fn = _aot.jit(lambda a, b: evaluate_bsdf(dict(parameters), a, b, structure))
        return np.asarray(fn(np.asarray(wo, float), np.asarray(wi, float)))


def _slices(samples, obs: np.ndarray, pred: np.ndarray, path: Path, plt) -> Path:
    wo, wi = np.asarray(samples.wo, float), np.asarray(samples.wi, float)[:, 0]
    r = np.degrees(rusinkiewicz(wo, wi))
    grey = lambda x: np.mean(x, axis=-1)  # noqa: E731
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2), dpi=100, sharey=True)
    for ax, td in zip(axes, (10.0, 40.0, 70.0)):
        sel = np.abs(r[:, 1] - td) < 5.0
        order = np.argsort(r[sel, 0])
        ax.scatter(r[sel, 0][order], np.maximum(grey(obs[sel])[order], 1e-6), s=4, label="measured", color="0.3")
        ax.scatter(r[sel, 0][order], np.maximum(grey(pred[sel])[order], 1e-6), s=4, label="fitted", color="C1")
        ax.set_yscale("log")
        ax.set_xlabel("theta_h (degrees)")
        ax.set_title(f"theta_d = {td:g} ± 5 degrees ({int(sel.sum())} samples)", fontsize=8)
    axes[0].set_ylabel("f cos(theta_i), mean of RGB")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _spheres(result, path: Path, plt, size: int = 96) -> Path:
    from scipy.spatial import cKDTree  # (scipy comes with jax)

    samples = result.samples
    tw, ti = np.asarray(samples.wo, float), np.asarray(samples.wi, float)[:, 0]
    table = np.asarray(samples.observed, float)
    tree = cKDTree(lookup_key(tw, ti))
    fig, axes = plt.subplots(2, 3, figsize=(6, 4.2), dpi=100)
    for col, theta in enumerate((20.0, 45.0, 70.0)):
        light = np.array([np.sin(np.radians(theta)), 0.0, np.cos(np.radians(theta))])
        inside, wo, wi, lit = sphere_pairs(size, light)
        _, nearest = tree.query(lookup_key(wo[lit], wi[lit]))
        rows = [table[nearest], model_values(result.parameters, result.structure, wo[lit], wi[lit])]
        scale = float(np.percentile(rows[0], 99)) or 1.0
        for row, values in enumerate(rows):
            img = np.zeros((size, size, 3))
            disk = np.zeros((int(inside.sum()), 3))
            disk[lit] = values / scale
            img[inside] = disk
            axes[row, col].imshow(_encode(img))
            axes[row, col].set_xticks([])
            axes[row, col].set_yticks([])
            if row == 0:
                axes[row, col].set_title(f"light at {theta:g} degrees", fontsize=8)
        axes[0, 0].set_ylabel("measured (nearest row)", fontsize=7)
        axes[1, 0].set_ylabel("fitted", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
