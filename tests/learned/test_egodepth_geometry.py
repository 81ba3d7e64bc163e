"""learned.egodepth_geometry: Euler angles, reprojection flow vs a per-pixel reference and vs finite
differences of projected points, pose conventions, gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from learned.egodepth_geometry import (
    crop_intrinsics,
    depth_from_disparity,
    euler_to_matrix,
    flow_from_disparity_pose,
    pose_to_relative_motion,
    relative_motion_to_pose,
    rotation_matrix_to_rotvec,
    upsample_disparity,
)

F_PX, B_M = 200.0, 0.1
K = torch.tensor([[F_PX, 190.0, 20.5, 11.0]], dtype=torch.float64)  # fx != fy on purpose


def _rng(seed=0):
    return np.random.default_rng(seed)


def test_euler_matches_scipy_extrinsic_xyz():
    a = _rng().normal(scale=0.7, size=(5, 3))
    got = euler_to_matrix(torch.tensor(a)).numpy()
    want = Rotation.from_euler("xyz", a).as_matrix()  # extrinsic x, then y, then z: Rz Ry Rx
    np.testing.assert_allclose(got, want, atol=1e-13)


def _naive_flow(disp, pose, k, b, bins):
    """Per pixel, straight from the paper's equations (numpy, loops)."""
    fx, fy, cx, cy = k
    kmat = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    r = Rotation.from_euler("xyz", pose[:3]).as_matrix()
    h, w = disp.shape
    out = np.zeros((2, h, w))
    for y in range(h):
        for x in range(w):
            p = fx * b / disp[y, x] * np.linalg.solve(kmat, [x, y, 1.0])
            q = kmat @ (r @ p + pose[3:])
            out[:, y, x] = (q[:2] / q[2] - [x, y]) / (bins - 1)
    return out


def test_flow_equals_the_paper_equations_per_pixel():
    rng = _rng(1)
    disp = rng.uniform(1.0, 6.0, size=(7, 9))
    pose = np.r_[rng.normal(scale=0.05, size=3), rng.normal(scale=0.3, size=3)]
    got = flow_from_disparity_pose(torch.tensor(disp)[None, None], torch.tensor(pose)[None], K, B_M, 9)[0]
    np.testing.assert_allclose(got.numpy(), _naive_flow(disp, pose, K[0].numpy(), B_M, 9), rtol=1e-10, atol=1e-12)


def test_small_motion_limit_equals_finite_differences_of_projected_points():
    """flow(eps * xi) (B - 1) / eps -> d/ds K pi(R(s w) P + s v) at s = 0, the derivative taken by central
    finite differences of projected points (scipy rotations, not the code under test)."""
    rng = _rng(2)
    disp = rng.uniform(1.0, 6.0, size=(5, 6))
    xi = np.r_[rng.normal(scale=1.0, size=3), rng.normal(scale=2.0, size=3)]
    fx, fy, cx, cy = K[0].numpy()
    ys, xs = np.mgrid[0:5, 0:6].astype(float)
    z = fx * B_M / disp
    pts = np.stack([(xs - cx) / fx * z, (ys - cy) / fy * z, z], -1).reshape(-1, 3)

    def project(s):
        r = Rotation.from_euler("xyz", s * xi[:3]).as_matrix()
        q = pts @ r.T + s * xi[3:]
        return np.stack([fx * q[:, 0] / q[:, 2] + cx, fy * q[:, 1] / q[:, 2] + cy])

    h = 1e-5
    fd = ((project(h) - project(-h)) / (2 * h)).reshape(2, 5, 6)
    eps = 1e-6
    got = flow_from_disparity_pose(torch.tensor(disp)[None, None], torch.tensor(eps * xi)[None], K, B_M, 5)[0]
    np.testing.assert_allclose(got.numpy() * 4 / eps, fd, rtol=1e-4, atol=1e-4)
    assert np.abs(fd).max() > 1.0  # a real motion field, not a vacuous comparison


def test_zero_pose_and_stereo_baseline_shift():
    disp = torch.full((2, 1, 4, 5), 3.0, dtype=torch.float64)
    zero = flow_from_disparity_pose(disp, torch.zeros(2, 6, dtype=torch.float64), K[0], B_M, 9)
    assert zero.abs().max() < 1e-12
    # moving the camera by +b along x (T = -b on the points) shifts every pixel by its disparity: the right view
    pose = torch.tensor([[0, 0, 0, -B_M, 0, 0]], dtype=torch.float64).expand(2, 6)
    shift = flow_from_disparity_pose(disp, pose, K[0], B_M, 9)
    np.testing.assert_allclose(shift[:, 0].numpy(), -3.0 / 8, atol=1e-12)
    np.testing.assert_allclose(shift[:, 1].numpy(), 0.0, atol=1e-12)


