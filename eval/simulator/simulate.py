"""The simulator driver: scene + trajectory -> events, frames and exact GT in MVSEC layout.

Timeline (relative time ``t`` in seconds, absolute = ``t_start_s + t``):

* Events: the time axis is cut into chunks of ``chunk_s``; each chunk is split into ``n`` equal render
  steps, ``n`` chosen so that the image motion over a step (the ``motion_percentile`` over a pixel
  subsample of the 3-D points seen at the chunk start, projected with the chunk end pose) is at most
  ``max_px_per_step`` (n <= ``max_steps_per_chunk``). Both cameras are rendered at every step and
  :class:`~.dvs.DvsPixels` turns consecutive renders into events (log intensity linear in time
  between renders). A flashing light is sub-stepped analytically inside a render step: at the pixels
  that see a flashing surface, the flicker-free log intensity and the flicker amplitude are
  interpolated linearly and ``A sin(2 pi flash_hz t)`` is added at sub-steps fine enough that the
  flicker changes the log intensity by at most ``max_log_per_step`` (default: the contrast threshold)
  per sub-step. Noise is added per chunk; events are sorted by time (stable) and times are rounded
  to ``time_resolution_s``.
* Frames (``image_raw``) at ``frame_rate_hz`` from t = 0: ``uint8(round(255 exp(L)))``.
* IMU at ``imu_rate_hz`` (the left camera's frame; with ``lens="mvsec"`` the rectified left camera's, as the
  poses, the camchain's ``T_cam_imu`` then ``R^T``), written to ``davis/left/imu``: ideal by default; with
  ``gyro_noise_density`` etc. it has Kalibr's noise model (:func:`imu_errors`), whose figures are written to
  ``NAME_calib/imu-NAME.yaml`` in Kalibr's imu.yaml keys (with the constant gyro bias beside them; not
  written for an ideal IMU).
* GT at ``gt_rate_hz`` from t = 0 (left camera): depth (NaN where no surface), pose ``T_world_cam`` (of the
  rectified left camera: ``pose_frame`` "rectified"; the pinhole's raw camera is the same)
  (odometry = pose: the simulator's odometry is exact), and ``flow_dist[i]`` = exact displacement of
  the point seen at each pixel at ``ts[i]`` projected with the pose at ``ts[i+1]`` (the last one uses
  the pose one GT period later).

By default (``lens="pinhole"``) the cameras are already rectified (no distortion): events are generated
directly on the rectified pixel grid, the calibration folder holds identity rectification maps
(``map_x[y, x] = x``), and a camchain with intrinsics ``(f, f, cx, cy)``, identity rectification matrices,
the projection ``P = [f 0 cx -f b*; 0 f cy 0; 0 0 1 0]`` (b* = baseline, right camera only), ``T_cn_cnm1`` = a shift
of -b along x, and equidistant coefficients fitted so that the equidistant model is a pinhole to
< 0.01 px (:func:`pinhole_as_equidistant`; Kalibr's equidistant model with zero coefficients would be a
fisheye), so both the maps and the camchain map raw to rectified as the identity. ``lens="mvsec"`` gives
both cameras MVSEC's fisheye lenses instead (:mod:`.lens`): events, frames, ``flow_dist`` and
``depth_image_raw`` on the raw, distorted grid, ``depth_image_rect`` on the rectified one, and the lens's
camchain and rectification maps in the calibration folder.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from eval._checks import flag

from .camera import (
    MVSEC_BASELINE_M,
    MVSEC_HEIGHT,
    MVSEC_WIDTH,
    PinholeCamera,
    StereoRig,
    flow_from_depth,
    invert_pose,
)
from .dvs import DvsPixels, noise_events
from .lens import LENSES, make_lenses, raw_flow_from_depth
from .renderer import render
from .scenes import Scene, add_flashing_lights, driving_street, indoor_room, rotation_room
from .trajectories import (
    StillStart,
    Trajectory,
    driving_trajectory,
    indoor_trajectory,
    rotation_trajectory,
)

__all__ = [
    "IMU_NOISE_PRESETS",
    "MIN_CAMERA_SIDE_PX",
    "SCENES",
    "SimConfig",
    "SimResult",
    "build_scene",
    "camera_scale_error",
    "imu_errors",
    "imu_has_errors",
    "imu_yaml",
    "list_scenes",
    "pinhole_as_equidistant",
    "run_simulation",
    "simulate",
    "write_result",
]

#: Scene names and one-line descriptions.
SCENES = {
    "indoor_flying": "textured box room with boxes and panels, smooth 6-DoF flight (indoor_flying-like)",
    "outdoor_driving": "forward driving along a road: ground, facades, cars and poles at 2-200 m",
    "rotation": "pure rotation in front of textured walls and boxes",
    "flashing": "indoor_flying plus lamp panels flashing at 120 Hz (periodic events at the lamp pixels)",
}


#: The fewest pixels a simulated camera may have on a side: cmax's flow and egomotion solvers work on 16 px
#: patches by default (``PatchFlowConfig.patch_size``, ``EgomotionConfig.init_patch_size``), so a smaller
#: image holds not one of them; it also sees too little to fire events (at ``camera_scale`` 0.001 the camera
#: was 2 x 2 and wrote a sequence of no events)
MIN_CAMERA_SIDE_PX = 16
#: The largest ``camera_scale`` (``cmax simulate --camera-scale``'s bound): a 1384 x 1040 camera. Past it the
#: rendering's arrays grow with its square (a scale of 1000 asked numpy for 670 GiB, naming no setting).
MAX_CAMERA_SCALE = 4.0


def camera_scale_error(scale: float) -> str | None:
    """Why the finite ``scale`` > 0 cannot be a ``camera_scale``, or None: the camera it gives has fewer than
    :data:`MIN_CAMERA_SIDE_PX` pixels on a side (the check of :class:`SimConfig` and of ``cmax simulate
    --camera-scale``)."""
    cam = PinholeCamera().scaled(scale)
    w, h = int(cam.width), int(cam.height)
    if min(w, h) >= MIN_CAMERA_SIDE_PX:
        return None
    least = MIN_CAMERA_SIDE_PX / min(MVSEC_WIDTH, MVSEC_HEIGHT)
    return (f"{scale:g} gives a {w} x {h} (W x H) camera, too small: it needs at least {MIN_CAMERA_SIDE_PX} px "
            f"on a side (the flow and egomotion solvers' default patch), which a scale of {least:.2g} or more gives")



#: The largest IMU errors a :class:`SimConfig` takes, with their units and why: ``{field: (bound, units,
#: why)}``, far above any MEMS IMU's (an MPU-6150's gyro white noise is 8.7e-5 rad/s/sqrt(Hz), its
#: accelerometer's 3.9e-3 m/s^2/sqrt(Hz); bias walks of MEMS gyros are about 1e-5-1e-3 rad/s^2/sqrt(Hz)), so
#: that a slip of the exponent is refused, not written as gyro samples of 1e299 rad/s. The bias bound holds
#: for each axis.
IMU_ERROR_BOUNDS = {
    "gyro_noise_density": (0.1, "rad/s/sqrt(Hz)",
                           "over 1000 times an MPU-6150's: 3 rad/s of white noise on each 1 kHz sample is no "
                           "gyroscope"),
    "gyro_random_walk": (1.0, "rad/s^2/sqrt(Hz)",
                         "a bias wandering by about 1 rad/s in each second is no gyroscope"),
    "gyro_bias_rad_per_s": (10.0, "rad/s",
                            "MEMS gyros' biases are a few deg/s; one of 10 rad/s (570 deg/s) is no gyroscope"),
    "accel_noise_density": (1.0, "m/s^2/sqrt(Hz)",
                            "over 250 times an MPU-6150's: 3 g of white noise on each 1 kHz sample is no "
                            "accelerometer"),
    "accel_random_walk": (10.0, "m/s^3/sqrt(Hz)",
                          "a bias wandering by about 1 g in each second is no accelerometer"),
}


def imu_error_bound_error(field_name: str, value) -> str | None:
    """Why the finite ``value`` (a number; three for ``gyro_bias_rad_per_s``) is too large for the IMU error
    ``field_name`` of :data:`IMU_ERROR_BOUNDS`, or None (the check of :class:`SimConfig` and of ``cmax
    simulate``'s IMU options; the message names the bound, not the field)."""
    bound, units, why = IMU_ERROR_BOUNDS[field_name]
    if float(np.max(np.abs(np.asarray(value, dtype=np.float64)))) <= bound:
        return None
    each = " on each axis" if np.ndim(value) else ""
    return f"must be at most {bound:g} {units}{each} ({why}), got {value!r}"

@dataclass(frozen=True)
class SimConfig:
    """Simulator settings (all have defaults; units in the names).

    Camera: ``camera_scale`` scales MVSEC's 346 x 260 DAVIS geometry (f, c scaled along; at least
    :data:`MIN_CAMERA_SIDE_PX` on a side), ``baseline_m``.
    Motion: ``speed_scale`` (indoor / rotation trajectories), ``driving_speed_mps``, ``still_start_s`` (the
    camera stands still for that long first, then starts smoothly: :class:`~.trajectories.StillStart`).
    Sensor: ``contrast_threshold`` (log units), ``threshold_sigma`` (per-pixel std, log units),
    ``refractory_s``, ``noise_rate_hz`` (background events per pixel per second), ``hot_pixel_fraction``
    and ``hot_pixel_rate_hz``, ``time_resolution_s`` (event time rounding; 0 = none).
    Rendering: ``max_px_per_step`` (applied to the ``motion_percentile`` of the predicted pixel motion),
    ``max_log_per_step`` (None = contrast threshold), ``chunk_s``, ``max_steps_per_chunk``.
    Outputs: ``frame_rate_hz``, ``gt_rate_hz``, ``imu_rate_hz`` (0 = no IMU), ``t_start_s`` (absolute
    time of t = 0), ``right_frames`` (write right grayscale frames), ``flow_frame0_quirk`` (copy GT
    flow frame 1 into frame 0, as MVSEC's files do).
    Flashing: ``flash_hz``, ``flash_amp_log`` (lamp log-intensity amplitude), ``flash_global_amp_log``
    (amplitude added to every pixel), ``num_lamps``.
    ``lens``: "pinhole" (rectified cameras, no distortion) or "mvsec" (MVSEC's fisheye lenses on both
    cameras, the recording on the raw grid; :mod:`.lens`).
    IMU errors (Kalibr's IMU noise model, its imu.yaml names; all zero by default, an ideal IMU):
    ``gyro_noise_density`` (rad/s/sqrt(Hz)) and ``accel_noise_density`` (m/s^2/sqrt(Hz)) white noise,
    ``gyro_random_walk`` (rad/s^2/sqrt(Hz)) and ``accel_random_walk`` (m/s^3/sqrt(Hz)) bias random walks
    from zero, and a constant ``gyro_bias_rad_per_s`` (3,) added to every gyro sample (IMU frame); drawn
    from their own random stream of the seed, so the events and GT do not change with them; each at most its
    :data:`IMU_ERROR_BOUNDS` (no IMU has larger ones). Presets: :data:`IMU_NOISE_PRESETS`.
    ``progress``: show a tqdm progress bar.
    """

    camera_scale: float = 1.0
    baseline_m: float = MVSEC_BASELINE_M
    speed_scale: float = 1.0
    driving_speed_mps: float = 8.0
    still_start_s: float = 0.0
    contrast_threshold: float = 0.25
    threshold_sigma: float = 0.03
    refractory_s: float = 1e-4
    noise_rate_hz: float = 0.1
    hot_pixel_fraction: float = 1e-4
    hot_pixel_rate_hz: float = 50.0
    time_resolution_s: float = 1e-6
    max_px_per_step: float = 0.5
    motion_percentile: float = 97.0
    max_log_per_step: float | None = None
    chunk_s: float = 0.005
    max_steps_per_chunk: int = 64
    frame_rate_hz: float = 32.0
    gt_rate_hz: float = 20.0
    imu_rate_hz: float = 1000.0
    t_start_s: float = 1000.0
    right_frames: bool = True
    flow_frame0_quirk: bool = False
    flash_hz: float = 120.0
    flash_amp_log: float = 0.35
    flash_global_amp_log: float = 0.0
    num_lamps: int = 3
    lens: str = "pinhole"
    gyro_noise_density: float = 0.0
    gyro_random_walk: float = 0.0
    gyro_bias_rad_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_noise_density: float = 0.0
    accel_random_walk: float = 0.0
    progress: bool = True

    def __post_init__(self) -> None:
        positive = ["camera_scale", "baseline_m", "speed_scale", "driving_speed_mps", "contrast_threshold",
                    "max_px_per_step", "chunk_s", "frame_rate_hz", "gt_rate_hz", "flash_hz"]
        nonneg = ["still_start_s", "imu_rate_hz", "threshold_sigma", "refractory_s", "noise_rate_hz",
                  "hot_pixel_fraction", "hot_pixel_rate_hz", "time_resolution_s", "flash_amp_log",
                  "flash_global_amp_log",
                  "gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk"]
        for name in (*positive, *nonneg, "motion_percentile", "t_start_s"):
            # a numpy number (np.float32(0.5), np.arange's np.int64) is held as the Python number it is: it had been
            # refused as "must be a finite number > 0, got np.float32(0.5)", which it is
            v = getattr(self, name)
            if isinstance(v, (np.integer, np.floating)):
                object.__setattr__(self, name, v.item())
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"SimConfig.{name} must be a finite number > 0, got {v!r}")
        small = camera_scale_error(self.camera_scale)
        if small:
            raise ValueError(f"SimConfig.camera_scale {small}")
        if self.camera_scale > MAX_CAMERA_SCALE:
            raise ValueError(f"SimConfig.camera_scale must be at most {MAX_CAMERA_SCALE:g} (a {MVSEC_WIDTH * 4} x "
                             f"{MVSEC_HEIGHT * 4} camera; the rendering's arrays grow with its square), got "
                             f"{self.camera_scale!r}")
        # (a bool was taken as the number 1 or 0, and any value as a switch: the text "no" wrote right frames)
        for name in ("motion_percentile", "t_start_s", "max_log_per_step"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer,
                                                                                      np.floating))):
                raise ValueError(f"SimConfig.{name} must be a number, got {v!r}")
        for name in ("right_frames", "flow_frame0_quirk", "progress"):
            flag(f"SimConfig.{name}", getattr(self, name), ValueError)
        for name in nonneg:
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"SimConfig.{name} must be a finite number >= 0, got {v!r}")
        bias = self.gyro_bias_rad_per_s
        if (isinstance(bias, (str, bytes)) or np.shape(bias) != (3,)
                or not all(isinstance(b, (int, float, np.integer, np.floating)) and np.isfinite(b) for b in bias)):
            raise ValueError(f"SimConfig.gyro_bias_rad_per_s must be three finite rad/s values, got {bias!r}")
        for name in IMU_ERROR_BOUNDS:
            large = imu_error_bound_error(name, getattr(self, name))
            if large:
                raise ValueError(f"SimConfig.{name} {large}")
        if not (0 < self.motion_percentile <= 100):
            raise ValueError("SimConfig.motion_percentile must be in (0, 100]")
        if self.hot_pixel_fraction > 1:
            raise ValueError("SimConfig.hot_pixel_fraction must be <= 1")
        if self.max_log_per_step is not None and not (self.max_log_per_step > 0):
            raise ValueError("SimConfig.max_log_per_step must be > 0 or None")
        for name in ("max_steps_per_chunk", "num_lamps"):  # (int() made 2.5 steps 2 and 0.5 lamps an error)
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"SimConfig.{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.lens, str) or self.lens not in LENSES:
            raise ValueError(f"SimConfig.lens must be one of {sorted(LENSES)}, got {self.lens!r}")
        if not np.isfinite(self.t_start_s) or abs(self.t_start_s) > 1e8:
            raise ValueError("SimConfig.t_start_s must be finite and |t| <= 1e8 s (float64 microseconds)")

    @property
    def camera(self) -> PinholeCamera:
        cam = PinholeCamera()
        return cam if self.camera_scale == 1.0 else cam.scaled(self.camera_scale)

    @property
    def rig(self) -> StereoRig:
        return StereoRig(self.camera, self.baseline_m)


