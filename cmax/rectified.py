"""Egomotion on rectified events, with the dense outputs on the raw pixel grid.

The egomotion solvers model event pixels with a rectified pinhole camera (:class:`cmax.camera.PinholeCamera`
from the calibration's ``projection_matrix``). A real camera's events sit on the raw, distorted grid
(MVSEC's fisheye lenses: the rectification moves a pixel by about 6 px at the centre and tens of pixels
near the corners). :class:`RectifiedSolver` rectifies a window's events before the solver sees them,
and maps the solver's dense outputs back to the raw grid, where the events, MVSEC's GT flow and
``depth_image_raw`` are:

* a raw pixel ``p`` looks up its rectified position ``q = (map_x[p], map_y[p])`` (the forward maps of
  the calibration folder, ``eval.calibration.read_rectification_maps``);
* the inverse depth (and any other (H, W) output) at ``p`` is the rectified field's, bilinear at ``q``;
  given the ``depth_ratio`` ``Z_raw / Z_rect`` of each raw pixel (``eval.calibration.raw_depth_ratio``:
  the rectification rotates the camera, so a point's z differs between the two frames by up to about
  1 % on MVSEC), the inverse depth is divided by it, to the raw camera's z of ``depth_image_raw``;
* the flow at ``p`` is the rectified flow at ``q`` through the inverse of the maps' Jacobian
  ``J = dq / dp`` (central differences; second-order one-sided ones at the border): a velocity ``dq/dt`` on
  the rectified grid is ``dp/dt = J^-1 dq/dt`` on the raw one;
* where ``q`` lies beyond the rectified image (18 % of the raw pixels of MVSEC's fisheye lenses, up to
  about 135 px beyond it on the left lens, 160 px on the right), the fields are those at the image's
  nearest point, except for the rotation's part of the flow, which is the rotation's own at ``q`` when the
  solver's camera is given (:meth:`RawGrid.rotating_flow`);
* or the solver works on a larger canvas that holds every raw pixel's rectified point (``offset``,
  ``canvas_size``: :func:`eval.calibration.covering_canvas`, ``cmax solve --rectify-canvas covering``), on
  which ``q`` lies at ``q + offset``, and the periphery's fields are measured.

Velocities (``w``, ``v``) stay those of the rectified frame the solver's camera has (``X_rect = R X_cam``); the
evaluation turns them into the camera's own frame where the GT poses are of it (MVSEC's:
:func:`eval.evaluate.result_rectification`). For the stereo solver the right camera's
events are rectified too: :class:`RectifiedEventSource` wraps its event source.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ._arrays import real_f64
from ._solver_wrapper import ForwardsSolverTraits
from .camera import PinholeCamera
from .events import Events, _number, _whole_size
from .loss_kernels import sample

__all__ = ["OnRectifiedGrid", "RawGrid", "RectifiedEventSource", "RectifiedSolver", "sample_bilinear"]


def sample_bilinear(image: np.ndarray, qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """``image`` (..., H, W) sampled bilinearly at the points ``(qx, qy)`` (same shape as each other; clamped
    to the image): :func:`cmax.loss_kernels.sample` at the clamped points, per leading index. Returns
    (..., *qx.shape). ValueError for an image that is not (..., H, W) with H, W >= 1, points of two shapes
    (a (2, 3) ``qx`` was paired with a (6,) ``qy``) or NaN points (which have no place to clamp to)."""
    img = real_f64(image, "image")
    if img.ndim < 2 or min(img.shape[-2:]) < 1:
        raise ValueError(f"image must be (..., H, W) with H, W >= 1, got shape {img.shape}")
    qx, qy = real_f64(qx, "qx"), real_f64(qy, "qy")
    if qx.shape != qy.shape:
        raise ValueError(f"qx and qy must have one shape, got {qx.shape} and {qy.shape}")
    if np.isnan(qx).any() or np.isnan(qy).any():
        raise ValueError(f"qx / qy hold {int(np.isnan(qx).sum() + np.isnan(qy).sum())} NaN value(s)")
    h, w = img.shape[-2:]
    lead = img.shape[:-2]
    flat = img.reshape(-1, h, w)
    if flat.shape[0] == 0:  # (an empty leading axis: np.stack of no samples failed)
        return np.zeros(lead + qx.shape)
    xs = np.clip(qx, 0.0, w - 1.0).ravel()
    ys = np.clip(qy, 0.0, h - 1.0).ravel()
    out = np.stack([sample(flat, xs, ys, np.full(xs.size, c)) for c in range(flat.shape[0])])
    return out.reshape(lead + qx.shape)  # (0-d points: reshape(*(), *()) was a TypeError)


def _float_dtype(a) -> np.dtype:
    """The dtype a field moved between grids comes back in: ``a``'s where it is a float one, else float64 (an
    integer image's bilinear values were truncated to its integers: 2.5 came back 2)."""
    dtype = np.asarray(a).dtype
    return dtype if dtype.kind == "f" else np.dtype(np.float64)


