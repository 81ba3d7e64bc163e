"""Flow, depth and egomotion metrics for MVSEC-style evaluation (MVSEC.md sections 4 and 5).

Flow (per window): endpoint error ``EE = |pred - gt|`` in pixels over the pixels a
:class:`eval.protocols.FlowProtocol` keeps; AEE = mean EE, "% outlier" per the protocol. A sequence
figure is the mean over windows of the per-window figures (windows without pixels are skipped and
counted).

Depth (per frame): mean ``|gt - pred|`` in metres over pixels with finite ``0 < gt < threshold`` and at
least one event, for thresholds 10/20/30 m; a sequence figure is the mean over frames.

Egomotion: relative pose over a window ``T = inv(T_w_c(t0)) T_w_c(t1)``;
ARPE = mean angle between predicted and GT translation directions, degrees;
ARRE = mean ``||logm(R_pred^T R_gt)||`` in radians, where the norm is either ``"angle"`` (the rotation
angle theta = |vee(logm R)|, the default) or ``"frobenius"`` (the matrix Frobenius norm of logm R,
which equals sqrt(2) theta).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from cmax.events import EventsError, _number, _time_bound, _whole_size
from cmax.se3 import rotation_defects
from eval._checks import real_array
from eval.protocols import FlowProtocol, get_protocol

__all__ = [
    "MetricsError",
    "aggregate_depth_errors",
    "aggregate_flow_errors",
    "arpe_deg",
    "arre_rad",
    "depth_errors",
    "direction_errors_deg",
    "endpoint_error",
    "event_count_image",
    "event_mask_image",
    "flow_error",
    "flow_eval_mask",
    "pose_at",
    "relative_pose",
    "rotation_angle_rad",
    "rotation_errors_rad",
]


class MetricsError(ValueError):
    """Inputs a metric cannot be computed on (shapes, NaN predictions, degenerate vectors)."""


# ------------------------------------------------------------------------------------------- flow

def _flow_array(name: str, a) -> np.ndarray:
    a = real_array(name, a, MetricsError)  # (complex: the imaginary part dropped, bool: 0 / 1 px)
    if a.ndim != 3 or a.shape[0] != 2:
        raise MetricsError(f"{name}: expected flow of shape (2, H, W), got {a.shape}")
    return a


def endpoint_error(pred_px, gt_px) -> np.ndarray:
    """(H, W) endpoint error ``sqrt((u - u_gt)^2 + (v - v_gt)^2)`` in pixels of two (2, H, W) flows."""
    pred = _flow_array("pred_px", pred_px)
    gt = _flow_array("gt_px", gt_px)
    if pred.shape != gt.shape:
        raise MetricsError(f"prediction {pred.shape} and GT {gt.shape} have different shapes")
    return np.sqrt((pred[0] - gt[0]) ** 2 + (pred[1] - gt[1]) ** 2)


def event_count_image(x, y, sensor_size: tuple[int, int]) -> np.ndarray:
    """(H, W) int64 number of events per pixel; coordinates are rounded to the nearest pixel and events
    outside the sensor are ignored."""
    size = _whole_size(sensor_size)  # (int() truncated (2.7, 3.2) and (2, 3, 4), and read ("26", "34"), True as 1)
    if size is None:
        raise MetricsError(f"sensor_size must be positive whole numbers (height, width), got {sensor_size!r}")
    h, w = size
    xf, yf = real_array("x", x, MetricsError), real_array("y", y, MetricsError)
    if xf.ndim != 1 or xf.shape != yf.shape:
        raise MetricsError(f"x and y must be 1-D arrays of one length, got {xf.shape} and {yf.shape}")
    with np.errstate(invalid="ignore"):  # (NaN coordinates fall outside the sensor, as they are ignored)
        xi = np.rint(np.nan_to_num(xf, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
        yi = np.rint(np.nan_to_num(yf, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
    keep = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    return np.bincount(yi[keep] * w + xi[keep], minlength=h * w).reshape(h, w)


def event_mask_image(event_count, mode: str) -> np.ndarray:
    """(H, W) bool event mask: "any" (count > 0), "uint8" (EV-FlowNet's ``uint8(count * 255 / max) > 0``)
    or "none" (all True)."""
    count = real_array("event_count", event_count, MetricsError, allow_bool=True)  # (a bool image: events or not)
    if count.ndim != 2:
        raise MetricsError(f"event count image must be (H, W), got {count.shape}")
    if np.any(~np.isfinite(count)) or np.any(count < 0):
        raise MetricsError("event count image must be finite and non-negative")
    if mode == "any":
        return count > 0
    if mode == "none":
        return np.ones(count.shape, dtype=bool)
    if mode == "uint8":
        peak = count.max() if count.size else 0.0
        if peak <= 0:
            return np.zeros(count.shape, dtype=bool)
        return (count * 255.0 / peak).astype(np.uint8) > 0
    raise MetricsError(f"unknown event mask mode {mode!r}")


def _protocol(protocol) -> FlowProtocol:
    """``protocol`` as a :class:`FlowProtocol`: one, or the name of a preset (``"standard"``, ``"evflownet"``, as
    ``eval.evaluate.evaluate_flow`` and ``cmax evaluate --protocol`` take it), else a TypeError (a name reached
    an attribute of the protocol: a bare "'str' object has no attribute 'valid_gt'")."""
    if isinstance(protocol, FlowProtocol):
        return protocol
    if isinstance(protocol, str):
        return get_protocol(protocol)
    raise TypeError(f"protocol must be an eval.protocols.FlowProtocol or the name of one (\"standard\", "
                    f"\"evflownet\"), got {type(protocol).__name__}")


def flow_eval_mask(gt_px, event_count_image, protocol: FlowProtocol | str, outdoor: bool,
                   gt_valid=None) -> np.ndarray:
    """(H, W) bool mask of the pixels a protocol evaluates: region (crop, hood) & valid GT & events
    (& ``gt_valid`` when ``protocol.use_gt_valid_mask`` and it is given). ``protocol``: a
    :class:`~eval.protocols.FlowProtocol` or a preset's name (:func:`eval.protocols.get_protocol`)."""
    protocol = _protocol(protocol)
    gt = _flow_array("gt_px", gt_px)
    h, w = gt.shape[1:]
    count = real_array("event_count_image", event_count_image, MetricsError, allow_bool=True)
    if count.shape != (h, w):
        raise MetricsError(f"event count image {count.shape} does not match the flow's {(h, w)}")
    finite = np.isfinite(gt[0]) & np.isfinite(gt[1])
    with np.errstate(invalid="ignore"):
        if protocol.valid_gt == "norm":
            valid = finite & (np.hypot(gt[0], gt[1]) > 0)
        else:
            valid = finite & (gt[0] != 0) & (gt[1] != 0)
    if protocol.event_mask == "uint8" and protocol.crop is not None:
        # EV-FlowNet's count image is its network input, the crop: its peak is the crop's, not the frame's
        count = np.where(protocol.region_mask((h, w), False), count, 0)
    mask = protocol.region_mask((h, w), outdoor) & valid & event_mask_image(count, protocol.event_mask)
    if protocol.use_gt_valid_mask and gt_valid is not None:
        gv = np.asarray(gt_valid)
        if gv.shape != (h, w):
            raise MetricsError(f"gt_valid mask {gv.shape} does not match the flow's {(h, w)}")
        if gv.dtype != np.bool_:  # (bool() of "False" or NaN is True, of 0.5 too: every pixel was kept)
            with np.errstate(invalid="ignore"):
                if gv.dtype.kind not in "iuf" or not np.all((gv == 0) | (gv == 1)):
                    raise MetricsError(f"gt_valid mask must be bool (or 0 / 1), got {gv.dtype} values")
            gv = gv.astype(bool)
        mask &= gv
    return mask


def flow_error(pred_px, gt_px, event_count_image, protocol: FlowProtocol | str, outdoor: bool,
               gt_valid=None) -> dict:
    """Errors of one window's predicted displacement against the GT displacement.

    Args:
        pred_px, gt_px: (2, H, W) displacement over the window in pixels (full frame).
        event_count_image: (H, W) events per pixel in the window (see :func:`event_count_image`).
        protocol: masks, crop and outlier rule (:mod:`eval.protocols`): a ``FlowProtocol``, or a preset's name
            (``"standard"``, ``"evflownet"``).
        outdoor: drop the car hood rows.
        gt_valid: optional (H, W) propagation mask (used when ``protocol.use_gt_valid_mask``).
    Returns:
        dict ``aee`` (px), ``outlier_pct`` (0..100), ``n_pixels``, and ``zero_flow_aee``,
        ``zero_flow_outlier_pct``: zero flow's on the same pixels (the reference); the scores are NaN when
        no pixel is evaluated.
    Raises:
        MetricsError: mismatched shapes, or a NaN/inf prediction on an evaluated pixel.
    """
    protocol = _protocol(protocol)
    pred = _flow_array("pred_px", pred_px)
    gt = _flow_array("gt_px", gt_px)
    if pred.shape != gt.shape:
        raise MetricsError(f"prediction {pred.shape} and GT {gt.shape} have different shapes")
    mask = flow_eval_mask(gt, event_count_image, protocol, outdoor, gt_valid)
    n = int(mask.sum())
    if n == 0:
        return {"aee": float("nan"), "outlier_pct": float("nan"), "n_pixels": 0, "zero_flow_aee": float("nan"),
                "zero_flow_outlier_pct": float("nan")}
    p = pred[:, mask]
    g = gt[:, mask]
    if not np.all(np.isfinite(p)):
        raise MetricsError(f"prediction holds NaN/inf at {int(np.sum(~np.isfinite(p).all(0)))} "
                           f"evaluated pixel(s)")
    mag = np.sqrt(g[0] ** 2 + g[1] ** 2)  # (zero flow's endpoint error)

    def outliers(ee: np.ndarray) -> float:
        if protocol.outlier == "evflownet":
            return 100.0 * (1.0 - float(np.count_nonzero(ee < protocol.outlier_px)) / (n + protocol.outlier_eps))
        if protocol.outlier == "ee_gt_3":
            return 100.0 * np.count_nonzero(ee > protocol.outlier_px) / n
        return 100.0 * np.count_nonzero((ee > protocol.outlier_px) & (ee > protocol.outlier_rel * mag)) / n

    ee = np.sqrt((p[0] - g[0]) ** 2 + (p[1] - g[1]) ** 2)
    return {"aee": float(ee.mean()), "outlier_pct": float(outliers(ee)), "n_pixels": n,
            "zero_flow_aee": float(mag.mean()), "zero_flow_outlier_pct": float(outliers(mag))}


def _figures(where: str, row, keys: tuple[str, ...]) -> dict:
    """``row``'s ``keys`` as floats and its ``n_pixels`` as an int >= 0; a :class:`MetricsError` naming the window
    (``where``) and the key otherwise. A string figure was numpy's bare "ufunc 'isnan' not supported" (or, as
    ``n_pixels``, read by int(), as was 10.7 pixels), True was 1.0, and a missing key a bare KeyError."""
    if not hasattr(row, "keys"):
        raise MetricsError(f"{where} must be a dict of figures, got {type(row).__name__}")
    out = {}
    for key in (*keys, "n_pixels"):
        if key not in row:
            raise MetricsError(f"{where} has no {key!r} (it has {sorted(map(str, row.keys()))})")
        try:
            out[key] = _number(row[key], f"{where}[{key!r}]", integer=key == "n_pixels")
        except TypeError as exc:
            raise MetricsError(str(exc)) from None
    if out["n_pixels"] < 0:
        raise MetricsError(f"{where}['n_pixels'] must be >= 0, got {out['n_pixels']}")
    return out


def aggregate_flow_errors(per_window: Iterable[dict]) -> dict:
    """Sequence figures: mean over windows of ``aee`` and ``outlier_pct`` (windows with
    ``n_pixels == 0`` are skipped). Returns dict ``aee``, ``outlier_pct``, ``n_windows`` (used),
    ``n_empty`` (skipped), ``n_pixels`` (total). A :class:`MetricsError` names the window and key of a figure
    that is no real number (``n_pixels``: no integer >= 0) or is missing."""
    rows = [_figures(f"per_window[{i}]", r, ("aee", "outlier_pct")) for i, r in enumerate(per_window)]
    used = [r for r in rows if int(r["n_pixels"]) > 0]
    # a NaN figure of a window with pixels made the sequence figure NaN without a word (an inf one, of a huge but
    # finite prediction, is kept)
    for key in ("aee", "outlier_pct"):
        bad = [i for i, r in enumerate(rows) if int(r["n_pixels"]) > 0 and np.isnan(r[key])]
        if bad:
            raise MetricsError(f"per_window[{bad[0]}]: {key} is {rows[bad[0]][key]} over "
                               f"{int(rows[bad[0]]['n_pixels'])} pixels ({len(bad)} such window(s))")
    if not used:
        return {"aee": float("nan"), "outlier_pct": float("nan"), "n_windows": 0, "n_empty": len(rows),
                "n_pixels": 0}
    return {
        "aee": float(np.mean([r["aee"] for r in used])),
        "outlier_pct": float(np.mean([r["outlier_pct"] for r in used])),
        "n_windows": len(used),
        "n_empty": len(rows) - len(used),
        "n_pixels": int(sum(int(r["n_pixels"]) for r in used)),
    }


# ------------------------------------------------------------------------------------------ depth

def depth_errors(pred_m, gt_m, event_mask, thresholds: Sequence[float] = (10.0, 20.0, 30.0)) -> dict:
    """Mean absolute depth error of one frame at each threshold.

    Args:
        pred_m: (H, W) predicted depth in metres.
        gt_m: (H, W) GT depth in metres; NaN/inf mark missing GT (those pixels are skipped).
        event_mask: (H, W) bool, or event counts (pixels with > 0 are kept).
        thresholds: metres; a pixel counts at threshold c when ``0 < gt < c``.
    Returns:
        ``{c: {"error_m": mean |gt - pred| (NaN if no pixel), "n_pixels": n}}`` for each threshold c.
    Raises:
        MetricsError: mismatched shapes, or a non-finite prediction on a pixel that is evaluated.
    """
    pred = real_array("pred_m", pred_m, MetricsError)
    gt = real_array("gt_m", gt_m, MetricsError)
    # (a complex count's imaginary part was dropped by "> 0" with only numpy's ComplexWarning)
    ev = real_array("event_mask", event_mask, MetricsError, allow_bool=True, dtype=None)
    if pred.ndim != 2 or pred.shape != gt.shape or ev.shape != gt.shape:
        raise MetricsError(f"depth prediction {pred.shape}, GT {gt.shape} and event mask {ev.shape} "
                           "must all be the same (H, W)")
    ev = ev > 0 if ev.dtype != np.bool_ else ev
    if isinstance(thresholds, (str, bytes)) or np.ndim(thresholds) != 1:  # (a scalar: a bare 'not iterable')
        raise MetricsError(f"depth thresholds must be a sequence of metres, got {thresholds!r}")
    out = {}
    with np.errstate(invalid="ignore"):
        base = np.isfinite(gt) & (gt > 0) & ev
    for c in thresholds:
        c = _number(c, "thresholds")  # (True was 1 m)
        if not c > 0:
            raise MetricsError(f"depth thresholds must be positive, got {c}")
        mask = base & (gt < c)
        n = int(mask.sum())
        if n and not np.all(np.isfinite(pred[mask])):
            raise MetricsError(f"depth prediction holds NaN/inf at {int(np.sum(~np.isfinite(pred[mask])))} "
                               f"evaluated pixel(s) (threshold {c} m)")
        err = float(np.abs(gt[mask] - pred[mask]).mean()) if n else float("nan")
        out[c] = {"error_m": err, "n_pixels": n}
    return out


def aggregate_depth_errors(per_frame: Iterable[dict]) -> dict:
    """Mean over frames of :func:`depth_errors` results, per threshold (frames without pixels skipped):
    ``{c: {"error_m", "n_frames", "n_empty"}}``. A :class:`MetricsError` names the frame, threshold and key of a
    figure that is no real number (``n_pixels``: no integer >= 0) or is missing."""
    frames = []
    for i, frame in enumerate(per_frame):
        if not hasattr(frame, "items"):
            raise MetricsError(f"per_frame[{i}] must be a dict of thresholds, got {type(frame).__name__}")
        frames.append({c: _figures(f"per_frame[{i}][{c!r}]", v, ("error_m",)) for c, v in frame.items()})
    out: dict = {}
    for frame in frames:
        for c in frame:
            out.setdefault(c, [])
    for c in out:
        used = [f[c]["error_m"] for f in frames if c in f and f[c]["n_pixels"] > 0]
        bad = [i for i, f in enumerate(frames) if c in f and f[c]["n_pixels"] > 0 and np.isnan(f[c]["error_m"])]
        if bad:  # (a NaN one made the sequence figure NaN without a word)
            raise MetricsError(f"per_frame[{bad[0]}][{c!r}]: error_m is {frames[bad[0]][c]['error_m']} over "
                               f"{frames[bad[0]][c]['n_pixels']} pixels ({len(bad)} such frame(s))")
        out[c] = {"error_m": float(np.mean(used)) if used else float("nan"), "n_frames": len(used),
                  "n_empty": len(frames) - len(used)}
    return out


# -------------------------------------------------------------------------------------- egomotion

#: How far a GT pose's rotation part (:mod:`eval.mvsec_gt`; the poses of :func:`relative_pose` and
#: :func:`pose_at`) may be from orthonormal (max |R^T R - I|, |det - 1|). Looser than :func:`arre_rad`'s 1e-4,
#: which its inputs meet after the evaluation's slerp projects them: a pose interpolated elementwise half-way
#: between two samples theta apart is off by sin^2(theta / 2), about theta^2 / 4: 2.5e-3 for samples 0.1 rad
#: apart (turning at 2 rad/s, 20 Hz), and is still a rotation to score against. A matrix scaled by 1 % (0.02
#: off) or reflected is not.
GT_ROTATION_TOL = 1e-2


def _poses(name: str, T) -> np.ndarray:
    T = real_array(name, T, MetricsError)
    if T.shape[-2:] != (4, 4):
        raise MetricsError(f"{name}: expected (..., 4, 4) homogeneous transforms, got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise MetricsError(f"{name}: holds NaN/inf")
    if not np.allclose(T[..., 3, :], [0.0, 0.0, 0.0, 1.0]):
        raise MetricsError(f"{name}: last row must be [0, 0, 0, 1]")
    # a rotation part that is no rotation: relative_pose inverted a scaled one by its transpose (a wrong pose,
    # without a word), pose_at's slerp projected it onto a rotation, and a reflected one was scipy's bare
    # ValueError (the GT files' tolerance, GT_ROTATION_TOL)
    _check_rotations(name, T[..., :3, :3], GT_ROTATION_TOL)
    return T


def relative_pose(T_w_c0, T_w_c1) -> np.ndarray:
    """``inv(T_w_c0) @ T_w_c1`` (..., 4, 4): camera pose at t1 in the camera frame at t0."""
    a = _poses("T_w_c0", T_w_c0)
    b = _poses("T_w_c1", T_w_c1)
    try:  # (numpy's bare 'operands could not be broadcast together with remapped shapes' of the matmul)
        np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except ValueError:
        raise MetricsError(f"T_w_c0 {a.shape} and T_w_c1 {b.shape} hold different numbers of poses") from None
    r = a[..., :3, :3]
    t = a[..., :3, 3]
    inv_a = np.zeros_like(a)
    inv_a[..., :3, :3] = np.swapaxes(r, -1, -2)
    inv_a[..., :3, 3] = -np.einsum("...ji,...j->...i", r, t)
    inv_a[..., 3, 3] = 1.0
    return inv_a @ b


def rotation_angle_rad(R) -> np.ndarray:
    """Rotation angle theta in [0, pi] of (..., 3, 3) rotation matrices, by
    ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)`` (accurate for small and large angles)."""
    R = real_array("R", R, MetricsError)
    if R.shape[-2:] != (3, 3):
        raise MetricsError(f"expected (..., 3, 3) rotation matrices, got {R.shape}")
    s = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(s, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin, cos)


def _finite_nonempty(pred: np.ndarray, gt: np.ndarray, what: str) -> None:
    if pred.size == 0:
        raise MetricsError(f"no {what} to score")
    bad = int(np.sum(~np.isfinite(pred))), int(np.sum(~np.isfinite(gt)))
    if any(bad):
        raise MetricsError(f"{what} hold NaN/inf ({bad[0]} predicted values, {bad[1]} GT)")


# how far arre_rad lets a rotation be from one: max |R^T R - I| and |det R - 1| (float32 poses are off by
# about 1e-7)
_ROTATION_TOL = 1e-4


def _check_rotations(name: str, R: np.ndarray, tol: float = _ROTATION_TOL) -> None:
    """A :class:`MetricsError` naming ``name`` unless every (3, 3) of ``R`` is orthonormal with det +1 within
    ``tol`` (default ``_ROTATION_TOL``; a scaled or reflected matrix has no rotation angle)."""
    off, det = rotation_defects(R.reshape(-1, 3, 3))
    bad = (off > tol) | (np.abs(det - 1.0) > tol)
    if np.any(bad):
        i = int(np.argmax(bad))
        where = f"[{i}]" if R.ndim == 3 else ""
        raise MetricsError(f"{name}: {int(bad.sum())} of {bad.size} matrices are not rotations (orthonormal with "
                           f"det +1, within {tol:g}): {name}{where} has max |R^T R - I| = {off[i]:.3g}, "
                           f"det = {det[i]:.6g}")


def arre_rad(R_pred, R_gt, norm: str = "angle") -> float:
    """Average relative rotation error ``mean ||logm(R_pred^T R_gt)||`` in radians.

    Args:
        R_pred, R_gt: (3, 3) or (N, 3, 3) rotations of the relative poses (orthonormal with det +1, within 1e-4).
        norm: "angle" (theta, the rotation angle of ``R_pred^T R_gt``) or "frobenius"
            (``||logm||_F = sqrt(2) theta``).
    """
    return float(np.mean(rotation_errors_rad(R_pred, R_gt, norm)))


def rotation_errors_rad(R_pred, R_gt, norm: str = "angle") -> np.ndarray:
    """Each pair's ``||logm(R_pred^T R_gt)||`` in radians, (N,) (a 0-d array for one pair): the terms whose
    mean is :func:`arre_rad` (same arguments and checks)."""
    rp = real_array("R_pred", R_pred, MetricsError)
    rg = real_array("R_gt", R_gt, MetricsError)
    if rp.shape != rg.shape or rp.shape[-2:] != (3, 3) or rp.ndim not in (2, 3):
        raise MetricsError(f"rotations must be matching (3, 3) or (N, 3, 3), got {rp.shape} and {rg.shape}")
    _finite_nonempty(rp, rg, "rotations")
    _check_rotations("R_pred", rp)
    _check_rotations("R_gt", rg)
    theta = rotation_angle_rad(np.swapaxes(rp, -1, -2) @ rg)
    if norm == "angle":
        return theta
    if norm == "frobenius":
        return np.sqrt(2.0) * theta
    raise MetricsError(f"unknown ARRE norm {norm!r}; use 'angle' or 'frobenius'")


def arpe_deg(t_pred, t_gt) -> float:
    """Average relative pose (translation direction) error in degrees:
    ``mean arccos(t_pred . t_gt / (|t_pred| |t_gt|))`` over (3,) or (N, 3) translations (computed as the
    angle between them, ``atan2(|t_pred x t_gt|, t_pred . t_gt)``).

    Raises:
        MetricsError: a zero-length translation (its direction is undefined).
    """
    return float(np.mean(direction_errors_deg(t_pred, t_gt)))


def direction_errors_deg(t_pred, t_gt) -> np.ndarray:
    """Each pair's angle between the translations in degrees, (N,) (a 0-d array for one pair): the terms
    whose mean is :func:`arpe_deg` (same arguments and checks)."""
    a = real_array("t_pred", t_pred, MetricsError)
    b = real_array("t_gt", t_gt, MetricsError)
    if a.ndim not in (1, 2) or a.shape != b.shape or a.shape[-1] != 3:  # (ndim first: a scalar's shape[-1])
        raise MetricsError(f"translations must be matching (3,) or (N, 3), got {a.shape} and {b.shape}")
    _finite_nonempty(a, b, "translations")
    # each vector scaled by its largest entry first: the directions of 1e200 or 1e-200 long vectors are
    # exact, where their squared norms would overflow or underflow
    with np.errstate(invalid="ignore", divide="ignore"):
        a = a / np.max(np.abs(a), axis=-1, keepdims=True)
        b = b / np.max(np.abs(b), axis=-1, keepdims=True)
    a, b = np.nan_to_num(a, nan=0.0), np.nan_to_num(b, nan=0.0)  # (a zero vector stays zero)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    if np.any(na == 0) or np.any(nb == 0):
        raise MetricsError(f"ARPE is undefined for zero translations ({int(np.sum(na == 0))} predicted, "
                           f"{int(np.sum(nb == 0))} GT)")
    # the angle as atan2(|a x b|, a . b): exact near 0 and 180 deg, where arccos of the cosine loses half the digits
    angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
    return np.degrees(angle)


def pose_at(pose_ts, poses, t_s) -> np.ndarray:
    """``T_world_cam`` (4, 4) at time ``t_s`` by linear interpolation of the translation and spherical
    linear interpolation of the rotation between the two neighbouring poses.

    Args:
        pose_ts: (P,) seconds, strictly increasing; poses: (P, 4, 4).
        t_s: query time inside ``[pose_ts[0], pose_ts[-1]]``.
    """
    from scipy.spatial.transform import Rotation, Slerp

    ts = real_array("pose_ts", pose_ts, MetricsError)
    T = _poses("poses", poses)
    if T.ndim != 3 or ts.shape != (T.shape[0],) or ts.shape[0] < 1:
        raise MetricsError(f"pose_ts {ts.shape} and poses {T.shape} do not match")
    if not np.all(np.isfinite(ts)):  # (a NaN stamp passed the order check below: scipy's bare ValueError)
        raise MetricsError(f"pose_ts: holds {int(np.sum(~np.isfinite(ts)))} NaN/inf timestamp(s)")
    try:  # (a bool was time 1, a string or an array numpy's bare errors; a float32 time at 1.5e9 s 128 s off)
        t = _time_bound(t_s, "t_s")
    except EventsError as exc:
        raise MetricsError(str(exc)) from None
    if not ts[0] <= t <= ts[-1]:
        raise MetricsError(f"time {t!r} is outside the poses' range [{ts[0]!r}, {ts[-1]!r}]")
    if ts.shape[0] > 1 and np.any(np.diff(ts) <= 0):
        raise MetricsError("pose timestamps must be strictly increasing")
    i = int(np.searchsorted(ts, t, side="right")) - 1
    if i >= ts.shape[0] - 1:  # the last pose, its rotation projected as slerp's are (for arre_rad's check)
        out = T[-1].copy()
        out[:3, :3] = Rotation.from_matrix(T[-1, :3, :3]).as_matrix()
        return out
    a = (t - ts[i]) / (ts[i + 1] - ts[i])
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(T[i:i + 2, :3, :3]))
    out = np.eye(4)
    out[:3, :3] = slerp([a]).as_matrix()[0]
    out[:3, 3] = (1 - a) * T[i, :3, 3] + a * T[i + 1, :3, 3]
    return out
