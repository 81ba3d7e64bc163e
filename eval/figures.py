"""Evaluation figures (matplotlib, Agg backend, PNG written atomically).

* :func:`save_window_figure`: one evaluated window: the event-count image, GT and predicted flow
  coloured by direction on the pixels with events (Middlebury colour wheel, :func:`eval.colors.flow_to_rgb`,
  with a colour-wheel inset; both panels share one saturation scale; grey where they hold no flow, zero GT
  being MVSEC's "no GT"), the endpoint-error map on the
  evaluated pixels (grey elsewhere, :data:`NOT_EVALUATED`), and, when the events are given, the image of
  warped events before (zero flow) and after (predicted flow) motion compensation (paper eq. 4 with
  ``t_ref = t0``; images from :func:`eval.figures_solve.warped_event_image`).
* :func:`save_flow_figure`: a single flow field coloured by direction, with the inset.
* :func:`save_flow_error_figure`: a predicted flow against a GT with a validity mask (DSEC's): the GT on its
  valid pixels, the prediction, and the endpoint-error map.
* :func:`save_trajectory_figure`: GT vs estimated camera positions (two planar projections and the
  per-axis positions over time), from position arrays.
* :func:`save_egomotion_errors_figure`: each window's ARPE and ARRE over the sequence, above its GT
  translation and rotation.

Flows are displacements in pixels (2, H, W) = (dx, dy); positions in metres (N, 3).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cmax.atomic import atomic_path
from eval._checks import flag, real_array
from eval.colors import color_wheel_image, flow_to_rgb
from eval.figures_solve import warped_event_contrast, warped_event_image

__all__ = [
    "NOT_EVALUATED",
    "FigureError",
    "add_color_wheel_inset",
    "flow_panel",
    "save_depth_figure",
    "save_egomotion_errors_figure",
    "save_figure_png",
    "save_flow_error_figure",
    "save_flow_figure",
    "save_trajectory_figure",
    "save_window_figure",
]


class FigureError(ValueError):
    """Arrays that cannot be drawn as asked (shapes, empty input); the message names the argument."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_titled(fig, path: str | os.PathLike, title: str | None) -> Path:
    """The figure's optional suptitle, a tight layout, then :func:`save_figure_png`."""
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_figure_png(fig, path)


