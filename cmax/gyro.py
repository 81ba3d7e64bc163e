"""A window's rotation from a gyroscope: the angular velocity the egomotion solvers then hold fixed.

Monocular and stereo egomotion estimate the angular velocity ``w`` and the linear velocity ``v`` of each
window together; the two trade against each other (a sideways translation and a turn about the
perpendicular axis move a narrow field of view alike), and the direction of ``v`` pays for it. Event
cameras such as the DAVIS 346 carry an IMU (MVSEC's ``davis/left/imu``), whose gyroscope measures ``w``
directly. With ``EgomotionSolver(..., rotation_source=GyroRotation(...))`` (``cmax solve --gyro``) every
window's ``w`` is the gyroscope's mean over the window and only ``v`` and the depth are solved.

:class:`GyroRotation` maps the gyro's samples into the frame the solver estimates in::

    w_solver = R (gyro(t + time_shift_s) - bias)

with ``R`` the IMU-to-camera rotation (Kalibr's ``T_cam_imu``, times the rectification's rotation for a
solve on rectified events) and ``time_shift_s`` Kalibr's ``timeshift_cam_imu`` (``t_imu = t_cam + shift``).
The window's value is the time average of the piecewise-linear gyro signal over ``[t0, t1]`` (the
samples' trapezoids, interpolated at the ends): to first order in the window's rotation, the constant
body rate of the solvers' constant-velocity model that turns the camera as the gyro's rates do. A window the samples
do not cover has none (the solver flags it ``no_gyro``), nor one that meets a gap between two samples longer than
``max_gap_s`` (default :data:`MAX_GAP_S`, 50 ms: an IMU's dropout, across which the straight line between its
samples is no measurement; a DAVIS's IMU samples at about 1 kHz).

Measured on the simulator (its IMU is ideal), ``benchmarks/README.md``, section "The rotation from the
gyroscope".
"""

from __future__ import annotations

import os

import numpy as np

from ._text import read_timed_rows
from .events import _number
from .se3 import ROTATION_TOL, rotation_defects

__all__ = ["GyroError", "GyroRotation", "MAX_BIAS_RAD_PER_S", "MAX_GAP_S", "NO_GYRO", "estimate_bias", "read_imu_txt",
           "still_start"]

#: Status of a window the gyroscope's samples do not cover.
NO_GYRO = "no_gyro"
#: The longest gap between two gyro samples a window may meet (s; ``GyroRotation(max_gap_s=...)``).
MAX_GAP_S = 0.05
#: The largest gyro bias a :class:`GyroRotation` takes, rad/s on each axis (``eval.simulator``'s bound): MEMS
#: gyros' biases are a few deg/s, and one of 10 rad/s (570 deg/s) is no gyroscope's. A typo past it (1e300) was
#: taken: the known rotation's flow put every event off the canvas, and the window was "ok" at a loss of 0.
MAX_BIAS_RAD_PER_S = 10.0


class GyroError(ValueError):
    """IMU samples or settings that cannot give a rotation (the message names the argument)."""


