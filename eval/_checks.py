"""Argument checks shared by eval's metrics, ground-truth readers and writers, figures and tables: one place
per kind of input (a real-valued array, a bool flag), each raising the caller's own error class and naming the
argument (``cmax.events._number`` is the check of one real number)."""

from __future__ import annotations

import numpy as np

from cmax._arrays import real_array  # noqa: F401  (re-exported: the array check lives with cmax's)


def flag(name: str, value, error: type[Exception] = TypeError) -> bool:
    """``value`` as a Python bool; ``error`` naming ``name`` unless it is True or False (a numpy bool too):
    ``if value:`` took any truthy value as True, the string "no" or "False" among them."""
    if not isinstance(value, (bool, np.bool_)):
        raise error(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
    return bool(value)
