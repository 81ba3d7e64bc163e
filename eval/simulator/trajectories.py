"""Smooth camera trajectories ``t -> T_world_cam`` (left camera; world Z up, camera looks along +x).

Every trajectory is analytic (sums of sinusoids with seeded random frequencies and phases), so a pose
is available at any time, including past the end of the sequence (needed for the last GT flow).
Orientation: ``R(t) = R_heading(t) R_base exp(w(t))`` where ``R_base`` points the camera (x right,
y down, z forward) along world +x and ``w(t)`` is a rotation vector in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import exp_so3, log_so3, make_pose

__all__ = [
    "R_BASE",
    "Trajectory",
    "SinusoidTrajectory",
    "StillStart",
    "indoor_trajectory",
    "driving_trajectory",
    "rotation_trajectory",
]

#: Camera looking along world +x: camera z -> world +x, camera x -> world -y, camera y -> world -z.
R_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class Trajectory:
    """A camera trajectory: ``pose(t_s)`` returns the (4, 4) ``T_world_cam`` at relative time t."""

    def pose(self, t_s: float) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def poses(self, t_s) -> np.ndarray:
        """(T, 4, 4) poses at the times (T,)."""
        return np.stack([self.pose(float(t)) for t in np.asarray(t_s, dtype=np.float64).ravel()])

    def imu(self, t_s, gravity_mps2: float = 9.81, h: float = 1e-3) -> np.ndarray:
        """(T, 6) ideal IMU readings in the camera frame at the times (T,): ``[ax, ay, az, wx, wy, wz]``.

        ``a = R^T (c'' - g)`` (specific force, m/s^2; world gravity ``g = (0, 0, -gravity_mps2)``) and
        ``w = vee(log(R(t - h)^T R(t + h))) / (2 h)`` (rad/s), by central differences of the analytic
        trajectory. The IMU is placed at the left camera's centre with the camera's axes.
        """
        out = []
        g = np.array([0.0, 0.0, -float(gravity_mps2)])
        for t in np.asarray(t_s, dtype=np.float64).ravel():
            Tm, T0, Tp = self.pose(t - h), self.pose(t), self.pose(t + h)
            acc = (Tp[:3, 3] - 2.0 * T0[:3, 3] + Tm[:3, 3]) / h**2
            w = log_so3(Tm[:3, :3].T @ Tp[:3, :3]) / (2.0 * h)
            out.append(np.concatenate([T0[:3, :3].T @ (acc - g), w]))
        return np.array(out).reshape(-1, 6)


def _sines(rng: np.random.Generator, amp, fmin: float, fmax: float, k: int = 2):
    amp = np.asarray(amp, dtype=np.float64)
    f = rng.uniform(fmin, fmax, (amp.size, k))
    ph = rng.uniform(0, 2 * np.pi, (amp.size, k))
    a = amp[:, None] * rng.uniform(0.6, 1.0, (amp.size, k)) / k
    return a, f, ph


def _eval(params, t: float) -> np.ndarray:
    a, f, ph = params
    # subtract the t = 0 value so that the motion starts at the base pose
    return np.sum(a * (np.sin(2 * np.pi * f * t + ph) - np.sin(ph)), axis=1)


@dataclass
class SinusoidTrajectory(Trajectory):
    """Centre ``c0 + v t + sum of sines``; orientation ``R_BASE exp(w(t))`` (heading from the path).

    ``follow_heading``: rotate about world z by the path's heading (atan2 of the y over x velocity),
    as a car does.
    """

    c0: np.ndarray
    velocity: np.ndarray
    pos_params: tuple | None
    rot_params: tuple | None
    follow_heading: bool = False

    def center(self, t: float) -> np.ndarray:
        c = self.c0 + self.velocity * t
        if self.pos_params is not None:
            c = c + _eval(self.pos_params, t)
        return c

    def pose(self, t_s: float) -> np.ndarray:
        t = float(t_s)
        if not np.isfinite(t):
            raise ValueError(f"time must be finite, got {t_s}")
        R = R_BASE
        if self.rot_params is not None:
            R = R @ exp_so3(_eval(self.rot_params, t))
        if self.follow_heading:
            h = 1e-3
            d = self.center(t + h) - self.center(t - h)
            yaw = np.arctan2(d[1], d[0])
            cz, sz = np.cos(yaw), np.sin(yaw)
            R = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]]) @ R
        return make_pose(R, self.center(t))


@dataclass
class StillStart(Trajectory):
    """``inner`` after the camera stood still for ``still_s`` seconds (as MVSEC's indoor_flying starts on the
    floor): ``pose(t) = inner.pose(s(t))`` with ``s = 0`` up to ``still_s``, then a ramp of ``ramp_s`` over
    which the time's rate goes smoothly from 0 to 1 (``s' = 3 u^2 - 2 u^3``, ``u`` the ramp's fraction: the
    velocity and acceleration continuous), then ``s = t - still_s - ramp_s / 2``."""

    inner: Trajectory
    still_s: float
    ramp_s: float = 0.2

    def warp(self, t: float) -> float:
        """The inner trajectory's time at ``t``."""
        u = (float(t) - self.still_s) / self.ramp_s
        if u <= 0.0:
            return 0.0
        if u < 1.0:
            return self.ramp_s * (u ** 3 - 0.5 * u ** 4)
        return float(t) - self.still_s - 0.5 * self.ramp_s

    def pose(self, t_s: float) -> np.ndarray:
        t = float(t_s)
        if not np.isfinite(t):
            raise ValueError(f"time must be finite, got {t_s}")
        return self.inner.pose(self.warp(t))


