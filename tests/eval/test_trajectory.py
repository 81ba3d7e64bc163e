"""eval.trajectory: chaining window poses reproduces the GT trajectory from GT velocities (metric, and GT
scale from a wrongly scaled translation), restarts after a flagged window, steps without translation over
a window without motion (turning by its rotation, a gyro's), and the comparison figure (GT, classical,
network) is written."""

from __future__ import annotations

import numpy as np
import pytest

from cmax.mvsec import MvsecData
from cmax.result_file import ResultWriter, WindowRecord, read_result
from cmax.se3 import pose_to_twist
from eval.metrics import pose_at, relative_pose
from eval.mvsec_gt import MvsecGT
from eval.trajectory import compare_trajectories, trajectory_from_result
from tests.learned._egodepth_data import small_stereo_sequence

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"))


def _gt_result(seq, path, v_scale=1.0, flag=(), w_noise=0.0, keys=("angular_velocity_rad_per_s", "linear_velocity"),
               flag_status="error: test", attrs=None, override=None, dt=1):
    with MvsecData(seq["data"], "left") as d:
        windows, size = d.frame_windows(dt), d.sensor_size
    gt = MvsecGT(seq["gt"])
    pts, poses = gt.pose_ts, gt.poses()
    rng = np.random.default_rng(0)
    specs = {k: ((3,), np.float64) for k in keys}
    with ResultWriter(path, len(windows), size, {"method": "test", **(attrs or {})}, specs) as w:
        for k, (t0, t1, e0, e1) in enumerate(windows):
            rel = relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))
            w_k, v_k = pose_to_twist(rel[:3, :3], rel[:3, 3], t1 - t0)  # the GT as constant body velocities
            extras = {"angular_velocity_rad_per_s": w_k + w_noise * rng.normal(size=3),
                      "linear_velocity": v_scale * v_k}
            if override and k in override:  # (w, v) of that window as written
                extras = {"angular_velocity_rad_per_s": override[k][0], "linear_velocity": override[k][1]}
            w.write(k, WindowRecord(t0, t1, np.zeros((2, *size), np.float32), np.nan, np.nan, 0.0, 0, e1 - e0,
                                    flag_status if k in flag else "ok", e0, e1,
                                    {key: extras[key] for key in keys}))
    return path


def test_gt_velocities_give_the_gt_trajectory(seq, tmp_path):
    gt_xyz, est_xyz, ts = trajectory_from_result(_gt_result(seq, tmp_path / "a.h5"), seq["gt"], "metric")
    assert gt_xyz.shape[0] >= 8 and np.ptp(gt_xyz[:, 0]) > 1.0  # the car drives
    np.testing.assert_allclose(est_xyz, gt_xyz, atol=1e-9)
    scaled = _gt_result(seq, tmp_path / "b.h5", v_scale=3.0)
    _, metric, _ = trajectory_from_result(scaled, seq["gt"], "metric")
    assert np.abs(metric - gt_xyz).max() > 1.0
    _, gt_scaled, _ = trajectory_from_result(scaled, seq["gt"], "gt")
    np.testing.assert_allclose(gt_scaled, gt_xyz, atol=1e-9)
    # a flagged window breaks the chain: it restarts from the GT pose
    g2, e2, t2 = trajectory_from_result(_gt_result(seq, tmp_path / "c.h5", v_scale=2.0, flag=(3,)), seq["gt"])
    assert len(t2) == len(ts)  # windows 0-2, then a restart point, then 4..
    restart = np.flatnonzero(np.isclose(t2, ts[4]))[0]
    np.testing.assert_allclose(e2[restart], g2[restart], atol=1e-12)
    # a window without motion is the identity step: the chain goes on, without re-anchoring
    for status in ("no_motion", "no_motion_depth"):
        g3, e3, t3 = trajectory_from_result(_gt_result(seq, tmp_path / f"{status}.h5", flag=(3,), flag_status=status),
                                            seq["gt"])
        np.testing.assert_allclose(t3, ts)  # the same points: no restart point is added
        k3 = np.flatnonzero(np.isclose(t3, ts[4]))[0]  # the end of window 3: where window 2 ended
        np.testing.assert_allclose(e3[k3], e3[k3 - 1], atol=1e-12)
        assert np.abs(e3[k3] - g3[k3]).max() > 1e-3  # the GT moved in window 3, the estimate did not
    with pytest.raises(ValueError, match=r"d.h5: linear_velocity: missing key"):
        trajectory_from_result(_gt_result(seq, tmp_path / "d.h5", keys=("angular_velocity_rad_per_s",)), seq["gt"])
    with pytest.raises(ValueError, match="scale must be one of"):
        trajectory_from_result(tmp_path / "a.h5", seq["gt"], "meters")


