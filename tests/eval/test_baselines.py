"""The constant-depth / zero-rotation / mean-translation baseline (eval.baselines, cmax baseline)."""

import dataclasses
import json
import re

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.motion_models import rigid_flow_dense
from cmax.result_file import SolveResult, read_result, write_result
from eval.baselines import egodepth_baseline, load_training_statistics, training_statistics
from eval.mvsec_gt import MvsecGT, MvsecGTError, write_mvsec_gt
from scripts.cli import main
from tests._h5reads import recorded_reads

H, W = 12, 16
CAM = PinholeCamera(20.0, 20.0, 7.5, 5.5, (H, W))


def _gt(path, speed, depth, rng):
    ts = np.linspace(0.0, 1.0, 11)
    poses = np.tile(np.eye(4), (ts.size, 1, 1))
    poses[:, 2, 3] = speed * ts  # forward along the camera's z, no rotation
    poses[:, 0, 3] = 0.1 * speed * ts
    d = np.full((3, H, W), depth, np.float64) + rng.normal(0, 0.01, (3, H, W))
    d[0, 0, :4] = np.nan  # missing GT is skipped
    d[1, 1, :2] = 0.0
    return write_mvsec_gt(path, depth_image_rect=d, depth_image_rect_ts=np.array([0.0, 0.5, 1.0]), pose=poses,
                          pose_ts=ts, flow_dist=np.zeros((2, 2, H, W)), flow_dist_ts=np.array([0.0, 1.0]))


def _like(k=3):
    return SolveResult(t0_s=np.arange(k) * 0.1, t1_s=np.arange(k) * 0.1 + 0.1,
                       flow_px_per_s=np.ones((k, 2, H, W), np.float32), loss_before=np.ones(k),
                       loss_after=np.ones(k), seconds=np.ones(k), iterations=np.ones(k, np.int64),
                       num_events=np.full(k, 100), status=("ok", "too_few_events", "ok")[:k], sensor_size=(H, W),
                       event_i0=np.arange(k), event_i1=np.arange(k) + 1, attrs={"method": "net", "dt_frames": 1})


def test_statistics_and_baseline(tmp_path):
    rng = np.random.default_rng(0)
    a = _gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, rng)
    b = _gt(tmp_path / "b_gt.hdf5", 4.0, 8.0, rng)
    stats = training_statistics([a, b])
    # pixels: a and b have the same count of valid pixels, so the mean is their average
    assert stats.mean_depth_m == pytest.approx(6.0, abs=0.01)
    np.testing.assert_allclose(stats.mean_velocity_m_per_s, [0.3, 0.0, 3.0], atol=1e-9)
    assert stats.n_pose_pairs == 20 and stats.n_depth_pixels == 2 * (3 * H * W - 6)
    base = egodepth_baseline(_like(), stats, CAM)
    ok = base.ok
    assert list(base.status) == ["ok", "too_few_events", "ok"]
    np.testing.assert_array_equal(base.extras["angular_velocity_rad_per_s"][ok], 0.0)
    np.testing.assert_allclose(base.extras["linear_velocity"][ok], [[0.3, 0.0, 3.0]] * 2, atol=1e-9)
    np.testing.assert_allclose(base.extras["depth_m"][ok], stats.mean_depth_m, rtol=1e-6)
    assert np.all(np.isnan(base.extras["depth_m"][~ok])) and np.all(base.flow_px_per_s[~ok] == 0)
    expected = rigid_flow_dense(CAM, np.zeros(3), stats.mean_velocity_m_per_s, 1.0 / stats.mean_depth_m)
    np.testing.assert_allclose(base.flow_px_per_s[0], expected, rtol=1e-5, atol=1e-6)
    assert base.attrs["baseline_of"] == "net" and base.attrs["linear_velocity_unit"] == "m/s"
    # like's window settings are kept, the units of its arrays that the baseline does not have are not
    mono = dataclasses.replace(_like(), attrs={"method": "egomotion", "dt_frames": 1, "inverse_depth_unit": "relative",
                                               "relative_inverse_depth_unit": "relative"})
    attrs = egodepth_baseline(mono, stats, CAM).attrs
    assert attrs["dt_frames"] == 1 and attrs["depth_unit"] == "m"
    assert "inverse_depth_unit" not in attrs and "relative_inverse_depth_unit" not in attrs


