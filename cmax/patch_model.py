"""Patch-flow motion model: a grid of patches whose flows give every event's flow.

A grid of ``gh x gw`` patches of ``patch_size`` pixels covers an (H, W) image (the last row/column
of patches may stick out). Parameters are ``(2, gh, gw)``: the (dx, dy) flow of each patch.

* ``constant``: an event takes the flow of the patch its (unwarped) position lies in.
* ``bilinear``: an event's flow is the bilinear interpolation of the flows at the four patch centres
  around it (centres at ``(j + 0.5) * patch_size - 0.5``; clamped at the border).

Both maps are linear in the parameters, so the gradient is the transpose (``vjp``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from .events import _number, _whole_size

__all__ = ["MODELS", "PatchGrid", "PatchSampler"]

MODELS = ("constant", "bilinear")


@dataclass(frozen=True)
class PatchGrid:
    """Grid geometry: ``shape`` (H, W) of the image (two positive whole numbers, kept as ints), ``patch_size``
    in pixels (a finite number >= 1, kept as a float), ``model``."""

    shape: tuple[int, int]
    patch_size: float
    model: str = "constant"

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown patch model {self.model!r}; use one of {MODELS}")
        # (a shape of 10.5 rows made a grid for 11 and a dense field that would not reshape, (0, 10) a grid of
        # one row for no pixel, a string a raw error of the arithmetic)
        size = _whole_size(self.shape)
        if size is None:
            raise ValueError(f"shape must be (H, W), two positive whole numbers, got {self.shape!r}")
        object.__setattr__(self, "shape", size)
        # a number of pixels, at least one (1e-9 asked for a grid of 10**10 x 10**10 patches: a MemoryError or a
        # hang; True was 1 px, "16" a raw comparison error; inf one patch with its centre at infinity)
        patch = _number(self.patch_size, "patch_size")
        if not (np.isfinite(patch) and patch >= 1):
            raise ValueError(f"patch_size must be a finite number of pixels >= 1, got {self.patch_size!r}")
        # (a 0-d array was taken and then unhashable: dense()'s cache of the pixel sampler raised a TypeError)
        object.__setattr__(self, "patch_size", patch)

    @property
    def grid_shape(self) -> tuple[int, int]:
        h, w = self.shape
        return max(1, int(np.ceil(h / self.patch_size))), max(1, int(np.ceil(w / self.patch_size)))

    @property
    def num_params(self) -> int:
        gh, gw = self.grid_shape
        return 2 * gh * gw

    def patch_index(self, x, y) -> np.ndarray:
        """Flat index (row-major over :attr:`grid_shape`) of the patch whose square holds each point; points
        beyond the grid (rectified events reach half a pixel past the border) take the nearest patch."""
        gh, gw = self.grid_shape
        p = self.patch_size
        return (np.clip((np.asarray(y) // p).astype(np.int64), 0, gh - 1) * gw
                + np.clip((np.asarray(x) // p).astype(np.int64), 0, gw - 1))

    def _axis_weights(self, coord: np.ndarray, count: int):
        """Index of the lower patch centre and the weight of the upper one, along one axis."""
        c = (np.asarray(coord, dtype=np.float64) + 0.5) / self.patch_size - 0.5
        c = np.clip(c, 0.0, count - 1.0)
        i0 = np.minimum(np.floor(c).astype(np.int64), max(count - 2, 0))
        f = c - i0 if count > 1 else np.zeros_like(c)
        i1 = np.minimum(i0 + 1, count - 1)
        return i0, i1, f

    def sampler(self, x: np.ndarray, y: np.ndarray) -> PatchSampler:
        """Precomputed map from parameters to per-point flow for the points (x, y): two arrays of one shape,
        taken flat (row-major), else a ValueError.

        (The bilinear kernel read ``y[i]`` for every ``x[i]``: a shorter ``y`` was read past its end, unchecked;
        the constant model broadcast a scalar ``y`` and gave 2-D points a sampler its flow could not use.)"""
        gh, gw = self.grid_shape
        xs = np.asarray(x, dtype=np.float64)
        ys = np.asarray(y, dtype=np.float64)
        if xs.shape != ys.shape:
            raise ValueError(f"the points' x and y must have one shape, got {xs.shape} and {ys.shape}")
        xs, ys = np.ascontiguousarray(xs.ravel()), np.ascontiguousarray(ys.ravel())
        if self.model == "constant":
            px = np.clip(np.floor(xs / self.patch_size).astype(np.int64), 0, gw - 1)
            py = np.clip(np.floor(ys / self.patch_size).astype(np.int64), 0, gh - 1)
            idx = (py * gw + px)[:, None]
            wts = np.ones((idx.shape[0], 1))
        else:
            idx, wts = _bilinear_sampler(xs, ys, float(self.patch_size), gh, gw)
        return PatchSampler(idx, wts, gh * gw)

    def dense(self, params: np.ndarray) -> np.ndarray:
        """The (2, H, W) field of the parameters at every pixel centre."""
        h, w = self.shape
        out = _pixel_sampler(self).flow(params)
        return np.stack(out).reshape(2, h, w)

    def resample_from(self, coarse: PatchGrid, coarse_params: np.ndarray) -> np.ndarray:
        """Initial parameters on this grid from a coarser grid: its field at this grid's centres."""
        gh, gw = self.grid_shape
        cy = (np.arange(gh) + 0.5) * self.patch_size - 0.5
        cx = (np.arange(gw) + 0.5) * self.patch_size - 0.5
        h, w = self.shape
        cy = np.clip(cy, 0, h - 1)
        cx = np.clip(cx, 0, w - 1)
        yy, xx = np.meshgrid(cy, cx, indexing="ij")
        u, v = coarse.sampler(xx.ravel(), yy.ravel()).flow(coarse_params)
        return np.stack([u, v]).reshape(2, gh, gw)


