"""Ray-casting renderer: log intensity and exact depth of a :class:`~.scenes.Scene` from a camera pose.

Pixel (x, y) casts the ray ``c + s d(x, y)``, ``d = R ((x - cx)/f, (y - cy)/f, 1)`` (camera centre c,
rotation R of ``T_world_cam``), so the ray parameter s of a hit is the hit's depth Z (camera z, metres).
The nearest rectangle wins (z-buffer; planes are culled by their projected bounding box). Its texture
is sampled trilinearly from the mipmap at the level of the pixel's footprint on the surface,
``footprint = Z / f / sqrt(max(cos theta, 1/16))`` metres (theta: angle between ray and normal), which
anti-aliases far and oblique surfaces while keeping edges about one pixel sharp. Flashing surfaces add
``flash_amp * sin(2 pi flash_hz t)`` to their log intensity.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from cmax import _numba_setup  # noqa: F401  (threading layer before any kernel compiles)

from .camera import PinholeCamera
from .scenes import Scene

__all__ = ["NEAR_M", "PixelPoints", "render", "plane_forms"]

#: Closest depth a surface is rendered at (metres).
NEAR_M = 0.05


def plane_forms(scene: Scene, camera: PinholeCamera, T_world_cam: np.ndarray, bounds=None):
    """Per-plane linear forms in pixel coordinates and screen bounding boxes (int64 (P, 4): x0, x1, y0, y1).

    ``bounds``: ``(x_lo, x_hi, y_lo, y_hi)`` pixel range the boxes are clipped to (default the image,
    ``(0, W - 1, 0, H - 1)``; a distorted lens sees rectified positions beyond it).

    Returns ``(forms (P, 12), bbox (P, 4), active (K,) int64)``; forms rows are
    ``n.A, n.B, n.C, n.(p0 - c), eu.A, eu.B, eu.C, eu.(c - p0), ev.A, ev.B, ev.C, ev.(c - p0)``
    with ``d(x, y) = A x + B y + C``.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_world_cam must be a finite (4, 4) matrix")
    R, c = T[:3, :3], T[:3, 3]
    f, cx, cy = camera.f, camera.cx, camera.cy
    A, B = R[:, 0] / f, R[:, 1] / f
    C = R[:, 2] - cx * A - cy * B
    M = np.stack([A, B, C], axis=1)  # (3, 3): columns A, B, C
    pl = scene.planes
    geo = scene.geometry()
    n, eu, ev = geo["n"], geo["eu"], geo["ev"]
    forms = np.empty((pl.shape[0], 12))
    forms[:, 0:3] = n @ M
    forms[:, 3] = geo["n_p0"] - n @ c
    forms[:, 4:7] = eu @ M
    forms[:, 7] = eu @ c - geo["eu_p0"]
    forms[:, 8:11] = ev @ M
    forms[:, 11] = ev @ c - geo["ev_p0"]
    # screen bounding boxes from the corners (polygon order) in camera coordinates
    Pc = np.ascontiguousarray((geo["corners"] - c) @ R)  # (P, 4, 3)
    bbox = np.empty((pl.shape[0], 4), np.int64)
    visible = np.zeros(pl.shape[0], np.bool_)
    x_lo, x_hi, y_lo, y_hi = (0.0, camera.width - 1.0, 0.0, camera.height - 1.0) if bounds is None else bounds
    _clip_bbox(Pc, f, cx, cy, NEAR_M, float(x_lo), float(x_hi), float(y_lo), float(y_hi), bbox, visible)
    return forms, bbox, np.nonzero(visible)[0].astype(np.int64)


