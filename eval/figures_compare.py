"""Side-by-side figure of several methods' flow on one window (the demo's comparison figure).

:func:`save_comparison_figure` draws, for one frame window of a sequence: the event-count image, the GT
displacement (EV-FlowNet's propagation, :func:`eval.flow_gt.propagate_flow_gt`) and each result file's
flow over the window (``flow_px_per_s`` times the window's duration), coloured by direction on the
pixels with events (all flow panels share the GT's saturation scale; grey: no GT, or no flow), with each
method's AEE on those pixels in its title (a quick look; the tables come from ``cmax evaluate``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cmax.mvsec import MvsecData
from cmax.result_file import read_result, read_window_flow
from eval.figures import FigureError, _pyplot, _saturation_note, _without_no_gt, flow_panel, save_figure_png
from eval.flow_gt import propagate_flow_gt
from eval.mvsec_gt import MvsecGT

__all__ = ["save_comparison_figure"]


def save_comparison_figure(path: str | os.PathLike, data_path, gt_path, results: Mapping[str, str | os.PathLike], *,
                           window: int | None = None, title: str | None = None, camera: str = "left",
                           section: tuple[float, float] | None = None) -> Path:
    """PNG comparing ``results`` (``{method label: result file}``, files of the same windows) on one window.

    Args:
        path: the PNG (written atomically). data_path, gt_path: the sequence's MVSEC files.
        window: the window index (default: the middle window that every result solved, status ``ok``,
            and the GT covers, and, given ``section``, that lies inside it).
        title: figure title, before the window's index and times. camera: the events' camera.
        section: ``(t_start, t_end)`` in seconds, an evaluated section
            (:func:`eval.protocols.section_time_range`): the default window is one that ``cmax evaluate``
            scores, ``t_start <= t0`` and ``t1 <= t_end``.

    Raises:
        FigureError: no results, results with different windows, or no window to draw.
    """
    if not results:
        raise FigureError("results: at least one result file is needed")
    loaded = {m: read_result(p, load_flow=False) for m, p in results.items()}
    first = next(iter(loaded.values()))
    for m, r in loaded.items():
        if len(r) != len(first) or not np.allclose(r.t0_s, first.t0_s) or not np.allclose(r.t1_s, first.t1_s):
            raise FigureError(f"results: {m}'s windows differ from {next(iter(loaded))}'s")
    plt = _pyplot()
    with MvsecGT(gt_path) as gt_file:
        ts = np.asarray(gt_file.flow_dist_ts)
        ok = np.ones(len(first), dtype=bool)
        for r in loaded.values():
            ok &= np.asarray([s == "ok" for s in r.status])
        ok &= (first.t0_s >= ts[0]) & (first.t1_s <= ts[-1])
        inside = ""
        if section is not None:
            s0, s1 = (float(t) for t in section)
            ok &= (first.t0_s >= s0) & (first.t1_s <= s1)
            inside = f" inside the evaluated section [{s0:.3f}, {s1:.3f}] s"
        candidates = np.flatnonzero(ok)
        if window is None:
            if candidates.size == 0:
                raise FigureError(f"no window solved by every method and covered by the GT{inside}")
            window = int(candidates[candidates.size // 2])
        k = int(window)
        if not 0 <= k < len(first):
            raise FigureError(f"window {k} outside [0, {len(first)})")
        t0, t1 = float(first.t0_s[k]), float(first.t1_s[k])
        gt, valid = propagate_flow_gt(ts, gt_file.flow_dist, t0, t1)
    data = MvsecData(data_path, camera).open()
    try:
        events = data.events_between_times(t0, t1)
        h, w = data.sensor_size
    finally:
        data.close()
    count = np.zeros((h, w))
    np.add.at(count, (events.y.astype(np.int64), events.x.astype(np.int64)), 1.0)
    has = count > 0
    scored = has & valid & (np.hypot(gt[0], gt[1]) > 0)
    ncols = 2 + len(results)
    fig, axes = plt.subplots(1, ncols, figsize=(2.9 * ncols, 2.9 * h / w + 0.9), squeeze=False)
    axes = axes[0]
    axes[0].imshow(np.log1p(count), cmap="gray", interpolation="nearest")
    # (a log scale, which the window figure's linear events panel is not: said, so the two are not compared as one)
    axes[0].set_title(f"events ({len(events)}), log(1 + count)", fontsize=8)
    axes[0].set_xticks([])
    axes[0].set_yticks([])
    scale = flow_panel(axes[1], _without_no_gt(gt, valid), has, title="ground truth", no_value="no GT")
    for ax, (method, p) in zip(axes[2:], results.items(), strict=True):
        flow = read_window_flow(p, k).astype(np.float64) * (t1 - t0)
        aee = float(np.hypot(*(flow - gt))[scored].mean()) if scored.any() else float("nan")
        flow_panel(ax, flow, has, max_flow=scale, title=f"{method}\nAEE {aee:.2f} px here", wheel=False)
    _saturation_note(axes[1:], scale)
    # (a given title replaced the window's: the demo's figure said its sequence and dt, not which window it drew)
    said = f"window {k}: {t0:.3f}-{t1:.3f} s"
    fig.suptitle(f"{title}; {said}" if title else said, fontsize=9)
    fig.tight_layout()
    return save_figure_png(fig, path)
