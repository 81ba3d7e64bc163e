"""Calibration: the radial-tangential (``radtan``) and ``none`` distortion models, next to MVSEC's equidistant one."""

import math

import numpy as np
import pytest

from eval.calibration import (
    MVSEC_INDOOR_FLYING_LEFT,
    CalibrationError,
    CameraCalibration,
    StereoCalibration,
    distort_radtan,
    distortion_note,
    raw_depth_ratio,
    raw_to_rectified,
    read_camchain,
    read_camera,
    rectification_maps,
    rectified_to_raw,
    undistort_radtan,
    write_camchain,
)

# ECD's shapes_* DAVIS240C calibration (OpenCV order k1, k2, p1, p2, k3), sensor 180 x 240
ECD_K = (199.092, 198.828, 132.192, 110.712)
ECD_D = (-0.368436, 0.150947, -0.000296, -0.000759, 0.0)
ECD_RES = (240, 180)
# a Kalibr radtan set (k1, k2, p1, p2) of the same kind for a DAVIS346 (made-up values of realistic size)
KALIBR_K = (256.47, 256.32, 171.86, 127.93)
KALIBR_D = (-0.3971, 0.1812, 0.00062, -0.00041)
KALIBR_RES = (346, 260)


def naive_radtan(x, y, k):
    """The textbook Brown-Conrady model, one point at a time."""
    k1, k2, p1, p2 = k[:4]
    k3 = k[4] if len(k) == 5 else 0.0
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def radtan_cam(k=ECD_K, d=ECD_D, res=ECD_RES, R=None, P=None):
    fx, fy, cx, cy = k
    P = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]]) if P is None else P
    return CameraCalibration(k, "radtan", np.array(d), res, np.eye(3) if R is None else R, P)


