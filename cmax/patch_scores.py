"""Per-patch scores of candidate flow fields (the solver's discrete search), in one numba call.

For each candidate field k (per-event flows ``u[k], v[k]`` in canvas pixels per window), the events
are warped to the middle of the window, ``x' = x + (0.5 - tau) u``, and splatted bilinearly into
per-polarity images of weights ``S1`` and weighted timestamps ``St`` (the timestamp loss's images,
see :mod:`cmax.loss_kernels`). Each cell's squared average timestamp ``T^2 = (St / (S1 + eps))^2`` is
shared among the events that landed in it in proportion to their weights, and a patch's score is the
sum of the shares of its own events (``owner``):

    score[k, p] = sum_{i: owner_i = p} sum_q w_iq T_q^2 / S1_q.

Summed over patches this is the timestamp loss at the middle reference (``sum_i w_iq / S1_q = 1`` in every
touched cell, so the ``eps`` in T changes nothing in the identity).
Scoring events by where they come from, not by where they land, means a field cannot improve a
patch's score by pushing its events into a neighbour's area.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .loss_kernels import _cell, _corner, _image_shape, _splat_pass

__all__ = ["affine_patch_scores", "constant_patch_scores", "patch_scores"]


@njit(cache=True, error_model="numpy", inline="always")
def _score_field(x, y, tau, pol, u, v, owner, height, width, eps, s1, st, touched, qs, fxs, fys, out):
    """Add one field's per-patch scores to ``out`` (num_patches,); leaves ``s1``/``st`` zeroed."""
    n = x.shape[0]
    hw = height * width
    nt = _splat_pass(x, y, tau, pol, u, v, 0.5, height, width, s1, st, touched, qs, fxs, fys)
    for j in range(nt):  # per cell: T^2 / S1, the share of one unit of weight
        q = touched[j]
        t = st[q] / (s1[q] + eps)
        st[q] = t * t / s1[q]
    for i in range(n):
        q = qs[i]
        if q >= 0:  # all four corners inside: the cell and fractions of the splat pass
            fx = fxs[i]
            fy = fys[i]
            q2 = q + width
            acc = ((1.0 - fx) * ((1.0 - fy) * st[q] + fy * st[q2])
                   + fx * ((1.0 - fy) * st[q + 1] + fy * st[q2 + 1]))
        else:
            dt = 0.5 - tau[i]
            x0, y0, fx, fy = _cell(x[i] + dt * u[i], y[i] + dt * v[i])
            base = pol[i] * hw
            acc = 0.0
            for c in range(4):
                q, w, _, _ = _corner(x0, y0, fx, fy, c, height, width)
                if q >= 0:
                    acc += w * st[base + q]
        out[owner[i]] += acc
    for j in range(nt):
        q = touched[j]
        s1[q] = 0.0
        st[q] = 0.0


@njit(cache=True, error_model="numpy")
def _scores_kernel(x, y, tau, pol, u, v, owner, num_patches, height, width, eps):
    k_fields, n = u.shape
    hw = height * width
    s1 = np.zeros(2 * hw)
    st = np.zeros(2 * hw)
    touched = np.empty(min(4 * n, 2 * hw), dtype=np.int64)
    qs = np.empty(n, np.int64)
    fxs = np.empty(n)
    fys = np.empty(n)
    out = np.zeros((k_fields, num_patches))
    for k in range(k_fields):
        _score_field(x, y, tau, pol, u[k], v[k], owner, height, width, eps, s1, st, touched, qs, fxs, fys, out[k])
    return out


@njit(cache=True)
def _workspace(n, hw):
    """Zeroed splat images ``s1``, ``st`` (2 H W), the touched list, and per-event scratch (cells,
    fractions, flow) for :func:`_score_field` over ``n`` events."""
    return (np.zeros(2 * hw), np.zeros(2 * hw), np.empty(min(4 * n, 2 * hw), dtype=np.int64), np.empty(n, np.int64),
            np.empty(n), np.empty(n), np.empty(n), np.empty(n))


