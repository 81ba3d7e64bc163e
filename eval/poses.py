"""Egomotion scored against camera poses in a text file (the TUM RGB-D benchmark's trajectory format), for
sequences that are not MVSEC's: ``cmax evaluate-poses``.

The format (Sturm et al. 2012, the TUM RGB-D benchmark; also the Event Camera Dataset's ``groundtruth.txt``,
Mueggler et al. 2017): one pose per line, ``t tx ty tz qx qy qz qw``, the time in seconds on the events'
clock, the camera's position in the world frame and its orientation as a unit quaternion (Hamilton, scalar
last), i.e. ``T_world_cam``; ``#`` starts a comment. The poses must be of the camera's own (optical) frame,
x right, y down, z forward: a motion-capture body frame needs its hand-eye transform applied first.

A result's windows are scored as ``cmax evaluate`` scores them on MVSEC's ``davis/left/pose``
(:func:`eval.evaluate.egomotion_scores`): ARRE of the rotation over each window, ARPE of the translation's
direction, on the ``ok`` windows that lie inside the poses' time span.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from cmax._text import read_timed_rows
from cmax.atomic import write_text_atomic
from cmax.result_file import read_result

from .evaluate import EvaluationError, checked_gt_poses, egomotion_scores, pose_frame_rotation

__all__ = ["QUATERNION_NORM_TOL", "evaluate_poses", "read_tum_poses"]

#: A quaternion whose norm is further than this from 1 is refused (a column out of place, say); closer ones are
#: normalised (text files round them).
QUATERNION_NORM_TOL = 1e-3


def read_tum_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(t (P,) s, T_world_cam (P, 4, 4))`` from a TUM-format trajectory file (module docstring). An
    :class:`EvaluationError` naming the file (and the line) where it is not one: a line of other than 8 values,
    a quaternion far from unit length, times not strictly increasing, fewer than two poses."""
    from scipy.spatial.transform import Rotation

    a, lines = read_timed_rows(path, "t tx ty tz qx qy qz qw", "pose", EvaluationError)
    norm = np.linalg.norm(a[:, 4:8], axis=1)
    off = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOL)
    if off.size:
        raise EvaluationError(f"{path}: line {lines[off[0]]}: the quaternion (qx qy qz qw) has norm "
                              f"{norm[off[0]]:.6g}, not 1: is this 't tx ty tz qx qy qz qw'?")
    T = np.tile(np.eye(4), (a.shape[0], 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8] / norm[:, None]).as_matrix()  # (scalar last, as TUM's)
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0].copy(), T


def evaluate_poses(pred_path: str | os.PathLike, poses_path: str | os.PathLike,
                   out: str | os.PathLike | None = None) -> dict:
    """ARRE (and, for a 6-DoF result, ARPE) of the ``ok`` windows of the result file ``pred_path`` (an
    egomotion method's: ``angular_velocity_rad_per_s``) against the TUM-format camera poses ``poses_path``;
    written as JSON to ``out`` (atomically) when given. Returns ``{"pred", "poses", "n_windows", "n_windows_ok",
    "rotation" | "egomotion": {...}, "per_window": {k: ...}}`` (and ``"notes"`` for a result on rectified
    events: :func:`eval.evaluate.pose_frame_rotation`)."""
    pred = read_result(pred_path, load_flow=False, lazy_extras=True)  # (the (K, 3) velocities in memory only)
    w = pred.extras.get("angular_velocity_rad_per_s")
    if w is None:
        raise EvaluationError(f"{pred_path}: no angular_velocity_rad_per_s (a patch-flow result has no egomotion; "
                              "solve with cmax solve --method rotation|egomotion|stereo-egomotion)")
    pts, poses = read_tum_poses(poses_path)
    finite = checked_gt_poses(poses_path, pts, poses)
    ks = [k for k, status in enumerate(pred.status) if status == "ok"]
    spans = [(float(pred.t0_s[k]), float(pred.t1_s[k])) for k in ks]
    inside = [k for k, (t0, t1) in zip(ks, spans, strict=True) if pts[0] <= t0 and t1 <= pts[-1]]
    if ks and not inside:
        # (windows the poses reach into but do not cover: the same clock, too short a trajectory)
        overlap = sum(1 for t0, t1 in spans if t0 < pts[-1] and pts[0] < t1)
        why = ("the two are on different clocks" if not overlap else
               f"{overlap} of them reach into the poses' span, but a window is scored only where the poses cover "
               "it from its start to its end")
        raise EvaluationError(f"{poses_path}: its poses span {float(pts[0])!r} to {float(pts[-1])!r} s, and none "
                              f"of the {len(ks)} ok windows of {pred_path} ({spans[0][0]!r} to {spans[-1][1]!r} s) "
                              f"lies inside: {why}")  # (float: numpy's repr)
    # (TUM poses are of the camera's own frame: a result on rectified events is turned into it)
    rotation, note = pose_frame_rotation(pred.attrs, "camera", str(poses_path))
    scores = egomotion_scores(spans, ks, w, pred.extras.get("linear_velocity"), pts, poses, finite, rotation)
    scores.pop("trajectory", None)
    if note:
        scores["notes"] = [note]
        if rotation is None:
            warnings.warn(note, stacklevel=2)
    out_dict = {"pred": str(pred_path), "poses": str(poses_path), "n_windows": len(pred), "n_windows_ok": len(ks),
                **{k: v for k, v in scores.items() if k != "per_window"},
                "per_window": {str(k): v for k, v in scores.get("per_window", {}).items()}}
    if out is not None:
        import json

        write_text_atomic(Path(out), json.dumps(out_dict, indent=1, allow_nan=False) + "\n")
    return out_dict
