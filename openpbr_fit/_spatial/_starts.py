"""Where each texel's solve starts: photometric-stereo normals and albedos, calibrated by the homogeneous fit.

Photometric stereo (Woodham 1980): a Lambertian texel's value under light l is (albedo / pi) E_l max(0, n.l), so
with the lights' vectors s_k = sum_l E_l,k l_k (the grey illuminance times the direction, per sample) the grey
values y_k are linear in g = albedo n / pi.  Highlights and the horizon break that model, so the fit is
trimmed: after a first least-squares solve the samples that lie furthest above it (highlights) and those whose
light is near the horizon are dropped and g solved again.  Per channel, the albedo then follows with n fixed.
The albedos are scaled so that their mean over the texels is the homogeneous fit's base colour (the diffuse
lobe's energy balance lowers it below the albedo that photometric stereo sees).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

from ._layout import Texels

__all__ = ["photometric_stereo", "KEEP"]

KEEP = 0.7
"""The share of each texel's samples kept for the second solve (the lowest above the first solve's fit)."""


def _solve3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve of 3x3 systems (T, 3, 3) (T, 3), ridge-regularised where a texel's lights are few."""
    scale = np.trace(a, axis1=1, axis2=2)[:, None, None] / 3.0 + 1e-30
    return np.linalg.solve(a + 1e-6 * scale * np.eye(3), b[..., None])[..., 0]


def photometric_stereo(texels: Texels) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit normals (T, 3) in the geometry's local frame, albedos (T, 3), whether each texel's estimate is
    trusted (T,)): see the module.  An untrusted texel (too few lit samples, or a normal more than ~70 degrees
    from the geometric one) gets the geometric normal."""
    a = texels.arrays
    e = a["illuminance"]  # (T, K, L, 3), exposure included
    s = np.sum(np.mean(e, axis=-1)[..., None] * a["wi"], axis=2)  # (T, K, 3)
    y = np.mean(a["observed"], axis=-1)
    use = texels.present & (np.linalg.norm(s, axis=-1) > 0) & (s[..., 2] > 0.2 * np.linalg.norm(s, axis=-1))
    w = use.astype(float)
    g = _solve3(np.einsum("tk,tki,tkj->tij", w, s, s), np.einsum("tk,tki,tk->ti", w, s, y))
    above = y - np.einsum("tki,ti->tk", s, g)
    for _ in range(2):  # keep the samples least above the fit (highlights lie above it)
        ranked = np.where(use, above, np.inf)
        cut = np.sort(ranked, axis=1)[np.arange(len(y)), np.maximum(0, (KEEP * use.sum(1)).astype(int) - 1)]
        w = (use & (ranked <= cut[:, None])).astype(float)
        g = _solve3(np.einsum("tk,tki,tkj->tij", w, s, s), np.einsum("tk,tki,tk->ti", w, s, y))
        above = y - np.einsum("tki,ti->tk", s, g)
    norm = np.linalg.norm(g, axis=-1)
    n = g / np.maximum(norm, 1e-30)[:, None]
    trusted = (w.sum(1) >= 4) & (norm > 0) & (n[:, 2] > 0.35)
    n = np.where(trusted[:, None], n, np.array([0.0, 0.0, 1.0]))
    cos = np.maximum(np.einsum("tkli,ti->tkl", a["wi"], n), 0.0)
    shade = np.einsum("tkl,tklc->tkc", cos, e)  # each channel's illuminance times the cosine, per sample
    per = np.einsum("tk,tkc,tkc->tc", w, shade, a["observed"]) / np.maximum(
        np.einsum("tk,tkc->tc", w, shade * shade), 1e-30)
    return n, np.pi * np.maximum(per, 0.0), trusted


def highlight_normals(texels: Texels, normals: np.ndarray) -> np.ndarray:
    """A second guess at each texel's normal (T, 3): the half vector of the sample that lies furthest above the
    Lambertian fit along ``normals`` (its brightest light's), where a highlight is narrower than the lights'
    spacing and so out of reach of a solve that starts from the photometric-stereo normal (the relative
    residual of a missed peak has almost no gradient).  A texel without such a sample keeps ``normals``."""
    a = texels.arrays
    e = np.mean(a["illuminance"], axis=-1)  # (T, K, L)
    cos = np.maximum(np.einsum("tkli,ti->tkl", a["wi"], normals), 0.0)
    y = np.mean(a["observed"], axis=-1)
    shade = np.sum(e * cos, axis=-1)
    use = texels.present & (shade > 0)
    ratio = np.where(use, y / np.maximum(shade, 1e-30), np.nan)
    level = np.nanmedian(np.where(use, ratio, np.nan), axis=1)  # the texel's diffuse level
    excess = np.where(use, ratio - level[:, None], -np.inf)
    k = np.argmax(excess, axis=1)
    rows = np.arange(len(k))
    brightest = np.argmax(e[rows, k], axis=-1)
    h = a["wi"][rows, k, brightest] + a["wo"][rows, k]
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-30)
    found = (excess[rows, k] > 0.25 * np.maximum(level, 1e-30)) & (h[:, 2] > 0.35)
    return np.where(found[:, None], h, normals)
