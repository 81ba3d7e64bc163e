"""Stereo terms of the egomotion + depth loss (Zhu et al. 2019, sec. 3.4.2), in torch.

* :func:`event_count_image`: the image of (deblurred, i.e. warped) events, each splatted with the
  bilinear kernel ``k_b(a) = max(0, 1 - |a|)`` (weight outside the image dropped), so that it is
  differentiable in the event positions (``floor`` has zero derivative, as in
  :mod:`learned.torch_loss`).
* :func:`census_transform_torch` / :func:`soft_census_transform_torch`: the census descriptor of
  :mod:`cmax.census` (window ``w`` odd; channel ``k`` = neighbour offset ``(dy, dx)``, row-major,
  centre excluded; ``d_k(q) = I(q + k) - I(q)``, 0 for a neighbour outside the image): ``sign(d)``,
  and the differentiable ``d / sqrt(d^2 + beta^2)``. The tests hold both equal to ``cmax.census``.
* :func:`warp_by_disparity`: an image of one camera of a rectified pair resampled on the other's
  grid: ``out(x, y) = img(x + s d(x, y) + offset, y)`` (bilinear, pixel centres at integer
  coordinates). The left camera sees the point of its pixel x at ``x - d`` in the right image
  (``s = -1``: the right image warped to the left); the right camera's pixel x is at ``x + d`` in the
  left image (``s = +1``). ``offset = -(cx_l - cx_r)`` for the left warp when the principal points
  differ (0 when they agree, as in MVSEC's and the simulator's rectification).
  Samples outside the image are masked out of the losses.
* :func:`stereo_census_loss`: Charbonnier ``rho(a) = sqrt(a^2 + eps^2)`` (eq. 10) of the difference of
  the left census and the right census warped to the left by the left disparity, plus the same for
  the right; each the mean over channels and valid pixels.
* :func:`lr_consistency_loss`: Godard et al.'s left-right disparity consistency,
  ``mean |d_L(x) - d_R(x - d_L)| + mean |d_R(x) - d_L(x + d_R)|`` over valid pixels.

All functions work on batches (N, C, H, W) and return per-sample losses (N,).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.nn import functional as F

from cmax.census import MAX_WINDOW

from ._checks import is_count, is_number
from .ops import _as_offsets

__all__ = [
    "census_transform_torch",
    "event_count_image",
    "lr_consistency_loss",
    "soft_census_transform_torch",
    "stereo_census_loss",
    "warp_by_disparity",
]


def event_count_image(x: Tensor, y: Tensor, offsets: Tensor | Sequence[int], height: int, width: int) -> Tensor:
    """Bilinear event-count images (B, 1, H, W) of events at (x, y) (N,) (sample b owns events
    ``offsets[b]:offsets[b + 1]``); differentiable in x and y; computed in x's dtype."""
    if x.dim() != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be (N,) of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    n = x.shape[0]
    offs = _as_offsets(offsets, n, x.device)
    num = offs.shape[0] - 1
    if num < 1 or int(offs[0]) != 0 or int(offs[-1]) != n or bool((torch.diff(offs) < 0).any()):
        raise ValueError(f"offsets must rise from 0 to N={n}, got {offs.tolist()}")
    if not (is_count(height, 1) and is_count(width, 1)):  # (int() took 6.5 as 6; a 0 was an IndexError)
        raise ValueError(f"image size must be positive whole numbers, got {height!r} x {width!r}")
    h, w = int(height), int(width)
    batch = torch.repeat_interleave(torch.arange(num, device=x.device), torch.diff(offs), output_size=n)
    x0 = torch.floor(x).detach()
    y0 = torch.floor(y).detach()
    fx, fy = x - x0, y - y0
    idx, wgt = [], []
    for dy in (0, 1):
        yy = y0 + dy
        wy = fy if dy else 1.0 - fy
        in_y = (yy >= 0) & (yy <= h - 1)
        for dx in (0, 1):
            xx = x0 + dx
            wx = fx if dx else 1.0 - fx
            inside = in_y & (xx >= 0) & (xx <= w - 1)
            q = batch * (h * w) + torch.where(inside, yy, 0.0).long() * w + torch.where(inside, xx, 0.0).long()
            idx.append(q)
            wgt.append(wx * wy * inside)
    img = torch.zeros(num * h * w, dtype=x.dtype, device=x.device)
    img = img.index_add(0, torch.cat(idx), torch.cat(wgt))
    return img.view(num, 1, h, w)


