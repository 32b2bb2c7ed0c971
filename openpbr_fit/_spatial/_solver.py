"""The solver of the spatially varying problem: texels in batch, the shared parameters by Schur complement.

Inner solve (q fixed): every texel's p_t by its own Levenberg-Marquardt iteration (:func:`._problem.texel_steps`),
``block`` steps per call on full tiles of the texels that are still moving.  Between calls the host drops the
texels that converged and packs the rest into full tiles again, so no texel waits for the slowest one and only
the last tile of a pass is partly padding.

Outer solve (the shared q): a damped Gauss-Newton step on the Schur complement of the texel blocks,
(S + μ diag S) Δq = -b (:func:`._problem.bordered_terms`, summed over tiles), with each texel moved along its
sensitivity, p_t + (dp_t/dq) Δq, and then re-solved by the inner solve at the new q (variable projection: the
shared step sees every texel at its own optimum).  A step is kept where the total cost falls; otherwise μ grows.

The texels come in parts (:class:`Parts`, one per band of :mod:`._bands`): the inner solves run part by part, the
shared step's sums add the parts' and then the processes' (:class:`._distributed.Collective`).  Memory is one
tile's Jacobian at a time on the devices, one part's texel arrays (or all of them, where they are kept), and the
(T, P) unknowns on the host; the (T, P, Q) sensitivities are kept only with the parts, and otherwise computed again
part by part where the shared step moves the texels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, List, NamedTuple, Optional, Tuple

import numpy as np

from .._aot import device_array
from .._bsdf import Structure
from ._devices import Devices
from ._layout import Texels
from ._params import TexelPartition
from ._problem import TexelProblem

__all__ = ["SpatialSolver", "SpatialSolution", "Tiles", "Parts"]


class Tiles:
    """The texels' arrays cut into tiles of one shape on the devices (the last one padded with weight 0); each
    tile's texels spread over ``devices`` (:mod:`._devices`: the size then a multiple of their number)."""

    def __init__(self, texels: Texels, partition: TexelPartition, structure: Structure, size: int, dtype,
                 devices: Optional[Devices] = None, shrink: bool = True):
        self.texels, self.partition, self.structure, self.dtype = texels, partition, structure, dtype
        self.devices = devices if devices is not None else Devices.of(1)
        # (shrink: no larger than the texels; a band of a larger fit keeps the fit's size, and so its executables)
        self.size = self.devices.tile_size(max(1, min(size, texels.count) if shrink else size))
        lo, hi = partition.p_box()
        self.p_lo, self.p_hi = device_array(lo, dtype), device_array(hi, dtype)

    def of(self, rows: np.ndarray) -> "Tiles":
        """The same tiles over the texels ``rows`` only (their tile size unchanged: the same executables)."""
        sub = Tiles.__new__(Tiles)
        sub.texels, sub.partition, sub.structure, sub.dtype = self.texels.subset(rows), self.partition, \
            self.structure, self.dtype
        sub.size, sub.p_lo, sub.p_hi, sub.devices = self.size, self.p_lo, self.p_hi, self.devices
        return sub

    def with_prior(self, target: np.ndarray, weight: np.ndarray) -> "Tiles":
        """The same tiles with a smoothness prior on every texel (target and weight (T, P), :mod:`._smooth`)."""
        out = self.of(np.arange(self.texels.count))
        out.texels = self.texels.with_arrays(prior_target=target, prior_weight=weight)
        return out

    def problem(self, rows: np.ndarray) -> TexelProblem:
        """The problem of texels ``rows`` (at most ``size``), padded to ``size`` with weight 0."""
        pad = self.size - len(rows)
        take = np.concatenate([rows, np.full(pad, rows[0], dtype=rows.dtype)]) if pad else rows
        a = self.texels.take(take)
        if pad:
            for name in ("weight", "prior_weight"):
                if name in a:
                    a[name] = a[name].copy()
                    a[name][len(rows):] = 0.0
        arrays = {k: self.devices.texel_array(v, self.dtype) for k, v in a.items()}
        return TexelProblem(self.partition, self.structure, p_lo=self.p_lo, p_hi=self.p_hi, **arrays)

    def pad(self, x: np.ndarray) -> np.ndarray:
        """Rows ``x`` padded to ``size`` with copies of its first row."""
        if len(x) == self.size:
            return x
        return np.concatenate([x, np.repeat(x[:1], self.size - len(x), axis=0)], axis=0)

    def padded(self, x: np.ndarray, dtype=None):
        """Rows ``x`` (one per texel of a tile) padded to ``size``, on the tile's devices."""
        return self.devices.texel_array(self.pad(np.asarray(x)), self.dtype if dtype is None else dtype)

    def cut(self, rows: np.ndarray) -> List[np.ndarray]:
        return [rows[i:i + self.size] for i in range(0, len(rows), self.size)]