def test_a_nan_gt_pose_is_skipped_and_unsorted_pose_times_are_named(tmp_path):
    """A NaN pose leaves its two pairs out of the mean velocity (it raised a bare MetricsError); pose times that
    do not increase are an error naming the file (a zero step made the velocity infinite, and the baseline's
    flow then raised a ValueError)."""
    import h5py

    rng = np.random.default_rng(0)
    a = _gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, rng)
    with h5py.File(a, "r+") as f:
        f["davis/left/pose"][4] = np.nan
    stats = training_statistics([a])
    assert stats.n_pose_pairs == 8
    np.testing.assert_allclose(stats.mean_velocity_m_per_s, [0.2, 0.0, 2.0], atol=1e-9)
    with h5py.File(a, "r+") as f:
        f["davis/left/pose_ts"][4] = f["davis/left/pose_ts"][3]
    with pytest.raises(MvsecGTError, match=r"a_gt\.hdf5: davis/left/pose_ts is not strictly increasing"):
        training_statistics([a])

def test_a_gt_pose_whose_rotation_is_no_rotation_is_named(tmp_path):
    """A scaled GT rotation made every velocity of its pairs wrong, silently: an error naming the file and pose."""
    import h5py

    a = _gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, np.random.default_rng(0))
    with h5py.File(a, "r+") as f:
        f["davis/left/pose"][4, :3, :3] *= 2.0
    with pytest.raises(MvsecGTError, match=r"a_gt\.hdf5: davis/left/pose: .*davis/left/pose\[4\]"):
        training_statistics([a])



def test_statistics_are_camera_frame_pair_means_and_pixel_means_by_hand(tmp_path):
    """The mean velocity is the mean over pose pairs of each step in the earlier camera's frame over its time step, and
    the mean depth is over pixels (not frames). The camera here looks along world +x (yawed 90 deg about y) and
    moves along it, 2 m in 1 s and then 1 m in 2 s: (0, 0, (2 + 0.5) / 2) m/s in its own frame (a world-frame step,
    without the rotation, passed every test: their GT poses did not rotate)."""
    yaw = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # camera z -> world x
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = yaw
    poses[:, 0, 3] = [0.0, 2.0, 3.0]
    d = np.full((2, H, W), np.nan)
    d[0, 3, 4] = 10.0  # one valid pixel in frame 0, H * W at 4 m in frame 1
    d[1] = 4.0
    path = write_mvsec_gt(tmp_path / "rot_gt.hdf5", depth_image_rect=d, depth_image_rect_ts=np.array([0.0, 1.0]),
                          pose=poses, pose_ts=np.array([0.0, 1.0, 3.0]), flow_dist=np.zeros((2, 2, H, W)),
                          flow_dist_ts=np.array([0.0, 1.0]))
    stats = training_statistics([path])
    np.testing.assert_allclose(stats.mean_velocity_m_per_s, [0.0, 0.0, 1.25], atol=1e-12)
    assert stats.n_pose_pairs == 2 and stats.n_depth_pixels == 1 + H * W
    assert stats.mean_depth_m == pytest.approx((10.0 + 4.0 * H * W) / (1 + H * W), rel=1e-12)  # (frames' mean: 7)


def test_missing_gt_is_an_error(tmp_path):
    with pytest.raises(MvsecGTError, match="at least one"):
        training_statistics([])


