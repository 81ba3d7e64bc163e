"""Trivial baselines of egomotion and depth, as result files on another result's windows.

The learned-egomotion issue scores the network against a **constant-depth** baseline (every pixel at
the mean GT depth of the training sequences) and a **zero-rotation / mean-translation** baseline (no
rotation, and the mean GT camera velocity of the training sequences in the camera frame). Both are
written here as one result file with the windows of a given result (so that ``cmax evaluate`` scores
them on exactly the same windows): ``angular_velocity_rad_per_s`` = 0, ``linear_velocity`` = the mean
velocity (m/s), ``depth_m`` = the mean depth, and the dense flow of that motion
(:class:`cmax.motion_models.DenseRigidBasis`).

Training statistics (:func:`training_statistics`): the mean over every valid GT depth pixel (finite,
> 0) of every depth frame, and the mean over every pair of consecutive GT poses (finite: a pair with a NaN pose
is skipped) of the relative translation (in the earlier camera's frame) divided by their time step.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cmax.atomic import write_text_atomic
from cmax.camera import PinholeCamera
from cmax.motion_models import DenseRigidBasis
from cmax.result_file import ResultWriter, SolveResult, WindowRecord, positive_whole

from .metrics import relative_pose
from .mvsec_gt import MvsecGT, MvsecGTError

__all__ = ["TrainingStatistics", "egodepth_baseline", "load_training_statistics", "save_training_statistics",
           "training_statistics", "training_statistics_json", "write_egodepth_baseline"]


@dataclass(frozen=True)
class TrainingStatistics:
    """``mean_depth_m`` (valid GT pixels), ``mean_velocity_m_per_s`` (3,) in the camera frame, and how
    many depth pixels / pose pairs they average."""

    mean_depth_m: float
    mean_velocity_m_per_s: np.ndarray
    n_depth_pixels: int
    n_pose_pairs: int


def training_statistics(gt_paths: Sequence) -> TrainingStatistics:
    """Mean GT depth and mean camera velocity over the ``*_gt.hdf5`` files of the training sequences.

    Raises:
        MvsecGTError: a file without depth or pose, or no valid depth pixel / pose pair at all, or one file
            given twice (under any name: its frames and poses would count twice in the means).
    """
    if not gt_paths:
        raise MvsecGTError("training_statistics needs at least one GT file")
    seen: dict = {}
    for path in gt_paths:
        key = Path(path).resolve()
        if key in seen:
            same = "" if str(seen[key]) == str(path) else f" (as {seen[key]})"
            raise MvsecGTError(f"{path}: given twice{same}: its depth and poses would count twice in the means")
        seen[key] = path
    depth_sum, depth_n = 0.0, 0
    vel_sum, vel_n = np.zeros(3), 0
    for path in gt_paths:
        with MvsecGT(path) as gt:
            for key in ("depth_image_rect", "pose"):
                if not gt.has(key):
                    raise MvsecGTError(f"{path}: no GT {key} (the baseline needs depth frames and poses)")
            for j in range(gt.n_depth):
                d = np.asarray(gt.depth(j), np.float64)
                with np.errstate(invalid="ignore"):
                    d = d[np.isfinite(d) & (d > 0)]
                depth_sum += float(d.sum())
                depth_n += int(d.size)
            ts, poses = gt.pose_ts, gt.poses()
            if ts.size >= 2:
                if not np.all(np.diff(ts) > 0):  # (a zero step made the mean velocity infinite)
                    raise MvsecGTError(f"{path}: davis/left/pose_ts is not strictly increasing (the velocities are "
                                       "pose steps over time steps)")
                # the pairs with a NaN/inf pose skipped, as invalid depth pixels are (no GT pose there)
                pair = np.all(np.isfinite(poses), axis=(1, 2))
                pair = pair[:-1] & pair[1:]
                rel = relative_pose(poses[:-1][pair], poses[1:][pair])
                vel_sum += (rel[:, :3, 3] / np.diff(ts)[pair][:, None]).sum(axis=0)
                vel_n += int(pair.sum())
    if depth_n == 0 or vel_n == 0:
        raise MvsecGTError(f"no valid GT depth pixel ({depth_n}) or pose pair ({vel_n}) in {list(map(str, gt_paths))}")
    return TrainingStatistics(depth_sum / depth_n, vel_sum / vel_n, depth_n, vel_n)


def training_statistics_json(stats: TrainingStatistics, train_gt: Sequence = ()) -> str:
    """``stats`` as the JSON text of :func:`save_training_statistics`."""
    doc = {"mean_depth_m": float(stats.mean_depth_m),
           "mean_velocity_m_per_s": [float(v) for v in stats.mean_velocity_m_per_s],
           "n_depth_pixels": int(stats.n_depth_pixels), "n_pose_pairs": int(stats.n_pose_pairs),
           "train_gt": [Path(p).name for p in train_gt]}
    return json.dumps(doc, indent=2) + "\n"


def save_training_statistics(stats: TrainingStatistics, path, train_gt: Sequence = ()) -> Path:
    """Write ``stats`` as JSON (``mean_depth_m``, ``mean_velocity_m_per_s``, ``n_depth_pixels``,
    ``n_pose_pairs`` and the names of the ``train_gt`` files), atomically; for
    :func:`load_training_statistics` (``cmax baseline --train-stats``)."""
    return write_text_atomic(path, training_statistics_json(stats, train_gt))


def _count(value) -> int:
    """A count of a statistics file as an int: a whole number >= 1 (an integral float is taken as one), else
    ValueError (int() truncated 2.5 pixels to 2 and took the text "9" or a negative count, silently)."""
    count = positive_whole(value)
    if count is None:
        raise ValueError(f"not a count: {value!r}")
    return count


def _json_number(value) -> float:
    """A JSON number as a float, else ValueError (float() took the text "5" and true as numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"not a number: {value!r}")
    return float(value)


