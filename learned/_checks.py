"""Input checks the torch paths share."""

from __future__ import annotations

import math
import numbers

import torch

__all__ = ["image_size", "is_count", "is_number", "nonfinite_names"]


def is_count(value, least: int) -> bool:
    """``value`` is an integer (a Python or numpy one, not a bool) >= ``least``: a size a network is built from,
    checked, not passed through int() (which takes 9.5 as 9, and the text "9" as 9)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= least


def is_number(value) -> bool:
    """``value`` is a finite real number (a Python or numpy int or float, not a bool): not passed through float(),
    which takes the text "1.5" as 1.5 and True as 1.0."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def image_size(size, name: str = "size") -> tuple[int, int]:
    """``size`` (H, W) as two ints, each an integer >= 1 (:func:`is_count`): a ValueError naming ``name``
    otherwise (int() took a size of 64.7 as 64, "64" as 64 and True as 1)."""
    try:
        pair = tuple(size)
    except TypeError:  # (a scalar)
        pair = ()
    if len(pair) != 2 or not all(is_count(v, 1) for v in pair):
        raise ValueError(f"{name} must be (H, W), two integers >= 1, got {size!r}")
    return int(pair[0]), int(pair[1])


def nonfinite_names(pairs) -> list[str]:
    """The names of the ``(name, tensor)`` pairs whose tensor holds NaN or inf, with one wait for the device
    where none does: the tensors' sums are finite when every entry is (a sum that merely overflowed is then
    looked at entry by entry, and not named)."""
    pairs = [(name, t.detach()) for name, t in pairs if t.numel()]
    if not pairs:
        return []
    sums = torch.stack([t.sum().to(torch.float64) for _, t in pairs])
    if bool(torch.isfinite(sums).all()):
        return []
    return [name for name, t in pairs if not bool(torch.isfinite(t).all())]