def test_a_flagged_window_the_chain_skips_does_not_restart_it(seq, tmp_path):
    """Overlapping windows (dt = 2 frames, step 1): the chain takes windows 0, 2, 4, ... and skips the odd ones. A
    flagged odd window, which the chain skips anyway, restarted the chain from the GT pose at the next window (the
    truth handed to the estimate, its drift lost); a flagged even one breaks it. Against a naive composition of the
    chained windows' SE(3) steps (scipy's matrix exponential of the twists) from the first window's GT pose."""
    from scipy.linalg import expm

    def step(w, v, dt):
        xi = np.zeros((4, 4))
        xi[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        xi[:3, 3] = v
        return expm(dt * xi)

    path = _gt_result(seq, tmp_path / "o.h5", v_scale=2.0, flag=(3,), dt=2)  # (twice the GT speed: a drift)
    res = read_result(path, load_flow=False)
    gt = MvsecGT(seq["gt"])
    pts, poses = gt.pose_ts, gt.poses()
    assert len(res) >= 8
    w, v = res.extras["angular_velocity_rad_per_s"], res.extras["linear_velocity"]
    T = pose_at(pts, poses, res.t0_s[0])
    naive = [T[:3, 3]]
    for k in range(0, len(res), 2):  # windows 0, 2, 4, ...: each starts where the one before ended
        T = T @ step(w[k], v[k], res.t1_s[k] - res.t0_s[k])
        naive.append(T[:3, 3])
    gt_xyz, est_xyz, ts = trajectory_from_result(path, seq["gt"])
    np.testing.assert_allclose(ts, np.append(res.t0_s[0], res.t1_s[0::2]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(est_xyz, naive, rtol=0, atol=1e-9)
    assert np.abs(est_xyz[-1] - gt_xyz[-1]).max() > 0.1  # (the drift shows)
    # a flagged window of the chain breaks it: restarted from the GT pose at the next window that starts a chain
    g2, e2, t2 = trajectory_from_result(_gt_result(seq, tmp_path / "e.h5", v_scale=2.0, flag=(4,), dt=2), seq["gt"])
    restart = int(np.flatnonzero(np.isclose(t2, res.t0_s[5], rtol=0, atol=1e-9))[0])
    assert restart == 3  # (the start, the ends of windows 0 and 2, then window 5's start)
    np.testing.assert_allclose(e2[restart], g2[restart], rtol=0, atol=1e-12)


def test_a_flagged_window_of_no_duration_restarts_the_chain(seq, tmp_path):
    """A flagged window that starts where the chain's last window ended restarts the chain at the next window,
    although that one starts where the chain ended too (a zero_duration window: the ends of the windows around it
    alone gave no gap); the chain does not go on through the flagged window."""
    with MvsecData(seq["data"], "left") as d:
        windows, size = d.frame_windows(1), d.sensor_size
    gt = MvsecGT(seq["gt"])
    pts, poses = gt.pose_ts, gt.poses()
    t_cut = windows[2][0]  # (a window [t_cut, t_cut] between windows 1 and 2)
    spans = [(t0, t1, "ok") for t0, t1, _, _ in windows[:2]] + [(t_cut, t_cut, "zero_duration")] + [
        (t0, t1, "ok") for t0, t1, _, _ in windows[2:]]
    path = tmp_path / "z.h5"
    specs = {k: ((3,), np.float64) for k in ("angular_velocity_rad_per_s", "linear_velocity")}
    with ResultWriter(path, len(spans), size, {"method": "test"}, specs) as w:
        for k, (t0, t1, status) in enumerate(spans):
            w_k = v_k = np.zeros(3)
            if status == "ok":  # (twice the GT speed: the estimate drifts from the GT)
                rel = relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))
                w_k, v_k = pose_to_twist(rel[:3, :3], rel[:3, 3], t1 - t0)
                v_k = 2.0 * v_k
            w.write(k, WindowRecord(t0, t1, np.zeros((2, *size), np.float32), np.nan, np.nan, 0.0, 0, 0, status, -1,
                                    -1, {"angular_velocity_rad_per_s": w_k, "linear_velocity": v_k}))
    gt_xyz, est_xyz, ts = trajectory_from_result(path, seq["gt"])
    # the start, the ends of windows 0 and 1, then the restart at t_cut and the ends of the windows after it
    np.testing.assert_allclose(ts, [windows[0][0], windows[0][1], windows[1][1], t_cut]
                               + [t1 for _, t1, _, _ in windows[2:]], rtol=0, atol=1e-9)
    assert np.abs(est_xyz[2] - gt_xyz[2]).max() > 1e-3  # (the drift before the restart)
    np.testing.assert_allclose(est_xyz[3], gt_xyz[3], rtol=0, atol=1e-12)  # restarted from the GT pose


def test_the_comparison_figure_draws_the_gt_of_the_longest_chain(tmp_path, monkeypatch):
    """save_trajectories_figure's GT curve (and times) are the longest chain's, whichever result gave it."""
    import eval.trajectory as trajectory

    drawn = {}

    def capture(path, gt_xyz, estimates, t_gt_s=None, title=None):
        drawn.update(gt=gt_xyz, t=t_gt_s, labels=list(estimates))
        return path

    monkeypatch.setattr(trajectory, "save_trajectory_comparison_figure", capture)
    short = (np.zeros((2, 3)), np.ones((2, 3)), np.array([0.0, 1.0]))
    long = (np.full((4, 3), 5.0), np.ones((4, 3)), np.arange(4.0))
    for order in (("short", "long"), ("long", "short")):
        chains = {name: {"short": short, "long": long}[name] for name in order}
        trajectory.save_trajectories_figure(tmp_path / "t.png", chains)
        assert drawn["gt"] is long[0] and drawn["t"] is long[2] and drawn["labels"] == list(order)


def test_a_still_window_keeps_its_rotation(seq, tmp_path):
    """A ``no_motion`` window of a gyro-aided solve holds the gyro's angular velocity (its linear one zero):
    the chain turns by it there and goes on from the turned pose, without moving."""
    from cmax.se3 import twist_to_pose

    gt = MvsecGT(seq["gt"])
    pts, poses = gt.pose_ts, gt.poses()
    _, _, ts = trajectory_from_result(_gt_result(seq, tmp_path / "a.h5"), seq["gt"])
    t0, t1 = ts[3], ts[4]  # window 3
    w3 = np.array([0.0, 2.0, 0.0])  # rad/s about the camera's y (a turn to the side)
    for status in ("no_motion", "no_motion_depth"):
        path = _gt_result(seq, tmp_path / f"w_{status}.h5", flag=(3,), flag_status=status,
                          override={3: (w3, np.zeros(3))})
        g, e, t = trajectory_from_result(path, seq["gt"])
        np.testing.assert_allclose(t, ts)
        k3 = np.flatnonzero(np.isclose(t, t1))[0]
        np.testing.assert_allclose(e[k3], e[k3 - 1], atol=1e-12)  # no translation in window 3
        # after it: the GT's relative poses from the pose turned by w3 at the end of window 2
        T = pose_at(pts, poses, t0).copy()
        step = np.eye(4)
        step[:3, :3] = twist_to_pose(w3, np.zeros(3), t1 - t0)[0]
        T = T @ step
        T1 = pose_at(pts, poses, t1)
        for j in range(k3 + 1, len(t)):
            expected = T @ relative_pose(T1, pose_at(pts, poses, t[j]))
            np.testing.assert_allclose(e[j], expected[:3, 3], atol=1e-9)
        # the turn shows: the same window without a rotation gives another path after it
        _, e0, _ = trajectory_from_result(_gt_result(seq, tmp_path / f"z_{status}.h5", flag=(3,), flag_status=status,
                                                     override={3: (np.zeros(3), np.zeros(3))}), seq["gt"])
        assert np.abs(e[-1] - e0[-1]).max() > 1e-2


def test_comparison_figure_is_written(seq, tmp_path):
    classical = _gt_result(seq, tmp_path / "classical.h5", v_scale=0.5, w_noise=0.05)
    network = _gt_result(seq, tmp_path / "network.h5", v_scale=1.2, w_noise=0.02)
    out = compare_trajectories(seq["gt"], {"classical (GT scale)": (classical, "gt"), "network": network},
                               tmp_path / "fig" / "trajectory.png", title="test")
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 10_000
    assert sorted(p.name for p in out.parent.iterdir()) == ["trajectory.png"]  # no temporary left


def test_cli_trajectory(seq, tmp_path, capsys):
    from scripts.cli import main

    exact = _gt_result(seq, tmp_path / "exact.h5")
    double = _gt_result(seq, tmp_path / "double.h5", v_scale=2.0)
    out = tmp_path / "t.png"
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", f"exact={exact}", f"scaled={double}:gt",
                 str(double), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.read_bytes()[:8] == PNG
    assert "exact: " in text and "end point 0.000 m from the GT" in text
    lines = {line.split(":")[1].strip(): line for line in text.splitlines() if " poses, " in line}
    assert "end point 0.000 m" in lines["scaled"]  # GT scale undoes the doubled speed
    assert "end point 0.000 m" not in lines["double"]  # labelled by the file name, metric: twice too far
    for bad, why in ((["x=" + str(tmp_path / "none.h5")], "no such file"), ([f"a={exact}", f"a={double}"], "twice"),
                     (["=" + str(exact)], "expected LABEL=RESULT.h5")):
        assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", *bad, "--out", str(out)]) != 0
        assert why in capsys.readouterr().err
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", str(exact), "--out", str(tmp_path / "t.txt")]) == 2
    assert "--out must name a .png file" in capsys.readouterr().err
    # a result solved on another sequence than the GT's is refused, as cmax evaluate refuses it
    other = _gt_result(seq, tmp_path / "other.h5", attrs={"source_file": "/x/outdoor_day2_data.hdf5"})
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the files name different sequences" in err and "'outdoor_day2'" in err and "--no-name-check" in err
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", str(other), "--out", str(out),
                 "--no-name-check"]) == 0
    same = _gt_result(seq, tmp_path / "same.h5", attrs={"source_file": str(seq["data"])})
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", str(same), "--out", str(out)]) == 0


