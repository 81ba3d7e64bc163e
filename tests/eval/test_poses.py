"""eval.poses: the TUM trajectory format's convention (T_world_cam, Hamilton quaternion scalar last) checked
against quaternions written by hand, and a 6-DoF result's ARRE / ARPE against a reference computed here with
scipy's matrix exponential."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from cmax.result_file import SolveResult, write_result
from eval.evaluate import EvaluationError
from eval.poses import evaluate_poses, read_tum_poses
from tests._h5reads import recorded_reads


def _quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation matrix, by the textbook formula (not scipy's)."""
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return float(x), float(y), float(z), float(w)


def _write_tum(path, ts, poses) -> None:
    path.write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
        " ".join(repr(float(v)) for v in (t, *T[:3, 3], *_quat_xyzw(T[:3, :3]))) + "\n"
        for t, T in zip(ts, poses, strict=True)))


def _twist(w, v) -> np.ndarray:
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    xi[:3, 3] = v
    return xi


def test_tum_poses_read_back_as_the_matrices_written(tmp_path):
    """A 90 deg turn about z written by hand as (0, 0, sin 45, cos 45), scalar last, turns the camera's x axis
    into the world's y, at the position written; random T_world_cam written with the textbook quaternion read
    back to 1e-12."""
    path = tmp_path / "groundtruth.txt"
    s = float(np.sqrt(0.5))
    path.write_text(f"0.0 1 2 3 0 0 {s!r} {s!r}\n1.0 0 0 0 0 0 0 1\n")
    ts, T = read_tum_poses(path)
    np.testing.assert_allclose(T[0, :3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(T[0, :3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1]] * 2)
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (40, 1, 1))
    poses[:, :3, :3] = Rotation.random(40, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(40, 3)) * 5
    _write_tum(path, np.arange(40) * 0.01 + 1000.0, poses)
    ts, T = read_tum_poses(path)
    np.testing.assert_array_equal(ts, np.arange(40) * 0.01 + 1000.0)
    np.testing.assert_allclose(T, poses, rtol=0, atol=1e-12)



