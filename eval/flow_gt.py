"""Ground-truth flow for an arbitrary window by EV-FlowNet's propagation of MVSEC's ``flow_dist``.

MVSEC stores GT flow as the pixel displacement from ``gt_ts[i]`` to ``gt_ts[i+1]`` (about 20 Hz).
For a window ``[t0, t1]`` (MVSEC.md section 4):

1. ``k = searchsorted(gt_ts, t0, side='right') - 1`` and ``gt_dt = gt_ts[k+1] - gt_ts[k]``.
2. If ``gt_dt > t1 - t0`` (strictly): the answer is ``flow_dist[k] * (t1 - t0) / gt_dt`` (no masking;
   note it uses interval k even when the window runs past ``gt_ts[k+1]``, as EV-FlowNet does).
3. Otherwise every pixel centre is moved through the flow fields: a partial first step with
   ``flow_dist[k]`` scaled by ``(gt_ts[k+1] - t0) / gt_dt``, whole steps while ``gt_ts[j+1] < t1``, and a
   partial last step with ``flow_dist[j]`` scaled by ``(t1 - gt_ts[j]) / (gt_ts[j+1] - gt_ts[j])``.
   At each step the flow is sampled at the current (float32) positions by nearest-neighbour lookup
   (round half to even, as ``cv2.remap(INTER_NEAREST)``), outside the image it reads 0. A pixel whose
   sampled x-flow was ever exactly 0 gets its x displacement set to 0, likewise for y (EV-FlowNet's
   per-component masks). The result is the final position minus the start position.

The returned ``valid_mask`` marks pixels that are tracked throughout: the sampled flow vector was never
(0, 0) (no GT, or the position left the image). Wherever it is False EV-FlowNet's flow is (0, 0) anyway,
so the ``norm(gt) > 0`` rule of the evaluation protocols excludes those pixels too.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cmax.events import EventsError, _time_bound
from eval._checks import real_array

__all__ = ["FlowGTError", "propagate_flow_gt", "sample_nearest"]


class FlowGTError(ValueError):
    """A window that the GT flow cannot serve (outside its time range, empty, ...)."""


def sample_nearest(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``field[round(y), round(x)]`` with 0 outside the image (``cv2.remap`` INTER_NEAREST, constant border).

    Args:
        field: (H, W) values; x, y: positions in pixels (any shape, same shape).
    Returns:
        Sampled values, same shape as x, dtype of ``field``.
    """
    # (complex positions were rounded and cast to pixel indices with only numpy's ComplexWarning)
    field = np.asarray(field)
    x, y = real_array("x", x, FlowGTError, dtype=None), real_array("y", y, FlowGTError, dtype=None)
    if field.ndim != 2:  # (a bare unpacking ValueError; a list an AttributeError)
        raise FlowGTError(f"field: expected shape (H, W), got {field.shape}")
    if x.shape != y.shape:  # (numpy's bare broadcast error, or an IndexError of the boolean mask)
        raise FlowGTError(f"x {x.shape} and y {y.shape} must have the same shape")
    h, w = field.shape
    xi = np.rint(x)
    yi = np.rint(y)
    inside = np.isfinite(xi) & np.isfinite(yi) & (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
    out = np.zeros(x.shape, dtype=field.dtype)
    out[inside] = field[yi[inside].astype(np.intp), xi[inside].astype(np.intp)]
    return out


def _flow(get_flow: Callable[[int], np.ndarray], i: int, shape: tuple[int, int] | None) -> np.ndarray:
    f = real_array(f"GT flow frame {i}", get_flow(i), FlowGTError)
    if f.ndim != 3 or f.shape[0] != 2:
        raise FlowGTError(f"GT flow frame {i}: expected shape (2, H, W), got {f.shape}")
    if shape is not None and f.shape[1:] != shape:
        raise FlowGTError(f"GT flow frame {i}: resolution {f.shape[1:]} differs from earlier frames' {shape}")
    return f


def propagate_flow_gt(flow_dist_ts, get_flow: Callable[[int], np.ndarray], t0_s: float,
                      t1_s: float) -> tuple[np.ndarray, np.ndarray]:
    """GT displacement over ``[t0_s, t1_s]`` by EV-FlowNet's propagation (see the module docstring).

    Args:
        flow_dist_ts: (F,) GT timestamps in seconds, strictly increasing.
        get_flow: ``get_flow(i)`` -> (2, H, W) displacement in pixels from ``flow_dist_ts[i]`` to
            ``flow_dist_ts[i+1]`` (for example :meth:`eval.mvsec_gt.MvsecGT.flow_dist`), for ``i`` up to F - 1:
            the last frame, as MVSEC's files hold one per stamp, is read only by the window
            ``[flow_dist_ts[-2], flow_dist_ts[-1]]``, for its masks (its step has zero length).
        t0_s, t1_s: window in seconds, ``t1_s > t0_s``.
    Returns:
        flow_px: (2, H, W) float64 displacement in pixels over the window (0 where no GT).
        valid_mask: (H, W) bool, pixels tracked through every step (see the module docstring).
    Raises:
        FlowGTError: for an empty/inverted window or one the GT does not cover
            (``t0 < gt_ts[0]``, ``t0 >= gt_ts[-1]``, or a chained window with ``t1 > gt_ts[-1]``).
    """
    ts = real_array("flow_dist_ts", flow_dist_ts, FlowGTError)
    try:  # (a float32 bound at an absolute clock is a multiple of 128 s: the GT of another span, silently)
        t0, t1 = _time_bound(t0_s, "t0_s"), _time_bound(t1_s, "t1_s")
    except EventsError as exc:
        raise FlowGTError(str(exc)) from None
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise FlowGTError(f"need at least two GT timestamps, got shape {ts.shape}")
    if not np.all(np.isfinite(ts)):  # (NaN passed the order check below: a window served by the wrong interval)
        raise FlowGTError(f"flow_dist_ts: holds {int(np.sum(~np.isfinite(ts)))} NaN/inf timestamp(s)")
    if np.any(np.diff(ts) <= 0):
        raise FlowGTError("GT timestamps must be strictly increasing")
    if not (np.isfinite(t0) and np.isfinite(t1)) or not t1 > t0:
        raise FlowGTError(f"window [{t0}, {t1}] must be finite with t1 > t0")
    if t0 < ts[0] or t0 >= ts[-1]:
        raise FlowGTError(f"window start {t0!r} is outside the GT time range [{ts[0]!r}, {ts[-1]!r})")
    k = int(np.searchsorted(ts, t0, side="right")) - 1
    gt_dt = ts[k + 1] - ts[k]
    dt = t1 - t0
    if gt_dt > dt:
        f = _flow(get_flow, k, None)
        flow = f * (dt / gt_dt)
        return flow, (f[0] != 0) | (f[1] != 0)
    if t1 > ts[-1]:
        raise FlowGTError(f"window end {t1!r} is after the last GT timestamp {ts[-1]!r}")

    f = _flow(get_flow, k, None)
    shape = f.shape[1:]
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w]
    x0 = xs.astype(np.float32)
    y0 = ys.astype(np.float32)
    x = x0.copy()
    y = y0.copy()
    x_mask = np.ones(shape, dtype=bool)
    y_mask = np.ones(shape, dtype=bool)
    valid = np.ones(shape, dtype=bool)

    def step(flow_field: np.ndarray, scale: float) -> None:
        fx = sample_nearest(flow_field[0], x, y)
        fy = sample_nearest(flow_field[1], x, y)
        x_mask[fx == 0] = False
        y_mask[fy == 0] = False
        valid[(fx == 0) & (fy == 0)] = False
        # In-place float32 accumulation, as EV-FlowNet's float32 index arrays.
        x[...] = x + fx * scale
        y[...] = y + fy * scale

    step(f, (ts[k + 1] - t0) / gt_dt)
    j = k + 1
    while j + 1 < ts.shape[0] and ts[j + 1] < t1:
        step(_flow(get_flow, j, shape), 1.0)
        j += 1
    # j + 1 is past the last stamp only for the window [gt_ts[-2], gt_ts[-1]] (t1 <= gt_ts[-1] above): its last
    # step is the zero-length one every window of exactly one GT interval takes, on flow frame j (the files hold
    # a flow frame per stamp), weight 0. (EV-FlowNet indexes past the end there; this raised, and the window
    # the GT covers was left out as outside_gt.)
    step(_flow(get_flow, j, shape), 0.0 if j + 1 >= ts.shape[0] else (t1 - ts[j]) / (ts[j + 1] - ts[j]))
    dx = (x - x0).astype(np.float64)
    dy = (y - y0).astype(np.float64)
    dx[~x_mask] = 0.0
    dy[~y_mask] = 0.0
    return np.stack([dx, dy]), valid
