"""Slow, obviously-correct reference versions of the core kernels (plain numpy loops, float64).

Each function is written from the definition in the paper / the module docstring, not from the fast
kernel: every event is splatted onto the whole pixel grid with the bilinear kernel
``k_b(a) = max(0, 1 - |a|)`` evaluated at every pixel, so weight outside the image simply never lands
anywhere (it is dropped, never wrapped). Used only by the tests.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "census",
    "charbonnier_smoothness",
    "event_volume",
    "gaussian_iwe",
    "iwe_gradient_magnitude_loss",
    "iwe_variance_loss",
    "kb",
    "ncc_cost_volume",
    "sample",
    "soft_census",
    "splat",
    "synthetic_constant_flow",
    "timestamp_images",
    "timestamp_loss",
    "timestamp_loss_per_ref",
]


def kb(a):
    """The bilinear kernel max(0, 1 - |a|), elementwise, float64."""
    return np.maximum(0.0, 1.0 - np.abs(np.asarray(a, dtype=np.float64)))


def _pixel_weights(x: float, y: float, height: int, width: int) -> np.ndarray:
    """(H, W) weight of a point at (x, y) on every pixel centre (row r, column c): k_b(c - x) k_b(r - y)."""
    rows = np.arange(height, dtype=np.float64)
    cols = np.arange(width, dtype=np.float64)
    return kb(rows - float(y))[:, None] * kb(cols - float(x))[None, :]


def event_volume(x, y, t, p, num_bins: int, height: int, width: int, t0=None, t1=None,
                 split_polarity: bool = False) -> np.ndarray:
    """Discretized event volume (Zhu et al. 2019, eqs. 1-3), float64.

    t*_i = (B - 1)(t_i - t0)/(t1 - t0);  V(b, r, c) = sum_i p_i k_b(c - x_i) k_b(r - y_i) k_b(b - t*_i).
    split_polarity: (2B, H, W) unsigned counts, bins 0..B-1 for p > 0 and B..2B-1 for p < 0.
    """
    t = np.asarray(t, dtype=np.float64)
    t0 = float(t[0]) if t0 is None else float(t0)
    t1 = float(t[-1]) if t1 is None else float(t1)
    channels = 2 * num_bins if split_polarity else num_bins
    vol = np.zeros((channels, height, width))
    bins = np.arange(num_bins, dtype=np.float64)
    for i in range(len(t)):
        tstar = (num_bins - 1) * (t[i] - t0) / (t1 - t0) if t1 > t0 else 0.0
        w_xy = _pixel_weights(x[i], y[i], height, width)
        w_t = kb(bins - tstar)
        for b in range(num_bins):
            if split_polarity:
                channel = b if p[i] > 0 else num_bins + b
                vol[channel] += w_t[b] * w_xy
            else:
                vol[b] += float(p[i]) * w_t[b] * w_xy
    return vol


def splat(xw, yw, height: int, width: int, channel=None, weight=None, num_channels: int = 1) -> np.ndarray:
    """Bilinear splat: img[c_i] += w_i k_b(col - xw_i) k_b(row - yw_i), (num_channels, H, W) float64."""
    n = len(xw)
    img = np.zeros((num_channels, height, width))
    for i in range(n):
        c = 0 if channel is None else int(channel[i])
        w = 1.0 if weight is None else float(weight[i])
        img[c] += w * _pixel_weights(xw[i], yw[i], height, width)
    return img


def sample(image, xw, yw, channel=None) -> np.ndarray:
    """Bilinear sample: sum over pixels of k_b(col - xw_i) k_b(row - yw_i) image[c_i], (N,) float64."""
    img = np.asarray(image, dtype=np.float64)
    img = img[None] if img.ndim == 2 else img
    out = np.zeros(len(xw))
    for i in range(len(xw)):
        c = 0 if channel is None else int(channel[i])
        out[i] = float((_pixel_weights(xw[i], yw[i], img.shape[1], img.shape[2]) * img[c]).sum())
    return out


def _warp(x, y, tau, u, v, tau_ref):
    x, y, tau, u, v = (np.asarray(a, dtype=np.float64) for a in (x, y, tau, u, v))
    return x + (tau_ref - tau) * u, y + (tau_ref - tau) * v


def timestamp_images(x, y, tau, pol, u, v, tau_ref: float, height: int, width: int, eps: float = 1e-9):
    """(S1, T), each (2, H, W), paper eq. 5.

    S1_p(q) = sum_i [pol_i = p] w_i(q);  T_p(q) = sum_i [pol_i = p] w_i(q) tau_i / (S1_p(q) + eps), w_i(q)
    being the bilinear weight on pixel q of the warped event x'_i = x_i + (tau_ref - tau_i) u_i (eq. 4);
    T = 0 in cells without weight.
    """
    xw, yw = _warp(x, y, tau, u, v, tau_ref)
    s1 = np.zeros((2, height, width))
    st = np.zeros((2, height, width))
    for i in range(len(xw)):
        w = _pixel_weights(xw[i], yw[i], height, width)
        s1[int(pol[i])] += w
        st[int(pol[i])] += w * float(tau[i])
    # (cells without weight hold T = 0: 0 / 0 where eps is 0)
    tmap = np.divide(st, s1 + eps, out=np.zeros_like(st), where=s1 > 0)
    return s1, tmap


def timestamp_loss_per_ref(x, y, tau, pol, u, v, height: int, width: int, tau_refs=(0.0, 1.0),
                           eps: float = 1e-9, normalize: bool | str = True) -> list[float]:
    """Per reference time: sum_q (T_+(q)^2 + T_-(q)^2) / Z.

    Z = the number of (pixel, polarity) cells with S1 > 0 when ``normalize`` is True / "touched" (1 if there
    are none), sum_q S1 / (S1 + eps) when "soft" (1 if that is 0), else 1.
    """
    out = []
    for tr in tau_refs:
        s1, tmap = timestamp_images(x, y, tau, pol, u, v, tr, height, width, eps)
        value = 0.0
        cells = 0
        soft = 0.0
        for c in range(2):
            for r in range(height):
                for col in range(width):
                    value += tmap[c, r, col] ** 2
                    if s1[c, r, col] > 0:
                        cells += 1
                        soft += s1[c, r, col] / (s1[c, r, col] + eps)
        if normalize == "soft":
            z = soft if soft > 0 else 1
        else:
            z = cells if (normalize in (True, "touched") and cells > 0) else 1
        out.append(value / z)
    return out


def timestamp_loss(x, y, tau, pol, u, v, height: int, width: int, tau_refs=(0.0, 1.0), eps: float = 1e-9,
                   normalize: bool | str = True) -> float:
    """The timestamp loss (paper eqs. 5-8): the sum over tau_refs of :func:`timestamp_loss_per_ref`."""
    return float(sum(timestamp_loss_per_ref(x, y, tau, pol, u, v, height, width, tau_refs, eps, normalize)))


def _iwe(x, y, tau, u, v, tau_ref, height, width, p=None):
    xw, yw = _warp(x, y, tau, u, v, tau_ref)
    return splat(xw, yw, height, width, weight=p)[0]


def iwe_variance_loss(x, y, tau, u, v, height: int, width: int, tau_ref: float = 0.5, p=None) -> float:
    """-(1/M) sum_q (I(q) - mean I)^2 of the image of warped events (M = H W pixels)."""
    img = _iwe(x, y, tau, u, v, tau_ref, height, width, p)
    mean = sum(img[r, c] for r in range(height) for c in range(width)) / (height * width)
    var = sum((img[r, c] - mean) ** 2 for r in range(height) for c in range(width)) / (height * width)
    return -float(var)


def gaussian_iwe(x, y, height: int, width: int, sigma: float, weight=None) -> np.ndarray:
    """Each point a unit-integral Gaussian exp(-d^2 / 2 sigma^2) / (2 pi sigma^2), evaluated at every
    pixel centre within ceil(3 sigma) px (per axis) of the point's nearest pixel."""
    r = int(np.ceil(3 * sigma))
    img = np.zeros((height, width))
    for i in range(len(x)):
        wi = 1.0 if weight is None else float(weight[i])
        cx, cy = int(np.floor(x[i] + 0.5)), int(np.floor(y[i] + 0.5))
        for row in range(height):
            for col in range(width):
                if abs(row - cy) <= r and abs(col - cx) <= r:
                    d2 = (col - x[i]) ** 2 + (row - y[i]) ** 2
                    img[row, col] += wi * np.exp(-d2 / (2 * sigma ** 2)) / (2 * np.pi * sigma ** 2)
    return img


