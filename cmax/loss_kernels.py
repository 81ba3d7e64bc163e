"""The shared warp-and-splat kernels and the average-timestamp loss (Zhu et al. 2019, sec. 3.2).

Every CMax objective in the toolkit, and the networks' training loss, runs on these kernels.

Inputs are plain 1-D arrays for one window:

* ``x``, ``y``: event coordinates in pixels (x = column, y = row);
* ``tau``: normalised event time, ``(t - t0) / (t1 - t0)`` in [0, 1];
* ``pol``: polarity channel, 0 for positive and 1 for negative events;
* ``u``, ``v``: per-event flow in **pixels per window** (px/s times ``t1 - t0``), so that the warp
  (paper eq. 4) reads ``x' = x + (tau_ref - tau) u``, ``y' = y + (tau_ref - tau) v``.

Splatting uses the bilinear kernel ``k_b(a) = max(0, 1 - |a|)``; weight that lands outside the image
is dropped, never wrapped. The average-timestamp image of polarity p at reference ``tau_ref``
(paper eq. 5) is

    T_p(q) = sum_i [p_i = p] k_b(q_x - x'_i) k_b(q_y - y'_i) tau_i / (S1_p(q) + eps),
    S1_p(q) = sum_i [p_i = p] k_b(q_x - x'_i) k_b(q_y - y'_i),

where the event's own timestamp is used at every reference (as the paper says; using ``1 - tau`` for
the backward term has a degenerate minimum). The loss (eqs. 7-8) is

    L = sum_refs  sum_q (T_+(q)^2 + T_-(q)^2) / Z_ref,

with ``Z_ref = 1`` (``normalize=False`` / ``"none"``) or, with ``normalize=True`` / ``"touched"``, the
number of (pixel, polarity) cells that received weight at that reference (held constant in the
gradient: it is piecewise constant), or, with ``normalize="soft"``, the soft cell count
``Z_ref = sum_q S1(q) / (S1(q) + eps)`` (differentiable, and part of the gradient). The soft count
removes the bias of the plain sum towards flows that touch few cells: on integer-coordinate events
zero flow touches the fewest and is a local minimum of the unnormalised loss, which a network trained
by gradient descent cannot leave; with the soft count, moving off zero flow lowers the loss and the
path to the true flow descends (measured on simulated windows; learned/losses.py).

The gradient is exact: with ``dL/dw_iq = (2 T_q / (S1_q + eps)) (tau_i - T_q) / Z`` and the bilinear
weight's derivative, ``dL/du_i = (tau_ref - tau_i) dL/dx'_i``. At a pixel boundary the bilinear kernel
is not differentiable; the kernels take the one-sided derivative of ``floor`` (that of the cell the
event lies in).

Cost: both passes touch only the pixels that received events (a touched list), so a call is O(N)
whatever the image size; the workspace is cleared the same way.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import _numba_setup  # noqa: F401  (threading layer before any kernel compiles)
from ._arrays import real_array
from .events import _number, _sensor_size
from .events import _whole_size as _image_shape  # (an image size, or None: the caller's own error)

__all__ = [
    "NORMALIZE_MODES",
    "TAU_SLACK",
    "TimestampLoss",
    "check_normalised_tau",
    "normalize_mode",
    "sample",
    "splat",
    "splat_vjp",
    "timestamp_loss",
    "timestamp_images",
    "warp",
]


@njit(cache=True, inline="always")
def _corner(x0, y0, fx, fy, c, height, width):
    """Corner ``c`` (0: (x0, y0), 1: (x0 + 1, y0), 2: (x0, y0 + 1), 3: (x0 + 1, y0 + 1)) of a point's
    cell: its flat pixel index (-1 outside the image), its bilinear weight, and the weight's
    derivatives with respect to the point's x and y."""
    dx = c & 1
    dy = c >> 1
    xx = x0 + dx
    yy = y0 + dy
    wx = fx if dx else 1.0 - fx
    wy = fy if dy else 1.0 - fy
    if xx < 0 or xx >= width or yy < 0 or yy >= height:
        return -1, 0.0, 0.0, 0.0
    return yy * width + xx, wx * wy, (wy if dx else -wy), (wx if dy else -wx)


@njit(cache=True, inline="always")
def _cell(xw, yw):
    x0 = np.floor(xw)
    y0 = np.floor(yw)
    return int(x0), int(y0), xw - x0, yw - y0


# The straight-line splat's smallest fraction: below it a corner's weight (a product of two fractions, each of the
# other at least 2**-53) could underflow to 0, which the branch-free touched list would count as a touched cell
# (and list again for the next event there). 2**-500 leaves every product >= 2**-1053, above 0 (the smallest
# float64 is 2**-1074); smaller positive fractions, within 1e-150 px of a pixel, take the bounds-checked loop.
_MIN_FRACTION = 2.0 ** -500