class GyroRotation:
    """The mean angular velocity (rad/s, the solver's camera frame) over a window, from gyro samples.

    Args:
        gyro: (K, 3) angular velocities in rad/s (IMU frame), or (K, 6) ``[ax, ay, az, wx, wy, wz]`` rows
            (MVSEC's ``imu``; the last three are used).
        ts: (K,) sample times in seconds, strictly increasing, on the IMU's clock.
        rotation: (3, 3) IMU-to-camera rotation ``R`` (default identity).
        bias: (3,) gyro bias in rad/s, IMU frame, subtracted before ``R`` (default zero).
        time_shift_s: ``t_imu = t_cam + time_shift_s`` (Kalibr's ``timeshift_cam_imu``; default 0).
        max_gap_s: a window meeting a longer gap between two samples has no rate (:meth:`covers`; default
            :data:`MAX_GAP_S`; ``inf``: any gap is bridged by the straight line between its samples).
    """

    def __init__(self, gyro, ts, rotation=None, bias=None, time_shift_s: float = 0.0,
                 max_gap_s: float = MAX_GAP_S) -> None:
        g, t = np.asarray(gyro), np.asarray(ts)
        for name, a in (("gyro", g), ("ts", t)):  # (numeric strings were read, complex parts dropped, bools 0 / 1)
            if a.dtype.kind not in "iuf":
                raise GyroError(f"{name}: expected real numbers, got {a.dtype} values")
        g, t = g.astype(np.float64, copy=False), t.astype(np.float64, copy=False)
        if g.ndim != 2 or g.shape[1] not in (3, 6):
            raise GyroError(f"gyro: expected (K, 3) rates or (K, 6) IMU rows, got shape {g.shape}")
        g = g[:, -3:]
        if t.shape != (g.shape[0],):
            raise GyroError(f"ts: expected ({g.shape[0]},) times, one per gyro sample, got shape {t.shape}")
        if g.shape[0] < 2:
            raise GyroError(f"gyro: needs at least two samples, got {g.shape[0]}")
        finite = np.isfinite(t) & np.all(np.isfinite(g), axis=1)
        if not finite.all():
            raise GyroError(f"gyro / ts: {int(np.sum(~finite))} of {t.size} samples hold NaN/inf")
        if not np.all(np.diff(t) > 0):
            i = int(np.argmax(~(np.diff(t) > 0)))
            raise GyroError(f"ts: times must increase strictly (ts[{i}] = {float(t[i])!r}, ts[{i + 1}] = "
                            f"{float(t[i + 1])!r})")
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        # (the one measure of cmax.se3 and the metrics: np.allclose(R^T R, I, atol=1e-6) refused a T_cam_imu or
        # rectification_matrix written with six decimals, up to 1.6e-6 off, which the rest of cmax takes)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not rotation_defects(R)[0] <= ROTATION_TOL \
                or not np.linalg.det(R) > 0:
            got = R.tolist() if R.size == 9 else R.shape
            raise GyroError(f"rotation: expected a (3, 3) rotation matrix (R^T R = I within {ROTATION_TOL:g}, det R "
                            f"= +1), got {got}")
        b = np.zeros(3) if bias is None else np.asarray(bias, dtype=np.float64)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise GyroError(f"bias: expected three finite rad/s values, got {bias!r}")
        if np.max(np.abs(b)) > MAX_BIAS_RAD_PER_S:
            raise GyroError(f"bias: expected at most {MAX_BIAS_RAD_PER_S:g} rad/s on each axis (MEMS gyros' biases "
                            f"are a few deg/s), got {b.tolist()}")
        shift = _number(time_shift_s, "time_shift_s")  # (float() read the string "0.1", True as 1 s)
        if not np.isfinite(shift):
            raise GyroError(f"time_shift_s must be finite, got {time_shift_s!r}")
        gap = _number(max_gap_s, "max_gap_s")
        if not gap > 0:  # (inf is fine: no gap is too long)
            raise GyroError(f"max_gap_s must be > 0 seconds (inf: no limit), got {max_gap_s!r}")
        self.rotation, self.bias, self.time_shift_s, self.max_gap_s = R, b, shift, gap
        self.ts, self._gyro = t, g
        # the running integral of the (bias-free, camera-frame) rate at each sample: the trapezoids
        self._rate = (g - b) @ R.T
        steps = 0.5 * (self._rate[1:] + self._rate[:-1]) * np.diff(t)[:, None]
        self._integral = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])

    def _segment(self, t: float) -> int:
        """The sample interval ``[ts[i], ts[i + 1]]`` holding ``t`` (inside the samples' span)."""
        return int(np.clip(np.searchsorted(self.ts, t, side="right") - 1, 0, self.ts.size - 2))

    def _at(self, t: float) -> np.ndarray:
        """The integral of the rate from the first sample to ``t`` (inside the samples' span)."""
        i = self._segment(t)
        dt = t - self.ts[i]
        slope = (self._rate[i + 1] - self._rate[i]) / (self.ts[i + 1] - self.ts[i])
        return self._integral[i] + self._rate[i] * dt + 0.5 * slope * dt * dt

    def covers(self, t0_s: float, t1_s: float) -> bool:
        """Whether the samples span ``[t0_s, t1_s]`` (camera clock; real numbers, else a TypeError) without a gap
        longer than ``max_gap_s`` between the samples that bracket it."""
        a, b = _number(t0_s, "t0_s") + self.time_shift_s, _number(t1_s, "t1_s") + self.time_shift_s
        if not (self.ts[0] <= a and b <= self.ts[-1]):
            return False
        if b == a:  # an instant: on a sample, that sample's rate; else the interval holding it
            j = int(np.searchsorted(self.ts, a))
            if self.ts[j] == a:
                return True
            return bool(self.ts[j] - self.ts[j - 1] <= self.max_gap_s)
        # the sample intervals overlapping (a, b): from the one holding a to the last that starts before b
        i0 = self._segment(a)
        i1 = int(np.searchsorted(self.ts, b, side="left")) - 1
        return bool(np.all(np.diff(self.ts[i0:i1 + 2]) <= self.max_gap_s))

    def longest_gap(self) -> tuple[float, float]:
        """``(seconds, start)``: the longest gap between two samples and where it starts (IMU clock)."""
        d = np.diff(self.ts)
        i = int(np.argmax(d))
        return float(d[i]), float(self.ts[i])

    def __call__(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """The mean rate (3,) rad/s over ``[t0_s, t1_s]`` (camera clock; ``t1_s > t0_s``), None where the
        samples do not cover the window; at ``t1_s == t0_s`` the rate there. Bounds that are no real numbers are
        a TypeError (float() read the string "0.1", True as 1 s)."""
        a, b = _number(t0_s, "t0_s") + self.time_shift_s, _number(t1_s, "t1_s") + self.time_shift_s
        if not (np.isfinite(a) and np.isfinite(b)):  # (NaN was reported as 'window end before its start')
            raise GyroError(f"window bounds must be finite, got [{t0_s!r}, {t1_s!r}]")
        if not b >= a:
            raise GyroError(f"window end {t1_s!r} is before its start {t0_s!r}")
        if not self.covers(t0_s, t1_s):
            return None
        if b == a:
            i = self._segment(a)
            f = (a - self.ts[i]) / (self.ts[i + 1] - self.ts[i])
            return (1.0 - f) * self._rate[i] + f * self._rate[i + 1]
        return (self._at(b) - self._at(a)) / (b - a)

    def still_bias(self, t0_s: float, t1_s: float, min_samples: int = 10) -> tuple[np.ndarray, float, int]:
        """The bias of a span the camera is known to be still in (a recording's start): the raw samples' mean
        (3,) rad/s, IMU frame, over ``[t0_s, t1_s]`` in seconds from the first sample (IMU clock), the norm of
        their per-axis standard deviation (a camera that moved there shows in it) and their count.
        GyroError naming the span where it holds fewer than ``min_samples`` samples (TypeError for bounds that are
        no real numbers, a ``min_samples`` that is no integer)."""
        a, b = _number(t0_s, "t0_s"), _number(t1_s, "t1_s")
        min_samples = _number(min_samples, "min_samples", integer=True)  # (NaN was int()'s ValueError)
        if not (np.isfinite(a) and np.isfinite(b) and 0.0 <= a < b):
            raise GyroError(f"still span [{t0_s!r}, {t1_s!r}] s: expected 0 <= T0 < T1 (seconds from the IMU's "
                            "first sample)")
        rel = self.ts - self.ts[0]
        pick = (rel >= a) & (rel <= b)
        n = int(pick.sum())
        if n < max(2, int(min_samples)):
            raise GyroError(f"still span [{a:g}, {b:g}] s holds {n} gyro samples (the IMU's {rel[-1]:.3f} s hold "
                            f"{rel.size}); at least {max(2, int(min_samples))} are needed")
        g = self._gyro[pick]
        return g.mean(axis=0), float(np.linalg.norm(g.std(axis=0))), n

    def with_bias(self, bias) -> GyroRotation:
        """The same samples, frame and clock with another ``bias`` (rad/s, IMU frame)."""
        return GyroRotation(self._gyro, self.ts, self.rotation, bias, self.time_shift_s, self.max_gap_s)

    def settings(self) -> dict:
        """What a result file records of it."""
        return {"rotation_source": "gyro", "imu_to_camera_rotation": self.rotation.tolist(),
                "gyro_bias_rad_per_s": self.bias.tolist(), "time_shift_s": self.time_shift_s,
                "max_gap_s": self.max_gap_s}


def estimate_bias(gyro: GyroRotation, windows, vision_rates, with_error: bool = False):
    """A gyro bias (3,) rad/s, IMU frame, from windows whose angular velocity vision estimated: the per-axis
    median over the windows of the gyro's mean rate (with ``gyro``'s own bias taken off) less the vision
    rate, in the camera frame, turned back into the IMU's. ``windows``: ``(t0_s, t1_s)`` pairs;
    ``vision_rates``: (N, 3) rad/s in the camera frame. Windows the IMU does not cover, or without a finite
    vision rate, are left out; GyroError if none is left. Add the result to ``gyro.bias`` for the bias of
    the raw samples (the median of a vision solver's errors: unbiased where its per-window errors are,
    ``benchmarks/README.md``).

    ``with_error``: ``(bias, standard_error, windows_used)``, the standard error (rad/s) the norm over the axes
    of each median's ``sqrt(pi / 2) * 1.4826 * MAD / sqrt(n)`` (the windows' scatter about it; inf from a single
    window, which has no scatter to measure). It does not
    see an error the vision rates share: on three of the four simulated monocular drives the estimate was
    2.3-4.1 times its standard error off (the fourth within it), the stereo ones within theirs."""
    if not isinstance(gyro, GyroRotation):  # (an array was "object is not callable")
        raise TypeError(f"gyro must be a GyroRotation, got {type(gyro).__name__}")
    rates = np.asarray(vision_rates, dtype=np.float64)
    try:  # (a scalar was "object is not iterable", a window of three a bare unpacking error)
        spans = np.asarray(list(windows))
    except (TypeError, ValueError):
        spans = None
    if spans is None or spans.dtype.kind not in "iuf" or (spans.size and spans.shape[1:] != (2,)):
        got = type(windows).__name__ if spans is None else f"{spans.dtype} of shape {spans.shape}"
        raise GyroError(f"windows: expected (t0_s, t1_s) pairs of real numbers, got {got}")
    spans = spans.reshape(-1, 2).astype(np.float64)
    if rates.shape != (len(spans), 3):
        raise GyroError(f"vision_rates: expected ({len(spans)}, 3), one per window, got shape {rates.shape}")
    diffs = []
    for (t0, t1), w in zip(spans, rates, strict=True):
        g = gyro(t0, t1) if np.all(np.isfinite(w)) and float(t1) > float(t0) else None
        if g is not None:
            diffs.append(g - w)
    if not diffs:
        raise GyroError("no window has both a gyro rate and a vision rate to estimate the bias from")
    diffs = np.array(diffs)
    med = np.median(diffs, axis=0)
    bias = gyro.rotation.T @ med
    if not with_error:
        return bias
    if len(diffs) < 2:  # (its MAD is 0: a scatter of one window says nothing of the error)
        return bias, float("inf"), len(diffs)
    mad = np.median(np.abs(diffs - med), axis=0)
    stderr = float(np.linalg.norm(np.sqrt(np.pi / 2) * 1.4826 * mad / np.sqrt(len(diffs))))
    return bias, stderr, len(diffs)


def still_start(gyro, ts, block_s: float = 0.05, min_s: float = 0.2) -> float:
    """How long (s) the gyro looks still from its first sample: blocks of ``block_s`` are taken in order for
    as long as each block's mean rate stays within ``max(0.002, 4 s0 / sqrt(n0))`` rad/s of the first
    block's (``s0``: the norm of its per-axis standard deviations, ``n0`` its samples: four standard errors
    of the noise). A still camera's rate is its bias, constant; a moving one's drifts (on the simulator's
    flights by 0.02 rad/s per 50 ms block, against 0.002 for the still ones with the MPU-6000 family's datasheet noise).
    0.0 when under ``min_s`` (no still start), or with fewer than two samples per block, or for samples holding
    NaN/inf or times that do not increase (which ``cmax solve --gyro`` refuses). A heuristic for
    choosing ``cmax solve --gyro-bias still``'s span (``cmax info`` prints it): a vibration or a slow drift
    can fool it. ``gyro``: (K, 3) rates or (K, 6) IMU rows; ``ts``: (K,) increasing seconds."""
    g = np.asarray(gyro, dtype=np.float64)
    g = g[:, -3:] if g.ndim == 2 and g.shape[1] in (3, 6) else None
    t = np.asarray(ts, dtype=np.float64).ravel()
    if g is None or t.size != g.shape[0] or t.size < 4 or not block_s > 0:
        return 0.0
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(g)) and np.all(np.diff(t) > 0)):
        return 0.0
    block = np.floor((t - t[0]) / block_s)  # (non-decreasing: the samples' times increase)
    # a still block holds two samples or more, so at most K / 2 blocks are looked at (not every block of a
    # long gap in the samples' times); the later ones' numbers are clipped before they are made integers (a
    # gap of 1e15 s in 1 ns blocks, or a block_s of 1e-300 s, overflowed int64: an IndexError)
    blocks = int(min(block[-1] + 1, t.size // 2 + 1))
    block = np.minimum(block, blocks).astype(np.int64)
    edges = np.searchsorted(block, np.arange(blocks + 1))  # block b holds samples edges[b]:edges[b + 1]
    first = g[edges[0]:edges[1]]
    if first.shape[0] < 2:
        return 0.0
    ref = first.mean(axis=0)
    tol = max(0.002, 4.0 * float(np.linalg.norm(first.std(axis=0))) / np.sqrt(first.shape[0]))
    still = 0
    for b in range(blocks):
        rows = g[edges[b]:edges[b + 1]]
        if rows.shape[0] < 2 or np.linalg.norm(rows.mean(axis=0) - ref) > tol:
            break
        still = b + 1
    seconds = min(round(still * block_s, 9), float(t[-1] - t[0]))
    return float(seconds) if seconds >= min_s else 0.0


def read_imu_txt(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(imu (K, 6) [ax, ay, az, gx, gy, gz], t (K,) s)`` from a text file of one sample per line ``t ax ay az gx
    gy gz`` (the Event Camera Dataset's ``imu.txt``, Mueggler et al. 2017: seconds, m/s^2, rad/s; whitespace or
    commas, ``#`` comments), the layout :class:`GyroRotation` takes (MVSEC's ``davis/left/imu``). A
    :class:`GyroError` naming the file and line where it is not one (another column count, text, NaN, times not
    increasing, fewer than 2 samples)."""
    a, _ = read_timed_rows(path, "t ax ay az gx gy gz", "IMU sample", GyroError)
    return a[:, 1:].copy(), a[:, 0].copy()