def test_cli(tmp_path, capsys, monkeypatch):
    rng = np.random.default_rng(1)
    gt = _gt(tmp_path / "a_gt.hdf5", 2.0, 5.0, rng)
    like = write_result(tmp_path / "like.h5", _like())
    calib = tmp_path / "camchain-test.yaml"
    calib.write_text(
        "cam0:\n  resolution: [16, 12]\n  projection_matrix: [[20.0, 0, 7.5, 0], [0, 20.0, 5.5, 0], [0, 0, 1, 0]]\n"
        "  intrinsics: [20.0, 20.0, 7.5, 5.5]\n  distortion_model: equidistant\n"
        "  distortion_coeffs: [0, 0, 0, 0]\n  camera_model: pinhole\n"
        "cam1:\n  resolution: [16, 12]\n  projection_matrix: [[20.0, 0, 7.5, -2.0], [0, 20.0, 5.5, 0], [0, 0, 1, 0]]\n"
        "  intrinsics: [20.0, 20.0, 7.5, 5.5]\n  distortion_model: equidistant\n"
        "  distortion_coeffs: [0, 0, 0, 0]\n  camera_model: pinhole\n"
        "  T_cn_cnm1: [[1, 0, 0, -0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    out = tmp_path / "base.h5"
    rc = main(["baseline", "--like", str(like), "--train-gt", str(gt), "--calib", str(calib), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "depth 5.000 m" in captured.out
    r = read_result(out)
    np.testing.assert_allclose(r.extras["depth_m"][0], 5.0, atol=0.01)
    again = ["baseline", "--like", str(like), "--train-gt", str(gt), "--calib", str(calib), "--out", str(out)]
    assert main(again) == 2 and f"{out} exists; pass --overwrite" in capsys.readouterr().err
    assert main(again + ["--overwrite"]) == 0
    capsys.readouterr()
    np.testing.assert_array_equal(read_result(out).extras["depth_m"], r.extras["depth_m"])
    folder = tmp_path / "folder"
    folder.mkdir()
    assert main(again[:-1] + [str(folder), "--overwrite"]) == 2
    assert f"--out {folder} is a folder" in capsys.readouterr().err
    assert not any(folder.iterdir()) and not list(tmp_path.glob(".folder*"))
    rc = main(["baseline", "--like", str(like), "--train-gt", str(tmp_path / "none_gt.hdf5"), "--calib", str(calib),
               "--out", str(tmp_path / "b2.h5")])
    assert rc == 2 and "none_gt.hdf5" in capsys.readouterr().err
    # an output that is another argument's file is refused before anything is written (the statistics were written
    # over the result just written, which the command then announced)
    for extra in (["--save-stats", str(tmp_path / "same.h5")], ["--overwrite"]):
        out_arg = str(tmp_path / "same.h5") if extra[0] == "--save-stats" else str(gt)
        rc = main(["baseline", "--like", str(like), "--train-gt", str(gt), "--calib", str(calib), "--out", out_arg,
                   *extra])
        assert rc == 2 and "is also the" in capsys.readouterr().err
    assert not (tmp_path / "same.h5").exists()
    with MvsecGT(gt) as kept:  # (--out GT --overwrite wrote the baseline over the training GT)
        assert kept.has("pose")
    # the statistics saved once and reused without the GT files give the same baseline
    stats_path = tmp_path / "stats.json"
    assert main(["baseline", "--like", str(like), "--train-gt", str(gt), "--calib", str(calib), "--out",
                 str(tmp_path / "b3.h5"), "--save-stats", str(stats_path)]) == 0
    assert "statistics ->" in capsys.readouterr().out
    assert main(["baseline", "--like", str(like), "--train-stats", str(stats_path), "--calib", str(calib), "--out",
                 str(tmp_path / "b4.h5")]) == 0
    capsys.readouterr()
    a, b = read_result(tmp_path / "b3.h5"), read_result(tmp_path / "b4.h5")
    np.testing.assert_array_equal(a.flow_px_per_s, b.flow_px_per_s)
    np.testing.assert_array_equal(a.extras["depth_m"], b.extras["depth_m"])
    stats_path.write_text('{"mean_depth_m": 5.0}')
    assert main(["baseline", "--like", str(like), "--train-stats", str(stats_path), "--calib", str(calib), "--out",
                 str(tmp_path / "b5.h5")]) == 2
    assert "mean_velocity_m_per_s: missing key" in capsys.readouterr().err
    # a value of the wrong kind is named (it was a ValueError / TypeError traceback)
    good = {"mean_depth_m": 5.0, "mean_velocity_m_per_s": [0.1, 0.0, 1.0], "n_depth_pixels": 9, "n_pose_pairs": 3}
    for key, bad in (("mean_depth_m", "x"), ("mean_depth_m", None), ("mean_velocity_m_per_s", ["a", 1, 2]),
                     ("n_depth_pixels", "many")):
        stats_path.write_text(json.dumps({**good, key: bad}))
        assert main(["baseline", "--like", str(like), "--train-stats", str(stats_path), "--calib", str(calib),
                     "--out", str(tmp_path / "b5.h5")]) == 2
        assert f"stats.json: {key}: {bad!r} is not " in capsys.readouterr().err
    assert not (tmp_path / "b5.h5").exists()
    assert main(["baseline", "--like", str(like), "--train-stats", str(stats_path), "--calib", str(calib), "--out",
                 str(tmp_path / "b6.h5"), "--save-stats", str(tmp_path / "s2.json")]) == 2
    assert "--save-stats needs --train-gt" in capsys.readouterr().err
    # a result write that fails (a full disk, say) leaves no statistics file either, nor a temporary: the
    # rerun is not refused for a statistics file alone
    import cmax.atomic
    import eval.baselines

    def full_disk(path, *args):
        raise OSError(28, "No space left on device", str(path))

    run = ["baseline", "--like", str(like), "--train-gt", str(gt), "--calib", str(calib), "--out",
           str(tmp_path / "b7.h5"), "--save-stats", str(tmp_path / "s7.json")]
    with monkeypatch.context() as m:
        m.setattr(eval.baselines, "write_egodepth_baseline", full_disk)  # (the file is written window by window)
        assert main(run) != 0
    assert "No space left" in capsys.readouterr().err
    assert not (tmp_path / "s7.json").exists() and not (tmp_path / "b7.h5").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".") and cmax.atomic.host_tag() in p.name]
    assert main(run) == 0
    saved = json.loads((tmp_path / "s7.json").read_text())
    assert saved["train_gt"] == ["a_gt.hdf5"] and saved["mean_depth_m"] == pytest.approx(5.0, abs=0.01)


def test_a_gt_file_given_twice_is_refused(tmp_path):
    """One training file listed twice (or under another name) counted twice in the mean depth and velocity,
    without a word: an error naming the file, and both names."""
    rng = np.random.default_rng(0)
    a = _gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, rng)
    b = _gt(tmp_path / "b_gt.hdf5", 1.0, 2.0, rng)
    assert training_statistics([a, b]).n_pose_pairs == 20
    with pytest.raises(MvsecGTError, match=r"a_gt\.hdf5: given twice: its depth and poses would count twice"):
        training_statistics([a, b, a])
    other = tmp_path / "sub" / ".." / "a_gt.hdf5"
    (tmp_path / "sub").mkdir()
    with pytest.raises(MvsecGTError, match=rf"given twice \(as {a}\)"):
        training_statistics([a, other])