def _offsets(window: int) -> list[tuple[int, int]]:
    """As :func:`cmax.census.census_offsets`: ``window`` an odd integer from 3 to :data:`cmax.census.MAX_WINDOW`
    (5.0 passed int()'s test and was range()'s TypeError, NaN int()'s ValueError; 10**5 + 1 built 10**10
    offsets, a hang)."""
    if not is_count(window, 3) or window % 2 != 1:
        raise ValueError(f"census window must be an odd integer >= 3, got {window!r}")
    if window > MAX_WINDOW:
        raise ValueError(f"census window must be at most {MAX_WINDOW} (cmax.census.MAX_WINDOW: "
                         f"{MAX_WINDOW ** 2 - 1} channels), got {window}")
    r = window // 2
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if (dy, dx) != (0, 0)]


def _census_kernels(window: int, dtype, device) -> tuple[Tensor, Tensor]:
    """(difference kernels, neighbour kernels), each (w*w - 1, 1, w, w): channel k holds +1 at its
    offset and -1 at the centre (resp. only the +1)."""
    offs = _offsets(window)
    r = window // 2
    nb = torch.zeros(len(offs), 1, window, window, dtype=dtype, device=device)
    for k, (dy, dx) in enumerate(offs):
        nb[k, 0, r + dy, r + dx] = 1.0
    diff = nb.clone()
    diff[:, 0, r, r] = -1.0
    return diff, nb


def _census_differences(img: Tensor, window: int) -> Tensor:
    """d_k(q) = I(q + k) - I(q), 0 where the neighbour lies outside the image: (N, w*w - 1, H, W), one
    convolution (exact: each output is one difference)."""
    if img.dim() != 4 or img.shape[1] != 1:
        raise ValueError(f"census input must be (N, 1, H, W), got shape {tuple(img.shape)}")
    diff, nb = _census_kernels(window, img.dtype, img.device)
    r = window // 2
    d = F.conv2d(img, diff, padding=r)
    inside = F.conv2d(torch.ones_like(img[:1]), nb, padding=r)  # (1, K, H, W): 1 where q + k is inside
    return d * inside


def census_transform_torch(img: Tensor, window: int = 7) -> Tensor:
    """Hard census (N, w*w - 1, H, W) = sign(I(q + k) - I(q)) of images (N, 1, H, W) (as
    :func:`cmax.census.census_transform`)."""
    return torch.sign(_census_differences(img, window))


def soft_census_transform_torch(img: Tensor, window: int = 7, beta: float = 0.1) -> Tensor:
    """Soft census (N, w*w - 1, H, W) = d / sqrt(d^2 + beta^2) (as :func:`cmax.census.soft_census_transform`)."""
    if not (is_number(beta) and beta > 0):  # (True was taken as 1; inf gave a census of zeros, a constant loss)
        raise ValueError(f"beta must be a finite number > 0, got {beta!r}")
    d = _census_differences(img, window)
    return d / torch.sqrt(d * d + float(beta) ** 2)


