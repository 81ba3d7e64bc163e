"""Camera geometry of the simulator: a rectified pinhole stereo pair with MVSEC's DAVIS 346 layout.

Frames: the camera frame is x right, y down, z forward (optical axis); a pose ``T_world_cam`` (4, 4)
maps camera coordinates to world coordinates, ``X_w = R X_c + c`` with ``c`` the camera centre.
Pixel ``(x, y)`` (x = column) with integer values at pixel centres sees the ray
``d_c = ((x - cx) / f, (y - cy) / f, 1)``; a point at depth ``Z`` (camera z, metres) along it is
``Z d_c``. The right camera sits ``baseline_m`` along +x of the left one with the same orientation,
so a point at depth Z has disparity ``x_left - x_right = f b / Z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "MVSEC_BASELINE_M",
    "MVSEC_CX",
    "MVSEC_CY",
    "MVSEC_F",
    "MVSEC_HEIGHT",
    "MVSEC_WIDTH",
    "PinholeCamera",
    "StereoRig",
    "exp_so3",
    "invert_pose",
    "log_so3",
    "make_pose",
    "project_points",
    "flow_from_depth",
]

#: MVSEC indoor_flying rectified projection (left camera) and sensor size.
MVSEC_F = 199.6530123165822
MVSEC_CX = 177.43276376280926
MVSEC_CY = 126.81215684365904
MVSEC_WIDTH = 346
MVSEC_HEIGHT = 260
#: Stereo baseline in metres (from the right projection's P[0, 3] = -f b = -19.94...).
MVSEC_BASELINE_M = 0.0999


@dataclass(frozen=True)
class PinholeCamera:
    """Rectified pinhole camera (no distortion).

    Attributes:
        width, height: image size in pixels.
        f: focal length in pixels (fx = fy). cx, cy: principal point in pixels.
    """

    width: int = MVSEC_WIDTH
    height: int = MVSEC_HEIGHT
    f: float = MVSEC_F
    cx: float = MVSEC_CX
    cy: float = MVSEC_CY

    def __post_init__(self) -> None:
        if int(self.width) < 2 or int(self.height) < 2:
            raise ValueError(f"camera size must be at least 2 x 2, got {self.width} x {self.height}")
        if not (np.isfinite(self.f) and self.f > 0):
            raise ValueError(f"focal length must be finite and > 0, got {self.f}")
        if not (np.isfinite(self.cx) and np.isfinite(self.cy)):
            raise ValueError("principal point must be finite")

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width)."""
        return (int(self.height), int(self.width))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, scale: float) -> PinholeCamera:
        """The same camera at ``scale`` times the resolution (pixel-centre convention kept)."""
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be > 0, got {scale}")
        w = max(2, int(round(self.width * scale)))
        h = max(2, int(round(self.height * scale)))
        sx, sy = w / self.width, h / self.height
        return PinholeCamera(w, h, self.f * (sx + sy) / 2.0, (self.cx + 0.5) * sx - 0.5,
                             (self.cy + 0.5) * sy - 0.5)

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(xx, yy), each (H, W) float64 pixel-centre coordinates."""
        yy, xx = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return xx, yy


@dataclass(frozen=True)
class StereoRig:
    """Left camera plus a right camera ``baseline_m`` along the left camera's +x axis."""

    camera: PinholeCamera = PinholeCamera()
    baseline_m: float = MVSEC_BASELINE_M

    def __post_init__(self) -> None:
        if not (np.isfinite(self.baseline_m) and self.baseline_m > 0):
            raise ValueError(f"baseline must be finite and > 0, got {self.baseline_m}")

    @property
    def T_left_right(self) -> np.ndarray:
        """(4, 4) pose of the right camera in the left camera frame."""
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return T

    def right_pose(self, T_world_left: np.ndarray) -> np.ndarray:
        """``T_world_right = T_world_left T_left_right``."""
        return np.asarray(T_world_left, dtype=np.float64) @ self.T_left_right


def exp_so3(w) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector ``w`` (3,) radians (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    th = float(np.linalg.norm(w))
    Wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + Wx
    return np.eye(3) + np.sin(th) / th * Wx + (1.0 - np.cos(th)) / th**2 * (Wx @ Wx)


def log_so3(R) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (inverse of :func:`exp_so3`, angle in [0, pi))."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if th < 1e-8:
        return v
    return th / np.sin(th) * v


def make_pose(R, c) -> np.ndarray:
    """(4, 4) pose from rotation R (3, 3) and translation / centre c (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c
    return T


def invert_pose(T) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    T = np.asarray(T, dtype=np.float64)
    R, c = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ c)


def project_points(camera: PinholeCamera, T_world_cam, P_world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project world points (..., 3) into a camera: returns (x, y, Z), each (...) (pixels, metres)."""
    T_cw = invert_pose(T_world_cam)
    P = np.asarray(P_world, dtype=np.float64)
    Pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
    Z = Pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = camera.f * Pc[..., 0] / Z + camera.cx
        y = camera.f * Pc[..., 1] / Z + camera.cy
    return x, y, Z


def flow_from_depth(camera: PinholeCamera, depth_m: np.ndarray, T_world_cam0, T_world_cam1) -> np.ndarray:
    """Exact displacement field (2, H, W) from depth at time 0 and the poses at times 0 and 1.

    The 3-D point seen at pixel (x, y) at time 0 (``Z(x, y) d_c``) is projected with the time-1
    pose; the flow is the projection minus (x, y), in pixels (MVSEC ``flow_dist`` meaning). Pixels
    without depth (NaN/inf/<= 0) or whose point is behind the camera at time 1 get 0 (= no GT).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.shape != camera.shape:
        raise ValueError(f"depth shape {depth.shape} does not match camera {camera.shape}")
    xx, yy = camera.pixel_grid()
    valid = np.isfinite(depth) & (depth > 0)
    Z = np.where(valid, depth, 1.0)
    Pc0 = np.stack([(xx - camera.cx) / camera.f * Z, (yy - camera.cy) / camera.f * Z, Z], axis=-1)
    T_10 = invert_pose(T_world_cam1) @ np.asarray(T_world_cam0, dtype=np.float64)
    Pc1 = Pc0 @ T_10[:3, :3].T + T_10[:3, 3]
    Z1 = Pc1[..., 2]
    valid &= Z1 > 1e-6
    Z1 = np.where(valid, Z1, 1.0)
    flow = np.zeros((2,) + camera.shape)
    flow[0] = np.where(valid, camera.f * Pc1[..., 0] / Z1 + camera.cx - xx, 0.0)
    flow[1] = np.where(valid, camera.f * Pc1[..., 1] / Z1 + camera.cy - yy, 0.0)
    return flow