@njit(cache=True, error_model="numpy")
def _splat_pass(x, y, tau, pol, u, v, tr, height, width, s1, st, touched, qs, fxs, fys):
    """Warp every event to ``tr`` (paper eq. 4) and splat weights and weighted timestamps into
    ``s1`` / ``st``; returns the number of touched cells listed in ``touched``.

    (a) one branch-free, vectorisable loop warps every event and keeps its cell (flat index of the
    top-left corner, or -1 where a corner is outside the image) and fractions in ``qs``, ``fxs``,
    ``fys`` (reused by the gradient pass); (b) the splat reads them: four straight-line corners for
    interior events with non-zero fractions and a branch-free touched list, the general
    bounds-checked loop otherwise.
    """
    n = x.shape[0]
    hw = height * width
    cap = touched.shape[0]
    # (a) warp (paper eq. 4) and cell of every event
    for i in range(n):
        dt = tr - tau[i]
        xw = x[i] + dt * u[i]
        yw = y[i] + dt * v[i]
        fx0 = np.floor(xw)
        fy0 = np.floor(yw)
        fxs[i] = xw - fx0
        fys[i] = yw - fy0
        x0 = int(fx0)
        y0 = int(fy0)
        inside = (x0 >= 0) & (x0 < width - 1) & (y0 >= 0) & (y0 < height - 1)
        qs[i] = pol[i] * hw + y0 * width + x0 if inside else -1
    # (b) splat weights and weighted timestamps
    nt = 0
    for i in range(n):
        fx = fxs[i]
        fy = fys[i]
        ti = tau[i]
        q = qs[i]
        if q >= 0 and fx >= _MIN_FRACTION and fy >= _MIN_FRACTION and nt + 4 <= cap:
            # all four corners inside, all four weights > 0 (1 - f >= 2**-53 since f < 1, and no product
            # underflows: see _MIN_FRACTION), and four free slots in ``touched`` for the branch-free writes below
            q2 = q + width
            gx = 1.0 - fx
            gy = 1.0 - fy
            w00 = gx * gy
            w10 = fx * gy
            w01 = gx * fy
            w11 = fx * fy
            a00 = s1[q]
            a10 = s1[q + 1]
            a01 = s1[q2]
            a11 = s1[q2 + 1]
            b00 = st[q]
            b10 = st[q + 1]
            b01 = st[q2]
            b11 = st[q2 + 1]
            s1[q] = a00 + w00
            s1[q + 1] = a10 + w10
            s1[q2] = a01 + w01
            s1[q2 + 1] = a11 + w11
            st[q] = b00 + w00 * ti
            st[q + 1] = b10 + w10 * ti
            st[q2] = b01 + w01 * ti
            st[q2 + 1] = b11 + w11 * ti
            # branch-free touched list: write the slot, keep it only for a cell's first weight
            touched[nt] = q
            nt += a00 == 0.0
            touched[nt] = q + 1
            nt += a10 == 0.0
            touched[nt] = q2
            nt += a01 == 0.0
            touched[nt] = q2 + 1
            nt += a11 == 0.0
        else:
            dt = tr - ti
            x0, y0, fx, fy = _cell(x[i] + dt * u[i], y[i] + dt * v[i])
            base = pol[i] * hw
            for c in range(4):
                q, w, _, _ = _corner(x0, y0, fx, fy, c, height, width)
                if q < 0 or w <= 0.0:
                    continue
                q += base
                if s1[q] == 0.0:
                    touched[nt] = q
                    nt += 1
                s1[q] += w
                st[q] += w * ti
    return nt


@njit(cache=True, error_model="numpy", nogil=True)
def _ts_loss_kernel(x, y, tau, pol, u, v, tau_refs, height, width, eps, normalize, want_grad,
                    s1, st, touched, gu, gv, losses, counts):
    """Fused timestamp loss (+ gradient). ``s1``/``st`` are zeroed workspaces of size 2*H*W and are
    left zeroed; ``touched`` has room for min(4N, 2HW) indices; ``gu``/``gv`` are overwritten.

    Per reference: (a, b) :func:`_splat_pass` warps and splats, keeping each event's cell and
    fractions; (c) per touched cell, T and the loss; (d) the gradient gather reuses the cells of (a);
    (e) the touched cells are cleared.
    Measured (30k events, 346 x 260, 2 refs, with gradient, one thread; benchmarks/bench_loss.py):
    real events 1.8 -> 0.8 ms, synthetic events spread over the image 3.0 -> 1.6 ms.
    """
    n = x.shape[0]
    hw = height * width
    if want_grad:
        for i in range(n):
            gu[i] = 0.0
            gv[i] = 0.0
    qs = np.empty(n, np.int64)
    fxs = np.empty(n)
    fys = np.empty(n)
    total = 0.0
    for r in range(tau_refs.shape[0]):
        tr = tau_refs[r]
        nt = _splat_pass(x, y, tau, pol, u, v, tr, height, width, s1, st, touched, qs, fxs, fys)
        # (c) per pixel: T, loss; keep (A, B) of dL/dw = A tau_i + B in the workspace
        lr = 0.0
        zs = 0.0
        if normalize == 2:  # soft count: Z = sum_q S1 / (S1 + eps), a differentiable cell count
            for k in range(nt):
                q = touched[k]
                den = s1[q] + eps
                tq = st[q] / den
                lr += tq * tq
                zs += s1[q] / den
        for k in range(nt):
            q = touched[k]
            den = s1[q] + eps
            tq = st[q] / den
            if normalize != 2:
                lr += tq * tq
            a = 2.0 * tq / den
            s1[q] = a
            # soft count: dZ/dS1 = eps / den^2, so B gains -(L / Z) dZ/dS1 (A and B are scaled by 1/Z below)
            st[q] = -a * tq - (lr / zs) * eps / (den * den) if normalize == 2 else -a * tq
        if normalize == 2:
            z = zs if zs > 0.0 else 1.0
        else:
            z = float(nt) if (normalize == 1 and nt > 0) else 1.0
        counts[r] = nt
        losses[r] = lr / z
        total += lr / z
        # (d) gather the gradient
        if want_grad:
            inv_z = 1.0 / z
            for i in range(n):
                ti = tau[i]
                dt = tr - ti
                q = qs[i]
                if q >= 0:
                    fx = fxs[i]
                    fy = fys[i]
                    q2 = q + width
                    g00 = s1[q] * ti + st[q]
                    g10 = s1[q + 1] * ti + st[q + 1]
                    g01 = s1[q2] * ti + st[q2]
                    g11 = s1[q2 + 1] * ti + st[q2 + 1]
                    gx = (g10 - g00) * (1.0 - fy) + (g11 - g01) * fy
                    gy = (g01 - g00) * (1.0 - fx) + (g11 - g10) * fx
                else:
                    x0, y0, fx, fy = _cell(x[i] + dt * u[i], y[i] + dt * v[i])
                    base = pol[i] * hw
                    gx = 0.0
                    gy = 0.0
                    for c in range(4):
                        q, _, dwx, dwy = _corner(x0, y0, fx, fy, c, height, width)
                        if q < 0:
                            continue
                        g = s1[base + q] * ti + st[base + q]
                        gx += g * dwx
                        gy += g * dwy
                gu[i] += gx * dt * inv_z
                gv[i] += gy * dt * inv_z
        # (e) leave the workspace zeroed
        for k in range(nt):
            q = touched[k]
            s1[q] = 0.0
            st[q] = 0.0
    return total