class Normal(NamedTuple):
    """The bordered normal equations, on the host (see :func:`._problem.bordered_terms`): the sums over the texels
    (and the processes), and those per-texel terms that were asked for (the others None)."""

    schur: np.ndarray
    gradient: np.ndarray
    shared_block: np.ndarray
    cost: Optional[np.ndarray] = None
    sensitivity: Optional[np.ndarray] = None
    block_inverse: Optional[np.ndarray] = None
    shared_gradient: Optional[np.ndarray] = None
    shared_curvature: Optional[np.ndarray] = None
    block: Optional[np.ndarray] = None
    border: Optional[np.ndarray] = None
    texel_gradient: Optional[np.ndarray] = None

    PER_TEXEL = ("cost", "sensitivity", "block_inverse", "shared_gradient", "shared_curvature", "block", "border",
                 "texel_gradient")
    SUMMED = ("schur", "gradient", "shared_block")


class Parts:
    """A fit's texels (:class:`._bands.TexelBands`) under one split: each band's :class:`Tiles`, made when a pass
    reaches it.  ``rows(i)``: band i's texels' rows in the fit's (T, ...) arrays."""

    def __init__(self, bands, partition: TexelPartition, structure: Structure, size: int, dtype,
                 devices: Optional[Devices] = None):
        self.bands, self.partition, self.structure, self.size, self.dtype = bands, partition, structure, size, dtype
        self.devices = devices if devices is not None else Devices.of(1)
        self.collective = bands.collective

    def __len__(self) -> int:
        return len(self.bands)

    @property
    def count(self) -> int:
        return self.bands.count

    def rows(self, i: int) -> slice:
        return self.bands.rows(i)

    def tiles(self, i: int) -> Tiles:
        """Band i's tiles, of the size of every band's and every process's (no larger than all the texels
        together: the search's subset of that many compiled the same executables)."""
        return Tiles(self.bands.texels(i), self.partition, self.structure,
                     min(self.size, max(self.bands.total_count(), 1)), self.dtype, self.devices, shrink=False)

    def residuals(self) -> int:
        """The residuals over every process's texels."""
        return int(self.collective.total(self.bands.residuals))

    def single(self) -> Tiles:
        """The one part's tiles (a fit that needs every texel at once: the smoothness prior)."""
        if len(self) != 1 or self.collective.count != 1:
            raise ValueError("this step needs every texel in one process's memory; the capture is fitted in "
                             f"{len(self)} bands over {self.collective.count} processes (raise --memory-budget, "
                             "or fit without --distributed)")
        return self.tiles(0)


class SpatialSolution(NamedTuple):
    p: np.ndarray
    """(T, P) every texel's unknowns."""
    q: np.ndarray
    """(Q,) the shared unknowns."""
    cost: np.ndarray
    """(T,) ½‖r_t‖² of every texel."""
    converged: np.ndarray
    """(T,) whether each texel's own solve converged."""
    steps: int
    """Texel steps run in all (the sum over texels of the steps each one took, counted per block)."""
    outer: int
    """Shared steps taken (accepted or not)."""
    wall_time: float


