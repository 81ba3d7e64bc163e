"""Evaluation runner: known-flow sequences (AEE, outliers, aggregation), input checks, flagged windows,
resume, metrics.json for the tables, figures, the depth and egomotion hooks."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import eval.evaluate as ev_mod
from cmax.mvsec import MvsecData, write_mvsec_data
from cmax.result_file import RELATIVE_INVERSE_DEPTH_UNIT, SolveResult, write_result
from cmax.se3 import pose_to_twist, twist_to_pose
from eval.evaluate import (
    ALIGNED_DEPTH_CAP_M,
    DEPTH_CAP_M,
    EvaluationError,
    evaluate_flow,
    match_frame_windows,
    sequence_name_from_path,
)
from eval.metrics import arpe_deg, pose_at, relative_pose
from eval.mvsec_gt import MvsecGT, write_mvsec_gt
from eval.protocols import EvaluatedSection, FlowProtocol, get_protocol
from eval.tables import depth_table, egomotion_table, flow_table, load_results
from tests._h5reads import recorded_reads
from tests._proc import ROOT

H, W = 30, 40
V = np.array([60.0, -30.0])  # GT flow, px/s
T_START = 1000.0
OMEGA = np.array([0.0, 0.0, 0.8])  # camera angular velocity (world z), rad/s
VEL = np.array([0.3, 0.1, 0.2])  # camera linear velocity (world), m/s
PNG = b"\x89PNG\r\n\x1a\n"


def gt_pose(t):
    """T_world_cam(t): rotation exp(OMEGA t), position VEL t (t relative to T_START)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(OMEGA * (t - T_START)).as_matrix()
    T[:3, 3] = VEL * (t - T_START)
    return T


def make_sequence(tmp_path, name="seq", frames=17, size=(H, W), gt_shift=0.0, gt_span=None, event_gap=None,
                  seed=0, depth_m=5.0, raw_depth_m=None):
    """Tiny MVSEC-layout data + GT with constant GT flow V [px/s] everywhere.

    Frames at about 32 Hz (jittered), GT at 20 Hz covering all frames (or ``gt_span`` = (t0, t1) seconds
    after T_START), events uniform in time and pixels (none inside ``event_gap`` = (t0, t1) if given).
    """
    rng = np.random.default_rng(seed)
    h, w = size
    frame_ts = T_START + 0.02 + np.arange(frames) * 0.03125 + rng.uniform(-0.002, 0.002, frames)
    t_end = frame_ts[-1] + 0.02
    n = 6000
    t = np.sort(rng.uniform(T_START, t_end, n))
    if event_gap is not None:
        t = t[(t < T_START + event_gap[0]) | (t >= T_START + event_gap[1])]
    x = rng.integers(0, w, t.size).astype(np.float64)
    y = rng.integers(0, h, t.size).astype(np.float64)
    p = np.where(rng.random(t.size) < 0.5, -1.0, 1.0)
    events = np.stack([x, y, t, p], axis=1)
    data = write_mvsec_data(tmp_path / f"{name}_data.hdf5",
                            {"left": {"events": events, "image_raw": np.zeros((frames, h, w), np.uint8),
                                      "image_raw_ts": frame_ts}})
    if gt_span is None:
        gt_ts = np.arange(T_START, t_end + 0.1, 0.05) + gt_shift
    else:
        gt_ts = np.arange(T_START + gt_span[0], T_START + gt_span[1] + 1e-9, 0.05) + gt_shift
    flow = np.empty((gt_ts.size, 2, h, w))
    flow[:, 0] = V[0] * 0.05
    flow[:, 1] = V[1] * 0.05
    poses = np.stack([gt_pose(s - gt_shift) for s in gt_ts])
    raw = None if raw_depth_m is None else np.full((gt_ts.size, h, w), raw_depth_m)
    gt = write_mvsec_gt(tmp_path / f"{name}_gt.hdf5", depth_image_rect=np.full((gt_ts.size, h, w), depth_m),
                        depth_image_rect_ts=gt_ts, pose=poses, pose_ts=gt_ts, flow_dist=flow,
                        flow_dist_ts=gt_ts, depth_image_raw=raw)
    return {"data": data, "gt": gt, "events": events, "frame_ts": frame_ts, "gt_ts": gt_ts}


def make_pred(path, data_path, dt, flow_fn, status=None, extras=None, attrs=None, windows=None,
              size=(H, W)):
    """Result file over the data's frame windows for dt; ``flow_fn(k, t0, t1)`` -> (2,) or (2, H, W) px/s."""
    if windows is None:
        with MvsecData(data_path) as d:
            windows = d.frame_windows(dt)
    k = len(windows)
    flow = np.zeros((k, 2, *size), np.float32)
    for i, (t0, t1, *_rest) in enumerate(windows):
        f = np.asarray(flow_fn(i, t0, t1), dtype=np.float64)
        flow[i] = f.reshape(2, 1, 1) if f.shape == (2,) else f
    e0 = np.array([w[2] if len(w) > 2 else -1 for w in windows], np.int64)
    e1 = np.array([w[3] if len(w) > 3 else -1 for w in windows], np.int64)
    res = SolveResult(
        np.array([w[0] for w in windows]), np.array([w[1] for w in windows]), flow,
        np.ones(k), np.full(k, 0.5), np.zeros(k), np.zeros(k, np.int64), e1 - e0,
        tuple(status or ["ok"] * k), size, e0, e1, extras or {}, attrs or {"method": "toy"})
    return write_result(path, res)


def count_pixels(events, t0, t1, size=(H, W)):
    """Distinct pixels with events t0 <= t < t1 (naive reference)."""
    sel = (events[:, 2] >= t0) & (events[:, 2] < t1)
    return len({(int(y), int(x)) for x, y in events[sel][:, :2]})


@pytest.fixture
def seq(tmp_path):
    return make_sequence(tmp_path)


