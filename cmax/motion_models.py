"""Egomotion motion models: camera velocity (and inverse depth) -> per-event flow, with exact vjp.

The instantaneous motion field of a static scene seen by a camera with angular velocity ``w`` and
linear velocity ``v`` (both in the camera's own frame; a scene point moves as ``dP/dt = -v - w x P``),
at normalised coordinates ``(xn, yn)`` with inverse depth ``rho = 1 / Z`` (Longuet-Higgins & Prazdny;
the rigid field the paper's egomotion network renders, Zhu et al. 2019 sec. 3.4):

    du_n = rho (-v_x + xn v_z) + xn yn w_x - (1 + xn^2) w_y + yn w_z
    dv_n = rho (-v_y + yn v_z) + (1 + yn^2) w_x - xn yn w_y - xn w_z

and in pixels ``u = fx du_n``, ``v = fy dv_n``. The solvers use per-window units: ``w`` in radians per
window, ``v`` in depth units per window, so the fields are in pixels per window, the loss kernels'
unit (:mod:`cmax.loss_kernels`). Both fields are linear in ``w`` and ``v``; the rigid field is
bilinear in ``(v, rho)``, so every gradient is an exact chain rule onto ``dL/du, dL/dv``.

* :class:`RotationField`: 3 parameters ``w``.
* :class:`RigidField`: ``w``, ``v`` and an inverse depth per patch of a :class:`~cmax.patch_model.PatchGrid`
  (bilinear between patch centres with the ``bilinear`` model).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .camera import PinholeCamera
from .loss_kernels import TimestampLoss, _ts_loss_kernel
from .patch_model import PatchGrid

__all__ = ["DenseRigidBasis", "RigidField", "RotationField", "rigid_flow_dense", "rotation_basis",
           "translation_basis"]


def rotation_basis(camera: PinholeCamera, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(Bu, Bv), each (N, 3): pixel flow of unit angular velocity about each axis, ``u = Bu @ w``."""
    xn, yn = camera.normalize(np.ravel(x), np.ravel(y))
    bu = camera.fx * np.stack([xn * yn, -(1.0 + xn * xn), yn], axis=1)
    bv = camera.fy * np.stack([1.0 + yn * yn, -xn * yn, -xn], axis=1)
    return bu, bv


