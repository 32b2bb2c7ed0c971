"""One candidate's solve: its starts screened by short LM runs, the best of them halved, the best one solved to
convergence (successive halving).

Several starts are screened by the ``lm`` solver whatever the named solver: the stock ones run each solve to
their own tolerance (a multi-start of full solves took 150 s on the plastic capture with gauss-newton); the named
solver then solves from the best start.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, List, NamedTuple, Optional, Sequence

import numpy as np
import optimistix as optx

from .._aot import device_array
from ._problem import Problem, lm_run
from ._starts import ProblemSetup

__all__ = ["SolveOptions", "Run", "Trial", "solve_in_pieces", "halving", "prepare_solve", "solve_starts",
           "stop_reason"]


@dataclass(frozen=True)
class SolveOptions:
    """What every solve of a fit shares: the solver and its budget and tolerances, the dtype, and the steps of a
    screening run and of a progress piece."""

    solver: str
    max_steps: int
    rtol: float
    atol: float
    dtype: Any
    screen_steps: int
    progress_steps: int


class Run(NamedTuple):
    """A solve so far: where it is, its cost, whether it converged, its steps, JᵀJ there (``lm``; else None), its
    damping, why it stopped unconverged ('' or the stock solver's reason) and its residuals there (flattened)."""

    u: Any
    cost: float
    converged: bool
    steps: int
    jtj: Any
    damping: float
    why: str
    residual: Any


class Trial(NamedTuple):
    """One start's run and its set-up (values, problem, start vector)."""

    run: Run
    setup: ProblemSetup


def stop_reason(result) -> str:
    """optimistix's message for a result, first sentence only ('' for success)."""
    return optx.RESULTS[result].split(". ")[0].split("\n")[0].rstrip(".")


def solve_in_pieces(problem: Problem, u0, steps: int, solver: str, o: SolveOptions, label: Optional[str],
                    say: Callable[[str], None], damping: float = 1e-3,
                    cancelled: Callable[[], bool] = lambda: False,
                    on_cost: Callable[[float], None] = lambda c: None) -> Run:
    """Up to ``steps`` solver steps from u0.

    ``lm`` runs in pieces of ``o.progress_steps`` steps (one compiled function: the budget and the damping are
    traced) and reports each piece through ``say`` when ``label`` is given; converged means that the solver
    stopped on its own tolerances before the budget ran out.  ``cancelled()`` is asked between pieces: when it
    says so the solve ends there, unconverged; ``on_cost(cost)`` is told the cost after every piece.
    """
    if solver != "lm":
        s = lm_run(problem, u0, device_array(o.max_steps + 1, np.int32), device_array(damping, o.dtype), solver,
                   o.max_steps, o.rtol, o.atol)
        on_cost(float(s.cost))
        return Run(s.u, float(s.cost), bool(s.result == optx.RESULTS.successful), int(s.steps), s.jtj, damping,
                   stop_reason(s.result), s.residual)
    done, u, t0 = 0, u0, time.perf_counter()
    while True:
        budget = min(o.progress_steps if label else steps, steps - done)
        s = lm_run(problem, u, device_array(budget, np.int32), device_array(damping, o.dtype), solver, o.max_steps,
                   o.rtol, o.atol)
        u, done, cost, damping = s.u, done + int(s.steps), float(s.cost), float(s.damping)
        on_cost(cost)
        finished = int(s.steps) < budget
        if finished or done >= steps or not math.isfinite(cost) or cancelled():
            why = "" if math.isfinite(cost) else "non-finite cost"
            return Run(u, cost, finished and not why, done, s.jtj, damping, why, s.residual)
        say(f"  {label}: step {done}, cost {cost:.4g}, {time.perf_counter() - t0:.1f} s")


def _cost_key(trial: Trial) -> float:
    """The sort key of a start: its cost, a non-finite one last."""
    return trial.run.cost if math.isfinite(trial.run.cost) else math.inf


def halving(trials: Sequence[Trial], go_on: Callable[[Trial], Trial], at_floor: Optional[float]) -> List[Trial]:
    """The second stage of successive halving: ``trials`` sorted by cost; the best quarter of them (at least two)
    go on (``go_on(trial)``, unless converged already), in order, and come back sorted by cost.

    Once one of them ends at or below ``at_floor`` (the subset's cost at the floor, when a refine on every
    sample follows), the rest are not run: no start can beat it by the BIC's margin there, and the refine
    goes on from it.  (On the clean coated capture the coat's second start took 16 steps after the first
    had reached the floor.)"""
    kept: List[Trial] = []
    for trial in trials[:max(2, len(trials) // 4)]:
        if at_floor is not None and any(k.run.cost <= at_floor for k in kept):
            break
        kept.append(trial if trial.run.converged else go_on(trial))
    return sorted(kept, key=_cost_key)


def prepare_solve(problem: Problem, u0, o: SolveOptions) -> None:
    """Builds the ``lm_run`` that :func:`solve_in_pieces` with these arguments calls (its budget and damping are
    traced: any values), without running it (``CachedJit.prepare``)."""
    lm_run.prepare(problem, u0, device_array(1, np.int32), device_array(1e-3, o.dtype), "lm", o.max_steps, o.rtol,
                   o.atol)


def solve_starts(setups: Sequence[ProblemSetup], o: SolveOptions, *, label: str, say: Callable[[str], None],
                 cancelled: Callable[[], bool], on_cost: Callable[[float], None], at_floor: Optional[float],
                 first_call: Callable[[float, float], None], u_start=None) -> Trial:
    """The best start's solve (its run, with every step it took).  Each start runs ``o.screen_steps`` LM steps
    when there are several (else the named solver to convergence); the best quarter (at least two) run twice
    as many more (:func:`halving`), and the best one goes on to convergence with the named solver.
    ``u_start``: the first start's vector instead of its own (the search's optimum, not clipped off the bounds
    again); ``first_call(t0, t1)``: the span of the first solve (which includes its compile)."""
    screen = len(setups) > 1
    screener = "lm" if screen else o.solver
    trials: List[Trial] = []
    for j, setup in enumerate(setups):
        if j and cancelled():
            break
        u0 = setup.u0 if u_start is None else u_start
        t0 = time.perf_counter()
        run = solve_in_pieces(setup.problem, u0, o.screen_steps if screen else o.max_steps, screener, o,
                              None if screen else label, say, cancelled=cancelled, on_cost=on_cost)
        if j == 0:
            first_call(t0, time.perf_counter())
        trials.append(Trial(run, setup))
    trials.sort(key=_cost_key)
    if screen and len(trials) > 2 and not cancelled():
        def go_on(trial: Trial) -> Trial:
            r = trial.run
            more = solve_in_pieces(trial.setup.problem, r.u, 2 * o.screen_steps, screener, o, None, say, r.damping,
                                   cancelled, on_cost)
            return Trial(more._replace(steps=r.steps + more.steps), trial.setup)

        trials = halving(trials, go_on, at_floor)
    best = trials[0]
    r = best.run
    if screen and (not r.converged or o.solver != screener) and not cancelled():
        more = solve_in_pieces(best.setup.problem, r.u, o.max_steps - r.steps, o.solver, o, label, say, r.damping,
                               cancelled, on_cost)
        best = Trial(more._replace(steps=r.steps + more.steps), best.setup)
    return best
