"""Rectified pinhole camera: intrinsics K, projection and back-projection.

Pixel coordinates (x = column, y = row) and normalised coordinates ``(xn, yn) = ((x - cx) / fx,
(y - cy) / fy)`` of the rectified image; a point ``P = (X, Y, Z)`` in camera coordinates (metres, Z
forward) projects to ``x = fx X / Z + cx``, ``y = fy Y / Z + cy``. ``eval.calibration`` holds the
MVSEC / simulator calibrations; :meth:`PinholeCamera.from_calibration` reads their rectified
projection matrix ``P = [[fx, 0, cx, -fx b], [0, fy, cy, 0], [0, 0, 1, 0]]`` (baseline ``b`` for
the right camera of a rectified pair).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .events import _number
from .events import _whole_size as _size

__all__ = ["CameraError", "PinholeCamera"]


class CameraError(ValueError):
    """Bad intrinsics, or intrinsics that do not fit the events (resolution)."""


_INTRINSICS = ("fx", "fy", "cx", "cy", "baseline_m")


@dataclass(frozen=True)
class PinholeCamera:
    """Rectified pinhole camera.

    fx, fy, cx, cy: intrinsics in pixels (real numbers, as baseline_m: a string or a bool is a TypeError).
    sensor_size: (H, W) in pixels.
    baseline_m: for the right camera of a rectified stereo pair, the distance (m) from the left camera
        along +x (``P[0, 3] = -fx b``); 0 for a single / left camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    sensor_size: tuple[int, int]
    baseline_m: float = 0.0

    def __post_init__(self) -> None:
        # (float() took the string "200" as 200 px and True as fx = 1 px: a TypeError naming the field)
        vals = tuple(_number(getattr(self, name), f"PinholeCamera {name}") for name in _INTRINSICS)
        if not all(np.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
            raise CameraError(f"intrinsics must be finite with fx, fy > 0, got fx={self.fx}, fy={self.fy}, "
                              f"cx={self.cx}, cy={self.cy}")
        size = _size(self.sensor_size)
        if size is None:  # (a float such as 260.7 was truncated, a third entry ignored)
            raise CameraError(f"sensor_size must be (H, W) positive: two whole numbers, got {self.sensor_size!r}")
        object.__setattr__(self, "sensor_size", size)
        for name, value in zip(_INTRINSICS, vals, strict=True):
            object.__setattr__(self, name, value)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_calibration(cls, calibration) -> PinholeCamera:
        """From an ``eval.calibration.CameraCalibration`` (its rectified projection matrix and
        resolution); raises :class:`CameraError` when it has no projection matrix."""
        p = getattr(calibration, "projection_matrix", None)
        if p is None:
            raise CameraError("the calibration has no rectified projection_matrix")
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (3, 4) or p[0, 0] <= 0:
            raise CameraError(f"projection_matrix must be (3, 4) with P[0, 0] > 0, got {p.shape}")
        return cls(p[0, 0], p[1, 1], p[0, 2], p[1, 2], calibration.sensor_size, float(-p[0, 3] / p[0, 0]))

    def check_sensor_size(self, sensor_size) -> None:
        """Raise :class:`CameraError` unless ``sensor_size`` (H, W) is this camera's resolution."""
        if sensor_size is None:
            return
        size = _size(sensor_size)
        if size is None:
            raise CameraError(f"the events' sensor_size must be (H, W), two positive whole numbers, "
                              f"got {sensor_size!r}")
        if size != self.sensor_size:
            # (a camera built with its size as (width, height), Kalibr's resolution order: the same size turned round)
            hint = (" (the same size transposed: a sensor_size is (height, width), rows first; was the camera's given "
                    "as (width, height), Kalibr's resolution order?)" if size == self.sensor_size[::-1] else
                    ": wrong calibration")
            raise CameraError(f"the calibration is for a {self.sensor_size[0]}x{self.sensor_size[1]} (H x W) "
                              f"sensor, the events are {size[0]}x{size[1]}{hint}")

    def normalize(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (x, y) -> normalised (xn, yn), float64."""
        return ((np.asarray(x, np.float64) - self.cx) / self.fx, (np.asarray(y, np.float64) - self.cy) / self.fy)

    def denormalize(self, xn, yn) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (xn, yn) -> pixel (x, y), float64."""
        return np.asarray(xn, np.float64) * self.fx + self.cx, np.asarray(yn, np.float64) * self.fy + self.cy

    def project(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) camera-frame points (m) -> pixel x, y (N,) and depth Z (N,) (m); Z must be > 0."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = pts[:, 2]
        if np.any(~(z > 0)):
            raise CameraError("project: points must lie in front of the camera (Z > 0)")
        return self.fx * pts[:, 0] / z + self.cx, self.fy * pts[:, 1] / z + self.cy, z

    def backproject(self, x, y, depth_m) -> np.ndarray:
        """Pixel (x, y) with depth Z (m) -> (N, 3) camera-frame points."""
        xn, yn = self.normalize(x, y)
        z = np.asarray(depth_m, dtype=np.float64) * np.ones_like(xn)
        return np.stack([xn * z, yn * z, z], axis=-1).reshape(-1, 3)
