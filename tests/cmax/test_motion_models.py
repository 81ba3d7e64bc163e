import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmax.camera import PinholeCamera
from cmax.loss_kernels import TimestampLoss
from cmax.motion_models import DenseRigidBasis, RigidField, RotationField, rigid_flow_dense
from cmax.patch_model import PatchGrid

CAM = PinholeCamera(200.0, 190.0, 90.0, 60.0, (120, 180))


def _moved_points_flow(w, v, x, y, depth, dt):
    """Pixel displacement of static points when the camera moves by R = exp(w dt), t = v dt (pose of
    the new camera in the old one's frame): P_new = R^T (P - t)."""
    p = CAM.backproject(x, y, depth)
    r = Rotation.from_rotvec(np.asarray(w) * dt).as_matrix()
    q = (p - np.asarray(v) * dt) @ r  # rows: R^T (P - t)
    qx, qy, _ = CAM.project(q)
    return (qx - x) / dt, (qy - y) / dt


def test_fields_match_projected_rigid_motion():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 180, 200), rng.uniform(0, 120, 200)
    depth = rng.uniform(1.0, 5.0, 200)
    w, v = np.array([0.3, -0.5, 0.8]), np.array([0.4, 0.2, -0.6])
    dt = 1e-6
    gu, gv = _moved_points_flow(w, np.zeros(3), x, y, depth, dt)
    u, vv = RotationField(CAM, x, y).flow(w)
    np.testing.assert_allclose(u, gu, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(vv, gv, rtol=1e-4, atol=1e-3)
    # rigid: a grid with one patch per point is awkward; use a constant-depth grid and exact depth
    grid = PatchGrid((120, 180), 1000.0, "constant")
    field = RigidField(CAM, x, y, grid)
    gu, gv = _moved_points_flow(w, v, x, y, 2.5, dt)
    u, vv = field.flow(w, v, np.full(grid.grid_shape, 1 / 2.5))
    np.testing.assert_allclose(u, gu, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(vv, gv, rtol=1e-4, atol=1e-3)
    # per-pixel depth through the dense field
    h, wd = CAM.sensor_size
    dense_depth = rng.uniform(1.0, 5.0, (h, wd))
    dense = rigid_flow_dense(CAM, w, v, 1.0 / dense_depth)
    yy, xx = np.mgrid[0:h, 0:wd]
    gu, gv = _moved_points_flow(w, v, xx.ravel(), yy.ravel(), dense_depth.ravel(), dt)
    np.testing.assert_allclose(dense[0].ravel(), gu, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(dense[1].ravel(), gv, rtol=1e-4, atol=1e-3)


def _events(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(5, 175, n)
    y = rng.uniform(5, 115, n)
    tau = np.sort(rng.random(n))
    pol = rng.integers(0, 2, n).astype(np.int64)
    return x, y, tau, pol


def test_rotation_gradient_matches_finite_differences():
    x, y, tau, pol = _events()
    loss = TimestampLoss((120, 180), eps=0.05, normalize=False)
    field = RotationField(CAM, x, y)
    w0 = np.array([0.01, -0.02, 0.03])

    def f(w):
        u, v = field.flow(w)
        return loss(x, y, tau, pol, u, v, grad=False)

    u, v = field.flow(w0)
    _, gu, gv = loss(x, y, tau, pol, u, v)
    g = field.vjp(gu, gv)
    h = 1e-7
    fd = np.array([(f(w0 + h * e) - f(w0 - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-6 * np.abs(fd).max())


def test_rigid_gradient_matches_finite_differences():
    x, y, tau, pol = _events(seed=2)
    loss = TimestampLoss((120, 180), eps=0.05, normalize=False)
    grid = PatchGrid((120, 180), 60.0, "bilinear")
    field = RigidField(CAM, x, y, grid)
    rng = np.random.default_rng(3)
    w0 = np.array([0.01, -0.02, 0.015])
    v0 = np.array([0.02, 0.01, -0.03])
    r0 = rng.uniform(0.5, 1.5, grid.grid_shape)
    theta0 = np.concatenate([w0, v0, r0.ravel()])

    def f(theta):
        u, v = field.flow(theta[:3], theta[3:6], theta[6:])
        return loss(x, y, tau, pol, u, v, grad=False)

    u, v = field.flow(w0, v0, r0)
    _, gu, gv = loss(x, y, tau, pol, u, v)
    gw, gvel, grho = field.vjp(gu, gv)
    g = np.concatenate([gw, gvel, grho.ravel()])
    h = 1e-7
    fd = np.array([(f(theta0 + h * e) - f(theta0 - h * e)) / (2 * h) for e in np.eye(theta0.size)])
    np.testing.assert_allclose(g, fd, rtol=5e-3, atol=1e-5 * np.abs(fd).max())


def test_rigid_inverse_depth_is_bilinear_between_patch_centres_and_bad_input():
    grid = PatchGrid((120, 180), 60.0, "bilinear")  # centres at x = 29.5, 89.5, 149.5; y = 29.5, 89.5
    rho = np.array([[1.0, 2.0, 3.0], [5.0, 6.0, 7.0]])
    field = RigidField(CAM, [59.5, 29.5, 0.0], [29.5, 59.5, 0.0], grid)
    np.testing.assert_allclose(field.point_inverse_depth(rho), [1.5, 3.0, 1.0])
    with pytest.raises(ValueError, match="rho must have 6"):
        field.point_inverse_depth(np.ones(5))
    with pytest.raises(ValueError, match="w must be 3"):
        RotationField(CAM, [1.0], [1.0]).flow([1.0, 2.0])


def test_fused_rigid_loss_equals_flow_loss_vjp():
    x, y, tau, pol = _events(seed=5)
    grid = PatchGrid(CAM.sensor_size, 40.0, "bilinear")
    field = RigidField(CAM, x, y, grid)
    rng = np.random.default_rng(6)
    w, v = np.array([0.01, -0.02, 0.015]), np.array([0.3, -0.1, 0.9])
    rho = rng.uniform(0.5, 3.0, grid.grid_shape) / CAM.fx
    loss = TimestampLoss(CAM.sensor_size, eps=0.05, normalize=False)
    for scale in (1.0, 0.5):
        u, vv = field.flow(w, v, rho)
        value, gu, gv = loss(x * scale, y * scale, tau, pol, u * scale, vv * scale)
        gw, gvel, grho = field.vjp(gu * scale, gv * scale)
        fused = field.timestamp_loss(loss, x * scale, y * scale, tau, pol, w, v, rho, scale)
        assert fused[0] == pytest.approx(value, rel=1e-12)
        for a, b in zip(fused[1:], (gw, gvel, grho), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max())
    with pytest.raises(ValueError, match="rho must have"):
        field.timestamp_loss(loss, x, y, tau, pol, w, v, np.ones(3))
    # events that are not the field's points, or channels out of range, would overrun the kernel's buffers
    more = np.concatenate([x, x])
    with pytest.raises(ValueError, match=f"the events must be this field's {x.size} points, got {2 * x.size}"):
        field.timestamp_loss(loss, more, more, np.concatenate([tau, tau]), np.concatenate([pol, pol]), w, v, rho)
    with pytest.raises(ValueError, match="pol must hold channel indices 0 or 1"):
        field.timestamp_loss(loss, x, y, tau, np.full(x.size, 10**8, np.int64), w, v, rho)
    nan_rho = rho.copy()
    nan_rho[0, 0] = np.nan
    with pytest.raises(ValueError, match=f"rho holds NaN/inf \\(1 of {rho.size} entries\\)"):
        field.timestamp_loss(loss, x, y, tau, pol, w, v, nan_rho)


def test_dense_basis_equals_rigid_flow_dense():
    rng = np.random.default_rng(7)
    w, v = np.array([0.3, -0.5, 0.8]), np.array([0.4, 0.2, -0.6])
    rho = rng.uniform(0.2, 1.0, CAM.sensor_size)
    basis = DenseRigidBasis(CAM)
    np.testing.assert_allclose(basis.flow(w), rigid_flow_dense(CAM, w), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(basis.flow(w, v, rho), rigid_flow_dense(CAM, w, v, rho), rtol=1e-12, atol=1e-12)
    # one inverse depth for every pixel (the constant-depth baseline's call), and v without a depth
    np.testing.assert_allclose(basis.flow(w, v, 0.5), rigid_flow_dense(CAM, w, v, 0.5), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(basis.flow(w, v), rigid_flow_dense(CAM, w, v), rtol=1e-12, atol=1e-12)
    # stored as float32: the float64 field rounded, as astype would
    f32 = basis.flow(w, v, rho, dtype=np.float32)
    assert f32.dtype == np.float32
    np.testing.assert_array_equal(f32, basis.flow(w, v, rho).astype(np.float32))
    with pytest.raises(ValueError, match="dtype"):
        basis.flow(w, dtype=np.int32)