@njit(cache=True, error_model="numpy")
def _linear_field_loss_kernel(x, y, tau, pol, iu, wu, iv, wv, v_offset, theta, tau_refs, height, width, eps,
                              normalize, s1, st, touched, u, v, gu, gv, losses, counts, grad, want_grad=True):
    """The timestamp loss of a field linear in parameters ``theta`` (K,), with ``dL/dtheta``, in one call.

    Per event ``u_i = sum_j wu[i, j] theta[iu[i, j]]``, ``v_i = sum_j wv[i, j] theta[iv[i, j] + v_offset]``; the loss
    and ``dL/du, dL/dv`` are :func:`_ts_loss_kernel`'s (``u, v, gu, gv`` are (N,) scratch, overwritten);
    ``grad`` (K,) receives the chain rule ``sum_i wu[i, j] dL/du_i`` (+ the same for v) at ``iu[i, j]``.
    ``want_grad`` False: the loss only (the gradient pass and the chain rule skipped; ``grad`` untouched).
    """
    n = x.shape[0]
    ku = iu.shape[1]
    kv = iv.shape[1]
    # a patch grid's bilinear model (the same four patches and weights for u and v) is unrolled:
    # about 1.5x faster than the general loops on 30k events
    shared4 = ku == 4 and kv == 4 and iu is iv and wu is wv
    # one row of indices for every event (a global model: rotation, rigid motion at known depth): the
    # chain rule is then a dot product per parameter, accumulated in a register
    one_row = iu.shape[0] == 1 and iv.shape[0] == 1 and n != 1
    if one_row:
        for i in range(n):
            a = 0.0
            for j in range(ku):
                a += wu[i, j] * theta[iu[0, j]]
            b = 0.0
            for j in range(kv):
                b += wv[i, j] * theta[iv[0, j] + v_offset]
            u[i] = a
            v[i] = b
    elif shared4:
        for i in range(n):
            q0, q1, q2, q3 = iu[i, 0], iu[i, 1], iu[i, 2], iu[i, 3]
            w0, w1, w2, w3 = wu[i, 0], wu[i, 1], wu[i, 2], wu[i, 3]
            u[i] = w0 * theta[q0] + w1 * theta[q1] + w2 * theta[q2] + w3 * theta[q3]
            v[i] = (w0 * theta[q0 + v_offset] + w1 * theta[q1 + v_offset] + w2 * theta[q2 + v_offset]
                    + w3 * theta[q3 + v_offset])
    else:
        for i in range(n):
            a = 0.0
            for j in range(ku):
                a += wu[i, j] * theta[iu[i, j]]
            b = 0.0
            for j in range(kv):
                b += wv[i, j] * theta[iv[i, j] + v_offset]
            u[i] = a
            v[i] = b
    total = _ts_loss_kernel(x, y, tau, pol, u, v, tau_refs, height, width, eps, normalize, want_grad, s1, st,
                            touched, gu, gv, losses, counts)
    if not want_grad:
        return total
    for k in range(grad.shape[0]):
        grad[k] = 0.0
    if one_row:
        for j in range(ku):
            acc = 0.0
            for i in range(n):
                acc += wu[i, j] * gu[i]
            grad[iu[0, j]] += acc
        for j in range(kv):
            acc = 0.0
            for i in range(n):
                acc += wv[i, j] * gv[i]
            grad[iv[0, j] + v_offset] += acc
    elif shared4:
        for i in range(n):
            q0, q1, q2, q3 = iu[i, 0], iu[i, 1], iu[i, 2], iu[i, 3]
            w0, w1, w2, w3 = wu[i, 0], wu[i, 1], wu[i, 2], wu[i, 3]
            a = gu[i]
            b = gv[i]
            grad[q0] += w0 * a
            grad[q1] += w1 * a
            grad[q2] += w2 * a
            grad[q3] += w3 * a
            grad[q0 + v_offset] += w0 * b
            grad[q1 + v_offset] += w1 * b
            grad[q2 + v_offset] += w2 * b
            grad[q3 + v_offset] += w3 * b
    else:
        for i in range(n):
            g = gu[i]
            for j in range(ku):
                grad[iu[i, j]] += wu[i, j] * g
            g = gv[i]
            for j in range(kv):
                grad[iv[i, j] + v_offset] += wv[i, j] * g
    return total