def run(seq, pred, out, dt=1, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("figures", 0)
    return evaluate_flow(seq["data"], seq["gt"], pred, dt, out_dir=out, **kw)


# ------------------------------------------------------------------------------------- known flows

def test_exact_prediction_dt1_scaled_gt(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    m = run(seq, pred, tmp_path / "out")
    wins = m["windows"]
    assert len(wins) == 16 and all(r["status"] == "ok" for r in wins)
    for r in wins:
        assert r["aee"] < 1e-4 and r["outlier_pct"] == 0.0
        # dt=1 windows (31 ms) are shorter than the GT interval (50 ms): GT is scaled, every pixel valid
        assert r["n_pixels"] == count_pixels(seq["events"], r["t0_s"], r["t1_s"])
    assert m["sequence_metrics"]["aee"] < 1e-4 and m["sequence_metrics"]["outlier_pct"] == 0.0
    assert m["sequence_metrics"]["n_windows"] == 16
    # zero flow's scores on the same pixels, the reference: |V| times the window's length, everywhere
    zero = [float(np.hypot(*V)) * (r["t1_s"] - r["t0_s"]) for r in wins]
    assert [r["zero_flow_aee"] for r in wins] == pytest.approx(zero, rel=1e-4)
    assert m["sequence_metrics"]["zero_flow_aee"] == pytest.approx(np.mean(zero), rel=1e-4)
    assert m["sequence_metrics"]["zero_flow_outlier_pct"] == 100.0 * np.mean(np.array(zero) > 3.0)
    assert m["method"] == "toy" and m["sequence"] == "seq" and m["dt"] == 1
    assert m["protocol"] == get_protocol("standard").to_dict()


def test_offset_prediction_gives_known_aee_dt4_chained(seq, tmp_path):
    # (1, 0) px over each window; dt=4 (125 ms) chains GT intervals
    pred = make_pred(tmp_path / "p.h5", seq["data"], 4, lambda k, t0, t1: V + np.array([1.0, 0.0]) / (t1 - t0))
    m = run(seq, pred, tmp_path / "out", dt=4)
    s = m["sequence_metrics"]
    assert s["aee"] == pytest.approx(1.0, abs=1e-3)
    assert s["outlier_pct"] == 0.0
    for r in m["windows"]:
        # chained: pixels whose track leaves the frame are dropped; the remaining ones have events
        assert 0 < r["n_pixels"] < count_pixels(seq["events"], r["t0_s"], r["t1_s"])
    pred4 = make_pred(tmp_path / "p4.h5", seq["data"], 4, lambda k, t0, t1: V + np.array([0, 4.0]) / (t1 - t0))
    m4 = run(seq, pred4, tmp_path / "out4", dt=4)
    assert m4["sequence_metrics"]["aee"] == pytest.approx(4.0, abs=1e-3)
    assert m4["sequence_metrics"]["outlier_pct"] == 100.0


def test_sequence_figure_is_mean_of_window_means(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1,
                     lambda k, t0, t1: V + np.array([0.5 * (k + 1), 0.0]) / (t1 - t0))
    with pytest.raises(EvaluationError, match="does not fit a 30x40 frame"):
        run(seq, pred, tmp_path / "out", protocol="evflownet")  # its 256 x 256 crop
    m = run(seq, pred, tmp_path / "out", protocol=get_protocol("evflownet", crop=None, hood_row=None))
    wins = m["windows"]
    per = np.array([r["aee"] for r in wins])
    np.testing.assert_allclose(per, 0.5 * (np.arange(16) + 1), atol=1e-3)
    n = np.array([r["n_pixels"] for r in wins])
    assert m["sequence_metrics"]["aee"] == pytest.approx(per.mean(), rel=1e-12)
    assert abs(per.mean() - (per * n).sum() / n.sum()) > 1e-3  # pooling would differ
    # evflownet outliers: 1 - share(EE < 3) with eps; windows with offset >= 3 px are all outliers
    out = np.array([r["outlier_pct"] for r in wins])
    assert np.all(out[:5] < 1e-3) and np.all(out[5:] > 99.99)
    assert m["protocol"]["name"] == "evflownet"


def test_protocol_crop_limits_pixels(tmp_path):
    seq = make_sequence(tmp_path, size=(260, 346), frames=5)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, size=(260, 346))
    std = run(seq, pred, tmp_path / "a", protocol="standard")
    evf = run(seq, pred, tmp_path / "b", protocol="evflownet")
    for a, b in zip(std["windows"], evf["windows"], strict=True):
        ev = seq["events"]
        sel = (ev[:, 2] >= a["t0_s"]) & (ev[:, 2] < a["t1_s"])
        xs, ys = ev[sel, 0], ev[sel, 1]
        inside = (xs >= 45) & (xs < 301) & (ys >= 2) & (ys < 258)
        assert b["n_pixels"] == len(set(zip(xs[inside], ys[inside], strict=True)))
        assert a["n_pixels"] == len(set(zip(xs, ys, strict=True)))


# ------------------------------------------------------------------------------------- bad input

def test_dt_mismatch_is_reported(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    with pytest.raises(EvaluationError, match=r"do not match .* dt = 4.*looks like dt = 1"):
        run(seq, pred, tmp_path / "out", dt=4)
    assert not (tmp_path / "out" / "metrics.json").exists()
    # windows that are not frame windows at all (e.g. solved on fixed 30 ms windows)
    t = seq["frame_ts"][0] + 0.03 * np.arange(6)
    odd = make_pred(tmp_path / "odd.h5", seq["data"], 1, lambda k, t0, t1: V,
                    windows=[(a, b) for a, b in zip(t[:-1], t[1:], strict=True)])
    with pytest.raises(EvaluationError, match="starts at no grayscale frame time"):
        run(seq, odd, tmp_path / "out")
    attr = make_pred(tmp_path / "attr.h5", seq["data"], 1, lambda k, t0, t1: V, attrs={"dt_frames": 4})
    with pytest.raises(EvaluationError, match="dt_frames"):
        run(seq, attr, tmp_path / "out")
    # a result of which only some windows span another dt is not said to look like that dt
    with MvsecData(seq["data"]) as d:
        w1, w2 = d.frame_windows(1), d.frame_windows(2)
    mixed = make_pred(tmp_path / "mixed.h5", seq["data"], 1, lambda k, t0, t1: V, windows=[*w1[:3], w2[3]])
    with pytest.raises(EvaluationError, match=r"1 of 4 windows do not match .* \(dt = 2\), not dt = 1") as err:
        run(seq, mixed, tmp_path / "out")
    assert "looks like" not in str(err.value)


def test_a_window_given_twice_is_refused(seq, tmp_path):
    """A result holding one frame window twice (two files' windows concatenated, say) is refused: each copy counted
    in the means, 18 of 18 windows scored where the data has 16."""
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     windows=[windows[0], windows[0], *windows[1:4], windows[3]])
    with pytest.raises(EvaluationError, match=r"p\.h5: windows \[0, 1\] are all frame 0 -> 1 \(2 windows repeat"):
        run(seq, pred, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # dt = 4 windows overlap (frames 0 -> 4, 1 -> 5, ...), which is no repeat
    assert run(seq, make_pred(tmp_path / "p4.h5", seq["data"], 4, lambda k, t0, t1: V), tmp_path / "o4",
               dt=4)["sequence_metrics"]["n_windows_total"] == 13

def test_match_frame_windows_hand_case():
    ts = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    frames, problems = match_frame_windows(ts, [0.0, 1.0, 2.5], [1.0, 3.0, 3.0], 1)
    assert frames.tolist() == [0, 1, -1]
    assert len(problems) == 2 and "dt = 2" in problems[0] and "no grayscale frame" in problems[1]


def test_resolution_mismatch(tmp_path):
    a = make_sequence(tmp_path / "a")
    b = make_sequence(tmp_path / "b", size=(H + 2, W))
    pred = make_pred(tmp_path / "p.h5", a["data"], 1, lambda k, t0, t1: V)
    with pytest.raises(EvaluationError, match=r"resolution mismatch.*data 30x40, GT 32x40"):
        evaluate_flow(a["data"], b["gt"], pred, 1, out_dir=tmp_path / "out", progress=False)
    pred_big = make_pred(tmp_path / "pb.h5", a["data"], 1, lambda k, t0, t1: V, size=(H, W + 1))
    with pytest.raises(EvaluationError, match="prediction 30x41"):
        run(a, pred_big, tmp_path / "out")


def test_different_sequences(tmp_path):
    a = make_sequence(tmp_path / "a")
    far = make_sequence(tmp_path / "far", gt_shift=500.0)
    pred = make_pred(tmp_path / "p.h5", a["data"], 1, lambda k, t0, t1: V)
    with pytest.raises(EvaluationError, match="do not overlap"):
        evaluate_flow(a["data"], far["gt"], pred, 1, out_dir=tmp_path / "o", progress=False)
    other = make_sequence(tmp_path / "b", name="other")
    with pytest.raises(EvaluationError, match="different sequences: data 'seq', GT 'other'"):
        evaluate_flow(a["data"], other["gt"], pred, 1, out_dir=tmp_path / "o", progress=False)
    m = evaluate_flow(a["data"], other["gt"], pred, 1, out_dir=tmp_path / "o", progress=False,
                      check_names=False, figures=0)
    assert m["sequence_metrics"]["aee"] < 1e-4
    src = make_pred(tmp_path / "s.h5", a["data"], 1, lambda k, t0, t1: V,
                    attrs={"source_file": "/x/indoor_flying1_data.hdf5"})
    with pytest.raises(EvaluationError, match="source_file"):
        run(a, src, tmp_path / "o")


def test_missing_files_and_keys(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    with pytest.raises(EvaluationError, match="GT file not found"):
        evaluate_flow(seq["data"], tmp_path / "nope_gt.hdf5", pred, 1, out_dir=tmp_path / "o")
    with pytest.raises(EvaluationError, match="prediction file not found"):
        evaluate_flow(seq["data"], seq["gt"], tmp_path / "nope.h5", 1, out_dir=tmp_path / "o")
    nofr = write_mvsec_data(tmp_path / "seq_data.hdf5", {"left": {"events": seq["events"],
                                                                  "sensor_size": (H, W)}})
    with pytest.raises(EvaluationError, match="image_raw_ts: missing key"):
        evaluate_flow(nofr, seq["gt"], pred, 1, out_dir=tmp_path / "o")
    with pytest.raises(EvaluationError, match="unknown flow protocol"):
        run(seq, pred, tmp_path / "o", protocol="nope")


@pytest.mark.parametrize("key, shape", [("depth_m", (16, H, W + 1)), ("depth_m", (16,)),
                                        ("inverse_depth", (16, H - 1, W)), ("angular_velocity_rad_per_s", (16, 2)),
                                        ("linear_velocity", (16, 4))])
def test_extra_arrays_of_another_shape_are_refused(seq, tmp_path, key, shape):
    """A depth or velocity array of the wrong per-window shape names the file, the key and both shapes (it
    raised a bare ValueError deep in the scoring, or left every frame out as a non-finite depth)."""
    extras = {key: np.full(shape, 0.5)}
    if key == "linear_velocity":
        extras["angular_velocity_rad_per_s"] = np.zeros((16, 3))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, extras=extras)
    want = "16, 3" if key.endswith("velocity") or key.startswith("angular") else f"16, {H}, {W}"
    with pytest.raises(EvaluationError, match=rf"p\.h5: {key} has shape \({', '.join(map(str, shape))},?\), "
                                              rf"expected \({want}\)"):
        run(seq, pred, tmp_path / "out", figures=1)
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("key", ["depth_m", "linear_velocity"])
def test_extra_arrays_that_hold_no_numbers_are_refused(seq, tmp_path, key):
    """A depth or velocity array of strings stopped the scoring on numpy's bare ValueError ("could not convert
    string to float", a traceback): an EvaluationError naming the file, the key and the dtype."""
    import h5py

    extras = {"depth_m": np.full((16, H, W), 5.0), "angular_velocity_rad_per_s": np.zeros((16, 3)),
              "linear_velocity": np.ones((16, 3))}
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, extras=extras)
    with h5py.File(pred, "r+") as f:
        del f[key]
        f[key] = np.full(extras[key].shape, b"x")
    with pytest.raises(EvaluationError, match=rf"p\.h5: {key} must hold numbers, got \|S1"):
        run(seq, pred, tmp_path / "out")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("attrs, message", [
    ({"dt_frames": "x"}, "attribute dt_frames is 'x', not a positive whole number of frames"),
    ({"dt_frames": 1.5}, "attribute dt_frames is 1.5, not a positive whole number of frames"),
    ({"flow_region": [1, 2], "flow_outside_region": "zero"},
     r"attribute flow_region is \[1, 2\], not four numbers \(x0, y0, w, h\)"),
])
def test_settings_of_the_wrong_kind_are_refused(seq, tmp_path, attrs, message):
    """A result's dt_frames or flow_region of the wrong kind: an EvaluationError naming the file and the attribute
    (a string dt_frames or a short flow_region was a bare ValueError, a traceback; 1.5 frames passed as 1)."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, attrs={"method": "toy", **attrs})
    with pytest.raises(EvaluationError, match=rf"p\.h5: {message}"):
        run(seq, pred, tmp_path / "out")
    assert not (tmp_path / "out" / "metrics.json").exists()


# ------------------------------------------------------------------------------------- flagged windows

def test_flagged_windows(tmp_path):
    # GT covers 0.10 .. 0.45 s only; no events in 0.30 .. 0.37 s; window 0 not solved
    seq = make_sequence(tmp_path, gt_span=(0.10, 0.45), event_gap=(0.30, 0.37))
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    status = ["too_few_events"] + ["ok"] * (len(windows) - 1)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, status=status)
    m = run(seq, pred, tmp_path / "out")
    st = [r["status"] for r in m["windows"]]
    assert st[0] == "pred_not_ok: too_few_events"
    gt0, gt1 = seq["gt_ts"][0], seq["gt_ts"][-1]
    for (t0, t1, e0, e1), s in zip(windows[1:], st[1:], strict=True):
        if t0 < gt0 or t0 >= gt1 or (t1 - t0 >= 0.05 and t1 > gt1):
            assert s.startswith("outside_gt"), (t0, s)
        elif e1 == e0:
            assert s == "empty_window"
        else:
            assert s == "ok"
    counts = m["sequence_metrics"]["status_counts"]
    assert counts["ok"] == st.count("ok") >= 3 and counts["outside_gt"] >= 2 and counts["empty_window"] >= 1
    assert m["sequence_metrics"]["n_windows"] == st.count("ok")
    assert m["sequence_metrics"]["n_windows_total"] == len(st)


def test_nothing_evaluated_writes_no_flow_row(tmp_path):
    seq = make_sequence(tmp_path)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, status=["solver_failed"] * 16)
    m = run(seq, pred, tmp_path / "out")
    assert "sequence_metrics" not in m and m["flow_not_evaluated"]["status_counts"] == {"pred_not_ok": 16}


def test_nonfinite_prediction_is_flagged(seq, tmp_path):
    def flow(k, t0, t1):
        return np.array([np.nan, 0.0]) if k == 3 else V

    m = run(seq, make_pred(tmp_path / "p.h5", seq["data"], 1, flow), tmp_path / "out")
    assert m["windows"][3]["status"].startswith("pred_nonfinite")
    assert m["sequence_metrics"]["n_windows"] == 15


def test_evaluated_section_restricts_windows(seq, tmp_path, monkeypatch):
    monkeypatch.setitem(ev_mod.EVALUATED_SECTIONS, "seq", EvaluatedSection("seq", "gt_frames", 2, 6))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    m = run(seq, pred, tmp_path / "out")
    lo, hi = seq["gt_ts"][2], seq["gt_ts"][6]
    for r in m["windows"]:
        inside = lo <= r["t0_s"] and r["t1_s"] <= hi
        assert (r["status"] == "ok") == inside
        assert (r["status"] == "outside_section") == (not inside)
    assert m["section"]["t_start_s"] == lo and m["section"]["t_end_s"] == hi
    m_all = run(seq, pred, tmp_path / "out2", section="all")
    assert m_all["sequence_metrics"]["n_windows"] == 16


def test_the_right_camera_is_refused_its_gt_is_the_left_cameras(tmp_path):
    """evaluate_flow(camera="right") scored the right camera's events and result against the GT file's
    davis/left flow (the only GT there is), without a word."""
    seq = make_sequence(tmp_path)
    with MvsecData(seq["data"]) as d:
        cams = {side: {"events": d.events_array(0, d.num_events), "image_raw_ts": d.image_ts, "sensor_size": (H, W)}
                for side in ("left", "right")}
    data = write_mvsec_data(tmp_path / "two" / "seq_data.hdf5", cams)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, attrs={"method": "toy", "camera": "right"})
    with pytest.raises(EvaluationError, match="camera must be 'left'.*left camera's"):
        evaluate_flow(data, seq["gt"], pred, 1, out_dir=tmp_path / "out", progress=False, figures=0, camera="right")
    assert not (tmp_path / "out").exists()
    # the left camera's result on the same files is scored
    left = make_pred(tmp_path / "l.h5", seq["data"], 1, lambda k, t0, t1: V)
    m = evaluate_flow(data, seq["gt"], left, 1, out_dir=tmp_path / "out", progress=False, figures=0)
    assert m["sequence_metrics"]["aee"] < 1e-3


def test_windows_outside_the_section_are_no_gap_in_a_table_cell(seq, tmp_path, monkeypatch):
    """The tables' coverage note counted every window of the result as evaluated, those outside the sequence's
    evaluated section too: a result of the whole sequence, every window inside the section scored, was said to
    be over part of its windows ("4 / 16"). A flagged window inside the section is still a gap, and one outside
    it (counted pred_not_ok, not outside_section) is not."""
    monkeypatch.setitem(ev_mod.EVALUATED_SECTIONS, "seq", EvaluatedSection("seq", "gt_frames", 2, 6))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    m = run(seq, pred, tmp_path / "a" / "out")
    inside = sum(r["status"] == "ok" for r in m["windows"])
    assert 0 < inside < 16
    assert load_results([tmp_path / "a"]).flow[0].coverage == {("seq", 1): (inside, inside)}
    assert "part of the windows" not in flow_table(load_results([tmp_path / "a"]).flow, sequences=("seq",))
    lo, hi = seq["gt_ts"][2], seq["gt_ts"][6]
    ks = [r["k"] for r in m["windows"] if lo <= r["t0_s"] and r["t1_s"] <= hi]
    status = ["ok"] * 16
    status[ks[0]] = status[0] = "solver_failed"  # (window 0 lies before the section)
    assert 0 not in ks
    pred = make_pred(tmp_path / "p2.h5", seq["data"], 1, lambda k, t0, t1: V, status=status)
    run(seq, pred, tmp_path / "b" / "out")
    assert load_results([tmp_path / "b"]).flow[0].coverage == {("seq", 1): (inside - 1, inside)}


# ------------------------------------------------------------------------------------- resume, output

def test_resume_skips_finished_windows(seq, tmp_path, monkeypatch):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1,
                     lambda k, t0, t1: V + np.array([0.1 * k, 0.0]) / (t1 - t0))
    out = tmp_path / "out"
    real = ev_mod._evaluate_window
    calls = []

    def interrupted(inp, k, *a):
        if len(calls) == 5:
            raise KeyboardInterrupt
        calls.append(k)
        return real(inp, k, *a)

    monkeypatch.setattr(ev_mod, "_evaluate_window", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(seq, pred, out)
    assert not (out / "metrics.json").exists()  # nothing half-written
    calls.clear()
    monkeypatch.setattr(ev_mod, "_evaluate_window", lambda inp, k, *a: calls.append(k) or real(inp, k, *a))
    m = run(seq, pred, out, resume=True)
    assert calls == list(range(5, 16))  # only the unfinished windows
    ref = run(seq, pred, tmp_path / "ref")
    assert m["sequence_metrics"] == ref["sequence_metrics"]
    assert [r["aee"] for r in m["windows"]] == [r["aee"] for r in ref["windows"]]
    calls.clear()
    run(seq, pred, out, resume=True)
    assert calls == []
    with pytest.raises(EvaluationError, match="cannot resume.*protocol"):
        run(seq, pred, out, resume=True, protocol=get_protocol("standard", outlier_px=2.0))
    calls.clear()
    run(seq, pred, out)  # without resume: everything again
    assert calls == list(range(16))


def test_resume_over_windows_cached_without_the_zero_flow_reference(seq, tmp_path, monkeypatch):
    """Windows cached by a version before the zero-flow reference: scored as they are, the reference left
    out with a note instead of a mean over some windows."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    out = tmp_path / "out"
    real = ev_mod._evaluate_window

    def older(inp, k, *a):
        if k == 5:
            raise KeyboardInterrupt
        rec = real(inp, k, *a)
        rec.pop("zero_flow_aee"), rec.pop("zero_flow_outlier_pct")
        return rec

    monkeypatch.setattr(ev_mod, "_evaluate_window", older)
    with pytest.raises(KeyboardInterrupt):
        run(seq, pred, out)
    monkeypatch.setattr(ev_mod, "_evaluate_window", real)
    s = run(seq, pred, out, resume=True)["sequence_metrics"]
    assert s["n_windows"] == 16 and "zero_flow_aee" not in s and "without --resume" in s["zero_flow_note"]
    s = run(seq, pred, out)["sequence_metrics"]
    assert "zero_flow_note" not in s and s["zero_flow_aee"] > 0


def test_resume_tolerates_a_cut_line(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    out = tmp_path / "out"
    run(seq, pred, out)
    parts = out / ev_mod.PARTS_DIR / "windows.jsonl"
    lines = parts.read_text().splitlines()
    parts.write_text("\n".join(lines[:4]) + "\n" + lines[4][:10])
    m = run(seq, pred, out, resume=True)
    assert m["sequence_metrics"]["n_windows"] == 16


def test_a_resume_drops_the_earlier_figures_it_does_not_draw_again(seq, tmp_path, monkeypatch):
    """A resume replaces the earlier metrics.json as a new run does: the figures that one listed and the resumed
    run did not draw are removed (they were left in figures/, beside a metrics.json that lists them no more)."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8)
    out = tmp_path / "out"
    first = run(seq, pred, out, figures=4)
    assert len(first["figures"]) == 4
    real = ev_mod._evaluate_window

    def interrupted(inp, k, *a):
        if k == 5:
            raise KeyboardInterrupt
        return real(inp, k, *a)

    monkeypatch.setattr(ev_mod, "_evaluate_window", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(seq, pred, out, figures=2)  # (a new run: its parts replace the earlier ones)
    monkeypatch.setattr(ev_mod, "_evaluate_window", real)
    m = run(seq, pred, out, figures=2, resume=True)
    assert m["figures"] == ["figures/window_00000.png", "figures/window_00015.png"]
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["window_00000.png", "window_00015.png"]
    ref = run(seq, pred, tmp_path / "ref", figures=2)
    assert m["windows"] == ref["windows"] and m["sequence_metrics"] == ref["sequence_metrics"]


def test_an_earlier_evaluation_of_another_dt_or_protocol_is_kept_unless_overwrite(seq, tmp_path):
    """The earlier evaluation in out_dir is of other inputs where its dt or its protocol differs, though its files
    are the same (a result solved again at dt = 4 into the same path): refused, naming what differs, and kept."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    out = tmp_path / "out"
    first = run(seq, pred, out)
    with pytest.raises(EvaluationError, match=r"holds an evaluation of other inputs \(its protocol differs\)"):
        run(seq, pred, out, protocol=dataclasses.replace(get_protocol("standard"), outlier_px=0.5))
    make_pred(pred, seq["data"], 4, lambda k, t0, t1: V)  # (the same file, now of dt = 4 windows)
    with pytest.raises(EvaluationError, match=r"holds an evaluation of other inputs \(its dt differs\)"):
        run(seq, pred, out, dt=4)
    assert json.loads((out / "metrics.json").read_text())["sequence_metrics"] == first["sequence_metrics"]
    assert run(seq, pred, out, dt=4, overwrite=True)["dt"] == 4


def test_window_figures_are_of_ok_windows_only(seq, tmp_path, monkeypatch):
    """The example figures are drawn of windows scored ok: not of a no_pixels one (whose record holds an AEE, NaN,
    too), nor of a flagged one, evenly picked among the others."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     status=["error: test" if k == 15 else "ok" for k in range(16)])
    real = ev_mod._evaluate_window

    def no_pixels_at_0(inp, k, *a):
        rec = real(inp, k, *a)
        if k == 0:
            assert rec["status"] == "ok" and rec["aee"] is not None
            rec.update(status="no_pixels", aee=float("nan"))
        return rec

    monkeypatch.setattr(ev_mod, "_evaluate_window", no_pixels_at_0)
    m = run(seq, pred, tmp_path / "out", figures=3)
    assert m["figures"] == ["figures/window_00001.png", "figures/window_00007.png", "figures/window_00014.png"]
    # more figures asked for than there are ok windows: one of each
    m = run(seq, pred, tmp_path / "all", figures=20)
    assert m["figures"] == [f"figures/window_{k:05d}.png" for k in range(1, 15)]


def test_the_window_figures_are_listed_before_the_depth_and_egomotion_ones(seq, tmp_path):
    """metrics.json's figures: the window figures first, then those of the depth, the trajectory and the
    egomotion errors (the order _evaluate_extras_and_draw documents)."""
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    w, v = body_velocities(windows)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((len(windows), H, W), 5.0, np.float32), "linear_velocity": v,
                             "angular_velocity_rad_per_s": w})
    figures = run(seq, pred, tmp_path / "out", figures=1)["figures"]
    assert figures[0] == "figures/window_00000.png", figures
    assert len(figures) > 2 and not any(f.startswith("figures/window_") for f in figures[1:]), figures
    assert figures[-2:] == ["figures/trajectory.png", "figures/egomotion_errors.png"], figures


def test_a_second_evaluation_into_the_same_folder_is_refused_while_one_runs(seq, tmp_path, monkeypatch):
    """One evaluation at a time writes an --out folder: a second one (here of another result, with overwrite)
    started while the first runs is refused, naming the folder, and touches nothing; the first finishes whole."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8)
    other = make_pred(tmp_path / "q.h5", seq["data"], 1, lambda k, t0, t1: V * 1.2)
    out = tmp_path / "out"
    real = ev_mod._evaluate_window
    refused = []

    def meanwhile(inp, k, *a):
        if k == 3:
            with pytest.raises(EvaluationError, match="another evaluation is writing this folder") as err:
                run(seq, other, out, overwrite=True, figures=1)
            refused.append(str(err.value))
        return real(inp, k, *a)

    monkeypatch.setattr(ev_mod, "_evaluate_window", meanwhile)
    m = run(seq, pred, out, figures=2)
    assert len(refused) == 1 and str(out) in refused[0] and "--out" in refused[0]
    monkeypatch.setattr(ev_mod, "_evaluate_window", real)
    ref = run(seq, pred, tmp_path / "ref", figures=2)
    assert m["windows"] == ref["windows"] and m["files"]["pred"] == str(pred.resolve())
    assert json.loads((out / "metrics.json").read_text())["windows"] == ref["windows"]
    assert not (out / ev_mod.LOCK_FILE).exists()  # (given up with the run)
    run(seq, other, out, overwrite=True)  # (and free for the next)


def test_an_evaluation_in_another_process_holds_the_folder(seq, tmp_path):
    """The lock holds across processes: an evaluation waiting in another process (on a file this test writes,
    no timing) keeps a second one out of its folder; once let go, it finishes with the uninterrupted scores."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8)
    out, started, go = tmp_path / "out", tmp_path / "started", tmp_path / "go"
    code = f"""
import os, pathlib, time
import eval.evaluate as ev
real = ev._evaluate_window
def waiting(inp, k, *a):
    if k == 2:
        pathlib.Path({str(started)!r}).touch()
        end = time.monotonic() + 120
        while not os.path.exists({str(go)!r}) and time.monotonic() < end:
            time.sleep(0.02)
    return real(inp, k, *a)
ev._evaluate_window = waiting
ev.evaluate_flow({str(seq["data"])!r}, {str(seq["gt"])!r}, {str(pred)!r}, 1, out_dir={str(out)!r}, progress=False,
                 figures=1)
"""
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        end = time.monotonic() + 120
        while not started.exists() and child.poll() is None and time.monotonic() < end:
            time.sleep(0.02)
        assert started.exists(), child.communicate()[1]
        with pytest.raises(EvaluationError, match=r"another evaluation is writing this folder \(process"):
            run(seq, pred, out)
        go.touch()
        _, err = child.communicate(timeout=120)
        assert child.returncode == 0, err
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    ref = run(seq, pred, tmp_path / "ref", figures=1)
    assert json.loads((out / "metrics.json").read_text())["windows"] == ref["windows"]


def test_metrics_json_reads_into_tables(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([1.0, 0]) / (t1 - t0))
    m = run(seq, pred, tmp_path / "out", method="mine", sequence="indoor_flying2", section="all")
    text = (tmp_path / "out" / "metrics.json").read_text()
    assert "NaN" not in text
    data = json.loads(text)
    assert data["sequence_metrics"]["aee"] == m["sequence_metrics"]["aee"]
    res = load_results([tmp_path / "out"])
    row = res.flow[0]
    assert row.method == "mine" and row.protocol == "standard"
    aee, out = row.results[("indoor_flying2", 1)]
    assert aee == pytest.approx(1.0, abs=1e-3) and out == 0.0


def test_outdoor_sequence_drops_hood(tmp_path):
    seq = make_sequence(tmp_path, name="outdoor_x", size=(260, 346), frames=4)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, size=(260, 346))
    m = run(seq, pred, tmp_path / "out")
    assert m["outdoor"] is True
    ev = seq["events"]
    for r in m["windows"]:
        sel = (ev[:, 2] >= r["t0_s"]) & (ev[:, 2] < r["t1_s"]) & (ev[:, 1] < 193)
        assert r["n_pixels"] == len(set(zip(ev[sel, 0], ev[sel, 1], strict=True)))


def test_figures_written(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8)
    m = run(seq, pred, tmp_path / "out", figures=2)
    assert m["figures"] == ["figures/window_00000.png", "figures/window_00015.png"]
    for rel in m["figures"]:
        assert (tmp_path / "out" / rel).read_bytes()[:8] == PNG


def test_a_ctrl_c_during_the_figure_renames_waits_for_them(seq, tmp_path, monkeypatch):
    """A Ctrl-C while the new figures are moved in is held until they and the new metrics.json are all in
    place, then raised: the folder never holds the earlier metrics.json beside figures it did not draw."""
    import os
    import signal
    from pathlib import Path

    out = tmp_path / "out"
    run(seq, make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8), out, figures=2)
    old_png = (out / "figures" / "window_00000.png").read_bytes()
    pred = make_pred(tmp_path / "p2.h5", seq["data"], 1, lambda k, t0, t1: V * 0.5)
    real = os.replace
    moved_in = []  # the final renames: into out/figures/, and out/metrics.json

    def replace(src, dst):
        if Path(dst).parent == out / "figures" or Path(dst) == out / "metrics.json":
            if not moved_in:
                os.kill(os.getpid(), signal.SIGINT)  # as a terminal's Ctrl-C, before the first of them
                for _ in range(100):  # the handler runs at the next bytecodes
                    sum(range(1000))
            moved_in.append(Path(dst).name)
        return real(src, dst)

    monkeypatch.setattr(ev_mod.os, "replace", replace)
    # (Ctrl-C as a terminal delivers it, also where the tests run with SIGINT ignored: nohup, a background job)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            run(seq, pred, out, figures=2, overwrite=True)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, outer)
    monkeypatch.setattr(ev_mod.os, "replace", real)
    assert moved_in == ["window_00000.png", "window_00015.png", "metrics.json"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["files"]["pred"] == str((tmp_path / "p2.h5").resolve())
    assert (out / "figures" / "window_00000.png").read_bytes() != old_png
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    ref = run(seq, pred, tmp_path / "ref", figures=2)
    assert m["sequence_metrics"] == ref["sequence_metrics"]


def test_an_evaluation_killed_between_its_renames_is_finished_by_the_next(seq, tmp_path, monkeypatch):
    """A SIGKILL between the renames that move a new evaluation into place (here: after its first figure) left
    the earlier metrics.json beside a figure of the new one, for good: the rest of the new one was gone. Now the
    new evaluation was committed before its first rename, and the next evaluation into the folder finishes
    moving it in before it looks at what the folder holds."""
    import os
    from pathlib import Path

    class Killed(BaseException):
        pass

    out = tmp_path / "out"
    run(seq, make_pred(tmp_path / "a.h5", seq["data"], 1, lambda k, t0, t1: V * 0.8), out, figures=2)
    old = {name: (out / "figures" / name).read_bytes() for name in ("window_00000.png", "window_00015.png")}
    new_pred = make_pred(tmp_path / "b.h5", seq["data"], 1, lambda k, t0, t1: V * 0.5)
    real = os.replace
    moved = []

    def replace(src, dst):
        if Path(dst).parent == out / "figures":
            if moved:
                raise Killed  # (the process dies here: nothing after this line of the run happens)
            moved.append(Path(dst).name)
        return real(src, dst)

    monkeypatch.setattr(ev_mod.os, "replace", replace)
    with pytest.raises(Killed):
        run(seq, new_pred, out, figures=2, overwrite=True)
    monkeypatch.setattr(ev_mod.os, "replace", real)
    assert moved == ["window_00000.png"]
    # meanwhile the folder tabulates as the earlier evaluation (the committed one is not a second metrics.json)
    assert load_results([out]).flow[0].results["seq", 1] == (pytest.approx(0.2 * 2.1, rel=0.05), 0.0)
    # the next evaluation into the folder (here one of other inputs, refused) finds the new one whole
    with pytest.raises(EvaluationError, match="holds an evaluation of other inputs"):
        run(seq, make_pred(tmp_path / "c.h5", seq["data"], 1, lambda k, t0, t1: V), out, figures=2)
    m = json.loads((out / "metrics.json").read_text())
    assert m["files"]["pred"] == str(new_pred.resolve())
    assert m["figures"] == ["figures/window_00000.png", "figures/window_00015.png"]
    for name, before in old.items():
        assert (out / "figures" / name).read_bytes() != before  # both the new evaluation's
    assert sorted(p.name for p in out.iterdir()) == [".evaluate_parts", "figures", "metrics.json"]
    ref = run(seq, new_pred, tmp_path / "ref")
    assert m["sequence_metrics"] == ref["sequence_metrics"]

# ------------------------------------------------------------------------------------- depth, egomotion

def body_velocities(windows):
    """Per window: the constant body velocities (w, v) whose SE(3) exponential over the window is gt_pose's
    relative pose (``cmax.se3.pose_to_twist``: what ``cmax evaluate`` scores a result's velocities as)."""
    rel = np.stack([relative_pose(gt_pose(t0), gt_pose(t1)) for t0, t1, *_ in windows])
    twists = [pose_to_twist(r[:3, :3], r[:3, 3], t1 - t0) for r, (t0, t1, *_) in zip(rel, windows, strict=True)]
    return np.stack([tw[0] for tw in twists]), np.stack([tw[1] for tw in twists])


def test_a_rectified_result_is_scored_in_the_frame_of_the_gt_poses(seq, tmp_path):
    """A result solved on rectified events holds the rectified frame's velocities (``R w``, ``R v``): against GT
    poses of the camera's own frame (MVSEC's: no ``pose_frame`` attribute) it is turned back by its calibration's
    rectification and scores 0, with a note; against poses of the rectified frame (the simulator's
    ``pose_frame = "rectified"``) it is scored as it is."""
    import h5py

    from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, write_camchain
    from eval.mvsec_gt import MvsecGT, MvsecGTError

    R = np.asarray(MVSEC_INDOOR_FLYING_STEREO.left.rectification_matrix)
    yaml = write_camchain(tmp_path / "camchain-indoor.yaml", MVSEC_INDOOR_FLYING_STEREO)
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    w, v = body_velocities(windows)
    attrs = {"rectified_events": True, "calibration_file": str(yaml)}
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=attrs,
                     extras={"angular_velocity_rad_per_s": w @ R.T, "linear_velocity": v @ R.T})
    with MvsecGT(seq["gt"]) as gt:
        assert gt.pose_frame == "camera"
    m = run(seq, pred, tmp_path / "out")
    assert m["egomotion"]["arre_rad"] < 1e-6 and m["egomotion"]["arpe_deg"] < 1e-4, m["egomotion"]
    assert any("rectification_matrix (0.94 deg)" in n for n in m["notes"])
    from eval.trajectory import trajectory_from_result

    gt_xyz, est_xyz, _ = trajectory_from_result(pred, seq["gt"], check_names=False)  # (turned the same way)
    np.testing.assert_allclose(est_xyz, gt_xyz, rtol=0, atol=1e-9)
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/pose"].attrs["pose_frame"] = "rectified"
    with MvsecGT(seq["gt"]) as gt:
        assert gt.pose_frame == "rectified"
    m = run(seq, pred, tmp_path / "out2")
    assert m["egomotion"]["arpe_deg"] > 0.1 and not any("rectification" in n for n in m.get("notes", []))
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/pose"].attrs["pose_frame"] = "sideways"
    with pytest.raises(MvsecGTError, match="pose_frame attribute 'sideways'"):
        _ = MvsecGT(seq["gt"]).pose_frame


def test_a_flow_on_the_rectified_grid_is_warned_of(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, attrs={"flow_grid": "rectified"})
    with pytest.warns(UserWarning, match="its flow is on the rectified image"):
        run(seq, pred, tmp_path / "out")


def test_egomotion_hook(seq, tmp_path):
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    w, v = body_velocities(windows)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"angular_velocity_rad_per_s": w, "linear_velocity": v * 3.0})
    m = run(seq, pred, tmp_path / "out", figures=1)
    e = m["egomotion"]
    assert e["arre_rad"] < 1e-6 and e["arpe_deg"] < 1e-4 and e["arre_norm"] == "angle"
    assert e["n_windows"] == 16
    np.testing.assert_allclose(w, np.tile(OMEGA, (len(windows), 1)), rtol=1e-9)  # rotation about z: body = world
    # the camera's velocity at each window's start, the chord's direction before 2026-12-15, is about half the
    # window's rotation off the window's translation: the exponential's V turns it
    v_start = np.stack([Rotation.from_rotvec(OMEGA * (t0 - T_START)).as_matrix().T @ VEL for t0, *_ in windows])
    p_start = make_pred(tmp_path / "p0.h5", seq["data"], 1, lambda k, t0, t1: V,
                        extras={"angular_velocity_rad_per_s": w, "linear_velocity": v_start})
    e0 = run(seq, p_start, tmp_path / "out0")["egomotion"]
    chord = [twist_to_pose(wk, vk, t1 - t0)[1] for wk, vk, (t0, t1, *_) in zip(w, v_start, windows, strict=True)]
    steps = np.array([relative_pose(gt_pose(t0), gt_pose(t1))[:3, 3] for t0, t1, *_ in windows])
    assert e0["arpe_deg"] == pytest.approx(arpe_deg(np.array(chord), steps), rel=1e-6)
    assert 0.3 < e0["arpe_deg"] < 0.5 * np.degrees(np.linalg.norm(OMEGA) * 0.04)
    for name in ("trajectory", "egomotion_errors"):
        assert f"figures/{name}.png" in m["figures"]
        assert (tmp_path / "out" / "figures" / f"{name}.png").read_bytes()[:8] == PNG
    # doubled rotation rate: ARRE = mean |omega| (t1 - t0)
    pred2 = make_pred(tmp_path / "p2.h5", seq["data"], 1, lambda k, t0, t1: V,
                      extras={"angular_velocity_rad_per_s": 2 * w, "linear_velocity": v})
    m2 = run(seq, pred2, tmp_path / "out2")
    e2 = m2["egomotion"]
    durations = np.array([t1 - t0 for t0, t1, *_ in windows])
    assert e2["arre_rad"] == pytest.approx(np.linalg.norm(OMEGA) * durations.mean(), rel=1e-6)
    assert e2["arre_median_rad"] == pytest.approx(np.linalg.norm(OMEGA) * np.median(durations), rel=1e-6)
    # each window's own errors, and the GT motion they are measured on, in its record
    recs = m2["windows"]
    assert [r["k"] for r in recs] == list(range(16))
    np.testing.assert_allclose([r["arre_rad"] for r in recs], np.linalg.norm(OMEGA) * durations, rtol=1e-6)
    np.testing.assert_allclose([r["gt_rotation_rad"] for r in recs], np.linalg.norm(OMEGA) * durations, rtol=1e-6)
    steps_m = np.linalg.norm(steps, axis=1)
    np.testing.assert_allclose([r["gt_translation_m"] for r in recs], steps_m, rtol=1e-9)
    assert np.mean([r["arpe_deg"] for r in recs]) == pytest.approx(e2["arpe_deg"], rel=1e-12)
    assert np.median([r["arpe_deg"] for r in recs]) == pytest.approx(e2["arpe_median_deg"], rel=1e-12)
    # at 1.5 times the rotation rate each window's error is half its GT rotation (the keys are not swapped)
    recs15 = run(seq, make_pred(tmp_path / "p15.h5", seq["data"], 1, lambda k, t0, t1: V,
                                extras={"angular_velocity_rad_per_s": 1.5 * w, "linear_velocity": v}),
                 tmp_path / "out15")["windows"]
    np.testing.assert_allclose([r["arre_rad"] for r in recs15], 0.5 * np.linalg.norm(OMEGA) * durations, rtol=1e-6)
    np.testing.assert_allclose([r["gt_rotation_rad"] for r in recs15], np.linalg.norm(OMEGA) * durations, rtol=1e-6)
    res = load_results([tmp_path / "out2"])
    assert res.egomotion[0].results["seq"][1] == pytest.approx(e2["arre_rad"])
    # rotation only: no ARPE; its egomotion row has the ARRE and an empty ARPE cell
    pred3 = make_pred(tmp_path / "p3.h5", seq["data"], 1, lambda k, t0, t1: V,
                      extras={"angular_velocity_rad_per_s": 2 * w})
    m3 = run(seq, pred3, tmp_path / "out3")
    assert "egomotion" not in m3 and m3["rotation"]["arre_rad"] == pytest.approx(e2["arre_rad"])
    row = load_results([tmp_path / "out3"]).egomotion[0]
    assert row.results["seq"] == (None, pytest.approx(e2["arre_rad"]))
    table = egomotion_table([row], sequences=["seq"])
    assert f"| toy | - | {e2['arre_rad']:.5f} |" in table
    # a zero velocity (a zero-rotation / zero-translation baseline, or a camera that only rotates) has no
    # direction: its windows still score the rotation, and the ARPE is over the others
    v4 = v.copy()
    v4[::2] = 0.0
    pred4 = make_pred(tmp_path / "p4.h5", seq["data"], 1, lambda k, t0, t1: V,
                      extras={"angular_velocity_rad_per_s": 2 * w, "linear_velocity": v4 + 0.1 * (v4 != 0)})
    m4 = run(seq, pred4, tmp_path / "out4")
    e4 = m4["egomotion"]
    assert e4["n_windows"] == 16 and e4["arpe_n_windows"] == 8
    assert [r["arpe_deg"] is None for r in m4["windows"]] == [k % 2 == 0 for k in range(16)]
    assert all(r["arre_rad"] > 0 for r in m4["windows"])
    assert e4["arre_rad"] == pytest.approx(e2["arre_rad"])
    with MvsecGT(seq["gt"]) as g:
        pts, poses = g.pose_ts, g.poses()
    t_gt = [relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))[:3, 3] for t0, t1, *_ in windows]
    steps4 = [twist_to_pose(2 * wk, vk, t1 - t0)[1]
              for wk, vk, (t0, t1, *_) in zip(w, v4 + 0.1 * (v4 != 0), windows, strict=True)]
    assert e4["arpe_deg"] == pytest.approx(arpe_deg(np.array(steps4)[1::2], np.array(t_gt)[1::2]))
    assert e4["arpe_deg"] > 0.1
    pred5 = make_pred(tmp_path / "p5.h5", seq["data"], 1, lambda k, t0, t1: V,
                      extras={"angular_velocity_rad_per_s": 2 * w, "linear_velocity": 0.0 * v})
    m5 = run(seq, pred5, tmp_path / "out5")
    assert "egomotion" not in m5
    assert m5["rotation"] == {"arre_rad": pytest.approx(e2["arre_rad"]), "arre_norm": "angle", "n_windows": 16,
                              "arre_median_rad": pytest.approx(e2["arre_median_rad"]), "arpe_n_windows": 0}
    assert all(r["arpe_deg"] is None for r in m5["windows"])