@dataclass
class SimResult:
    """In-memory simulation output (times absolute, seconds).

    Attributes:
        events: {"left": (N, 4) float64 [x, y, t, p], "right": ...}, sorted by time.
        frames, frame_ts: {"left": (M, H, W) uint8, ...} and (M,) float64.
        gt_ts: (F,) float64. depth: (F, H, W) float32 metres on the rectified grid (NaN = none). pose: (F, 4,
            4) T_world_cam.
        flow_dist: (F, 2, H, W) float64 pixels, on the raw grid (the rectified one without a lens).
        depth_raw: (F, H, W) float32 metres on the raw grid (the raw camera's z), or None without a lens.
        lenses: ``{"left": Lens, "right": Lens}`` (:mod:`.lens`), or None without one.
        imu, imu_ts: (K, 6) ``[ax, ay, az, wx, wy, wz]`` in the left camera frame (m/s^2, rad/s; the ideal
            :meth:`~.trajectories.Trajectory.imu` plus :func:`imu_errors`) and (K,) times, or None.
        scene, trajectory, config, rig: what produced it. render_steps: number of render steps.
    """

    events: dict
    frames: dict
    frame_ts: np.ndarray
    gt_ts: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    flow_dist: np.ndarray
    scene: Scene
    trajectory: Trajectory
    config: SimConfig
    rig: StereoRig
    render_steps: int = 0
    info: dict = field(default_factory=dict)
    imu: np.ndarray | None = None
    imu_ts: np.ndarray | None = None
    depth_raw: np.ndarray | None = None
    lenses: dict | None = None


