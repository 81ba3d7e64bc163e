"""The window's rotation from a gyroscope (cmax.gyro) and the egomotion solvers holding it fixed."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmax.camera import PinholeCamera
from cmax.egomotion import EgomotionConfig, EgomotionSolver
from cmax.gyro import NO_GYRO, GyroError, GyroRotation, estimate_bias, still_start
from cmax.motion_models import rigid_flow_dense
from cmax.stereo import StereoEgomotionSolver
from tests.cmax.test_egomotion import CAM, SHAPE, _angle_deg, _field_window


def test_mean_rate_of_constant_ramp_and_curved_signals():
    ts = np.linspace(0.0, 1.0, 101)
    const = GyroRotation(np.tile([0.1, -0.2, 0.3], (101, 1)), ts)
    np.testing.assert_allclose(const(0.123, 0.456), [0.1, -0.2, 0.3], rtol=1e-12)
    # a linear ramp: its mean over [a, b] is the rate at the middle, wherever the ends fall between samples
    ramp = np.stack([ts, 2 * ts, -ts], axis=1)
    g = GyroRotation(ramp, ts)
    np.testing.assert_allclose(g(0.2345, 0.8765), 0.5 * (0.2345 + 0.8765) * np.array([1.0, 2.0, -1.0]), rtol=1e-12)
    # a curved signal: the mean of the samples' piecewise-linear interpolant, against a dense quadrature of it
    sparse = np.linspace(0.0, 1.0, 23)
    sig = np.stack([np.sin(7 * sparse), np.cos(3 * sparse), sparse ** 2], axis=1)
    g = GyroRotation(np.concatenate([np.zeros((23, 3)), sig], axis=1), sparse)  # (K, 6) rows: the last three
    a, b = 0.137, 0.711
    fine = np.linspace(a, b, 200001)
    dense = np.stack([np.interp(fine, sparse, sig[:, i]) for i in range(3)], axis=1)
    np.testing.assert_allclose(g(a, b), np.trapezoid(dense, fine, axis=0) / (b - a), rtol=1e-8, atol=1e-10)
    # a window of zero length: the interpolated rate there
    np.testing.assert_allclose(g(a, a), [np.interp(a, sparse, sig[:, i]) for i in range(3)], rtol=1e-12)


def _trapezoid_mean(ts, rates, a, b):
    """The naive reference: the samples' trapezoids clipped to [a, b] (each clipped end's rate interpolated on
    its sample interval), summed interval by interval, over b - a."""
    total = np.zeros(3)
    for i in range(ts.size - 1):
        lo, hi = max(ts[i], a), min(ts[i + 1], b)
        if hi <= lo:
            continue
        f_lo, f_hi = (lo - ts[i]) / (ts[i + 1] - ts[i]), (hi - ts[i]) / (ts[i + 1] - ts[i])
        r_lo = (1 - f_lo) * rates[i] + f_lo * rates[i + 1]
        r_hi = (1 - f_hi) * rates[i] + f_hi * rates[i + 1]
        total += 0.5 * (r_lo + r_hi) * (hi - lo)
    return total / (b - a)


@pytest.mark.parametrize("origin", [0.0, 1506117900.0])  # (MVSEC's imu_ts are ROS times of about 1.5e9 s)
def test_mean_rate_against_a_naive_clipped_trapezoid(origin):
    """Irregular samples (jittered 1 kHz, some intervals ten times longer), a rotation, a bias and a clock shift:
    the window's mean rate is ``R (gyro - bias)`` integrated by the naive clipped trapezoids of the IMU's
    samples over ``[t0 + shift, t1 + shift]``, for windows whose ends fall between samples, on samples, or
    inside one interval, at a recording's start and end; a window the samples do not reach has none."""
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.8e-3, 1.2e-3, 400)
    steps[rng.choice(400, 8, replace=False)] *= 10
    ts = origin + 5.0 + np.concatenate([[0.0], np.cumsum(steps)])
    raw = np.cumsum(rng.normal(0.0, 0.05, (ts.size, 3)), axis=0) + [0.4, -0.2, 0.1]
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    bias, shift = np.array([0.01, -0.03, 0.02]), -0.0123
    g = GyroRotation(raw, ts, rotation=R, bias=bias, time_shift_s=shift, max_gap_s=np.inf)
    rates = (raw - bias) @ R.T
    cam = ts - shift  # the samples' times on the camera's clock
    windows = [(cam[0], cam[-1]), (cam[0], cam[7]), (cam[-9], cam[-1]), (cam[10], cam[11]),
               (cam[20] + 1e-4, cam[20] + 3e-4), (cam[30], cam[30] + 4e-4)]
    windows += [tuple(np.sort(rng.uniform(cam[0], cam[-1], 2))) for _ in range(40)]
    tol = 1e-9 if origin == 0.0 else 2e-6  # (times near 1.5e9 s are 2.4e-7 s apart)
    for t0, t1 in windows:
        ref = _trapezoid_mean(ts, rates, t0 + shift, t1 + shift)
        np.testing.assert_allclose(g(t0, t1), ref, rtol=0, atol=tol, err_msg=f"[{t0!r}, {t1!r}]")
    assert g(cam[0] - 1e-3, cam[5]) is None and g(cam[-5], cam[-1] + 1e-3) is None