def test_a_gt_pose_that_is_nan_leaves_out_its_windows_and_unsorted_pose_times_are_refused(seq, tmp_path):
    """A NaN GT pose leaves out of the egomotion the windows interpolated from it (the code meant to; the whole
    evaluation raised a bare MetricsError); pose times that do not increase are an error naming the GT file."""
    import h5py

    with MvsecData(seq["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"angular_velocity_rad_per_s": w, "linear_velocity": v})
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/pose"][3] = np.nan
    m = run(seq, pred, tmp_path / "out", figures=1)
    e = m["egomotion"]
    assert 0 < e["n_windows"] < 16 and e["arpe_deg"] < 1e-3 and e["arre_rad"] < 1e-6
    pose_t = seq["gt_ts"]  # (the poses' times are the GT flow's)
    for r in m["windows"]:
        near = (pose_t[2] < r["t1_s"]) and (r["t0_s"] < pose_t[4])  # interpolated from pose 3
        assert (r.get("arre_rad") is None) == near, r
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/pose"][3] = f["davis/left/pose"][2]
        f["davis/left/pose_ts"][3] = f["davis/left/pose_ts"][2]
    with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/pose_ts is not strictly increasing"):
        run(seq, pred, tmp_path / "out2")

def test_a_gt_pose_that_is_no_rigid_transform_is_refused(seq, tmp_path):
    """A GT pose whose rotation part is scaled (slerp projected it onto a rotation: scored without a word) or
    reflected (scipy's bare ValueError, a traceback), or whose last row is not [0, 0, 0, 1]: an EvaluationError
    naming the GT file, the key and the pose, and no metrics.json. (Refused, not skipped as a NaN pose is: NaN
    marks no GT there, a non-rotation a broken file.)"""
    import h5py

    with MvsecData(seq["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"angular_velocity_rad_per_s": w, "linear_velocity": v})
    for i, scale in enumerate((np.array([1.0, 1.0, 1.5]), np.array([-1.0, 1.0, 1.0]))):
        with h5py.File(seq["gt"], "r+") as f:
            f["davis/left/pose"][3, :3, :3] = gt_pose(seq["gt_ts"][3])[:3, :3] * scale
        with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/pose: 1 of \d+ matrices are not "
                                                  r"rotations .*davis/left/pose\[3\]"):
            run(seq, pred, tmp_path / f"out{i}")
        assert not (tmp_path / f"out{i}" / "metrics.json").exists()
    with h5py.File(seq["gt"], "r+") as f:  # (a bare MetricsError of the pose interpolation, naming no file)
        f["davis/left/pose"][3] = gt_pose(seq["gt_ts"][3])
        f["davis/left/pose"][4, 3, 0] = 0.5
    with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/pose: the last row of 1 of \d+ poses is not "
                                              r"\[0, 0, 0, 1\]: davis/left/pose\[4\]"):
        run(seq, pred, tmp_path / "out_row")


def test_a_gt_depth_or_pose_key_of_another_length_is_an_evaluation_error(seq, tmp_path):
    """The GT file's depth and poses are read after the flow: a bad one is an EvaluationError naming the file
    and key (it was a bare MvsecGTError, which the command line printed as a traceback)."""
    import h5py

    with MvsecData(seq["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.5, np.float32), "angular_velocity_rad_per_s": w,
                             "linear_velocity": v})
    for key in ("depth_image_rect_ts", "pose_ts"):
        with h5py.File(seq["gt"], "r+") as f:
            ts = f[f"davis/left/{key}"][()]
            del f[f"davis/left/{key}"]
            f[f"davis/left/{key}"] = ts[:3]
        with pytest.raises(EvaluationError, match=rf"seq_gt\.hdf5: davis/left/{key} has shape \(3,\)"):
            run(seq, pred, tmp_path / f"out_{key}")
        assert not (tmp_path / f"out_{key}" / "metrics.json").exists()
        with h5py.File(seq["gt"], "r+") as f:
            del f[f"davis/left/{key}"]
            f[f"davis/left/{key}"] = ts

def test_gt_depth_times_that_cannot_be_matched_are_refused_and_one_frame_is_matched_near_it(seq, tmp_path):
    """GT depth times with a NaN (it was every window's nearest frame) or decreasing (no window matched, silently)
    are an error naming the key; a single GT depth frame is matched only within half the GT flow's spacing (it
    was matched to every window, however far)."""
    import h5py

    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.5, np.float32)})
    key = "davis/left/depth_image_rect_ts"
    with h5py.File(seq["gt"], "r") as f:
        ts, depth = f[key][()], f["davis/left/depth_image_rect"][()]

    def set_gt(new_ts, new_depth=None):
        with h5py.File(seq["gt"], "r+") as f:
            for k, v in ((key, new_ts), ("davis/left/depth_image_rect", new_depth)):
                if v is not None:
                    del f[k]
                    f[k] = v

    for i, bad in enumerate((np.where(np.arange(ts.size) == 2, np.nan, ts), ts[::-1].copy())):
        set_gt(bad)
        with pytest.raises(EvaluationError, match="depth_image_rect_ts must be finite and strictly increasing"):
            run(seq, pred, tmp_path / f"out{i}")
    set_gt(ts[:1] - 100.0, depth[:1])  # one frame, 100 s before the windows
    with pytest.warns(UserWarning, match="depth_m is not scored: none of its 16 windows has a GT depth frame"):
        m = run(seq, pred, tmp_path / "far")
    assert "depth" not in m and m["depth_details"]["skipped"] == {"no_gt_depth_or_events": 16}
    assert "none of its 16 windows" in m["notes"][0]
    first = m["windows"][0]["t0_s"]
    set_gt(np.array([first]), depth[:1])  # one frame at the first window's start: that window alone
    m = run(seq, pred, tmp_path / "near")
    assert m["depth"]["10"] == pytest.approx(0.5) and m["depth_details"]["per_threshold"]["10"]["n_frames"] == 1