@njit(cache=True)
def _clip_bbox(Pc, f, cx, cy, near, x_lo, x_hi, y_lo, y_hi, bbox, visible):
    """Screen bounding box of each quad (4 camera-frame corners) clipped at z = near and to the pixel range
    ``[x_lo, x_hi] x [y_lo, y_hi]``."""
    for k in range(Pc.shape[0]):
        xmin = np.inf
        xmax = -np.inf
        ymin = np.inf
        ymax = -np.inf
        npts = 0
        for i in range(4):
            a = Pc[k, i]
            b = Pc[k, (i + 1) % 4]
            if a[2] > near:
                px = f * a[0] / a[2] + cx
                py = f * a[1] / a[2] + cy
                xmin = min(xmin, px)
                xmax = max(xmax, px)
                ymin = min(ymin, py)
                ymax = max(ymax, py)
                npts += 1
            if (a[2] > near) != (b[2] > near):
                s = (near - a[2]) / (b[2] - a[2])
                X = a[0] + s * (b[0] - a[0])
                Y = a[1] + s * (b[1] - a[1])
                px = f * X / near + cx
                py = f * Y / near + cy
                xmin = min(xmin, px)
                xmax = max(xmax, px)
                ymin = min(ymin, py)
                ymax = max(ymax, py)
                npts += 1
        x0 = max(np.floor(xmin) - 1.0, x_lo) if npts > 0 else 0.0
        x1 = min(np.ceil(xmax) + 1.0, x_hi) if npts > 0 else -1.0
        y0 = max(np.floor(ymin) - 1.0, y_lo) if npts > 0 else 0.0
        y1 = min(np.ceil(ymax) + 1.0, y_hi) if npts > 0 else -1.0
        visible[k] = npts > 0 and x1 >= x0 and y1 >= y0
        bbox[k, 0] = int(x0) if visible[k] else 0
        bbox[k, 1] = int(x1) if visible[k] else -1
        bbox[k, 2] = int(y0) if visible[k] else 0
        bbox[k, 3] = int(y1) if visible[k] else -1


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _bilinear(data, off, h, w, u, v):
    # u, v in texel units (texel centres at integer + 0.5)
    x = u - 0.5
    y = v - 0.5
    if x < 0.0:
        x = 0.0
    if y < 0.0:
        y = 0.0
    if x > w - 1.0:
        x = w - 1.0
    if y > h - 1.0:
        y = h - 1.0
    x0 = int(x)
    y0 = int(y)
    if x0 > w - 2:
        x0 = max(w - 2, 0)
    if y0 > h - 2:
        y0 = max(h - 2, 0)
    x1 = min(x0 + 1, w - 1)
    y1 = min(y0 + 1, h - 1)
    fx = x - x0
    fy = y - y0
    a = data[off + y0 * w + x0]
    b = data[off + y0 * w + x1]
    c = data[off + y1 * w + x0]
    d = data[off + y1 * w + x1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


@njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _render_kernel(forms, bbox, active, planes, tex_id, flash_amp, tex_data, tex_off, tex_h, tex_w, tex_nl,
                   f, cx, cy, near, background, flash_value, global_amp, height, width, out_L, out_Z,
                   out_A, hood_row, hood_log, s_pid, s_u, s_v, s_n):
    for r in prange(height):
        if r >= hood_row:
            for col in range(width):
                out_L[r, col] = hood_log
                out_Z[r, col] = np.nan
                out_A[r, col] = 0.0
            continue
        zb = out_Z[r]
        pid = s_pid[r]
        ua = s_u[r]
        vb = s_v[r]
        cs = s_n[r]
        for col in range(width):
            zb[col] = np.inf
            pid[col] = -1
        yr = float(r)
        for kk in range(active.shape[0]):
            k = active[kk]
            if r < bbox[k, 2] or r > bbox[k, 3]:
                continue
            fo = forms[k]
            su = planes[k, 9]
            sv = planes[k, 10]
            nrow = fo[1] * yr + fo[2]
            urow = fo[5] * yr + fo[6]
            vrow = fo[9] * yr + fo[10]
            for col in range(bbox[k, 0], bbox[k, 1] + 1):
                xc = float(col)
                nd = fo[0] * xc + nrow
                if abs(nd) < 1e-12:
                    continue
                s = fo[3] / nd
                if s <= near or s >= zb[col]:
                    continue
                a = fo[7] + s * (fo[4] * xc + urow)
                if a < 0.0 or a > su:
                    continue
                b = fo[11] + s * (fo[8] * xc + vrow)
                if b < 0.0 or b > sv:
                    continue
                zb[col] = s
                pid[col] = k
                ua[col] = a
                vb[col] = b
                cs[col] = nd
        gl = global_amp * flash_value
        for col in range(width):
            k = pid[col]
            if k < 0:
                out_L[r, col] = background + gl
                out_A[r, col] = global_amp
                out_Z[r, col] = np.nan
                continue
            out_L[r, col], out_A[r, col] = _shade(k, zb[col], cs[col], (col - cx) / f, (r - cy) / f, ua[col],
                                                  vb[col], f, planes, tex_id, flash_amp, tex_data, tex_off,
                                                  tex_h, tex_w, tex_nl, flash_value, global_amp, gl)


@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _shade(k, s, dn, ddx, ddy, ua, vb, f, planes, tex_id, flash_amp, tex_data, tex_off, tex_h, tex_w, tex_nl,
           flash_value, global_amp, gl):
    """(log intensity, flashing amplitude) of a hit of plane ``k`` at ray parameter ``s`` (``dn``: n . d),
    texture coordinates ``(ua, vb)``, the ray's normalised direction ``(ddx, ddy, 1)``; ``f``: the focal
    length (pixels) that sets the pixel's footprint on the surface, so its texture filter level."""
    d2 = ddx * ddx + ddy * ddy + 1.0
    cos_t = abs(dn) / np.sqrt(d2)
    if cos_t < 1.0 / 16.0:
        cos_t = 1.0 / 16.0
    texel = planes[k, 11]
    fp = s * np.sqrt(d2) / f / np.sqrt(cos_t)
    t = tex_id[k]
    nl = tex_nl[t]
    # mip level: octave by halving (no log2 call), blend weight linear inside the octave
    ratio = fp / texel
    l0 = 0
    scale = 1.0
    while ratio >= 2.0 and l0 < nl - 1:
        ratio *= 0.5
        scale *= 2.0
        l0 += 1
    fr = ratio - 1.0 if (ratio > 1.0 and l0 < nl - 1) else 0.0
    if fr > 1.0:
        fr = 1.0
    l1 = min(l0 + 1, nl - 1)
    sc0 = 1.0 / (texel * scale)
    val = _bilinear(tex_data, tex_off[t, l0], tex_h[t, l0], tex_w[t, l0], ua * sc0, vb * sc0)
    if fr > 0.0:
        sc1 = 0.5 * sc0
        v1 = _bilinear(tex_data, tex_off[t, l1], tex_h[t, l1], tex_w[t, l1], ua * sc1, vb * sc1)
        val = val * (1.0 - fr) + v1 * fr
    return val + flash_amp[k] * flash_value + gl, flash_amp[k] + global_amp


@njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def _render_points_kernel(forms, bbox, active, planes, tex_id, flash_amp, tex_data, tex_off, tex_h, tex_w,
                          tex_nl, f, cx, cy, near, background, flash_value, global_amp, height, width, out_L,
                          out_Z, out_A, hood_row, hood_log, s_pid, s_u, s_v, s_n, qx, qy, row_y0, row_y1,
                          rows_sorted, spread):
    """:func:`_render_kernel` for output pixel ``(r, col)`` at the camera's pixel position
    ``(qx[r, col], qy[r, col])`` (a distorted lens: the rectified position of each raw pixel), whose footprint
    spans ``spread[r, col]`` camera pixels across (the texture's filter level follows it). A plane is
    tried on row ``r`` only if the row's ``qy`` range ``[row_y0[r], row_y1[r]]`` meets its bounding box,
    and on the columns whose ``qx`` lies in it (a binary search where ``rows_sorted[r]``, ``qx`` increasing
    along the row; else the whole row)."""
    for r in prange(height):
        if r >= hood_row:
            for col in range(width):
                out_L[r, col] = hood_log
                out_Z[r, col] = np.nan
                out_A[r, col] = 0.0
            continue
        zb = out_Z[r]
        pid = s_pid[r]
        ua = s_u[r]
        vb = s_v[r]
        cs = s_n[r]
        xr = qx[r]
        yr = qy[r]
        sp = spread[r]
        for col in range(width):
            zb[col] = np.inf
            pid[col] = -1
        for kk in range(active.shape[0]):
            k = active[kk]
            if row_y1[r] < bbox[k, 2] or row_y0[r] > bbox[k, 3]:
                continue
            c0 = 0
            c1 = width
            if rows_sorted[r]:
                c0 = np.searchsorted(xr, bbox[k, 0] - 0.0)
                c1 = np.searchsorted(xr, bbox[k, 1] + 0.0, side="right")
            fo = forms[k]
            su = planes[k, 9]
            sv = planes[k, 10]
            for col in range(c0, c1):
                xc = xr[col]
                yc = yr[col]
                nd = fo[0] * xc + fo[1] * yc + fo[2]
                if abs(nd) < 1e-12:
                    continue
                s = fo[3] / nd
                if s <= near or s >= zb[col]:
                    continue
                a = fo[7] + s * (fo[4] * xc + fo[5] * yc + fo[6])
                if a < 0.0 or a > su:
                    continue
                b = fo[11] + s * (fo[8] * xc + fo[9] * yc + fo[10])
                if b < 0.0 or b > sv:
                    continue
                zb[col] = s
                pid[col] = k
                ua[col] = a
                vb[col] = b
                cs[col] = nd
        gl = global_amp * flash_value
        for col in range(width):
            k = pid[col]
            if k < 0:
                out_L[r, col] = background + gl
                out_A[r, col] = global_amp
                out_Z[r, col] = np.nan
                continue
            # the footprint's focal length: a pixel ``sp`` camera pixels across sees ``sp`` times more surface
            out_L[r, col], out_A[r, col] = _shade(k, zb[col], cs[col], (xr[col] - cx) / f, (yr[col] - cy) / f,
                                                  ua[col], vb[col], f / sp[col], planes, tex_id, flash_amp,
                                                  tex_data, tex_off, tex_h, tex_w, tex_nl, flash_value, global_amp,
                                                  gl)


_SCRATCH: dict = {}  # per-size scratch buffers of the kernel (render is not thread-safe)


class PixelPoints:
    """Where each output pixel looks: ``(qx, qy)`` (H, W), the camera's pixel position of each output pixel
    (a distorted lens: the rectified position of each raw pixel, ``eval.calibration.rectification_maps``),
    with what :func:`render` precomputes: the culling ranges, and ``spread`` (H, W), how many camera pixels
    an output pixel spans across, ``sqrt |det d(qx, qy) / d(x, y)|`` (1 on the camera's own grid), for the
    texture's filter level."""

    def __init__(self, qx, qy) -> None:
        qx = np.ascontiguousarray(qx, dtype=np.float64)
        qy = np.ascontiguousarray(qy, dtype=np.float64)
        if qx.ndim != 2 or qx.shape != qy.shape:
            raise ValueError(f"points: qx and qy must both be (H, W), got {qx.shape} and {qy.shape}")
        if not (np.all(np.isfinite(qx)) and np.all(np.isfinite(qy))):
            raise ValueError("points: qx and qy must be finite at every pixel")
        self.qx, self.qy = qx, qy
        self.row_y0 = np.floor(qy.min(axis=1))
        self.row_y1 = np.ceil(qy.max(axis=1))
        self.rows_sorted = np.all(np.diff(qx, axis=1) > 0, axis=1) if qx.shape[1] > 1 else np.ones(qx.shape[0], bool)
        self.bounds = (float(np.floor(qx.min())), float(np.ceil(qx.max())), float(np.floor(qy.min())),
                       float(np.ceil(qy.max())))
        if min(qx.shape) >= 2:
            det = np.gradient(qx, axis=1) * np.gradient(qy, axis=0) - np.gradient(qx, axis=0) * np.gradient(qy, axis=1)
            spread = np.sqrt(np.abs(det))
            self.spread = np.where(np.isfinite(spread) & (spread > 1e-6), spread, 1.0)
        else:  # a row or a column of points: no footprint to measure
            self.spread = np.ones(qx.shape)

    @property
    def shape(self) -> tuple[int, int]:
        return self.qx.shape


def render(scene: Scene, camera: PinholeCamera, T_world_cam: np.ndarray, t_s: float = 0.0,
           out_L: np.ndarray | None = None, out_Z: np.ndarray | None = None,
           out_A: np.ndarray | None = None, points: PixelPoints | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render log intensity and depth.

    Args:
        scene: the scene. camera: intrinsics and size. T_world_cam: (4, 4) pose.
        t_s: relative time in seconds (for the flashing waveform).
        out_L, out_Z: optional (H, W) float64 output buffers.
        out_A: optional (H, W) float64 buffer that receives the flashing amplitude seen at each pixel
            (so that ``L - A sin(2 pi flash_hz t)`` is the log intensity without the flicker).
        points: optional :class:`PixelPoints`: output pixel ``(r, c)`` casts the camera's ray through
            ``(qx[r, c], qy[r, c])`` instead of ``(c, r)`` (a lens with distortion); the outputs then have
            the points' shape, and the depth is still the camera's z.

    Rows from ``round(scene.hood_from_row * H)`` down show the car hood (constant ``scene.hood_log``,
    no depth), which moves with the camera.

    Returns:
        ``(log_intensity (H, W) float64, depth_m (H, W) float64, NaN where no surface)``.
    """
    H, W = camera.shape if points is None else points.shape
    if out_L is None:
        out_L = np.empty((H, W))
    if out_Z is None:
        out_Z = np.empty((H, W))
    if out_A is None:
        out_A = np.empty((H, W))
    for name, buf in (("out_L", out_L), ("out_Z", out_Z), ("out_A", out_A)):
        if buf.shape != (H, W) or buf.dtype != np.float64 or not buf.flags.c_contiguous:
            raise ValueError(f"{name} must be a C-contiguous float64 array of shape {(H, W)}")
    hood_row = H if scene.hood_from_row is None else int(round(scene.hood_from_row * H))
    forms, bbox, active = plane_forms(scene, camera, T_world_cam, None if points is None else points.bounds)
    key = (H, W)
    if _SCRATCH.get("key") != key:
        _SCRATCH.clear()
        _SCRATCH.update(key=key, pid=np.empty((H, W), np.int64), u=np.empty((H, W)), v=np.empty((H, W)),
                        n=np.empty((H, W)))
    a = scene.atlas
    args = (forms, bbox, active, scene.planes, scene.tex_id, scene.flash_amp, a.data, a.offset, a.height,
            a.width, a.num_levels, camera.f, camera.cx, camera.cy, NEAR_M, scene.background_log,
            scene.flash_value(t_s), scene.global_flash_amp, H, W, out_L, out_Z, out_A, hood_row, scene.hood_log,
            _SCRATCH["pid"], _SCRATCH["u"], _SCRATCH["v"], _SCRATCH["n"])
    if points is None:
        _render_kernel(*args)
    else:
        _render_points_kernel(*args, points.qx, points.qy, points.row_y0, points.row_y1, points.rows_sorted,
                              points.spread)
    return out_L, out_Z
