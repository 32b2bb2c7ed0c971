"""Threads that build and run compiled functions beside each other: cancellation, the order of builds, and
work started beside the caller.

This is the scheduling half of compiling on the fly; the compiled functions and their store on disk are
:mod:`openpbr_fit._aot`, which asks this module, around every build, whether the build is still wanted
(:func:`check_cancelled`, :func:`before_build`) and whose turn it is to trace (:func:`turn`).  Everything here
is per thread (``threading.local``): a thread outside every block below builds and runs as if this module
did not exist.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Dict, Optional

import jax

class Cancelled(Exception):
    """Raised in a thread whose :func:`cancel_when` check says its work is no longer wanted: by a call of a
    :class:`CachedJit` function, and between the trace, the lowering and the XLA compile of a build."""


_CANCEL = threading.local()
_BUILDING: set = set()
"""Idents of the threads inside a build now (see :func:`is_building`)."""


@contextlib.contextmanager
def cancel_when(check: Callable[[], bool], before_build: Optional[Callable[[], None]] = None):
    """Within this block, in this thread, a compiled function's call (and each stage of a build) first asks
    ``check()`` and raises :class:`Cancelled` when it is true.  An XLA compile cannot be interrupted once
    begun; this stops the work of a thread before its next trace, lowering, compile or run.
    ``before_build()``, when given, is called before a build begins: it may wait, or raise Cancelled."""
    previous = getattr(_CANCEL, "check", None), getattr(_CANCEL, "before_build", None)
    _CANCEL.check, _CANCEL.before_build = check, before_build
    try:
        yield
    finally:
        _CANCEL.check, _CANCEL.before_build = previous


class _Turns:
    """The Python side of builds (the trace and the lowering, which hold the GIL) one thread at a time, the
    most urgent first (see :func:`urgency`); a thread in its turn may build again inside it (reentrant).

    Two threads tracing at once only take turns on the GIL, so both traces end late; one after the other,
    the first one's XLA compile (which releases the GIL) overlaps the second one's trace.

    An urgency level can be announced before its thread starts (:func:`announce`): until that thread
    arrives (asks for a turn, or runs a compiled function it did not have to build) or its
    :func:`announced` block ends, threads of a higher level wait for their first turn too.  Without it,
    the order of two threads started together would be decided by whichever asked first."""

    def __init__(self):
        self._cond = threading.Condition(threading.RLock())
        self._owner: Optional[int] = None
        self._depth = 0
        self._waiting: list = []  # (urgency, arrival) of the threads waiting for a turn
        self._arrivals = 0
        self._announced: Dict[int, int] = {}  # urgency level -> threads announced that have not arrived

    def announce(self, level: int) -> "Announcement":
        with self._cond:
            self._announced[level] = self._announced.get(level, 0) + 1
        return Announcement(self, level)

    def arrive(self) -> None:
        """This thread's announcement (if any) no longer holds the others."""
        token = getattr(_CANCEL, "announced", None)
        if token is not None:
            _CANCEL.announced = None
            token.withdraw()

    def _withdraw(self, level: int) -> None:
        with self._cond:
            n = self._announced.get(level, 0) - 1
            if n > 0:
                self._announced[level] = n
            else:
                self._announced.pop(level, None)
            self._cond.notify_all()

    def _blocked(self, ticket) -> bool:
        return (self._owner is not None or min(self._waiting) != ticket
                or any(level < ticket[0] for level in self._announced))

    @contextlib.contextmanager
    def turn(self, poll: float = 0.02):
        me = threading.get_ident()
        with self._cond:
            if self._owner == me:
                self._depth += 1
            else:
                self._arrivals += 1
                ticket = (getattr(_CANCEL, "urgency", 0), self._arrivals)
                self._waiting.append(ticket)
                self.arrive()  # this thread is in the queue now (the condition's lock is reentrant)
                try:
                    while self._blocked(ticket):
                        self._cond.wait(poll)
                        _check_cancelled()
                finally:
                    self._waiting.remove(ticket)
                    self._cond.notify_all()
                self._owner, self._depth = me, 1
        try:
            yield
        finally:
            with self._cond:
                self._depth -= 1
                if not self._depth:
                    self._owner = None
                    self._cond.notify_all()


class Announcement:
    """A thread of an urgency level announced before it starts (:func:`announce`); ``withdraw()`` (once,
    any later call does nothing) ends it."""

    def __init__(self, turns: _Turns, level: int):
        self._turns, self.level = turns, level
        self._lock = threading.Lock()
        self._open = True

    def withdraw(self) -> None:
        with self._lock:
            if not self._open:
                return
            self._open = False
        self._turns._withdraw(self.level)


