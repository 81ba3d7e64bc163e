"""Per-patch optical flow for one window of events, by minimising the timestamp loss.

Method (deterministic: no random start; the dither below is seeded):

1. Time is normalised over the window, ``tau = (t - t0) / (t1 - t0)``; the solver works in pixels
   per window and returns pixels per second.
2. **Continuity at zero flow.** On integer pixel coordinates the paper's average timestamp
   ``T = St / S1`` jumps when a warped event first spills weight into an empty pixel, so the loss is
   discontinuous at zero flow and a gradient method never leaves it; worse, zero flow touches the
   fewest pixels (one per event) and looks sharper than the true motion. The solver uses
   ``T = St / (S1 + eps)`` with ``eps`` of a few hundredths of an event (a pixel receiving a small
   weight ``w`` has ``T ~ w tau / eps``: continuous in the flow), and a fixed, seeded sub-pixel
   dither of the coordinates (smaller at the fine levels, where it would blur).
3. **No push-out.** Events are splatted into a canvas larger than the sensor by
   ``canvas_margin_px`` on every side and the flow is bounded by that margin, so no flow can lower
   the loss by pushing events out of the image. Each level's loss is divided by a constant (its
   number of touched cells at zero flow): the numbers stay near 1 without making the loss flat near
   zero flow, as a per-evaluation count does.
4. **Search.** The loss landscape of a textured scene has a basin about one texture feature wide,
   so a local method needs a start inside it. A grid of constant flows is scored per patch of the
   first (64 px) grid by :mod:`cmax.patch_scores` (each event's share of the squared average
   timestamp of the cells it lands in, summed over the patch's own events: push-out proof); the best
   over the image, refined by L-BFGS, is the global flow, and each patch with enough events switches
   to its own best where that is clearly better, so several motions are not averaged. The 32 px grid
   searches again (small objects only show there).
5. **Coarse to fine.** Patch grids of decreasing size, each initialised from the coarser field at
   its patch centres; on each finer grid a patch may first take a neighbour's flow where that fits
   its events better (a coarse grid blurs motion boundaries). Each level runs L-BFGS-B (scipy) on the
   analytic gradient of ``L_time / Z + smooth_weight * L_smooth / num_patches`` with the Charbonnier
   smoothness of paper eq. 9 between neighbouring patches (pixels per window). Coarse levels use a
   downscaled image and a deterministic subsample of the events. On the final grid only the patches at
   motion boundaries (a neighbour's flow more than ``final_min_diff_px`` away) and their neighbours are
   optimised, on their own events: where the field is smooth the coarser grid's solution is as good
   (measured) and the finer grid's L-BFGS was a third of the solve.
6. **No motion.** A solution lowering the loss by less than ``min_improvement`` of its zero-flow
   value is replaced by zero flow. Where a full-resolution level before the final one already ends
   worse than zero flow (``no_motion_exit_ratio``), the finer levels are skipped and no motion is
   reported. A solution that does not sharpen the image of warped events (``min_sharpening``) is
   replaced by zero flow too: without the discontinuity of integer coordinates at zero flow, a static
   window's loss can fall by a few per cent for a spurious flow that blurs the image.
7. **Dense output.** The final grid's bilinear field, continued beyond the outermost patch centres
   along their (limited) slope rather than held (``border_extrapolation``), and at motion boundaries
   refined in 8 px blocks, each taking one of its four patch centres' flows where that scores better
   on its events than the bilinear mix (``refine_block_px``): the bilinear ramp across a boundary
   was the largest single error of the piecewise and object scenes. Where the patch flows are an
   affine field up to noise and that field explains the events as well, it is the dense output
   (``affine_max_residual_px``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.optimize import minimize
from threadpoolctl import ThreadpoolController

from ._config import check_field_types
from .events import Events, check_events, check_window, distinct_pixels, without_hot_pixels
from .loss_kernels import TimestampLoss, _image_shape, splat
from .patch_model import MODELS, PatchGrid, PatchSampler
from .patch_scores import constant_patch_scores, patch_scores
from .smoothness import charbonnier_smoothness

__all__ = ["FlowResult", "PatchFlowConfig", "PatchFlowSolver", "patches_at_flow_bound", "solve_patch_flow"]

_CONTROLLER: ThreadpoolController | None = None


def _blas_controller() -> ThreadpoolController:
    global _CONTROLLER
    if _CONTROLLER is None:  # created after numpy/scipy are loaded, so it sees their BLAS
        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER


# Upper bounds of PatchFlowConfig's integer fields, each with its reason (a typo such as 10**30 was taken: the
# search refinement, propagation and context-ring loops ran for ever, a canvas margin asked numpy for an array
# beyond its dimensions, and an integer past int64 failed numpy's isfinite here, or the result file's attribute
# after the whole solve; :func:`cmax._config.check_field_types` holds the other integers to int64). Measured on
# a 30k-event 346 x 260 window (0.15 s with the defaults): 100 propagation rounds 0.4 s, a 101-step search 1.5 s,
# a 2048 px margin 1.4 s.
_EVENTS_BOUND = (10 ** 12, "events: more than any window holds")
_PIXELS_BOUND = (65536, "pixels: wider than any sensor, one patch")
_UPPER_BOUNDS = {
    "patch_size": _PIXELS_BOUND,
    "coarse_patch_sizes": _PIXELS_BOUND,
    "refine_block_px": _PIXELS_BOUND,
    "canvas_margin_px": (2048, "pixels of padding on each side of every level's canvas, and the flow's bound in "
                               "px per window; the default is 48"),
    "max_iter": (100000, "L-BFGS iterations per level; the defaults are 10-20"),
    "level_max_events": _EVENTS_BOUND,
    "search_max_events": _EVENTS_BOUND,
    "propagation_max_events": _EVENTS_BOUND,
    "min_events": _EVENTS_BOUND,
    "search_min_events": _EVENTS_BOUND,
    "min_pixels": (10 ** 12, "distinct pixels: more than any sensor has"),
    "search_steps": (101, "flows per axis of the search grid, each level scores its square; the default is 9"),
    "search_refine_rounds": (64, "each halves the step: 64 reach 2**-64 of the grid spacing"),
    "propagation_rounds": (1000, "rounds over every patch; the default is 2"),
    "final_context_rings": (1000, "rings of patches: more than any grid is wide"),
}


@dataclass(frozen=True)
class PatchFlowConfig:
    """Settings of the patch-flow solver (all recorded as attributes of a result file).

    patch_size: final patch size in pixels. model: "constant" or "bilinear" patch flow.
    coarse_patch_sizes: intermediate grids between the global flow and ``patch_size``.
    level_scales: image scale of each level (global refinement, each coarse grid, final); 1 = full.
    level_max_events: events used at each level (deterministic stride subsample; 0 = all).
    smooth_weight, smooth_eps: Charbonnier smoothness weight and constant (px per window).
    tau_refs: reference times of the loss in normalised window time (more than two: multi-reference).
    eps: offset of the average-timestamp denominator, in units of one event's weight.
    canvas_margin_px: padding of the splatting canvas around the sensor (full-resolution pixels); the
        flow is bounded by it (pixels per window), so no event can leave the canvas.
    dither: per level, the amplitude in pixels of a fixed, seeded sub-pixel dither of the coordinates
        (0: off; finer at the fine levels, where it would blur); dither_seed: its seed.
    max_iter: L-BFGS iterations of each level; ftol: its relative tolerance on the loss.
    min_events: windows with fewer events (and always those of fewer than 2) are flagged ``too_few_events``;
        min_pixels: windows whose events fall on fewer distinct pixels (a hot pixel, a line of them) are
        flagged ``too_few_pixels`` (0: off).
    hot_pixel_factor: events of pixels holding more than this many times the mean events of the window's
        pixels (hot pixels: they fire regardless of motion and dominated the loss) are dropped before the
        window is solved (:func:`cmax.events.without_hot_pixels`; 0: off).
    min_events_per_patch: finer grids are solved only while their patches hold, on average over the
        patches with events, at least this many events (sparse windows keep a coarser field).
    min_improvement: a solution that lowers the loss by less than this fraction of its zero-flow value
        is replaced by zero flow (no motion explains the events as well).
    min_sharpening: a solution whose image of warped events (at the window's middle, bilinear on a
        half-resolution grid, which blurs by about a pixel) has less than this times the variance of
        zero flow's is replaced by zero flow (0 disables it). Measured: static scenes with sub-pixel
        coordinates (``make_window("static")`` seeds 0-5, each event moved by up to 0.5 px) found
        spurious 22-28 px flows lowering the loss by 2.4-6.7 %, at ratios 0.942-0.957 (seed 0 was
        reported as 13 px of motion before this check); the bundled recording's 76 windows with motion
        1.03 or more; the moving synthetic scenes 2.4-2.8. About 0.8 ms per 30k-event window.
    search_range_px, search_steps: constant flows on a ``search_steps`` x ``search_steps`` grid
        within +-``search_range_px`` pixels per window are scored on the first patch grid; the best
        over the image starts the global flow, and each patch with at least ``search_min_events``
        events starts from its own best if that scores ``search_min_gain`` (relative) better than the
        global flow (``search_steps`` < 2 disables the search).
    search_max_events: events scored by the search (deterministic stride subsample of the level's).
    search_scale: the search scores on an image at most this scale of full resolution.
    search_refine_rounds: after the grid, rounds moving each patch's best flow by +-half the grid
        spacing (halving each round) where that scores better: a coarser grid (``search_steps=5``)
        with one round costs 34 scorings instead of 81 (about 20 ms less per solve, slightly less
        accurate on the multi-motion scenes).
    search_levels: further levels (indices into the levels; 1 is the first patch grid, always
        searched) whose patches may switch to a searched flow: small objects show only on finer grids.
    propagation_rounds: on every finer grid, rounds in which a patch may take a neighbour's flow
        (0 disables it); propagation_max_events: events it scores (0 = all; on the search canvas);
        propagation_min_diff_px: only patches with a neighbour whose flow differs by more than this (px
        per window, either component) take part (0: every patch).
    final_min_diff_px: the final grid's L-BFGS moves only the patches with a neighbour whose flow differs
        by more than this (px per window, either component; at motion boundaries) and their
        8-neighbours, on the events that depend on them (0: every patch, on all events).
    final_context_rings: the final grid's boundary L-BFGS evaluates the loss on the events whose four
        bilinear patches include an active patch or one within this many rings (8-neighbourhoods) of
        them. 0 (the default): the events whose flow depends on an active parameter (they reach up to
        one patch spacing beyond the active patches); 1 (before 11:00 UTC, 2026-12-13) evaluated about
        20 % more events at that level for no accuracy gain (means of seeds 0-7 within 0.03 points).
    no_motion_exit_ratio: after the L-BFGS of an intermediate grid (not the first nor the final one; the
        32 px grid by default), if its data term (objective less smoothness) is at least this times its
        zero-flow loss, the finer levels are skipped and no motion is reported (the final answer would
        fail ``min_improvement`` anyway). Measured there: the static scene 1.14-1.15 (its solve about
        35 % faster), the bundled recording's 79 30 ms windows at most 0.98 (those above 0.95 end as no
        motion by ``min_improvement``), the moving scenes 0.6-0.7. 0 disables it.
    refine_block_px, refine_min_diff_px, refine_min_gain: at a motion boundary the bilinear model ramps
        from one side's flow to the other's over a patch (2.5-3 points of the piecewise scene's relative
        AEE). The dense output is refined there in blocks of ``refine_block_px`` pixels (reduced to its
        largest common divisor with ``patch_size / 2``, so that a block lies in one cell of four patch
        centres; off for an odd ``patch_size``): in cells whose four
        centres' flows differ by more than ``refine_min_diff_px`` (px per window, either component), a
        block takes the flow of one of the four centres instead of their bilinear mix where that scores
        ``refine_min_gain`` (relative) better on the block's own events (:mod:`cmax.patch_scores` of the
        five fields on the final level's events near those cells). Only the dense output changes, not
        the patch parameters nor the reported losses (0 disables it). About 4 ms per 30k-event window
        with a boundary.
    border_extrapolation: the bilinear model holds the outermost patch centres' flow out to the image
        border (half a patch), where a rotation's field keeps changing: 2-3x the interior error there.
        With this, the dense output and the final grid's patches that its L-BFGS leaves alone (the
        coarser grid's field resampled) continue the outermost three centres' slope beyond them, limited
        (minmod: a trend continues, noise or a turn does not). The L-BFGS levels keep the clamped model
        (extrapolating there made the rotation scene worse, and could push events off the canvas).
    affine_max_residual_px, affine_max_loss_increase: where the solved patch flows are an affine field
        up to noise, the dense output is that field (least squares over the patches with at least
        ``min_events_per_patch`` events): accepted when 90 % of those patches lie within
        ``affine_max_residual_px`` (px per window) of it and its timestamp loss (the reported one) is at
        most ``affine_max_loss_increase`` (relative) above the patch field's. A rotation's or a
        translation's field is affine; per-patch noise and the border then average out (synthetic
        rotation 5.5 -> 3.8 %). Only the dense output changes (``affine_max_residual_px`` = 0 disables it).
    """

    patch_size: int = 16
    model: str = "bilinear"
    coarse_patch_sizes: tuple[int, ...] = (64, 32)
    level_scales: tuple[float, ...] = (0.25, 0.25, 1.0, 1.0)
    level_max_events: tuple[int, ...] = (4000, 4000, 0, 0)
    smooth_weight: float = 0.003
    smooth_eps: float = 0.05
    tau_refs: tuple[float, ...] = (0.0, 1.0)
    eps: float = 0.05
    canvas_margin_px: int = 48
    dither: tuple[float, ...] = (0.7, 0.7, 0.5, 0.5)
    dither_seed: int = 0
    max_iter: tuple[int, ...] = (20, 20, 15, 10)
    ftol: float = 1e-6
    min_events: int = 100
    min_pixels: int = 32
    hot_pixel_factor: float = 50.0
    min_improvement: float = 0.05
    min_sharpening: float = 1.0
    min_events_per_patch: float = 20.0
    search_range_px: float = 24.0
    search_steps: int = 9
    search_max_events: int = 4000
    search_scale: float = 0.5
    search_min_events: int = 100
    search_refine_rounds: int = 0
    search_min_gain: float = 0.02
    search_levels: tuple[int, ...] = (2,)
    propagation_rounds: int = 2
    propagation_max_events: int = 15000
    propagation_min_diff_px: float = 2.0
    final_min_diff_px: float = 2.0
    refine_block_px: int = 8
    refine_min_gain: float = 0.02
    refine_min_diff_px: float = 4.0
    border_extrapolation: bool = True
    affine_max_residual_px: float = 1.5
    affine_max_loss_increase: float = 0.015
    final_context_rings: int = 0
    no_motion_exit_ratio: float = 1.05

    def __post_init__(self) -> None:
        check_field_types(self, _UPPER_BOUNDS)  # (and every integer within int64)
        if self.dither_seed < 0:  # (numpy's bare "expected non-negative integer" when the solver was made)
            raise ValueError(f"PatchFlowConfig.dither_seed must be an integer >= 0, got {self.dither_seed!r}")
        if self.model not in MODELS:
            raise ValueError(f"unknown patch model {self.model!r}; use one of {MODELS}")
        if self.patch_size < 1 or any(s < 1 for s in self.coarse_patch_sizes):
            raise ValueError("patch sizes must be >= 1 pixel")
        if len(self.level_scales) != len(self.coarse_patch_sizes) + 2:
            raise ValueError(f"level_scales needs {len(self.coarse_patch_sizes) + 2} entries (global, "
                             f"each coarse grid, final), got {len(self.level_scales)}")
        if any(not (0 < s <= 1) for s in self.level_scales + (self.search_scale,)):
            raise ValueError("level and search scales must be in (0, 1]")
        if len(self.tau_refs) < 1:
            raise ValueError("at least one reference time is needed")
        if not all(np.isfinite(t) for t in self.tau_refs):
            raise ValueError(f"tau_refs must be finite, got {self.tau_refs}")
        if not all(0 <= t <= 1 for t in self.tau_refs):  # (outside, |tau_ref - tau| > 1: the flow's bound by the
            # margin no longer kept the warped events on the canvas, whose loss drops them)
            raise ValueError(f"PatchFlowConfig.tau_refs must hold times in [0, 1] (normalised window time: 0 its "
                             f"start, 1 its end), got {self.tau_refs!r}")
        for name in ("ftol", "min_events", "min_events_per_patch", "search_steps"):
            value = getattr(self, name)
            number = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
            if not (number and np.isfinite(value) and value >= 0):
                raise ValueError(f"PatchFlowConfig.{name} must be a finite number >= 0, got {value!r}")
        outside = [k for k in self.search_levels if not 1 <= k < len(self.level_scales)]
        if outside:  # (such an entry was ignored: no level was searched for it)
            raise ValueError(f"PatchFlowConfig.search_levels {self.search_levels} holds {outside}, not a patch level: "
                             f"with {len(self.coarse_patch_sizes)} coarse grid(s) the patch levels are 1 (the "
                             f"first, always searched) to {len(self.level_scales) - 1} (the final grid)")
        if len(self.max_iter) != len(self.level_scales):
            raise ValueError(f"max_iter needs one entry per level ({len(self.level_scales)}), got {self.max_iter}")
        if len(self.level_max_events) != len(self.level_scales):
            raise ValueError(f"level_max_events needs one entry per level ({len(self.level_scales)})")
        if min(self.max_iter) < 1 or min(self.level_max_events) < 0 or self.search_range_px < 0:
            raise ValueError("max_iter must be >= 1, level_max_events >= 0, search_range_px >= 0")
        if len(self.dither) != len(self.level_scales):
            raise ValueError(f"dither needs one entry per level ({len(self.level_scales)})")
        if not (self.eps >= 0 and self.smooth_weight >= 0 and self.smooth_eps > 0 and min(self.dither) >= 0):
            raise ValueError("eps, smooth_weight and dither must be >= 0 and smooth_eps > 0")
        if not self.canvas_margin_px > 0 or not np.isfinite(self.canvas_margin_px):
            raise ValueError("canvas_margin_px must be a finite number > 0 (it also bounds the flow, px per window)")
        if max(self.dither) > self.canvas_margin_px:  # (a dither of 1e9 px put every event off the canvas: "ok",
            # zero flow)
            raise ValueError(f"PatchFlowConfig.dither must hold amplitudes in [0, canvas_margin_px = "
                             f"{self.canvas_margin_px}] pixels (a sub-pixel dither; wider, the events leave the "
                             f"canvas), got {self.dither!r}")
        if self.search_range_px > self.canvas_margin_px:
            raise ValueError("search_range_px must not exceed canvas_margin_px")
        if self.refine_block_px < 0 or not self.refine_min_diff_px >= 0:
            raise ValueError("refine_block_px and refine_min_diff_px must be >= 0")
        if not (self.propagation_min_diff_px >= 0 and self.final_min_diff_px >= 0):
            raise ValueError("propagation_min_diff_px and final_min_diff_px must be >= 0")
        if not (self.min_sharpening >= 0 and math.isfinite(self.min_sharpening)):
            raise ValueError(f"min_sharpening must be a finite number >= 0, got {self.min_sharpening}")
        if self.final_context_rings < 0 or not self.no_motion_exit_ratio >= 0:
            raise ValueError("final_context_rings and no_motion_exit_ratio must be >= 0")
        if not self.min_pixels >= 0:
            raise ValueError(f"min_pixels must be >= 0 (0: off), got {self.min_pixels}")
        if not (self.hot_pixel_factor >= 0 and math.isfinite(self.hot_pixel_factor)):
            raise ValueError(f"PatchFlowConfig.hot_pixel_factor must be a finite number >= 0 (0: off), got "
                             f"{self.hot_pixel_factor!r}")
        # (each was taken: a negative event count as 0, all events or no minimum; a negative min_improvement
        # reported a solution that raised the loss as motion, one above 1 reported no motion for every window; a
        # negative gain switched a patch or a block to a flow that scores worse; a negative
        # affine_max_loss_increase asked the affine field to beat the patch field; a negative number of search
        # refinement or propagation rounds ran none, as 0, and a negative affine_max_residual_px turned the affine
        # output off, as 0)
        for name in ("search_max_events", "propagation_max_events", "search_min_events", "affine_max_loss_increase",
                     "search_refine_rounds", "propagation_rounds", "affine_max_residual_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"PatchFlowConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("min_improvement", "search_min_gain", "refine_min_gain"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"PatchFlowConfig.{name} must be a fraction in [0, 1], got {getattr(self, name)!r}")
        if not isinstance(self.border_extrapolation, (bool, np.bool_)):  # (the string "False" was taken as True)
            raise ValueError(f"PatchFlowConfig.border_extrapolation must be True or False, got "
                             f"{self.border_extrapolation!r}")

    def to_attrs(self) -> dict:
        """Flat dict of plain values, for HDF5 attributes."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class FlowResult:
    """The solver's answer for one window.

    flow_px_per_s: (2, H, W) float32 dense flow (dx, dy) in pixels per second.
    patch_flow_px_per_s: (2, gh, gw) float32 per-patch parameters in pixels per second.
    loss_before / loss_after: the timestamp loss (smoothness excluded) at zero flow and at the
        solution, full resolution, with the largest dither, divided by the number of cells touched at
        zero flow.
    iterations / evaluations: L-BFGS iterations and loss evaluations over all levels.
    """

    t0_s: float
    t1_s: float
    flow_px_per_s: np.ndarray
    patch_flow_px_per_s: np.ndarray
    loss_before: float
    loss_after: float
    iterations: int
    evaluations: int
    seconds: float
    status: str
    num_events: int
    extras: dict = field(default_factory=dict)

    def extra_arrays(self) -> dict:
        """Per-window arrays beyond the dense flow (for the result file)."""
        return {"patch_flow_px_per_s": self.patch_flow_px_per_s, "evaluations": np.int64(self.evaluations),
                **self.extras}


