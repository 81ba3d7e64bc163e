"""Flow/depth/egomotion metrics and the named protocols, against hand-computed cases."""

import dataclasses
import re

import numpy as np
import pytest
from scipy.linalg import expm, logm

from eval.metrics import (
    MetricsError,
    aggregate_depth_errors,
    aggregate_flow_errors,
    arpe_deg,
    arre_rad,
    depth_errors,
    direction_errors_deg,
    endpoint_error,
    event_count_image,
    event_mask_image,
    flow_error,
    flow_eval_mask,
    pose_at,
    relative_pose,
    rotation_angle_rad,
    rotation_errors_rad,
)
from eval.protocols import (
    EVALUATED_SECTIONS,
    PROTOCOLS,
    FlowProtocol,
    ProtocolError,
    get_protocol,
    is_outdoor,
    section_time_range,
)

H, W = 260, 346
EVF = PROTOCOLS["evflownet"]
STD = PROTOCOLS["standard"]


def case(points):
    """points: list of (row, col, gt (u, v), error (du, dv), events). Returns pred, gt, counts."""
    gt = np.zeros((2, H, W))
    pred = np.zeros((2, H, W))
    counts = np.zeros((H, W))
    for r, c, g, e, n in points:
        gt[:, r, c] = g
        pred[:, r, c] = np.add(g, e)
        counts[r, c] = n
    return pred, gt, counts


# ------------------------------------------------------------------------------- protocols

def test_region_masks_by_hand():
    m = EVF.region_mask((H, W), outdoor=False)
    assert m.sum() == 256 * 256
    assert m[2, 45] and m[257, 300] and not m[1, 45] and not m[2, 44] and not m[258, 100] and not m[100, 301]
    m = EVF.region_mask((H, W), outdoor=True)  # crop rows >= 190 dropped -> frame rows 2..191
    assert m.sum() == 190 * 256 and m[191, 100] and not m[192, 100]
    assert STD.region_mask((H, W), outdoor=False).all()
    m = STD.region_mask((H, W), outdoor=True)
    assert m.sum() == 193 * W and m[192, 0] and not m[193, 0]


def test_protocol_options_and_errors():
    p = get_protocol("standard", valid_gt="both_nonzero", event_mask="uint8")
    assert p.name == "standard" and p.valid_gt == "both_nonzero" and PROTOCOLS["standard"].valid_gt == "norm"
    assert FlowProtocol.from_dict(EVF.to_dict()) == EVF
    with pytest.raises(ProtocolError, match="unknown flow protocol"):
        get_protocol("zhu")
    with pytest.raises(ProtocolError, match="outlier="):
        get_protocol("standard", outlier="ee_lt_3")
    with pytest.raises(ProtocolError, match="bad protocol override"):
        get_protocol("standard", colour="red")
    with pytest.raises(ProtocolError, match="does not fit"):
        EVF.region_mask((200, 300), outdoor=False)
    with pytest.raises(ProtocolError, match="needs a crop"):
        FlowProtocol("x", hood_row=5, hood_frame="crop")
    with pytest.raises(ProtocolError, match="hood_row must be a whole row >= 0, got 2.5"):  # (a TypeError later)
        FlowProtocol("x", hood_row=2.5)
    with pytest.raises(ProtocolError, match="crop must hold whole pixels"):
        FlowProtocol("x", crop=(0, 0, 10.5, 20))
    assert FlowProtocol("x", hood_row=np.int64(190)).hood_row == 190
    with pytest.raises(ProtocolError, match="unknown protocol settings"):
        FlowProtocol.from_dict({"name": "x", "foo": 1})


def test_sections():
    assert is_outdoor("outdoor_day1") and not is_outdoor("indoor_flying1")
    assert section_time_range("outdoor_day1", first_event_t_s=100.0) == (322.4, 340.4)
    gt_ts = 50.0 + np.arange(2000) * 0.05
    t0, t1 = section_time_range("indoor_flying1", gt_ts=gt_ts)
    assert t0 == gt_ts[60] and t1 == gt_ts[1340]
    assert section_time_range("indoor_flying3", gt_ts=gt_ts[:1500])[1] == gt_ts[1499]  # clipped
    assert section_time_range("outdoor_day2", gt_ts=gt_ts) == (gt_ts[30], gt_ts[-1])
    sec = EVALUATED_SECTIONS["indoor_flying2"]
    assert (sec.start, sec.stop) == (140, 1500)
    with pytest.raises(ProtocolError, match="first_event_t_s"):
        section_time_range("outdoor_day1")
    with pytest.raises(ProtocolError, match="gt_ts"):
        section_time_range("indoor_flying2")
    with pytest.raises(ProtocolError, match="no evaluated section"):
        section_time_range("outdoor_night1")
    with pytest.raises(ProtocolError, match="outside"):
        section_time_range("indoor_flying2", gt_ts=gt_ts[:100])


# ------------------------------------------------------------------------------------ flow

# (row, col, gt, error, events): EE = 0, 3 (exactly), 5, 1 inside the crop;
# one pixel left of the crop (col 10, EE 4); one at frame row 192 (crop row 190, EE 2); one at row 193.
POINTS = [
    (50, 100, (1.0, 2.0), (0.0, 0.0), 1),
    (60, 100, (2.0, 1.0), (0.0, 3.0), 1),
    (70, 100, (-1.0, 1.0), (3.0, 4.0), 2),
    (80, 100, (0.5, -0.5), (1.0, 0.0), 1),
    (90, 10, (1.0, 1.0), (4.0, 0.0), 1),
    (192, 100, (1.0, 1.0), (0.0, 2.0), 1),
    (193, 100, (1.0, 1.0), (0.0, 10.0), 1),
]


def test_standard_indoor_by_hand():
    pred, gt, counts = case(POINTS)
    r = flow_error(pred, gt, counts, STD, outdoor=False)
    ee = [0, 3, 5, 1, 4, 2, 10]
    assert r["n_pixels"] == 7
    assert r["aee"] == pytest.approx(np.mean(ee))
    assert r["outlier_pct"] == pytest.approx(100 * 3 / 7)  # EE > 3: 5, 4, 10 (3 itself is not)


def test_standard_outdoor_drops_rows_from_193():
    pred, gt, counts = case(POINTS)
    r = flow_error(pred, gt, counts, STD, outdoor=True)
    assert r["n_pixels"] == 6 and r["aee"] == pytest.approx(np.mean([0, 3, 5, 1, 4, 2]))


