"""Before/after figure of a sequence solve: images of warped events at zero flow and at the solution.

For a window ``[t0, t1)`` with solved dense flow ``F`` (2, H, W) [px/s], each event ``i`` is moved to
the window start with the flow sampled at its rounded pixel (paper eq. 4 with ``t_ref = t0``):

    x'_i = x_i - F_x(round(y_i), round(x_i)) (t_i - t0),   y'_i = y_i - F_y(...) (t_i - t0),

and the points are splatted bilinearly (:func:`cmax.loss_kernels.splat`). At zero flow this is the plain
event-count image; a good flow gives a sharper image. The panels show the region holding the bulk of the
window's events (axes in sensor pixels). The contrast in the titles is the variance, over the whole
image, of the same points' Gaussian IWE (:func:`cmax.objectives.gaussian_iwe`, sigma 1 px): the bilinear
image's own variance favours zero flow, whose points all sit on pixel centres.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cmax.atomic import atomic_path
from cmax.events import Events
from cmax.loss_kernels import splat
from cmax.objectives import gaussian_iwe
from cmax.result_file import SolveResult
from eval._checks import real_array

__all__ = ["contrast_gains", "pick_windows", "save_solve_figure", "warped_event_contrast", "warped_event_image"]


def warped_event_image(events: Events, flow_px_per_s: np.ndarray | None, t_ref_s: float,
                       sensor_size: tuple[int, int]) -> np.ndarray:
    """Image of warped events (H, W) float64: events moved to ``t_ref_s`` by the flow at their pixel.

    ``flow_px_per_s`` (2, H, W) [px/s], or None for zero flow; events at pixels where it is NaN are left out.
    """
    return splat(*_warped_points(events, flow_px_per_s, t_ref_s, sensor_size), sensor_size)[0]


def warped_event_contrast(events: Events, flow_px_per_s: np.ndarray | None, t_ref_s: float,
                          sensor_size: tuple[int, int], sigma: float = 1.0) -> float:
    """Sharpness of the events moved as in :func:`warped_event_image`: the variance of their Gaussian IWE
    (:func:`cmax.objectives.gaussian_iwe`, ``sigma`` px)."""
    return float(gaussian_iwe(*_warped_points(events, flow_px_per_s, t_ref_s, sensor_size), sensor_size,
                              sigma).var())


def _warped_points(events: Events, flow_px_per_s, t_ref_s: float, sensor_size) -> tuple[np.ndarray, np.ndarray]:
    h, w = int(sensor_size[0]), int(sensor_size[1])
    x = events.x.astype(np.float64)
    y = events.y.astype(np.float64)
    if flow_px_per_s is not None:
        flow = real_array("flow_px_per_s", flow_px_per_s)  # (complex: the events moved by its real part only)
        if flow.shape != (2, h, w):
            raise ValueError(f"flow must have shape (2, {h}, {w}), got {flow.shape}")
        col = np.clip(np.rint(x).astype(np.int64), 0, w - 1)
        row = np.clip(np.rint(y).astype(np.int64), 0, h - 1)
        dt = events.t - float(t_ref_s)
        x = x - flow[0, row, col] * dt
        y = y - flow[1, row, col] * dt
        keep = np.isfinite(x) & np.isfinite(y)  # a flow without a value (NaN) at some pixels: their events left out
        if not keep.all():
            x, y = x[keep], y[keep]
    return x, y


def _crop(events: Events, sensor_size: tuple[int, int], margin: int = 12) -> tuple[slice, slice]:
    """Rows and columns around the bulk (1st to 99th percentile) of the events, plus a margin."""
    h, w = sensor_size
    if len(events) == 0:
        return slice(0, h), slice(0, w)
    x0, x1 = np.percentile(events.x, [1, 99])
    y0, y1 = np.percentile(events.y, [1, 99])
    cols = slice(max(int(x0) - margin, 0), min(int(np.ceil(x1)) + margin + 1, w))
    rows = slice(max(int(y0) - margin, 0), min(int(np.ceil(y1)) + margin + 1, h))
    return rows, cols


def pick_windows(result: SolveResult, count: int = 3) -> list[int]:
    """Up to ``count`` window indices spread evenly over the ``ok`` windows (all windows if none is ok)."""
    candidates = np.flatnonzero(result.ok)
    if candidates.size == 0:
        candidates = np.arange(len(result))
    if candidates.size == 0:
        return []
    picks = np.unique(np.linspace(0, candidates.size - 1, min(count, candidates.size)).round().astype(int))
    return [int(candidates[i]) for i in picks]


def _window_flows(result: SolveResult, flow_of, what: str) -> Callable[[int], np.ndarray]:
    """``flow_of`` (window ``k`` -> its (2, H, W) flow), else the in-memory ``result.flow_px_per_s[k]``; a
    ValueError starting with ``what`` where there is neither or the result has no event index ranges."""
    if (flow_of is None and result.flow_px_per_s is None) or result.event_i0 is None or result.event_i1 is None:
        raise ValueError(f"{what} the result's flow and event index ranges (event_i0/event_i1)")
    return (lambda k: result.flow_px_per_s[k]) if flow_of is None else flow_of


def contrast_gains(source, result: SolveResult, max_windows: int = 500,
                   flow_of: Callable[[int], np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(window indices, contrast ratios): per ``ok`` window, :func:`warped_event_contrast` of its own
    events at the solved flow over that at zero flow (reference time ``t0``). Windows whose zero-flow
    image is empty are skipped; more than ``max_windows`` ok windows: that many, spread evenly.

    ``flow_of(k)`` gives window ``k``'s flow where the result was read without it (``load_flow=False``, e.g.
    ``functools.partial(cmax.result_file.read_window_flow, path)``): only the windows used are read, one at a
    time, instead of every window's dense flow held at once (0.72 MB each at 260 x 346)."""
    flow_of = _window_flows(result, flow_of, "contrast gains need")
    ok = np.flatnonzero(result.ok)
    if ok.size > max_windows:
        ok = ok[np.unique(np.linspace(0, ok.size - 1, max_windows).round().astype(int))]
    shape = result.sensor_size
    idx, ratios = [], []
    for k in ok:
        events = source.events(int(result.event_i0[k]), int(result.event_i1[k]))
        t0 = float(result.t0_s[k])
        zero = warped_event_contrast(events, None, t0, shape)
        if zero > 0:
            idx.append(int(k))
            ratios.append(warped_event_contrast(events, flow_of(int(k)), t0, shape) / zero)
    return np.array(idx, np.int64), np.array(ratios)