def test_a_count_of_the_statistics_file_that_is_not_a_whole_number_is_named(tmp_path):
    """A count of 2.5 was truncated to 2, the text "9" and a negative count taken, silently (int() of each)."""
    path = tmp_path / "stats.json"
    good = {"mean_depth_m": 5.0, "mean_velocity_m_per_s": [0.1, 0.0, 1.0], "n_depth_pixels": 9, "n_pose_pairs": 3}
    for key in ("n_depth_pixels", "n_pose_pairs"):
        for bad in (2.5, "9", -3, 0, True, None, float("nan")):
            path.write_text(json.dumps({**good, key: bad}))
            with pytest.raises(MvsecGTError, match=rf"stats\.json: {key}: {re.escape(repr(bad))} is not a positive "
                                                   r"whole number \(a count\) \(training statistics\)"):
                load_training_statistics(path)
    # the numbers too: float() took the text "5" and true, np.asarray the texts of a velocity
    for key, bad, what in (("mean_depth_m", "5", "a number"), ("mean_depth_m", True, "a number"),
                           ("mean_velocity_m_per_s", ["1", "2", "3"], "3 numbers"),
                           ("mean_velocity_m_per_s", [True, 0, 1], "3 numbers"),
                           ("mean_velocity_m_per_s", "123", "3 numbers")):
        path.write_text(json.dumps({**good, key: bad}))
        with pytest.raises(MvsecGTError, match=rf"stats\.json: {key}: {re.escape(repr(bad))} is not {what} "):
            load_training_statistics(path)
    path.write_text(json.dumps({**good, "n_pose_pairs": 3.0}))  # (an integral float is a count)
    stats = load_training_statistics(path)
    assert (stats.n_depth_pixels, stats.n_pose_pairs) == (9, 3) and type(stats.n_pose_pairs) is int


