"""Array checks the image and point inputs of several modules share (as :func:`cmax.events._number` for one
number), and the check of a bool switch; ``eval`` uses the same ones (:mod:`eval._checks`)."""

from __future__ import annotations

import numpy as np

__all__ = ["flag", "real_array", "real_f64"]

# what each refused dtype kind would have become, for the message
_WHY = {
    "c": " (complex: its imaginary part would be dropped)",
    "b": " (bool: it would be read as 0 / 1)",
    "U": " (strings: they would be parsed as numbers)",
    "S": " (bytes: they would be parsed as numbers)",
    "O": " (Python objects: None, or numbers numpy does not hold)",
}


def real_array(name: str, a, error: type[Exception] = ValueError, *, allow_bool: bool = False,
               dtype=np.float64) -> np.ndarray:
    """``a`` as a numpy array of ``dtype`` (float64 by default; None keeps its own); ``error`` naming ``name``
    unless it holds real numbers: integers or floats, and bools where ``allow_bool`` (a mask, or event counts).

    ``np.asarray(a, dtype=np.float64)`` took a complex array with only numpy's ComplexWarning (its imaginary part
    dropped), a bool one as 0 / 1 (a flow, depth, pose, time or image is no flag), numeric strings as numbers
    (others, and None, were numpy's bare ValueError / TypeError) and a ragged list was numpy's bare
    "inhomogeneous shape", naming no argument. An h5py dataset is read whole."""
    try:
        raw = np.asarray(a)
    except ValueError as exc:  # (a ragged sequence)
        raise error(f"{name} must be an array of real numbers, got a ragged {type(a).__name__} ({exc})") from None
    if raw.dtype.kind not in ("biuf" if allow_bool else "iuf"):
        raise error(f"{name} must hold real numbers{' (or bools)' if allow_bool else ''}, got {raw.dtype} "
                    f"values{_WHY.get(raw.dtype.kind, '')}")
    return raw if dtype is None else raw.astype(dtype, copy=False)


def real_f64(a, name: str) -> np.ndarray:
    """:func:`real_array` as float64, the TypeError of cmax's image and point inputs."""
    return real_array(name, a, TypeError)


def flag(name: str, value, error: type[Exception] = TypeError) -> bool:
    """``value`` as a Python bool; ``error`` naming ``name`` unless it is True or False (a numpy bool too):
    ``if value:`` took any truthy value as True, the string "no" or "False" among them."""
    if not isinstance(value, (bool, np.bool_)):
        raise error(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
    return bool(value)
