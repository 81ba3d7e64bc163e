"""Contrast objectives on the image of warped events (IWE), on the shared warp-and-splat kernels.

Every objective here is a *loss to minimise* and returns its exact gradient with respect to each
event's flow (u, v) in pixels per window, by the chain rule through :func:`cmax.loss_kernels.splat`:

* :func:`iwe_variance_loss`: minus the variance of the IWE (Gallego et al. 2018, "A unifying
  contrast maximization framework").
* :func:`iwe_gradient_magnitude_loss`: minus the mean squared gradient magnitude of the IWE (forward
  differences).
* :func:`multi_reference_loss`: the sum of one of them over several reference times ("focus" at each).

The IWE is unsigned (each event has weight 1) unless ``signed=True`` (weight p_i).

To *measure* sharpness (not to optimise), :func:`gaussian_iwe` splats each event as a sampled Gaussian
at its exact position (the IWE of Gallego et al. 2018, whose Dirac deltas are replaced by Gaussians of
sigma = 1 px), and :func:`iwe_contrast` is its variance. A bilinear splat is sharper for a point on a
pixel centre than for one between pixels, so it favours zero flow on raw (integer) sensor events: on
the bundled DAVIS recording a flow that lowers the timestamp loss on every 30 ms window raises the
Gaussian-smoothed (1 px) bilinear image's variance on 77 of 79 windows, the Gaussian IWE's on all 79
(tests/scripts/test_cli.py). A sampled Gaussian of sigma >= 1 px has a sum of squares independent of
the sub-pixel phase to ~1e-4, so the measure sees only how events pile up.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numba import njit

from ._arrays import real_array, real_f64
from .events import _number
from .loss_kernels import _image_shape, check_normalised_tau, splat, splat_vjp, warp

__all__ = [
    "gaussian_iwe",
    "gradient_magnitude",
    "image_variance",
    "iwe_contrast",
    "iwe",
    "iwe_gradient_magnitude_loss",
    "iwe_variance_loss",
    "multi_reference_loss",
]


def _measured_image(image) -> np.ndarray:
    """``image`` as float64; a ValueError unless it is a non-empty (H, W) array (an empty one's measure was 0 / 0:
    NaN with numpy's "Mean of empty slice"; a 1-D one an IndexError of the gradient, a 3-D one measured
    along its first two axes only; a complex one lost its imaginary part, a bool one was measured as 0 / 1: the
    TypeError of :func:`cmax._arrays.real_f64`)."""
    img = real_f64(image, "image")
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty (H, W) array, got shape {img.shape}")
    return img


def image_variance(image: np.ndarray) -> tuple[float, np.ndarray]:
    """Variance of an (H, W) image over all its pixels, and its gradient d var / d image (an empty image, or
    one that is not 2-D, is a ValueError)."""
    img = _measured_image(image)
    m = img.size
    centred = img - img.mean()
    return float((centred ** 2).sum() / m), 2.0 * centred / m


def gradient_magnitude(image: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean over pixels of |grad I|^2 with forward differences, and its gradient d/d image (of an (H, W) image;
    an empty one, or one that is not 2-D, is a ValueError)."""
    img = _measured_image(image)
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
    """The image of warped events (H, W) at ``tau_ref``: unsigned, or weighted by ``p`` when given (real
    numbers, the polarity +-1: a bool p weighted the negative events 0, not -1)."""
    xw, yw = _warp_normalised(x, y, tau, u, v, tau_ref)
    return splat(xw, yw, shape, weight=_polarity_weight(p))[0]


def _warp_normalised(x, y, tau, u, v, tau_ref):
    """:func:`cmax.loss_kernels.warp` of a ``tau`` that is a window's normalised time
    (:func:`cmax.loss_kernels.check_normalised_tau`: times in seconds were warped off the image, a loss of 0)."""
    xw, yw = warp(x, y, tau, u, v, tau_ref)
    check_normalised_tau(real_array("tau", tau))
    return xw, yw


def _polarity_weight(p) -> np.ndarray | None:
    """The signed IWE's per-event weight: None (unsigned), or ``p`` as float64, a TypeError unless real numbers
    (a bool polarity read as 0 / 1 dropped the negative events instead of weighting them -1)."""
    return None if p is None else real_f64(p, "p")