def list_scenes() -> list[str]:
    """Names accepted by :func:`simulate`."""
    return list(SCENES)


def _rngs(seed: int):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    ss = np.random.SeedSequence(int(seed))
    names = ["scene", "trajectory", "left", "right", "imu"]  # (a child's stream does not depend on how many)
    return {n: np.random.default_rng(s) for n, s in zip(names, ss.spawn(len(names)), strict=True)}


def build_scene(scene: str, duration_s: float, seed: int = 0,
                config: SimConfig | None = None) -> tuple[Scene, Trajectory]:
    """The scene geometry and the left camera's trajectory for ``scene`` (deterministic per seed)."""
    config = config or SimConfig()
    sc, traj = _build_scene(scene, duration_s, seed, config)
    return sc, (traj if config.still_start_s == 0 else StillStart(traj, float(config.still_start_s)))


def _build_scene(scene: str, duration_s: float, seed: int, config: SimConfig) -> tuple[Scene, Trajectory]:
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {list_scenes()}")
    r = _rngs(seed)
    if scene in ("indoor_flying", "flashing"):
        b = indoor_room(r["scene"])
        if scene == "flashing":
            add_flashing_lights(b, r["scene"], config.flash_amp_log, int(config.num_lamps))
        traj = indoor_trajectory(r["trajectory"], config.speed_scale)
        glob = config.flash_global_amp_log if scene == "flashing" else 0.0
        return b.build(config.flash_hz, glob), traj
    if scene == "outdoor_driving":
        length = config.driving_speed_mps * (duration_s + 1.0) + 120.0
        b = driving_street(r["scene"], length)
        return b.build(), driving_trajectory(r["trajectory"], config.driving_speed_mps)
    b = rotation_room(r["scene"])
    return b.build(), rotation_trajectory(r["trajectory"], config.speed_scale)


