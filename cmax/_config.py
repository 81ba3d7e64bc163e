"""The type checks every solver config shares: each field declared ``int`` holds an integer, each ``float`` a
finite number, and tuples of them likewise, so that a NaN or a fractional count is refused when the config
is made, naming the field, instead of failing inside a solve with a message that blames the events."""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

__all__ = ["INT64_BOUND", "check_field_types"]

_KINDS = {"int": "int", "float": "float", "tuple[int, ...]": "int", "tuple[float, ...]": "float"}
#: the bound of an integer that no ``upper_bounds`` entry names: a result file's attributes (and the numba
#: kernels) hold 64-bit integers, so h5py could not write a larger one
INT64_BOUND = (2 ** 63 - 1, "the largest integer a result file's attribute holds")


def check_field_types(config, upper_bounds: dict | None = None) -> None:
    """Raise ``ValueError`` naming the first field of the dataclass ``config`` whose value does not fit its
    declared type (``int``, ``float``, ``tuple[int, ...]``, ``tuple[float, ...]``; other fields are left to
    the config's own checks). Booleans are not integers here, and an integer is a fine float. No value may
    pass its field's bound, ``upper_bounds[name] = (bound, why)``, nor any integer (given for either kind)
    :data:`INT64_BOUND` (or -2**63 below). A list or a numpy array given for a tuple field is stored as a
    tuple (the config is frozen: set in place)."""
    for f in dataclasses.fields(config):
        kind = _KINDS.get(f.type if isinstance(f.type, str) else getattr(f.type, "__name__", ""))
        if kind is None:
            continue
        value = getattr(config, f.name)
        many = f.type.startswith("tuple") if isinstance(f.type, str) else False
        if many and isinstance(value, (list, np.ndarray)):  # a list or an array serves: kept as the tuple
            value = tuple(value.tolist() if isinstance(value, np.ndarray) else value)
            object.__setattr__(config, f.name, value)
        if many and not isinstance(value, tuple):
            raise ValueError(f"{type(config).__name__}.{f.name} must be a tuple of {kind}s, got {value!r}")
        for v in (value if many else (value,)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise ValueError(f"{type(config).__name__}.{f.name} must hold {kind}s, got {value!r}")
            if kind == "int" and not isinstance(v, numbers.Integral):
                raise ValueError(f"{type(config).__name__}.{f.name} must hold integers, got {value!r}")
            named = (upper_bounds or {}).get(f.name)
            if named is not None or isinstance(v, numbers.Integral):  # (a named bound holds for floats too)
                bound, why = named or INT64_BOUND
                if v > bound:
                    raise ValueError(f"{type(config).__name__}.{f.name} must be at most {bound} ({why}), got {value!r}")
                if isinstance(v, numbers.Integral) and v < -INT64_BOUND[0] - 1:
                    raise ValueError(f"{type(config).__name__}.{f.name} must be at least {-INT64_BOUND[0] - 1} "
                                     f"(the smallest integer a result file's attribute holds), got {value!r}")
            if kind == "float" and not math.isfinite(v):
                raise ValueError(f"{type(config).__name__}.{f.name} must hold finite numbers, got {value!r}")
