"""Evaluation runner: score a result file (``cmax solve``'s format) against MVSEC-layout ground truth.

:func:`evaluate_flow` takes an MVSEC ``*_data.hdf5`` (events and frame times), a ``*_gt.hdf5`` (or
EV-FlowNet's ``*_gt_flow_dist.npz``) and a result file (:mod:`cmax.result_file`) whose windows run from
grayscale frame ``i`` to frame ``i + dt``. For every window (MVSEC.md section 4):

1. GT displacement over ``[t0, t1]`` by EV-FlowNet's propagation of ``flow_dist``
   (:func:`eval.flow_gt.propagate_flow_gt`);
2. the event-count image of the window's events ``t0 <= t < t1`` (the data file's frame-window index
   range, :meth:`cmax.mvsec.MvsecData.frame_windows`);
3. the predicted displacement ``flow_px_per_s * (t1 - t0)`` [px];
4. :func:`eval.metrics.flow_error` under the protocol (``standard``, ``evflownet`` or any
   :class:`eval.protocols.FlowProtocol`); outdoor sequences (names starting with ``outdoor``) drop the hood.

Sequence figures are the mean over evaluated windows of the per-window figures (AEE = per-window mean
EE, then mean over windows; :func:`eval.metrics.aggregate_flow_errors`). When the sequence has an
evaluated section (:data:`eval.protocols.EVALUATED_SECTIONS`: outdoor_day1 222.4-240.4 s after the first
event, indoor_flying GT frames ...), only windows inside it are scored (``section="auto"``; ``"all"``
scores every window).

Windows that cannot be scored are kept in the per-window list with a status instead of an exception:

* ``pred_not_ok: <status>``: the result file flagged the window (too few events, solver error ...);
* ``outside_section``: outside the evaluated section;
* ``outside_gt: <reason>``: the GT flow does not cover the window (GT timestamps outside it);
* ``empty_window``: no event in the window;
* ``no_pixels``: no pixel survives the protocol's masks;
* ``pred_nonfinite: <reason>``: NaN/inf predicted flow on evaluated pixels.

Input that is wrong for the whole run raises :class:`EvaluationError` (a ``ValueError``) naming the
problem: missing files or keys, data / GT / prediction of different resolution, a prediction's
``depth_m`` / ``inverse_depth`` / velocities of another per-window shape than (H, W) / (3,) or not numbers, data
and GT of different sequences (non-overlapping times, or different names in ``X_data.hdf5`` / ``Y_gt.hdf5`` /
the prediction's ``source_file``), prediction windows that are not the data's frame windows for the
requested ``dt`` (the message names the offending window and the dt it does span), one frame window given
twice, or GT flow (or depth) times that are not finite and strictly increasing.

Output, in ``out_dir`` (written atomically; nothing half-written):

* ``metrics.json``::

    {"format": "cmax-metrics", "format_version": 1, "method", "sequence", "dt", "camera",
     "protocol": FlowProtocol.to_dict(), "outdoor": bool, "section": {...} | null,
     "files": {"data", "gt", "pred"}, "pred_attrs": {...},
     "sequence_metrics": {"aee", "outlier_pct", "n_windows", "n_empty", "n_pixels",
                          "n_windows_total", "status_counts", "n_data_frame_windows",
                          "zero_flow_aee", "zero_flow_outlier_pct"},  # absent if no window was scored;
                                               # n_empty: the windows not scored (any status but ok);
                                               # zero_flow_*: zero flow's scores on the same pixels
                                               # ("zero_flow_note" instead where a --resume met windows
                                               # cached by an earlier version)
     "flow_not_evaluated": {"n_windows_total", "status_counts", "n_data_frame_windows"},
                                               # instead of sequence_metrics where no window was scored
     "notes": ["..."],                          # only where something was not scored or was adjusted
     "windows": [{"k", "frame", "t0_s", "t1_s", "status", "aee", "outlier_pct", "n_pixels",
                  "n_events", "zero_flow_aee", "zero_flow_outlier_pct",  # NaN written as null
                  "arre_rad", "arpe_deg", "gt_rotation_rad", "gt_translation_m"}, ...],
                  # the last four on the windows whose egomotion is scored (arpe_deg null where the
                  # window's translation is not: a zero predicted or GT translation)
     "egomotion": {"arpe_deg", "arre_rad", "arre_norm", "n_windows",    # when the result has velocities
                   "arpe_median_deg", "arre_median_rad",
                   "arpe_n_windows"},            # only where fewer windows have a translation to score
     "depth": {"10": m, "20": m, "30": m}, "depth_details": {...},      # when the result has metric depth
     "depth_scale_aligned": {"10": m, ...},   # instead, for a relative (monocular) inverse depth
     "depth_by_rectified_region": {"inside": {"10": m, ...}, "beyond": {...}, "scores": "depth",
                                   "beyond_fraction_of_raw_pixels": f, "calibration": path,
                                   "rectification_maps": "map files" or "computed from the calibration"},
                             # a result solved on rectified events (--rectify): the raw pixels whose
                             # rectified point lies inside / beyond the rectified image, scored apart
                             # (the maps: the calibration folder's files, else computed from it)
     "figures": ["figures/window_00012.png", ...]}

  read by :func:`eval.tables.load_results`.
* ``figures/``: a few windows (:func:`eval.figures.save_window_figure`), with depth their depth maps
  (``depth_KKKKK.png``, :func:`eval.figures.save_depth_figure`) and, with egomotion, the trajectory
  (:func:`eval.figures.save_trajectory_figure`) and each window's errors over the sequence beside its GT
  motion (``egomotion_errors.png``, :func:`eval.figures.save_egomotion_errors_figure`).
* ``.evaluate_commit/``: only between the commit of a new evaluation and the end of its move into place (a
  SIGKILL there): the next evaluation into ``out_dir`` moves the rest of it in first (``_finish_commit``).
* ``.evaluate.lock``: only while an evaluation writes ``out_dir`` (:func:`evaluation_lock`; a killed one's
  stays, locking nothing): a second evaluation into ``out_dir`` at the same time is refused.
* ``.evaluate_parts/``: the per-window cache (``manifest.json`` and ``windows.jsonl``, one JSON
  record per finished window). ``resume=True`` reuses it when the inputs and settings are unchanged
  (otherwise an error says what changed); without ``resume`` it is discarded.

Optional depth and egomotion (used when the result file has these extra per-window arrays):

* ``depth_m`` (K, H, W) metres, or ``inverse_depth`` (K, H, W) 1/m (``depth = 1 / inverse_depth``;
  non-positive values are infinite depth, NaN no estimate): compared with the GT depth frame nearest to ``t0``
  (within half a GT depth interval and :data:`DEPTH_MATCH_SLACK_S`, the GT flow's for a single depth frame; the
  depth times must be finite and
  increasing; ``depth_image_raw`` where the GT file has it, since predictions
  and events are on the raw, unrectified pixel grid, else ``depth_image_rect``; recorded as
  ``depth_details["gt_key"]``) over pixels with events, at 10/20/30 m
  (:func:`eval.metrics.depth_errors`, MVSEC.md section 5; predictions capped at 30 m, below; a NaN or
  -inf prediction at a pixel scored at a threshold leaves the frame out of that threshold's mean only,
  counted in ``depth_details["skipped"]["nonfinite_prediction_<c>m"]``). Depth is scored on the windows the
  result file gives status ``ok`` inside the evaluated section, whether or not their flow could be scored (a
  window ``outside_gt``, ``no_pixels`` or ``pred_nonfinite`` still has its depth scored, and its motion; one
  without events, ``empty_window``, its motion alone), and also on those flagged :data:`DEPTH_ONLY_STATUSES`
  (the stereo solver's ``no_motion_depth``: the camera barely moves, the depth is metric from stereo matching alone);
  ``depth_details["n_depth_only_windows"]`` counts the latter. An ``inverse_depth`` whose file attribute
  ``inverse_depth_unit`` is not ``1/m`` (the monocular solver's relative one,
  :data:`cmax.result_file.RELATIVE_INVERSE_DEPTH_UNIT`; a file without the attribute is taken as metric unless
  its ``method`` is ``egomotion`` or its ``linear_velocity_unit`` a unit vector's,
  :func:`cmax.result_file.inverse_depth_is_metric`) is scored after a per-window median scale
  alignment (the prediction times the median GT / prediction ratio over the scored pixels), as
  ``depth_scale_aligned``, never as metric ``depth`` (the tables show only the latter). Either is capped at
  the largest threshold, :data:`DEPTH_CAP_M` (an infinite prediction is scored there too);
  ``depth_details`` gives ``cap_m`` and ``n_capped_pixels``. A finite negative ``depth_m`` is scored as 0 m, the
  near end of the range (a warning, and ``depth_details["n_negative_pixels_scored_at_0m"]``; before
  2026-12-15 as given, so that one pixel at -1e6 m decided its frame's error).
* ``angular_velocity_rad_per_s`` (K, 3) and optionally ``linear_velocity`` (K, 3) (any unit; only
  the direction is scored): the camera's velocities in its own moving frame, constant over the
  window, so the predicted relative pose is their SE(3) exponential over the window,
  ``R = exp(hat(w) (t1 - t0))``, ``t = V(w (t1 - t0)) v (t1 - t0)`` (:func:`cmax.se3.twist_to_pose`; before
  2026-12-15 ``t = v (t1 - t0)``, which is the velocity's direction, not the window's: about half the
  window's rotation off, 1 deg on the simulated indoor dt = 4 windows); compared
  with ``inv(T_w_c(t0)) T_w_c(t1)`` of the GT poses (``davis/left/pose``, MVSEC's loop-closed trajectory,
  not the LOAM ``odometry``: over one window the two agree up to the odometry's local drift; interpolated,
  :func:`eval.metrics.pose_at`):
  ARRE (rotation-angle norm) and, with ``linear_velocity``, ARPE. The ARPE is over the windows where both
  the predicted and the GT translation are nonzero (``arpe_n_windows`` where that is fewer than
  ``n_windows``); the ARRE is over every window scored (the ``ok`` windows of the depth's rule above that lie
  inside the GT poses' time span, with finite velocities and GT poses). Without ``linear_velocity``, or with
  none of its translations scoreable (a zero-translation baseline; a camera that only rotates, then with
  ``arpe_n_windows`` 0), the ``egomotion`` entry is replaced by ``rotation`` (``arre_rad`` only), which the
  tables show with an empty ARPE cell.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cmax import interrupts
from cmax.atomic import DISK_FULL, sweep_once, temp_prefix, write_text_atomic
from cmax.events import EventsError, _number
from cmax.locks import exclusive_lock
from cmax.mvsec import MvsecData, MvsecFormatError
from cmax.result_file import (
    ResultFileError,
    depth_unit_problem,
    inverse_depth_is_metric,
    read_result,
    read_window_flow,
)
from cmax.se3 import twist_to_pose
from cmax.stereo import NO_MOTION_DEPTH
from eval._checks import flag, real_array
from eval.flow_gt import FlowGTError, propagate_flow_gt
from eval.metrics import (
    GT_ROTATION_TOL,
    MetricsError,
    aggregate_depth_errors,
    depth_errors,
    direction_errors_deg,
    event_count_image,
    flow_error,
    flow_eval_mask,
    pose_at,
    relative_pose,
    rotation_angle_rad,
    rotation_errors_rad,
)
from eval.mvsec_gt import MvsecGT, MvsecGTError, load_evflownet_flow_npz
from eval.protocols import (
    EVALUATED_SECTIONS,
    FlowProtocol,
    ProtocolError,
    get_protocol,
    is_outdoor,
    section_time_range,
)

__all__ = [
    "ALIGNED_DEPTH_CAP_M",
    "DEPTH_CAP_M",
    "DEPTH_MATCH_SLACK_S",
    "LEGACY_RELATIVE_DEPTH_KEY",
    "METRICS_FORMAT",
    "METRICS_VERSION",
    "PARTS_DIR",
    "EvaluationError",
    "depth_key_of",
    "evaluate_flow",
    "match_frame_windows",
    "nearest_depth_frame",
    "sequence_name_from_path",
    "sequence_name_mismatch",
]

METRICS_FORMAT = "cmax-metrics"
METRICS_VERSION = 1
PARTS_DIR = ".evaluate_parts"
_DEPTH_THRESHOLDS = (10.0, 20.0, 30.0)
#: Predicted depth is capped at the evaluation's range, the largest threshold, as the monocular depth
#: evaluations of Zhou et al. (CVPR 2017) and their successors clip theirs to the range they evaluate (80 m
#: on KITTI). Without it, for the median-scaled (relative) depth, one patch whose inverse depth sits at the
#: monocular solver's bound of zero (no parallax) decided the frame: 4e-8 scored 705 m on one window of a
#: fisheye file, while an exact zero (infinite depth) left the frame out of the mean altogether. Metric
#: depth is capped the same way since 2026-12-15: an infinite prediction (a zero inverse depth or
#: disparity) is scored at the cap instead of leaving its frame out (which flattered a method with such
#: pixels), and a finite one beyond it as the cap (on the demo's files only the dt = 4 drive's stereo depth
#: moved: 1.139 -> 1.120 m at 30 m, 0.698 -> 0.698 at 10 m).
DEPTH_CAP_M = max(_DEPTH_THRESHOLDS)
#: The earlier name of :data:`DEPTH_CAP_M` (the cap was the median-scaled depth's alone).
ALIGNED_DEPTH_CAP_M = DEPTH_CAP_M


class EvaluationError(ValueError):
    """Input that makes the whole evaluation impossible (the message names the file and the problem)."""


# ------------------------------------------------------------------------------------------ helpers

def sequence_name_from_path(path: str | os.PathLike) -> str:
    """Sequence name of an MVSEC file name: ``outdoor_day1_data.hdf5`` -> ``outdoor_day1``;
    ``X_gt.hdf5`` and ``X_gt_flow_dist.npz`` -> ``X``; other names -> the stem."""
    stem = Path(path).name
    for suffix in (".hdf5", ".h5", ".npz"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    for tail in ("_gt_flow_dist", "_data", "_gt"):
        if stem.endswith(tail) and len(stem) > len(tail):
            return stem[: -len(tail)]
    return stem


def sequence_name_mismatch(paths: dict, pred_attrs: dict, option: str) -> str | None:
    """The message for files of different sequences, or None: the sequence names
    (:func:`sequence_name_from_path`) of ``paths`` ``{role: path}`` and of the prediction's ``source_file``
    attribute (where it has one) must agree. ``option`` names the switch that turns the check off."""
    names = {role: sequence_name_from_path(path) for role, path in paths.items()}
    src = pred_attrs.get("source_file")
    if isinstance(src, str) and src:
        names["prediction's source_file"] = sequence_name_from_path(src)
    if len(set(names.values())) <= 1:
        return None
    desc = ", ".join(f"{k} {v!r}" for k, v in names.items())
    return (f"the files name different sequences: {desc}; pass matching files (or disable the name check, "
            f"`{option}`, if the files were renamed)")


def _clean(value):
    """JSON-ready copy: NaN/inf -> None, numpy scalars/arrays -> Python, tuples -> lists."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def _json_text(obj) -> str:
    return json.dumps(_clean(obj), indent=1, allow_nan=False) + "\n"