_TURNS = _Turns()


@contextlib.contextmanager
def urgency(level: int):
    """Within this block, this thread's builds take their turn to trace (see :class:`_Turns`) after those of
    threads of a lower ``level`` that are waiting too (0 where none is set; equal levels in order of arrival)."""
    previous = getattr(_CANCEL, "urgency", 0)
    _CANCEL.urgency = level
    try:
        yield
    finally:
        _CANCEL.urgency = previous


@contextlib.contextmanager
def also_cancel_when(check: Callable[[], bool]):
    """As :func:`cancel_when`, keeping this thread's present check (and ``before_build``) too."""
    previous = getattr(_CANCEL, "check", None)
    combined = check if previous is None else (lambda: previous() or check())
    with cancel_when(combined, getattr(_CANCEL, "before_build", None)):
        yield


def announce(level: int) -> Announcement:
    """Announces a thread of this urgency ``level`` that is about to start (e.g. a round's candidate, from
    the thread that submits it): see :class:`_Turns`.  The thread runs inside ``announced(token)``; whoever
    may drop the thread before it starts (a cancelled future) withdraws the token."""
    return _TURNS.announce(level)


@contextlib.contextmanager
def announced(token: Announcement):
    """The block of the thread announced by ``token``: the announcement ends when the thread first asks for
    a turn or runs a compiled function it did not have to build, or at the latest when the block ends."""
    previous = getattr(_CANCEL, "announced", None)
    _CANCEL.announced = token
    try:
        yield
    finally:
        token.withdraw()
        _CANCEL.announced = previous


def check_cancelled() -> None:
    """Raises :class:`Cancelled` where this thread's :func:`cancel_when` check says so: for a point inside a
    function being traced (a trace takes up to seconds and holds the turn of :class:`_Turns`; once its
    result is no longer wanted, the trace stops there and the next thread's turn begins)."""
    _check_cancelled()


def _check_cancelled() -> None:
    check = getattr(_CANCEL, "check", None)
    if check is not None and check():
        raise Cancelled()


def is_building(ident: int) -> bool:
    """Whether the thread ``ident`` (``threading.get_ident()``) is building a compiled function now."""
    return ident in _BUILDING


def before_build() -> None:
    """Called by a build before it begins: this thread's ``before_build`` gate of :func:`cancel_when`, if any
    (it may wait, or raise :class:`Cancelled`)."""
    gate = getattr(_CANCEL, "before_build", None)
    if gate is not None:
        gate()


@contextlib.contextmanager
def building():
    """The block of a build (trace, lowering, compile): this thread counts as building (:func:`is_building`)."""
    me = threading.get_ident()
    _BUILDING.add(me)
    try:
        yield
    finally:
        _BUILDING.discard(me)


def turn(light: bool = False):
    """The block of a build's trace and lowering: this thread's turn among the builds (see :class:`_Turns`); a
    ``light`` build (a function of a few operations) takes no turn."""
    return contextlib.nullcontext() if light else _TURNS.turn()


def arrive() -> None:
    """This thread's announcement (if any) no longer holds the others back: it is not about to build."""
    _TURNS.arrive()


def beside(fn: Callable[..., Any], *args, **kwargs):
    """Runs ``fn(*args, **kwargs)`` in a thread of its own with this thread's :func:`cancel_when` checks,
    :func:`urgency` and 64-bit mode (all thread-local); returns its ``concurrent.futures.Future`` (a
    :class:`Cancelled` inside ends it quietly: the caller's own next call raises it where it matters)."""
    check, before_build = getattr(_CANCEL, "check", None), getattr(_CANCEL, "before_build", None)
    level = getattr(_CANCEL, "urgency", 0)
    x64 = bool(jax.config.jax_enable_x64)

    def job():
        with cancel_when(check or (lambda: False), before_build), urgency(level), jax.enable_x64(x64):
            try:
                return fn(*args, **kwargs)
            except Cancelled:
                return None

    pool = ThreadPoolExecutor(max_workers=1)
    try:
        return pool.submit(job)
    finally:
        pool.shutdown(wait=False)


__all__ = ["Cancelled", "cancel_when", "also_cancel_when", "check_cancelled", "urgency", "announce", "announced",
           "Announcement", "is_building", "before_build", "building", "turn", "arrive", "beside"]
