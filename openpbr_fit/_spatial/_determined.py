"""Which values the data leave undetermined: texel by texel for the maps, over the whole sample for the shared
values.

The homogeneous fit's test (:mod:`openpbr_fit._fit._uncertainty`), per texel:

* a mapped parameter is undetermined at a texel where setting it to each end and the middle of its box (all of a
  colour's channels at once) changes none of the texel's residuals by ``significance`` (0.1 %), where its
  standard error at a residual of ``significance`` spans half its range, or where it loads on a direction of the
  texel's block that the data do not resolve (a texel with fewer residuals than unknowns): a base's roughness under a coat of the
  same IOR, whose highlight vanishes, or a roughness whose highlight falls where no light is;
* a shared parameter is undetermined where the same scan changes no residual of any texel by ``significance``,
  where its standard error at that residual level spans half its range, or where it loads on a direction of the
  Schur complement S that the data do not resolve (its variance from the resolved directions alone would be far
  too small: the pseudo-inverse drops what is not determined).
"""

from __future__ import annotations

import math
from typing import Dict, List, NamedTuple, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .._aot import device_array
from .._fit._uncertainty import covariance, parameter_width
from .._parameters import PARAMETERS
from .._reparam import to_constrained, to_unconstrained, u_limits
from ._params import TexelPartition

__all__ = ["Undetermined", "undetermined", "shared_inverse", "texel_inverses", "range_scan", "probes_of"]


class Undetermined(NamedTuple):
    """The undetermined test's outcome at a fit."""

    texels: Dict[str, np.ndarray]
    """Mapped parameter -> bool (T,): the texels where the data do not determine it."""
    shared: Dict[str, str]
    """Shared free parameter -> why the data do not determine it."""
    shared_std: Dict[str, object]
    """Shared free parameter -> its standard error (a float, or three for a colour)."""
    shares: Dict[str, float]
    """Mapped parameter -> the share of every process's texels where the data do not determine it."""


def probes_of(partition: TexelPartition, q: np.ndarray) -> Tuple[List[str], np.ndarray, np.ndarray]:
    """(the names scanned, probes (J, 3, P + Q), masks (J, P + Q)): each mapped parameter (but the normal) and
    each shared free parameter set to the bottom, middle and top of its box."""
    n_p, n_q = partition.p_size, partition.q_size
    names, probes, masks = [], [], []

    def add(name: str, start: int):
        c = PARAMETERS[name].channels
        lo, hi = u_limits(name)
        mid = float(to_unconstrained(name, 0.5 * (float(to_constrained(name, lo)) + float(to_constrained(name, hi)))))
        mask = np.zeros(n_p + n_q, dtype=bool)
        mask[start:start + c] = True
        rows = np.zeros((3, n_p + n_q))
        rows[:, start:start + c] = np.array([lo, mid, hi])[:, None]
        names.append(name)
        probes.append(rows)
        masks.append(mask)

    i = 0
    for n in partition.mapped:
        add(n, i)
        i += PARAMETERS[n].channels
    i = n_p
    for n in partition.shared.free:
        add(n, i)
        i += PARAMETERS[n].channels
    if not names:
        return names, np.zeros((0, 3, n_p + n_q)), np.zeros((0, n_p + n_q), dtype=bool)
    return names, np.stack(probes), np.stack(masks)


