"""The simulator's fisheye lenses (``SimConfig(lens="mvsec")``, ``cmax simulate --lens mvsec``): rendering at
arbitrary pixel positions, the raw grid's exact GT (flow, ``depth_image_raw``) checked through the raw camera
model by hand, the written calibration, and ``cmax solve --rectify`` end to end on a distorted recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmax.loss_kernels import polarity_channel, timestamp_loss
from cmax.rectified import RawGrid
from eval.calibration import (
    MVSEC_INDOOR_FLYING_LEFT,
    distort_equidistant,
    extrinsics_mismatch,
    raw_depth_ratio,
    raw_to_rectified,
    read_camchain,
    read_rectification_maps,
    undistort_equidistant,
)
from eval.simulator import SimConfig, build_scene, run_simulation, simulate
from eval.simulator.camera import PinholeCamera, invert_pose
from eval.simulator.lens import make_lenses
from eval.simulator.renderer import PixelPoints, render
from tests.eval.test_simulator import _naive_depth

LENS = SimConfig(camera_scale=0.3, speed_scale=2.0, lens="mvsec", progress=False)


@pytest.fixture(scope="module")
def fisheye():
    return run_simulation("indoor_flying", 0.3, seed=0, config=LENS)


def test_points_render_the_rays_through_them():
    sc, traj = build_scene("indoor_flying", 1.0, 3)
    cam = SimConfig(camera_scale=0.3).camera
    T = traj.pose(0.21)
    xx, yy = cam.pixel_grid()
    L0, Z0 = (a.copy() for a in render(sc, cam, T, 0.21))
    # the pixel grid itself: the same image (to rounding; the grid path is the exact one)
    L1, Z1 = render(sc, cam, T, 0.21, points=PixelPoints(xx, yy))
    np.testing.assert_allclose(L1, L0, atol=1e-9)
    np.testing.assert_allclose(Z1, Z0, atol=1e-9)
    # the grid shifted by (0.3, -0.2) px sees what a camera whose principal point moved by (-0.3, +0.2) sees
    moved = PinholeCamera(cam.width, cam.height, cam.f, cam.cx - 0.3, cam.cy + 0.2)
    L2, Z2 = (a.copy() for a in render(sc, moved, T, 0.21))
    L3, Z3 = render(sc, cam, T, 0.21, points=PixelPoints(xx + 0.3, yy - 0.2))
    np.testing.assert_allclose(Z3, Z2, atol=1e-9)
    np.testing.assert_allclose(L3, L2, atol=1e-9)
    # points twice as far apart as the pixels see what a camera of half the focal length sees, and filter
    # the texture as coarsely (each point spans two camera pixels across)
    half = PinholeCamera(cam.width, cam.height, cam.f / 2, cam.cx, cam.cy)
    L4, Z4 = (a.copy() for a in render(sc, half, T, 0.21))
    wide = PixelPoints(cam.cx + 2 * (xx - cam.cx), cam.cy + 2 * (yy - cam.cy))
    np.testing.assert_allclose(wide.spread, 2.0)
    L5, Z5 = render(sc, cam, T, 0.21, points=wide)
    np.testing.assert_allclose(Z5, Z4, atol=1e-9)
    np.testing.assert_allclose(L5, L4, atol=1e-9)
    # the MVSEC lens's points, wider than the image (its corners see beyond the rectified frame): each
    # depth against a naive ray cast through that point
    lens = make_lenses("mvsec", SimConfig(camera_scale=0.3).rig)["left"]
    qx, qy = lens.maps
    assert qx.min() < -5 and qx.max() > cam.width + 5
    _, Zq = render(sc, cam, T, 0.21, points=lens.points)
    rng = np.random.default_rng(1)
    for r, c in zip(rng.integers(0, cam.height, 40), rng.integers(0, cam.width, 40), strict=True):
        ref = _naive_depth(sc, cam, T, qx[r, c], qy[r, c])
        assert (np.isnan(ref) and np.isnan(Zq[r, c])) or abs(Zq[r, c] - ref) < 1e-9


def test_pixel_points_checks():
    with pytest.raises(ValueError, match="both be"):
        PixelPoints(np.zeros((3, 4)), np.zeros((4, 3)))
    q = np.zeros((3, 4))
    q[1, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        PixelPoints(q, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="lens"):
        SimConfig(lens="wide")


def _raw_project(cal, X_raw):
    """Raw pixel of raw-camera points (..., 3), by hand: K distort(x / z)."""
    fx, fy, cx, cy = cal.intrinsics
    xd, yd = distort_equidistant(X_raw[..., 0] / X_raw[..., 2], X_raw[..., 1] / X_raw[..., 2], cal.distortion_coeffs)
    return fx * xd + cx, fy * yd + cy


def test_raw_gt_flow_and_depth_through_the_raw_camera(fisheye):
    """``depth_image_raw`` back-projected through the raw camera, moved by the poses and projected through
    the raw camera again: ``flow_dist``; the same point seen through the rectified camera: the maps and
    ``depth_image_rect``."""
    r = fisheye
    cal = r.lenses["left"].calibration
    cam = r.rig.camera
    R = cal.rectification_matrix
    fx, fy, cx, cy = cal.intrinsics
    i = 2
    Zr = r.depth_raw[i].astype(np.float64)
    ys, xs = np.nonzero(np.isfinite(Zr))
    sel = np.random.default_rng(0).choice(len(xs), 60, replace=False)
    xs, ys = xs[sel].astype(np.float64), ys[sel].astype(np.float64)
    xn, yn = undistort_equidistant((xs - cx) / fx, (ys - cy) / fy, cal.distortion_coeffs)
    X_raw = np.stack([xn, yn, np.ones_like(xn)], axis=1) * Zr[ys.astype(int), xs.astype(int)][:, None]
    # raw frame -> rectified frame (X_rect = R X_raw) -> the world by the rectified left camera's pose
    X_rect = X_raw @ R.T
    mx, my = r.lenses["left"].maps
    iy, ix = ys.astype(int), xs.astype(int)
    np.testing.assert_allclose(cam.f * X_rect[:, 0] / X_rect[:, 2] + cam.cx, mx[iy, ix], atol=1e-3)
    np.testing.assert_allclose(cam.f * X_rect[:, 1] / X_rect[:, 2] + cam.cy, my[iy, ix], atol=1e-3)
    T0 = r.trajectory.pose(r.gt_ts[i] - r.config.t_start_s)
    T1 = r.trajectory.pose(r.gt_ts[i + 1] - r.config.t_start_s)
    T_10 = invert_pose(T1) @ T0
    X1_raw = (X_rect @ T_10[:3, :3].T + T_10[:3, 3]) @ R  # R^T X, row-wise
    px, py = _raw_project(cal, X1_raw)
    # float32 depth in the GT: compare loosely
    np.testing.assert_allclose(r.flow_dist[i, 0][iy, ix], px - xs, atol=5e-4)
    np.testing.assert_allclose(r.flow_dist[i, 1][iy, ix], py - ys, atol=5e-4)
    assert np.median(np.hypot(*r.flow_dist[i][:, iy, ix])) > 0.2
    assert np.all(r.flow_dist[i][:, ~np.isfinite(r.depth_raw[i])] == 0)
    # the rectified depth image at the rectified point of a pixel inside a surface: the same z
    qx, qy = cam.f * X_rect[:, 0] / X_rect[:, 2] + cam.cx, cam.f * X_rect[:, 1] / X_rect[:, 2] + cam.cy
    near = (np.abs(qx - np.rint(qx)) < 0.05) & (np.abs(qy - np.rint(qy)) < 0.05)
    near &= (qx >= 0) & (qx <= cam.width - 1) & (qy >= 0) & (qy <= cam.height - 1)
    zr = r.depth[i][np.rint(qy[near]).astype(int), np.rint(qx[near]).astype(int)]
    close = np.abs(zr - X_rect[near, 2]) < 0.05 * X_rect[near, 2]
    assert close.sum() >= 0.8 * near.sum()


def test_right_camera_sees_through_its_own_lens(fisheye):
    """Left raw pixels' points (``depth_image_raw``), taken into the right raw image by the written camchain
    (``T_cn_cnm1``, the right K and D): the right frame there shows what the left frame shows. With the left
    lens's K and D in their place the match is much worse."""
    from dataclasses import replace

    from scipy.ndimage import map_coordinates

    from eval.simulator.simulate import _calibration

    r = fisheye
    assert r.frame_ts[0] == r.gt_ts[0]
    stereo = _calibration(r.rig, r.lenses)
    left, right = stereo.left, stereo.right
    Z = r.depth_raw[0].astype(np.float64)
    ys, xs = np.nonzero(np.isfinite(Z))
    fx, fy, cx, cy = left.intrinsics
    xn, yn = undistort_equidistant((xs - cx) / fx, (ys - cy) / fy, left.distortion_coeffs)
    X = np.stack([xn, yn, np.ones_like(xn)], axis=1) * Z[ys, xs][:, None]
    T = right.T_cn_cnm1
    Xr = X @ T[:3, :3].T + T[:3, 3]
    h, w = Z.shape
    img_l = r.frames["left"][0].astype(np.float64)
    img_r = r.frames["right"][0].astype(np.float64)

    def agreement(cal):
        px, py = _raw_project(cal, Xr)
        inside = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        seen = map_coordinates(img_r, [py[inside], px[inside]], order=1)
        return np.corrcoef(seen, img_l[ys[inside], xs[inside]])[0, 1], inside.mean()

    own, share = agreement(right)
    wrong, _ = agreement(replace(right, intrinsics=left.intrinsics, distortion_coeffs=left.distortion_coeffs))
    assert share > 0.8 and own > 0.9 and wrong < own - 0.1, (own, wrong, share)