def test_evflownet_crop_hood_and_outlier_rule():
    pred, gt, counts = case(POINTS)
    r = flow_error(pred, gt, counts, EVF, outdoor=False)  # col 10 out of the crop
    assert r["n_pixels"] == 6
    assert r["aee"] == pytest.approx(np.mean([0, 3, 5, 1, 2, 10]))
    # share(EE < 3) = 3 / (6 + 1e-5): EE == 3 counts as an outlier here.
    assert r["outlier_pct"] == pytest.approx(100 * (1 - 3 / (6 + 1e-5)), rel=1e-12)
    r = flow_error(pred, gt, counts, EVF, outdoor=True)  # crop rows >= 190 (frame >= 192) dropped
    assert r["n_pixels"] == 4
    assert r["aee"] == pytest.approx(np.mean([0, 3, 5, 1]))
    assert r["outlier_pct"] == pytest.approx(100 * (1 - 2 / (4 + 1e-5)), rel=1e-12)


def test_valid_gt_variants_and_inf():
    pts = [(50, 100, (1.0, 0.0), (1.0, 0.0), 1), (51, 100, (1.0, 2.0), (2.0, 0.0), 1),
           (52, 100, (0.0, 0.0), (5.0, 0.0), 1)]
    pred, gt, counts = case(pts)
    gt[:, 53, 100] = (np.inf, 1.0)
    counts[53, 100] = 1
    r = flow_error(pred, gt, counts, STD, outdoor=False)
    assert r["n_pixels"] == 2 and r["aee"] == pytest.approx(1.5)  # zero and inf GT excluded
    r = flow_error(pred, gt, counts, get_protocol("standard", valid_gt="both_nonzero"), outdoor=False)
    assert r["n_pixels"] == 1 and r["aee"] == pytest.approx(2.0)


def test_event_mask_variants_including_uint8_quirk():
    pts = [(50, 100, (1.0, 1.0), (1.0, 0.0), 1000), (51, 100, (1.0, 1.0), (2.0, 0.0), 3),
           (52, 100, (1.0, 1.0), (4.0, 0.0), 4), (53, 100, (1.0, 1.0), (8.0, 0.0), 0)]
    pred, gt, counts = case(pts)
    r = flow_error(pred, gt, counts, STD, outdoor=False)
    assert r["n_pixels"] == 3 and r["aee"] == pytest.approx(7 / 3)
    # uint8(3 * 255 / 1000) = 0 is dropped, uint8(4 * 255 / 1000) = 1 kept.
    r = flow_error(pred, gt, counts, get_protocol("standard", event_mask="uint8"), outdoor=False)
    assert r["n_pixels"] == 2 and r["aee"] == pytest.approx(2.5)
    r = flow_error(pred, gt, counts, get_protocol("standard", event_mask="none"), outdoor=False)
    assert r["n_pixels"] == 4 and r["aee"] == pytest.approx(15 / 4)
    assert not event_mask_image(np.zeros((2, 2)), "uint8").any()
    # with a crop, the peak is the crop's (EV-FlowNet's count image is its cropped input): a hot pixel
    # outside the crop (row 0 is above the evflownet crop's rows 2..257) does not empty the mask
    counts[0, 10] = 10**6
    evf = get_protocol("evflownet", event_mask="uint8")
    r = flow_error(pred, gt, counts, evf, outdoor=False)
    assert r["n_pixels"] == 2 and r["aee"] == pytest.approx(2.5)
    assert flow_error(pred, gt, counts, get_protocol("standard", event_mask="uint8"), outdoor=False)["n_pixels"] == 0
    with pytest.raises(MetricsError, match="non-negative"):
        event_mask_image(-np.ones((2, 2)), "any")


def test_relative_outlier_rule():
    pts = [(50, 100, (100.0, 0.0), (4.0, 0.0), 1),  # EE 4 <= 5% of 100: not an outlier
           (51, 100, (10.0, 0.0), (4.0, 0.0), 1),   # EE 4 > 3 and > 0.5: outlier
           (52, 100, (1.0, 0.0), (2.0, 0.0), 1)]    # EE 2: not
    pred, gt, counts = case(pts)
    r = flow_error(pred, gt, counts, get_protocol("standard", outlier="ee_gt_3_and_rel"), outdoor=False)
    assert r["outlier_pct"] == pytest.approx(100 / 3)
    assert flow_error(pred, gt, counts, STD, outdoor=False)["outlier_pct"] == pytest.approx(200 / 3)


def test_gt_valid_mask_option():
    pred, gt, counts = case(POINTS[:4])
    gv = np.ones((H, W), bool)
    gv[50, 100] = False
    p = get_protocol("standard", use_gt_valid_mask=True)
    assert flow_error(pred, gt, counts, p, False, gt_valid=gv)["n_pixels"] == 3
    assert flow_error(pred, gt, counts, STD, False, gt_valid=gv)["n_pixels"] == 4
    assert flow_eval_mask(gt, counts, p, False, gv).sum() == 3


def test_empty_window_and_bad_input():
    pred, gt, counts = case([])
    r = flow_error(pred, gt, counts, STD, outdoor=False)
    assert r["n_pixels"] == 0 and np.isnan(r["aee"]) and np.isnan(r["outlier_pct"])
    pred, gt, counts = case(POINTS[:2])
    pred[0, 50, 100] = np.nan
    with pytest.raises(MetricsError, match="NaN/inf at 1 evaluated"):
        flow_error(pred, gt, counts, STD, outdoor=False)
    pred[0, 50, 100] = 0
    pred[0, 0, 0] = np.nan  # not evaluated: fine
    flow_error(pred, gt, counts, STD, outdoor=False)
    with pytest.raises(MetricsError, match="different shapes"):
        flow_error(pred[:, :-1], gt, counts, STD, outdoor=False)
    with pytest.raises(MetricsError, match="event count image"):
        flow_error(pred, gt, counts[:-1], STD, outdoor=False)
    with pytest.raises(MetricsError, match=r"\(2, H, W\)"):
        endpoint_error(pred[0], gt[0])


def test_protocol_by_name():
    """flow_error and flow_eval_mask take a preset's name, as evaluate_flow(protocol="standard") does (a name was a
    bare AttributeError, "'str' object has no attribute 'valid_gt'"); anything else is a TypeError naming it."""
    pred, gt, counts = case(POINTS)
    for name in ("standard", "evflownet"):
        for outdoor in (False, True):
            assert flow_error(pred, gt, counts, name, outdoor) == flow_error(pred, gt, counts, PROTOCOLS[name],
                                                                              outdoor)
            np.testing.assert_array_equal(flow_eval_mask(gt, counts, name, outdoor),
                                          flow_eval_mask(gt, counts, PROTOCOLS[name], outdoor))
    with pytest.raises(ProtocolError, match="unknown flow protocol 'std'"):
        flow_error(pred, gt, counts, "std", False)
    for call in (flow_error, lambda *a: flow_eval_mask(*a[1:])):
        with pytest.raises(TypeError, match=r"^protocol must be an eval\.protocols\.FlowProtocol or the name of one "
                                            r"\(\"standard\", \"evflownet\"\), got NoneType$"):
            call(pred, gt, counts, None, False)


