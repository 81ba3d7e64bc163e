"""Dense disparity of a rectified pair of event images by windowed normalised cross-correlation.

The stereo egomotion solver (:mod:`cmax.stereo`) matches the left and right cameras' images of
motion-compensated events (sharp, because every event is warped to one time by the window's flow):
a left pixel ``x`` with disparity ``d`` is seen by the right camera at ``x - d`` (the same row).

For each integer disparity ``d = 0 .. max_disparity`` the cost is the normalised cross-correlation

    NCC_d(q) = sum_c cov_c / sqrt(sum_c var(a_c) * sum_c var(b_c, shifted by d)),

over the window of ``2 radius + 1`` rows and columns around ``q`` (``radius`` an int, or a (row radius,
column radius) pair for a rectangle, as :class:`cmax.stereo.StereoEgomotionSolver`'s default 15 x 23 px;
clipped to the image; the right image is 0 where ``x - d`` leaves it), the covariances and variances
taken per channel (polarity) around that channel's window mean and summed over the channels. Windows
that straddle a depth edge mix two disparities; the *shiftable window* (``shift_window`` > 1) gives
each pixel the best correlation of any window within ``shift_window // 2`` pixels of it (a maximum
filter of each cost slice; a (rows, columns) ``shift_window`` shifts by ``rows // 2`` and
``columns // 2``), so that a pixel next to an edge can take a window lying on its own side (Bobick
and Intille, IJCV 1999, the idea only). The best integer disparity is refined by a parabola through its
two neighbours' costs.

A pixel is *matched* where the best correlation is at least ``min_ncc``, the best disparity is not
at either end of the range (a peak at the end is not a peak) and, with ``lr_tolerance`` (a left-right
consistency check), the right image's own best match there points back: the right pixel ``x - d``
takes its disparity ``d_r`` from the same cost volume (``NCC_d`` of the right pixel ``x'`` is that of
the left pixel ``x' + d``: the same two windows), and ``|d_r - d| <= lr_tolerance``. Background seen by
the left camera only (left of a near object) and background pixels that a window straddling the
object's edge gave the object's disparity fail it. :func:`fill_background` then fills them along
their row from the farther (smaller) of the nearest kept disparities on either side: what the left
camera sees next to a near object and the right one does not is farther than the object. With
several shift-window sizes, a match must also come out the same (within ``agree_tolerance``) with
each: next to an edge the larger shift reaches a window on the pixel's own side.
Measured on the simulator's stereo sequences (``benchmarks/stereo_depth.py``): see
:class:`cmax.stereo.StereoEgomotionSolver`.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.ndimage import distance_transform_edt, maximum_filter

from . import _numba_setup  # noqa: F401  (threading layer before any kernel compiles)
from ._arrays import real_f64
from .events import _number, _whole_size

__all__ = ["fill_background", "fill_nearest", "match_disparity", "ncc_cost_volume"]


@njit(cache=True)
def _integral(img, out):
    """Summed-area table of (H, W) ``img`` into (H + 1, W + 1) ``out`` (zero first row and column)."""
    h, w = img.shape
    for i in range(h):
        acc = 0.0
        for j in range(w):
            acc += img[i, j]
            out[i + 1, j + 1] = out[i, j + 1] + acc


@njit(cache=True, inline="always")
def _box(s, y0, y1, x0, x1):
    return s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]


@njit(cache=True)
def _cost_kernel(a, b, max_d, ry, rx, out):
    c_n, h, w = a.shape
    sa = np.zeros((c_n, h + 1, w + 1))
    saa = np.zeros((c_n, h + 1, w + 1))
    for c in range(c_n):
        _integral(a[c], sa[c])
        _integral(a[c] * a[c], saa[c])
    sb = np.zeros((c_n, h + 1, w + 1))
    sbb = np.zeros((c_n, h + 1, w + 1))
    sab = np.zeros((c_n, h + 1, w + 1))
    bs = np.zeros((h, w))
    prod = np.zeros((h, w))
    sq = np.zeros((h, w))
    for d in range(max_d + 1):
        for c in range(c_n):
            for i in range(h):
                for j in range(w):
                    v = b[c, i, j - d] if j >= d else 0.0
                    bs[i, j] = v
                    sq[i, j] = v * v
                    prod[i, j] = a[c, i, j] * v
            _integral(bs, sb[c])
            _integral(sq, sbb[c])
            _integral(prod, sab[c])
        for i in range(h):
            y0 = max(i - ry, 0)
            y1 = min(i + ry + 1, h)
            for j in range(w):
                x0 = max(j - rx, 0)
                x1 = min(j + rx + 1, w)
                n = float((y1 - y0) * (x1 - x0))
                cov = 0.0
                va = 0.0
                vb = 0.0
                for c in range(c_n):
                    ma = _box(sa[c], y0, y1, x0, x1)
                    mb = _box(sb[c], y0, y1, x0, x1)
                    cov += _box(sab[c], y0, y1, x0, x1) - ma * mb / n
                    va += _box(saa[c], y0, y1, x0, x1) - ma * ma / n
                    vb += _box(sbb[c], y0, y1, x0, x1) - mb * mb / n
                den = va * vb
                # rounding can leave a tiny variance of a constant window: no texture, no match
                out[d, i, j] = cov / np.sqrt(den) if (va > 1e-9 * n and vb > 1e-9 * n and den > 0.0) else -1.0


def _images(a, b) -> tuple[np.ndarray, np.ndarray]:
    a = real_f64(a, "left")
    b = real_f64(b, "right")
    if a.ndim == 2:
        a = a[None]
    if b.ndim == 2:
        b = b[None]
    if a.ndim != 3 or a.shape != b.shape:
        raise ValueError(f"left and right images must be (H, W) or (C, H, W) of one shape, got {a.shape} and "
                         f"{b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("left or right image holds NaN/inf")
    return np.ascontiguousarray(a), np.ascontiguousarray(b)


def _radii(radius) -> tuple[int, int]:
    """(row radius, column radius) of ``radius``: an int (a square window) or a (rows, columns) pair (whole
    numbers >= 1: not NaN/inf, an OverflowError of int() before, nor a string or a bool, which it took)."""
    r = _whole_size((radius, radius) if np.ndim(radius) == 0 else radius)
    if r is None:
        raise ValueError(f"radius must be an int >= 1 or a (rows, columns) pair of them, got {radius!r}")
    return r


def ncc_cost_volume(left, right, max_disparity: int, radius) -> np.ndarray:
    """(max_disparity + 1, H, W) windowed NCC of ``left(x)`` with ``right(x - d)`` (see the module
    docstring); -1 where either window has no variance. ``left``, ``right``: (H, W) or (C, H, W).
    ``radius``: an int (a ``2 radius + 1`` square) or (row radius, column radius)."""
    a, b = _images(left, right)
    d = _number(max_disparity, "max_disparity")  # (int() took "5" and truncated 5.7; NaN/inf were its errors)
    if not (np.isfinite(d) and d == round(d) and 2 <= d < a.shape[2]):
        raise ValueError(f"max_disparity must be a whole number in [2, image width {a.shape[2]}), got "
                         f"{max_disparity!r}")
    max_disparity = int(d)
    ry, rx = _radii(radius)
    # a window reaching past the image from every pixel is the whole image's (and a radius of 2**63 was an
    # OverflowError passing it to the kernel's int64)
    ry, rx = min(ry, a.shape[1]), min(rx, a.shape[2])
    out = np.empty((max_disparity + 1,) + a.shape[1:])
    _cost_kernel(a, b, max_disparity, ry, rx, out)
    return out


@njit(cache=True)
def _best_kernel(cost, right_view, disparity, peak, inner):
    """Per pixel of a (D, H, W) correlation volume: the first best integer disparity, refined by the
    parabola through it and its neighbours (clipped to +-0.5 px; none at either end of the range or where
    the three costs are not a peak), its correlation and whether it is interior. ``right_view``: the same
    of the volume seen from the right image, ``cost[d, y, x' + d]`` (-1 where ``x' + d`` leaves it), read
    in place instead of built."""
    nd, h, w = cost.shape
    for y in range(h):
        for x in range(w):
            j = 0
            best = -np.inf
            for d in range(nd):
                xd = x + d if right_view else x
                c = cost[d, y, xd] if xd < w else -1.0
                if c > best:  # the first maximum, as numpy's argmax
                    best = c
                    j = d
            jl = max(j - 1, 0)
            jh = min(j + 1, nd - 1)
            xl = x + jl if right_view else x
            xh = x + jh if right_view else x
            lo = cost[jl, y, xl] if xl < w else -1.0
            hi = cost[jh, y, xh] if xh < w else -1.0
            interior = 0 < j < nd - 1
            curv = lo - 2.0 * best + hi
            offset = 0.5 * (lo - hi) / curv if (interior and curv < 0) else 0.0
            disparity[y, x] = j + min(max(offset, -0.5), 0.5)
            peak[y, x] = best
            inner[y, x] = interior


def _best(cost: np.ndarray, right_view: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of a (D, H, W) correlation volume (``right_view``: of the volume seen from the right
    image, ``out[d, y, x'] = cost[d, y, x' + d]``, -1 where ``x' + d`` leaves the image): the sub-pixel
    best disparity (parabola through the best integer disparity and its neighbours), its correlation,
    and whether the best is an interior disparity. One compiled pass (numpy's ``argmax`` over the
    disparity axis and the gathers took about 0.26 s of a 0.68 s match on a 346 x 260 pair, four calls)."""
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    shape = cost.shape[1:]
    disparity, peak, inner = np.empty(shape), np.empty(shape), np.empty(shape, np.bool_)
    _best_kernel(cost, bool(right_view), disparity, peak, inner)
    return disparity, peak, inner