def test_raw_events_are_sharpened_by_the_raw_gt_flow(fisheye):
    r = fisheye
    ev = r.events["left"]
    assert set(np.unique(ev[:, 0] % 1)) == {0.0}  # raw events on integer pixels
    for i in (1, 3):
        t0, t1 = r.gt_ts[i], r.gt_ts[i + 1]
        w = ev[(ev[:, 2] >= t0) & (ev[:, 2] < t1)]
        x, y = w[:, 0].astype(int), w[:, 1].astype(int)
        u, v = r.flow_dist[i, 0][y, x], r.flow_dist[i, 1][y, x]
        args = (w[:, 0], w[:, 1], (w[:, 2] - t0) / (t1 - t0), polarity_channel(w[:, 3]))

        def loss(a, b, args=args):
            return timestamp_loss(*args, a, b, r.rig.camera.shape, grad=False)

        best = loss(u, v)
        assert best < 0.93 * loss(0 * u, 0 * v)
        assert best < loss(0.5 * u, 0.5 * v) and best < loss(1.5 * u, 1.5 * v)


def test_raw_depth_ratio_is_the_raw_cameras_z():
    cal = MVSEC_INDOOR_FLYING_LEFT
    mx, my = raw_to_rectified(cal, np.array([0.0, 173.0, 345.0]), np.array([0.0, 130.0, 259.0]))
    ratio = raw_depth_ratio(cal, mx, my)
    f, cx, cy = cal.projection_matrix[0, 0], cal.projection_matrix[0, 2], cal.projection_matrix[1, 2]
    X_rect = np.stack([(mx - cx) / f, (my - cy) / f, np.ones(3)], axis=1) * 7.0
    np.testing.assert_allclose(ratio, (X_rect @ cal.rectification_matrix)[:, 2] / 7.0, rtol=1e-12)
    assert np.all(np.abs(ratio - 1) < 0.02) and np.ptp(ratio) > 0.001
    # identity rectification: 1
    sim = read_camchain_of_pinhole()
    np.testing.assert_array_equal(raw_depth_ratio(sim.left), 1.0)
    # RawGrid: the inverse depth over the ratio, a depth times it
    yy, xx = np.mgrid[0:2, 0:2].astype(np.float64)
    ratio = np.array([[1.0, 1.25], [0.8, 1.0]])
    grid = RawGrid(xx, yy, ratio)
    np.testing.assert_allclose(grid.inverse_depth(np.full((2, 2), 2.0)), 2.0 / ratio)
    np.testing.assert_allclose(grid.depth(np.full((2, 2), 2.0)), 2.0 * ratio)
    np.testing.assert_array_equal(RawGrid(xx, yy).inverse_depth(np.full((2, 2), 2.0)), 2.0)
    with pytest.raises(ValueError, match="depth_ratio"):
        RawGrid(xx, yy, np.array([[1.0, 0.0], [1.0, 1.0]]))