@pytest.mark.parametrize("base_s", [1000.0, 1.5e9])
def test_a_window_midway_between_two_depth_frames_is_matched_on_any_clock(base_s):
    """A window that starts midway between two GT depth frames is within half a depth interval of both: matched
    (the first), on the simulator's clock and on MVSEC's (about 1.5e9 s), where the float64 rounding of the times
    and of the interval put 20 of 99 such windows beyond it. Against a naive rule on integer microseconds."""
    from eval.evaluate import nearest_depth_frame

    us = 50_000 * np.arange(100)  # 20 Hz, in microseconds after base_s
    dts = base_s + us * 1e-6
    half = 0.5 * float(np.median(np.diff(dts)))
    rng = np.random.default_rng(0)
    offsets = np.concatenate([25_000 + 50_000 * np.arange(99),  # midway
                              rng.integers(-30_000, 50_000 * 99 + 30_000, 200)])  # anywhere, some beyond the ends
    for off in offsets:
        dist = np.abs(us - off)
        naive = int(np.argmin(dist)) if dist.min() <= 25_000 else None  # (argmin: the first of a tie)
        got = nearest_depth_frame(dts, base_s + off * 1e-6, half)
        assert got == naive or (got is not None and naive is not None and dist[got] == dist[naive]), (off, got, naive)