def test_frame_bias_time_shift_and_coverage():
    ts = np.linspace(10.0, 11.0, 51)
    rate = np.array([0.3, -0.1, 0.05])
    R = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    bias = np.array([0.01, 0.02, -0.03])
    g = GyroRotation(np.tile(rate + bias, (51, 1)), ts, rotation=R, bias=bias)
    np.testing.assert_allclose(g(10.2, 10.3), R @ rate, rtol=1e-12)
    # t_imu = t_cam + shift: a camera window at [0.2, 0.3] reads the IMU at [10.2, 10.3]
    ramp = GyroRotation(np.stack([ts, ts, ts], axis=1), ts, time_shift_s=10.0)
    np.testing.assert_allclose(ramp(0.2, 0.3), [10.25] * 3, rtol=1e-12)
    assert ramp.covers(0.0, 1.0) and not ramp.covers(-0.01, 0.5) and not ramp.covers(0.5, 1.01)
    assert ramp(-0.01, 0.5) is None and ramp(0.5, 1.01) is None
    s = g.settings()
    assert s["rotation_source"] == "gyro" and s["gyro_bias_rad_per_s"] == pytest.approx(bias.tolist())
    np.testing.assert_allclose(s["imu_to_camera_rotation"], R)


def test_a_window_meeting_a_gap_in_the_samples_has_no_rate():
    """An IMU dropout (no samples for 0.2 s): a window inside it or across it was given the straight line between
    the samples on either side, as if measured. Such a window now has none (the solver flags it no_gyro); the
    windows around it keep theirs, and max_gap_s = inf bridges the gap as before. Against a naive rule: the
    sample intervals a window [a, b] meets (those overlapping it; the one holding a zero-length window's instant)."""
    ts = np.concatenate([np.arange(0.0, 0.5, 0.001), np.arange(0.7, 1.2, 0.001)])  # 1 kHz, 0.5-0.7 s missing
    g = GyroRotation(np.tile([0.1, 0.2, 0.3], (ts.size, 1)), ts)
    assert g.max_gap_s == 0.05 and g.settings()["max_gap_s"] == 0.05
    assert g.longest_gap() == pytest.approx((0.201, 0.499))

    def naive(a, b):
        if not (ts[0] <= a and b <= ts[-1]):
            return False
        # (an instant on a sample is that sample's own rate: no interval is met)
        meets = [(ts[i] < b and ts[i + 1] > a) or (a == b and ts[i] < a < ts[i + 1]) for i in range(ts.size - 1)]
        return all(ts[i + 1] - ts[i] <= 0.05 for i in range(ts.size - 1) if meets[i])

    rng = np.random.default_rng(0)
    spans = [(0.1, 0.2), (0.45, 0.499), (0.45, 0.5), (0.55, 0.6), (0.4, 0.8), (0.699, 0.75), (0.7, 0.75), (0.6, 0.6),
             (0.499, 0.499), (0.7, 0.7)] + [tuple(sorted(rng.uniform(0.0, 1.2, 2))) for _ in range(300)]
    for a, b in spans:
        assert g.covers(a, b) == naive(a, b), (a, b)
        assert (g(a, b) is None) == (not naive(a, b))
    assert g(0.55, 0.6) is None and g(0.4, 0.8) is None
    np.testing.assert_allclose(g(0.1, 0.2), [0.1, 0.2, 0.3])
    bridged = GyroRotation(g._gyro, ts, max_gap_s=np.inf)
    np.testing.assert_allclose(bridged(0.55, 0.6), [0.1, 0.2, 0.3])
    assert g.with_bias([0.0, 0.0, 0.01]).max_gap_s == 0.05  # (kept by a new bias)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(GyroError, match="max_gap_s must be > 0 seconds"):
            GyroRotation(g._gyro, ts, max_gap_s=bad)