@njit(cache=True, inline="always")
def _axis_weight(coord, patch_size, count):
    """:meth:`PatchGrid._axis_weights` of one coordinate: (lower centre index, upper index, weight)."""
    c = (coord + 0.5) / patch_size - 0.5
    c = min(max(c, 0.0), count - 1.0)
    i0 = min(int(np.floor(c)), max(count - 2, 0))
    f = c - i0 if count > 1 else 0.0
    return i0, min(i0 + 1, count - 1), f


@njit(cache=True)
def _bilinear_sampler(x, y, patch_size, gh, gw):
    """The bilinear model's (idx, wts), each (N, 4), in one pass (the same arithmetic as the numpy
    definition in :meth:`PatchGrid._axis_weights`)."""
    n = x.shape[0]
    idx = np.empty((n, 4), np.int64)
    wts = np.empty((n, 4))
    for i in range(n):
        x0, x1, fx = _axis_weight(x[i], patch_size, gw)
        y0, y1, fy = _axis_weight(y[i], patch_size, gh)
        idx[i, 0] = y0 * gw + x0
        idx[i, 1] = y0 * gw + x1
        idx[i, 2] = y1 * gw + x0
        idx[i, 3] = y1 * gw + x1
        wts[i, 0] = (1 - fx) * (1 - fy)
        wts[i, 1] = fx * (1 - fy)
        wts[i, 2] = (1 - fx) * fy
        wts[i, 3] = fx * fy
    return idx, wts


@lru_cache(maxsize=8)
def _pixel_sampler(grid: PatchGrid) -> PatchSampler:
    """The sampler of every pixel centre of ``grid`` (cached: a solver's final grid is fixed, and building
    it costs more than using it)."""
    h, w = grid.shape
    yy, xx = np.mgrid[0:h, 0:w]
    return grid.sampler(xx.ravel(), yy.ravel())


@njit(cache=True)
def _gather(idx, wts, p0, p1):
    n, k = idx.shape
    u = np.zeros(n)
    v = np.zeros(n)
    if k == 4:  # the bilinear model, unrolled (the same sums in the same order)
        for i in range(n):
            q0, q1, q2, q3 = idx[i, 0], idx[i, 1], idx[i, 2], idx[i, 3]
            w0, w1, w2, w3 = wts[i, 0], wts[i, 1], wts[i, 2], wts[i, 3]
            u[i] = w0 * p0[q0] + w1 * p0[q1] + w2 * p0[q2] + w3 * p0[q3]
            v[i] = w0 * p1[q0] + w1 * p1[q1] + w2 * p1[q2] + w3 * p1[q3]
        return u, v
    for i in range(n):
        for j in range(k):
            q = idx[i, j]
            u[i] += wts[i, j] * p0[q]
            v[i] += wts[i, j] * p1[q]
    return u, v


@njit(cache=True)
def _scatter(idx, wts, gu, gv, num_patches):
    out = np.zeros((2, num_patches))
    n, k = idx.shape
    for i in range(n):
        for j in range(k):
            q = idx[i, j]
            out[0, q] += wts[i, j] * gu[i]
            out[1, q] += wts[i, j] * gv[i]
    return out


@dataclass(frozen=True)
class PatchSampler:
    """Sparse linear map: per-point flow = sum_k wts[:, k] * params[:, idx[:, k]]."""

    idx: np.ndarray  # (N, K) int64 flat patch indices
    wts: np.ndarray  # (N, K) float64
    num_patches: int

    def flow(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-point flow (u, v) of the (2, gh, gw) parameters."""
        p = np.ascontiguousarray(params, dtype=np.float64).reshape(2, self.num_patches)
        return _gather(self.idx, self.wts, p[0], p[1])

    def vjp(self, grad_u: np.ndarray, grad_v: np.ndarray) -> np.ndarray:
        """Gradient with respect to the (2, num_patches) parameters of sum(gu * u + gv * v); ``grad_u`` and
        ``grad_v`` hold one value per point (else a ValueError: the kernel read past shorter ones)."""
        n = self.idx.shape[0]
        gu = np.ascontiguousarray(grad_u, dtype=np.float64).ravel()
        gv = np.ascontiguousarray(grad_v, dtype=np.float64).ravel()
        if gu.shape != (n,) or gv.shape != (n,):
            raise ValueError(f"grad_u and grad_v must hold one value per point ({n}), got {np.shape(grad_u)} and "
                             f"{np.shape(grad_v)}")
        return _scatter(self.idx, self.wts, gu, gv, self.num_patches)
