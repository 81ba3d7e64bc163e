"""The right window in the stereo motion refinement: the right camera's rigid flow, its view of the left
depth, and the joint refinement on a synthetic pair whose right events follow the right camera's motion."""

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.motion_models import rigid_flow_dense
from cmax.stereo import StereoEgomotionSolver, rigid_linear_bases
from tests.cmax.test_egomotion import CAM, SHAPE, _angle_deg, _field_window


def _skew(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@pytest.mark.parametrize("baseline", [0.0, 0.3])
def test_rigid_linear_bases_match_projected_points(baseline):
    """The flow of static points seen by a camera at (b, 0, 0) of the moving left camera, by central
    differences of their projections (dX/dt = -v - w x X in the left frame, X_cam = X - B)."""
    rng = np.random.default_rng(0)
    cam = PinholeCamera(210.0, 190.0, 60.0, 45.0, (90, 120), baseline_m=baseline)
    n = 50
    pts = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 8, n)], axis=1)
    w = np.array([0.3, -0.5, 0.8])
    v = np.array([0.4, -0.2, 1.1])
    big_b = np.array([baseline, 0.0, 0.0])

    def project(t):
        # exact motion for a short time t: X(t) = exp(-t [w]x) X - t v (first order is enough at h = 1e-5)
        rot = np.eye(3) - t * _skew(w) + 0.5 * t * t * _skew(w) @ _skew(w)
        x = pts @ rot.T - t * v - big_b
        return cam.fx * x[:, 0] / x[:, 2] + cam.cx, cam.fy * x[:, 1] / x[:, 2] + cam.cy

    h = 1e-5
    (xp, yp), (xm, ym), (x0, y0) = project(h), project(-h), project(0.0)
    fd_u, fd_v = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
    rho = 1.0 / (pts[:, 2])
    wu, wv = rigid_linear_bases(cam, x0, y0, rho, baseline)
    theta = np.concatenate([w, v])
    np.testing.assert_allclose(wu @ theta, fd_u, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(wv @ theta, fd_v, rtol=1e-6, atol=1e-6)
    if baseline:  # the w x B term matters at this baseline: without it the flow is off
        wu0, _ = rigid_linear_bases(cam, x0, y0, rho, 0.0)
        assert np.max(np.abs(wu0 @ theta - fd_u)) > 1.0


def _naive_right_view(rho, fb, shift):
    h, w = rho.shape
    out = np.full((h, w), np.nan)
    for i in range(h):
        for j in range(w):
            d = rho[i, j] * fb
            c = int(np.rint(j - shift - d))
            if 0 <= c < w and not (out[i, c] >= d):
                out[i, c] = d
    return out


def test_right_inverse_depth_moves_each_pixel_by_its_disparity():
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx - 3.0, CAM.cy, SHAPE, baseline_m=0.1)
    solver = StereoEgomotionSolver(CAM, right_cam, None)
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    box = (abs(xx - 120) < 30) & (abs(yy - 90) < 20)
    rho = np.where(box, 0.8, 0.25)  # disparity 16 and 5 px (fx b = 20 px m)
    got = solver.right_inverse_depth(rho)
    fb = CAM.fx * 0.1
    naive = _naive_right_view(rho, fb, 3.0)
    hit = np.isfinite(naive)
    assert hit.mean() > 0.9
    np.testing.assert_allclose(got[hit], naive[hit] / fb)
    # the box's disoccluded band and the right border are background (the farther side)
    assert np.all(got[~hit] == pytest.approx(0.25))
    # the box lands 16 px + 3 px to the left in the right image
    assert got[90, 120 - 19] == pytest.approx(0.8) and got[90, 120 + 29 - 19] == pytest.approx(0.8)
    assert got[90, 120 + 31 - 19] == pytest.approx(0.25)


def test_right_inverse_depth_checks_its_input():
    # a transposed, flattened or NaN map was used as given before (a wrong view, or a NaN one)
    solver = StereoEgomotionSolver(CAM, PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=0.1), None)
    rho = np.full(SHAPE, 0.25)
    for bad in (rho.T, rho.ravel(), rho[:-1], rho[None]):
        with pytest.raises(ValueError, match=r"^inverse_depth must be \(H, W\) = \(180, 240\), the left"):
            solver.right_inverse_depth(bad)
    rho[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"^inverse_depth must be finite, got 1 NaN/inf"):
        solver.right_inverse_depth(rho)