def test_a_quaternion_off_unit_length_by_more_than_its_tolerance_is_refused_and_one_within_it_normalised(tmp_path):
    """QUATERNION_NORM_TOL (1e-3): a quaternion of norm 1.002 is refused naming its line (only a norm of 2 was in a
    test: ten times the tolerance passed); one of norm 1.0005 (a text file's rounding) is read as the unit one."""
    from eval.poses import QUATERNION_NORM_TOL

    assert QUATERNION_NORM_TOL == 1e-3
    path = tmp_path / "groundtruth.txt"
    path.write_text("0.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1.002\n")
    with pytest.raises(EvaluationError, match=r"groundtruth\.txt: line 2: the quaternion \(qx qy qz qw\) has norm "
                                              r"1\.002"):
        read_tum_poses(path)
    s = 1.0005 * float(np.sqrt(0.5))
    path.write_text(f"0.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 {s!r} {s!r}\n")
    _, T = read_tum_poses(path)
    np.testing.assert_allclose(T[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_evaluate_poses_scores_a_6dof_result_as_a_reference(tmp_path):
    """A camera moving at a constant body twist, its poses T(t) = T0 expm(t Xi) written as TUM: a result holding
    that twist scores ARRE and ARPE 0; one whose twist is off scores each window's angle of R_pred^T R_gt and of
    the two translations (expm of the twists). A window not ok, and one past the poses, are not scored."""
    w, v = np.array([0.3, -0.2, 0.5]), np.array([1.0, 0.2, -0.4])
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_rotvec([0.4, -1.1, 0.3]).as_matrix()
    T0[:3, 3] = [2.0, -1.0, 0.5]
    ts = 100.0 + 0.05 * np.arange(12)
    poses = np.array([T0 @ expm((t - ts[0]) * _twist(w, v)) for t in ts])
    gt_txt = tmp_path / "groundtruth.txt"
    _write_tum(gt_txt, ts, poses)
    t0, t1 = ts[:-1], ts[1:]
    t0, t1 = np.append(t0, ts[-1]), np.append(t1, ts[-1] + 0.05)  # the last window ends past the poses
    k = t0.size
    rng = np.random.default_rng(2)
    dw, dv = rng.normal(size=(k, 3)) * 0.05, rng.normal(size=(k, 3)) * 0.3
    status = ["ok"] * k
    status[3] = "no_motion"
    for name, ws, vs in (("exact", np.tile(w, (k, 1)), np.tile(v, (k, 1))), ("off", w + dw, v + dv)):
        pred = tmp_path / f"{name}.h5"
        write_result(pred, SolveResult(t0, t1, np.zeros((k, 2, 2, 2), np.float32), np.ones(k), np.full(k, 0.5),
                                       np.zeros(k), np.zeros(k, np.int64), np.full(k, 100, np.int64), tuple(status),
                                       (2, 2), extras={"angular_velocity_rad_per_s": ws, "linear_velocity": vs},
                                       attrs={"method": "egomotion"}))
        m = evaluate_poses(pred, gt_txt)
        scored = [i for i in range(k - 1) if i != 3]
        assert sorted(int(i) for i in m["per_window"]) == scored and m["egomotion"]["n_windows"] == len(scored)
        arre, arpe = [], []
        for i in scored:  # the reference: each window's relative poses by the matrix exponential
            rel_gt = np.linalg.inv(poses[i]) @ poses[i + 1]
            rel_pred = expm((t1[i] - t0[i]) * _twist(ws[i], vs[i]))
            cos_r = (np.trace(rel_pred[:3, :3].T @ rel_gt[:3, :3]) - 1) / 2
            a, b = rel_pred[:3, 3], rel_gt[:3, 3]
            arre.append(np.arccos(np.clip(cos_r, -1, 1)))
            arpe.append(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
            assert m["per_window"][str(i)]["arre_rad"] == pytest.approx(arre[-1], abs=1e-7)
            assert m["per_window"][str(i)]["arpe_deg"] == pytest.approx(arpe[-1], abs=1e-5)
        if name == "exact":
            assert m["egomotion"]["arre_rad"] < 1e-7 and m["egomotion"]["arpe_deg"] < 1e-5, m["egomotion"]
        else:
            assert min(arre) > 1e-3 and min(arpe) > 0.5
            assert m["egomotion"]["arre_rad"] == pytest.approx(np.mean(arre), abs=1e-9)
            assert m["egomotion"]["arpe_deg"] == pytest.approx(np.mean(arpe), abs=1e-7)


def _rotation_result(path, t0, t1) -> None:
    k = len(t0)
    write_result(path, SolveResult(np.asarray(t0), np.asarray(t1), np.zeros((k, 2, 2, 2), np.float32), np.ones(k),
                                   np.full(k, 0.5), np.zeros(k), np.zeros(k, np.int64), np.full(k, 100, np.int64),
                                   ("ok",) * k, (2, 2), extras={"angular_velocity_rad_per_s": np.zeros((k, 3))},
                                   attrs={"method": "rotation"}))


def test_poses_on_another_clock_are_quoted_as_numbers(tmp_path):
    """The poses' span is written as numbers ("its poses span np.float64(20.0) to np.float64(21.0) s" before)."""
    pred, gt = tmp_path / "pred.h5", tmp_path / "groundtruth.txt"
    _rotation_result(pred, [10.0, 10.1], [10.1, 10.2])
    _write_tum(gt, np.array([20.0, 21.0]), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(EvaluationError) as info:
        evaluate_poses(pred, gt)
    assert str(info.value) == (f"{gt}: its poses span 20.0 to 21.0 s, and none of the 2 ok windows of {pred} (10.0 "
                               "to 10.2 s) lies inside: the two are on different clocks")


def test_poses_inside_the_windows_are_not_another_clock(tmp_path):
    """Poses on the windows' clock that cover none of them wholly (a trajectory shorter than a window) are said
    to be so, not "on different clocks" (which poses that miss every window are)."""
    pred, gt = tmp_path / "pred.h5", tmp_path / "groundtruth.txt"
    _rotation_result(pred, [10.0, 10.1, 10.2], [10.1, 10.2, 10.3])
    for times, n in (([10.12, 10.15], 1), ([10.05, 10.15], 2)):
        _write_tum(gt, np.array(times), np.tile(np.eye(4), (2, 1, 1)))
        with pytest.raises(EvaluationError) as info:
            evaluate_poses(pred, gt)
        assert str(info.value) == (f"{gt}: its poses span {times[0]!r} to {times[1]!r} s, and none of the 3 ok "
                                   f"windows of {pred} (10.0 to 10.3 s) lies inside: {n} of them reach into the "
                                   "poses' span, but a window is scored only where the poses cover it from its "
                                   "start to its end")


_W_RECT, _V_RECT = np.array([0.3, -0.2, 0.5]), np.array([0.2, 0.1, 1.0])


def _rectified_case(tmp_path):
    """(R of MVSEC indoor_flying's left camera, pose times, camera-frame TUM poses of a constant twist (written to
    ``groundtruth.txt``), their path, the window count)."""
    from eval.calibration import MVSEC_INDOOR_FLYING_STEREO

    R = np.asarray(MVSEC_INDOOR_FLYING_STEREO.left.rectification_matrix)
    ts = 100.0 + 0.05 * np.arange(8)
    poses = np.array([expm((t - ts[0]) * _twist(_W_RECT, _V_RECT)) for t in ts])
    gt_txt = tmp_path / "groundtruth.txt"
    _write_tum(gt_txt, ts, poses)
    return R, ts, poses, gt_txt, ts.size - 1


def _rectified_frame_result(path, R, ts, attrs):
    """A result over the pose intervals holding the rectified frame's twist, ``R w`` and ``R v``."""
    k = ts.size - 1
    extras = {"angular_velocity_rad_per_s": np.tile(R @ _W_RECT, (k, 1)),
              "linear_velocity": np.tile(R @ _V_RECT, (k, 1))}
    write_result(path, SolveResult(ts[:-1], ts[1:], np.zeros((k, 2, 2, 2), np.float32), np.ones(k), np.full(k, 0.5),
                                   np.zeros(k), np.zeros(k, np.int64), np.full(k, 100, np.int64), ("ok",) * k, (2, 2),
                                   extras=extras, attrs={"method": "egomotion", **attrs}))
    return path


def test_a_result_on_rectified_events_is_turned_into_the_cameras_frame(tmp_path):
    """A result solved with --rectify holds the rectified frame's twist, ``R w`` and ``R v`` (``X_rect = R X_cam``,
    MVSEC indoor_flying's left rectification, 0.94 deg): against the camera-frame poses it scores 0 once turned
    back by the calibration it names, and about the rectification's angle in direction when not (no calibration
    found: a warning and a note)."""
    from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, write_camchain
    from eval.evaluate import egomotion_scores, result_rectification

    R, ts, poses, gt_txt, _ = _rectified_case(tmp_path)
    yaml = write_camchain(tmp_path / "camchain-indoor.yaml", MVSEC_INDOOR_FLYING_STEREO)

    def result(name, attrs):
        return _rectified_frame_result(tmp_path / name, R, ts, attrs)

    rect = result("rect.h5", {"rectified_events": True, "calibration_file": str(yaml)})
    rot, why = result_rectification({"rectified_events": True, "calibration_file": str(yaml)})
    np.testing.assert_array_equal(rot, R)
    assert why == ""
    m = evaluate_poses(rect, gt_txt)
    assert m["egomotion"]["arre_rad"] < 1e-7 and m["egomotion"]["arpe_deg"] < 1e-5, m["egomotion"]
    assert "rectification_matrix (0.94 deg)" in m["notes"][0]
    # the same velocities taken as the camera's own: off by the rectification
    raw = evaluate_poses(result("raw.h5", {}), gt_txt)
    assert "notes" not in raw and 0.1 < raw["egomotion"]["arpe_deg"] < 0.95  # (0.21: v is near R's axis)
    lost = result("lost.h5", {"rectified_events": True, "calibration_file": str(tmp_path / "gone.yaml")})
    with pytest.warns(UserWarning, match="its calibration cannot be read"):
        m = evaluate_poses(lost, gt_txt)
    assert m["egomotion"]["arpe_deg"] == pytest.approx(raw["egomotion"]["arpe_deg"])
    with pytest.raises(EvaluationError, match="frame_rotation must be a"):
        egomotion_scores([(0.0, 1.0)], [0], np.zeros((1, 3)), None, ts, poses, np.ones(ts.size, bool), 2 * R)


def test_a_rectification_matrix_written_to_five_decimals_turns_the_result(tmp_path):
    """A calibration whose rectification_matrix is rounded to 5 decimals (R^T R off by 1e-5, as a YAML written by
    hand) turns the result by the nearest rotation (it was an EvaluationError that stopped the whole evaluation,
    naming no file); a matrix that is no rotation (twice one) is named, and the result scored as it is."""
    import dataclasses

    from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, StereoCalibration, write_camchain
    from eval.evaluate import result_rectification

    R, ts, _, gt_txt, _ = _rectified_case(tmp_path)

    def result(name, matrix):
        left = dataclasses.replace(MVSEC_INDOOR_FLYING_STEREO.left, rectification_matrix=matrix)
        yaml = write_camchain(tmp_path / f"camchain-{name}.yaml",
                              StereoCalibration(left, MVSEC_INDOOR_FLYING_STEREO.right))
        attrs = {"rectified_events": True, "calibration_file": str(yaml)}
        return _rectified_frame_result(tmp_path / f"{name}.h5", R, ts, attrs), yaml

    rounded, _ = result("rounded", np.round(R, 5))
    m = evaluate_poses(rounded, gt_txt)
    assert m["egomotion"]["arre_rad"] < 1e-4 and m["egomotion"]["arpe_deg"] < 1e-2, m["egomotion"]
    assert "rectification_matrix (0.94 deg)" in m["notes"][0]
    scaled, yaml = result("scaled", 2 * R)
    rot, why = result_rectification({"rectified_events": True, "calibration_file": str(yaml)})
    assert rot is None and f"{yaml}: cam0: rectification_matrix is not a rotation" in why
    with pytest.warns(UserWarning, match="its calibration cannot be read"):
        m = evaluate_poses(scaled, gt_txt)
    assert 0.1 < m["egomotion"]["arpe_deg"] < 0.95


def test_evaluate_poses_reads_no_dense_depth_map_of_the_result(tmp_path, monkeypatch):
    """``cmax evaluate-poses`` needs the (K, 3) velocities; the result's dense (K, H, W) inverse depth was read
    whole too (0.36 MB a window at 260 x 346: gigabytes for a long sequence). It is not read now."""

    ts = 100.0 + 0.05 * np.arange(6)
    gt_txt = tmp_path / "groundtruth.txt"
    _write_tum(gt_txt, ts, np.tile(np.eye(4), (6, 1, 1)))
    k = 5
    pred = tmp_path / "p.h5"
    write_result(pred, SolveResult(ts[:-1], ts[1:], np.zeros((k, 2, 3, 4), np.float32), np.ones(k), np.full(k, 0.5),
                                   np.zeros(k), np.zeros(k, np.int64), np.full(k, 100, np.int64), ("ok",) * k,
                                   (3, 4), extras={"angular_velocity_rad_per_s": np.zeros((k, 3)),
                                                   "linear_velocity": np.tile([1.0, 0, 0], (k, 1)),
                                                   "inverse_depth": np.full((k, 3, 4), 0.2, np.float32)},
                                   attrs={"method": "egomotion"}))
    recorded = recorded_reads(monkeypatch)
    m = evaluate_poses(pred, gt_txt)
    reads = [r.name for r in recorded]
    assert m["n_windows_ok"] == k and "/angular_velocity_rad_per_s" in reads
    assert "/inverse_depth" not in reads, reads
