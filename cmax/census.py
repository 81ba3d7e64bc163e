"""Census transform of an image: hard, and a soft differentiable version (for the stereo loss).

For a window of size ``w`` (odd) around each pixel, every neighbour offset ``k`` (the centre
excluded, row-major order) gives one channel of the descriptor:

    d_k(q)    = I(q + k) - I(q)
    hard_k(q) = sign(d_k(q))                    in {-1, 0, +1}
    soft_k(q) = d_k(q) / sqrt(d_k(q)^2 + beta^2)  (tends to sign(d) as beta -> 0)

Neighbours outside the image give d = 0 (so hard = soft = 0 there).
Output: (w*w - 1, H, W) float64.
"""

from __future__ import annotations

import numpy as np

from ._arrays import real_f64
from .events import _number

__all__ = ["MAX_WINDOW", "census_offsets", "census_transform", "soft_census_transform", "soft_census_vjp"]

#: The largest census window: 51 x 51, 2600 channels, whose descriptor of a 346 x 260 DAVIS image takes 1.9 GB
#: (float64; the transform holds the differences and their mask besides). The windows in use are 5 (the egodepth
#: training's ``census_window``) and 7 (the default here and in :mod:`learned.stereo_loss`); 51 is the largest the
#: egodepth training config has taken. Unbounded, ``census_offsets(10**5 + 1)`` built a list of 10**10 offsets (a
#: hang), and a window of 1001 asked for a descriptor of 720 GB of that image.
MAX_WINDOW = 51


def _window(window) -> int:
    """``window`` as an int: a TypeError unless an integer, a ValueError unless odd, >= 3 and at most
    :data:`MAX_WINDOW`."""
    window = _number(window, "census window", integer=True)
    if window < 3 or window % 2 != 1:
        raise ValueError(f"census window must be an odd integer >= 3, got {window}")
    if window > MAX_WINDOW:
        raise ValueError(f"census window must be at most {MAX_WINDOW} (cmax.census.MAX_WINDOW: "
                         f"{MAX_WINDOW ** 2 - 1} channels), got {window}")
    return window


def census_offsets(window: int) -> list[tuple[int, int]]:
    """(dy, dx) offsets of the descriptor's channels, row-major, centre excluded (``window``: an integer, else a
    TypeError; a string was a bare comparison error, 3.0 range()'s; odd, from 3 to :data:`MAX_WINDOW`)."""
    r = _window(window) // 2
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if (dy, dx) != (0, 0)]


def _differences(image: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    r = _window(window) // 2  # (checked before it is used)
    img = real_f64(image, "image")
    if img.ndim != 2:
        raise ValueError(f"image must have shape (H, W), got {img.shape}")
    h, w = img.shape
    if r >= min(h, w):  # (offsets that reach no pixel of the image: channels of zeros, and memory, for nothing)
        raise ValueError(f"census window {2 * r + 1} does not fit a {h} x {w} image: each offset must reach a pixel "
                         f"of it (a window of at most 2 min(H, W) - 1 = {2 * min(h, w) - 1})")
    padded = np.pad(img, r, mode="constant")
    valid = np.pad(np.ones_like(img), r, mode="constant")
    offs = census_offsets(window)
    d = np.empty((len(offs), h, w))
    mask = np.empty((len(offs), h, w))
    for k, (dy, dx) in enumerate(offs):
        m = valid[r + dy:r + dy + h, r + dx:r + dx + w]
        d[k] = (padded[r + dy:r + dy + h, r + dx:r + dx + w] - img) * m
        mask[k] = m
    return d, mask


def _beta(beta) -> float:
    """``beta`` as a float: a TypeError unless a real number, a ValueError unless > 0 (NaN fails it)."""
    beta = _number(beta, "beta")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    return beta


def census_transform(image: np.ndarray, window: int = 7) -> np.ndarray:
    """Hard census descriptor sign(I(q + k) - I(q)), (w*w - 1, H, W)."""
    d, _ = _differences(image, window)
    return np.sign(d)


def soft_census_transform(image: np.ndarray, window: int = 7, beta: float = 0.1) -> np.ndarray:
    """Soft census descriptor d / sqrt(d^2 + beta^2), (w*w - 1, H, W)."""
    beta = _beta(beta)
    d, _ = _differences(image, window)
    return d / np.sqrt(d * d + beta * beta)


def soft_census_vjp(image: np.ndarray, grad_out: np.ndarray, window: int = 7, beta: float = 0.1) -> np.ndarray:
    """Gradient with respect to the image of ``sum(grad_out * soft_census_transform(image))`` (``beta`` > 0, as
    the transform's: 0 gave NaN, a negative one the gradient of its absolute value)."""
    beta = _beta(beta)
    d, mask = _differences(image, window)
    g = real_f64(grad_out, "grad_out")
    if g.shape != d.shape:
        raise ValueError(f"grad_out must have shape {d.shape}, got {g.shape}")
    dsoft = beta * beta / (d * d + beta * beta) ** 1.5 * g * mask  # d soft / d d, times upstream
    h, w = d.shape[1:]
    r = window // 2
    out = np.zeros((h + 2 * r, w + 2 * r))
    centre = np.zeros((h, w))
    for k, (dy, dx) in enumerate(census_offsets(window)):
        out[r + dy:r + dy + h, r + dx:r + dx + w] += dsoft[k]  # d/dI(q + k)
        centre -= dsoft[k]  # d/dI(q)
    out[r:r + h, r:r + w] += centre
    return out[r:r + h, r:r + w]
