"""An MVSEC-format sequence (a real one, or the simulator's) written in other datasets' layouts: ``cmax convert``.

* ``ecd``: a folder in the Event Camera Dataset's layout (Mueggler et al. 2017): ``events.txt`` (``t x y p``,
  seconds on the file's clock, polarity 0 / 1), ``calib.txt`` (``fx fy cx cy k1 k2 p1 p2 k3`` of the camera's
  calibration entry: radtan, or no distortion), ``imu.txt`` (``t ax ay az gx gy gz``, where the file has the
  camera's IMU) and ``groundtruth.txt`` (the GT file's camera poses, ``t tx ty tz qx qy qz qw``, TUM's
  layout, left camera only), the files :func:`cmax.events.load_txt`, :func:`eval.calibration.read_calib_txt`,
  :func:`cmax.gyro.read_imu_txt` and :func:`eval.poses.read_tum_poses` read back.
* ``dsec``: a DSEC ``events.h5`` (Gehrig et al. 2021: ``events/x, y`` uint16, ``t`` uint32 microseconds after
  ``t_offset``, ``p`` uint8, and ``ms_to_idx``), gzip-compressed (DSEC's own files use Blosc, which h5py
  needs ``hdf5plugin`` for; gzip it reads as it is), which :class:`cmax.dsec.DsecEvents` reads back. DSEC's
  format holds no sensor size (its cameras are all 480 x 640); the file also gets this toolkit's attribute
  ``sensor_size`` = ``[H, W]`` (int64) of the ``events`` group (:data:`cmax.dsec.SENSOR_SIZE_ATTR`), the
  sequence's sensor, which ``DsecEvents`` (so ``cmax solve`` and ``cmax info``) use where no size is given:
  the simulator's 260 x 346 is not taken for 480 x 640. Readers of DSEC's format ignore it.
  With the calibration, its ``rectify_map.h5`` beside it (``rectify_map`` (H, W, 2) float32: each raw pixel's
  rectified x, y; the calibration folder's map files, or computed from the calibration), which ``cmax solve
  --rectify-map`` reads; with the GT (left camera), DSEC's optical-flow GT in a ``flow`` folder beside it:
  ``flow/forward/NNNNNN.png`` (the GT file's ``flow_dist[i]``, the displacement from ``flow_dist_ts[i]`` to
  ``[i + 1]``, in DSEC's 16-bit encoding, valid where nonzero) and ``flow/forward_timestamps.txt``
  (:mod:`eval.dsec_flow`). DSEC's GT is on the rectified image and MVSEC's ``flow_dist`` on the raw grid, so the
  flow is written only for a calibration whose rectification moves no pixel (the simulator's pinhole).

The events are read and written a chunk at a time, into a temporary folder whose files are moved into place together
at the end (:func:`convert`: a killed conversion leaves the earlier one whole, or none). Times in
``events.h5`` are rounded to the microsecond, DSEC's resolution; ``events.txt`` keeps nanoseconds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from cmax.atomic import atomic_path, write_text_atomic
from cmax.dsec import SENSOR_SIZE_ATTR
from cmax.mvsec import MvsecData

__all__ = ["EXPORT_FORMATS", "ExportError", "export_dsec", "export_dsec_flow_gt", "export_ecd", "export_rectify_map"]

EXPORT_FORMATS = ("ecd", "dsec")
#: A calibration whose rectification moves no raw pixel by more than this is written as the undistorted pinhole of
#: its projection matrix (the simulator's ideal pinhole, which its camchain writes as an equidistant fit: < 0.01 px).
PINHOLE_SHIFT_PX = 0.01
_CHUNK = 1 << 21  # events written at once


class ExportError(ValueError):
    """A sequence that cannot be written in the layout asked for (the message says why)."""


def _chunks(data: MvsecData, progress: bool = False, desc: str = "cmax convert"):
    """The events of ``data`` in chunks of :data:`_CHUNK`; ``progress``: a bar on stderr counting the events (a
    sequence of hundreds of millions of events takes minutes to write, text most of all)."""
    with tqdm(total=data.num_events, disable=not progress, desc=desc, unit="ev", unit_scale=True, file=sys.stderr,
              dynamic_ncols=True) as bar:
        for i0 in range(0, data.num_events, _CHUNK):
            ev = data.events(i0, min(i0 + _CHUNK, data.num_events))
            yield ev
            bar.update(len(ev))


def _integer_pixels(ev, path) -> None:
    if ev.x.size and not (np.all(ev.x == np.round(ev.x)) and np.all(ev.y == np.round(ev.y))):
        raise ExportError(f"{path}: events off integer pixels (rectified?): these layouts hold raw sensor pixels")


def export_ecd(data_path, out_dir, gt_path=None, calib=None, camera: str = "left",
               progress: bool = False) -> list[Path]:
    """The camera's events (and calibration, IMU, GT poses where given / present) as an Event Camera Dataset
    folder ``out_dir`` (module docstring). Returns the files written. ``progress``: a bar of the events written."""
    from cmax.events import EventsError

    out = Path(out_dir)
    if gt_path is not None and camera != "left":  # (groundtruth.txt was left out, silently)
        raise ExportError("--gt: the GT file's poses are the left camera's (davis/left/pose), so groundtruth.txt "
                          "is written for --camera left only; drop --gt for the right camera's folder")
    # (the calibration and the poses checked before anything is written)
    line = None if calib is None else _calib_txt_line(calib, camera)
    poses = _tum_rows(gt_path) if gt_path is not None else None
    written = []
    with MvsecData(data_path, camera) as data:
        out.mkdir(parents=True, exist_ok=True)  # (the file and its camera opened first: a refusal leaves no folder)
        with atomic_path(out / "events.txt") as tmp, open(tmp, "w", encoding="utf-8") as fh:
            try:
                for ev in _chunks(data, progress, "cmax convert events.txt"):
                    _integer_pixels(ev, data_path)
                    rows = np.column_stack([ev.t, ev.x, ev.y, (ev.p > 0)])
                    np.savetxt(fh, rows, fmt=("%.9f", "%d", "%d", "%d"))
            except EventsError as exc:
                raise ExportError(str(exc)) from exc
        written.append(out / "events.txt")
        imu = data.imu()
    if line is not None:
        with atomic_path(out / "calib.txt") as tmp:
            tmp.write_text(line, encoding="utf-8")
        written.append(out / "calib.txt")
    if imu is not None:
        with atomic_path(out / "imu.txt") as tmp:
            np.savetxt(tmp, np.column_stack([imu[1], imu[0]]), fmt="%.9f")
        written.append(out / "imu.txt")
    if poses is not None:
        with atomic_path(out / "groundtruth.txt") as tmp:
            np.savetxt(tmp, poses, fmt="%.9f", header="t tx ty tz qx qy qz qw")
        written.append(out / "groundtruth.txt")
    return written


def _calib_txt_line(calib, camera: str) -> str:
    """The ``calib.txt`` line of the camera's calibration entry, or an :class:`ExportError` where it has none."""
    from eval.calibration import CalibrationError, find_camchain, read_camera, rectification_shift_px

    key = "cam1" if camera == "right" else "cam0"
    try:  # (a calibration that cannot be read was a CalibrationError traceback: --to dsec names it, as here)
        cam = read_camera(find_camchain(calib), key)
        shift = rectification_shift_px(cam)
    except CalibrationError as exc:
        raise ExportError(f"--calib {calib}: {exc}") from exc
    k = np.asarray(cam.distortion_coeffs, dtype=np.float64)
    if shift is not None and shift[1] <= PINHOLE_SHIFT_PX:
        # a camera its rectification moves no pixel of (the simulator's pinhole, written as an equidistant fit):
        # the pinhole of its projection matrix, with no distortion
        p = np.asarray(cam.projection_matrix, dtype=np.float64)
        values = (p[0, 0], p[1, 1], p[0, 2], p[1, 2], 0.0, 0.0, 0.0, 0.0, 0.0)
    elif cam.distortion_model in ("radtan", "none") and (cam.projection_matrix is None or np.allclose(
            np.asarray(cam.projection_matrix)[:, :3], cam.K, rtol=0, atol=1e-6)):
        values = (*cam.intrinsics, *np.concatenate([k, np.zeros(5 - k.size)]))
    else:
        raise ExportError(f"{calib}: {key} ({cam.distortion_model} distortion, its rectification moving pixels by up "
                          f"to {shift[1] if shift else float('nan'):.2f} px) has no calib.txt form, which holds a "
                          "raw pinhole camera with radial-tangential distortion only")
    return " ".join(repr(float(v)) for v in values) + "\n"


