"""Time-synchronised left / right training samples from MVSEC-format files (real MVSEC or the
simulator's, which writes both cameras), for the egomotion + depth network.

A sample is defined on the **left** camera exactly as :class:`learned.dataset.EventWindowDataset` does
(N consecutive left events, the same indexing, seeded random start and crop per ``[seed, epoch,
index]``; that class's :meth:`~learned.dataset.EventWindowDataset.locate` is reused). Its time span
``[t0, t1]`` (first and last of the N left events) selects the right events with ``t0 <= t <= t1``;
both cameras' events are cropped by the **same** window (rectified cameras share the pixel grid),
both volumes span ``[t0, t1]`` and both use ``tau = (t - t0) / (t1 - t0)``.

Coordinates must be **rectified**: the simulator's pinhole events already are (identity rectification);
its ``--lens mvsec`` events and real MVSEC events are rectified by the ``rectify`` callables
(``{"left": f, "right": g}``, each ``Events -> Events``, e.g. :func:`eval.calibration.rectify_events` with
the scene's maps bound).

A sample: ``{"left": camera sample, "right": camera sample, "intrinsics_left", "intrinsics_right"
(4,) float64 (fx, fy, cx, cy) of the crop, "baseline_m", "cx_offset_px" (cx_left - cx_right)}``, a
camera sample holding the keys of an :class:`~learned.dataset.EventWindowDataset` sample.
:func:`collate_stereo_windows` batches them (:func:`learned.dataset.collate_event_windows` per camera).

Depth teacher (optional, ``teacher_files``: one result file of ``cmax solve DATA --method
stereo-egomotion --window-events N --calib C`` per data file, no ground truth): each sample then also
holds ``teacher_disparity`` (1, h, w) float32, the classical stereo solver's metric inverse depth of
the sample's window (``inverse_depth``, 1/m) as left-camera disparity ``fx b rho`` in px over the crop,
NaN where the solver gave none (a window it flagged, or no finite depth; a ``no_motion_depth`` window, in
which the monocular solve found no motion, has the matched depth all the same and gives it). A result
file's ``inverse_depth`` is on the raw pixel grid, as the raw camera's z (``cmax solve --rectify`` maps it
back there: :class:`cmax.rectified.RectifiedSolver`); where the events are rectified, ``teacher_grid``
(:class:`TeacherOnRectifiedGrid`) carries it onto the rectified grid first. Used by
:func:`learned.egodepth_loss.disparity_teacher_loss`. Where the teacher file also holds the solver's
metric motion (``angular_velocity_rad_per_s``, ``linear_velocity`` [m/s], as every stereo solve writes),
the sample holds ``teacher_pose`` (6,) float32 too: that motion over the sample's span ``t1 - t0`` in the
network's terms (:func:`learned.egodepth_geometry.relative_motion_to_pose` of the relative pose
:func:`cmax.se3.twist_to_pose` gives), NaN for a window the solver flagged (``no_motion_depth`` included). Used by
:func:`learned.egodepth_loss.pose_teacher_loss`.

Checks (errors name the file and the key): the right camera absent (group ``davis/right``) or without
events; the two cameras' event streams covering different times (first or last event more than
``max_time_offset_s`` apart: not synchronised, or files of different lengths); event rates that follow
each other clearly more than ``max_sync_offset_s`` apart (a clock offset within the spans' tolerance,
:mod:`cmax.stereo_sync`); sensors of different
sizes; a right camera without a positive baseline.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from cmax.camera import CameraError, PinholeCamera
from cmax.mvsec import MvsecData, MvsecFormatError
from cmax.result_file import ResultFileError, inverse_depth_is_metric, read_result, read_window_array
from cmax.se3 import twist_to_pose
from cmax.stereo import NO_MOTION_DEPTH
from cmax.stereo_sync import SYNC_TOLERANCE_S, check_stereo_sync, event_span

from .dataset import EventWindowDataset, _check_teacher, check_event_sample, collate_event_windows
from .egodepth_geometry import crop_intrinsics, relative_motion_to_pose
from .volume import event_volume

__all__ = ["StereoEventWindowDataset", "TeacherOnRectifiedGrid", "check_stereo_file", "collate_stereo_windows"]


GAP_BIN_S = 1.0
"""Width of the time bins :func:`check_stereo_file` compares the two cameras' event counts in."""
GAP_MIN_EVENTS = 200
GAP_RATIO = 0.1


