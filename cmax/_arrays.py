"""Array checks the image and point inputs of several modules share (as :func:`cmax.events._number` for one
number)."""

from __future__ import annotations

import numpy as np

__all__ = ["real_f64"]


def real_f64(a, name: str) -> np.ndarray:
    """``a`` (an array, nested lists, anything numpy reads) as a float64 array, of any shape; a TypeError
    naming ``name`` unless it holds real numbers (integers or floats). A complex array lost its imaginary part
    with only numpy's ComplexWarning, a bool one (a mask) was read as an image of 0 / 1, strings of digits were
    parsed, and a ragged list was numpy's "inhomogeneous shape" error, naming no argument."""
    try:
        arr = np.asarray(a)
    except ValueError:  # (a ragged sequence)
        raise TypeError(f"{name} must be an array of real numbers, got a ragged {type(a).__name__}") from None
    kind = arr.dtype.kind
    if kind not in "iuf":
        hint = (" (complex: its imaginary part would be dropped)" if kind == "c" else
                " (bool: a mask; convert it with .astype(float) where 0 / 1 values are meant)" if kind == "b" else "")
        raise TypeError(f"{name} must hold real numbers, got {arr.dtype} values{hint}")
    return arr.astype(np.float64, copy=False)
