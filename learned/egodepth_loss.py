"""Training loss of the egomotion + depth network (Zhu et al. 2019, sec. 3.4):

    L_SFM = L_temporal + lambda_2 L_stereo + lambda_3 L_consistency + lambda_4 L_smoothness

with the paper's weights ``lambda_2..4 = 1.0, 0.1, 0.2``, applied at every decoder scale s (weights
``scale_weights``, default 1) and summed. For each camera c in (left, right) and scale s, from the
network's disparity ``d_c,s`` (px of the scale's grid) and pose of that camera's volume:

* **temporal** (eqs. 4-8, 12-13): ``d_c,s`` upsampled to the input resolution
  (:func:`learned.egodepth_geometry.upsample_disparity`), the rigid flow in px per bin through the
  camera (:func:`learned.egodepth_geometry.flow_from_disparity_pose`: intrinsics of the crop,
  baseline), sampled at the events (:func:`learned.losses.sample_flow_at_events`), times ``B - 1``
  (px per window), into the shared timestamp loss (:func:`learned.torch_loss.timestamp_loss`);
  ``L_temporal = L_time(left) + L_time(right)``.
* **stereo** (sec. 3.4.2): the events warped by that flow to ``stereo_tau_ref`` (eq. 4; default the
  window's middle) are splatted into an event-count image (:func:`learned.stereo_loss.event_count_image`),
  soft census transformed (window ``census_window``, ``census_beta``), and compared across cameras by
  :func:`learned.stereo_loss.stereo_census_loss` (Charbonnier, both directions) under the scale's
  disparity. With ``stereo_resolution = "input"`` (the default) this happens on the input grid, the
  scale's disparity upsampled to it as for the temporal term (the full-resolution multi-scale loss of
  Godard et al., ICCV 2019, Monodepth2). With ``"scale"`` it happens on the scale's own grid
  (coordinates ``(x + 0.5) w / W - 0.5``). The paper does not say which. Measured on the simulated
  drive at half scale (disparities of 0.5-2 px): on the coarse grids a disparity is a fraction of a
  pixel, and the census term there was lowest at zero disparity (the H/8 and H/4 terms rose
  monotonically with the ground-truth disparity scaled by 0 .. 3). Those terms pulled the training
  towards zero disparity, and it collapsed there. On the input grid every scale's term is lowest at
  the ground truth (12 % below zero disparity).
  Census (departures from the paper's text): the paper encodes each pixel by the *sign* of its
  differences to the ``W^2`` pixels of its window and gives no ``W``; the loss uses the soft census
  ``d / sqrt(d^2 + census_beta^2)`` because the sign's derivative is 0 almost everywhere: with it the term
  passes no gradient to the deblurring, so none to the pose (only the warp by disparity differentiates;
  measured: a shift of the events gets an exact 0, the soft census a non-zero gradient). The centre
  (always 0) is left out, ``W^2 - 1`` channels; ``census_window`` defaults to 7 here and to 5 in
  :class:`learned.train_egodepth.EgoDepthConfig`.
* **consistency**: :func:`learned.stereo_loss.lr_consistency_loss` of ``d_left,s`` and ``d_right,s``.
* **smoothness** (eq. 9): :func:`learned.losses.charbonnier_smoothness_torch` of both disparities
  (normalised: the mean of rho, as the flow loss).
* **outside** (not in the paper; weight ``lambda_outside``, default 0: off, and then not logged): the
  mean over events, both cameras and both reference times of how far (px) each warped event lies
  outside the image, 0 for events inside. Without it, both the timestamp loss and the census of the
  count images are smallest when the flow pushes every event off the image, a solution that
  CPU-sized training runs fell into (``learned/train_egodepth.py``). With ``outside_margin_px`` = m > 0
  only the distance beyond m px outside the image counts: a forward motion expands the events past the
  crop's edges, and with the GT depth and pose of the half-scale training drive (m = 0, weight 1) the
  total was lowest at half the true translation (``benchmarks/README.md``).

Dither (``dither_px`` > 0): the event coordinates used by the temporal and stereo terms are moved by
a fixed, seeded sub-pixel offset, uniform in ``[-dither_px / 2, dither_px / 2)`` per axis (event ``i``
of a camera always gets the ``i``-th draw of ``torch.Generator().manual_seed(dither_seed)``), as the
classical solvers do (../shared/DESIGN.md): on integer sensor coordinates the timestamp loss is lowest
at exactly zero flow and jumps at any motion, a trap at the network's start (near-zero pose); spread
inside their pixels the events give a loss that falls towards the true motion.

Every term is the mean over the batch's samples. The returned dict holds the total ``loss``, the
unweighted sums over scales ``temporal``, ``stereo``, ``consistency``, ``smoothness``, and the
unweighted per-scale terms ``<term>_<s>`` (s = 0 coarsest).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor
from torch.nn import functional as F

from ._checks import is_count
from .egodepth_geometry import flow_from_disparity_pose, upsample_disparity
from .losses import charbonnier_smoothness_torch, sample_flow_at_events
from .stereo_loss import event_count_image, lr_consistency_loss, soft_census_transform_torch, stereo_census_loss
from .torch_loss import timestamp_loss

__all__ = ["EGODEPTH_TERMS", "camera_flow_at_events", "disparity_teacher_loss", "egodepth_loss", "pose_teacher_loss"]

EGODEPTH_TERMS = ("temporal", "stereo", "consistency", "smoothness")
"""The loss terms, in the order of the paper's total."""

