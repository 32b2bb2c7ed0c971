"""The local devices a tile of texels is spread over: the kernels of :mod:`._problem` under ``jax.shard_map``.

A tile's texel axis is cut into one equal share per device (the tile size a multiple of their number); every
per-texel array lives on its share's device, the shared unknowns q and the bounds on every device.  The texel
steps, costs and range scans need nothing from other texels, so each device runs the one-device kernel on its
share; the bordered terms' sums over the tile (the tile's part of S, b and Σ BᵀB) are a ``psum`` across the
devices, the one collective.  With one device the kernels are called as they are (their executables kept on disk,
:mod:`.._aot`).

On a CPU, XLA shows one device unless asked (``XLA_FLAGS=--xla_force_host_platform_device_count=N``); a CUDA
machine shows each GPU.  Across processes (:mod:`._distributed`) a process spreads its tiles over its own
devices only, and the host sums go through :class:`._distributed.Collective`.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._aot import device_array
from . import _problem

__all__ = ["Devices", "local_devices"]

AXIS = "texels"
TEXEL_FIELDS = ("wo", "wi", "illuminance", "exposure", "observed", "weight", "prior_target", "prior_weight")
"""The :class:`._problem.TexelProblem` fields with one row per texel of the tile (the others are replicated)."""
SUMMED = ("schur", "gradient", "shared_block")
"""The :class:`._problem.Bordered` fields summed over the tile (a ``psum`` across the devices)."""


def local_devices(count: Optional[int] = None) -> tuple:
    """This process's first ``count`` devices of the default backend (None: all of them)."""
    devices = jax.local_devices()
    if count is None:
        return tuple(devices)
    if not 1 <= int(count) <= len(devices):
        raise ValueError(f"devices: {count} asked for, {len(devices)} present ({devices[0].platform}); expected 1 .. "
                         f"{len(devices)} (on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N shows N)")
    return tuple(devices[:int(count)])


class Devices:
    """The devices of one process that a tile's texels are spread over, and the kernels that run on them."""

    def __init__(self, devices: Sequence):
        self.devices = tuple(devices)
        self.mesh = Mesh(np.asarray(self.devices), (AXIS,)) if len(self.devices) > 1 else None
        self._sharded = NamedSharding(self.mesh, PartitionSpec(AXIS)) if self.mesh is not None else None

    @classmethod
    def of(cls, count: Optional[int] = None) -> "Devices":
        return cls(local_devices(count))

    @property
    def count(self) -> int:
        return len(self.devices)

    def tile_size(self, size: int) -> int:
        """``size`` rounded up to a multiple of the devices (each gets an equal share)."""
        return -(-int(size) // self.count) * self.count

    def texel_array(self, x, dtype):
        """A per-texel array (its first axis the tile's texels) on the devices, cut along that axis."""
        if self.mesh is None:
            return device_array(x, dtype)
        return jax.device_put(np.asarray(x, dtype=dtype), self._sharded)

    def texel_steps(self, problem, p, q, damping, converged, steps, rtol: float):
        if self.mesh is None:
            return _problem.texel_steps(problem, p, q, damping, converged, steps, rtol)
        return _texel_steps(self.mesh, problem, p, q, damping, converged, steps, rtol)

    def texel_costs(self, problem, p, q, rtol: float):
        zero = self.texel_array(np.zeros(p.shape[0]), p.dtype)
        stay = self.texel_array(np.zeros(p.shape[0], bool), bool)
        return self.texel_steps(problem, p, q, zero, stay, device_array(0, np.int32), rtol).cost

    def bordered_terms(self, problem, p, q):
        if self.mesh is None:
            return _problem.bordered_terms(problem, p, q)
        return _bordered_terms(self.mesh, problem, p, q)

    def range_changes(self, problem, p, q, probes, masks):
        if self.mesh is None:
            return _problem.range_changes(problem, p, q, probes, masks)
        return _range_changes(self.mesh, problem, p, q, probes, masks)


def _split(problem):
    """(the problem's per-texel arrays by name, its array leaves that every device holds, its static rest)."""
    arrays = {f: getattr(problem, f) for f in TEXEL_FIELDS if getattr(problem, f) is not None}
    rest = dataclasses.replace(problem, **{f: None for f in arrays})
    shared, static = eqx.partition(rest, eqx.is_array)
    return arrays, shared, static


def _joined(arrays, shared, static):
    return dataclasses.replace(eqx.combine(shared, static), **arrays)


_T, _R = PartitionSpec(AXIS), PartitionSpec()
# (check_vma off: the lobes' lax.cond branches mix values that vary across the devices with constants, which the
# check refuses; every output here is either per texel or a psum)


@eqx.filter_jit
def _texel_steps(mesh, problem, p, q, damping, converged, steps, rtol):
    arrays, shared, static = _split(problem)

    def local(arrays, shared, p, q, damping, converged, steps):
        return _problem.texel_steps_of(_joined(arrays, shared, static), p, q, damping, converged, steps, rtol)

    out = _problem.TexelSteps(_T, _T, _T, _T)
    return jax.shard_map(local, mesh=mesh, in_specs=(_T, _R, _T, _R, _T, _T, _R), out_specs=out, check_vma=False)(
        arrays, shared, p, q, damping, converged, steps)


@eqx.filter_jit
def _bordered_terms(mesh, problem, p, q):
    arrays, shared, static = _split(problem)

    def local(arrays, shared, p, q):
        terms = _problem.bordered_terms_of(_joined(arrays, shared, static), p, q)
        return terms._replace(**{f: jax.lax.psum(getattr(terms, f), AXIS) for f in SUMMED})

    out = _problem.Bordered(**{f: (_R if f in SUMMED else _T) for f in _problem.Bordered._fields})
    return jax.shard_map(local, mesh=mesh, in_specs=(_T, _R, _T, _R), out_specs=out, check_vma=False)(
        arrays, shared, p, q)


@eqx.filter_jit
def _range_changes(mesh, problem, p, q, probes, masks):
    arrays, shared, static = _split(problem)

    def local(arrays, shared, p, q, probes, masks):
        return _problem.range_changes_of(_joined(arrays, shared, static), p, q, probes, masks)

    return jax.shard_map(local, mesh=mesh, in_specs=(_T, _R, _T, _R, _R, _R), out_specs=_T,
                         check_vma=False)(arrays, shared, p, q, probes, masks)