def save_figure_png(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG through a temporary file in the target folder + ``os.replace``,
    then close it. Returns the path."""
    plt = _pyplot()
    path = Path(path)
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return path


#: Colour of the pixels an error map does not evaluate: a grey, on none of the colour maps used (inferno's
#: zero is black, so a black background would hide the evaluated pixels without error).
NOT_EVALUATED = "0.55"


def _flow(name: str, flow, shape=None) -> np.ndarray:
    a = real_array(name, flow, FigureError)  # (complex: drawn without the imaginary part; bool: 0 / 1 px)
    if a.ndim != 3 or a.shape[0] != 2:
        raise FigureError(f"{name}: expected flow of shape (2, H, W), got {a.shape}")
    if shape is not None and a.shape[1:] != tuple(shape):
        raise FigureError(f"{name}: resolution {a.shape[1:]} differs from {tuple(shape)}")
    return a


def _mask(name: str, mask, shape) -> np.ndarray | None:
    if mask is None:
        return None
    m = real_array(name, mask, FigureError, allow_bool=True, dtype=None)
    if m.shape != tuple(shape):
        raise FigureError(f"{name}: shape {m.shape} differs from the flow's {tuple(shape)}")
    return m.astype(bool) if m.dtype == np.bool_ else m > 0


def add_color_wheel_inset(ax, size: int = 64,
                          loc: tuple[float, float, float, float] = (0.78, 0.74, 0.22, 0.26)):
    """Draw the Middlebury colour-wheel legend (:func:`eval.colors.color_wheel_image`) in a corner of ``ax``.

    ``loc`` is (x0, y0, width, height) in axes fractions. Returns the inset axes.
    """
    inset = ax.inset_axes(loc)
    inset.imshow(color_wheel_image(size), interpolation="nearest")
    inset.set_xticks([])
    inset.set_yticks([])
    for spine in inset.spines.values():
        spine.set_visible(False)
    return inset


def flow_panel(ax, flow_px, mask=None, max_flow: float | None = None, title: str | None = None,
               wheel: bool = True, no_value: str = "no flow") -> float:
    """Show a flow (2, H, W) coloured by direction on ``ax`` (pixels outside ``mask`` black; pixels inside it
    whose flow has no value, NaN / inf, grey: :data:`NOT_EVALUATED`, and the title says ``"grey: "`` +
    ``no_value`` where there are some).

    Returns the ``max_flow`` used (the flow length at full saturation), so that panels can share it.
    """
    from matplotlib.colors import to_rgb

    flow = _flow("flow_px", flow_px)
    m = _mask("mask", mask, flow.shape[1:])
    wheel = flag("wheel", wheel, FigureError)
    finite = np.isfinite(flow).all(0)
    if max_flow is None:
        shown = finite if m is None else (m & finite)
        mag = np.hypot(flow[0], flow[1])[shown]
        max_flow = float(np.percentile(mag, 99)) if mag.size else 0.0
        max_flow = max_flow if max_flow > 0 else 1.0
    rgb = flow_to_rgb(flow, mask=m, max_flow=max_flow)
    # (flow_to_rgb draws them as the pixels outside the mask: a hole in a prediction looked like no events)
    holes = ~finite if m is None else (m & ~finite)
    rgb[holes] = np.rint(255.0 * np.asarray(to_rgb(NOT_EVALUATED))).astype(np.uint8)
    ax.imshow(rgb, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title + (f" (grey: {no_value})" if holes.any() else ""), fontsize=8)
    if wheel:
        add_color_wheel_inset(ax)
    return max_flow


def save_flow_figure(path: str | os.PathLike, flow_px, mask=None, title: str | None = None,
                     max_flow: float | None = None) -> Path:
    """PNG of one flow field (2, H, W) [px] coloured by direction on ``mask`` (e.g. pixels with events)."""
    plt = _pyplot()
    flow = _flow("flow_px", flow_px)
    h, w = flow.shape[1:]
    fig, ax = plt.subplots(1, 1, figsize=(5.0, 5.0 * h / w + 0.5))
    used = flow_panel(ax, flow, mask, max_flow, None)
    m = _mask("mask", mask, (h, w))
    holes = ~np.isfinite(flow).all(0) & (True if m is None else m)
    ax.set_title((title + "\n" if title else "") + f"full saturation at {used:.3g} px"
                 + (" (grey: no flow)" if holes.any() else ""), fontsize=8)
    fig.tight_layout()
    return save_figure_png(fig, path)


def _saturation_note(axes, max_flow: float) -> None:
    """Add the flow length of full saturation (the colour wheel's rim) to the titles of flow panels drawn on one
    scale: without it the colours of two figures (or of a figure and the reader's idea of the motion) could not
    be compared."""
    for ax in axes:
        ax.set_title(f"{ax.get_title()}\nfull saturation at {max_flow:.3g} px", fontsize=8)


def _error_panel(plt, fig, ax, gt, pred, mask, max_ee_px: float | None, label: str = "AEE") -> None:
    """The endpoint error of ``pred`` against ``gt`` on ``mask`` (grey elsewhere, :data:`NOT_EVALUATED`), its
    mean in the title; the colour scale tops at ``max_ee_px`` (default the 99th percentile), its colour bar
    with an arrow where larger errors are shown (in the top colour)."""
    ee = np.sqrt((pred[0] - gt[0]) ** 2 + (pred[1] - gt[1]) ** 2)
    ee_shown = np.where(mask & np.isfinite(ee), ee, np.nan)
    if max_ee_px is None:
        vals = ee_shown[np.isfinite(ee_shown)]
        max_ee_px = float(np.percentile(vals, 99)) if vals.size else 1.0
        max_ee_px = max_ee_px if max_ee_px > 0 else 1.0
    cmap = plt.get_cmap("inferno").with_extremes(bad=NOT_EVALUATED)
    im = ax.imshow(ee_shown, cmap=cmap, vmin=0, vmax=max_ee_px, interpolation="nearest")
    vals = ee[mask & np.isfinite(ee)]
    mean = f"{label} {vals.mean():.3f} px over {vals.size} px" if vals.size else "no evaluated pixel"
    ax.set_title(f"endpoint error [px] (grey: not evaluated)\n{mean}", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=_extend(vals, max_ee_px))


def _extend(vals: np.ndarray, top: float) -> str:
    """The colour bar's ``extend``: an arrow at the top where some shown values lie above the scale's top
    (drawn in the top colour: the bar would otherwise pass them for errors at most ``top``)."""
    return "max" if vals.size and float(vals.max()) > top else "neither"


def save_flow_error_figure(path: str | os.PathLike, gt_px, pred_px, valid, *, title: str | None = None,
                           max_ee_px: float | None = None) -> Path:
    """PNG of a predicted flow against a GT with a validity mask (DSEC's): the GT on its valid pixels, the
    prediction everywhere (one colour scale), and the endpoint error on the valid pixels.

    Args: gt_px, pred_px: (2, H, W) displacements [px]; valid: (H, W) bool; title; max_ee_px: top of the error
    colour scale (default the 99th percentile)."""
    plt = _pyplot()
    gt = _flow("gt_px", gt_px)
    pred = _flow("pred_px", pred_px, gt.shape[1:])
    ok = _mask("valid", valid, gt.shape[1:])
    h, w = gt.shape[1:]
    fig, axes = plt.subplots(1, 3, figsize=(3 * 2.9, 2.9 * h / w + 0.9), squeeze=False)
    axes = axes[0]
    gt_mag = np.hypot(gt[0], gt[1])[ok & np.isfinite(gt).all(0)]
    shared = float(np.percentile(gt_mag, 99)) if gt_mag.size else 0.0
    shared = flow_panel(axes[0], gt, ok, shared if shared > 0 else None,
                        f"GT flow ({100 * ok.mean():.1f} % of the pixels valid)")
    flow_panel(axes[1], pred, None, shared, "predicted flow", wheel=False)
    _saturation_note(axes[:2], shared)
    _error_panel(plt, fig, axes[2], gt, pred, ok, max_ee_px, "EPE")
    return _save_titled(fig, path, title)


def save_window_figure(path: str | os.PathLike, gt_px, pred_px, event_count, eval_mask=None, *,
                       events=None, flow_px_per_s=None, t_ref_s: float | None = None,
                       title: str | None = None, max_ee_px: float | None = None) -> Path:
    """PNG of one evaluated window.

    Args:
        path: the PNG.
        gt_px, pred_px: (2, H, W) GT and predicted displacement over the window [px].
        event_count: (H, W) events per pixel in the window (the flow panels show pixels with events).
        eval_mask: (H, W) bool pixels the protocol evaluates (the error map shows those; default:
            pixels with events and non-zero GT).
        events: the window's :class:`cmax.events.Events`; with ``flow_px_per_s`` (2, H, W) [px/s] and
            ``t_ref_s`` adds the images of warped events at zero and at the predicted flow.
        title: figure title. max_ee_px: top of the error colour scale (default the 99th percentile).
    """
    plt = _pyplot()
    gt = _flow("gt_px", gt_px)
    pred = _flow("pred_px", pred_px, gt.shape[1:])
    shape = gt.shape[1:]
    count = real_array("event_count", event_count, FigureError, allow_bool=True)
    if count.shape != shape:
        raise FigureError(f"event_count: shape {count.shape} differs from the flow's {shape}")
    has_events = count > 0
    if eval_mask is None:
        em = has_events & (np.hypot(gt[0], gt[1]) > 0)
    else:
        em = _mask("eval_mask", eval_mask, shape)
    warp = events is not None and flow_px_per_s is not None and t_ref_s is not None
    if warp:
        flow_px_per_s = _flow("flow_px_per_s", flow_px_per_s, shape)
    ncols = 6 if warp else 4
    h, w = shape
    fig, axes = plt.subplots(1, ncols, figsize=(2.9 * ncols, 2.9 * h / w + 0.9), squeeze=False)
    axes = axes[0]
    vmax = float(np.percentile(count[has_events], 99)) if has_events.any() else 1.0
    axes[0].imshow(count, cmap="gray", vmin=0, vmax=max(vmax, 1e-9), interpolation="nearest")
    axes[0].set_title(f"events ({int(count.sum())})", fontsize=8)
    axes[0].set_xticks([])
    axes[0].set_yticks([])
    shared = flow_panel(axes[1], _without_no_gt(gt), has_events, None, "GT flow (pixels with events)",
                        no_value="no GT")  # (its scale: the 99th percentile of the GT shown)
    flow_panel(axes[2], pred, has_events, shared, "predicted flow", wheel=False)
    _saturation_note(axes[1:3], shared)
    _error_panel(plt, fig, axes[3], gt, pred, em, max_ee_px)
    if warp:
        before = warped_event_image(events, None, float(t_ref_s), shape)
        after = warped_event_image(events, flow_px_per_s, float(t_ref_s), shape)
        top = float(np.percentile(before[before > 0], 99)) if np.any(before > 0) else 1.0
        for ax, img, label, f in ((axes[4], before, "warped events, zero flow", None),
                                  (axes[5], after, "warped events, predicted flow", flow_px_per_s)):
            ax.imshow(img, cmap="gray", vmin=0, vmax=max(top, 1e-9), interpolation="nearest")
            contrast = warped_event_contrast(events, f, float(t_ref_s), shape)
            ax.set_title(f"{label}\ncontrast {contrast:.3g} (Gaussian IWE)", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    return _save_titled(fig, path, title)


def _without_no_gt(gt: np.ndarray, valid=None) -> np.ndarray:
    """``gt`` with NaN where it holds no GT: MVSEC's zero flow (and the propagated GT's, the protocols' invalid
    GT), non-finite values, and where given outside ``valid``. Drawn as zero flow it would be white, the
    colour of a still scene."""
    with np.errstate(invalid="ignore"):
        keep = np.hypot(gt[0], gt[1]) > 0
    if valid is not None:
        keep &= valid
    return np.where(keep, gt, np.nan)


def save_depth_figure(path: str | os.PathLike, gt_m, pred_m, event_mask, *, max_depth_m: float = 30.0,
                      title: str | None = None) -> Path:
    """PNG of one window's depth: GT and predicted depth [m] at the pixels with events (one colour scale,
    0 to the 99th percentile of the GT there, at most ``max_depth_m``), and the absolute error where GT
    depth is below ``max_depth_m`` (the pixels of the depth error at that threshold, whose mean the
    panel's title gives; grey elsewhere, :data:`NOT_EVALUATED`).

    ``gt_m``, ``pred_m``: (H, W) metres (NaN / inf in GT: no GT; inf in the prediction: at infinity, drawn in
    the colour beyond the scale's top, white);
    ``event_mask``: (H, W) bool or event counts.
    """
    plt = _pyplot()
    gt = real_array("gt_m", gt_m, FigureError)
    pred = real_array("pred_m", pred_m, FigureError)
    if gt.ndim != 2 or pred.shape != gt.shape:
        raise FigureError(f"gt_m and pred_m must be (H, W) of one shape, got {gt.shape} and {pred.shape}")
    ev = _mask("event_mask", event_mask, gt.shape)
    if not max_depth_m > 0:
        raise FigureError(f"max_depth_m must be positive, got {max_depth_m}")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
        evaluated = ev & has_gt & (gt < max_depth_m)
    err = np.where(evaluated, np.abs(gt - pred), np.nan)
    h, w = gt.shape
    fig, axes = plt.subplots(1, 3, figsize=(3.2 * 3, 3.2 * h / w + 0.9), squeeze=False)
    axes = axes[0]
    cmap = plt.get_cmap("viridis_r").with_extremes(bad="black", over="white")
    shown = gt[ev & has_gt]
    top = min(float(max_depth_m), float(np.percentile(shown, 99))) if shown.size else float(max_depth_m)
    top = top if top > 0 else 1.0
    # a prediction at infinity is beyond the scale (the "over" colour): imshow would mask inf as no value
    far = np.where(ev & (pred == np.inf), 2.0 * top, np.where(ev, pred, np.nan))
    for ax, img, label in ((axes[0], np.where(ev & has_gt, gt, np.nan), "GT depth [m] (pixels with events)"),
                           (axes[1], far, "predicted depth [m]")):
        im = ax.imshow(img, cmap=cmap, vmin=0, vmax=top, interpolation="nearest")
        ax.set_title(label, fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend="max")
    vals = err[np.isfinite(err)]
    top = float(np.percentile(vals, 99)) if vals.size else 1.0
    top = top if top > 0 else 1.0
    im = axes[2].imshow(err, cmap=plt.get_cmap("inferno").with_extremes(bad=NOT_EVALUATED), vmin=0,
                        vmax=top, interpolation="nearest")
    summary = f"mean {vals.mean():.3f} m over {vals.size} px" if vals.size else "no evaluated pixel"
    axes[2].set_title(f"|error| [m], GT < {max_depth_m:g} m (grey: not evaluated)\n{summary}", fontsize=8)
    fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.02, extend=_extend(vals, top))
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    return _save_titled(fig, path, title)


def _positions(name: str, a) -> np.ndarray:
    p = real_array(name, a, FigureError)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise FigureError(f"{name}: expected positions of shape (N, 3) with N >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise FigureError(f"{name}: holds NaN/inf")
    return p


def save_trajectory_figure(path: str | os.PathLike, gt_xyz, est_xyz, t_s=None, title: str | None = None,
                           labels: tuple[str, str] = ("GT", "estimate")) -> Path:
    """PNG of GT vs estimated camera positions.

    Args:
        gt_xyz, est_xyz: (N, 3) positions in metres (world frame), same N.
        t_s: optional (N,) times [s] for the per-axis panel (default the sample index).
        labels: legend entries.
    Panels: x-y and x-z projections (equal axis scale) and x, y, z against time.
    """
    plt = _pyplot()
    gt = _positions("gt_xyz", gt_xyz)
    est = _positions("est_xyz", est_xyz)
    if gt.shape != est.shape:
        raise FigureError(f"gt_xyz {gt.shape} and est_xyz {est.shape} must have the same shape")
    if t_s is None:
        t = np.arange(gt.shape[0], dtype=np.float64)
        t_label = "sample"
    else:
        t = real_array("t_s", t_s, FigureError)
        if t.shape != (gt.shape[0],):
            raise FigureError(f"t_s: expected shape ({gt.shape[0]},), got {t.shape}")
        t = t - t[0]
        t_label = "time [s]"
    fig, axes = plt.subplots(1, 3, figsize=(13.0, 4.0))
    for ax, (i, j) in zip(axes[:2], ((0, 1), (0, 2)), strict=True):
        ax.plot(gt[:, i], gt[:, j], "-", color="k", lw=1.5, label=labels[0])
        ax.plot(est[:, i], est[:, j], "--", color="tab:red", lw=1.2, label=labels[1])
        ax.plot(gt[0, i], gt[0, j], "o", color="k", ms=4)
        ax.set_xlabel(f"{'xyz'[i]} [m]")
        ax.set_ylabel(f"{'xyz'[j]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for c, color in zip(range(3), ("tab:blue", "tab:green", "tab:orange"), strict=True):
        axes[2].plot(t, gt[:, c], "-", color=color, lw=1.2, label=f"{'xyz'[c]} {labels[0]}")
        axes[2].plot(t, est[:, c], "--", color=color, lw=1.0, label=f"{'xyz'[c]} {labels[1]}")
    axes[2].set_xlabel(t_label)
    axes[2].set_ylabel("position [m]")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=6, ncol=2)
    drift = float(np.linalg.norm(gt[-1] - est[-1]))
    fig.suptitle((title + ": " if title else "") + f"trajectory, final position difference {drift:.3g} m",
                 fontsize=9)
    fig.tight_layout()
    return save_figure_png(fig, path)


def _series(name: str, a, n: int, allow_nan: bool = False) -> np.ndarray:
    s = real_array(name, a, FigureError)
    if s.shape != (n,):
        raise FigureError(f"{name}: expected shape ({n},), got {s.shape}")
    if not np.all(np.isfinite(s) | (allow_nan & np.isnan(s))):
        raise FigureError(f"{name}: holds {'inf' if allow_nan else 'NaN/inf'}")
    return s


def _legend_above(ax, handles) -> None:
    """The legend of an axes and its twin, above the axes: ``loc="best"`` only avoids the lines of the axes
    it is drawn on, so it covered the twin's curves (and points at the top of the range)."""
    ax.legend(handles, [h.get_label() for h in handles], fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0),
              ncol=2, frameon=False, borderaxespad=0.2)


def _from_zero(ax, values: np.ndarray) -> None:
    """The y axis from 0 to 8 % above the largest finite value (1 where there is none): with the bottom alone set,
    a constant series (a drive's GT translation per window) kept no margin above it and was drawn on the frame."""
    finite = values[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    ax.set_ylim(0.0, 1.08 * top if top > 0 else 1.0)


def save_egomotion_errors_figure(path: str | os.PathLike, t_s, arpe_deg, arre_rad, gt_translation_m,
                                 gt_rotation_rad, title: str | None = None) -> Path:
    """PNG of each window's egomotion errors over the sequence, above the GT motion they were measured on.

    Args:
        t_s: (N,) window times [s] (drawn from the first one).
        arpe_deg: (N,) translation-direction errors [deg]; NaN where a window's translation is not scored.
        arre_rad: (N,) rotation errors [rad] (drawn in degrees).
        gt_translation_m, gt_rotation_rad: (N,) the GT translation length [m] and rotation angle [rad] of
            each window.
    Panels: the errors per window with their means (dashed); the GT motion per window, translation in cm
    and rotation in degrees (a small translation is where a window's direction is least observable).
    """
    plt = _pyplot()
    t = real_array("t_s", t_s, FigureError)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)):
        raise FigureError(f"t_s: expected a finite (N,) array with N >= 1, got shape {t.shape}")
    n = t.size
    arpe = _series("arpe_deg", arpe_deg, n, allow_nan=True)
    arre = np.degrees(_series("arre_rad", arre_rad, n))
    step_cm = 100.0 * _series("gt_translation_m", gt_translation_m, n)
    rot = np.degrees(_series("gt_rotation_rad", gt_rotation_rad, n))
    t = t - t[0]
    fig, (ax_e, ax_m) = plt.subplots(2, 1, figsize=(9.0, 5.5), sharex=True)
    scored = ~np.isnan(arpe)
    if np.any(scored):
        ax_e.plot(t[scored], arpe[scored], "o-", color="tab:red", ms=3, lw=1.0,
                  label=f"ARPE (mean {np.mean(arpe[scored]):.2f}, median {np.median(arpe[scored]):.2f} deg)")
        ax_e.axhline(np.mean(arpe[scored]), color="tab:red", ls="--", lw=0.8)
    ax_e.set_ylabel("translation direction error [deg]", color="tab:red", fontsize=8)
    _from_zero(ax_e, arpe)
    ax_r = ax_e.twinx()
    ax_r.plot(t, arre, "s-", color="tab:blue", ms=3, lw=1.0,
              label=f"ARRE (mean {np.mean(arre):.3f}, median {np.median(arre):.3f} deg)")
    ax_r.axhline(np.mean(arre), color="tab:blue", ls="--", lw=0.8)
    ax_r.set_ylabel("rotation error [deg]", color="tab:blue", fontsize=8)
    _from_zero(ax_r, arre)
    handles = ax_e.get_legend_handles_labels()[0] + ax_r.get_legend_handles_labels()[0]
    _legend_above(ax_e, handles)
    ax_e.grid(alpha=0.3)
    ax_m.plot(t, step_cm, "o-", color="k", ms=3, lw=1.0, label="GT translation per window [cm]")
    ax_m.set_ylabel("GT translation [cm]", fontsize=8)
    _from_zero(ax_m, step_cm)
    ax_g = ax_m.twinx()
    ax_g.plot(t, rot, "s--", color="tab:gray", ms=3, lw=1.0, label="GT rotation per window [deg]")
    ax_g.set_ylabel("GT rotation [deg]", fontsize=8)
    _from_zero(ax_g, rot)
    handles = ax_m.get_legend_handles_labels()[0] + ax_g.get_legend_handles_labels()[0]
    _legend_above(ax_m, handles)
    ax_m.set_xlabel("time [s]")
    ax_m.grid(alpha=0.3)
    return _save_titled(fig, path, (title + ": " if title else "") + "egomotion errors per window")