@dataclass
class _Level:
    """One level's data: events in canvas coordinates of a downscaled image, and its loss."""

    grid: PatchGrid | None  # None: no patch model (the egomotion solvers' rotation levels)
    scale: float
    loss: TimestampLoss
    x: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    pol: np.ndarray
    sampler: PatchSampler | None
    index: int = 0
    z: float = 1.0
    zero_loss: float = float("nan")
    _field: tuple | None = None
    cache: dict = field(default_factory=dict)  # per-level values computed once (owners, scoring subsets)

    def field_loss(self, params: np.ndarray):
        """Loss / z and its gradient (2 * num_patches,) with respect to the flattened patch parameters
        (full-resolution px per window): the patch model's flow, the loss and the chain rule fused in
        one kernel call (:meth:`cmax.loss_kernels.TimestampLoss.linear_field`)."""
        if self._field is None:
            idx = np.ascontiguousarray(self.sampler.idx)
            wts = np.ascontiguousarray(self.sampler.wts * self.scale)
            self._field = (idx, wts)
        idx, wts = self._field
        value, grad = self.loss.linear_field(self.x, self.y, self.tau, self.pol, idx, wts, idx, wts, params,
                                             self.sampler.num_patches)
        return value / self.z, grad / self.z

    def time_loss(self, u: np.ndarray, v: np.ndarray, grad: bool = True):
        """Loss / z (and gradient in full-resolution px per window) for full-resolution flows."""
        s = self.scale
        if not grad:
            return self.loss(self.x, self.y, self.tau, self.pol, u * s, v * s, grad=False) / self.z
        value, gu, gv = self.loss(self.x, self.y, self.tau, self.pol, u * s, v * s)
        return value / self.z, gu * (s / self.z), gv * (s / self.z)