@njit(cache=True)
def _running_max_rows(src, k, out):
    """Maximum over the ``2k + 1`` rows around each row (clipped to the volume) of a (D, H, W) volume, by the
    van Herk / Gil-Werman block prefix and suffix maxima (three comparisons per element whatever ``k``)."""
    nd, h, w = src.shape
    s = 2 * k + 1
    n = h + 2 * k
    pad = np.full((n, w), -np.inf)  # -inf outside the volume: the window is clipped
    g = np.empty((n, w))
    hh = np.empty((n, w))
    for d in range(nd):
        pad[k:k + h] = src[d]
        for p in range(n):
            if p % s == 0:
                g[p] = pad[p]
            else:
                for c in range(w):
                    g[p, c] = max(g[p - 1, c], pad[p, c])
        for p in range(n - 1, -1, -1):
            if (p + 1) % s == 0 or p == n - 1:
                hh[p] = pad[p]
            else:
                for c in range(w):
                    hh[p, c] = max(hh[p + 1, c], pad[p, c])
        for i in range(h):
            for c in range(w):
                out[d, i, c] = max(hh[i, c], g[i + 2 * k, c])


@njit(cache=True)
def _running_max_cols(src, k, out):
    """The same along the columns of each row."""
    nd, h, w = src.shape
    s = 2 * k + 1
    n = w + 2 * k
    pad = np.full(n, -np.inf)
    g = np.empty(n)
    hh = np.empty(n)
    for d in range(nd):
        for i in range(h):
            pad[k:k + w] = src[d, i]
            for p in range(n):
                g[p] = pad[p] if p % s == 0 else max(g[p - 1], pad[p])
            for p in range(n - 1, -1, -1):
                hh[p] = pad[p] if ((p + 1) % s == 0 or p == n - 1) else max(hh[p + 1], pad[p])
            for c in range(w):
                out[d, i, c] = max(hh[c], g[c + 2 * k])