def test_cli_trajectory_bare_path_with_an_equals_sign(seq, tmp_path, capsys):
    """A bare --pred path with '=' in a folder name (runs/lr=1e-3/r.h5) is that file, labelled by its name; it was
    split at the '=' into the label 'runs/lr' and a file '1e-3/r.h5' that does not exist."""
    from scripts.cli import main

    (tmp_path / "lr=1e-3").mkdir()
    exact = _gt_result(seq, tmp_path / "lr=1e-3" / "exact.h5")
    out = tmp_path / "t.png"
    for spec in (str(exact), f"{exact}:gt"):
        assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", spec, "--out", str(out)]) == 0
        assert "cmax trajectory: exact: " in capsys.readouterr().out
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", f"net={exact}:gt", "--out", str(out)]) == 0
    assert "cmax trajectory: net: " in capsys.readouterr().out
    # --pred given twice: both (the second one replaced the first)
    assert main(["trajectory", "--gt", str(seq["gt"]), "--pred", f"a={exact}", "--pred", f"b={exact}", "--out",
                 str(out)]) == 0
    said = capsys.readouterr().out
    assert "cmax trajectory: a: " in said and "cmax trajectory: b: " in said


@pytest.mark.parametrize("key", ["angular_velocity_rad_per_s", "linear_velocity"])
def test_velocities_of_another_shape_name_the_file_and_key(tmp_path, key):
    """(K, 2) velocities: the file, the key and the shapes are named (the message was se3's "w must have shape
    (..., 3), got (2,)", naming neither)."""
    from tests.eval.test_evaluate import make_pred, make_sequence

    small = make_sequence(tmp_path)
    extras = {"angular_velocity_rad_per_s": np.zeros((16, 3)), "linear_velocity": np.ones((16, 3))}
    extras[key] = np.zeros((16, 2))
    pred = make_pred(tmp_path / "p.h5", small["data"], 1, lambda k, t0, t1: np.zeros(2), extras=extras)
    with pytest.raises(ValueError, match=rf"p\.h5: {key} has shape \(16, 2\), expected \(16, 3\)"):
        trajectory_from_result(pred, small["gt"])