@njit(cache=True)
def _ts_images_kernel(x, y, tau, pol, u, v, tau_ref, height, width, eps):
    hw = height * width
    s1 = np.zeros(2 * hw)
    st = np.zeros(2 * hw)
    for i in range(x.shape[0]):
        dt = tau_ref - tau[i]
        x0, y0, fx, fy = _cell(x[i] + dt * u[i], y[i] + dt * v[i])
        base = pol[i] * hw
        for c in range(4):
            q, w, _, _ = _corner(x0, y0, fx, fy, c, height, width)
            if q >= 0:
                s1[base + q] += w
                st[base + q] += w * tau[i]
    t = np.zeros(2 * hw)
    for q in range(2 * hw):  # cells without weight hold T = 0 (not 0 / 0 where eps is 0)
        if s1[q] > 0.0:
            t[q] = st[q] / (s1[q] + eps)
    return s1.reshape((2, height, width)), t.reshape((2, height, width))


@njit(cache=True)
def _splat_kernel(xw, yw, channel, weight, num_channels, height, width):
    hw = height * width
    img = np.zeros(num_channels * hw)
    for i in range(xw.shape[0]):
        x0, y0, fx, fy = _cell(xw[i], yw[i])
        base = channel[i] * hw
        for c in range(4):
            q, w, _, _ = _corner(x0, y0, fx, fy, c, height, width)
            if q >= 0:
                img[base + q] += w * weight[i]
    return img.reshape((num_channels, height, width))


@njit(cache=True)
def _splat_vjp_kernel(xw, yw, channel, weight, grad_img, height, width):
    n = xw.shape[0]
    hw = height * width
    gflat = grad_img.ravel()
    gx_out = np.zeros(n)
    gy_out = np.zeros(n)
    for i in range(n):
        x0, y0, fx, fy = _cell(xw[i], yw[i])
        base = channel[i] * hw
        gx = 0.0
        gy = 0.0
        for c in range(4):
            q, _, dwx, dwy = _corner(x0, y0, fx, fy, c, height, width)
            if q >= 0:
                gx += gflat[base + q] * dwx
                gy += gflat[base + q] * dwy
        gx_out[i] = gx * weight[i]
        gy_out[i] = gy * weight[i]
    return gx_out, gy_out


@njit(cache=True)
def _sample_kernel(image, xw, yw, channel, height, width):
    n = xw.shape[0]
    hw = height * width
    flat = image.ravel()
    out = np.zeros(n)
    for i in range(n):
        x0, y0, fx, fy = _cell(xw[i], yw[i])
        base = channel[i] * hw
        acc = 0.0
        for c in range(4):
            q, w, _, _ = _corner(x0, y0, fx, fy, c, height, width)
            if q >= 0:
                acc += w * flat[base + q]
        out[i] = acc
    return out


def _f64(a, name, n=None, finite=False):
    # (np.ascontiguousarray(a, dtype=np.float64) took a complex array with only numpy's ComplexWarning, its
    # imaginary part dropped, and bools as 0 / 1: a bool weight array, such as polarities p > 0, silently
    # dropped the False events where a weight of -1 was meant; a count of events is a float or int here)
    arr = np.ascontiguousarray(real_array(name, a))
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries, expected {n}")
    if finite and not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr))
        raise ValueError(f"{name} holds NaN/inf ({bad.size} of {arr.shape[0]} entries, the first at index {bad[0]})")
    return arr


#: How far outside [0, 1] a normalised event time may lie (one window's length either side): the validating
#: functions here refuse ``tau`` beyond it, times in seconds or microseconds given as it
TAU_SLACK = 1.0


def check_normalised_tau(tau: np.ndarray, name: str = "tau") -> None:
    """ValueError unless the finite values of the float64 ``tau`` lie within :data:`TAU_SLACK` of [0, 1]: the
    window's normalised time ``(t - t0) / (t1 - t0)`` (:func:`cmax.events.normalised_time`). Absolute times in
    seconds given as ``tau`` had warped every event off the image (a loss of 0 and a zero gradient: a perfect
    score), relative microseconds by a flow a million times the one given."""
    finite = tau[np.isfinite(tau)]  # (NaN / inf are each caller's own error)
    if not finite.size:
        return
    lo, hi = float(finite.min()), float(finite.max())
    if lo < -TAU_SLACK or hi > 1.0 + TAU_SLACK:
        raise ValueError(f"{name} holds values in [{lo:.6g}, {hi:.6g}]: it is the window's normalised time "
                         "(t - t0) / (t1 - t0), in [0, 1] (cmax.events.normalised_time), not times in seconds or "
                         f"microseconds (values more than {TAU_SLACK:g} window length outside [0, 1] are refused)")


