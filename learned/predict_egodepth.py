"""Egomotion, depth and flow of a trained egomotion + depth network (:mod:`learned.train_egodepth`) on
the frame windows of an MVSEC-format file, written as the common result file (:mod:`cmax.result_file`)
so that ``cmax evaluate`` scores flow, ARPE / ARRE and depth for the network the same way as for the
classical egomotion solvers.

Windows and network input: as :mod:`learned.predict` (grayscale frame ``i`` to ``i + dt``, the
``num_events`` left-camera events centred on the window). Per window:

* **pose** from the central crop of the training size (``region="crop"``, the default: the pose head
  sees the 16 x 16 bottleneck it was trained on) or from the whole sensor (``region="full"``);
* **disparity** (px) from the whole sensor, zero-padded at the bottom / right to a multiple of 16 and
  cropped back (the disparity decoder is fully convolutional and its scale is fixed in px), so that
  depth and flow cover every pixel;
* ``depth_m`` (H, W) = ``f b / d`` with the camera's ``f = fx`` and baseline ``b`` (the checkpoint's
  training cameras, or ``calib``); inf where the disparity is 0 (``cmax evaluate`` scores such pixels
  at its 30 m cap);
* ``flow_px_per_s`` (2, H, W): the rigid flow of that depth and pose
  (:func:`learned.egodepth_geometry.flow_from_disparity_pose`, px per bin) times
  ``(B - 1) / (t_N - t_0)``;
* ``angular_velocity_rad_per_s`` (3,) and ``linear_velocity`` (3,) [m/s]: the camera's relative pose
  over the input span (``R_rel = R^T``, ``t_rel = -R^T T``,
  :func:`learned.egodepth_geometry.pose_to_relative_motion`) as constant body velocities over
  ``t_N - t_0``: the SE(3) log of ``(R_rel, t_rel)`` (:func:`cmax.se3.pose_to_twist`; before 2026-12-15
  ``t_rel / (t_N - t_0)``). :mod:`eval.evaluate` integrates those velocities over the window's own length
  ``t1 - t0``, which gives back ``(R_rel, t_rel)`` where the input span is the window (about twice it
  with the default ``num_events`` on the simulated drives);
* extras ``pose_euler_rad``, ``pose_translation_m`` (the network's raw output), ``input_t0_s``,
  ``input_t1_s``, ``input_num_events``.

Flagged windows (``too_few_events``, ``zero_duration``) have zero flow and NaN velocities / depth.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from cmax.camera import CameraError, PinholeCamera
from cmax.mvsec import MvsecData
from cmax.result_file import WindowRecord
from cmax.se3 import pose_to_twist

from .egodepth_geometry import flow_from_disparity_pose, pose_to_relative_motion
from .predict import (
    check_predict_args,
    input_count,
    network_input,
    network_record,
    write_network_result,
)
from .train_egodepth import egodepth_model_from_checkpoint, load_stereo_cameras, read_egodepth_checkpoint
from .volume import event_volume

__all__ = ["predict_egodepth"]



def _checkpoint_cameras(ckpt: dict, calib) -> tuple[PinholeCamera, float, str]:
    if calib is not None:
        left, right, path = load_stereo_cameras(calib)
        return left, right.baseline_m, str(Path(path).resolve())
    c = ckpt["cameras"]
    left = PinholeCamera(c["left"]["fx"], c["left"]["fy"], c["left"]["cx"], c["left"]["cy"],
                         tuple(c["left"]["sensor_size"]))
    return left, float(c["right"]["baseline_m"]), str(c.get("calib", "checkpoint"))


def _rectification(ckpt: dict, calib, rectify: bool | None, size: tuple[int, int]):
    """``(RawGrid, raw -> rectified events)`` when the events are to be rectified (``rectify``, or the
    checkpoint's training setting when None), else ``(None, None)``."""
    from functools import partial

    from cmax.rectified import RawGrid
    from eval.calibration import (
        CalibrationError,
        calibration_maps,
        find_camchain,
        raw_depth_ratio,
        read_camera,
        rectify_events,
    )

    asked = rectify is not None
    if rectify is None:
        rectify = bool(ckpt["config"].get("rectify", False))
    if not rectify:
        return None, None
    source = calib if calib is not None else ckpt["cameras"].get("calib")
    try:
        if source is None:
            raise CalibrationError("the checkpoint names no calibration")
        camchain = find_camchain(source)
        maps = calibration_maps(camchain, need_right=False, sensor_size=size)
        left = read_camera(camchain, "cam0")
        # the depth as the raw camera's z, where the raw grid's GT (depth_image_raw) is
        ratio = (raw_depth_ratio(left, maps.left_x, maps.left_y)
                 if left.rectification_matrix is not None and left.projection_matrix is not None else None)
    except CalibrationError as exc:
        why = "--rectify was given" if asked else "the checkpoint was trained with rectify = true"
        raise ValueError(f"rectifying the events ({why}) needs the "
                         f"calibration folder's maps, of the events' size: {exc}; pass --calib with the "
                         "folder") from exc
    return RawGrid(maps.left_x, maps.left_y, ratio), partial(rectify_events, map_x=maps.left_x, map_y=maps.left_y)


def _volume(ev, x0: int, y0: int, h: int, w: int, in_h: int, in_w: int, bins: int, t0: float, t1: float):
    xs = ev.x.astype(np.float32) - np.float32(x0)
    ys = ev.y.astype(np.float32) - np.float32(y0)
    keep = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    return event_volume(torch.from_numpy(xs[keep]), torch.from_numpy(ys[keep]), torch.from_numpy(ev.t[keep].copy()),
                        torch.from_numpy(ev.p[keep].copy()), bins, in_h, in_w, t0_s=t0, t1_s=t1)


def predict_egodepth(checkpoint: str | os.PathLike, data_file: str | os.PathLike, dt: int, out: str | os.PathLike, *,
                     num_events: int | None = None, region: str = "crop", calib: str | os.PathLike | None = None,
                     frame_step: int = 1, device: str = "cpu", progress: bool = True,
                     rectify: bool | None = None, resume: bool = False) -> Path:
    """Predict egomotion, depth and flow on every frame window of ``data_file`` (left camera) and write
    the result file ``out`` (see the module docstring).

    Args:
        checkpoint: a ``checkpoint.pt`` of :func:`learned.train_egodepth.train_egodepth`.
        data_file: MVSEC-format ``*_data.hdf5``. dt: window length in grayscale frames. out: result file.
        num_events: events per network input (default the training ``num_events``).
        region: where the pose is predicted from: ``"crop"`` or ``"full"``.
        calib: a stereo calibration (camchain or folder) to use instead of the checkpoint's cameras.
        frame_step, device, progress, resume: as :func:`learned.predict.predict`.

    Raises:
        learned.train.CheckpointError: not an egodepth checkpoint (a flow checkpoint is named as such).
        ValueError: bad arguments; a calibration of another sensor size; a crop larger than the sensor;
            ``rectify`` without the calibration folder's maps.

    ``rectify`` (None: as the checkpoint was trained, its config's ``rectify``): the events are rectified
    with the calibration folder's maps (``calib``, else the checkpoint's training calibration) before the
    network sees them, as in training, and the dense flow and depth are returned on the raw pixel grid
    (:class:`cmax.rectified.RawGrid`: the flow through the maps' Jacobian, the disparity resampled).
    """
    dt, out, data_file = check_predict_args(region, dt, out, data_file, frame_step)
    ckpt, ckpt_sha256 = read_egodepth_checkpoint(checkpoint)  # (the hash of the bytes loaded, as learned.predict)
    model = egodepth_model_from_checkpoint(ckpt, checkpoint).to(device).eval()
    cfg = ckpt["config"]
    bins = int(ckpt["arch"]["num_bins"])
    count = input_count(cfg, num_events)
    data = MvsecData(data_file, "left").open()
    try:
        big_h, big_w = data.sensor_size
        cam, baseline, calib_source = _checkpoint_cameras(ckpt, calib)
        try:
            cam.check_sensor_size((big_h, big_w))
        except CameraError as exc:
            where = (f"--calib {calib_source}" if calib is not None
                     else f"the checkpoint's training cameras ({calib_source})")
            raise CameraError(f"{where}: {exc} for {data_file}"
                              + ("" if calib is not None else "; pass the data's own calibration (--calib)")) from exc
        ch, cw = int(cfg["crop"][0]), int(cfg["crop"][1])
        if region == "crop" and (ch > big_h or cw > big_w):
            raise ValueError(f"the checkpoint's crop {ch} x {cw} (H x W) is larger than the sensor of {data_file}, "
                             f"{big_h} x {big_w}; use region='full' (--full-sensor)")
        grid, rectify_fn = _rectification(ckpt, calib, rectify, (big_h, big_w))
        y0, x0 = (big_h - ch) // 2, (big_w - cw) // 2
        pad_h, pad_w = -(-big_h // 16) * 16, -(-big_w // 16) * 16
        intr = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
        windows = data.frame_windows(dt, step=frame_step)
        attrs = {"method": "learned_egodepth", "source_file": str(data_file.resolve()), "camera": "left",
                 "input_format": "mvsec", "windowing": "frames", "dt_frames": dt, "frame_step": int(frame_step),
                 "checkpoint": str(Path(checkpoint).resolve()), "checkpoint_step": int(ckpt["step"]),
                 "checkpoint_sha256": ckpt_sha256, "network": dict(ckpt["arch"]),
                 "input_num_events": count, "region": region,
                 "pose_region": [x0, y0, cw, ch] if region == "crop" else [0, 0, big_w, big_h],
                 "network_input_size": [pad_h, pad_w], "calibration": calib_source, "baseline_m": baseline,
                 "focal_px": cam.fx, "linear_velocity_unit": "m/s", "depth_unit": "m",
                 "unit_conversion": "px/s = (u, v) * (B - 1) / (t_N - t_0), (u, v) in px per bin",
                 "rectified_events": grid is not None}
        nan3 = np.full(3, np.nan)

        def record_of(k: int, window) -> WindowRecord:
            t0, t1, e0, e1 = window.t0_s, window.t1_s, window.e0, window.e1
            start = time.perf_counter()
            flow = np.zeros((2, big_h, big_w), dtype=np.float32)
            # (rectified as in training; the outputs go back to the raw grid below)
            status, ev, inputs = network_input(data, t0, t1, count, transform=rectify_fn if grid is not None else None)
            extras = {"angular_velocity_rad_per_s": nan3, "linear_velocity": nan3,
                      "depth_m": np.full((big_h, big_w), np.nan, np.float32), "pose_euler_rad": nan3,
                      "pose_translation_m": nan3, **inputs}
            if ev is not None:
                tn0, tn1 = inputs["input_t0_s"], inputs["input_t1_s"]
                if status == "ok":
                    full_vol = _volume(ev, 0, 0, big_h, big_w, pad_h, pad_w, bins, tn0, tn1)
                    with torch.no_grad():
                        full = model(full_vol.unsqueeze(0).to(device))
                        if region == "crop":
                            pose = model(_volume(ev, x0, y0, ch, cw, ch, cw, bins, tn0, tn1).unsqueeze(0)
                                         .to(device))["pose"]
                        else:
                            pose = full["pose"]
                        disp = full["disparity"][-1][:, :, :big_h, :big_w].double().cpu()
                        pose = pose.double().cpu()
                        uv = flow_from_disparity_pose(disp, pose, intr, baseline, bins)[0].numpy()
                    flow = (uv * (bins - 1) / (tn1 - tn0)).astype(np.float32)
                    r_rel, t_rel = pose_to_relative_motion(pose)
                    span = tn1 - tn0
                    w_rel, v_rel = pose_to_twist(r_rel[0], t_rel[0], span)
                    extras["angular_velocity_rad_per_s"], extras["linear_velocity"] = w_rel, v_rel
                    if grid is not None:  # (beyond the rectified image, the rotation's own field)
                        flow = grid.rotating_flow(flow, cam, extras["angular_velocity_rad_per_s"])
                        disp = torch.from_numpy(grid.field(disp.numpy()))
                    with np.errstate(divide="ignore"):  # zero disparity: infinite depth (scored as such)
                        depth = cam.fx * baseline / disp[0, 0].numpy()
                    extras["depth_m"] = (depth if grid is None else grid.depth(depth)).astype(np.float32)
                    extras["pose_euler_rad"] = pose[0, :3].numpy()
                    extras["pose_translation_m"] = pose[0, 3:].numpy()
            return network_record(t0, t1, e0, e1, flow, status, start, extras)

        specs = {"angular_velocity_rad_per_s": ((3,), np.float64), "linear_velocity": ((3,), np.float64),
                 "depth_m": ((big_h, big_w), np.float32), "pose_euler_rad": ((3,), np.float64),
                 "pose_translation_m": ((3,), np.float64), "input_t0_s": ((), np.float64),
                 "input_t1_s": ((), np.float64), "input_num_events": ((), np.int64)}
        write_network_result(record_of, windows, out, (big_h, big_w), attrs, specs, resume, progress)
    finally:
        data.close()
    return out
