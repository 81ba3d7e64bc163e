"""Charbonnier smoothness (Zhu et al. 2019, eqs. 9-10) on a flow field, with its gradient.

    L_smooth = sum_x sum_{y in N(x)} rho(u(x) - u(y)) + rho(v(x) - v(y)),   rho(a) = sqrt(a^2 + eps^2)

with N the 4-connected neighbourhood. As written in the paper the double sum visits every
neighbouring pair twice (once from each side); this function follows it literally, so the value is
twice the sum over unordered pairs. Pixels on the border simply have fewer neighbours.
"""

from __future__ import annotations

import numpy as np

from ._arrays import real_f64

__all__ = ["charbonnier", "charbonnier_smoothness"]


def charbonnier(a: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """rho(a) = sqrt(a^2 + eps^2), elementwise."""
    a = real_f64(a, "a")
    return np.sqrt(a * a + eps * eps)


def charbonnier_smoothness(flow: np.ndarray, eps: float = 1e-3,
                           weight: float = 1.0) -> tuple[float, np.ndarray]:
    """``weight * L_smooth`` of a (C, H, W) field (C = 2 for flow) and its gradient, same shape.

    Any number of channels is accepted (each is smoothed on its own); ``eps`` is the Charbonnier
    constant (0: rho = |a|, whose gradient is taken as 0 where neighbours are equal).
    """
    # (np.asarray(flow, dtype=np.float64) took a complex field with only numpy's ComplexWarning, its imaginary part
    # dropped, and a bool one as 0 / 1: the TypeError of cmax._arrays.real_f64, as census's images)
    f = real_f64(flow, "flow")
    if f.ndim != 3:
        raise ValueError(f"flow must have shape (C, H, W), got {f.shape}")
    value = 0.0
    grad = np.zeros_like(f)
    for axis in (1, 2):
        if f.shape[axis] < 2:
            continue
        d = np.diff(f, axis=axis)
        r = np.sqrt(d * d + eps * eps)
        value += 2.0 * float(r.sum())
        # two ordered pairs per unordered pair; with eps = 0 (rho = |a|) the gradient at a = 0 is 0, the limit of
        # a / rho(a) at a = 0 as eps -> 0 (d / r was 0 / 0: a NaN gradient wherever two neighbours are equal)
        dr = np.divide(2.0 * d, r, out=np.zeros_like(d), where=r > 0)
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(None, -1)
        hi[axis] = slice(1, None)
        grad[tuple(hi)] += dr
        grad[tuple(lo)] -= dr
    return weight * value, weight * grad