def _shift_max(cost: np.ndarray, rows: int, cols: int | None = None) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(cost, size=(1, rows, cols), mode="nearest")`` (``cols`` None: a
    ``rows`` square). The same values: the maximum over a window clipped to the image equals the maximum
    with the border value repeated. Odd sizes in compiled passes (scipy's took about 0.11 s per call on a
    49 x 260 x 346 volume), even ones by scipy."""
    cols = rows if cols is None else cols
    _, h, w = cost.shape
    # a window reaching past the image either side from every pixel is the whole image's: the same filter (both
    # pad by the half-size: a shift_window of 10**9 + 1 asked for 15 GiB per row of the kernels' pad, 10**9 for
    # 8 GiB of scipy's line buffer)
    rows = min(rows, 2 * h + rows % 2)
    cols = min(cols, 2 * w + cols % 2)
    if rows % 2 == 0 or cols % 2 == 0:
        return maximum_filter(cost, size=(1, rows, cols), mode="nearest")
    out = np.ascontiguousarray(cost, dtype=np.float64)
    if rows > 1:
        src, out = out, np.empty_like(out)
        _running_max_rows(src, rows // 2, out)
    if cols > 1:
        src, out = out, np.empty_like(out)
        _running_max_cols(src, cols // 2, out)
    return out


def _shift_sizes(shift_window) -> tuple[tuple[int, int], ...]:
    """The shiftable windows as (rows, columns) pairs: an int (one square), a tuple of ints (squares) or of
    ints and (rows, columns) pairs."""
    items = shift_window if isinstance(shift_window, (tuple, list)) else (shift_window,)
    sizes = []
    for k in items:
        pair = _whole_size((k, k) if np.ndim(k) == 0 else k)  # (whole numbers: not NaN/inf, a string, a bool)
        if pair is None:
            raise ValueError(f"shift_window must be >= 1, (rows, columns) pairs of such, or a tuple of "
                             f"them, got {shift_window!r}")
        sizes.append(pair)
    if not sizes:
        raise ValueError(f"shift_window must be >= 1 (or a tuple of such), got {shift_window!r}")
    return tuple(sizes)


def _match_one(cost: np.ndarray, shift: tuple[int, int], min_ncc: float, lr_tolerance: float | None):
    """(disparity, matched, peak) of one shiftable window (rows, columns) on the NCC volume ``cost``."""
    if max(shift) > 1:
        cost = _shift_max(cost, *shift)
    disparity, peak, inner = _best(cost)
    matched = inner & (peak >= min_ncc)
    if lr_tolerance is not None:
        back, back_peak, back_inner = _best(cost, right_view=True)
        back = np.where(back_inner & (back_peak >= min_ncc), back, np.nan)
        h, w = disparity.shape
        col = np.clip(np.rint(np.arange(w)[None, :] - disparity).astype(np.int64), 0, w - 1)
        with np.errstate(invalid="ignore"):
            matched &= np.abs(back[np.arange(h)[:, None], col] - disparity) <= lr_tolerance
    return disparity, matched, peak


def match_disparity(left, right, max_disparity: int = 48, radius=11, shift_window=11,
                    min_ncc: float = 0.5, lr_tolerance: float | None = None,
                    agree_tolerance: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Disparity (H, W) float64 (px, NaN where not matched) and the best correlation (H, W).

    ``left``, ``right``: images (H, W) or (C, H, W) of a rectified pair; the left pixel ``x`` is matched
    with the right pixel ``x - d``, ``0 < d < max_disparity``. See the module docstring for the cost,
    ``radius`` (an int, or (rows, columns) radii), ``shift_window`` (1: off; an int is a square, a
    (rows, columns) pair a rectangle), the matching test and ``lr_tolerance`` (px; None: no left-right
    check). Several shift windows (a tuple of ints or pairs): the disparity and correlation are the
    first's, and a pixel is matched only where it is matched with every size and their disparities agree
    within ``agree_tolerance`` px (a match that depends on which nearby window is taken, as beside a near
    object's edge, is rejected).
    """
    sizes = _shift_sizes(shift_window)
    # real numbers (a TypeError naming them: float() took the string "0.5", True as 1)
    lr = None if lr_tolerance is None else _number(lr_tolerance, "lr_tolerance")
    if lr is not None and not lr >= 0:
        raise ValueError(f"lr_tolerance must be >= 0 px or None, got {lr_tolerance}")
    agree = _number(agree_tolerance, "agree_tolerance")
    if not agree >= 0:
        raise ValueError(f"agree_tolerance must be >= 0 px, got {agree_tolerance}")
    min_ncc = _number(min_ncc, "min_ncc")
    if np.isnan(min_ncc):  # (no correlation is >= NaN: every pixel unmatched, unsaid)
        raise ValueError("min_ncc must be a number, got nan")
    cost = ncc_cost_volume(left, right, max_disparity, radius)
    disparity, matched, peak = _match_one(cost, sizes[0], min_ncc, lr)
    for size in sizes[1:]:
        other, other_matched, _ = _match_one(cost, size, min_ncc, lr)
        matched &= other_matched & (np.abs(other - disparity) <= agree)
    return np.where(matched, disparity, np.nan), peak