def indoor_trajectory(rng: np.random.Generator, speed_scale: float = 1.0) -> SinusoidTrajectory:
    """6-DoF flight from (0, 0, 1.4) m: sine amplitudes 0.5 m in x, y, 0.25 m in z, yaw 0.35 rad, pitch 0.12 rad,
    roll 0.10 rad (each axis two sines of up to half of it). The motion starts at the base pose (each sine's value at
    t = 0 subtracted), so the excursion from it reaches about 1.75 times the amplitude: up to 0.87, 0.86, 0.47 m,
    0.54 rad yaw, 0.19 / 0.18 rad pitch / roll over seeds 0-29; peak speeds about 0.85 m/s and 0.8 rad/s at
    ``speed_scale`` 1."""
    s = float(speed_scale)
    pos = _sines(rng, [0.5, 0.5, 0.25], 0.1 * s, 0.3 * s)
    rot = _sines(rng, [0.12, 0.35, 0.10], 0.15 * s, 0.45 * s)  # camera x (pitch), y (yaw), z (roll)
    return SinusoidTrajectory(np.array([0.0, 0.0, 1.4]), np.zeros(3), pos, rot)


def driving_trajectory(rng: np.random.Generator, speed_mps: float = 8.0) -> SinusoidTrajectory:
    """Forward drive along +x at ``speed_mps`` at 1.4 m height, a gentle lane weave (sine amplitude 0.4 m; up to
    0.69 m from the start's lane over seeds 0-29, as :func:`indoor_trajectory`'s excursions), small pitch/roll
    bounce; the heading follows the path."""
    pos = _sines(rng, [0.0, 0.4, 0.02], 0.05, 0.2)
    rot = _sines(rng, [0.01, 0.0, 0.005], 0.5, 1.5)
    return SinusoidTrajectory(np.array([0.0, 0.0, 1.4]), np.array([float(speed_mps), 0.0, 0.0]),
                              pos, rot, follow_heading=True)


def rotation_trajectory(rng: np.random.Generator, speed_scale: float = 1.0) -> SinusoidTrajectory:
    """Pure rotation about the fixed centre (0, 0, 0): sine amplitudes 0.3 rad pitch, 0.45 rad yaw, 0.3 rad roll
    (from the base orientation up to 0.52, 0.77, 0.56 rad over seeds 0-29, as :func:`indoor_trajectory`'s
    excursions; peak 1.2 rad/s at ``speed_scale`` 1)."""
    s = float(speed_scale)
    rot = _sines(rng, [0.3, 0.45, 0.3], 0.2 * s, 0.5 * s)
    return SinusoidTrajectory(np.zeros(3), np.zeros(3), None, rot)