def test_depth_windows_without_a_gt_depth_frame_near_are_stated_by_the_tables(seq, tmp_path):
    """What cmax evaluate writes of the depth windows it scores (depth_details per_threshold n_frames, beside the
    windows and the section) is enough for the depth table's coverage note: a GT depth frame near the first
    window alone scores 1 of the 16, and the table says so (it said nothing, the cell read as over all 16)."""
    import h5py

    from eval.tables import depth_table, load_results

    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.5, np.float32)})
    full = run(seq, pred, tmp_path / "full")
    assert all(v["n_frames"] == 16 for v in full["depth_details"]["per_threshold"].values())
    assert "part of the windows" not in depth_table(load_results([tmp_path / "full"]).depth,
                                                    sequences=(full["sequence"],))
    with h5py.File(seq["gt"], "r+") as f:
        depth = f["davis/left/depth_image_rect"][:1]
        for key, value in (("davis/left/depth_image_rect_ts", np.array([full["windows"][0]["t0_s"]])),
                           ("davis/left/depth_image_rect", depth)):
            del f[key]
            f[key] = value
    m = run(seq, pred, tmp_path / "near", method="near")
    assert m["depth_details"]["skipped"] == {"no_gt_depth_or_events": 15}
    text = depth_table(load_results([tmp_path / "near"]).depth, sequences=(m["sequence"],))
    assert f"near, {m['sequence']}: 1 / 16 at 10, 20, 30 m." in text


def test_gt_flow_times_that_repeat_or_hold_a_nan_are_refused(seq, tmp_path):
    """GT flow times that repeat (every window was outside_gt: "no window could be scored", the file unnamed) or
    hold a NaN (the windows near it were scored against the wrong GT flow, silently) are an EvaluationError naming
    the file and the key, by the GT depth times' check; and so for the timestamps of EV-FlowNet's npz."""
    import h5py

    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    ts = seq["gt_ts"]
    repeated, nan = ts.copy(), ts.copy()
    repeated[5] = repeated[4]
    nan[5] = np.nan
    for i, (bad, why) in enumerate(((repeated, r"0 not finite, 1 steps not increasing; davis/left/flow_dist_ts\[4\] "
                                                r"= .*, davis/left/flow_dist_ts\[5\] = "),
                                    (nan, "1 not finite, 0 steps not increasing"))):
        with h5py.File(seq["gt"], "r+") as f:
            f["davis/left/flow_dist_ts"][...] = bad
        with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/flow_dist_ts must be finite and "
                                                  rf"strictly increasing \({why}"):
            run(seq, pred, tmp_path / f"out{i}")
        assert not (tmp_path / f"out{i}").exists()
    npz = tmp_path / "seq_gt_flow_dist.npz"
    flow = np.full((ts.size, H, W), 1.0)
    np.savez(npz, timestamps=nan, x_flow_dist=flow, y_flow_dist=flow)
    with pytest.raises(EvaluationError, match=r"seq_gt_flow_dist\.npz: timestamps must be finite and strictly"):
        evaluate_flow(seq["data"], npz, pred, 1, out_dir=tmp_path / "out_npz", progress=False)


def test_a_depth_or_motion_that_cannot_be_scored_is_said(seq, tmp_path):
    """A result's depth or velocities that the GT has nothing to score against (or a linear velocity without the
    angular one) get a warning and a note in metrics.json: they were left out without a word."""
    import h5py

    with MvsecData(seq["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    depth = np.full((16, H, W), 5.5, np.float32)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": depth, "angular_velocity_rad_per_s": w, "linear_velocity": v})
    only_v = make_pred(tmp_path / "v.h5", seq["data"], 1, lambda k, t0, t1: V, extras={"linear_velocity": v})
    with pytest.warns(UserWarning, match="linear_velocity is not scored: it has no angular_velocity_rad_per_s"):
        m = run(seq, only_v, tmp_path / "out_v")
    assert "egomotion" not in m and "rotation" not in m and "no angular_velocity_rad_per_s" in m["notes"][0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert "notes" not in run(seq, pred, tmp_path / "out_all")  # everything scored: nothing said
    with h5py.File(seq["gt"], "r+") as f:
        for key in ("pose", "pose_ts", "depth_image_rect", "depth_image_rect_ts"):
            del f[f"davis/left/{key}"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = run(seq, pred, tmp_path / "out")
    said = [str(c.message) for c in caught]
    assert any("depth_m is not scored" in t and "holds no GT depth" in t for t in said)
    assert any("velocities are not scored" in t and "holds no GT poses" in t for t in said)
    assert "depth" not in m and "egomotion" not in m and len(m["notes"]) == 2
    assert m["sequence_metrics"]["n_windows"] == 16  # the flow is scored all the same

def test_depth_hook(seq, tmp_path):
    k = 16
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((k, H, W), 5.5, np.float32)})
    m = run(seq, pred, tmp_path / "out")
    assert m["depth"] == {"10": pytest.approx(0.5), "20": pytest.approx(0.5), "30": pytest.approx(0.5)}
    inv = make_pred(tmp_path / "i.h5", seq["data"], 1, lambda k, t0, t1: V,
                    extras={"inverse_depth": np.full((k, H, W), 0.25, np.float32)})
    m2 = run(seq, inv, tmp_path / "out2")
    assert m2["depth"]["10"] == pytest.approx(1.0)
    assert load_results([tmp_path / "out2"]).depth[0].results["seq"][10] == pytest.approx(1.0)
    # figures: the depth maps of the example windows beside their flow figures
    m3 = run(seq, inv, tmp_path / "out3", figures=2)
    depth_figs = [f for f in m3["figures"] if f.startswith("figures/depth_")]
    assert depth_figs == ["figures/depth_00000.png", "figures/depth_00015.png"]
    for rel in depth_figs:
        assert (tmp_path / "out3" / rel).read_bytes()[:8] == PNG