def test_velocities_that_hold_no_numbers_name_the_file_and_key(tmp_path):
    """(K, 3) velocities of strings: the file, the key and the dtype are named (numpy's "could not convert string to
    float" named neither)."""
    import h5py

    from tests.eval.test_evaluate import make_pred, make_sequence

    small = make_sequence(tmp_path)
    extras = {"angular_velocity_rad_per_s": np.zeros((16, 3)), "linear_velocity": np.ones((16, 3))}
    pred = make_pred(tmp_path / "p.h5", small["data"], 1, lambda k, t0, t1: np.zeros(2), extras=extras)
    with h5py.File(pred, "r+") as f:
        del f["linear_velocity"]
        f["linear_velocity"] = np.full((16, 3), b"x")
    with pytest.raises(ValueError, match=r"p\.h5: linear_velocity must hold numbers, got \|S1"):
        trajectory_from_result(pred, small["gt"])


def _exact_velocities(tmp_path):
    """(a small simulated sequence's paths, a result of its dt = 1 windows holding the GT's body velocities)."""
    from tests.eval.test_evaluate import body_velocities, make_pred, make_sequence

    small = make_sequence(tmp_path)
    with MvsecData(small["data"]) as d:
        w, v = body_velocities(d.frame_windows(1))
    pred = make_pred(tmp_path / "p.h5", small["data"], 1, lambda k, t0, t1: np.zeros(2),
                     extras={"angular_velocity_rad_per_s": w, "linear_velocity": v})
    return small, pred


