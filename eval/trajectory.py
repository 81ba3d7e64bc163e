"""Trajectories from concatenated window poses, and the figure comparing GT, the classical solver and the
network (the paper's Fig. "Estimated trajectory ... by concatenating egomotion predictions").

A result file (:mod:`cmax.result_file`) with ``angular_velocity_rad_per_s`` (K, 3) and
``linear_velocity`` (K, 3) gives each window's relative pose, the SE(3) exponential of the constant
body velocities over the window (:func:`cmax.se3.twist_to_pose`, as :mod:`eval.evaluate` scores it).
:func:`trajectory_from_result` chains the
windows that follow each other (a window starting where the previous one ended, within ``tol_s``;
overlapping windows are skipped, flagged or not; after a gap or a flagged window the chain would have taken, it
restarts from the GT pose)
from the GT pose at the first window's start. A window the solver found no motion in (``no_motion``,
``no_motion_depth``: :data:`STILL_STATUSES`) is a step of its own without translation: "no motion" is the
solver's estimate there, right or wrong, and restarting from the GT pose would hand the chain the truth
(on sparse windows the solver can miss real motion: three windows of the half-scale drive s23, 0.25 m
each). Its rotation is the file's angular velocity: zero from a vision solve, the gyroscope's with
``cmax solve --gyro`` (such a window keeps the known rotation, :class:`cmax.egomotion.EgomotionResult`):

* ``scale="metric"``: translations as predicted (a metric method: stereo solver, the egodepth network);
* ``scale="gt"``: each translation rescaled to the GT translation's length (a monocular method, whose
  translation is a direction only; the paper's SFMLearner "with GT scale").

:func:`save_trajectory_comparison_figure` draws the GT and any number of estimated trajectories (the
world frame's x-y and x-z views, x-y the top view where z is up, as in the simulator's world, and the distance
from the start against time); :func:`compare_trajectories`
does both for a GT file and a ``{label: result file}`` mapping.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cmax.result_file import read_result
from cmax.se3 import twist_to_pose
from cmax.stereo import NO_MOTION_DEPTH
from eval._checks import flag, real_array
from eval.figures import FigureError, save_figure_png
from eval.metrics import relative_pose
from eval.mvsec_gt import MvsecGT

__all__ = ["STILL_STATUSES", "compare_trajectories", "result_trajectories", "save_trajectories_figure",
           "save_trajectory_comparison_figure", "trajectory_from_result"]

#: Window statuses chained as a step without translation (the solver found no motion; module docstring).
STILL_STATUSES = ("no_motion", NO_MOTION_DEPTH)

_SCALES = ("metric", "gt")


def trajectory_from_result(result_path: str | os.PathLike, gt_path: str | os.PathLike, scale: str = "metric",
                           tol_s: float = 1e-6, check_names: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(gt_xyz (M, 3), est_xyz (M, 3), t_s (M,))``: GT and estimated camera positions (world frame, m) at
    the ends of the chained windows of a result file (see the module docstring).

    Raises:
        ValueError: unknown ``scale``; a result without ``angular_velocity_rad_per_s`` /
            ``linear_velocity`` (naming the file and key); a GT file without poses; no window inside
            the GT poses' time range; with ``check_names``, a GT file named for another sequence than the
            result's ``source_file`` (as ``cmax evaluate`` checks).
    """
    from eval.evaluate import checked_gt_poses, gt_pose_pair, pose_frame_rotation, sequence_name_mismatch

    if scale not in _SCALES:
        raise ValueError(f"scale must be one of {_SCALES}, got {scale!r}")
    check_names = flag("check_names", check_names, ValueError)  # (the string "no" checked them, "" did not)
    res = read_result(result_path, load_flow=False, lazy_extras=True)  # (the (K, 3) velocities in memory only)
    problem = sequence_name_mismatch({"GT": gt_path}, res.attrs, "cmax trajectory --no-name-check") \
        if check_names else None
    if problem:
        raise ValueError(f"{result_path}: {problem}")
    camera = res.attrs.get("camera")
    if isinstance(camera, str) and camera != "left":  # (as cmax evaluate refuses a camera other than the scored one)
        raise ValueError(f"{result_path}: solved on the {camera} camera (attribute camera), but the GT trajectory is "
                         "the left camera's (davis/left/pose): chain a result of the left camera")
    for key in ("angular_velocity_rad_per_s", "linear_velocity"):
        if key not in res.extras:
            raise ValueError(f"{result_path}: {key}: missing key (a trajectory needs an egomotion result)")
        if res.extras[key].shape[1:] != (3,):
            raise ValueError(f"{result_path}: {key} has shape {res.extras[key].shape}, expected ({len(res)}, 3)")
        if res.extras[key].dtype.kind not in "fiu":  # (strings: numpy's ValueError, naming neither file nor key)
            raise ValueError(f"{result_path}: {key} must hold numbers, got {res.extras[key].dtype}")
    unit = str(res.attrs.get("linear_velocity_unit", ""))
    if scale == "metric" and unit.startswith("unit"):  # (the monocular solver's: a direction without a length)
        warnings.warn(f"{result_path}: linear_velocity is a monocular direction without a scale "
                      f"(linear_velocity_unit {unit!r}), so its trajectory takes steps of 1 m per second of window; "
                      "rescale it to the GT's lengths (cmax trajectory --pred LABEL=FILE:gt, scale='gt')", stacklevel=2)
    with MvsecGT(gt_path) as gt:  # (the poses are all it reads: the file is closed again)
        if not gt.has("pose"):
            raise ValueError(f"{gt_path}: davis/left/pose: missing key (the GT trajectory)")
        pts, poses, frame = gt.pose_ts, gt.poses(), gt.pose_frame
    # (a result on rectified events against poses of the camera's own frame: its steps turned into that frame)
    rot, note = pose_frame_rotation(res.attrs, frame, str(gt_path))
    if note and rot is None:
        warnings.warn(note, stacklevel=2)
    if pts.size < 2:
        raise ValueError(f"{gt_path}: davis/left/pose holds {pts.size} poses (the GT trajectory needs two at least)")
    finite = checked_gt_poses(gt_path, pts, poses)
    w_all = np.asarray(res.extras["angular_velocity_rad_per_s"], np.float64)
    v_all = np.asarray(res.extras["linear_velocity"], np.float64)
    gt_xyz, est_xyz, ts = [], [], []
    last_t1, T_est = None, None
    for k in range(len(res)):
        t0, t1 = float(res.t0_s[k]), float(res.t1_s[k])
        still = res.status[k] in STILL_STATUSES
        # a still window: no translation; its rotation the file's (zero, or a gyro's: module docstring)
        w_k, v_k = (w_all[k], np.zeros(3)) if still else (w_all[k], v_all[k])
        ok = (still or res.status[k] == "ok") and np.all(np.isfinite(w_k)) and np.all(np.isfinite(v_k))
        pair = gt_pose_pair(pts, poses, finite, t0, t1) if ok and pts[0] <= t0 and t1 <= pts[-1] else None
        if last_t1 is not None and t0 < last_t1 - tol_s:
            continue  # overlaps the previous window (flagged or not, the chain skips it)
        if pair is None:  # (flagged, outside the GT poses, or no GT pose there: NaN in the GT file)
            last_t1 = None  # the chain restarts after this window
            continue
        T0, T1 = pair
        if last_t1 is None or abs(t0 - last_t1) > tol_s:
            T_est = T0.copy()
            gt_xyz.append(T0[:3, 3])
            est_xyz.append(T_est[:3, 3].copy())
            ts.append(t0)
        step = np.eye(4)
        step[:3, :3], t = twist_to_pose(w_k, v_k, t1 - t0)
        if rot is not None:
            step[:3, :3], t = rot.T @ step[:3, :3] @ rot, rot.T @ t
        if scale == "gt":
            n = np.linalg.norm(t)
            t = t / n * np.linalg.norm(relative_pose(T0, T1)[:3, 3]) if n > 0 else np.zeros(3)
        step[:3, 3] = t
        T_est = T_est @ step
        gt_xyz.append(T1[:3, 3])
        est_xyz.append(T_est[:3, 3].copy())
        ts.append(t1)
        last_t1 = t1
    if not ts:
        raise ValueError(f"{result_path}: no ok window lies inside the GT poses' time range of {gt_path}")
    return np.array(gt_xyz), np.array(est_xyz), np.array(ts)


