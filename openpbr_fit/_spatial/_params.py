"""The unknowns of a spatially varying fit: each texel's vector p and the shared vector q.

A *mapped* parameter has a value per texel, in p (through the same bijections as the homogeneous fit's,
:mod:`openpbr_fit._reparam`); the shading normal, where it is fitted, takes the last two entries of p (its slopes,
:mod:`openpbr_fit._texels`).  The *shared* free parameters are one :class:`~openpbr_fit.Partition`'s vector q;
every other parameter is frozen in that partition.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._parameters import PARAMETERS
from .._reparam import Partition, to_constrained, to_unconstrained, u_limits, unpack_into
from .._texels import MAX_SLOPE, normal_from_slopes, slopes_from_normal

__all__ = ["TexelPartition"]


class TexelPartition(eqx.Module):
    """The split of a material's parameters into mapped ones (per texel), shared free ones (``shared.free``)
    and frozen ones, and whether the shading normal is fitted."""

    mapped: Tuple[str, ...] = eqx.field(static=True)
    normals: bool = eqx.field(static=True)
    shared: Partition

    @classmethod
    def create(cls, values: Mapping[str, Any], mapped: Sequence[str], shared_free: Sequence[str],
               normals: bool) -> "TexelPartition":
        order = {n: i for i, n in enumerate(PARAMETERS)}
        mapped = tuple(sorted(set(mapped), key=order.__getitem__))
        free = [n for n in shared_free if n not in mapped]
        return cls(mapped, bool(normals), Partition.create(values, free=free, fixed=mapped))

    @property
    def p_size(self) -> int:
        return sum(PARAMETERS[n].channels for n in self.mapped) + (2 if self.normals else 0)

    @property
    def q_size(self) -> int:
        return self.shared.size

    def p_labels(self) -> Tuple[str, ...]:
        out = []
        for n in self.mapped:
            c = PARAMETERS[n].channels
            out.extend([n] if c == 1 else [f"{n}[{i}]" for i in range(c)])
        return tuple(out) + (("normal_slope[0]", "normal_slope[1]") if self.normals else ())

    def p_box(self) -> Tuple[np.ndarray, np.ndarray]:
        lo, hi = [], []
        for n in self.mapped:
            a, b = u_limits(n)
            lo += [a] * PARAMETERS[n].channels
            hi += [b] * PARAMETERS[n].channels
        if self.normals:
            lo += [-MAX_SLOPE] * 2
            hi += [MAX_SLOPE] * 2
        return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)

    def pack_texels(self, values: Mapping[str, np.ndarray], normals: Optional[np.ndarray]) -> np.ndarray:
        """p (T, P) of the mapped values {name: (T,) or (T, 3)} and the unit normals (T, 3) (host arrays)."""
        lo, hi = self.p_box()
        parts = [np.asarray(to_unconstrained(n, np.asarray(values[n], dtype=float)), dtype=float).reshape(
            len(values[n]), -1) for n in self.mapped]
        if self.normals:
            parts.append(np.asarray(slopes_from_normal(np.asarray(normals, dtype=float)), dtype=float))
        return np.clip(np.concatenate(parts, axis=1), lo, hi)

    def texel_values(self, p, q) -> Tuple[Dict[str, Any], Optional[Any]]:
        """One texel's values (every parameter) and unit normal (None: the geometric one) at p (P,), q (Q,)."""
        values = self.shared.unpack(q)
        i = unpack_into(values, self.mapped, p)
        normal = normal_from_slopes(p[i:i + 2]) if self.normals else None
        return values, normal

    def texel_x(self, p):
        """One texel's mapped values and normal slopes as one vector (P,) (what a smoothness prior compares)."""
        parts, i = [], 0
        for n in self.mapped:
            c = PARAMETERS[n].channels
            parts.append(jnp.reshape(to_constrained(n, p[i:i + c]), (c,)))
            i += c
        if self.normals:
            parts.append(p[i:i + 2])
        return jnp.concatenate(parts) if parts else p[:0]

    def mapped_values(self, p: np.ndarray) -> Tuple[Dict[str, np.ndarray], Optional[np.ndarray]]:
        """The mapped values {name: (T,) or (T, 3)} and unit normals (T, 3) of p (T, P) (host arrays)."""
        out, i = {}, 0
        for n in self.mapped:
            c = PARAMETERS[n].channels
            x = np.asarray(to_constrained(n, jnp.asarray(p[:, i:i + c])), dtype=float)
            out[n] = x[:, 0] if c == 1 else x
            i += c
        normals = np.asarray(normal_from_slopes(jnp.asarray(p[:, i:i + 2])), dtype=float) if self.normals else None
        return out, normals