@njit(cache=True)
def _fill_rows_kernel(values, out):
    h, w = values.shape
    for i in range(h):
        last = np.nan  # the nearest finite value on the left
        for j in range(w):
            v = values[i, j]
            if np.isfinite(v):
                last = v
            out[i, j] = last
        nxt = np.nan  # the nearest finite value on the right
        for j in range(w - 1, -1, -1):
            v = values[i, j]
            if np.isfinite(v):
                nxt = v
            elif np.isfinite(nxt) and not (out[i, j] <= nxt):
                out[i, j] = nxt


def fill_background(values: np.ndarray) -> np.ndarray:
    """``values`` (H, W) disparities with each NaN replaced by the smaller (farther) of the nearest
    finite values on its left and on its right in the same row (the one there is, at a row's ends).
    Rows without a finite value stay NaN (:func:`fill_nearest` fills them)."""
    values = real_f64(values, "values")
    if values.ndim != 2:
        raise ValueError(f"values must be (H, W), got shape {values.shape}")
    out = np.empty_like(values)
    _fill_rows_kernel(np.ascontiguousarray(values), out)
    return out


def fill_nearest(values: np.ndarray) -> np.ndarray:
    """``values`` (H, W) with every NaN replaced by the nearest finite value (Euclidean distance; ties
    by scipy's distance transform). Raises ValueError when no value is finite, or for values that are not
    (H, W) (a 1-D or 3-D array was a bare "not enough / too many values to unpack")."""
    values = real_f64(values, "values")
    if values.ndim != 2:
        raise ValueError(f"values must be (H, W), got shape {values.shape}")
    known = np.isfinite(values)
    if not known.any():
        raise ValueError("no finite value to fill from")
    if known.all():
        return values.copy()
    iy, ix = distance_transform_edt(~known, return_distances=False, return_indices=True)
    return values[iy, ix]