@pytest.mark.parametrize("k", [ECD_D, KALIBR_D, (0.1, -0.05, 0.01, 0.02, 0.003)])
def test_distort_radtan_matches_the_textbook_formula(k):
    rng = np.random.default_rng(0)
    xn, yn = rng.uniform(-1.2, 1.2, (2, 300))
    xd, yd = distort_radtan(xn, yn, k)
    want = np.array([naive_radtan(float(a), float(b), k) for a, b in zip(xn, yn, strict=True)])
    np.testing.assert_allclose(xd, want[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(yd, want[:, 1], rtol=0, atol=1e-15)
    x1, y1 = distort_radtan(0.3, -0.2, k)  # scalars too
    assert (float(x1), float(y1)) == pytest.approx(naive_radtan(0.3, -0.2, k), abs=1e-15)
    with pytest.raises(CalibrationError, match=r"radtan distortion needs 4 coefficients .* got 3"):
        distort_radtan(0.1, 0.1, k[:3])


@pytest.mark.parametrize("intr, d, res", [(ECD_K, ECD_D, ECD_RES), (KALIBR_K, KALIBR_D, KALIBR_RES)])
def test_undistort_radtan_inverts_distort_over_the_sensor(intr, d, res):
    fx, fy, cx, cy = intr
    ys, xs = np.mgrid[0:res[1], 0:res[0]].astype(np.float64)
    xd, yd = (xs - cx) / fx, (ys - cy) / fy
    xn, yn = undistort_radtan(xd, yd, d)  # every raw pixel's undistorted point
    assert np.all(np.isfinite(xn)) and np.all(np.isfinite(yn))
    bx, by = distort_radtan(xn, yn, d)
    assert np.abs(bx - xd).max() * fx < 1e-9 and np.abs(by - yd).max() * fy < 1e-9
    # undistort(distort(p)) == p on a grid over what the sensor sees (its corners bulge out with barrel distortion)
    px, py = np.meshgrid(np.linspace(xn.min(), xn.max(), 200), np.linspace(yn.min(), yn.max(), 150))
    ux, uy = undistort_radtan(*distort_radtan(px, py, d), d)
    assert np.abs(ux - px).max() * fx < 1e-9 and np.abs(uy - py).max() * fy < 1e-9
    assert distort_radtan(0.0, 0.0, d) == (0.0, 0.0) and undistort_radtan(0.0, 0.0, d) == (0.0, 0.0)


def test_undistort_radtan_is_nan_where_it_does_not_converge():
    # k1 = -0.5: r (1 - 0.5 r^2) peaks at 0.544 (r^2 = 2/3); no undistorted point gives a distorted radius of 0.6
    x, y = undistort_radtan(0.6, 0.0, (-0.5, 0.0, 0.0, 0.0))
    assert np.isnan(x) and np.isnan(y)
    # within the peak: the point inside the fold (r = 0.618), not the one beyond it (r = 1)
    x, _ = undistort_radtan(*distort_radtan(1.0, 0.0, (-0.5, 0.0, 0.0, 0.0)), (-0.5, 0.0, 0.0, 0.0))
    assert float(x) == pytest.approx((math.sqrt(5) - 1) / 2, abs=1e-12)
    # too few Newton steps for the corners of ECD's sensor: those are NaN, the centre (one step) is not
    fx, fy, cx, cy = ECD_K
    xd, yd = (np.array([0.0, cx, 239.0]) - cx) / fx, (np.array([0.0, cy, 179.0]) - cy) / fy
    x, y = undistort_radtan(xd, yd, ECD_D, iterations=1)
    assert np.isnan(x[[0, 2]]).all() and x[1] == 0.0 and y[1] == 0.0
    assert np.isfinite(undistort_radtan(xd, yd, ECD_D)[0]).all()
    with pytest.raises(CalibrationError, match=r"iterations must be >= 1"):
        undistort_radtan(xd, yd, ECD_D, iterations=0)
    with pytest.raises(CalibrationError, match=r"tol must be >= 0"):
        undistort_radtan(xd, yd, ECD_D, tol=-1.0)


@pytest.mark.parametrize("intr, d, res", [(ECD_K, ECD_D, ECD_RES), (KALIBR_K, KALIBR_D, KALIBR_RES)])
def test_radtan_rectification_round_trip_and_maps(intr, d, res):
    c, s_ = math.cos(0.01), math.sin(0.01)
    R = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])  # a small rectifying rotation
    P = np.array([[180.0, 0, 120.0, 0], [0, 180.0, 90.0, 0], [0, 0, 1, 0]])
    cal = radtan_cam(intr, d, res, R, P)
    mx, my = rectification_maps(cal)
    assert mx.shape == (res[1], res[0]) and np.isfinite(mx).all()
    ys, xs = np.mgrid[0:res[1], 0:res[0]].astype(np.float64)
    bx, by = rectified_to_raw(cal, mx, my)
    assert np.abs(bx - xs).max() < 1e-9 and np.abs(by - ys).max() < 1e-9
    # by hand, one pixel: undistort, rotate, project
    fx, fy, cx, cy = intr
    xn, yn = undistort_radtan((7.0 - cx) / fx, (11.0 - cy) / fy, d)
    ray = P[:, :3] @ R @ np.array([float(xn), float(yn), 1.0])
    assert (mx[11, 7], my[11, 7]) == pytest.approx((ray[0] / ray[2], ray[1] / ray[2]), abs=1e-12)
    ratio = raw_depth_ratio(cal)  # X_rect = R X_raw: the raw z over the rectified z
    ray_raw = np.linalg.inv(P[:, :3] @ R) @ np.array([mx[11, 7], my[11, 7], 1.0])
    assert ratio[11, 7] == pytest.approx(ray_raw[2] / (R @ ray_raw)[2], rel=1e-12)
    note = distortion_note(cal)  # a strong barrel lens: the note fires
    assert note is not None and "a lens with distortion" in note