GAP_STEPS = 4
"""The bins of :func:`_right_gap` slide by ``1 / GAP_STEPS`` of their width, so a gap of ``1 + 1 / GAP_STEPS``
bins or more always fills one (bins laid end to end missed a gap of up to two bins that straddled an edge)."""


def _right_gap(left: MvsecData, right: MvsecData, t0: float, t1: float) -> tuple[float, float, int, int] | None:
    """The first stretch of ``[t0, t1]`` (bins of about :data:`GAP_BIN_S`, 4-200 of them, sliding by
    ``1 / GAP_STEPS`` of a bin) where the left camera has at least :data:`GAP_MIN_EVENTS` events and the right
    under :data:`GAP_RATIO` times its share of them (the two cameras' overall ratio): ``(start, end, left
    events, right events)``, or None. The stretch is the flagged bins' union less its ends' steps where the
    right camera is not short of events. Event counts come from bisections of the time columns, not from
    reading the events."""
    bins = int(np.clip(np.ceil((t1 - t0) / GAP_BIN_S), 4, 200))
    k = GAP_STEPS
    edges = np.linspace(t0, t1, bins * k + 1)
    edges[-1] = np.nextafter(t1, np.inf)
    cl = np.asarray([left.search_time(t) for t in edges], dtype=np.int64)
    cr = np.asarray([right.search_time(t) for t in edges], dtype=np.int64)
    share = (cr[-1] - cr[0]) / max(int(cl[-1] - cl[0]), 1)
    nl, nr = cl[k:] - cl[:-k], cr[k:] - cr[:-k]  # bin i spans steps i .. i + k - 1
    bad = np.flatnonzero((nl >= GAP_MIN_EVENTS) & (nr < GAP_RATIO * share * nl))
    if bad.size == 0:
        return None
    a = b = int(bad[0])
    flagged = set(bad.tolist())
    while b + 1 in flagged:
        b += 1
    first, last = a, b + k - 1  # the steps the flagged bins cover

    def short(j: int) -> bool:  # step j: the right camera short of events there too
        return bool(cr[j + 1] - cr[j] < GAP_RATIO * share * (cl[j + 1] - cl[j]))

    while first < last and not short(first):
        first += 1
    while last > first and not short(last):
        last -= 1
    return (float(edges[first]), float(min(edges[last + 1], t1)), int(cl[last + 1] - cl[first]),
            int(cr[last + 1] - cr[first]))


def check_stereo_file(left_path: str | os.PathLike, right_path: str | os.PathLike | None = None,
                      max_time_offset_s: float = 0.1,
                      max_sync_offset_s: float = SYNC_TOLERANCE_S) -> tuple[tuple[int, int], int, int]:
    """Check that ``left_path``'s left camera and ``right_path``'s (default the same file) right camera
    form a synchronised pair; returns ``(sensor size (H, W), left events, right events)``.

    Raises:
        cmax.mvsec.MvsecFormatError: a camera absent or without events, different sensor sizes, or event
            streams whose first / last times differ by more than ``max_time_offset_s``, or whose event rates
            clearly follow each other more than ``max_sync_offset_s`` apart
            (:func:`cmax.stereo_sync.check_stereo_sync`; ``inf``: not checked).
        ValueError: ``max_sync_offset_s`` not > 0.

    Warns (UserWarning) of a stretch of time where the right camera has under a tenth of its share of
    events (:func:`_right_gap`: a gap in its stream, which leaves the samples there without a right view).
    """
    left_path = Path(left_path)
    right_path = left_path if right_path is None else Path(right_path)
    left = MvsecData(left_path, "left")
    right = None
    try:
        nl = left.num_events
        # the right camera at the left's size: its own frames must match it, and a right group without
        # frames (or a size attribute) takes it instead of the DAVIS 346 default
        right = MvsecData(right_path, "right", left.sensor_size)
        nr = right.num_events  # raises, naming the file, when davis/right is absent
        if nl < 1:
            raise MvsecFormatError(f"{left_path}: davis/left/events: no events")
        if nr < 1:
            raise MvsecFormatError(f"{right_path}: davis/right/events: no events (a stereo sample needs the right "
                                   "camera's events; outdoor_day-like files without right data cannot be used)")
        (l0, l1), (r0, r1) = event_span(left), event_span(right)
        if abs(l0 - r0) > max_time_offset_s or abs(l1 - r1) > max_time_offset_s:
            raise MvsecFormatError(
                f"{right_path}: davis/right/events: span [{r0:.6f}, {r1:.6f}] s ({r1 - r0:.3f} s), but "
                f"{left_path}: davis/left/events span [{l0:.6f}, {l1:.6f}] s ({l1 - l0:.3f} s): the cameras are "
                f"not time-synchronised (first / last events more than {max_time_offset_s} s apart)")
        check_stereo_sync(left, right, max_sync_offset_s)
        gap = _right_gap(left, right, max(l0, r0), min(l1, r1))
        if gap is not None:
            g0, g1, gl, gr = gap
            # a warning, not an error: the rest of the file trains as it is
            warnings.warn(
                f"{right_path}: davis/right/events: {gr} events in [{g0:.6f}, {g1:.6f}] s, where {left_path}: "
                f"davis/left/events has {gl} (under {GAP_RATIO:g} of the right camera's share over the "
                "sequence): a gap in the right camera's stream; samples there have few or no right events",
                stacklevel=2)
        return left.sensor_size, nl, nr
    finally:
        left.close()
        if right is not None:
            right.close()