def test_a_depth_m_of_another_stated_unit_is_refused(seq, tmp_path):
    """``depth_m`` is metres, whatever the file's ``depth_unit`` said: another tool's depth in millimetres, saying
    so, was scored 1000 times off without a word. A unit other than "m" is refused, naming the file and attribute."""
    k = 16
    for unit, depth in (("m", 5.5), (None, 5.5), ("mm", 5500.0)):
        attrs = {"method": "theirs"} if unit is None else {"method": "theirs", "depth_unit": unit}
        pred = make_pred(tmp_path / f"{unit}.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=attrs,
                         extras={"depth_m": np.full((k, H, W), depth, np.float32)})
        if unit == "mm":
            with pytest.raises(EvaluationError, match=r"mm\.h5: attribute depth_unit is 'mm', but depth_m is depth "
                                                      r"in metres"):
                run(seq, pred, tmp_path / "out_mm")
            assert not (tmp_path / "out_mm" / "metrics.json").exists()
        else:
            assert run(seq, pred, tmp_path / f"out_{unit}")["depth"]["10"] == pytest.approx(0.5)

def test_dense_depth_maps_are_read_a_window_at_a_time(seq, tmp_path, monkeypatch):
    """The evaluation read a result's extras whole, the egomotion solvers' dense (K, H, W) inverse depth included:
    0.36 MB a window at 260 x 346, held for the whole run (2,169 windows of an indoor_flying-length file: 1.05 GB
    peak against 0.28 GB for its flow alone; a 10-minute sequence's frame windows: 6.7 GB). Each window's map is
    now read as it is scored (no read of more than one window), and the scores are those of the whole array."""
    import h5py

    k = 16
    inv = (0.2 + 0.01 * np.arange(k, dtype=np.float32))[:, None, None] * np.ones((k, H, W), np.float32)
    pred = make_pred(tmp_path / "i.h5", seq["data"], 1, lambda k, t0, t1: V, extras={"inverse_depth": inv},
                     attrs={"method": "toy", "inverse_depth_unit": "1/m"})
    getitem = h5py.Dataset.__getitem__
    recorded = recorded_reads(monkeypatch)
    m = run(seq, pred, tmp_path / "lazy", figures=2)
    reads = [r.shape for r in recorded if r.name == "/inverse_depth"]
    assert reads and all(shape == (H, W) for shape in reads), reads  # one window a read, never the whole array
    monkeypatch.setattr(h5py.Dataset, "__getitem__", getitem)
    whole = ev_mod.read_result

    monkeypatch.setattr(ev_mod, "read_result", lambda *a, **kw: whole(*a, **{**kw, "lazy_extras": False}))
    ref = run(seq, pred, tmp_path / "whole", figures=2)
    assert m["depth"] == ref["depth"] and m["depth"]["10"] > 0, (m["depth"], ref["depth"])
    assert m["figures"] == ref["figures"]


def test_a_depth_threshold_without_scored_pixels_tabulates_as_a_dash(tmp_path):
    """GT depth beyond every threshold: the depth entry holds nulls (NaN), which cmax tables shows as "-"
    (it refused the metrics.json cmax evaluate had written, as a bad field)."""
    seq = make_sequence(tmp_path, depth_m=50.0)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.5, np.float32)})
    m = run(seq, pred, tmp_path / "out")
    assert m["depth"] == {"10": None, "20": None, "30": None}
    res = load_results([tmp_path / "out"])
    assert all(np.isnan(v) for v in res.depth[0].results["seq"].values())
    text = depth_table(res.depth, sequences=["seq"])
    assert "| toy | - | - | - |" in text

