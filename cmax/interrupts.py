"""A Ctrl-C that is not lost on the way: the command line's SIGINT handler records it before raising
KeyboardInterrupt, and long loops check the record between their steps (:func:`check`).

Python drops a KeyboardInterrupt raised while a finaliser runs (a ``__del__`` or a weakref callback:
"Exception ignored in ..."), and numba hands one raised inside a compiled kernel back as a SystemError;
either way the interrupt would be gone and the run would go on to its end. With the record, the loop
stops at its next step all the same.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["carries", "check", "deferred", "note", "recording", "requested"]

_REQUESTED = False


def requested() -> bool:
    """Whether a Ctrl-C arrived while :func:`recording` was on."""
    return _REQUESTED


def check() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C arrived (and was perhaps lost on the way)."""
    if _REQUESTED:
        raise KeyboardInterrupt


def note() -> None:
    """Record a Ctrl-C (for a SIGINT handler of its own, as the training loop's)."""
    global _REQUESTED
    _REQUESTED = True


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
    note()
    raise KeyboardInterrupt


def _can_set_handler() -> bool:
    """Python lets this thread set a SIGINT handler, and Ctrl-C is not ignored (as for a shell's background job)."""
    return threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signal.SIGINT) is not signal.SIG_IGN


@contextmanager
def deferred():
    """Hold a Ctrl-C back while the block runs (a few renames that must all happen, or none): once the block
    has finished, or failed, it goes to the earlier SIGINT handler (:func:`recording`'s records it and raises
    KeyboardInterrupt; Python's default raises it; a handler of its own, as the training loop's, gets up to
    two presses, its "again: stop at once"). A KeyboardInterrupt raised so replaces an error of the block
    (that error its context). Where no handler can be set the block runs as it is. (A SIGKILL cannot be
    held back.)"""
    if not _can_set_handler():
        yield
        return
    held = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
        for frame in held[:2]:
            if not callable(previous):  # (SIG_DFL, or a handler not set from Python)
                raise KeyboardInterrupt
            previous(signal.SIGINT, frame)


@contextmanager
def recording():
    """Record every Ctrl-C while the block runs (the main thread's SIGINT handler, where Python lets one be
    set and Ctrl-C is not ignored, as for a shell's background job); the earlier handler and a clear record
    after it."""
    global _REQUESTED
    _REQUESTED = False
    installed, previous = False, None
    if _can_set_handler():
        previous = signal.signal(signal.SIGINT, _handler)
        installed = True
    try:
        yield
    finally:
        if installed:  # (None: a handler not set from Python, as where Python is embedded)
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
        _REQUESTED = False