def _iwe_objective(measure: Callable[[np.ndarray], tuple[float, np.ndarray]], x, y, tau, u, v,
                   tau_ref: float, shape, p=None):
    # (np.asarray(tau, dtype=np.float64) took a complex tau with only numpy's ComplexWarning and a bool one as 0 / 1,
    # before warp, which refuses both, saw it; its check is warp's)
    tau = real_array("tau", tau)
    weight = _polarity_weight(p)
    xw, yw = _warp_normalised(x, y, tau, u, v, tau_ref)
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
    """Sum of ``objective`` (one of the IWE losses above) over several reference times (at least one, each a
    finite number: no time gave a loss of 0 and a zero gradient, unsaid)."""
    try:
        refs = [_number(t, "tau_refs entry") for t in tau_refs]
    except TypeError as exc:  # (a scalar: no sequence at all)
        raise TypeError(f"tau_refs must be a sequence of real numbers, got {tau_refs!r}") from exc
    if not refs or not all(np.isfinite(refs)):
        raise ValueError(f"tau_refs must be at least one finite reference time, got {tau_refs!r}")
    total = 0.0
    gu = np.zeros(np.shape(u))
    gv = np.zeros(np.shape(v))
    for tr in refs:
        value, a, b = objective(x, y, tau, u, v, shape, tau_ref=tr, p=p)
        total += value
        gu += a
        gv += b
    return total, gu, gv


@njit(cache=True)
def _gaussian_splat_kernel(x, y, weight, height, width, sigma, radius, out):
    inv = 0.5 / (sigma * sigma)
    norm = 1.0 / (2.0 * np.pi * sigma * sigma)
    for i in range(x.shape[0]):
        xi = x[i]
        yi = y[i]
        cx = int(np.floor(xi + 0.5))
        cy = int(np.floor(yi + 0.5))
        wi = weight[i] * norm
        for yy in range(max(cy - radius, 0), min(cy + radius, height - 1) + 1):
            dy = yy - yi
            for xx in range(max(cx - radius, 0), min(cx + radius, width - 1) + 1):
                dx = xx - xi
                out[yy, xx] += wi * np.exp(-(dx * dx + dy * dy) * inv)


def gaussian_iwe(x, y, shape: tuple[int, int], sigma: float = 1.0, weight=None) -> np.ndarray:
    """(H, W) float64 image of points ``(x, y)`` (pixels; x = column), each a Gaussian of ``sigma`` px
    (unit integral, sampled at pixel centres, truncated ``ceil(3 sigma)`` px from the point's nearest
    pixel; weight outside the image is dropped). ``weight``: (N,) per-point weights (default 1)."""
    x = np.ascontiguousarray(real_f64(x, "x"))  # (complex points lost their imaginary part with a warning)
    y = np.ascontiguousarray(real_f64(y, "y"))
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be 1-D arrays of one length, got shapes {x.shape} and {y.shape}")
    size = _image_shape(shape)
    if size is None:  # (a float such as 6.7 was truncated, a third entry ignored)
        raise ValueError(f"shape must be positive: two whole numbers (height, width), got {shape!r}")
    h, w = size
    sigma = _number(sigma, "sigma")  # (a string was np.isfinite's raw TypeError, True 1 px)
    if not (np.isfinite(sigma) and 1e-3 <= sigma <= max(h, w)):
        raise ValueError(f"sigma must be a number of pixels in [0.001, {max(h, w)}] (the image's larger side), "
                         f"got {sigma}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x and y must be finite")
    wts = np.ones(x.shape[0]) if weight is None else np.ascontiguousarray(real_f64(weight, "weight"))
    if wts.shape != x.shape:
        raise ValueError(f"weight must have shape {x.shape}, got {wts.shape}")
    if not np.all(np.isfinite(wts)):
        raise ValueError("weight must be finite")
    out = np.zeros((h, w))
    _gaussian_splat_kernel(x, y, wts, h, w, float(sigma), int(np.ceil(3.0 * sigma)), out)
    return out


def iwe_contrast(x, y, tau, u, v, shape: tuple[int, int], tau_ref: float = 0.5, sigma: float = 1.0) -> float:
    """Sharpness of the warped events: the variance of their :func:`gaussian_iwe` at ``tau_ref``
    (flows ``u, v`` in pixels per window; zero flow gives the plain event image's)."""
    xw, yw = _warp_normalised(x, y, tau, u, v, tau_ref)
    return float(gaussian_iwe(xw, yw, shape, sigma).var())