def _xyz(name: str, a) -> np.ndarray:
    p = real_array(name, a, FigureError)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1 or not np.all(np.isfinite(p)):
        raise FigureError(f"{name}: expected finite positions of shape (N, 3) with N >= 1, got {p.shape}")
    return p


_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown")


def save_trajectory_comparison_figure(path: str | os.PathLike, gt_xyz, estimates: Mapping[str, tuple],
                                      t_gt_s=None, title: str | None = None) -> Path:
    """PNG of the GT trajectory (red, as the paper) and estimated ones.

    Args:
        gt_xyz: (N, 3) GT positions [m]. estimates: ``{label: (xyz (M, 3), t_s (M,) or None)}``.
        t_gt_s: (N,) GT times [s] (default the sample index; estimates without times use theirs).
    Panels: x-y and x-z (world frame; the simulator's z is up, so x-y is the top view), and the distance
    from the GT start against time.
    """
    from eval.figures import _pyplot

    plt = _pyplot()
    gt = _xyz("gt_xyz", gt_xyz)
    t_gt = np.arange(gt.shape[0], dtype=np.float64) if t_gt_s is None else real_array("t_gt_s", t_gt_s, FigureError)
    if t_gt.shape != (gt.shape[0],):
        raise FigureError(f"t_gt_s: expected shape ({gt.shape[0]},), got {t_gt.shape}")
    if not estimates:
        raise FigureError("estimates: at least one estimated trajectory is needed")
    origin, t_ref = gt[0], t_gt[0]
    fig, axes = plt.subplots(1, 3, figsize=(14.0, 4.2))
    for ax, (i, j) in zip(axes[:2], ((0, 1), (0, 2)), strict=True):
        ax.plot(gt[:, i], gt[:, j], "-", color="tab:red", lw=1.8, label="GT")
        ax.plot(gt[0, i], gt[0, j], "o", color="k", ms=4)
    axes[2].plot(t_gt - t_ref, np.linalg.norm(gt - origin, axis=1), "-", color="tab:red", lw=1.8, label="GT")
    summary = []
    for c, (label, (xyz, t_s)) in enumerate(estimates.items()):
        est = _xyz(f"estimates[{label!r}]", xyz)
        t = (np.arange(est.shape[0], dtype=np.float64) + t_ref if t_s is None
             else real_array(f"estimates[{label!r}] times", t_s, FigureError))
        if t.shape != (est.shape[0],):
            raise FigureError(f"estimates[{label!r}]: times of shape {t.shape} for {est.shape[0]} positions")
        color = _COLORS[c % len(_COLORS)]
        for ax, (i, j) in zip(axes[:2], ((0, 1), (0, 2)), strict=True):
            ax.plot(est[:, i], est[:, j], "--", color=color, lw=1.2, label=label)
        axes[2].plot(t - t_ref, np.linalg.norm(est - origin, axis=1), "--", color=color, lw=1.2, label=label)
        # the GT position at the estimate's last time (by sample index where either has no times)
        j = int(np.argmin(np.abs(t_gt - t[-1]))) if (t_gt_s is not None and t_s is not None) else \
            min(len(gt), len(est)) - 1
        summary.append(f"{label}: end {np.linalg.norm(est[-1] - gt[j]):.3g} m from GT")
    for ax, (i, j) in zip(axes[:2], ((0, 1), (0, 2)), strict=True):
        ax.set_xlabel(f"{'xyz'[i]} [m]")
        ax.set_ylabel(f"{'xyz'[j]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[2].set_xlabel("time [s]" if t_gt_s is not None else "sample")
    axes[2].set_ylabel("distance from the start [m]")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=7)
    fig.suptitle((title + ": " if title else "") + "; ".join(summary), fontsize=9)
    fig.tight_layout()
    return save_figure_png(fig, path)


