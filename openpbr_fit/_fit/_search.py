"""The structure search: which lobes the material has.

For each candidate structure the BSDF is specialised on the host (absent lobes are not traced) and its free
parameters are solved for in the unconstrained space of :mod:`openpbr_fit._reparam`.  The two bases (dielectric,
metal; each with anisotropy, and with emission when unlit pixels glow) are fitted first, then layers are added
greedily, one at a time, each warm-started from the current best fit, while the Bayesian information criterion

    BIC = m * log(max(2 * cost / m, s_min^2)) + k * log(m)   (m residuals, k free parameters, cost = ½‖r‖²)

decreases by more than ``bic_margin`` and the cost by more than ``layer_min_gain`` (the first round extends both
bases unless one is ``base_ratio`` times worse).  A structure whose residual is spatially white (see
:mod:`._noise`) or within an integer image's rounding ends the search too, and so does one below
``s_min = max(16 eps, significance)``: more structure cannot improve on it.  Every candidate and its score is
recorded.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import jax
import numpy as np

from .._bsdf import Structure
from .._reparam import Partition, as_python
from ._config import FitConfig
from ._data import FitData, FitOptions, Log, Origin
from ._noise import chroma, grazing_excess, joined_pairs, layer_order, rounding, whiteness
from ._plausible import base_problem, layer_problem
from ._problem import NO_PARTITION, Problem, summed_normal_equations, unpacked
from ._result import Candidate
from ._rounds import Seat
from ._solve import SolveOptions, Trial, prepare_solve, solve_starts
from ._starts import (FILM_GRID, FilmGrid, ProblemSetup, Start, base_starts, faint_start, film_starts,
                      free_and_structure, layer_starts, layer_values, problem_at, structure_starts)
from ._structure import LAYERS, Key, parse

__all__ = ["Fitted", "Search", "solve_options", "floor_verdict"]


@dataclass(frozen=True)
class Fitted:
    """A candidate's solution: u, its partition and problem, why each held parameter is held, its structure, JᵀJ
    at u (over the samples it was solved on), the values it started from, and the normal equations over every
    sample at u when the noise test computed them."""

    u: Any
    partition: Partition
    problem: Problem
    frozen_why: Dict[str, str]
    structure: Structure
    jtj: Any
    start: Dict[str, Any]
    normal_at_u: Any = None
    released: Tuple[str, ...] = ()
    """Free parameters whose box is the released one (``._release``)."""


class _Plan(NamedTuple):
    """A candidate's set-up: its start values, free and held parameters, structure and starts' problems."""

    values: Dict[str, Any]
    free: Tuple[str, ...]
    frozen_why: Dict[str, str]
    structure: Structure
    setups: List[ProblemSetup]


def solve_options(o: FitOptions, cfg: FitConfig) -> SolveOptions:
    return SolveOptions(o.solver, o.max_steps, o.tol_r, o.tol_a, o.jdt, cfg.starts.screen_steps,
                        cfg.refine.progress_steps)


def floor_verdict(cost: float, floor_cost: float, leads_round: bool, parent_cost: Optional[float],
                  likely_share: float) -> Tuple[bool, bool]:
    """(the cost is at the floor, the candidate is likely the chosen one): a round's first candidate (in queue
    order) whose cost falls to ``likely_share`` of its parent's, though not at the floor (yet), is likely
    chosen; with noise no candidate reaches the floor, and the prediction's build (about 1 s cold) would
    otherwise begin only once the search has chosen.  (On the coated and fuzzy_fabric captures, clean and with
    1 % noise, the layer that wins falls to 2.1-2.9 % (coat) and below 0.3 % (fuzz) of its parent's cost at its
    fourth start; the layers that lose stay at 7.6 % or more of theirs.)"""
    if not math.isfinite(cost):
        return False, False
    if cost <= floor_cost:
        return True, False
    return False, leads_round and parent_cost is not None and cost <= likely_share * parent_cost


class Search:
    """The structure search's state: what it has fitted (``seen``: the candidates, ``fitted``: their solutions),
    and whether it is over (candidates that finish later record nothing).  ``prebuild(key, structure, partition,
    values, u)``: builds the results' functions of a structure that looks chosen, beside the search."""

    def __init__(self, data: FitData, origin: Origin, o: FitOptions, cfg: FitConfig, log: Log, runner,
                 prebuild: Callable[..., None]):
        self.data, self.origin, self.o, self.cfg, self.log, self.runner = data, origin, o, cfg, log, runner
        self.so = solve_options(o, cfg)
        self.prebuild = prebuild
        self.seen: Dict[Key, Candidate] = {}
        self.fitted: Dict[Key, Fitted] = {}
        self.over = threading.Event()
        self._lock = threading.Lock()

    # -- what it found --------------------------------------------------------------------------------

    def values_of(self, key: Key) -> Dict[str, Any]:
        """Fitted values; the frozen ones exactly as given (not rounded through the solver's dtype)."""
        f = self.fitted[key]
        out = as_python(unpacked(f.partition, f.u))
        out.update({k: x for k, x in f.start.items() if k not in f.partition.free})
        return out

    def candidates(self) -> List[Candidate]:
        with self._lock:
            self.over.set()
            return list(self.seen.values())

    def refuse(self, key: Key, why: str) -> None:
        """Record that the candidate of ``key`` is not kept, and why (its fit section says so)."""
        with self._lock:
            self.seen[key] = replace(self.seen[key], implausible=why)

    # -- one candidate --------------------------------------------------------------------------------

    def plan(self, key: Key, warm: Mapping[str, Any], starts, from_data: bool, arrays: Mapping[str, Any],
             leads: bool = True) -> _Plan:
        """A candidate's start values, free parameters, structure and the problems of its (distinct) starts; a
        film's starts from its grid (its solve built beside the grid when the candidate ``leads`` its round)."""
        g = self.origin
        values0 = layer_values(key, warm, g.est, from_data and g.colours_from_data, self.cfg.starts)
        values0.update({k: g.start[k] for k in g.freeze})
        fr, frozen_why, s = free_and_structure(values0, key.base, g.free, tuple(g.freeze), self.o.masking)
        if isinstance(starts, FilmGrid):
            starts = self._film_starts(values0, fr, s, arrays, leads)
        unique: Dict[Tuple, Start] = {}  # the overrides that apply to this candidate's free parameters, each once
        for start in starts or [Start()]:
            kept = start.keep(fr)
            unique.setdefault(kept.ident, kept)
        setups = []
        for start in unique.values():
            v = dict(values0)
            if start.fresh:  # not warm-started: from the data, like a base
                v = layer_values(key, g.start, g.est, g.colours_from_data, self.cfg.starts)
                v.update({k: g.start[k] for k in g.freeze})
            v.update(start.values)
            setups.append(problem_at(v, fr, s, arrays, self.o.jdt))
        return _Plan(values0, fr, frozen_why, s, setups)

    def _film_starts(self, values0, fr, s: Structure, arrays, leads: bool) -> List[Start]:
        # the film's solve is built beside its grid (that build depends only on the structure, the free
        # parameters and the shapes, not on the starts), unless a candidate queued before it is still
        # running: two builds of its own would then slow that one, which decides the round first
        built = None
        if leads:
            at = problem_at(values0, fr, s, arrays, self.o.jdt)
            built = self.runner.beside(prepare_solve, at.problem, at.u0, self.so)
        neutral = {k: self.origin.start[k] for k in self.cfg.starts.film_neutral}
        starts = film_starts(Problem(NO_PARTITION, s, **arrays), values0, self.o.jdt, neutral, self.cfg.starts)
        if built is not None:
            built.result()
        return starts

    def candidate(self, key: Key, warm: Mapping[str, Any], starts, *, from_data: bool = False,
                  seat: Optional[Seat] = None, parent: Optional[Candidate] = None,
                  rescue: Optional[Start] = None) -> Optional[Candidate]:
        """One candidate structure on the search's subset, solved from its starts and scored; ``seat``: its place in
        its layer round (None for the bases); ``parent``: the structure it extends; ``rescue``: a start solved
        only where every one of ``starts`` ends costlier than the parent (:func:`faint_start`).  None: skipped or
        stopped because one queued before it reached the floor, or recorded after the search was over."""
        with jax.enable_x64(self.o.dtype == "float64"):  # (thread-local: the runner's threads need it too)
            if key in self.seen:
                return self.seen[key]
            if seat is not None and seat.is_set():
                # a candidate queued before it already fits below the floor or to the noise: not even compiled
                self.log.say(f"{key.label:40s} skipped: a candidate queued before it reached the floor or the noise")
                return None
            t0 = time.perf_counter()
            plan = self.plan(key, warm, starts, from_data, self.data.search, seat is None or seat.leads())
            cancelled = (lambda: False) if seat is None else seat.is_set
            floor_cost = 0.5 * self.data.m_search * self.data.variance_floor  # the subset's cost at the floor
            first = plan.setups[0]
            watch = self._floor_watch(key, plan.structure, first, floor_cost, seat, parent)
            best = solve_starts(plan.setups, self.so, label=key.label, say=self.log.say, cancelled=cancelled,
                                on_cost=watch, at_floor=floor_cost if self.data.coarse else None,
                                first_call=self.log.first_call)
            if rescue is not None and parent is not None and not cancelled() and best.run.cost > parent.cost:
                # every start ended costlier than the parent: once more, from the parent at a faint layer
                again = self.plan(key, warm, [rescue], from_data, self.data.search, False)
                other = solve_starts(again.setups, self.so, label=key.label + " (faint start)", say=self.log.say,
                                     cancelled=cancelled, on_cost=watch, at_floor=None,
                                     first_call=self.log.first_call)
                if other.run.cost < best.run.cost:
                    plan, best = again, other
            if self.over.is_set():
                return None  # a straggler of a finished round: its result is not used
            cand, normal_all = self._score(key, best, plan, seat, parent, cancelled, time.perf_counter() - t0)
            if cand.ends_search:
                if seat is not None:
                    seat.set()  # as at the floor: no later candidate of the round can gain a layer's worth
                self.prebuild(key, plan.structure, best.setup.problem.partition, best.setup.values, best.run.u)
            with self._lock:
                if self.over.is_set():
                    return None
                self.seen[key] = cand
                self.fitted[key] = Fitted(best.run.u, best.setup.problem.partition, best.setup.problem,
                                          plan.frozen_why, plan.structure, best.run.jtj, best.setup.values,
                                          normal_all if cand.ends_search else None)
            self.log.cost(cand.cost, cand.label)
            self.log.say(f"{cand.label:40s} cost {cand.cost:.4g}  BIC {cand.bic:.1f}  {cand.iterations} steps  "
                         f"{cand.seconds:.1f} s")
            return cand

    def _floor_watch(self, key: Key, s: Structure, first: ProblemSetup, floor_cost: float, seat: Optional[Seat],
                     parent: Optional[Candidate]) -> Callable[[float], None]:
        """Told every cost of the candidate's solves: below the floor no other candidate of its round can beat it
        by the margin (a solve only lowers its cost), so a start at the floor decides the round; a candidate at
        the floor, or the first of its round at ``likely_share`` of its parent's cost, has its results' functions
        built beside its solve."""
        shape = (first.problem.partition, first.values, first.u0)
        leading = seat is not None and seat.index == 0
        parent_cost = None if parent is None else parent.cost

        def watch(c: float) -> None:
            at_floor, likely = floor_verdict(c, floor_cost, leading, parent_cost, self.cfg.search.likely_share)
            if at_floor and seat is not None:
                seat.set()
            if at_floor or likely:
                self.prebuild(key, s, *shape)

        return watch

    def _score(self, key: Key, best: Trial, plan: _Plan, seat, parent, cancelled, seconds: float):
        """The candidate's record: its BIC (the residual variance floored at the dtype's rounding level: below it,
        a better fit only fits rounding noise and must not buy a layer) and its noise tests; and the normal
        equations over every sample at u where the test over more samples computed them."""
        d, cfg, r = self.data, self.cfg, best.run
        m, k = d.m_search, best.setup.problem.partition.size
        bic = m * math.log(max(2.0 * r.cost / m, d.variance_floor)) + k * math.log(m)
        resid = np.asarray(r.residual, dtype=float).reshape(-1, 3)
        white = whiteness(resid, d.pairs_search, cfg.noise)
        within, excess = (rounding(resid, d.rounding_search) if d.rounding_search is not None else (None, None))
        ends, normal_all = False, None
        held = self.heldout_cost(best.setup.problem.partition, plan.structure, r.u)
        added = set(key.layers) - set(parent.layers) if parent is not None else set()
        values = as_python(unpacked(best.setup.problem.partition, r.u))
        # every layer must still mean what it says (a fuzz added with a colour may turn black under a later layer)
        odd = base_problem(values, key.base) or (
            next((p for p in (layer_problem(values, layer) for layer in sorted(key.layers)) if p), "") if added else "")
        # the noise and rounding tests over more samples, for a candidate that the subset does not contradict and
        # that would be kept over its parent (a layer round's candidates)
        kept = parent is None or (not odd and self.beats(r.cost, bic, held, parent))
        screen = len(plan.setups) > 1
        if kept and (self.o.solver == "lm" or screen) and not cancelled() and (
                (white is not None and white.plausible)
                or (within is not None and within >= cfg.noise.rounding_share - cfg.noise.rounding_screen)):
            # (a subset of every sample is already the tests' samples: its residual decides)
            if d.coarse:
                white_t, within_t, excess_t, normal_all = self.noise_test(best.setup.problem.partition, plan.structure,
                                                                          r.u)
            else:
                white_t, within_t, excess_t = white, within, excess
            white = white_t if white_t is not None else white
            within, excess = (within_t, excess_t) if within_t is not None else (within, excess)
            ends = bool((white_t is not None and white_t.white) or (
                within_t is not None and within_t >= cfg.noise.rounding_share
                and excess_t <= cfg.search.layer_min_gain))
        cand = Candidate(key.base, key.layers, r.cost, k, bic, r.converged, r.steps, seconds, r.why, white, within,
                         excess, ends, chroma(resid, d.pairs_search), grazing_excess(resid, d.search["wo"], cfg.search),
                         held, 0 if d.heldout is None else d.heldout.m, m, odd)
        return cand, normal_all

    def beats(self, cost: float, bic: float, heldout: Optional[float], parent: Candidate) -> bool:
        """Whether a candidate that extends ``parent`` by a layer earns it: its BIC falls by ``bic_margin``, its cost
        by ``layer_min_gain``, and its held-out cost (where samples are held out) by ``heldout_gain`` -- under a
        misfit that is not noise, every parameter "pays" in the BIC, and only the held-out samples tell a layer
        that generalises from one that fits the misfit."""
        sc = self.cfg.search
        held_ok = heldout is None or parent.heldout_cost is None or heldout < parent.heldout_cost * (
            1.0 - sc.heldout_gain)
        return cost < parent.cost * (1.0 - sc.layer_min_gain) and bic < parent.bic - sc.bic_margin and held_ok

    def heldout_cost(self, part: Partition, s: Structure, u) -> Optional[float]:
        """½‖r‖² over the held-out samples at u (one evaluation per chunk by the compiled solve), or None."""
        h, so = self.data.heldout, self.so
        if h is None:
            return None
        return summed_normal_equations(h.chunks.problems(part, s), u, "lm", so.max_steps, so.rtol, so.atol)[0]

    def noise_test(self, part: Partition, s: Structure, u):
        """(Whiteness, share within the rounding, share of the squares beyond it, and the normal equations over
        every sample or None) of the residual at u over the tests' samples: one evaluation per chunk by the
        search's own compiled solve."""
        d, so = self.data, self.so
        problems = d.chunks.problems(part, s)[:d.n_test]
        cost, jtj, jtr, rs = summed_normal_equations(problems, u, "lm", so.max_steps, so.rtol, so.atol,
                                                     residuals=True)
        r = d.chunks.join(rs) if d.full_test else np.concatenate(rs)
        pairs, bound = d.pairs_test, d.rounding_test
        h = d.heldout
        if h is not None:  # the held-out samples' residuals too, each with its own neighbours and bounds
            rh = h.chunks.join(summed_normal_equations(h.chunks.problems(part, s), u, "lm", so.max_steps, so.rtol,
                                                       so.atol, residuals=True)[3])
            pairs = joined_pairs(pairs, h.pairs, len(r))
            bound = None if bound is None or h.rounding is None else np.concatenate([bound, h.rounding])
            r = np.concatenate([r, rh])
        white = whiteness(r, pairs, self.cfg.noise)
        within, excess = rounding(r, bound) if bound is not None else (None, None)
        return white, within, excess, ((cost, jtj, jtr) if d.full_test else None)

    # -- the search -----------------------------------------------------------------------------------

    def run(self, structure: str = "auto") -> Candidate:
        """The chosen candidate: the search's (``"auto"``), or the given structure's."""
        if structure != "auto":
            return self._given(parse(structure))
        emitting = bool(np.any(self.origin.est.emission > 0))  # unlit pixels that are not black
        # anisotropy is part of each base (an isotropic truth ends on its bound 0 and is dropped later), and so is
        # emission when unlit pixels glow
        layers = ("anisotropic",) + (("emission",) if emitting else ())
        rough = base_starts(self.cfg.starts, self.o.multistart)
        bases = self.runner.bases(lambda b: self.candidate(Key.of(b, layers), self.origin.start, rough,
                                                           from_data=True), ("dielectric", "metal"))
        best, parents = self._choose_base(bases)
        while self._settled(best) is None:
            challenger = self._round(best, parents, emitting)
            if challenger is None:
                break
            best, parents = challenger, [challenger]
        return best

    def _choose_base(self, bases: Sequence[Candidate]):
        """(the better base, the bases the first layer round extends).  Metalness 0 is the specification's
        default: a metal must score better by the margin, and a dielectric already below the floor is kept.  The
        first round extends both bases (a metal under a thin film or coat can look less like a bare metal than
        like a dielectric), the better one's extensions queued first, unless the worse is ``base_ratio`` worse or
        is a metal in name only (:func:`._plausible.base_problem`)."""
        sc = self.cfg.search
        floor = [2.0 * b.cost / self.data.m_search <= self.data.variance_floor for b in bases]
        best = bases[1] if (bases[1].bic < bases[0].bic - sc.bic_margin and not floor[0]
                            and not bases[1].implausible) else bases[0]
        parents = sorted((b for b in bases if not b.implausible), key=lambda c: c.bic)  # (a near-black metal)
        parents = [c for c in parents if c.cost <= sc.base_ratio * parents[0].cost or c is parents[0]]
        return best, parents

    def _settled(self, c: Candidate) -> Optional[str]:
        """Why no layer has enough left to fit (below the floor, or fitted to the noise or the rounding; said),
        or None."""
        if 2.0 * c.cost / self.data.m_search <= self.data.variance_floor:
            return ""
        if not c.ends_search:
            return None
        w = c.whiteness
        why = (f"residual is spatially white (neighbour correlation {w.correlation:.4f} ± {w.error:.4f}, "
               f"{w.pairs} pairs)" if w is not None and w.white else
               f"reproduces {100 * c.within_rounding:.1f} % of the values to within their code values' rounding")
        self.log.say(f"{c.label:40s} {why}: the search stops")
        return why

    def _round(self, best: Candidate, parents: Sequence[Candidate], emitting: bool) -> Optional[Candidate]:
        """One layer round: every layer not yet in each parent, in the order :func:`layer_order` gives; the round's
        best candidate among those that earn their layer over ``best`` (:meth:`beats`; with noise a warm-started
        layer's longer solve alone can buy the BIC's margin, hence the least gain in cost), else None.  The best
        has the lowest held-out cost, or the lowest BIC where no samples are held out."""
        sc = self.cfg.search
        keys, tasks = [], []
        for parent in parents:
            pkey = Key.of(parent.base, parent.layers)
            warm = self.values_of(pkey)
            for layer in layer_order(parent.chroma, LAYERS, parent.grazing_excess, sc):
                if layer not in parent.layers and (layer != "emission" or emitting):
                    starts = layer_starts(layer, self.cfg.starts, self.o.multistart)
                    faint = faint_start(layer, self.cfg.starts, self.o.multistart)
                    keys.append(pkey.plus(layer))
                    tasks.append(lambda seat, k=keys[-1], w=warm, st=starts, p=parent, f=faint:
                                 self.candidate(k, w, st, seat=seat, parent=p, rescue=f))
        results = self.runner.round(tasks, lambda j: self.log.say(
            f"{keys[j].label:40s} stopped: a candidate queued before it reached the floor or the noise"))
        trials = [c for c in results if c is not None and not c.implausible
                  and self.beats(c.cost, c.bic, c.heldout_cost, best)]
        # where samples are held out, the one that generalises best wins: under a misfit the subset's BIC prefers
        # whichever layer fits the misfit (a dim metal under a blue fuzz for an acrylic), held-out samples do not
        held = all(c.heldout_cost is not None for c in trials)
        return min(trials, key=lambda c: c.heldout_cost if held else c.bic) if trials else None

    def _given(self, key: Key) -> Candidate:
        """A structure fitted as given: from every base start combined with its layers' own; a film as in the search,
        the structure without it first, then the film from the grid of its optical thickness at that fit's values
        (from the default start alone, a film lands in one of its cost's many narrow basins)."""
        starts = structure_starts(key, self.cfg.starts, self.o.multistart)
        if self.o.multistart and "thin_film" in key.layers:
            under = key.without("thin_film")
            self.candidate(under, self.origin.start, starts, from_data=True)
            return self.candidate(key, self.values_of(under), FILM_GRID)
        return self.candidate(key, self.origin.start, starts, from_data=True)