def _max_motion_px(camera: PinholeCamera, depth: np.ndarray, T0: np.ndarray, T1: np.ndarray,
                   stride: int = 6, percentile: float = 99.0, lens=None, gain: float = 1.0) -> float:
    """Large displacement (pixels; the ``percentile`` of a pixel subsample's 3-D points) between poses.
    With a ``lens`` the pixels see through its points and the displacement is the raw grid's (the moved
    point taken back through the lens); ``gain`` (the lens's :meth:`~.lens.Lens.raw_gain`) scales the
    rotation bound used when no pixel sees a surface."""
    Z = depth[::stride, ::stride]
    yy, xx = np.mgrid[0:camera.height:stride, 0:camera.width:stride].astype(np.float64)
    qx, qy = (xx, yy) if lens is None else (m[::stride, ::stride] for m in lens.maps)
    ok = np.isfinite(Z)
    if not ok.any():
        # no surface: rotation bound from the relative rotation angle
        R = (invert_pose(T1) @ T0)[:3, :3]
        ang = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
        return float(ang * camera.f * 2 * gain)
    Z, xx, yy, qx, qy = Z[ok], xx[ok], yy[ok], qx[ok], qy[ok]
    P = np.stack([(qx - camera.cx) / camera.f * Z, (qy - camera.cy) / camera.f * Z, Z], axis=1)
    T = invert_pose(T1) @ T0
    Q = P @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(Q[:, 2], 0.05)
    x1, y1 = camera.f * Q[:, 0] / z + camera.cx, camera.f * Q[:, 1] / z + camera.cy
    if lens is not None:
        from eval.calibration import rectified_to_raw

        x1, y1 = rectified_to_raw(lens.calibration, x1, y1)
    d = np.hypot(x1 - xx, y1 - yy)
    d = d[np.isfinite(d)]
    return float(np.percentile(d, percentile)) if d.size else float("inf")


def _to_uint8(L: np.ndarray) -> np.ndarray:
    return np.clip(np.round(255.0 * np.exp(L)), 0, 255).astype(np.uint8)


def _checked_duration(duration_s, config: SimConfig) -> float:
    """``duration_s`` as a float: ValueError unless it is a finite number > 0 (not a bool) that outlasts
    ``config.still_start_s`` (a camera still for the whole sequence never moves: no motion to measure)."""
    if (isinstance(duration_s, bool) or not isinstance(duration_s, (int, float, np.integer, np.floating))
            or not np.isfinite(duration_s) or duration_s <= 0):
        raise ValueError(f"duration_s must be a finite number > 0, got {duration_s!r}")
    if config.still_start_s >= duration_s:
        raise ValueError(f"SimConfig.still_start_s ({config.still_start_s:g} s) must be shorter than duration_s "
                         f"({float(duration_s):g} s): the camera would never move")
    return float(duration_s)


def _fixed_output_bytes(duration_s: float, config: SimConfig) -> int:
    """Bytes of the arrays of a simulation whose size the duration fixes, as :func:`write_result` counts them
    (uncompressed): the frames and the GT (depth, flow, pose, raw depth with a lens); the events come on top."""
    H, W = config.camera.shape
    n_frames = int(np.floor(duration_s * config.frame_rate_hz + 1e-9)) + 1
    n_gt = int(np.floor(duration_s * config.gt_rate_hz + 1e-9)) + 1
    per_gt = H * W * (4 + 2 * 8 + (4 if config.lens != "pinhole" else 0)) + 16 * 8
    return n_frames * H * W * (2 if config.right_frames else 1) + n_gt * per_gt


