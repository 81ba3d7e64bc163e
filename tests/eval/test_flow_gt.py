"""GT flow propagation (EV-FlowNet's scheme): hand-computed cases and a naive per-pixel reference."""

import numpy as np
import pytest

from eval.flow_gt import FlowGTError, propagate_flow_gt, sample_nearest
from eval.mvsec_gt import MvsecGT, write_mvsec_gt

H, W = 10, 20


def const_flows(n, dx, dy):
    f = np.zeros((n, 2, H, W))
    f[:, 0] = dx
    f[:, 1] = dy
    return f


def getter(flows):
    return lambda i: flows[i]


def naive_propagate(ts, flows, t0, t1):
    """Per-pixel loops written from MVSEC.md section 4 (Python's round() is half-to-even too)."""
    k = int(np.searchsorted(ts, t0, side="right")) - 1
    gt_dt = ts[k + 1] - ts[k]
    if gt_dt > t1 - t0:
        return flows[k] * (t1 - t0) / gt_dt
    steps = [(k, (ts[k + 1] - t0) / gt_dt)]
    j = k + 1
    while ts[j + 1] < t1:
        steps.append((j, 1.0))
        j += 1
    steps.append((j, (t1 - ts[j]) / (ts[j + 1] - ts[j])))
    out = np.zeros((2, H, W))
    for y0 in range(H):
        for x0 in range(W):
            x, y = np.float32(x0), np.float32(y0)
            okx = oky = True
            for idx, scale in steps:
                xi, yi = round(float(x)), round(float(y))
                if 0 <= xi < W and 0 <= yi < H:
                    fx, fy = flows[idx][0, yi, xi], flows[idx][1, yi, xi]
                else:
                    fx = fy = 0.0
                okx &= fx != 0
                oky &= fy != 0
                x = np.float32(x + fx * scale)
                y = np.float32(y + fy * scale)
            out[0, y0, x0] = (x - x0) if okx else 0.0
            out[1, y0, x0] = (y - y0) if oky else 0.0
    return out


def test_scaling_inside_one_interval():
    ts = np.arange(6) * 0.1
    flows = const_flows(6, 3.0, -2.0)
    flows[1] = 7.0  # not used
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.02, 0.07)
    np.testing.assert_allclose(flow[0], 1.5)
    np.testing.assert_allclose(flow[1], -1.0)
    assert valid.all()


def test_window_straddling_two_intervals_but_shorter_uses_interval_k():
    # EV-FlowNet quirk: gt_dt > dt means scale flow k, even when the window runs into interval k+1.
    ts = np.arange(6) * 0.1
    flows = const_flows(6, 2.0, 2.0)
    flows[1] = 100.0
    flow, _ = propagate_flow_gt(ts, getter(flows), 0.08, 0.13)
    np.testing.assert_allclose(flow, 1.0)


def test_single_interval_valid_mask_marks_zero_gt():
    ts = np.arange(3) * 0.1
    flows = const_flows(3, 1.0, 0.0)
    flows[0, :, 4, 5] = 0.0
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.0, 0.05)
    assert not valid[4, 5] and valid.sum() == H * W - 1
    assert flow[0, 4, 5] == 0.0 and flow[0, 0, 0] == 0.5


def test_constant_flow_chained_with_partial_ends_and_leaving_the_image():
    # flow (3, 2) px per 0.1 s interval; window 0.05..0.35 = half + 2 whole + half intervals.
    ts = np.arange(8) * 0.1
    flows = const_flows(8, 3.0, 2.0)
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.05, 0.35)
    # Sampling happens at x0 + {0, 1.5, 4.5, 7.5}, y0 + {0, 1, 3, 5}; rint is half-to-even
    # (cv2.remap INTER_NEAREST): x0 = 11 -> 18.5 -> 18 (inside), x0 = 12 -> 19.5 -> 20 (outside).
    exp_valid = np.zeros((H, W), bool)
    exp_valid[: H - 5, :12] = True
    np.testing.assert_array_equal(valid, exp_valid)
    np.testing.assert_allclose(flow[0][exp_valid], 9.0, atol=1e-5)
    np.testing.assert_allclose(flow[1][exp_valid], 6.0, atol=1e-5)
    np.testing.assert_array_equal(flow[:, ~exp_valid], 0.0)


