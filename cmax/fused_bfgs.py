"""A box-bounded BFGS over the parameters of a linear flow field, run inside one numba call.

The rotation solve (3 parameters) and the stereo motion refinement (6) minimise the timestamp loss of a
flow that is linear in a few parameters (:meth:`cmax.loss_kernels.TimestampLoss.linear_field`). One
loss + gradient of 8,000 events costs about 0.4 ms there, and ``scipy.optimize.minimize`` (L-BFGS-B)
added about 0.12 ms of Python per evaluation on top (measured with cProfile on the rotation benchmark's
windows: 2.6 of 16.8 ms per solve). :func:`minimize_linear_field` runs the whole optimisation in one
compiled call instead.

Method (dense BFGS, for a handful of parameters):

* The parameters are scaled by ``scale`` (for the motion models: px of flow per unit parameter at the
  image's farthest point), so that "1" means about one pixel of flow in every coordinate.
* The first step moves ``step0`` scaled units along the steepest descent; the inverse Hessian is then
  initialised as ``(s.y / y.y) I`` (Nocedal and Wright, Numerical Optimization, eq. 6.20) and updated by
  BFGS whenever ``s.y > 0`` (skipped otherwise, which keeps it positive definite). Carrying a coarser
  level's inverse Hessian into the next level instead was measured on the rotation benchmark's windows:
  12-15 instead of 4-8 full-resolution evaluations, and a worse minimum on one window; not kept.
* Bounds: a coordinate at its bound whose gradient points outwards is held (the active set); trial points
  are projected onto the box. Backtracking line search (at most ``max_backtracks``; each step to the minimiser of the
  parabola through ``f``, the slope and the rejected value, within 0.1-0.5 of the last step) with the
  Armijo condition ``f(x + s) <= f(x) + 1e-4 g.s``.
* Stops after ``max_iter`` iterations, when a step's relative decrease ``(f - f_new) / max(|f|, |f_new|,
  1)`` is at most ``ftol`` (L-BFGS-B's ``ftol`` test), when a backtracked step moved no scaled parameter by
  more than ``xtol`` (0 by default: off; the line search stalling on the loss's small-scale roughness,
  where further steps are as short), when the line search finds no decrease, or when the free gradient is
  zero.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cmax.loss_kernels import TimestampLoss, _linear_field_loss_kernel

__all__ = ["minimize_linear_field"]


@njit(cache=True, error_model="numpy")
def _eval(z, scale, x, y, tau, pol, iu, wu, iv, wv, v_offset, tau_refs, height, width, eps, normalize, s1, st,
          touched, u, v, gu, gv, losses, counts, theta, grad, inv_norm):
    """Loss / norm at scaled parameters ``z`` and its gradient with respect to ``z`` (into ``grad``)."""
    k = z.shape[0]
    for j in range(k):
        theta[j] = z[j] / scale[j]
    value = _linear_field_loss_kernel(x, y, tau, pol, iu, wu, iv, wv, v_offset, theta, tau_refs, height, width,
                                      eps, normalize, s1, st, touched, u, v, gu, gv, losses, counts, grad)
    for j in range(k):
        grad[j] = grad[j] * inv_norm / scale[j]
    return value * inv_norm


@njit(cache=True, error_model="numpy")
def _bfgs_kernel(x, y, tau, pol, iu, wu, iv, wv, v_offset, theta0, lo, hi, scale, inv_norm, step0, max_iter, ftol,
                 xtol, max_backtracks, tau_refs, height, width, eps, normalize, s1, st, touched, losses, counts, out):
    """Returns (loss at the solution, iterations, evaluations); the solution is written to ``out``."""
    n = x.shape[0]
    k = theta0.shape[0]
    u = np.empty(n)
    v = np.empty(n)
    gu = np.empty(n)
    gv = np.empty(n)
    theta = np.empty(k)
    zlo = lo * scale
    zhi = hi * scale
    z = np.minimum(np.maximum(theta0 * scale, zlo), zhi)
    g = np.empty(k)
    f = _eval(z, scale, x, y, tau, pol, iu, wu, iv, wv, v_offset, tau_refs, height, width, eps, normalize, s1, st,
              touched, u, v, gu, gv, losses, counts, theta, g, inv_norm)
    nfev = 1
    hinv = np.eye(k)
    zn = np.empty(k)
    gn = np.empty(k)
    d = np.empty(k)
    it = 0
    while it < max_iter:
        # free coordinates: not at a bound with the gradient pointing out of the box
        free = np.ones(k, np.bool_)
        gfree = 0.0
        for j in range(k):
            if (z[j] <= zlo[j] and g[j] > 0.0) or (z[j] >= zhi[j] and g[j] < 0.0):
                free[j] = False
            else:
                gfree += g[j] * g[j]
        if gfree == 0.0:
            break
        if it == 0:
            for j in range(k):
                d[j] = -g[j] * step0 / np.sqrt(gfree) if free[j] else 0.0
        else:
            slope = 0.0
            for j in range(k):
                acc = 0.0
                if free[j]:
                    for m in range(k):
                        if free[m]:
                            acc -= hinv[j, m] * g[m]
                d[j] = acc
                slope += acc * g[j]
            if not slope < 0.0:  # not a descent direction: steepest descent of the same length
                dn = 0.0
                for j in range(k):
                    dn += d[j] * d[j]
                for j in range(k):
                    d[j] = -g[j] * np.sqrt(dn / gfree) if free[j] else 0.0
        alpha = 1.0
        accepted = False
        fn = f
        for _ in range(max_backtracks + 1):
            gs = 0.0
            moved = False
            for j in range(k):
                zn[j] = min(max(z[j] + alpha * d[j], zlo[j]), zhi[j])
                gs += g[j] * (zn[j] - z[j])
                moved = moved or zn[j] != z[j]
            if not moved:
                break
            fn = _eval(zn, scale, x, y, tau, pol, iu, wu, iv, wv, v_offset, tau_refs, height, width, eps, normalize,
                       s1, st, touched, u, v, gu, gv, losses, counts, theta, gn, inv_norm)
            nfev += 1
            if fn <= f + 1e-4 * gs:
                accepted = True
                break
            # the minimiser of the parabola through f, the slope gs and fn, kept within [0.1, 0.5] alpha
            curv = fn - f - gs
            shrink = -gs / (2.0 * curv) if curv > 0.0 else 0.5
            alpha *= min(max(shrink, 0.1), 0.5)
        if not accepted:
            break
        it += 1
        # BFGS update of the inverse Hessian with s = zn - z, yv = gn - g
        s = zn - z
        yv = gn - g
        sy = 0.0
        yy = 0.0
        for j in range(k):
            sy += s[j] * yv[j]
            yy += yv[j] * yv[j]
        if sy > 1e-12 * np.sqrt(yy * (s @ s)):
            if it == 1:
                hinv = np.eye(k) * (sy / yy)
            hy = hinv @ yv
            yhy = yv @ hy
            rho = 1.0 / sy
            for a in range(k):
                for b in range(k):
                    hinv[a, b] += (rho * rho * yhy + rho) * s[a] * s[b] - rho * (hy[a] * s[b] + s[a] * hy[b])
        decrease = f - fn
        moved_max = 0.0
        for j in range(k):
            moved_max = max(moved_max, abs(s[j]))
        z[:] = zn
        g[:] = gn
        f = fn
        # converged when a full quasi-Newton step gains little; a small gain after backtracking means
        # a poor model, which the update above improves
        if alpha == 1.0 and decrease <= ftol * max(abs(f + decrease), abs(f), 1.0):
            break
        # a backtracked step that moved every scaled coordinate by at most xtol: the line search is
        # stalling on the objective's small-scale roughness, and further steps are as short
        if alpha < 1.0 and moved_max <= xtol:
            break
    for j in range(k):
        out[j] = z[j] / scale[j]
    return f, it, nfev


def minimize_linear_field(loss: TimestampLoss, x, y, tau, pol, iu, wu, iv, wv, theta0, bounds, scale, *,
                          norm: float = 1.0, v_offset: int = 0, step0: float = 1.0, max_iter: int = 30,
                          ftol: float = 1e-5, xtol: float = 0.0, max_backtracks: int = 12):
    """Minimise ``loss.linear_field(...)[0] / norm`` over ``theta`` in the box ``bounds`` (see the module
    docstring), in one compiled call.

    ``x, y, tau, pol, iu, wu, iv, wv, v_offset``: as :meth:`TimestampLoss.linear_field` (contiguous float64 /
    int64 arrays, checked as there). ``theta0`` (K,): the start (clipped to the box). ``bounds``: (K, 2) lower and
    upper bounds. ``scale`` (K,): the units in which a step of ``step0`` is a sensible first step (px of flow
    per unit of each parameter). Returns ``(theta, loss / norm, iterations, evaluations)``.
    """
    theta0 = np.ascontiguousarray(theta0, dtype=np.float64).ravel()
    k = theta0.shape[0]
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (k, 2) or not np.all(b[:, 0] <= b[:, 1]):
        raise ValueError(f"bounds must be {k} (lower, upper) pairs with lower <= upper, got {bounds!r}")
    scale = np.ascontiguousarray(scale, dtype=np.float64).ravel()
    if scale.shape[0] != k or not np.all(scale > 0):
        raise ValueError(f"scale needs {k} positive entries, got {scale}")
    if not (norm > 0 and step0 > 0 and max_iter >= 0 and ftol >= 0 and xtol >= 0):
        raise ValueError("norm and step0 must be > 0, max_iter, ftol and xtol >= 0")
    n = loss._check_linear_field(x, y, tau, pol, iu, wu, iv, wv, k, int(v_offset))  # (the kernel indexes unchecked)
    loss._prepare(n)
    out = np.empty(k)
    f, it, nfev = _bfgs_kernel(x, y, tau, pol, iu, wu, iv, wv, int(v_offset), theta0, np.ascontiguousarray(b[:, 0]),
                               np.ascontiguousarray(b[:, 1]), scale, 1.0 / float(norm), float(step0), int(max_iter),
                               float(ftol), float(xtol), int(max_backtracks), loss.tau_refs, loss.height, loss.width,
                               loss.eps, loss._mode, loss._s1, loss._st, loss._touched, loss.last_losses,
                               loss.last_counts, out)
    return out, float(f), int(it), int(nfev)