def test_zero_radtan_and_none_are_the_pinhole():
    ys, xs = np.mgrid[0:180, 0:240].astype(np.float64)
    for model, coeffs in (("radtan", np.zeros(4)), ("radtan", np.zeros(5)), ("none", np.zeros(0)),
                          ("none", np.zeros(4))):
        cal = CameraCalibration(ECD_K, model, coeffs, ECD_RES, np.eye(3),
                                np.array([[199.092, 0, 132.192, 0], [0, 198.828, 110.712, 0], [0, 0, 1, 0]]))
        mx, my = rectification_maps(cal)
        assert np.abs(mx - xs).max() < 1e-12 and np.abs(my - ys).max() < 1e-12
        assert distortion_note(cal) is None
        np.testing.assert_array_equal(raw_depth_ratio(cal), 1.0)
    x = np.array([0.5, -1.0])
    nx, ny = raw_to_rectified(cal, x, x)
    np.testing.assert_allclose(nx, x, atol=1e-12)


@pytest.mark.parametrize("model, coeffs, message", [
    ("radtan", (0.1, 0.2, 0.3), r"distortion_coeffs: the 'radtan' distortion model takes 4 coefficients "
                                r"\(k1, k2, p1, p2; Kalibr\) or 5 \(k1, k2, p1, p2, k3; OpenCV\), got 3$"),
    ("radtan", np.zeros(8), r"the 'radtan' distortion model takes .* got 8$"),
    ("equidistant", np.zeros(5), r"distortion_coeffs: the 'equidistant' distortion model takes 4 coefficients "
                                 r"\(k1, k2, k3, k4\), got 5$"),
    ("none", (0.0, 0.01, 0.0, 0.0), r"distortion_coeffs: the 'none' distortion model takes no coefficients \(or "
                                    r"all-zero ones\), got 4 with nonzero ones$"),
    ("radtan", np.zeros((2, 2)), r"distortion_coeffs: expected a flat list of coefficients, got shape \(2, 2\)"),
    ("radtan", (0.1, np.nan, 0, 0), r"distortion_coeffs: holds NaN/inf"),
    ("fov", (0.9,), r"distortion_model: 'fov' is not supported \(supported: equidistant, radtan, none\)"),
    ("Radtan", np.zeros(4), r"distortion_model: 'Radtan' is not supported"),
    (None, np.zeros(4), r"distortion_model: None is not supported"),
])
def test_models_check_their_coefficients(model, coeffs, message):
    with pytest.raises(CalibrationError, match=message):
        CameraCalibration(ECD_K, model, coeffs, ECD_RES, None, None)


KALIBR_RADTAN = """\
cam0:
  cam_overlaps: []
  camera_model: pinhole
  distortion_coeffs: [-0.3971, 0.1812, 0.00062, -0.00041]
  distortion_model: radtan
  intrinsics: [256.47, 256.32, 171.86, 127.93]
  resolution: [346, 260]
  rostopic: /dvs/image_raw
"""


def test_a_kalibr_radtan_camchain_reads_and_writes_back(tmp_path):
    path = tmp_path / "camchain-davis.yaml"
    path.write_text(KALIBR_RADTAN)
    cam = read_camera(path)
    assert cam.distortion_model == "radtan" and cam.intrinsics == KALIBR_K and cam.resolution == KALIBR_RES
    np.testing.assert_array_equal(cam.distortion_coeffs, KALIBR_D)
    assert cam.rectification_matrix is None and cam.projection_matrix is None
    none = CameraCalibration(MVSEC_INDOOR_FLYING_LEFT.intrinsics, "none", [], (346, 260),
                             MVSEC_INDOOR_FLYING_LEFT.rectification_matrix, MVSEC_INDOOR_FLYING_LEFT.projection_matrix)
    five = radtan_cam(KALIBR_K, (*KALIBR_D, 0.01), KALIBR_RES)
    back = read_camchain(write_camchain(tmp_path / "again.yaml", StereoCalibration(none, five)))
    for a, b in ((none, back.left), (five, back.right)):
        assert b.distortion_model == a.distortion_model and b.intrinsics == a.intrinsics
        np.testing.assert_array_equal(b.distortion_coeffs, a.distortion_coeffs)
    assert back.left.distortion_coeffs.shape == (0,) and back.right.distortion_coeffs.shape == (5,)
    path.write_text(KALIBR_RADTAN.replace("distortion_coeffs: [-0.3971, 0.1812, 0.00062, -0.00041]",
                                          "distortion_coeffs: [-0.3971, 0.1812, 0.00062]"))
    with pytest.raises(CalibrationError, match=rf"{path}: cam0: distortion_coeffs: the 'radtan' distortion model "
                                               r"takes 4 coefficients .* got 3 \(line 4\)$"):
        read_camera(path)
    path.write_text(KALIBR_RADTAN.replace("camera_model: pinhole", "camera_model: omni"))
    with pytest.raises(CalibrationError, match=rf"{path}: cam0: camera_model 'omni' is not supported \(only "
                                               r"'pinhole', intrinsics \[fx, fy, cx, cy\]\)"):
        read_camera(path)


