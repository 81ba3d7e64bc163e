"""Contrast objectives on the image of warped events (IWE), on the shared warp-and-splat kernels.

Every objective here is a *loss to minimise* and returns its exact gradient with respect to each
event's flow (u, v) in pixels per window, by the chain rule through :func:`cmax.loss_kernels.splat`:

* :func:`iwe_variance_loss`: minus the variance of the IWE (Gallego et al. 2018, "A unifying
  contrast maximization framework").
* :func:`iwe_gradient_magnitude_loss`: minus the mean squared gradient magnitude of the IWE (forward
  differences).
* :func:`multi_reference_loss`: the sum of one of them over several reference times ("focus" at each).

The IWE is unsigned (each event has weight 1) unless ``signed=True`` (weight p_i).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .loss_kernels import splat, splat_vjp, warp

__all__ = [
    "gradient_magnitude",
    "image_variance",
    "iwe",
    "iwe_gradient_magnitude_loss",
    "iwe_variance_loss",
    "multi_reference_loss",
]


def image_variance(image: np.ndarray) -> tuple[float, np.ndarray]:
    """Variance of an (H, W) image over all its pixels, and its gradient d var / d image."""
    img = np.asarray(image, dtype=np.float64)
    m = img.size
    centred = img - img.mean()
    return float((centred ** 2).sum() / m), 2.0 * centred / m


def gradient_magnitude(image: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean over pixels of |grad I|^2 with forward differences, and its gradient d/d image."""
    img = np.asarray(image, dtype=np.float64)
    m = img.size
    gx = img[:, 1:] - img[:, :-1]
    gy = img[1:, :] - img[:-1, :]
    value = float(((gx ** 2).sum() + (gy ** 2).sum()) / m)
    grad = np.zeros_like(img)
    grad[:, 1:] += 2.0 * gx / m
    grad[:, :-1] -= 2.0 * gx / m
    grad[1:, :] += 2.0 * gy / m
    grad[:-1, :] -= 2.0 * gy / m
    return value, grad


def iwe(x, y, tau, u, v, tau_ref: float, shape: tuple[int, int], p=None) -> np.ndarray:
    """The image of warped events (H, W) at ``tau_ref``: unsigned, or weighted by ``p`` when given."""
    xw, yw = warp(x, y, tau, u, v, tau_ref)
    return splat(xw, yw, shape, weight=None if p is None else np.asarray(p, dtype=np.float64))[0]


def _iwe_objective(measure: Callable[[np.ndarray], tuple[float, np.ndarray]], x, y, tau, u, v,
                   tau_ref: float, shape, p=None):
    tau = np.asarray(tau, dtype=np.float64)
    weight = None if p is None else np.asarray(p, dtype=np.float64)
    xw, yw = warp(x, y, tau, u, v, tau_ref)
    image = splat(xw, yw, shape, weight=weight)[0]
    value, d_image = measure(image)
    gx, gy = splat_vjp(xw, yw, -d_image, weight=weight)
    dt = float(tau_ref) - tau
    return -value, gx * dt, gy * dt


def iwe_variance_loss(x, y, tau, u, v, shape: tuple[int, int], tau_ref: float = 0.5, p=None):
    """``(-var(IWE), dL/du, dL/dv)``: maximising the IWE's variance sharpens it."""
    return _iwe_objective(image_variance, x, y, tau, u, v, tau_ref, shape, p)


def iwe_gradient_magnitude_loss(x, y, tau, u, v, shape: tuple[int, int], tau_ref: float = 0.5, p=None):
    """``(-mean |grad IWE|^2, dL/du, dL/dv)``."""
    return _iwe_objective(gradient_magnitude, x, y, tau, u, v, tau_ref, shape, p)


def multi_reference_loss(objective: Callable, x, y, tau, u, v, shape: tuple[int, int],
                         tau_refs: Sequence[float] = (0.0, 0.5, 1.0), p=None):
    """Sum of ``objective`` (one of the IWE losses above) over several reference times."""
    total = 0.0
    gu = np.zeros(np.shape(u))
    gv = np.zeros(np.shape(v))
    for tr in tau_refs:
        value, a, b = objective(x, y, tau, u, v, shape, tau_ref=tr, p=p)
        total += value
        gu += a
        gv += b
    return total, gu, gv
