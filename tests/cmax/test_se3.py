"""cmax.se3: the relative pose of constant body velocities, against a naive matrix exponential."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from cmax.se3 import pose_to_twist, rotation_log, twist_to_pose


def naive_pose(w, v, dt):
    """expm of the 4 x 4 twist matrix: the pose of a camera at constant body velocities (dT/dt = T xi^)."""
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    xi[:3, 3] = v
    T = expm(xi * dt)
    return T[:3, :3], T[:3, 3]


def stepped_pose(w, v, dt, n=20000):
    """The same by composing n small steps of the body motion (first order each): an independent check."""
    T = np.eye(4)
    h = dt / n
    for _ in range(n):
        step = np.eye(4)
        step[:3, :3] += h * np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        step[:3, 3] = h * np.asarray(v)
        T = T @ step
    return T[:3, :3], T[:3, 3]


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-4, 2e-4, 0.05, 1.0, 2.5])
def test_twist_to_pose_matches_the_matrix_exponential(scale):
    rng = np.random.default_rng(int(scale * 1e6) % 1000)
    for _ in range(5):
        w = rng.normal(size=3)
        w *= scale / max(np.linalg.norm(w), 1e-300) / 0.04
        v = rng.normal(size=3) * 3.0
        R, t = twist_to_pose(w, v, 0.04)
        R0, t0 = naive_pose(w, v, 0.04)
        np.testing.assert_allclose(R, R0, atol=1e-13)
        np.testing.assert_allclose(t, t0, atol=1e-13 * (1 + np.linalg.norm(v)))


def test_the_translation_turns_by_about_half_the_rotation():
    w, v, dt = np.array([0.0, 0.8, 0.0]), np.array([0.0, 0.0, 2.0]), 0.125  # yaw while going forward
    R, t = twist_to_pose(w, v, dt)
    Rs, ts = stepped_pose(w, v, dt)
    np.testing.assert_allclose(R, Rs, atol=1e-5)
    np.testing.assert_allclose(t, ts, atol=1e-5)
    turn = np.degrees(np.arccos(t @ v / np.linalg.norm(t) / np.linalg.norm(v)))
    assert turn == pytest.approx(np.degrees(0.8 * dt) / 2, rel=1e-3)  # 2.86 deg of the window's 5.73


def test_pose_to_twist_inverts_it_in_batches():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(7, 2, 3)) * 4.0
    w[0, 0] = 0.0
    w[1, 1] *= 1e-7
    v = rng.normal(size=(7, 2, 3))
    R, t = twist_to_pose(w, v, 0.1)
    assert R.shape == (7, 2, 3, 3) and t.shape == (7, 2, 3)
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    w2, v2 = pose_to_twist(R, t, 0.1)
    np.testing.assert_allclose(w2, w, atol=1e-9)
    np.testing.assert_allclose(v2, v, atol=1e-9)
    Rb, tb = twist_to_pose(w[0, 1], v[:, 1], 0.1)  # one w for a batch of v: broadcast, both batched
    assert Rb.shape == (7, 3, 3) and tb.shape == (7, 3)
    np.testing.assert_allclose(tb[2], twist_to_pose(w[0, 1], v[2, 1], 0.1)[1], atol=1e-15)
    R0, t0 = twist_to_pose(np.zeros(3), [1.0, 2.0, 3.0], 0.0)  # a zero-length window: the identity
    np.testing.assert_array_equal(R0, np.eye(3))
    np.testing.assert_array_equal(t0, np.zeros(3))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"w must have shape \(\.\.\., 3\)"):
        twist_to_pose(np.zeros(2), np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="v holds NaN/inf"):
        twist_to_pose(np.zeros(3), [np.nan, 0, 0], 0.1)
    with pytest.raises(ValueError, match="dt must be a non-negative"):
        twist_to_pose(np.zeros(3), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="dt must be a positive"):
        pose_to_twist(np.eye(3), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match=r"rot must have shape \(2, 3, 3\)"):
        pose_to_twist(np.eye(3), np.zeros((2, 3)), 0.1)
    with pytest.raises(ValueError, match="rot holds NaN/inf"):
        pose_to_twist(np.full((3, 3), np.inf), np.zeros(3), 0.1)


def test_a_matrix_that_is_not_a_rotation_is_refused():
    """rotation_log clipped the trace of any matrix into a cosine: 2 I gave the zero rotation, a reflection or a
    scaled rotation some other one, and pose_to_twist passed them on as velocities."""
    from cmax.se3 import rotation_log

    R, t = twist_to_pose([0.3, -0.2, 0.5], [1.0, 0.0, 0.0], 0.1)
    batch = np.stack([R, R])
    for bad, where in ((2.0 * R, ""), (np.diag([1.0, 1.0, -1.0]), ""), (R + 1e-3, ""), (1.0001 * R, ""),
                       (np.stack([R, 1.01 * R]), r"\[1\]")):
        with pytest.raises(ValueError, match="rot must hold rotation matrices .* rot" + where + " has R"):
            pose_to_twist(bad, np.zeros(bad.shape[:-1]), 0.1)
        with pytest.raises(ValueError, match="rot must hold rotation matrices"):
            rotation_log(bad)
    with pytest.raises(ValueError, match=r"rot must have shape \(\.\.\., 3, 3\)"):
        rotation_log(np.eye(2))
    # a float32-stored rotation is one
    w32, _ = pose_to_twist(R.astype(np.float32), t, 0.1)
    np.testing.assert_allclose(w32, [0.3, -0.2, 0.5], atol=1e-5)
    assert rotation_log(batch).shape == (2, 3) and rotation_log(np.zeros((0, 3, 3))).shape == (0, 3)


AXES = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, -2.0, 3.0), (-1.0, -1.0, 1.0), (0.3, -0.9, 0.1),
        (-0.2, 0.1, -0.97), (1e-3, -1.0, 2e-3)]


@pytest.mark.parametrize("gap", [0.5, 1e-3, 1e-6, 1e-8, 1e-12, 0.0])
def test_rotation_log_near_pi_matches_the_exponential(gap):
    """The skew part sin(a) n of R vanishes at pi: divided by sin a of the trace's arccos, it gave the angle 2e-3 rad
    off at pi - 1e-6, a vector 2.6e8 rad long at pi - 1e-8, and 9.9 rad for pi about (-1, -1, 1)."""
    angle = np.pi - gap
    for axis in AXES:
        n = np.asarray(axis) / np.linalg.norm(axis)
        R = expm(np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]]) * angle)
        phi = rotation_log(R)
        assert np.linalg.norm(phi) == pytest.approx(angle, abs=1e-14)
        if gap > 0:  # (at pi, -pi n is the same rotation)
            np.testing.assert_allclose(phi, angle * n, atol=1e-14)
        else:
            assert min(np.abs(phi - angle * n).max(), np.abs(phi + angle * n).max()) < 1e-14
        np.testing.assert_allclose(twist_to_pose(phi, np.zeros(3), 1.0)[0], R, atol=1e-14)
        v = np.array([0.5, -1.0, 2.0])  # pose_to_twist through it: the naive exponential of its twist is the pose
        R0, t0 = naive_pose(angle * n / 0.1, v, 0.1)
        w2, v2 = pose_to_twist(R0, t0, 0.1)
        R2, t2 = naive_pose(w2, v2, 0.1)
        np.testing.assert_allclose(R2, R0, atol=1e-13)
        np.testing.assert_allclose(t2, t0, atol=1e-13)


def test_rotation_log_of_float32_rotations_near_pi_and_across_its_two_regimes():
    rng = np.random.default_rng(5)
    n = rng.normal(size=(400, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # a float32-stored rotation's angle was 0.075 rad off at pi - 1e-3
    for angle in (np.pi - 1e-3, np.pi - 1e-6, np.pi):
        R, _ = twist_to_pose(n * angle, np.zeros(3), 1.0)
        phi = rotation_log(R.astype(np.float32))
        np.testing.assert_allclose(np.linalg.norm(phi, axis=-1), angle, atol=1e-6)
        np.testing.assert_allclose(twist_to_pose(phi, np.zeros(3), 1.0)[0], R, atol=1e-6)
    # the skew part's direction up to pi / 2, the symmetric part's beyond: both right on either side of the switch
    angles = np.concatenate([rng.uniform(0.0, np.pi, 300), np.pi / 2 + rng.uniform(-1e-9, 1e-9, 100)])
    R, _ = twist_to_pose(n * angles[:, None], np.zeros(3), 1.0)
    np.testing.assert_allclose(rotation_log(R.reshape(20, 20, 3, 3)).reshape(400, 3), n * angles[:, None], atol=2e-15)


def _assert_pose_digits(angle: float, seed: int, w_atol: float | None = None) -> None:
    """twist_to_pose of 20 random twists of rotation ``angle`` (rad) against the matrix exponential (R to 4e-16, t
    to 2e-15), and pose_to_twist of its pose back to v (2e-15) and, given ``w_atol``, to w."""
    rng = np.random.default_rng(seed)
    for _ in range(20):
        n = rng.normal(size=3)
        w = n / np.linalg.norm(n) * angle
        v = rng.normal(size=3)
        R, t = twist_to_pose(w, v, 1.0)
        R0, t0 = naive_pose(w, v, 1.0)
        np.testing.assert_allclose(R, R0, rtol=0, atol=4e-16)
        np.testing.assert_allclose(t, t0, rtol=0, atol=2e-15)
        w2, v2 = pose_to_twist(R0, t0, 1.0)
        if w_atol is not None:
            np.testing.assert_allclose(w2, w, rtol=0, atol=w_atol)
        np.testing.assert_allclose(v2, v, rtol=0, atol=2e-15)


@pytest.mark.parametrize("angle", [1.0001e-4, 2e-4, 1e-3, 1e-2])
def test_the_pose_just_above_the_series_keeps_its_digits(angle):
    """(1 - cos a) / a^2 was computed as written, whose 1 - cos a keeps eps / (a^2 / 2) of its digits: just
    above the series' 1e-4 rad the translation was 5e-13 off the matrix exponential (and pose_to_twist's v
    2e-13), against 1e-16 below it."""
    _assert_pose_digits(angle, seed=11)


@pytest.mark.parametrize("angle", [1e-6, 5e-5, 9.999e-5])
def test_the_pose_on_the_series_side_keeps_its_digits(angle):
    """Below 1e-4 rad the coefficients are their series, 1 - a^2 / 6 and 1 / 2 - a^2 / 24: to the matrix
    exponential's digits, as just above (without its a^2 terms, R was 2e-13 off at 1e-4 rad, t 4e-14)."""
    _assert_pose_digits(angle, seed=12, w_atol=1e-17)
