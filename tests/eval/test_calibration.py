"""Calibration: equidistant model, rectification, camchain YAML and map files, rectified events."""

import dataclasses
import os
import re
import warnings

import numpy as np
import pytest

from cmax.events import from_arrays
from eval.calibration import (
    MVSEC_INDOOR_FLYING_LEFT,
    MVSEC_INDOOR_FLYING_RIGHT,
    MVSEC_INDOOR_FLYING_STEREO,
    MVSEC_OUTDOOR_DAY_LEFT,
    CalibrationError,
    CalibrationWarning,
    CameraCalibration,
    StereoCalibration,
    calibration_maps,
    computed_rectification_maps,
    covering_canvas,
    distort_equidistant,
    extrinsics_mismatch,
    find_camchain,
    parse_simple_yaml,
    raw_to_rectified,
    read_camchain,
    read_camera,
    read_rectification_maps,
    rectification_maps,
    rectified_to_raw,
    rectify_events,
    stereo_extrinsics_from_rectification,
    undistort_equidistant,
    write_camchain,
    write_rectification_maps,
)
from eval.simulator.camera import StereoRig
from eval.simulator.simulate import _calibration
from tests._proc import run_python

K_MVSEC = MVSEC_INDOOR_FLYING_LEFT.distortion_coeffs


def simple_cam(k=(0.0, 0.0, 0.0, 0.0), resolution=(6, 4), R=None, P=None, T=None):
    R = np.eye(3) if R is None else R
    P = np.array([[100.0, 0, 3.0, 0], [0, 100.0, 2.0, 0], [0, 0, 1, 0]]) if P is None else P
    return CameraCalibration((100.0, 100.0, 3.0, 2.0), "equidistant", np.array(k), resolution, R, P, T)


def test_equidistant_by_hand():
    xd, yd = distort_equidistant(np.array([1.0, 0.0]), np.array([0.0, 0.0]), [0, 0, 0, 0])
    np.testing.assert_allclose(xd, [np.pi / 4, 0.0])  # theta = atan(1), r_d = theta
    xd, _ = distort_equidistant(1.0, 0.0, [0.1, 0.0, 0.0, 0.0])
    assert xd == pytest.approx(np.pi / 4 * (1 + 0.1 * (np.pi / 4) ** 2))
    xd, yd = distort_equidistant(0.3, 0.4, [0.0, 0.0, 0.0, 0.02])  # r = 0.5, direction kept
    th = np.arctan(0.5)
    assert np.hypot(xd, yd) == pytest.approx(th * (1 + 0.02 * th ** 8)) and xd / yd == pytest.approx(0.75)


def test_undistort_inverts_distort():
    rng = np.random.default_rng(0)
    xn, yn = rng.uniform(-1.0, 1.0, (2, 500))
    xd, yd = distort_equidistant(xn, yn, K_MVSEC)
    xu, yu = undistort_equidistant(xd, yd, K_MVSEC)
    np.testing.assert_allclose(xu, xn, atol=1e-10)
    np.testing.assert_allclose(yu, yn, atol=1e-10)
    assert undistort_equidistant(0.0, 0.0, K_MVSEC) == (0.0, 0.0)
    # A radius beyond what the model can produce (theta_d(theta) has a maximum) is NaN, not garbage.
    xu, _ = undistort_equidistant(5.0, 0.0, [-0.5, 0.0, 0.0, 0.0])
    assert np.isnan(xu)
    with pytest.raises(CalibrationError, match="4 coefficients"):
        distort_equidistant(0.1, 0.1, [0.1, 0.2])


def _smallest_theta(theta_d, k):
    """The naive inverse of the equidistant curve: the smallest theta in [0, pi/2) with theta_d(theta) = theta_d, by
    bisection on a fine grid's first sign change."""
    t = np.linspace(0.0, np.pi / 2, 200001)[:-1]
    g = t * (1 + k[0] * t**2 + k[1] * t**4 + k[2] * t**6 + k[3] * t**8) - theta_d
    i = int(np.argmax(g >= 0))
    if i == 0:  # (theta_d = 0)
        return 0.0
    lo, hi = t[i - 1], t[i]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid * (1 + k[0] * mid**2 + k[1] * mid**4 + k[2] * mid**6 + k[3] * mid**8) < theta_d:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_undistort_equidistant_of_a_strongly_curved_lens_is_the_naive_inverse():
    """Plain Newton from theta = theta_d cycled without converging on this (monotone) lens past about 75 degrees:
    it returned NaN where the inverse exists, and at theta = 1.345 a finite point 67 times too close to the centre
    (the one it stopped at, never checked)."""
    k = np.array([-0.0034, 0.098, 0.029, -0.012])
    theta = np.linspace(0.0, 1.5, 301)
    assert np.all(1 + 3 * k[0] * theta**2 + 5 * k[1] * theta**4 + 7 * k[2] * theta**6 + 9 * k[3] * theta**8 > 0)
    theta = np.append(theta, 1.3451933118298016)
    direction = np.linspace(0.0, 2 * np.pi, theta.size)
    xn, yn = np.tan(theta) * np.cos(direction), np.tan(theta) * np.sin(direction)
    xd, yd = distort_equidistant(xn, yn, k)
    xu, yu = undistort_equidistant(xd, yd, k)
    naive = np.array([_smallest_theta(td, k) for td in np.hypot(xd, yd)])
    np.testing.assert_allclose(naive, theta, atol=1e-9)  # (the reference itself)
    assert not np.isnan(xu).any()
    np.testing.assert_allclose(np.arctan(np.hypot(xu, yu)), naive, atol=1e-9)
    np.testing.assert_allclose(np.arctan2(yu, xu) % (2 * np.pi), np.arctan2(yd, xd) % (2 * np.pi), atol=1e-9)
    # past the lens's fold (theta_d(theta) stops increasing at 0.907 rad for these) there is no inverse: NaN
    k = np.array([-0.5, 0.0, 0.06, 0.0])
    t = np.linspace(0.0, np.pi / 2, 1000001)
    fold = t[np.argmax(1 - 1.5 * t**2 + 0.42 * t**6 <= 0)]  # d theta_d / d theta = 0
    assert 0.9 < fold < 0.91
    reach = fold * (1 - 0.5 * fold**2 + 0.06 * fold**6)
    xu, _ = undistort_equidistant(np.array([0.9 * reach, 0.999 * reach, 1.001 * reach]), np.zeros(3), k)
    assert np.isfinite(xu[:2]).all() and np.isnan(xu[2])
    np.testing.assert_allclose(np.arctan(xu[:2]), [_smallest_theta(0.9 * reach, k), _smallest_theta(0.999 * reach, k)],
                               atol=1e-7)


def test_rectification_by_hand_and_round_trip():
    cam = simple_cam()
    # Raw pixel whose distorted radius is pi/4 (theta = pi/4) lands at undistorted radius tan = 1.
    x, y = raw_to_rectified(cam, 3.0 + 100.0 * np.pi / 4, 2.0)
    assert x == pytest.approx(103.0) and y == pytest.approx(2.0)
    rng = np.random.default_rng(1)
    xs, ys = rng.uniform(0, 345, 200), rng.uniform(0, 259, 200)
    for cal in (MVSEC_INDOOR_FLYING_LEFT, MVSEC_INDOOR_FLYING_RIGHT):
        rx, ry = raw_to_rectified(cal, xs, ys)
        bx, by = rectified_to_raw(cal, rx, ry)
        np.testing.assert_allclose(bx, xs, atol=1e-8)
        np.testing.assert_allclose(by, ys, atol=1e-8)
    mx, my = rectification_maps(MVSEC_INDOOR_FLYING_LEFT)
    assert mx.shape == (260, 346)
    rx, ry = raw_to_rectified(MVSEC_INDOOR_FLYING_LEFT, np.array([7.0]), np.array([11.0]))
    assert mx[11, 7] == rx[0] and my[11, 7] == ry[0]
    with pytest.raises(CalibrationError, match="no rectification_matrix"):
        raw_to_rectified(MVSEC_OUTDOOR_DAY_LEFT, 1.0, 1.0)