@dataclass(frozen=True, eq=False)
class RectifiedEventSource:
    """An event source (``events_between_times``) whose events come out rectified by ``rectify``."""

    source: object
    rectify: Callable[[Events], Events]

    def events_between_times(self, t0_s: float, t1_s: float) -> Events:
        return self.rectify(self.source.events_between_times(t0_s, t1_s))


@dataclass(frozen=True, eq=False)
class OnRectifiedGrid(ForwardsSolverTraits):
    """``solver`` (``solve(events, t0_s, t1_s, sensor_size, ...)``) run on the window's events rectified by
    ``rectify`` (raw events -> rectified events on an image of the raw sensor's size), its outputs left on the
    rectified grid: where DSEC's optical-flow GT is (``cmax solve --rectify-map``). :class:`RectifiedSolver`
    instead returns them on the raw grid, where MVSEC's are."""

    solver: object
    rectify: Callable[[Events], Events]

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None, **kwargs):
        return self.solver(self.rectify(events), t0_s, t1_s, sensor_size, **kwargs)


@dataclass(frozen=True, eq=False)
class RawGrid:
    """Moves dense fields from the rectified grid to the raw one (module docstring). ``map_x``, ``map_y``:
    (H, W) rectified coordinates of each raw pixel (the forward rectification maps); ``depth_ratio``:
    optional (H, W) ``Z_raw / Z_rect`` of each raw pixel (None: the depths are left the rectified frame's).

    ``offset`` ``(ox, oy)`` and ``canvas_size`` ``(Hc, Wc)``: the rectified fields lie on a canvas of that
    size, on which a rectified point ``q`` is at ``q + offset`` (:func:`eval.calibration.covering_canvas`:
    one that holds every raw pixel's rectified point); default: the rectified image itself (no offset, the
    maps' size)."""

    map_x: np.ndarray
    map_y: np.ndarray
    depth_ratio: np.ndarray | None = None
    offset: tuple = (0.0, 0.0)
    canvas_size: tuple | None = None
    _jinv: tuple = field(init=False, repr=False)
    _qx: np.ndarray = field(init=False, repr=False)
    _qy: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mx = real_f64(self.map_x, "map_x")
        my = real_f64(self.map_y, "map_y")
        if mx.ndim != 2 or mx.shape != my.shape or min(mx.shape) < 2:  # (np.gradient's own error under 2)
            raise ValueError(f"map_x and map_y must both be (H, W), H, W >= 2, got {mx.shape} and {my.shape}")
        # (second-order differences at the border too: numpy's default there is the one-sided first-order one,
        # which put the flow of the image's outer rows and columns 1-2 % off on MVSEC's lenses)
        edge = {"edge_order": 2} if min(mx.shape) >= 3 else {}
        a, b = np.gradient(mx, axis=1, **edge), np.gradient(mx, axis=0, **edge)  # dqx/dx, dqx/dy
        c, d = np.gradient(my, axis=1, **edge), np.gradient(my, axis=0, **edge)  # dqy/dx, dqy/dy
        det = a * d - b * c
        ok = np.isfinite(mx) & np.isfinite(my) & np.isfinite(det) & (np.abs(det) > 1e-9)
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        object.__setattr__(self, "map_x", np.where(np.isfinite(mx), mx, 0.0))
        object.__setattr__(self, "map_y", np.where(np.isfinite(my), my, 0.0))
        if self.depth_ratio is not None:
            ratio = real_f64(self.depth_ratio, "depth_ratio")
            if ratio.shape != mx.shape or not np.all(np.isfinite(ratio) & (ratio > 0)):
                raise ValueError(f"depth_ratio must be a positive, finite {mx.shape} array")
            object.__setattr__(self, "depth_ratio", ratio)
        # J^-1 = [[d, -b], [-c, a]] / det; zero where the map has no finite, invertible entry
        object.__setattr__(self, "_jinv", (d * inv, -b * inv, -c * inv, a * inv, ok))
        # two real numbers and two positive whole ones (int() truncated a canvas of 4.7 rows, took "4" and True;
        # a scalar or a pair of three was a bare unpacking error, NaN / inf int()'s)
        try:
            pair = np.ndim(self.offset) == 1
        except ValueError:  # (a ragged offset such as ((1, 2), 3): numpy's "inhomogeneous shape", unnamed)
            pair = False
        offset = [_number(v, "offset") for v in self.offset] if pair else []
        size = mx.shape if self.canvas_size is None else _whole_size(self.canvas_size)
        if len(offset) != 2 or not np.all(np.isfinite(offset)) or size is None:
            raise ValueError(f"offset must be 2 finite numbers and canvas_size (H, W) two positive whole numbers, got "
                             f"{self.offset} and {self.canvas_size}")
        ox, oy = offset
        object.__setattr__(self, "offset", (ox, oy))
        object.__setattr__(self, "canvas_size", size)
        # each raw pixel's point on the canvas
        object.__setattr__(self, "_qx", self.map_x + ox)
        object.__setattr__(self, "_qy", self.map_y + oy)

    @property
    def shape(self) -> tuple[int, int]:
        """The raw grid's (H, W)."""
        return tuple(self.map_x.shape)

    @property
    def canvas_shape(self) -> tuple[int, int]:
        """The rectified fields' (Hc, Wc)."""
        return tuple(self.canvas_size)

    def _check(self, shape, what: str) -> None:
        if tuple(shape[-2:]) != self.canvas_shape:
            raise ValueError(f"the {what} is {tuple(shape)}, the rectified canvas is {self.canvas_shape}")

    def field(self, image: np.ndarray) -> np.ndarray:
        """A scalar field (..., Hc, Wc) of the rectified canvas, on the raw grid (bilinear; a float one's dtype
        kept, an integer one's values float64). A TypeError for one that holds no real numbers (a complex one
        lost its imaginary part, a bool mask came back True wherever it touched a True pixel)."""
        return self._field(image, "image")

    def _field(self, image, name: str) -> np.ndarray:
        a = real_f64(image, name)
        self._check(a.shape, "field")
        return sample_bilinear(a, self._qx, self._qy).astype(_float_dtype(image))

    def inverse_depth(self, image: np.ndarray) -> np.ndarray:
        """An inverse depth (Hc, Wc) of the rectified canvas, on the raw grid: :meth:`field`, then over
        ``depth_ratio`` (the raw camera's z) when the grid has one."""
        out = self._field(image, "inverse depth")
        return out if self.depth_ratio is None else (out / self.depth_ratio).astype(out.dtype)

    def depth(self, depth_raw_grid: np.ndarray) -> np.ndarray:
        """A depth (..., H, W) already on the raw grid but as the rectified camera's z, as the raw camera's
        z (times ``depth_ratio``; unchanged without one)."""
        real_f64(depth_raw_grid, "depth")  # (a complex one lost its imaginary part, a bool one read as 0 / 1 m)
        a = np.asarray(depth_raw_grid)
        if a.shape[-2:] != self.shape:  # (a (W,) row was broadcast against the ratio, unsaid)
            raise ValueError(f"the depth is {a.shape}, the raw grid is {self.shape}")
        return a if self.depth_ratio is None else (a * self.depth_ratio).astype(_float_dtype(a))

    def flow(self, flow: np.ndarray) -> np.ndarray:
        """A flow (2, Hc, Wc) of the rectified canvas (any unit of px per time), on the raw grid: ``J^-1``
        times the rectified flow at each raw pixel's rectified point; zero where the maps are not
        invertible. A raw pixel whose rectified point lies beyond the canvas (the rectified image, by
        default) takes the flow at the canvas's nearest point (see :meth:`rotating_flow` for a rotation's
        own field there)."""
        f64 = real_f64(flow, "flow")
        f = np.asarray(flow)
        if f.shape != (2, *self.canvas_shape):
            raise ValueError(f"the flow is {f.shape}, the rectified canvas is {self.canvas_shape}")
        return self._to_raw(sample_bilinear(f64, self._qx, self._qy), _float_dtype(f))

    def _to_raw(self, fq: np.ndarray, dtype) -> np.ndarray:
        """``J^-1`` times the rectified flow ``fq`` (2, H, W) at each raw pixel's rectified point."""
        j00, j01, j10, j11, ok = self._jinv
        raw = np.stack([j00 * fq[0] + j01 * fq[1], j10 * fq[0] + j11 * fq[1]])
        return np.where(ok, raw, 0.0).astype(dtype)

    def rotating_flow(self, flow: np.ndarray, camera, w) -> np.ndarray:
        """:meth:`flow` of the field of a camera turning at ``w``, with the rotation's own field where a raw
        pixel's rectified point ``q`` lies beyond the canvas (by default the rectified image; a fisheye's
        periphery: up to about 135-160 px beyond it on MVSEC's lenses): ``R(q) w + (f(c) - R(c) w)``, ``c``
        the canvas's nearest point to ``q``, ``R`` the rotational basis of ``camera``
        (:func:`cmax.motion_models.rotation_basis`, in the flow's unit per unit of ``w``). The rotational
        part is then exact there; the rest of the field (the translation's, which needs the depth beyond
        the canvas) stays the border's.

        (Measured on simulated fisheye recordings, `benchmarks/README.md`: carrying the translational part
        out too, at the border's inverse depth, made the drives' flow worse, since their scene beyond the
        top of the image is farther than at its border.)

        Args:
            flow: (2, Hc, Wc) rectified flow on the canvas (px per unit of time of ``w``).
            camera: the rectified camera (:class:`cmax.camera.PinholeCamera`) of ``flow``'s canvas (its
                principal point the canvas's).
            w: (3,) angular velocity; not finite (no rotation estimated): :meth:`flow`. Another shape is a
                ValueError (it was taken as no rotation).
        """
        from .motion_models import rotation_basis

        if not isinstance(camera, PinholeCamera):  # (None was an AttributeError, and only where a point lay beyond)
            raise TypeError(f"camera must be a cmax.camera.PinholeCamera, got {type(camera).__name__}")
        real_f64(flow, "flow")
        f = np.asarray(flow)
        if f.shape != (2, *self.canvas_shape):
            raise ValueError(f"the flow is {f.shape}, the rectified canvas is {self.canvas_shape}")
        w = real_f64(w, "w").ravel()
        if w.shape != (3,):
            raise ValueError(f"w must be the (3,) angular velocity, got shape {np.shape(w)}")
        if not np.all(np.isfinite(w)):
            return self.flow(f)
        h, wd = self.canvas_shape
        fq = sample_bilinear(f.astype(np.float64), self._qx, self._qy)
        cx = np.clip(self._qx, 0.0, wd - 1.0)
        cy = np.clip(self._qy, 0.0, h - 1.0)
        beyond = (cx != self._qx) | (cy != self._qy)
        if np.any(beyond):
            # (canvas coordinates; ``camera``'s principal point is the canvas's)
            bu_q, bv_q = rotation_basis(camera, self._qx[beyond], self._qy[beyond])
            bu_c, bv_c = rotation_basis(camera, cx[beyond], cy[beyond])
            fq[0][beyond] += (bu_q - bu_c) @ w
            fq[1][beyond] += (bv_q - bv_c) @ w
        return self._to_raw(fq, _float_dtype(f))