class PatchFlowSolver:
    """Reusable solver for one sensor size (keeps the loss workspaces between windows)."""

    def __init__(self, sensor_size: tuple[int, int], config: PatchFlowConfig = PatchFlowConfig()) -> None:
        size = _image_shape(sensor_size)
        if size is None:  # (a float such as 60.7 was truncated, a third entry ignored)
            raise ValueError(f"sensor size must be positive: two whole numbers (height, width), got {sensor_size!r}")
        self.shape = size
        self.config = config
        self._losses: dict[tuple[int, int], TimestampLoss] = {}

    def _loss(self, shape: tuple[int, int]) -> TimestampLoss:
        if shape not in self._losses:
            c = self.config
            self._losses[shape] = TimestampLoss(shape, c.tau_refs, c.eps, normalize=False)
        return self._losses[shape]

    def _make_level(self, grid: PatchGrid | None, scale: float, x, y, tau, pol, max_events: int | None,
                    cache: dict | None = None, key=None) -> _Level:
        """Events (full-res coordinates) mapped onto the padded canvas of an image scaled by ``scale``.

        With ``cache`` (a dict) and ``key`` (naming the coordinates: scale, subsample and dither), the
        canvas coordinates and the normalisation of an earlier level with the same key are reused (two
        levels on one canvas differ only in their patch grid).
        """
        h, w = self.shape
        n = x.shape[0]
        stride = max(1, int(np.ceil(n / max_events))) if max_events else 1
        sel = slice(None, None, stride)
        m = self.config.canvas_margin_px
        shape = (max(1, int(np.ceil((h + 2 * m) * scale))), max(1, int(np.ceil((w + 2 * m) * scale))))
        loss = self._loss(shape)
        if cache is not None and key in cache:
            xs, ys, ts, ps, z, zero_loss = cache[key]
        else:
            # full-res pixel coordinate x -> canvas coordinate (x + m + 0.5) * scale - 0.5
            xs = np.ascontiguousarray((x[sel] + m + 0.5) * scale - 0.5)
            ys = np.ascontiguousarray((y[sel] + m + 0.5) * scale - 0.5)
            ts, ps = np.ascontiguousarray(tau[sel]), np.ascontiguousarray(pol[sel])
            value = loss.zero_flow(xs, ys, ts, ps)
            z = max(1.0, float(loss.last_touched))
            zero_loss = value / z
            if cache is not None:
                cache[key] = (xs, ys, ts, ps, z, zero_loss)
        level = _Level(grid, scale, loss, xs, ys, ts, ps, None if grid is None else grid.sampler(x[sel], y[sel]))
        level.z = z
        level.zero_loss = zero_loss
        return level

    def _extrapolates(self, grid: PatchGrid) -> bool:
        return self.config.border_extrapolation and grid.model == "bilinear"

    def _resample(self, fine: PatchGrid, coarse: PatchGrid, coarse_params: np.ndarray) -> np.ndarray:
        """Parameters on ``fine`` from ``coarse``'s: its field at ``fine``'s patch centres."""
        if not self._extrapolates(coarse):
            return fine.resample_from(coarse, coarse_params)
        gh, gw = fine.grid_shape
        cy = (np.arange(gh) + 0.5) * fine.patch_size - 0.5
        cx = (np.arange(gw) + 0.5) * fine.patch_size - 0.5
        return _field_on(coarse, coarse_params, cy, cx)

    def _dense(self, grid: PatchGrid, params: np.ndarray) -> np.ndarray:
        """The (2, H, W) field of ``grid``'s parameters at every pixel centre."""
        if not self._extrapolates(grid):
            return grid.dense(params)
        return _dense_extrapolated(grid, params)

    def _objective(self, level: _Level, counter: list):
        c = self.config
        gshape = (2,) + level.grid.grid_shape
        npatch = gshape[1] * gshape[2]

        def fun(theta):
            counter[0] += 1
            loss, grad = level.field_loss(theta)
            if c.smooth_weight > 0 and npatch > 1:
                # adds the smoothness gradient to ``grad`` in place (charbonnier_smoothness, one numba call)
                loss += _smoothness_into(theta.reshape(gshape), c.smooth_eps, c.smooth_weight / npatch,
                                         grad.reshape(gshape))
            return loss, grad

        return fun

    def _minimize(self, level: _Level, start: np.ndarray, counter: list):
        c = self.config
        # |flow| <= canvas margin: no event can be pushed off the canvas (whose loss it would lower)
        bound = float(c.canvas_margin_px)
        start = np.clip(start.ravel(), -bound, bound)
        res = minimize(self._objective(level, counter), start, jac=True, method="L-BFGS-B",
                       bounds=[(-bound, bound)] * start.size,
                       options={"maxiter": c.max_iter[level.index], "ftol": c.ftol, "gtol": 1e-10,
                                "maxcor": 10})
        return res.x.reshape((2,) + level.grid.grid_shape), float(res.fun), int(res.nit)

    def _no_motion(self, level: _Level, params: np.ndarray, fun: float) -> bool:
        """Whether ``level``'s L-BFGS solution (objective ``fun``) explains its events worse than zero flow
        by ``no_motion_exit_ratio``: its data term (``fun`` less the smoothness) against the level's
        zero-flow loss."""
        c = self.config
        if not c.no_motion_exit_ratio > 0:
            return False
        npatch = params.size // 2
        smooth = 0.0
        if c.smooth_weight > 0 and npatch > 1:
            smooth = charbonnier_smoothness(params.reshape((2,) + level.grid.grid_shape), c.smooth_eps,
                                            c.smooth_weight / npatch)[0]
        return fun - smooth >= level.zero_loss * c.no_motion_exit_ratio

    def _minimize_boundaries(self, level: _Level, params: np.ndarray, counter: list) -> tuple[np.ndarray, int]:
        """The final level's L-BFGS on the patches at motion boundaries only.

        Active: the patches with a 4-neighbour whose flow differs by more than ``final_min_diff_px``
        (either component), and their 8-neighbours. Only their parameters move; the loss is evaluated on
        the events whose flow depends on an active parameter (and on those of ``final_context_rings``
        rings of patches around them). Elsewhere the field is smooth and the coarser grid's
        solution (resampled) stands: a finer grid there only added noise (measured: rotation scene 5.9
        -> 5.8 %, mean of seeds 0-7) and cost a third of the solve. Returns (parameters, iterations).
        """
        c = self.config
        gh, gw = level.grid.grid_shape
        p = params.reshape(2, gh, gw)
        active = _dilate(_boundaries(p, c.final_min_diff_px))
        if not active.any():
            return params, 0
        ring = active
        for _ in range(c.final_context_rings):
            ring = _dilate(ring)
        sel = np.any(ring.ravel()[level.sampler.idx], axis=1)
        sub = _subset(level, sel)
        # the level's objective (data / z + smoothness) times z / (the subset's cells at zero flow): of
        # order one like the other levels' (L-BFGS's ftol is relative to max(|f|, 1))
        sub.loss.zero_flow(sub.x, sub.y, sub.tau, sub.pol)
        factor = level.z / max(1.0, float(sub.loss.last_touched))
        ai = np.flatnonzero(np.concatenate([active.ravel(), active.ravel()]))
        full = params.ravel().astype(np.float64)
        fun = self._objective(sub, counter)

        def restricted(x):
            theta = full.copy()
            theta[ai] = x
            value, grad = fun(theta)
            return value * factor, grad[ai] * factor

        bound = float(c.canvas_margin_px)
        res = minimize(restricted, np.clip(full[ai], -bound, bound), jac=True, method="L-BFGS-B",
                       bounds=[(-bound, bound)] * ai.size,
                       options={"maxiter": c.max_iter[level.index], "ftol": c.ftol, "gtol": 1e-10, "maxcor": 10})
        full[ai] = res.x
        return full.reshape(params.shape), int(res.nit)

    def _refine_boundaries(self, level: _Level, events: Events, params: np.ndarray, dense: np.ndarray,
                           counter: list) -> np.ndarray:
        """The dense (2, H, W) field ``dense`` of the final grid's ``params`` with each
        ``refine_block_px`` block at a motion boundary switched to one of its four patch centres' flows
        where that scores better on the block's events (see ``PatchFlowConfig.refine_block_px``)."""
        c = self.config
        grid = level.grid
        gh, gw = grid.grid_shape
        if gh < 2 or gw < 2:
            return dense
        h, w = self.shape
        bsz = _refine_block(c)
        p = params.reshape(2, gh, gw)
        # per cell of four centres (keyed by its first centre, as the sampler's idx[:, 0]): their spread
        quad = np.stack([p[:, :-1, :-1], p[:, :-1, 1:], p[:, 1:, :-1], p[:, 1:, 1:]])  # (4, 2, gh-1, gw-1)
        spread = np.zeros((gh, gw))
        spread[:-1, :-1] = (quad.max(axis=0) - quad.min(axis=0)).max(axis=0)
        cell_ok = spread.ravel() > c.refine_min_diff_px
        if not cell_ok.any():
            return dense
        idx = level.sampler.idx  # (N, 4): the four centres of each event
        eligible = cell_ok[idx[:, 0]]
        # score on the eligible events and those of the patches around them (whose warped events share
        # cells with them)
        near = np.zeros((gh, gw), bool)
        ok2 = cell_ok.reshape(gh, gw)
        near[:-1, :-1] |= ok2[:-1, :-1]
        near[:-1, 1:] |= ok2[:-1, :-1]
        near[1:, :-1] |= ok2[:-1, :-1]
        near[1:, 1:] |= ok2[:-1, :-1]
        in_sel = _dilate(near).ravel()[idx[:, 0]]
        sel = np.flatnonzero(in_sel)
        sub = _subset(level, in_sel) if sel.size < idx.shape[0] else level
        n = len(events)
        stride = max(1, int(np.ceil(n / c.level_max_events[level.index]))) if c.level_max_events[level.index] else 1
        ex = np.asarray(events.x[::stride], np.float64)[sel]
        ey = np.asarray(events.y[::stride], np.float64)[sel]
        bh, bw = -(-h // bsz), -(-w // bsz)
        block = (np.clip(np.floor(ey / bsz).astype(np.int64), 0, bh - 1) * bw
                 + np.clip(np.floor(ex / bsz).astype(np.int64), 0, bw - 1))
        el = eligible[sel]
        mark = np.zeros(bh * bw, bool)
        mark[block[el]] = True
        blocks = np.flatnonzero(mark)
        nb = blocks.shape[0]
        if nb == 0:
            return dense
        lut = np.full(bh * bw, nb, np.int64)  # the ineligible events are splatted, scored to a dropped slot
        lut[blocks] = np.arange(nb)
        owner = np.where(el, lut[block], nb)
        si = idx[sel]
        pf = p.reshape(2, gh * gw)
        bu, bv = sub.sampler.flow(params)
        u = np.vstack([pf[0][si].T, bu[None]])
        v = np.vstack([pf[1][si].T, bv[None]])
        scores = patch_scores(sub.x, sub.y, sub.tau, sub.pol, u * sub.scale, v * sub.scale, owner, nb + 1,
                              (sub.loss.height, sub.loss.width), c.eps)[:, :nb]
        counter[0] += 5
        best = np.argmin(scores[:4], axis=0)
        gain = scores[best, np.arange(nb)] < scores[4] * (1.0 - c.refine_min_gain)
        if not gain.any():
            return dense
        # the chosen centre of each switched block, from the block's first pixel (a block lies in one cell)
        gb = blocks[gain]
        r0 = (gb // bw) * bsz
        c0 = (gb % bw) * bsz
        a = np.minimum(np.floor(np.clip((r0 + 0.5) / grid.patch_size - 0.5, 0, gh - 1)).astype(np.int64), gh - 2)
        b = np.minimum(np.floor(np.clip((c0 + 0.5) / grid.patch_size - 0.5, 0, gw - 1)).astype(np.int64), gw - 2)
        k = best[gain]
        node = (a + k // 2) * gw + b + k % 2
        new_u = np.full(bh * bw, np.nan)
        new_v = np.full(bh * bw, np.nan)
        new_u[gb] = pf[0][node]
        new_v[gb] = pf[1][node]
        pix = (np.arange(h) // bsz)[:, None] * bw + (np.arange(w) // bsz)[None, :]
        mu = new_u[pix]
        has = np.isfinite(mu)
        out = dense.copy()
        out[0][has] = mu[has]
        out[1][has] = new_v[pix][has]
        return out

    def _affine_dense(self, grid: PatchGrid, events: Events, params: np.ndarray, report: _Level,
                      loss_after: float) -> np.ndarray | None:
        """The (2, H, W) affine field fitted to the patch flows, where it explains them (see
        ``PatchFlowConfig.affine_max_residual_px``); else None."""
        c = self.config
        if not c.affine_max_residual_px > 0:
            return None
        gh, gw = grid.grid_shape
        ps = grid.patch_size
        x = np.asarray(events.x, np.float64)
        y = np.asarray(events.y, np.float64)
        cell = (np.clip(np.floor(y / ps), 0, gh - 1).astype(np.int64) * gw
                + np.clip(np.floor(x / ps), 0, gw - 1).astype(np.int64))
        used = np.bincount(cell, minlength=gh * gw) >= c.min_events_per_patch
        if used.sum() < 6:
            return None
        cy, cx = np.meshgrid((np.arange(gh) + 0.5) * ps - 0.5, (np.arange(gw) + 0.5) * ps - 0.5, indexing="ij")
        scale = float(max(self.shape))
        design = np.stack([np.ones(used.sum()), cx.ravel()[used] / scale, cy.ravel()[used] / scale], axis=1)
        p = params.reshape(2, gh * gw)[:, used]
        coef = np.linalg.lstsq(design, p.T, rcond=None)[0]  # (3, 2)
        resid = np.hypot(*(p - (design @ coef).T))
        if np.quantile(resid, 0.9) > c.affine_max_residual_px:
            return None
        # the data must agree: the affine field's loss (per-event flows) within a margin of the patch field's
        u = coef[0, 0] + (x * coef[1, 0] + y * coef[2, 0]) / scale
        v = coef[0, 1] + (x * coef[1, 1] + y * coef[2, 1]) / scale
        if float(report.time_loss(u, v, grad=False)) > loss_after * (1.0 + c.affine_max_loss_increase):
            return None
        h, w = self.shape
        yy = np.arange(h, dtype=np.float64)[:, None] / scale
        xx = np.arange(w, dtype=np.float64)[None, :] / scale
        return np.stack([coef[0, k] + xx * coef[1, k] + yy * coef[2, k] for k in range(2)])

    def _patch_scores(self, level: _Level, u: np.ndarray, v: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Per-patch scores (K, num_patches) of K fields of per-event flows ``u, v`` (K, N), in
        full-resolution px per window, on ``level`` (see :mod:`cmax.patch_scores`)."""
        s = level.scale
        gh, gw = level.grid.grid_shape
        return patch_scores(level.x, level.y, level.tau, level.pol, np.atleast_2d(u) * s, np.atleast_2d(v) * s,
                            owner, gh * gw, (level.loss.height, level.loss.width), self.config.eps)

    @staticmethod
    def _owner(level: _Level) -> np.ndarray:
        """The patch each event belongs to (the largest weight of the patch model; cached per level)."""
        if "owner" not in level.cache:
            level.cache["owner"] = level.sampler.idx[np.arange(level.x.shape[0]), np.argmax(level.sampler.wts, axis=1)]
        return level.cache["owner"]

    def _propagate(self, level: _Level, params: np.ndarray, counter) -> np.ndarray:
        """Let each patch take a 4-neighbour's flow where that scores better on its own events.

        A coarser grid blurs motion boundaries: patches next to one start from a compromise flow,
        often outside the basin of their true flow, which a neighbour across the old boundary holds.
        Each round scores five fields (own flow; the left, right, upper, lower neighbour's) with
        :meth:`_patch_scores` and keeps, per patch, the best (a change needs ``search_min_gain``).
        Only patches with a neighbour whose flow differs by more than ``propagation_min_diff_px``
        (either component) may change, and only their events and their neighbours' are scored (in a
        smooth field, no patch is a candidate and nothing is scored).
        """
        c = self.config
        gh, gw = level.grid.grid_shape
        npatch = gh * gw
        level, owner = self._scoring_level(level, c.propagation_max_events)
        p = params.copy()
        for _ in range(c.propagation_rounds):
            fields = [p]
            for axis, shift in ((2, 1), (2, -1), (1, 1), (1, -1)):
                q = np.roll(p, shift, axis=axis)
                edge = [slice(None)] * 3
                edge[axis] = 0 if shift == 1 else -1
                q[tuple(edge)] = p[tuple(edge)]  # no wrap-around: border patches keep their own flow
                fields.append(q)
            stacked = np.stack([f.reshape(2, -1) for f in fields])  # (5, 2, P)
            candidate = _boundaries(p, c.propagation_min_diff_px).ravel()
            if not candidate.any():
                break
            # the candidates' events and their neighbours' (whose warped events share cells with them)
            near = candidate.reshape(gh, gw).copy()
            near[1:] |= candidate.reshape(gh, gw)[:-1]
            near[:-1] |= candidate.reshape(gh, gw)[1:]
            near[:, 1:] |= near[:, :-1].copy()
            near[:, :-1] |= near[:, 1:].copy()
            sel = near.ravel()[owner]
            sub = level if sel.all() else _subset(level, sel)
            sub_owner = owner if sel.all() else owner[np.flatnonzero(sel)]
            flows = [sub.sampler.flow(f) for f in fields]
            scores = self._patch_scores(sub, np.stack([f[0] for f in flows]), np.stack([f[1] for f in flows]),
                                        sub_owner)
            counter[0] += len(fields)
            best = np.argmin(scores, axis=0)
            gain = candidate & (scores[best, np.arange(npatch)] < scores[0] * (1.0 - c.search_min_gain))
            choice = np.where(gain, best, 0)
            if not choice.any():
                break
            p = stacked[choice, :, np.arange(npatch)].T.reshape(p.shape)
        return p

    def _scoring_level(self, level: _Level, max_events: int) -> tuple[_Level, np.ndarray]:
        """``level``'s events for the discrete scores: at most ``max_events`` of them (stride
        subsample; 0 = all), on a canvas at most ``search_scale`` of full resolution (it stays in
        cache); and the patch each belongs to."""
        key = ("scoring", max_events)
        if key not in level.cache:
            level.cache[key] = self._make_scoring_level(level, max_events)
        return level.cache[key]

    def _make_scoring_level(self, level: _Level, max_events: int) -> tuple[_Level, np.ndarray]:
        c = self.config
        stride = max(1, int(np.ceil(level.x.shape[0] / max_events))) if max_events else 1
        scale = min(level.scale, c.search_scale)
        ratio = scale / level.scale
        h, w = self.shape
        m = c.canvas_margin_px
        shape = (max(1, int(np.ceil((h + 2 * m) * scale))), max(1, int(np.ceil((w + 2 * m) * scale))))
        sel = slice(None, None, stride)
        sampler = PatchSampler(level.sampler.idx[sel], level.sampler.wts[sel], level.sampler.num_patches)
        sub = _Level(level.grid, scale, self._loss(shape), (level.x[sel] + 0.5) * ratio - 0.5,
                     (level.y[sel] + 0.5) * ratio - 0.5, level.tau[sel], level.pol[sel], sampler)
        return sub, self._owner(level)[sel]

    def _search(self, level: _Level, counter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per patch of ``level``, the best constant flow and its score (:meth:`_patch_scores`).

        A grid of ``search_steps`` x ``search_steps`` flows within +-``search_range_px`` is scored
        first; then ``search_refine_rounds`` rounds move each patch's best by +-half the spacing
        (halving each round) where that scores better.
        Returns the global best grid flow (2,) (the grid flow best over the whole image), and per
        patch the best flow (P, 2) and its score (P,).
        """
        c = self.config
        offsets = np.linspace(-c.search_range_px, c.search_range_px, c.search_steps)
        flows = np.array([(du, dv) for dv in offsets for du in offsets])
        sub, owner = self._scoring_level(level, c.search_max_events)
        gh, gw = sub.grid.grid_shape
        scores = constant_patch_scores(sub.x, sub.y, sub.tau, sub.pol, flows * sub.scale, owner, gh * gw,
                                       (sub.loss.height, sub.loss.width), c.eps)
        counter[0] += flows.shape[0]
        glob = flows[np.argmin(scores.sum(axis=1))]
        best_k = np.argmin(scores, axis=0)
        best, best_score = flows[best_k].copy(), scores[best_k, np.arange(scores.shape[1])]
        step = (offsets[1] - offsets[0]) / 2.0 if c.search_steps > 1 else 0.0
        for _ in range(c.search_refine_rounds):
            shifts = [(i * step, j * step) for j in (-1, 0, 1) for i in (-1, 0, 1) if (i, j) != (0, 0)]
            fields = [best + np.array(d) for d in shifts]  # (P, 2) each: a different flow per patch
            u = np.stack([f[owner, 0] for f in fields])
            v = np.stack([f[owner, 1] for f in fields])
            sc = self._patch_scores(sub, u, v, owner)
            counter[0] += len(fields)
            k = np.argmin(sc, axis=0)
            better = sc[k, np.arange(sc.shape[1])] < best_score
            idx = np.flatnonzero(better)
            best[idx] = np.array(shifts)[k[idx]] + best[idx]
            best_score[idx] = sc[k[idx], idx]
            step /= 2.0
        return glob, best, best_score

    def _switch(self, level: _Level, params: np.ndarray, best: np.ndarray, best_score: np.ndarray,
                counter) -> np.ndarray:
        """Per patch with at least ``search_min_events`` events, take its searched flow where it
        scores ``search_min_gain`` (relative) better than the patch's current flow."""
        c = self.config
        gh, gw = level.grid.grid_shape
        enough = np.bincount(self._owner(level), minlength=gh * gw) >= c.search_min_events
        sub, owner = self._scoring_level(level, c.search_max_events)
        current = self._patch_scores(sub, *sub.sampler.flow(params), owner)[0]
        counter[0] += 1
        switch = enough & (best_score < current * (1.0 - c.search_min_gain))
        out = params.reshape(2, gh * gw).copy()
        out[:, switch] = best[switch].T
        return out.reshape(params.shape)

    def _start(self, levels: list[_Level], counter) -> tuple[np.ndarray, int]:
        """Initial parameters of the first patch grid, and the iterations spent to find them.

        The global flow is the searched flow (the grid includes zero where ``search_steps`` is odd) that scores
        best over the whole
        image, refined by L-BFGS at level 0; then every patch of the first grid may switch to its own best searched flow
        (:meth:`_switch`), so a scene with several motions is not pulled to their average.
        """
        c = self.config
        first = levels[1] if len(levels) > 1 else levels[0]
        if c.search_steps < 2:
            glob, _, it = self._minimize(levels[0], np.zeros(2), counter)
            return first.grid.resample_from(levels[0].grid, glob), it
        start, best, best_score = self._search(first, counter)
        glob, _, it = self._minimize(levels[0], start, counter)
        params = first.grid.resample_from(levels[0].grid, glob)
        if len(levels) > 1:
            params = self._switch(first, params, best, best_score, counter)
        return params, it

    def solve(self, events: Events, t0_s: float, t1_s: float) -> FlowResult:
        """Solve one window ``[t0_s, t1_s)`` of ``events`` (already sliced to the window).

        BLAS is held to one thread meanwhile: L-BFGS-B's small dense products gain nothing from
        threads, and on a busy machine OpenBLAS's spinning threads made them 100x slower.
        """
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._solve(events, t0_s, t1_s)

    def _solve(self, events: Events, t0_s: float, t1_s: float) -> FlowResult:
        start = time.perf_counter()
        check_events(events)
        c = self.config
        h, w = self.shape
        final_grid = PatchGrid(self.shape, float(c.patch_size), c.model)
        gh, gw = final_grid.grid_shape
        n = num_events = len(events)
        duration = float(t1_s) - float(t0_s)

        def flagged(status: str) -> FlowResult:
            return FlowResult(float(t0_s), float(t1_s), np.zeros((2, h, w), np.float32),
                              np.zeros((2, gh, gw), np.float32), float("nan"), float("nan"), 0, 0,
                              time.perf_counter() - start, status, num_events)

        if events.sensor_size is not None and tuple(events.sensor_size) != self.shape:
            raise ValueError(f"events' sensor size {events.sensor_size} does not match the solver's {self.shape}")
        check_window(events, t0_s, t1_s, self.shape)
        if not duration > 0 or (n > 1 and events.t[-1] <= events.t[0]):
            return flagged("zero_duration")
        events = without_hot_pixels(events, w, c.hot_pixel_factor)
        n = len(events)  # (the events solved on; the result's num_events stays the window's)
        if n < max(2, c.min_events):  # one event holds no motion, whatever min_events / min_pixels say (0: off)
            return flagged("too_few_events")
        if distinct_pixels(events, w, c.min_pixels) < c.min_pixels:
            return flagged("too_few_pixels")

        tau = (events.t - float(t0_s)) / duration
        rng = np.random.default_rng(c.dither_seed)
        jx, jy = rng.random(n) - 0.5, rng.random(n) - 0.5
        pol = (events.p <= 0).astype(np.int64)

        sizes = [float(max(h, w))] + [float(s) for s in c.coarse_patch_sizes] + [float(c.patch_size)]
        grids = [PatchGrid(self.shape, sizes[0], "constant")]
        grids += [PatchGrid(self.shape, s, c.model) for s in sizes[1:]]
        cache: dict = {}
        coords: dict = {}

        def dithered(d: float):
            if d not in coords:
                coords[d] = (events.x + jx * d, events.y + jy * d)
            return coords[d]

        levels = [self._make_level(g, s, *dithered(d), tau, pol, m or None, cache, (s, m, d))
                  for g, s, m, d in zip(grids, c.level_scales, c.level_max_events, c.dither, strict=True)]
        for i, level in enumerate(levels):
            level.index = i
        # the losses reported (and the no-motion test) are measured at full resolution with the
        # largest dither: a finer dither makes zero flow on integer coordinates look artificially sharp
        d = max(c.dither)
        report = self._make_level(final_grid, 1.0, *dithered(d), tau, pol, None, cache, (1.0, 0, d))
        loss_before = float(report.zero_loss)

        counter = [0]
        no_motion = False
        params, iterations = self._start(levels, counter)
        solved = levels[1].grid if len(levels) > 1 else levels[0].grid
        for k in range(1, len(levels)):
            level = levels[k]
            if k > 1 and _events_per_patch(level.grid, events) < c.min_events_per_patch:
                break  # too few events to tell finer patches apart: keep the coarser field
            coarser = params
            if k > 1:
                params = level.grid.resample_from(levels[k - 1].grid, params)
                if k in c.search_levels and c.search_steps >= 2:
                    params = self._switch(level, params, *self._search(level, counter)[1:], counter)
                if c.propagation_rounds > 0:
                    params = self._propagate(level, params, counter)
            if k == len(levels) - 1 and k > 1 and c.final_min_diff_px > 0:
                kept = ~_dilate(_boundaries(params.reshape((2,) + level.grid.grid_shape), c.final_min_diff_px))
                params, it = self._minimize_boundaries(level, params, counter)
                if self._extrapolates(levels[k - 1].grid) and kept.any():
                    # the patches the final L-BFGS does not move: the coarser field, extrapolated
                    # beyond its outermost patch centres (resampled as above in the interior)
                    ext = self._resample(level.grid, levels[k - 1].grid, coarser)
                    params = np.where(kept[None], ext, params.reshape(ext.shape))
            else:
                params, fun, it = self._minimize(level, params, counter)
                # worse than no motion after an intermediate grid: the finer levels would not reach
                # min_improvement (a static scene's 32 px field ends 14 % above zero flow)
                no_motion = 1 < k < len(levels) - 1 and self._no_motion(level, params, fun)
            iterations += it
            solved = level.grid
            if no_motion:
                params = np.zeros_like(params)
                break
        if solved is not final_grid and solved.grid_shape != final_grid.grid_shape:
            params = self._resample(final_grid, solved, params)

        if no_motion:
            loss_after = loss_before
        else:
            u, v = report.sampler.flow(params)
            loss_after = float(report.time_loss(u, v, grad=False))
        if not loss_after < loss_before * (1.0 - c.min_improvement):
            # the motion does not explain the events better than no motion: report no motion
            params = np.zeros_like(params)
            loss_after = loss_before
        elif c.min_sharpening > 0 and np.any(params):
            su, sv = report.sampler.flow(params)
            if _sharpening(events.x, events.y, tau, su, sv, h, w) < c.min_sharpening:
                params = np.zeros_like(params)  # a lower loss, but a blurrier image: no motion
                loss_after = loss_before
        dense = self._dense(final_grid, params)
        affine = self._affine_dense(final_grid, events, params, report, loss_after) if np.any(params) else None
        if affine is not None:
            dense = affine
        elif (_refine_block(c) > 0 and final_grid.model == "bilinear" and solved is levels[-1].grid
                and len(levels) > 2 and np.any(params)):
            dense = self._refine_boundaries(levels[-1], events, params, dense, counter)
        dense = dense / duration
        return FlowResult(float(t0_s), float(t1_s), dense.astype(np.float32),
                          (params / duration).astype(np.float32), loss_before, loss_after, iterations,
                          counter[0], time.perf_counter() - start, "ok", num_events)


def patches_at_flow_bound(patch_flow_px_per_s, t0_s, t1_s, bound_px: float) -> np.ndarray:
    """(K,) int64: per window, the patches whose flow (either component) reached the solver's bound of
    ``bound_px`` pixels per window (``PatchFlowConfig.canvas_margin_px``; within 1e-3 px). Such a patch's
    true flow may be larger than solved: the bound clipped it (DSEC's 100 ms windows near a car's sides).
    ``patch_flow_px_per_s``: (K, 2, gh, gw) as a result file's extra of that name; NaN (a flagged
    window's fill) counts as not at the bound."""
    f = np.asarray(patch_flow_px_per_s, dtype=np.float64)
    if f.ndim != 4 or f.shape[1] != 2:
        raise ValueError(f"patch_flow_px_per_s must be (K, 2, gh, gw), got shape {f.shape}")
    duration = np.asarray(t1_s, dtype=np.float64) - np.asarray(t0_s, dtype=np.float64)
    if duration.shape != f.shape[:1]:
        raise ValueError(f"t0_s / t1_s must hold one time per window ({f.shape[0]}), got {duration.shape}")
    with np.errstate(invalid="ignore"):
        px = np.abs(f * duration[:, None, None, None]).max(axis=1)  # (K, gh, gw) px per window
        return np.sum(px >= float(bound_px) - 1e-3, axis=(1, 2)).astype(np.int64)


@njit(cache=True, error_model="numpy")
def _smoothness_into(f, eps, weight, grad):
    """:func:`cmax.smoothness.charbonnier_smoothness` of the (C, H, W) field ``f`` (equal up to
    rounding): returns ``weight * L_smooth`` and adds its gradient to ``grad`` (C, H, W) in place. The
    numpy version's dozen array operations were about 80 us per evaluation (4 ms per solve)."""
    nc, h, w = f.shape
    e2 = eps * eps
    total = 0.0
    for ch in range(nc):
        for i in range(h):
            for j in range(w):
                a = f[ch, i, j]
                if j + 1 < w:
                    d = f[ch, i, j + 1] - a
                    r = np.sqrt(d * d + e2)
                    total += r
                    g = weight * 2.0 * d / r
                    grad[ch, i, j + 1] += g
                    grad[ch, i, j] -= g
                if i + 1 < h:
                    d = f[ch, i + 1, j] - a
                    r = np.sqrt(d * d + e2)
                    total += r
                    g = weight * 2.0 * d / r
                    grad[ch, i + 1, j] += g
                    grad[ch, i, j] -= g
    return weight * 2.0 * total


def _refine_block(config: PatchFlowConfig) -> int:
    """The block size of the boundary refinement: ``refine_block_px`` reduced to a divisor of half the
    patch size (a block edge then never crosses a row or column of patch centres); 0 = off."""
    if config.refine_block_px <= 0 or config.patch_size % 2:
        return 0
    return math.gcd(int(config.refine_block_px), int(config.patch_size) // 2)


def _boundaries(params: np.ndarray, threshold: float) -> np.ndarray:
    """(gh, gw) mask of the patches at a motion boundary of the (2, gh, gw) field: a 4-neighbour's flow
    differs by more than ``threshold`` (either component)."""
    p = np.asarray(params, dtype=np.float64)
    mask = np.zeros(p.shape[1:], dtype=bool)
    big_x = np.abs(np.diff(p, axis=2)).max(axis=0) > threshold
    big_y = np.abs(np.diff(p, axis=1)).max(axis=0) > threshold
    mask[:, 1:] |= big_x
    mask[:, :-1] |= big_x
    mask[1:] |= big_y
    mask[:-1] |= big_y
    return mask


def _axis_matrix(c: np.ndarray, count: int) -> np.ndarray:
    """(len(c), count) weights of the bilinear model along one axis at positions ``c`` in units of the
    patch spacing (0 = the first centre), held constant beyond the outermost centres."""
    c = np.clip(c, 0.0, count - 1.0)
    a = np.zeros((c.shape[0], count))
    rows = np.arange(c.shape[0])
    if count < 2:
        a[:, 0] = 1.0
        return a
    i0 = np.minimum(np.floor(c).astype(np.int64), count - 2)
    f = c - i0
    a[rows, i0] = 1.0 - f
    a[rows, i0 + 1] = f
    return a


def _minmod(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smaller-magnitude of two slopes where they agree in sign, else 0 (a slope limiter)."""
    return np.where(a * b > 0, np.sign(a) * np.minimum(np.abs(a), np.abs(b)), 0.0)


def _border_terms(p: np.ndarray, cy: np.ndarray, cx: np.ndarray, ay: np.ndarray, ax: np.ndarray) -> np.ndarray:
    """(2, len(cy), len(cx)): what the extrapolation adds to the clamped bilinear field of the (2, gh, gw)
    ``p`` at the positions cy x cx (units of the patch spacing; ``ay``, ``ax``: :func:`_axis_matrix` of
    them): beyond the outermost patch centres, the distance times the limited slope of the outermost
    three centres (:func:`_minmod`: a linear trend continues, noise or a turn does not)."""
    gh, gw = p.shape[1:]
    out = np.zeros((2, cy.shape[0], cx.shape[0]))
    if gw >= 3:
        dx0 = np.minimum(cx, 0.0)  # < 0 before the first centre
        dx1 = np.maximum(cx - (gw - 1), 0.0)  # > 0 after the last
        left = _minmod(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 1])  # (2, gh) per row of centres
        right = _minmod(p[:, :, -1] - p[:, :, -2], p[:, :, -2] - p[:, :, -3])
        out += (left @ ay.T)[:, :, None] * dx0[None, None, :] + (right @ ay.T)[:, :, None] * dx1[None, None, :]
    if gh >= 3:
        dy0 = np.minimum(cy, 0.0)
        dy1 = np.maximum(cy - (gh - 1), 0.0)
        top = _minmod(p[:, 1] - p[:, 0], p[:, 2] - p[:, 1])  # (2, gw) per column of centres
        bottom = _minmod(p[:, -1] - p[:, -2], p[:, -2] - p[:, -3])
        out += (top @ ax.T)[:, None, :] * dy0[None, :, None] + (bottom @ ax.T)[:, None, :] * dy1[None, :, None]
    return out


def _field_on(grid: PatchGrid, params: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(2, len(ys), len(xs)): the bilinear field of ``grid``'s (2, gh, gw) ``params`` at the pixel
    positions ys x xs, extrapolated beyond the outermost patch centres (:func:`_border_terms`)."""
    gh, gw = grid.grid_shape
    p = np.asarray(params, np.float64).reshape(2, gh, gw)
    cy = (np.asarray(ys, np.float64) + 0.5) / grid.patch_size - 0.5
    cx = (np.asarray(xs, np.float64) + 0.5) / grid.patch_size - 0.5
    ay, ax = _axis_matrix(cy, gh), _axis_matrix(cx, gw)
    return np.stack([ay @ p[0] @ ax.T, ay @ p[1] @ ax.T]) + _border_terms(p, cy, cx, ay, ax)


@lru_cache(maxsize=8)
def _dense_axes(grid: PatchGrid):
    """Per pixel row and column of ``grid``: the positions in units of the patch spacing, their
    :func:`_axis_matrix`, and the ranges inside the outermost centres (the bands outside them)."""
    h, w = grid.shape
    gh, gw = grid.grid_shape
    cy = (np.arange(h) + 0.5) / grid.patch_size - 0.5
    cx = (np.arange(w) + 0.5) / grid.patch_size - 0.5
    inside_y = np.flatnonzero((cy >= 0) & (cy <= gh - 1))
    inside_x = np.flatnonzero((cx >= 0) & (cx <= gw - 1))
    y0, y1 = (int(inside_y[0]), int(inside_y[-1]) + 1) if inside_y.size else (0, 0)
    x0, x1 = (int(inside_x[0]), int(inside_x[-1]) + 1) if inside_x.size else (0, 0)
    return cy, cx, _axis_matrix(cy, gh), _axis_matrix(cx, gw), (y0, y1), (x0, x1)


def _dense_extrapolated(grid: PatchGrid, params: np.ndarray) -> np.ndarray:
    """:func:`_field_on` at every pixel centre: ``grid.dense`` plus the border terms on the bands
    beyond the outermost centres (the interior is ``grid.dense`` unchanged)."""
    gh, gw = grid.grid_shape
    out = grid.dense(params)
    p = np.asarray(params, np.float64).reshape(2, gh, gw)
    cy, cx, ay, ax, (y0, y1), (x0, x1) = _dense_axes(grid)
    for cols in (slice(0, x0), slice(x1, None)):  # full-height bands left and right
        if cx[cols].size:
            out[:, :, cols] += _border_terms(p, cy, cx[cols], ay, ax[cols])
    for rows in (slice(0, y0), slice(y1, None)):  # the rest of the bands at the top and bottom
        if cy[rows].size and x1 > x0:
            out[:, rows, x0:x1] += _border_terms(p, cy[rows], cx[x0:x1], ay[rows], ax[x0:x1])
    return out


def _dilate(mask: np.ndarray) -> np.ndarray:
    """A (gh, gw) boolean mask grown by one patch in all eight directions."""
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    rows = out.copy()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


def _subset(level: _Level, sel: np.ndarray) -> _Level:
    """The events ``sel`` (boolean mask) of ``level``, on its canvas."""
    s = level.sampler
    i = np.flatnonzero(sel)
    return _Level(level.grid, level.scale, level.loss, level.x[i], level.y[i], level.tau[i], level.pol[i],
                  PatchSampler(s.idx[i], s.wts[i], s.num_patches), level.index, level.z)


def _events_per_patch(grid: PatchGrid, events: Events) -> float:
    """Mean number of events in the patches of ``grid`` that hold any."""
    gh, gw = grid.grid_shape
    if grid.model == "constant":
        px = np.clip(np.floor(np.asarray(events.x, np.float64) / grid.patch_size).astype(np.int64), 0, gw - 1)
        py = np.clip(np.floor(np.asarray(events.y, np.float64) / grid.patch_size).astype(np.int64), 0, gh - 1)
    else:  # the first of the four patches of the bilinear model (``grid.sampler(...).idx[:, 0]``)
        px = grid._axis_weights(events.x, gw)[0]
        py = grid._axis_weights(events.y, gh)[0]
    counts = np.bincount(py * gw + px)
    return float(counts.sum() / max(1, np.count_nonzero(counts)))


def solve_patch_flow(events: Events, t0_s: float, t1_s: float, sensor_size: tuple[int, int],
                     config: PatchFlowConfig = PatchFlowConfig()) -> FlowResult:
    """Per-patch flow of one window (see the module docstring); returns a :class:`FlowResult`."""
    return PatchFlowSolver(sensor_size, config).solve(events, t0_s, t1_s)


def _sharpening(x, y, tau, u, v, h, w) -> float:
    """Variance of the image of events warped by ``(u, v)`` (px per window) to the window's middle,
    over that of the unwarped events, both splatted bilinearly (:func:`cmax.loss_kernels.splat`) on the
    (h / 2, w / 2) grid (full-res pixel x at ``(x + 0.5) / 2 - 0.5``). 0 when nothing lands."""
    half = ((h + 1) // 2, (w + 1) // 2)
    xs = (np.asarray(x, np.float64) + 0.5) * 0.5 - 0.5
    ys = (np.asarray(y, np.float64) + 0.5) * 0.5 - 0.5
    dt = 0.5 * (0.5 - np.asarray(tau, np.float64))
    vb = splat(xs, ys, half)[0].var()
    return float(splat(xs + dt * u, ys + dt * v, half)[0].var() / vb) if vb > 0 else 0.0