def test_a_ray_turned_behind_the_rectified_camera_has_no_rectified_point():
    """A wide lens (k = 0: 100 px per radian off the axis) whose rectification turns it by 20 degrees: rays beyond
    70 deg on the side it turns away point behind the rectified camera. Projected anyway, they landed on the other
    side of the rectified image (theta = 74 deg at x = -1300, on the side of the rays 70-75 deg off the other way),
    which rectified_to_raw maps to NaN, not back; computed maps took them as they were."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.0, np.radians(20.0), 0.0]).as_matrix()
    P = np.array([[100.0, 0, 130.0, 0], [0, 100.0, 20.0, 0], [0, 0, 1, 0]])
    cal = CameraCalibration((100.0, 100.0, 130.0, 20.0), "equidistant", np.zeros(4), (261, 41), R, P)
    theta = np.radians([-74.0, -60.0, 0.0, 30.0, 60.0, 69.0, 71.0, 74.0])
    qx, qy = raw_to_rectified(cal, 130.0 + 100.0 * theta, np.full(theta.size, 20.0))
    # naive: the ray (sin theta, 0, cos theta) turned by R, in front of the rectified camera or not
    ray = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)]).T @ R.T
    front = ray[:, 2] > 0
    np.testing.assert_array_equal(front, theta < np.radians(70.0))
    np.testing.assert_allclose(qx[front], 130.0 + 100.0 * ray[front, 0] / ray[front, 2], rtol=1e-12)
    np.testing.assert_allclose(qy[front], 20.0)
    assert np.isnan(qx[~front]).all() and np.isnan(qy[~front]).all()
    bx, _ = rectified_to_raw(cal, qx[front], qy[front])
    np.testing.assert_allclose(bx, 130.0 + 100.0 * theta[front], atol=1e-9)
    with pytest.raises(CalibrationError, match=r"cam0: the calibration's rectification_matrix turns the ray of \d+ "
                                               r"of its 10701 raw pixels \(the first at x = 2\d\d, y = 0\) behind"):
        computed_rectification_maps(cal, "cam0")


@pytest.mark.parametrize("model, k, fold_px", [("radtan", [-0.5, 0.0, 0.0, 0.0], 100.0 / np.sqrt(1.5)),
                                             ("equidistant", [-0.5, 0.0, 0.06, 0.0], 100.0 * np.tan(0.9069))])
def test_rectified_to_raw_is_nan_beyond_the_lens_s_fold(model, k, fold_px):
    """Beyond the radius where the distortion folds back (radtan: d(r a)/dr = 1 - 1.5 r^2 = 0; equidistant: theta =
    0.907 rad for these), the model gives a raw point the lens sees as another ray: rectified_to_raw returned it
    (radtan: the rectified x = 250 went to the raw x = 81, on the other side of the centre), and raw_to_rectified
    did not take it back."""
    P = np.array([[100.0, 0, 100.0, 0], [0, 100.0, 100.0, 0], [0, 0, 1, 0]])
    cal = CameraCalibration((100.0, 100.0, 100.0, 100.0), model, k, (201, 201), np.eye(3), P)
    xr = 100.0 + np.array([20.0, 50.0, 0.97 * fold_px, 1.03 * fold_px, 150.0])
    bx, by = rectified_to_raw(cal, xr, np.full(xr.size, 100.0))
    inside = xr - 100.0 < fold_px
    assert np.isfinite(bx[inside]).all() and np.isnan(bx[~inside]).all() and np.isnan(by[~inside]).all()
    qx, qy = raw_to_rectified(cal, bx[inside], by[inside])
    np.testing.assert_allclose(qx, xr[inside], atol=1e-8)
    np.testing.assert_allclose(qy, 100.0, atol=1e-8)
    # MVSEC's lenses do not fold before 90 degrees: nothing in front of them is NaN
    cal = MVSEC_INDOOR_FLYING_LEFT
    bx, _ = rectified_to_raw(cal, np.array([-2000.0, 177.0, 3000.0]), np.array([126.0, -2000.0, 3000.0]))
    assert np.isfinite(bx).all()


def test_mvsec_constants_and_stereo_geometry():
    st = MVSEC_INDOOR_FLYING_STEREO
    assert st.baseline_m == pytest.approx(19.941771812941038 / 199.6530123165822)
    assert 0.0998 < st.baseline_m < 0.1000
    assert MVSEC_INDOOR_FLYING_LEFT.rectified_intrinsics == (199.6530123165822, 199.6530123165822,
                                                             177.43276376280926, 126.81215684365904)
    assert MVSEC_OUTDOOR_DAY_LEFT.intrinsics[0] == 223.9940010790056
    T = stereo_extrinsics_from_rectification(st.left, st.right)
    # A point seen by both cameras: same rectified row, disparity f b / Z_rect.
    X_left = np.array([0.3, -0.2, 2.5])
    X_right = T[:3, :3] @ X_left + T[:3, 3]
    pl = st.left.projection_matrix[:, :3] @ (st.left.rectification_matrix @ X_left)
    pr = st.right.projection_matrix[:, :3] @ (st.right.rectification_matrix @ X_right)
    ul, vl = pl[:2] / pl[2]
    ur, vr = pr[:2] / pr[2]
    z_rect = (st.left.rectification_matrix @ X_left)[2]
    assert vl == pytest.approx(vr, abs=1e-9)
    assert ul - ur == pytest.approx(199.6530123165822 * st.baseline_m / z_rect, rel=1e-9)
    simple = stereo_extrinsics_from_rectification(
        simple_cam(), simple_cam(P=np.array([[100.0, 0, 3, -10.0], [0, 100.0, 2, 0], [0, 0, 1, 0]])))
    np.testing.assert_allclose(simple, [[1, 0, 0, -0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


KALIBR_SAMPLE = """\
cam0:
  T_cam_imu:
  - [0.9999, -0.0101, 0.0061, 0.0016]
  - [0.0101, 0.9999, -0.0054, -0.0035]
  - [-0.0062, 0.0054, 0.9999, -0.0211]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.048031442223833355, 0.011330957517194437, -0.055378166304281135,
    0.021500973881459395]
  distortion_model: equidistant
  intrinsics: [226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847]
  resolution: [346, 260]
  rostopic: /davis/left/image_raw   # a comment
  timeshift_cam_imu: 0.002
  rectification_matrix:
  - [1.0, 0.0, 0.0]
  - [0.0, 1.0, 0.0]
  - [0.0, 0.0, 1.0]
  projection_matrix:
  - [199.6530123165822, 0.0, 177.43276376280926, 0.0]
  - [0.0, 199.6530123165822, 126.81215684365904, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
# right camera
cam1:
  T_cn_cnm1:
    - [1.0, 0.0, 0.0, -0.1]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  distortion_coeffs: [-0.048, 0.0101,
                      -0.0429, 0.0052]
  distortion_model: equidistant
  intrinsics: [226.0181418548734, 225.7869434267677, 174.5433576736815, 124.21627572590607]
  resolution: [346, 260]
  rectification_matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
  projection_matrix:
  - [199.6530123165822, 0.0, 177.43276376280926, -19.941771812941038]
  - [0.0, 199.6530123165822, 126.81215684365904, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
"""


def test_extrinsics_that_disagree_with_the_rectification_warn(tmp_path):
    path = tmp_path / "camchain-imucam-indoor_flying.yaml"
    path.write_text(KALIBR_SAMPLE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        st = read_camchain(path)  # T's 0.1 m against P's 0.09988 m: one calibration
    assert extrinsics_mismatch(st) is None
    sim = _calibration(StereoRig(baseline_m=0.12))
    assert extrinsics_mismatch(sim) is None  # the simulator writes both from one rig
    def rot_z(deg):
        c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])

    def with_T(R=None, t=(-0.1, 0.0, 0.0)):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.eye(3) if R is None else R, t
        return StereoCalibration(st.left, dataclasses.replace(st.right, T_cn_cnm1=T))

    assert extrinsics_mismatch(with_T(rot_z(0.9))) is None  # within the 1 deg tolerance
    assert "its baseline is 0.2000 m, the projection matrix's 0.0999 m" in extrinsics_mismatch(with_T(t=(-0.2, 0, 0)))
    assert "translation points 2.9 deg away" in extrinsics_mismatch(with_T(t=(-0.1, 0.005, 0)))
    assert "rotation differs from the rectification's by 2.0 deg" in extrinsics_mismatch(with_T(rot_z(2.0)))
    # read_camchain warns with the file's path (a baseline of 0.2 m in T, 0.1 m in P)
    path.write_text(KALIBR_SAMPLE.replace("[1.0, 0.0, 0.0, -0.1]", "[1.0, 0.0, 0.0, -0.2]", 1))
    with pytest.warns(CalibrationWarning, match=re.escape(str(path)) + ": cam1's T_cn_cnm1 disagrees.*0.2000 m"):
        read_camchain(path)


def test_read_kalibr_style_camchain(tmp_path):
    path = tmp_path / "camchain-imucam-indoor_flying.yaml"
    path.write_text(KALIBR_SAMPLE)
    st = read_camchain(path)
    assert st.left.intrinsics == MVSEC_INDOOR_FLYING_LEFT.intrinsics
    np.testing.assert_array_equal(st.left.distortion_coeffs, K_MVSEC)
    assert st.left.resolution == (346, 260) and st.left.sensor_size == (260, 346)
    assert st.left.T_cn_cnm1 is None
    assert st.left.extras["rostopic"] == "/davis/left/image_raw"
    assert st.left.extras["timeshift_cam_imu"] == 0.002 and st.left.extras["cam_overlaps"] == [1]
    assert np.asarray(st.left.extras["T_cam_imu"]).shape == (4, 4)
    np.testing.assert_array_equal(st.right.T_cn_cnm1[:3, 3], [-0.1, 0.0, 0.0])
    np.testing.assert_array_equal(st.right.distortion_coeffs, [-0.048, 0.0101, -0.0429, 0.0052])
    np.testing.assert_array_equal(st.right.rectification_matrix, np.eye(3))
    assert st.baseline_m == pytest.approx(0.0998813, rel=1e-5)
    # Writing it back keeps every value, extras included.
    back = read_camchain(write_camchain(tmp_path / "again.yaml", st))
    for a, b in ((st.left, back.left), (st.right, back.right)):
        assert b.extras == {"camera_model": "pinhole", **a.extras} and a.intrinsics == b.intrinsics
        np.testing.assert_array_equal(a.distortion_coeffs, b.distortion_coeffs)
        np.testing.assert_array_equal(a.projection_matrix, b.projection_matrix)
    assert back.right.extras == {"camera_model": "pinhole"}  # Kalibr's camera model is always written
    assert (tmp_path / "again.yaml").read_text().count("rostopic: /davis/left/image_raw") == 1


def test_camchain_round_trip_exact(tmp_path):
    right = CameraCalibration(MVSEC_INDOOR_FLYING_RIGHT.intrinsics, "equidistant",
                              MVSEC_INDOOR_FLYING_RIGHT.distortion_coeffs, (346, 260),
                              MVSEC_INDOOR_FLYING_RIGHT.rectification_matrix,
                              MVSEC_INDOOR_FLYING_RIGHT.projection_matrix,
                              stereo_extrinsics_from_rectification(MVSEC_INDOOR_FLYING_LEFT,
                                                                   MVSEC_INDOOR_FLYING_RIGHT))
    st = StereoCalibration(MVSEC_INDOOR_FLYING_LEFT, right)
    path = write_camchain(tmp_path / "cc.yaml", st)
    back = read_camchain(path)
    for a, b in ((st.left, back.left), (st.right, back.right)):
        assert a.intrinsics == b.intrinsics and a.resolution == b.resolution
        np.testing.assert_array_equal(a.distortion_coeffs, b.distortion_coeffs)
        np.testing.assert_array_equal(a.rectification_matrix, b.rectification_matrix)
        np.testing.assert_array_equal(a.projection_matrix, b.projection_matrix)
    assert back.left.T_cn_cnm1 is None
    np.testing.assert_array_equal(back.right.T_cn_cnm1, right.T_cn_cnm1)
    assert [p.name for p in tmp_path.iterdir()] == ["cc.yaml"]


def test_written_numbers_are_numbers_to_yaml_11_readers(tmp_path):
    """write_camchain wrote floats as repr() does: 1e-05 and 1e+16 have no point in the mantissa, and YAML 1.1's
    float rule (PyYAML's, which Kalibr's and ROS's Python tools read camchains with) takes them as strings. Every
    number written now matches YAML 1.1's int or float rule (tokens checked here against the rules as the YAML
    1.1 spec's float and int types give them), and reads back to the same float."""
    import dataclasses
    import re

    yaml11_float = re.compile(r"^[-+]?([0-9][0-9_]*)?\.[0-9.]*([eE][-+][0-9]+)?$"
                              r"|^[-+]?\.(inf|Inf|INF)$|^\.(nan|NaN|NAN)$")
    yaml11_int = re.compile(r"^[-+]?(0|[1-9][0-9_]*)$")
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, distortion_coeffs=np.array([1e-05, -2.5e-07, 1e16, 5e-324]),
                               extras={"timeshift_cam_imu": 3e-05, "rate": 1000})
    st = StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT)
    path = write_camchain(tmp_path / "cc.yaml", st)
    text = path.read_text()
    tokens = [t for t in re.findall(r"[-+.0-9][-+.0-9eEinfa_]*", text) if any(c.isdigit() for c in t)]
    assert "1.0e-05" in text and "1.0e+16" in text and "5.0e-324" in text
    for t in tokens:
        assert yaml11_float.match(t) or yaml11_int.match(t), t
    back = read_camchain(path)
    np.testing.assert_array_equal(back.left.distortion_coeffs, left.distortion_coeffs)
    assert back.left.extras["timeshift_cam_imu"] == 3e-05 and back.left.extras["rate"] == 1000


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("  intrinsics: [226.38018519795807, 226.15002947047415, 173.6470807871759, "
                         "133.73271487507847]\n", ""), "missing key cam0/intrinsics"),
    (lambda s: s.split("cam1:")[0], "missing key cam1"),
    (lambda s: s.replace("resolution: [346, 260]\n  rectification_matrix: [[",
                         "resolution: [346, 200]\n  rectification_matrix: [["), "mismatched resolution"),
    (lambda s: s.replace("distortion_model: equidistant", "distortion_model: fov", 1),
     r"cam0: distortion_model: 'fov' is not supported \(supported: equidistant, radtan, none\)"),
    (lambda s: s.replace("  camera_model: pinhole", "     camera_model: pinhole"), "indentation"),
    (lambda s: s.replace("- [0.0, 0.0, 1.0, 0.0]\n# right", "- [0.0, 0.0, 1.0]\n# right"),
     "projection_matrix"),
])
def test_camchain_errors(tmp_path, edit, message):
    path = tmp_path / "bad.yaml"
    path.write_text(edit(KALIBR_SAMPLE))
    with pytest.raises(CalibrationError, match=message):
        read_camchain(path)