def test_bad_samples_and_settings():
    ts = np.linspace(0.0, 1.0, 5)
    ok = np.zeros((5, 3))
    with pytest.raises(GyroError, match=r"gyro: expected \(K, 3\) rates or \(K, 6\) IMU rows"):
        GyroRotation(np.zeros((5, 4)), ts)
    with pytest.raises(GyroError, match="one per gyro sample"):
        GyroRotation(ok, ts[:4])
    with pytest.raises(GyroError, match="at least two samples"):
        GyroRotation(ok[:1], ts[:1])
    bad = ok.copy()
    bad[2, 1] = np.nan
    with pytest.raises(GyroError, match="1 of 5 samples hold NaN/inf"):
        GyroRotation(bad, ts)
    with pytest.raises(GyroError, match=r"increase strictly \(ts\[1\] = 0.5, ts\[2\] = 0.5\)$"):
        GyroRotation(ok, [0.0, 0.5, 0.5, 0.7, 1.0])
    with pytest.raises(GyroError, match="rotation: expected a"):
        GyroRotation(ok, ts, rotation=2 * np.eye(3))
    with pytest.raises(GyroError, match="rotation: expected a"):
        GyroRotation(ok, ts, rotation=np.diag([1.0, 1.0, -1.0]))
    # a rotation written with six decimals (a camchain's T_cam_imu, a rectification_matrix) is one, as cmax.se3's
    # checks take it (np.allclose(R^T R, I, atol=1e-6) refused this one, 1.05e-6 off); a sheared one is not
    six = np.round(Rotation.random(random_state=5).as_matrix(), 6)
    assert 1e-6 < np.abs(six.T @ six - np.eye(3)).max() < 1e-5
    np.testing.assert_array_equal(GyroRotation(ok, ts, rotation=six).rotation, six)
    with pytest.raises(GyroError, match=r"rotation: expected a \(3, 3\) rotation matrix \(R\^T R = I within 1e-05"):
        GyroRotation(ok, ts, rotation=np.eye(3) + [[0.0, 1e-4, 0.0], [0.0] * 3, [0.0] * 3])
    with pytest.raises(GyroError, match="bias: expected three finite"):
        GyroRotation(ok, ts, bias=[0.0, 1.0])
    # a bias of 1e300 rad/s (a typo of --gyro-bias) was taken: the known rotation's flow put every event off the
    # canvas and the window was "ok" at a loss of 0; 10 rad/s (570 deg/s) is no MEMS gyro's bias
    for bad in ([1e300, 0.0, 0.0], [0.0, -10.5, 0.0]):
        with pytest.raises(GyroError, match=r"bias: expected at most 10 rad/s on each axis \(MEMS gyros' biases"):
            GyroRotation(ok, ts, bias=bad)
    np.testing.assert_array_equal(GyroRotation(ok, ts, bias=[10.0, -10.0, 0.5]).bias, [10.0, -10.0, 0.5])
    with pytest.raises(GyroError, match="time_shift_s must be finite"):
        GyroRotation(ok, ts, time_shift_s=float("nan"))
    with pytest.raises(GyroError, match="before its start"):
        GyroRotation(ok, ts)(0.5, 0.4)
    for bounds in ((float("nan"), 0.4), (0.1, float("nan")), (0.1, float("inf"))):  # (NaN: 'before its start')
        with pytest.raises(GyroError, match="window bounds must be finite"):
            GyroRotation(ok, ts)(*bounds)
    # samples that are no real numbers: numeric strings were read, complex parts dropped, bools taken as 0 / 1
    for name, args in (("gyro", (ok.astype(str), ts)), ("gyro", (ok + 1j, ts)), ("gyro", (ok > 0, ts)),
                       ("ts", (ok, ts.astype(str))), ("gyro", (ok.astype(object), ts))):
        with pytest.raises(GyroError, match=f"{name}: expected real numbers, got"):
            GyroRotation(*args)
    # settings and bounds that are no real numbers (float() read "0.1" and True; None and arrays were its errors)
    for bad in ("0.1", True, None, np.array([0.1, 0.2])):
        with pytest.raises(TypeError, match="time_shift_s must be a real number"):
            GyroRotation(ok, ts, time_shift_s=bad)
        with pytest.raises(TypeError, match="t0_s must be a real number"):
            GyroRotation(ok, ts)(bad, 0.5)
        with pytest.raises(TypeError, match="t1_s must be a real number"):
            GyroRotation(ok, ts).covers(0.1, bad)
        with pytest.raises(TypeError, match="t0_s must be a real number"):
            GyroRotation(ok, ts).still_bias(bad, 0.5)
    for bad in (np.nan, "ten", 2.5):
        with pytest.raises(TypeError, match="min_samples must be an integer"):
            GyroRotation(ok, ts).still_bias(0.0, 1.0, bad)
    assert GyroRotation(ok.astype(np.int64), np.arange(5), max_gap_s=np.inf)(1, 3).tolist() == [0.0, 0.0, 0.0]  # (ints)