def _channel_images(image, name: str) -> np.ndarray:
    """A (C, H, W) float64 contiguous copy of a (C, H, W) or (H, W) image with C, H, W >= 1."""
    img = np.ascontiguousarray(real_array(name, image))
    if img.ndim == 2:
        img = img[None]
    if img.ndim != 3 or min(img.shape) < 1:
        raise ValueError(f"{name} must be (C, H, W) or (H, W) with every size >= 1, got shape {np.shape(image)}")
    return img


def _channels(pol, n, name="pol", num_channels=2):
    raw = np.asarray(pol)
    fractional = raw.dtype.kind == "f" and not np.all(np.isfinite(raw) & (raw == np.round(raw)))
    if raw.dtype.kind not in "biuf" or fractional:
        raise ValueError(f"{name} must hold integer channel indices, got {raw.dtype} values"
                         + (" (use polarity_channel(p) for p in {-1, +1})" if name == "pol" else ""))
    c = np.ascontiguousarray(raw, dtype=np.int64)
    if c.ndim != 1 or c.shape[0] != n:
        raise ValueError(f"{name} must be 1-D with {n} entries, got shape {c.shape}")
    if n and (c.min() < 0 or c.max() >= num_channels):
        raise ValueError(f"{name} must hold channel indices in [0, {num_channels}), got "
                         f"[{c.min()}, {c.max()}] (use polarity_channel(p) for p in {{-1, +1}})")
    return c


def polarity_channel(p) -> np.ndarray:
    """Channel index per event: 0 for p > 0, 1 for p <= 0."""
    return (np.asarray(p) <= 0).astype(np.int64)


__all__.append("polarity_channel")


def warp(x, y, tau, u, v, tau_ref: float):
    """Warped coordinates ``x + (tau_ref - tau) u, y + (tau_ref - tau) v`` (paper eq. 4), float64, of 1-D
    ``x, y, tau, u, v`` of one length: a flow per event, none broadcast against the events (a length-1 flow
    would get a gradient per event)."""
    if np.ndim(x) != 1:
        raise ValueError(f"x must be 1-D (one entry per event), got shape {np.shape(x)}")
    n = np.shape(x)[0]
    for name, a in (("y", y), ("tau", tau), ("u", u), ("v", v)):
        if np.shape(a) != (n,):
            raise ValueError(f"{name} must be 1-D with one entry per event ({n}, as x), got shape {np.shape(a)}")
    # (float(tau_ref) read the string "0.0" as a time and True as 1)
    dt = _number(tau_ref, "tau_ref") - real_array("tau", tau)
    return (real_array("x", x) + dt * real_array("u", u), real_array("y", y) + dt * real_array("v", v))


def splat(xw, yw, shape: tuple[int, int], channel=None, weight=None, num_channels: int = 1) -> np.ndarray:
    """Bilinear splat of points into (num_channels, H, W) float64 (the image of warped events).

    ``channel`` (int per point, default 0) picks the image; ``weight`` (default 1) scales each point.
    NaN or inf points or weights raise ValueError (as do the other kernels' here).
    """
    size = _sensor_size(shape, "shape")
    if size is None:  # (was "cannot unpack non-iterable NoneType object")
        raise ValueError("shape must be (height, width), two positive integers, got None")
    h, w = size
    if isinstance(num_channels, bool) or not isinstance(num_channels, (int, np.integer)) or num_channels < 1:
        raise ValueError(f"num_channels must be an integer >= 1, got {num_channels!r}")
    xw = _f64(xw, "xw", finite=True)
    n = xw.shape[0]
    yw = _f64(yw, "yw", n, finite=True)
    ch = np.zeros(n, np.int64) if channel is None else _channels(channel, n, "channel", num_channels)
    wt = np.ones(n) if weight is None else _f64(weight, "weight", n, finite=True)
    return _splat_kernel(xw, yw, ch, wt, int(num_channels), h, w)


def sample(image: np.ndarray, xw, yw, channel=None) -> np.ndarray:
    """Bilinear sample of a (C, H, W) (or (H, W)) image at points, zero outside (the adjoint of splat).

    ``sum_q k_b(q_x - xw) k_b(q_y - yw) image[channel, q]`` per point, float64 (N,).
    """
    img = _channel_images(image, "image")
    xw = _f64(xw, "xw", finite=True)
    n = xw.shape[0]
    yw = _f64(yw, "yw", n, finite=True)
    ch = np.zeros(n, np.int64) if channel is None else _channels(channel, n, "channel", img.shape[0])
    return _sample_kernel(img, xw, yw, ch, int(img.shape[1]), int(img.shape[2]))


def splat_vjp(xw, yw, grad_image: np.ndarray, channel=None, weight=None):
    """Vector-Jacobian product of :func:`splat`: given dL/dImage (C, H, W), return (dL/dxw, dL/dyw)."""
    g = _channel_images(grad_image, "grad_image")
    xw = _f64(xw, "xw", finite=True)
    n = xw.shape[0]
    yw = _f64(yw, "yw", n, finite=True)
    ch = np.zeros(n, np.int64) if channel is None else _channels(channel, n, "channel", g.shape[0])
    wt = np.ones(n) if weight is None else _f64(weight, "weight", n, finite=True)
    return _splat_vjp_kernel(xw, yw, ch, wt, g, int(g.shape[1]), int(g.shape[2]))


