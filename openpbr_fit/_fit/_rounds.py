"""Running the search's candidates: in turn (:class:`SequentialRunner`) or side by side (:class:`ThreadedRunner`).

A layer round's candidates are independent: in threads their builds (most of a cold fit's time) overlap, one's
trace (which holds the GIL, see :mod:`openpbr_fit._threads`) beside another's XLA compile.  Which candidate a
round keeps does not depend on that: the first candidate in queue order that reaches the floor (or, once solved,
the noise) decides the round; the ones queued after it are skipped or stopped, the ones before it run to their
end (:class:`Round`).  So both runners choose the same; the sequential one is the search read without threads.

A task is ``task(seat) -> Candidate | None``; its :class:`Seat` tells it whether one queued before it has
reached the floor (``is_set``), lets it say that it has (``set``), and whether it leads the round (``leads``).
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

from .. import _threads

__all__ = ["Round", "Seat", "SequentialRunner", "ThreadedRunner", "gather", "runner"]


class Round:
    """Which candidates of a layer round, by queue position, fit below the floor (or, once solved, to the
    noise; "reaches the floor" below means either).

    The first candidate in queue order that reaches the floor decides the round: a candidate queued
    after it is skipped before it starts and stopped between solver pieces (it is not considered), while
    the ones queued before it run to their end, never stopped.  Whether each of those reaches the floor
    is therefore fixed, and so is the outcome: it does not depend on which thread happened to be faster."""

    def __init__(self, n: int):
        self._reached = [False] * n
        self._threads: Dict[int, int] = {}  # queue position -> ident of the thread fitting it now
        self._cold = False  # a candidate of this round has begun a build
        self._lock = threading.Lock()

    def seat(self, j: int) -> "Seat":
        return Seat(self, j)

    def begin(self, j: int) -> None:
        with self._lock:
            self._threads[j] = threading.get_ident()

    def end(self, j: int) -> None:
        with self._lock:
            self._threads.pop(j, None)

    def running_before(self, j: int) -> bool:
        """Whether a candidate queued before ``j`` is running now."""
        with self._lock:
            return any(k < j for k in self._threads)

    def solving_before(self, j: int) -> bool:
        """Whether a candidate queued before ``j`` is running and not building a compiled function."""
        with self._lock:
            idents = [t for k, t in self._threads.items() if k < j]
        return any(not _threads.is_building(t) for t in idents)

    def hold_build(self, j: int, poll: float = 0.02) -> None:
        """Called before candidate ``j`` begins a build: raise :class:`_threads.Cancelled` once one queued
        before it has reached the floor; in a round that has built nothing yet, wait while one queued before it
        is solving.

        In a warm process every candidate loads its executables from disk and the round's solves end
        within a second or two: a later candidate whose executable is missing (a cold run stopped it
        before it was built) would otherwise trace and compile it beside those solves and slow them, and
        then likely be stopped.  In a cold round nothing waits here; the builds themselves take turns by
        queue position (``_threads.urgency``: one trace at a time)."""
        while True:
            if self.reached_before(j):
                raise _threads.Cancelled()
            if self._cold or not self.solving_before(j):
                self._cold = True  # (a plain flag: only ever set, read without the lock)
                return
            time.sleep(poll)

    def reached_before(self, j: int) -> bool:
        with self._lock:
            return any(self._reached[:j])

    def mark(self, j: int) -> None:
        with self._lock:
            self._reached[j] = True

    def first(self) -> Optional[int]:
        with self._lock:
            return next((j for j, r in enumerate(self._reached) if r), None)


@dataclass(frozen=True)
class Seat:
    """A candidate's view of its round, like a ``threading.Event``: ``is_set()`` once a candidate queued
    before it reached the floor, ``set()`` when it reaches the floor itself."""

    round: Round
    index: int

    def is_set(self) -> bool:
        return self.round.reached_before(self.index)

    def set(self) -> None:
        self.round.mark(self.index)

    def leads(self) -> bool:
        """Whether no candidate queued before this one is running (its work is on the round's critical path)."""
        return not self.round.running_before(self.index)


def _done(value: Any = None) -> Future:
    fut: Future = Future()
    fut.set_result(value)
    return fut


class SequentialRunner:
    """Every task in the caller's thread, in queue order; what would run beside runs at once."""

    def bases(self, task: Callable[[Any], Any], items: Iterable) -> list:
        return [task(x) for x in items]

    def round(self, tasks: Sequence[Callable[[Seat], Any]], stopped: Callable[[int], None]) -> list:
        """The results of a round's tasks up to the first that reaches the floor (those after it do not run)."""
        rnd = Round(len(tasks))
        out = []
        for j, task in enumerate(tasks):
            out.append(task(rnd.seat(j)))
            if rnd.first() is not None:
                break
        return out

    def beside(self, fn: Callable, *args) -> Future:
        return _done(fn(*args))

    def prebuild(self, key, job: Callable[[], None]) -> None:
        """(Building the results' functions early only pays beside other work: here they are built when used.)"""

    def prebuilt(self, key) -> Optional[Future]:
        return None

    def close(self) -> None:
        pass


class ThreadedRunner:
    """The bases and a round's candidates in a pool of ``workers`` threads (see the module); builds that the
    results will need (``prebuild``) in a thread of their own."""

    def __init__(self, workers: int):
        self._pool = ThreadPoolExecutor(max_workers=workers)
        self._prebuilder = ThreadPoolExecutor(max_workers=1)
        self._prebuilt: Dict[Any, Future] = {}
        self._lock = threading.Lock()
        self._closed = False

    def bases(self, task: Callable[[Any], Any], items: Iterable) -> list:
        return list(self._pool.map(task, items))

    def round(self, tasks: Sequence[Callable[[Seat], Any]], stopped: Callable[[int], None]) -> list:
        """The results of the round's tasks up to the first that reaches the floor (see :func:`gather`).  Each
        runs with its seat's cancellation, its queue position's urgency, announced before any starts (a later
        one's first trace then waits for an earlier one's, whichever thread asks first: ``_threads.announce``);
        ``stopped(j)`` is told of a task stopped by one queued before it."""
        rnd = Round(len(tasks))
        tokens = [_threads.announce(1 + j) for j in range(len(tasks))]
        futures = []
        try:
            for j, task in enumerate(tasks):
                fut = self._pool.submit(self._seated, task, rnd.seat(j), tokens[j], stopped)
                # (a task cancelled before it starts withdraws its announcement too)
                fut.add_done_callback(lambda _, t=tokens[j]: t.withdraw())
                futures.append(fut)
        except BaseException:  # none may stay announced: it would hold this process's later builds
            for token in tokens:
                token.withdraw()
            raise
        return gather(futures, rnd)

    @staticmethod
    def _seated(task, seat: Seat, token, stopped) -> Any:
        rnd = seat.round
        rnd.begin(seat.index)
        try:
            with _threads.cancel_when(seat.is_set, lambda: rnd.hold_build(seat.index)), \
                    _threads.urgency(1 + seat.index), _threads.announced(token):
                return task(seat)
        except _threads.Cancelled:
            stopped(seat.index)
            return None
        finally:
            rnd.end(seat.index)

    def beside(self, fn: Callable, *args) -> Future:
        return _threads.beside(fn, *args)

    def prebuild(self, key, job: Callable[[], None]) -> None:
        """Runs ``job`` (builds of the results' functions for the structure ``key``) in the prebuild thread, once
        per key, unless the runner is closed."""
        with self._lock:
            if key not in self._prebuilt and not self._closed:
                self._prebuilt[key] = self._prebuilder.submit(job)

    def prebuilt(self, key) -> Optional[Future]:
        with self._lock:
            self._closed = True  # (the search has chosen: no more prebuilds)
            return self._prebuilt.get(key)

    def close(self) -> None:
        """Shuts the pools down (queued candidates are cancelled; idle workers would keep the process alive)."""
        with self._lock:
            self._closed = True
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._prebuilder.shutdown(wait=False)


def gather(futures: List[Future], rnd: Round, poll: float = 0.05) -> list:
    """The results of a layer round's candidates (futures, in queue order; see :class:`Round`).  Once the
    first candidate that reached the floor and every one before it have finished, the round is decided:
    later candidates that have not started are cancelled, and later ones still running are not waited for:
    they stop before their next compiled call or build stage (``_threads.cancel_when``), but an XLA compile
    cannot be interrupted, so a straggler inside one finishes it in its thread, overlapping the refine,
    and records nothing."""
    while True:
        first = rnd.first()
        keep = futures if first is None else futures[:first + 1]
        if all(fut.done() for fut in keep):
            if rnd.first() == first:  # (one may have reached the floor since ``first`` was read)
                break
            continue
        wait([fut for fut in keep if not fut.done()], timeout=poll, return_when=FIRST_COMPLETED)
    for fut in futures[len(keep):]:
        fut.cancel()
    return [fut.result() for fut in keep if not fut.cancelled()]


def runner(workers: int):
    """The runner for ``FitConfig.workers``: 1 the sequential one, else threads (0: 2-4 from the cores)."""
    if workers == 1:
        return SequentialRunner()
    return ThreadedRunner(workers if workers > 1 else max(2, min(4, os.cpu_count() or 2)))