def translation_basis(camera: PinholeCamera, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(Au, Av), each (N, 3): pixel flow of unit linear velocity at unit inverse depth, ``u = rho Au @ v``."""
    xn, yn = camera.normalize(np.ravel(x), np.ravel(y))
    zero = np.zeros_like(xn)
    au = camera.fx * np.stack([-np.ones_like(xn), zero, xn], axis=1)
    av = camera.fy * np.stack([zero, -np.ones_like(xn), yn], axis=1)
    return au, av


def _vec3(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64).ravel()
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {a!r}")
    return arr


class RotationField:
    """Rotational flow of points (x, y) (pixels): ``flow(w) -> (u, v)`` and ``vjp(gu, gv) -> dL/dw``."""

    def __init__(self, camera: PinholeCamera, x, y) -> None:
        self.bu, self.bv = rotation_basis(camera, x, y)

    def flow(self, w) -> tuple[np.ndarray, np.ndarray]:
        """Per-point flow (N,), (N,) in pixels per unit of time of ``w`` (3,)."""
        w = _vec3(w, "w")
        return self.bu @ w, self.bv @ w

    def vjp(self, gu, gv) -> np.ndarray:
        """dL/dw (3,) from dL/du, dL/dv (N,)."""
        return self.bu.T @ np.asarray(gu, np.float64) + self.bv.T @ np.asarray(gv, np.float64)


class RigidField:
    """Rigid flow of points (x, y) for ``w`` (3,), ``v`` (3,) and inverse depth per patch ``rho`` (gh, gw).

    ``flow(w, v, rho) -> (u, v)``; ``vjp(gu, gv) -> (dL/dw, dL/dv, dL/drho)`` at the last ``flow`` call's
    parameters (the field is bilinear in ``v`` and ``rho``).
    """

    def __init__(self, camera: PinholeCamera, x, y, grid: PatchGrid) -> None:
        self.grid = grid
        self.bu, self.bv = rotation_basis(camera, x, y)
        self.au, self.av = translation_basis(camera, x, y)
        s = grid.sampler(np.ravel(x), np.ravel(y))
        self.idx, self.wts, self.num_patches = s.idx, s.wts, s.num_patches
        self._last = None
        self._fused = None

    def point_inverse_depth(self, rho) -> np.ndarray:
        """Per-point inverse depth (N,) of the patch values ``rho`` (gh, gw)."""
        r = np.asarray(rho, dtype=np.float64).ravel()
        if r.size != self.num_patches:
            raise ValueError(f"rho must have {self.num_patches} entries (grid {self.grid.grid_shape}), got {r.size}")
        return np.sum(self.wts * r[self.idx], axis=1)

    def flow(self, w, v, rho) -> tuple[np.ndarray, np.ndarray]:
        w, v = _vec3(w, "w"), _vec3(v, "v")
        r = self.point_inverse_depth(rho)
        tu, tv = self.au @ v, self.av @ v
        self._last = (v, r, tu, tv)
        return self.bu @ w + r * tu, self.bv @ w + r * tv

    def timestamp_loss(self, loss: TimestampLoss, x, y, tau, pol, w, v, rho, scale: float = 1.0):
        """The timestamp loss of the events (canvas coordinates ``x, y`` of this field's points, ``tau``,
        ``pol``; see :class:`~cmax.loss_kernels.TimestampLoss`) warped by ``scale`` times this field, and
        its gradient ``(dL/dw, dL/dv, dL/drho)``: ``flow``, the loss and ``vjp`` fused in one kernel call.

        Returns ``(loss, dL/dw (3,), dL/dv (3,), dL/drho (gh, gw))``.
        """
        w, v = _vec3(w, "w"), _vec3(v, "v")
        r = np.ascontiguousarray(rho, dtype=np.float64).ravel()
        if r.size != self.num_patches:
            raise ValueError(f"rho must have {self.num_patches} entries (grid {self.grid.grid_shape}), got {r.size}")
        if not np.all(np.isfinite(r)):  # (a NaN spreads to the gradient but leaves a loss of 0: a false minimum)
            raise ValueError(f"rho holds NaN/inf ({int(np.sum(~np.isfinite(r)))} of {r.size} entries)")
        if self._fused is None:
            c = np.ascontiguousarray
            self._fused = (c(self.bu), c(self.bv), c(self.au), c(self.av), c(self.idx), c(self.wts))
        n = self.bu.shape[0]
        if loss._check(x, y, tau, pol, x, x) != n:  # (lengths and channels: the kernel's buffers are sized by them)
            raise ValueError(f"the events must be this field's {n} points, got {x.shape[0]}")
        loss._prepare(n)
        scratch = [np.empty(n) for _ in range(7)]
        gw, gvel, grho = np.empty(3), np.empty(3), np.empty(self.num_patches)
        value = _rigid_loss_kernel(x, y, tau, pol, *self._fused, w, v, r, float(scale), loss.tau_refs, loss.height,
                                   loss.width, loss.eps, loss._mode, loss._s1, loss._st, loss._touched,
                                   *scratch, loss.last_losses, loss.last_counts, gw, gvel, grho)
        return value, gw, gvel, grho.reshape(self.grid.grid_shape)

    def vjp(self, gu, gv):
        if self._last is None:
            raise RuntimeError("vjp needs a flow() call first")
        v, r, tu, tv = self._last
        gu = np.asarray(gu, np.float64)
        gv = np.asarray(gv, np.float64)
        gw = self.bu.T @ gu + self.bv.T @ gv
        gvel = self.au.T @ (r * gu) + self.av.T @ (r * gv)
        gr = gu * tu + gv * tv
        grho = np.bincount(self.idx.ravel(), (self.wts * gr[:, None]).ravel(), minlength=self.num_patches)
        return gw, gvel, grho.reshape(self.grid.grid_shape)


@njit(cache=True, error_model="numpy")
def _rigid_event_flow(bu, bv, au, av, idx, wts, w, vel, rho, scale, u, v, r, tu, tv):
    """Every event's rigid flow ``(u, v)`` times ``scale``, and its inverse depth ``r`` and translational basis
    ``(tu, tv) = (au . vel, av . vel)`` (kept for the chain rule), into the given arrays."""
    k = idx.shape[1]
    for i in range(bu.shape[0]):
        ri = 0.0
        for j in range(k):
            ri += wts[i, j] * rho[idx[i, j]]
        a = au[i, 0] * vel[0] + au[i, 1] * vel[1] + au[i, 2] * vel[2]
        b = av[i, 0] * vel[0] + av[i, 1] * vel[1] + av[i, 2] * vel[2]
        u[i] = scale * (bu[i, 0] * w[0] + bu[i, 1] * w[1] + bu[i, 2] * w[2] + ri * a)
        v[i] = scale * (bv[i, 0] * w[0] + bv[i, 1] * w[1] + bv[i, 2] * w[2] + ri * b)
        r[i] = ri
        tu[i] = a
        tv[i] = b


@njit(cache=True, error_model="numpy")
def _rigid_loss_kernel(x, y, tau, pol, bu, bv, au, av, idx, wts, w, vel, rho, scale, tau_refs, height, width, eps,
                       normalize, s1, st, touched, u, v, gu, gv, r, tu, tv, losses, counts, gw, gvel, grho):
    """Rigid flow (times ``scale``), the timestamp loss and the chain rule onto (w, v, rho) in one call."""
    n = x.shape[0]
    k = idx.shape[1]
    _rigid_event_flow(bu, bv, au, av, idx, wts, w, vel, rho, scale, u, v, r, tu, tv)
    total = _ts_loss_kernel(x, y, tau, pol, u, v, tau_refs, height, width, eps, normalize, True, s1, st,
                            touched, gu, gv, losses, counts)
    for c in range(3):
        gw[c] = 0.0
        gvel[c] = 0.0
    for p in range(grho.shape[0]):
        grho[p] = 0.0
    for i in range(n):
        g_u = gu[i] * scale
        g_v = gv[i] * scale
        ri = r[i]
        for c in range(3):
            gw[c] += bu[i, c] * g_u + bv[i, c] * g_v
            gvel[c] += ri * (au[i, c] * g_u + av[i, c] * g_v)
        gr = g_u * tu[i] + g_v * tv[i]
        for j in range(k):
            grho[idx[i, j]] += wts[i, j] * gr
    return total


def rigid_flow_dense(camera: PinholeCamera, w, v=None, inverse_depth=None) -> np.ndarray:
    """Dense (2, H, W) flow at every pixel centre of ``w`` (3,), and ``v`` (3,) with a per-pixel
    ``inverse_depth`` (H, W) (or a scalar); pixels per unit of time of the velocities."""
    h, wd = camera.sensor_size
    yy, xx = np.mgrid[0:h, 0:wd]
    bu, bv = rotation_basis(camera, xx, yy)
    w = _vec3(w, "w")
    u, vv = bu @ w, bv @ w
    if v is not None:
        v = _vec3(v, "v")
        rho = np.broadcast_to(np.asarray(0.0 if inverse_depth is None else inverse_depth, np.float64),
                              (h, wd)).ravel()
        au, av = translation_basis(camera, xx, yy)
        u = u + rho * (au @ v)
        vv = vv + rho * (av @ v)
    return np.stack([u, vv]).reshape(2, h, wd)


class DenseRigidBasis:
    """:func:`rigid_flow_dense` for one camera with the per-pixel bases computed once (a solver reuses
    it for every window: computing the bases is most of that function's cost)."""

    def __init__(self, camera: PinholeCamera) -> None:
        h, wd = camera.sensor_size
        self.shape = (h, wd)
        yy, xx = np.mgrid[0:h, 0:wd]
        bu, bv = rotation_basis(camera, xx, yy)
        au, av = translation_basis(camera, xx, yy)
        self._rot = np.ascontiguousarray(np.stack([bu.T, bv.T]))  # (2, 3, H*W)
        self._trans = np.ascontiguousarray(np.stack([au.T, av.T]))

    def flow(self, w, v=None, inverse_depth=None, dtype=np.float64) -> np.ndarray:
        """The same (2, H, W) field as ``rigid_flow_dense(camera, w, v, inverse_depth)`` (one numba pass:
        about 0.1 ms at 346 x 260 against 0.9 ms for the numpy expression it replaced), computed in
        float64 and stored as ``dtype`` (float64 or float32: the same values as ``.astype(float32)``)."""
        dtype = np.dtype(dtype)
        if dtype not in (np.float64, np.float32):
            raise ValueError(f"dtype must be float64 or float32, got {dtype}")
        h, wd = self.shape
        w = _vec3(w, "w")
        if v is None:
            v3, rho = np.zeros(3), np.zeros(1)
        else:
            v3 = _vec3(v, "v")
            rho = np.asarray(0.0 if inverse_depth is None else inverse_depth, np.float64)
            rho = np.ascontiguousarray(np.broadcast_to(rho, (h, wd)).ravel()) if rho.ndim else rho.reshape(1)
        out = np.empty((2, h * wd), dtype)
        _dense_rigid_kernel(self._rot, self._trans, w, v3, rho, v is not None, out)
        return out.reshape(2, h, wd)


@njit(cache=True)
def _dense_rigid_kernel(rot, trans, w, v, rho, with_v, out):
    """``out[c, p] = rot[c, :, p] . w (+ rho[p] trans[c, :, p] . v)``; ``rho`` (P,) or (1,) (one value)."""
    n = out.shape[1]
    one = rho.shape[0] == 1
    for c in range(2):
        for p in range(n):
            acc = rot[c, 0, p] * w[0] + rot[c, 1, p] * w[1] + rot[c, 2, p] * w[2]
            if with_v:
                r = rho[0] if one else rho[p]
                acc += r * (trans[c, 0, p] * v[0] + trans[c, 1, p] * v[1] + trans[c, 2, p] * v[2])
            out[c, p] = acc