def test_relative_motion_convention():
    rng = _rng(3)
    pose = np.r_[rng.normal(scale=0.2, size=3), rng.normal(size=3)]
    r_rel, t_rel = pose_to_relative_motion(pose[None])
    r = Rotation.from_euler("xyz", pose[:3]).as_matrix()
    p = rng.normal(size=(10, 3))
    # P_end = R P + T (network) equals the point seen from the camera at its relative pose (R_rel, t_rel)
    np.testing.assert_allclose(p @ r.T + pose[3:], (p - t_rel[0]) @ r_rel[0], atol=1e-12)


def test_relative_motion_to_pose_inverts_pose_to_relative_motion():
    rng = _rng(5)
    pose = np.c_[rng.normal(scale=0.4, size=(6, 3)), rng.normal(size=(6, 3))]
    pose[0, :3] = 0.0
    r_rel, t_rel = pose_to_relative_motion(pose)
    np.testing.assert_allclose(relative_motion_to_pose(r_rel, t_rel), pose, atol=1e-12)
    with pytest.raises(ValueError, match="2 rotations for 3 translations"):
        relative_motion_to_pose(r_rel[:2], t_rel[:3])
    # a pose tensor straight from the network (requires grad) is read, not refused by numpy()
    grad_pose = torch.tensor(pose, requires_grad=True)
    for got, want in zip(pose_to_relative_motion(grad_pose), (r_rel, t_rel), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(relative_motion_to_pose(torch.tensor(r_rel, requires_grad=True), t_rel),
                                  relative_motion_to_pose(r_rel, t_rel))
    np.testing.assert_array_equal(rotation_matrix_to_rotvec(torch.tensor(r_rel, requires_grad=True)),
                                  rotation_matrix_to_rotvec(r_rel))
    # shapes that only reshaped by chance (12 numbers as two poses) or not at all (a raw reshape error)
    with pytest.raises(ValueError, match=r"pose must be \(N, 6\) or \(6,\), got shape \(12,\)"):
        pose_to_relative_motion(np.zeros(12))
    with pytest.raises(ValueError, match=r"t_rel must be \(N, 3\) or \(3,\), got shape \(4,\)"):
        relative_motion_to_pose(np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match=r"r must be \(N, 3, 3\) or \(3, 3\), got shape \(9,\)"):
        rotation_matrix_to_rotvec(np.zeros(9))


def test_rotvec_matches_scipy():
    rv = _rng(4).normal(scale=0.8, size=(6, 3))
    rv[0] = 0.0
    rv[1] = [1e-10, 0, 0]
    m = Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(rotation_matrix_to_rotvec(m), rv, atol=1e-9)


def test_upsample_and_depth_and_crop():
    d = torch.full((1, 1, 2, 3), 1.5)
    up = upsample_disparity(d, (8, 12))
    assert up.shape == (1, 1, 8, 12) and torch.allclose(up, torch.full_like(up, 6.0))
    # a disparity is horizontal: it scales with the width alone (mutant: by the height's ratio, which the
    # square ratio above cannot tell apart)
    up = upsample_disparity(d, (4, 12))
    assert up.shape == (1, 1, 4, 12) and torch.allclose(up, torch.full_like(up, 6.0))
    assert depth_from_disparity(torch.tensor(2.0), F_PX, B_M).item() == pytest.approx(10.0)
    with pytest.raises(ValueError, match="baseline_m > 0"):
        depth_from_disparity(torch.tensor(2.0), F_PX, 0.0)
    k = crop_intrinsics(200.0, 190.0, 170.0, 130.0, [[45, 2], [0, 0]])
    assert k.tolist() == [[200.0, 190.0, 125.0, 128.0], [200.0, 190.0, 170.0, 130.0]]


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"disparity must be \(N, 1, H, W\)"):
        flow_from_disparity_pose(torch.ones(1, 2, 3, 3), torch.zeros(1, 6), K[0], B_M, 9)
    with pytest.raises(ValueError, match=r"pose must be \(N, 6\)"):
        flow_from_disparity_pose(torch.ones(2, 1, 3, 3), torch.zeros(1, 6), K[0], B_M, 9)
    with pytest.raises(ValueError, match="intrinsics"):
        flow_from_disparity_pose(torch.ones(1, 1, 3, 3), torch.zeros(1, 6), torch.ones(3), B_M, 9)
    with pytest.raises(ValueError, match="num_bins must be an integer >= 2, got 9.5"):  # (was taken as 9)
        flow_from_disparity_pose(torch.ones(1, 1, 3, 3), torch.zeros(1, 6), K[0], B_M, 9.5)
    # (raw 'expected scalar type' matmul errors, and an AttributeError for numpy, before)
    with pytest.raises(TypeError, match="disp_px and pose must be floating-point tensors of one dtype"):
        flow_from_disparity_pose(torch.ones(1, 1, 3, 3, dtype=torch.float64), torch.zeros(1, 6), K[0], B_M, 9)
    with pytest.raises(TypeError, match="disp_px and pose must be floating-point tensors of one dtype"):
        flow_from_disparity_pose(torch.ones(1, 1, 3, 3, dtype=torch.int64), torch.zeros(1, 6), K[0], B_M, 9)
    with pytest.raises(TypeError, match="pose must be a torch.Tensor, got ndarray"):
        flow_from_disparity_pose(torch.ones(1, 1, 3, 3), np.zeros((1, 6)), K[0], B_M, 9)