def test_relative_inverse_depth_is_scored_median_scaled_apart(seq, tmp_path):
    """The monocular solver's inverse depth (``inverse_depth_unit`` relative) has no metric scale: it is
    scored after a per-window median scale alignment, as ``depth_scale_aligned``, never as ``depth``."""
    k = 16
    rel = {"method": "toy", "inverse_depth_unit": RELATIVE_INVERSE_DEPTH_UNIT}
    flat = make_pred(tmp_path / "flat.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=rel,
                     extras={"inverse_depth": np.full((k, H, W), 0.25, np.float32)})
    m = run(seq, flat, tmp_path / "flat")
    # a constant depth against the constant 5 m GT: exact once scaled (1.0 m off as metric, test above)
    assert "depth" not in m and m["depth_scale_aligned"] == {"10": 0.0, "20": 0.0, "30": 0.0}
    assert m["depth_details"]["scale"].startswith("per-window median")
    assert load_results([tmp_path / "flat"]).depth == []
    # any scale of a structured inverse depth scores the same; the structure itself is an error
    pattern = np.where((np.arange(W) // 3) % 2 == 0, 0.4, 0.6).astype(np.float32) * np.ones((k, H, 1), np.float32)
    errors = []
    for scale in (1.0, 7.0):
        p = make_pred(tmp_path / f"s{scale}.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=rel,
                      extras={"inverse_depth": pattern * scale})
        errors.append(run(seq, p, tmp_path / f"s{scale}")["depth_scale_aligned"]["10"])
    assert errors[0] == pytest.approx(errors[1], rel=1e-5) and errors[0] > 0.1
    # a monocular file without the unit attribute (written through the Python API) is relative too
    bare = make_pred(tmp_path / "bare.h5", seq["data"], 1, lambda k, t0, t1: V, attrs={"method": "egomotion"},
                     extras={"inverse_depth": pattern})
    assert run(seq, bare, tmp_path / "bare")["depth_scale_aligned"]["10"] == pytest.approx(errors[0], rel=1e-5)
    # the same values with the metric unit are scored as metric depth
    metric = make_pred(tmp_path / "metric.h5", seq["data"], 1, lambda k, t0, t1: V,
                       attrs={"method": "toy", "inverse_depth_unit": "1/m"}, extras={"inverse_depth": pattern})
    m2 = run(seq, metric, tmp_path / "metric")
    assert "depth_scale_aligned" not in m2 and m2["depth"]["10"] > errors[0]



def test_a_monocular_result_of_an_earlier_version_has_its_relative_inverse_depth_scored(seq, tmp_path):
    """Until 2026-12-14 the monocular solver stored its depth as ``relative_inverse_depth`` (no ``inverse_depth``):
    such a file (format_version 1 as today's) was evaluated without its depth and without a word. It is scored as
    the same depth in today's layout, median-scaled, with a note; a stereo file's ``relative_inverse_depth`` (its
    flagged windows') still leaves its metric ``inverse_depth`` scored."""
    k = 16
    pattern = np.where((np.arange(W) // 3) % 2 == 0, 0.4, 0.6).astype(np.float32) * np.ones((k, H, 1), np.float32)
    unit = "unit vector (direction only; monocular scale |v| = 1)"
    today = make_pred(tmp_path / "today.h5", seq["data"], 1, lambda k, t0, t1: V,
                      attrs={"method": "egomotion", "linear_velocity_unit": unit,
                             "inverse_depth_unit": RELATIVE_INVERSE_DEPTH_UNIT}, extras={"inverse_depth": pattern})
    old = make_pred(tmp_path / "old.h5", seq["data"], 1, lambda k, t0, t1: V,
                    attrs={"method": "egomotion", "linear_velocity_unit": unit,
                           "relative_inverse_depth_unit": "1 / (distance per second) at |v| = 1"},
                    extras={"relative_inverse_depth": pattern})
    expected = run(seq, today, tmp_path / "today")["depth_scale_aligned"]
    assert expected["10"] > 0.1
    m = run(seq, old, tmp_path / "old")
    assert m["depth_scale_aligned"] == expected and "depth" not in m
    assert m["depth_details"]["source_key"] == "relative_inverse_depth"
    assert any("before 2026-12-14" in note for note in m["notes"])
    stereo = make_pred(tmp_path / "stereo.h5", seq["data"], 1, lambda k, t0, t1: V,
                       attrs={"method": "stereo_egomotion", "inverse_depth_unit": "1/m"},
                       extras={"inverse_depth": np.full((k, H, W), 0.25, np.float32),
                               "relative_inverse_depth": pattern})
    m2 = run(seq, stereo, tmp_path / "stereo")
    assert m2["depth"]["10"] == pytest.approx(1.0) and "depth_scale_aligned" not in m2

def test_relative_inverse_depth_at_its_bound_is_scored_at_the_cap(seq, tmp_path):
    """A patch at the monocular solver's bound (inverse depth 0: no parallax) is scored at the range's cap
    once median-scaled, whether it holds an exact zero or 4e-8: neither decides nor leaves the frame."""
    k = 16
    rel = {"method": "toy", "inverse_depth_unit": RELATIVE_INVERSE_DEPTH_UNIT}
    scores = []
    for value in (0.0, 4e-8):
        inv = np.full((k, H, W), 0.25, np.float32)
        inv[:, :, : W // 4] = value
        p = make_pred(tmp_path / f"b{value}.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=rel,
                      extras={"inverse_depth": inv})
        scores.append(run(seq, p, tmp_path / f"b{value}"))
    for m in scores:
        assert m["depth_details"]["cap_m"] == ALIGNED_DEPTH_CAP_M == 30.0
        assert m["depth_details"]["skipped"] == {}
    # the rest is exact once scaled (5 m GT); the capped quarter is 25 m off
    e0, e1 = (m["depth_scale_aligned"]["10"] for m in scores)
    assert e0 == pytest.approx(e1, rel=1e-12) and 2.0 < e0 < 25.0
    n0, n1 = (m["depth_details"]["n_capped_pixels"] for m in scores)
    assert n0 == n1 > 0
    # a prediction without such patches caps nothing
    flat = make_pred(tmp_path / "flat.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=rel,
                     extras={"inverse_depth": np.full((k, H, W), 0.25, np.float32)})
    assert run(seq, flat, tmp_path / "flat")["depth_details"]["n_capped_pixels"] == 0


def test_depth_is_scored_on_the_raw_grid_when_the_gt_has_it(tmp_path):
    """The predictions are indexed by the events' own (unrectified) pixels: ``depth_image_raw`` is their
    GT where the file holds it (here 6 m, against 5 m on the rectified grid)."""
    seq = make_sequence(tmp_path, raw_depth_m=6.0)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.5, np.float32)})
    m = run(seq, pred, tmp_path / "out")
    assert m["depth"]["10"] == pytest.approx(0.5) and m["depth_details"]["gt_key"] == "depth_image_raw"
    exact = make_pred(tmp_path / "e.h5", seq["data"], 1, lambda k, t0, t1: V,
                      extras={"depth_m": np.full((16, H, W), 6.0, np.float32)})
    assert run(seq, exact, tmp_path / "out2")["depth"]["10"] == pytest.approx(0.0, abs=1e-6)
    plain = make_sequence(tmp_path / "plain")
    assert run(plain, pred, tmp_path / "out3", check_names=False)["depth_details"]["gt_key"] == "depth_image_rect"


def test_the_rectified_region_split_of_a_calibration_without_map_files_uses_computed_maps(seq, tmp_path):
    """``cmax solve --rectify`` computes the maps from the calibration where its folder has no map files; the
    evaluation's depth split inside / beyond the rectified image read map files only, so such a result got a
    note and no split. It now computes them the same way: cam0's (cam1's for camera "right", each completed
    by the monocular R = identity, P = [K | 0]) or a calib.txt's, and the split equals that of the same maps
    written as files. A prediction exact inside the rectified image and 2 m off beyond it scores 0 and 2."""
    from eval.calibration import (
        CameraCalibration,
        StereoCalibration,
        computed_rectification_maps,
        read_calib_txt,
        write_camchain,
        write_rectification_maps,
    )

    def radtan(k1, cx):  # barrel distortion: the corners' rectified points lie beyond the image
        return CameraCalibration(intrinsics=(30.0, 31.0, cx, 14.7), distortion_model="radtan",
                                 distortion_coeffs=[k1, 0.05, 0.002, -0.001], resolution=(W, H),
                                 rectification_matrix=None, projection_matrix=None)

    stereo = StereoCalibration(radtan(-0.3, 19.6), radtan(-0.2, 20.4))
    bare, with_files, ecd, ecd_files = (tmp_path / n for n in ("bare", "files", "ecd", "ecd_files"))
    for folder in (bare, with_files, ecd, ecd_files):
        folder.mkdir()
    write_camchain(bare / "camchain.yaml", stereo)
    write_camchain(with_files / "camchain.yaml", stereo)
    maps = {side: computed_rectification_maps(cal.with_monocular_rectification())
            for side, cal in (("left", stereo.left), ("right", stereo.right))}
    write_rectification_maps(with_files, "scene", *maps["left"], *maps["right"])
    for folder in (ecd, ecd_files):
        (folder / "calib.txt").write_text("30.0 31.0 19.6 14.7 -0.3 0.05 0.002 -0.001 0.0\n")
    maps["calib.txt"] = computed_rectification_maps(read_calib_txt(ecd / "calib.txt", (H, W))
                                                    .with_monocular_rectification())
    write_rectification_maps(ecd_files, "scene", *maps["calib.txt"])
    cases = [("left", bare / "camchain.yaml", with_files / "camchain.yaml"),
             ("calib.txt", ecd / "calib.txt", ecd_files / "calib.txt")]
    for side, computed, files in cases:
        mx, my = maps[side]
        inside = (mx >= -0.5) & (mx <= W - 0.5) & (my >= -0.5) & (my <= H - 0.5)  # (the naive reference)
        assert 0.05 < (~inside).mean() < 0.6, side
        depth = np.broadcast_to(np.where(inside, 5.0, 7.0), (16, H, W)).astype(np.float32)  # (the GT: 5 m)
        split = {}
        for kind, calib in (("computed", computed), ("files", files)):
            pred = make_pred(tmp_path / f"{side}_{kind}.h5", seq["data"], 1, lambda k, t0, t1: V,
                             extras={"depth_m": depth}, attrs={"method": "toy", "rectified_events": True,
                                                               "calibration_file": str(calib)})
            m = run(seq, pred, tmp_path / f"out_{side}_{kind}")
            assert not [n for n in m.get("notes", []) if "rectified image" in n], (side, kind, m.get("notes"))
            split[kind] = m["depth_by_rectified_region"]
        assert split["computed"].pop("rectification_maps") == "computed from the calibration"
        assert split["files"].pop("rectification_maps") == "map files"
        assert (split["computed"].pop("calibration"), split["files"].pop("calibration")) == (str(computed), str(files))
        assert split["computed"] == split["files"], side
        assert split["computed"]["beyond_fraction_of_raw_pixels"] == pytest.approx((~inside).mean())
        for c in ("10", "20", "30"):
            assert split["computed"]["inside"][c] == pytest.approx(0.0, abs=1e-6)
            assert split["computed"]["beyond"][c] == pytest.approx(2.0, abs=1e-6)
    # the right camera's result: cam1's maps (its own evaluation needs a right camera's GT; the region alone)
    from types import SimpleNamespace

    def region(calib, **attrs):
        inp = SimpleNamespace(pred=SimpleNamespace(attrs={"rectified_events": True, "calibration_file": str(calib),
                                                          **attrs}), sensor_size=(H, W))
        return ev_mod._rectified_region(inp)

    mx, my = maps["right"]
    want = (mx >= -0.5) & (mx <= W - 0.5) & (my >= -0.5) & (my <= H - 0.5)
    for folder, kind in ((bare, "computed from the calibration"), (with_files, "map files")):  # (a folder named)
        inside, source, how = region(folder, camera="right")
        np.testing.assert_array_equal(inside, want)
        assert (source, how) == (str(folder), kind)
    assert not np.array_equal(want, region(bare)[0])  # (cam0's differ)
    # a calibration of another resolution than the result's sensor: a note naming it, no split
    write_camchain(tmp_path / "other.yaml", StereoCalibration(
        *(dataclasses.replace(c, resolution=(W + 2, H)) for c in (stereo.left, stereo.right))))
    pred = make_pred(tmp_path / "other.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": np.full((16, H, W), 5.0, np.float32)},
                     attrs={"method": "toy", "rectified_events": True,
                            "calibration_file": str(tmp_path / "other.yaml")})
    m = run(seq, pred, tmp_path / "out_other")
    assert "depth_by_rectified_region" not in m
    assert any(f"its resolution is {W + 2} x {H} (W x H), the result's sensor {W} x {H}" in n for n in m["notes"])


def test_crop_only_flow_under_a_full_frame_protocol_warns(seq, tmp_path):
    box = [2, 1, W - 4, H - 2]  # x0, y0, w, h: cmax predict's crop, zero flow outside
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     attrs={"flow_region": box, "flow_outside_region": "zero"})
    with pytest.warns(UserWarning, match=r"flow_region \(x0, y0, w, h\) = \(2, 1, .*scores \d+ pixels outside"):
        run(seq, pred, tmp_path / "out")
    inside = FlowProtocol("inside", crop=(1, 2, H - 2, W - 4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run(seq, pred, tmp_path / "out2", protocol=inside)  # a protocol inside the region: no warning


def test_depth_of_no_motion_depth_windows_is_scored_alone(seq, tmp_path):
    """The stereo solver's ``no_motion_depth`` windows: their depth is scored, their flow and motion not."""
    k = 16
    depth = np.full((k, H, W), 5.5, np.float32)
    depth[3:6] = 7.0  # the no-motion windows' depth: 2 m off
    status = ["ok"] * k
    status[3:6] = ["no_motion_depth"] * 3
    status[6] = "no_motion"  # no depth of its own: not scored (its depth would be 9 m off)
    depth[6] = 14.0
    with MvsecData(seq["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, status=status,
                     extras={"depth_m": depth, "angular_velocity_rad_per_s": w, "linear_velocity": v})
    m = run(seq, pred, tmp_path / "out")
    # 12 ok windows 0.5 m off, 3 no-motion-depth windows 2 m off: the per-frame mean of 15 frames
    assert m["depth"]["10"] == pytest.approx((12 * 0.5 + 3 * 2.0) / 15)
    assert m["depth_details"]["n_depth_only_windows"] == 3
    assert m["egomotion"]["n_windows"] == 12
    assert m["sequence_metrics"]["n_windows"] == 12
    assert m["sequence_metrics"]["status_counts"]["pred_not_ok"] == 4


def test_sequence_names():
    assert sequence_name_from_path("/a/outdoor_day1_data.hdf5") == "outdoor_day1"
    assert sequence_name_from_path("indoor_flying1_gt.hdf5") == "indoor_flying1"
    assert sequence_name_from_path("x/indoor_flying1_gt_flow_dist.npz") == "indoor_flying1"
    assert sequence_name_from_path("plain.h5") == "plain"


def test_evflownet_npz_gt(seq, tmp_path):
    ts = seq["gt_ts"]
    x = np.full((ts.size, H, W), V[0] * 0.05)
    y = np.full((ts.size, H, W), V[1] * 0.05)
    npz = tmp_path / "seq_gt_flow_dist.npz"
    np.savez(npz, timestamps=ts, x_flow_dist=x, y_flow_dist=y)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([0, 2.0]) / (t1 - t0))
    m = evaluate_flow(seq["data"], npz, pred, 1, out_dir=tmp_path / "out", progress=False, figures=0)
    assert m["sequence_metrics"]["aee"] == pytest.approx(2.0, abs=1e-3)


def test_trajectory_chain_exact_and_reanchored():
    ts = T_START + np.array([0.0, 0.1, 0.2, 0.3, 0.5, 0.6])
    pairs = [(0, 1), (1, 2), (2, 3), (4, 5)]  # gap between 0.3 and 0.5: restart from the GT pose
    traj = []
    for a, b in pairs:
        T0, T1 = gt_pose(ts[a]), gt_pose(ts[b])
        rel = np.linalg.inv(T0) @ T1
        traj.append((ts[a], ts[b], T0, T1, rel[:3, :3], 7.0 * rel[:3, 3]))  # scale is not used
    gt_xyz, est_xyz, t = ev_mod._trajectory(traj, 1e-9)
    np.testing.assert_allclose(t, ts)
    np.testing.assert_allclose(est_xyz, gt_xyz, atol=1e-12)
    np.testing.assert_allclose(gt_xyz, np.stack([gt_pose(s)[:3, 3] for s in ts]))
    # a rotation error drifts the chained estimate
    bad = [(a, b, T0, T1, Rotation.from_rotvec([0, 0.2, 0]).as_matrix() @ R, tt) for a, b, T0, T1, R, tt in traj]
    _, est_bad, _ = ev_mod._trajectory(bad, 1e-9)
    assert np.abs(est_bad[3] - gt_xyz[3]).max() > 1e-3
    np.testing.assert_allclose(est_bad[4], gt_xyz[4])  # re-anchored after the gap


def test_pred_event_indices_that_differ_warn(seq, tmp_path):
    with MvsecData(seq["data"]) as d:
        windows = [(t0, t1, e0 + 1, e1 + 1) for t0, t1, e0, e1 in d.frame_windows(1)]
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, windows=windows)
    with pytest.warns(UserWarning, match="event_i0/event_i1 differ"):
        m = run(seq, pred, tmp_path / "out")
    assert m["notes"] and m["sequence_metrics"]["aee"] < 1e-4
    for r in m["windows"]:  # the data file's ranges are used
        assert r["n_pixels"] == count_pixels(seq["events"], r["t0_s"], r["t1_s"])


def test_pred_without_event_indices_is_no_mismatch(seq, tmp_path):
    """A result that holds no event indices (-1: a network's, a zero-flow reference's) is not said to differ from
    the data file's ranges; one whose indices are -1 in some windows and the data's in the others neither."""
    import warnings

    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    none = make_pred(tmp_path / "none.h5", seq["data"], 1, lambda k, t0, t1: V, windows=[w[:2] for w in windows])
    part = make_pred(tmp_path / "part.h5", seq["data"], 1, lambda k, t0, t1: V,
                     windows=[w if k % 2 else (w[0], w[1], -1, -1) for k, w in enumerate(windows)])
    for pred in (none, part):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            m = run(seq, pred, tmp_path / pred.stem)
        assert "notes" not in m and m["sequence_metrics"]["aee"] < 1e-4


def test_section_that_the_gt_cannot_hold(seq, tmp_path):
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    with pytest.raises(EvaluationError, match="section start frame 60 outside.*--all-windows"):
        run(seq, pred, tmp_path / "out", sequence="indoor_flying1")
    assert run(seq, pred, tmp_path / "out", sequence="indoor_flying1", section="all")["section"] is None


def test_a_nonfinite_depth_leaves_only_its_thresholds(tmp_path):
    import h5py

    seq = make_sequence(tmp_path)
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/depth_image_rect"][:, 0, :] = 25.0  # one row far away: scored only at 30 m
    depth = np.full((16, H, W), 5.5, np.float32)
    depth[0, 0, :] = np.nan  # window 0: no depth on that row
    m = run(seq, make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, extras={"depth_m": depth}),
            tmp_path / "out")
    d = m["depth_details"]
    assert d["skipped"] == {"nonfinite_prediction_30m": 1}
    assert d["per_threshold"]["10"]["n_frames"] == d["per_threshold"]["20"]["n_frames"] == 16
    assert d["per_threshold"]["30"]["n_frames"] == 15
    assert m["depth"]["10"] == pytest.approx(0.5) and m["depth"]["20"] == pytest.approx(0.5)
    assert d["cap_m"] == DEPTH_CAP_M == 30.0 and d["n_capped_pixels"] == 0
    # an infinite depth (a zero disparity) is scored at the cap, 5 m beyond the row's 25 m, not left out; a
    # finite one beyond the cap likewise
    far = {}
    for value in (np.inf, 1e6):
        depth[0, 0, :] = value
        far[value] = run(seq, make_pred(tmp_path / f"p{value}.h5", seq["data"], 1, lambda k, t0, t1: V,
                                        extras={"depth_m": depth}), tmp_path / f"out{value}")
    for scored in far.values():
        d = scored["depth_details"]
        assert d["skipped"] == {} and d["per_threshold"]["30"]["n_frames"] == 16
        assert d["n_capped_pixels"] > 0 and scored["depth"]["10"] == pytest.approx(0.5)  # (the row's event pixels)
    assert far[np.inf]["depth_details"]["n_capped_pixels"] == far[1e6]["depth_details"]["n_capped_pixels"]
    assert far[np.inf]["depth"]["30"] == pytest.approx(far[1e6]["depth"]["30"], rel=1e-12)
    # window 0's far row is 5 m off at the cap, the other windows' (5.5 m predicted) 19.5 m
    assert 0.5 < far[np.inf]["depth"]["30"] < m["depth"]["30"]


