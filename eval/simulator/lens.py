"""Lenses with distortion for the simulator: raw (distorted) pixels that see through a rectified stereo pair.

The simulator's geometry is a rectified pinhole pair (:mod:`.camera`). With ``SimConfig(lens="mvsec")``
each camera is instead the distorted DAVIS 346 of MVSEC's indoor_flying calibration (Kalibr equidistant
fisheye ``K``, ``D`` and its rectification rotation ``R``, MVSEC.md section 3) whose rectified projection
is the simulator's pinhole (``P = [f 0 cx -f b*; 0 f cy 0; 0 0 1 0]``, scaled with ``camera_scale``):

* raw pixel ``p`` sees the ray of the rectified camera through ``q = raw_to_rectified(p)`` (undistort,
  rotate by ``R``, project by ``P``): the scene is rendered at the points ``q``
  (:class:`~.renderer.PixelPoints`), so events and frames are on the raw grid, like a real camera's; the
  texture is filtered at each raw pixel's footprint (``PixelPoints.spread``: 0.88-3.7 rectified pixels
  across on MVSEC's lenses);
* GT flow on the raw grid (MVSEC's ``flow_dist``): the 3-D point seen at ``p`` at time 0, moved into the
  camera at time 1, projected to ``q1`` by the rectified pinhole, and ``rectified_to_raw(q1) - p``;
* ``depth_image_raw``: depth at raw pixel ``p``, as the z of the raw (unrectified) camera frame:
  ``Z_raw = Z_rect (R^T d)_z`` with ``d = ((qx - cx) / f, (qy - cy) / f, 1)``
  (``eval.calibration.raw_depth_ratio``);
  ``depth_image_rect`` stays the rectified grid's z;
* poses, IMU and velocities stay the rectified left camera's (the frame the solvers estimate in).

The calibration folder then holds the lens's camchain (raw ``K``, ``D``, ``R``, ``P``, ``T_cn_cnm1``
implied by them) and its forward rectification maps, as MVSEC's do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import StereoRig, invert_pose
from .renderer import PixelPoints

__all__ = ["LENSES", "Lens", "make_lenses", "raw_flow_from_depth"]

#: Lens names accepted by ``SimConfig.lens``.
LENSES = {
    "pinhole": "rectified pinhole cameras: events on the rectified grid, identity rectification maps",
    "mvsec": "MVSEC indoor_flying's fisheye lenses (equidistant K, D and rectification R of both cameras)",
}


@dataclass(frozen=True, eq=False)
class Lens:
    """One camera's lens: its calibration (``eval.calibration.CameraCalibration``, raw K, D, R and the
    rectified P) and where its raw pixels look on the rectified grid (``points``, the forward maps)."""

    calibration: object
    points: PixelPoints

    @property
    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """(map_x, map_y), each (H, W): the rectified position of every raw pixel."""
        return self.points.qx, self.points.qy

    def raw_gain(self) -> float:
        """The largest factor by which a small rectified displacement grows on the raw grid (the largest
        singular value of ``(dq / dp)^-1`` over the image): bounds raw motion by rectified motion."""
        mx, my = self.maps
        a, b = np.gradient(mx, axis=1), np.gradient(mx, axis=0)
        c, d = np.gradient(my, axis=1), np.gradient(my, axis=0)
        J = np.stack([np.stack([a, b], -1), np.stack([c, d], -1)], -2)  # (H, W, 2, 2)
        smin = np.linalg.svd(J, compute_uv=False)[..., -1]
        return float(1.0 / np.min(smin))


def _scaled_calibration(base, rig: StereoRig, projection: np.ndarray):
    """``base`` (MVSEC's, at 346 x 260) at the rig camera's resolution, with the rig's rectified ``P``."""
    from eval.calibration import CameraCalibration

    cam = rig.camera
    w0, h0 = base.resolution
    sx, sy = cam.width / w0, cam.height / h0
    fx, fy, cx, cy = base.intrinsics
    return CameraCalibration(intrinsics=(fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5),
                             distortion_model="equidistant", distortion_coeffs=base.distortion_coeffs,
                             resolution=(cam.width, cam.height), rectification_matrix=base.rectification_matrix,
                             projection_matrix=projection)


def make_lenses(name: str, rig: StereoRig) -> dict | None:
    """``{"left": Lens, "right": Lens}`` for lens ``name`` (:data:`LENSES`) on ``rig``; None for "pinhole"."""
    if name not in LENSES:
        raise ValueError(f"unknown lens {name!r}; choose one of {sorted(LENSES)}")
    if name == "pinhole":
        return None
    from eval.calibration import (
        MVSEC_INDOOR_FLYING_LEFT,
        MVSEC_INDOOR_FLYING_RIGHT,
        rectification_maps,
    )

    cam = rig.camera
    P_left = np.array([[cam.f, 0.0, cam.cx, 0.0], [0.0, cam.f, cam.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P_right = P_left.copy()
    P_right[0, 3] = -cam.f * rig.baseline_m
    lenses = {}
    for side, base, P in (("left", MVSEC_INDOOR_FLYING_LEFT, P_left), ("right", MVSEC_INDOOR_FLYING_RIGHT, P_right)):
        cal = _scaled_calibration(base, rig, P)
        mx, my = rectification_maps(cal)
        if not (np.all(np.isfinite(mx)) and np.all(np.isfinite(my))):
            raise ValueError(f"lens {name!r}: some raw pixels of the {side} camera have no ray")
        lenses[side] = Lens(cal, PixelPoints(mx, my))
    return lenses


def raw_flow_from_depth(lens: Lens, f: float, cx: float, cy: float, depth_rect: np.ndarray, T_world_cam0,
                        T_world_cam1) -> np.ndarray:
    """Exact displacement (2, H, W) on the raw grid, from ``depth_rect`` (H, W): the rectified camera's z of
    the point each raw pixel sees at time 0 (the renderer's depth at the points). The point moved into the
    time-1 camera, projected by the rectified pinhole and taken back to the raw grid, minus the pixel.
    Pixels without depth, or whose point is behind the camera at time 1 or outside the lens's model, get 0
    (no GT), as :func:`~.camera.flow_from_depth`."""
    from eval.calibration import rectified_to_raw

    depth = np.asarray(depth_rect, dtype=np.float64)
    if depth.shape != lens.points.shape:
        raise ValueError(f"depth shape {depth.shape} does not match the lens {lens.points.shape}")
    qx, qy = lens.maps
    dx, dy = (qx - cx) / f, (qy - cy) / f
    valid = np.isfinite(depth) & (depth > 0)
    Z = np.where(valid, depth, 1.0)
    P0 = np.stack([dx * Z, dy * Z, Z], axis=-1)
    T_10 = invert_pose(T_world_cam1) @ np.asarray(T_world_cam0, dtype=np.float64)
    P1 = P0 @ T_10[:3, :3].T + T_10[:3, 3]
    Z1 = P1[..., 2]
    valid &= Z1 > 1e-6
    Z1 = np.where(valid, Z1, 1.0)
    x1, y1 = rectified_to_raw(lens.calibration, f * P1[..., 0] / Z1 + cx, f * P1[..., 1] / Z1 + cy)
    valid &= np.isfinite(x1) & np.isfinite(y1)
    h, w = depth.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([np.where(valid, x1 - xx, 0.0), np.where(valid, y1 - yy, 0.0)])