def _box_scene():
    """The camera moving forward and sideways past a near box before a far wall (test_egomotion's scene)."""
    w_true = np.array([0.005, 0.01, -0.01])
    v_true = np.array([0.6, 0.0, 0.8])
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = np.where((abs(xx - 120) < 50) & (abs(yy - 90) < 40), 0.12, 0.03)
    return w_true, v_true, rho, rigid_flow_dense(CAM, w_true, v_true, rho)


def test_monocular_solve_holds_a_known_rotation():
    """With the true rotation given, the direction the monocular solve finds is within a few degrees (measured
    0.5-1.8 deg over dither seeds 0-4, 2026-12-15) where the joint solve stays 21-26 deg off (the rotation /
    translation trade-off); the rotation is returned exactly as given."""
    w_true, v_true, _, flow = _box_scene()
    ev = _field_window(flow, seed=3)
    free, known = [], []
    for seed in (0, 1, 2):
        config = EgomotionConfig(dither_seed=seed)
        r = EgomotionSolver(CAM, config, rotation_source=lambda t0, t1: w_true).solve(ev, 0.0, 1.0)
        assert r.status == "ok"
        np.testing.assert_allclose(r.angular_velocity_rad_per_s, w_true, rtol=1e-12)
        known.append(_angle_deg(r.linear_velocity, v_true))
        free.append(_angle_deg(EgomotionSolver(CAM, config).solve(ev, 0.0, 1.0).linear_velocity, v_true))
    assert max(known) < 4.0 and min(free) > 15.0
    # the sweep start keeps the given rotation too
    r = EgomotionSolver(CAM, EgomotionConfig(rigid_init="sweep"), rotation_source=lambda t0, t1: w_true).solve(
        ev, 0.0, 1.0)
    np.testing.assert_allclose(r.angular_velocity_rad_per_s, w_true, rtol=1e-12)