def test_baseline_and_clamps_must_be_finite_positive_numbers():
    disp, pose = torch.ones(2, 1, 3, 3), torch.zeros(2, 6)
    disp[1] = 2.0
    # (each gave a flow, unsaid: NaN / inf a NaN one, 0 a zero depth, a negative one points behind the camera)
    for bad in (-0.1, 0.0, float("nan"), float("inf"), torch.tensor([0.1, -0.1]), [0.1, float("nan")]):
        with pytest.raises(ValueError, match="baseline_m must be finite and > 0 m, got "):
            flow_from_disparity_pose(disp, pose, K[0], bad, 9)
    with pytest.raises(ValueError, match=r"baseline_m must be finite and > 0 m, got -0.1 \(sample 1\)"):
        flow_from_disparity_pose(disp, pose, K[0], np.array([0.1, -0.1]), 9)
    # (True was taken as a 1 m baseline, a complex one lost its imaginary part, "0.1" was a raw torch error)
    for bad in (True, torch.tensor([True, True]), 0.1 + 1j, torch.tensor([0.1, 0.1], dtype=torch.complex64), "0.1",
                None):
        with pytest.raises(TypeError, match=r"baseline_m must be a real number or \(2,\) real numbers \[m\]"):
            flow_from_disparity_pose(disp, pose, K[0], bad, 9)
    with pytest.raises(ValueError, match=r"baseline_m must be a number or \(2,\), got shape \(3,\)"):
        flow_from_disparity_pose(disp, pose, K[0], [0.1, 0.1, 0.1], 9)
    for name in ("min_depth_m", "min_disparity_px"):
        for bad in (0.0, -1e-3, float("nan"), float("inf"), True, "1e-3"):
            with pytest.raises(ValueError, match=f"{name} must be a finite number > 0, got "):
                flow_from_disparity_pose(disp, pose, K[0], B_M, 9, **{name: bad})
    # a number, a tensor, an integer array or a list of baselines give one flow
    want = flow_from_disparity_pose(disp, pose + 0.01, K[0], 2.0, 9)
    for good in (2, torch.tensor([2.0, 2.0]), np.array([2, 2]), [2.0, 2.0], torch.tensor(2.0, dtype=torch.float64)):
        torch.testing.assert_close(flow_from_disparity_pose(disp, pose + 0.01, K[0], good, 9), want, rtol=0, atol=0)