def run_simulation(scene: str, duration_s: float = 4.0, seed: int = 0,
                   config: SimConfig | None = None) -> SimResult:
    """Simulate ``duration_s`` seconds of ``scene`` in memory (see the module doc for the timeline)."""
    config = config or SimConfig()
    duration_s = _checked_duration(duration_s, config)
    sc, traj = build_scene(scene, duration_s, seed, config)
    rngs = _rngs(seed)
    rig = config.rig
    cam = rig.camera
    H, W = cam.shape
    t_start = float(config.t_start_s)
    lenses = make_lenses(config.lens, rig)
    pts = {s: None if lenses is None else lenses[s].points for s in ("left", "right")}
    gain = 1.0 if lenses is None else max(lens.raw_gain() for lens in lenses.values())

    def poses(t):
        Tl = traj.pose(t)
        return Tl, rig.right_pose(Tl)

    # ---- sensor state
    omega = 2.0 * np.pi * sc.flash_hz
    L_new = {s: np.empty((H, W)) for s in ("left", "right")}
    A_new = {s: np.empty((H, W)) for s in ("left", "right")}
    Z_buf = np.empty((H, W))
    base_prev, A_prev, L_prev = {}, {}, {}
    Tl, Tr = poses(0.0)
    for side, T in (("left", Tl), ("right", Tr)):
        render(sc, cam, T, 0.0, out_L=L_new[side], out_Z=Z_buf, out_A=A_new[side], points=pts[side])
        if side == "left":
            depth_prev = Z_buf.copy()
        elif lenses is not None:  # the right lens's raw motion differs from the left's: both bound the steps
            depth_prev_right = Z_buf.copy()
        L_prev[side] = L_new[side].copy()
        A_prev[side] = A_new[side].copy()
        base_prev[side] = L_prev[side] - A_prev[side] * np.sin(omega * 0.0)
    pix, hot = {}, {}
    for side in ("left", "right"):
        rng = rngs[side]
        pix[side] = DvsPixels.create(L_prev[side], rng, config.contrast_threshold, config.threshold_sigma,
                                     config.refractory_s)
        n_hot = int(round(config.hot_pixel_fraction * H * W))
        hot[side] = np.sort(rng.choice(H * W, n_hot, replace=False)) if n_hot else np.zeros(0, np.int64)
    max_log = config.max_log_per_step or config.contrast_threshold
    flash_rate = omega * sc.max_flash_amp  # max |dL/dt| of the flicker

    def advance(side: str, t0: float, t1: float, buf: list) -> None:
        """Events of one camera over a render step [t0, t1] (the flicker is sub-stepped analytically)."""
        Ln, An = L_new[side], A_new[side]
        if flash_rate == 0:
            buf.append(pix[side].step(L_prev[side], Ln, t0, t1))
            L_prev[side][:] = Ln
            return
        base_new = Ln - An * np.sin(omega * t1)
        n_f = int(np.ceil(flash_rate * (t1 - t0) / max_log - 1e-9)) if flash_rate > 0 else 1
        flashing = np.flatnonzero((A_prev[side] != 0) | (An != 0)) if n_f > 1 else np.zeros(0, np.int64)
        if flashing.size == 0:
            buf.append(pix[side].step(L_prev[side], Ln, t0, t1))
        else:
            mask = np.ones(H * W, bool)
            mask[flashing] = False
            still = np.flatnonzero(mask)
            buf.append(pix[side].step(L_prev[side].ravel()[still], Ln.ravel()[still], t0, t1, still))
            b0, b1 = base_prev[side].ravel()[flashing], base_new.ravel()[flashing]
            a0, a1 = A_prev[side].ravel()[flashing], An.ravel()[flashing]
            l_prev = L_prev[side].ravel()[flashing]
            tk_prev = t0
            for k in range(1, n_f + 1):
                wk = k / n_f
                tk = t0 + (t1 - t0) * wk if k < n_f else t1
                lk = (Ln.ravel()[flashing] if k == n_f
                      else b0 + wk * (b1 - b0) + (a0 + wk * (a1 - a0)) * np.sin(omega * tk))
                buf.append(pix[side].step(l_prev, lk, tk_prev, tk, flashing))
                l_prev, tk_prev = lk, tk
        L_prev[side][:] = Ln
        A_prev[side][:] = An
        base_prev[side] = base_new

    n_chunks = int(np.ceil(duration_s / config.chunk_s - 1e-9))
    chunk_edges = np.minimum(np.arange(n_chunks + 1) * config.chunk_s, duration_s)
    chunk_edges[-1] = duration_s
    out = {"left": [], "right": []}
    steps_total = 0
    bar = None
    if config.progress:
        from tqdm import tqdm
        bar = tqdm(total=n_chunks, desc=f"simulate {scene}", unit="chunk", leave=False)
    try:
        for c in range(n_chunks):
            ta, tb = float(chunk_edges[c]), float(chunk_edges[c + 1])
            if tb <= ta:
                continue
            need = _max_motion_px(cam, depth_prev, traj.pose(ta), traj.pose(tb), percentile=config.motion_percentile,
                                  lens=None if lenses is None else lenses["left"], gain=gain) / config.max_px_per_step
            if lenses is not None:
                need = max(need, _max_motion_px(cam, depth_prev_right, poses(ta)[1], poses(tb)[1],
                                                percentile=config.motion_percentile, lens=lenses["right"],
                                                gain=gain) / config.max_px_per_step)
            n = int(min(max(np.ceil(need), 1), config.max_steps_per_chunk))
            t_steps = ta + (tb - ta) * np.arange(1, n + 1) / n
            t_steps[-1] = tb
            t_prev = ta
            buf = {"left": [], "right": []}
            for ts in t_steps:
                ts = float(ts)
                Tl, Tr = poses(ts)
                for side, T in (("left", Tl), ("right", Tr)):
                    render(sc, cam, T, ts, out_L=L_new[side], out_Z=Z_buf, out_A=A_new[side], points=pts[side])
                    if side == "left":
                        depth_prev[:] = Z_buf
                    elif lenses is not None:
                        depth_prev_right[:] = Z_buf
                    advance(side, t_prev, ts, buf[side])
                t_prev = ts
            steps_total += n
            for side in ("left", "right"):
                buf[side].append(noise_events(rngs[side], (H, W), ta, tb, config.noise_rate_hz, hot[side],
                                              config.hot_pixel_rate_hz))
                x = np.concatenate([b[0] for b in buf[side]])
                y = np.concatenate([b[1] for b in buf[side]])
                t = np.concatenate([b[2] for b in buf[side]])
                p = np.concatenate([b[3] for b in buf[side]])
                order = np.argsort(t, kind="stable")
                arr = np.empty((order.size, 4))
                arr[:, 0] = x[order]
                arr[:, 1] = y[order]
                arr[:, 2] = t[order]
                arr[:, 3] = p[order]
                out[side].append(arr)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    events = {}
    res = float(config.time_resolution_s)
    for side in ("left", "right"):
        ev = np.concatenate(out[side]) if out[side] else np.zeros((0, 4))
        if res > 0:
            ev[:, 2] = np.round(ev[:, 2] / res) * res
        ev[:, 2] += t_start
        events[side] = ev

    # ---- frames
    n_frames = int(np.floor(duration_s * config.frame_rate_hz + 1e-9)) + 1
    frame_t = np.arange(n_frames) / config.frame_rate_hz
    frames = {"left": np.empty((n_frames, H, W), np.uint8)}
    if config.right_frames:
        frames["right"] = np.empty((n_frames, H, W), np.uint8)
    for i, t in enumerate(frame_t):
        Tl, Tr = poses(float(t))
        frames["left"][i] = _to_uint8(render(sc, cam, Tl, float(t), points=pts["left"])[0])
        if config.right_frames:
            frames["right"][i] = _to_uint8(render(sc, cam, Tr, float(t), points=pts["right"])[0])

    # ---- ground truth (left camera)
    n_gt = int(np.floor(duration_s * config.gt_rate_hz + 1e-9)) + 1
    gt_t = np.arange(n_gt + 1) / config.gt_rate_hz  # one extra pose for the last flow
    gt_pose = traj.poses(gt_t)
    depth = np.empty((n_gt, H, W), np.float32)
    flow = np.empty((n_gt, 2, H, W))
    depth_raw = None if lenses is None else np.empty((n_gt, H, W), np.float32)
    if lenses is not None:
        from eval.calibration import raw_depth_ratio

        z_ratio = raw_depth_ratio(lenses["left"].calibration, *lenses["left"].maps)
    for i in range(n_gt):
        Z = render(sc, cam, gt_pose[i], float(gt_t[i]))[1]
        depth[i] = Z
        if lenses is None:
            flow[i] = flow_from_depth(cam, Z, gt_pose[i], gt_pose[i + 1])
        else:  # the raw pixels' rectified depth, then the raw camera's
            Zq = render(sc, cam, gt_pose[i], float(gt_t[i]), points=pts["left"])[1]
            depth_raw[i] = Zq * z_ratio
            flow[i] = raw_flow_from_depth(lenses["left"], cam.f, cam.cx, cam.cy, Zq, gt_pose[i], gt_pose[i + 1])
    if config.flow_frame0_quirk and n_gt > 1:
        flow[0] = flow[1]

    imu = imu_ts = None
    if config.imu_rate_hz > 0:
        imu_t = np.arange(int(np.floor(duration_s * config.imu_rate_hz + 1e-9)) + 1) / config.imu_rate_hz
        imu = traj.imu(imu_t) + imu_errors(imu_t.size, config.imu_rate_hz, config, rngs["imu"])
        imu_ts = t_start + imu_t

    return SimResult(events, frames, t_start + frame_t, t_start + gt_t[:n_gt], depth, gt_pose[:n_gt], flow,
                     sc, traj, config, rig, steps_total,
                     {"scene": scene, "seed": int(seed), "duration_s": duration_s, "lens": config.lens}, imu, imu_ts,
                     depth_raw, lenses)


