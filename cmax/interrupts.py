"""A Ctrl-C that cannot be lost: the command line's SIGINT handler records it before raising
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

__all__ = ["check", "recording", "requested"]

_REQUESTED = False


def requested() -> bool:
    """Whether a Ctrl-C arrived while :func:`recording` was on."""
    return _REQUESTED


def check() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C arrived (and was perhaps lost on the way)."""
    if _REQUESTED:
        raise KeyboardInterrupt


def _handler(signum, frame) -> None:
    global _REQUESTED
    _REQUESTED = True
    raise KeyboardInterrupt


@contextmanager
def recording():
    """Record every Ctrl-C while the block runs (the main thread's SIGINT handler, where Python lets one be
    set and Ctrl-C is not ignored, as for a shell's background job); the earlier handler and a clear record
    after it."""
    global _REQUESTED
    _REQUESTED = False
    previous = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not \
            signal.SIG_IGN:
        previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        _REQUESTED = False