def read_camchain_of_pinhole():
    from eval.simulator.simulate import _calibration

    return _calibration(SimConfig(camera_scale=0.3).rig)


@pytest.fixture(scope="module")
def fisheye_files(tmp_path_factory):
    """Two 0.6 s indoor_flying sequences at half resolution, seed 0: MVSEC's fisheye lenses and the pinhole."""
    out = tmp_path_factory.mktemp("lens")
    kw = dict(duration_s=0.6, seed=0, progress=False, camera_scale=0.5)
    return {"mvsec": simulate("indoor_flying", out, name="fish", lens="mvsec", **kw),
            "pinhole": simulate("indoor_flying", out, name="pin", **kw)}


def test_written_lens_calibration(fisheye_files):
    paths = fisheye_files["mvsec"]
    stereo = read_camchain(paths["camchain"])
    maps = read_rectification_maps(paths["calib_dir"], "fish")
    assert stereo.left.resolution == (173, 130) and maps.left_x.shape == (130, 173)
    # the maps are the camchain's own rectification of every raw pixel, both cameras
    yy, xx = np.mgrid[0:130, 0:173].astype(np.float64)
    for cal, mx, my in ((stereo.left, maps.left_x, maps.left_y), (stereo.right, maps.right_x, maps.right_y)):
        qx, qy = raw_to_rectified(cal, xx, yy)
        np.testing.assert_allclose(mx, qx, atol=1e-9)
        np.testing.assert_allclose(my, qy, atol=1e-9)
        assert np.abs(mx - xx).max() > 10  # a real distortion, not the identity
    np.testing.assert_allclose(stereo.left.intrinsics[0], 226.38018519795807 * 0.5)
    assert extrinsics_mismatch(stereo) is None
    assert abs(stereo.baseline_m - 0.0999) < 1e-9