def iwe_gradient_magnitude_loss(x, y, tau, u, v, height: int, width: int, tau_ref: float = 0.5,
                                p=None) -> float:
    """-(1/M) sum_q [(I(r, c+1) - I(r, c))^2 + (I(r+1, c) - I(r, c))^2] (differences inside the image)."""
    img = _iwe(x, y, tau, u, v, tau_ref, height, width, p)
    total = 0.0
    for r in range(height):
        for c in range(width):
            if c + 1 < width:
                total += (img[r, c + 1] - img[r, c]) ** 2
            if r + 1 < height:
                total += (img[r + 1, c] - img[r, c]) ** 2
    return -total / (height * width)


def charbonnier_smoothness(flow, eps: float = 1e-3) -> float:
    """Paper eq. 9 literally: sum over pixels x, over 4-neighbours y of x inside the image, over channels,
    of sqrt((f(x) - f(y))^2 + eps^2) (every neighbouring pair is visited from both sides)."""
    f = np.asarray(flow, dtype=np.float64)
    channels, height, width = f.shape
    total = 0.0
    for r in range(height):
        for c in range(width):
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < height and 0 <= cc < width:
                    for k in range(channels):
                        a = f[k, r, c] - f[k, rr, cc]
                        total += np.sqrt(a * a + eps * eps)
    return float(total)