def test_a_binary_camchain_is_a_calibration_error(tmp_path):
    path = tmp_path / "camchain-bin.yaml"
    path.write_bytes(b"\xff\xfe\x00 not yaml")
    for read in (read_camchain, read_camera):
        with pytest.raises(CalibrationError, match=f"{path}: not a text \\(YAML\\) file"):
            read(path)


def test_yaml_subset_parser():
    data = parse_simple_yaml("a: 1\nb:\n  c: [1, [2, 3]]\n  d: 'x: y'\n  e: -1.5e-3\n  f: true\n  g:\n"
                             "  h:\n  - 1\n  - two\n")
    assert data == {"a": 1, "b": {"c": [1, [2, 3]], "d": "x: y", "e": -1.5e-3, "f": True, "g": None,
                                  "h": [1, "two"]}}
    with pytest.raises(CalibrationError, match="duplicate key"):
        parse_simple_yaml("a: 1\na: 2\n")
    with pytest.raises(CalibrationError, match="unterminated"):
        parse_simple_yaml("a: [1, 2\n")
    with pytest.raises(CalibrationError, match="not supported"):
        parse_simple_yaml("a:\n- b: 1\n")


def test_maps_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(2)
    lx, ly, rx, ry = rng.normal(size=(4, 3, 5)) * 100
    write_rectification_maps(tmp_path, "indoor_flying", lx, ly, rx, ry)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "indoor_flying_left_x_map.txt", "indoor_flying_left_y_map.txt",
        "indoor_flying_right_x_map.txt", "indoor_flying_right_y_map.txt"]
    maps = read_rectification_maps(tmp_path, "indoor_flying")
    for a, b in ((lx, maps.left_x), (ly, maps.left_y), (rx, maps.right_x), (ry, maps.right_y)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(CalibrationError, match=r"shape \(3, 5\), expected \(260, 346\)"):
        read_rectification_maps(tmp_path, "indoor_flying", sensor_size=(260, 346))
    (tmp_path / "indoor_flying_right_y_map.txt").unlink()
    with pytest.raises(CalibrationError, match="right_y_map.txt: rectification map not found"):
        read_rectification_maps(tmp_path, "indoor_flying")
    (tmp_path / "indoor_flying_right_x_map.txt").unlink()
    assert read_rectification_maps(tmp_path, "indoor_flying").right_x is None
    with pytest.raises(CalibrationError, match="outdoor_day_left_x_map.txt: rectification map not found"):
        read_rectification_maps(tmp_path, "outdoor_day")
    (tmp_path / "s_left_x_map.txt").write_text("1 2\n3 4 5\n")
    (tmp_path / "s_left_y_map.txt").write_text("1 2\n3 4\n")
    with pytest.raises(CalibrationError, match="not a numeric text map"):
        read_rectification_maps(tmp_path, "s")
    with pytest.raises(CalibrationError, match="one shape"):
        write_rectification_maps(tmp_path, "t", lx, ly[:, :4])


def test_calibration_maps_name_the_map_at_fault(tmp_path):
    """``calibration_maps`` holds each map to the events' sensor, so that a truncated map is named rather than
    its whole partner (``... left_y_map.txt: map has shape (3, 5), expected (2, 5)`` before); an empty map, or
    one holding NaN (which ended ``cmax solve --rectify`` in a ValueError traceback), is refused naming it."""
    rng = np.random.default_rng(2)
    lx, ly, rx, ry = rng.normal(size=(4, 3, 5)) * 100
    write_rectification_maps(tmp_path, "s", lx, ly, rx, ry)
    camchain = tmp_path / "camchain-s.yaml"
    assert calibration_maps(camchain, sensor_size=(3, 5)).left_x.shape == (3, 5)
    write_rectification_maps(tmp_path, "s", lx[:2], ly[:2], rx[:2], ry[:2])
    with pytest.raises(CalibrationError, match=r"s_left_x_map.txt: map has shape \(2, 5\), expected \(3, 5\) "
                                               r"\(the events' sensor, H x W\)$"):
        calibration_maps(camchain, sensor_size=(3, 5))
    write_rectification_maps(tmp_path, "s", lx, ly, rx, ry)
    np.savetxt(tmp_path / "s_left_x_map.txt", lx[:2])
    with pytest.raises(CalibrationError, match=r"s_left_x_map.txt: map has shape \(2, 5\), expected \(3, 5\)"):
        calibration_maps(camchain, sensor_size=(3, 5))
    bad = lx.copy()
    bad[1, 2] = np.nan
    np.savetxt(tmp_path / "s_right_x_map.txt", bad)  # (by hand: write_rectification_maps refuses NaN)
    with pytest.raises(CalibrationError, match=r"s_right_x_map.txt: the map holds 1 NaN/inf value\(s\)$"):
        calibration_maps(camchain, sensor_size=(3, 5))
    write_rectification_maps(tmp_path, "s", lx, ly, rx, ry)
    (tmp_path / "s_left_y_map.txt").write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(CalibrationError, match=r"s_left_y_map.txt: an empty map \(no numbers\)$"):
            calibration_maps(camchain, sensor_size=(3, 5))


def test_rectify_events():
    h, w = 3, 4
    ys, xs = np.mgrid[0:h, 0:w].astype(float)
    map_x = xs + 0.25
    map_y = ys - 0.5
    map_x[0, 3] = 3.75  # lands past w - 0.5 = 3.5: dropped
    map_y[2, 0] = np.nan
    ev = from_arrays([0, 1, 3, 0, 2], [0, 1, 0, 2, 2], [0.1, 0.2, 0.3, 0.4, 0.5], [1, -1, 1, 1, -1], (h, w))
    out = rectify_events(ev, map_x, map_y)
    np.testing.assert_array_equal(out.x, np.float32([0.25, 1.25, 2.25]))
    np.testing.assert_array_equal(out.y, np.float32([-0.5, 0.5, 1.5]))
    np.testing.assert_array_equal(out.t, [0.1, 0.2, 0.5])
    np.testing.assert_array_equal(out.p, [1, -1, -1])
    assert out.sensor_size == (h, w)
    kept = rectify_events(ev, map_x, map_y, drop_outside=False)
    assert len(kept) == 4 and kept.sensor_size is None
    with pytest.raises(CalibrationError, match="integer pixel"):
        rectify_events(out, map_x, map_y)
    with pytest.raises(CalibrationError, match="sensor_size"):
        rectify_events(from_arrays([0], [0], [0.0], [1], (5, 5)), map_x, map_y)
    with pytest.raises(CalibrationError, match="both be"):
        rectify_events(ev, map_x, map_y[:2])


def test_camera_validation():
    with pytest.raises(CalibrationError, match="intrinsics"):
        CameraCalibration((0.0, 1.0, 1.0, 1.0), "equidistant", np.zeros(4), (4, 3), None, None)
    with pytest.raises(CalibrationError, match="projection_matrix: expected shape"):
        simple_cam(P=np.eye(3))
    with pytest.raises(CalibrationError, match="NaN"):
        simple_cam(R=np.full((3, 3), np.nan))


def test_find_camchain_in_a_folder_or_as_a_file(tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    (one / "notes.yaml").write_text("a: 1\n")
    (one / "camchain-imucam-x.yaml").write_text("a: 1\n")
    assert find_camchain(one) == one / "camchain-imucam-x.yaml"  # camchain*.yaml wins over other YAML
    assert find_camchain(one / "notes.yaml") == one / "notes.yaml"
    two = tmp_path / "two"
    two.mkdir()
    (two / "camchain-a.yaml").write_text("a: 1\n")
    (two / "camchain-b.yaml").write_text("a: 1\n")
    with pytest.raises(CalibrationError, match="expected one camchain.*found 2"):
        find_camchain(two)
    with pytest.raises(CalibrationError, match="no such calibration file or folder"):
        find_camchain(tmp_path / "nowhere")
    # Kalibr's IMU noise file (the simulator writes imu-NAME.yaml) is no camchain
    three = tmp_path / "three"
    three.mkdir()
    (three / "imu-x.yaml").write_text("a: 1\n")
    with pytest.raises(CalibrationError, match="expected one camchain.*found 0"):
        find_camchain(three)
    (three / "cams.yaml").write_text("a: 1\n")
    assert find_camchain(three) == three / "cams.yaml"


def test_read_camera_needs_only_its_own_camera(tmp_path):
    path = tmp_path / "cc.yaml"
    path.write_text(KALIBR_SAMPLE)
    st = read_camchain(path)
    for cam, want in (("cam0", st.left), ("cam1", st.right)):
        got = read_camera(path, cam)
        assert got.intrinsics == want.intrinsics and got.resolution == want.resolution
        np.testing.assert_array_equal(got.projection_matrix, want.projection_matrix)
    mono = tmp_path / "mono.yaml"
    mono.write_text(KALIBR_SAMPLE.split("cam1:")[0])
    assert read_camera(mono).intrinsics == st.left.intrinsics
    with pytest.raises(CalibrationError, match="missing key cam1"):
        read_camera(mono, "cam1")
    with pytest.raises(CalibrationError, match="missing key cam1"):
        read_camchain(mono)


def test_covering_canvas_refuses_a_bad_margin_and_mismatched_maps():
    """A negative margin gave a negative offset and canvas size ((-5, -5), (-7, -7)), a float one float offsets; a
    pair of maps of two shapes was numpy's bare broadcast error."""
    zero = (np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(CalibrationError, match=r"margin_px must be >= 0, got -5"):
        covering_canvas(zero, margin_px=-5)
    for bad in (1.5, "1"):
        with pytest.raises(TypeError, match=r"margin_px must be an integer"):
            covering_canvas(zero, margin_px=bad)
    for pair in ((np.zeros((3, 3)), np.zeros((4, 4))), (np.zeros(3), np.zeros(3))):
        with pytest.raises(CalibrationError, match=r"rectification maps must both be \(H, W\)"):
            covering_canvas(pair)
    assert covering_canvas(zero, margin_px=np.int64(2)) == ((2, 2), (7, 7))
    assert covering_canvas(zero) == ((1, 1), (5, 5))


def test_rectify_events_refuses_a_bad_offset_or_canvas_size():
    """int() truncated a canvas_size of (2.7, 3.9) to 2 x 3 and (2, 3, 4) to its first two, and read True as 1; a
    NaN offset dropped every event without a word, and a 3-tuple or scalar one was a bare unpacking error."""
    ev = from_arrays(np.array([1.0, 2.0]), np.array([1.0, 2.0]), np.array([0.0, 1.0]), np.array([1, -1]),
                     sensor_size=(4, 5))
    maps = np.zeros((4, 5)), np.zeros((4, 5))
    for bad in ((2.7, 3.9), (2, 3, 4), (True, True), "ab", (0, 0)):
        with pytest.raises(CalibrationError, match=r"canvas_size must be \(Hc, Wc\), two positive whole numbers"):
            rectify_events(ev, *maps, canvas_size=bad)
    with pytest.raises(CalibrationError, match=r"offset must be finite"):
        rectify_events(ev, *maps, offset=(float("nan"), 0.0))
    for bad in ((1, 2, 3), 1.0, ("a", "b")):
        with pytest.raises(TypeError, match=r"offset must be \(ox, oy\), two real numbers"):
            rectify_events(ev, *maps, offset=bad)
    out = rectify_events(ev, *maps, offset=np.array([1.0, 2.0]), canvas_size=(np.int64(6), 7.0))
    assert out.sensor_size == (6, 7) and out.x.tolist() == [1.0, 1.0] and out.y.tolist() == [2.0, 2.0]


def test_resolution_must_be_two_positive_whole_numbers(tmp_path):
    """int() truncated a resolution of (6.7, 4.2) to 6 x 4, read the string "64" as (6, 4) and True as 1; a NaN one
    was a bare ValueError."""
    for bad in ((6.7, 4.2), "64", (True, True), (float("nan"), 4), (6, 4, 1), (0, 4)):
        with pytest.raises(CalibrationError, match=r"resolution: expected \(W, H\) positive whole numbers"):
            simple_cam(resolution=bad)
    assert simple_cam(resolution=(np.int64(6), 4.0)).resolution == (6, 4)
    path = tmp_path / "c.yaml"
    path.write_text("cam0:\n  intrinsics: [1, 1, 1, 1]\n  distortion_coeffs: [0, 0, 0, 0]\n  resolution: [3.5, 3.9]\n")
    with pytest.raises(CalibrationError, match=r"c\.yaml: cam0: resolution: expected \(W, H\) positive whole"):
        read_camera(path)


def test_undistort_refuses_a_bad_iteration_count_or_tolerance():
    """iterations=0 or -1 ran no Newton step and returned the distorted coordinates as undistorted ones without a
    word; int() truncated 2.7 to 2; a string tol was numpy's bare ufunc error."""
    for bad in (0, -1):
        with pytest.raises(CalibrationError, match=r"iterations must be >= 1"):
            undistort_equidistant([0.1], [0.1], K_MVSEC, iterations=bad)
    for bad in (2.7, "5", True):
        with pytest.raises(TypeError, match=r"iterations must be an integer"):
            undistort_equidistant([0.1], [0.1], K_MVSEC, iterations=bad)
    for bad in (-1.0, float("nan")):
        with pytest.raises(CalibrationError, match=r"tol must be >= 0"):
            undistort_equidistant([0.1], [0.1], K_MVSEC, tol=bad)
    with pytest.raises(TypeError, match=r"tol must be a real number"):
        undistort_equidistant([0.1], [0.1], K_MVSEC, tol="1e-14")
    xn, yn = undistort_equidistant(*distort_equidistant([0.3], [-0.2], K_MVSEC), K_MVSEC, iterations=np.int64(50))
    np.testing.assert_allclose([xn[0], yn[0]], [0.3, -0.2], atol=1e-12)


def test_write_camchain_refuses_an_extra_string_with_a_line_break(tmp_path):
    """The string was written as it is, splitting its line: the file written was one read_camchain refuses
    ('unexpected indentation'); now nothing is written."""
    for text in ("a\nb: 5", "a\rb"):
        left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={"rostopic": text})
        with pytest.raises(CalibrationError, match=r"cannot write the string .* \(it holds a line break\)"):
            write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))
        assert not (tmp_path / "c.yaml").exists()
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={"rostopic": "/davis/left/events"})
    write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))
    assert read_camchain(tmp_path / "c.yaml").left.extras["rostopic"] == "/davis/left/events"


