"""A Ctrl-C that is not lost on the way: the command line's SIGINT handler records it before raising
KeyboardInterrupt, and long loops check the record between their steps (:func:`check`).

Python drops a KeyboardInterrupt raised while a finaliser runs (a ``__del__`` or a weakref callback:
"Exception ignored in ..."), and numba hands one raised inside a compiled kernel back as a SystemError;
either way the interrupt would be gone and the run would go on to its end. With the record, the loop
stops at its next step all the same.

A SIGTERM (what a batch system, ``kill`` or a container's stop sends before it kills) is taken as a Ctrl-C:
the same handler records it and raises KeyboardInterrupt, so the command stops as cleanly (finished work kept,
no half-written file, one line) and :func:`last_signal` tells it which of the two stopped it.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["STOP_SIGNALS", "carries", "check", "deferred", "last_signal", "note", "recording", "requested"]

#: The signals taken as a request to stop: Ctrl-C and a polite kill (``kill``, a batch system's time limit)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_REQUESTED = False
_LAST_SIGNAL: int | None = None


def requested() -> bool:
    """Whether a Ctrl-C arrived while :func:`recording` was on."""
    return _REQUESTED


def check() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C arrived (and was perhaps lost on the way)."""
    if _REQUESTED:
        raise KeyboardInterrupt


def note(signum: int = signal.SIGINT, *, stop: bool = True) -> None:
    """Record a Ctrl-C, or the SIGTERM ``signum`` says (for a handler of its own, as the training loop's).
    ``stop=False`` only remembers which signal it was, for :func:`last_signal`, without asking the loops that
    :func:`check` to stop (the training loop's first press, which lets the step under way finish)."""
    global _REQUESTED, _LAST_SIGNAL
    _LAST_SIGNAL = int(signum)
    if stop:
        _REQUESTED = True


def last_signal() -> int | None:
    """The signal (``signal.SIGINT`` or ``signal.SIGTERM``) of the last request to stop recorded since the last
    :func:`recording` block began; still there after that block has ended, for the command's final message and
    exit status (130 after a Ctrl-C, 143 after a SIGTERM). None: none was recorded."""
    return _LAST_SIGNAL


def carries(exc: BaseException | None) -> bool:
    """Whether ``exc`` is or was caused by a Ctrl-C: a KeyboardInterrupt that arrived inside a compiled kernel
    comes back as the SystemError "returned a result with an exception set", the interrupt as its context."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _handler(signum, frame) -> None:
    note(signum)
    raise KeyboardInterrupt


def _can_set_handler(signum: int = signal.SIGINT) -> bool:
    """Python lets this thread set a handler of ``signum``, and that signal is not ignored (as Ctrl-C is for a
    shell's background job, or SIGTERM under ``nohup``-like launchers that ignore it on purpose)."""
    return threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signum) is not signal.SIG_IGN


@contextmanager
def deferred():
    """Hold a Ctrl-C back while the block runs (a few renames that must all happen, or none): once the block
    has finished, or failed, it goes to the earlier SIGINT handler (:func:`recording`'s records it and raises
    KeyboardInterrupt; Python's default raises it; a handler of its own, as the training loop's, gets up to
    two presses, its "again: stop at once"). A KeyboardInterrupt raised so replaces an error of the block
    (that error its context). A SIGTERM is held back the same way, then goes to its earlier handler
    (:func:`recording`'s; where that is the default, the process ends by it then, as it would have at once).
    Where no handler can be set the block runs as it is. (A SIGKILL cannot be held back.)"""
    held: list = []
    previous = {}
    for signum in STOP_SIGNALS:
        if _can_set_handler(signum):
            previous[signum] = signal.signal(signum, lambda signum, frame: held.append((signum, frame)))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        # (a SIGTERM first: the stronger request, whose message and status the command then gives)
        for signum, frame in [h for h in held if h[0] == signal.SIGTERM][:1] + \
                [h for h in held if h[0] == signal.SIGINT][:2]:
            handler = previous[signum]
            if callable(handler):
                handler(signum, frame)
            elif signum == signal.SIGINT:  # (SIG_DFL, or a handler not set from Python)
                raise KeyboardInterrupt
            else:  # SIGTERM's default: the process ends by it, now that the block is done
                signal.raise_signal(signum)


@contextmanager
def recording():
    """Record every Ctrl-C and SIGTERM while the block runs (the main thread's handlers, where Python lets one
    be set and the signal is not ignored, as Ctrl-C is for a shell's background job), each raising
    KeyboardInterrupt; the earlier handlers and a clear record after it (:func:`last_signal` stays, for the
    command's message)."""
    global _REQUESTED, _LAST_SIGNAL
    _REQUESTED = False
    _LAST_SIGNAL = None
    previous = {}
    for signum in STOP_SIGNALS:
        if _can_set_handler(signum):
            previous[signum] = signal.signal(signum, _handler)
    try:
        yield
    finally:
        for signum, handler in previous.items():  # (None: a handler not set from Python, as where Python is embedded)
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        _REQUESTED = False