def test_stereo_solve_holds_a_known_rotation():
    w_true, v_true, rho, flow = _box_scene()
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
    left = _field_window(flow, seed=4)
    right = _field_window(flow, seed=4, shift_x=CAM.fx * 1.0 * rho)
    wrong = w_true + np.array([0.0, 0.004, 0.0])  # a biased gyro: held all the same
    for given, bound in ((w_true, 2.0), (wrong, None)):
        r = StereoEgomotionSolver(CAM, right_cam, right, rotation_source=lambda t0, t1, g=given: g).solve(
            left, 0.0, 1.0)
        assert r.status == "ok" and r.extras["stereo_motion_refined"] == 1
        np.testing.assert_allclose(r.angular_velocity_rad_per_s, given, rtol=1e-12)
        if bound is not None:  # measured 0.2-0.8 deg over dither seeds 0-2, speed 0.990-0.995 m/s
            assert _angle_deg(r.linear_velocity, v_true) < bound
            assert np.linalg.norm(r.linear_velocity) == pytest.approx(1.0, rel=0.05)


def test_stereo_static_path_holds_the_known_rotation():
    """A window the monocular solve calls ``no_motion`` (it misses the motion of sparse windows) is refined from
    rest on its matched depth; with a gyro the rotation held there is the gyro's, not the rest's zero (which
    left such a window ``ok`` with no rotation at all)."""
    w_true, _, rho, flow = _box_scene()
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
    left = _field_window(flow, seed=4)
    right = _field_window(flow, seed=4, shift_x=CAM.fx * 1.0 * rho)
    solver = StereoEgomotionSolver(CAM, right_cam, right, rotation_source=lambda t0, t1: w_true)
    solve = solver.mono.solve

    def missed(events, t0_s, t1_s):  # the monocular answer of a window whose motion it missed
        r = solve(events, t0_s, t1_s)
        return replace(r, status="no_motion", angular_velocity_rad_per_s=np.zeros(3), linear_velocity=np.zeros(3),
                       inverse_depth=np.zeros_like(r.inverse_depth), flow_px_per_s=np.zeros_like(r.flow_px_per_s),
                       loss_after=r.loss_before)

    solver.mono.solve = missed
    r = solver.solve(left, 0.0, 1.0)
    assert r.status == "ok" and r.extras["stereo_motion_refined"] == 1
    np.testing.assert_allclose(r.angular_velocity_rad_per_s, w_true, rtol=1e-9)
    # the refinement itself takes the gyro's rate whatever start it is given, and declines a window without one
    off = r.linear_velocity * 0.7 + np.array([0.1, 0.0, 0.0])
    out = solver._refine_motion(left, 0.0, 1.0, r.inverse_depth, np.array([0.03, -0.02, 0.01]), off)
    assert out is not None
    np.testing.assert_allclose(out[0], w_true, rtol=1e-9)
    solver.mono.rotation_source = lambda t0, t1: None
    assert solver._refine_motion(left, 0.0, 1.0, r.inverse_depth, w_true, r.linear_velocity) is None