def _census_differences(image, window: int):
    img = np.asarray(image, dtype=np.float64)
    height, width = img.shape
    half = window // 2
    offsets = [(dy, dx) for dy in range(-half, half + 1) for dx in range(-half, half + 1)
               if (dy, dx) != (0, 0)]
    d = np.zeros((len(offsets), height, width))
    for k, (dy, dx) in enumerate(offsets):
        for r in range(height):
            for c in range(width):
                rr, cc = r + dy, c + dx
                if 0 <= rr < height and 0 <= cc < width:
                    d[k, r, c] = img[rr, cc] - img[r, c]
    return d


def census(image, window: int) -> np.ndarray:
    """Hard census: sign(I(q + k) - I(q)) per offset k (row-major, centre excluded); 0 outside the image."""
    return np.sign(_census_differences(image, window))


def soft_census(image, window: int, beta: float) -> np.ndarray:
    """Soft census: d / sqrt(d^2 + beta^2) with d = I(q + k) - I(q) (0 outside the image)."""
    d = _census_differences(image, window)
    return d / np.sqrt(d * d + beta * beta)


def synthetic_constant_flow(seed: int, u: float, v: float, shape=(32, 32), points: int = 12,
                            per_point: int = 24, margin: float = 7.0):
    """Events of a random point texture moving with constant flow (u, v) px per window.

    Each point starts at a random non-integer position and emits ``per_point`` events at random
    normalised times tau along its path, at ``start + tau (u, v)`` (a test generator, not a reference).
    Returns x, y, tau, pol (channel 0/1), each (points * per_point,) float64 / int64.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    px = rng.uniform(margin, w - 1 - margin, points)
    py = rng.uniform(margin, h - 1 - margin, points)
    ppol = rng.integers(0, 2, points)
    tau = rng.uniform(0, 1, (points, per_point))
    x = (px[:, None] + tau * u).ravel()
    y = (py[:, None] + tau * v).ravel()
    pol = np.repeat(ppol, per_point)
    return x, y, tau.ravel(), pol


def ncc_cost_volume(left, right, max_disparity: int, radius) -> np.ndarray:
    """NCC of left(x) with right(x - d) over the (2 radius + 1)-square window around each pixel (radius a
    (rows, columns) pair: a rectangle), clipped to the image (right = 0 where x - d < 0): per channel,
    covariance and variances around the window means, summed over the channels; -1 where either variance
    is (numerically) zero."""
    ry, rx = (radius, radius) if np.ndim(radius) == 0 else radius
    a = np.asarray(left, dtype=np.float64)
    b = np.asarray(right, dtype=np.float64)
    c_n, h, w = a.shape
    out = np.full((max_disparity + 1, h, w), -1.0)
    for d in range(max_disparity + 1):
        shifted = np.zeros_like(b)
        shifted[:, :, d:] = b[:, :, : w - d]
        for i in range(h):
            for j in range(w):
                ys = slice(max(i - ry, 0), min(i + ry + 1, h))
                xs = slice(max(j - rx, 0), min(j + rx + 1, w))
                wa = a[:, ys, xs].reshape(c_n, -1)
                wb = shifted[:, ys, xs].reshape(c_n, -1)
                da = wa - wa.mean(axis=1, keepdims=True)
                db = wb - wb.mean(axis=1, keepdims=True)
                va, vb = (da * da).sum(), (db * db).sum()
                if va > 1e-9 * wa.shape[1] and vb > 1e-9 * wa.shape[1]:
                    out[d, i, j] = (da * db).sum() / np.sqrt(va * vb)
    return out