def timestamp_images(x, y, tau, pol, u, v, tau_ref: float, shape: tuple[int, int], eps: float = 1e-9):
    """(S1, T): per-polarity weight images and average-timestamp images, each (2, H, W) float64 (T is 0 in
    cells without weight). NaN or inf events, flows or ``tau_ref`` raise ValueError (as in
    :func:`timestamp_loss`)."""
    # (a NaN event, flow or reference time was dropped without a word: a warped position of NaN lands in no
    # cell, so a NaN tau_ref gave two empty images)
    x = _f64(x, "x", finite=True)
    n = x.shape[0]
    shape = _sensor_size(shape, "shape")  # (its own check took (True, 80) as a 1-row image)
    if shape is None:
        raise ValueError("shape must be (height, width), two positive integers, got None")
    eps = _number(eps, "eps")  # (a string was numpy's bare isfinite TypeError, True an eps of 1)
    if not (np.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be a finite number >= 0 (the denominator offset of T), got {eps}")
    tau_ref = _number(tau_ref, "tau_ref")
    if not np.isfinite(tau_ref):
        raise ValueError(f"tau_ref must be a finite reference time, got {tau_ref}")
    tau = _f64(tau, "tau", n, finite=True)
    check_normalised_tau(tau)
    return _ts_images_kernel(x, _f64(y, "y", n, finite=True), tau, _channels(pol, n),
                             _f64(u, "u", n, finite=True), _f64(v, "v", n, finite=True), tau_ref, int(shape[0]),
                             int(shape[1]), float(eps))


NORMALIZE_MODES = ("none", "touched", "soft")
"""Normalisations of the timestamp loss (see the module docstring); index = the kernels' mode number."""


def normalize_mode(normalize) -> str:
    """The name in :data:`NORMALIZE_MODES` of a ``normalize`` argument (bools: False -> "none", True ->
    "touched"); ValueError for anything else."""
    if isinstance(normalize, (bool, np.bool_)):
        return "touched" if normalize else "none"
    if isinstance(normalize, str) and normalize in NORMALIZE_MODES:
        return normalize
    raise ValueError(f"normalize must be True, False or one of {NORMALIZE_MODES}, got {normalize!r}")


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether ``a`` and ``b`` share memory (the exact test only where their bounds overlap)."""
    return bool(np.may_share_memory(a, b) and np.shares_memory(a, b))


_CHECKED_KEPT = 4  # index and channel arrays remembered as checked, per loss


class TimestampLoss:
    """The timestamp loss on a fixed image size, with a reusable workspace (not thread-safe).

    Args:
        shape: (height, width) of the image the events are splatted into.
        tau_refs: reference times in normalised window time (default: start and end, eq. 8).
        eps: added to the weight sum in T's denominator (T = St / (S1 + eps)).
        normalize: ``False`` / ``"none"``: the plain sum; ``True`` / ``"touched"``: each reference's sum
            divided by the number of cells that received weight; ``"soft"``: divided by the soft cell
            count ``sum_q S1 / (S1 + eps)`` (see the module docstring).
    """

    def __init__(self, shape: tuple[int, int], tau_refs=(0.0, 1.0), eps: float = 1e-9,
                 normalize: bool | str = True) -> None:
        size = _image_shape(shape)
        if size is None:  # (a float such as 6.7 was truncated, a third entry ignored)
            raise ValueError(f"image shape must be positive: two whole numbers (height, width), got {shape!r}")
        self.height, self.width = size
        self.tau_refs = np.ascontiguousarray(real_array("tau_refs", tau_refs)).ravel()
        if self.tau_refs.size == 0:
            raise ValueError("at least one reference time is needed")
        if not np.all(np.isfinite(self.tau_refs)):
            raise ValueError(f"tau_refs must be finite, got {self.tau_refs.tolist()}")
        eps = _number(eps, "eps")  # (a string was a bare comparison TypeError, True an eps of 1)
        if not (eps >= 0 and np.isfinite(eps)):
            raise ValueError(f"eps must be a finite number >= 0, got {eps}")
        self.eps = float(eps)
        self.normalize = normalize_mode(normalize)
        self._mode = NORMALIZE_MODES.index(self.normalize)
        size = 2 * self.height * self.width
        self._s1 = np.zeros(size)
        self._st = np.zeros(size)
        self._touched = np.zeros(min(size, 4096), dtype=np.int64)
        self.last_losses = np.zeros(self.tau_refs.size)
        self.last_counts = np.zeros(self.tau_refs.size, dtype=np.int64)
        self._pol_checked: list = []  # the arrays last checked (a loss shared by a stereo pair's windows
        self._idx_checked: list = []  # alternates between theirs), by identity

    def _check(self, x, y, tau, pol, u, v, out=None) -> int:
        """The events' count, after the checks that keep the kernel inside its buffers: one length for
        every array (and ``out``) and channel indices in {0, 1}. The channel check is made once per ``pol``
        array object (a solver passes the same one at every evaluation; the last few are remembered; do not
        change them in place)."""
        if not (isinstance(x, np.ndarray) and x.ndim == 1):  # (a 2-D x passed the length check below)
            raise ValueError(f"x must be a 1-D numpy array, got {type(x).__name__} of shape {np.shape(x)}")
        n = x.shape[0]
        if not all(isinstance(a, np.ndarray) and a.ndim == 1 and a.shape[0] == n for a in (y, tau, pol, u, v)):
            raise ValueError(f"x, y, tau, pol, u, v must be 1-D arrays of one length ({n} for x), got "
                             + ", ".join(str(getattr(a, "shape", None)) for a in (y, tau, pol, u, v)))
        # (a complex, object, big-endian or float16 one: a numba TypingError or NotImplementedError)
        if not all(a.dtype.kind in "fiu" and a.dtype.isnative and a.dtype != np.float16 for a in (x, y, tau, u, v)):
            raise TypeError("x, y, tau, u, v must be real numbers in native byte order (float64), got dtypes "
                            + ", ".join(a.dtype.str for a in (x, y, tau, u, v)))
        if out is not None and not all(isinstance(a, np.ndarray) and a.shape == (n,) and a.dtype == np.float64
                                       and a.flags.c_contiguous and a.flags.writeable for a in out):
            raise ValueError(f"out must be two writable, contiguous float64 ({n},) arrays")
        if out is not None and (_overlap(out[0], out[1]) or any(_overlap(g, a) for g in out
                                                                  for a in (x, y, tau, pol, u, v))):
            # (the kernel zeroes the gradient before it warps: out=(u, v) gave the loss of a flow zeroed part-way
            # through, and out=(g, g) the sum dL/du + dL/dv as both)
            raise ValueError("out must be two arrays of their own: they share memory with each other or with "
                             "x, y, tau, pol, u, v")
        if not any(pol is seen for seen in self._pol_checked):
            if pol.dtype != np.int64:
                raise TypeError(f"pol must be int64 channel indices (polarity_channel(p)), got {pol.dtype}")
            if n and (pol.min() < 0 or pol.max() > 1):
                raise ValueError(f"pol must hold channel indices 0 or 1, got [{pol.min()}, {pol.max()}]")
            self._pol_checked = [pol, *self._pol_checked[:_CHECKED_KEPT - 1]]
        return n

    def _check_linear_field(self, x, y, tau, pol, iu, wu, iv, wv, k: int, v_offset: int) -> int:
        """:meth:`_check` for :meth:`linear_field`, and the index and weight arrays' shapes (indices of N
        rows or of one, the same for ``iu`` and ``iv``; weights of N) and range: ``iu`` in [0, K),
        ``iv + v_offset`` in [0, K). The range is checked once per pair of index arrays and K (a solver passes
        the same ones at every evaluation; as with ``pol``, do not change them in place)."""
        n = self._check(x, y, tau, pol, x, x)
        for name, idx, wts in (("u", iu, wu), ("v", iv, wv)):
            if not (getattr(idx, "ndim", 0) == 2 and idx.shape[0] in (n, 1)
                    and getattr(wts, "shape", None) == (n, idx.shape[1])):
                raise ValueError(f"i{name} must be (N, K{name}) or (1, K{name}) and w{name} (N, K{name}) with N = {n}, "
                                 f"got {getattr(idx, 'shape', None)}, {getattr(wts, 'shape', None)}")
            if idx.dtype != np.int64 or wts.dtype != np.float64:
                raise TypeError(f"i{name} must be int64 and w{name} float64, got {idx.dtype}, {wts.dtype}")
        if iu.shape[0] != iv.shape[0]:  # the kernel reads both by the event's row unless both have one
            raise ValueError(f"iu and iv must both have one row per event or both one row for every event, got "
                             f"{iu.shape[0]} and {iv.shape[0]} rows (N = {n})")
        if not any(c[0] is iu and c[1] is iv and c[2:] == (k, v_offset) for c in self._idx_checked):
            for name, idx, off in (("iu", iu, 0), ("iv + v_offset", iv, v_offset)):
                if idx.size and (idx.min() + off < 0 or idx.max() + off >= k):
                    raise ValueError(f"{name} must index theta's {k} entries, got [{idx.min() + off}, "
                                     f"{idx.max() + off}]")
            self._idx_checked = [(iu, iv, k, v_offset), *self._idx_checked[:_CHECKED_KEPT - 1]]
        return n

    @property
    def last_touched(self) -> float:
        """Mean number of cells that received weight per reference, at the last call."""
        return float(self.last_counts.mean())

    def _prepare(self, n: int) -> None:
        need = min(4 * n, self._s1.size)
        if self._touched.size < need:
            self._touched = np.zeros(need, dtype=np.int64)

    def __call__(self, x, y, tau, pol, u, v, grad: bool = True, out=None):
        """Loss and, when ``grad``, its gradient (dL/du, dL/dv) per event (float64 arrays).

        ``x, y, tau, u, v`` are float64 and ``pol`` int64 (0/1) 1-D arrays of one length (lengths and
        channels are checked, not values; use :func:`timestamp_loss` for validated, converting input).
        ``out``: with ``grad``, two contiguous float64 (N,) arrays the gradient is written to and returned
        as, instead of new ones (sharing memory with neither each other nor the inputs).
        """
        n = self._check(x, y, tau, pol, u, v, out if grad else None)
        self._prepare(n)
        if grad and out is not None:
            gu, gv = out
        else:
            gu = np.empty(n) if grad else np.empty(0)
            gv = np.empty(n) if grad else np.empty(0)
        loss = _ts_loss_kernel(x, y, tau, pol, u, v, self.tau_refs, self.height, self.width, self.eps,
                               self._mode, grad, self._s1, self._st, self._touched, gu, gv,
                               self.last_losses, self.last_counts)
        return (loss, gu, gv) if grad else loss

    def zero_flow(self, x, y, tau, pol) -> float:
        """``self(x, y, tau, pol, 0, 0, grad=False)`` in one splat pass: at zero flow the warp is the identity
        at every reference time, so every reference has the same images, loss and touched cells. The
        result, ``last_losses`` and ``last_counts`` are bit-identical to that call's (the total is summed
        in the same order), at 1 / len(tau_refs) of its cost."""
        n = self._check(x, y, tau, pol, x, x)
        self._prepare(n)
        zero = np.zeros(n)
        one, count = np.zeros(1), np.zeros(1, dtype=np.int64)
        _ts_loss_kernel(x, y, tau, pol, zero, zero, self.tau_refs[:1], self.height, self.width, self.eps,
                        self._mode, False, self._s1, self._st, self._touched, np.empty(0), np.empty(0), one, count)
        self.last_losses[:] = one[0]
        self.last_counts[:] = count[0]
        total = 0.0
        for value in self.last_losses:  # the kernel's accumulation over references
            total += float(value)
        return total

    def linear_field(self, x, y, tau, pol, iu, wu, iv, wv, theta, v_offset: int = 0, grad: bool = True):
        """Loss and ``dL/dtheta`` (K,) of the per-event flow ``u_i = sum_j wu[i, j] theta[iu[i, j]]``,
        ``v_i = sum_j wv[i, j] theta[iv[i, j] + v_offset]`` (a motion model linear in its parameters: a
        patch grid, a rotation), fused into one kernel call: the same loss and gradient as
        :meth:`__call__` on that flow followed by the chain rule.

        ``x, y, tau`` float64 (N,), ``pol`` int64 (N,); ``iu, iv`` int64 (N, Ku), (N, Kv) indices into
        ``theta``, or (1, Ku), (1, Kv): one row for every event (a global model: faster);
        ``wu, wv`` float64 (N, Ku), (N, Kv); ``theta`` float64 (K,) (lengths, shapes, channels and the
        indices' range are checked; the last two once per array object, see :meth:`_check_linear_field`). A patch grid
        passes the same (idx, wts) for u and v with ``v_offset`` = the number of patches. ``grad`` False:
        the loss alone (the same value, without the gradient pass: about 0.75 of the cost on 7,500
        events spread over a 442 x 356 canvas).
        """
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        if theta.ndim != 1:
            raise ValueError(f"theta must be 1-D, got shape {theta.shape}")
        n = self._check_linear_field(x, y, tau, pol, iu, wu, iv, wv, theta.shape[0], int(v_offset))
        self._prepare(n)
        out = np.empty(theta.shape[0])
        u, v = np.empty(n), np.empty(n)
        gu, gv = (np.empty(n), np.empty(n)) if grad else (np.empty(0), np.empty(0))
        loss = _linear_field_loss_kernel(x, y, tau, pol, iu, wu, iv, wv, int(v_offset), theta, self.tau_refs,
                                         self.height, self.width, self.eps, self._mode, self._s1, self._st,
                                         self._touched, u, v, gu, gv, self.last_losses, self.last_counts, out,
                                         bool(grad))
        return (loss, out) if grad else loss


def timestamp_loss(x, y, tau, pol, u, v, shape: tuple[int, int], tau_refs=(0.0, 1.0), eps: float = 1e-9,
                   normalize: bool | str = True, grad: bool = True):
    """The timestamp loss (paper eqs. 5-8) of one window, with its exact gradient.

    Args:
        x, y: (N,) pixel coordinates. tau: (N,) normalised time in [0, 1] (values more than
            :data:`TAU_SLACK` outside it are refused: times in seconds or microseconds). pol: (N,) channel 0/1
            (see :func:`polarity_channel`). u, v: (N,) flow in pixels per window.
        shape: (height, width). tau_refs: reference times (default start and end of the window).
        eps: denominator offset of T. normalize: ``True`` / ``"touched"``: divide by the number of cells
            with events; ``False`` / ``"none"``: the plain sum; ``"soft"``: divide by the soft cell count.
        grad: also return the gradient.

    Returns:
        ``loss`` or ``(loss, dL/du, dL/dv)``.
    """
    x = _f64(x, "x")
    n = x.shape[0]
    y, tau, u, v = (_f64(a, name, n) for a, name in ((y, "y"), (tau, "tau"), (u, "u"), (v, "v")))
    for name, arr in (("x", x), ("y", y), ("tau", tau), ("u", u), ("v", v)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} holds NaN/inf")
    check_normalised_tau(tau)
    return TimestampLoss(shape, tau_refs, eps, normalize)(x, y, tau, _channels(pol, n), u, v, grad)
