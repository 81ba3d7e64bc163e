"""Camera calibration (MVSEC's and Kalibr's): camchain YAML, lens distortion, rectification maps and events.

Conventions (MVSEC.md section 3):

* Pixels: x = column, y = row. Normalised coordinates ``(x - cx) / fx``, ``(y - cy) / fy``.
* Distortion (``distortion_model``, Kalibr's names; :data:`DISTORTION_MODELS`), on normalised coordinates:

  - ``equidistant`` (= OpenCV fisheye; MVSEC's), 4 coefficients ``k1..k4``:
    ``theta = atan(r)``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
    distorted normalised point = ``(theta_d / r) * (xn, yn)``.
  - ``radtan`` (radial-tangential = OpenCV's plumb-bob / Brown-Conrady model), 4 coefficients
    ``k1, k2, p1, p2`` (Kalibr) or 5 ``k1, k2, p1, p2, k3`` (OpenCV's order): with ``r^2 = xn^2 + yn^2``
    and ``a = 1 + k1 r^2 + k2 r^4 + k3 r^6``, ``xd = xn a + 2 p1 xn yn + p2 (r^2 + 2 xn^2)``,
    ``yd = yn a + p1 (r^2 + 2 yn^2) + 2 p2 xn yn``.
  - ``none``: no distortion (no coefficients, or all-zero ones).
* Rectification: a raw pixel maps to the rectified grid by undistorting, rotating by the
  ``rectification_matrix`` R and projecting with the left 3x3 block of the ``projection_matrix`` P.
  The right camera's ``P[0, 3] = -f * b`` gives the stereo baseline b in metres.
* Rectification maps (``<scene>_{left,right}_{x,y}_map.txt``, H x W text) are *forward* maps:
  the rectified position of raw pixel (x, y) is ``(map_x[y, x], map_y[y, x])`` (non-integer).
* ``T_cn_cnm1`` (4 x 4): transform from camera n-1's coordinates into camera n's (Kalibr).

PyYAML is not a dependency: :func:`read_camchain` parses the simple YAML subset Kalibr writes
(nested mappings by indentation, block sequences ``- [...]``, flow lists, numbers, plain and quoted strings;
:func:`parse_simple_yaml` lists it) and refuses, naming the file and line, what lies outside it (a flow mapping
``{a: 1}``, an anchor, a tag, a block scalar ...), which it read as a string before.
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cmax._text import token_lines
from cmax.atomic import atomic_path
from cmax.events import Events, _number, _whole_size

__all__ = [
    "CalibrationError",
    "calibration_fingerprint",
    "CameraCalibration",
    "DISTORTION_MODELS",
    "is_calib_txt",
    "read_calib_txt",
    "MVSEC_INDOOR_FLYING_LEFT",
    "MVSEC_INDOOR_FLYING_RIGHT",
    "MVSEC_INDOOR_FLYING_STEREO",
    "MVSEC_OUTDOOR_DAY_LEFT",
    "RectificationMaps",
    "StereoCalibration",
    "calibration_maps",
    "computed_rectification_maps",
    "covering_canvas",
    "distort_equidistant",
    "distort_radtan",
    "distortion_note",
    "dsec_rectification",
    "find_camchain",
    "has_calibration_maps",
    "parse_simple_yaml",
    "raw_to_rectified",
    "read_camchain",
    "read_camera",
    "read_rectification_maps",
    "rectification_maps",
    "rectification_shift_px",
    "raw_depth_ratio",
    "rectified_to_raw",
    "rectify_events",
    "stereo_extrinsics_from_rectification",
    "undistort_equidistant",
    "undistort_radtan",
    "write_camchain",
    "write_rectification_maps",
]


class CalibrationError(ValueError):
    """A calibration file or value that cannot be used as given (the message names file and key)."""


# ------------------------------------------------------------------------------------- data classes

def _matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name}: expected a numeric array of shape {shape} ({exc})") from exc
    if arr.shape != shape:
        raise CalibrationError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: holds NaN/inf")
    arr.setflags(write=False)
    return arr


#: The distortion models :class:`CameraCalibration` takes (Kalibr's ``distortion_model`` names), each with the
#: coefficient counts it takes (``none``: any count, all zero) and what they are.
DISTORTION_MODELS = {
    "equidistant": ((4,), "4 coefficients (k1, k2, k3, k4)"),
    "radtan": ((4, 5), "4 coefficients (k1, k2, p1, p2; Kalibr) or 5 (k1, k2, p1, p2, k3; OpenCV)"),
    "none": (None, "no coefficients (or all-zero ones)"),
}


#: :class:`CameraCalibration` refuses a ``projection_matrix`` whose left 3 x 3 block has a larger condition number
#: (MVSEC's: 4.4e2; a singular one, which :func:`rectified_to_raw` inverts, is inf)
MAX_PROJECTION_CONDITION = 1e12


def _intrinsics(value) -> tuple[float, float, float, float] | None:
    """``value`` as (fx, fy, cx, cy) floats: a sequence (or 1-D array) of four real numbers; None otherwise (a
    bool, a string, a complex number or a nested sequence among them: ``np.asarray(..., float)`` took True as
    1 px and "200" as 200)."""
    try:
        if isinstance(value, (str, bytes)) or np.ndim(value) != 1:
            return None
        items = tuple(_number(v, "intrinsics") for v in value)
    except (TypeError, ValueError):  # (ValueError: numpy's, of a ragged sequence)
        return None
    return items if len(items) == 4 else None


def _model_coeffs(model: str, value, name: str) -> np.ndarray:
    """The (n,) float64 coefficients ``value`` of ``model`` (read-only), a CalibrationError naming ``name``, the
    model and the count where they are not the model's."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name}: expected a list of numbers ({exc})") from exc
    if arr.ndim != 1:
        raise CalibrationError(f"{name}: expected a flat list of coefficients, got shape {arr.shape}")
    counts, what = DISTORTION_MODELS[model]
    if counts is None:
        if np.any(arr != 0):
            raise CalibrationError(f"{name}: the {model!r} distortion model takes {what}, got {arr.size} "
                                   "with nonzero ones")
    elif arr.size not in counts:
        raise CalibrationError(f"{name}: the {model!r} distortion model takes {what}, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: holds NaN/inf")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One camera of a Kalibr camchain.

    Attributes:
        intrinsics: (fx, fy, cx, cy) in pixels.
        distortion_model: "equidistant", "radtan" or "none" (:data:`DISTORTION_MODELS`).
        distortion_coeffs: (n,) the model's coefficients: equidistant k1..k4; radtan k1, k2, p1, p2 (Kalibr)
            or k1, k2, p1, p2, k3 (OpenCV); none: no coefficients, or all-zero ones.
        resolution: (W, H) in pixels (Kalibr's order).
        rectification_matrix: (3, 3) rotation from camera to rectified frame, or None if unknown.
        projection_matrix: (3, 4) rectified projection, or None if unknown (a monocular calibration without
            either: :meth:`with_monocular_rectification` gives its R = identity, P = [K | 0]).
        T_cn_cnm1: (4, 4) transform from the previous camera's frame into this one, or None (cam0).
    """

    intrinsics: tuple[float, float, float, float]
    distortion_model: str
    distortion_coeffs: np.ndarray
    resolution: tuple[int, int]
    rectification_matrix: np.ndarray | None
    projection_matrix: np.ndarray | None
    T_cn_cnm1: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        k = _intrinsics(self.intrinsics)
        if k is None or not all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
            raise CalibrationError(f"intrinsics: expected (fx, fy, cx, cy), four real numbers with fx, fy > 0, got "
                                   f"{self.intrinsics!r}")
        object.__setattr__(self, "intrinsics", k)
        if not isinstance(self.distortion_model, str) or self.distortion_model not in DISTORTION_MODELS:
            raise CalibrationError(f"distortion_model: {self.distortion_model!r} is not supported (supported: "
                                   f"{', '.join(DISTORTION_MODELS)})")
        object.__setattr__(self, "distortion_coeffs",
                           _model_coeffs(self.distortion_model, self.distortion_coeffs, "distortion_coeffs"))
        res = _whole_size(self.resolution)  # (int() truncated (346.5, 260.2), read "35" as 3 x 5 and True as 1)
        if res is None:
            raise CalibrationError(f"resolution: expected (W, H) positive whole numbers, got {self.resolution!r}")
        object.__setattr__(self, "resolution", res)
        if self.rectification_matrix is not None:
            object.__setattr__(self, "rectification_matrix",
                               _matrix("rectification_matrix", self.rectification_matrix, (3, 3)))
        if self.projection_matrix is not None:
            p = _matrix("projection_matrix", self.projection_matrix, (3, 4))
            with np.errstate(all="ignore"):
                cond = float(np.linalg.cond(p[:, :3]))
            if not cond < MAX_PROJECTION_CONDITION:  # (rectified_to_raw's inverse: a bare LinAlgError, or garbage)
                raise CalibrationError(f"projection_matrix: its left 3 x 3 block is singular (condition number "
                                       f"{cond:.3g}), so no rectified pixel can be mapped back to a ray; a "
                                       "rectified camera's is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
            object.__setattr__(self, "projection_matrix", p)
        if self.T_cn_cnm1 is not None:
            object.__setattr__(self, "T_cn_cnm1", _matrix("T_cn_cnm1", self.T_cn_cnm1, (4, 4)))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix of the raw (distorted) camera."""
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def sensor_size(self) -> tuple[int, int]:
        """(H, W)."""
        return self.resolution[1], self.resolution[0]

    @property
    def rectified_intrinsics(self) -> tuple[float, float, float, float]:
        """(f_x, f_y, c_x, c_y) of the rectified camera, from the projection matrix."""
        p = self._require_rectification()[1]
        return float(p[0, 0]), float(p[1, 1]), float(p[0, 2]), float(p[1, 2])

    def with_monocular_rectification(self) -> CameraCalibration:
        """This camera with its rectification completed by the monocular convention, where its entry has neither
        ``rectification_matrix`` nor ``projection_matrix`` (a plain Kalibr calibration of one camera): the
        rectified camera is then the undistorted raw one, ``R`` = identity and ``P = [K | 0]`` (the raw
        intrinsics, no rotation, no baseline). ``self`` where it has either: its rectified camera is that
        ``P`` (with or without its ``R``, as before), and an ``R`` without a ``P`` stays an error where a
        rectified camera is needed (which ``P`` goes with that rotation is not known).

        For one camera's solve only: a stereo pair needs its real rectification (the common rectified frame and
        the baseline in ``P`` of cam1), which this convention would set to a baseline of 0.
        """
        if self.rectification_matrix is not None or self.projection_matrix is not None:
            return self
        p = np.zeros((3, 4))
        p[:, :3] = self.K
        return dataclasses.replace(self, rectification_matrix=np.eye(3), projection_matrix=p,
                                   extras=dict(self.extras))

    def _require_rectification(self) -> tuple[np.ndarray, np.ndarray]:
        if self.rectification_matrix is None or self.projection_matrix is None:
            raise CalibrationError("this calibration has no rectification_matrix / projection_matrix")
        return self.rectification_matrix, self.projection_matrix


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Left (cam0) and right (cam1) cameras."""

    left: CameraCalibration
    right: CameraCalibration

    @property
    def baseline_m(self) -> float:
        """Stereo baseline in metres: ``-P_right[0, 3] / P_right[0, 0]`` (since ``P[0, 3] = -f b``)."""
        p = self.right._require_rectification()[1]
        return float(-p[0, 3] / p[0, 0])


# ------------------------------------------------------------------------ MVSEC calibration constants

# indoor_flying, from the dataset's camchain (MVSEC.md section 3; R, right K/D from the same camchain).
MVSEC_INDOOR_FLYING_LEFT = CameraCalibration(
    intrinsics=(226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847),
    distortion_model="equidistant",
    distortion_coeffs=np.array([-0.048031442223833355, 0.011330957517194437, -0.055378166304281135,
                                0.021500973881459395]),
    resolution=(346, 260),
    rectification_matrix=np.array([
        [0.999877311526236, 0.015019439766575743, -0.004447282784398257],
        [-0.014996983873604017, 0.9998748347535599, 0.005040367172759556],
        [0.004522429630305261, -0.004973052949604937, 0.9999774079320989]]),
    projection_matrix=np.array([
        [199.6530123165822, 0.0, 177.43276376280926, 0.0],
        [0.0, 199.6530123165822, 126.81215684365904, 0.0],
        [0.0, 0.0, 1.0, 0.0]]),
)
MVSEC_INDOOR_FLYING_RIGHT = CameraCalibration(
    intrinsics=(226.0181418548734, 225.7869434267677, 174.5433576736815, 124.21627572590607),
    distortion_model="equidistant",
    distortion_coeffs=np.array([-0.04846669832871334, 0.010092844338123635, -0.04293073765014637,
                                0.005194706897326005]),
    resolution=(346, 260),
    rectification_matrix=np.array([
        [0.9999922706537476, 0.003931701344419404, -1.890238450965101e-05],
        [-0.003931746704476347, 0.9999797362744968, -0.005006836150689904],
        [-7.83382948021244e-07, 0.0050068717705076754, 0.9999874655386736]]),
    projection_matrix=np.array([
        [199.6530123165822, 0.0, 177.43276376280926, -19.941771812941038],
        [0.0, 199.6530123165822, 126.81215684365904, 0.0],
        [0.0, 0.0, 1.0, 0.0]]),
    T_cn_cnm1=None,  # not among the values recorded here; see stereo_extrinsics_from_rectification
)
MVSEC_INDOOR_FLYING_STEREO = StereoCalibration(MVSEC_INDOOR_FLYING_LEFT, MVSEC_INDOOR_FLYING_RIGHT)
# outdoor_day, left: intrinsics and distortion only (rectification: read the scene's camchain).
MVSEC_OUTDOOR_DAY_LEFT = CameraCalibration(
    intrinsics=(223.9940010790056, 223.61783486959376, 170.7684322973841, 128.18711828338436),
    distortion_model="equidistant",
    distortion_coeffs=np.array([-0.033904378348448685, -0.01537260902537579, -0.022284741346941413,
                                0.0069204143687187645]),
    resolution=(346, 260),
    rectification_matrix=None,
    projection_matrix=None,
)


# ---------------------------------------------------------------------------- equidistant distortion

def _coeffs(k) -> np.ndarray:
    k = np.asarray(k, dtype=np.float64).ravel()
    if k.shape != (4,):
        raise CalibrationError(f"equidistant distortion needs 4 coefficients k1..k4, got {k.shape[0]}")
    return k


def distort_equidistant(xn, yn, k) -> tuple[np.ndarray, np.ndarray]:
    """Apply the equidistant (fisheye) model to normalised, undistorted coordinates.

    Args:
        xn, yn: arrays of normalised coordinates (same shape).
        k: (4,) coefficients k1..k4.
    Returns:
        (xd, yd) distorted normalised coordinates, float64.
    """
    k = _coeffs(k)
    xn = np.asarray(xn, dtype=np.float64)
    yn = np.asarray(yn, dtype=np.float64)
    r = np.hypot(xn, yn)
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
    return xn * scale, yn * scale


def _newton_settings(iterations, tol) -> tuple[int, float]:
    """The undistortions' ``iterations`` (a whole number >= 1) and ``tol`` (>= 0), else a CalibrationError."""
    iterations = _number(iterations, "iterations", integer=True)  # (int() truncated 2.7; a string: numpy's error)
    if iterations < 1:  # (none returned the distorted coordinates as undistorted ones, without a word)
        raise CalibrationError(f"iterations must be >= 1, got {iterations}")
    tol = _number(tol, "tol")
    if not tol >= 0:
        raise CalibrationError(f"tol must be >= 0, got {tol}")
    return iterations, tol


def _equidistant_theta_max(k) -> float:
    """The largest angle the equidistant model of ``k`` inverts: the smallest ``theta > 0`` at which ``theta_d(theta)``
    stops increasing (``d theta_d / d theta = 1 + 3 k1 theta^2 + 5 k2 theta^4 + 7 k3 theta^6 + 9 k4 theta^8 = 0``;
    beyond it the curve folds back and a distorted radius has a second, spurious preimage), at most pi/2."""
    roots = np.roots([9.0 * k[3], 7.0 * k[2], 5.0 * k[1], 3.0 * k[0], 1.0])  # in theta^2
    real = roots.real[(np.abs(roots.imag) <= 1e-12 * np.abs(roots)) & (roots.real > 0)]
    return float(min(np.sqrt(real.min()), np.pi / 2)) if real.size else np.pi / 2


#: :func:`undistort_equidistant` takes a point as inverted where the distortion of its answer is within this of the
#: distorted radius (radians: 2e-10 px at f = 200 px), times the radius beyond 1; NaN where it is not.
EQUIDISTANT_RESIDUAL_TOL = 1e-12


def undistort_equidistant(xd, yd, k, *, iterations: int = 50,
                          tol: float = 1e-14) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort_equidistant` by Newton's method on ``theta_d(theta)``, kept inside a bracket of the
    root (a bisection step wherever Newton's would leave it).

    Args:
        xd, yd: distorted normalised coordinates.
        k: (4,) coefficients k1..k4.
        iterations: Newton steps at most; tol: stop when every step is below it (radians).
    Returns:
        (xn, yn) undistorted normalised coordinates, float64; NaN where the model cannot be inverted: a radius
        ``theta_d`` the curve does not reach before it stops increasing (the first ``theta`` where
        ``d theta_d / d theta <= 0``, or pi/2), or where the steps did not bring ``theta_d(theta)`` within
        :data:`EQUIDISTANT_RESIDUAL_TOL` of it. (Plain Newton from ``theta = theta_d`` cycled without converging
        on strongly curved lenses, and returned the point it stopped at, or NaN where the inverse exists.)
    """
    k = _coeffs(k)
    iterations, tol = _newton_settings(iterations, tol)
    xd = np.asarray(xd, dtype=np.float64)
    yd = np.asarray(yd, dtype=np.float64)
    theta_d = np.hypot(xd, yd)

    def curve(t):
        t2 = t * t
        return (t * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))),
                1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3]))))

    theta_max = _equidistant_theta_max(k)
    reach = curve(theta_max)[0]  # theta_d(theta) increases from 0 to this on [0, theta_max]
    inside = np.isfinite(theta_d) & (theta_d < reach)
    lo = np.zeros_like(theta_d)
    hi = np.full_like(theta_d, theta_max)
    theta = np.where(inside, np.minimum(theta_d, theta_max), 0.0)
    last = hi - lo  # the last step taken
    done = ~inside
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(iterations):
            g, dg = curve(theta)
            g = g - theta_d
            lo = np.where(g < 0, theta, lo)
            hi = np.where(g > 0, theta, hi)
            newton = theta - g / dg
            # Newton's step where it stays in the bracket and is at most half the last step (far from the root, on
            # a steep curve, it shrinks slowly; a step of a few float64 spacings is rounding), else the bracket's
            # midpoint
            size = np.abs(newton - theta)
            use = (np.isfinite(newton) & (newton >= lo) & (newton <= hi)
                   & (size <= np.maximum(0.5 * last, 1e-15 * theta)))
            new = np.where(done | (g == 0), theta, np.where(use, newton, 0.5 * (lo + hi)))
            step = np.abs(new - theta)
            last = np.where(use, size, 0.5 * (hi - lo))
            theta = new
            done |= step < tol
            if np.all(done):
                break
        residual = np.abs(curve(theta)[0] - theta_d) / np.maximum(1.0, theta_d)
        bad = ~inside | ~(residual <= EQUIDISTANT_RESIDUAL_TOL)
        scale = np.where(theta_d > 1e-12, np.tan(theta) / np.where(theta_d > 1e-12, theta_d, 1.0), 1.0)
    scale = np.where(bad, np.nan, scale)
    return xd * scale, yd * scale


# -------------------------------------------------------------------- radial-tangential distortion

#: :func:`undistort_radtan` takes a point as inverted where the distortion of its answer is within this of the
#: distorted point (normalised units: 2e-10 px at f = 200 px), times the point's distance from the centre beyond 1
#: (float64's own resolution there); NaN where it is not.
RADTAN_RESIDUAL_TOL = 1e-12


def _radtan_coeffs(k) -> np.ndarray:
    """(5,) k1, k2, p1, p2, k3 of Kalibr's 4 coefficients (k3 = 0) or OpenCV's 5."""
    k = np.asarray(k, dtype=np.float64).ravel()
    if k.shape not in ((4,), (5,)):
        raise CalibrationError(f"radtan distortion needs 4 coefficients k1, k2, p1, p2 (Kalibr) or 5 k1, k2, p1, "
                               f"p2, k3 (OpenCV), got {k.shape[0]}")
    return k if k.shape == (5,) else np.append(k, 0.0)


def _radtan(x, y, k) -> tuple[np.ndarray, ...]:
    """(xd, yd) of :func:`distort_radtan` and its Jacobian's entries (d xd/dx, d xd/dy = d yd/dx, d yd/dy)."""
    k1, k2, p1, p2, k3 = k
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    da = k1 + r2 * (2.0 * k2 + r2 * 3.0 * k3)  # d a / d r^2
    xd = x * a + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
    yd = y * a + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy
    jxx = a + 2.0 * x2 * da + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * xy * da + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = a + 2.0 * y2 * da + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, jxx, jxy, jyy


def distort_radtan(xn, yn, k) -> tuple[np.ndarray, np.ndarray]:
    """Apply the radial-tangential (plumb-bob) model to normalised, undistorted coordinates.

    Args:
        xn, yn: arrays of normalised coordinates (same shape).
        k: (4,) k1, k2, p1, p2 (Kalibr's radtan) or (5,) k1, k2, p1, p2, k3 (OpenCV's order).
    Returns:
        (xd, yd) distorted normalised coordinates, float64:
        ``xd = xn a + 2 p1 xn yn + p2 (r^2 + 2 xn^2)``, ``yd = yn a + p1 (r^2 + 2 yn^2) + 2 p2 xn yn``
        with ``a = 1 + k1 r^2 + k2 r^4 + k3 r^6``.
    """
    k = _radtan_coeffs(k)
    xd, yd, *_ = _radtan(np.asarray(xn, dtype=np.float64), np.asarray(yn, dtype=np.float64), k)
    return xd, yd


def _radtan_fold_r2(k) -> float:
    """The smallest ``r^2 > 0`` at which the radial part ``r a(r^2)`` stops increasing (inf where it never does):
    beyond it the model folds back and a distorted point has a second, spurious preimage."""
    k1, k2, _, _, k3 = k
    roots = np.roots([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0])  # d (r a) / dr = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6
    real = roots.real[(np.abs(roots.imag) <= 1e-12 * np.abs(roots)) & (roots.real > 0)]
    return float(real.min()) if real.size else np.inf


def undistort_radtan(xd, yd, k, *, iterations: int = 50,
                     tol: float = 1e-14) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort_radtan` by Newton's method in two dimensions, from ``(xd, yd)``.

    Args:
        xd, yd: distorted normalised coordinates.
        k: (4,) k1, k2, p1, p2 or (5,) k1, k2, p1, p2, k3.
        iterations: Newton steps at most; tol: stop when every step is below it (normalised units).
    Returns:
        (xn, yn) undistorted normalised coordinates, float64; NaN where Newton did not converge (the distortion
        of its answer more than :data:`RADTAN_RESIDUAL_TOL` from the point) or converged to a point the lens
        does not see as that one: at or beyond the radius where the radial part folds back
        (``d(r a)/dr <= 0``), or where the model's Jacobian is not positive (a spurious preimage).
    """
    k = _radtan_coeffs(k)
    iterations, tol = _newton_settings(iterations, tol)
    xd = np.asarray(xd, dtype=np.float64)
    yd = np.asarray(yd, dtype=np.float64)
    x, y = xd.copy(), yd.copy()
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for _ in range(iterations):
            fx, fy, jxx, jxy, jyy = _radtan(x, y, k)
            rx, ry = fx - xd, fy - yd
            det = jxx * jyy - jxy * jxy
            sx = (jyy * rx - jxy * ry) / det
            sy = (jxx * ry - jxy * rx) / det
            x, y = x - sx, y - sy
            step = np.maximum(np.abs(sx), np.abs(sy))
            if np.all(~np.isfinite(step) | (step < tol)):
                break
        fx, fy, jxx, jxy, jyy = _radtan(x, y, k)
        residual = np.hypot(fx - xd, fy - yd) / np.maximum(1.0, np.hypot(xd, yd))
        bad = (~np.isfinite(x) | ~np.isfinite(y) | ~(residual <= RADTAN_RESIDUAL_TOL)
               | ~(jxx * jyy - jxy * jxy > 0) | ~(x * x + y * y < _radtan_fold_r2(k)))
    return np.where(bad, np.nan, x), np.where(bad, np.nan, y)


def _no_distortion(x, y, k) -> tuple[np.ndarray, np.ndarray]:
    """The ``none`` model both ways: the coordinates, float64 copies."""
    return np.array(x, dtype=np.float64), np.array(y, dtype=np.float64)


def _lens(cal: CameraCalibration):
    """``(distort, undistort)`` of ``cal``'s distortion model, each ``f(x, y, coeffs) -> (x', y')`` on normalised
    coordinates (the model and its coefficient count are checked when ``cal`` is made)."""
    return {"equidistant": (distort_equidistant, undistort_equidistant),
            "radtan": (distort_radtan, undistort_radtan),
            "none": (_no_distortion, _no_distortion)}[cal.distortion_model]


# ---------------------------------------------------------------------------------- rectification

def raw_to_rectified(cal: CameraCalibration, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Rectified pixel coordinates of raw pixels (x, y): undistort (the calibration's model; NaN where it cannot
    be inverted), rotate by R, project by P[:, :3]. NaN where the rotated ray points at or behind the rectified
    camera's image plane (z <= 0: a wide lens turned by R; projected, it landed on the opposite side of the
    image, where :func:`rectified_to_raw` gives NaN)."""
    r, p = cal._require_rectification()
    fx, fy, cx, cy = cal.intrinsics
    xn, yn = _lens(cal)[1]((np.asarray(x, dtype=np.float64) - cx) / fx,
                           (np.asarray(y, dtype=np.float64) - cy) / fy, cal.distortion_coeffs)
    rotated = np.einsum("ij,j...->i...", r, np.stack([xn, yn, np.ones_like(xn)]))
    ray = np.einsum("ij,j...->i...", p[:, :3], rotated)
    with np.errstate(invalid="ignore", divide="ignore"):
        behind = ~(rotated[2] > 0)
        return np.where(behind, np.nan, ray[0] / ray[2]), np.where(behind, np.nan, ray[1] / ray[2])


def rectified_to_raw(cal: CameraCalibration, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Raw (distorted) pixel coordinates of rectified pixels (x, y): inverse of :func:`raw_to_rectified`. NaN
    where the ray points behind the raw camera, or lies at or beyond the radius where the lens's distortion folds
    back (the ray angle where ``theta_d(theta)`` stops increasing, equidistant; ``d(r a)/dr <= 0``, radtan): the
    point the model gives there is one the lens sees as another ray, which :func:`raw_to_rectified` does not
    take back to ``(x, y)``."""
    r, p = cal._require_rectification()
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ray = np.einsum("ij,j...->i...", r.T @ np.linalg.inv(p[:, :3]), np.stack([x, y, np.ones_like(x)]))
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = ray[0] / ray[2], ray[1] / ray[2]
        behind = ~(ray[2] > 0)
        if cal.distortion_model == "equidistant":
            behind |= ~(np.arctan(np.hypot(xn, yn)) < _equidistant_theta_max(cal.distortion_coeffs))
        elif cal.distortion_model == "radtan":
            behind |= ~(xn * xn + yn * yn < _radtan_fold_r2(_radtan_coeffs(cal.distortion_coeffs)))
    xd, yd = _lens(cal)[0](xn, yn, cal.distortion_coeffs)
    fx, fy, cx, cy = cal.intrinsics
    return np.where(behind, np.nan, fx * xd + cx), np.where(behind, np.nan, fy * yd + cy)


def rectification_maps(cal: CameraCalibration) -> tuple[np.ndarray, np.ndarray]:
    """Forward maps (map_x, map_y), each (H, W) float64: rectified position of every raw pixel centre."""
    h, w = cal.sensor_size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return raw_to_rectified(cal, xs, ys)


def rectification_shift_px(cal: CameraCalibration) -> tuple[float, float] | None:
    """How far the rectification moves a raw pixel: (median, max) of ``|q - p|`` over the sensor's pixels, or
    None for a calibration without ``rectification_matrix`` and ``projection_matrix``. Below 0.01 px for the
    simulator's pinhole; about 9 px median and over 100 px at the corners on MVSEC's fisheye."""
    if cal.rectification_matrix is None or cal.projection_matrix is None:
        return None
    mx, my = rectification_maps(cal)
    yy, xx = np.mgrid[0:mx.shape[0], 0:mx.shape[1]]
    shift = np.hypot(mx - xx, my - yy)
    shift = shift[np.isfinite(shift)]
    return (float(np.median(shift)), float(shift.max())) if shift.size else None


def distortion_note(cal: CameraCalibration, median_px: float = 1.0, max_px: float = 2.0) -> str | None:
    """A sentence for a calibration whose rectification moves a raw pixel by more than ``median_px`` (median)
    or ``max_px`` (anywhere; :func:`rectification_shift_px`): a lens with distortion or a rectifying rotation,
    whose raw events a rectified model must not take as they are. None otherwise (the simulator's pinhole
    moves none by 0.01 px)."""
    shift = rectification_shift_px(cal)
    if shift is None or not (shift[0] > median_px or shift[1] > max_px):
        return None
    return (f"the calibration's rectification moves a raw pixel by {shift[0]:.1f} px (median), up to "
            f"{shift[1]:.0f} px: a lens with distortion or a rectifying rotation, whose raw events the "
            "rectified camera model does not fit")


def raw_depth_ratio(cal: CameraCalibration, map_x=None, map_y=None) -> np.ndarray:
    """``Z_raw / Z_rect`` (H, W) of the point each raw pixel sees: its z in the raw camera frame over its z
    in the rectified one (``X_rect = R X_raw``), from the pixel's rectified position ``(map_x, map_y)``
    (default :func:`rectification_maps`) through ``P``. 1 everywhere when ``R`` is the identity; within
    about 1 % of it on MVSEC's indoor_flying cameras (0.989-1.011 left, 0.994-1.005 right; their R turn by
    0.94 and 0.37 degrees)."""
    r, p = cal._require_rectification()
    if map_x is None or map_y is None:
        map_x, map_y = rectification_maps(cal)
    dx = (np.asarray(map_x, dtype=np.float64) - p[0, 2]) / p[0, 0]
    dy = (np.asarray(map_y, dtype=np.float64) - p[1, 2]) / p[1, 1]
    return r[0, 2] * dx + r[1, 2] * dy + r[2, 2]


def stereo_extrinsics_from_rectification(left: CameraCalibration, right: CameraCalibration) -> np.ndarray:
    """``T_right_left`` (4, 4), the Kalibr ``T_cn_cnm1`` of cam1, implied by R_L, R_R and P_right.

    The rectified frames are parallel; the right one sits at ``inv(P_R[:, :3]) P_R[:, 3]`` in it, so
    ``X_right = R_R^T (R_L X_left + inv(P_R[:, :3]) P_R[:, 3])``.
    """
    rl, _ = left._require_rectification()
    rr, pr = right._require_rectification()
    t_rect = np.linalg.solve(pr[:, :3], pr[:, 3])
    out = np.eye(4)
    out[:3, :3] = rr.T @ rl
    out[:3, 3] = rr.T @ t_rect
    return out


class CalibrationWarning(UserWarning):
    """A calibration that reads but whose values disagree with each other, or that is used in a way its
    values advise against (raw events of a distorted lens taken as rectified ones)."""


def extrinsics_mismatch(stereo: StereoCalibration, *, rel_tol: float = 0.05,
                        angle_tol_deg: float = 1.0) -> str | None:
    """Where cam1's ``T_cn_cnm1`` disagrees with the pose its rectification implies
    (:func:`stereo_extrinsics_from_rectification`; the solvers take the baseline from ``P_right`` alone),
    a sentence saying how; None where they agree, where either is missing, or where ``P_right`` holds no
    baseline (the stereo methods raise their own error on that).

    Disagreement: the baselines (translation lengths) differ by more than ``rel_tol`` of the
    rectification's, or the translation directions or the rotations by more than ``angle_tol_deg``.
    """
    given = stereo.right.T_cn_cnm1
    if given is None or stereo.left.rectification_matrix is None or stereo.left.projection_matrix is None \
            or stereo.right.rectification_matrix is None or stereo.right.projection_matrix is None:
        return None
    implied = stereo_extrinsics_from_rectification(stereo.left, stereo.right)
    tg, ti = given[:3, 3], implied[:3, 3]
    bg, bi = float(np.linalg.norm(tg)), float(np.linalg.norm(ti))
    if bi == 0.0:
        return None  # no stereo baseline in P at all: the stereo methods stop on that with their own error
    problems = []
    if not abs(bg - bi) <= rel_tol * bi:
        problems.append(f"its baseline is {bg:.4f} m, the projection matrix's {bi:.4f} m")
    elif bi > 0 and bg > 0:
        cos = float(np.clip(tg @ ti / (bg * bi), -1.0, 1.0))
        if np.degrees(np.arccos(cos)) > angle_tol_deg:
            problems.append(f"its translation points {np.degrees(np.arccos(cos)):.1f} deg away from the "
                            f"rectification's")
    rel = given[:3, :3].T @ implied[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))))
    if not angle <= angle_tol_deg:
        problems.append(f"its rotation differs from the rectification's by {angle:.1f} deg")
    if not problems:
        return None
    return ("cam1's T_cn_cnm1 disagrees with the rectification (rectification_matrix of both cameras, "
            "projection_matrix of cam1): " + "; ".join(problems) + ". The solvers and the stereo losses use "
            "the projection matrix's baseline; check that both come from the same calibration.")


def rectify_events(events: Events, map_x, map_y, *, drop_outside: bool = True, offset=(0.0, 0.0),
                   canvas_size=None) -> Events:
    """Events with rectified (non-integer) coordinates ``x' = map_x[y, x] + ox``, ``y' = map_y[y, x] + oy``.

    Args:
        events: raw events on integer pixel centres inside the maps' (H, W).
        map_x, map_y: (H, W) forward rectification maps (see :func:`read_rectification_maps`).
        drop_outside: drop events whose rectified position lies outside the canvas (more than half a
            pixel beyond its border) and keep ``sensor_size`` the canvas's; if False, keep every event and
            return ``sensor_size = None``. Events whose map entry is NaN/inf are always dropped.
        offset: ``(ox, oy)`` added to the rectified coordinates, and ``canvas_size`` ``(Hc, Wc)`` the
            canvas they are placed on (:func:`covering_canvas`); default: the rectified image itself, of
            the maps' (H, W).
    Returns:
        New Events (same time order; polarity and time unchanged).
    """
    map_x = np.asarray(map_x, dtype=np.float64)
    map_y = np.asarray(map_y, dtype=np.float64)
    if map_x.ndim != 2 or map_x.shape != map_y.shape:
        raise CalibrationError(f"rectification maps must both be (H, W), got {map_x.shape} and {map_y.shape}")
    h, w = map_x.shape
    if events.sensor_size is not None and tuple(events.sensor_size) != (h, w):
        raise CalibrationError(f"events have sensor_size {events.sensor_size}, the maps are {(h, w)}")
    xi = np.rint(events.x).astype(np.int64)
    yi = np.rint(events.y).astype(np.int64)
    if len(events) and (np.any(xi != events.x) or np.any(yi != events.y)):
        raise CalibrationError("rectify_events needs raw events on integer pixel coordinates "
                               "(these look rectified already)")
    if len(events) and (xi.min() < 0 or yi.min() < 0 or xi.max() >= w or yi.max() >= h):
        raise CalibrationError(f"event coordinates outside the maps' {h}x{w} grid")
    try:  # (a NaN offset dropped every event without a word, a 3-tuple or a scalar was a bare unpacking error)
        ox, oy = (_number(v, "offset") for v in offset)
    except (TypeError, ValueError):
        raise TypeError(f"offset must be (ox, oy), two real numbers, got {offset!r}") from None
    if not (np.isfinite(ox) and np.isfinite(oy)):
        raise CalibrationError(f"offset must be finite, got {offset!r}")
    canvas = (h, w) if canvas_size is None else _whole_size(canvas_size)
    if canvas is None:  # (int() truncated (2.7, 3.9) and (2, 3, 4), and read True as 1)
        raise CalibrationError(f"canvas_size must be (Hc, Wc), two positive whole numbers, got {canvas_size!r}")
    ch, cw = canvas
    xr = map_x[yi, xi] + ox
    yr = map_y[yi, xi] + oy
    keep = np.isfinite(xr) & np.isfinite(yr)
    if drop_outside:
        keep &= (xr >= -0.5) & (xr <= cw - 0.5) & (yr >= -0.5) & (yr <= ch - 0.5)
    return Events(xr[keep].astype(np.float32), yr[keep].astype(np.float32), events.t[keep].copy(),
                  events.p[keep].copy(), (ch, cw) if drop_outside else None)


def dsec_rectification(map_path, sensor_size: tuple[int, int]):
    """``rectify(events) -> events``: the rectification by DSEC's ``rectify_map.h5``
    (:func:`cmax.dsec.read_rectify_map`) of raw events on a sensor of ``sensor_size`` (H, W), by
    :func:`rectify_events`: coordinates rectified, the events beyond the rectified image (the map's, i.e. the
    sensor's, size; more than half a pixel past its border) dropped. The one rectification of DSEC events: ``cmax
    solve --rectify-map``, ``cmax predict --rectify-map`` and training on rectified events
    (:class:`learned.dataset.EventWindowDataset`'s ``rectify_maps``) all call it.
    :class:`cmax.dsec.DsecFormatError` for a map file that cannot be read or is not of ``sensor_size``."""
    from functools import partial

    from cmax.dsec import read_rectify_map

    map_x, map_y = read_rectify_map(map_path, tuple(int(v) for v in sensor_size))
    return partial(rectify_events, map_x=map_x, map_y=map_y)


def covering_canvas(*maps, margin_px: int = 1) -> tuple[tuple[int, int], tuple[int, int]]:
    """``((ox, oy), (Hc, Wc))``: the smallest canvas, whole pixels, ``margin_px`` beyond, that holds the
    rectified image (the maps' (H, W) at offset ``(ox, oy)``) and every raw pixel's rectified point of
    the ``(map_x, map_y)`` pairs given (both cameras' for a stereo pair): a fisheye's periphery looks far
    beyond its rectified image (MVSEC's lenses: up to 160 px; a 450 x 586 canvas at (125, 87) for the 260
    x 346 image). :class:`CalibrationError` above :data:`MAX_CANVAS_AREA_RATIO` times the image's area."""
    if not maps:
        raise CalibrationError("covering_canvas needs at least one (map_x, map_y) pair")
    margin_px = _number(margin_px, "margin_px", integer=True)
    if margin_px < 0:  # (a negative one gave a negative offset and canvas size)
        raise CalibrationError(f"margin_px must be >= 0, got {margin_px}")
    pairs = [(np.asarray(mx, np.float64), np.asarray(my, np.float64)) for mx, my in maps]
    for mx, my in pairs:  # (a pair of two shapes was numpy's bare broadcast error, 1-D maps a bare unpacking one)
        if mx.ndim != 2 or mx.shape != my.shape:
            raise CalibrationError(f"rectification maps must both be (H, W), got {mx.shape} and {my.shape}")
    h, w = pairs[0][0].shape
    lo_x, lo_y, hi_x, hi_y = 0.0, 0.0, w - 1.0, h - 1.0
    for mx, my in pairs:
        ok = np.isfinite(mx) & np.isfinite(my)
        if ok.any():
            lo_x, hi_x = min(lo_x, float(mx[ok].min())), max(hi_x, float(mx[ok].max()))
            lo_y, hi_y = min(lo_y, float(my[ok].min())), max(hi_y, float(my[ok].max()))
    ox, oy = int(np.ceil(-lo_x)) + margin_px, int(np.ceil(-lo_y)) + margin_px
    size = (int(np.ceil(hi_y)) + oy + margin_px + 1, int(np.ceil(hi_x)) + ox + margin_px + 1)
    if size[0] * size[1] > MAX_CANVAS_AREA_RATIO * h * w:
        raise CalibrationError(f"a canvas holding every raw pixel's rectified point would be {size[0]} x {size[1]} "
                               f"px, over {MAX_CANVAS_AREA_RATIO} times the {h} x {w} image (a lens wider than "
                               "the rectification can hold); solve on the rectified image instead")
    return (ox, oy), size


#: :func:`covering_canvas` refuses a canvas of more than this many times the image's area (MVSEC's fisheye
#: lenses need 2.9)
MAX_CANVAS_AREA_RATIO = 16


# ------------------------------------------------------------------------------- map text files

@dataclass(frozen=True, eq=False)
class RectificationMaps:
    """Forward rectification maps, each (H, W) float64 (right ones None when the scene has none); ``computed``:
    made from the calibration (:func:`computed_rectification_maps`), not read from map files."""

    left_x: np.ndarray
    left_y: np.ndarray
    right_x: np.ndarray | None = None
    right_y: np.ndarray | None = None
    computed: bool = False


def calibration_maps(camchain, need_right: bool = True, sensor_size=None) -> RectificationMaps:
    """The rectification maps beside a camchain YAML (its folder's one ``<scene>_left_x_map.txt`` and the
    rest of that scene's maps). Raises :class:`CalibrationError` naming the folder when they are not
    there (``need_right``: the right camera's maps too), or are not of ``sensor_size`` (H, W) when given."""
    folder = Path(camchain).parent
    found = sorted(folder.glob("*_left_x_map.txt"))
    if len(found) != 1:
        raise CalibrationError(f"{folder}: rectifying the events needs one <scene>_left_x_map.txt in the "
                               f"calibration folder, found {len(found)}")
    scene = found[0].name[: -len("_left_x_map.txt")]
    try:  # each map against the events' sensor (one map of another shape is named, not its partner)
        maps = read_rectification_maps(folder, scene, sensor_size=sensor_size)
    except CalibrationError as exc:
        if sensor_size is None or "map has shape" not in str(exc):
            raise
        raise CalibrationError(f"{exc} (the events' sensor, H x W)") from exc
    if need_right and maps.right_x is None:
        raise CalibrationError(f"{folder}: {scene}_right_x_map.txt: missing (the right camera's events are "
                               "rectified too)")
    return maps


def calibration_fingerprint(calib) -> list[list[str]]:
    """``[[name, sha256], ...]`` of the files a calibration ``calib`` (a camchain YAML, a calib.txt, or a folder
    holding one: :func:`find_camchain`) is read from: the file itself and the rectification map files beside it
    (``*_map.txt``, small files). What a resume compares where a calibration may have been edited at the same path
    (``cmax train``'s ``calib``, ``cmax solve --calib``'s ``calibration_files``). Raises what
    :func:`find_camchain` raises, or an OSError."""
    from cmax.atomic import file_sha256

    camchain = find_camchain(calib)
    return [[f.name, file_sha256(f)] for f in [camchain, *sorted(camchain.parent.glob("*_map.txt"))]]


def has_calibration_maps(camchain) -> bool:
    """Whether the folder of a camchain YAML holds any rectification map file (``*_{left,right}_{x,y}_map.txt``,
    MVSEC's and the simulator's): :func:`calibration_maps` then reads them (and names what is missing or wrong
    among them); where there is none, :func:`computed_rectification_maps` makes them from the calibration."""
    folder = Path(camchain).parent
    return any(next(folder.glob(f"*_{side}_{axis}_map.txt"), None) is not None
               for side in ("left", "right") for axis in ("x", "y"))


def computed_rectification_maps(cal: CameraCalibration, name: str = "the camera") -> tuple[np.ndarray, np.ndarray]:
    """The forward maps of ``cal`` computed from its calibration (:func:`rectification_maps`: its distortion model,
    ``rectification_matrix`` and ``projection_matrix``), for a calibration folder without map files. A
    :class:`CalibrationError` naming ``name`` where a raw pixel gets no rectified point (its distortion cannot be
    inverted there: coefficients that do not describe a lens over the whole sensor; or the rectification_matrix
    turns its ray behind the rectified camera), as a map file holding NaN is refused."""
    mx, my = rectification_maps(cal)
    bad = ~(np.isfinite(mx) & np.isfinite(my))
    if bad.any():
        ys, xs = np.nonzero(bad)
        fx, fy, cx, cy = cal.intrinsics
        xn, yn = _lens(cal)[1]((xs - cx) / fx, (ys - cy) / fy, cal.distortion_coeffs)
        lost = ~(np.isfinite(xn) & np.isfinite(yn))
        if lost.any():
            x, y = xs[lost][0], ys[lost][0]
            raise CalibrationError(f"{name}: the calibration's {cal.distortion_model} distortion cannot be inverted "
                                   f"at {int(lost.sum())} of its {bad.size} raw pixels (the first at x = {x}, "
                                   f"y = {y}): no rectification maps can be computed from it")
        raise CalibrationError(f"{name}: the calibration's rectification_matrix turns the ray of {int(bad.sum())} of "
                               f"its {bad.size} raw pixels (the first at x = {xs[0]}, y = {ys[0]}) behind the "
                               "rectified camera (a lens wider than the rectified image plane can hold): no "
                               "rectification maps can be computed from it")
    return mx, my


def _map_path(folder, scene: str, side: str, axis: str) -> Path:
    return Path(folder) / f"{scene}_{side}_{axis}_map.txt"


def _read_map(path: Path) -> np.ndarray:
    try:
        with warnings.catch_warnings():  # (an empty file: said below, not as loadtxt's warning)
            warnings.simplefilter("ignore", UserWarning)
            arr = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise CalibrationError(f"{path}: not a numeric text map ({exc})") from exc
    if arr.size == 0:
        raise CalibrationError(f"{path}: an empty map (no numbers)")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: the map holds {int(np.count_nonzero(~np.isfinite(arr)))} NaN/inf value(s)")
    return arr


def read_rectification_maps(folder, scene: str, *,
                            sensor_size: tuple[int, int] | None = None) -> RectificationMaps:
    """Read ``<scene>_{left,right}_{x,y}_map.txt`` from ``folder`` (H x W whitespace-separated text).

    The right maps are optional (both or neither). All maps must share one shape, and match
    ``sensor_size`` (H, W) when given.
    """
    paths = {(s, a): _map_path(folder, scene, s, a) for s in ("left", "right") for a in ("x", "y")}
    for axis in ("x", "y"):
        if not paths[("left", axis)].is_file():
            raise CalibrationError(f"{paths[('left', axis)]}: rectification map not found")
    right_present = [paths[("right", a)].is_file() for a in ("x", "y")]
    if any(right_present) and not all(right_present):
        missing = paths[("right", "x" if not right_present[0] else "y")]
        raise CalibrationError(f"{missing}: rectification map not found (its partner exists)")
    shape = None if sensor_size is None else _whole_size(sensor_size)
    if sensor_size is not None and shape is None:  # (int() truncated (259.6, 346) to 259 x 346, read True as 1)
        raise CalibrationError(f"sensor_size must be (H, W), two positive whole numbers, got {sensor_size!r}")
    maps = {key: _read_map(p) for key, p in paths.items() if p.is_file()}
    for key, arr in maps.items():
        if shape is None:
            shape = arr.shape
        if arr.shape != shape:
            raise CalibrationError(f"{paths[key]}: map has shape {arr.shape}, expected {shape}")
    return RectificationMaps(maps[("left", "x")], maps[("left", "y")],
                             maps.get(("right", "x")), maps.get(("right", "y")))


def _write_text_atomic(path: Path, write) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        write(f)


def write_rectification_maps(folder, scene: str, left_x, left_y, right_x=None, right_y=None) -> list[Path]:
    """Write the maps as ``<scene>_{left,right}_{x,y}_map.txt`` (each atomically; right ones optional).

    Every value must be finite: a map file gives every raw pixel its rectified position, and
    :func:`read_rectification_maps` refuses one holding NaN/inf (neither the simulator's lenses nor
    :func:`computed_rectification_maps` make any: both refuse a lens that leaves a raw pixel without a ray). A
    :class:`CalibrationError` naming the file and the first such pixel, before any file is written."""
    arrays = {("left", "x"): left_x, ("left", "y"): left_y}
    if (right_x is None) != (right_y is None):
        raise CalibrationError("right_x and right_y must be given together")
    if right_x is not None:
        arrays[("right", "x")] = right_x
        arrays[("right", "y")] = right_y
    shapes = {np.asarray(a).shape for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise CalibrationError(f"maps must all be (H, W) of one shape, got {sorted(shapes)}")
    data = {key: np.asarray(arr, dtype=np.float64) for key, arr in arrays.items()}
    for (side, axis), arr in data.items():  # (written, they made a map file read_rectification_maps refuses)
        bad = ~np.isfinite(arr)
        if bad.any():
            y, x = np.argwhere(bad)[0]
            raise CalibrationError(f"{_map_path(folder, scene, side, axis)}: the {side} {axis} map holds "
                                   f"{int(bad.sum())} NaN/inf value(s) (the first at x = {x}, y = {y}): a map file "
                                   "gives every raw pixel a rectified position, which the maps' reader needs; "
                                   "no map was written")
    written = []
    for (side, axis), arr in data.items():
        path = _map_path(folder, scene, side, axis)
        _write_text_atomic(path, lambda f, arr=arr: np.savetxt(f, arr, fmt="%.17g"))
        written.append(path)
    return written


# ------------------------------------------------------------------------------- camchain YAML

_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


#: The escapes of a double-quoted YAML string, each by the character after its backslash (and ``\x``, ``\u``,
#: ``\U``: the character of the 2, 4 or 8 hexadecimal digits that follow)
_DOUBLE_QUOTED_ESCAPES = {"0": "\0", "a": "\a", "b": "\b", "t": "\t", "\t": "\t", "n": "\n", "v": "\v", "f": "\f",
                          "r": "\r", "e": "\x1b", " ": " ", '"': '"', "/": "/", "\\": "\\", "N": "\x85",
                          "_": "\xa0", "L": "\u2028", "P": "\u2029"}
_HEX_ESCAPES = {"x": 2, "u": 4, "U": 8}


def _is_character(code: int) -> bool:
    """Whether ``code`` is a Unicode character's (a UTF-8 file can hold): in range, no surrogate."""
    return 0 <= code <= 0x10FFFF and not 0xD800 <= code <= 0xDFFF


def _quoted(text: str, where: str) -> str:
    """The string of the quoted scalar ``text`` (its first character a quote), as YAML reads it: in a
    single-quoted one ``''`` is a quote and a backslash is itself, in a double-quoted one a backslash starts an
    escape (``\\"``, ``\\\\``, ``\\n``, ``\\x41`` ...). Raises :class:`CalibrationError` naming ``where`` for text after
    its closing quote (as in ``'it's'``), no closing quote or an unknown escape."""
    quote, out, i = text[0], [], 1
    while i < len(text):
        c = text[i]
        if c == quote and quote == "'" and text[i + 1:i + 2] == "'":
            out.append("'")
            i += 2
        elif c == quote:
            if text[i + 1:].strip():
                hint = (" (a quote inside a single-quoted string is written '')" if quote == "'"
                        else ' (a quote inside a double-quoted string is written \\")')
                raise CalibrationError(f"{where}: text after the closing quote of {text!r}{hint}")
            return "".join(out)
        elif c == "\\" and quote == '"':
            code = text[i + 1:i + 2]
            digits = _HEX_ESCAPES.get(code)
            if digits is not None:
                hex_ = text[i + 2:i + 2 + digits]
                if len(hex_) != digits or not re.fullmatch(r"[0-9A-Fa-f]+", hex_) or not _is_character(int(hex_, 16)):
                    raise CalibrationError(f"{where}: a bad \\{code} escape (it takes {digits} hexadecimal digits) in "
                                           f"{text!r}")
                out.append(chr(int(hex_, 16)))
                i += 2 + digits
            elif code in _DOUBLE_QUOTED_ESCAPES:
                out.append(_DOUBLE_QUOTED_ESCAPES[code])
                i += 2
            else:
                raise CalibrationError(f"{where}: an unknown escape '\\{code}' in the double-quoted {text!r} (a "
                                       "backslash itself is written \\\\, or single-quote the string)")
        else:
            out.append(c)
            i += 1
    raise CalibrationError(f"{where}: no closing quote in {text!r}")


def _scalar(text: str, where: str = "<yaml>"):
    text = text.strip()
    if text[:1] in ("'", '"'):
        return _quoted(text, where)
    if re.fullmatch(r"[-+]?\d+", text):
        return int(text)
    if _NUMBER.match(text):
        return float(text)
    if re.fullmatch(r"[-+]?\.(inf|Inf|INF)", text):  # (YAML's spellings; float() took none of the capitalised ones)
        return -np.inf if text[0] == "-" else np.inf
    if text in (".nan", ".NaN", ".NAN"):
        return np.nan
    if text in ("true", "True", "TRUE"):
        return True
    if text in ("false", "False", "FALSE"):
        return False
    if text in ("null", "Null", "NULL", "~", ""):
        return None
    return text


def _flow(text: str, where: str):
    """Parse a flow list such as ``[1, [2, 3], x, 'y, [z]']`` (a quoted entry may hold commas and brackets)."""
    pos = 0
    masked = _mask_quotes(text)

    def parse():
        nonlocal pos
        if text[pos] != "[":
            raise CalibrationError(f"{where}: expected '[' in {text!r}")
        pos += 1
        items = []
        token = ""
        while pos < len(text):
            c = masked[pos]  # (the structure; the entries' characters are text's)
            if c == "[":
                items.append(parse())
                token = None
                continue
            if c in ",]":
                if token is not None and token.strip():
                    items.append(_scalar(token, where))
                elif token is not None and c == ",":  # (an empty list and a trailing comma are YAML's, [1,, 2] not)
                    raise CalibrationError(f"{where}: an empty entry (two commas, or a comma first) in list {text!r}")
                token = ""
                pos += 1
                if c == "]":
                    return items
                continue
            if token is None:
                if c.strip():
                    raise CalibrationError(f"{where}: unexpected {c!r} after a nested list in {text!r}")
            else:
                token += text[pos]
            pos += 1
        raise CalibrationError(f"{where}: unterminated list {text!r}")

    value = parse()
    if text[pos:].strip():
        raise CalibrationError(f"{where}: trailing text after list {text!r}")
    return value


def _opens_quote(prev: str) -> bool:
    """Whether a quote character after ``prev`` (the last non-blank character before it on the line, "" for none)
    opens a quoted string: at the start of a value, key, list item or flow list entry (in ``it's`` it does not)."""
    return prev in ("", ":", "-", "[", ",")


def _mask_quotes(line: str) -> str:
    """``line`` with the characters inside its quoted strings (not the quotes) replaced by ``_``, the same length:
    for finding its comment, brackets and commas (a quoted ``'a, [b] #c'`` holds none of them). An unterminated
    quote runs to the end of the line."""
    out = list(line)
    quote, prev, i = None, "", 0
    while i < len(line):
        c = line[i]
        if quote is not None:
            if quote == '"' and c == "\\" and i + 1 < len(line):
                out[i] = out[i + 1] = "_"  # (an escaped character, a quote among them)
                i += 1
            elif c == quote and quote == "'" and line[i + 1:i + 2] == "'":
                out[i] = out[i + 1] = "_"  # ('' is a quote inside a single-quoted string)
                i += 1
            elif c == quote:
                quote, prev = None, c
            else:
                out[i] = "_"
        elif c in "'\"" and _opens_quote(prev):
            quote = c
        elif not c.isspace():
            prev = c
        i += 1
    return "".join(out)


def _strip_comment(line: str) -> str:
    """``line`` without its comment and trailing blanks: a ``#`` at the start of the line or after a space or tab,
    outside a quoted string, starts one (YAML's rule; ``a#b`` and ``'a #b'`` hold none)."""
    masked = _mask_quotes(line)
    for i, c in enumerate(masked):
        if c == "#" and (i == 0 or masked[i - 1] in " \t"):
            return line[:i].rstrip()
    return line.rstrip()


def _open_brackets(line: str) -> int:
    """How many more ``[`` than ``]`` ``line`` holds outside its quoted strings."""
    masked = _mask_quotes(line)
    return masked.count("[") - masked.count("]")


#: What YAML reads a value (or key, or list entry) starting with each of these characters as, outside this subset
#: (read as a plain string, it was silently another value than a YAML reader's)
_UNSUPPORTED_START = {"{": "a flow mapping ({key: value})", "}": "a flow mapping's '}'", "&": "an anchor (&name)",
                      "*": "an alias (*name)", "!": "a tag (!name)", "|": "a block scalar (| or >)",
                      ">": "a block scalar (| or >)", "%": "a reserved character ('%')",
                      "@": "a reserved character ('@')", "`": "a reserved character ('`')",
                      ",": "a plain string starting with ','", "]": "a plain string starting with ']'"}


def _unsupported(text: str) -> str | None:
    """What ``text`` (a value, or a sequence item) holds that :func:`parse_simple_yaml` does not read (a flow mapping,
    an anchor, an alias, a tag, a block scalar, also as a flow list's entry), None for nothing."""
    masked = _mask_quotes(text.strip())
    if not masked.startswith("["):
        return _UNSUPPORTED_START.get(masked[:1])
    if "{" in masked or "}" in masked:  # ([a{b] is no YAML either)
        return _UNSUPPORTED_START["{"] + " in a list"
    for entry in re.split(r"[\[\],]", masked):
        entry = entry.strip()
        if entry[:1] in _UNSUPPORTED_START and entry[:1] not in ",]":
            return _UNSUPPORTED_START[entry[:1]] + " in a list"
        if re.search(r":(\s|$)", entry):  # ([a: 1] is YAML's [{a: 1}])
            return f"a flow mapping entry ({entry!r}: a one-entry mapping) in a list"
    return None


def _refuse_unsupported(text: str, where: str, key: str | None) -> None:
    """A :class:`CalibrationError` naming ``where`` (file and line) and ``key`` where ``text`` holds what
    :func:`parse_simple_yaml` does not read."""
    problem = _unsupported(text)
    if problem is not None:
        hint = "; write a mapping as indented 'key: value' lines" if "flow mapping" in problem else ""
        raise CalibrationError(f"{where}: {key or 'top level'}: {problem} is not supported (a camchain holds the YAML "
                               f"subset Kalibr writes{hint}), got {text.strip()[:80]!r}")


def _value(text: str, where: str):
    text = text.strip()
    return _flow(text, where) if text.startswith("[") else _scalar(text, where)


def _is_item(content: str) -> bool:
    return content.startswith("- ") or content == "-"


def parse_simple_yaml(text: str, source: str = "<yaml>"):
    """Parse the YAML subset of Kalibr camchains into dicts, lists and scalars.

    Supported: ``key: value`` mappings nested by indentation (plain keys), ``key:`` followed by a more-indented
    block, flow list or a block sequence (``- value``, possibly at the key's own indentation), flow lists
    (possibly nested, possibly over several lines), numbers, booleans, null, plain and quoted strings (on one
    line; single-quoted: ``''`` a quote, a backslash itself; double-quoted: YAML's backslash escapes),
    ``#`` comments, one document (directives such as ``%YAML 1.1`` before it, its ``---`` start and ``...`` end
    marks). Not supported, and refused (Kalibr writes none of them): flow mappings (``{a: 1}``, also in a list,
    and a list's ``[a: 1]``), mappings inside sequences, anchors and aliases (``&a``, ``*a``), tags (``!!float``),
    block scalars (``|``, ``>``), multi-line strings, quoted and complex (``?``) keys, more than one document.
    Anything else raises :class:`CalibrationError` with the line number (and the key, where there is one).
    """
    return _parse_yaml(text, source)[0]


def _parse_yaml(text: str, source: str):
    """(:func:`parse_simple_yaml`'s value, the line number of each mapping key by its path of keys, e.g.
    ``("cam0", "intrinsics")``: for the errors about a value found valid YAML)."""
    key_lines = {}
    lines = []
    pending = None
    started = ended = False  # (a "---" read; a "..." read)
    for number, raw in enumerate(text.removeprefix("\ufeff").splitlines(), 1):
        line = _strip_comment(raw)
        if not line.strip():
            continue
        if line.startswith("%") and not lines and pending is None and not started:
            continue  # a directive (%YAML 1.1, %TAG ...), before the document
        if line == "---" or line.startswith("--- "):
            if lines or pending is not None or started or line != "---":
                raise CalibrationError(f"{source}:{number}: only one YAML document (one '---' start, before its "
                                       f"content) is supported, got {line.strip()!r}")
            started = True
            continue
        if line == "...":
            ended = True
            continue
        if ended:
            raise CalibrationError(f"{source}:{number}: content after the document's end ('...')")
        if "\t" in line[: len(line) - len(line.lstrip())]:
            raise CalibrationError(f"{source}:{number}: tabs in indentation")
        if pending is not None:
            pending[2] += " " + line.strip()
            if _open_brackets(pending[2]) <= 0:
                lines.append(tuple(pending))
                pending = None
            continue
        entry = [number, len(line) - len(line.lstrip()), line.strip()]
        if _open_brackets(entry[2]) > 0:
            pending = entry
        else:
            lines.append(tuple(entry))
    if pending is not None:
        raise CalibrationError(f"{source}:{pending[0]}: unterminated list")

    def block(i: int, indent: int, path: tuple = ()):
        number, ind, content = lines[i]
        if _is_item(content):
            return sequence(i, ind, path)
        if content.startswith("["):  # (a flow list on the lines after its key: 'intrinsics:' then '  [fx, ...]')
            _refuse_unsupported(content, f"{source}:{number}", path[-1] if path else None)
            return _flow(content, f"{source}:{number}"), i + 1
        return mapping(i, ind, path)

    def sequence(i: int, indent: int, path: tuple):
        out = []
        while i < len(lines) and lines[i][1] == indent and _is_item(lines[i][2]):
            number, _, content = lines[i]
            item = content[1:].strip()
            _refuse_unsupported(item, f"{source}:{number}", f"{path[-1]} (a sequence item)" if path else None)
            if re.match(r"^[^\[\]'\"]+:(\s|$)", item):
                raise CalibrationError(f"{source}:{number}: mappings inside sequences are not supported")
            out.append(_value(item, f"{source}:{number}"))
            i += 1
        return out, i

    def mapping(i: int, indent: int, path: tuple):
        out = {}
        while i < len(lines) and lines[i][1] == indent:
            number, _, content = lines[i]
            if content.startswith("- "):
                break
            if content.startswith("%"):
                raise CalibrationError(f"{source}:{number}: expected 'key: value', got {content!r} (a directive such "
                                       "as %YAML 1.1 goes before the document)")
            if content[:1] in _UNSUPPORTED_START or content[:1] in "'\"?":  # ('{a: 1}' read as key '{a')
                what = {"'": "a quoted key", '"': "a quoted key", "?": "a complex key ('? ')"}.get(content[0])
                _refuse_unsupported(content, f"{source}:{number}", path[-1] if path else None)
                raise CalibrationError(f"{source}:{number}: {path[-1] if path else 'top level'}: {what} is not "
                                       f"supported (a camchain's keys are plain words), got {content[:80]!r}")
            m = re.match(r"^([^:\[\]]+?)\s*:(\s+(.*))?$", content)
            if not m:
                raise CalibrationError(f"{source}:{number}: expected 'key: value', got {content!r}")
            key, rest = m.group(1).strip(), (m.group(3) or "").strip()
            if key in out:
                raise CalibrationError(f"{source}:{number}: duplicate key {key!r}")
            key_lines[path + (key,)] = number
            i += 1
            if rest:
                _refuse_unsupported(rest, f"{source}:{number}", key)
                out[key] = _value(rest, f"{source}:{number}")
            elif i < len(lines) and (lines[i][1] > indent
                                     or (lines[i][1] == indent and _is_item(lines[i][2]))):
                out[key], i = block(i, lines[i][1], path + (key,))
            else:
                out[key] = None
        if i < len(lines) and lines[i][1] > indent:
            raise CalibrationError(f"{source}:{lines[i][0]}: unexpected indentation")
        return out, i

    if not lines:
        return {}, key_lines
    result, i = block(0, lines[0][1])
    if i != len(lines):
        raise CalibrationError(f"{source}:{lines[i][0]}: unexpected indentation or content")
    return result, key_lines


def _camera_from_yaml(entry, cam: str, source: str, key_lines=None) -> CameraCalibration:
    """Camera ``cam`` of a camchain from its parsed ``entry``; its errors name ``source``, ``cam`` and the key, and
    the key's line where ``key_lines`` (:func:`_parse_yaml`'s) has it."""
    key_lines = key_lines or {}

    def at(key=None) -> str:
        number = key_lines.get((cam, key)) or key_lines.get((cam,))
        return f" (line {number})" if number else ""

    if not isinstance(entry, dict):
        raise CalibrationError(f"{source}: {cam} is not a mapping{at()}")
    required = ("intrinsics", "distortion_coeffs", "resolution")
    for key in required:
        if key not in entry:
            raise CalibrationError(f"{source}: missing key {cam}/{key}{at()}")
    model = entry.get("distortion_model", "equidistant")
    camera_model = entry.get("camera_model", "pinhole")
    if camera_model != "pinhole":  # (Kalibr's omni, ds, eucm: other intrinsics, another projection)
        raise CalibrationError(f"{source}: {cam}: camera_model {camera_model!r} is not supported (only 'pinhole', "
                               f"intrinsics [fx, fy, cx, cy]){at('camera_model')}")
    known = {"intrinsics", "distortion_coeffs", "distortion_model", "resolution", "rectification_matrix",
             "projection_matrix", "T_cn_cnm1"}
    try:
        return CameraCalibration(
            intrinsics=entry["intrinsics"],  # (as read: tuple() of 5 was "'int' object is not iterable", naming
            distortion_model=model,  # no key, and of a string its characters)
            distortion_coeffs=entry["distortion_coeffs"],
            resolution=entry["resolution"],
            rectification_matrix=entry.get("rectification_matrix"),
            projection_matrix=entry.get("projection_matrix"),
            T_cn_cnm1=entry.get("T_cn_cnm1"),
            extras={k: v for k, v in entry.items() if k not in known},
        )
    except (CalibrationError, TypeError, ValueError) as exc:  # (CameraCalibration's errors start with the key)
        key = re.match(r"(\w+):", str(exc))
        raise CalibrationError(f"{source}: {cam}: {exc}{at(key and key.group(1))}") from exc


def find_camchain(calib) -> Path:
    """The camchain YAML of ``calib``: the file itself (of any name), or the one ``camchain*.yaml`` (else ``*.yaml``
    but Kalibr's IMU noise files, ``imu*.yaml``) of a folder (as the simulator's ``NAME_calib/``), else the folder's
    ``calib.txt`` (an Event Camera Dataset sequence's, :func:`read_calib_txt`). Raises
    :class:`CalibrationError` (a ValueError) naming the path; for a folder holding several (Kalibr's
    ``camchain-<bag>.yaml`` and ``camchain-imucam-<bag>.yaml``), or only ``.yml`` files (Kalibr writes ``.yaml``;
    the folder search takes no other suffix, as ``cmax info`` does not), naming them: the file itself is then
    to be given."""
    path = Path(calib)
    if path.is_dir():
        found = sorted(path.glob("camchain*.yaml")) or sorted(p for p in path.glob("*.yaml")
                                                              if not p.name.startswith("imu"))
        if not found and (path / "calib.txt").is_file():  # (an Event Camera Dataset sequence folder)
            return path / "calib.txt"
        if len(found) > 1:  # (it said "found 2", naming neither)
            raise CalibrationError(f"{path}: expected one camchain*.yaml in the calibration folder, found "
                                   f"{len(found)}: {', '.join(p.name for p in found)}; give the one to use, the "
                                   f"yaml file itself (as {found[0]})")
        if not found:
            yml = sorted(p.name for p in path.glob("*.yml") if not p.name.startswith("imu"))
            also = (f" (it holds {', '.join(yml)}: give the file itself, or name it .yaml as Kalibr does)"
                    if yml else "")
            raise CalibrationError(f"{path}: expected one camchain*.yaml in the calibration folder, found 0{also}")
        return found[0]
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file or folder")
    return path


def _camchain_mapping(yaml_path, cams) -> tuple[Path, dict]:
    """(path, the parsed top-level mapping) of a camchain YAML holding the cameras ``cams``."""
    return _camchain_lines(yaml_path, cams)[:2]


def _camchain_lines(yaml_path, cams) -> tuple[Path, dict, dict]:
    """:func:`_camchain_mapping`'s (path, mapping) and the line of each key (:func:`_parse_yaml`'s)."""
    path = Path(yaml_path)
    if path.exists() and not path.is_file():  # (a folder, a named pipe: it was "not found")
        raise CalibrationError(f"{path}: not a regular file (a camchain yaml is one)")
    if not path.is_file():
        raise CalibrationError(f"{path}: camchain file not found")
    try:  # (UTF-8, as YAML is, whatever the locale; a byte-order mark, which some Windows editors write, skipped)
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not a text (YAML) file ({exc})") from exc
    data, key_lines = _parse_yaml(text, str(path))
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: top level is not a mapping")
    for cam in cams:
        if cam not in data:
            raise CalibrationError(f"{path}: missing key {cam}")
    return path, data, key_lines


def read_camera(yaml_path, cam: str = "cam0") -> CameraCalibration:
    """One camera (``cam0`` = left, ``cam1`` = right) of a camchain YAML, as :func:`read_camchain` reads it;
    the other camera need not be there (a monocular calibration)."""
    path, data, key_lines = _camchain_lines(yaml_path, (cam,))
    return _camera_from_yaml(data[cam], cam, str(path), key_lines)


def is_calib_txt(path) -> bool:
    """Whether ``path`` is named as the Event Camera Dataset's one-line calibration (``*.txt``), which
    :func:`read_calib_txt` reads."""
    return str(path).lower().endswith(".txt")


def read_calib_txt(path, sensor_size) -> CameraCalibration:
    """The Event Camera Dataset's ``calib.txt`` (Mueggler et al. 2017): one line ``fx fy cx cy k1 k2 p1 p2 k3``,
    the pinhole intrinsics and OpenCV's radial-tangential distortion, here the ``radtan`` model's 5 coefficients
    (4 numbers: no distortion; 8: Kalibr's 4 coefficients). The file holds no resolution: ``sensor_size`` (H, W),
    the events'. It holds no rectification either (one camera): a solve completes it as
    :meth:`CameraCalibration.with_monocular_rectification` says. Errors name the file."""
    path = Path(path)
    # (the text readers' own: a UTF-8 byte-order mark skipped, as in the dataset's events.txt; a path that is no
    # regular file refused, where reading a named pipe waited for a writer for ever)
    tokens = [t for _, values, _ in token_lines(path, CalibrationError) for t in values]
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise CalibrationError(f"{path}: a calib.txt holds numbers only ('fx fy cx cy k1 k2 p1 p2 k3'), got "
                               f"{' '.join(tokens)[:80]!r}") from None
    if len(values) not in (4, 8, 9):
        raise CalibrationError(f"{path}: a calib.txt holds 'fx fy cx cy k1 k2 p1 p2 k3' (9 numbers; 4 without "
                               f"distortion, 8 without k3), got {len(values)}")
    size = _whole_size(sensor_size)
    if size is None:
        raise CalibrationError(f"{path}: a calib.txt holds no resolution: give the sensor size (H, W), got "
                               f"{sensor_size!r}")
    try:
        return CameraCalibration(intrinsics=tuple(values[:4]), distortion_model="radtan" if len(values) > 4 else "none",
                                 distortion_coeffs=values[4:], resolution=(size[1], size[0]),
                                 rectification_matrix=None, projection_matrix=None)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def read_camchain(yaml_path) -> StereoCalibration:
    """Read a Kalibr camchain YAML (``camchain-imucam-<scene>.yaml``): cam0 = left, cam1 = right.

    Per camera: camera_model (pinhole, the default), intrinsics [fx, fy, cx, cy], distortion_model (equidistant,
    the default, radtan or none: :data:`DISTORTION_MODELS`), distortion_coeffs,
    resolution [W, H], rectification_matrix (3x3), projection_matrix (3x4), T_cn_cnm1 (4x4, cam1).
    Other keys (T_cam_imu, rostopic, ...) are kept in ``CameraCalibration.extras``. A ``T_cn_cnm1`` that
    disagrees with the rectification (:func:`extrinsics_mismatch`) gives a :class:`CalibrationWarning`.
    """
    path, data, key_lines = _camchain_lines(yaml_path, ("cam0", "cam1"))
    left = _camera_from_yaml(data["cam0"], "cam0", str(path), key_lines)
    right = _camera_from_yaml(data["cam1"], "cam1", str(path), key_lines)
    if left.resolution != right.resolution:
        raise CalibrationError(f"{path}: mismatched resolution cam0 {left.resolution} vs cam1 "
                               f"{right.resolution}")
    stereo = StereoCalibration(left, right)
    problem = extrinsics_mismatch(stereo)
    if problem:
        warnings.warn(f"{path}: {problem}", CalibrationWarning, stacklevel=2)
    return stereo


def _fmt(v) -> str:
    """A number as YAML 1.1 and 1.2 readers both take it as one: the shortest round-trip digits, the mantissa
    with a point (``1e-05``, without one, is a string to PyYAML's YAML 1.1 float rule), ``.inf`` / ``.nan``."""
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    f = float(v)
    if not np.isfinite(f):
        return ".nan" if np.isnan(f) else (".inf" if f > 0 else "-.inf")
    text = repr(f)
    mantissa, e, exponent = text.partition("e")
    return (mantissa if "." in mantissa else mantissa + ".0") + e + exponent


def _plain(v):
    """``v`` with numpy arrays and scalars as Python lists and scalars (what the parser reads back): str() of an
    array was written as a string ('[1. 0.]', or a line break for a 2-D one), of an np.bool_ as the string 'True'."""
    if isinstance(v, (np.ndarray, np.generic)):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


#: The strings :func:`write_camchain` writes as they are (plain; every other it single-quotes): ones that every YAML
#: reader reads as that string (no indicator, comment, number, date or ``: `` in them), as ``pinhole`` and
#: ``/davis/left/events``
_PLAIN_STRING = re.compile(r"[A-Za-z_/][A-Za-z0-9_./-]*( [A-Za-z0-9_./-]+)*")


def _yaml_printable(c: str) -> bool:
    """Whether a YAML file may hold ``c`` as it is, in a single-quoted string: a tab or a printable character, no
    line break (YAML's printable set, less NEL and the line and paragraph separators)."""
    code = ord(c)
    return (c == "\t" or 0x20 <= code <= 0x7E or (0xA0 <= code <= 0xD7FF and c not in "\u2028\u2029")
            or 0xE000 <= code <= 0xFFFD or 0x10000 <= code <= 0x10FFFF)


def _yaml_scalar(v) -> str:
    v = _plain(v)
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return _fmt(v)
    if isinstance(v, list):
        return "[" + ", ".join(_yaml_scalar(x) for x in v) + "]"
    if not isinstance(v, str):  # (str() of a dict, a set, a Path ... was written, and read back, as a string)
        raise CalibrationError(f"cannot write a {type(v).__name__} ({v!r}): a camchain holds numbers, strings, "
                               "booleans, null and lists of them")
    text = v
    # (a line break, written, split the line: a camchain read_camchain refuses)
    if any(c in text for c in "\n\r\x85\u2028\u2029"):
        raise CalibrationError(f"cannot write the string {text!r} (it holds a line break)")
    odd = next((c for c in text if not _yaml_printable(c)), None)
    if odd is not None:  # (a YAML reader refuses the file; str.splitlines() split the line at \x0c, \x1c ...)
        raise CalibrationError(f"cannot write the string {text!r} (it holds {odd!r}, a character a YAML file "
                               "cannot hold as it is)")
    if (_PLAIN_STRING.fullmatch(text) and _scalar(text) == text
            and text.lower() not in ("yes", "no", "on", "off", "y", "n")):  # (YAML 1.1's booleans: PyYAML's too)
        return text
    # single-quoted: '' a quote, every other character itself, backslashes too (double quotes wrote them as they
    # were, which a YAML reader takes as escapes: "a\tb" a tab, "C:\d" refused)
    return "'" + text.replace("'", "''") + "'"


#: The keys :func:`write_camchain` writes an ``extras`` key as it is (read back as itself), and those it writes
#: from the camera's own fields
_EXTRAS_KEY = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_./ -]*[A-Za-z0-9_./-])?")
_WRITTEN_KEYS = frozenset({"T_cn_cnm1", "distortion_coeffs", "distortion_model", "intrinsics",
                           "rectification_matrix", "projection_matrix", "resolution"})


def _yaml_camera(cam: CameraCalibration) -> list[str]:
    out = []

    def matrix(name, m):
        out.append(f"  {name}:")
        for row in np.asarray(m):
            out.append("  - [" + ", ".join(_fmt(v) for v in row) + "]")

    if cam.T_cn_cnm1 is not None:
        matrix("T_cn_cnm1", cam.T_cn_cnm1)
    extras = dict(cam.extras)
    out.append(f"  camera_model: {_yaml_scalar(extras.pop('camera_model', 'pinhole'))}")
    for key, value in extras.items():
        if not isinstance(key, str) or not _EXTRAS_KEY.fullmatch(key) or key in _WRITTEN_KEYS:
            # (written as it was, 'a: b' read back as key 'a', '#a' as a comment, ' a' as bad indentation, and
            # 'intrinsics' as a duplicate key)
            raise CalibrationError(f"extras[{key!r}]: cannot be written as a camchain key (letters, digits, "
                                   f"'_' '.' '-' '/' and inner spaces, starting with a letter, digit or '_'; none of "
                                   f"{', '.join(sorted(_WRITTEN_KEYS))})")
        value = _plain(value)
        if isinstance(value, dict):
            raise CalibrationError(f"extras[{key!r}]: nested mappings cannot be written")
        try:
            if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
                out.append(f"  {key}:")
                for row in value:
                    out.append("  - " + _yaml_scalar(row))
            else:
                out.append(f"  {key}: {_yaml_scalar(value)}")
        except CalibrationError as exc:
            raise CalibrationError(f"extras[{key!r}]: {exc}") from None
    out.append("  distortion_coeffs: [" + ", ".join(_fmt(v) for v in cam.distortion_coeffs) + "]")
    out.append(f"  distortion_model: {cam.distortion_model}")
    out.append("  intrinsics: [" + ", ".join(_fmt(v) for v in cam.intrinsics) + "]")
    if cam.rectification_matrix is not None:
        matrix("rectification_matrix", cam.rectification_matrix)
    if cam.projection_matrix is not None:
        matrix("projection_matrix", cam.projection_matrix)
    out.append(f"  resolution: [{cam.resolution[0]}, {cam.resolution[1]}]")
    return out


def write_camchain(yaml_path, stereo: StereoCalibration) -> Path:
    """Write ``stereo`` as a Kalibr camchain YAML (cam0 = left, cam1 = right), atomically.

    Floats are written with ``repr`` so that :func:`read_camchain` returns the same values exactly;
    ``extras`` (T_cam_imu, rostopic, ...) are written back too (scalars, lists, lists of rows); a string plain
    where every YAML reader reads it as itself (``pinhole``, ``/davis/left/events``), else single-quoted (``''`` for
    a quote), one holding a line break or another character a YAML file cannot hold (a control character) refused.
    """
    path = Path(yaml_path)
    lines = ["cam0:"] + _yaml_camera(stereo.left) + ["cam1:"] + _yaml_camera(stereo.right)
    _write_text_atomic(path, lambda f: f.write("\n".join(lines) + "\n"))
    return path