def save_solve_figure(path: str | os.PathLike, source, result: SolveResult,
                      windows: list[int] | None = None, count: int = 3,
                      flow_of: Callable[[int], np.ndarray] | None = None) -> Path:
    """Write a PNG with, per window, the image of warped events at zero flow (top) and solved (bottom).

    Args:
        path: the PNG (written atomically).
        source: an event source (``events(i0, i1)``, as in :mod:`cmax.driver`) of the solved input.
        result: the result, holding ``event_i0``/``event_i1`` and read with ``load_flow=True`` unless
            ``flow_of`` is given.
        windows: window indices to show (default: :func:`pick_windows`).
        flow_of: window ``k`` -> its (2, H, W) flow [px/s] (as :func:`contrast_gains`'s): only the windows shown
            are read.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flow_of = _window_flows(result, flow_of, "the figure needs")
    windows = pick_windows(result, count) if windows is None else [int(k) for k in windows]
    if not windows:
        raise ValueError("the result has no windows to show")
    h, w = result.sensor_size
    fig, axes = plt.subplots(2, len(windows), figsize=(3.6 * len(windows), 5.6), squeeze=False)
    for col, k in enumerate(windows):
        events = source.events(int(result.event_i0[k]), int(result.event_i1[k]))
        t0 = float(result.t0_s[k])
        flow = flow_of(k)
        before = warped_event_image(events, None, t0, (h, w))
        after = warped_event_image(events, flow, t0, (h, w))
        contrast = [warped_event_contrast(events, f, t0, (h, w)) for f in (None, flow)]
        vmax = max(float(np.percentile(before[before > 0], 99)) if np.any(before > 0) else 1.0, 1e-9)
        rows, cols = _crop(events, (h, w))
        for row, (img, label) in enumerate(((before, "zero flow"), (after, "solved flow"))):
            ax = axes[row, col]
            ax.imshow(img[rows, cols], cmap="gray", vmin=0, vmax=vmax, interpolation="nearest",
                      extent=(cols.start - 0.5, cols.stop - 0.5, rows.stop - 0.5, rows.start - 0.5))
            ax.set_xticks([])
            ax.set_yticks([])
            loss = result.loss_before[k] if row == 0 else result.loss_after[k]
            gain = f" (x{contrast[1] / contrast[0]:.3f})" if row == 1 and contrast[0] > 0 else ""
            ax.set_title(f"window {k}, {label}\nloss {loss:.4g}, contrast {contrast[row]:.3g}{gain}", fontsize=8)
        axes[1, col].set_xlabel(f"{len(events)} events, {1e3 * (result.t1_s[k] - t0):.1f} ms, "
                                f"status {result.status[k]}", fontsize=7)
    fig.suptitle("Image of warped events: before / after the solve", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
    finally:
        plt.close(fig)
    return path
