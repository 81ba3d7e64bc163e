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
   downscaled image and a deterministic subsample of the events.
6. **No motion.** A solution lowering the loss by less than ``min_improvement`` of its zero-flow
   value is replaced by zero flow.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import ThreadpoolController

from .events import Events
from .loss_kernels import TimestampLoss
from .patch_model import MODELS, PatchGrid, PatchSampler
from .patch_scores import patch_scores
from .smoothness import charbonnier_smoothness

__all__ = ["FlowResult", "PatchFlowConfig", "PatchFlowSolver", "solve_patch_flow"]

_CONTROLLER: ThreadpoolController | None = None


def _blas_controller() -> ThreadpoolController:
    global _CONTROLLER
    if _CONTROLLER is None:  # created after numpy/scipy are loaded, so it sees their BLAS
        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER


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
    min_events: windows with fewer events are flagged ``too_few_events``.
    min_events_per_patch: finer grids are solved only while their patches hold, on average over the
        patches with events, at least this many events (sparse windows keep a coarser field).
    min_improvement: a solution that lowers the loss by less than this fraction of its zero-flow value
        is replaced by zero flow (no motion explains the events as well).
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
        (0 disables it); propagation_max_events: events it scores (0 = all; on the search canvas).
    """

    patch_size: int = 16
    model: str = "bilinear"
    coarse_patch_sizes: tuple[int, ...] = (64, 32)
    level_scales: tuple[float, ...] = (0.25, 0.25, 1.0, 1.0)
    level_max_events: tuple[int, ...] = (8000, 8000, 0, 0)
    smooth_weight: float = 0.003
    smooth_eps: float = 0.05
    tau_refs: tuple[float, ...] = (0.0, 1.0)
    eps: float = 0.05
    canvas_margin_px: int = 48
    dither: tuple[float, ...] = (0.7, 0.7, 0.5, 0.5)
    dither_seed: int = 0
    max_iter: tuple[int, ...] = (25, 25, 20, 15)
    ftol: float = 1e-6
    min_events: int = 100
    min_improvement: float = 0.05
    min_events_per_patch: float = 20.0
    search_range_px: float = 24.0
    search_steps: int = 9
    search_max_events: int = 8000
    search_scale: float = 0.5
    search_min_events: int = 100
    search_refine_rounds: int = 0
    search_min_gain: float = 0.02
    search_levels: tuple[int, ...] = (2,)
    propagation_rounds: int = 2
    propagation_max_events: int = 15000

    def __post_init__(self) -> None:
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
        if self.canvas_margin_px <= 0:
            raise ValueError("canvas_margin_px must be > 0 (it also bounds the flow, px per window)")
        if self.search_range_px > self.canvas_margin_px:
            raise ValueError("search_range_px must not exceed canvas_margin_px")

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

    grid: PatchGrid
    scale: float
    loss: TimestampLoss
    x: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    pol: np.ndarray
    sampler: PatchSampler
    index: int = 0
    z: float = 1.0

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
        self.shape = (int(sensor_size[0]), int(sensor_size[1]))
        if self.shape[0] < 1 or self.shape[1] < 1:
            raise ValueError(f"sensor size must be positive, got {sensor_size}")
        self.config = config
        self._losses: dict[tuple[int, int], TimestampLoss] = {}

    def _loss(self, shape: tuple[int, int]) -> TimestampLoss:
        if shape not in self._losses:
            c = self.config
            self._losses[shape] = TimestampLoss(shape, c.tau_refs, c.eps, normalize=False)
        return self._losses[shape]

    def _make_level(self, grid: PatchGrid, scale: float, x, y, tau, pol, max_events: int | None) -> _Level:
        """Events (full-res coordinates) mapped onto the padded canvas of an image scaled by ``scale``."""
        h, w = self.shape
        n = x.shape[0]
        stride = max(1, int(np.ceil(n / max_events))) if max_events else 1
        sel = slice(None, None, stride)
        m = self.config.canvas_margin_px
        shape = (max(1, int(np.ceil((h + 2 * m) * scale))), max(1, int(np.ceil((w + 2 * m) * scale))))
        # full-res pixel coordinate x -> canvas coordinate (x + m + 0.5) * scale - 0.5
        xs = np.ascontiguousarray((x[sel] + m + 0.5) * scale - 0.5)
        ys = np.ascontiguousarray((y[sel] + m + 0.5) * scale - 0.5)
        level = _Level(grid, scale, self._loss(shape), xs, ys, np.ascontiguousarray(tau[sel]),
                       np.ascontiguousarray(pol[sel]), grid.sampler(x[sel], y[sel]))
        zero = np.zeros(xs.shape[0])
        level.loss(level.x, level.y, level.tau, level.pol, zero, zero, grad=False)
        level.z = max(1.0, float(level.loss.last_touched))
        return level

    def _objective(self, level: _Level, counter: list):
        c = self.config
        gshape = (2,) + level.grid.grid_shape
        npatch = gshape[1] * gshape[2]

        def fun(theta):
            counter[0] += 1
            params = theta.reshape(gshape)
            u, v = level.sampler.flow(params)
            loss, gu, gv = level.time_loss(u, v)
            grad = level.sampler.vjp(gu, gv).ravel()
            if c.smooth_weight > 0 and npatch > 1:
                s, gs = charbonnier_smoothness(params, c.smooth_eps, c.smooth_weight / npatch)
                loss += s
                grad += gs.ravel()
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

    def _patch_scores(self, level: _Level, u: np.ndarray, v: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Per-patch scores (K, num_patches) of K fields of per-event flows ``u, v`` (K, N), in
        full-resolution px per window, on ``level`` (see :mod:`cmax.patch_scores`)."""
        s = level.scale
        gh, gw = level.grid.grid_shape
        return patch_scores(level.x, level.y, level.tau, level.pol, np.atleast_2d(u) * s, np.atleast_2d(v) * s,
                            owner, gh * gw, (level.loss.height, level.loss.width), self.config.eps)

    @staticmethod
    def _owner(level: _Level) -> np.ndarray:
        """The patch each event belongs to (the largest weight of the patch model)."""
        return level.sampler.idx[np.arange(level.x.shape[0]), np.argmax(level.sampler.wts, axis=1)]

    def _propagate(self, level: _Level, params: np.ndarray, counter) -> np.ndarray:
        """Let each patch take a 4-neighbour's flow where that scores better on its own events.

        A coarser grid blurs motion boundaries: patches next to one start from a compromise flow,
        often outside the basin of their true flow, which a neighbour across the old boundary holds.
        Each round scores five fields (own flow; the left, right, upper, lower neighbour's) with
        :meth:`_patch_scores` and keeps, per patch, the best (a change needs ``search_min_gain``).
        """
        c = self.config
        gh, gw = level.grid.grid_shape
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
            flows = [level.sampler.flow(f) for f in fields]
            scores = self._patch_scores(level, np.stack([f[0] for f in flows]), np.stack([f[1] for f in flows]),
                                        owner)
            counter[0] += len(fields)
            best = np.argmin(scores, axis=0)
            gain = scores[best, np.arange(gh * gw)] < scores[0] * (1.0 - c.search_min_gain)
            choice = np.where(gain, best, 0)
            if not choice.any():
                break
            stacked = np.stack([f.reshape(2, -1) for f in fields])  # (5, 2, P)
            p = stacked[choice, :, np.arange(gh * gw)].T.reshape(p.shape)
        return p

    def _scoring_level(self, level: _Level, max_events: int) -> tuple[_Level, np.ndarray]:
        """``level``'s events for the discrete scores: at most ``max_events`` of them (stride
        subsample; 0 = all), on a canvas at most ``search_scale`` of full resolution (it stays in
        cache); and the patch each belongs to."""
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
        ones = np.ones(sub.x.shape[0])
        scores = self._patch_scores(sub, flows[:, :1] * ones, flows[:, 1:] * ones, owner)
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

        The global flow is the searched flow (the grid includes zero) that scores best over the whole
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
        c = self.config
        h, w = self.shape
        final_grid = PatchGrid(self.shape, float(c.patch_size), c.model)
        gh, gw = final_grid.grid_shape
        n = len(events)
        duration = float(t1_s) - float(t0_s)

        def flagged(status: str) -> FlowResult:
            return FlowResult(float(t0_s), float(t1_s), np.zeros((2, h, w), np.float32),
                              np.zeros((2, gh, gw), np.float32), float("nan"), float("nan"), 0, 0,
                              time.perf_counter() - start, status, n)

        if not duration > 0 or (n > 1 and events.t[-1] <= events.t[0]):
            return flagged("zero_duration")
        if n < max(1, c.min_events):
            return flagged("too_few_events")
        if events.sensor_size is not None and tuple(events.sensor_size) != self.shape:
            raise ValueError(f"events' sensor size {events.sensor_size} does not match the solver's {self.shape}")

        tau = (events.t - float(t0_s)) / duration
        rng = np.random.default_rng(c.dither_seed)
        jx, jy = rng.random(n) - 0.5, rng.random(n) - 0.5
        pol = (events.p <= 0).astype(np.int64)

        sizes = [float(max(h, w))] + [float(s) for s in c.coarse_patch_sizes] + [float(c.patch_size)]
        grids = [PatchGrid(self.shape, sizes[0], "constant")]
        grids += [PatchGrid(self.shape, s, c.model) for s in sizes[1:]]
        levels = [self._make_level(g, s, events.x + jx * d, events.y + jy * d, tau, pol, m or None)
                  for g, s, m, d in zip(grids, c.level_scales, c.level_max_events, c.dither, strict=True)]
        for i, level in enumerate(levels):
            level.index = i
        # the losses reported (and the no-motion test) are measured at full resolution with the
        # largest dither: a finer dither makes zero flow on integer coordinates look artificially sharp
        d = max(c.dither)
        report = self._make_level(final_grid, 1.0, events.x + jx * d, events.y + jy * d, tau, pol, None)
        zeros = np.zeros(report.x.shape[0])
        loss_before = float(report.time_loss(zeros, zeros, grad=False))

        counter = [0]
        params, iterations = self._start(levels, counter)
        solved = levels[1].grid if len(levels) > 1 else levels[0].grid
        for k in range(1, len(levels)):
            level = levels[k]
            if k > 1 and _events_per_patch(level.grid, events) < c.min_events_per_patch:
                break  # too few events to tell finer patches apart: keep the coarser field
            if k > 1:
                params = level.grid.resample_from(levels[k - 1].grid, params)
                if k in c.search_levels and c.search_steps >= 2:
                    params = self._switch(level, params, *self._search(level, counter)[1:], counter)
                if c.propagation_rounds > 0:
                    params = self._propagate(level, params, counter)
            params, _, it = self._minimize(level, params, counter)
            iterations += it
            solved = level.grid
        if solved is not final_grid and solved.grid_shape != final_grid.grid_shape:
            params = final_grid.resample_from(solved, params)

        u, v = report.sampler.flow(params)
        loss_after = float(report.time_loss(u, v, grad=False))
        if not loss_after < loss_before * (1.0 - c.min_improvement):
            # the motion does not explain the events better than no motion: report no motion
            params = np.zeros_like(params)
            loss_after = loss_before
        dense = final_grid.dense(params) / duration
        return FlowResult(float(t0_s), float(t1_s), dense.astype(np.float32),
                          (params / duration).astype(np.float32), loss_before, loss_after, iterations,
                          counter[0], time.perf_counter() - start, "ok", n)


def _events_per_patch(grid: PatchGrid, events: Events) -> float:
    """Mean number of events in the patches of ``grid`` that hold any."""
    idx = grid.sampler(events.x, events.y).idx[:, 0]
    counts = np.bincount(idx)
    return float(counts.sum() / max(1, np.count_nonzero(counts)))


def solve_patch_flow(events: Events, t0_s: float, t1_s: float, sensor_size: tuple[int, int],
                     config: PatchFlowConfig = PatchFlowConfig()) -> FlowResult:
    """Per-patch flow of one window (see the module docstring); returns a :class:`FlowResult`."""
    return PatchFlowSolver(sensor_size, config).solve(events, t0_s, t1_s)
