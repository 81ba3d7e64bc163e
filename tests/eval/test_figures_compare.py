"""eval.figures_compare: the demo's side-by-side figure draws the GT and each result's flow on one window of a
small simulated sequence; the GT panel draws the pixels without GT (MVSEC's zero flow) grey, not as zero flow."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cmax.mvsec import MvsecData  # noqa: E402
from cmax.result_file import ResultWriter, WindowRecord  # noqa: E402
from eval.colors import flow_to_rgb  # noqa: E402
from eval.flow_gt import propagate_flow_gt  # noqa: E402
from eval.mvsec_gt import MvsecGT  # noqa: E402
from tests.eval._figures import saved_figures  # noqa: E402
from tests.learned._egodepth_data import small_stereo_sequence  # noqa: E402


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"))


def _zero_flow_result(seq, path):
    with MvsecData(seq["data"], "left") as d:
        windows, size = d.frame_windows(1), d.sensor_size
    with ResultWriter(path, len(windows), size, {"method": "zero"}) as w:
        for k, (t0, t1, e0, e1) in enumerate(windows):
            w.write(k, WindowRecord(t0, t1, np.zeros((2, *size), np.float32), np.nan, np.nan, 0.0, 0, e1 - e0,
                                    "ok", e0, e1))
    return path, windows


def test_the_gt_panel_draws_pixels_without_gt_grey(seq, tmp_path, monkeypatch):
    import eval.figures as figmod
    import eval.figures_compare as compare

    saved = saved_figures(monkeypatch, compare)
    result, windows = _zero_flow_result(seq, tmp_path / "zero.h5")
    k = 2
    compare.save_comparison_figure(tmp_path / "c.png", seq["data"], seq["gt"], {"zero": result}, window=k)
    axes = saved["c.png"]
    t0, t1 = windows[k][:2]
    with MvsecGT(seq["gt"]) as gt_file:
        gt, valid = propagate_flow_gt(np.asarray(gt_file.flow_dist_ts), gt_file.flow_dist, t0, t1)
    with MvsecData(seq["data"], "left") as d:
        ev = d.events_between_times(t0, t1)
    has = np.zeros(gt.shape[1:], bool)
    has[ev.y.astype(np.int64), ev.x.astype(np.int64)] = True
    no_gt = has & ~(valid & (np.hypot(gt[0], gt[1]) > 0))
    with_gt = has & ~no_gt
    assert no_gt.sum() >= 5 and with_gt.sum() > 100  # (events where the GT is zero: 8 of this seed)
    rgb = np.asarray(axes[1].images[0].get_array())
    grey = np.rint(255 * np.asarray(matplotlib.colors.to_rgb(figmod.NOT_EVALUATED)))
    assert np.all(rgb[no_gt] == grey)  # (white where the GT is zero before)
    scale = float(np.percentile(np.hypot(gt[0], gt[1])[with_gt], 99))
    np.testing.assert_array_equal(rgb[with_gt], flow_to_rgb(gt, max_flow=scale)[with_gt])
    assert axes[0].get_title() == f"events ({len(ev)}), log(1 + count)"  # (its scale unsaid before)
    assert axes[1].get_title() == f"ground truth (grey: no GT)\nfull saturation at {scale:.3g} px"
    assert axes[2].get_title().endswith(f"\nfull saturation at {scale:.3g} px")
    assert np.all(np.asarray(axes[2].images[0].get_array())[has] == 255)  # zero flow: white


def test_the_default_window_lies_inside_a_given_section(seq, tmp_path, monkeypatch):
    """Given an evaluated section, the default window is the middle one of those ``cmax evaluate`` scores
    there (the demo's figure of real MVSEC drew the middle of the whole recording, outside the section)."""
    import eval.figures_compare as compare
    from eval.figures import FigureError

    saved = saved_figures(monkeypatch, compare)
    result, windows = _zero_flow_result(seq, tmp_path / "zero.h5")
    with MvsecGT(seq["gt"]) as gt_file:
        ts = np.asarray(gt_file.flow_dist_ts)
    covered = [k for k, (t0, t1, _, _) in enumerate(windows) if t0 >= ts[0] and t1 <= ts[-1]]
    assert len(covered) >= 6
    inside = covered[-3:]  # a section holding the last three windows the GT covers
    section = (windows[inside[0]][0], windows[inside[-1]][1])
    compare.save_comparison_figure(tmp_path / "a.png", seq["data"], seq["gt"], {"zero": result})
    compare.save_comparison_figure(tmp_path / "b.png", seq["data"], seq["gt"], {"zero": result}, section=section)
    titles = [saved[name][0].figure._suptitle.get_text() for name in ("a.png", "b.png")]
    k = covered[len(covered) // 2]
    assert k not in inside and titles[0].startswith(f"window {k}: ")
    t0, t1 = windows[inside[1]][:2]
    assert titles[1] == f"window {inside[1]}: {t0:.3f}-{t1:.3f} s"
    compare.save_comparison_figure(tmp_path / "d.png", seq["data"], seq["gt"], {"zero": result}, section=section,
                                   title="sim, dt = 1 frame")  # (a title kept the window unsaid)
    said = saved["d.png"][0].figure._suptitle.get_text()
    assert said == f"sim, dt = 1 frame; window {inside[1]}: {t0:.3f}-{t1:.3f} s"
    with pytest.raises(FigureError, match=r"covered by the GT inside the evaluated section \[5000\.000, 5001\.000\]"):
        compare.save_comparison_figure(tmp_path / "c.png", seq["data"], seq["gt"], {"zero": result},
                                       section=(5000.0, 5001.0))