def test_windows_without_a_rotation_are_flagged_and_bad_sources_refused():
    _, _, _, flow = _box_scene()
    ev = _field_window(flow, seed=3, steps=10)
    r = EgomotionSolver(CAM, rotation_source=lambda t0, t1: None).solve(ev, 0.0, 1.0)
    assert r.status == NO_GYRO and np.all(np.isnan(r.angular_velocity_rad_per_s))
    with pytest.raises(ValueError, match=r"rotation_source gave \[nan, 0.0, 0.0\] for the window"):
        EgomotionSolver(CAM, rotation_source=lambda t0, t1: [np.nan, 0.0, 0.0]).solve(ev, 0.0, 1.0)
    with pytest.raises(ValueError, match="expected three finite"):
        EgomotionSolver(CAM, rotation_source=lambda t0, t1: [0.0, 0.0]).solve(ev, 0.0, 1.0)
    with pytest.raises(TypeError, match="rotation_source must be callable"):
        EgomotionSolver(CAM, rotation_source=np.zeros(3))
    # a GyroRotation is such a source: the window it does not cover is flagged
    g = GyroRotation(np.zeros((3, 3)), [2.0, 3.0, 4.0])
    assert EgomotionSolver(CAM, rotation_source=g).solve(ev, 0.0, 1.0).status == NO_GYRO


def test_a_window_without_motion_keeps_the_known_rotation():
    """``no_motion`` (the loss does not fall): without a gyro every velocity is zero; with one the angular
    velocity is still the gyro's (a trajectory through such windows keeps turning), the linear one zero, the
    flow that rotation's field and ``loss_after`` that flow's loss."""
    from cmax.motion_models import DenseRigidBasis
    from cmax.synthetic import make_window

    win = make_window("static", SHAPE, seed=0)
    rate = np.array([0.002, -0.003, 0.001]) / (win.t1_s - win.t0_s)  # a fraction of a pixel per window
    free = EgomotionSolver(CAM).solve(win.events, win.t0_s, win.t1_s)
    solver = EgomotionSolver(CAM, rotation_source=lambda t0, t1: rate)
    r = solver.solve(win.events, win.t0_s, win.t1_s)
    assert free.status == r.status == "no_motion"
    assert np.all(free.angular_velocity_rad_per_s == 0) and free.loss_after == free.loss_before
    np.testing.assert_allclose(r.angular_velocity_rad_per_s, rate, rtol=1e-12)
    assert np.all(r.linear_velocity == 0) and np.all(r.inverse_depth == 0)
    np.testing.assert_allclose(r.flow_px_per_s, DenseRigidBasis(CAM).flow(rate, dtype=np.float32), rtol=1e-6)
    assert np.any(r.flow_px_per_s != 0) and r.loss_after != r.loss_before
    # loss_after is the full-resolution score of that rotation's flow (per window: the rate times the duration)
    from cmax.motion_models import RotationField

    full, xs, ys, _ = solver._full_loss(solver._prepare(win.events, win.t0_s, win.t1_s))
    assert r.loss_after == pytest.approx(full(*RotationField(CAM, xs, ys).flow(rate * (win.t1_s - win.t0_s))),
                                         rel=1e-12)