STEREO_RESOLUTIONS = ("scale", "input")
"""Where the stereo census term of a decoder scale is computed (``stereo_resolution``)."""

_EVENT_KEYS = ("x", "y", "tau", "pol", "offsets")


def camera_flow_at_events(disp: Tensor, pose: Tensor, events: Mapping[str, Tensor], intrinsics: Tensor,
                          baseline_m, num_bins: int, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """``(flow (N, 2, H, W) px per bin, uv (N_events, 2) px per window)``: the rigid flow of one scale's
    disparity ``disp`` (N, 1, h, w) and ``pose`` (N, 6) at the input resolution ``size``, and sampled at
    the events of ``events`` (``x``, ``y``, ``offsets``)."""
    full = upsample_disparity(disp, size)
    flow = flow_from_disparity_pose(full, pose, intrinsics, baseline_m, num_bins)
    uv = sample_flow_at_events(flow, events["x"].to(flow.dtype), events["y"].to(flow.dtype),
                               events["offsets"]) * float(int(num_bins) - 1)
    return flow, uv


def egodepth_loss(out_left: Mapping, out_right: Mapping, batch: Mapping, num_bins: int | None = None, *,
                  lambda_stereo: float = 1.0, lambda_consistency: float = 0.1, lambda_smooth: float = 0.2,
                  census_window: int = 7, census_beta: float = 0.1, charbonnier_eps: float = 1e-3,
                  smooth_eps: float = 1e-3, stereo_tau_ref: float = 0.5,
                  dither_px: float = 0.0, dither_seed: int = 0, stereo_resolution: str = "input",
                  lambda_outside: float = 0.0, outside_margin_px: float = 0.0,
                  scale_weights: Sequence[float] | None = None,
                  tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9, normalize: bool | str = True,
                  backend: str = "auto") -> dict[str, Tensor]:
    """The loss of a stereo batch (see the module docstring).

    Args:
        out_left, out_right: the network's outputs (``{"disparity": [coarse .. fine (N, 1, h, w)],
            "pose": (N, 6)}``) on the left and right volumes.
        batch: ``{"left": events, "right": events, "intrinsics_left": (N, 4), "intrinsics_right": (N, 4),
            "baseline_m": (N,), "cx_offset_px": (N,) (optional: cx_left - cx_right, default 0)}``, events
            a mapping with ``x``, ``y`` (input pixels), ``tau``, ``pol``, ``offsets`` and optionally
            ``volume`` (as :func:`learned.stereo_dataset.collate_stereo_windows` gives).
        num_bins: the volume's B (default from ``batch["left"]["volume"]``).
        lambda_stereo, lambda_consistency, lambda_smooth: lambda_2, lambda_3, lambda_4.
        census_window, census_beta: the soft census. charbonnier_eps: rho of the census difference.
        smooth_eps: of the disparity smoothness. stereo_tau_ref: deblurring time of the count images.
        dither_px, dither_seed: the coordinates' sub-pixel dither (0: none; see the module docstring).
        lambda_outside: weight of the ``outside`` term (0: off; see the module docstring).
        outside_margin_px: the distance outside the image that the ``outside`` term does not count (px).
        stereo_resolution: ``"scale"`` (count images, census and warp on each scale's grid) or ``"input"``
            (every scale's disparity upsampled to the input grid first; see the module docstring).
        scale_weights, tau_refs, eps, normalize, backend: as :func:`learned.losses.flow_loss`.
    """
    for name, out in (("out_left", out_left), ("out_right", out_right)):
        if "disparity" not in out or "pose" not in out:
            raise KeyError(f"egodepth_loss: {name} must hold 'disparity' and 'pose' (got {sorted(out)})")
    for cam in ("left", "right"):
        if cam not in batch:
            raise KeyError(f"egodepth_loss: batch has no {cam!r} events (keys: {sorted(batch)})")
        for key in _EVENT_KEYS:
            if key not in batch[cam]:
                raise KeyError(f"egodepth_loss: batch[{cam!r}] has no {key!r} (keys: {sorted(batch[cam])})")
    for key in ("intrinsics_left", "intrinsics_right", "baseline_m"):
        if key not in batch:
            raise KeyError(f"egodepth_loss: batch has no {key!r} (keys: {sorted(batch)})")
    if num_bins is None:
        if "volume" not in batch["left"]:
            raise ValueError("egodepth_loss: pass num_bins (batch['left'] has no 'volume' to read it from)")
        num_bins = int(batch["left"]["volume"].shape[1])
    if not is_count(num_bins, 2):  # (int() took 5.5 as 5, and the text "5" as 5)
        raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
    if not (lambda_outside >= 0 and math.isfinite(lambda_outside)):
        raise ValueError(f"lambda_outside must be a finite number >= 0, got {lambda_outside}")
    if not (outside_margin_px >= 0 and math.isfinite(outside_margin_px)):
        raise ValueError(f"outside_margin_px must be a finite number >= 0, got {outside_margin_px}")
    if stereo_resolution not in STEREO_RESOLUTIONS:
        raise ValueError(f"stereo_resolution must be one of {STEREO_RESOLUTIONS}, got {stereo_resolution!r}")
    disp_l, disp_r = list(out_left["disparity"]), list(out_right["disparity"])
    if len(disp_l) == 0 or len(disp_l) != len(disp_r):
        raise ValueError(f"egodepth_loss: {len(disp_l)} left and {len(disp_r)} right disparity scales")
    weights = [1.0] * len(disp_l) if scale_weights is None else [float(w) for w in scale_weights]
    if len(weights) != len(disp_l):
        raise ValueError(f"scale_weights has {len(weights)} entries for {len(disp_l)} scales")
    finest = disp_l[-1]
    size = (int(finest.shape[2]), int(finest.shape[3]))
    dtype, device = finest.dtype, finest.device
    ev = {cam: {k: torch.as_tensor(batch[cam][k]).to(device) for k in _EVENT_KEYS} for cam in ("left", "right")}
    if not (dither_px >= 0 and math.isfinite(dither_px)):
        raise ValueError(f"dither_px must be a finite number >= 0, got {dither_px}")
    if dither_px > 0:
        for cam in ("left", "right"):
            n = ev[cam]["x"].shape[0]
            gen = torch.Generator().manual_seed(int(dither_seed))
            jitter = (torch.rand(2, n, generator=gen, dtype=torch.float64) - 0.5) * float(dither_px)
            jitter = jitter.to(device=device, dtype=dtype)
            ev[cam]["x"] = ev[cam]["x"].to(dtype) + jitter[0]
            ev[cam]["y"] = ev[cam]["y"].to(dtype) + jitter[1]
    intr = {"left": torch.as_tensor(batch["intrinsics_left"]).to(device, dtype),
            "right": torch.as_tensor(batch["intrinsics_right"]).to(device, dtype)}
    base = torch.as_tensor(batch["baseline_m"]).to(device, dtype)
    cx_off = torch.as_tensor(batch.get("cx_offset_px", 0.0)).to(device, dtype)
    poses = {"left": out_left["pose"], "right": out_right["pose"]}
    out: dict[str, Tensor] = {}
    totals = {t: finest.new_zeros(()) for t in EGODEPTH_TERMS}
    weighted = finest.new_zeros(())
    lam = {"temporal": 1.0, "stereo": float(lambda_stereo), "consistency": float(lambda_consistency),
           "smoothness": float(lambda_smooth)}
    for s, (dl, dr) in enumerate(zip(disp_l, disp_r, strict=True)):
        if dl.shape != dr.shape or dl.dim() != 4 or dl.shape[1] != 1:
            raise ValueError(f"scale {s}: left {tuple(dl.shape)} and right {tuple(dr.shape)} disparities must be "
                             "(N, 1, h, w) of one shape")
        if stereo_resolution == "input":
            sdl, sdr = upsample_disparity(dl, size), upsample_disparity(dr, size)
        else:
            sdl, sdr = dl, dr
        h, w = int(sdl.shape[2]), int(sdl.shape[3])
        scale_x, scale_y = w / size[1], h / size[0]
        temporal = finest.new_zeros(())
        outside = finest.new_zeros(())
        census = {}
        for cam, d in (("left", dl), ("right", dr)):
            e = ev[cam]
            _, uv = camera_flow_at_events(d, poses[cam], e, intr[cam], base, int(num_bins), size)
            u, v = uv[:, 0].contiguous(), uv[:, 1].contiguous()
            x, y, tau = e["x"].to(dtype), e["y"].to(dtype), e["tau"].to(dtype)
            temporal = temporal + timestamp_loss(x, y, tau, e["pol"], u, v, size[0], size[1], e["offsets"],
                                                 tau_refs, eps, normalize, "mean", backend)
            if lambda_outside > 0:
                for ref in tau_refs:
                    outside = outside + _outside_px(x + (float(ref) - tau) * u, y + (float(ref) - tau) * v,
                                                    size, float(outside_margin_px)) / (2 * len(tau_refs))
            dt = float(stereo_tau_ref) - tau
            xs = (x + dt * u + 0.5) * scale_x - 0.5
            ys = (y + dt * v + 0.5) * scale_y - 0.5
            img = event_count_image(xs, ys, e["offsets"], h, w)
            census[cam] = soft_census_transform_torch(img, census_window, census_beta)
        terms = {
            "temporal": temporal,
            "stereo": stereo_census_loss(census["left"], census["right"], sdl, sdr, charbonnier_eps,
                                         cx_off * scale_x).mean(),
            "consistency": lr_consistency_loss(dl, dr, cx_off * (dl.shape[3] / size[1])).mean(),
            "smoothness": charbonnier_smoothness_torch(torch.cat([dl, dr], 1), smooth_eps, True).mean(),
        }
        for t in EGODEPTH_TERMS:
            out[f"{t}_{s}"] = terms[t]
            totals[t] = totals[t] + weights[s] * terms[t]
            weighted = weighted + weights[s] * lam[t] * terms[t]
        if lambda_outside > 0:
            out[f"outside_{s}"] = outside
            totals["outside"] = totals.get("outside", finest.new_zeros(())) + weights[s] * outside
            weighted = weighted + weights[s] * float(lambda_outside) * outside
    out.update(totals)
    out["loss"] = weighted
    return out


def disparity_teacher_loss(out_left: Mapping, batch: Mapping) -> Tensor:
    """Mean over decoder scales of the mean absolute difference (px of the input grid) between the left
    disparity (each scale upsampled to the input grid, :func:`learned.egodepth_geometry.upsample_disparity`)
    and ``batch["teacher_disparity"]`` (B, 1, H, W; NaN = no teacher there) at the left events' pixels.

    The teacher is the classical stereo solver's depth of the same window
    (:class:`learned.stereo_dataset.StereoEventWindowDataset` with ``teacher_files``): label-free, as the
    flow network's teacher term (:func:`learned.losses.teacher_loss`). Zero (with a gradient of zero) when
    no event has a teacher value.
    """
    if "teacher_disparity" not in batch:
        raise KeyError("disparity_teacher_loss: batch has no 'teacher_disparity' "
                       "(use StereoEventWindowDataset(teacher_files=...))")
    disp = list(out_left["disparity"])
    finest = disp[-1]
    size = (int(finest.shape[2]), int(finest.shape[3]))
    teacher = torch.as_tensor(batch["teacher_disparity"]).to(finest.device, finest.dtype)
    if teacher.shape != (finest.shape[0], 1, *size):
        raise ValueError(f"teacher_disparity has shape {tuple(teacher.shape)}, expected "
                         f"{(finest.shape[0], 1, *size)}")
    ev = batch["left"]
    x, y = torch.as_tensor(ev["x"]).to(finest.device), torch.as_tensor(ev["y"]).to(finest.device)
    offsets = torch.as_tensor(ev["offsets"]).to(finest.device)
    # nearest pixel of each event (the events sit on integer pixels of the crop)
    xi = x.round().long().clamp(0, size[1] - 1)
    yi = y.round().long().clamp(0, size[0] - 1)
    counts = torch.diff(offsets)
    b = torch.repeat_interleave(torch.arange(finest.shape[0], device=finest.device), counts)
    target = teacher[b, 0, yi, xi]
    valid = torch.isfinite(target)
    if not bool(valid.any()):
        return finest.sum() * 0.0
    total = finest.new_zeros(())
    for d in disp:
        full = upsample_disparity(d, size)
        total = total + (full[b, 0, yi, xi][valid] - target[valid]).abs().mean()
    return total / len(disp)


def pose_teacher_loss(out_left: Mapping, batch: Mapping) -> Tensor:
    """Mean over the samples with a teacher of the distance (m) between the predicted translation
    (``out_left["pose"][:, 3:]``) and ``batch["teacher_pose"][:, 3:]`` (B, 6; NaN = no teacher): the
    classical stereo solver's motion of the sample's window in the network's terms
    (:class:`learned.stereo_dataset.StereoEventWindowDataset` with ``teacher_files``), label-free like
    :func:`disparity_teacher_loss`. Only the translation: the solver's rotation is worse than what the
    network learns by itself (measured on the held-out half-scale drive: ARRE 0.0067 rad with the
    solver's direction search, 0.022 before it, against the network's 0.0014-0.0038). Zero (with a
    gradient of zero) when no sample has a teacher."""
    if "teacher_pose" not in batch:
        raise KeyError("pose_teacher_loss: batch has no 'teacher_pose' (use StereoEventWindowDataset(teacher_files="
                       "...) with stereo-egomotion result files, which hold the motion)")
    pose = out_left["pose"]
    teacher = torch.as_tensor(batch["teacher_pose"]).to(pose.device, pose.dtype)
    if teacher.shape != pose.shape:
        raise ValueError(f"teacher_pose has shape {tuple(teacher.shape)}, expected {tuple(pose.shape)}")
    valid = torch.isfinite(teacher).all(dim=1)
    if not bool(valid.any()):
        return pose.sum() * 0.0
    diff = pose[valid, 3:] - teacher[valid, 3:]
    return ((diff * diff).sum(dim=1) + 1e-12).sqrt().mean()  # the epsilon: a finite gradient at zero


def _outside_px(xw: Tensor, yw: Tensor, size: tuple[int, int], margin: float = 0.0) -> Tensor:
    """Mean over events of the L1 distance (px) of warped positions outside ``[-m, W-1+m] x [-m, H-1+m]``."""
    h, w = size
    m = float(margin)
    d = F.relu(-xw - m) + F.relu(xw - (w - 1) - m) + F.relu(-yw - m) + F.relu(yw - (h - 1) - m)
    return d.mean() if d.numel() else d.sum()