def test_a_negative_depth_is_scored_at_zero_not_as_given(seq, tmp_path):
    """A finite negative depth_m is scored as 0 m, the near end of the range (the GT depth off), with a warning
    and its count: as given, one pixel at -1e6 m decided the frame's error (and the sequence's)."""
    scores = {}
    for value in (-1e6, -5.5, 0.0):
        depth = np.full((16, H, W), 5.5, np.float32)
        depth[0] = value  # window 0: every pixel
        pred = make_pred(tmp_path / f"p{value}.h5", seq["data"], 1, lambda k, t0, t1: V, extras={"depth_m": depth})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scores[value] = run(seq, pred, tmp_path / f"out{value}")
        negative = [str(w.message) for w in caught if "depth_m is negative" in str(w.message)]
        assert len(negative) == (value < 0)
    for m in scores.values():  # window 0 is 5 m off (the 5 m GT), the other 15 0.5 m
        assert m["depth"]["10"] == pytest.approx((15 * 0.5 + 5.0) / 16)
        assert m["depth_details"]["skipped"] == {}
    n = scores[-1e6]["depth_details"]["n_negative_pixels_scored_at_0m"]
    assert n == scores[-5.5]["depth_details"]["n_negative_pixels_scored_at_0m"] > 0
    assert "n_negative_pixels_scored_at_0m" not in scores[0.0]["depth_details"]

def test_a_nan_inverse_depth_is_no_estimate_not_infinitely_far(tmp_path):
    """A NaN metric inverse depth leaves its frame out of the thresholds it is scored at (as a NaN depth_m does);
    only a non-positive one is infinitely far, scored at the cap."""
    import h5py

    seq = make_sequence(tmp_path)
    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/depth_image_rect"][:, 0, :] = 25.0  # one row far away: scored only at 30 m
    scored = {}
    for name, fill, key, base in (("inv_nan", np.nan, "inverse_depth", 1 / 5.5), ("depth_nan", np.nan, "depth_m", 5.5),
                                  ("inv_zero", 0.0, "inverse_depth", 1 / 5.5), ("depth_inf", np.inf, "depth_m", 5.5)):
        arr = np.full((16, H, W), base, np.float32)
        arr[0, 0, :] = fill
        scored[name] = run(seq, make_pred(tmp_path / f"{name}.h5", seq["data"], 1, lambda k, t0, t1: V,
                                          attrs={"method": "toy", "inverse_depth_unit": "1/m"}, extras={key: arr}),
                           tmp_path / f"out_{name}")
    for name in ("inv_nan", "depth_nan"):
        d = scored[name]["depth_details"]
        assert d["skipped"] == {"nonfinite_prediction_30m": 1} and d["per_threshold"]["30"]["n_frames"] == 15
        assert d["n_capped_pixels"] == 0
    assert scored["inv_nan"]["depth"]["30"] == pytest.approx(scored["depth_nan"]["depth"]["30"], rel=1e-5)
    for name in ("inv_zero", "depth_inf"):
        d = scored[name]["depth_details"]
        assert d["skipped"] == {} and d["per_threshold"]["30"]["n_frames"] == 16 and d["n_capped_pixels"] > 0
    assert scored["inv_zero"]["depth"]["30"] == pytest.approx(scored["depth_inf"]["depth"]["30"], rel=1e-5)


def test_a_gt_flow_that_holds_no_real_numbers_is_an_evaluation_error(seq, tmp_path, monkeypatch):
    """A complex flow_dist in the GT file was scored without its imaginary part (only numpy's ComplexWarning); one
    frame of it complex, a bare MvsecGTError mid-run (a traceback of the command line): both an EvaluationError
    naming the file and key."""
    import h5py

    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    with h5py.File(seq["gt"], "r+") as f:
        flow = f["davis/left/flow_dist"][...]
        del f["davis/left/flow_dist"]
        f["davis/left/flow_dist"] = flow + 1e-3j
    with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/flow_dist must hold real numbers, got "
                                              r"complex128 values \(complex"):
        run(seq, pred, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with h5py.File(seq["gt"], "r+") as f:
        del f["davis/left/flow_dist"]
        f["davis/left/flow_dist"] = flow
    # one frame met by a window complex (the first is real): a bare MvsecGTError mid-run before
    frame = MvsecGT._frame
    with monkeypatch.context() as m:
        m.setattr(MvsecGT, "_frame", lambda self, key, i: frame(self, key, i) + (1e-3j if i == 5 else 0))
        with pytest.raises(EvaluationError, match=r"seq_gt\.hdf5: davis/left/flow_dist must hold real numbers"):
            run(seq, pred, tmp_path / "out2")
    assert not (tmp_path / "out2" / "metrics.json").exists()


@pytest.mark.parametrize("name", ["resume", "progress", "check_names", "overwrite"])
def test_bool_settings_of_evaluate_flow_must_be_bools(seq, tmp_path, name):
    """A truthy string was taken as True: overwrite="no" replaced an earlier evaluation of other inputs,
    resume="no" resumed one; refused before any file is read or written."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    for bad in ("no", "False", 1, None):
        with pytest.raises(EvaluationError, match=rf"^{name} must be True or False, got {bad!r}"):
            run(seq, pred, tmp_path / "out", **{name: bad})
    assert not (tmp_path / "out").exists()


def test_figures_and_time_tol_s_must_be_numbers_of_their_kind(seq, tmp_path):
    """figures="3" failed only after every window was scored (a bare TypeError), 2.5 in numpy's linspace and True
    drew one figure; time_tol_s="1e-6" was a bare TypeError of the frame matching, NaN or a negative one refused
    every window as starting at no frame time. All refused before any file is read."""
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    for kw, message in ((dict(figures="3"), r"figures must be an integer, got '3' \(str\)"),
                        (dict(figures=2.5), r"figures must be an integer, got 2\.5"),
                        (dict(figures=True), r"figures must be an integer, got True"),
                        (dict(figures=-1), r"figures must be >= 0, got -1"),
                        (dict(time_tol_s="1e-6"), r"time_tol_s must be a real number, got '1e-6'"),
                        (dict(time_tol_s=float("nan")), r"time_tol_s must be a finite number of seconds >= 0, got nan"),
                        (dict(time_tol_s=-1e-6), r"time_tol_s must be a finite number of seconds >= 0")):
        with pytest.raises(EvaluationError, match=rf"^{message}"):
            run(seq, pred, tmp_path / "out", **kw)
    assert not (tmp_path / "out").exists()
    m = run(seq, pred, tmp_path / "out", figures=np.int64(1), time_tol_s=np.float32(1e-5))
    assert len([f for f in m["figures"] if "window_" in f]) == 1


def test_match_frame_windows_refuses_complex_times_and_a_tolerance_that_is_no_number():
    """Complex window times were float()'s bare TypeError (complex frame times lost their imaginary part), a string
    tolerance numpy's bare UFuncTypeError."""
    for kw, message in ((dict(frame_ts=[0.0 + 1j, 1.0]), r"frame_ts must hold real numbers, got complex128"),
                        (dict(t0_s=[0.0 + 1j]), r"t0_s must hold real numbers, got complex128"),
                        (dict(t1_s=[True]), r"t1_s must hold real numbers, got bool"),
                        (dict(tol_s="1e-6"), r"tol_s must be a real number, got '1e-6'")):
        args = {"frame_ts": [0.0, 1.0], "t0_s": [0.0], "t1_s": [1.0], "dt": 1, **kw}
        with pytest.raises(EvaluationError, match=rf"^{message}"):
            match_frame_windows(**args)
    frames, problems = match_frame_windows([0, 1], [0], [1], 1)
    assert frames.tolist() == [0] and problems == []


def test_the_median_scale_of_a_relative_depth_is_taken_over_gt_below_the_largest_threshold(seq, tmp_path):
    """A relative depth's per-window scale is the median GT / prediction over the event pixels with GT under 30 m
    (the pixels it is scored on): GT beyond the range (50 m on three quarters of the frame here) does not set it.
    A constant prediction against the 5 m quarter is then exact there; scaled by all pixels' median it was 50 m,
    capped at 30, 25 m off (a dropped '< 30 m' passed every test, whose GT was 5 m everywhere)."""
    import h5py

    with h5py.File(seq["gt"], "r+") as f:
        f["davis/left/depth_image_rect"][:, :, W // 4:] = 50.0
    k = 16
    p = make_pred(tmp_path / "rel.h5", seq["data"], 1, lambda k, t0, t1: V,
                  attrs={"method": "toy", "inverse_depth_unit": RELATIVE_INVERSE_DEPTH_UNIT},
                  extras={"inverse_depth": np.full((k, H, W), 0.25, np.float32)})
    m = run(seq, p, tmp_path / "out")
    assert m["depth_scale_aligned"] == {"10": 0.0, "20": 0.0, "30": 0.0}
    assert m["depth_details"]["n_capped_pixels"] == 0


def test_match_frame_windows_tolerance_is_its_own():
    """A window whose start is off a frame time by more than ``tol_s`` (1 us by default) starts at no frame time; one
    within it matches (a tolerance ten times as loose passed every test)."""
    ts = np.array([0.0, 1.0, 2.0])
    frames, problems = match_frame_windows(ts, [1.0 - 5e-6, 1.0 + 5e-7, 1.0 - 5e-7], [2.0, 2.0, 2.0], 1)
    assert frames.tolist() == [-1, 1, 1]
    assert len(problems) == 1 and "window 0" in problems[0] and "starts at no grayscale frame time" in problems[0]
    frames, problems = match_frame_windows(ts, [1.0 - 5e-6], [2.0], 1, tol_s=1e-5)
    assert frames.tolist() == [1] and problems == []


def test_depth_and_egomotion_are_scored_only_inside_the_evaluated_section(seq, tmp_path, monkeypatch):
    """As the flow, a result's depth and egomotion are scored on the windows inside the evaluated section only: here
    the windows outside it hold a depth 4 m off and the opposite rotation, and leave the figures as they are (with
    the section's filter dropped they entered both means: no test had a section and a depth or a motion)."""
    monkeypatch.setitem(ev_mod.EVALUATED_SECTIONS, "seq", EvaluatedSection("seq", "gt_frames", 2, 6))
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    lo, hi = seq["gt_ts"][2], seq["gt_ts"][6]
    inside = np.array([lo <= t0 and t1 <= hi for t0, t1, *_ in windows])
    assert 0 < inside.sum() < len(windows)
    w, v = body_velocities(windows)
    depth = np.where(inside[:, None, None], 5.5, 9.0) * np.ones((len(windows), H, W))
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"depth_m": depth.astype(np.float32), "linear_velocity": v,
                             "angular_velocity_rad_per_s": np.where(inside[:, None], w, -w)})
    m = run(seq, pred, tmp_path / "out")
    assert m["depth"] == {"10": pytest.approx(0.5), "20": pytest.approx(0.5), "30": pytest.approx(0.5)}
    assert m["depth_details"]["per_threshold"]["10"]["n_frames"] == inside.sum()
    assert m["egomotion"]["n_windows"] == inside.sum() and m["egomotion"]["arre_rad"] < 1e-6
    # the windows whose depth alone is scored (no_motion_depth) likewise: the one that starts inside the section and
    # ends past it is not
    assert any(lo <= t0 < hi < t1 for t0, t1, *_ in windows)
    still = make_pred(tmp_path / "s.h5", seq["data"], 1, lambda k, t0, t1: V, status=["no_motion_depth"] * len(windows),
                      extras={"depth_m": depth.astype(np.float32)})
    m = run(seq, still, tmp_path / "still")
    assert m["depth_details"]["n_depth_only_windows"] == inside.sum()
    assert m["depth"] == {"10": pytest.approx(0.5), "20": pytest.approx(0.5), "30": pytest.approx(0.5)}