def test_the_baseline_of_a_rectified_result_is_scored_in_the_gt_poses_frame(tmp_path):
    """The mean velocity is of the GT poses' frame; the baseline of a ``--rectify`` result (``rectified_events``,
    its calibration named) must not be turned by that calibration's rectification as the result's own velocities
    are (it was: off by MVSEC's 0.94 deg). On a GT of one constant velocity the baseline's trajectory is the GT's."""
    from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, write_camchain
    from eval.trajectory import trajectory_from_result

    rng = np.random.default_rng(0)
    a = _gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, rng)
    yaml = write_camchain(tmp_path / "camchain-indoor.yaml", MVSEC_INDOOR_FLYING_STEREO)
    like = dataclasses.replace(_like(), attrs={"method": "egomotion", "dt_frames": 1, "rectified_events": True,
                                               "calibration_file": str(yaml)})
    base = write_result(tmp_path / "base.h5", egodepth_baseline(like, training_statistics([a]), CAM))
    gt_xyz, est_xyz, _ = trajectory_from_result(base, a, check_names=False)
    np.testing.assert_allclose(est_xyz, gt_xyz, rtol=0, atol=1e-9)


def test_cmax_baseline_is_written_window_by_window_without_reading_the_like_s_maps(tmp_path, monkeypatch):
    """``cmax baseline`` read the --like result whole (its dense flow and extras) and built its own flow and depth
    for every window in memory before writing: 2.5 MB a window at 260 x 346, 5.6 GB peak for 2,169 windows. The
    like's flow and dense maps are not read now and the file is written a window at a time; it is the file
    ``write_result(egodepth_baseline(...))`` writes."""
    import h5py

    from eval.baselines import save_training_statistics

    rng = np.random.default_rng(0)
    stats = training_statistics([_gt(tmp_path / "a_gt.hdf5", 2.0, 4.0, rng)])
    stats_json = save_training_statistics(stats, tmp_path / "stats.json")
    k = 3
    like_mem = dataclasses.replace(_like(k), extras={"inverse_depth": np.full((k, H, W), 0.3, np.float32),
                                                     "angular_velocity_rad_per_s": np.zeros((k, 3))})
    like = write_result(tmp_path / "like.h5", like_mem)
    calib = tmp_path / "calib.txt"
    calib.write_text("20.0 20.0 7.5 5.5\n")
    getitem = h5py.Dataset.__getitem__
    reads = recorded_reads(monkeypatch)
    assert main(["baseline", "--like", str(like), "--train-stats", str(stats_json), "--calib", str(calib),
                 "--out", str(tmp_path / "base.h5")]) == 0
    monkeypatch.setattr(h5py.Dataset, "__getitem__", getitem)
    of_like = {r.name for r in reads if r.file == str(like)}
    assert "/status" in of_like and not of_like & {"/flow_px_per_s", "/inverse_depth"}, of_like
    got = read_result(tmp_path / "base.h5")
    want = read_result(write_result(tmp_path / "ref.h5", egodepth_baseline(like_mem, stats, CAM)))
    assert got.status == want.status and got.attrs == want.attrs and sorted(got.extras) == sorted(want.extras)
    for name in ("t0_s", "t1_s", "flow_px_per_s", "loss_before", "loss_after", "seconds", "iterations", "num_events",
                 "event_i0", "event_i1"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for name, arr in want.extras.items():
        assert got.extras[name].dtype == arr.dtype
        np.testing.assert_array_equal(got.extras[name], arr, err_msg=name)