def test_a_camchain_with_a_byte_order_mark_reads(tmp_path):
    """A UTF-8 byte-order mark (which some Windows editors write) was read as part of the first key, '\\ufeffcam0':
    'missing key cam0' for a valid camchain."""
    path = tmp_path / "camchain-bom.yaml"
    path.write_bytes(b"\xef\xbb\xbf" + KALIBR_SAMPLE.replace("\n", "\r\n").encode())
    st = read_camchain(path)
    assert st.left.intrinsics == MVSEC_INDOOR_FLYING_LEFT.intrinsics
    assert read_camera(path, "cam1").resolution == (346, 260)
    assert parse_simple_yaml("\ufeffa: 1\n") == {"a": 1}


def test_comments_are_stripped_on_lines_with_quote_characters(tmp_path):
    """A comment was kept whenever its line held a quote character anywhere, the comment's own apostrophe
    included: 'timeshift_cam_imu: 0.002  # Kalibr's estimate' read as that whole string, 'camera_model: pinhole
    # Kalibr's' was refused as an unknown camera model; a '#' after a tab started no comment either."""
    text = (KALIBR_SAMPLE.replace("timeshift_cam_imu: 0.002", "timeshift_cam_imu: 0.002  # Kalibr's estimate")
            .replace("  camera_model: pinhole", "  camera_model: pinhole # Kalibr's default")
            .replace("rostopic: /davis/left/image_raw   # a comment", "rostopic: '/davis/left/image_raw'\t# quoted")
            .replace("resolution: [346, 260]\n  rostopic", "resolution: [346, 260] # it's W, H\n  rostopic"))
    path = tmp_path / "camchain-comments.yaml"
    path.write_text(text)
    left = read_camchain(path).left
    assert left.extras == {"T_cam_imu": [[0.9999, -0.0101, 0.0061, 0.0016], [0.0101, 0.9999, -0.0054, -0.0035],
                                         [-0.0062, 0.0054, 0.9999, -0.0211], [0.0, 0.0, 0.0, 1.0]],
                           "cam_overlaps": [1], "camera_model": "pinhole", "rostopic": "/davis/left/image_raw",
                           "timeshift_cam_imu": 0.002}
    assert left.resolution == (346, 260)
    # a '#' inside quotes or not after a blank is no comment; an apostrophe inside a plain value opens no quote
    assert parse_simple_yaml("a: 'x #y' # z\nb: \"it's #2\"\nc: p#q\nd: it's # no quote\n") == {
        "a": "x #y", "b": "it's #2", "c": "p#q", "d": "it's"}