def result_trajectories(gt_path: str | os.PathLike, results: Mapping[str, str | os.PathLike | tuple],
                        check_names: bool = True) -> dict:
    """``{label: (gt_xyz, est_xyz, ts)}``: :func:`trajectory_from_result` of each result file.

    ``results``: ``{label: result file}`` (metric scale) or ``{label: (result file, scale)}`` with scale
    ``"metric"`` or ``"gt"``.
    """
    out = {}
    for label, spec in results.items():
        path, scale = (spec, "metric") if isinstance(spec, (str, os.PathLike)) else spec
        out[label] = trajectory_from_result(path, gt_path, scale, check_names=check_names)
    return out


def save_trajectories_figure(out_png: str | os.PathLike, trajectories: Mapping[str, tuple],
                             title: str | None = None) -> Path:
    """The comparison figure of :func:`result_trajectories`' output; the GT curve is the longest chain's."""
    if not trajectories:
        raise FigureError("results: at least one result file is needed")
    gt_xyz, _, ts = max(trajectories.values(), key=lambda t: t[0].shape[0])
    estimates = {label: (est, t) for label, (_, est, t) in trajectories.items()}
    return save_trajectory_comparison_figure(out_png, gt_xyz, estimates, ts, title)


def compare_trajectories(gt_path: str | os.PathLike, results: Mapping[str, str | os.PathLike | tuple],
                         out_png: str | os.PathLike, title: str | None = None) -> Path:
    """Write the comparison figure of the GT and each result's chained trajectory (``results`` as
    :func:`result_trajectories`; the GT curve is the one of the longest chain)."""
    return save_trajectories_figure(out_png, result_trajectories(gt_path, results), title)