def test_piecewise_field_chained_exactly():
    ts = np.arange(5) * 0.1
    flows = np.zeros((5, 2, H, W))
    flows[0] = np.array([2.0, 1.0])[:, None, None]
    flows[1, 0, :, :10], flows[1, 1, :, :10] = 1.0, 1.0
    flows[1, 0, :, 10:], flows[1, 1, :, 10:] = 4.0, -2.0
    flows[2] = np.array([-1.0, 2.0])[:, None, None]
    # [0, 0.2]: whole interval 0, whole interval 1 (as the "partial" last step, scale 1).
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.0, 0.2)
    x0 = np.arange(W)[None, :].repeat(H, 0)
    exp_dx = np.where(x0 + 2 < 10, 3.0, 6.0)
    exp_dy = np.where(x0 + 2 < 10, 2.0, -1.0)
    inside = (x0 + 2 <= W - 1) & (np.arange(H)[:, None] + 1 <= H - 1)
    np.testing.assert_array_equal(valid, inside)
    np.testing.assert_allclose(flow[0][inside], exp_dx[inside])
    np.testing.assert_allclose(flow[1][inside], exp_dy[inside])
    # [0.1, 0.25]: whole interval 1, half of interval 2.
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.1, 0.25)
    y0 = np.arange(H)[:, None].repeat(W, 1)
    x1 = x0 + np.where(x0 < 10, 1.0, 4.0)
    y1 = y0 + np.where(x0 < 10, 1.0, -2.0)
    ok = (x1 <= W - 1) & (y1 >= 0) & (y1 <= H - 1)
    np.testing.assert_array_equal(valid, ok)
    np.testing.assert_allclose(flow[0][ok], (x1 - x0 - 0.5)[ok])
    np.testing.assert_allclose(flow[1][ok], (y1 - y0 + 1.0)[ok])


def test_zero_gt_on_the_path_masks_the_pixel():
    ts = np.arange(4) * 0.1
    flows = const_flows(4, 1.0, 1.0)
    flows[1, :, 3, 3] = 0.0  # pixel (2, 2) lands on (3, 3) after interval 0
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.0, 0.2)
    assert not valid[2, 2] and valid[2, 3]
    assert flow[0, 2, 2] == 0.0 and flow[1, 2, 2] == 0.0
    assert flow[0, 2, 3] == 2.0


def test_per_component_mask_quirk():
    # Sampled x-flow 0 but y-flow non-zero: EV-FlowNet zeroes the x displacement of that pixel only.
    ts = np.arange(4) * 0.1
    flows = const_flows(4, 1.0, 1.0)
    flows[1, 0, 3, 3] = 0.0
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.0, 0.2)
    assert valid[2, 2]
    assert flow[0, 2, 2] == 0.0 and flow[1, 2, 2] == 2.0


def test_matches_naive_reference_on_random_fields():
    rng = np.random.default_rng(3)
    ts = np.cumsum(rng.uniform(0.04, 0.06, 8))
    flows = rng.normal(0.0, 1.5, (8, 2, H, W))
    flows[rng.random((8, 2, H, W)) < 0.05] = 0.0
    for t0, t1 in [(ts[0] + 0.01, ts[4] - 0.003), (ts[1], ts[3]), (ts[2] + 0.02, ts[2] + 0.03),
                   (ts[0], ts[6] + 0.01)]:
        flow, _ = propagate_flow_gt(ts, getter(flows), t0, t1)
        np.testing.assert_allclose(flow, naive_propagate(ts, flows, t0, t1), atol=1e-6)


def test_sample_nearest_border_and_rounding():
    field = np.arange(12.0).reshape(3, 4)
    x = np.array([0.0, 0.5, 1.5, 3.4, 3.5, -0.5, -0.6])
    y = np.zeros_like(x)
    np.testing.assert_array_equal(sample_nearest(field, x, y), [0, 0, 2, 3, 0, 0, 0])


