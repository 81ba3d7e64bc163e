"""Egomotion solvers for one window: rotation (3-DoF) and rigid motion with per-patch inverse depth.

Both minimise the timestamp loss (Zhu et al. 2019, eqs. 5-8; :mod:`cmax.loss_kernels`) of the events
warped by the motion field of :mod:`cmax.motion_models`, with quasi-Newton steps on the exact gradient
(chain rule through the field onto the kernel's ``dL/du, dL/dv``). They reuse the patch-flow solver's
measures against the loss's traps (:mod:`cmax.patch_flow`): a seeded sub-pixel dither of the event
coordinates and ``T = St / (S1 + eps)`` against the discontinuity at zero flow on integer
coordinates, a canvas padded by ``canvas_margin_px`` (with the flow bounded by it) against pushing
events out of the image, a fixed normalisation per level (the touched cells at zero flow), BLAS held
to one thread.

Units: inside a window the parameters are per window (``w`` radians per window, flow pixels per
window); results are per second.

Rotation (:class:`RotationSolver`):

1. a discrete search over a grid of angular velocities (pitch/yaw within +-``search_range_px`` pixels
   per window at the image centre, roll within the same at the image corners), scored on a
   downscaled canvas (:func:`cmax.patch_scores.patch_scores`, one patch);
2. BFGS from the best candidate on coarse-to-fine levels (``level_scales``), each level one compiled
   call (:func:`cmax.fused_bfgs.minimize_linear_field`) whose evaluations are the fused kernel
   (:meth:`cmax.loss_kernels.TimestampLoss.linear_field`: flow, loss and chain rule onto ``w``).
3. A solution lowering the loss by less than ``min_improvement`` (relative to zero motion) is
   reported as ``no_motion`` with zero velocity (the camera barely moves; flagged, not diverged; the rigid
   solver with a ``rotation_source`` keeps that rotation, only the linear velocity zero).

Rigid motion (:class:`EgomotionSolver`): a start, then L-BFGS refines ``w``, ``v`` and the inverse
depths ``rho >= 0`` (bilinear between patch centres, Charbonnier smoothness between neighbouring
patches) jointly, coarse to fine, each evaluation one fused kernel call
(:meth:`cmax.motion_models.RigidField.timestamp_loss`). The start (``rigid_init``) is by default the
patch-flow solve of the same window on the same loss, with a rigid motion fitted to its patch flows
(:mod:`cmax.rigid_fit`); the alternative (and the fallback where the patch-flow solve finds nothing) is
the rotation solve, then a plane sweep (each of ``num_directions`` translation directions with each of
a set of inverse depths, scored per depth patch) picking the starting direction and the per-patch
inverse depths. From the sweep's start the refinement ended in a worse minimum of the same objective on
most simulated driving windows (measured: see :class:`EgomotionConfig`).

**A known rotation** (``EgomotionSolver(..., rotation_source=...)``, :mod:`cmax.gyro`): each window's ``w``
is given (a gyroscope's mean rate) and held fixed through the start (the rigid fit is to the patch flow
less that rotation's field; the sweep keeps it) and the refinement, which then solves ``v`` and the depth.

**Monocular scale convention:** ``|v| = 1`` (a unit vector: only the direction is observable); the
inverse depth is then in units of 1 / (distance travelled per second), i.e. ``rho_true |v_true|``,
stored as ``inverse_depth`` with the file attribute ``inverse_depth_unit`` saying so
(:data:`cmax.result_file.RELATIVE_INVERSE_DEPTH_UNIT`); ``cmax evaluate`` scores it after a per-window
median scale alignment, apart from metric depth. ARPE scores the direction only. With a stereo pair
(:mod:`cmax.stereo`) the scale becomes metric (``1/m``; the windows the stereo step flags keep their
monocular depth as ``relative_inverse_depth``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import minimize

from ._config import check_field_types
from .camera import CameraError, PinholeCamera
from .events import Events, check_events, check_window, distinct_pixels, without_hot_pixels
from .fused_bfgs import minimize_linear_field
from .gyro import NO_GYRO
from .motion_models import DenseRigidBasis, RigidField, RotationField, rotation_basis
from .patch_flow import _UPPER_BOUNDS, PatchFlowConfig, PatchFlowSolver, _blas_controller
from .patch_model import PatchGrid
from .patch_scores import affine_patch_scores, patch_scores
from .rigid_fit import fit_rigid_to_flow, sphere_directions
from .smoothness import charbonnier_smoothness

__all__ = ["EgomotionConfig", "EgomotionResult", "EgomotionSolver", "RotationSolver", "solve_egomotion",
           "solve_rotation", "sphere_directions", "RIGID_FIELDS", "RIGID_INITS", "ROTATION_OPTIMIZERS"]

RIGID_INITS = ("flow", "sweep")
ROTATION_OPTIMIZERS = ("bfgs", "lbfgsb")


@dataclass(frozen=True)
class EgomotionConfig:
    """Settings of the rotation and rigid-motion solvers (recorded as result-file attributes).

    eps, canvas_margin_px, dither, dither_seed, tau_refs: as :class:`cmax.patch_flow.PatchFlowConfig`.
    level_scales / level_max_events / max_iter: the rotation solve's levels (image scale, events used
        (stride subsample, 0 = all), quasi-Newton iterations). ftol: their relative tolerance.
    rotation_optimizer: ``"bfgs"`` (default): :func:`cmax.fused_bfgs.minimize_linear_field`, the whole
        level in one compiled call (a fresh inverse Hessian per level), first step
        ``bfgs_step0_px`` px of flow at the farthest corner, stopping early where a backtracked step moved
        no parameter by more than ``bfgs_xtol_px`` px of flow there (the line search stalling on the
        loss's small-scale roughness: on the speed benchmark's indoor #1 the quarter-scale level took 8
        more evaluations for steps of 0.001-0.004 px); ``"lbfgsb"``: scipy's L-BFGS-B (the earlier
        default; its per-evaluation Python overhead was about 0.12 ms of a 0.4-0.6 ms evaluation).
    search_range_px, search_steps, roll_steps, search_max_events, search_scale: the rotation search grid
        (``search_steps`` per pitch/yaw axis, ``search_steps`` < 2 disables the search; ``roll_steps`` for
        roll, < 2: roll 0 only; each includes 0 where it is odd).
    min_events: fewer events (and always fewer than 2) -> ``too_few_events``. min_pixels: events on fewer
        distinct pixels -> ``too_few_pixels`` (a hot pixel or a line of them: no motion can be read from
        that, and the 6-DoF model's per-patch depths would otherwise spread such events apart and call it
        motion; 0: off). hot_pixel_factor: events of pixels holding more than this many times the mean events of
        the window's pixels (hot pixels) are dropped before the window is solved
        (:func:`cmax.events.without_hot_pixels`; 0: off).
        min_improvement: relative loss decrease below which
        a window is ``no_motion``. score_max_events: events (stride subsample, 0 = all) of the
        full-resolution ``loss_before`` / ``loss_after`` (the same as the last rotation level's by default,
        which then shares its canvas coordinates and normalisation).
    depth_patch_sizes: inverse-depth grids of the rigid solve, coarse to fine (pixels; bilinear model).
    rigid_scales / rigid_max_events / rigid_max_iter: the rigid solve's levels (one per depth grid);
        rigid_ftol: their L-BFGS tolerance (the depths converge slowly; measured on synthetic scenes).
    num_directions: translation directions of the plane sweep; sweep_flows_px: translational flows (px
        per window at the image centre) whose inverse depths the sweep tries; sweep_min_events: patches
        with fewer events keep the median depth; sweep_scale, sweep_max_events: its canvas scale and
        events.
    depth_smooth_weight, depth_smooth_eps: Charbonnier smoothness of ``fx rho`` between patches.
    rigid_init: the start of the rigid solve. ``"flow"`` (default): the patch-flow solve of the window
        (:class:`cmax.patch_flow.PatchFlowSolver`, ``init_patch_size`` px patches, this config's eps,
        margin, reference times and dither seed), then the rigid motion fitted to its patch flows
        (:func:`cmax.rigid_fit.fit_rigid_to_flow`: patches with at least ``init_min_events`` events,
        ``init_directions`` directions in the first search); no rotation solve. Falls back to the sweep
        when the patch-flow solve is not ``ok``, finds no motion (zero flow), or fewer than 6 patches
        have enough events.
        ``"sweep"``: the rotation solve, then the plane sweep (below). Measured on the demo's simulated
        sequences (dt = 4, ``cmax demo``'s tables, flow start / sweep start): driving ARPE 12.0 / 29.6
        deg, ARRE 0.016 / 0.040 rad, flow AEE 3.65 / 4.53 px; indoor_flying ARPE 63.0 / 67.0 deg, ARRE
        0.0035 / 0.0049 rad, AEE 0.29 / 0.33 px (11.0 and 58.8 deg with the patch-flow solver as it
        was before its dense-output work). On every 6th
        driving window the flow start also reached the lower objective on 88 % of the windows. On the
        synthetic box scene of ``tests/cmax/test_egomotion.py`` both end near the objective's own
        minimum (~24 deg off there); the flow start costs ~25 % more time (``benchmarks/bench_egomotion.py``).
    warm_chain: the warm start (0, the default: off). With ``L`` > 0 each window of a sequence is also solved
        from the previous window's answer (its ``w``, direction and per-patch inverse depth, passed by
        :mod:`cmax.driver` as ``previous``), on the same depth levels as the cold start, and the lower of
        the two objectives wins (``warm_start_won`` says which). The windows are solved in chains of ``L``
        (``k // L``), the first of each cold only: a chain is one process's, so the answers do not depend
        on ``--jobs`` or on where a run was resumed. It costs 1.6-1.8 times the time (the second start skips
        the patch-flow fit). Measured in ``benchmarks/README.md`` ("A warm start from the previous window").
    rigid_starts: the best sweep candidates each solved on the first depth level; the lowest objective
        goes on to the finer levels. The sweep tries each direction with the rotation solve's ``w`` and
        with ``w - rho (-d_y, d_x, 0)`` (the rotation that the translation ``d`` at inverse depth ``rho``
        mimics at the image centre taken off). One start (the default since the speed work; three before)
        and a sweep on a quarter-scale canvas with 3,000 events (half scale, 10,000 before) gave the
        same spread of answers on the synthetic box scene of ``tests/cmax/test_egomotion.py`` over five
        dither seeds and the same ARPE on simulated windows, at a third of the time.
    """

    eps: float = 0.05
    canvas_margin_px: int = 48
    dither: float = 0.7
    dither_seed: int = 0
    tau_refs: tuple[float, ...] = (0.0, 1.0)
    level_scales: tuple[float, ...] = (0.25, 1.0)
    level_max_events: tuple[int, ...] = (3000, 8000)
    max_iter: tuple[int, ...] = (30, 8)
    ftol: float = 1e-5
    rotation_optimizer: str = "bfgs"
    bfgs_step0_px: float = 1.0
    bfgs_xtol_px: float = 0.01
    search_range_px: float = 24.0
    search_steps: int = 5
    roll_steps: int = 3
    search_max_events: int = 500
    search_scale: float = 0.25
    min_events: int = 100
    min_pixels: int = 32
    hot_pixel_factor: float = 50.0
    min_improvement: float = 0.02
    score_max_events: int = 8000
    depth_patch_sizes: tuple[int, ...] = (64, 32)
    rigid_scales: tuple[float, ...] = (0.5, 1.0)
    rigid_max_events: tuple[int, ...] = (10000, 0)
    rigid_max_iter: tuple[int, ...] = (100, 60)
    rigid_ftol: float = 1e-9
    num_directions: int = 26
    rigid_starts: int = 1
    sweep_flows_px: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
    sweep_min_events: int = 30
    sweep_scale: float = 0.25
    sweep_max_events: int = 3000
    depth_smooth_weight: float = 0.003
    depth_smooth_eps: float = 0.05
    rigid_init: str = "flow"
    init_patch_size: int = 16
    init_min_events: int = 20
    init_directions: int = 600
    warm_chain: int = 0

    def __post_init__(self) -> None:
        # the fields the solvers pass on to a PatchFlowConfig (the rotation levels' canvas, the flow start's patches)
        # held to its bounds here: past them its ValueError came when the solver was made (a traceback of cmax solve
        # --set canvas_margin_px=3000) or at every window (init_patch_size); every integer within int64
        # the search grids too: search_steps = 100000 was taken, and would have scored 1e10 candidates
        check_field_types(self, {"canvas_margin_px": _UPPER_BOUNDS["canvas_margin_px"],
                                 "init_patch_size": _UPPER_BOUNDS["patch_size"],
                                 "search_steps": (101, "rotations per pitch / yaw axis of the search grid, which "
                                                       "scores search_steps^2 x roll_steps of them; the default is 5"),
                                 "roll_steps": (101, "rolls of the search grid; the default is 3"),
                                 "num_directions": (100000, "translation directions of the plane sweep; the default "
                                                            "is 26"),
                                 "init_directions": (100000, "directions of the rigid fit's first search; the "
                                                             "default is 600")})
        # (a negative count was taken as 0: the search without roll, or all events)
        for name in ("search_steps", "roll_steps", "search_max_events", "sweep_max_events", "score_max_events",
                     "sweep_min_events"):
            if getattr(self, name) < 0:
                raise ValueError(f"EgomotionConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("level_max_events", "rigid_max_events", "max_iter", "rigid_max_iter"):
            if any(v < 0 for v in getattr(self, name)):
                raise ValueError(f"EgomotionConfig.{name} must hold numbers >= 0, got {getattr(self, name)!r}")
        n = len(self.level_scales)
        if n < 1 or len(self.level_max_events) != n or len(self.max_iter) != n:
            raise ValueError("level_scales, level_max_events and max_iter need one entry per level")
        m = len(self.depth_patch_sizes)
        if m < 1 or len(self.rigid_scales) != m or len(self.rigid_max_events) != m or len(self.rigid_max_iter) != m:
            raise ValueError("depth_patch_sizes, rigid_scales, rigid_max_events, rigid_max_iter need one entry "
                             "per depth level")
        if any(not (0 < s <= 1) for s in self.level_scales + self.rigid_scales + (self.search_scale,)):
            raise ValueError("scales must be in (0, 1]")
        if self.canvas_margin_px <= 0 or self.search_range_px > self.canvas_margin_px:
            raise ValueError("canvas_margin_px must be > 0 and >= search_range_px")
        if not (self.eps >= 0 and self.dither >= 0 and self.depth_smooth_eps > 0 and self.depth_smooth_weight >= 0):
            raise ValueError("eps, dither, depth_smooth_weight must be >= 0 and depth_smooth_eps > 0")
        if self.num_directions < 1 or min(self.depth_patch_sizes) < 1:
            raise ValueError("num_directions and depth_patch_sizes must be >= 1")
        if self.rotation_optimizer not in ROTATION_OPTIMIZERS:
            raise ValueError(f"unknown rotation_optimizer {self.rotation_optimizer!r}; use one of "
                             f"{ROTATION_OPTIMIZERS}")
        if not self.bfgs_step0_px > 0:
            raise ValueError("bfgs_step0_px must be > 0")
        if not self.bfgs_xtol_px >= 0:
            raise ValueError("bfgs_xtol_px must be >= 0")
        if self.rigid_init not in RIGID_INITS:
            raise ValueError(f"unknown rigid_init {self.rigid_init!r}; use one of {RIGID_INITS}")
        if self.init_patch_size < 1 or self.init_directions < 1 or self.init_min_events < 1:
            raise ValueError("init_patch_size, init_directions and init_min_events must be >= 1")
        if self.min_pixels < 0:
            raise ValueError(f"min_pixels must be >= 0 (0: off), got {self.min_pixels}")
        if not (self.hot_pixel_factor >= 0 and math.isfinite(self.hot_pixel_factor)):
            raise ValueError(f"EgomotionConfig.hot_pixel_factor must be a finite number >= 0 (0: off), got "
                             f"{self.hot_pixel_factor!r}")
        if self.min_events < 0:
            raise ValueError(f"min_events must be >= 0, got {self.min_events}")
        if self.warm_chain < 0:
            raise ValueError(f"warm_chain must be >= 0 (0: off), got {self.warm_chain}")
        if self.dither_seed < 0:
            raise ValueError(f"EgomotionConfig.dither_seed must be an integer >= 0, got {self.dither_seed!r}")
        # each was taken and then failed in the solve, or did something else without a word: no reference time
        # (or one outside the window, past which the margin's bound on the flow no longer keeps the warped events on
        # the canvas) failed when the solver was made (PatchFlowConfig's check, a traceback of cmax solve --set); a
        # negative ftol failed at every window ("error: ValueError: ... ftol and xtol >= 0", naming no setting);
        # a dither of 1e9 px put every event off the canvas (no_motion, loss 0); a negative search_range_px
        # searched the same grid mirrored; a min_improvement outside [0, 1] called every window ok or none; a
        # rigid_starts < 1 solved one start; no sweep flow failed at every window (numpy's "zero-size array"), a
        # sweep_scale of 1e9 likewise (numpy's "Maximum allowed dimension exceeded"), and a negative one was taken
        if len(self.tau_refs) < 1 or not all(0 <= t <= 1 for t in self.tau_refs):
            raise ValueError(f"EgomotionConfig.tau_refs must hold one or more times in [0, 1] (normalised window "
                             f"time: 0 its start, 1 its end), got {self.tau_refs!r}")
        for name in ("ftol", "rigid_ftol", "search_range_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"EgomotionConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.dither > self.canvas_margin_px:
            raise ValueError(f"EgomotionConfig.dither must be an amplitude in [0, canvas_margin_px = "
                             f"{self.canvas_margin_px}] pixels (a sub-pixel dither; wider, the events leave the "
                             f"canvas), got {self.dither!r}")
        if not 0 <= self.min_improvement <= 1:
            raise ValueError(f"EgomotionConfig.min_improvement must be a fraction in [0, 1], got "
                             f"{self.min_improvement!r}")
        if self.rigid_starts < 1:
            raise ValueError(f"EgomotionConfig.rigid_starts must be >= 1 (sweep candidates solved on the first depth "
                             f"level), got {self.rigid_starts!r}")
        if len(self.sweep_flows_px) < 1:
            raise ValueError("EgomotionConfig.sweep_flows_px must hold one or more translational flows (px per "
                             "window), got ()")
        if not 0 < self.sweep_scale <= 1:
            raise ValueError(f"EgomotionConfig.sweep_scale must be in (0, 1] (of full resolution), got "
                             f"{self.sweep_scale!r}")

    def to_attrs(self) -> dict:
        """Flat dict of plain values, for HDF5 attributes."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


#: The fields of :class:`EgomotionConfig` that only the rigid (6-DoF and stereo) solves read: the rotation
#: solve (:class:`RotationSolver`) reads the others (tested: these changed leave its answer bit for bit).
RIGID_FIELDS = ("depth_patch_sizes", "rigid_scales", "rigid_max_events", "rigid_max_iter", "rigid_ftol",
                "num_directions", "rigid_starts", "sweep_flows_px", "sweep_min_events", "sweep_scale",
                "sweep_max_events", "depth_smooth_weight", "depth_smooth_eps", "rigid_init", "init_patch_size",
                "init_min_events", "init_directions", "warm_chain")


@dataclass(frozen=True)
class EgomotionResult:
    """One window's egomotion.

    flow_px_per_s: (2, H, W) float32 dense flow of the motion (px/s).
    angular_velocity_rad_per_s: (3,) camera angular velocity in its own frame.
    linear_velocity: (3,) camera linear velocity in its own frame: a unit vector (monocular, the
        direction only), m/s with stereo; NaN for the rotation solver.
    inverse_depth: (H, W) float32 or None: relative (monocular, 1 / (distance per s)) or 1/m (stereo,
        stored as ``inverse_depth``); see :meth:`extra_arrays`.
    loss_before / loss_after: timestamp loss at zero motion and at the solution (full resolution,
        divided by the touched cells at zero motion).
    status: "ok", "no_motion" (velocities zero; with a ``rotation_source``, the angular velocity is still
        its rotation, and the flow that rotation's), "too_few_events", "too_few_pixels", "zero_duration",
        "no_gyro" (a ``rotation_source`` without a rotation for the window), or a stereo flag.
    """

    t0_s: float
    t1_s: float
    flow_px_per_s: np.ndarray
    angular_velocity_rad_per_s: np.ndarray
    linear_velocity: np.ndarray
    inverse_depth: np.ndarray | None
    loss_before: float
    loss_after: float
    iterations: int
    evaluations: int
    seconds: float
    status: str
    num_events: int
    metric: bool = False
    extras: dict = field(default_factory=dict)
    relative_depth_key: str = "inverse_depth"

    def extra_arrays(self) -> dict:
        """Per-window arrays for the result file: ``angular_velocity_rad_per_s`` (3,), and for the rigid
        solvers ``linear_velocity`` (3,) and the inverse depth (H, W): ``inverse_depth`` where ``metric``
        (1/m), else under ``relative_depth_key`` (the monocular solver's ``inverse_depth``; the stereo
        solver's flagged windows, whose file's ``inverse_depth`` is metric, ``relative_inverse_depth``)."""
        out = {"angular_velocity_rad_per_s": np.asarray(self.angular_velocity_rad_per_s, np.float64),
               "evaluations": np.int64(self.evaluations)}
        if self.inverse_depth is not None:
            out["linear_velocity"] = np.asarray(self.linear_velocity, np.float64)
            out["inverse_depth" if self.metric else self.relative_depth_key] = np.asarray(
                self.inverse_depth, np.float32)
        return {**out, **self.extras}


@dataclass
class _Window:
    """A window's events prepared once: dithered full-resolution coordinates, tau, channels."""

    x: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    pol: np.ndarray
    duration: float
    cache: dict = field(default_factory=dict)  # canvas coordinates and normalisation per (scale, subsample)
    events: Events | None = None  # the events solved on (the window's, less its hot pixels')


class RotationSolver:
    """Reusable rotation solver for one camera (keeps the loss workspaces between windows)."""

    method = "rotation"

    def __init__(self, camera: PinholeCamera, config: EgomotionConfig = EgomotionConfig()) -> None:
        if not isinstance(camera, PinholeCamera):
            raise TypeError(f"camera must be a cmax.camera.PinholeCamera, got {type(camera).__name__}")
        self.camera = camera
        self.shape = camera.sensor_size
        self.config = config
        if not np.all(self._corner_peak() > 0):  # the omega bounds would be infinite (1x1 on its pixel)
            h, w = self.shape
            raise CameraError(f"a {h}x{w} (H x W) sensor is too small for the rotation solve: a roll moves none of "
                              f"its corners, all on the principal point ({camera.cx:g}, {camera.cy:g}); it needs at "
                              "least 2 pixels (1x2 or 2x1), or a principal point off its one pixel")
        c = config
        self._levels = PatchFlowSolver(self.shape, PatchFlowConfig(
            eps=c.eps, canvas_margin_px=c.canvas_margin_px, tau_refs=c.tau_refs, search_range_px=0.0))
        self._dense_basis: DenseRigidBasis | None = None

    def _dense(self) -> DenseRigidBasis:
        """The per-pixel motion bases of the camera (the dense output flow), computed once."""
        if self._dense_basis is None:
            self._dense_basis = DenseRigidBasis(self.camera)
        return self._dense_basis

    # -- shared helpers ------------------------------------------------------------------------------
    def _level(self, win: _Window, grid: PatchGrid | None, scale: float, max_events: int):
        """A patch-flow ``_Level`` (canvas coordinates, fixed normalisation; ``grid`` None: no patch model)
        plus the full-resolution coordinates of its events."""
        n = win.x.shape[0]
        stride = max(1, int(np.ceil(n / max_events))) if max_events else 1
        # levels of one window on one canvas with one subsample share coordinates and normalisation
        level = self._levels._make_level(grid, scale, win.x, win.y, win.tau, win.pol, max_events or None,
                                         win.cache, (scale, stride))
        return level, win.x[::stride], win.y[::stride]

    def _prepare(self, events: Events, t0_s: float, t1_s: float) -> _Window | str:
        check_events(events)
        n = len(events)
        duration = float(t1_s) - float(t0_s)
        self.camera.check_sensor_size(events.sensor_size)
        check_window(events, t0_s, t1_s, self.shape)
        if not duration > 0 or (n > 1 and events.t[-1] <= events.t[0]):
            return "zero_duration"
        events = without_hot_pixels(events, self.shape[1], self.config.hot_pixel_factor)
        n = len(events)
        if n < max(2, self.config.min_events):  # one event holds no motion, whatever min_events / min_pixels say
            return "too_few_events"
        if distinct_pixels(events, self.shape[1], self.config.min_pixels) < self.config.min_pixels:
            return "too_few_pixels"
        x = events.x.astype(np.float64)
        y = events.y.astype(np.float64)
        c = self.config
        if c.dither > 0:
            rng = np.random.default_rng(c.dither_seed)
            x = x + (rng.random(n) - 0.5) * c.dither
            y = y + (rng.random(n) - 0.5) * c.dither
        return _Window(x, y, (events.t - float(t0_s)) / duration, (events.p <= 0).astype(np.int64), duration,
                       events=events)

    def _corner_peak(self) -> np.ndarray:
        """(3,) the largest rotational flow (px) at the sensor's corners per rad about each axis."""
        h, w = self.shape
        corners_x = np.array([0.0, w - 1.0, 0.0, w - 1.0])
        corners_y = np.array([0.0, 0.0, h - 1.0, h - 1.0])
        field = RotationField(self.camera, corners_x, corners_y)
        return np.maximum(np.abs(field.bu).max(axis=0), np.abs(field.bv).max(axis=0))

    def _omega_bounds(self) -> list[tuple[float, float]]:
        """Per-axis bounds on w (rad per window) that keep the rotational flow within the canvas margin."""
        peak = self._corner_peak()
        m = float(self.config.canvas_margin_px)
        return [(-m / p, m / p) for p in peak]

    def _flagged(self, status: str, n: int, start: float, t0_s: float, t1_s: float) -> EgomotionResult:
        h, w = self.shape
        nan3 = np.full(3, np.nan)
        return EgomotionResult(float(t0_s), float(t1_s), np.zeros((2, h, w), np.float32), nan3, nan3.copy(),
                               None, float("nan"), float("nan"), 0, 0, time.perf_counter() - start, status, n)

    def _search(self, win: _Window, counter) -> np.ndarray:
        """Best angular velocity (rad per window) of the search grid (zero included where ``search_steps`` is odd
        and ``roll_steps`` odd or < 2)."""
        c = self.config
        cam = self.camera
        h, w = self.shape
        r = c.search_range_px
        a = np.linspace(-r, r, c.search_steps)
        corner = float(np.hypot(max(cam.cx, w - 1 - cam.cx) / cam.fx, max(cam.cy, h - 1 - cam.cy) / cam.fy))
        # (roll_steps < 2: roll 0 only; np.linspace(-r, r, 1) is -r, a roll in every candidate)
        roll = (np.linspace(-r, r, c.roll_steps) if c.roll_steps >= 2 else np.zeros(1)) / (
            0.5 * (cam.fx + cam.fy) * corner)
        cands = np.array([(py / cam.fy, -px / cam.fx, rz) for py in a for px in a for rz in roll])
        level, xs, ys = self._level(win, None, c.search_scale, c.search_max_events)
        field = RotationField(cam, xs, ys)
        u = cands @ field.bu.T * level.scale
        v = cands @ field.bv.T * level.scale
        scores = patch_scores(level.x, level.y, level.tau, level.pol, u, v, np.zeros(xs.shape[0], np.int64), 1,
                              (level.loss.height, level.loss.width), c.eps)[:, 0]
        counter[0] += cands.shape[0]
        return cands[int(np.argmin(scores))]

    def _rotation_levels(self, win: _Window, omega: np.ndarray, counter) -> tuple[np.ndarray, int]:
        """Quasi-Newton on each level, coarse to fine, from ``omega`` (rad per window), one fused kernel call
        per evaluation (``rotation_optimizer``: the compiled BFGS, or scipy's L-BFGS-B)."""
        c = self.config
        bounds = self._omega_bounds()
        its = 0
        # px of flow (full resolution, at the farthest corner) per rad per window: the BFGS's units
        peak = c.canvas_margin_px / np.array([b[1] for b in bounds])
        for scale, cap, iters in zip(c.level_scales, c.level_max_events, c.max_iter, strict=True):
            level, xs, ys = self._level(win, None, scale, cap)
            bu, bv = rotation_basis(self.camera, xs, ys)
            # the flow is linear in w: flow, loss and chain rule in one kernel call
            wu = np.ascontiguousarray(bu * level.scale)
            wv = np.ascontiguousarray(bv * level.scale)
            idx = np.arange(3)[None]  # one row of parameter indices for every event
            if c.rotation_optimizer == "bfgs":
                omega, value, nit, nfev = minimize_linear_field(
                    level.loss, level.x, level.y, level.tau, level.pol, idx, wu, idx, wv, omega, bounds, peak,
                    norm=level.z, step0=c.bfgs_step0_px, max_iter=iters, ftol=c.ftol, xtol=c.bfgs_xtol_px)
                counter[0] += nfev
                its += nit
                # the loss at the solution on this level's events (``loss_after`` when they are its score's)
                win.cache["rotation_solution"] = (scale, cap, omega.copy(), value)
                continue

            def fun(theta, level=level, wu=wu, wv=wv, idx=idx):
                counter[0] += 1
                value, grad = level.loss.linear_field(level.x, level.y, level.tau, level.pol, idx, wu, idx, wv,
                                                      theta)
                return value / level.z, grad / level.z

            res = minimize(fun, np.clip(omega, [b[0] for b in bounds], [b[1] for b in bounds]), jac=True,
                           method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": iters, "ftol": c.ftol, "gtol": 1e-12, "maxcor": 10})
            omega, its = res.x, its + int(res.nit)
            win.cache["rotation_solution"] = (scale, cap, omega.copy(), float(res.fun))
        return omega, its

    def _full_loss(self, win: _Window):
        """(loss function of per-event flows at full resolution, its events' coordinates and normalised
        times): on at most ``score_max_events`` events (stride subsample), the score of ``loss_before`` /
        ``loss_after``."""
        level, xs, ys = self._level(win, None, 1.0, self.config.score_max_events)

        def loss(u, v):
            if not (np.any(u) or np.any(v)):
                return float(level.zero_loss)  # measured when the level was made
            return float(level.time_loss(u, v, grad=False))

        return loss, xs, ys, level.tau

    # -- public --------------------------------------------------------------------------------------
    def solve(self, events: Events, t0_s: float, t1_s: float) -> EgomotionResult:
        """Angular velocity of the window ``[t0_s, t1_s)`` of ``events`` (already sliced to it)."""
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._solve(events, t0_s, t1_s)

    def _solve(self, events: Events, t0_s: float, t1_s: float) -> EgomotionResult:
        start = time.perf_counter()
        win = self._prepare(events, t0_s, t1_s)
        if isinstance(win, str):
            return self._flagged(win, len(events), start, t0_s, t1_s)
        counter = [0]
        omega, its = self._solve_rotation(win, counter)
        full, xs, ys, _ = self._full_loss(win)
        zero = np.zeros(xs.shape[0])
        before = full(zero, zero)
        sol = win.cache.get("rotation_solution")
        if (sol is not None and sol[0] == 1.0 and sol[1] == self.config.score_max_events
                and np.array_equal(sol[2], omega)):
            after = sol[3]  # the last level is the score's (same events, canvas and normalisation)
        else:
            after = full(*RotationField(self.camera, xs, ys).flow(omega))
        status = "ok"
        if not after < before * (1.0 - self.config.min_improvement):
            omega, after, status = np.zeros(3), before, "no_motion"
        w_s = omega / win.duration
        flow = self._dense().flow(w_s, dtype=np.float32)
        return EgomotionResult(float(t0_s), float(t1_s), flow, w_s, np.full(3, np.nan), None, before, after, its,
                               counter[0], time.perf_counter() - start, status, len(events))

    def _solve_rotation(self, win: _Window, counter) -> tuple[np.ndarray, int]:
        start = self._search(win, counter) if self.config.search_steps >= 2 else np.zeros(3)
        return self._rotation_levels(win, start, counter)

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None) -> EgomotionResult:
        """The driver's solver interface (``cmax.driver.run_windows``)."""
        if sensor_size is not None:
            self.camera.check_sensor_size(sensor_size)
        return self.solve(events, t0_s, t1_s)


class EgomotionSolver(RotationSolver):
    """Rigid motion (w, v, per-patch inverse depth) of one window, initialised by the rotation solve."""

    method = "egomotion"
    _patch_flow: PatchFlowSolver | None = None

    def __init__(self, camera: PinholeCamera, config: EgomotionConfig = EgomotionConfig(),
                 rotation_source=None) -> None:
        """``rotation_source``: None (the default: ``w`` is solved), or a callable ``(t0_s, t1_s) -> (3,)``
        angular velocity in rad/s in this camera's frame, or None where it has none for the window (such
        as :class:`cmax.gyro.GyroRotation`): each window's ``w`` is then that, held fixed, and only ``v`` and
        the depth are solved; a window it has no rotation for is flagged :data:`cmax.gyro.NO_GYRO`."""
        super().__init__(camera, config)
        if rotation_source is not None and not callable(rotation_source):
            raise TypeError(f"rotation_source must be callable (t0_s, t1_s) -> (3,) rad/s or None, got "
                            f"{type(rotation_source).__name__}")
        self.rotation_source = rotation_source

    def known_rotation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """The window's angular velocity (3,) rad/s from ``rotation_source``; None without one or where it
        has none. A value that is not three finite numbers is an error naming the window."""
        if self.rotation_source is None:
            return None
        rate = self.rotation_source(t0_s, t1_s)
        if rate is None:
            return None
        rate = np.asarray(rate, dtype=np.float64)
        if rate.shape != (3,) or not np.all(np.isfinite(rate)):
            raise ValueError(f"rotation_source gave {rate.tolist()} for the window [{t0_s!r}, {t1_s!r}); "
                             "expected three finite rad/s values")
        return rate

    def _rho_max(self) -> float:
        """Inverse depth (per window, |v| = 1) whose translational flow reaches the canvas margin at the
        image corners."""
        h, w = self.shape
        cam = self.camera
        corner = 1.0 + float(np.hypot(max(cam.cx, w - 1 - cam.cx) / cam.fx, max(cam.cy, h - 1 - cam.cy) / cam.fy))
        return float(self.config.canvas_margin_px) / (max(cam.fx, cam.fy) * corner)

    def _sweep(self, win: _Window, omega: np.ndarray, grid: PatchGrid, counter, fixed_rotation: bool = False):
        """Plane sweep: the ``rigid_starts`` best (w (3,), direction (3,), per-patch inverse depth
        (gh, gw)), per window units. ``fixed_rotation``: every candidate keeps ``omega`` as it is."""
        c = self.config
        cam = self.camera
        level, xs, ys = self._level(win, grid, c.sweep_scale, c.sweep_max_events)
        field = RigidField(cam, xs, ys, grid)
        base = sphere_directions(c.num_directions)
        # each direction twice: with the solved rotation as it is, and with the rotation that the
        # translation itself explains at the image centre taken off (see below)
        dirs = base if fixed_rotation else np.concatenate([base, base])
        alpha = np.zeros(base.shape[0]) if fixed_rotation else np.repeat([0.0, 1.0], base.shape[0])
        rhos = np.array(c.sweep_flows_px) / max(cam.fx, cam.fy)
        ru, rv = field.bu @ omega, field.bv @ omega
        # a translation d at inverse depth rho moves the image centre as the rotation rho (-d_y, d_x, 0):
        # each candidate takes that rotation off the solved one, so the field keeps the centre's flow
        comp = alpha[:, None] * np.stack([-dirs[:, 1], dirs[:, 0], np.zeros(dirs.shape[0])], axis=1)  # (D, 3)
        tu = dirs @ field.au.T - comp @ field.bu.T  # (D, N)
        tv = dirs @ field.av.T - comp @ field.bv.T
        owner = field.idx[np.arange(xs.shape[0]), np.argmax(field.wts, axis=1)]
        npatch = field.num_patches
        # every (direction, inverse depth) field (ru + rho tu) * scale, scored in one kernel call
        scores = affine_patch_scores(level.x, level.y, level.tau, level.pol, ru, rv, tu, tv, rhos, level.scale,
                                     owner, npatch, (level.loss.height, level.loss.width), c.eps)
        counter[0] += dirs.shape[0] * rhos.size
        best = scores.min(axis=1).sum(axis=1)
        counts = np.bincount(owner, minlength=npatch)
        good = counts >= c.sweep_min_events
        starts = []
        for d in np.argsort(best)[: max(1, c.rigid_starts)]:
            rho = rhos[np.argmin(scores[d], axis=0)]
            fill = float(np.median(rho[good])) if good.any() else float(rhos[len(rhos) // 2])
            rho = np.where(good, rho, fill)
            if not np.any(rho > 0):
                rho = np.full(npatch, rhos[1] if rhos.size > 1 else 1.0 / max(cam.fx, cam.fy))
            starts.append((omega - float(np.median(rho)) * comp[d], dirs[d], rho.reshape(grid.grid_shape)))
        return starts

    def _rigid_levels(self, win: _Window, omega, direction, rho, counter, levels=None, prev_grid=None,
                      fixed_rotation: bool = False):
        """Joint L-BFGS over theta = (w (3), m (3), rho (P)) with v = m / |m| (|v| = 1 per window), on the
        depth levels ``levels`` (indices, default all); returns (w, v, rho, grid, iterations, objective).
        ``fixed_rotation``: ``w`` is held at ``omega`` (its bounds shut on it)."""
        c = self.config
        cam = self.camera
        bounds_w = ([(float(a), float(a)) for a in np.asarray(omega, np.float64)] if fixed_rotation
                    else self._omega_bounds())
        rmax = self._rho_max()
        its = 0
        fun_value = float("nan")
        fscale = max(cam.fx, cam.fy)
        m = np.asarray(direction, np.float64)
        specs = list(zip(c.depth_patch_sizes, c.rigid_scales, c.rigid_max_events, c.rigid_max_iter, strict=True))
        for size, scale, cap, iters in (specs if levels is None else [specs[i] for i in levels]):
            grid = PatchGrid(self.shape, float(size), "bilinear")
            if prev_grid is not None and prev_grid.grid_shape != grid.grid_shape:
                rho = grid.resample_from(prev_grid, np.stack([rho, rho]))[0]
            prev_grid = grid
            level, xs, ys = self._level(win, grid, scale, cap)
            field = RigidField(cam, xs, ys, grid)
            npatch = field.num_patches
            gshape = grid.grid_shape
            fun = self._rigid_objective(level, field, counter)
            lo_w = np.array([b[0] for b in bounds_w])
            hi_w = np.array([b[1] for b in bounds_w])
            theta0 = np.concatenate([fscale * np.clip(omega, lo_w, hi_w), m, fscale * np.clip(rho.ravel(), 0.0, rmax)])
            bounds = ([(fscale * a, fscale * b) for a, b in bounds_w] + [(-2.0, 2.0)] * 3
                      + [(0.0, fscale * rmax)] * npatch)
            res = minimize(fun, theta0, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": iters, "ftol": c.rigid_ftol, "gtol": 1e-12, "maxcor": 10})
            res.x[:3] /= fscale
            res.x[6:] /= fscale
            omega, m, rho = res.x[:3], res.x[3:6], res.x[6:].reshape(gshape)
            m = m / np.linalg.norm(m)
            its += int(res.nit)
            fun_value = float(res.fun)
        return omega, m, rho, prev_grid, its, fun_value

    def _rigid_objective(self, level, field: RigidField, counter):
        """``fun(theta) -> (objective, gradient)`` of one rigid level (``level``'s events, ``field`` on them), in the
        scaled parameters theta = (fx w, m, fx rho), px per window, all of order one (v = m / |m|): the timestamp
        loss over the level's normalisation plus the depth smoothness; each call counts one in ``counter[0]``."""
        c = self.config
        fscale = max(self.camera.fx, self.camera.fy)
        npatch = field.num_patches
        gshape = field.grid.grid_shape

        def fun(theta):
            counter[0] += 1
            w, mm, r = theta[:3] / fscale, theta[3:6], theta[6:] / fscale
            norm = float(np.linalg.norm(mm))
            vel = mm / norm
            # flow, loss and chain rule in one kernel call
            value, gw, gvel, gr = field.timestamp_loss(level.loss, level.x, level.y, level.tau, level.pol, w,
                                                       vel, r, level.scale)
            value /= level.z
            gw, gvel, gr = gw / level.z, gvel / level.z, gr / level.z
            gm = (gvel - vel * float(vel @ gvel)) / norm
            grad = np.concatenate([gw / fscale, gm, gr.ravel() / fscale])
            if c.depth_smooth_weight > 0 and npatch > 1:
                s, gs = charbonnier_smoothness(theta[6:].reshape((1,) + gshape), c.depth_smooth_eps,
                                               c.depth_smooth_weight / npatch)
                value += s
                grad[6:] += gs.ravel()
            return value, grad

        return fun

    def _flow_solver(self) -> PatchFlowSolver:
        if self._patch_flow is None:
            c = self.config
            # (its search within the margin, which bounds the flow: a margin under the default 24 px search range
            # failed PatchFlowConfig's check at every window, "search_range_px must not exceed canvas_margin_px";
            # no hot-pixel filter of its own: it is given the window's events less their hot pixels', by this
            # config's hot_pixel_factor, whose 0 is then off here too)
            self._patch_flow = PatchFlowSolver(self.shape, PatchFlowConfig(
                patch_size=c.init_patch_size, eps=c.eps, canvas_margin_px=c.canvas_margin_px, tau_refs=c.tau_refs,
                dither_seed=c.dither_seed, hot_pixel_factor=0.0,
                search_range_px=min(PatchFlowConfig.search_range_px, float(c.canvas_margin_px))))
        return self._patch_flow

    def _flow_start(self, events: Events, t0_s: float, t1_s: float, win: _Window, counter, known=None):
        """(w, direction, per-patch inverse depth on the first depth grid, patch-flow iterations) from the
        rigid fit to the window's patch flow (per window units), or None where that is not available.
        ``known``: the window's rotation (rad per window): the fit is to the flow less its rotational
        field, and ``w`` is ``known``."""
        c = self.config
        flow = self._flow_solver().solve(events, t0_s, t1_s)
        counter[0] += flow.evaluations
        if flow.status != "ok" or not np.any(flow.patch_flow_px_per_s):  # zero flow: its no-motion answer
            return None
        h, w = self.shape
        size = float(c.init_patch_size)
        gh, gw = flow.patch_flow_px_per_s.shape[1:]
        # events per patch of the patch-flow grid (the patch whose square holds the event)
        cells = PatchGrid((h, w), size)
        if cells.grid_shape != (gh, gw):
            raise RuntimeError(f"the patch flow's grid is {gh} x {gw}, its patches make {cells.grid_shape}")
        cell = cells.patch_index(events.x, events.y)
        keep = np.bincount(cell, minlength=gh * gw) >= c.init_min_events
        if keep.sum() < 6:
            return None
        iy, ix = np.divmod(np.flatnonzero(keep), gw)
        xc = np.minimum((ix + 0.5) * size - 0.5, w - 1.0)
        yc = np.minimum((iy + 0.5) * size - 0.5, h - 1.0)
        du = flow.patch_flow_px_per_s[0].ravel()[keep] * win.duration
        dv = flow.patch_flow_px_per_s[1].ravel()[keep] * win.duration
        if known is not None:
            bu, bv = rotation_basis(self.camera, xc, yc)
            du, dv = du - bu @ known, dv - bv @ known
        fit = fit_rigid_to_flow(self.camera, xc, yc, du, dv, num_directions=c.init_directions)
        # the first depth grid's inverse depths: the mean over the fitted points nearest each centre
        grid = PatchGrid(self.shape, float(c.depth_patch_sizes[0]), "bilinear")
        dh, dw = grid.grid_shape
        dsize = grid.patch_size
        owner = (np.clip(np.round((yc + 0.5) / dsize - 0.5), 0, dh - 1).astype(np.int64) * dw
                 + np.clip(np.round((xc + 0.5) / dsize - 0.5), 0, dw - 1).astype(np.int64))
        num = np.bincount(owner, np.maximum(fit.inverse_depth, 0.0), dh * dw)
        cnt = np.bincount(owner, minlength=dh * dw)
        rho = np.where(cnt > 0, num / np.maximum(cnt, 1), np.nan)
        rho = np.where(np.isfinite(rho), rho, np.nanmedian(rho)).reshape(dh, dw)
        return (fit.omega if known is None else known), fit.direction, rho, flow.iterations

    @property
    def warm_chain(self) -> int:
        """Windows per warm-start chain (``EgomotionConfig.warm_chain``; 0: off): :mod:`cmax.driver` solves each
        chain's windows in order in one process, passing each the previous one's record as ``previous``."""
        return int(self.config.warm_chain)

    def solve(self, events: Events, t0_s: float, t1_s: float, previous=None) -> EgomotionResult:
        """Rigid motion of the window ``[t0_s, t1_s)`` of ``events`` (already sliced to it); ``previous``: the
        previous window's result (or record) for the warm start (``EgomotionConfig.warm_chain``; ignored
        when that is 0)."""
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._solve(events, t0_s, t1_s, previous)

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None, previous=None) -> EgomotionResult:
        """The driver's solver interface (``cmax.driver.run_windows``)."""
        if sensor_size is not None:
            self.camera.check_sensor_size(sensor_size)
        return self.solve(events, t0_s, t1_s, previous)

    def _solve(self, events: Events, t0_s: float, t1_s: float, previous=None) -> EgomotionResult:
        start = time.perf_counter()
        win = self._prepare(events, t0_s, t1_s)
        if isinstance(win, str):
            return self._flagged(win, len(events), start, t0_s, t1_s)
        counter = [0]
        known = None
        if self.rotation_source is not None:
            rate = self.known_rotation(t0_s, t1_s)
            if rate is None:
                return self._flagged(NO_GYRO, len(events), start, t0_s, t1_s)
            known = rate * win.duration  # rad per window
        fixed = known is not None
        init = (self._flow_start(win.events, t0_s, t1_s, win, counter, known) if self.config.rigid_init == "flow"
                else None)
        if init is not None:
            w0, d0, r0, its = init
            omega, vel, rho, grid, its2, objective = self._rigid_levels(win, w0, d0, r0, counter, fixed_rotation=fixed)
        else:
            omega, its = (known, 0) if fixed else self._solve_rotation(win, counter)
            omega, vel, rho, grid, its2, objective = self._solve_rigid(win, omega, counter, fixed)
        warm = self._warm_start(previous, win) if self.config.warm_chain > 0 else None
        won = 0
        if warm is not None:  # the previous window's answer as a second start: the lower objective wins
            w0, d0, r0 = warm
            w_w, v_w, rho_w, grid_w, its_w, objective_w = self._rigid_levels(
                win, known if fixed else w0, d0, r0, counter, fixed_rotation=fixed)
            its2 += its_w
            if objective_w < objective:
                omega, vel, rho, grid, won = w_w, v_w, rho_w, grid_w, 1
        full, xs, ys, _ = self._full_loss(win)
        zero = np.zeros(xs.shape[0])
        before = full(zero, zero)
        after = full(*RigidField(self.camera, xs, ys, grid).flow(omega, vel, rho))
        h, w = self.shape
        status = "ok"
        if not after < before * (1.0 - self.config.min_improvement):
            vel, rho, status = np.zeros(3), np.zeros_like(rho), "no_motion"
            if fixed:  # the rotation is known all the same: kept, with its own loss
                omega = known
                after = full(*RotationField(self.camera, xs, ys).flow(omega))
            else:
                omega, after = np.zeros(3), before
        dense_rho = grid.dense(np.stack([rho, rho]))[0]
        w_s = omega / win.duration
        # |v| = 1 per second: the per-window inverse depth rho (|v| = 1 per window) times 1 / duration
        rho_s = dense_rho / win.duration
        flow = self._dense().flow(w_s, vel, rho_s, dtype=np.float32)
        extras = {}
        if self.config.warm_chain > 0:  # the next window's warm start (cmax.driver passes it on as ``previous``)
            extras = {"warm_start_won": np.int64(-1 if warm is None else won),
                      "warm_motion": np.concatenate([w_s, vel]).astype(np.float64),
                      "warm_depth_grid": (rho / win.duration).astype(np.float64)}
        return EgomotionResult(float(t0_s), float(t1_s), flow, w_s, vel, rho_s.astype(np.float32), before, after,
                               its + its2, counter[0], time.perf_counter() - start, status, len(events),
                               extras=extras)

    def _warm_start(self, previous, win: _Window):
        """(w, direction, per-patch inverse depth on the first depth grid), per window units, from the previous
        window's ``warm_motion`` / ``warm_depth_grid`` (``previous``: its result or result-file record, with
        ``extras``); None where it has none or they are not a motion (a flagged or still window)."""
        extras = getattr(previous, "extras", None) or {}
        motion, depth = extras.get("warm_motion"), extras.get("warm_depth_grid")
        last = PatchGrid(self.shape, float(self.config.depth_patch_sizes[-1]), "bilinear")
        if motion is None or depth is None:
            return None
        motion, depth = np.asarray(motion, np.float64), np.asarray(depth, np.float64)
        if (motion.shape != (6,) or depth.shape != last.grid_shape or not np.all(np.isfinite(motion))
                or not np.all(np.isfinite(depth)) or not np.linalg.norm(motion[3:]) > 0):
            return None
        first = PatchGrid(self.shape, float(self.config.depth_patch_sizes[0]), "bilinear")
        rho = depth if first.grid_shape == last.grid_shape else first.resample_from(last, np.stack([depth, depth]))[0]
        d = motion[3:] / np.linalg.norm(motion[3:])
        return motion[:3] * win.duration, d, np.maximum(rho, 0.0) * win.duration

    def _solve_rigid(self, win: _Window, omega: np.ndarray, counter, fixed_rotation: bool = False):
        c = self.config
        grid0 = PatchGrid(self.shape, float(c.depth_patch_sizes[0]), "bilinear")
        starts = self._sweep(win, omega, grid0, counter, fixed_rotation)
        # the first depth level from each start; the rest from the best (the rotation / translation
        # ambiguity leaves several close minima; the lowest objective wins)
        firsts = [self._rigid_levels(win, w0, d, r, counter, levels=[0], fixed_rotation=fixed_rotation)
                  for w0, d, r in starts]
        best = min(firsts, key=lambda f: f[5])
        its = sum(f[4] for f in firsts)
        if len(c.depth_patch_sizes) == 1:
            return best[:4] + (its, best[5])
        w, v, r, g, it, objective = self._rigid_levels(win, best[0], best[1], best[2], counter,
                                                       levels=range(1, len(c.depth_patch_sizes)), prev_grid=best[3],
                                                       fixed_rotation=fixed_rotation)
        return w, v, r, g, its + it, objective


def solve_rotation(events: Events, t0_s: float, t1_s: float, camera: PinholeCamera,
                   config: EgomotionConfig = EgomotionConfig()) -> EgomotionResult:
    """Angular velocity of one window (see the module docstring)."""
    return RotationSolver(camera, config).solve(events, t0_s, t1_s)


def solve_egomotion(events: Events, t0_s: float, t1_s: float, camera: PinholeCamera,
                    config: EgomotionConfig = EgomotionConfig()) -> EgomotionResult:
    """Rigid motion of one window (monocular: |v| = 1; see the module docstring)."""
    return EgomotionSolver(camera, config).solve(events, t0_s, t1_s)