def test_yaml_directives_and_document_marks(tmp_path):
    """A '%YAML 1.1' directive before the document (or OpenCV's '%YAML:1.0') was 'expected key: value', a '...'
    document end the same; a second '---' document was merged into the first without a word."""
    for head, tail in (("%YAML 1.1\n---\n", ""), ("%YAML:1.0\n# c\n---\n", "...\n"), ("---\n", "...\n# end\n"),
                       ("", "...\n")):
        path = tmp_path / "camchain-doc.yaml"
        path.write_text(head + KALIBR_SAMPLE + tail)
        assert read_camchain(path).left.intrinsics == MVSEC_INDOOR_FLYING_LEFT.intrinsics
    assert parse_simple_yaml("%YAML 1.1\n%TAG ! tag:x,2000:\n--- # start\na: 1\n... # end\n") == {"a": 1}
    for text, line, message in (("a: 1\n---\nb: 2\n", 2, "only one YAML document"),
                                ("---\n---\na: 1\n", 2, "only one YAML document"),
                                ("a: 1\n...\nb: 2\n", 3, r"content after the document's end \('...'\)"),
                                ("a: 1\n%YAML 1.1\n", 2, "expected 'key: value'")):
        with pytest.raises(CalibrationError, match=rf"^c\.yaml:{line}: {message}"):
            parse_simple_yaml(text, "c.yaml")