@njit(cache=True, error_model="numpy")
def _constant_scores_kernel(x, y, tau, pol, flows, owner, num_patches, height, width, eps):
    k_fields = flows.shape[0]
    n = x.shape[0]
    hw = height * width
    s1, st, touched, qs, fxs, fys, u, v = _workspace(n, hw)
    out = np.zeros((k_fields, num_patches))
    for k in range(k_fields):
        u[:] = flows[k, 0]
        v[:] = flows[k, 1]
        _score_field(x, y, tau, pol, u, v, owner, height, width, eps, s1, st, touched, qs, fxs, fys, out[k])
    return out


@njit(cache=True, error_model="numpy")
def _affine_scores_kernel(x, y, tau, pol, base_u, base_v, dir_u, dir_v, coefs, scale, owner, num_patches, height,
                          width, eps):
    n_dirs, n = dir_u.shape
    n_coefs = coefs.shape[0]
    hw = height * width
    s1, st, touched, qs, fxs, fys, u, v = _workspace(n, hw)
    out = np.zeros((n_dirs, n_coefs, num_patches))
    for d in range(n_dirs):
        for k in range(n_coefs):
            r = coefs[k]
            for i in range(n):
                u[i] = (base_u[i] + r * dir_u[d, i]) * scale
                v[i] = (base_v[i] + r * dir_v[d, i]) * scale
            _score_field(x, y, tau, pol, u, v, owner, height, width, eps, s1, st, touched, qs, fxs, fys,
                         out[d, k])
    return out


def affine_patch_scores(x, y, tau, pol, base_u, base_v, dir_u, dir_v, coefs, scale: float, owner,
                        num_patches: int, shape: tuple[int, int], eps: float) -> np.ndarray:
    """Scores (D, K, num_patches) of the D x K fields ``(base + coefs[k] * dir[d]) * scale`` (per event:
    ``base_u, base_v`` (N,), ``dir_u, dir_v`` (D, N), ``coefs`` (K,)): :func:`patch_scores` of that
    family (a plane sweep: a rotation plus a translation direction times an inverse depth) without
    building (D * K, N) flow arrays."""
    f64 = np.float64
    x, y, tau, pol, owner = _events(x, y, tau, pol, owner, num_patches, shape, eps)
    du = np.ascontiguousarray(np.atleast_2d(dir_u), dtype=f64)
    dv = np.ascontiguousarray(np.atleast_2d(dir_v), dtype=f64)
    n = x.shape[0]
    if (du.ndim != 2 or du.shape != dv.shape or du.shape[1] != n or np.shape(base_u) != (n,)
            or np.shape(base_v) != (n,)):
        raise ValueError(f"base_u, base_v must be (N,) and dir_u, dir_v (D, N) with N = {n}")
    c = np.ascontiguousarray
    bu, bv, coefs = c(base_u, f64), c(base_v, f64), c(np.ravel(coefs), f64)
    _finite_flows(base_u=bu, base_v=bv, dir_u=du, dir_v=dv, coefs=coefs, scale=scale)
    return _affine_scores_kernel(x, y, tau, pol, bu, bv, du, dv, coefs, float(scale), owner, int(num_patches),
                                 int(shape[0]), int(shape[1]), float(eps))


def _finite_flows(**arrays) -> None:
    """A ValueError naming the first of ``arrays`` (the candidate fields' flows) that holds NaN or inf: an event
    warped by a NaN flow lands in no cell and adds nothing to its patch's score, so a NaN field scored as well
    as one that pushes every event out of the canvas, and better than every real candidate."""
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite (a NaN flow scores 0, the best score), got "
                             f"{int(np.size(a) - np.count_nonzero(np.isfinite(a)))} NaN/inf entries")