def _write_json_atomic(path: Path, obj) -> None:
    write_text_atomic(path, _json_text(obj))


def _file_id(path: Path) -> dict:
    st = path.stat()
    return {"path": str(path.resolve()), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def _one_line(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def match_frame_windows(frame_ts, t0_s, t1_s, dt: int, tol_s: float = 1e-6) -> tuple[np.ndarray, list[str]]:
    """Frame index ``i`` of each window, checking that window ``k`` runs from frame ``i`` to ``i + dt``.

    Args:
        frame_ts: (M,) grayscale frame times [s] (non-decreasing).
        t0_s, t1_s: (K,) window starts and ends [s].
        dt: frames per window.
        tol_s: time tolerance [s].
    Returns:
        frames: (K,) int64 frame index of each window start (-1 where the start is no frame time);
        problems: one message per window that does not match (empty when all match).
    """
    # (complex times lost their imaginary part or were float()'s bare TypeError, a string tol_s numpy's bare
    # UFuncTypeError)
    ts, t0, t1 = (real_array(name, a, EvaluationError) for name, a in (("frame_ts", frame_ts), ("t0_s", t0_s),
                                                                       ("t1_s", t1_s)))
    try:
        tol_s = _number(tol_s, "tol_s")
    except TypeError as exc:
        raise EvaluationError(str(exc)) from None

    def nearest(t: np.ndarray) -> np.ndarray:
        if ts.size == 0:
            return np.full(t.shape, -1, dtype=np.int64)
        i = np.clip(np.searchsorted(ts, t - tol_s, side="left"), 0, ts.size - 1)
        ok = np.abs(ts[i] - t) <= tol_s
        return np.where(ok, i, -1).astype(np.int64)

    i0 = nearest(t0)
    i1 = nearest(t1)
    problems = []
    for k in range(t0.shape[0]):
        dur_ms = 1e3 * (t1[k] - t0[k])
        where = f"window {k} [{float(t0[k])!r}, {float(t1[k])!r}] ({dur_ms:.2f} ms)"
        if i0[k] < 0:
            problems.append(f"{where} starts at no grayscale frame time")
        elif i1[k] < 0:
            problems.append(f"{where} starts at frame {i0[k]} but ends at no frame time")
        elif i1[k] - i0[k] != dt:
            problems.append(f"{where} spans frames {i0[k]} -> {i1[k]} (dt = {i1[k] - i0[k]}), not dt = {dt}")
    return i0, problems


# ------------------------------------------------------------------------------------------ inputs

class _Inputs:
    """The opened files and everything derived from them that the per-window work needs."""

    def __init__(self, data_path, gt_path, pred_path, dt: int, camera: str, check_names: bool,
                 time_tol_s: float) -> None:
        self.data_path, self.gt_path, self.pred_path = Path(data_path), Path(gt_path), Path(pred_path)
        self.data = self.gt = None
        try:
            self._open(dt, camera, check_names, time_tol_s)
        except BaseException:
            self.close()
            raise

    def _open(self, dt: int, camera: str, check_names: bool, time_tol_s: float) -> None:
        for label, p in (("data", self.data_path), ("GT", self.gt_path), ("prediction", self.pred_path)):
            if not p.is_file():
                raise EvaluationError(f"{p}: {label} file not found")
        try:
            self.data = MvsecData(self.data_path, camera).open()
            for key in ("image_raw_ts", "image_raw_event_inds"):
                if not self.data.has(key):
                    raise EvaluationError(f"{self.data_path}: davis/{camera}/{key}: missing key (needed for "
                                          f"the frame windows)")
            self.frame_ts = self.data.image_ts
        except MvsecFormatError as exc:
            raise EvaluationError(str(exc)) from exc
        try:
            if self.gt_path.suffix.lower() == ".npz":
                self.gt = load_evflownet_flow_npz(self.gt_path)
            else:
                self.gt = MvsecGT(self.gt_path)
            if not isinstance(self.gt, MvsecGT) or self.gt.has("flow_dist"):
                self.gt_ts = np.asarray(self.gt.flow_dist_ts, dtype=np.float64)
                if isinstance(self.gt, MvsecGT) and self.gt.n_flow:  # (a complex or string flow_dist: refused
                    self.gt.flow_dist(0)  # here, naming the file and key, not mid-run as a bare MvsecGTError)
            else:
                raise EvaluationError(f"{self.gt_path}: missing key davis/left/flow_dist (needed for flow)")
            gt_size = self.gt.sensor_size
        except MvsecGTError as exc:
            raise EvaluationError(str(exc)) from exc
        try:
            # (the dense per-window maps, inverse_depth / depth_m, read as each window is scored: held whole they
            # grew with the sequence, 0.36 MB a window, gigabytes for a long MVSEC sequence's frame windows)
            self.pred = read_result(self.pred_path, load_flow=False, lazy_extras=True)
        except ResultFileError as exc:
            raise EvaluationError(str(exc)) from exc

        sizes = {"data": tuple(self.data.sensor_size), "GT": tuple(gt_size),
                 "prediction": tuple(self.pred.sensor_size)}
        if len(set(sizes.values())) > 1:
            desc = ", ".join(f"{k} {v[0]}x{v[1]}" for k, v in sizes.items())
            raise EvaluationError(f"resolution mismatch (H x W): {desc} ({self.data_path}, {self.gt_path}, "
                                  f"{self.pred_path}); the files are not of one sequence/camera")
        self.sensor_size = sizes["data"]
        # the extra arrays the depth and egomotion scores read: a shape of its own is a wrong file, not a window
        # to leave out (it raised deep in the scoring, or was counted as a non-finite depth on every frame)
        for key, shape in (("depth_m", self.sensor_size), ("inverse_depth", self.sensor_size),
                           (depth_key_of(self.pred.extras), self.sensor_size),
                           ("angular_velocity_rad_per_s", (3,)), ("linear_velocity", (3,))):
            arr = self.pred.extras.get(key)
            if arr is not None and tuple(arr.shape[1:]) != tuple(shape):
                want = ", ".join(str(int(s)) for s in (len(self.pred), *shape))
                raise EvaluationError(f"{self.pred_path}: {key} has shape {tuple(arr.shape)}, expected ({want}) "
                                      f"(K windows{', H, W' if len(shape) == 2 else ', 3'})")
            if arr is not None and arr.dtype.kind not in "fiu":  # (strings: numpy's bare ValueError in the scoring)
                raise EvaluationError(f"{self.pred_path}: {key} must hold numbers, got {arr.dtype}")
        problem = depth_unit_problem(self.pred.attrs) if "depth_m" in self.pred.extras else None
        if problem:
            raise EvaluationError(f"{self.pred_path}: {problem}")

        if check_names:
            problem = sequence_name_mismatch({"data": self.data_path, "GT": self.gt_path},
                                             self.pred.attrs, "cmax evaluate --no-name-check")
            if problem:
                raise EvaluationError(problem)
        pred_camera = self.pred.attrs.get("camera")
        if isinstance(pred_camera, str) and pred_camera != camera:
            raise EvaluationError(f"{self.pred_path}: solved on the {pred_camera} camera, but the {camera} "
                                  f"camera is evaluated")
        pred_dt = self.pred.attrs.get("dt_frames")
        if pred_dt is not None and (isinstance(pred_dt, bool)
                                    or not isinstance(pred_dt, (int, float, np.integer, np.floating))
                                    or not float(pred_dt).is_integer() or pred_dt < 1):
            # (a string was int()'s bare ValueError, and 1.5 frames passed as 1)
            raise EvaluationError(f"{self.pred_path}: attribute dt_frames is {pred_dt!r}, not a positive whole number "
                                  "of frames")
        if pred_dt is not None and int(pred_dt) != int(dt):
            raise EvaluationError(f"{self.pred_path}: windows were made with dt = {pred_dt} frames "
                                  f"(attribute dt_frames), but dt = {dt} is evaluated")

        n = self.data.num_events
        if n == 0:
            raise EvaluationError(f"{self.data_path}: davis/{camera}/events is empty")
        self.first_event_t = float(self.data.events_array(0, 1)[0, 2])
        self.last_event_t = float(self.data.events_array(n - 1, n)[0, 2])
        if self.gt_ts.size < 2:
            raise EvaluationError(f"{self.gt_path}: needs at least two GT flow timestamps, "
                                  f"has {self.gt_ts.size}")
        # (repeated or decreasing times made every window outside_gt, a NaN one scored windows near it wrongly:
        # both without a word on the file)
        _check_gt_times(self.gt_path, "timestamps" if self.gt_path.suffix.lower() == ".npz" else
                       "davis/left/flow_dist_ts", self.gt_ts)
        if self.gt_ts[-1] < self.first_event_t or self.gt_ts[0] > self.last_event_t:
            raise EvaluationError(
                f"GT flow times [{self.gt_ts[0]!r}, {self.gt_ts[-1]!r}] s ({self.gt_path}) do not overlap "
                f"the events [{self.first_event_t!r}, {self.last_event_t!r}] s ({self.data_path}): data "
                "and GT of different sequences?")

        frames, problems = match_frame_windows(self.frame_ts, self.pred.t0_s, self.pred.t1_s, dt, time_tol_s)
        if problems:
            spans = {int(m.group(1)) for m in (re.search(r"\(dt = (\d+)\)", p) for p in problems) if m}
            hint = (f"; the prediction looks like dt = {spans.pop()}" if len(spans) == 1 and
                    len(problems) == len(self.pred) else "")
            med = (1e3 * float(np.median(self.frame_ts[dt:] - self.frame_ts[:-dt]))
                   if self.frame_ts.size > dt else float("nan"))
            raise EvaluationError(
                f"{self.pred_path}: {len(problems)} of {len(self.pred)} windows do not match the grayscale "
                f"frame windows of {self.data_path} for dt = {dt} (median {med:.2f} ms): {problems[0]}"
                + (f"; {problems[1]}" if len(problems) > 1 else "") + hint)
        uniq, counts = np.unique(frames, return_counts=True)
        if np.any(counts > 1):  # (every window is a frame window here) each would count in the means as often
            i = int(uniq[counts > 1][0])
            ks = np.flatnonzero(frames == i).tolist()
            raise EvaluationError(
                f"{self.pred_path}: windows {ks} are all frame {i} -> {i + dt} ({int(np.sum(counts - 1))} windows "
                "repeat an earlier one): a window given twice would count twice in the sequence's means; pass a "
                "result with each window once")
        self.frames = frames
        self.frame_ranges = {}  # frame index -> (e0, e1), the events t0 <= t < t1 per the data file
        windows = self.data.frame_windows(dt) if len(self.pred) else []
        # the data's frame windows for dt (frames i -> i + dt), of which a result may hold part (--frame-step)
        self.n_data_windows = max(int(self.frame_ts.size) - dt, 0)
        for i, (_, _, e0, e1) in enumerate(windows):
            self.frame_ranges[i] = (e0, e1)
        self.index_mismatches = 0
        if self.pred.event_i0 is not None and self.pred.event_i1 is not None:
            for k, i in enumerate(frames):
                e0, e1 = self.frame_ranges.get(int(i), (-1, -1))
                p0, p1 = int(self.pred.event_i0[k]), int(self.pred.event_i1[k])
                if p0 >= 0 and p1 >= 0 and (p0, p1) != (e0, e1):
                    self.index_mismatches += 1
            if self.index_mismatches:
                warnings.warn(f"{self.pred_path}: {self.index_mismatches} windows' event_i0/event_i1 "
                              f"differ from the data file's frame windows ({self.data_path}); the data "
                              "file's ranges are used", stacklevel=3)

    def close(self) -> None:
        if self.data is not None:
            self.data.close()
        if isinstance(self.gt, MvsecGT):
            self.gt.close()

    def window(self, k: int):
        """(t0, t1, frame, e0, e1) of window k."""
        i = int(self.frames[k])
        e0, e1 = self.frame_ranges[i]
        return float(self.pred.t0_s[k]), float(self.pred.t1_s[k]), i, e0, e1

    def gt_flow(self, t0: float, t1: float):
        try:  # (a GT flow frame the reader refuses: an error naming the file and key, not a traceback)
            return propagate_flow_gt(self.gt_ts, self.gt.flow_dist, t0, t1)
        except MvsecGTError as exc:
            raise EvaluationError(str(exc)) from exc

    def events(self, e0: int, e1: int):
        try:
            return self.data.events(e0, e1)
        except (MvsecFormatError, EventsError) as exc:
            raise EvaluationError(str(exc)) from exc

    def pred_px(self, k: int, t0: float, t1: float) -> np.ndarray:
        return read_window_flow(self.pred_path, k).astype(np.float64) * (t1 - t0)


# ------------------------------------------------------------------------------------------ flow

def _read_json(path: Path):
    """The JSON document in ``path``, or None where it is missing or unreadable (nothing to keep)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _replace_earlier(out_dir: Path, files: dict, dt: int, protocol: FlowProtocol, camera: str,
                     overwrite: bool) -> list[str]:
    """Refuse (without ``overwrite``) to replace ``out_dir``'s ``metrics.json`` of an evaluation of other
    inputs; returns the figures the earlier one lists (removed once the new one is written, where it did not
    draw them again)."""
    prior = out_dir / "metrics.json"
    old = _read_json(prior)
    if not isinstance(old, dict):
        return []
    diffs = [k for k in ("data", "gt", "pred") if (old.get("files") or {}).get(k) != files[k]]
    now_protocol = json.loads(json.dumps(_clean(protocol.to_dict())))  # as metrics.json holds it
    diffs += [name for name, a, b in (("dt", old.get("dt"), dt), ("protocol", old.get("protocol"), now_protocol),
                                      ("camera", old.get("camera"), camera)) if a != b]
    if diffs and not overwrite:
        which = diffs[0] if len(diffs) == 1 else f"{', '.join(diffs[:-1])} and {diffs[-1]}"
        raise EvaluationError(f"{prior} holds an evaluation of other inputs (its {which} "
                              f"{'differs' if len(diffs) == 1 else 'differ'}); pass "
                              "overwrite (`cmax evaluate --overwrite`) to replace it, or use another --out folder")
    return [str(f) for f in old.get("figures") or []]


#: ``out_dir``'s folder of a committed evaluation not yet moved into place (:func:`_finish_commit`)
COMMIT_DIR = ".evaluate_commit"
#: the new ``metrics.json`` there (another name: ``cmax tables`` reads every ``metrics.json`` under a folder)
STAGED_METRICS = "metrics.staged.json"


#: ``out_dir``'s lock file while an evaluation writes it (:func:`evaluation_lock`)
LOCK_FILE = ".evaluate.lock"


@contextlib.contextmanager
def evaluation_lock(out_dir: Path):
    """Hold ``out_dir``'s lock (:data:`LOCK_FILE`, :func:`cmax.locks.exclusive_lock`) while the block runs: a
    second evaluation into ``out_dir`` (from any process) is refused with an :class:`EvaluationError` naming who
    holds it. Two at once discarded each other's parts, and the one that committed last kept the figures of the
    other beside its metrics.json (or failed with a traceback where both committed at once). Unlocked where no
    lock file can be made (a folder not writable): the evaluation's own writes then say why."""
    def refused(holder: str, path: Path) -> EvaluationError:
        return EvaluationError(f"{out_dir}: another evaluation is writing this folder ({holder} holds {path}); wait "
                               "for it to finish or stop it, or choose another output (`cmax evaluate --out`)")

    with exclusive_lock(out_dir, LOCK_FILE, refused, unlocked_where_unwritable=True) as path:
        yield path


def _finish_commit(out_dir: Path) -> None:
    """Move a committed evaluation (``out_dir/COMMIT_DIR``: its ``metrics.json`` as :data:`STAGED_METRICS`, the
    figures it lists and ``drop.json``, the earlier figures it did not draw again) into place: the figures, then
    ``metrics.json``, then the dropped figures removed. Where a SIGKILL stopped this between two renames, the next
    call finishes it (the rename that made COMMIT_DIR was the commit: its files are never half-written)."""
    commit = out_dir / COMMIT_DIR
    if not commit.is_dir():
        return
    staged = _read_json(commit / STAGED_METRICS)
    if isinstance(staged, dict):  # (else moved in already)
        for rel in staged.get("figures") or []:
            if (commit / rel).is_file():
                (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                os.replace(commit / rel, out_dir / rel)
        os.replace(commit / STAGED_METRICS, out_dir / "metrics.json")
    _drop_old_figures(out_dir, _read_json(commit / "drop.json") or [], [])
    shutil.rmtree(commit)


def _drop_old_figures(out_dir: Path, old: list[str], new: list[str]) -> None:
    """Remove the figures an evaluation replaced (listed by its ``metrics.json``, drawn in ``figures/``) that
    the new one did not draw again: none is left to mislead."""
    folder = (out_dir / "figures").resolve()
    for rel in set(old) - set(new):
        path = (out_dir / rel).resolve()
        if path.parent == folder and path.suffix == ".png" and path.is_file():
            path.unlink()


def _evaluate_window(inp: _Inputs, k: int, protocol: FlowProtocol, outdoor: bool, section) -> dict:
    t0, t1, frame, e0, e1 = inp.window(k)
    rec = {"k": int(k), "frame": int(frame), "t0_s": t0, "t1_s": t1, "status": "ok", "aee": None,
           "outlier_pct": None, "n_pixels": 0, "n_events": int(max(e1 - e0, 0))}
    status = inp.pred.status[k]
    if status != "ok":
        rec["status"] = f"pred_not_ok: {_one_line(status)}"
        return rec
    if section is not None and not (section[0] <= t0 and t1 <= section[1]):
        rec["status"] = "outside_section"
        return rec
    try:
        gt_px, gt_valid = inp.gt_flow(t0, t1)
    except FlowGTError as exc:
        rec["status"] = f"outside_gt: {_one_line(exc)}"
        return rec
    if e1 <= e0:
        rec["status"] = "empty_window"
        return rec
    ev = inp.events(e0, e1)
    count = event_count_image(ev.x, ev.y, inp.sensor_size)
    pred = inp.pred_px(k, t0, t1)
    try:
        res = flow_error(pred, gt_px, count, protocol, outdoor, gt_valid)
    except MetricsError as exc:
        rec["status"] = f"pred_nonfinite: {_one_line(exc)}"
        return rec
    rec.update(aee=res["aee"], outlier_pct=res["outlier_pct"], n_pixels=int(res["n_pixels"]),
               zero_flow_aee=res["zero_flow_aee"], zero_flow_outlier_pct=res["zero_flow_outlier_pct"])
    if res["n_pixels"] == 0:
        rec["status"] = "no_pixels"
    return rec


def _aggregate(records: list[dict]) -> dict | None:
    counts: dict[str, int] = {}
    for r in records:
        key = r["status"].split(":")[0]
        counts[key] = counts.get(key, 0) + 1
    used = [r for r in records if r["status"] == "ok"]
    if not used:
        return None
    aee = [float(r["aee"]) for r in used]
    out = [float(r["outlier_pct"]) for r in used]
    agg = {"aee": float(np.mean(aee)), "outlier_pct": float(np.mean(out)), "n_windows": len(used),
           "n_empty": len(records) - len(used), "n_pixels": int(sum(r["n_pixels"] for r in used)),
           "n_windows_total": len(records), "status_counts": counts}
    if all(r.get("zero_flow_aee") is not None for r in used):
        agg["zero_flow_aee"] = float(np.mean([r["zero_flow_aee"] for r in used]))
        agg["zero_flow_outlier_pct"] = float(np.mean([r["zero_flow_outlier_pct"] for r in used]))
    else:  # windows cached by an earlier version (a --resume) lack it
        agg["zero_flow_note"] = ("no zero-flow reference: some windows were cached by an earlier version "
                                 "(evaluate again without --resume to score it)")
    return agg


# ------------------------------------------------------------------------------------------ cache

class _Parts:
    """``out_dir/.evaluate_parts``: manifest.json + windows.jsonl (one record per finished window)."""

    def __init__(self, out_dir: Path, manifest: dict, resume: bool) -> None:
        self.dir = out_dir / PARTS_DIR
        self.records: dict[int, dict] = {}
        manifest = json.loads(json.dumps(_clean(manifest)))
        mpath = self.dir / "manifest.json"
        if resume:
            old = _read_json(mpath)
            if old is not None and old != manifest:
                diff = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k))
                raise EvaluationError(f"{out_dir}: cannot resume: the earlier evaluation there used "
                                      f"different {', '.join(diff)}; use another --out folder or run "
                                      "without --resume")
            if old is not None:
                self._load()
        if not self.records:
            if self.dir.exists():
                shutil.rmtree(self.dir)
            self.dir.mkdir(parents=True)
            _write_json_atomic(mpath, manifest)
        self._fh = open(self.dir / "windows.jsonl", "a")  # noqa: SIM115 (closed by close())

    def _load(self) -> None:
        path = self.dir / "windows.jsonl"
        if not path.is_file():
            return
        good = []
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by an interruption
            if isinstance(rec, dict) and "k" in rec:
                self.records[int(rec["k"])] = rec
                good.append(line)
        # rewrite without broken lines, so appends start on a fresh line
        write_text_atomic(path, "".join(g + "\n" for g in good))

    def add(self, rec: dict) -> None:
        self.records[int(rec["k"])] = rec
        self._fh.write(json.dumps(_clean(rec), allow_nan=False) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


# ------------------------------------------------------------------------------------------ depth, egomotion

#: Window statuses whose depth is scored although their flow and motion are not (module docstring).
DEPTH_ONLY_STATUSES = (NO_MOTION_DEPTH,)


#: Slack of "within half a GT depth interval" (s): a microsecond, the events' time resolution. A window starting
#: midway between two depth frames is within half an interval of both; on MVSEC's clock (about 1.5e9 s, float64
#: steps of 2.4e-7 s) the rounding of the times and of the interval put 20 of 99 such windows beyond it.
DEPTH_MATCH_SLACK_S = 1e-6


def nearest_depth_frame(dts: np.ndarray, t0_s: float, half: float) -> int | None:
    """Index of the GT depth frame (times ``dts``) nearest ``t0_s``, or None where it is farther than ``half`` (half
    the depth interval) plus :data:`DEPTH_MATCH_SLACK_S`."""
    j = int(np.argmin(np.abs(dts - t0_s)))
    return None if abs(dts[j] - t0_s) > half + DEPTH_MATCH_SLACK_S else j


def _depth_frame(inp: _Inputs, k: int, key: str, dts: np.ndarray, half: float, raw: bool, align: bool = False):
    """(predicted depth [m], GT depth [m], event mask) of window ``k`` (the GT depth frame nearest its
    start; ``raw``: from ``depth_image_raw``), or None where no GT depth frame is within half a depth
    period or the window has no event. ``align`` (a relative depth: the monocular solver's): the
    prediction times the median ratio GT / prediction over the event pixels with GT depth under the
    largest threshold (all NaN where no such pixel has a finite positive prediction). Either is then
    capped at :data:`DEPTH_CAP_M` (a zero inverse depth, infinitely far, is scored at the cap as well; NaN
    stays NaN), and a finite negative ``depth_m`` is scored as 0 m, the near end of the range (as Zhou et al.
    clip theirs to it), not as given, which made one such pixel's error as large as its value)."""
    t0, t1, _, e0, e1 = inp.window(k)
    j = nearest_depth_frame(dts, t0, half)
    if j is None or e1 <= e0:
        return None
    pred = np.asarray(inp.pred.extras[key][k], dtype=np.float64)
    if key in ("inverse_depth", LEGACY_RELATIVE_DEPTH_KEY):
        with np.errstate(divide="ignore"):  # (NaN, no estimate, stays NaN: NaN > 0 is False)
            pred = np.where(pred > 0, 1.0 / pred, np.where(np.isnan(pred), np.nan, np.inf))
    ev = inp.events(e0, e1)
    mask = event_count_image(ev.x, ev.y, inp.sensor_size) > 0
    gt = inp.gt.depth(j, raw=raw)
    if align:
        with np.errstate(invalid="ignore"):
            use = (mask & np.isfinite(gt) & (gt > 0) & (gt < max(_DEPTH_THRESHOLDS)) & np.isfinite(pred)
                   & (pred > 0))
        pred = pred * float(np.median(gt[use] / pred[use])) if use.any() else np.full_like(pred, np.nan)
    pred = np.minimum(pred, DEPTH_CAP_M)  # (np.minimum keeps NaN)
    with np.errstate(invalid="ignore"):
        pred = np.where(np.isfinite(pred) & (pred < 0), 0.0, pred)  # (-inf stays: left out, as NaN)
    return pred, gt, mask


def _check_gt_times(gt_path, key: str, ts: np.ndarray) -> None:
    """An :class:`EvaluationError` naming ``gt_path`` and ``key`` unless the GT times ``ts`` are finite and strictly
    increasing (the GT depth's and the GT flow's: a NaN or repeated time cannot be matched or interpolated)."""
    steps = np.flatnonzero(np.diff(ts) <= 0)
    if np.all(np.isfinite(ts)) and not steps.size:
        return
    first = (f"; {key}[{int(steps[0])}] = {float(ts[steps[0]])!r}, {key}[{int(steps[0]) + 1}] = "
             f"{float(ts[steps[0] + 1])!r}" if steps.size else "")
    raise EvaluationError(f"{gt_path}: {key} must be finite and strictly increasing ({int(np.sum(~np.isfinite(ts)))} "
                          f"not finite, {steps.size} steps not increasing{first})")


def _depth_times(inp: _Inputs):
    """(GT depth timestamps, half their median spacing, whether they are ``depth_image_raw``'s), or None
    without GT depth. The raw grid's GT is preferred: the predictions and the event mask are indexed by
    the events' own pixels (``--rectify``'s outputs are moved back to that grid). The simulator's pinhole
    files hold only ``depth_image_rect``, and their rectification is the identity; its ``--lens mvsec``
    files, like MVSEC's, hold ``depth_image_raw`` too, and their rectification moves a pixel by up to tens
    of pixels."""
    if not isinstance(inp.gt, MvsecGT):
        return None
    raw = inp.gt.has("depth_image_raw")
    if not raw and not inp.gt.has("depth_image_rect"):
        return None
    dts = inp.gt.depth_raw_ts if raw else inp.gt.depth_ts
    if dts.size == 0:
        return None
    # (a NaN time was every window's nearest frame, and decreasing times matched none: both silently)
    _check_gt_times(inp.gt_path, f"davis/left/{'depth_image_raw_ts' if raw else 'depth_image_rect_ts'}", dts)
    # one depth frame has no spacing of its own: the GT flow's (MVSEC's depth and flow share their times), where it
    # matched every window however far from it
    return dts, 0.5 * float(np.median(np.diff(dts if dts.size > 1 else inp.gt_ts))), raw


def _frame_scores(frame, skipped: dict | None = None) -> dict:
    """:func:`eval.metrics.depth_errors` of one ``(pred, gt, mask)`` frame at each threshold; a NaN or -inf
    prediction (+inf is capped before, :func:`_depth_frame`) at a pixel scored only at 30 m leaves the frame
    out of the 30 m mean alone (counted in ``skipped``)."""
    scores = {}
    for c in _DEPTH_THRESHOLDS:
        try:
            scores.update(depth_errors(*frame, (c,)))
        except MetricsError:
            if skipped is not None:
                name = f"nonfinite_prediction_{int(c)}m"
                skipped[name] = skipped.get(name, 0) + 1
    return scores


def _evaluate_depth(inp: _Inputs, ks: list[int], key: str, align: bool = False,
                    regions: dict | None = None) -> dict | None:
    """The depth errors of windows ``ks`` (``{"depth": {threshold: error}, "details": ...}``); ``align``: of
    the per-window median-scaled prediction (:func:`_depth_frame`), under ``"depth_scale_aligned"``;
    ``regions``: ``{name: (H, W) bool}``, each also scored over its pixels alone, on the same frames (the
    median scale still that of the whole frame), under ``"regions"`` (``{name: {threshold: error}}``, None
    where no frame was scored)."""
    times = _depth_times(inp)
    if times is None:
        return None
    regions = regions or {}
    per_frame, skipped = [], {}
    n_capped = n_negative = 0
    per_region = {name: [] for name in regions}
    for k in ks:
        frame = _depth_frame(inp, k, key, *times, align)
        if frame is None:
            skipped["no_gt_depth_or_events"] = skipped.get("no_gt_depth_or_events", 0) + 1
            continue
        per_frame.append(_frame_scores(frame, skipped))
        with np.errstate(invalid="ignore"):  # scored pixels (at the largest threshold) whose depth reached the cap
            scored = frame[2] & (frame[1] > 0) & (frame[1] < DEPTH_CAP_M)
            n_capped += int(np.sum(scored & (frame[0] >= DEPTH_CAP_M)))
            if key == "depth_m":  # (scored as 0 m by _depth_frame)
                given = np.asarray(inp.pred.extras[key][k], dtype=np.float64)
                n_negative += int(np.sum(scored & np.isfinite(given) & (given < 0)))
        for name, region in regions.items():
            per_region[name].append(_frame_scores((frame[0], frame[1], frame[2] & region)))
    gt_key = "depth_image_raw" if times[2] else "depth_image_rect"
    scale = {"scale": "per-window median of GT / prediction (a relative depth)"} if align else {}
    scale.update(cap_m=DEPTH_CAP_M, n_capped_pixels=n_capped)
    if n_negative:
        scale["n_negative_pixels_scored_at_0m"] = n_negative
        warnings.warn(f"{inp.pred_path}: depth_m is negative at {n_negative} scored pixels; they are scored as 0 m "
                      "(depth_details.n_negative_pixels_scored_at_0m)", stacklevel=3)
    by_region = {name: ({str(int(c)): v["error_m"] for c, v in aggregate_depth_errors(rows).items()}
                        if any(rows) else None) for name, rows in per_region.items()}
    if not any(per_frame):
        return {"details": {"source_key": key, "gt_key": gt_key, **scale, "n_frames": 0, "skipped": skipped},
                "regions": by_region}
    agg = aggregate_depth_errors(per_frame)
    return {"depth_scale_aligned" if align else "depth": {str(int(c)): v["error_m"] for c, v in agg.items()},
            "details": {"source_key": key, "gt_key": gt_key, **scale,
                        "per_threshold": {str(int(c)): v for c, v in agg.items()}, "skipped": skipped},
            "regions": by_region}


def _rectified_region(inp: _Inputs) -> tuple[np.ndarray | None, str, str]:
    """For a result solved on rectified events (its ``rectified_events`` attribute: ``cmax solve --rectify``,
    ``cmax predict --model egodepth`` with ``rectify``), the raw pixels whose rectified point lies inside
    the rectified image, the calibration they come from and where its maps came from ("map files", or
    "computed from the calibration" as the solve records it);
    else (None, why not, or "" for a result on raw pixels, "").

    The maps are those ``cmax solve --rectify`` used: the map files of the calibration the result names
    (``calibration_file`` or ``calibration``) where its folder has any, else computed from that calibration's
    entry of the result's ``camera`` (cam0, cam1 for "right"; an entry without rectification completed by
    :meth:`eval.calibration.CameraCalibration.with_monocular_rectification`; an Event Camera Dataset calib.txt
    of the result's sensor size). (A folder without map files got only a note: no split.)"""
    attrs = inp.pred.attrs
    if not attrs.get("rectified_events"):
        return None, "", ""
    named = attrs.get("calibration_file") or attrs.get("calibration")
    from eval.calibration import (
        CalibrationError,
        calibration_maps,
        computed_rectification_maps,
        find_camchain,
        has_calibration_maps,
        is_calib_txt,
        read_calib_txt,
        read_camera,
    )

    size = tuple(int(v) for v in inp.sensor_size)
    right = attrs.get("camera") == "right"
    kind = "map files"
    try:
        if not named or not Path(str(named)).exists():
            raise CalibrationError(f"{named or 'no calibration'} not found")
        path = find_camchain(named)  # (a camchain yaml, or a calib.txt, as the file or its folder's)
        if has_calibration_maps(path):
            maps = calibration_maps(path, need_right=right, sensor_size=size)
            mx, my = (maps.right_x, maps.right_y) if right else (maps.left_x, maps.left_y)
        else:  # (as cmax solve --rectify: the maps computed from the calibration)
            key = "cam1" if right else "cam0"
            if is_calib_txt(path):
                key = "calib.txt"
                entry = read_calib_txt(path, size)
            else:
                entry = read_camera(path, key)
            mx, my = computed_rectification_maps(entry.with_monocular_rectification(), f"{path}: {key}")
            if mx.shape != size:
                raise CalibrationError(f"{path}: {key}: its resolution is {mx.shape[1]} x {mx.shape[0]} (W x H), the "
                                       f"result's sensor {size[1]} x {size[0]}")
            kind = "computed from the calibration"
    except CalibrationError as exc:
        return None, f"the depth is not scored apart inside and beyond the rectified image: {exc}", ""
    h, w = mx.shape
    with np.errstate(invalid="ignore"):
        inside = (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)
    return inside, str(named), kind


def _depth_figures(inp: _Inputs, ks: list[int], key: str, out_dir: Path, count: int, sequence: str,
                   method: str, align: bool = False) -> list[str]:
    from eval.figures import save_depth_figure

    times = _depth_times(inp)
    if times is None:
        return []
    written = []
    for k in _pick(ks, count):
        frame = _depth_frame(inp, k, key, *times, align)
        if frame is None:
            continue
        t0, t1, first, _, _ = inp.window(k)
        rel = Path("figures") / f"depth_{k:05d}.png"
        save_depth_figure(out_dir / rel, frame[1], frame[0], frame[2], max_depth_m=max(_DEPTH_THRESHOLDS),
                          title=f"{method} on {sequence}, window {k} (frame {first}, {1e3 * (t1 - t0):.1f} ms)"
                          + (", median-scaled" if align else ""))
        written.append(str(rel))
    return written


def checked_gt_poses(gt_path, pts: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(P,) bool: the GT poses that hold no NaN/inf; an :class:`EvaluationError` naming ``gt_path`` where the pose
    times are not strictly increasing (no pose can be interpolated then)."""
    bad = np.flatnonzero(~(np.diff(pts) > 0))
    if bad.size:
        i = int(bad[0])
        raise EvaluationError(f"{gt_path}: davis/left/pose_ts is not strictly increasing ({bad.size} step(s); "
                              f"pose_ts[{i}] = {float(pts[i])!r}, pose_ts[{i + 1}] = {float(pts[i + 1])!r})")
    return np.all(np.isfinite(poses), axis=(1, 2))


def gt_pose_pair(pts: np.ndarray, poses: np.ndarray, finite: np.ndarray, t0: float, t1: float):
    """``(T_w_c(t0), T_w_c(t1))`` interpolated from the GT poses (:func:`eval.metrics.pose_at`), or None where a
    pose they are interpolated from holds NaN/inf (``finite``, :func:`checked_gt_poses`: no GT pose there). The
    times lie inside ``[pts[0], pts[-1]]``."""
    i0 = max(int(np.searchsorted(pts, t0, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(pts, t1, side="left")), pts.size - 1)
    if not finite[i0:i1 + 1].all():
        return None
    return pose_at(pts[i0:i1 + 1], poses[i0:i1 + 1], t0), pose_at(pts[i0:i1 + 1], poses[i0:i1 + 1], t1)


def _evaluate_egomotion(inp: _Inputs, ks: list[int]) -> dict | None:
    if not isinstance(inp.gt, MvsecGT) or not inp.gt.has("pose"):
        return None
    pts, poses = inp.gt.pose_ts, inp.gt.poses()
    if pts.size < 2:
        return None
    finite = checked_gt_poses(inp.gt_path, pts, poses)
    rotation, note = pose_frame_rotation(inp.pred.attrs, inp.gt.pose_frame, str(inp.gt_path))
    out = egomotion_scores([inp.window(k)[:2] for k in ks], ks, inp.pred.extras["angular_velocity_rad_per_s"],
                           inp.pred.extras.get("linear_velocity"), pts, poses, finite, rotation)
    if note:
        out["frame_note"] = note
    return out


def pose_frame_rotation(attrs: dict, pose_frame: str, poses_name: str) -> tuple[np.ndarray | None, str]:
    """(``frame_rotation`` for :func:`egomotion_scores`, a note saying what was done) for a result against poses of
    ``pose_frame`` ("camera": MVSEC's and TUM files'; "rectified": the simulator's): a result on rectified events
    scored against camera-frame poses is turned into the camera's frame by its calibration's rectification."""
    if pose_frame != "camera" or not attrs.get("rectified_events"):
        return None, ""
    rotation, why = result_rectification(attrs)
    if rotation is None:
        return None, (f"the result was solved on rectified events and {poses_name}'s poses are of the camera's own "
                      f"frame, but its calibration cannot be read ({why}): its motion is scored as it is, off by the "
                      "rectification's rotation")
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))
    return rotation, (f"the result's motion (of the rectified frame, --rectify) turned into the camera's own frame of "
                      f"{poses_name}'s poses by its calibration's rectification_matrix ({angle:.2f} deg)")


def result_rectification(attrs: dict, sensor_size=None) -> tuple[np.ndarray | None, str]:
    """For a result solved on rectified events (its ``rectified_events`` attribute), the rotation ``R`` from its
    camera's frame to the rectified one (``X_rect = R X_cam``: the ``rectification_matrix`` of the calibration it
    names, ``calibration_file`` or ``calibration``, cam0, or cam1 for ``camera`` "right"; identity for an entry
    without one, the monocular convention, and for an Event Camera Dataset calib.txt) and ""; ``(None, why)`` where
    that calibration cannot be read or its matrix is no rotation (``R^T R`` off the identity by more
    than :data:`eval.metrics.GT_ROTATION_TOL`; one within it, rounded, is taken as its nearest rotation); ``(None,
    "")`` for a result on raw pixels. Its velocities are of the
    rectified frame, the frame the solver's rectified camera has."""
    if not attrs.get("rectified_events"):
        return None, ""
    from eval.calibration import CalibrationError, find_camchain, is_calib_txt, read_camera

    named = attrs.get("calibration_file") or attrs.get("calibration")
    try:
        if not named or not Path(str(named)).exists():
            raise CalibrationError(f"{named or 'no calibration'} not found")
        path = find_camchain(named)
        if is_calib_txt(path):
            return np.eye(3), ""
        key = "cam1" if attrs.get("camera") == "right" else "cam0"
        entry = read_camera(path, key)
    except CalibrationError as exc:
        return None, str(exc)
    r = entry.rectification_matrix
    if r is None:
        return np.eye(3), ""
    # (a matrix written to 5 decimals is a rotation only to about 1e-5, which egomotion_scores refused, and the
    # whole evaluation with it: its nearest rotation is taken)
    r = np.asarray(r, dtype=np.float64)
    off = float(np.abs(r.T @ r - np.eye(3)).max())
    if not (off <= GT_ROTATION_TOL and np.linalg.det(r) > 0):
        return None, (f"{path}: {key}: rectification_matrix is not a rotation (R^T R off the identity by {off:.3g}, "
                      f"det {float(np.linalg.det(r)):.6g})")
    if off <= 1e-9:
        return r, ""
    u, _, vt = np.linalg.svd(r)
    return u @ vt, ""


def egomotion_scores(spans, ks, w, v, pts: np.ndarray, poses: np.ndarray, finite: np.ndarray,
                     frame_rotation: np.ndarray | None = None) -> dict:
    """ARRE / ARPE of windows ``ks`` (their ``(t0, t1)`` in ``spans``) of a result's angular velocities ``w`` (K, 3)
    and linear velocities ``v`` (K, 3, or None: a rotation result) against the GT camera poses ``poses``
    (``T_world_cam``, (P, 4, 4), at ``pts``; ``finite``: :func:`checked_gt_poses`). Windows beyond the poses, with
    NaN predictions or no finite GT pose around them are not scored. ``frame_rotation``: ``R`` with ``X_pred = R
    X_gt`` where the velocities are of another frame than the poses (a result on rectified events against poses
    of the camera's own frame: :func:`result_rectification`); each window's predicted motion is turned into the
    poses' frame (``R^T rot R``, ``R^T t``) before it is scored. Returns ``{"rotation": ...}`` or ``{"egomotion":
    ..., "trajectory": ...}`` with ``"per_window"`` (the layout of ``metrics.json``)."""
    if frame_rotation is not None:
        frame_rotation = np.asarray(frame_rotation, dtype=np.float64)
        if frame_rotation.shape != (3, 3) or not np.allclose(frame_rotation @ frame_rotation.T, np.eye(3), atol=1e-6):
            raise EvaluationError(f"frame_rotation must be a (3, 3) rotation, got {frame_rotation!r}")
    r_pred, r_gt, t_pred, t_gt, used, traj, t_used = [], [], [], [], [], [], []
    gt_step_m = []
    for (t0, t1), k in zip(spans, ks, strict=True):
        if not (pts[0] <= t0 and t1 <= pts[-1]):
            continue
        wk = np.asarray(w[k], dtype=np.float64)
        vk = None if v is None else np.asarray(v[k], dtype=np.float64)
        if not np.all(np.isfinite(wk)) or (vk is not None and not np.all(np.isfinite(vk))):
            continue
        pair = gt_pose_pair(pts, poses, finite, t0, t1)
        if pair is None:
            continue  # no GT pose there (NaN in the GT file)
        T0, T1 = pair
        rel = relative_pose(T0, T1)
        rot, step = twist_to_pose(wk, np.zeros(3) if vk is None else vk, t1 - t0)
        if frame_rotation is not None:  # (the motion of the rectified frame, as the camera's own)
            rot, step = frame_rotation.T @ rot @ frame_rotation, frame_rotation.T @ step
        r_pred.append(rot)
        r_gt.append(rel[:3, :3])
        used.append(k)
        gt_step_m.append(float(np.linalg.norm(rel[:3, 3])))
        # the translation direction is defined only where both translations are nonzero (a zero-velocity
        # prediction, or a camera that only rotates); the rotation is scored either way
        if np.linalg.norm(step) > 0 and np.linalg.norm(rel[:3, 3]) > 0:
            t_pred.append(step)
            t_gt.append(rel[:3, 3])
            t_used.append(k)
        traj.append((t0, t1, T0, T1, r_pred[-1], step))
    if not used:
        return {"rotation": {"arre_rad": None, "n_windows": 0}}
    rot_err = rotation_errors_rad(np.array(r_pred), np.array(r_gt), "angle")
    dir_err = direction_errors_deg(np.array(t_pred), np.array(t_gt)) if t_pred else np.zeros(0)
    # each scored window's own errors (into its metrics.json record) and the GT motion they are measured on
    by_k = dict(zip(t_used, dir_err.tolist(), strict=True))
    per_window = {k: {"arre_rad": float(rot_err[i]), "arpe_deg": by_k.get(k),
                      "gt_rotation_rad": float(rotation_angle_rad(r_gt[i])), "gt_translation_m": gt_step_m[i]}
                  for i, k in enumerate(used)}
    out = {"arre_rad": float(np.mean(rot_err)), "arre_norm": "angle", "n_windows": len(used),
           "arre_median_rad": float(np.median(rot_err))}
    if t_pred:
        out["arpe_deg"] = float(np.mean(dir_err))
        out["arpe_median_deg"] = float(np.median(dir_err))
        if len(t_pred) < len(used):
            out["arpe_n_windows"] = len(t_pred)
        return {"egomotion": out, "trajectory": traj, "per_window": per_window}
    if v is not None:
        out["arpe_n_windows"] = 0  # translations predicted, none scoreable (a zero velocity or no GT translation)
    return {"rotation": out, "per_window": per_window}


def _trajectory(traj, tol_s: float):
    """GT and estimated positions at the ends of a chain of non-overlapping windows. The estimate
    composes the predicted relative poses, each translation scaled to the GT translation length (a
    monocular estimate has no scale); it restarts from the GT pose after a gap between windows."""
    gt_xyz, est_xyz, ts = [], [], []
    last_t1, T_est = None, None
    for t0, t1, T0, T1, R, t in traj:
        if last_t1 is not None and t0 < last_t1 - tol_s:
            continue  # overlaps the previous window (dt > frame step)
        if last_t1 is None or abs(t0 - last_t1) > tol_s:
            T_est = T0.copy()
            gt_xyz.append(T0[:3, 3])
            est_xyz.append(T_est[:3, 3].copy())
            ts.append(t0)
        rel_gt = relative_pose(T0, T1)
        step = np.eye(4)
        step[:3, :3] = R
        n = np.linalg.norm(t)
        step[:3, 3] = t / n * np.linalg.norm(rel_gt[:3, 3]) if n > 0 else 0.0
        T_est = T_est @ step
        gt_xyz.append(T1[:3, 3])
        est_xyz.append(T_est[:3, 3].copy())
        ts.append(t1)
        last_t1 = t1
    return np.array(gt_xyz), np.array(est_xyz), np.array(ts)


# ------------------------------------------------------------------------------------------ figures

def _pick(ks: list[int], count: int) -> list[int]:
    if count <= 0 or not ks:
        return []
    idx = np.unique(np.linspace(0, len(ks) - 1, min(count, len(ks))).round().astype(int))
    return [ks[i] for i in idx]


def _window_figures(inp: _Inputs, records: dict, protocol, outdoor, out_dir: Path, count: int,
                    sequence: str, method: str, dt: int) -> list[str]:
    from eval.figures import save_window_figure

    ok = sorted(k for k, r in records.items() if r["status"] == "ok")
    written = []
    for k in _pick(ok, count):
        t0, t1, frame, e0, e1 = inp.window(k)
        gt_px, gt_valid = inp.gt_flow(t0, t1)
        ev = inp.events(e0, e1)
        count_img = event_count_image(ev.x, ev.y, inp.sensor_size)
        flow = read_window_flow(inp.pred_path, k).astype(np.float64)
        mask = flow_eval_mask(gt_px, count_img, protocol, outdoor, gt_valid)
        rec = records[k]
        rel = Path("figures") / f"window_{k:05d}.png"
        save_window_figure(out_dir / rel, gt_px, flow * (t1 - t0), count_img, mask, events=ev,
                           flow_px_per_s=flow, t_ref_s=t0,
                           title=f"{method} on {sequence}, window {k} (frames {frame} -> {frame + dt}, "
                                 f"{1e3 * (t1 - t0):.1f} ms): AEE {rec['aee']:.3f} px, "
                                 f"{rec['outlier_pct']:.1f} % outliers ({protocol.name})")
        written.append(str(rel))
    return written


# ------------------------------------------------------------------------------------------ runner

def _warn_outside_flow_region(attrs: dict, region: np.ndarray, protocol: str, pred_path: Path) -> None:
    """Warn where the protocol scores pixels outside the result's ``flow_region`` (``cmax predict``'s crop,
    with zero flow written outside it: ``flow_outside_region = "zero"``), which then count as zero flow."""
    box = attrs.get("flow_region")
    if box is None or attrs.get("flow_outside_region") != "zero":
        return
    if (not isinstance(box, (list, tuple)) or len(box) != 4
            or not all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                    and math.isfinite(v) for v in box)):
        # (a bare ValueError of the unpacking or int(), naming nothing)
        raise EvaluationError(f"{pred_path}: attribute flow_region is {box!r}, not four numbers (x0, y0, w, h)")
    x0, y0, w, h = (int(v) for v in box)
    inside = np.zeros_like(region)
    inside[max(y0, 0):y0 + h, max(x0, 0):x0 + w] = True
    outside = int(np.count_nonzero(region & ~inside))
    if outside:
        warnings.warn(f"the result's flow covers only its flow_region (x0, y0, w, h) = ({x0}, {y0}, {w}, {h}), "
                      f"zero outside; protocol {protocol!r} scores {outside} pixels outside it, as zero flow "
                      "(use the evflownet protocol, whose crop is the central 256 x 256, or predict with "
                      "--full-sensor)", stacklevel=3)


#: Where a monocular egomotion result of before 2026-12-14 holds its (relative) inverse depth: it had no
#: ``inverse_depth``. (The stereo solver's files hold one beside it: the windows its stereo step flagged.)
LEGACY_RELATIVE_DEPTH_KEY = "relative_inverse_depth"


def depth_key_of(extras) -> str | None:
    """The per-window array a result's depth is scored from: ``depth_m``, else ``inverse_depth``, else, in a
    monocular result of an earlier cmax that had neither, :data:`LEGACY_RELATIVE_DEPTH_KEY`; None without one."""
    return next((key for key in ("depth_m", "inverse_depth", LEGACY_RELATIVE_DEPTH_KEY) if key in extras), None)


def _not_scored(metrics: dict, text: str) -> None:
    """A score the result holds the arrays for that cannot be made: a warning and a note in ``metrics``."""
    metrics.setdefault("notes", []).append(text)
    warnings.warn(text, stacklevel=3)


def _evaluate_extras_and_draw(inp: _Inputs, metrics: dict, records: list, by_k: dict, eligible: list, sec,
                              protocol, outdoor: bool, stage: Path, figures: int, sequence: str, method: str,
                              dt: int, time_tol_s: float) -> list[str]:
    """Depth and egomotion scores into ``metrics``; the figures drawn under ``stage`` (paths relative to it,
    ``figures/...``): the window figures first, then depth and trajectory."""
    fig_paths: list[str] = []
    depth_key = depth_key_of(inp.pred.extras)
    if depth_key == LEGACY_RELATIVE_DEPTH_KEY:  # (it was left unscored without a word)
        metrics.setdefault("notes", []).append(
            f"the result's depth is its {depth_key} (a monocular solve of before 2026-12-14, which had no "
            "inverse_depth): scored as a relative inverse depth, median-scaled, as depth_scale_aligned")
    if depth_key is not None:
        # windows whose depth is scored although their flow and motion are not (a flag of their own)
        depth_only = [r["k"] for r in records
                      if r["status"] in {f"pred_not_ok: {s}" for s in DEPTH_ONLY_STATUSES}
                      and (sec is None or (sec[0] <= r["t0_s"] and r["t1_s"] <= sec[1]))]
        depth_ks = sorted(eligible + depth_only)
        # the monocular solver's inverse depth has no metric scale: scored median-scaled, apart
        align = depth_key == LEGACY_RELATIVE_DEPTH_KEY or (depth_key == "inverse_depth"
                                                           and not inverse_depth_is_metric(inp.pred.attrs))
        # a result solved on rectified events: its depth also scored apart at the raw pixels whose rectified
        # point lies inside the rectified image and at those beyond it (a fisheye's periphery: on the
        # rectified image no events there, the depth the border's; measured on a covering canvas)
        inside, source, maps_kind = _rectified_region(inp)
        d = _evaluate_depth(inp, depth_ks, depth_key, align,
                            None if inside is None else {"inside": inside, "beyond": ~inside})
        if d is None:
            _not_scored(metrics, f"the result's {depth_key} is not scored: {inp.gt_path} holds no GT depth "
                                 "(davis/left/depth_image_raw or depth_image_rect)")
        else:
            for name in ("depth", "depth_scale_aligned"):
                if name in d:
                    metrics[name] = d[name]
            metrics["depth_details"] = {**d["details"], "n_depth_only_windows": len(depth_only)}
            if depth_ks and not any(name in d for name in ("depth", "depth_scale_aligned")):  # (no window: no note)
                skipped = d["details"].get("skipped") or {}
                _not_scored(metrics, f"the result's {depth_key} is not scored: none of its {len(depth_ks)} windows "
                                     "has a GT depth frame within half a depth interval of its start and events "
                                     f"(depth_details.skipped: {skipped})")
            if inside is not None:
                metrics["depth_by_rectified_region"] = {
                    **d["regions"], "scores": "depth_scale_aligned" if align else "depth",
                    "beyond_fraction_of_raw_pixels": float(np.mean(~inside)), "calibration": source,
                    "rectification_maps": maps_kind}
            elif source:
                metrics.setdefault("notes", []).append(source)
            if figures > 0:
                fig_paths += _depth_figures(inp, depth_ks, depth_key, stage, figures, sequence, method,
                                            align)
    if "linear_velocity" in inp.pred.extras and "angular_velocity_rad_per_s" not in inp.pred.extras:
        _not_scored(metrics, "the result's linear_velocity is not scored: it has no angular_velocity_rad_per_s (a "
                             "window's pose needs both)")
    if "angular_velocity_rad_per_s" in inp.pred.extras:
        e = _evaluate_egomotion(inp, eligible)
        if e is None:
            _not_scored(metrics, f"the result's velocities are not scored: {inp.gt_path} holds no GT poses "
                                 "(davis/left/pose, two at least)")
        elif e.get("frame_note"):
            metrics.setdefault("notes", []).append(e["frame_note"])
            if "turned into" not in e["frame_note"]:
                warnings.warn(e["frame_note"], stacklevel=2)
        if e is not None and "egomotion" in e:
            metrics["egomotion"] = e["egomotion"]
            gt_xyz, est_xyz, ts = _trajectory(e["trajectory"], time_tol_s)
            if figures > 0 and gt_xyz.shape[0] >= 2:
                from eval.figures import save_trajectory_figure

                rel = Path("figures") / "trajectory.png"
                save_trajectory_figure(stage / rel, gt_xyz, est_xyz, ts,
                                       title=f"{method} on {sequence}")
                fig_paths.append(str(rel))
        elif e is not None:
            metrics["rotation"] = e["rotation"]
        per_window = (e or {}).get("per_window") or {}
        # each scored window's own errors in its record (copies: the records are the evaluation cache's)
        for i, r in enumerate(records):
            if r["k"] in per_window:
                records[i] = {**r, **per_window[r["k"]]}
        if figures > 0 and per_window:
            from eval.figures import save_egomotion_errors_figure

            scored = [r for r in records if r["k"] in per_window]
            rel = Path("figures") / "egomotion_errors.png"
            save_egomotion_errors_figure(
                stage / rel, [0.5 * (r["t0_s"] + r["t1_s"]) for r in scored],
                [np.nan if r["arpe_deg"] is None else r["arpe_deg"] for r in scored],
                [r["arre_rad"] for r in scored], [r["gt_translation_m"] for r in scored],
                [r["gt_rotation_rad"] for r in scored], title=f"{method} on {sequence}")
            fig_paths.append(str(rel))
    if figures > 0:
        fig_paths = _window_figures(inp, by_k, protocol, outdoor, stage, figures, sequence, method, dt) + fig_paths
    return fig_paths


def evaluate_flow(data_path, gt_path, pred_path, dt: int, protocol: str | FlowProtocol = "standard",
                  out_dir=None, method: str | None = None, sequence: str | None = None, resume: bool = False,
                  progress: bool = True, *, camera: str = "left", section: str = "auto", figures: int = 3,
                  check_names: bool = True, time_tol_s: float = 1e-6, overwrite: bool = False) -> dict:
    """Evaluate a result file's flow (and depth / egomotion when present) against MVSEC-layout GT.

    Args:
        data_path: MVSEC ``*_data.hdf5`` (events, ``image_raw_ts``, ``image_raw_event_inds``).
        gt_path: ``*_gt.hdf5`` (``flow_dist``, ``flow_dist_ts``; depth/pose optional) or EV-FlowNet's
            ``*_gt_flow_dist.npz``.
        pred_path: result file (:mod:`cmax.result_file`) with windows from frame ``i`` to ``i + dt``.
        dt: frames per window (1 or 4 in the paper; any positive integer accepted).
        protocol: "standard", "evflownet" or a :class:`eval.protocols.FlowProtocol`.
        out_dir: folder for ``metrics.json``, ``figures/`` and the cache (required).
        method: row label in tables (default the result's ``method`` attribute, else its file stem).
        sequence: sequence name (default from the data file name, ``X_data.hdf5`` -> ``X``); decides
            outdoor hood cropping and the evaluated section.
        resume: reuse finished windows of an earlier, interrupted run into ``out_dir``.
        progress: tqdm progress bar on stderr.
        camera: "left" (MVSEC's GT is for the left camera; another is refused).
        section: "auto" (restrict to :data:`eval.protocols.EVALUATED_SECTIONS` when the sequence has
            one) or "all".
        figures: number of example windows drawn into ``out_dir/figures`` (0: none).
        check_names: reject files whose names give different sequences.
        time_tol_s: tolerance when matching window times to frame times [s].
        overwrite: replace an earlier evaluation of other inputs (files, ``dt``, protocol or camera) in
            ``out_dir``; without it (or ``resume``) that is refused, so that no evaluation is lost. An
            earlier evaluation of the same inputs is replaced either way.
    Returns:
        The ``metrics.json`` content (see the module docstring) plus ``"path"`` (the file written).
    Raises:
        EvaluationError: see the module docstring.
    """
    if out_dir is None:
        raise EvaluationError("out_dir is required")
    # (a truthy string was taken as True: overwrite="no" replaced an earlier evaluation, resume="no" resumed)
    resume, progress, check_names, overwrite = (flag(name, value, EvaluationError) for name, value in (
        ("resume", resume), ("progress", progress), ("check_names", check_names), ("overwrite", overwrite)))
    if isinstance(dt, bool) or not isinstance(dt, (int, np.integer)) or dt < 1:
        raise EvaluationError(f"dt must be a positive number of frames, got {dt!r}")
    dt = int(dt)
    if section not in ("auto", "all"):
        raise EvaluationError(f"section must be 'auto' or 'all', got {section!r}")
    if camera != "left":
        # (the GT file's flow, depth and poses are davis/left's, MVSEC's and the simulator's alike: the right
        # camera's events and result were scored against the left camera's GT, without a word)
        raise EvaluationError(f"camera must be 'left', got {camera!r}: the ground truth (davis/left/flow_dist, "
                              "depth and pose) is the left camera's; evaluate a result of the left camera")
    # (a string figures count failed after every window was scored, 2.5 in numpy's linspace, True drew one; a
    # string time_tol_s was a bare TypeError of the frame matching, a NaN or negative one refused every window as
    # "starts at no grayscale frame time")
    try:
        figures = _number(figures, "figures", integer=True)
        time_tol_s = _number(time_tol_s, "time_tol_s")
    except TypeError as exc:
        raise EvaluationError(str(exc)) from None
    if figures < 0:
        raise EvaluationError(f"figures must be >= 0, got {figures}")
    if not (math.isfinite(time_tol_s) and time_tol_s >= 0):
        raise EvaluationError(f"time_tol_s must be a finite number of seconds >= 0, got {time_tol_s}")
    if isinstance(protocol, str):
        try:
            protocol = get_protocol(protocol)
        except ProtocolError as exc:
            raise EvaluationError(str(exc)) from exc
    elif not isinstance(protocol, FlowProtocol):
        raise EvaluationError(f"protocol must be a name or a FlowProtocol, got {type(protocol).__name__}")
    out_dir = Path(out_dir)
    for p in (data_path, gt_path, pred_path):
        if out_dir.exists() and Path(p).resolve() == out_dir.resolve():
            raise EvaluationError(f"out_dir {out_dir} is one of the input files")

    inp = _Inputs(data_path, gt_path, pred_path, dt, camera, check_names, time_tol_s)
    held = contextlib.ExitStack()
    try:
        sequence = sequence or sequence_name_from_path(inp.data_path)
        method = method or str(inp.pred.attrs.get("method") or inp.pred_path.stem)
        outdoor = is_outdoor(sequence)
        try:
            region = protocol.region_mask(inp.sensor_size, outdoor)
        except ProtocolError as exc:
            raise EvaluationError(f"protocol {protocol.name!r}: {exc}") from exc
        _warn_outside_flow_region(inp.pred.attrs, region, protocol.name, inp.pred_path)
        if inp.pred.attrs.get("flow_grid") == "rectified":  # (cmax solve --rectify-map: DSEC's grid)
            warnings.warn(f"{inp.pred_path}: its flow is on the rectified image (--rectify-map), MVSEC's GT flow "
                          "on the raw pixel grid: they differ by the lens's distortion (for DSEC's GT: cmax "
                          "evaluate-dsec-flow)", stacklevel=2)
        sec = None
        sec_info = None
        if section == "auto" and sequence in EVALUATED_SECTIONS:
            try:
                sec = section_time_range(sequence, first_event_t_s=inp.first_event_t, gt_ts=inp.gt_ts)
            except ProtocolError as exc:
                raise EvaluationError(f"{inp.gt_path}: {exc} (evaluate every window with section='all', "
                                      "cmax evaluate --all-windows)") from exc
            s = EVALUATED_SECTIONS[sequence]
            sec_info = {"kind": s.kind, "start": s.start, "stop": s.stop, "t_start_s": sec[0],
                        "t_end_s": sec[1]}
        manifest = {"data": _file_id(inp.data_path), "gt": _file_id(inp.gt_path),
                    "pred": _file_id(inp.pred_path), "dt": dt, "camera": camera,
                    "protocol": protocol.to_dict(), "sequence": sequence, "outdoor": outdoor,
                    "section": sec_info, "time_tol_s": time_tol_s}
        held.enter_context(evaluation_lock(out_dir))  # (one evaluation at a time writes out_dir)
        _finish_commit(out_dir)  # an earlier evaluation stopped (SIGKILL) while it was moved into place
        # a resume checks its inputs against the parts' manifest; without parts to resume, as a new run. Either
        # way the earlier metrics.json's figures are dropped where not drawn again (a resume left them beside the
        # new metrics.json: a --figures 5 evaluation resumed with --figures 2 kept 3 figures it listed no more)
        resuming = resume and _read_json(out_dir / PARTS_DIR / "manifest.json") is not None
        old_figures = _replace_earlier(
            out_dir, {k: str(getattr(inp, f"{k}_path").resolve()) for k in ("data", "gt", "pred")}, dt, protocol,
            camera, overwrite or resuming)
        out_dir.mkdir(parents=True, exist_ok=True)
        parts = _Parts(out_dir, manifest, resume)
        try:
            todo = [k for k in range(len(inp.pred)) if k not in parts.records]
            bar = tqdm(total=len(inp.pred), initial=len(inp.pred) - len(todo), disable=not progress,
                       desc=f"cmax evaluate {sequence} dt={dt}", unit="win", leave=False)
            with bar:
                for k in todo:
                    parts.add(_evaluate_window(inp, k, protocol, outdoor, sec))
                    bar.update(1)
                    interrupts.check()  # a Ctrl-C lost on the way stops the run here
        finally:
            parts.close()
        records = [parts.records[k] for k in range(len(inp.pred))]
        metrics = {"format": METRICS_FORMAT, "format_version": METRICS_VERSION, "method": method,
                   "sequence": sequence, "dt": dt, "camera": camera, "protocol": protocol.to_dict(),
                   "outdoor": outdoor, "section": sec_info,
                   "files": {"data": str(inp.data_path.resolve()), "gt": str(inp.gt_path.resolve()),
                             "pred": str(inp.pred_path.resolve())},
                   "pred_attrs": inp.pred.attrs}
        agg = _aggregate(records)
        if agg is not None:
            metrics["sequence_metrics"] = agg
        else:
            counts: dict[str, int] = {}
            for r in records:
                counts[r["status"].split(":")[0]] = counts.get(r["status"].split(":")[0], 0) + 1
            metrics["flow_not_evaluated"] = {"n_windows_total": len(records), "status_counts": counts}
        # the data's own frame windows for dt: a result of fewer is scored on those it has, which the count says
        (metrics.get("sequence_metrics") or metrics["flow_not_evaluated"])["n_data_frame_windows"] = inp.n_data_windows
        if inp.index_mismatches:
            metrics["notes"] = [f"{inp.index_mismatches} windows' event_i0/event_i1 differ from the data "
                                "file's frame windows; the data file's ranges were used"]
        # windows eligible for depth / egomotion: the prediction is ok and inside the section
        eligible = [r["k"] for r in records if not r["status"].startswith(("pred_not_ok", "outside_section"))]
        # the figures are drawn into a temporary folder and moved into place with the new metrics.json: an
        # interrupted or failed drawing leaves the earlier evaluation whole, never beside figures it did not draw
        sweep_once(out_dir)  # (the stages of killed runs)
        stage = Path(tempfile.mkdtemp(prefix=temp_prefix("figures"), suffix=".tmp", dir=out_dir))
        try:
            try:
                metrics["figures"] = _evaluate_extras_and_draw(inp, metrics, records, parts.records, eligible, sec,
                                                               protocol, outdoor, stage, figures, sequence, method,
                                                               dt, time_tol_s)
            except MvsecGTError as exc:  # the GT file's depth or poses, read only here
                raise EvaluationError(str(exc)) from exc
            metrics["windows"] = records
            path = out_dir / "metrics.json"
            # the new metrics.json is written whole beside the figures first (a full disk fails here, before
            # anything is replaced), with the earlier figures to drop; the stage's rename to COMMIT_DIR commits
            # them, and _finish_commit moves them in (renames: the figures, then metrics.json), which the next
            # evaluation into out_dir finishes where a SIGKILL stopped it; a Ctrl-C waits for the renames
            try:
                (stage / STAGED_METRICS).write_text(_json_text(metrics), encoding="utf-8")
            except OSError as exc:
                if exc.errno in DISK_FULL:  # (named by its place, not the stage's)
                    raise OSError(exc.errno, f"{exc.strerror or 'No space left on device'} writing {path}") from exc
                raise
            (stage / "drop.json").write_text(json.dumps(sorted(set(old_figures) - set(metrics["figures"]))),
                                             encoding="utf-8")
            with interrupts.deferred():
                _finish_commit(out_dir)  # (none is left: the run finished any at its start)
                os.rename(stage, out_dir / COMMIT_DIR)
                _finish_commit(out_dir)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
        result = json.loads(path.read_text())
        result["path"] = str(path)
        return result
    finally:
        held.close()
        inp.close()
