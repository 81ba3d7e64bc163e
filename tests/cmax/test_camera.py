import re
from fractions import Fraction

import numpy as np
import pytest

from cmax.camera import CameraError, PinholeCamera
from eval.calibration import MVSEC_INDOOR_FLYING_LEFT, MVSEC_INDOOR_FLYING_RIGHT

CAM = PinholeCamera(200.0, 210.0, 170.0, 125.0, (260, 346))


def test_project_backproject_roundtrip_and_hand_values():
    x, y, z = CAM.project([[1.0, -0.5, 2.0]])
    assert x[0] == pytest.approx(200.0 * 0.5 + 170.0) and y[0] == pytest.approx(210.0 * -0.25 + 125.0)
    assert z[0] == 2.0
    rng = np.random.default_rng(0)
    px, py, d = rng.uniform(0, 346, 50), rng.uniform(0, 260, 50), rng.uniform(0.5, 20, 50)
    qx, qy, qz = CAM.project(CAM.backproject(px, py, d))
    np.testing.assert_allclose(qx, px, atol=1e-9)
    np.testing.assert_allclose(qy, py, atol=1e-9)
    np.testing.assert_allclose(qz, d)
    np.testing.assert_allclose(CAM.K @ np.array([1.0, -0.5, 2.0]) / 2.0, [x[0], y[0], 1.0])


def test_from_calibration_reads_rectified_projection_and_baseline():
    left = PinholeCamera.from_calibration(MVSEC_INDOOR_FLYING_LEFT)
    p = MVSEC_INDOOR_FLYING_LEFT.projection_matrix
    assert (left.fx, left.fy, left.cx, left.cy) == (p[0, 0], p[1, 1], p[0, 2], p[1, 2])
    assert left.sensor_size == (260, 346) and left.baseline_m == pytest.approx(0.0, abs=1e-12)
    right = PinholeCamera.from_calibration(MVSEC_INDOOR_FLYING_RIGHT)
    assert 0.05 < right.baseline_m < 0.15


def test_normalize_denormalize_hand_values_and_inverse():
    """denormalize had no test: its y must be fy yn + cy (not cx), the inverse of normalize."""
    xn, yn = CAM.normalize([370.0], [20.0])
    assert xn[0] == pytest.approx(1.0) and yn[0] == pytest.approx(-0.5)
    x, y = CAM.denormalize([1.0, -0.25], [-0.5, 2.0])
    np.testing.assert_allclose(x, [370.0, 120.0])
    np.testing.assert_allclose(y, [20.0, 545.0])
    rng = np.random.default_rng(1)
    px, py = rng.uniform(0, 346, 20), rng.uniform(0, 260, 20)
    qx, qy = CAM.denormalize(*CAM.normalize(px, py))
    np.testing.assert_allclose(qx, px, atol=1e-12)
    np.testing.assert_allclose(qy, py, atol=1e-12)


def test_from_calibration_reads_fy_and_cy_from_their_own_entries():
    """MVSEC's rectified matrices have fx = fy, so reading fy from P[0, 0] passed the test above."""

    class Calibration:
        projection_matrix = np.array([[200.0, 0.0, 170.0, -20.0], [0.0, 210.0, 125.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        sensor_size = (260, 346)

    cam = PinholeCamera.from_calibration(Calibration())
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (200.0, 210.0, 170.0, 125.0)
    assert cam.baseline_m == pytest.approx(0.1)


def test_bad_input():
    for fx, fy in ((0.0, 1.0), (1.0, 0.0), (1.0, -2.0), (-1.0, 1.0)):
        with pytest.raises(CameraError, match="fx, fy > 0"):
            PinholeCamera(fx, fy, 0.0, 0.0, (10, 10))
    with pytest.raises(CameraError, match="wrong calibration"):
        CAM.check_sensor_size((180, 240))
    CAM.check_sensor_size((260, 346))
    # a camera built with its size as (width, height): the same size turned round is named as such, not as another
    # camera's calibration
    turned = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, (346, 260))
    with pytest.raises(CameraError, match=re.escape(
            "the calibration is for a 346x260 (H x W) sensor, the events are 260x346 (the same size transposed: a "
            "sensor_size is (height, width), rows first; was the camera's given as (width, height)")):
        turned.check_sensor_size((260, 346))
    with pytest.raises(CameraError, match="the events are 180x240: wrong calibration"):
        turned.check_sensor_size([np.int64(180), 240.0])
    for z in (-1.0, 0.0, np.nan):  # (Z = 0 would be a division by zero, NaN a NaN pixel)
        with pytest.raises(CameraError, match="Z > 0"):
            CAM.project([[1.0, 1.0, 2.0], [0.0, 0.0, z]])


def test_sizes_and_intrinsics_that_are_not_whole_numbers_are_refused():
    """A sensor size of 260.7 rows was truncated to 260 (and a third entry ignored): the camera then checked
    events against the wrong resolution, and check_sensor_size passed (260.5, 346) for a 260 x 346 camera."""
    for size in ((260.7, 346), (260, 346, 3), (0, 346), ("a", 346), None, ("260", "346"), "26", (True, 346)):
        with pytest.raises(CameraError, match="sensor_size must be"):
            PinholeCamera(200.0, 200.0, 170.0, 130.0, size)
    assert PinholeCamera(200.0, 200.0, 170.0, 130.0, (np.int64(260), 346.0)).sensor_size == (260, 346)
    for size in ((260.5, 346), (260, 346, 3), (float("nan"), 346)):
        with pytest.raises(CameraError, match="sensor_size must be .H, W., two positive whole numbers"):
            CAM.check_sensor_size(size)
    CAM.check_sensor_size((260.0, np.int32(346)))


def test_intrinsics_that_are_strings_or_bools_are_a_type_error_naming_the_field():
    """float() read the string "200" as an intrinsic and True as fx = 1 px."""
    good = dict(fx=200.0, fy=210.0, cx=170.0, cy=125.0, sensor_size=(260, 346), baseline_m=0.1)
    for name in ("fx", "fy", "cx", "cy", "baseline_m"):
        for bad in ("200", "a", True, np.bool_(False), None, 1 + 0j, np.array([1.0, 2.0])):
            with pytest.raises(TypeError, match=f"^PinholeCamera {name} must be a real number, got "):
                PinholeCamera(**{**good, name: bad})
    cam = PinholeCamera(np.float32(200.0), np.int64(210), 170, np.array(125.0), (260, 346), np.float64(0.1))
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m) == (200.0, 210.0, 170.0, 125.0, 0.1)
    assert all(type(v) is float for v in (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m))
    # (float() took a Fraction, as any numbers.Real: it is one still, not "no real number")
    assert PinholeCamera(Fraction(401, 2), 210.0, 170.0, 125.0, (260, 346)).fx == 200.5