@dataclass(frozen=True)
class SpatialSolver:
    """Settings of the spatially varying solve (see the module)."""

    tile: int = 1024
    """Texels per tile (the kernels' batch; memory is one tile's Jacobian).  The search's subset has as many
    texels, so the whole capture's fit reuses the executables its subset compiled."""
    devices: Optional[int] = None
    """How many of this process's devices each tile is spread over (:mod:`._devices`; None: all of them)."""
    block: int = 4
    """Texel steps per call between compactions."""
    max_steps: int = 60
    """At most this many steps per texel in each inner solve."""
    rtol: float = 1e-6
    """A texel converges when an accepted step lowers its cost by less than this share."""
    prune_after: int = 8
    """After this many steps a texel's starts that are already ``prune_ratio`` times costlier than its best
    stop."""
    prune_ratio: float = 3.0
    outer_steps: int = 20
    """At most this many shared steps."""
    outer_rtol: float = 1e-6
    floor_cost: float = 0.5e-8
    """The shared steps stop when the cost per residual is below this (a residual RMS of 1e-4)."""
    restarts: int = 2
    """Rounds of texels solved again at the new shared values (see :meth:`solve`)."""
    restart_ratio: float = 3.0
    """The texels solved again are those whose cost is this many times the median texel's (a texel's cost in
    noise varies far less: the 0.999 quantile of χ²(45) is 1.8 times its median)."""
    trace: Optional[Callable] = None
    """Called with (shared step, cost before, cost after, damping) after each shared step (development)."""
    """The shared steps stop when one lowers the total cost by less than this share."""

    def inner(self, tiles: Tiles, p: np.ndarray, q: np.ndarray, progress: Optional[Callable] = None,
              lanes: Optional[np.ndarray] = None, max_steps: Optional[int] = None,
              prune: Optional[Callable[[np.ndarray], np.ndarray]] = None):
        """Every lane's p at fixed q: (p, cost, converged, texel steps run).  A lane is a texel's solve from one
        start: ``lanes`` (N,) the texel of each row of p (default: row i is texel i).  ``prune(cost)``: after
        ``prune_after`` steps, the lanes to stop (bool (N,))."""
        n = len(p)
        lanes = np.arange(n) if lanes is None else np.asarray(lanes)
        limit = self.max_steps if max_steps is None else max_steps
        p = p.copy()
        lam = np.full(n, 1e-3)
        conv = np.zeros(n, dtype=bool)
        cost = np.zeros(n)
        qd = device_array(q, tiles.dtype)
        block = device_array(self.block, np.int32)
        active = np.arange(n)
        done, steps = 0, 0
        while len(active) and done < limit:
            outs = []
            for sel in tiles.cut(active):
                prob = tiles.problem(lanes[sel])
                outs.append((sel, tiles.devices.texel_steps(prob, tiles.padded(p[sel]), qd, tiles.padded(lam[sel]),
                                                            tiles.padded(conv[sel], bool), block, self.rtol)))
            for sel, out in outs:  # (dispatched, then read)
                k = len(sel)
                p[sel] = np.asarray(out.p, dtype=float)[:k]
                lam[sel] = np.asarray(out.damping, dtype=float)[:k]
                cost[sel] = np.asarray(out.cost, dtype=float)[:k]
                conv[sel] = np.asarray(out.converged)[:k]
            steps += len(active) * self.block
            done += self.block
            if prune is not None and done == self.prune_after:
                conv |= prune(cost)
            active = np.flatnonzero(~conv)
            if progress is not None:
                progress(n - len(active), n)
        if progress is not None and len(active):
            progress(n, n)  # (the rest stopped at the step limit)
        return p, cost, conv, steps

    def multistart(self, tiles: Tiles, starts: List[np.ndarray], q: np.ndarray,
                   progress: Optional[Callable] = None):
        """The inner solve from each of ``starts`` (each (T, P)), every texel keeping its best: (p, cost,
        converged, texel steps run, which start won (T,))."""
        t, k = len(starts[0]), len(starts)

        def prune(cost):  # the starts already this much costlier than their texel's best stop
            c = np.where(np.isfinite(cost), cost, np.inf).reshape(k, t)
            return (c > self.prune_ratio * c.min(axis=0) + 1e-30).ravel()

        p, cost, conv, steps = self.inner(tiles, np.concatenate(starts), q, progress,
                                          lanes=np.tile(np.arange(t), k), prune=prune if k > 1 else None)
        cost = np.where(np.isfinite(cost), cost, np.inf).reshape(len(starts), t)
        best = np.argmin(cost, axis=0)
        pick = best * t + np.arange(t)
        return p[pick], cost[best, np.arange(t)], conv[pick], steps, best

    def bordered(self, tiles: Tiles, p: np.ndarray, q: np.ndarray, fields=Normal.PER_TEXEL) -> Normal:
        """The bordered normal equations at (p, q) over every tile of ``tiles``, on the host, with the per-texel
        terms ``fields`` (a padding row has weight 0: its residual and Jacobian are 0, so it adds nothing to the
        sums)."""
        n = len(p)
        qd = device_array(q, tiles.dtype)
        outs = [(rows, tiles.devices.bordered_terms(tiles.problem(rows), tiles.padded(p[rows]), qd))
                for rows in tiles.cut(np.arange(n))]
        per = {name: [] for name in fields}
        summed = {name: 0.0 for name in Normal.SUMMED}
        for rows, o in outs:
            k = len(rows)
            for name in fields:
                per[name].append(np.asarray(getattr(o, name), dtype=float)[:k])
            for name in Normal.SUMMED:
                summed[name] = summed[name] + np.asarray(getattr(o, name), dtype=float)
        return Normal(**{k: np.concatenate(v) for k, v in per.items()}, **summed)

    def sums(self, parts: Parts, p: np.ndarray, q: np.ndarray, fields=()) -> Tuple[Normal, List[Normal]]:
        """(the bordered sums over every part and process, each part's own terms with its per-texel ``fields``)."""
        each = [self.bordered(parts.tiles(i), p[parts.rows(i)], q, fields) for i in range(len(parts))]
        summed = {f: parts.collective.sum(sum(getattr(e, f) for e in each)) for f in Normal.SUMMED}
        return Normal(**summed), each

    def multistart_parts(self, parts: Parts, starts_of: Callable[[Texels], List[np.ndarray]], q: np.ndarray,
                         progress: Optional[Callable] = None):
        """:meth:`multistart` part by part: (p, cost, converged, texel steps run)."""
        p, cost, conv, steps = [], [], [], 0
        k, done = None, 0
        for i in range(len(parts)):
            tiles = parts.tiles(i)
            starts = starts_of(tiles.texels)
            k = len(starts)
            step = None if progress is None else (lambda d, t, base=done: progress(base + d, parts.count * k))
            out = self.multistart(tiles, starts, q, step)
            done += len(starts[0]) * k
            p.append(out[0]), cost.append(out[1]), conv.append(out[2])
            steps += out[3]
        return np.concatenate(p), np.concatenate(cost), np.concatenate(conv), steps

    def solve(self, parts: Parts, starts_of: Callable[[Texels], List[np.ndarray]], q: np.ndarray, q_box,
              progress: Optional[Callable] = None) -> SpatialSolution:
        """The whole problem from the texels' starts (``starts_of(texels)``: a part's, each (T_i, P); the inner solve
        keeps each texel's best) and q: shared steps while they lower the total cost (:meth:`shared_steps`); then,
        up to ``restarts`` times, the texels far costlier than the median solved again from their starts and their
        own p at the new q, and shared steps again where that lowered the cost by more than ``outer_rtol``
        (texels fitted at a poor first q keep minima that no shared step leaves: a coated sample's cost fell from
        51 to 0.37)."""
        t0 = time.perf_counter()
        every = parts.collective
        p, cost, conv, steps = self.multistart_parts(parts, starts_of, q, progress)
        outer = 0
        for round_ in range(self.restarts + 1):
            if not len(q):
                break
            if round_:
                before = every.total(cost.sum())
                worse = cost > self.restart_ratio * np.median(every.gather(cost))
                if not every.total(worse.sum()):
                    break
                p, cost, conv = p.copy(), cost.copy(), conv.copy()
                for i in range(len(parts)):
                    rows = np.arange(parts.count)[parts.rows(i)]
                    w = rows[worse[rows]]
                    if not len(w):
                        continue
                    tiles = parts.tiles(i)
                    sub = tiles.of(w - rows[0])
                    p_w, cost_w, conv_w, more, _ = self.multistart(sub, [x[w - rows[0]] for x in
                                                                         starts_of(tiles.texels)] + [p[w]], q)
                    steps += more
                    p[w], cost[w], conv[w] = p_w, cost_w, conv_w
                if before - every.total(cost.sum()) <= self.outer_rtol * before:
                    break
            p, q, cost, conv, more, taken = self.shared_steps(parts, p, q, cost, conv, q_box)
            steps += more
            outer += taken
        return SpatialSolution(p, q, cost, conv, steps, outer, time.perf_counter() - t0)

    def shared_steps(self, parts: Parts, p, q, cost, conv, q_box):
        """Shared steps from (p, q) while they lower the total cost: (p, q, cost, converged, texel steps, shared
        steps taken).  Each is a damped Gauss-Newton step on the Schur complement, (S + μ diag S) Δq = -b, every
        texel moved along its sensitivity and then solved again at the new q (variable projection, Golub and
        Pereyra 1973: the step is judged by the cost of every texel at its own optimum; judged after a few texel
        steps only, good steps were rejected, and a joint damped step of (p, q) crept: a coated sample's cost
        stayed 200 times the variable projection's after 60 steps)."""
        outer, mu, steps = 0, 1e-3, 0
        lo, hi = q_box
        p_lo, p_hi = parts.partition.p_box()
        every = parts.collective
        m = parts.residuals()
        keep = ("sensitivity",) if parts.bands.keep else ()  # (else computed again where the texels move)
        while outer < self.outer_steps:
            eq, each = self.sums(parts, p, q, keep)
            s, b = eq.schur, eq.gradient
            d = np.diag(s)
            a = s + np.diag(mu * d + 1e-12 * max(d.mean(), 1e-30))
            if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
                break
            dq = every.first(-np.linalg.lstsq(a, b, rcond=None)[0])  # (process 0's: one q in every process)
            total = every.total(cost.sum())
            promised = -(b @ dq + 0.5 * dq @ s @ dq)
            if promised <= self.outer_rtol * total or total <= self.floor_cost * m:
                break  # (the Gauss-Newton model promises no gain, or the residuals are below the floor)
            q_new = np.clip(q + dq, lo, hi)
            p_new, cost_new, conv_new = p.copy(), cost.copy(), conv.copy()
            for i in range(len(parts)):
                rows, tiles = parts.rows(i), parts.tiles(i)
                sens = each[i].sensitivity if keep else self.bordered(tiles, p[rows], q, ("sensitivity",)).sensitivity
                start = np.clip(p[rows] + np.einsum("tpq,q->tp", sens, q_new - q), p_lo, p_hi)
                p_new[rows], cost_new[rows], conv_new[rows], more = self.inner(tiles, start, q_new)
                steps += more
            outer += 1
            total_new = every.total(cost_new.sum())
            if self.trace is not None:
                self.trace(outer, total, total_new, mu)
            if np.isfinite(total_new) and total_new < total:
                p, q, cost, conv = p_new, q_new, cost_new, conv_new
                mu = max(mu / 3.0, 1e-9)
                if total - total_new <= self.outer_rtol * total:
                    break
            else:
                mu *= 8.0
                if mu > 1e8:
                    break
        return p, q, cost, conv, steps, outer

    def costs(self, tiles: Tiles, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        n = len(p)
        qd = device_array(q, tiles.dtype)
        outs = [(rows, tiles.devices.texel_costs(tiles.problem(rows), tiles.padded(p[rows]), qd, self.rtol))
                for rows in tiles.cut(np.arange(n))]
        cost = np.zeros(n)
        for rows, o in outs:
            cost[rows] = np.asarray(o, dtype=float)[:len(rows)]
        return cost
