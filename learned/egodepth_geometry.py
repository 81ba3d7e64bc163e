"""Flow from disparity and pose through a rectified stereo camera (Zhu et al. 2019, sec. 3.4.1), in torch.

The egomotion + depth network (:class:`learned.egodepth_network.EgoDepthNet`) predicts, per window, the
Euler angles ``(psi, beta, phi)`` (radians) and the translation ``T`` (metres) of the camera motion
over the window, and a disparity ``d`` (px) per pixel. With the rectified intrinsics ``K`` (``fx, fy,
cx, cy``), the stereo baseline ``b`` (m) and the focal length ``f = fx``, each pixel ``(x, y)`` (x =
column, pixel centres at integer coordinates) moves to (the paper's equations)::

    P      = (f b / d) K^-1 (x, y, 1)^T              depth Z = f b / d
    (x*, y*) = K pi(R P + T),   pi(X, Y, Z) = (X / Z, Y / Z)
    (u, v)  = ((x*, y*) - (x, y)) / (B - 1)           px per bin (the volume's B bins span the window)

Conventions (documented once, used everywhere in the egodepth code):

* ``R = R_z(phi) R_y(beta) R_x(psi)`` (rotations about the camera's x, y, z axes, applied x first).
* ``(R, T)`` maps a point's coordinates in the camera frame at the window's start to those at its end:
  ``P_end = R P_start + T``. The camera's own relative pose ``T_c0_c1 = inv(T_w_c0) T_w_c1`` (what
  ``cmax evaluate`` compares with) is therefore ``R_rel = R^T``, ``t_rel = -R^T T``
  (:func:`pose_to_relative_motion`).
* The transformed depth is clamped below at ``min_depth_m`` (a point brought behind the camera would
  otherwise flip through infinity); this only matters for absurd poses.

Intrinsics are per sample, ``(N, 4)`` = ``(fx, fy, cx, cy)`` in the pixel frame of the network input
(a crop at origin ``(x0, y0)`` has ``cx - x0, cy - y0``, :func:`crop_intrinsics`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from cmax.se3 import rotation_log

from ._checks import image_size, is_count, is_number

__all__ = [
    "crop_intrinsics",
    "depth_from_disparity",
    "euler_to_matrix",
    "flow_from_disparity_pose",
    "pose_to_relative_motion",
    "relative_motion_to_pose",
    "rotation_matrix_to_rotvec",
    "upsample_disparity",
]


def euler_to_matrix(angles: Tensor) -> Tensor:
    """Rotation matrices (N, 3, 3) of Euler angles (N, 3) = (psi, beta, phi) [rad] about x, y, z:
    ``R = R_z(phi) R_y(beta) R_x(psi)``."""
    if angles.dim() != 2 or angles.shape[1] != 3:
        raise ValueError(f"angles must be (N, 3) (psi, beta, phi), got shape {tuple(angles.shape)}")
    a, b, c = angles[:, 0], angles[:, 1], angles[:, 2]
    ca, sa, cb, sb, cc, sc = torch.cos(a), torch.sin(a), torch.cos(b), torch.sin(b), torch.cos(c), torch.sin(c)
    one, zero = torch.ones_like(a), torch.zeros_like(a)
    rx = torch.stack([one, zero, zero, zero, ca, -sa, zero, sa, ca], 1).view(-1, 3, 3)
    ry = torch.stack([cb, zero, sb, zero, one, zero, -sb, zero, cb], 1).view(-1, 3, 3)
    rz = torch.stack([cc, -sc, zero, sc, cc, zero, zero, zero, one], 1).view(-1, 3, 3)
    return rz @ ry @ rx


def crop_intrinsics(fx: float, fy: float, cx: float, cy: float, crop_origin) -> Tensor:
    """(N, 4) float64 intrinsics ``(fx, fy, cx - x0, cy - y0)`` of crops at origins (N, 2) = (x0, y0)."""
    org = torch.as_tensor(crop_origin, dtype=torch.float64).reshape(-1, 2)
    n = org.shape[0]
    out = torch.empty(n, 4, dtype=torch.float64)
    out[:, 0], out[:, 1] = float(fx), float(fy)
    out[:, 2] = float(cx) - org[:, 0]
    out[:, 3] = float(cy) - org[:, 1]
    return out


def _check_intrinsics(intrinsics: Tensor, n: int) -> Tensor:
    """``intrinsics`` (N, 4) or (4,) as an (N, 4) tensor of real numbers, finite, with fx, fy > 0 (a complex one
    lost its imaginary part, a bool one read as 0 / 1; NaN, or a focal length of 0, gave a NaN flow unsaid)."""
    try:
        k = torch.as_tensor(intrinsics)
    except (TypeError, ValueError, RuntimeError):  # (a string, None, a ragged list: torch's own words)
        k = None
    if k is None or k.dtype == torch.bool or k.is_complex():
        raise TypeError(f"intrinsics must be real numbers (fx, fy, cx, cy), got {intrinsics!r}")
    if k.dim() == 1 and k.shape[0] == 4:
        k = k.unsqueeze(0).expand(n, 4)
    if k.shape != (n, 4):
        raise ValueError(f"intrinsics must be (N, 4) = ({n}, 4) (fx, fy, cx, cy) or (4,), got {tuple(k.shape)}")
    kd = k.detach()
    if not bool(torch.isfinite(kd).all() & (kd[:, :2] > 0).all()):
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {kd.tolist() if n <= 4 else kd.shape}")
    return k


def _baseline(baseline_m, n: int) -> Tensor:
    """``baseline_m`` (a number, or (N,) numbers: a tensor, array or list) as an (N,) tensor, each finite and
    > 0: a TypeError for no real numbers (a bool was taken as 1 m, a complex one lost its imaginary part), a
    ValueError for another length or a baseline that is not finite and positive (NaN / inf gave a NaN flow, 0
    a zero depth, a negative one points behind the camera: each a flow, unsaid)."""
    if isinstance(baseline_m, Tensor):
        b = baseline_m if baseline_m.dtype != torch.bool and not baseline_m.is_complex() else None
    else:
        try:
            arr = np.asarray(baseline_m)
        except ValueError:  # (a ragged sequence)
            arr = np.asarray(None)
        b = torch.as_tensor(arr.astype(np.float64)) if arr.dtype.kind in "iuf" else None
    if b is None:
        raise TypeError(f"baseline_m must be a real number or ({n},) real numbers [m], got {baseline_m!r}")
    b = b.reshape(-1)
    if b.shape[0] not in (1, n):
        raise ValueError(f"baseline_m must be a number or ({n},), got shape {tuple(b.shape)}")
    bad = ~(torch.isfinite(b.detach()) & (b.detach() > 0))
    if bool(bad.any()):
        where = f" (sample {int(bad.nonzero()[0, 0])})" if b.shape[0] > 1 else ""
        raise ValueError(f"baseline_m must be finite and > 0 m, got {b.detach()[bad][0].item()!r}{where}")
    return b.expand(n)


def depth_from_disparity(disp_px: Tensor, focal_px: float, baseline_m: float) -> Tensor:
    """Depth ``Z = f b / d`` [m] of disparities [px] (any shape, d > 0); ``focal_px`` and ``baseline_m``: finite
    numbers > 0 (inf gave an infinite depth, True a 1 m baseline)."""
    if not (is_number(baseline_m) and is_number(focal_px) and baseline_m > 0 and focal_px > 0):
        raise ValueError(f"depth from disparity needs focal_px > 0 and baseline_m > 0, got {focal_px}, {baseline_m}")
    return (float(focal_px) * float(baseline_m)) / disp_px


def upsample_disparity(disp: Tensor, size: tuple[int, int]) -> Tensor:
    """Disparity (N, C, h, w) in px of its grid -> (N, C, H, W) in px of the (H, W) grid: bilinear
    (``align_corners=False``, as :func:`learned.losses.upsample_flow`) times ``W / w``. ``size``: two integers
    >= 1 (a ValueError otherwise: 64.7 was truncated to 64)."""
    if disp.dim() != 4:
        raise ValueError(f"disparity must be (N, C, h, w), got shape {tuple(disp.shape)}")
    h, w = disp.shape[2], disp.shape[3]
    big_h, big_w = image_size(size)
    if (h, w) == (big_h, big_w):
        return disp
    return F.interpolate(disp, size=(big_h, big_w), mode="bilinear", align_corners=False) * (big_w / w)


def flow_from_disparity_pose(disp_px: Tensor, pose: Tensor, intrinsics: Tensor, baseline_m, num_bins: int,
                             min_depth_m: float = 1e-3, min_disparity_px: float = 1e-4) -> Tensor:
    """Dense flow (N, 2, H, W) in **px per bin** of a disparity (N, 1, H, W) [px, > 0] and a pose (N, 6)
    = (psi, beta, phi [rad], T [m]) through the camera (see the module docstring for the equations).

    ``intrinsics``: (N, 4) or (4,) ``(fx, fy, cx, cy)`` of the disparity's pixel grid (finite, fx, fy > 0);
    ``baseline_m``: a number or (N,) (finite, > 0 m); ``num_bins``: B of the volume (B - 1 bins span the
    window). Disparities below ``min_disparity_px`` are clamped to it (a saturated sigmoid would otherwise put
    points at infinity and make the flow NaN). Differentiable in ``disp_px`` and ``pose``; computed in their dtype.
    """
    for name, t in (("disp_px", disp_px), ("pose", pose)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if disp_px.dim() != 4 or disp_px.shape[1] != 1:
        raise ValueError(f"disparity must be (N, 1, H, W), got shape {tuple(disp_px.shape)}")
    n, _, h, w = disp_px.shape
    if pose.shape != (n, 6):
        raise ValueError(f"pose must be (N, 6) = ({n}, 6), got {tuple(pose.shape)}")
    if not disp_px.is_floating_point() or pose.dtype != disp_px.dtype:  # (a raw matmul dtype error otherwise)
        raise TypeError(f"disp_px and pose must be floating-point tensors of one dtype, got {disp_px.dtype} and "
                        f"{pose.dtype}")
    if not is_count(num_bins, 2):  # (int() took 5.5 as 5, and the text "5" as 5)
        raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
    dtype, device = disp_px.dtype, disp_px.device
    k = _check_intrinsics(intrinsics, n).to(dtype=dtype, device=device)
    b = _baseline(baseline_m, n).to(dtype=dtype, device=device)
    for name, value in (("min_depth_m", min_depth_m), ("min_disparity_px", min_disparity_px)):
        if not (is_number(value) and value > 0):  # (NaN made every flow NaN, 0 or less an inf / NaN one)
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    fx, fy, cx, cy = (k[:, i].view(n, 1, 1) for i in range(4))
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype, device=device), torch.arange(w, dtype=dtype, device=device),
                            indexing="ij")
    z = (fx * b.view(n, 1, 1)) / disp_px[:, 0].clamp(min=float(min_disparity_px))  # (N, H, W): Z = f b / d
    px = (xs - cx) / fx * z
    py = (ys - cy) / fy * z
    pts = torch.stack([px, py, z], 1).view(n, 3, h * w)
    rot = euler_to_matrix(pose[:, :3])
    moved = rot @ pts + pose[:, 3:].unsqueeze(2)  # (N, 3, HW)
    zm = moved[:, 2].clamp(min=float(min_depth_m))
    xs_new = fx.view(n, 1) * moved[:, 0] / zm + cx.view(n, 1)
    ys_new = fy.view(n, 1) * moved[:, 1] / zm + cy.view(n, 1)
    flow = torch.stack([xs_new.view(n, h, w) - xs, ys_new.view(n, h, w) - ys], 1)
    return flow / float(int(num_bins) - 1)


def _host64(a, name: str, item: tuple[int, ...]) -> np.ndarray:
    """``a`` (an array, a tensor, one that requires grad included, or nested lists) as a float64 numpy array
    of shape (N, *item); a shape whose trailing sizes are not ``item`` is a ValueError naming ``a``."""
    arr = np.asarray(a.detach().cpu() if isinstance(a, Tensor) else a, dtype=np.float64)
    if arr.ndim < len(item) or arr.shape[arr.ndim - len(item):] != item:
        raise ValueError(f"{name} must be (N, {', '.join(map(str, item))}) or {item}, got shape {arr.shape}")
    return arr.reshape(-1, *item)


def pose_to_relative_motion(pose) -> tuple[np.ndarray, np.ndarray]:
    """The camera's relative pose ``(R_rel (N, 3, 3), t_rel (N, 3))`` over the window (``T_c0_c1``, the
    convention of :mod:`eval.evaluate`) from network poses (N, 6): ``R_rel = R^T``, ``t_rel = -R^T T``."""
    p = torch.as_tensor(_host64(pose, "pose", (6,)))
    r = euler_to_matrix(p[:, :3])
    rt = r.transpose(1, 2)
    t = -(rt @ p[:, 3:].unsqueeze(2))[:, :, 0]
    return rt.numpy(), t.numpy()


def relative_motion_to_pose(r_rel, t_rel) -> np.ndarray:
    """Network poses (N, 6) = (psi, beta, phi, T) of the camera's relative poses ``(R_rel (N, 3, 3), t_rel
    (N, 3))`` (``T_c0_c1``): the inverse of :func:`pose_to_relative_motion` (``R = R_rel^T``, ``T = -R
    t_rel``; Euler angles of ``R = R_z(phi) R_y(beta) R_x(psi)`` with ``|beta| < pi / 2``). For ground
    truth in the network's terms (e.g. ``benchmarks/egodepth_loss_landscape.py``)."""
    rr = _host64(r_rel, "r_rel", (3, 3))
    tt = _host64(t_rel, "t_rel", (3,))
    if rr.shape[0] != tt.shape[0]:
        raise ValueError(f"{rr.shape[0]} rotations for {tt.shape[0]} translations")
    r = np.swapaxes(rr, 1, 2)
    out = np.empty((r.shape[0], 6))
    out[:, 0] = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    out[:, 1] = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    out[:, 2] = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    out[:, 3:] = -np.einsum("nij,nj->ni", r, tt)
    return out


def rotation_matrix_to_rotvec(r) -> np.ndarray:
    """Rotation vectors (N, 3) (axis times angle, rad) of rotation matrices (N, 3, 3) (log map; angles up to
    pi): :func:`cmax.se3.rotation_log`."""
    return rotation_log(_host64(r, "r", (3, 3)))