def _tum_rows(gt_path) -> np.ndarray:
    """The GT file's finite camera poses as TUM rows ``t tx ty tz qx qy qz qw``."""
    from scipy.spatial.transform import Rotation

    from eval.mvsec_gt import MvsecGT

    with MvsecGT(gt_path) as gt:
        if not gt.has("pose"):
            raise ExportError(f"{gt_path}: no davis/left/pose to write as groundtruth.txt")
        ts, poses = gt.pose_ts, gt.poses()
    finite = np.all(np.isfinite(poses), axis=(1, 2))
    q = Rotation.from_matrix(poses[finite, :3, :3]).as_quat()  # (scalar last, TUM's order)
    return np.column_stack([ts[finite], poses[finite, :3, 3], q])


def export_dsec(data_path, out_path, camera: str = "left", progress: bool = False) -> Path:
    """The camera's events as a DSEC ``events.h5`` at ``out_path`` (module docstring); ``progress``: a bar of the
    events written."""
    out = Path(out_path)
    with MvsecData(data_path, camera) as data:
        n = data.num_events
        if n == 0:
            raise ExportError(f"{data_path}: no events to write")
        t_first = int(np.floor(data.events(0, 1).t[0] * 1e6))
        span_us = int(np.ceil(data.events(n - 1, n).t[0] * 1e6)) - t_first
        if span_us >= 2**32:
            raise ExportError(f"{data_path}: its events span {span_us * 1e-6:.0f} s, beyond the uint32 microseconds "
                              "of DSEC's events/t (71 minutes)")
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            sets = {k: f.create_dataset(f"events/{k}", shape=(n,), dtype=dt, compression="gzip",
                                        chunks=(min(n, 1 << 16),))
                    for k, dt in (("x", np.uint16), ("y", np.uint16), ("t", np.uint32), ("p", np.uint8))}
            # ms_to_idx[ms]: the first event at or after ms milliseconds (DSEC's definition), counted a chunk at a time
            ms = np.arange(0, span_us // 1000 + 1, dtype=np.int64) * 1000
            index = np.zeros(ms.shape, np.int64)
            i0 = 0
            for ev in _chunks(data, progress, "cmax convert events.h5"):
                _integer_pixels(ev, data_path)
                t_us = np.round(ev.t * 1e6).astype(np.int64) - t_first
                i1 = i0 + len(ev)
                sets["x"][i0:i1], sets["y"][i0:i1] = ev.x.astype(np.uint16), ev.y.astype(np.uint16)
                sets["t"][i0:i1], sets["p"][i0:i1] = t_us.astype(np.uint32), (ev.p > 0).astype(np.uint8)
                index += np.searchsorted(t_us, ms, side="left")
                i0 = i1
            f["t_offset"] = np.int64(t_first)
            f["ms_to_idx"] = index.astype(np.uint64)
            f["events"].attrs[SENSOR_SIZE_ATTR] = np.asarray(data.sensor_size, np.int64)  # (ours: DSEC has none)
    return out


def _camera_maps(calib, camera: str, sensor_size) -> tuple[np.ndarray, np.ndarray, float]:
    """The camera's forward rectification maps (the folder's map files, else computed from the calibration) and the
    most its rectification moves a raw pixel (px)."""
    from eval.calibration import (
        CalibrationError,
        calibration_maps,
        computed_rectification_maps,
        find_camchain,
        has_calibration_maps,
        read_camera,
    )

    key = "cam1" if camera == "right" else "cam0"
    try:
        path = find_camchain(calib)
        if has_calibration_maps(path):
            maps = calibration_maps(path, need_right=camera == "right", sensor_size=tuple(sensor_size))
            mx, my = (maps.right_x, maps.right_y) if camera == "right" else (maps.left_x, maps.left_y)
        else:
            mx, my = computed_rectification_maps(read_camera(path, key).with_monocular_rectification(), key)
    except CalibrationError as exc:
        raise ExportError(f"--calib {calib}: {exc}") from exc
    if mx.shape != tuple(sensor_size):
        raise ExportError(f"--calib {calib}: {key}'s maps are {mx.shape[0]} x {mx.shape[1]} (H x W), the events' "
                          f"sensor {sensor_size[0]} x {sensor_size[1]}")
    yy, xx = np.mgrid[0:mx.shape[0], 0:mx.shape[1]]
    return mx, my, float(np.max(np.hypot(mx - xx, my - yy)))


def export_rectify_map(map_x, map_y, out_path) -> Path:
    """Forward rectification maps as DSEC's ``rectify_map.h5`` (``rectify_map`` (H, W, 2) float32), atomically."""
    out = Path(out_path)
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("rectify_map", data=np.stack([map_x, map_y], axis=-1).astype(np.float32), compression="gzip")
    return out


def _flow_gt_times(gt, gt_path, sensor_size) -> np.ndarray:
    """The ``flow_dist_ts`` of the open GT file ``gt``, checked to be a flow GT for the events' ``sensor_size``."""
    if not gt.has("flow_dist"):
        raise ExportError(f"{gt_path}: no davis/left/flow_dist to write as DSEC's flow GT")
    ts = gt.flow_dist_ts
    if tuple(gt.sensor_size) != tuple(sensor_size):
        raise ExportError(f"{gt_path}: its flow is {gt.sensor_size[0]} x {gt.sensor_size[1]} (H x W), the events' "
                          f"sensor {sensor_size[0]} x {sensor_size[1]}")
    if ts.shape[0] < 2:
        raise ExportError(f"{gt_path}: {ts.shape[0]} flow frame(s): a flow needs the next frame's time")
    return ts


def _check_flow_gt(gt_path, sensor_size) -> None:
    """:func:`_flow_gt_times`'s checks of the GT file ``gt_path``, its own errors (missing, not HDF5) as ExportError."""
    from eval.mvsec_gt import MvsecGT, MvsecGTError

    try:
        with MvsecGT(gt_path) as gt:
            _flow_gt_times(gt, gt_path, sensor_size)
    except MvsecGTError as exc:
        raise ExportError(f"--gt: {exc}") from exc


def export_dsec_flow_gt(gt_path, out_dir, sensor_size, progress: bool = False) -> list[Path]:
    """The GT file's ``flow_dist`` as DSEC's optical-flow GT in ``out_dir`` (``forward/NNNNNN.png`` and
    ``forward_timestamps.txt``: module docstring); each file atomic, the timestamps last. ``progress``: a bar of the
    PNGs written."""
    from eval.dsec_flow import write_flow_png
    from eval.mvsec_gt import MvsecGT

    out = Path(out_dir)
    with MvsecGT(gt_path) as gt:
        ts = _flow_gt_times(gt, gt_path, sensor_size)
        (out / "forward").mkdir(parents=True, exist_ok=True)
        written, lines = [], ["# from_timestamp_us, to_timestamp_us"]
        for i in tqdm(range(ts.shape[0] - 1), disable=not progress, desc="cmax convert flow PNGs", unit="png",
                      file=sys.stderr, dynamic_ncols=True):  # (the last flow ends at a time the file does not hold)
            flow = gt.flow_dist(i)
            written.append(write_flow_png(out / "forward" / f"{i:06d}.png", flow, np.any(flow != 0, axis=0)))
            lines.append(f"{round(float(ts[i]) * 1e6)}, {round(float(ts[i + 1]) * 1e6)}")
    written.append(write_text_atomic(out / "forward_timestamps.txt", "\n".join(lines) + "\n"))
    for stale in sorted(set((out / "forward").glob("*.png")) - set(written)):  # (an earlier, longer GT's: --overwrite)
        stale.unlink()
    return written


def convert(data_path, fmt: str, out, gt_path=None, calib=None, camera: str = "left",
            progress: bool = False) -> list[Path]:
    """``cmax convert``'s work: :func:`export_ecd` (``out`` a folder) or :func:`export_dsec` (``out`` the
    ``events.h5``, or a folder to hold one; with ``calib`` its ``rectify_map.h5``, with ``gt_path`` the ``flow``
    folder beside it: module docstring). ``progress``: bars on stderr of the events and the flow PNGs written.

    The files are written into a temporary folder (``.NAME.PID-HOST.XXXXXXXX.tmp``, :mod:`cmax.atomic`) of the
    folder that holds them and moved into place together at the end (a Ctrl-C waits for the moves): a conversion
    killed or failed midway leaves the earlier one's files (or none), not the new events beside the earlier
    calibration or GT. A killed run's temporary folder is removed by a later run into that folder."""
    import os
    import shutil
    import tempfile

    from cmax import interrupts
    from cmax.atomic import fsync_path, sweep_once, temp_prefix

    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown layout {fmt!r}; one of {EXPORT_FORMATS}")
    out = Path(out)
    folder = out if fmt == "ecd" or out.suffix.lower() not in (".h5", ".hdf5") else out.parent
    made = [p for p in (folder, *folder.parents) if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    sweep_once(folder)  # (the temporary folders of killed runs)
    stage = Path(tempfile.mkdtemp(prefix=temp_prefix(folder.name or "convert"), suffix=".tmp", dir=folder))
    try:
        staged = _convert(data_path, fmt, stage if folder == out else stage / out.name, gt_path, calib, camera,
                          progress)
        written = [folder / p.relative_to(stage) for p in staged]
        with interrupts.deferred():
            for src, dst in zip(staged, written, strict=True):
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
            pngs = {dst for dst in written if dst.suffix == ".png"}  # (DSEC's flow GT)
            for stale in sorted(set(next(iter(pngs)).parent.glob("*.png")) - pngs) if pngs else ():
                stale.unlink()  # an earlier, longer GT's (--overwrite): the PNGs and the timestamps stay paired
            for place in {dst.parent for dst in written}:  # the moves reach the disk (cmax.atomic's rule)
                fsync_path(place, folder=True)
        return written
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for path in made:  # (a refused or failed conversion leaves no new, empty folder)
            try:
                path.rmdir()
            except OSError:
                break
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _convert(data_path, fmt: str, out: Path, gt_path, calib, camera: str, progress: bool) -> list[Path]:
    """:func:`convert`'s writes, into ``out`` (the temporary folder, or the events.h5 in it)."""
    if fmt == "ecd":
        return export_ecd(data_path, out, gt_path, calib, camera, progress)
    events = out / "events.h5" if out.suffix.lower() not in (".h5", ".hdf5") else out
    maps = None
    if gt_path is not None or calib is not None:  # (checked before anything is written)
        if gt_path is not None and camera != "left":
            raise ExportError("--gt: MVSEC's flow GT is the left camera's (--camera left)")
        if gt_path is not None and calib is None:
            raise ExportError("--gt with --to dsec needs --calib: DSEC's flow GT is on the rectified image, the GT "
                              "file's on the raw grid, and only the calibration says whether the two are one")
        with MvsecData(data_path, camera) as data:
            size = tuple(data.sensor_size)
        maps = _camera_maps(calib, camera, size)
        if gt_path is not None and maps[2] > PINHOLE_SHIFT_PX:
            raise ExportError(f"--gt: the calibration's rectification moves raw pixels by up to {maps[2]:.2f} px: the "
                              "GT file's flow_dist (raw grid) is not DSEC's flow GT (rectified image); it is written "
                              "only for cameras without distortion (the simulator's pinhole)")
        if gt_path is not None:
            _check_flow_gt(gt_path, size)
    written = [export_dsec(data_path, events, camera, progress)]
    if maps is not None:
        written.append(export_rectify_map(maps[0], maps[1], events.parent / "rectify_map.h5"))
    if gt_path is not None:
        written += export_dsec_flow_gt(gt_path, events.parent / "flow", size, progress)
    return written