def _pair(baseline=1.0):
    """A left window and the right window of the right camera's own rigid motion (w, v + w x B)."""
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=baseline)
    w_true = np.array([0.02, 0.03, -0.04])
    v_true = np.array([0.6, 0.0, 0.8])
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = np.where((abs(xx - 120) < 50) & (abs(yy - 90) < 40), 0.12, 0.03)
    left = _field_window(rigid_flow_dense(CAM, w_true, v_true, rho), seed=4)
    rho_r = StereoEgomotionSolver(CAM, right_cam, None).right_inverse_depth(rho)
    v_r = v_true + np.cross(w_true, [baseline, 0.0, 0.0])
    right = _field_window(rigid_flow_dense(right_cam, w_true, v_r, rho_r), seed=4, shift_x=CAM.fx * baseline * rho_r)
    return right_cam, w_true, v_true, rho, left, right


def test_joint_refinement_uses_the_right_window():
    right_cam, w_true, v_true, rho, left, right = _pair()
    start = (np.zeros(3), np.array([0.0, 0.0, 1.0]))
    joint = StereoEgomotionSolver(CAM, right_cam, None)  # refine_right_weight = 1 (the default)
    assert joint.settings()["refine_right_weight"] == 1.0
    w1, v1, loss1 = joint.refine_with_depth(left, 0.0, 1.0, rho, *start, right_events=right)
    assert _angle_deg(v1, v_true) < 4.0 and np.linalg.norm(w1 - w_true) < 0.004
    assert np.linalg.norm(v1) == pytest.approx(1.0, rel=0.1)
    left_only = joint.refine_with_depth(left, 0.0, 1.0, rho, *start)
    assert not np.allclose(left_only[1], v1)  # the right window changed the answer
    off = StereoEgomotionSolver(CAM, right_cam, None, refine_right_weight=0.0)
    np.testing.assert_allclose(off.refine_with_depth(left, 0.0, 1.0, rho, *start, right_events=right)[1],
                               left_only[1])
    # the right window alone carries the motion: a right window of another motion pulls the answer away
    wrong = _field_window(rigid_flow_dense(right_cam, -w_true, -v_true, joint.right_inverse_depth(rho)), seed=4,
                          shift_x=CAM.fx * joint.right_inverse_depth(rho))
    heavy = StereoEgomotionSolver(CAM, right_cam, None, refine_right_weight=10.0, refine_search_keep=0)
    w2, v2, _ = heavy.refine_with_depth(left, 0.0, 1.0, rho, *start, right_events=wrong)
    assert _angle_deg(v2, v_true) > _angle_deg(v1, v_true) + 5.0
    with pytest.raises(ValueError, match="refine_right_weight"):
        StereoEgomotionSolver(CAM, right_cam, None, refine_right_weight=-1.0)


def test_joint_objective_adds_the_weighted_right_loss_and_its_gradient():
    right_cam, w_true, v_true, rho, left, right = _pair()
    views = {}
    for weight in (1.0, 2.5):
        solver = StereoEgomotionSolver(CAM, right_cam, None, refine_right_weight=weight)
        win, rwin = (solver.mono._prepare(e, 0.0, 1.0) for e in (left, right))
        views[weight] = solver._rigid_objective(win, rho, 5000, (rwin, solver.right_inverse_depth(rho)))[0]
    left_fun = solver._rigid_objective(win, rho, 5000)[0]
    theta = np.concatenate([w_true * 0.7, v_true * 0.8])
    (v1, g1), (v2, g2), (v0, g0) = views[1.0](theta), views[2.5](theta), left_fun(theta)
    assert v1 > v0 > 0
    assert v2 - v0 == pytest.approx(2.5 * (v1 - v0), rel=1e-12)
    np.testing.assert_allclose(g2 - g0, 2.5 * (g1 - g0), rtol=1e-10, atol=1e-14)
    # central differences: the loss is piecewise smooth (bilinear splats), so the step must stay within one
    # piece: at 1e-7 every component agrees to 1e-5; at 1e-5 kinks make up to 1.6 % (measured)
    h = 1e-7
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd = (views[1.0](theta + e)[0] - views[1.0](theta - e)[0]) / (2 * h)
        assert fd == pytest.approx(g1[k], rel=1e-4, abs=1e-7)