def test_errors_outside_gt_range():
    ts = np.array([0.0, 0.1, 0.2, 0.3])
    flows = const_flows(4, 1.0, 1.0)
    g = getter(flows)
    with pytest.raises(FlowGTError, match="outside the GT time range"):
        propagate_flow_gt(ts, g, -0.01, 0.05)
    with pytest.raises(FlowGTError, match="outside the GT time range"):
        propagate_flow_gt(ts, g, 0.3, 0.35)
    with pytest.raises(FlowGTError, match="after the last GT timestamp"):
        propagate_flow_gt(ts, g, 0.05, 0.31)
    with pytest.raises(FlowGTError, match="t1 > t0"):
        propagate_flow_gt(ts, g, 0.05, 0.05)
    with pytest.raises(FlowGTError, match="strictly increasing"):
        propagate_flow_gt(np.array([0.0, 0.1, 0.1]), g, 0.0, 0.05)


def test_window_of_the_last_gt_interval():
    """The window [gt_ts[-2], gt_ts[-1]] lies inside the GT: it is propagated as every window of exactly one GT
    interval is (the whole interval, then the zero-length step on the next flow frame, which masks), not
    refused as needing an interval past the last one (as it was: the last frame window of a sequence whose
    frames are at the GT times was left out as outside_gt)."""
    ts = np.array([0.0, 0.1, 0.2, 0.3])
    flows = const_flows(4, 1.0, -2.0)
    flows[2, 0], flows[2, 1] = 3.0, 0.5
    flows[3, :, :, :5] = 0.0  # no GT in frame 3's first columns: the zero-length step masks what lands there
    flow, valid = propagate_flow_gt(ts, getter(flows), 0.2, 0.3)
    # the same window of a GT that goes on for one more interval: the stamps after t1 change nothing
    longer = np.concatenate([flows, flows[3:]])
    ref, ref_valid = propagate_flow_gt(np.append(ts, 0.4), getter(longer), 0.2, 0.3)
    np.testing.assert_array_equal(flow, ref)
    np.testing.assert_array_equal(valid, ref_valid)
    lands = np.rint(np.arange(W) + 3.0)  # frame 3 sampled at x + 3: columns < 5 have no GT, > W - 1 are outside
    kept = (lands >= 5) & (lands <= W - 1)
    rows = np.rint(np.arange(H) + 0.5) <= H - 1  # (half to even: row 9 lands on 10, outside)
    np.testing.assert_array_equal(valid, rows[:, None] & kept[None, :])
    np.testing.assert_allclose(flow[0][valid], 3.0)
    np.testing.assert_allclose(flow[1][valid], 0.5)
    assert not np.any(flow[:, ~valid])


def test_bad_flow_shape_and_resolution_change():
    ts = np.arange(4) * 0.1
    with pytest.raises(FlowGTError, match=r"\(2, H, W\)"):
        propagate_flow_gt(ts, lambda i: np.zeros((H, W)), 0.0, 0.05)
    frames = [np.ones((2, H, W)), np.ones((2, H, W + 1)), np.ones((2, H, W))]
    with pytest.raises(FlowGTError, match="resolution"):
        propagate_flow_gt(ts, lambda i: frames[i], 0.0, 0.15)


def test_with_gt_file_reader(tmp_path):
    ts = 100.0 + np.arange(5) * 0.05
    flows = const_flows(5, 1.0, 0.5)
    path = write_mvsec_gt(tmp_path / "s_gt.hdf5", depth_image_rect=np.ones((2, H, W)),
                          depth_image_rect_ts=ts[:2], pose=np.tile(np.eye(4), (2, 1, 1)), pose_ts=ts[:2],
                          flow_dist=flows, flow_dist_ts=ts)
    with MvsecGT(path) as gt:
        flow, valid = propagate_flow_gt(gt.flow_dist_ts, gt.flow_dist, 100.0, 100.1)
    np.testing.assert_allclose(flow[:, valid], np.array([[2.0], [1.0]]) * np.ones((1, valid.sum())))