def _cli(capsys, *argv):
    from scripts.cli import main

    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_solve_rectify_on_a_fisheye_recording(fisheye_files, tmp_path, capsys):
    """On the fisheye file, ``--rectify`` scores as the pinhole file does; without it the solver models raw
    pixels as rectified ones and does worse. The 6-DoF methods run on the rectified events too (they once
    failed on events half a pixel left of the border)."""
    arre, aee = {}, {}
    cases = (("pinhole", "pin", ()), ("mvsec", "rect", ("--rectify",)), ("mvsec", "raw", ()))
    for lens, tag, extra in cases:
        paths = fisheye_files[lens]
        pred = tmp_path / f"{tag}.h5"
        rc, _, err = _cli(capsys, "solve", paths["data"], "--out", pred, "--method", "rotation", "--calib",
                          paths["calib_dir"], "--dt", 4, "--frame-step", 2, "--no-progress", *extra)
        assert rc == 0, err
        # a note where the solver would take distorted pixels for rectified ones
        assert ("a lens with distortion" in err and "pass --rectify" in err) == (tag == "raw"), err
        rc, _, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred", pred, "--dt", 4,
                          "--out", tmp_path / f"ev_{tag}", "--no-progress", "--all-windows", "--figures", 0)
        assert rc == 0, err
        m = json.loads((tmp_path / f"ev_{tag}" / "metrics.json").read_text())
        arre[tag], aee[tag] = m["rotation"]["arre_rad"], m["sequence_metrics"]["aee"]
    # measured: ARRE 0.0028 / 0.0031 / 0.0101 rad and flow AEE 0.30 / 0.40 / 1.12 px (pinhole / --rectify / raw)
    assert arre["rect"] < 1.3 * arre["pin"] and arre["rect"] < 0.5 * arre["raw"], arre
    assert aee["rect"] < 0.5 * aee["raw"], aee
    paths = fisheye_files["mvsec"]
    for method in ("egomotion", "stereo-egomotion"):
        pred = tmp_path / f"{method}.h5"
        rc, _, err = _cli(capsys, "solve", paths["data"], "--out", pred, "--method", method, "--calib",
                          paths["calib_dir"], "--dt", 4, "--frame-step", 3, "--no-progress", "--rectify")
        assert rc == 0, err
        from cmax.result_file import read_result

        res = read_result(pred, load_flow=False)
        assert not any(s.startswith("error") for s in res.status), res.status
        assert "ok" in res.status
    # the stereo depth, moved to the raw grid (as the raw camera's z), scored against depth_image_raw
    rc, _, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred",
                      tmp_path / "stereo-egomotion.h5", "--dt", 4, "--out", tmp_path / "ev_stereo", "--no-progress",
                      "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev_stereo" / "metrics.json").read_text())
    assert m["depth_details"]["gt_key"] == "depth_image_raw"
    # against a constant depth (the GT's mean, cmax baseline) on the same windows: measured 0.61 against 1.41 m
    rc, _, err = _cli(capsys, "baseline", "--like", tmp_path / "stereo-egomotion.h5", "--train-gt", paths["gt"],
                      "--calib", paths["calib_dir"], "--out", tmp_path / "base.h5")
    assert rc == 0, err
    rc, _, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred", tmp_path / "base.h5",
                      "--dt", 4, "--out", tmp_path / "ev_base", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    base = json.loads((tmp_path / "ev_base" / "metrics.json").read_text())
    assert m["depth"]["10"] < 0.6 * base["depth"]["10"], (m["depth"], base["depth"])