@dataclass(frozen=True, eq=False)
class RectifiedSolver(ForwardsSolverTraits):
    """``solver`` (``solve(events, t0_s, t1_s, sensor_size, ...)``, an egomotion result) run on the window's
    events rectified by ``rectify`` (raw events -> rectified events), its dense flow and (Hc, Wc) outputs
    returned on the raw grid (module docstring). ``map_x``, ``map_y``: (H, W) rectified coordinates of each
    raw pixel (the forward maps ``rectify`` applies); ``depth_ratio``, ``offset`` and ``canvas_size``: as
    :class:`RawGrid`'s (the rectified canvas the solver works on: ``rectify`` places the events on it, the
    solver's camera is of its size); ``camera``: the solver's rectified camera, for the rotation's own flow
    beyond the canvas (:meth:`RawGrid.rotating_flow`; None: the flow at the canvas's nearest point)."""

    solver: object
    rectify: Callable[[Events], Events]
    map_x: np.ndarray
    map_y: np.ndarray
    depth_ratio: np.ndarray | None = None
    camera: object = None
    offset: tuple = (0.0, 0.0)
    canvas_size: tuple | None = None
    _grid: RawGrid = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.camera is not None and not isinstance(self.camera, PinholeCamera):  # (an AttributeError per window)
            raise TypeError(f"camera must be a cmax.camera.PinholeCamera or None, got {type(self.camera).__name__}")
        object.__setattr__(self, "_grid", RawGrid(self.map_x, self.map_y, self.depth_ratio, self.offset,
                                                  self.canvas_size))

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None, **kwargs):
        # (the raw sensor's size is asked of the raw grid; the solver gets the canvas's)
        if sensor_size is not None and _whole_size(sensor_size) != self._grid.shape:  # (an int: tuple()'s error)
            raise ValueError(f"the events' sensor is {sensor_size!r}, the maps are {self._grid.shape}")
        canvas = None if sensor_size is None else self._grid.canvas_shape
        return self.to_raw(self.solver(self.rectify(events), t0_s, t1_s, canvas, **kwargs))

    def to_raw(self, result):
        """``result`` (a dataclass with ``flow_px_per_s`` (2, Hc, Wc), optionally ``inverse_depth`` (Hc, Wc)
        and ``extras``) with its dense arrays moved from the rectified canvas to the raw grid; with a
        ``camera`` and a result with a finite ``angular_velocity_rad_per_s``, the flow by
        :meth:`RawGrid.rotating_flow`."""
        grid = self._grid
        real_f64(result.flow_px_per_s, "the result's flow_px_per_s")  # (an all-zero complex one came back complex)
        flow = np.asarray(result.flow_px_per_s)
        if flow.shape != (2, *grid.canvas_shape):
            raise ValueError(f"the result's flow is {flow.shape}, the rectified canvas is {grid.canvas_shape}")
        w = getattr(result, "angular_velocity_rad_per_s", None)
        if not np.any(flow):
            raw_flow = np.zeros((2, *grid.shape), _float_dtype(flow))
        elif self.camera is None or w is None:
            raw_flow = grid.flow(flow)
        else:
            raw_flow = grid.rotating_flow(flow, self.camera, w)
        changes = {"flow_px_per_s": raw_flow}
        depth = getattr(result, "inverse_depth", None)
        if depth is not None and np.shape(depth) == grid.canvas_shape:
            changes["inverse_depth"] = grid.inverse_depth(depth)
        extras = getattr(result, "extras", None)
        if isinstance(extras, dict):
            moved = {k: grid._field(v, f"the result's extras[{k!r}]") for k, v in extras.items()
                     if np.shape(v) == grid.canvas_shape}
            if moved:
                changes["extras"] = {**extras, **moved}
        return dataclasses.replace(result, **changes)
