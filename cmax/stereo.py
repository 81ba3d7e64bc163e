"""Stereo egomotion: the monocular rigid solve of the left window, made metric by the right window.

The monocular solve (:class:`cmax.egomotion.EgomotionSolver`) gives ``w``, the direction of ``v``
(|v| = 1 m/s by convention), the inverse depth ``rho_1`` for that speed and the window's dense flow.
In a rectified pair with baseline ``b`` (the right camera at +b along x) a left pixel (x, y) at
inverse depth ``rho`` (1/m) is seen by the right camera at ``(x - (cx_l - cx_r) - d, y)`` with the
disparity ``d = fx b rho``. Two ways to make depth and speed metric (``depth_method``):

``"matching"`` (the default): the left and the right events are warped by the window's flow to its
start (the right events by the flow at their own pixel: the same rigid motion seen from 10 cm away;
the small ``w x b`` and disparity terms of the right flow are neglected), splatted per polarity
(:func:`cmax.loss_kernels.splat`) and blurred by ``blur_px``; the two sharp images are matched
(:func:`cmax.stereo_matching.match_disparity`: windowed NCC over 15 x 23 px, shiftable windows of 1 x 11
px (along the row: a road's disparity changes down the image) and 17 x 17 px that must agree, sub-pixel
parabola, left-right consistency check). Matched pixels give
``rho = d / (fx b)``; the others take, along their row, the farther of the nearest matches on either
side (``depth_fill="background"``; rows without a match: the nearest match).
The depth does not depend on the monocular depth at all (whose shape follows the monocular
direction's error). With the depth known, the rigid flow ``Bu w + rho Au v`` is linear in ``(w, v)``:
starting from the monocular ``w`` and ``v = speed v_1`` (speed: the median over the matched event
pixels of ``rho_1 / rho``), L-BFGS-B on the timestamp loss refines the six parameters
(``refine_motion``), which makes ``v`` metric and corrects the monocular direction; the dense flow is
then the rigid flow of the refined motion and the matched depth. The monocular direction can lie in
another basin of this loss, so the refinement also starts from a **direction search**: 64 directions
(:func:`cmax.rigid_fit.sphere_directions`) at median translational flows of 0.5, 1.5 and 4 px per window,
with the refined start's rotation and with none, are scored on 7,500 events; the three best whose
translations lie more than 20 deg apart are refined like the start, and the lowest minimum wins
(measured below; ``refine_search_keep = 0`` turns it off). The refinement is kept where its
timestamp loss is at most ``refine_max_loss_increase`` (1 %) above the monocular solution's (which has
a free depth per patch, so it is usually a little lower): where the disparities are sub-pixel the
matched depth is too coarse for the flow (the half-scale drive of issue 7, 173 x 130 px, median
disparity 0.75 px: flow AEE 0.71 px monocular, 1.78 px with every refinement kept, 0.80 px with the
1 % test, 1.25 px with 3 %). Flagged ``stereo_ambiguous`` when
fewer than ``min_matched_fraction`` of the left event pixels are matched or their median correlation
is below ``min_median_ncc``.

``"scale"`` (before 2026-12-13): ``k`` (m/s) is found by maximising the normalised
cross-correlation of the two motion-compensated images at the middle of the window, the left one
shifted by the disparity ``fx b rho_1 / k``; candidates ``k`` lie on a geometric grid, the best
refined by a parabola in ``log k``. Then ``v = k v_1`` and ``inverse_depth = rho_1 / k``; each
``patch_px`` patch scales its inverse depth by the factor (0.4 to 2.5) whose disparity correlates the
two images best on that patch, interpolated bilinearly between patch centres; the speed becomes the
event-weighted median over the refined patches of ``k / factor``. Flagged ``stereo_ambiguous`` when
the correlation peak is at the edge of the speed grid or not above the zero-disparity correlation.

Measured on the simulator's stereo sequences (``python benchmarks/stereo_depth.py``, 2 s of
``indoor_flying`` and ``outdoor_driving``, seeds 1 / 2, 16 windows each). With the row-wise windows
(2026-12-14) and ``--min-window-events 15000``: depth error at 10 m indoor dt = 4 0.379 / 0.355 m,
indoor dt = 1 0.378 / 0.366 m, driving dt = 1 0.515 / 0.657 m, every case under 10 % of its mean depth,
as are the six of held-out seeds 3 / 4 (``benchmarks/README.md``). Before them, with the 23 x 23 px
window and square shifts (``MATCH_WINDOWS["square"]``), and with the left-right check,
the two shift windows and the background fill (the defaults then; ``benchmarks/README.md``): depth error
at 10 m indoor dt = 4 0.380 / 0.361 m, indoor dt = 1 0.571 / 0.366 m, driving dt = 1 0.653 / 0.820 m;
ARPE 22.9 / 5.1, 69.6 / 17.4, 10.1 / 11.3 deg. Before them, ``"scale"`` -> ``"matching"``:
mean depth error at 10 m indoor dt = 4 3.36 -> 0.40 m / 2.03 -> 0.43 m (single windows of the old
method were 38 and 19 m off), indoor dt = 1 0.91 -> 0.55 m / 1.74 -> 0.40 m, driving dt = 1 1.10 ->
0.65 m / 1.91 -> 0.89 m (mean GT depths 3.9-4.1 m indoors, 6.7 m driving); ARPE (the refined motion)
50.3 -> 21.7 / 15.2 -> 5.4 deg, 76.2 -> 71.0 / 37.5 -> 20.9 deg, 19.6 -> 9.6 / 30.4 -> 19.9 deg; ARRE
1.3-3.2x lower (indoor dt = 4: 0.0040 -> 0.0016 / 0.0042 -> 0.0013 rad). Without the 1 % test the two
changed cases were 64.6 and 16.2 deg. The refinement on 30,000 events rather than 15,000: driving ARPE
16.2 -> 9.6 / 23.0 -> 16.2 deg (all events of an indoor dt = 4 window, about 50,000: 21.7 -> 20.0 deg).

The direction search (2026-12-13, 22:00 UTC; the same cases, every window ``cmax evaluate --all-windows``
scores), ARPE / ARRE / flow AEE without -> with it: indoor dt = 4 22.9 -> 20.5 deg / 0.0021 -> 0.0016
rad / 0.248 -> 0.231 px (seed 1) and 5.05 -> 4.41 deg / 0.0015 -> 0.0014 / 0.538 -> 0.526 (seed 2);
indoor dt = 1 62.4 -> 45.6 / 0.0039 -> 0.0033 / 0.538 -> 0.436 and 17.4 -> 18.5 / 0.0012 -> 0.0013 /
0.238 -> 0.247; driving dt = 1 10.1 -> 5.0 / 0.0046 -> 0.0023 / 0.827 -> 0.668 and 11.4 -> 5.1 / 0.0045
-> 0.0016 / 0.845 -> 0.557 (mean ARPE of the six 21.5 -> 16.5 deg; the depth is the same). On issue 7's
held-out half-scale drive (s23, dt = 1): ARPE 34.9 -> 14.7 deg, ARRE 0.0221 -> 0.0067 rad, AEE 0.723
-> 0.578 px. Tried: the search starts with the refined rotation only (mean ARPE 19.0 deg; driving 5.8
/ 8.8 deg); the three best refined on the 7,500 events first and only the best of them refined in full
(20.2 deg). It costs about 0.2-0.7 s per window on 2 cores (a window of 22,000 events: 1.0-1.2 s
without, 1.4-1.8 s with).

The right window in the refinement (2026-12-13, 23:45 UTC; ``refine_right_weight``, default 1): the
right camera, at ``B = (b, 0, 0)`` in the left one's frame, moves with ``w`` and ``v + w x B``, so with
its view of the matched depth (:meth:`StereoEgomotionSolver.right_inverse_depth`) its flow is linear in
the same six parameters (:func:`rigid_linear_bases`), and its timestamp loss is added to the left
one's: both windows are solved jointly. The direction search scores the left window alone; the 1 % test
compares the left window's loss. Same cases, ARPE left only -> both windows: indoor dt = 4 20.5 -> 17.9
/ 4.41 -> 5.17 deg, indoor dt = 1 45.6 -> 39.2 / 18.5 -> 14.6, driving dt = 1 5.0 -> 3.1 / 5.1 -> 4.9
(mean of the six 16.5 -> 14.2 deg; ARRE driving 0.0023 -> 0.0015 / 0.0016 -> 0.0014 rad, indoor dt = 1
seed 2 0.0013 -> 0.0010, the others within 0.0001; flow AEE lower in five, driving 0.668 -> 0.609 /
0.557 -> 0.526 px); s23: 14.7 -> 12.5 deg, AEE 0.578 -> 0.520 px; s24 13.9 deg either way. About
0.5 s more per window (indoor dt = 4, seed 1: 1.75 -> 2.22 s, alternating runs alone on 2 cores), and
about 1.2 s on the demo's 60,000-85,000-event driving dt = 4 windows (2.63 -> 3.88 s, median): each
refinement evaluation costs two windows. A cheaper variant, left-only refinements and one joint polish of
the best, gave most of the gain (mean ARPE 14.7 deg, 3.16 s there; ``benchmarks/README.md``).
With the GT depth and the GT start (``benchmarks/pose_loss_floor.py --right-weight 1``) the loss's own
minimum barely moves (indoor dt = 4, seed 2: 3.60 -> 3.51 deg; s23 4.03 -> 3.89 deg): twice the events
do not lower that floor, so it is a bias of the objective, not noise.

Flags (the monocular result is returned, scale unknown, depth stored as relative): ``no_right_events``
(fewer than ``min_events`` right events), ``stereo_ambiguous`` (above); and the monocular flags.
Stereo matching needs no motion: a window the monocular solve calls ``no_motion`` (with
``"matching"`` and ``static_depth``, the default) matches its unwarped left and right events and is
returned as :data:`NO_MOTION_DEPTH`, velocities zero (the angular one a ``rotation_source``'s rate, with one)
and metric depth (it stays ``no_motion`` where the
match is not convincing or the right window is empty). With ``refine_motion`` the motion is first
refined on that depth from rest; where it lowers the loss by the monocular ``min_improvement`` (2 %) the
window is ``ok`` with that motion. On the half-scale drive s23 two of its three ``no_motion`` windows
(2,900-4,300 events, the car moving 0.25 m in each) became ``ok`` (ARPE over 95 windows 12.41 deg against
12.48 over 93; the chained trajectory's end 1.40 m from the GT's instead of 1.74 m); on the barely
moving indoor dt = 1 windows of seed 1, none of 14.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import replace

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.optimize import minimize

from ._arrays import flag
from .camera import CameraError, PinholeCamera
from .egomotion import EgomotionConfig, EgomotionResult, EgomotionSolver
from .events import Events, EventsError, _time_bound, check_events, check_window, without_hot_pixels
from .loss_kernels import sample, splat
from .motion_models import rotation_basis, translation_basis
from .patch_flow import _blas_controller
from .patch_model import PatchGrid
from .rigid_fit import sphere_directions
from .stereo_matching import _radii, _shift_sizes, fill_background, fill_nearest, match_disparity

__all__ = ["DEPTH_FILLS", "DEPTH_METHODS", "DEPTH_SAMPLINGS", "DEFAULT_SPEEDS_M_PER_S", "MATCH_WINDOWS",
           "NO_MOTION_DEPTH", "StereoEgomotionSolver", "rigid_linear_bases"]

#: The ways to make the monocular solve metric (see the module docstring).
DEPTH_METHODS = ("matching", "scale")

#: How ``"matching"`` fills the pixels without a match: along the row from the farther side, or from the
#: nearest match in any direction.
DEPTH_FILLS = ("background", "nearest")

#: Where the motion refinement reads each event's inverse depth off the matched map
#: (``StereoEgomotionSolver(refine_depth_sampling=...)``, ``cmax solve --stereo-depth-sampling``).
DEPTH_SAMPLINGS = ("pixel", "reference")

#: The status of a window the monocular solve calls ``no_motion`` (velocities zero; with a gyro, its
#: rotation) whose metric depth comes from matching its unwarped left and right events (``static_depth``):
#: ``cmax evaluate`` scores its depth, not its flow or motion.
NO_MOTION_DEPTH = "no_motion_depth"

#: Candidate camera speeds of the scale search: 1 cm/s to 30 m/s, 97 steps (about 8.7 % apart).
DEFAULT_SPEEDS_M_PER_S = np.geomspace(0.01, 30.0, 97)


#: bounds of :class:`StereoEgomotionSolver`'s counts, each with its reason (sphere_directions(10**9) allocated
#: until the process was killed; the others were truncated, 4.5 px to 4, or took True as 1)
_COUNT_BOUNDS = {
    "patch_px": (4, 65536, "pixels: at least 4, at most wider than any sensor"),
    "refine_max_events": (1, 10 ** 12, "events: more than any window holds"),
    "refine_max_iter": (1, 100000, "L-BFGS-B iterations; the default is 60"),
    "refine_search_directions": (1, 100000, "directions of the search; the default is 64"),
    "refine_search_keep": (0, 100000, "starts refined (0: no search); the default is 3"),
    "refine_search_events": (1, 10 ** 12, "events: more than any window holds"),
}


def _whole(name: str, value) -> int:
    """``value`` of the count ``name`` (:data:`_COUNT_BOUNDS`) as an int: a ValueError naming it unless a whole
    number (not a bool, a float or a string: ``int()`` truncated 4.5 to 4 and took True as 1) within its bounds."""
    low, high, why = _COUNT_BOUNDS[name]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or not low <= value <= high:
        raise ValueError(f"{name} must be a whole number in [{low}, {high}] ({why}), got {value!r}")
    return int(value)


def _real(name: str, value) -> float:
    """``value`` of the setting ``name`` as a float: a ValueError naming it unless a real number (True was 1)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    return float(value)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors (deg; 180 where either is zero)."""
    den = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(float(a @ b) / den, -1.0, 1.0)))) if den > 0 else 180.0


def _warp_to(x, y, tau, duration: float, flow: np.ndarray, tau_ref: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions at the normalised time ``tau_ref`` of events at pixels ``(x, y)``, normalised times ``tau``,
    moved by ``flow`` (px/s, (2, H, W)) taken at their own pixel over a window of ``duration`` seconds."""
    dt = (tau_ref - tau) * duration
    return x + dt * sample(flow[0], x, y), y + dt * sample(flow[1], x, y)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def rigid_linear_bases(camera: PinholeCamera, x, y, rho, baseline_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(Wu, Wv)``, each (N, 6): the rigid flow of the pixels ``(x, y)`` of ``camera`` at inverse depth ``rho``
    (N,), linear in the left camera's motion ``theta = (w, v)``: ``u = Wu @ theta``. ``camera`` sits at
    ``B = (baseline_m, 0, 0)`` in the left camera's frame with its axes (a rectified pair; 0: the left
    camera itself), so it moves with ``w`` and ``v + w x B``:
    ``u = Bu w + rho Au (v + C w)``, ``C w = w x B``."""
    rho = np.asarray(rho, dtype=np.float64).ravel()
    bu, bv = rotation_basis(camera, x, y)
    au, av = translation_basis(camera, x, y)
    if baseline_m:
        b = float(baseline_m)
        coupling = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, b], [0.0, -b, 0.0]])  # C w = w x (b, 0, 0)
        bu, bv = bu + rho[:, None] * (au @ coupling), bv + rho[:, None] * (av @ coupling)
    return np.hstack([bu, rho[:, None] * au]), np.hstack([bv, rho[:, None] * av])


#: Named matching windows (``cmax solve --stereo-match-window``): ``(match_radius, match_shift_window)``.
#: ``"rows"`` (the default since 2026-12-14): a 15 x 23 px window whose first shift runs along the row only;
#: ``"square"``: the 23 x 23 px window and square shifts of 11 and 17 px used before.
MATCH_WINDOWS = {"rows": ((7, 11), ((1, 11), 17)), "square": (11, (11, 17))}


class StereoEgomotionSolver:
    """Metric egomotion and depth of a left window with its right window.

    Args:
        left, right: rectified cameras of one size; ``right.baseline_m`` > 0 (from
            :meth:`PinholeCamera.from_calibration` of the right camera).
        right_source: the right camera's events: an :class:`~cmax.events.Events`, or anything with
            ``events_between_times(t0_s, t1_s)`` (``cmax.mvsec.MvsecData``); may be None when every call
            passes ``right_events``.
        config: the monocular solver's settings (default :class:`EgomotionConfig`).
        speeds_m_per_s: the candidate speeds (m/s; default :data:`DEFAULT_SPEEDS_M_PER_S`).
        blur_px: Gaussian blur of the compared images.
        patch_px: patches of the per-patch depth refinement (``"scale"``).
        depth_method: ``"matching"`` (default) or ``"scale"`` (module docstring).
        max_disparity_px, match_radius, match_shift_window, match_min_ncc, match_lr_tolerance_px: the
            matching's disparity range (px; default 48, at most the image width less one: 48 px is 0.47 m
            at 226 px x 10 cm, MVSEC), window radius (an int, or (rows, columns); default (7, 11), a
            15 x 23 px window), shiftable windows (ints for squares, (rows, columns) for rectangles; the
            first gives the disparity, and matches must agree within 1 px with the others'; default
            ((1, 11), 17): the first shifts along the row only, so that on a surface whose disparity
            changes down the image, a road, a pixel keeps its own row's disparity), matching threshold
            and left-right consistency tolerance (px; None: no check)
            (:func:`cmax.stereo_matching.match_disparity`); depth_fill: ``"background"`` (default:
            :func:`cmax.stereo_matching.fill_background`, then the nearest match for rows without one) or
            ``"nearest"`` (:func:`cmax.stereo_matching.fill_nearest` only), the pixels without a match;
            min_matched_fraction: the share of the left
            event pixels that must be matched, and min_median_ncc the median correlation over them
            (else ``stereo_ambiguous``). Measured: the demo's simulated stereo windows (dt = 4) match
            91-97 % of their event pixels at median correlations 0.95-0.99 (93-99.6 % before the
            left-right check and the second shift window); in the unit test a right window of another
            texture "matched" 33 % at a median of 0.59.
        refine_motion, refine_max_events, refine_max_iter, refine_max_loss_increase: (``"matching"``) with
            the matched metric depth held fixed, ``w`` and ``v`` are refined by L-BFGS-B on the timestamp
            loss (module docstring), on at most ``refine_max_events`` events (stride subsample) and
            ``refine_max_iter`` iterations; kept where the loss ends at most ``refine_max_loss_increase``
            (relative) above the monocular solution's.
        refine_search_directions, refine_search_flow_px, refine_search_keep, refine_search_events,
            refine_search_separation_deg: the direction search of the refinement (module docstring): the
            directions, the median translational flows (px per window) of each, how many of the best
            starts are refined (0: no search), on how many events the starts are scored, and how far
            apart (deg) the kept starts' translations must be.
        refine_right_weight: the weight of the right window's timestamp loss in the refinement (module
            docstring; 0: the left window only).
        refine_depth_sampling: where the refinement reads each event's inverse depth off the matched map
            (:data:`DEPTH_SAMPLINGS`): ``"pixel"`` (the default): at the event's own pixel; ``"reference"``:
            at the event's position at the map's time, where the matching's flow put it
            (:meth:`_event_inverse_depth`). The second is the consistent reading and lowers the loss's
            own floor (GT depth and motion, indoors: 3.81 -> 3.01 deg), but on the solver's 12 benchmark
            cases it was no better (mean ARPE 10.05 -> 11.95 deg on seeds 1-2, 14.18 -> 14.18 on seeds
            3-4; ``benchmarks/README.md``), so it is an option.
        static_depth: (``"matching"``) windows the monocular solve calls ``no_motion`` get the metric depth
            of their unwarped events, status :data:`NO_MOTION_DEPTH` (the velocities stay zero); False:
            they stay ``no_motion`` without depth.
    """

    method = "stereo-egomotion"

    def __init__(self, left: PinholeCamera, right: PinholeCamera, right_source=None,
                 config: EgomotionConfig | None = None, speeds_m_per_s=None, blur_px: float = 1.0,
                 patch_px: int = 32, depth_method: str = "matching", max_disparity_px: int | None = None,
                 match_radius=MATCH_WINDOWS["rows"][0], match_shift_window=MATCH_WINDOWS["rows"][1],
                 match_min_ncc: float = 0.5,
                 match_lr_tolerance_px: float | None = 1.0, depth_fill: str = "background",
                 min_matched_fraction: float = 0.2, min_median_ncc: float = 0.7, refine_motion: bool = True,
                 refine_max_events: int = 30000, refine_max_iter: int = 60,
                 refine_max_loss_increase: float = 0.01, refine_search_directions: int = 64,
                 refine_search_flow_px: tuple = (0.5, 1.5, 4.0), refine_search_keep: int = 3,
                 refine_search_events: int = 7500, refine_search_separation_deg: float = 20.0,
                 refine_right_weight: float = 1.0, static_depth: bool = True,
                 refine_depth_sampling: str = "pixel", rotation_source=None) -> None:
        config = EgomotionConfig() if config is None else config
        speeds_m_per_s = DEFAULT_SPEEDS_M_PER_S if speeds_m_per_s is None else speeds_m_per_s
        if left.sensor_size != right.sensor_size:
            raise CameraError(f"left and right cameras differ in size: {left.sensor_size} vs {right.sensor_size}")
        if not right.baseline_m > 0:
            raise CameraError(f"the right camera (cam1) needs a positive baseline (P[0][3] = -fx b < 0), got "
                              f"{right.baseline_m + 0.0:g} m; is it the left camera's calibration?")
        speeds = np.asarray(speeds_m_per_s, dtype=np.float64)
        if speeds.ndim != 1 or speeds.size < 3 or np.any(~(speeds > 0)) or np.any(np.diff(speeds) <= 0):
            raise ValueError("speeds_m_per_s must be >= 3 increasing positive speeds")
        self.left, self.right = left, right
        self.right_source = right_source
        self.config = config
        self.speeds = speeds
        self.blur_px = _real("blur_px", blur_px)
        if not (self.blur_px >= 0 and math.isfinite(self.blur_px)):  # (NaN turned the blur off without a word)
            raise ValueError(f"blur_px must be a finite number >= 0 of pixels, got {blur_px!r}")
        if self.blur_px > max(left.sensor_size):  # (1e9 asked scipy for a kernel of 8e9 taps: 60 GiB)
            raise ValueError(f"blur_px must be at most {max(left.sensor_size)} pixels (the image's larger side: a "
                             f"blur wider than the image leaves nothing to match), got {blur_px!r}")
        # a known rotation (cmax.gyro) holds w fixed in the monocular solve and in the motion refinement
        self.mono = EgomotionSolver(left, config, rotation_source=rotation_source)
        self.patch_px = _whole("patch_px", patch_px)
        self._grid = PatchGrid(left.sensor_size, float(self.patch_px), "bilinear")
        self.refine_factors = np.geomspace(0.4, 2.5, 33)
        self.refine_min_events = 50
        self.refine_min_ncc = 0.2
        if depth_method not in DEPTH_METHODS:
            raise ValueError(f"unknown depth_method {depth_method!r}; use one of {DEPTH_METHODS}")
        width = left.sensor_size[1]
        if max_disparity_px is None:
            max_disparity_px = min(48, width - 1)
        if (isinstance(max_disparity_px, bool) or not isinstance(max_disparity_px, numbers.Integral)
                or not 2 <= max_disparity_px < width):  # (5.7 was taken as 5)
            raise ValueError(f"max_disparity_px must be a whole number in [2, {width}) (the image width), got "
                             f"{max_disparity_px!r}")
        radius = _radii(match_radius)  # ValueError naming the radius
        shift = _shift_sizes(match_shift_window)  # ValueError naming shift_window
        for name, value in (("match_min_ncc", match_min_ncc), ("min_median_ncc", min_median_ncc),
                            ("min_matched_fraction", min_matched_fraction),
                            ("refine_max_loss_increase", refine_max_loss_increase),
                            ("refine_search_separation_deg", refine_search_separation_deg),
                            ("refine_right_weight", refine_right_weight),
                            *(() if match_lr_tolerance_px is None else (("match_lr_tolerance_px",
                                                                         match_lr_tolerance_px),))):
            _real(name, value)
        if not (-1.0 <= match_min_ncc <= 1.0 and -1.0 <= min_median_ncc <= 1.0 and 0.0 <= min_matched_fraction <= 1.0):
            raise ValueError("match_min_ncc and min_median_ncc must be in [-1, 1], min_matched_fraction in [0, 1]")
        self.depth_method = depth_method
        self.max_disparity_px = int(max_disparity_px)
        self.match_radius = radius  # (rows, columns)
        self.match_shift_window = shift  # ((rows, columns), ...)
        self.match_min_ncc = float(match_min_ncc)
        if match_lr_tolerance_px is not None and not match_lr_tolerance_px >= 0:
            raise ValueError(f"match_lr_tolerance_px must be >= 0 or None, got {match_lr_tolerance_px}")
        self.match_lr_tolerance_px = None if match_lr_tolerance_px is None else float(match_lr_tolerance_px)
        if depth_fill not in DEPTH_FILLS:
            raise ValueError(f"unknown depth_fill {depth_fill!r}; use one of {DEPTH_FILLS}")
        self.depth_fill = depth_fill
        self.min_matched_fraction = float(min_matched_fraction)
        self.min_median_ncc = float(min_median_ncc)
        self.refine_motion = flag("refine_motion", refine_motion, ValueError)
        self.refine_max_events = _whole("refine_max_events", refine_max_events)
        self.refine_max_iter = _whole("refine_max_iter", refine_max_iter)
        if not refine_max_loss_increase >= 0:
            raise ValueError(f"refine_max_loss_increase must be >= 0, got {refine_max_loss_increase}")
        self.refine_max_loss_increase = float(refine_max_loss_increase)
        flow_px = np.asarray(refine_search_flow_px, dtype=np.float64).ravel()
        keep = _whole("refine_search_keep", refine_search_keep)
        if keep > 0:  # (the search's counts: whole numbers, each within its bound, as the others)
            refine_search_directions = _whole("refine_search_directions", refine_search_directions)
            refine_search_events = _whole("refine_search_events", refine_search_events)
        if keep > 0 and (flow_px.size < 1 or not np.all(flow_px > 0) or not np.all(np.isfinite(flow_px))
                         or not 0 <= refine_search_separation_deg < 180):
            raise ValueError("the direction search needs refine_search_keep >= 0 (0: off) and, when on, "
                             "refine_search_directions >= 1, refine_search_events >= 1, finite positive "
                             "refine_search_flow_px and refine_search_separation_deg in [0, 180)")
        self.refine_search_keep = keep
        self.refine_search_events = int(refine_search_events)
        self.refine_search_flow_px = tuple(float(f) for f in flow_px)
        self.refine_search_separation_deg = float(refine_search_separation_deg)
        if not (refine_right_weight >= 0 and math.isfinite(refine_right_weight)):  # (inf: an inf loss)
            raise ValueError(f"refine_right_weight must be a finite number >= 0 (0: the left window only), got "
                             f"{refine_right_weight}")
        self.refine_right_weight = float(refine_right_weight)
        self.static_depth = flag("static_depth", static_depth, ValueError)
        if refine_depth_sampling not in DEPTH_SAMPLINGS:
            raise ValueError(f"unknown refine_depth_sampling {refine_depth_sampling!r}; use one of {DEPTH_SAMPLINGS}")
        self.refine_depth_sampling = refine_depth_sampling
        self._directions = (sphere_directions(int(refine_search_directions)) if self.refine_search_keep
                            else np.zeros((0, 3)))

    def settings(self) -> dict:
        """The stereo step's settings (plain values, for result-file attributes)."""
        out = {"depth_method": self.depth_method, "blur_px": self.blur_px}
        if self.depth_method == "matching":
            out.update(max_disparity_px=self.max_disparity_px, match_radius=list(self.match_radius),
                       match_shift_window=[list(k) for k in self.match_shift_window],
                       match_min_ncc=self.match_min_ncc,
                       match_lr_tolerance_px=("none" if self.match_lr_tolerance_px is None
                                              else self.match_lr_tolerance_px),
                       depth_fill=self.depth_fill,
                       min_matched_fraction=self.min_matched_fraction, min_median_ncc=self.min_median_ncc,
                       refine_motion=self.refine_motion, refine_max_events=self.refine_max_events,
                       refine_max_iter=self.refine_max_iter, refine_max_loss_increase=self.refine_max_loss_increase,
                       refine_search_directions=int(self._directions.shape[0]),
                       refine_search_flow_px=list(self.refine_search_flow_px),
                       refine_search_keep=self.refine_search_keep,
                       refine_search_events=self.refine_search_events,
                       refine_search_separation_deg=self.refine_search_separation_deg,
                       refine_right_weight=self.refine_right_weight, static_depth=self.static_depth)
            if self.refine_depth_sampling != "pixel":  # absent at the default: runs made before it resume
                out["refine_depth_sampling"] = self.refine_depth_sampling
        else:
            out.update(patch_px=self.patch_px, speeds_m_per_s=[float(self.speeds[0]), float(self.speeds[-1]),
                                                                 int(self.speeds.size)])
        return out

    def _right_events(self, t0_s: float, t1_s: float) -> Events:
        src = self.right_source
        if src is None:
            raise ValueError("no right_source and no right_events given")
        if isinstance(src, Events):
            return src.slice_time(t0_s, t1_s)
        return src.events_between_times(t0_s, t1_s)

    #: ``cmax.driver`` passes ``reference_t0_s`` (a window's own start when it is solved on a longer span).
    takes_reference_time = True

    @property
    def warm_chain(self) -> int:
        """The monocular solver's warm-start chain (``EgomotionConfig.warm_chain``; 0: off)."""
        return int(getattr(self.mono, "warm_chain", 0))

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None,
                 reference_t0_s: float | None = None, previous=None) -> EgomotionResult:
        """The driver's solver interface (``cmax.driver.run_windows``)."""
        if sensor_size is not None:
            self.left.check_sensor_size(sensor_size)
        return self.solve(events, t0_s, t1_s, reference_t0_s=reference_t0_s, previous=previous)

    def _patch_of(self, x, y) -> np.ndarray:
        return self._grid.patch_index(x, y)

    def _patch_sums(self, img: np.ndarray) -> np.ndarray:
        """Sums of an (H, W) image over the patches of ``patch_px`` (gh, gw) (zero padded)."""
        gh, gw = self._grid.grid_shape
        p = self.patch_px
        pad = np.zeros((gh * p, gw * p))
        pad[: img.shape[0], : img.shape[1]] = img
        return pad.reshape(gh, p, gw, p).sum(axis=(1, 3))

    def _refine(self, left_image, target: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Per-patch factor (gh, gw) on the inverse depth that maximises the patch's correlation of the
        shifted left image ``left_image(factor)`` with ``target`` (factors ``refine_factors``; patches with
        fewer than ``refine_min_events`` left events, or no correlation above ``refine_min_ncc``, keep 1)."""
        gh, gw = self._grid.grid_shape
        b = target.sum(axis=0)
        n = float(self.patch_px ** 2)
        sb, sbb = self._patch_sums(b), self._patch_sums(b * b)
        best = np.full((gh, gw), -np.inf)
        gamma = np.ones((gh, gw))
        for g in self.refine_factors:
            a = left_image(g).sum(axis=0)
            sa, saa, sab = self._patch_sums(a), self._patch_sums(a * a), self._patch_sums(a * b)
            den = np.sqrt(np.maximum(saa - sa * sa / n, 0) * np.maximum(sbb - sb * sb / n, 0))
            ncc = np.where(den > 0, (sab - sa * sb / n) / np.where(den > 0, den, 1.0), -1.0)
            better = ncc > best
            best = np.where(better, ncc, best)
            gamma = np.where(better, g, gamma)
        ok = (counts.reshape(gh, gw) >= self.refine_min_events) & (best >= self.refine_min_ncc)
        return np.where(ok, gamma, 1.0)

    def solve(self, events: Events, t0_s: float, t1_s: float, right_events: Events | None = None,
              reference_t0_s: float | None = None, previous=None) -> EgomotionResult:
        """Metric egomotion and depth of the window ``[t0_s, t1_s)`` (``events`` already sliced to it; the
        right window from ``right_events`` or the right source). The matched depth (``"matching"``; the
        ``"scale"`` method compares the images at the window's middle) is that of the scene at
        ``reference_t0_s`` (default ``t0_s``; in ``[t0_s, t1_s]``): ``cmax.driver`` passes a window's
        own start when it solves the window on a longer span (``--min-window-events``), so that the depth
        is that of the window's start, where ``cmax evaluate`` scores it. ``previous``: the previous window's
        result or record, for the monocular solve's warm start (``EgomotionConfig.warm_chain``; its
        ``warm_*`` extras are the monocular answer's, kept in this result's extras)."""
        start = time.perf_counter()
        # (float() read reference_t0_s "0.25", the text, as a time, and True as 1 s; the window's own bounds are
        # the monocular solve's check_window's)
        ref = float(t0_s) if reference_t0_s is None else _time_bound(reference_t0_s, "reference_t0_s")
        # (a given reference only: the window's own start always is one; an end before it was refused as a
        # "reference_t0_s None" the caller never passed, where the monocular solve flags it zero_duration)
        if reference_t0_s is not None and not float(t0_s) <= ref <= float(t1_s):
            raise ValueError(f"reference_t0_s {reference_t0_s!r} is outside the window [{t0_s!r}, {t1_s!r}]")
        if right_events is not None:  # (before the monocular solve: the matching would take them as given)
            self._check_right_window(right_events, t0_s, t1_s)
        # a window the stereo step flags keeps its monocular depth apart from the file's metric one
        warm = {} if previous is None else {"previous": previous}  # (a monocular solver without a warm start)
        mono = replace(self.mono.solve(events, t0_s, t1_s, **warm), relative_depth_key="relative_inverse_depth")
        static = mono.status == "no_motion" and self.depth_method == "matching" and self.static_depth
        if mono.status != "ok" and not static:
            return mono
        right = self._right_events(t0_s, t1_s) if right_events is None else right_events
        self.right.check_sensor_size(right.sensor_size)
        # (the stereo step's images and refinement, as the monocular solve, without hot pixels' events)
        events = without_hot_pixels(events, self.left.sensor_size[1], self.config.hot_pixel_factor)
        right = without_hot_pixels(right, self.right.sensor_size[1], self.config.hot_pixel_factor)
        if len(right) < max(1, self.config.min_events):
            return mono if static else replace(mono, status="no_right_events", seconds=time.perf_counter() - start)
        duration = float(t1_s) - float(t0_s)
        tau_ref = (ref - float(t0_s)) / duration if duration > 0 else 0.0
        flow = mono.flow_px_per_s.astype(np.float64)
        if static:
            return self._static(mono, events, right, float(t0_s), duration, start, tau_ref)
        if self.depth_method == "matching":
            return self._matching(mono, events, right, float(t0_s), duration, flow, start, tau_ref)
        return self._scale(mono, events, right, float(t0_s), duration, flow, start)

    def _check_right_window(self, right: Events, t0_s: float, t1_s: float) -> None:
        """:func:`cmax.events.check_window` of a caller's right window on the right camera: an Events, of its
        sensor size, with times inside ``[t0_s, t1_s)``; the EventsError names ``right_events``."""
        check_events(right, "right_events")
        self.right.check_sensor_size(right.sensor_size)
        try:
            check_window(right, t0_s, t1_s, self.right.sensor_size)
        except EventsError as exc:
            raise EventsError(f"right_events: {exc}") from None

    def _image(self, xw, yw, pol) -> np.ndarray:
        img = splat(xw, yw, self.left.sensor_size, pol, num_channels=2)
        return gaussian_filter(img, (0, self.blur_px, self.blur_px)) if self.blur_px > 0 else img

    @staticmethod
    def _warped(ev: Events, flow: np.ndarray, t0_s: float, duration: float, tau_ref: float):
        """Events warped to ``tau_ref`` (normalised window time) by ``flow`` (px/s) at their own pixel:
        (x', y', polarity channel, x, y)."""
        x = ev.x.astype(np.float64)
        y = ev.y.astype(np.float64)
        pol = (ev.p <= 0).astype(np.int64)
        return (*_warp_to(x, y, (ev.t - t0_s) / duration, duration, flow, tau_ref), pol, x, y)

    def _match_depth(self, events: Events, right: Events, t0_s: float, duration: float, flow: np.ndarray,
                     tau_ref: float = 0.0):
        """The matched metric depth of a window whose events ``flow`` (px/s, (2, H, W)) warps to the
        normalised time ``tau_ref`` (0: its start): ``(inverse_depth (H, W) 1/m, disparity (NaN: not
        matched), matched event pixels, extras)``, with ``inverse_depth`` None where the match is not
        convincing (``stereo_ambiguous``)."""
        h, w = self.left.sensor_size
        lx, ly, lpol, x0, y0 = self._warped(events, flow, t0_s, duration, tau_ref)
        rx, ry, rpol, _, _ = self._warped(right, flow, t0_s, duration, tau_ref)
        shift = self.left.cx - self.right.cx
        disparity, peak = match_disparity(self._image(lx - shift, ly, lpol), self._image(rx, ry, rpol),
                                          self.max_disparity_px, self.match_radius, self.match_shift_window,
                                          self.match_min_ncc, self.match_lr_tolerance_px)
        ix = np.clip(np.round(x0).astype(np.int64), 0, w - 1)
        iy = np.clip(np.round(y0).astype(np.int64), 0, h - 1)
        pixels = np.zeros((h, w), bool)
        pixels[iy, ix] = True
        matched = pixels & np.isfinite(disparity)
        fraction = float(matched.sum()) / max(1, int(pixels.sum()))
        extras = {"stereo_matched_fraction": np.float64(fraction),
                  "stereo_ncc": np.float64(np.median(peak[matched])) if matched.any() else np.float64(np.nan)}
        convincing = matched.any() and extras["stereo_ncc"] >= self.min_median_ncc
        if fraction < self.min_matched_fraction or not convincing:
            return None, disparity, matched, extras
        known = np.where(matched, disparity, np.nan)
        if self.depth_fill == "background":
            known = fill_background(known)
        return fill_nearest(known) / (self.left.fx * self.right.baseline_m), disparity, matched, extras

    def _static(self, mono: EgomotionResult, events: Events, right: Events, t0_s: float, duration: float,
                start: float, tau_ref: float = 0.0) -> EgomotionResult:
        """A window the monocular solve calls ``no_motion``: its unwarped left and right images are
        matched. With ``refine_motion`` the motion is then refined on that depth from rest (with the
        direction search and the right window); where it lowers the loss by the monocular solve's own
        ``min_improvement`` the window is ``ok`` after all (the monocular solve misses motion on sparse
        windows). Otherwise the velocities stay zero, status ``no_motion_depth`` (the metric depth is
        scored, the motion is not); the monocular ``no_motion`` when the match is not convincing."""
        inverse_depth, _, _, extras = self._match_depth(events, right, t0_s, duration,
                                                        np.zeros((2, *self.left.sensor_size)), tau_ref)
        if inverse_depth is None:
            return replace(mono, extras={**mono.extras, **extras})
        out = replace(mono, inverse_depth=inverse_depth.astype(np.float32), metric=True, status=NO_MOTION_DEPTH)
        if self.refine_motion:
            refined = self._refine_motion(events, t0_s, duration, inverse_depth, np.zeros(3), np.zeros(3),
                                          search=True, right=right)
            moved = refined is not None and refined[2] < mono.loss_before * (1.0 - self.config.min_improvement)
            extras["stereo_motion_refined"] = np.int64(moved)
            if moved:
                omega, vel, loss_after = refined
                out = replace(out, status="ok", angular_velocity_rad_per_s=omega, linear_velocity=vel,
                              loss_after=loss_after,
                              flow_px_per_s=self.mono._dense().flow(omega, vel, inverse_depth, dtype=np.float32))
        return replace(out, seconds=mono.seconds + time.perf_counter() - start, extras={**mono.extras, **extras})

    def _matching(self, mono: EgomotionResult, events: Events, right: Events, t0_s: float, duration: float,
                  flow: np.ndarray, start: float, tau_ref: float = 0.0) -> EgomotionResult:
        fb = self.left.fx * self.right.baseline_m
        inverse_depth, disparity, matched, extras = self._match_depth(events, right, t0_s, duration, flow, tau_ref)
        if inverse_depth is None:
            return replace(mono, status="stereo_ambiguous", seconds=time.perf_counter() - start,
                           extras={**mono.extras, **extras})
        rho1 = mono.inverse_depth.astype(np.float64)
        ratio = rho1[matched] / (disparity[matched] / fb)
        ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
        speed = float(np.median(ratio)) if ratio.size else float("nan")
        extras["stereo_speed_m_per_s"] = np.float64(speed)
        if not np.isfinite(speed):  # the monocular depth has no positive value where matched: keep |v| = 1
            return replace(mono, status="stereo_ambiguous", seconds=time.perf_counter() - start,
                           extras={**mono.extras, **extras})
        omega = mono.angular_velocity_rad_per_s
        vel = mono.linear_velocity * speed
        flow_out, loss_after = mono.flow_px_per_s, mono.loss_after
        if self.refine_motion:
            refined = self._refine_motion(events, t0_s, duration, inverse_depth, omega, vel, search=True, right=right,
                                          depth_flow=flow, tau_ref=tau_ref)
            if refined is not None and not refined[2] <= mono.loss_after * (1.0 + self.refine_max_loss_increase):
                refined = None  # the matched depth explains the events clearly worse than the monocular one
            if refined is not None:
                omega, vel, loss_after = refined
                flow_out = self.mono._dense().flow(omega, vel, inverse_depth, dtype=np.float32)
            extras["stereo_motion_refined"] = np.int64(refined is not None)
        return replace(mono, angular_velocity_rad_per_s=omega, linear_velocity=vel, flow_px_per_s=flow_out,
                       loss_after=loss_after, inverse_depth=inverse_depth.astype(np.float32), metric=True,
                       seconds=mono.seconds + time.perf_counter() - start, extras={**mono.extras, **extras})

    def refine_with_depth(self, events: Events, t0_s: float, t1_s: float, inverse_depth, omega, vel,
                          search: bool = False, right_events: Events | None = None, depth_flow=None,
                          tau_ref: float = 0.0):
        """The motion refinement on its own: ``(w [rad/s], v [m/s], loss_after)`` minimising the timestamp
        loss of the left window ``events`` over ``[t0_s, t1_s)`` with the metric ``inverse_depth`` (H, W; 1/m,
        0 = infinitely far) held fixed, from ``(omega, vel)`` (with ``search``, also from the direction
        search's starts, as the solver does); None where the start is already the lowest (or the solve
        fails). With ``right_events`` and ``refine_right_weight`` > 0 the right window's loss is added, at
        the right camera's view of ``inverse_depth`` (:meth:`right_inverse_depth`); ``loss_after`` is the
        left window's. From the GT depth and motion, without the search, it finds the loss's own minimum
        nearest the truth (``benchmarks/pose_loss_floor.py``). ``depth_flow`` (2, H, W; px/s) and ``tau_ref``
        (normalised window time): the map is the depth at ``tau_ref``, and with ``refine_depth_sampling``
        ``"reference"`` each event reads it where ``depth_flow`` puts the event then; None: at its own pixel."""
        rho = np.asarray(inverse_depth, dtype=np.float64)
        if rho.shape != tuple(self.left.sensor_size) or not np.all(np.isfinite(rho)):
            raise ValueError(f"inverse_depth must be finite and {tuple(self.left.sensor_size)}, got {rho.shape}")
        if right_events is not None:
            self.right.check_sensor_size(right_events.sensor_size)
        if depth_flow is not None:
            depth_flow = np.asarray(depth_flow, dtype=np.float64)
            if depth_flow.shape != (2, *rho.shape) or not np.all(np.isfinite(depth_flow)):
                raise ValueError(f"depth_flow must be finite and (2, {rho.shape[0]}, {rho.shape[1]}), got "
                                 f"{depth_flow.shape}")
        return self._refine_motion(events, float(t0_s), float(t1_s) - float(t0_s), rho, omega, vel, search,
                                   right_events, depth_flow, float(tau_ref))

    def refine_window(self, events: Events, t0_s: float, t1_s: float, inverse_depth, omega, vel,
                      reference_t0_s: float | None = None, depth_flow=None):
        """One window's motion refined again on its own timestamp loss (left and right windows, the right
        events read from ``right_source``), its matched ``inverse_depth`` (H, W; 1/m, the depth at
        ``reference_t0_s``, default ``t0_s``) held fixed, from ``(omega, vel)`` (rad/s, m/s), without the
        direction search: ``(w, v, loss_after, flow_px_per_s (2, H, W) float32)``, the loss scored as the
        solver's ``loss_after``; None where the start is already the lowest point found or the window cannot
        be refined (too few events in either camera). ``depth_flow``: as :meth:`refine_with_depth`'s (used
        with ``refine_depth_sampling="reference"``). :func:`cmax.velocity_smoothing.smooth_result_velocities`
        uses it to refine each window from its neighbours' mean velocity."""
        ref = float(t0_s) if reference_t0_s is None else float(reference_t0_s)
        duration = float(t1_s) - float(t0_s)
        if not duration > 0:  # (was said as "reference_t0_s None is outside the window")
            raise ValueError(f"refine_window: the window [{t0_s!r}, {t1_s!r}] must end after it starts")
        if not float(t0_s) <= ref <= float(t1_s):
            raise ValueError(f"reference_t0_s {reference_t0_s!r} is outside the window [{t0_s!r}, {t1_s!r}]")
        right = self._right_events(t0_s, t1_s)
        self.right.check_sensor_size(right.sensor_size)
        if len(right) < max(1, self.config.min_events):
            return None
        out = self.refine_with_depth(events, t0_s, t1_s, inverse_depth, omega, vel, right_events=right,
                                     depth_flow=depth_flow, tau_ref=(ref - float(t0_s)) / duration)
        if out is None:
            return None
        w, v, loss_after = out
        flow = self.mono._dense().flow(w, v, np.asarray(inverse_depth, np.float64), dtype=np.float32)
        return w, v, loss_after, flow

    def right_inverse_depth(self, inverse_depth: np.ndarray) -> np.ndarray:
        """The right camera's inverse depth (H, W; 1/m) of the left camera's dense ``inverse_depth``: each
        left pixel moved to its right pixel ``x - (cx_l - cx_r) - fx b rho`` (rounded; the nearest point
        wins where several land on one pixel), the pixels no left pixel reaches (occluded from the left,
        or outside its view) filled along the row from the farther side, then from the nearest."""
        rho = np.asarray(inverse_depth, dtype=np.float64)
        if rho.shape != tuple(self.left.sensor_size):
            raise ValueError(f"inverse_depth must be (H, W) = {tuple(self.left.sensor_size)}, the left camera's "
                             f"sensor size, got shape {rho.shape}")
        if not np.all(np.isfinite(rho)):
            raise ValueError(f"inverse_depth must be finite, got {int(np.sum(~np.isfinite(rho)))} NaN/inf value(s)")
        h, w = rho.shape
        disparity = rho * (self.left.fx * self.right.baseline_m)
        cols = np.rint(np.arange(w)[None, :] - (self.left.cx - self.right.cx) - disparity).astype(np.int64)
        rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
        inside = (cols >= 0) & (cols < w)
        out = np.full(h * w, -np.inf)
        np.maximum.at(out, rows[inside] * w + cols[inside], disparity[inside])
        out = np.where(np.isfinite(out), out, np.nan).reshape(h, w)
        if not np.isfinite(out).any():
            return np.zeros((h, w))
        return fill_nearest(fill_background(out)) / (self.left.fx * self.right.baseline_m)

    def _event_inverse_depth(self, rho_map: np.ndarray, x, y, tau, duration: float, depth_flow, tau_ref: float):
        """The inverse depth (N,) of the events at ``(x, y)`` (full-resolution pixels), normalised times
        ``tau``, off the map ``rho_map`` of the time ``tau_ref``. The matching splatted each event where the
        window's flow ``depth_flow`` (px/s) puts it at ``tau_ref``, so that pixel of the map holds its
        disparity; with ``refine_depth_sampling`` ``"reference"`` it is read there, else (or without
        ``depth_flow``) at the event's own pixel."""
        if depth_flow is None or self.refine_depth_sampling == "pixel":
            return sample(rho_map, x, y)
        return sample(rho_map, *_warp_to(x, y, tau, duration, depth_flow, tau_ref))

    def _rigid_objective(self, win, inverse_depth: np.ndarray, max_events: int, right_view=None, depth_flow=None,
                         tau_ref: float = 0.0):
        """``(fun, wu, wv, level)``: the timestamp loss of ``max_events`` events of ``win`` (stride subsample)
        as a function of ``theta = (w, v)`` per window with ``inverse_depth`` held fixed, and its gradient.

        With the depth known the rigid flow is linear in the six parameters, ``u = Bu w + rho Au v``
        (per-window units), so each evaluation is one fused kernel call
        (:meth:`cmax.loss_kernels.TimestampLoss.linear_field`), as the rotation solve's. ``right_view``
        (the right window, prepared, and its inverse depth): ``refine_right_weight`` times the right
        window's loss is added. The right camera, at ``B = (b, 0, 0)`` in the left camera's frame, moves
        with ``w`` and ``v + w x B``, so its flow is linear in ``theta`` too. ``wu``, ``wv`` and ``level``
        are the left window's. ``fun(theta, grad=False)`` gives the value alone (about 0.75 of the cost).
        ``depth_flow``, ``tau_ref``: where the events read their depth (:meth:`_event_inverse_depth`; the right
        events by the same flow, as the matching warped them)."""
        def terms(camera, win, rho_map, baseline_m):
            level, xs, ys = self.mono._level(win, None, 1.0, max_events)
            rho = self._event_inverse_depth(rho_map, xs, ys, level.tau, win.duration, depth_flow, tau_ref)
            wu, wv = rigid_linear_bases(camera, xs, ys, rho, baseline_m)
            return level, np.ascontiguousarray(wu * level.scale), np.ascontiguousarray(wv * level.scale)

        level, wu, wv = terms(self.left, win, inverse_depth, 0.0)
        idx = np.ascontiguousarray(np.broadcast_to(np.arange(6), wu.shape))
        if right_view is not None:
            rlevel, rwu, rwv = terms(self.right, right_view[0], right_view[1], self.right.baseline_m)
            ridx = np.ascontiguousarray(np.broadcast_to(np.arange(6), rwu.shape))
            weight = self.refine_right_weight

        def fun(theta, grad=True):
            # the loss and its gradient (grad False: the value alone, for the direction search's scores)
            left = level.loss.linear_field(level.x, level.y, level.tau, level.pol, idx, wu, idx, wv, theta, grad=grad)
            value, gradient = (left[0] / level.z, left[1] / level.z) if grad else (left / level.z, None)
            if right_view is not None:
                right = rlevel.loss.linear_field(rlevel.x, rlevel.y, rlevel.tau, rlevel.pol, ridx, rwu, ridx, rwv,
                                                 theta, grad=grad)
                value = value + weight * (right[0] if grad else right) / rlevel.z
                if grad:
                    gradient = gradient + (weight / rlevel.z) * right[1]
            return (value, gradient) if grad else value

        return fun, wu, wv, level

    def _search_starts(self, win, inverse_depth: np.ndarray, here: np.ndarray, lo: np.ndarray, depth_flow=None,
                       tau_ref: float = 0.0) -> list[np.ndarray]:
        """The direction search's starts (per-window ``theta``; module docstring): every direction of
        ``refine_search_directions`` at each flow of ``refine_search_flow_px`` (px per window, the median
        over the events), with the rotation of ``here`` and with none, scored on ``refine_search_events``
        events; the ``refine_search_keep`` best whose translations lie more than
        ``refine_search_separation_deg`` apart. The starts are scored on the left window alone (scoring the
        right one too gave the same accuracy at a third more time)."""
        fun, wu, wv, level = self._rigid_objective(win, inverse_depth, self.refine_search_events,
                                                   depth_flow=depth_flow, tau_ref=tau_ref)
        # px of translational flow per metre per window at the scored events, for every direction
        mag = np.hypot(wu[:, 3:] @ self._directions.T, wv[:, 3:] @ self._directions.T) / level.scale
        per_metre = np.median(mag, axis=0)
        rotations = ([here[:3], np.zeros(3)] if np.any(here[:3]) and self.mono.rotation_source is None
                     else [here[:3]])
        cands, scores = [], []
        for d, m in zip(self._directions, per_metre, strict=True):
            if not m > 0:
                continue
            for px in self.refine_search_flow_px:
                for w0 in rotations:
                    theta = np.clip(np.concatenate([w0, d * (px / m)]), lo, -lo)
                    cands.append(theta)
                    scores.append(fun(theta, grad=False))
        kept: list[np.ndarray] = []
        for j in np.argsort(scores, kind="stable"):
            if all(_angle_deg(cands[j][3:], k[3:]) > self.refine_search_separation_deg for k in kept):
                kept.append(cands[j])
            if len(kept) == self.refine_search_keep:
                break
        return kept

    def _refine_motion(self, events: Events, t0_s: float, duration: float, inverse_depth: np.ndarray, omega, vel,
                       search: bool = False, right: Events | None = None, depth_flow=None, tau_ref: float = 0.0):
        """(w [rad/s], v [m/s], loss_after) minimising the timestamp loss with ``inverse_depth`` (1/m, dense)
        held fixed, from ``(omega, vel)`` (and, with ``search``, from the direction search's best starts too:
        the lowest of the refined minima wins); None where the start is already the lowest or the solve fails.
        ``right``: the right window's events, whose loss is added at the right camera's view of the depth
        when ``refine_right_weight`` > 0 (:meth:`_rigid_objective`); ``loss_after`` is the left window's.
        ``depth_flow``, ``tau_ref``: where each event reads its depth (:meth:`_event_inverse_depth`). With a
        ``rotation_source`` (:mod:`cmax.gyro`) ``w`` is its rate for the window, held fixed, whatever ``omega``
        is (None where it has none)."""
        mono = self.mono
        win = mono._prepare(events, t0_s, t0_s + duration)
        if isinstance(win, str):
            return None
        # a known rotation (cmax.gyro) is the window's own, whatever start the caller gives: the static path
        # refines from rest, and a start's rotation may have been clipped or smoothed
        known = mono.known_rotation(t0_s, t0_s + duration)  # None without a rotation source
        if mono.rotation_source is not None and known is None:
            return None
        right_view = None
        if right is not None and self.refine_right_weight > 0:
            rwin = mono._prepare(right, t0_s, t0_s + duration)
            if not isinstance(rwin, str):
                right_view = (rwin, self.right_inverse_depth(inverse_depth))
        fun, wu, wv, level = self._rigid_objective(win, inverse_depth, self.refine_max_events, right_view,
                                                   depth_flow, tau_ref)
        # bounds: per parameter (the others at zero), 90 % of the events' flows within the canvas margin
        # (a bound from the largest flow would hold v to the nearest matched point: 0.1 m per window at
        # MVSEC's baseline, below a car's motion per frame)
        margin = float(self.config.canvas_margin_px)
        peak = np.maximum(np.percentile(np.abs(wu), 90, axis=0), np.percentile(np.abs(wv), 90, axis=0)) / level.scale
        bounds = [(-margin / p, margin / p) if p > 0 else (None, None) for p in peak]
        start = np.concatenate([np.asarray(omega if known is None else known, np.float64),
                                np.asarray(vel, np.float64)]) * duration
        lo = np.array([b[0] if b[0] is not None else -np.inf for b in bounds])
        if known is not None:  # a known rotation: w held at it (not clipped to the canvas bound), only v refined
            lo[:3] = -np.inf
            bounds[:3] = [(float(a), float(a)) for a in start[:3]]
        start = np.clip(start, lo, -lo)
        f0 = fun(start)[0]
        best = None

        def refine(s0):
            nonlocal best
            res = minimize(fun, s0, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": self.refine_max_iter, "ftol": 1e-9, "gtol": 1e-12, "maxcor": 10})
            if np.all(np.isfinite(res.x)) and res.fun < f0 and (best is None or res.fun < best.fun):
                best = res

        with _blas_controller().limit(limits=1, user_api="blas"):
            refine(start)
            if search and self.refine_search_keep > 0:
                # the search's starts take the rotation of the refined start (and zero)
                for s0 in self._search_starts(win, inverse_depth, start if best is None else best.x, lo, depth_flow,
                                              tau_ref):
                    refine(s0)
        if best is None:
            return None
        theta = best.x
        full, fx, fy, ftau = mono._full_loss(win)
        frho = self._event_inverse_depth(inverse_depth, fx, fy, ftau, duration, depth_flow, tau_ref)
        ru, rv = rotation_basis(self.left, fx, fy)
        tu, tv = translation_basis(self.left, fx, fy)
        after = full(ru @ theta[:3] + frho * (tu @ theta[3:]), rv @ theta[:3] + frho * (tv @ theta[3:]))
        return theta[:3] / duration, theta[3:] / duration, float(after)

    def _scale(self, mono: EgomotionResult, events: Events, right: Events, t0_s: float, duration: float,
               flow: np.ndarray, start: float) -> EgomotionResult:
        rho1 = mono.inverse_depth.astype(np.float64)
        lx, ly, lpol, x0, y0 = self._warped(events, flow, t0_s, duration, 0.5)
        rx, ry, rpol, _, _ = self._warped(right, flow, t0_s, duration, 0.5)
        lrho = sample(rho1, x0, y0)
        image = self._image
        target = image(rx, ry, rpol)
        shift = self.left.cx - self.right.cx
        fb = self.left.fx * self.right.baseline_m
        scores = np.array([_ncc(image(lx - shift - fb * lrho / k, ly, lpol), target) for k in self.speeds])
        at_zero = _ncc(image(lx - shift, ly, lpol), target)
        j = int(np.argmax(scores))
        extras = {"stereo_ncc": np.float64(scores[j]), "stereo_ncc_zero_disparity": np.float64(at_zero)}
        if j in (0, self.speeds.size - 1) or not scores[j] > at_zero:
            return replace(mono, status="stereo_ambiguous", seconds=time.perf_counter() - start,
                           extras={**mono.extras, **extras})
        lk = np.log(self.speeds[j - 1: j + 2])
        s = scores[j - 1: j + 2]
        den = s[0] - 2 * s[1] + s[2]
        offset = 0.5 * (s[0] - s[2]) / den if den < 0 else 0.0
        k = float(np.exp(lk[1] + np.clip(offset, -1.0, 1.0) * (lk[2] - lk[1])))
        gh, gw = self._grid.grid_shape
        counts = np.bincount(self._patch_of(x0, y0), minlength=gh * gw)
        gamma = self._refine(lambda g: image(lx - shift - fb * lrho * g / k, ly, lpol), target, counts)
        refined = gamma != 1.0
        extras["stereo_refined_patches"] = np.int64(np.count_nonzero(refined))
        dense_gamma = self._grid.dense(np.stack([gamma, gamma]))[0]
        inverse_depth = (rho1 * dense_gamma / k).astype(np.float32)
        # the speed: each refined patch says k / gamma; their event-weighted median
        speed = k
        if refined.any():
            ratios = k / gamma[refined]
            weights = counts.reshape(gamma.shape)[refined].astype(np.float64)
            order = np.argsort(ratios)
            cum = np.cumsum(weights[order])
            speed = float(ratios[order][np.searchsorted(cum, 0.5 * cum[-1])])
        extras["stereo_global_speed_m_per_s"] = np.float64(k)
        return replace(mono, linear_velocity=mono.linear_velocity * speed, inverse_depth=inverse_depth, metric=True,
                       seconds=mono.seconds + time.perf_counter() - start, extras={**mono.extras, **extras})
