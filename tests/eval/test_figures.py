"""Evaluation figures: valid PNGs, the flow panels show exactly flow_to_rgb on the event pixels, the
colour-wheel inset, the error map, trajectories, bad shapes."""

from __future__ import annotations

import dataclasses

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cmax.events import from_arrays  # noqa: E402
from eval.colors import color_wheel_image, flow_to_rgb  # noqa: E402
from eval.figures import (  # noqa: E402
    FigureError,
    add_color_wheel_inset,
    flow_panel,
    save_depth_figure,
    save_egomotion_errors_figure,
    save_flow_figure,
    save_trajectory_figure,
    save_window_figure,
)
from tests.eval._figures import image_values, saved_figures  # noqa: E402

H, W = 24, 32
PNG = b"\x89PNG\r\n\x1a\n"


def flows(seed=0):
    rng = np.random.default_rng(seed)
    gt = np.stack([np.full((H, W), 2.0), np.full((H, W), -1.0)])
    pred = gt + rng.normal(0, 0.3, gt.shape)
    count = (rng.random((H, W)) < 0.4).astype(np.int64) * rng.integers(1, 5, (H, W))
    return gt, pred, count


def check_png(path, min_size=(50, 50)):
    assert path.read_bytes()[:8] == PNG
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= min_size[0] and img.shape[1] >= min_size[1]
    return img


def test_flow_panel_is_flow_to_rgb_on_event_pixels():
    gt, _, count = flows()
    gt[0, :, :5] = 7.0  # a longer part
    fig, ax = plt.subplots()
    used = flow_panel(ax, gt, count > 0, max_flow=None)
    shown = ax.images[0].get_array()
    expect_max = float(np.percentile(np.hypot(gt[0], gt[1])[count > 0], 99))
    assert used == pytest.approx(expect_max)
    np.testing.assert_array_equal(np.asarray(shown), flow_to_rgb(gt, count > 0, max_flow=expect_max))
    assert np.all(np.asarray(shown)[count == 0] == 0)  # no events: black
    assert len(ax.child_axes) == 1  # the colour-wheel inset
    np.testing.assert_array_equal(np.asarray(ax.child_axes[0].images[0].get_array()), color_wheel_image(64))
    plt.close(fig)


def test_inset_and_fixed_scale():
    gt, _, _ = flows()
    fig, ax = plt.subplots()
    assert flow_panel(ax, gt, None, max_flow=10.0, wheel=False) == 10.0
    assert ax.child_axes == []
    inset = add_color_wheel_inset(ax, size=32)
    assert inset.images[0].get_array().shape == (32, 32, 3)
    plt.close(fig)


def test_window_figure_png_and_error_map(tmp_path, monkeypatch):
    gt, pred, count = flows()
    import eval.figures as figmod

    saved = saved_figures(monkeypatch, figmod)
    path = save_window_figure(tmp_path / "w.png", gt, pred, count, count > 0, title="t")
    check_png(path)
    axes = saved["w.png"]
    shown = image_values(axes[3])
    ee = np.sqrt(((pred - gt) ** 2).sum(0))
    np.testing.assert_allclose(shown[count > 0], ee[count > 0])
    assert np.all(np.isnan(shown[count == 0]))
    assert "AEE" in axes[3].get_title()
    assert f"{ee[count > 0].mean():.3f}" in axes[3].get_title()


