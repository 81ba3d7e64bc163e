"""A window's relative pose from the constant camera velocities the solvers estimate, and back.

Every egomotion result holds ``angular_velocity_rad_per_s`` ``w`` and ``linear_velocity`` ``v``: the
camera's velocities **in its own (moving) frame**, constant over the window. That is the motion the
solvers model: the rigid motion field ``B(x) w + rho(x) A(x) v`` at each event's pixel is the field of
that body velocity at any time of the window. The camera's pose at the window's end, in its frame at the
start, is then the SE(3) exponential of the twist times the window's length ``dt``:

* ``R = exp(hat(w) dt)`` (Rodrigues);
* ``t = V(w dt) v dt``, ``V(phi) = I + (1 - cos a) / a^2 hat(phi) + (a - sin a) / a^3 hat(phi)^2``,
  ``a = |phi|``.

``t`` is not ``v dt``: a camera turning while it moves ends up along its velocity turned by about half
the window's rotation. At 2 deg of rotation per window (the simulated indoor_flying dt = 4 windows) the two
directions differ by 1 deg, a third of issue 4's 3 deg ARPE target. ``cmax evaluate``, the trajectories and
the egodepth network's teacher poses use :func:`twist_to_pose`; the network, which predicts a relative
pose, writes its log (:func:`pose_to_twist`), so that a result's velocities always mean the same motion.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ROTATION_TOL", "pose_to_twist", "rotation_defects", "rotation_log", "twist_to_pose"]


def _hat(phi: np.ndarray) -> np.ndarray:
    """(..., 3, 3) skew matrices of (..., 3) vectors."""
    z = np.zeros(phi.shape[:-1])
    x, y, w = phi[..., 0], phi[..., 1], phi[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _coefficients(phi: np.ndarray):
    """``sin a / a``, ``(1 - cos a) / a^2``, ``(a - sin a) / a^3`` of ``a = |phi|`` (..., each), by their
    series below 1e-4 rad, where the closed forms lose their digits. ``(1 - cos a) / a^2`` is taken as
    ``(sin(a / 2) / (a / 2))^2 / 2``: ``1 - cos a`` itself keeps only ``eps / (a^2 / 2)`` of its digits, which
    just above the series (a = 1e-4) put errors of 5e-13 into the translation of a pose (against 1e-16 below)."""
    a2 = np.sum(phi * phi, axis=-1)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        c0 = np.where(small, 1.0 - a2 / 6.0, np.sin(safe) / safe)
        half = np.sin(0.5 * safe) / (0.5 * safe)
        c1 = np.where(small, 0.5 - a2 / 24.0, 0.5 * half * half)
        c2 = np.where(small, 1.0 / 6.0 - a2 / 120.0, (safe - np.sin(safe)) / safe**3)
    return c0, c1, c2


def _checked(name: str, value, dt: float, positive: bool) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds NaN/inf")
    if not (np.isfinite(dt) and (dt > 0 if positive else dt >= 0)):
        raise ValueError(f"dt must be a {'positive' if positive else 'non-negative'} number of seconds, got {dt}")
    return arr


#: How far ``R^T R`` of a matrix taken as a rotation may be from the identity (any entry): a float32-stored
#: rotation is about 1e-7 off; a scaled or sheared matrix, refused, would be read as some other rotation.
ROTATION_TOL = 1e-5


def rotation_defects(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(off, det)`` (...,) of matrices ``m`` (..., 3, 3): how far each is from a rotation, its largest
    ``|R^T R - I|`` entry and its determinant (the one measure of this module's and the metrics' checks)."""
    off = np.abs(np.einsum("...ji,...jk->...ik", m, m) - np.eye(3)).max(axis=(-2, -1), initial=0.0)
    det = np.linalg.det(m) if m.size else np.ones(m.shape[:-2])
    return off, det


def _check_rotation(name: str, m: np.ndarray) -> None:
    """ValueError naming ``name`` unless ``m`` (..., 3, 3) holds finite rotation matrices (orthonormal within
    :data:`ROTATION_TOL`, determinant > 0)."""
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} holds NaN/inf")
    off, det = rotation_defects(m)
    bad = (off > ROTATION_TOL) | ~(det > 0)
    if np.any(bad):
        first = tuple(int(i) for i in np.unravel_index(int(np.argmax(bad)), bad.shape)) if bad.ndim else ()
        raise ValueError(f"{name} must hold rotation matrices (R^T R = I within {ROTATION_TOL:g}, det R = +1); "
                         f"{name}{list(first) if first else ''} has R^T R off by {float(off[first]):.3g} and "
                         f"det {float(det[first]):.6g}")