#: ``SimConfig`` IMU settings by name (``cmax simulate --imu-noise``). ``mpu6150``: the white-noise densities
#: of the InvenSense MPU-6000 family's datasheet (DAVIS cameras carry an MPU-6050/6150 or an MPU-9250, by
#: libcaer's ``DAVIS_CONFIG_IMU_TYPE``): gyro rate noise 0.005 deg/s/sqrt(Hz), accelerometer 400 ug/sqrt(Hz).
#: The datasheet gives no bias random walk, and these are not MVSEC's own calibration (its files hold none).
IMU_NOISE_PRESETS = {
    "ideal": {"gyro_noise_density": 0.0, "accel_noise_density": 0.0},
    "mpu6150": {"gyro_noise_density": float(np.deg2rad(0.005)), "accel_noise_density": 400e-6 * 9.81},
}


def imu_errors(n: int, rate_hz: float, config: SimConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, 6) errors ``[ax, ay, az, wx, wy, wz]`` of ``n`` IMU samples at ``rate_hz``, Kalibr's discrete model
    of ``config``'s densities (dt = 1 / rate): white noise of std ``density / sqrt(dt)``, a bias that walks
    from zero by steps of std ``random_walk * sqrt(dt)`` (plus the constant ``gyro_bias_rad_per_s``). Zeros,
    and nothing drawn, for an ideal IMU. The draws are made in a fixed order (accelerometer noise, its walk,
    gyro noise, its walk), each only where its density is set: the same settings and seed give the same
    errors, but turning one term on changes the values of those drawn after it."""
    out = np.zeros((int(n), 6))
    out[:, 3:] = np.asarray(config.gyro_bias_rad_per_s, dtype=np.float64)
    dt = 1.0 / float(rate_hz)
    for cols, density, walk in ((slice(0, 3), config.accel_noise_density, config.accel_random_walk),
                                (slice(3, 6), config.gyro_noise_density, config.gyro_random_walk)):
        if density > 0:
            out[:, cols] += rng.standard_normal((n, 3)) * (density / np.sqrt(dt))
        if walk > 0:
            steps = rng.standard_normal((n, 3)) * (walk * np.sqrt(dt))
            steps[0] = 0.0
            out[:, cols] += np.cumsum(steps, axis=0)
    return out


def imu_has_errors(config: SimConfig) -> bool:
    """Whether the simulated IMU has any noise, bias or bias walk (else it is ideal)."""
    return bool(any(d > 0 for d in (config.accel_noise_density, config.accel_random_walk, config.gyro_noise_density,
                                    config.gyro_random_walk)) or np.any(np.asarray(config.gyro_bias_rad_per_s) != 0))


def imu_yaml(config: SimConfig, rostopic: str = "/davis/left/imu") -> str:
    """The simulated IMU's noise as Kalibr's imu.yaml (its four densities, topic and rate), with the constant
    gyro bias the simulator added (``simulated_gyro_bias_rad_per_s``, not a Kalibr key). A density the
    simulation left at zero gets a comment: Kalibr weighs its residuals by the densities and needs them
    positive, so such a file describes the data, not a calibration to run."""
    densities = (config.accel_noise_density, config.accel_random_walk, config.gyro_noise_density,
                 config.gyro_random_walk)
    lines = [] if all(d > 0 for d in densities) else [
        "# zero densities: that error was not simulated (Kalibr needs them > 0; give your IMU's own values)"]
    lines += [f"accelerometer_noise_density: {float(config.accel_noise_density)!r}",
             f"accelerometer_random_walk: {float(config.accel_random_walk)!r}",
             f"gyroscope_noise_density: {float(config.gyro_noise_density)!r}",
             f"gyroscope_random_walk: {float(config.gyro_random_walk)!r}",
             f"rostopic: {rostopic}",
             f"update_rate: {float(config.imu_rate_hz)!r}",
             "simulated_gyro_bias_rad_per_s: [" + ", ".join(repr(float(b)) for b in config.gyro_bias_rad_per_s) + "]"]
    return "\n".join(lines) + "\n"


def pinhole_as_equidistant(camera: PinholeCamera) -> np.ndarray:
    """Equidistant coefficients k1..k4 that make Kalibr's equidistant model a pinhole (no distortion).

    The equidistant model maps a ray at angle theta to the normalised radius
    ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``; a pinhole needs ``tan(theta)``.
    The coefficients are the least-squares fit over the angles the sensor sees (+5 %); the largest
    residual is below 0.01 px on MVSEC's geometry (checked by the tests through
    :func:`eval.calibration.raw_to_rectified`). Zero coefficients would describe a fisheye lens.
    """
    r = np.hypot(max(camera.cx, camera.width - 1 - camera.cx), max(camera.cy, camera.height - 1 - camera.cy))
    th = np.linspace(0.0, 1.05 * np.arctan(r / camera.f), 2000)
    A = np.stack([th**3, th**5, th**7, th**9], axis=1)
    k, *_ = np.linalg.lstsq(A, np.tan(th) - th, rcond=None)
    return k


def _calibration(rig: StereoRig, lenses: dict | None = None):
    from eval.calibration import CameraCalibration, StereoCalibration, stereo_extrinsics_from_rectification

    if lenses is not None:
        left, right = lenses["left"].calibration, lenses["right"].calibration
        right = replace(right, T_cn_cnm1=stereo_extrinsics_from_rectification(left, right))
        # the IMU is written in the rectified left camera's frame: from it to the raw left camera is R^T
        # (R: raw -> rectified), as a real camchain's T_cam_imu maps the IMU into the raw camera
        T_cam_imu = np.eye(4)
        T_cam_imu[:3, :3] = np.asarray(left.rectification_matrix, dtype=np.float64).T
        left = replace(left, extras={**left.extras, "T_cam_imu": T_cam_imu.tolist()})
        return StereoCalibration(left, _with_imu_of(right, T_cam_imu))
    cam = rig.camera
    P_left = np.array([[cam.f, 0.0, cam.cx, 0.0], [0.0, cam.f, cam.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P_right = P_left.copy()
    P_right[0, 3] = -cam.f * rig.baseline_m
    T_rl = invert_pose(rig.T_left_right)  # left-camera coordinates -> right-camera coordinates
    common = dict(intrinsics=(cam.f, cam.f, cam.cx, cam.cy), distortion_model="equidistant",
                  distortion_coeffs=pinhole_as_equidistant(cam), resolution=(cam.width, cam.height),
                  rectification_matrix=np.eye(3))
    # the IMU is written in the left camera's frame (T_cam_imu the identity: a camchain without one leaves
    # cmax solve --gyro to assume it, with a note)
    left = CameraCalibration(projection_matrix=P_left, extras={"T_cam_imu": np.eye(4).tolist()}, **common)
    right = CameraCalibration(projection_matrix=P_right, T_cn_cnm1=T_rl, **common)
    return StereoCalibration(left, _with_imu_of(right, np.eye(4)))


def _with_imu_of(right, T_left_imu: np.ndarray):
    """``right`` with the T_cam_imu Kalibr's camchain-imucam gives every camera relative to its one IMU (here
    the left camera's): ``T_cn_cnm1 @ T_cam0_imu``. ``cmax solve --camera right --gyro --gyro-imu left`` reads
    the left IMU through it."""
    T = np.asarray(right.T_cn_cnm1, dtype=np.float64) @ np.asarray(T_left_imu, dtype=np.float64)
    return replace(right, extras={**right.extras, "T_cam_imu": T.tolist()})


def write_result(result: SimResult, out_dir, name: str) -> dict:
    """Write ``NAME_data.hdf5``, ``NAME_gt.hdf5`` and ``NAME_calib/`` under ``out_dir``; returns the paths.

    The three are written into a temporary folder of ``out_dir`` and moved into place together at the end,
    so an interrupted or failed write leaves the earlier files (or none) and no part of a new sequence. As
    :mod:`cmax.atomic` writes a file, each file is flushed to the disk before its move (the HDF5 writers' and
    the calibration's atomic writes) and ``out_dir`` after the moves, so that after a power loss it holds the
    earlier sequence or the new one."""
    import shutil
    import tempfile

    from cmax import interrupts
    from cmax.atomic import fsync_path, remove_stale_temps, require_free, temp_prefix

    final = Path(out_dir)
    if final.is_dir():
        remove_stale_temps(final)  # of killed runs (``.NAME.PID.*.tmp`` of processes that no longer run)
    # every array as written, uncompressed (the frames and GT are written lzf-compressed: an upper bound);
    # HDF5 can crash the process on a full disk, so it is checked first (before out_dir is made: a refused
    # write leaves no new, empty folder)
    arrays = [*result.events.values(), *result.frames.values(), result.depth, result.flow_dist, result.pose,
              *([] if result.depth_raw is None else [result.depth_raw])]
    require_free(final / name, sum(int(np.asarray(a).nbytes) for a in arrays), "the simulated sequence (uncompressed)")
    final.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(name), suffix=".tmp", dir=final))
    try:
        paths = _write_result_files(result, tmp, name)
        keys = ("data", "gt", "calib_dir")
        targets = {k: final / paths[k].name for k in keys}
        # the earlier outputs are moved aside first (files, folders or links alike), and back if a move fails;
        # a Ctrl-C waits for the moves (or their undoing) to finish
        old = tmp / "earlier"
        old.mkdir()
        aside, done = {}, []
        with interrupts.deferred():
            try:
                for k in keys:
                    if targets[k].exists() or targets[k].is_symlink():
                        os.replace(targets[k], old / targets[k].name)
                        aside[k] = old / targets[k].name
                for k in keys:
                    os.replace(paths[k], targets[k])
                    done.append(k)
            except BaseException:
                for k in reversed(done):
                    os.replace(targets[k], paths[k])
                for k, earlier in aside.items():
                    os.replace(earlier, targets[k])
                raise
            fsync_path(final, folder=True)  # the moves reach the disk (cmax.atomic.commit_temp's rule)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    calib = targets["calib_dir"]
    return {"data": targets["data"], "gt": targets["gt"], "calib_dir": calib,
            "camchain": calib / paths["camchain"].name,
            "rectification_maps": [calib / m.name for m in paths["rectification_maps"]]}


def _write_result_files(result: SimResult, out: Path, name: str) -> dict:
    from cmax.mvsec import write_mvsec_data
    from eval.calibration import write_camchain, write_rectification_maps
    from eval.mvsec_gt import write_mvsec_gt

    cams = {}
    for side in ("left", "right"):
        cams[side] = {"events": result.events[side], "image_raw_ts": result.frame_ts}
        if side in result.frames:
            cams[side]["image_raw"] = result.frames[side]
    imu = None if result.imu is None else {"left": (result.imu, result.imu_ts)}
    data_path = write_mvsec_data(out / f"{name}_data.hdf5", cams, imu=imu)
    gt_path = write_mvsec_gt(out / f"{name}_gt.hdf5", depth_image_rect=result.depth,
                             depth_image_rect_ts=result.gt_ts, pose=result.pose, pose_ts=result.gt_ts,
                             flow_dist=result.flow_dist, flow_dist_ts=result.gt_ts,
                             odometry=result.pose, odometry_ts=result.gt_ts, depth_image_raw=result.depth_raw,
                             pose_frame="rectified")
    calib_dir = out / f"{name}_calib"
    camchain = write_camchain(calib_dir / f"camchain-imucam-{name}.yaml", _calibration(result.rig, result.lenses))
    imu_file = calib_dir / f"imu-{name}.yaml"
    if result.imu is not None and imu_has_errors(result.config):
        from cmax.atomic import write_text_atomic

        write_text_atomic(imu_file, imu_yaml(result.config))
    else:  # an ideal IMU has no noise to describe; an earlier noisy run's file would now be wrong
        imu_file.unlink(missing_ok=True)
    if result.lenses is None:
        xx, yy = result.rig.camera.pixel_grid()
        maps = write_rectification_maps(calib_dir, name, xx, yy, xx, yy)
    else:
        maps = write_rectification_maps(calib_dir, name, *result.lenses["left"].maps, *result.lenses["right"].maps)
    return {"data": Path(data_path), "gt": Path(gt_path), "calib_dir": calib_dir, "camchain": Path(camchain),
            "rectification_maps": [Path(m) for m in maps]}


def simulate(scene: str, out_dir, name: str | None = None, duration_s: float = 4.0, seed: int = 0,
             config: SimConfig | None = None, **overrides) -> dict:
    """Simulate ``scene`` and write an MVSEC-layout sequence.

    Args:
        scene: one of :func:`list_scenes`. out_dir: output folder (created).
        name: sequence name (default ``sim_<scene>_s<seed>``).
        duration_s: seconds of simulated time. seed: non-negative integer (same seed, same outputs).
        config: :class:`SimConfig`; ``overrides`` replace single fields (e.g. ``progress=False``).

    Returns:
        ``{"data", "gt", "calib_dir", "camchain", "rectification_maps", "num_events": {side: N},
        "render_steps"}``.

    Raises:
        ValueError: bad arguments, or a simulation in which a camera fired no event (nothing is written).
    """
    config = config or SimConfig()
    if overrides:
        unknown = set(overrides) - set(asdict(config))
        if unknown:
            raise ValueError(f"unknown SimConfig fields {sorted(unknown)}")
        config = replace(config, **overrides)
    name = name or f"sim_{scene}_s{seed}"
    if not name or os.sep in name or name.startswith("."):
        raise ValueError(f"invalid sequence name {name!r}")
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {list_scenes()}")
    duration_s = _checked_duration(duration_s, config)
    from cmax.atomic import require_free

    # the frames and GT alone (their size is the duration's) are checked before the simulation, which may take
    # hours, so that a sequence the disk cannot hold is refused at once; write_result checks all of it
    require_free(Path(out_dir) / name, _fixed_output_bytes(duration_s, config),
                 "the simulated sequence's frames and GT (uncompressed; its events come on top)")
    result = run_simulation(scene, duration_s, seed, config)
    empty = [side for side, ev in result.events.items() if ev.shape[0] == 0]
    if empty:  # (a sequence whose every window cmax solve would flag too_few_events)
        raise ValueError(
            f"simulate {scene!r}, {duration_s:g} s: the {' and '.join(empty)} camera{'s' * (len(empty) > 1)} fired "
            f"no event (no pixel crossed contrast_threshold={config.contrast_threshold:g}, and noise_rate_hz="
            f"{config.noise_rate_hz:g} and hot_pixel_fraction={config.hot_pixel_fraction:g} gave no noise): "
            f"nothing was written to {out_dir}; simulate longer, with a lower threshold or with noise")
    paths = write_result(result, out_dir, name)
    paths["num_events"] = {s: int(result.events[s].shape[0]) for s in result.events}
    paths["render_steps"] = result.render_steps
    return paths