def test_flow_error_figure_shows_the_valid_pixels_error(tmp_path, monkeypatch):
    """``save_flow_error_figure`` (DSEC's GT with its valid mask): the error map is the endpoint error on the valid
    pixels, NaN elsewhere, its mean in the title; the prediction panel covers every pixel."""
    from eval.figures import save_flow_error_figure

    gt, pred, count = flows()
    valid = count > 0
    import eval.figures as figmod

    saved = saved_figures(monkeypatch, figmod)
    check_png(save_flow_error_figure(tmp_path / "e.png", gt, pred, valid, title="t"))
    axes = saved["e.png"]
    shown = image_values(axes[2])
    ee = np.sqrt(((pred - gt) ** 2).sum(0))
    np.testing.assert_allclose(shown[valid], ee[valid])
    assert np.all(np.isnan(shown[~valid]))
    assert f"EPE {ee[valid].mean():.3f} px over {int(valid.sum())} px" in axes[2].get_title()
    moving = np.hypot(*pred) > 0
    rgb = np.asarray(axes[1].images[0].get_array())
    assert np.all(rgb[moving & ~valid].max(axis=-1) > 0)  # (not blacked out where the GT is invalid)
    with pytest.raises(FigureError, match="valid"):
        save_flow_error_figure(tmp_path / "x.png", gt, pred, valid[:-1])


def test_window_figure_with_warped_events(tmp_path):
    rng = np.random.default_rng(1)
    n = 400
    t = np.sort(rng.uniform(0.0, 0.05, n))
    x = np.clip(rng.integers(2, 20, n) + 100.0 * t, 0, W - 1)
    y = rng.integers(2, 20, n).astype(np.float64)
    events = from_arrays(x, y, t, np.ones(n, np.int8), (H, W))
    flow = np.stack([np.full((H, W), 100.0), np.zeros((H, W))])
    count = np.zeros((H, W), np.int64)
    np.add.at(count, (np.rint(y).astype(int), np.rint(x).astype(int)), 1)
    path = save_window_figure(tmp_path / "w.png", flow * 0.05, flow * 0.05, count, events=events,
                              flow_px_per_s=flow, t_ref_s=0.0)
    img = check_png(path)
    plain = check_png(save_window_figure(tmp_path / "p.png", flow * 0.05, flow * 0.05, count))
    assert img.shape[1] > plain.shape[1]  # six panels instead of four


def test_flow_figure_and_trajectory(tmp_path):
    gt, _, count = flows()
    check_png(save_flow_figure(tmp_path / "f.png", gt, count > 0, title="flow"))
    s = np.linspace(0, 1, 20)
    gt_xyz = np.stack([s, np.sin(s), 0.1 * s], 1)
    check_png(save_trajectory_figure(tmp_path / "t.png", gt_xyz, gt_xyz + 0.01, t_s=100 + s))
    check_png(save_trajectory_figure(tmp_path / "t2.png", gt_xyz, gt_xyz))


def test_egomotion_errors_figure(tmp_path):
    t = 1000.0 + 0.125 * np.arange(12)
    arpe = np.linspace(1.0, 30.0, 12)
    arpe[3] = np.nan  # a window whose translation is not scored
    args = (arpe, np.full(12, 0.002), np.linspace(0.01, 0.05, 12), np.full(12, 0.03))
    check_png(save_egomotion_errors_figure(tmp_path / "e.png", t, *args, title="toy"))
    check_png(save_egomotion_errors_figure(tmp_path / "n.png", t[:1], [np.nan], [0.0], [0.0], [0.0]))
    with pytest.raises(FigureError, match=r"arre_rad: expected shape \(12,\)"):
        save_egomotion_errors_figure(tmp_path / "x.png", t, arpe, [0.1], *args[2:])
    with pytest.raises(FigureError, match="arre_rad: holds NaN/inf"):
        save_egomotion_errors_figure(tmp_path / "x.png", t, arpe, np.full(12, np.nan), *args[2:])
    with pytest.raises(FigureError, match="arpe_deg: holds inf"):
        save_egomotion_errors_figure(tmp_path / "x.png", t, np.full(12, np.inf), *args[1:])
    with pytest.raises(FigureError, match="t_s"):
        save_egomotion_errors_figure(tmp_path / "x.png", [], [], [], [], [])
    assert not (tmp_path / "x.png").exists()