def test_bias_estimate_from_vision_rates():
    """The median over windows of gyro - vision (camera frame), turned back into the IMU frame; windows the IMU
    does not cover or without a vision rate are left out."""
    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec([0.1, 0.3, -0.2]).as_matrix()
    bias = np.array([0.02, -0.01, 0.015])
    ts = np.linspace(0.0, 2.0, 2001)
    true_imu = np.stack([np.sin(ts), np.cos(2 * ts), 0.3 * ts], axis=1)  # the IMU frame's true rate
    gyro = GyroRotation(true_imu + bias, ts, rotation=R)
    spans = [(a, a + 0.05) for a in np.linspace(0.0, 1.9, 40)]
    truth = np.array([GyroRotation(true_imu, ts, rotation=R)(a, b) for a, b in spans])
    vision = truth + rng.normal(0.0, 0.002, truth.shape)  # an unbiased vision estimate of each window's rate
    vision[5] = np.nan
    est = estimate_bias(gyro, spans + [(2.5, 2.6)], np.concatenate([vision, [[0.0, 0.0, 0.0]]]))
    np.testing.assert_allclose(est, bias, atol=0.0015)
    again, stderr, used = estimate_bias(gyro, spans + [(2.5, 2.6)], np.concatenate([vision, [[0.0, 0.0, 0.0]]]),
                                        with_error=True)
    np.testing.assert_array_equal(again, est)
    assert used == 39  # 41 windows less the one without a vision rate and the one the IMU does not cover
    # the standard error of the medians of N(0, 0.002) scatter: sqrt(pi / 2) 0.002 / sqrt(39) per axis
    assert stderr == pytest.approx(np.sqrt(3 * np.pi / 2) * 0.002 / np.sqrt(39), rel=0.35)
    # a naive reference: the spread of the median over many such draws
    meds = [np.median(truth[:39] + rng.normal(0.0, 0.002, (39, 3)) - truth[:39], axis=0) for _ in range(2000)]
    assert stderr == pytest.approx(float(np.linalg.norm(np.std(meds, axis=0))), rel=0.35)
    # one window has no scatter to measure the error by: its standard error is unbounded, not 0
    one, one_err, one_used = estimate_bias(gyro, spans[:1], vision[:1], with_error=True)
    assert one_used == 1 and one_err == np.inf and np.all(np.isfinite(one))
    # the corrected gyro gives the true rates
    np.testing.assert_allclose(gyro.with_bias(est)(0.3, 0.4), GyroRotation(true_imu, ts, rotation=R)(0.3, 0.4),
                               atol=0.0015)
    with pytest.raises(GyroError, match="no window has both"):
        estimate_bias(gyro, [(2.5, 2.6)], [[0.0, 0.0, 0.0]])
    with pytest.raises(GyroError, match=r"vision_rates: expected \(2, 3\)"):
        estimate_bias(gyro, spans[:2], np.zeros((3, 3)))
    # windows that are no (t0_s, t1_s) pairs were bare unpacking or iteration errors, a gyro that is none
    # "object is not callable"
    for bad in ([(0.1, 0.2, 0.3)], 5, [("a", "b")], [(0.1, 0.2), (0.3,)], [0.1, 0.2]):
        with pytest.raises(GyroError, match=r"windows: expected \(t0_s, t1_s\) pairs of real numbers"):
            estimate_bias(gyro, bad, np.zeros((1, 3)))
    with pytest.raises(TypeError, match="gyro must be a GyroRotation, got ndarray"):
        estimate_bias(np.zeros((3, 3)), spans[:1], vision[:1])
    # an array of windows, a generator of them: as the list
    np.testing.assert_array_equal(estimate_bias(gyro, np.array(spans), vision), estimate_bias(gyro, spans, vision))
    np.testing.assert_array_equal(estimate_bias(gyro, iter(spans), vision), estimate_bias(gyro, spans, vision))


def test_still_start_finds_a_still_span_and_no_other():
    """The first blocks whose mean rate is the first block's within its noise: a still start of 0.6 s before a
    slow turn (0.1 rad/s^2, the 50 ms blocks' means then drift by 0.005 rad/s per block), with the MPU-6150's
    white noise and a bias; a camera that moves from the start has none; a recording still throughout is still
    all along."""
    rng = np.random.default_rng(0)
    ts = 100.0 + np.arange(2000) / 1000.0
    rel = ts - ts[0]
    bias = np.array([0.02, -0.01, 0.015])
    noise = rng.normal(0.0, np.deg2rad(0.005) * np.sqrt(1000.0), (ts.size, 3))
    turn = np.stack([0.1 * np.maximum(rel - 0.6, 0.0), np.zeros_like(rel), np.zeros_like(rel)], axis=1)
    assert still_start(turn + bias + noise, ts) == pytest.approx(0.6, abs=0.051)
    # the same with (K, 6) IMU rows
    rows = np.concatenate([np.zeros((ts.size, 3)), turn + bias], axis=1)
    assert still_start(rows, ts) == pytest.approx(0.6, abs=0.051)
    moving = np.stack([np.sin(3 * rel), np.cos(2 * rel), 0.2 * rel], axis=1)
    assert still_start(moving + bias + noise, ts) == 0.0
    assert still_start(bias + noise, ts) == pytest.approx(rel[-1])
    # under min_s, or samples too sparse for its blocks: no still start
    short = np.stack([0.5 * np.maximum(rel - 0.1, 0.0), np.zeros_like(rel), np.zeros_like(rel)], axis=1)
    assert still_start(short + bias, ts) == 0.0
    assert still_start(bias + noise[:5], ts[:5] * 100) == 0.0