def _check_teacher_depth(tpath: Path, data_path: Path,
                         num_events: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A depth teacher must hold the stereo solver's metric ``inverse_depth`` (ValueError naming the key);
    returns which of its windows give a depth teacher (``ok`` and ``no_motion_depth``), which a motion
    teacher (``ok``), and, where the file holds the motion, the (K, 6) angular [rad/s] and linear [m/s]
    velocities of its windows (else None)."""
    try:
        r = read_result(tpath, load_flow=False, lazy_extras=True)  # (its depth maps read per sample)
    except ResultFileError as exc:
        raise ValueError(f"StereoEventWindowDataset: teacher file {tpath}: {exc}") from exc
    extras = r.extras
    if "inverse_depth" not in extras or not inverse_depth_is_metric(r.attrs):
        found = (" (it holds only the monocular relative_inverse_depth: a monocular solve of an earlier version, "
                 "or a stereo solve that solved no window)"
                 if "relative_inverse_depth" in extras else
                 f" (its inverse_depth is {r.attrs.get('inverse_depth_unit')!r}: a monocular solve)"
                 if "inverse_depth" in extras else "")
        raise ValueError(f"StereoEventWindowDataset: teacher file {tpath}: no metric 'inverse_depth' (1/m){found}; "
                         f"a depth teacher is `cmax solve {data_path} --method stereo-egomotion --calib CALIB "
                         f"--window-events {num_events}`")
    motion = None
    if "angular_velocity_rad_per_s" in extras and "linear_velocity" in extras:
        motion = np.hstack([np.asarray(extras["angular_velocity_rad_per_s"], np.float64).reshape(-1, 3),
                            np.asarray(extras["linear_velocity"], np.float64).reshape(-1, 3)])
    status = np.asarray(r.status)
    return np.isin(status, ["ok", NO_MOTION_DEPTH]), status == "ok", motion


class StereoEventWindowDataset(Dataset):
    """Left / right samples (see the module docstring).

    Args:
        files: ``*_data.hdf5`` path(s) holding the left camera (and, by default, the right one).
        left_camera, right_camera: the rectified cameras (:class:`cmax.camera.PinholeCamera`; the right one
            with ``baseline_m`` > 0, e.g. ``PinholeCamera.from_calibration`` of the camchain's cam1).
        num_events, crop, num_bins, seed, random_crop, random_start: as
            :class:`learned.dataset.EventWindowDataset` (samples are drawn on the left camera).
        right_files: the files holding the right camera, one per file (default: the same files).
        rectify: optional ``{"left": f, "right": g}`` rectifying callables ``Events -> Events``.
        max_time_offset_s: tolerance of the synchronisation check of the streams' ends, and
        max_sync_offset_s: of their event rates (:func:`check_stereo_file`).
        teacher_files: optional, one stereo-egomotion result file per data file (see the module
            docstring).
        teacher_grid: with ``rectify`` and ``teacher_files``, required: a callable taking a teacher window's
            (H, W) raw-grid inverse depth to the rectified grid's (:class:`TeacherOnRectifiedGrid`). (Without
            it the raw grid's depth was cropped at the rectified crop's origin: on MVSEC's lenses a teacher
            shifted by several pixels, by more towards the corners.)
    """

    def __init__(self, files: str | os.PathLike | Sequence[str | os.PathLike], left_camera: PinholeCamera,
                 right_camera: PinholeCamera, num_events: int = 30000, crop: tuple[int, int] = (256, 256),
                 num_bins: int = 9, seed: int = 0, random_crop: bool = False, random_start: bool = False,
                 right_files: Sequence[str | os.PathLike] | None = None,
                 rectify: Mapping[str, Callable] | None = None, max_time_offset_s: float = 0.1,
                 max_sync_offset_s: float = SYNC_TOLERANCE_S,
                 teacher_files: Sequence[str | os.PathLike] | None = None,
                 teacher_grid: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        if isinstance(files, (str, os.PathLike)):
            files = [files]
        files = [Path(f) for f in files]
        right = files if right_files is None else [Path(f) for f in right_files]
        if len(right) != len(files):
            raise ValueError(f"right_files has {len(right)} entries for {len(files)} files")
        for cam, name in ((left_camera, "left_camera"), (right_camera, "right_camera")):
            if not isinstance(cam, PinholeCamera):
                raise TypeError(f"{name} must be a cmax.camera.PinholeCamera, got {type(cam).__name__}")
        if not right_camera.baseline_m > 0:
            raise ValueError(f"right_camera.baseline_m must be > 0 (the stereo baseline), got "
                             f"{right_camera.baseline_m}")
        if rectify is not None and set(rectify) != {"left", "right"}:
            raise ValueError(f"rectify must map 'left' and 'right' to callables, got keys {sorted(rectify)}")
        if rectify is not None and teacher_files is not None and teacher_grid is None:
            raise ValueError("StereoEventWindowDataset: teacher_files with rectify need teacher_grid: a result file's "
                             "inverse_depth is on the raw pixel grid, the rectified events on another "
                             "(learned.stereo_dataset.TeacherOnRectifiedGrid of the left camera's calibration)")
        if teacher_grid is not None and not callable(teacher_grid):
            raise TypeError(f"teacher_grid must be callable, got {type(teacher_grid).__name__}")
        for lf, rf in zip(files, right, strict=True):
            if not lf.exists():
                raise FileNotFoundError(f"StereoEventWindowDataset: {lf}: no such file")
            size, _, _ = check_stereo_file(lf, rf, max_time_offset_s, max_sync_offset_s)
            with MvsecData(rf, "right", size) as right_data:  # (the left events: by self.left below)
                check_event_sample(right_data)
            try:
                left_camera.check_sensor_size(size)
                right_camera.check_sensor_size(size)
            except CameraError as exc:
                raise CameraError(f"StereoEventWindowDataset: {lf}: {exc}") from exc
        self.left = EventWindowDataset(files, num_events=num_events, crop=crop, num_bins=num_bins, seed=seed,
                                       camera="left", random_crop=random_crop, random_start=random_start)
        self.files, self.right_files = files, right
        self.teacher_files = None
        self._teacher_ok: list[np.ndarray] = []  # per window: a depth teacher
        self._teacher_moved: list[np.ndarray] = []  # per window: a motion teacher
        self._teacher_motion: list[np.ndarray | None] = []
        if teacher_files is not None:
            self.teacher_files = [Path(t) for t in teacher_files]
            if len(self.teacher_files) != len(files):
                raise ValueError(f"StereoEventWindowDataset: {len(self.teacher_files)} teacher files for "
                                 f"{len(files)} data files (one per data file)")
            counts = np.diff(self.left._cum)
            for path, tpath, count, size in zip(files, self.teacher_files, counts, self.left.sensor_sizes,
                                                strict=True):
                _check_teacher(tpath, path, num_events, int(count), size, "StereoEventWindowDataset",
                               " --method stereo-egomotion --calib CALIB")
                ok, moved, motion = _check_teacher_depth(tpath, path, num_events)
                self._teacher_ok.append(ok)
                self._teacher_moved.append(moved)
                self._teacher_motion.append(motion)
        self.left_camera, self.right_camera = left_camera, right_camera
        self.rectify = None if rectify is None else dict(rectify)
        self.teacher_grid = teacher_grid
        self._readers: dict[tuple[str, int], MvsecData] = {}
        self._pid = None

    def __len__(self) -> int:
        return len(self.left)

    @property
    def num_bins(self) -> int:
        return self.left.num_bins

    @property
    def crop(self) -> tuple[int, int]:
        return self.left.crop

    def set_epoch(self, epoch: int) -> None:
        """Use ``epoch`` in the per-sample draws."""
        self.left.set_epoch(epoch)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_readers"] = {}
        state["_pid"] = None
        return state

    def _reader(self, camera: str, f: int) -> MvsecData:
        pid = os.getpid()
        if self._pid != pid:
            self._readers = {}
            self._pid = pid
        key = (camera, f)
        r = self._readers.get(key)
        if r is None:
            path = self.files[f] if camera == "left" else self.right_files[f]
            r = self._readers[key] = MvsecData(path, camera, self.left.sensor_sizes[f])
        return r

    def _camera_sample(self, camera: str, ev, t0: float, t1: float, origin: tuple[int, int], f: int,
                       start: int) -> dict:
        if self.rectify is not None:
            ev = self.rectify[camera](ev)
        x0, y0 = origin
        ch, cw = self.crop
        xs = ev.x.astype(np.float32) - np.float32(x0)
        ys = ev.y.astype(np.float32) - np.float32(y0)
        keep = (xs >= 0) & (xs <= cw - 1) & (ys >= 0) & (ys <= ch - 1)
        xs, ys, t, p = xs[keep], ys[keep], ev.t[keep], ev.p[keep]
        x_t, y_t = torch.from_numpy(xs), torch.from_numpy(ys)
        volume = event_volume(x_t, y_t, torch.from_numpy(t.copy()), torch.from_numpy(p.copy()), self.num_bins, ch,
                              cw, t0_s=t0, t1_s=t1)
        tau = torch.from_numpy(((t - t0) / (t1 - t0)).astype(np.float32))
        return {"volume": volume, "x": x_t, "y": y_t, "tau": tau,
                "pol": torch.from_numpy((p <= 0).astype(np.int64)), "p": torch.from_numpy(p.copy()), "t0_s": t0,
                "t1_s": t1, "crop_origin": torch.tensor([x0, y0], dtype=torch.int64), "file_index": f,
                "start": start}

    def __getitem__(self, index: int) -> dict:
        f, start, origin = self.left.locate(index)
        n = self.left.num_events
        left = self._reader("left", f)
        ev = left.events(start, start + n)
        t0, t1 = float(ev.t[0]), float(ev.t[-1])
        if not t1 > t0:
            raise ValueError(f"StereoEventWindowDataset: {self.files[f]} davis/left/events [{start}, {start + n}) span "
                             f"zero time ({t0} s); use more events per sample")
        right = self._reader("right", f)
        r0 = right.search_time(t0)
        r1 = right.search_time(np.nextafter(t1, np.inf))
        rev = right.events(r0, r1)
        lc, rc = self.left_camera, self.right_camera
        extra = {}
        if self.teacher_files is not None:
            k = int(index if index >= 0 else index + len(self)) - int(self.left._cum[f])
            x0, y0 = origin
            ch, cw = self.crop
            rho = read_window_array(self.teacher_files[f], "inverse_depth", k)
            if self.teacher_grid is not None:  # (the raw grid's depth onto the rectified events' grid)
                rho = self.teacher_grid(rho)
            rho = rho[y0:y0 + ch, x0:x0 + cw]
            with np.errstate(invalid="ignore"):
                good = np.isfinite(rho) & (rho >= 0) & bool(self._teacher_ok[f][k])
                disp = np.where(good, np.float32(lc.fx * rc.baseline_m) * rho, np.float32(np.nan))
            extra["teacher_disparity"] = torch.from_numpy(np.ascontiguousarray(disp[None], dtype=np.float32))
            motion = self._teacher_motion[f]
            if motion is not None:
                pose = np.full(6, np.nan)
                if self._teacher_moved[f][k] and np.all(np.isfinite(motion[k])):
                    span = t1 - t0
                    rot, trans = twist_to_pose(motion[k, :3], motion[k, 3:], span)
                    pose = relative_motion_to_pose(rot[None], trans[None])[0]
                extra["teacher_pose"] = torch.from_numpy(pose.astype(np.float32))
        return {
            **extra,
            "left": self._camera_sample("left", ev, t0, t1, origin, f, start),
            "right": self._camera_sample("right", rev, t0, t1, origin, f, r0),
            "intrinsics_left": crop_intrinsics(lc.fx, lc.fy, lc.cx, lc.cy, origin)[0],
            "intrinsics_right": crop_intrinsics(rc.fx, rc.fy, rc.cx, rc.cy, origin)[0],
            "baseline_m": rc.baseline_m,
            "cx_offset_px": lc.cx - rc.cx,
        }

    def __repr__(self) -> str:
        return (f"StereoEventWindowDataset({len(self.files)} files, {len(self)} samples, num_events="
                f"{self.left.num_events}, crop={self.crop}, num_bins={self.num_bins}, baseline_m="
                f"{self.right_camera.baseline_m})")


class TeacherOnRectifiedGrid:
    """A depth teacher's (H, W) inverse depth on the raw pixel grid, as the raw camera's z (what ``cmax solve``
    writes, ``--rectify`` or not), carried onto the rectified grid of the calibration ``cal``
    (:class:`eval.calibration.CameraCalibration`, the left camera: rectification and projection needed), as
    the rectified camera's z: at each rectified pixel ``q``, the raw field bilinear at its raw position
    (:func:`eval.calibration.rectified_to_raw`), times ``Z_raw / Z_rect`` of the point seen there
    (:func:`eval.calibration.raw_depth_ratio` at ``q``; ``1 / Z_rect = (1 / Z_raw) Z_raw / Z_rect``). NaN where
    ``q``'s raw position lies off the raw image. The inverse of :class:`cmax.rectified.RectifiedSolver`'s
    mapping (which reads the rectified field at ``raw_to_rectified(p)``), up to the bilinear samplings and
    the calibration's maps' own rounding; the identity on the simulator's pinhole."""

    def __init__(self, cal) -> None:
        from eval.calibration import raw_depth_ratio, rectified_to_raw

        h, w = cal.sensor_size
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        rx, ry = rectified_to_raw(cal, xs, ys)
        with np.errstate(invalid="ignore"):
            self.inside = np.isfinite(rx) & np.isfinite(ry) & (rx >= 0) & (rx <= w - 1) & (ry >= 0) & (ry <= h - 1)
        self.raw_x = np.where(self.inside, rx, 0.0)
        self.raw_y = np.where(self.inside, ry, 0.0)
        self.ratio = raw_depth_ratio(cal, xs, ys)  # Z_raw / Z_rect of the point that rectified pixel sees
        self.shape = (int(h), int(w))

    def __call__(self, rho_raw) -> np.ndarray:
        from cmax.rectified import sample_bilinear

        rho = np.asarray(rho_raw, dtype=np.float64)
        if rho.shape != self.shape:
            raise ValueError(f"a teacher inverse depth of shape {rho.shape} for a calibration of {self.shape} (H, W)")
        out = sample_bilinear(rho, self.raw_x, self.raw_y) * self.ratio
        return np.where(self.inside, out, np.nan).astype(np.float32)


def collate_stereo_windows(samples: Sequence[dict]) -> dict:
    """Batch of :class:`StereoEventWindowDataset` samples: ``left`` / ``right`` collated by
    :func:`learned.dataset.collate_event_windows`; ``intrinsics_left`` / ``_right`` (B, 4),
    ``baseline_m``, ``cx_offset_px`` (B,) float64; ``teacher_disparity`` (B, 1, h, w) and ``teacher_pose``
    (B, 6) where every sample has one."""
    if len(samples) == 0:
        raise ValueError("collate_stereo_windows needs at least one sample")
    extra = {}
    if all("teacher_disparity" in s for s in samples):
        extra["teacher_disparity"] = torch.stack([s["teacher_disparity"] for s in samples])
    if all("teacher_pose" in s for s in samples):
        extra["teacher_pose"] = torch.stack([s["teacher_pose"] for s in samples])
    return {
        **extra,
        "left": collate_event_windows([s["left"] for s in samples]),
        "right": collate_event_windows([s["right"] for s in samples]),
        "intrinsics_left": torch.stack([torch.as_tensor(s["intrinsics_left"]) for s in samples]),
        "intrinsics_right": torch.stack([torch.as_tensor(s["intrinsics_right"]) for s in samples]),
        "baseline_m": torch.tensor([float(s["baseline_m"]) for s in samples], dtype=torch.float64),
        "cx_offset_px": torch.tensor([float(s["cx_offset_px"]) for s in samples], dtype=torch.float64),
    }