def test_monocular_rectification_is_the_undistorted_pinhole():
    from cmax.camera import PinholeCamera

    plain = CameraCalibration(ECD_K, "radtan", ECD_D, ECD_RES, None, None, extras={"rostopic": "/dvs/events"})
    done = plain.with_monocular_rectification()
    np.testing.assert_array_equal(done.rectification_matrix, np.eye(3))
    np.testing.assert_array_equal(done.projection_matrix, np.hstack([plain.K, np.zeros((3, 1))]))
    assert plain.rectification_matrix is None and plain.projection_matrix is None  # a copy
    assert done.intrinsics == plain.intrinsics and done.extras == plain.extras and done.extras is not plain.extras
    cam = PinholeCamera.from_calibration(done)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m) == (*ECD_K, 0.0) and cam.sensor_size == (180, 240)
    # its rectified pixels are the undistorted raw ones, through the same intrinsics
    fx, fy, cx, cy = ECD_K
    x, y = raw_to_rectified(done, np.array([3.0, 200.0]), np.array([5.0, 170.0]))
    xn, yn = undistort_radtan((np.array([3.0, 200.0]) - cx) / fx, (np.array([5.0, 170.0]) - cy) / fy, ECD_D)
    np.testing.assert_allclose(x, fx * xn + cx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(y, fy * yn + cy, rtol=0, atol=1e-12)
    assert MVSEC_INDOOR_FLYING_LEFT.with_monocular_rectification() is MVSEC_INDOOR_FLYING_LEFT
    # one of the two: left as it is (a P alone is the rectified camera, as cmax solve and baseline took it; an R
    # alone has no P to go with it, PinholeCamera.from_calibration's error)
    for r, p in ((np.eye(3), None), (None, 2.0 * done.projection_matrix)):
        half = CameraCalibration(ECD_K, "radtan", ECD_D, ECD_RES, r, p)
        assert half.with_monocular_rectification() is half


def test_maps_are_computed_where_the_folder_has_no_map_files(tmp_path):
    from eval.calibration import computed_rectification_maps, has_calibration_maps, write_rectification_maps

    camchain = tmp_path / "camchain-davis.yaml"
    assert not has_calibration_maps(camchain)
    (tmp_path / "notes_map.txt").write_text("1\n")  # not a rectification map's name
    assert not has_calibration_maps(camchain)
    write_rectification_maps(tmp_path, "s", np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    for name in ("s_left_x_map.txt", "s_left_y_map.txt", "s_right_x_map.txt"):
        assert has_calibration_maps(camchain)  # any one of a scene's maps: calibration_maps names what is missing
        (tmp_path / name).unlink()
    assert has_calibration_maps(camchain)
    (tmp_path / "s_right_y_map.txt").unlink()
    assert not has_calibration_maps(camchain)
    mx, my = computed_rectification_maps(MVSEC_INDOOR_FLYING_LEFT)
    ref = rectification_maps(MVSEC_INDOOR_FLYING_LEFT)
    np.testing.assert_array_equal(mx, ref[0])
    np.testing.assert_array_equal(my, ref[1])
    folded = radtan_cam(d=(-2.0, 0.0, 0.0, 0.0))  # folds back at r = 0.41: the sensor's outer pixels have no point
    with pytest.raises(CalibrationError, match=r"cam1: the calibration's radtan distortion cannot be inverted at "
                                               r"\d+ of its 43200 raw pixels \(the first at x = 0, y = 0\)"):
        computed_rectification_maps(folded, "cam1")


def test_intrinsics_must_be_four_real_numbers():
    """np.asarray(intrinsics, float) took True as fx = 1 px, the string "200" as 200 and a (2, 2) array as four."""
    p = np.array([[200.0, 0, 100.0, 0], [0, 200.0, 90.0, 0], [0, 0, 1, 0]])
    for bad in ((True, 200.0, 100.0, 90.0), (200.0, np.bool_(True), 100.0, 90.0), ("200", 200.0, 100.0, 90.0),
                (200.0, 200.0, 100.0 + 0j, 90.0), "2001", np.array([[200.0, 200.0], [100.0, 90.0]]),
                (200.0, 200.0, 100.0), ((200.0, 1.0), 200.0, 100.0, 90.0), 200.0, None,
                (200.0, 200.0, np.nan, 90.0), (0.0, 200.0, 100.0, 90.0)):
        with pytest.raises(CalibrationError, match=r"intrinsics: expected \(fx, fy, cx, cy\), four real numbers with "
                                                   r"fx, fy > 0, got "):
            CameraCalibration(bad, "none", [], (240, 180), np.eye(3), p)
    for good in ((np.float64(200.0), np.int64(200), np.float32(100.0), 90), np.array([200.0, 200.0, 100.0, 90.0]),
                 [200, 200, 100, 90]):
        cal = CameraCalibration(good, "none", [], (240, 180), np.eye(3), p)
        assert cal.intrinsics == (200.0, 200.0, 100.0, 90.0) and all(type(v) is float for v in cal.intrinsics)


def test_a_singular_projection_matrix_is_refused(tmp_path):
    """rectified_to_raw inverted P[:, :3]: a singular one ended in numpy's bare LinAlgError ('Singular matrix')."""
    message = (r"projection_matrix: its left 3 x 3 block is singular \(condition number inf\), so no rectified pixel "
               r"can be mapped back to a ray; a rectified camera's is \[\[fx, 0, cx\], \[0, fy, cy\], \[0, 0, 1\]\]")
    for p in (np.zeros((3, 4)), np.array([[200.0, 0, 100.0, 0], [0, 200.0, 90.0, 0], [0, 0, 0, 0]]),
              np.array([[200.0, 0, 100.0, 0], [400.0, 0, 200.0, 0], [0, 0, 1, 0]])):  # (rank 2)
        with pytest.raises(CalibrationError, match=r"projection_matrix: its left 3 x 3 block is singular"):
            CameraCalibration(ECD_K, "radtan", ECD_D, ECD_RES, np.eye(3), p)
    with pytest.raises(CalibrationError, match=message):
        CameraCalibration(ECD_K, "radtan", ECD_D, ECD_RES, np.eye(3), np.zeros((3, 4)))
    path = tmp_path / "camchain-z.yaml"
    path.write_text(KALIBR_RADTAN + "  rectification_matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n"
                    "  projection_matrix: [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]\n")
    with pytest.raises(CalibrationError, match=rf"{path}: cam0: " + message):
        read_camera(path)
    ok = radtan_cam()  # a rectified camera's is well conditioned
    assert np.linalg.cond(ok.projection_matrix[:, :3]) < 1e4
    assert np.isfinite(rectified_to_raw(ok, 10.0, 20.0)).all()


def test_undistort_radtan_far_from_the_centre_is_not_nan_for_float64_rounding():
    """The residual test is relative beyond a normalised radius of 1: at radii of 1e3 (a long-focal-length crop,
    or points far outside) float64 leaves residuals of about 1e-16 x 1e3, and an absolute 1e-12 called one of
    these 1,000 points a failure (NaN)."""
    from eval.calibration import distort_radtan, undistort_radtan

    rng = np.random.default_rng(0)
    k = (1e-8, 0.0, 1e-7, -2e-7)
    xn, yn = rng.uniform(-3e3, 3e3, 1000), rng.uniform(-3e3, 3e3, 1000)
    x, y = undistort_radtan(*distort_radtan(xn, yn, k), k)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
    np.testing.assert_allclose(x, xn, rtol=1e-12)
    np.testing.assert_allclose(y, yn, rtol=1e-12)