def test_a_nan_gt_pose_restarts_the_chain_and_unsorted_pose_times_are_named(tmp_path):
    """A NaN GT pose: the windows interpolated from it are left out and the chain restarts after them (as after a
    flagged window); pose times that do not increase: an error naming the GT file (it named neither)."""
    import h5py

    small, pred = _exact_velocities(tmp_path)
    full = trajectory_from_result(pred, small["gt"])
    with h5py.File(small["gt"], "r+") as f:
        f["davis/left/pose"][3] = np.nan
    gt_xyz, est_xyz, ts = trajectory_from_result(pred, small["gt"])
    assert 0 < ts.size < full[2].size and np.all(np.isfinite(est_xyz))
    np.testing.assert_allclose(est_xyz, gt_xyz, atol=1e-9)  # the GT velocities, restarted from the GT pose
    with h5py.File(small["gt"], "r+") as f:
        f["davis/left/pose_ts"][3] = f["davis/left/pose_ts"][2]
    with pytest.raises(ValueError, match=r"seq_gt\.hdf5: davis/left/pose_ts is not strictly increasing"):
        trajectory_from_result(pred, small["gt"])


def test_a_gt_without_two_poses_is_named(tmp_path):
    """A GT pose key holding no pose (or one): an error naming the file and key (an IndexError traceback)."""
    import h5py

    small, pred = _exact_velocities(tmp_path)
    with h5py.File(small["gt"], "r+") as f:
        for key, empty in (("pose", np.zeros((0, 4, 4))), ("pose_ts", np.zeros(0))):
            del f[f"davis/left/{key}"]
            f[f"davis/left/{key}"] = empty
    with pytest.raises(ValueError, match=r"seq_gt\.hdf5: davis/left/pose holds 0 poses"):
        trajectory_from_result(pred, small["gt"])