def test_aggregation_is_mean_of_window_means():
    rows = [{"aee": 1.0, "outlier_pct": 0.0, "n_pixels": 1}, {"aee": 3.0, "outlier_pct": 50.0, "n_pixels": 3},
            {"aee": float("nan"), "outlier_pct": float("nan"), "n_pixels": 0}]
    a = aggregate_flow_errors(rows)
    assert a["aee"] == 2.0 and a["outlier_pct"] == 25.0  # not the pooled 2.5
    assert a["n_windows"] == 2 and a["n_empty"] == 1 and a["n_pixels"] == 4
    assert np.isnan(aggregate_flow_errors([])["aee"])


def test_event_count_image():
    c = event_count_image(np.array([0.0, 0.4, 2.6, 5.0, -1.0]), np.array([0.0, 0.0, 1.2, 0.0, 0.0]), (2, 4))
    expected = np.zeros((2, 4), int)
    expected[0, 0] = 2
    expected[1, 3] = 1
    np.testing.assert_array_equal(c, expected)


# ----------------------------------------------------------------------------------- depth

def test_depth_thresholds_nan_inf_by_hand():
    gt = np.array([[5.0, 15.0, 25.0, 35.0], [np.nan, np.inf, 0.0, -1.0], [9.99, 10.0, 8.0, 3.0]])
    pred = np.array([[6.0, 13.0, 20.0, 0.0], [1.0, 1.0, 1.0, 1.0], [9.99, 11.0, 8.0, np.nan]])
    ev = np.ones(gt.shape, bool)
    ev[2, 2] = False   # no events: dropped
    ev[2, 3] = False   # NaN prediction without events is not evaluated
    r = depth_errors(pred, gt, ev)
    assert r[10.0] == {"error_m": pytest.approx((1 + 0) / 2), "n_pixels": 2}      # 5, 9.99 (10 is not < 10)
    assert r[20.0] == {"error_m": pytest.approx((1 + 2 + 0 + 1) / 4), "n_pixels": 4}
    assert r[30.0] == {"error_m": pytest.approx((1 + 2 + 5 + 0 + 1) / 5), "n_pixels": 5}
    counts = ev.astype(int) * 3
    assert depth_errors(pred, gt, counts)[10.0]["n_pixels"] == 2
    ev[2, 3] = True
    with pytest.raises(MetricsError, match="depth prediction holds NaN"):
        depth_errors(pred, gt, ev)
    with pytest.raises(MetricsError, match="same"):
        depth_errors(pred[:2], gt, ev)
    with pytest.raises(MetricsError, match="positive"):
        depth_errors(pred, gt, ~ev, thresholds=(0,))


def test_depth_aggregation():
    frames = [{10.0: {"error_m": 1.0, "n_pixels": 5}}, {10.0: {"error_m": 3.0, "n_pixels": 1}},
              {10.0: {"error_m": float("nan"), "n_pixels": 0}}]
    a = aggregate_depth_errors(frames)
    assert a[10.0] == {"error_m": 2.0, "n_frames": 2, "n_empty": 1}


# ------------------------------------------------------------------------------- egomotion

