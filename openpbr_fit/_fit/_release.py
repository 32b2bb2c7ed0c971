"""Norm ranges released where the data demand it: the stage after the refine.

The solver's box keeps IORs within the specification's norm range [1, 3] (``openpbr_fit._reparam.u_limits``).
A material whose base IOR ends on the top of that range may need more: a metal or a glossy paint measured as a
dielectric reflects more than an IOR of 3 gives.  Such a parameter (``RefineConfig.release``) is solved again
over every training sample with its released box (twice the top: an IOR of 6), and the released solution is kept
only where it lowers the held-out cost by ``SearchConfig.heldout_gain``, the margin a layer must earn.  A kept
release is recorded in the candidate (``released``) and warned of by name (``._plausible``); without held-out
samples nothing is released.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Tuple

import numpy as np

from .._reparam import to_constrained, u_limits
from .._solvers import solve_summed
from ._refine import _normal_of
from ._result import Candidate
from ._search import Search
from ._structure import Key

__all__ = ["release", "on_norm_top"]


def on_norm_top(search: Search, key: Key) -> Tuple[str, ...]:
    """The releasable free parameters of the solution of ``key`` that end on the top of their norm range."""
    f = search.fitted[key]
    values = search.values_of(key)
    names = []
    for n in search.cfg.refine.release:
        if n in f.partition.free and n not in f.released:
            top = float(to_constrained(n, u_limits(n)[1]))
            if np.max(np.atleast_1d(np.asarray(values[n], dtype=float))) >= top * (1.0 - 1e-3):
                names.append(n)
    return tuple(names)


def release(search: Search, key: Key, best: Candidate) -> Candidate:
    """The candidate with the parameters of :func:`on_norm_top` released where the held-out samples demand it
    (see the module), else unchanged."""
    d, o, cfg, log = search.data, search.o, search.cfg, search.log
    names = on_norm_top(search, key) if d.heldout is not None else ()
    if not names:
        return best
    f = search.fitted[key]
    t0 = time.perf_counter()
    normal = _normal_of(d, o, f.partition, f.structure)
    at_u = normal(f.u)
    u, cost, ok, steps, jtj, _, _ = solve_summed(normal, f.u, d.m, steps=o.max_steps, rtol=o.tol_r,
                                                 box=f.partition.box(o.jdt, names), diag_floor=cfg.refine.diag_floor,
                                                 at_y0=at_u)
    held_before = search.heldout_cost(f.partition, f.structure, f.u)
    held_after = search.heldout_cost(f.partition, f.structure, u)
    gain = 1.0 - held_after / held_before if held_before > 0 else 0.0
    kept = bool(np.isfinite(cost) and cost < at_u[0] and gain >= cfg.search.heldout_gain)
    log.say(f"{best.label + ' (' + ', '.join(names) + ' released)':40s} cost {cost:.4g}  {steps} steps  "
            f"held-out cost {gain:+.1%}  {'kept' if kept else 'not kept'}  {time.perf_counter() - t0:.1f} s")
    if not kept:
        return best
    search.fitted[key] = dataclasses.replace(f, u=u, jtj=jtj, released=names)
    log.cost(cost, best.label + " (released)")
    return dataclasses.replace(best, cost=cost, converged=best.converged and ok, iterations=best.iterations + steps,
                               heldout_cost=held_after, released=names)