def test_depth_figure_error_panel(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    gt = rng.uniform(1.0, 40.0, (H, W))
    gt[0, :5] = np.nan  # no GT there
    pred = gt + rng.normal(0, 0.5, (H, W))
    events = rng.random((H, W)) < 0.5
    import eval.figures as figmod

    saved = saved_figures(monkeypatch, figmod)
    check_png(save_depth_figure(tmp_path / "d.png", gt, pred, events, max_depth_m=30.0, title="t"))
    err = image_values(saved["d.png"][2])
    with np.errstate(invalid="ignore"):
        shown = events & np.isfinite(gt) & (gt < 30.0)
    np.testing.assert_allclose(err[shown], np.abs(gt - pred)[shown])
    assert np.all(np.isnan(err[~shown]))
    assert f"{np.abs(gt - pred)[shown].mean():.3f}" in saved["d.png"][2].get_title()
    with pytest.raises(FigureError, match="one shape"):
        save_depth_figure(tmp_path / "x.png", gt, pred[:-1], events)
    with pytest.raises(FigureError, match="max_depth_m"):
        save_depth_figure(tmp_path / "x.png", gt, pred, events, max_depth_m=0.0)


def test_bad_shapes(tmp_path):
    gt, pred, count = flows()
    with pytest.raises(FigureError, match="gt_px"):
        save_window_figure(tmp_path / "x.png", gt[0], pred, count)
    with pytest.raises(FigureError, match="pred_px"):
        save_window_figure(tmp_path / "x.png", gt, pred[:, :-1], count)
    with pytest.raises(FigureError, match="event_count"):
        save_window_figure(tmp_path / "x.png", gt, pred, count[:-1])
    with pytest.raises(FigureError, match="same shape"):
        save_trajectory_figure(tmp_path / "x.png", np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(FigureError, match="NaN"):
        save_trajectory_figure(tmp_path / "x.png", np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(FigureError, match="t_s"):
        save_trajectory_figure(tmp_path / "x.png", np.zeros((3, 3)), np.zeros((3, 3)), t_s=[1, 2])
    assert not list(tmp_path.iterdir())  # nothing written


def test_warped_event_contrast_rises_at_the_true_flow():
    """Integer-pixel events of points moving at (40, -25) px/s: the flow puts them back on their points, so
    the Gaussian IWE's contrast rises; the bilinear image of the same moved points keeps every event."""
    from eval.figures_solve import warped_event_contrast, warped_event_image

    rng = np.random.default_rng(2)
    px, py = rng.uniform(6, W - 7, 8), rng.uniform(6, H - 7, 8)
    t = np.sort(rng.uniform(0.0, 0.1, 200))
    k = rng.integers(0, 8, t.size)
    x, y = np.round(px[k] + 40.0 * t), np.round(py[k] - 25.0 * t)
    events = from_arrays(x, y, t, np.ones(t.size), (H, W))
    flow = np.stack([np.full((H, W), 40.0), np.full((H, W), -25.0)])
    zero = warped_event_contrast(events, None, 0.0, (H, W))
    assert warped_event_contrast(events, flow, 0.0, (H, W)) > 1.25 * zero  # measured 1.40x
    assert warped_event_contrast(events, -flow, 0.0, (H, W)) < zero
    np.testing.assert_allclose(warped_event_image(events, flow, 0.0, (H, W)).sum(), t.size)
    # a flow without values (NaN) at some pixels: their events are left out, the others drawn as before
    holes = flow.copy()
    holes[:, :, : W // 2] = np.nan
    left = x < W // 2 - 0.5
    rest = from_arrays(x[~left], y[~left], t[~left], np.ones(int((~left).sum())), (H, W))
    np.testing.assert_array_equal(warped_event_image(events, holes, 0.0, (H, W)),
                                  warped_event_image(rest, flow, 0.0, (H, W)))
    assert warped_event_contrast(events, holes, 0.0, (H, W)) == warped_event_contrast(rest, flow, 0.0, (H, W))


def _result_of(flows, status, i0, i1, t0, t1, shape):
    from cmax.result_file import SolveResult

    k = len(status)
    return SolveResult(np.asarray(t0, float), np.asarray(t1, float), np.asarray(flows, np.float32), np.ones(k),
                       np.ones(k), np.ones(k), np.ones(k, np.int64), np.asarray(i1) - np.asarray(i0), tuple(status),
                       shape, np.asarray(i0, np.int64), np.asarray(i1, np.int64))


def test_contrast_gains_per_ok_window_and_pick_windows():
    """`cmax solve --figure`'s sharpness summary: per ok window, the contrast of its own events at its flow
    over that at zero flow, with each window's own reference time t0; flagged and empty windows left out."""
    from cmax.driver import InMemorySource
    from eval.figures_solve import contrast_gains, pick_windows, warped_event_contrast

    rng = np.random.default_rng(5)
    px, py = rng.uniform(8, W - 9, 8), rng.uniform(8, H - 9, 8)
    t = np.sort(rng.uniform(0.0, 0.4, 800))
    k = rng.integers(0, 8, t.size)
    x, y = np.round(px[k] + 40.0 * (t % 0.1)), np.round(py[k] - 25.0 * (t % 0.1))  # the points restart each 0.1 s
    events = from_arrays(x, y, t, np.ones(t.size), (H, W))
    edges = np.searchsorted(t, [0.0, 0.1, 0.2, 0.3, 0.4])
    true = np.stack([np.full((H, W), 40.0), np.full((H, W), -25.0)])
    flows = [true, -true, true, true]
    status = ["ok", "ok", "no_motion", "ok"]
    res = _result_of(flows, status, edges[:-1], edges[1:], [0.0, 0.1, 0.2, 0.3], [0.1, 0.2, 0.3, 0.4], (H, W))
    idx, ratios = contrast_gains(InMemorySource(events), res)
    assert idx.tolist() == [0, 1, 3]  # the flagged window is not scored
    for j, r in zip(idx, ratios, strict=True):
        e = events.slice_time(0.1 * j, 0.1 * (j + 1))
        ref = warped_event_contrast(e, flows[j], 0.1 * j, (H, W)) / warped_event_contrast(e, None, 0.1 * j, (H, W))
        assert r == pytest.approx(ref, rel=1e-12)
    # the true flow sharpens its window (measured x1.4), the reversed one blurs it; each window's own t0
    # is its reference (at another reference time the true flow would move the points off the image)
    assert ratios[0] > 1.25 and ratios[2] > 1.25 and ratios[1] < 1.0
    # at most max_windows, spread over the ok windows; an empty window is skipped
    assert contrast_gains(InMemorySource(events), res, max_windows=2)[0].tolist() == [0, 3]
    empty = _result_of(flows, status, [0, 0, 0, 0], [0, 0, 0, 0], [0.0] * 4, [0.1] * 4, (H, W))
    assert contrast_gains(InMemorySource(events), empty)[0].size == 0
    with pytest.raises(ValueError, match="event_i0"):
        contrast_gains(InMemorySource(events), dataclasses.replace(res, event_i0=None, event_i1=None))
    # pick_windows: evenly spread ok windows; all windows where none is ok; none of an empty result
    assert pick_windows(res, 2) == [0, 3] and pick_windows(res, 3) == [0, 1, 3] and pick_windows(res, 9) == [0, 1, 3]
    flagged = _result_of(flows, ["no_motion"] * 4, edges[:-1], edges[1:], [0.0] * 4, [0.1] * 4, (H, W))
    assert pick_windows(flagged, 2) == [0, 3]
    assert pick_windows(_result_of(np.zeros((0, 2, H, W)), [], [], [], [], [], (H, W)), 3) == []


def test_complex_bool_and_string_inputs_are_refused_and_nothing_is_written(tmp_path):
    """The figures took a complex flow, depth, position or series with only numpy's ComplexWarning (drawn without
    the imaginary part), a bool one as 0 / 1 and numeric strings as numbers; masks and event counts may be bool."""
    gt, pred, count = flows()
    t = np.linspace(0.0, 1.0, 3)
    xyz = np.cumsum(np.ones((3, 3)), axis=0)
    depth = np.full((H, W), 5.0)
    cases = [
        (lambda a: save_window_figure(tmp_path / "w.png", a, pred, count), gt, "gt_px"),
        (lambda a: save_window_figure(tmp_path / "w.png", gt, a, count), pred, "pred_px"),
        (lambda a: save_flow_figure(tmp_path / "f.png", a), gt, "flow_px"),
        (lambda a: save_depth_figure(tmp_path / "d.png", a, depth, count), depth, "gt_m"),
        (lambda a: save_depth_figure(tmp_path / "d.png", depth, a, count), depth, "pred_m"),
        (lambda a: save_trajectory_figure(tmp_path / "t.png", a, xyz), xyz, "gt_xyz"),
        (lambda a: save_trajectory_figure(tmp_path / "t.png", xyz, a), xyz, "est_xyz"),
        (lambda a: save_trajectory_figure(tmp_path / "t.png", xyz, xyz, t_s=a), t, "t_s"),
        (lambda a: save_egomotion_errors_figure(tmp_path / "e.png", a, t, t, t, t), t, "t_s"),
        (lambda a: save_egomotion_errors_figure(tmp_path / "e.png", t, a, t, t, t), t, "arpe_deg"),
        (lambda a: save_egomotion_errors_figure(tmp_path / "e.png", t, t, t, t, a), t, "gt_rotation_rad"),
    ]
    for fn, good, name in cases:
        for bad, shown in ((good + 1e-3j, r"complex128 values \(complex: its imaginary part would be dropped\)"),
                           (good != 0, r"bool values \(bool"), (good.astype(str), r"<U\d+ values")):
            with pytest.raises(FigureError, match=rf"^{name} must hold real numbers, got {shown}"):
                fn(bad)
    for fn, name in ((lambda c: save_window_figure(tmp_path / "w.png", gt, pred, c), "event_count"),
                     (lambda c: save_window_figure(tmp_path / "w.png", gt, pred, count, c), "eval_mask"),
                     (lambda c: save_depth_figure(tmp_path / "d.png", depth, depth, c), "event_mask"),
                     (lambda c: save_flow_figure(tmp_path / "f.png", gt, c), "mask")):
        with pytest.raises(FigureError, match=rf"^{name} must hold real numbers \(or bools\), got complex128"):
            fn(count + 1j)
    assert not list(tmp_path.iterdir())  # nothing written
    check_png(save_window_figure(tmp_path / "w.png", gt, pred, count > 0, count > 0))
    check_png(save_depth_figure(tmp_path / "d.png", depth, depth, count > 0))


def test_flow_to_rgb_refuses_complex_flow_and_string_masks():
    """flow_to_rgb coloured a complex flow by its real part (numpy's ComplexWarning only), and took any string mask
    as True (every pixel shown)."""
    gt, _, count = flows()
    with pytest.raises(ValueError, match=r"^flow must hold real numbers, got complex128"):
        flow_to_rgb(gt + 1j)
    with pytest.raises(ValueError, match=r"^mask must hold real numbers \(or bools\), got <U"):
        flow_to_rgb(gt, mask=np.full((H, W), "False"))
    np.testing.assert_array_equal(flow_to_rgb(gt, mask=count), flow_to_rgb(gt, mask=count > 0))


def test_trajectory_comparison_and_warped_events_refuse_complex_inputs(tmp_path):
    """save_trajectory_comparison_figure drew complex positions and times by their real parts, warped_event_image
    moved events by a complex flow's real part (numpy's ComplexWarning only)."""
    from eval.figures_solve import warped_event_image
    from eval.trajectory import save_trajectory_comparison_figure

    xyz = np.cumsum(np.ones((3, 3)), axis=0)
    t = np.arange(3.0)
    for kw, name in ((dict(gt_xyz=xyz + 1j), "gt_xyz"), (dict(t_gt_s=t + 1j), "t_gt_s"),
                     (dict(estimates={"a": (xyz + 1j, t)}), r"estimates\['a'\]"),
                     (dict(estimates={"a": (xyz, t + 1j)}), r"estimates\['a'\] times")):
        args = {"gt_xyz": xyz, "estimates": {"a": (xyz, t)}, "t_gt_s": t, **kw}
        with pytest.raises(FigureError, match=rf"^{name} must hold real numbers, got complex128"):
            save_trajectory_comparison_figure(tmp_path / "c.png", **args)
    assert not list(tmp_path.iterdir())
    events = from_arrays(np.array([1.0, 2.0]), np.array([1.0, 1.0]), np.array([0.0, 0.01]), np.ones(2, np.int8),
                         (H, W))
    with pytest.raises(ValueError, match=r"^flow_px_per_s must hold real numbers, got complex128"):
        warped_event_image(events, np.zeros((2, H, W)) + 1j, 0.0, (H, W))


def test_flow_panel_wheel_must_be_a_bool():
    """wheel="no" drew the colour-wheel inset."""
    gt, _, _ = flows()
    fig, ax = plt.subplots()
    try:
        with pytest.raises(FigureError, match=r"^wheel must be True or False, got 'no'"):
            flow_panel(ax, gt, wheel="no")
        flow_panel(ax, gt, wheel=False)
        assert not ax.child_axes
    finally:
        plt.close(fig)


def _rgba(image) -> np.ndarray:
    """(H, W, 4) colours an ``imshow`` image is drawn with (its colour map's bad colour where masked / NaN)."""
    return np.asarray(image.to_rgba(image.get_array()), dtype=np.float64)


def test_error_maps_tell_zero_error_from_pixels_not_evaluated(tmp_path, monkeypatch):
    """inferno's zero is black: the pixels an error map does not evaluate are drawn in another colour, so an
    evaluated pixel without error is not taken for one outside the mask (flow and depth error maps)."""
    import eval.figures as figmod

    captured = saved_figures(monkeypatch, figmod)
    gt, pred, _ = flows()
    pred[:, :, : W // 2] = gt[:, :, : W // 2]  # exact on the left half
    mask = np.zeros((H, W), bool)
    mask[: H // 2] = True  # evaluated: the top half
    save_window_figure(tmp_path / "w.png", gt, pred, np.ones((H, W)), mask)
    rgba = _rgba(captured["w.png"][3].images[0])
    exact, outside = rgba[0, 0, :3], rgba[-1, 0, :3]
    assert np.abs(exact - outside).max() > 0.3  # (both black before)
    np.testing.assert_allclose(outside, matplotlib.colors.to_rgb(figmod.NOT_EVALUATED))
    assert "grey: not evaluated" in captured["w.png"][3].get_title()
    depth = np.full((H, W), 10.0)
    depth[H // 2:] = np.nan  # no GT: not evaluated
    save_depth_figure(tmp_path / "d.png", depth, depth, np.ones((H, W), bool))
    rgba = _rgba(captured["d.png"][2].images[0])  # (axes: the 3 panels, then their colour bars)
    assert np.abs(rgba[0, 0, :3] - rgba[-1, 0, :3]).max() > 0.3
    np.testing.assert_allclose(rgba[-1, 0, :3], matplotlib.colors.to_rgb(figmod.NOT_EVALUATED))


def test_error_colour_bars_show_that_larger_errors_are_clipped(tmp_path, monkeypatch):
    """The error scales top at the 99th percentile (or ``max_ee_px``): the errors above it are drawn in the top
    colour, and the colour bar says so with an arrow ("max"); a scale that holds every error has none."""
    import eval.figures as figmod

    captured = saved_figures(monkeypatch, figmod)
    gt, pred, _ = flows()
    count = np.ones((H, W))
    ee = np.sqrt(((pred - gt) ** 2).sum(0))
    save_window_figure(tmp_path / "clip.png", gt, pred, count, max_ee_px=float(np.median(ee)))
    save_window_figure(tmp_path / "all.png", gt, pred, count, max_ee_px=2.0 * float(ee.max()))
    assert captured["clip.png"][3].images[0].colorbar.extend == "max"
    assert captured["all.png"][3].images[0].colorbar.extend == "neither"
    depth = np.full((H, W), 10.0)
    wrong = depth.copy()
    wrong[0, 0] = 25.0  # one error far above the others' 99th percentile
    wrong[1:, :] += np.random.default_rng(3).uniform(0.0, 0.1, (H - 1, W))
    save_depth_figure(tmp_path / "d.png", depth, wrong, np.ones((H, W), bool))
    assert captured["d.png"][2].images[0].colorbar.extend == "max"
    save_depth_figure(tmp_path / "e.png", depth, depth + 0.5, np.ones((H, W), bool))
    assert captured["e.png"][2].images[0].colorbar.extend == "neither"


def test_depth_at_infinity_is_drawn_beyond_the_scale(tmp_path, monkeypatch):
    """A predicted depth of inf (at infinity) is the farthest depth there is: drawn in the colour beyond the
    scale's top (white, as depths past it), not in the "no value" black of pixels without events."""
    import eval.figures as figmod

    saved = saved_figures(monkeypatch, figmod)
    gt = np.full((H, W), 10.0)
    pred = gt.copy()
    pred[0, 0] = np.inf
    pred[0, 1] = 100.0  # beyond the scale
    events = np.ones((H, W), bool)
    events[-1, -1] = False  # no events: no value
    save_depth_figure(tmp_path / "d.png", gt, pred, events, max_depth_m=30.0)
    rgba = _rgba(saved["d.png"][1].images[0])
    np.testing.assert_allclose(rgba[0, 0], rgba[0, 1])  # (black before, as the pixel without events)
    np.testing.assert_allclose(rgba[0, 0, :3], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(rgba[-1, -1, :3], [0.0, 0.0, 0.0])


def test_a_flow_without_value_on_shown_pixels_is_grey_not_black(tmp_path, monkeypatch):
    """A prediction with holes (NaN) at pixels with events: those pixels are drawn grey, told apart from the
    black pixels without events, and the title says what grey means; finite flow is drawn as before."""
    import eval.figures as figmod

    gt, pred, count = flows()
    count[:, :4] = 1  # events there
    count[:, 4:8] = 0  # none there
    pred[:, :, :8] = np.nan  # no value in both
    fig, ax = plt.subplots()
    flow_panel(ax, pred, count > 0, max_flow=3.0, title="predicted flow")
    rgb = np.asarray(ax.images[0].get_array())
    grey = np.rint(255 * np.asarray(matplotlib.colors.to_rgb(figmod.NOT_EVALUATED)))
    assert np.all(rgb[:, :4] == grey)  # (black before)
    assert np.all(rgb[:, 4:8] == 0)
    finite = count > 0
    finite[:, :8] = False
    np.testing.assert_array_equal(rgb[finite], flow_to_rgb(pred, count > 0, max_flow=3.0)[finite])
    assert ax.get_title() == "predicted flow (grey: no flow)"
    flow_panel(ax, gt, count > 0, max_flow=3.0, title="GT")
    assert ax.get_title() == "GT"  # (no note without such pixels)
    plt.close(fig)
    saved = saved_figures(monkeypatch, figmod)
    save_flow_figure(tmp_path / "f.png", pred, count > 0, title="flow")
    assert saved["f.png"][0].get_title().endswith("(grey: no flow)")
    right = np.zeros((H, W), bool)
    right[:, 8:] = True
    save_flow_figure(tmp_path / "g.png", pred, right, title="flow")  # (its NaN pixels not shown)
    assert "grey" not in saved["g.png"][0].get_title()


def test_window_figure_draws_pixels_without_gt_grey_not_as_zero_flow(tmp_path, monkeypatch):
    """MVSEC's zero GT flow is "no GT" (the protocols do not score it): at pixels with events the GT panel
    draws it grey and says so, not white, the colour of a still scene."""
    import eval.figures as figmod

    saved = saved_figures(monkeypatch, figmod)
    gt, pred, _ = flows()
    gt[:, H // 2:] = 0.0  # no GT on the bottom half (the car hood of the outdoor sequences)
    count = np.ones((H, W))
    save_window_figure(tmp_path / "w.png", gt, pred, count)
    rgb = np.asarray(saved["w.png"][1].images[0].get_array())
    grey = np.rint(255 * np.asarray(matplotlib.colors.to_rgb(figmod.NOT_EVALUATED)))
    assert np.all(rgb[H // 2:] == grey)  # (white, 255, before)
    scale = float(np.hypot(2.0, -1.0))  # the 99th percentile of the GT there is
    np.testing.assert_array_equal(rgb[: H // 2], flow_to_rgb(gt, max_flow=scale)[: H // 2])
    assert saved["w.png"][1].get_title().startswith("GT flow (pixels with events) (grey: no GT)\n")


def test_flow_panels_of_one_scale_name_their_full_saturation(tmp_path, monkeypatch):
    """The window and DSEC figures colour GT and prediction on one scale: both panel titles give the flow length
    at full saturation (the colour wheel's rim), so that the colours can be read as pixels."""
    import eval.figures as figmod
    from eval.figures import save_flow_error_figure

    saved = saved_figures(monkeypatch, figmod)
    gt, pred, count = flows()
    gt[0, :, :3] = 9.0  # a longer part: the scale is the 99th percentile of the GT shown
    has = count > 0
    expect = float(np.percentile(np.hypot(gt[0], gt[1])[has], 99))
    save_window_figure(tmp_path / "w.png", gt, pred, count)
    for ax in saved["w.png"][1:3]:
        assert ax.get_title().endswith(f"\nfull saturation at {expect:.3g} px")
    save_flow_error_figure(tmp_path / "e.png", gt, pred, has)
    for ax in saved["e.png"][:2]:
        assert ax.get_title().endswith(f"\nfull saturation at {expect:.3g} px")


def test_egomotion_errors_legends_cover_no_curve(tmp_path, monkeypatch):
    """Each panel's legend names its own and its twin's curves; ``loc="best"`` avoided only its own axes' lines
    and was drawn over the twin's (here a constant rotation error at the top of its range): the legends sit
    above the panels, clear of every curve. Each y axis runs from 0 to a margin above its largest value (a constant
    GT translation was drawn on the frame's top edge)."""
    import eval.figures as figmod

    boxes = {}
    spied = []
    real = figmod.save_figure_png

    def spy(fig, path, dpi=110):
        fig.canvas.draw()
        spied.extend(fig.axes)
        for ax in fig.axes:
            if ax.get_legend() is not None:
                boxes[ax.get_ylabel()] = (ax.get_legend().get_window_extent(), ax.get_window_extent(),
                                          len(ax.get_legend().get_texts()))
        return real(fig, path, dpi)

    monkeypatch.setattr(figmod, "save_figure_png", spy)
    t = 0.03125 * np.arange(20)
    save_egomotion_errors_figure(tmp_path / "e.png", t, np.linspace(0.0, 10.0, 20), np.full(20, 0.005),
                                 np.full(20, 1.0), np.linspace(0.001, 0.004, 20), title="toy")
    assert sorted(boxes) == ["GT translation [cm]", "translation direction error [deg]"]
    # every axis from 0 with room above its largest value: the constant 100 cm per window was drawn on the frame
    tops = {ax.get_ylabel(): ax.get_ylim() for ax in spied}
    assert tops["GT translation [cm]"] == pytest.approx((0.0, 108.0))
    assert tops["rotation error [deg]"] == pytest.approx((0.0, 1.08 * np.degrees(0.005)))
    assert tops["translation direction error [deg]"] == pytest.approx((0.0, 10.8))
    for legend, axes, entries in boxes.values():
        assert entries == 2  # (the axes' curve and its twin's)
        assert legend.y0 >= axes.y1 - 1.0  # above the panel (inside it, at the top left, before)