def test_still_start_of_bad_samples_is_none():
    """IMU samples ``cmax solve --gyro`` refuses (NaN/inf, times that do not increase) have no still start (they
    made ``cmax info`` fail with an IndexError), and a long gap in the times does not make a block per 50 ms of
    it (a time of 1e12 s asked for 146 TiB)."""
    ts = 100.0 + np.arange(400) / 1000.0
    still = np.tile([0.02, -0.01, 0.015], (ts.size, 1))
    assert still_start(still, ts) == pytest.approx(0.399)
    for k in (0, 200, -1):
        bad = ts.copy()
        bad[k] = np.nan
        assert still_start(still, bad) == 0.0
        rates = still.copy()
        rates[k, 1] = np.inf
        assert still_start(rates, ts) == 0.0
    assert still_start(still, ts[::-1]) == 0.0
    dup = ts.copy()
    dup[11] = dup[10]
    assert still_start(still, dup) == 0.0
    gap = ts.copy()
    gap[-1] = 1e12
    assert still_start(still, gap) == pytest.approx(0.4)  # its eight blocks before the gap
    # block numbers beyond int64 (a gap of 1e15 s in 1 ns blocks, a block of 1e-300 s) were an IndexError
    huge = np.array([0.0, 0.01, 0.02, 0.03, 1e15, 2e15])
    assert still_start(np.zeros((6, 3)), huge, 1e-9) == 0.0  # (one sample per block)
    assert still_start(still, ts, 1e-300) == 0.0
    # two still blocks of two samples, one of one, then a gap of 5e20 blocks
    tiny = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 1e15 * 2.0**20]) * 2.0**-20
    assert still_start(np.zeros((6, 3)), tiny, 2.0**-19, 0.0) == pytest.approx(2.0**-18, abs=1e-9)


def test_a_gap_of_exactly_max_gap_s_is_bridged_and_still_spans_are_closed():
    """A gap between two samples of exactly ``max_gap_s`` is no gap (``<=``), for a window and an instant in it;
    ``still_bias`` takes the samples at both ends of its span, and needs two of them whatever ``min_samples``."""
    ts = np.array([0.0, 0.25, 0.5, 1.0])
    rates = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    g = GyroRotation(rates, ts, max_gap_s=0.5)
    assert g.covers(0.6, 0.9) and g.covers(0.75, 0.75)
    np.testing.assert_allclose(g(0.6, 0.9), [0.3, 0.0, 0.0])
    np.testing.assert_allclose(g(0.75, 0.75), [0.3, 0.0, 0.0])
    shorter = GyroRotation(rates, ts, max_gap_s=0.4999)
    assert not shorter.covers(0.6, 0.9) and not shorter.covers(0.75, 0.75)
    mean, spread, n = g.still_bias(0.25, 0.5, min_samples=2)
    assert n == 2
    np.testing.assert_allclose(mean, [0.2, 0.0, 0.0])
    assert spread == pytest.approx(0.1)
    with pytest.raises(GyroError, match=r"holds 1 gyro samples .* at least 2 are needed"):
        g.still_bias(0.2, 0.3, min_samples=1)