def test_quoted_strings_may_hold_commas_and_brackets(tmp_path):
    """Flow lists were split at every comma and bracket, inside quotes too: ['a, b', c] read as ["'a", "b'", 'c'], a
    value '[x' as an unterminated list, and write_camchain wrote such extras to a file it read back otherwise."""
    assert parse_simple_yaml("a: ['x, y', \"[z]\", 3]\nb: '[x'\nc: [\"p]\",\n  'q']\nd: [it's, ok]\n") == {
        "a": ["x, y", "[z]", 3], "b": "[x", "c": ["p]", "q"], "d": ["it's", "ok"]}
    extras = {"names": ["a,b", "c]", "[d"], "rows": [["e, f", 1.5], ["g", 2]], "rostopic": "[x"}
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras=extras)
    back = read_camchain(write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT)))
    assert back.left.extras == {"camera_model": "pinhole", **extras}


def test_an_empty_flow_list_entry_is_refused(tmp_path):
    """An empty entry ([a,, b]) was dropped without a word: a radtan camera's [k1, , p1, p2, k3] (k2 deleted) read
    as Kalibr's four k1, k2, p1, p2, each coefficient in another one's place."""
    path = tmp_path / "camchain-radtan.yaml"
    path.write_text("cam0:\n  distortion_model: radtan\n  distortion_coeffs: [-0.3, , 0.001, 0.002, 0.01]\n"
                    "  intrinsics: [200, 200, 120, 90]\n  resolution: [240, 180]\n")
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}:3: an empty entry .* in list"):
        read_camera(path)
    for text in ("a: [1,, 2]\n", "a: [, 1]\n", "a: [,]\n", "a: [[1], [2],, [3]]\n"):
        with pytest.raises(CalibrationError, match=r"^<yaml>:1: an empty entry"):
            parse_simple_yaml(text)
    assert parse_simple_yaml("a: [1, 2,]\nb: []\nc: [[1],]\nd: [[], 1]\n") == {"a": [1, 2], "b": [], "c": [[1]],
                                                                               "d": [[], 1]}


def test_yaml_special_scalars_in_every_spelling(tmp_path):
    """'.NaN' and '.Inf' (YAML's spellings) reached float() as they were: a bare ValueError naming neither file nor
    line; 'Null', 'NULL', 'TRUE' and 'FALSE' read as strings."""
    data = parse_simple_yaml("a: [.nan, .NaN, .NAN]\nb: [.inf, .Inf, +.INF, -.Inf, -.inf]\n"
                             "c: [null, Null, NULL, ~]\nd: [true, True, TRUE, false, False, FALSE]\ne: [.nAn, NULl]\n")
    assert all(np.isnan(v) for v in data["a"]) and data["b"] == [np.inf] * 3 + [-np.inf] * 2
    assert data["c"] == [None] * 4 and data["d"] == [True] * 3 + [False] * 3 and data["e"] == [".nAn", "NULl"]
    path = tmp_path / "camchain-nan.yaml"
    path.write_text(KALIBR_SAMPLE.replace("[-0.048, 0.0101,", "[.NaN, 0.0101,"))
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: cam1: distortion_coeffs: holds NaN/inf"):
        read_camchain(path)
    # written back as strings that read as themselves
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={"a": "NULL", "b": ".Inf", "c": "FALSE"})
    back = read_camchain(write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT)))
    assert back.left.extras == {"camera_model": "pinhole", "a": "NULL", "b": ".Inf", "c": "FALSE"}


def test_a_flow_list_may_start_on_the_line_after_its_key(tmp_path):
    """'intrinsics:' followed by an indented '[fx, fy, cx, cy]' (a long list wrapped by hand) was 'expected
    key: value' at the list's line."""
    path = tmp_path / "camchain-wrapped.yaml"
    path.write_text(KALIBR_SAMPLE.replace("  intrinsics: [226.38018519795807, 226.15002947047415,",
                                          "  intrinsics:\n    [226.38018519795807,\n     226.15002947047415,")
                    .replace("  rectification_matrix: [[1.0,", "  rectification_matrix:\n      [[1.0,"))
    st = read_camchain(path)
    assert st.left.intrinsics == MVSEC_INDOOR_FLYING_LEFT.intrinsics
    np.testing.assert_array_equal(st.right.rectification_matrix, np.eye(3))
    assert parse_simple_yaml("a:\n  [1, [2]]\nb: 3\n") == {"a": [1, [2]], "b": 3}
    with pytest.raises(CalibrationError, match=r"^<yaml>:3: unexpected indentation"):
        parse_simple_yaml("a:\n  [1, 2]\n  [3]\n")