def _json_vector(value) -> np.ndarray:
    """A JSON list of numbers as a float64 array, else ValueError (np.asarray took ["1", "2", "3"])."""
    if not isinstance(value, list):
        raise ValueError(f"not a list of numbers: {value!r}")
    return np.array([_json_number(v) for v in value], np.float64)


def load_training_statistics(path) -> TrainingStatistics:
    """The :class:`TrainingStatistics` of a JSON file of :func:`save_training_statistics` (MvsecGTError
    naming the file and the key when it is unreadable or incomplete)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise MvsecGTError(f"{path}: cannot read training statistics ({exc})") from exc
    for key in ("mean_depth_m", "mean_velocity_m_per_s", "n_depth_pixels", "n_pose_pairs"):
        if not isinstance(doc, dict) or key not in doc:
            raise MvsecGTError(f"{path}: {key}: missing key (training statistics)")
    values = {}
    count = "a positive whole number (a count)"
    for key, convert, what in (("mean_depth_m", _json_number, "a number"),
                               ("mean_velocity_m_per_s", _json_vector, "3 numbers"),
                               ("n_depth_pixels", _count, count), ("n_pose_pairs", _count, count)):
        try:
            values[key] = convert(doc[key])
        except (TypeError, ValueError) as exc:  # (a string, null, a list of strings ...)
            raise MvsecGTError(f"{path}: {key}: {doc[key]!r} is not {what} (training statistics)") from exc
    vel, depth = values["mean_velocity_m_per_s"], values["mean_depth_m"]
    if vel.shape != (3,) or not np.all(np.isfinite(vel)) or not (np.isfinite(depth) and depth > 0):
        raise MvsecGTError(f"{path}: mean_depth_m must be > 0 and mean_velocity_m_per_s 3 finite numbers")
    return TrainingStatistics(depth, vel, values["n_depth_pixels"], values["n_pose_pairs"])


def _baseline_of(like: SolveResult, stats: TrainingStatistics, camera: PinholeCamera) -> tuple:
    """(flow (2, H, W) float32 of the mean motion, mean velocity (3,), the baseline's attrs) on ``like``'s sensor
    (a :class:`cmax.camera.CameraError` where the camera is of another size)."""
    h, w = like.sensor_size
    camera.check_sensor_size((h, w))
    v = np.asarray(stats.mean_velocity_m_per_s, np.float64)
    flow = DenseRigidBasis(camera).flow(np.zeros(3), v, 1.0 / stats.mean_depth_m, dtype=np.float32)
    # the windows' settings are like's (source, windowing, camera); the units of arrays it has and this does
    # not (the egomotion solvers' inverse depth) are not, nor its rectified_events: the mean velocity is of the
    # GT poses' frame, not of a rectified one the evaluation would turn it from (eval.evaluate.pose_frame_rotation)
    kept = {key: value for key, value in like.attrs.items()
            if key not in ("inverse_depth_unit", "relative_inverse_depth_unit", "rectified_events")}
    attrs = {**kept, "baseline_of": like.attrs.get("method"), "depth_unit": "m",
             "method": "constant-depth / mean-translation baseline",
             "baseline": {"mean_depth_m": stats.mean_depth_m, "mean_velocity_m_per_s": v.tolist(),
                          "n_depth_pixels": stats.n_depth_pixels, "n_pose_pairs": stats.n_pose_pairs},
             "linear_velocity_unit": "m/s"}
    return flow, v, attrs


def egodepth_baseline(like: SolveResult, stats: TrainingStatistics, camera: PinholeCamera) -> SolveResult:
    """The constant-depth, zero-rotation / mean-translation baseline on the windows of ``like`` (see the
    module docstring); windows that are not ``ok`` in ``like`` keep their status and get NaN motion.

    In memory: 1.08 MB a window at 260 x 346 (flow and depth); :func:`write_egodepth_baseline` writes the same
    file window by window. ``like`` may be read without its flow and with ``lazy_extras`` (neither is used)."""
    flow, v, attrs = _baseline_of(like, stats, camera)
    h, w = like.sensor_size
    k = len(like)
    ok = like.ok
    flows = np.zeros((k, 2, h, w), np.float32)
    flows[ok] = flow
    ang = np.where(ok[:, None], 0.0, np.nan) * np.ones((k, 3))
    lin = np.where(ok[:, None], v[None, :], np.nan)
    depth = np.where(ok[:, None, None], np.float32(stats.mean_depth_m), np.float32(np.nan)) * np.ones(
        (k, h, w), np.float32)
    return replace(like, flow_px_per_s=flows, loss_before=np.full(k, np.nan), loss_after=np.full(k, np.nan),
                   seconds=np.zeros(k), iterations=np.zeros(k, np.int64),
                   extras={"angular_velocity_rad_per_s": ang, "linear_velocity": lin, "depth_m": depth},
                   attrs=attrs)


def write_egodepth_baseline(path, like: SolveResult, stats: TrainingStatistics, camera: PinholeCamera) -> Path:
    """:func:`egodepth_baseline` written to the result file ``path`` (atomically) one window at a time, the file
    ``cmax.result_file.write_result`` writes of it, in memory of one window whatever the number of windows (the
    whole result held 1.08 MB a window at 260 x 346). ``like``: read without its flow (``load_flow=False``)."""
    flow, v, attrs = _baseline_of(like, stats, camera)
    h, w = like.sensor_size
    nan3 = np.full(3, np.nan)
    zeros = np.zeros((2, h, w), np.float32)
    depth_ok = np.full((h, w), stats.mean_depth_m, np.float32)
    depth_not = np.full((h, w), np.nan, np.float32)
    specs = {"angular_velocity_rad_per_s": ((3,), np.float64), "linear_velocity": ((3,), np.float64),
             "depth_m": ((h, w), np.float32)}
    with ResultWriter(path, len(like), (h, w), attrs, specs) as writer:
        for i, ok in enumerate(like.ok):
            writer.write(i, WindowRecord(
                float(like.t0_s[i]), float(like.t1_s[i]), flow if ok else zeros, float("nan"), float("nan"), 0.0, 0,
                int(like.num_events[i]), like.status[i], -1 if like.event_i0 is None else int(like.event_i0[i]),
                -1 if like.event_i1 is None else int(like.event_i1[i]),
                {"angular_velocity_rad_per_s": np.zeros(3) if ok else nan3, "linear_velocity": v if ok else nan3,
                 "depth_m": depth_ok if ok else depth_not}))
    return Path(path)