def test_intrinsics_and_depth_numbers_are_checked():
    disp, pose = torch.ones(1, 1, 3, 3), torch.zeros(1, 6)
    # (NaN, or a focal length of 0, gave a NaN flow; a complex K lost its imaginary part, a bool one read 0 / 1)
    for bad in ([F_PX, 190.0, float("nan"), 11.0], [0.0, 190.0, 20.5, 11.0], [F_PX, -190.0, 20.5, 11.0],
                [float("inf"), 190.0, 20.5, 11.0]):
        with pytest.raises(ValueError, match="intrinsics must be finite with fx, fy > 0, got "):
            flow_from_disparity_pose(disp, pose, torch.tensor(bad), B_M, 9)
    for bad in (K[0].to(torch.complex128), torch.ones(4, dtype=torch.bool), "K", None):
        with pytest.raises(TypeError, match=r"intrinsics must be real numbers \(fx, fy, cx, cy\), got "):
            flow_from_disparity_pose(disp, pose, bad, B_M, 9)
    want = flow_from_disparity_pose(disp, pose + 0.01, torch.tensor([200.0, 190.0, 20.0, 11.0]), B_M, 9)
    got = flow_from_disparity_pose(disp, pose + 0.01, np.array([200, 190, 20, 11]), B_M, 9)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    for focal, base in ((F_PX, float("inf")), (float("inf"), B_M), (F_PX, True), (F_PX, float("nan"))):
        with pytest.raises(ValueError, match="depth from disparity needs focal_px > 0 and baseline_m > 0"):
            depth_from_disparity(torch.tensor(2.0), focal, base)


def test_gradcheck_flow():
    rng = _rng(5)
    disp = torch.tensor(rng.uniform(1.0, 4.0, size=(2, 1, 3, 4)), requires_grad=True)
    pose = torch.tensor(rng.normal(scale=0.1, size=(2, 6)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, p: flow_from_disparity_pose(d, p, K[0], B_M, 5), (disp, pose))


def test_gt_depth_and_pose_reproduce_the_simulators_gt_flow(tmp_path):
    """The network's pose convention against the simulator: with the GT depth at ts[i] and the camera's GT
    relative pose to ts[i + 1] (``T_c0_c1``) turned into the network's (R, T) (R = R_rel^T,
    T = -R_rel^T t_rel), the reprojection flow equals the GT ``flow_dist[i]`` (exact displacements)."""
    from eval.metrics import relative_pose
    from eval.mvsec_gt import MvsecGT
    from learned.train_egodepth import load_stereo_cameras
    from tests.learned._egodepth_data import small_stereo_sequence

    seq = small_stereo_sequence(tmp_path, duration_s=0.2)
    left, right, _ = load_stereo_cameras(seq["calib_dir"])
    gt = MvsecGT(seq["gt"])
    i = 2
    assert gt.depth_ts[i] == gt.flow_dist_ts[i] == gt.pose_ts[i]
    rel = relative_pose(gt.poses()[i], gt.poses()[i + 1])
    r_net = rel[:3, :3].T
    pose = np.r_[Rotation.from_matrix(r_net).as_euler("xyz"), -r_net @ rel[:3, 3]]
    depth = gt.depth(i).astype(np.float64)
    seen = np.isfinite(depth)
    disp = np.where(seen, left.fx * right.baseline_m / np.where(seen, depth, 1.0), 1.0)
    k = torch.tensor([left.fx, left.fy, left.cx, left.cy], dtype=torch.float64)
    flow = flow_from_disparity_pose(torch.tensor(disp)[None, None], torch.tensor(pose)[None], k, right.baseline_m,
                                    2)[0].numpy()
    want = gt.flow_dist(i)
    assert np.abs(want[:, seen]).max() > 0.5  # the car moves
    np.testing.assert_allclose(flow[:, seen], want[:, seen], atol=2e-3)
    reversed_pose = flow_from_disparity_pose(torch.tensor(disp)[None, None], -torch.tensor(pose)[None], k,
                                             right.baseline_m, 2)[0].numpy()
    assert np.abs(reversed_pose[:, seen] - want[:, seen]).max() > 0.5


def test_points_moved_behind_the_camera_are_clamped_to_min_depth():
    # disparity 20 px: Z = 200 * 0.1 / 20 = 1 m; a translation of -2 m along z brings every point to Z = -1 m,
    # clamped to min_depth_m = 0.5: x* = fx X / 0.5 + cx = 2 (x - cx) + cx, so (B = 2) u = x - cx, v = y - cy
    # (mutant: no clamp, the point projected through Z = -1: u = -2 (x - cx))
    h, w = 3, 4
    disp = torch.full((1, 1, h, w), 20.0, dtype=torch.float64)
    pose = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, -2.0]], dtype=torch.float64)
    flow = flow_from_disparity_pose(disp, pose, K, B_M, 2, min_depth_m=0.5)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(flow[0, 0], xs - K[0, 2])
    torch.testing.assert_close(flow[0, 1], ys - K[0, 3])
    # a point brought exactly onto the camera's plane (Z = 0) has a finite flow
    pose[0, 5] = -1.0
    assert torch.isfinite(flow_from_disparity_pose(disp, pose, K, B_M, 2)).all()