def range_scan(tiles, p: np.ndarray, q: np.ndarray, probes: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Each texel's largest change of a residual under each probe set (T, J) (:func:`._problem.range_changes`
    over every tile)."""
    n = len(p)
    out = np.zeros((n, len(probes)))
    if not len(probes):
        return out
    qd = device_array(q, tiles.dtype)
    pr, mk = device_array(probes, tiles.dtype), jnp.asarray(masks)
    for rows in tiles.cut(np.arange(n)):
        o = tiles.devices.range_changes(tiles.problem(rows), tiles.padded(p[rows]), qd, pr, mk)
        out[rows] = np.asarray(o, dtype=float)[:len(rows)]
    return out


def texel_inverses(blocks: np.ndarray, rcond: float, loading: float) -> Tuple[np.ndarray, np.ndarray]:
    """The homogeneous fit's :func:`~openpbr_fit._fit._uncertainty.covariance` of every texel block at once
    (T, P, P): (their inverses over the directions the data resolve, which entries (T, P) load on a direction
    they do not)."""
    blocks = np.nan_to_num(np.asarray(blocks, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
    d = np.sqrt(np.clip(np.diagonal(blocks, axis1=1, axis2=2), 0.0, None))
    d = np.where(d > 0, d, 1.0)
    w, v = np.linalg.eigh(blocks / (d[:, :, None] * d[:, None, :]))
    ok = w > rcond * np.maximum(w.max(axis=1, keepdims=True), 0.0)
    inv = np.einsum("tik,tk,tjk->tij", v, np.where(ok, 1.0 / np.where(ok, w, 1.0), 0.0), v)
    unresolved = np.any((np.abs(v) > loading) & ~ok[:, None, :], axis=2)
    return inv / (d[:, :, None] * d[:, None, :]), unresolved


def shared_inverse(schur: np.ndarray, rcond: float, loading: float) -> Tuple[np.ndarray, np.ndarray]:
    """(S⁻¹ over the directions the data resolve, which shared entries load on a direction they do not): the
    homogeneous fit's :func:`~openpbr_fit._fit._uncertainty.covariance` of S."""
    if not schur.size:
        return np.zeros_like(schur), np.zeros(len(schur), dtype=bool)
    return covariance(schur, rcond, loading)


def undetermined(partition: TexelPartition, collective, flat: np.ndarray, p: np.ndarray, q: np.ndarray,
                 inverse: np.ndarray, unresolved: np.ndarray, texel_variance: Dict[str, np.ndarray],
                 texel_unresolved: np.ndarray, sigma2: float, significance: float) -> Undetermined:
    """The test (see the module) at (p, q): ``flat`` (T, J) whether each probe set of :func:`probes_of` changes
    no residual of the texel by ``significance`` (:func:`range_scan`); ``texel_variance`` holds each mapped
    parameter's variance per texel and channel, in its own units, at σ² = ``sigma2``, and ``texel_unresolved``
    (T, P) the entries of p that load on a direction of their texel's block that the data do not resolve
    (:func:`texel_inverses`); ``inverse`` and ``unresolved``: :func:`shared_inverse` of S at (p, q); a shared
    value's scan holds over every process (``collective``)."""
    level = max(sigma2, significance ** 2) / sigma2
    values = jax.tree_util.tree_map(np.asarray, partition.shared.unpack(jnp.asarray(q)))
    texels, i = {}, 0
    for j, n in enumerate(partition.mapped):
        c = PARAMETERS[n].channels
        sd = np.sqrt(level * texel_variance[n]).reshape(len(p), -1)
        texels[n] = (flat[:, j] | np.any(sd > 0.5 * parameter_width(n, values), axis=1)
                     | np.any(texel_unresolved[:, i:i + c], axis=1))
        i += c
    shared, shared_std = {}, {}
    n_map = len(partition.mapped)
    flat_everywhere = [bool(collective.all(np.all(flat[:, n_map + j]))) for j in range(len(partition.shared.free))]
    if partition.q_size:
        dxdu = np.asarray(jax.jvp(lambda u: jnp.concatenate([jnp.ravel(jnp.asarray(v)) for v in
                                                               _free_values(partition, u)]),
                                  (jnp.asarray(q),), (jnp.ones_like(jnp.asarray(q)),))[1], dtype=float)
        sd = np.sqrt(sigma2 * np.clip(np.diag(inverse), 0.0, None)) * np.abs(dxdu)
        i = 0
        for j, n in enumerate(partition.shared.free):
            c = PARAMETERS[n].channels
            sl = slice(i, i + c)
            i += c
            shared_std[n] = float(sd[sl][0]) if c == 1 else tuple(float(x) for x in sd[sl])
            wide = np.any(sd[sl] * math.sqrt(level) > 0.5 * parameter_width(n, values))
            if unresolved[sl].any():
                shared[n] = "it trades off against other shared values in a combination that the data do not resolve"
            elif flat_everywhere[j] or wide:
                shared[n] = ("the data barely constrain it (its standard error at a residual of 0.1 % spans half "
                             "its range, or its whole range changes no sample by 0.1 %)")
    shares = {n: collective.total(u.sum()) / max(collective.total(len(u)), 1) for n, u in texels.items()}
    return Undetermined(texels, shared, shared_std, shares)


def _free_values(partition: TexelPartition, u):
    values = partition.shared.unpack(u)
    return [values[n] for n in partition.shared.free]