@pytest.mark.parametrize("edit, message", [
    (("intrinsics: [226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847]",
      "intrinsics: 226.38018519795807, 226.15002947047415]"),
     r"cam0: intrinsics: expected \(fx, fy, cx, cy\), .* got '226.38018519795807, 226.15002947047415\]' \(line 12\)$"),
    (("intrinsics: [226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847]",
      "intrinsics: 5"), r"cam0: intrinsics: expected \(fx, fy, cx, cy\), .* got 5 \(line 12\)$"),
    (("resolution: [346, 260]\n  rostopic", "resolution:\n  rostopic"),
     r"cam0: resolution: expected \(W, H\) positive whole numbers, got None \(line 13\)$"),
    (("resolution: [346, 260]\n  rostopic", "resolution: 346\n  rostopic"),
     r"cam0: resolution: expected \(W, H\) positive whole numbers, got 346 \(line 13\)$"),
])
def test_a_camera_value_of_the_wrong_kind_is_named(tmp_path, edit, message):
    """tuple() of the intrinsics and resolution as read: a number or nothing there was "cam0: 'int' object is not
    iterable" (or 'NoneType'), naming no key, and a string (a list missing its '[') was taken apart into its
    characters ('2', '2', '6', '.', ...)."""
    path = tmp_path / "camchain-kind.yaml"
    path.write_text(KALIBR_SAMPLE.replace(*edit, 1))
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: {message}"):
        read_camchain(path)


@pytest.mark.parametrize("edit, message", [
    (("- [0.0, 0.0, 1.0, 0.0]\n# right", "- [0.0, 0.0, 1.0]\n# right"), r"cam0: projection_matrix: .* \(line 20\)$"),
    (("  distortion_model: equidistant\n  intrinsics: [226.0", "  distortion_model: fov\n  intrinsics: [226.0"),
     r"cam1: distortion_model: 'fov' is not supported .* \(line 33\)$"),
    (("    - [0.0, 0.0, 0.0, 1.0]\n", "    - [0.0, 0.0, 1.0]\n"), r"cam1: T_cn_cnm1: expected .* \(line 26\)$"),
    (("  camera_model: pinhole", "  camera_model: omni"), r"cam0: camera_model 'omni' is not supported .* \(line 8\)$"),
    (("  intrinsics: [226.0181418548734, 225.7869434267677, 174.5433576736815, 124.21627572590607]\n", ""),
     r"missing key cam1/intrinsics \(line 25\)$"),
])
def test_a_camera_value_error_names_its_line(tmp_path, edit, message):
    """A value the parser read but the camera refused was named by file, camera and key, not by line (the parser's
    own errors were); a missing key now names its camera's line."""
    path = tmp_path / "camchain-line.yaml"
    path.write_text(KALIBR_SAMPLE.replace(*edit, 1))
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: {message}"):
        read_camchain(path)


def test_write_camchain_writes_numpy_extras_as_lists_and_refuses_other_objects(tmp_path):
    """str() of a numpy array in extras was written: a 1-D T read back as the string '[1. 0.]', a 2-D one (a
    T_cam_imu as np.eye(4)) was refused as 'a string with a line break'; an np.bool_ read back as the string 'True';
    a dict inside a list or a set was written, and read back, as its str()."""
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 1e-5)
    extras = {"T_cam_imu": T, "cam_overlaps": np.array([1]), "flag": np.bool_(True), "t": np.float32(0.25),
              "mixed": [np.int64(3), np.array([1.5, 2.0])]}
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras=extras)
    back = read_camchain(write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT)))
    assert back.left.extras == {"camera_model": "pinhole", "T_cam_imu": T.tolist(), "cam_overlaps": [1], "flag": True,
                                "t": 0.25, "mixed": [3, [1.5, 2.0]]}
    for bad, kind in (([{"a": 1}], "dict"), ({1, 2}, "set"), (object(), "object")):
        left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={"x": bad})
        with pytest.raises(CalibrationError, match=rf"^extras\['x'\]: cannot write a {kind} "):
            write_camchain(tmp_path / "d.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))
    assert not (tmp_path / "d.yaml").exists()


def test_write_camchain_refuses_extras_keys_that_would_read_back_otherwise(tmp_path):
    """An extras key was written as it was: 'a: b' read back as key 'a' holding 'b: 1', '#a' as a comment (the key
    gone), ' a' as 'unexpected indentation' and 'intrinsics' as a duplicate key: files read_camchain reads
    otherwise or not at all."""
    for key in ("a: b", "#a", " a", "a ", "- a", "intrinsics", "T_cn_cnm1", "", 3):
        left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={key: 1})
        with pytest.raises(CalibrationError, match=rf"^extras\[{re.escape(repr(key))}\]: cannot be written as a "
                                                   "camchain key"):
            write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))
        assert not (tmp_path / "c.yaml").exists()
    extras = {"rostopic": "/davis/left/image_raw", "T_cam_imu": [[1.0]], "timeshift_cam_imu": 0.0, "a.b/c-d": 1,
              "my key": 2}
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras=extras)
    back = read_camchain(write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT)))
    assert back.left.extras == {"camera_model": "pinhole", **extras}


def test_read_rectification_maps_refuses_a_fractional_sensor_size(tmp_path):
    """int() truncated sensor_size: maps of 3 x 4 passed the check against a sensor of (3.7, 4.2), and (True, 4) was
    1 x 4; a string was a bare ValueError."""
    write_rectification_maps(tmp_path, "s", np.zeros((3, 4)), np.ones((3, 4)))
    for bad in ((3.7, 4.2), (True, 4), ("3", "4"), (3, 4, 1), (0, 4)):
        with pytest.raises(CalibrationError, match=r"sensor_size must be \(H, W\), two positive whole numbers"):
            read_rectification_maps(tmp_path, "s", sensor_size=bad)
    assert read_rectification_maps(tmp_path, "s", sensor_size=(np.int64(3), 4.0)).left_y.shape == (3, 4)