def _events(x, y, tau, pol, owner, num_patches: int, shape, eps) -> tuple:
    """``x, y, tau`` float64, ``pol`` and ``owner`` int64 contiguous (N,) arrays, checked as the kernels need
    them: one length, finite coordinates and times, channels 0/1, owners in [0, num_patches), a positive
    canvas of whole numbers (the kernels index their buffers with them unchecked), and ``eps`` finite >= 0."""
    c = np.ascontiguousarray
    x, y, tau = c(x, np.float64), c(y, np.float64), c(tau, np.float64)
    raw_pol = np.asarray(pol)
    pol, owner = c(raw_pol, np.int64), c(owner, np.int64)
    n = x.shape[0] if x.ndim == 1 else -1
    if not all(a.ndim == 1 and a.shape[0] == n for a in (x, y, tau, pol, owner)):
        raise ValueError("x, y, tau, pol, owner must be 1-D arrays of one length, got "
                         + ", ".join(str(a.shape) for a in (x, y, tau, pol, owner)))
    # (int() truncated a canvas of 7.9 rows to 7 and a pol of 0.5 to channel 0; a negative eps made S1 + eps 0, a NaN
    # one every score NaN)
    if _image_shape(shape) is None or int(num_patches) < 1:
        raise ValueError(f"shape must be two positive whole numbers (height, width) and num_patches positive, got "
                         f"{shape!r}, {num_patches}")
    if not (np.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be a finite number >= 0 (the denominator offset of T), got {eps}")
    if raw_pol.dtype.kind == "f" and not np.array_equal(raw_pol, pol):
        raise ValueError("pol must hold channel indices 0 or 1, got fractional or NaN values")
    if n:
        if not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(tau).all()):
            raise ValueError("x, y, tau must be finite")
        if pol.min() < 0 or pol.max() > 1:
            raise ValueError(f"pol must hold channel indices 0 or 1, got [{pol.min()}, {pol.max()}]")
        if owner.min() < 0 or owner.max() >= int(num_patches):
            raise ValueError(f"owner must be patch indices in [0, {int(num_patches)}), got [{owner.min()}, "
                             f"{owner.max()}]")
    return x, y, tau, pol, owner


def patch_scores(x, y, tau, pol, u, v, owner, num_patches: int, shape: tuple[int, int],
                 eps: float) -> np.ndarray:
    """Scores (K, num_patches) of K candidate fields.

    Args:
        x, y: (N,) canvas coordinates. tau: (N,) normalised time. pol: (N,) channel 0/1.
        u, v: (K, N) per-event flows of each field, canvas pixels per window.
        owner: (N,) patch index of each event. shape: (height, width) of the canvas.
        eps: the denominator offset of T.
    """
    x, y, tau, pol, owner = _events(x, y, tau, pol, owner, num_patches, shape, eps)
    u = np.ascontiguousarray(np.atleast_2d(u), dtype=np.float64)
    v = np.ascontiguousarray(np.atleast_2d(v), dtype=np.float64)
    if u.ndim != 2 or u.shape != v.shape or u.shape[1] != x.shape[0]:
        raise ValueError(f"u and v must both be (K, N) with N = {x.shape[0]}, got {u.shape}, {v.shape}")
    _finite_flows(u=u, v=v)
    return _scores_kernel(x, y, tau, pol, u, v, owner, int(num_patches), int(shape[0]), int(shape[1]), float(eps))


def constant_patch_scores(x, y, tau, pol, flows, owner, num_patches: int, shape: tuple[int, int],
                          eps: float) -> np.ndarray:
    """Scores (K, num_patches) of K constant fields ``flows`` (K, 2) (every event takes flow k; canvas
    pixels per window): :func:`patch_scores` of those fields without building (K, N) flow arrays."""
    x, y, tau, pol, owner = _events(x, y, tau, pol, owner, num_patches, shape, eps)
    f = np.ascontiguousarray(np.atleast_2d(flows), dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 2:
        raise ValueError(f"flows must be (K, 2), got {f.shape}")
    _finite_flows(flows=f)
    return _constant_scores_kernel(x, y, tau, pol, f, owner, int(num_patches), int(shape[0]), int(shape[1]),
                                   float(eps))