def warp_by_disparity(img: Tensor, disp: Tensor, sign: float, offset_px=0.0) -> tuple[Tensor, Tensor]:
    """``(out, valid)``: ``out(x, y) = img(x + sign * disp(x, y) + offset_px, y)`` (N, C, H, W), linear
    along x between pixel centres at integer coordinates (rows are not mixed: a rectified pair), and
    ``valid`` (N, 1, H, W) float: 1 where the sample lies inside the image (``0 <= x' <= W - 1``;
    outside, the border value, no gradient). ``disp`` is (N, 1, H, W) in px of this grid;
    ``offset_px`` a number or (N,) per sample."""
    if img.dim() != 4 or disp.dim() != 4 or disp.shape[1] != 1 or img.shape[0] != disp.shape[0] \
            or img.shape[2:] != disp.shape[2:]:
        raise ValueError(f"img (N, C, H, W) and disp (N, 1, H, W) must agree, got {tuple(img.shape)} and "
                         f"{tuple(disp.shape)}")
    n, c, h, w = img.shape
    xs = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, 1, w)
    off = torch.as_tensor(offset_px, dtype=disp.dtype, device=disp.device).reshape(-1, 1, 1, 1)
    if off.shape[0] not in (1, n):  # (a raw broadcasting error otherwise)
        raise ValueError(f"offset_px must be a number or one per sample ({n},), got {off.shape[0]} values")
    xq = xs + float(sign) * disp + off
    valid = ((xq >= 0) & (xq <= w - 1)).to(img.dtype).detach()
    if w == 1:
        return img.clone(), valid
    xc = xq.clamp(0, w - 1)
    x0 = torch.floor(xc).detach().clamp(max=w - 2)
    a = (xc - x0).to(img.dtype)
    i0 = x0.long().expand(n, c, h, w)
    v0 = torch.gather(img, 3, i0)
    v1 = torch.gather(img, 3, i0 + 1)
    return v0 + a * (v1 - v0), valid


def _as_offset(value):
    return value if isinstance(value, Tensor) else float(value)


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Per-sample mean of values (N, C, H, W) over the pixels of mask (N, 1, H, W) and all channels."""
    c = values.shape[1]
    num = (values * mask).sum(dim=(1, 2, 3))
    den = mask.sum(dim=(1, 2, 3)) * c
    return num / den.clamp(min=1.0)


def stereo_census_loss(census_left: Tensor, census_right: Tensor, disp_left: Tensor, disp_right: Tensor,
                       eps: float = 1e-3, cx_offset_px=0.0) -> Tensor:
    """Per-sample (N,) stereo census loss (see the module docstring): census images (N, C, H, W),
    disparities (N, 1, H, W) in px of that grid; ``cx_offset_px = cx_left - cx_right``."""
    if census_left.shape != census_right.shape:
        raise ValueError(f"census images of different shapes {tuple(census_left.shape)}, "
                         f"{tuple(census_right.shape)}")
    if not (is_number(eps) and eps > 0):  # (0 gave a NaN gradient where the two census values agree, NaN a NaN loss)
        raise ValueError(f"stereo census loss: eps must be a finite number > 0, got {eps!r}")
    e2 = float(eps) ** 2
    right_on_left, vl = warp_by_disparity(census_right, disp_left, -1.0, -_as_offset(cx_offset_px))
    left_on_right, vr = warp_by_disparity(census_left, disp_right, 1.0, _as_offset(cx_offset_px))
    dl = census_left - right_on_left
    dr = census_right - left_on_right
    return _masked_mean(torch.sqrt(dl * dl + e2), vl) + _masked_mean(torch.sqrt(dr * dr + e2), vr)


def lr_consistency_loss(disp_left: Tensor, disp_right: Tensor, cx_offset_px=0.0) -> Tensor:
    """Per-sample (N,) left-right disparity consistency (L1, Godard et al. 2017) of (N, 1, H, W) disparities."""
    if disp_left.shape != disp_right.shape:
        raise ValueError(f"disparities of different shapes {tuple(disp_left.shape)}, {tuple(disp_right.shape)}")
    r_on_l, vl = warp_by_disparity(disp_right, disp_left, -1.0, -_as_offset(cx_offset_px))
    l_on_r, vr = warp_by_disparity(disp_left, disp_right, 1.0, _as_offset(cx_offset_px))
    return _masked_mean((disp_left - r_on_l).abs(), vl) + _masked_mean((disp_right - l_on_r).abs(), vr)