def test_quoted_strings_read_and_written_as_yaml_reads_them(tmp_path):
    """'' in a single-quoted string (YAML's quote) read as two quotes, 'it''s' as "it''s", and a double-quoted
    string's escapes as they were ("a\\"b" as 'a\\\\"b'); write_camchain wrote a string holding a quote in double
    quotes, its backslashes as they were (which a YAML reader reads as escapes, "C:\\d" refused), and refused one
    holding both quote characters."""
    data = parse_simple_yaml("a: 'it''s'\nb: ['x''y', '''']\nc: '\\d\\'\nd: \"q\\\"r\\\\s\\x41\\u00e9\\t|\"\n"
                             "e: ''\nf: \"it's\"\n")
    assert data == {"a": "it's", "b": ["x'y", "'"], "c": "\\d\\", "d": "q\"r\\sA\u00e9\t|", "e": "", "f": "it's"}
    for text, message in (("a: 'it's'\n", "text after the closing quote of \"'it's'\" .*written ''"),
                          ("a: ['x' y]\n", "text after the closing quote"), ("a: 'x\n", "no closing quote"),
                          ('a: "C:\\data"\n', "an unknown escape '\\\\d'"), ('a: "\\x4"\n', "a bad \\\\x escape")):
        with pytest.raises(CalibrationError, match=rf"^c\.yaml:1: {message}"):
            parse_simple_yaml(text, "c.yaml")
    strings = ["it's", 'say "hi"', "both ' and \"", "C:\\data\\new", "a\\tb \\", "'lead", '"lead', "tab\tin",
               "yes", "On", "x: y", "-1", "~", "&a", "*b", "!c", "@d", "% e", "{f}", "g h", "caf\u00e9"]
    left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={f"s{i}": t for i, t in enumerate(strings)})
    path = write_camchain(tmp_path / "c.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))
    written = path.read_text()
    assert "  s0: 'it''s'\n" in written and "  s3: 'C:\\data\\new'\n" in written and "  s4: 'a\\tb \\'\n" in written
    assert "  s19: g h\n" in written and "  rostopic" not in written
    back = read_camchain(path).left.extras
    assert [back[f"s{i}"] for i in range(len(strings))] == strings
    for text in ("a\x0cb", "\x1b[0m", "a\x00"):  # (characters a YAML file cannot hold; \x0c split the line here)
        left = dataclasses.replace(MVSEC_INDOOR_FLYING_LEFT, extras={"rostopic": text})
        with pytest.raises(CalibrationError, match=r"cannot write the string .* a character a YAML file cannot hold"):
            write_camchain(tmp_path / "d.yaml", StereoCalibration(left, MVSEC_INDOOR_FLYING_RIGHT))


def test_flow_mappings_and_other_yaml_outside_the_subset_are_refused(tmp_path):
    """A flow mapping ({fx: 200, ...}) read as the string '{fx: 200', and so did an anchor, an alias, a tag
    ('!!float 1' a string) and a block scalar's '|'; a '{a: 1}' line read as key '{a'. Each is now refused naming
    the file, line and key."""
    path = tmp_path / "camchain-flow.yaml"
    path.write_text(KALIBR_SAMPLE.replace("  rostopic: /davis/left/image_raw   # a comment",
                                          "  rostopic: {topic: /davis/left}"))
    number = path.read_text().splitlines().index("  rostopic: {topic: /davis/left}") + 1
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}:{number}: rostopic: a flow mapping "
                                               r"\({key: value}\) is not supported .*indented 'key: value' lines"):
        read_camchain(path)
    for text, line, key, what in (("a: {b: 1}\n", 1, "a", "a flow mapping"),
                                  ("a:\n  {b: 1}\n", 2, "a", "a flow mapping"),
                                  ("{a: 1}\n", 1, "top level", "a flow mapping"),
                                  ("a:\n- {b: 1}\n", 2, r"a \(a sequence item\)", "a flow mapping"),
                                  ("a:\n  b: [1, [2, {c: 3}]]\n", 2, "b", r"a flow mapping \({key: value}\) in a list"),
                                  ("a: [b: 1]\n", 1, "a", "a flow mapping entry"),
                                  ("a: [x{y]\n", 1, "a", "a flow mapping"),
                                  ("a: &x 1\nb: *x\n", 1, "a", "an anchor"), ("a: *x\n", 1, "a", "an alias"),
                                  ("a: !!float 1\n", 1, "a", "a tag"), ("a: |\n  x\n", 1, "a", "a block scalar"),
                                  ("&x a: 1\n", 1, "top level", "an anchor"), ("'a': 1\n", 1, "top level",
                                                                                "a quoted key")):
        with pytest.raises(CalibrationError, match=rf"^c\.yaml:{line}: {key}: {what}"):
            parse_simple_yaml(text, "c.yaml")
    # quoted, or not first in a plain string, they are text
    assert parse_simple_yaml("a: ['{x}', '&y', 'b: c', \"*z\"]\nb: '{p}'\nc: a{b} &c\nd: [http://y]\n") == {
        "a": ["{x}", "&y", "b: c", "*z"], "b": "{p}", "c": "a{b} &c", "d": ["http://y"]}


def test_find_camchain_names_the_yaml_files_it_cannot_choose_between(tmp_path):
    """A Kalibr output folder holding camchain-<bag>.yaml and camchain-imucam-<bag>.yaml was "found 2", naming
    neither nor saying what to do; a folder holding only a .yml was "found 0"."""
    kalibr = tmp_path / "kalibr"
    kalibr.mkdir()
    for name in ("camchain-bag.yaml", "camchain-imucam-bag.yaml", "imu-bag.yaml"):
        (kalibr / name).write_text(KALIBR_SAMPLE)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(kalibr))}: expected one camchain\*\.yaml in the "
                                               r"calibration folder, found 2: camchain-bag\.yaml, "
                                               r"camchain-imucam-bag\.yaml; give the one to use, the yaml file "
                                               rf"itself \(as {re.escape(str(kalibr / 'camchain-bag.yaml'))}\)$"):
        find_camchain(kalibr)
    assert find_camchain(kalibr / "camchain-imucam-bag.yaml") == kalibr / "camchain-imucam-bag.yaml"
    yml = tmp_path / "yml"
    yml.mkdir()
    (yml / "camchain-bag.yml").write_text(KALIBR_SAMPLE)
    with pytest.raises(CalibrationError, match=r"found 0 \(it holds camchain-bag\.yml: give the file itself, or name "
                                               r"it \.yaml as Kalibr does\)$"):
        find_camchain(yml)
    assert read_camchain(find_camchain(yml / "camchain-bag.yml")).left.intrinsics == MVSEC_INDOOR_FLYING_LEFT.intrinsics


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_calib_txt_or_camchain_that_is_a_named_pipe_is_named_not_read(tmp_path):
    """read_calib_txt opened a named pipe and waited for a writer for ever (hence a process of its own here), as
    the other text readers no longer do; a camchain that is one, or a folder, was "camchain file not found"."""
    pipe = tmp_path / "calib.txt"
    os.mkfifo(pipe)
    code = (f"from eval.calibration import read_calib_txt\ntry:\n    read_calib_txt({str(pipe)!r}, (180, 240))\n"
            "except ValueError as exc:\n    print(exc)")
    done = run_python(code, "read_calib_txt")
    assert done.returncode == 0 and done.stdout == f"{pipe}: not a regular file\n", done.stderr
    from eval.calibration import read_calib_txt
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(tmp_path))}: not a regular file$"):
        read_calib_txt(tmp_path, (180, 240))
    (tmp_path / "ok.txt").write_text("\ufeff200 200 120 90 # fx fy cx cy\n")
    assert read_calib_txt(tmp_path / "ok.txt", (180, 240)).intrinsics == (200.0, 200.0, 120.0, 90.0)
    yaml_pipe = tmp_path / "camchain-pipe.yaml"
    os.mkfifo(yaml_pipe)
    for read in (read_camchain, read_camera):
        for path in (yaml_pipe, tmp_path):
            with pytest.raises(CalibrationError, match=rf"^{re.escape(str(path))}: not a regular file \(a camchain"):
                read(path)


def test_write_rectification_maps_refuses_nan_before_writing_any(tmp_path):
    """A map holding NaN/inf was written, as a file read_rectification_maps then refuses ("the map holds 1
    NaN/inf value(s)"), its partners beside it; now it is refused naming the file and the pixel, nothing written."""
    lx, ly = np.meshgrid(np.arange(5.0), np.arange(3.0))
    for bad in (np.nan, np.inf):
        ry = ly.copy()
        ry[2, 1] = bad
        with pytest.raises(CalibrationError, match=rf"^{re.escape(str(tmp_path / 's_right_y_map.txt'))}: the right y "
                                                   r"map holds 1 NaN/inf value\(s\) \(the first at x = 1, y = 2\).* "
                                                   r"no map was written$"):
            write_rectification_maps(tmp_path, "s", lx, ly, lx, ry)
        assert list(tmp_path.iterdir()) == []
    write_rectification_maps(tmp_path, "s", lx, ly, lx, ly)
    np.testing.assert_array_equal(read_rectification_maps(tmp_path, "s").right_y, ly)