def rot(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return expm(angle * kx)


def pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_arre_known_angle_both_norms():
    R_gt = rot([1, 2, 3], 0.3)
    R_pred = np.eye(3)
    assert arre_rad(R_pred, R_gt) == pytest.approx(0.3, abs=1e-12)
    assert arre_rad(R_pred, R_gt, norm="frobenius") == pytest.approx(0.3 * np.sqrt(2), abs=1e-12)
    # The Frobenius variant is literally ||logm(R_pred^T R_gt)||_F.
    R_pred = rot([0, 1, 0], 0.1)
    fro = np.linalg.norm(logm(R_pred.T @ R_gt).real)
    assert arre_rad(R_pred, R_gt, norm="frobenius") == pytest.approx(fro, rel=1e-9)
    # Mean over windows; tiny and near-pi angles stay accurate.
    Rs = np.stack([rot([0, 0, 1], 1e-7), rot([1, 0, 0], np.pi - 1e-4)])
    assert arre_rad(np.stack([np.eye(3)] * 2), Rs) == pytest.approx((1e-7 + np.pi - 1e-4) / 2, rel=1e-9)
    assert rotation_angle_rad(rot([0, 0, 1], 1e-7)) == pytest.approx(1e-7, rel=1e-6)
    with pytest.raises(MetricsError, match="unknown ARRE norm"):
        arre_rad(R_pred, R_gt, norm="l1")
    with pytest.raises(MetricsError, match="matching"):
        arre_rad(np.eye(3), np.stack([np.eye(3)]))


def test_arre_refuses_non_rotations():
    R = rot([1, 2, 3], 0.3)
    reflect = np.diag([1.0, 1.0, -1.0])
    for bad, what in ((2 * R, "R_pred"), (reflect, "R_pred"), (R + 1e-3, "R_pred"), (np.zeros((3, 3)), "R_pred")):
        with pytest.raises(MetricsError, match=rf"^{what}: 1 of 1 matrices are not rotations"):
            arre_rad(bad, R)
    with pytest.raises(MetricsError, match=r"^R_gt: 1 of 2 matrices are not rotations .*R_gt\[1\] has .*det = -1"):
        arre_rad(np.stack([R, R]), np.stack([R, reflect]))
    # float32 rounding of a rotation (and of an interpolated GT pose) is no error
    assert arre_rad(R.astype(np.float32), R) == pytest.approx(0.0, abs=1e-6)


def test_event_count_image_bad_input():
    assert event_count_image([0.4, 1.6, np.nan, 99], [0, 0, 0, 0], (2, 3)).tolist() == [[1, 0, 1], [0, 0, 0]]
    with pytest.raises(MetricsError, match="1-D arrays of one length"):
        event_count_image([1.0, 2.0], [1.0], (4, 4))
    with pytest.raises(MetricsError, match="sensor_size must be positive"):
        event_count_image([1.0], [1.0], (-2, 4))


def test_arpe_cases():
    assert arpe_deg([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
    assert arpe_deg([1, 1, 0], [3, 3, 0]) == pytest.approx(0.0, abs=1e-6)
    assert arpe_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(180.0)
    assert arpe_deg([[1, 0, 0], [1, 0, 0]], [[0, 0, 5], [1, 1, 0]]) == pytest.approx((90 + 45) / 2)
    with pytest.raises(MetricsError, match="zero translations"):
        arpe_deg([0, 0, 0], [1, 0, 0])
    # the direction of a very long or very short vector (its squared norm over- or underflows)
    assert arpe_deg([1e200, 1e200, 0], [1, 0, 0]) == pytest.approx(45.0)
    assert arpe_deg([[1e-200, 1e-200, 0], [0, 3e-320, 0]], [[1, 0, 0], [0, 1, 0]]) == pytest.approx(22.5)
    # NaN and empty inputs: an error, not a NaN mean
    with pytest.raises(MetricsError, match=r"translations hold NaN/inf \(1 predicted values, 0 GT\)"):
        arpe_deg([np.nan, 0, 1], [0, 0, 1])
    with pytest.raises(MetricsError, match="no translations to score"):
        arpe_deg(np.zeros((0, 3)), np.zeros((0, 3)))
    bad = np.eye(3)
    bad[0, 0] = np.nan
    with pytest.raises(MetricsError, match="rotations hold NaN/inf"):
        arre_rad(bad, np.eye(3))
    with pytest.raises(MetricsError, match="no rotations to score"):
        arre_rad(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))


def test_per_window_errors_against_naive():
    """The per-window terms of ARPE / ARRE against a naive arccos / logm, and their means are the metrics."""
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    naive = np.degrees(np.arccos(np.clip(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1),
                                         -1, 1)))
    each = direction_errors_deg(a, b)
    assert each.shape == (50,)
    np.testing.assert_allclose(each, naive, atol=1e-6)
    assert arpe_deg(a, b) == pytest.approx(np.mean(naive), rel=1e-9)
    one = direction_errors_deg([1, 0, 0], [0, 0, 3])
    assert one.shape == () and float(one) == pytest.approx(90.0)
    Rp = np.stack([rot(rng.normal(size=3), th) for th in rng.uniform(0.01, 3.0, 20)])
    Rg = np.stack([rot(rng.normal(size=3), th) for th in rng.uniform(0.01, 3.0, 20)])
    theta = np.array([np.linalg.norm(logm(p.T @ g).real) / np.sqrt(2) for p, g in zip(Rp, Rg, strict=True)])
    np.testing.assert_allclose(rotation_errors_rad(Rp, Rg), theta, rtol=1e-7)
    np.testing.assert_allclose(rotation_errors_rad(Rp, Rg, "frobenius"), np.sqrt(2) * theta, rtol=1e-7)
    assert arre_rad(Rp, Rg) == pytest.approx(np.mean(theta), rel=1e-7)
    with pytest.raises(MetricsError, match="zero translations"):
        direction_errors_deg([[1, 0, 0], [0, 0, 0]], [[1, 0, 0], [1, 0, 0]])
    with pytest.raises(MetricsError, match="not rotations"):
        rotation_errors_rad(2 * Rp, Rg)


def test_relative_pose_and_interpolation():
    T0 = pose(rot([0, 0, 1], np.pi / 2), [1.0, 0.0, 0.0])
    T1 = pose(rot([0, 0, 1], np.pi / 2), [1.0, 2.0, 0.0])
    rel = relative_pose(T0, T1)
    # Moving +2 along world y = camera 0's +x axis (camera x is world y after the 90 deg yaw).
    np.testing.assert_allclose(rel[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rel[:3, 3], [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(T0 @ rel, T1, atol=1e-12)
    batch = relative_pose(np.stack([T0, T1]), np.stack([T1, T0]))
    np.testing.assert_allclose(batch[1], np.linalg.inv(T1) @ T0, atol=1e-12)
    with pytest.raises(MetricsError, match="last row"):
        relative_pose(np.zeros((4, 4)), T0)
    ts = np.array([0.0, 1.0])
    poses = np.stack([pose(np.eye(3), [0, 0, 0]), pose(rot([0, 0, 1], 0.2), [2.0, 4.0, 0.0])])
    mid = pose_at(ts, poses, 0.25)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 0.0])
    assert rotation_angle_rad(mid[:3, :3]) == pytest.approx(0.05)
    np.testing.assert_allclose(pose_at(ts, poses, 1.0), poses[1], atol=1e-15)
    with pytest.raises(MetricsError, match="outside"):
        pose_at(ts, poses, 1.5)
    # GT stored coarsely (3 decimals): the last pose's rotation is projected as the interpolated ones are,
    # so a window ending there is still scored by arre_rad (which refuses non-rotations)
    coarse = np.round(poses, 3)
    last, inner = pose_at(ts, coarse, 1.0), pose_at(ts, coarse, 0.999)
    for T in (last, inner):
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(last, coarse[1], atol=1e-3)
    assert arre_rad(last[:3, :3], inner[:3, :3]) < 1e-2


def test_protocol_is_frozen_dataclass():
    with pytest.raises(dataclasses.FrozenInstanceError):
        STD.outlier_px = 5.0


def test_poses_whose_rotation_part_is_no_rotation_are_refused():
    """relative_pose inverts a pose by the transpose of its rotation part: a scaled one gave a wrong pose without a
    word; pose_at's slerp projected it, and a reflected one was scipy's bare ValueError."""
    scaled = np.eye(4)
    scaled[:3, :3] *= 2.0
    with pytest.raises(MetricsError, match=r"T_w_c0: 1 of 1 matrices are not rotations"):
        relative_pose(scaled, np.eye(4))
    with pytest.raises(MetricsError, match=r"T_w_c1\[1\] has max"):
        relative_pose(np.eye(4), np.stack([np.eye(4), scaled]))
    reflected = np.eye(4)
    reflected[0, 0] = -1.0
    for bad in (scaled, reflected):
        with pytest.raises(MetricsError, match=r"poses: 2 of 2 matrices are not rotations"):
            pose_at([0.0, 1.0], np.stack([bad, bad]), 0.5)
    # a pose off by 2.5e-3 (an elementwise interpolation of GT poses 0.1 rad apart) is still one
    near = np.eye(4)
    near[:3, :3] = (np.eye(3) + expm(np.array([[0.0, -0.1, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]]))) / 2
    np.testing.assert_allclose(relative_pose(near, near)[:3, 3], 0.0)


def test_pose_at_refuses_nan_stamps_and_times_that_are_no_real_number():
    """A NaN pose stamp passed the order check (scipy's bare ValueError, or a 'time outside [nan, ...]' error); a
    bool time was 1 s, a string or an array numpy's bare errors."""
    poses = np.stack([np.eye(4)] * 3)
    for ts in ([0.0, np.nan, 2.0], [np.nan, 1.0, 2.0]):
        with pytest.raises(MetricsError, match=r"pose_ts: holds 1 NaN/inf timestamp"):
            pose_at(ts, poses, 1.5)
    for t in (True, "0.5", np.array([0.5, 0.6]), 0.5 + 1j):
        with pytest.raises(TypeError, match=r"t_s must be a real number"):
            pose_at([0.0, 1.0, 2.0], poses, t)
    np.testing.assert_array_equal(pose_at([0.0, 1.0, 2.0], poses, np.float32(0.5)), np.eye(4))


def test_section_time_range_refuses_bad_gt_ts_and_first_event_time():
    """NaN GT stamps or a NaN first event time gave a (nan, nan) section (no window is in it), decreasing stamps an
    inverted one, a scalar gt_ts a bare IndexError and a string first_event_t_s numpy's bare ValueError."""
    gt_ts = 50.0 + np.arange(2000) * 0.05
    for bad in (np.full(2000, np.nan), gt_ts[::-1]):
        with pytest.raises(ProtocolError, match=r"indoor_flying1: gt_ts must be finite and strictly increasing"):
            section_time_range("indoor_flying1", gt_ts=bad)
    for bad in (5.0, gt_ts[:, None]):
        with pytest.raises(ProtocolError, match=r"gt_ts must be the \(F,\) GT timestamps, got shape"):
            section_time_range("indoor_flying1", gt_ts=bad)
    with pytest.raises(ProtocolError, match=r"outdoor_day1: first_event_t_s must be finite"):
        section_time_range("outdoor_day1", first_event_t_s=float("nan"))
    with pytest.raises(TypeError, match=r"first_event_t_s must be a real number"):
        section_time_range("outdoor_day1", first_event_t_s="100")
    assert section_time_range("outdoor_day1", first_event_t_s=np.float64(100.0)) == (322.4, 340.4)


def test_event_count_image_sensor_size_must_be_two_whole_numbers():
    """int() truncated (2.7, 3.2) to 2 x 3 and (2, 3, 4) to its first two, read ("26", "34") and True as 1; a NaN
    or a scalar size was a bare ValueError / TypeError."""
    for bad in ((2.7, 3.2), (2, 3, 4), ("26", "34"), (True, 3), (float("nan"), 3), 5, None):
        with pytest.raises(MetricsError, match=r"sensor_size must be positive whole numbers \(height, width\)"):
            event_count_image([0.0], [0.0], bad)
    assert event_count_image([0.0], [1.0], (np.int64(2), 3.0)).tolist() == [[0, 0, 0], [1, 0, 0]]


def test_protocol_settings_that_are_no_numbers_or_bools_are_refused():
    """A string crop was read as numbers, a string hood_row or outlier_px was a bare TypeError of a comparison,
    outlier_px=True was 1 px and use_gt_valid_mask="no" was taken as true."""
    for kw, message in ((dict(crop=("2", "45", "256", "256")), r"crop must be a real number"),
                        (dict(hood_row="190"), r"hood_row must be a real number"),
                        (dict(outlier_px="3"), r"outlier_px must be a real number"),
                        (dict(outlier_px=True), r"outlier_px must be a real number"),
                        (dict(outlier_rel=None), r"outlier_rel must be a real number")):
        with pytest.raises(TypeError, match=message):
            FlowProtocol("x", **kw)
    for kw, message in ((dict(use_gt_valid_mask="no"), r"use_gt_valid_mask must be True or False, got 'no'"),
                        (dict(crop=5), r"crop must be \(y0, x0, height, width\), got 5")):
        with pytest.raises(ProtocolError, match=message):
            FlowProtocol("x", **kw)
    with pytest.raises(ProtocolError, match=r"bad protocol override: outlier_px must be a real number"):
        get_protocol("standard", outlier_px="3")
    p = FlowProtocol("x", crop=np.array([2, 45, 256, 256]), use_gt_valid_mask=np.bool_(True), outlier_px=np.float32(3))
    assert p.crop == (2, 45, 256, 256) and p.use_gt_valid_mask is True
    assert FlowProtocol.from_dict(p.to_dict()) == p


def test_arpe_refuses_scalars_by_shape():
    """A scalar translation reached ``shape[-1]`` of a 0-d array: a bare IndexError."""
    for a, b in ((1.0, 1.0), (1.0, [1.0, 0.0, 0.0]), ([1.0, 0.0, 0.0], np.float64(2.0))):
        with pytest.raises(MetricsError, match=r"translations must be matching \(3,\) or \(N, 3\)"):
            arpe_deg(a, b)


def test_relative_pose_refuses_pose_stacks_of_two_lengths():
    """Three poses against two were numpy's bare broadcast error of the matrix product."""
    with pytest.raises(MetricsError, match=r"T_w_c0 \(3, 4, 4\) and T_w_c1 \(2, 4, 4\) hold different numbers"):
        relative_pose(np.stack([np.eye(4)] * 3), np.stack([np.eye(4)] * 2))
    assert relative_pose(np.stack([np.eye(4)] * 3), np.eye(4)).shape == (3, 4, 4)  # (one against many: broadcast)


def test_aggregation_refuses_a_non_finite_figure_of_a_window_with_pixels():
    """A NaN figure of a window or frame that has pixels made the sequence figure NaN without a word (an inf one, of
    a huge but finite prediction, is kept); the figures of empty ones are NaN by design and skipped."""
    ok = {"aee": 1.0, "outlier_pct": 0.0, "n_pixels": 4}
    empty = {"aee": float("nan"), "outlier_pct": float("nan"), "n_pixels": 0}
    for bad in ({"aee": float("nan"), "outlier_pct": 0.0, "n_pixels": 5},
                {"aee": 1.0, "outlier_pct": float("nan"), "n_pixels": 5}):
        with pytest.raises(MetricsError, match=r"per_window\[2\]: (aee|outlier_pct) is nan over 5 pixels"):
            aggregate_flow_errors([ok, empty, bad])
    assert aggregate_flow_errors([ok, empty])["aee"] == 1.0
    assert aggregate_flow_errors([ok, {"aee": float("inf"), "outlier_pct": 100.0, "n_pixels": 5}])["aee"] == np.inf
    frames = [{10.0: {"error_m": 1.0, "n_pixels": 5}}, {10.0: {"error_m": float("nan"), "n_pixels": 2}}]
    with pytest.raises(MetricsError, match=r"per_frame\[1\]\[10\.0\]: error_m is nan over 2 pixels"):
        aggregate_depth_errors(frames)


def test_aggregation_names_the_window_and_key_of_a_figure_that_is_no_number():
    """A string figure was numpy's bare "ufunc 'isnan' not supported" (the text "10" as n_pixels was read by int(),
    as were 10.7 pixels), True was an AEE of 1.0 and a missing key a bare KeyError."""
    ok = {"aee": 1.0, "outlier_pct": 0.0, "n_pixels": 4}
    w, f = r"per_window\[1\]", r"per_frame\[1\]\[10\.0\]"
    for bad, message in (
            ({"aee": "1.5", "outlier_pct": 0.0, "n_pixels": 5}, w + r"\['aee'\] must be a real number, got '1.5'"),
            ({"aee": 1.0, "outlier_pct": None, "n_pixels": 5}, w + r"\['outlier_pct'\] must be a real number"),
            ({"aee": True, "outlier_pct": 0.0, "n_pixels": 5}, w + r"\['aee'\] must be a real number, got True"),
            ({"aee": 1.0, "outlier_pct": 0.0, "n_pixels": "10"}, w + r"\['n_pixels'\] must be an integer"),
            ({"aee": 1.0, "outlier_pct": 0.0, "n_pixels": 10.7}, w + r"\['n_pixels'\] must be an integer"),
            ({"aee": 1.0, "outlier_pct": 0.0, "n_pixels": -1}, w + r"\['n_pixels'\] must be >= 0"),
            ({"aee": 1.0, "n_pixels": 5}, w + r" has no 'outlier_pct'"),
            ({"aee": "x", "outlier_pct": 0.0, "n_pixels": 0}, w + r"\['aee'\]"),  # (empty: still no text)
            ([1.0, 0.0, 5], w + r" must be a dict of figures, got list"),
    ):
        with pytest.raises(MetricsError, match=message):
            aggregate_flow_errors([ok, bad])
    # numpy scalars are numbers: the mean of the windows with pixels, by hand
    a = aggregate_flow_errors([ok, {"aee": np.float32(3.0), "outlier_pct": np.float64(50.0), "n_pixels": np.int64(2)}])
    assert (a["aee"], a["outlier_pct"], a["n_pixels"]) == (2.0, 25.0, 6) and type(a["n_pixels"]) is int
    good = {10.0: {"error_m": 1.0, "n_pixels": 5}}
    for bad, message in (
            ({10.0: {"error_m": "1.5", "n_pixels": 3}}, f + r"\['error_m'\] must be a real number"),
            ({10.0: {"error_m": 1.5, "n_pixels": "3"}}, f + r"\['n_pixels'\] must be an integer"),
            ({10.0: {"error_m": 1.5}}, f + r" has no 'n_pixels'"),
            ({10.0: 1.5}, f + r" must be a dict of figures"),
            (None, r"per_frame\[1\] must be a dict of thresholds, got NoneType"),
    ):
        with pytest.raises(MetricsError, match=message):
            aggregate_depth_errors([good, bad])
    assert aggregate_depth_errors([good, {10.0: {"error_m": np.float64(3.0), "n_pixels": np.int32(1)}}])[10.0] == {
        "error_m": 2.0, "n_frames": 2, "n_empty": 0}


def test_depth_thresholds_must_be_a_sequence_of_numbers():
    """A scalar threshold was a bare 'float object is not iterable', a string's characters were parsed as numbers
    (or numpy's bare ValueError), and True was a 1 m threshold."""
    pred, gt, ev = np.ones((3, 4)), np.full((3, 4), 5.0), np.ones((3, 4))
    for bad in (10.0, "10", [[10.0, 20.0]]):
        with pytest.raises(MetricsError, match=r"depth thresholds must be a sequence of metres"):
            depth_errors(pred, gt, ev, bad)
    for bad in ([True], ["10"]):
        with pytest.raises(TypeError, match=r"thresholds must be a real number"):
            depth_errors(pred, gt, ev, bad)
    assert depth_errors(pred, gt, ev, np.array([10.0]))[10.0] == {"error_m": 4.0, "n_pixels": 12}


def test_gt_valid_mask_must_be_bool_or_zero_one():
    """bool() of the strings "False", of NaN and of 0.5 is True: such a mask kept every pixel without a word."""
    pred, gt, counts = case(POINTS[:4])
    p = get_protocol("standard", use_gt_valid_mask=True)
    for bad in (np.full((H, W), "False"), np.full((H, W), np.nan), np.full((H, W), 0.5)):
        with pytest.raises(MetricsError, match=r"gt_valid mask must be bool \(or 0 / 1\)"):
            flow_error(pred, gt, counts, p, False, gt_valid=bad)
    gv = np.ones((H, W), np.uint8)
    gv[50, 100] = 0
    assert flow_error(pred, gt, counts, p, False, gt_valid=gv)["n_pixels"] == 3
    assert flow_error(pred, gt, counts, p, False, gt_valid=gv.astype(np.float32))["n_pixels"] == 3


def test_outlier_thresholds_must_be_finite_numbers():
    """outlier_px=inf passed the "> 0" check and scored every window 0 % outliers (outlier_rel=inf too;
    outlier_eps=inf 100 %); NaN, negative, bool and string thresholds are refused as well, by every way a
    protocol is made (the constructor, get_protocol's overrides, from_dict of a metrics.json)."""
    inf, nan = float("inf"), float("nan")
    for kw in (dict(outlier_px=inf), dict(outlier_px=-inf), dict(outlier_rel=inf), dict(outlier_eps=inf),
               dict(outlier_px=np.float32("inf"))):
        (attr, value), = kw.items()
        with pytest.raises(ProtocolError, match=rf"outlier thresholds must be finite, got {attr}=-?inf"):
            FlowProtocol("x", **kw)
        with pytest.raises(ProtocolError, match=rf"outlier thresholds must be finite, got {attr}="):
            get_protocol("standard", **kw)
        with pytest.raises(ProtocolError, match=rf"outlier thresholds must be finite, got {attr}="):
            FlowProtocol.from_dict({**STD.to_dict(), **kw})
    with pytest.raises(ProtocolError, match=r"outlier thresholds must be finite, got outlier_px=nan"):
        FlowProtocol("x", outlier_px=nan)
    for kw in (dict(outlier_px=-3.0), dict(outlier_px=0.0), dict(outlier_rel=-0.05), dict(outlier_eps=-1e-5)):
        with pytest.raises(ProtocolError, match=r"outlier_px must be > 0, outlier_rel and outlier_eps >= 0, got "):
            get_protocol("evflownet", **kw)
    for bad in (True, "3", None, np.array([3.0, 3.0])):
        with pytest.raises(ProtocolError, match=r"bad protocol override: outlier_px must be a real number"):
            get_protocol("standard", outlier_px=bad)
    # a finite threshold still counts EE > px (here 2 of 4 pixels have EE 4 > 3.5)
    gt = np.zeros((2, 1, 4))
    gt[0] = 1.0
    pred = gt.copy()
    pred[0, 0, :2] += 4.0
    res = flow_error(pred, gt, np.ones((1, 4)), get_protocol("standard", outlier_px=3.5, hood_row=None), False)
    assert res["outlier_pct"] == 50.0


def test_metrics_refuse_complex_bool_and_string_arrays_naming_the_argument():
    """np.asarray(..., float64) took a complex flow, depth, pose, rotation or translation with only numpy's
    ComplexWarning (the imaginary part dropped: a silently wrong score), a bool one as 0 / 1 and numeric strings
    as numbers; a ragged list was numpy's bare ValueError. Masks and event counts may be bool."""
    gt = np.zeros((2, 3, 4))
    gt[0] = 1.0
    ones = np.ones((3, 4))
    T = np.eye(4)
    R = np.eye(3)
    t = np.array([1.0, 0.0, 0.0])
    proto = get_protocol("standard", hood_row=None)
    cases = [
        (lambda a: endpoint_error(a, gt), gt, "pred_px"),
        (lambda a: endpoint_error(gt, a), gt, "gt_px"),
        (lambda a: flow_error(a, gt, ones, proto, False), gt, "pred_px"),
        (lambda a: flow_error(gt, a, ones, proto, False), gt, "gt_px"),
        (lambda a: flow_eval_mask(a, ones, proto, False), gt, "gt_px"),
        (lambda a: depth_errors(a, ones, ones), ones, "pred_m"),
        (lambda a: depth_errors(ones, a, ones), ones, "gt_m"),
        (lambda a: relative_pose(a, T), T, "T_w_c0"),
        (lambda a: relative_pose(T, a), T, "T_w_c1"),
        (lambda a: pose_at([0.0, 1.0], a, 0.5), np.stack([T, T]), "poses"),
        (lambda a: pose_at(a, np.stack([T, T]), 0.5), np.array([0.0, 1.0]), "pose_ts"),
        (lambda a: rotation_angle_rad(a), R, "R"),
        (lambda a: arre_rad(a, R), R, "R_pred"),
        (lambda a: rotation_errors_rad(R, a), R, "R_gt"),
        (lambda a: arpe_deg(a, t), t, "t_pred"),
        (lambda a: direction_errors_deg(t, a), t, "t_gt"),
        (lambda a: event_count_image(a, [0.0], (3, 4)), np.array([1.0]), "x"),
        (lambda a: event_count_image([0.0], a, (3, 4)), np.array([1.0]), "y"),
    ]
    for fn, good, name in cases:
        fn(good)  # (the real array is scored)
        with pytest.raises(MetricsError, match=rf"^{name} must hold real numbers, got complex128 values \(complex: "
                                               r"its imaginary part would be dropped\)"):
            fn(good + 1e-3j)
        with pytest.raises(MetricsError, match=rf"^{name} must hold real numbers, got bool values \(bool"):
            fn(good != 0)
        with pytest.raises(MetricsError, match=rf"^{name} must hold real numbers, got <U\d+ values \(strings"):
            fn(good.astype(str))
    with pytest.raises(MetricsError, match=r"^t_pred must be an array of real numbers, got a ragged list"):
        arpe_deg([[1.0, 0.0, 0.0], [1.0, 0.0]], t)
    with pytest.raises(MetricsError, match=r"^x must hold real numbers, got object values \(Python objects"):
        event_count_image([0.0, None], [0.0, 1.0], (3, 4))
    # event counts and masks may be bool (events or not), not complex or strings
    assert flow_error(gt, gt, ones > 0, proto, False)["n_pixels"] == 12
    assert depth_errors(ones, ones, ones > 0)[10.0]["n_pixels"] == 12
    assert event_mask_image(ones > 0, "uint8").all()
    for fn, name in ((lambda c: flow_error(gt, gt, c, proto, False), "event_count_image"),
                     (lambda c: event_mask_image(c, "any"), "event_count"),
                     (lambda c: depth_errors(ones, ones, c), "event_mask")):
        with pytest.raises(MetricsError, match=rf"^{name} must hold real numbers \(or bools\), got complex128"):
            fn(ones + 1j)
        with pytest.raises(MetricsError, match=rf"^{name} must hold real numbers \(or bools\), got <U"):
            fn(ones.astype(str))


def test_outdoor_must_be_a_bool():
    """flow_error / flow_eval_mask / region_mask took outdoor="no" as true: the car hood's rows were dropped."""
    gt = np.ones((2, 200, 4))
    ones = np.ones((200, 4))
    for bad in ("no", "", 1, None, np.array([True])):
        with pytest.raises(ProtocolError, match=rf"^outdoor must be True or False, got {re.escape(repr(bad))}"):
            flow_error(gt, gt, ones, STD, bad)
        with pytest.raises(ProtocolError, match=r"^outdoor must be True or False"):
            STD.region_mask((200, 4), bad)
    assert flow_error(gt, gt, ones, STD, np.bool_(True))["n_pixels"] == 193 * 4
    assert flow_eval_mask(gt, ones, STD, False).sum() == 200 * 4


def test_pose_at_refuses_a_float32_time_of_an_absolute_clock():
    """pose_at(ts, poses, np.float32(t)) at 1.5e9 s interpolated at a multiple of 128 s: another pose, silently."""
    ts = 1.5e9 + np.arange(0.0, 200.0, 1.0)
    T = np.tile(np.eye(4), (ts.size, 1, 1))
    T[:, 0, 3] = np.arange(ts.size)
    assert pose_at(ts, T, 1.5e9 + 63.5)[0, 3] == pytest.approx(63.5)
    with pytest.raises(MetricsError, match=r"^t_s = 1500000000\.0 is float32, whose values are 128 s apart there"):
        pose_at(ts, T, np.float32(1.5e9 + 63.5))


# ------------------------------------------------------------- mutation-testing additions (rmut2)

def test_endpoint_error_by_hand_per_component():
    """Each component's difference enters its own square (a v error read against gt's u passed every test)."""
    pred = np.array([[[4.0, 0.0]], [[5.0, -2.0]]])  # (2, 1, 2): u row, v row
    gt = np.array([[[1.0, 0.0]], [[1.0, 3.0]]])
    np.testing.assert_array_equal(endpoint_error(pred, gt), [[5.0, 5.0]])  # (3, 4) -> 5; (0, -5) -> 5


def test_event_count_image_drops_events_that_round_onto_the_width():
    """x that rounds to w (the column past the last) is outside the sensor: counted as x < w, not x <= w, where it
    landed on the next row's first pixel (or past the image)."""
    c = event_count_image(np.array([3.6, 4.0, 1.0]), np.array([0.0, 0.0, 1.6]), (2, 4))
    expected = np.zeros((2, 4), int)  # (y 1.6 rounds to row 2: outside as well)
    np.testing.assert_array_equal(c, expected)
    c = event_count_image(np.array([3.4]), np.array([1.4]), (2, 4))
    assert c[1, 3] == 1 and c.sum() == 1


def test_uint8_event_mask_peak_includes_the_crops_hood_rows_outdoor():
    """EV-FlowNet's network input is the whole 256 x 256 crop, hood rows included: the uint8 mask's peak is over the
    crop whether or not the sequence is outdoor (the hood is dropped from the scored pixels, not from the input)."""
    pts = [(50, 100, (1.0, 1.0), (1.0, 0.0), 3), (51, 100, (1.0, 1.0), (2.0, 0.0), 4)]
    pred, gt, counts = case(pts)
    counts[200, 100] = 1000  # frame row 200: crop row 198, in the hood (crop rows >= 190), inside the crop
    evf = get_protocol("evflownet", event_mask="uint8")
    # uint8(3 * 255 / 1000) = 0: dropped; uint8(4 * 255 / 1000) = 1: kept
    r = flow_error(pred, gt, counts, evf, outdoor=True)
    assert r["n_pixels"] == 1 and r["aee"] == pytest.approx(2.0)
    assert flow_error(pred, gt, counts, evf, outdoor=False)["n_pixels"] == 1


def test_relative_outlier_rule_boundary_is_strict():
    """``EE > 5 % of |gt|`` is strict: EE exactly 5 % of |gt| (and > 3 px) is no outlier."""
    pts = [(50, 100, (100.0, 0.0), (5.0, 0.0), 1),  # EE 5 == 0.05 * 100: not an outlier
           (51, 100, (100.0, 0.0), (5.5, 0.0), 1)]  # EE 5.5 > 5: outlier
    pred, gt, counts = case(pts)
    r = flow_error(pred, gt, counts, get_protocol("standard", outlier="ee_gt_3_and_rel"), outdoor=False)
    assert r["outlier_pct"] == pytest.approx(50.0)


def test_zero_flow_reference_by_hand():
    """zero_flow_aee is the mean |gt| over the scored pixels and zero_flow_outlier_pct zero flow's outlier share
    under each rule (nothing checked the reference's numbers)."""
    pts = [(50, 100, (3.0, 4.0), (0.0, 0.0), 1),  # |gt| 5
           (51, 100, (1.0, 0.0), (0.0, 0.0), 1),  # |gt| 1
           (52, 100, (0.0, 3.0), (0.0, 0.0), 1),  # |gt| 3 (exactly the threshold)
           (53, 100, (60.0, 80.0), (0.0, 0.0), 1)]  # |gt| 100
    pred, gt, counts = case(pts)
    r = flow_error(pred, gt, counts, STD, outdoor=False)
    assert r["zero_flow_aee"] == pytest.approx((5 + 1 + 3 + 100) / 4)  # (the median is 4)
    assert r["zero_flow_outlier_pct"] == pytest.approx(50.0)  # |gt| > 3: 5, 100
    r = flow_error(pred, gt, counts, EVF, outdoor=False)
    assert r["zero_flow_outlier_pct"] == pytest.approx(100 * (1 - 1 / (4 + 1e-5)), rel=1e-12)  # |gt| < 3: 1
    # the relative rule: |gt| > 3 and |gt| > 0.05 |gt| is |gt| > 3 for zero flow
    rel = get_protocol("standard", outlier="ee_gt_3_and_rel")
    assert flow_error(pred, gt, counts, rel, outdoor=False)["zero_flow_outlier_pct"] == pytest.approx(50.0)


def test_pose_at_the_first_and_inner_stamps_is_that_pose():
    """A query at a pose's own stamp returns that pose, the first one included (the interval found by
    searchsorted(side="right"); "left" took the interval before the first pose there)."""
    ts = np.array([0.0, 1.0, 2.0])
    poses = np.stack([pose(rot([0, 0, 1], 0.1 * i), [1.0 * i, -2.0 * i, 0.5]) for i in range(3)])
    for i in range(3):
        np.testing.assert_allclose(pose_at(ts, poses, ts[i]), poses[i], atol=1e-12)


def test_every_evaluated_section_is_mvsec_mds():
    """Each sequence's section as MVSEC.md section 4 gives it (indoor_flying3's start and stop and indoor_flying1's
    start were in no test), as the times section_time_range returns."""
    gt_ts = 50.0 + np.arange(2000) * 0.05
    for seq, (start, stop) in {"indoor_flying1": (60, 1340), "indoor_flying2": (140, 1500),
                               "indoor_flying3": (100, 1711), "outdoor_day2": (30, None)}.items():
        sec = EVALUATED_SECTIONS[seq]
        assert (sec.kind, sec.start, sec.stop) == ("gt_frames", start, stop), seq
        assert section_time_range(seq, gt_ts=gt_ts) == (gt_ts[start], gt_ts[-1 if stop is None else stop]), seq
    sec = EVALUATED_SECTIONS["outdoor_day1"]
    assert (sec.kind, sec.start, sec.stop) == ("seconds_after_first_event", 222.4, 240.4)


def test_outdoor_is_a_name_that_starts_with_outdoor():
    """Only MVSEC's driving sequences (outdoor_day*, outdoor_night*) drop the car hood: a name that merely holds the
    word does not."""
    assert is_outdoor("outdoor_night3") and is_outdoor("outdoor_day2")
    assert not is_outdoor("sim_outdoor_driving") and not is_outdoor("indoor_flying1")


def test_rotation_tolerances_on_both_sides():
    """arre_rad refuses a matrix 4e-4 off a rotation (its tolerance 1e-4; float32 rounding, 1e-7, passes), and the GT
    poses' check one scaled by 1 % (0.02 off; its tolerance GT_ROTATION_TOL 1e-2) while taking one 2.5e-3 off: the
    tests' non-rotations were off by far more (2x, reflected), so tolerances ten times as loose passed."""
    from eval.metrics import GT_ROTATION_TOL

    assert GT_ROTATION_TOL == 1e-2
    R = rot([1, 2, 3], 0.3)
    with pytest.raises(MetricsError, match=r"^R_pred: 1 of 1 matrices are not rotations"):
        arre_rad(R * (1 + 2e-4), R)
    assert arre_rad(R * (1 + 2e-8), R) == pytest.approx(0.0, abs=1e-6)
    scaled = np.eye(4)
    scaled[:3, :3] = 1.01 * R
    with pytest.raises(MetricsError, match=r"^T_w_c0: 1 of 1 matrices are not rotations"):
        relative_pose(scaled, np.eye(4))
    scaled[:3, :3] = (1 + 1.2e-3) * R  # (R^T R off by 2.4e-3, det by 3.6e-3)
    np.testing.assert_allclose(relative_pose(scaled, scaled)[:3, 3], 0.0)


def test_gt_flow_with_a_non_finite_v_component_is_not_scored():
    """Non-finite GT in either component leaves the pixel out (only an inf u was in a test)."""
    pts = [(50, 100, (1.0, 0.0), (1.0, 0.0), 1), (51, 100, (1.0, 2.0), (2.0, 0.0), 1)]
    pred, gt, counts = case(pts)
    for bad in (np.inf, np.nan):
        gt[:, 52, 100] = (1.0, bad)
        counts[52, 100] = 1
        r = flow_error(pred, gt, counts, STD, outdoor=False)
        assert r["n_pixels"] == 2 and r["aee"] == pytest.approx(1.5)