def test_a_gt_pose_whose_rotation_is_no_rotation_is_named(tmp_path, capsys):
    """A scaled GT rotation (slerp projected it, silently) is an error naming the GT file, key and pose, in Python
    and as `cmax trajectory`'s one-line error."""
    import h5py

    from scripts.cli import main
    small, pred = _exact_velocities(tmp_path)
    with h5py.File(small["gt"], "r+") as f:
        f["davis/left/pose"][5, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"seq_gt\.hdf5: davis/left/pose: .* davis/left/pose\[5\] has max"):
        trajectory_from_result(pred, small["gt"])
    out = tmp_path / "t.png"
    assert main(["trajectory", "--gt", str(small["gt"]), "--pred", str(pred), "--out", str(out)]) == 2
    assert "davis/left/pose[5]" in capsys.readouterr().err and not out.exists()


def test_check_names_must_be_a_bool(tmp_path):
    """check_names="no" checked the names (and "" did not): any non-bool is refused before the files are read."""
    for bad in ("no", "", 0, None):
        with pytest.raises(ValueError, match=r"^check_names must be True or False, got "):
            trajectory_from_result(tmp_path / "missing.h5", tmp_path / "missing_gt.hdf5", check_names=bad)


def test_a_monocular_result_chained_as_metric_is_warned_of(seq, tmp_path):
    """A monocular result's linear_velocity is a unit vector: chained without the GT scale its trajectory takes
    steps of 1 m per second of window, silently; it is warned of, and not with the GT scale."""
    import warnings

    unit = {"linear_velocity_unit": "unit vector (direction only; monocular scale |v| = 1)"}
    mono = _gt_result(seq, tmp_path / "mono.h5", attrs=unit)
    with pytest.warns(UserWarning, match=r"mono\.h5: linear_velocity is a monocular direction without a scale .*"
                                         r"--pred LABEL=FILE:gt"):
        trajectory_from_result(mono, seq["gt"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trajectory_from_result(mono, seq["gt"], scale="gt")
        trajectory_from_result(_gt_result(seq, tmp_path / "metric.h5", attrs={"linear_velocity_unit": "m/s"}),
                               seq["gt"])


def test_a_result_of_the_right_camera_is_refused(seq, tmp_path):
    """The GT trajectory is davis/left/pose, the left camera's: a right camera's velocities (its own frame, a
    baseline away) were chained against it without a word; refused, as cmax evaluate refuses a camera other than
    the one it scores, and a left camera's result is chained as before."""
    right = _gt_result(seq, tmp_path / "right.h5", attrs={"camera": "right"})
    with pytest.raises(ValueError, match=r"right\.h5: solved on the right camera .* the left camera's "
                                         r"\(davis/left/pose\)"):
        trajectory_from_result(right, seq["gt"])
    gt_xyz, est_xyz, _ = trajectory_from_result(_gt_result(seq, tmp_path / "left.h5", attrs={"camera": "left"}),
                                                seq["gt"])
    assert est_xyz.shape == gt_xyz.shape and est_xyz.shape[0] > 1