def test_nan_stamps_and_bounds_that_are_no_real_number_are_refused():
    """A NaN GT stamp passed the strictly-increasing check and the window was served by the wrong interval (a zero
    flow, or the chained flow of the intervals around the NaN); a string bound was numpy's bare error."""
    flow = np.ones((3, 2, 4, 5))
    for ts in ([0.0, np.nan, 0.1, 0.15], [0.0, 0.05, 0.1, np.nan]):
        with pytest.raises(FlowGTError, match=r"flow_dist_ts: holds 1 NaN/inf timestamp"):
            propagate_flow_gt(ts, lambda i: flow[i], 0.01, 0.02)
    for bounds in (("0.01", 0.02), (0.01, np.array([0.02, 0.03])), (0.01, True)):
        with pytest.raises(TypeError, match=r"t[01]_s must be a real number"):
            propagate_flow_gt([0.0, 0.05, 0.1, 0.15], lambda i: flow[i], *bounds)


def test_sample_nearest_refuses_mismatched_positions_and_a_field_that_is_no_image():
    """x and y of two shapes were numpy's bare broadcast error (or, broadcastable, an IndexError of the boolean
    mask); a 1-D field a bare unpacking error, a list field an AttributeError."""
    field = np.arange(9.0).reshape(3, 3)
    for x, y in ((np.zeros(4), np.zeros(5)), (np.zeros((3, 1)), np.zeros((1, 3)))):
        with pytest.raises(FlowGTError, match=r"x \(.*\) and y \(.*\) must have the same shape"):
            sample_nearest(field, x, y)
    with pytest.raises(FlowGTError, match=r"field: expected shape \(H, W\), got \(3,\)"):
        sample_nearest(np.ones(3), np.zeros(2), np.zeros(2))
    assert sample_nearest(field.tolist(), [0.0, 2.0], [1.0, 0.0]).tolist() == [3.0, 2.0]


def test_complex_or_bool_times_flows_and_positions_are_refused():
    """Complex GT stamps, GT flow frames or sampling positions lost their imaginary part with only numpy's
    ComplexWarning; a bool flow frame was 0 / 1 px."""
    ts = np.array([0.0, 0.05, 0.10])
    flows = const_flows(2, 1.0, 0.5)
    with pytest.raises(FlowGTError, match=r"^flow_dist_ts must hold real numbers, got complex128 values \(complex"):
        propagate_flow_gt(ts + 0j, getter(flows), 0.0, 0.02)
    for bad, dtype in ((flows[0] + 1e-3j, "complex128"), (flows[0] != 0, "bool")):
        with pytest.raises(FlowGTError, match=rf"^GT flow frame 0 must hold real numbers, got {dtype} values"):
            propagate_flow_gt(ts, lambda i, bad=bad: bad, 0.0, 0.02)
    field = np.arange(12.0).reshape(3, 4)
    with pytest.raises(FlowGTError, match=r"^x must hold real numbers, got complex128"):
        sample_nearest(field, np.array([1.0 + 0.4j]), np.array([1.0]))
    with pytest.raises(FlowGTError, match=r"^y must hold real numbers, got <U"):
        sample_nearest(field, np.array([1.0]), np.array(["1"]))
    assert sample_nearest(field, np.array([1], np.int32), np.array([2.0], np.float32)).tolist() == [9.0]


def test_float32_window_bounds_at_an_absolute_time_are_refused():
    """A float32 bound at 1.5e9 s is a multiple of 128 s: the window [1.5e9 + 63.99, 1.5e9 + 64.02) became
    [1.5e9, 1.5e9 + 128) and the propagation chained 128 s of GT for a 30 ms window, silently."""
    ts = 1.5e9 + np.arange(0.0, 200.0, 0.05)
    one = np.ones((2, 3, 4))
    t0, t1 = 1.5e9 + 63.99, 1.5e9 + 64.02
    flow, _ = propagate_flow_gt(ts, lambda i: one, t0, t1)
    np.testing.assert_allclose(flow, 0.6, rtol=1e-6)  # 0.03 s of a 0.05 s step's 1 px
    with pytest.raises(FlowGTError, match=r"^t0_s = 1500000000\.0 is float32, whose values are 128 s apart there"):
        propagate_flow_gt(ts, lambda i: one, np.float32(t0), np.float32(t1))
