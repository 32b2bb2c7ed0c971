"""``--report DIR``: PNG pictures a person can judge a fit by, written into a folder that the command line has
staged (see :mod:`openpbr_fit._outputs`: the report appears whole, with the other outputs, or not at all).

* ``image_KKK.png`` per image: measured | fitted | error (x10), side by side, tone-mapped with one
  exposure per image (the 99th percentile of the measured values maps to 1) and sRGB-encoded.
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


_OWN = re.compile(r"image_\d{3,}\.png|cost_vs_time\.png|report\.json")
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