def test_gyro_on_a_fisheye_recording_turns_the_imu_into_the_solved_frame(fisheye_files, tmp_path, capsys):
    """The simulator's IMU is the rectified left camera's; the fisheye file's camchain says so as a real one
    would, ``T_cam_imu`` = ``R^T`` (IMU -> raw camera). ``--gyro --rectify`` then holds the IMU's rate itself
    (``R R^T``), ``--gyro`` on the raw events the rate in the raw camera's frame (``R^T``)."""
    from cmax.gyro import GyroRotation
    from cmax.mvsec import MvsecData
    from cmax.result_file import read_result

    paths = fisheye_files["mvsec"]
    left = read_camchain(paths["camchain"]).left
    R = np.asarray(left.rectification_matrix)
    np.testing.assert_allclose(np.asarray(left.extras["T_cam_imu"])[:3, :3], R.T, atol=1e-12)
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) > 0.5  # a real rotation between the two frames
    with MvsecData(paths["data"]) as d:
        gyro = GyroRotation(*d.imu())
    for extra, frame in ((("--rectify",), np.eye(3)), ((), R.T)):
        pred = tmp_path / f"gyro{len(extra)}.h5"
        rc, _, err = _cli(capsys, "solve", paths["data"], "--out", pred, "--method", "egomotion", "--calib",
                          paths["calib_dir"], "--dt", 4, "--frame-step", 3, "--no-progress", "--gyro", *extra)
        assert rc == 0, err
        res = read_result(pred, load_flow=False)
        ok = np.flatnonzero(np.array(res.status) == "ok")
        assert ok.size
        for k in ok:
            np.testing.assert_allclose(res.extras["angular_velocity_rad_per_s"][k],
                                       frame @ gyro(res.t0_s[k], res.t1_s[k]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("camera", ["left", "right"])
@pytest.mark.parametrize("method", ["rotation", "egomotion"])
def test_rectify_hands_the_solved_camera_to_the_raw_grid(fisheye_files, camera, method):
    """``--rectify`` gives the rectified solve's own camera to the raw grid (the rotation's flow beyond the
    rectified image is that camera's field): the right camera's for ``--camera right``."""
    from cmax.mvsec import MvsecData
    from cmax.rectified import RectifiedSolver
    from scripts.cli import _egomotion_solver, build_parser

    paths = fisheye_files["mvsec"]
    args = build_parser().parse_args(["solve", str(paths["data"]), "--out", "unused.h5", "--method", method,
                                      "--calib", str(paths["calib_dir"]), "--rectify", "--camera", camera])
    stereo = read_camchain(paths["camchain"])
    cal = stereo.right if camera == "right" else stereo.left
    with MvsecData(paths["data"], camera) as source:
        solver, attrs = _egomotion_solver(args, source)
    assert isinstance(solver, RectifiedSolver) and attrs["rectified_events"]
    P = np.asarray(cal.projection_matrix)
    cam = solver.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((P[0, 0], P[1, 1], P[0, 2], P[1, 2]))
    assert tuple(cam.sensor_size) == (130, 173)
    maps = read_rectification_maps(paths["calib_dir"], "fish")
    np.testing.assert_array_equal(solver.map_x, maps.right_x if camera == "right" else maps.left_x)


def test_a_covering_canvas_moves_both_cameras_principal_points(fisheye_files):
    """``--rectify-canvas covering``: the left and the right rectified cameras (and the raw grid's) get the
    canvas's size and their principal points move by its offset, so the disparity is unchanged."""
    from cmax.mvsec import MvsecData
    from eval.calibration import calibration_maps, covering_canvas
    from scripts.cli import _egomotion_solver, build_parser

    paths = fisheye_files["mvsec"]
    args = build_parser().parse_args(["solve", str(paths["data"]), "--out", "unused.h5", "--method",
                                      "stereo-egomotion", "--calib", str(paths["calib_dir"]), "--rectify",
                                      "--rectify-canvas", "covering"])
    with MvsecData(paths["data"], "left") as source:
        solver, attrs = _egomotion_solver(args, source)
    maps = calibration_maps(paths["camchain"])
    (ox, oy), size = covering_canvas((maps.left_x, maps.left_y), (maps.right_x, maps.right_y))
    assert attrs["rectified_canvas"] == {"offset_px": [ox, oy], "size": list(size), "kind": "covering"}
    stereo = read_camchain(paths["camchain"])
    left, right = solver.solver.left, solver.solver.right
    for cam, cal in ((left, stereo.left), (right, stereo.right)):
        P = np.asarray(cal.projection_matrix)
        assert (cam.cx, cam.cy) == pytest.approx((P[0, 2] + ox, P[1, 2] + oy)) and cam.sensor_size == size
        assert cam.fx == pytest.approx(P[0, 0])
    assert right.baseline_m == pytest.approx(stereo.baseline_m)
    assert solver.camera is left and solver.offset == (ox, oy) and solver.canvas_size == size
    # the image canvas (the default) writes no canvas attribute: --resume of earlier results still matches
    args = build_parser().parse_args(["solve", str(paths["data"]), "--out", "unused.h5", "--method", "rotation",
                                      "--calib", str(paths["calib_dir"]), "--rectify"])
    with MvsecData(paths["data"], "left") as source:
        solver, attrs = _egomotion_solver(args, source)
    assert "rectified_canvas" not in attrs and solver.camera.sensor_size == (130, 173)


def test_depth_scored_apart_inside_and_beyond_the_rectified_image(fisheye_files, tmp_path, capsys):
    """A --rectify result's depth is also scored apart at the raw pixels whose rectified point lies inside the
    rectified image and at those beyond it: a prediction exact inside and 2 m off beyond scores 0 and 2."""
    import dataclasses

    from cmax.result_file import read_result, write_result
    from eval.calibration import calibration_maps
    from eval.mvsec_gt import MvsecGT

    paths = fisheye_files["mvsec"]
    pred = tmp_path / "rot.h5"
    rc, _, err = _cli(capsys, "solve", paths["data"], "--out", pred, "--method", "rotation", "--calib",
                      paths["calib_dir"], "--dt", 4, "--frame-step", 3, "--no-progress", "--rectify")
    assert rc == 0, err
    res = read_result(pred)
    maps = calibration_maps(paths["camchain"], need_right=False)
    h, w = maps.left_x.shape
    inside = (maps.left_x >= -0.5) & (maps.left_x <= w - 0.5) & (maps.left_y >= -0.5) & (maps.left_y <= h - 0.5)
    assert 0.1 < (~inside).mean() < 0.3
    depth = np.full((len(res), h, w), np.nan, np.float32)
    with MvsecGT(paths["gt"]) as gt:
        ts = gt.depth_raw_ts
        for k in range(len(res)):
            g = gt.depth(int(np.argmin(np.abs(ts - res.t0_s[k]))), raw=True)
            depth[k] = np.where(inside, g, g + 2.0)
    made = dataclasses.replace(res, extras={**res.extras, "depth_m": depth})
    write_result(tmp_path / "exact_inside.h5", made)
    rc, out, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred",
                        tmp_path / "exact_inside.h5", "--dt", 4, "--out", tmp_path / "ev", "--no-progress",
                        "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    split = m["depth_by_rectified_region"]
    assert split["scores"] == "depth" and split["beyond_fraction_of_raw_pixels"] == pytest.approx((~inside).mean())
    for c in ("10", "20", "30"):
        assert split["inside"][c] == pytest.approx(0.0, abs=1e-5)
        assert split["beyond"][c] == pytest.approx(2.0, abs=1e-4)
        assert 0.0 < m["depth"][c] < 2.0
    assert "depth error inside the rectified image: 10 m: 0.000" in out and "beyond it (" in out
    # a result on raw pixels has no split; one whose calibration is gone gets a note instead
    attrs = {k: v for k, v in made.attrs.items() if k != "rectified_events"}
    write_result(tmp_path / "raw.h5", dataclasses.replace(made, attrs=attrs))
    gone = {**made.attrs, "calibration_file": str(tmp_path / "nowhere.yaml")}
    write_result(tmp_path / "gone.h5", dataclasses.replace(made, attrs=gone))
    for name in ("raw", "gone"):
        rc, _, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred",
                          tmp_path / f"{name}.h5", "--dt", 4, "--out", tmp_path / f"ev_{name}", "--no-progress",
                          "--all-windows", "--figures", 0)
        assert rc == 0, err
        m2 = json.loads((tmp_path / f"ev_{name}" / "metrics.json").read_text())
        assert "depth_by_rectified_region" not in m2 and m2["depth"] == m["depth"]
        notes = [n for n in m2.get("notes", []) if "rectified image" in n]
        assert (notes != []) == (name == "gone") and all("nowhere.yaml not found" in n for n in notes)


def test_a_covering_canvas_measures_the_periphery(fisheye_files, tmp_path, capsys):
    """``--rectify-canvas covering``: the rectified events of every raw pixel are kept, on a canvas that holds
    them all, so the depth beyond the rectified image is measured rather than the border's."""
    from cmax.result_file import read_result

    paths = fisheye_files["mvsec"]
    beyond, inside = {}, {}
    for kind in ("image", "covering"):
        pred = tmp_path / f"{kind}.h5"
        rc, _, err = _cli(capsys, "solve", paths["data"], "--out", pred, "--method", "stereo-egomotion", "--calib",
                          paths["calib_dir"], "--dt", 4, "--frame-step", 3, "--no-progress", "--rectify",
                          "--rectify-canvas", kind)
        assert rc == 0, err
        res = read_result(pred)
        assert res.flow_px_per_s.shape[-2:] == (130, 173) and res.extras["inverse_depth"].shape[-2:] == (130, 173)
        if kind == "image":
            assert "rectified_canvas" not in res.attrs
        else:  # the fisheye's periphery reaches tens of pixels beyond the half-scale image on every side
            canvas = res.attrs["rectified_canvas"]
            assert min(canvas["offset_px"]) > 10 and canvas["size"][0] > 150 and canvas["size"][1] > 200
        rc, out, err = _cli(capsys, "evaluate", "--data", paths["data"], "--gt", paths["gt"], "--pred", pred,
                            "--dt", 4, "--out", tmp_path / f"ev_{kind}", "--no-progress", "--all-windows",
                            "--figures", 0)
        assert rc == 0, err
        split = json.loads((tmp_path / f"ev_{kind}" / "metrics.json").read_text())["depth_by_rectified_region"]
        beyond[kind], inside[kind] = split["beyond"]["10"], split["inside"]["10"]
    # measured: beyond the image 0.95 -> 0.41 m, inside 0.55 -> 0.52 m
    assert beyond["covering"] < 0.8 * beyond["image"], (beyond, inside)
    assert inside["covering"] < 1.3 * inside["image"], (beyond, inside)
    rc, _, err = _cli(capsys, "solve", paths["data"], "--out", tmp_path / "x.h5", "--method", "rotation", "--calib",
                      paths["calib_dir"], "--dt", 4, "--rectify-canvas", "covering")
    assert rc == 2 and "--rectify-canvas needs --rectify" in err


def test_egodepth_network_trains_and_predicts_on_rectified_fisheye_events(fisheye_files, tmp_path, capsys):
    """``rectify = true`` training and prediction on the fisheye file: the depth and flow come back on the raw
    grid, finite where the network saw events; ``cmax info`` says how far the lens's maps move a pixel."""
    from cmax.result_file import read_result

    paths = fisheye_files["mvsec"]
    cfg = tmp_path / "ego.toml"
    cfg.write_text('[train]\nnum_events = 800\ncrop = [48, 64]\nnum_bins = 5\nbatch_size = 2\nsteps = 1\n'
                   'census_window = 3\nrectify = true\n')
    run = tmp_path / "run"
    rc, _, err = _cli(capsys, "train", "--model", "egodepth", "--data", paths["data"], "--out", run, "--config", cfg,
                      "--calib", paths["calib_dir"], "--no-progress", "--threads", 1)
    assert rc == 0, err
    out = tmp_path / "pred.h5"
    rc, _, err = _cli(capsys, "predict", "--model", "egodepth", "--checkpoint", run / "checkpoint.pt", "--data",
                      paths["data"], "--dt", 4, "--frame-step", 3, "--out", out, "--no-progress")
    assert rc == 0, err
    res = read_result(out)
    assert res.attrs["rectified_events"] and "ok" in res.status
    k = res.status.index("ok")
    assert res.extras["depth_m"][k].shape == (130, 173) and np.isfinite(res.extras["depth_m"][k]).mean() > 0.5
    # without rectify = true the raw events would go to the rectified cameras' losses: a warning says so
    from eval.calibration import CalibrationWarning

    raw_cfg = tmp_path / "raw.toml"
    raw_cfg.write_text(cfg.read_text().replace("rectify = true\n", ""))
    with pytest.warns(CalibrationWarning, match="a lens with distortion.*set rectify = true"):
        rc, _, err = _cli(capsys, "train", "--model", "egodepth", "--data", paths["data"], "--out", tmp_path / "raw",
                          "--config", raw_cfg, "--calib", paths["calib_dir"], "--no-progress", "--threads", 1)
    assert rc == 0, err
    # ... and none on the pinhole's calibration
    import warnings

    pin = fisheye_files["pinhole"]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        rc, _, err = _cli(capsys, "train", "--model", "egodepth", "--data", pin["data"], "--out", tmp_path / "pin",
                          "--config", raw_cfg, "--calib", pin["calib_dir"], "--no-progress", "--threads", 1)
    assert rc == 0, err
    assert not [w for w in seen if issubclass(w.category, CalibrationWarning)]
    rc, stdout, err = _cli(capsys, "info", paths["calib_dir"], "--json")
    assert rc == 0, err
    shift = json.loads(stdout)["cameras"]["left"]["rectification_shift_px"]
    assert 2 < shift["median"] < 10 and shift["max"] > 30


def test_cli_simulate_lens(tmp_path, capsys):
    import h5py

    rc, stdout, err = _cli(capsys, "simulate", "rotation", "--out", tmp_path, "--duration", 0.05, "--camera-scale",
                           0.25, "--lens", "mvsec", "--no-progress")
    assert rc == 0, err
    assert "seed 0, mvsec lenses:" in stdout
    with h5py.File(tmp_path / "sim_rotation_s0_gt.hdf5") as f:
        assert f["davis/left/depth_image_raw"].shape == f["davis/left/depth_image_rect"].shape
    with pytest.raises(SystemExit) as stop:
        _cli(capsys, "simulate", "rotation", "--out", tmp_path / "b", "--lens", "wide")
    assert stop.value.code == 2 and "invalid choice: 'wide'" in capsys.readouterr().err


def test_cli_lens_choices_are_the_simulators():
    import argparse

    from eval.simulator.lens import LENSES
    from scripts.cli import _add_simulate

    p = argparse.ArgumentParser()
    _add_simulate(p)
    (action,) = [a for a in p._actions if a.dest == "lens"]
    assert set(action.choices) == set(LENSES)


def test_distortion_note_fires_for_the_fisheye_at_any_scale_and_never_for_the_pinhole():
    from eval.calibration import distortion_note, rectification_shift_px
    from eval.simulator.simulate import _calibration

    for scale in (0.1, 0.25, 1.0):
        rig = SimConfig(camera_scale=scale).rig
        lenses = make_lenses("mvsec", rig)
        for side in ("left", "right"):
            note = distortion_note(lenses[side].calibration)
            assert note and "a lens with distortion or a rectifying rotation" in note
        pinhole = _calibration(rig)
        assert distortion_note(pinhole.left) is None and distortion_note(pinhole.right) is None
        assert rectification_shift_px(pinhole.left)[1] < 0.01
    # at a tenth of the resolution the median shift is under 1 px: the largest one gives the note
    assert rectification_shift_px(make_lenses("mvsec", SimConfig(camera_scale=0.1).rig)["right"].calibration)[0] < 1