def twist_to_pose(w, v, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R (..., 3, 3), t (..., 3))``: the pose after ``dt`` seconds (>= 0; 0 gives the identity), in the
    start's camera frame, of a camera moving at the constant body velocities ``w`` (rad/s) and ``v`` (..., 3
    each; any unit, ``t`` has it times seconds) (module docstring)."""
    dt = float(dt)
    phi, step = np.broadcast_arrays(_checked("w", w, dt, False) * dt, _checked("v", v, dt, False) * dt)
    k = _hat(phi)
    k2 = k @ k
    c0, c1, c2 = _coefficients(phi)
    eye = np.eye(3)
    rot = eye + c0[..., None, None] * k + c1[..., None, None] * k2
    vmat = eye + c1[..., None, None] * k + c2[..., None, None] * k2
    return rot, np.einsum("...ij,...j->...i", vmat, step)


def rotation_log(rot) -> np.ndarray:
    """Rotation vectors (..., 3) (axis times angle, rad) of rotation matrices (..., 3, 3): the SO(3) log
    (angles in [0, pi]; at pi either of the two opposite vectors; a matrix that is not a rotation is a
    ValueError).

    The angle is ``atan2(sin, cos)`` of the skew part's norm and the trace; the axis, up to pi / 2, is the skew
    part's direction, beyond it the largest column of the symmetric part ``(R + R^T) / 2 - cos I = (1 - cos)
    n n^T``, signed by the skew part. The skew part ``sin(a) n`` vanishes at pi: divided by ``sin a`` of the
    trace's ``arccos``, it gave the angle 2e-3 rad off at pi - 1e-6, a vector 2.6e8 rad long at pi - 1e-8, one of
    9.9 rad for pi about (-1, -1, 1), and the angle of a float32-stored rotation by pi - 1e-3 0.075 rad off."""
    m = np.asarray(rot, dtype=np.float64)
    _check_rotation("rot", m)
    cos = (np.trace(m, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = np.linalg.norm(vee, axis=-1)
    angle = np.arctan2(sin, cos)
    scale = np.where(sin < 1e-8, 1.0, angle / np.where(sin < 1e-8, 1.0, sin))  # (a / sin a = 1 + a^2 / 6)
    # beyond pi / 2 the axis is the column k of (1 - cos) n n^T of the largest diagonal entry (n_k^2 >= 1/3),
    # normalised, and signed as the skew part (at pi, where that is zero, either sign is the log)
    outer = 0.5 * (m + np.swapaxes(m, -1, -2)) - cos[..., None, None] * np.eye(3)
    k = np.argmax(np.diagonal(outer, axis1=-2, axis2=-1), axis=-1)
    column = np.take_along_axis(outer, k[..., None, None], axis=-1)[..., 0]
    axis = column / np.maximum(np.linalg.norm(column, axis=-1), 1e-300)[..., None]
    axis = np.where(np.sum(axis * vee, axis=-1, keepdims=True) < 0.0, -axis, axis)
    return np.where((cos < 0.0)[..., None], axis * angle[..., None], vee * scale[..., None])


def pose_to_twist(rot, t, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(w, v)`` (..., 3 each; rad/s and ``t``'s unit per second): the constant body velocities whose
    :func:`twist_to_pose` over ``dt`` is the relative pose ``(rot (..., 3, 3), t (..., 3))`` (rotation
    angles up to pi: :func:`rotation_log`)."""
    dt = float(dt)
    t = _checked("t", t, dt, True)
    m = np.asarray(rot, dtype=np.float64)
    if m.shape[-2:] != (3, 3) or m.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"rot must have shape {t.shape[:-1] + (3, 3)} (t's batch), got {m.shape}")
    phi = rotation_log(m)  # (which refuses a matrix that is not a rotation)
    k = _hat(phi)
    _, c1, c2 = _coefficients(phi)
    vmat = np.eye(3) + c1[..., None, None] * k + c2[..., None, None] * (k @ k)
    step = np.linalg.solve(vmat, t[..., None])[..., 0]
    return phi / dt, step / dt
