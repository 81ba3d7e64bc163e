"""Training loss of the flow network (Zhu et al. 2019, eqs. 4-11): timestamp loss at every decoder
scale plus Charbonnier smoothness.

For each flow of the network (:class:`learned.network.FlowNet`, coarse to fine, px per bin of the
scale's own grid):

1. bring it to the input resolution (H, W): bilinear upsampling (``align_corners=False``, the
   pixel-centre-consistent resize), dx multiplied by ``W / w`` and dy by ``H / h``;
2. sample it at every event position (x, y) in input pixels: bilinear, pixel centres at integer
   coordinates (``grid_sample`` with ``align_corners=True`` and ``g = 2 x / (W - 1) - 1``; positions
   outside the image take the border value);
3. convert px per bin to px per window: multiply by ``B - 1`` (the volume's bins span the window:
   bin 0 at t0, bin B - 1 at t1; ``tau = (t - t0) / (t1 - t0)``);
4. feed the per-event flow to the timestamp loss (:func:`learned.torch_loss.timestamp_loss`, backend
   selector: numba on CPU, torch on GPU, by default), reduced as the mean over the samples.

Normalisation (a departure from the paper's text): the paper's eq. 7 is the plain sum of ``T_+^2 + T_-^2``
over the pixels (``normalize=False``). The default (``True`` / ``"touched"``) divides each reference time's
sum by its number of (pixel, polarity) cells with weight, the documented normalisation that
../shared/DESIGN.md asks of the loss kernels (a plain sum falls whenever the flow pushes events out of the
image). Where this package's notes speak of "the paper's settings" or "the paper's loss", they mean the
paper's loss with that count (``learned/train.py``).

Smoothness (eq. 9, :func:`charbonnier_smoothness_torch`): the definition of
:func:`cmax.smoothness.charbonnier_smoothness` (4-neighbourhood, every ordered pair,
``rho(a) = sqrt(a^2 + eps^2)``), applied to each scale's flow on its own grid in its own units. In
the loss it is **normalised** by default (``smooth_normalize=True``: divided by the number of terms,
i.e. the mean of rho, as EV-FlowNet's implementation does), so that it does not grow with the image
size the way the (pixel-normalised) timestamp loss does not; ``smooth_normalize=False`` gives the
literal sum. Mean over the samples.

Total: ``sum_scales w_s (L_time_s + lambda_1 L_smooth_s)`` with ``w_s = 1`` (``scale_weights``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor
from torch.nn import functional as F

from ._checks import image_size, is_count, nonfinite_names
from .ops import NonFiniteInputError, _as_offsets
from .torch_loss import timestamp_loss

__all__ = ["charbonnier_smoothness_torch", "flow_loss", "sample_flow_at_events", "teacher_loss", "upsample_flow"]


def charbonnier_smoothness_torch(flow: Tensor, eps: float = 1e-3, normalize: bool = False) -> Tensor:
    """Charbonnier smoothness per sample, (N,), of a flow (N, C, H, W) (or (C, H, W): a scalar).

    ``normalize=False``: exactly :func:`cmax.smoothness.charbonnier_smoothness` (weight 1): twice the sum
    over unordered 4-neighbour pairs of ``sqrt(d^2 + eps^2)``, every channel. ``normalize=True``: that
    divided by its number of terms ``2 C (H (W - 1) + (H - 1) W)`` (the mean of rho; 0 for a 1 x 1 image).
    """
    if not isinstance(flow, Tensor):
        raise TypeError(f"flow must be a torch.Tensor, got {type(flow).__name__}")
    single = flow.dim() == 3
    f = flow.unsqueeze(0) if single else flow
    if f.dim() != 4:
        raise ValueError(f"flow must be (N, C, H, W) or (C, H, W), got shape {tuple(flow.shape)}")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    n, c, h, w = f.shape
    total = f.new_zeros(n)
    e2 = float(eps) * float(eps)
    if w > 1:
        d = f[..., :, 1:] - f[..., :, :-1]
        total = total + 2.0 * torch.sqrt(d * d + e2).sum(dim=(1, 2, 3))
    if h > 1:
        d = f[..., 1:, :] - f[..., :-1, :]
        total = total + 2.0 * torch.sqrt(d * d + e2).sum(dim=(1, 2, 3))
    if normalize:
        terms = 2 * c * (h * (w - 1) + (h - 1) * w)
        total = total / max(terms, 1)
    return total[0] if single else total


def upsample_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """Flow (N, 2, h, w) in px of its grid to (N, 2, H, W) in px of the (H, W) grid: bilinear
    (``align_corners=False``), dx times ``W / w``, dy times ``H / h``. Identity when the sizes agree. ``size``:
    two integers >= 1 (a ValueError otherwise: 64.7 was truncated to 64, and the flow scaled by 64 / w)."""
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be (N, 2, h, w), got shape {tuple(flow.shape)}")
    h, w = flow.shape[2], flow.shape[3]
    big_h, big_w = image_size(size)
    if (h, w) == (big_h, big_w):
        return flow
    up = F.interpolate(flow, size=(big_h, big_w), mode="bilinear", align_corners=False)
    scale = torch.tensor([big_w / w, big_h / h], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)
    return up * scale


def sample_flow_at_events(flow: Tensor, x: Tensor, y: Tensor, offsets: Tensor | Sequence[int]) -> Tensor:
    """Bilinear samples (N_events, 2) of flow (B, 2, H, W) at event positions (x = column, y = row, pixel
    centres at integer coordinates; border value outside); event i belongs to sample b with
    ``offsets[b] <= i < offsets[b + 1]``. Differentiable in ``flow`` (``grid_sample``)."""
    for name, t in (("flow", flow), ("x", x), ("y", y)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if flow.dim() != 4:
        raise ValueError(f"flow must be (B, C, H, W), got shape {tuple(flow.shape)}")
    if x.dim() != 1 or y.shape != x.shape:
        raise ValueError(f"x and y must be (N,) of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    bad = nonfinite_names((("x", x), ("y", y)))
    if bad:  # (grid_sample gives a NaN position a finite value: the flow of some other pixel)
        raise NonFiniteInputError(f"sample_flow_at_events: {bad[0]} holds NaN/inf")
    num, ch, h, w = flow.shape
    n = x.shape[0]
    offs = _as_offsets(offsets, n, flow.device)
    if offs.shape[0] != num + 1 or int(offs[0]) != 0 or int(offs[-1]) != n:
        raise ValueError(f"offsets must be (B + 1,) = ({num + 1},) rising from 0 to N={n}, got {offs.tolist()}")
    counts = torch.diff(offs)
    if bool((counts < 0).any()):
        raise ValueError(f"offsets must be non-decreasing, got {offs.tolist()}")
    if n == 0:
        return flow.new_zeros(0, ch)
    batch = torch.repeat_interleave(torch.arange(num, device=flow.device), counts, output_size=n)
    pos = torch.arange(n, device=flow.device) - offs[:-1][batch]
    longest = int(counts.max())
    gx = x.to(flow.dtype) * (2.0 / max(w - 1, 1)) - 1.0
    gy = y.to(flow.dtype) * (2.0 / max(h - 1, 1)) - 1.0
    grid = flow.new_zeros(num, longest, 2)
    grid[batch, pos] = torch.stack([gx, gy], dim=1)
    out = F.grid_sample(flow, grid.view(num, 1, longest, 2), mode="bilinear", padding_mode="border",
                        align_corners=True)  # (B, C, 1, longest)
    return out[batch, :, 0, pos]  # (N, C)


def flow_loss(flows: Sequence[Tensor], events_batch: Mapping[str, Tensor], num_bins: int | None = None, *,
              lambda_smooth: float = 1.0, smooth_eps: float = 1e-3, smooth_normalize: bool = True,
              scale_weights: Sequence[float] | None = None, tau_refs: Sequence[float] = (0.0, 1.0),
              eps: float = 1e-9, normalize: bool | str = True, canvas_margin_px: int = 0,
              backend: str = "auto") -> dict[str, Tensor]:
    """The multi-scale unsupervised loss of a batch (see the module docstring).

    Args:
        flows: the network's flows, coarse to fine, (B, 2, h_s, w_s) in px per bin of their grid; the
            last one's size is the input resolution (H, W) of the events.
        events_batch: mapping with ``x``, ``y`` (N,) event positions in input pixels, ``tau`` (N,)
            normalised time in [0, 1], ``pol`` (N,) integer channel 0 (positive) / 1 (negative),
            ``offsets`` (B + 1,) (as :func:`learned.dataset.collate_event_windows` gives), and
            optionally ``volume`` (B, num_bins, H, W) to read ``num_bins`` from.
        num_bins: the volume's B (px per window = px per bin x (B - 1)); default from ``volume``.
        lambda_smooth: lambda_1 (the paper: 1.0). smooth_eps: Charbonnier eps. smooth_normalize: mean
            instead of sum (see the module docstring). scale_weights: per scale (default all 1).
        tau_refs, eps, backend: passed to :func:`learned.torch_loss.timestamp_loss`.
        normalize: ``True`` / ``"touched"``: each reference's sum divided by its number of cells with
            weight (the default; the paper's eq. 7 is the plain sum, ``False``: see the module
            docstring); ``"soft"``: divided by the soft cell count (:mod:`cmax.loss_kernels`);
            ``False`` / ``"none"``: the plain sum; ``"zero_flow"``: each sample's
            loss divided by its own loss at zero flow (a constant per sample: the loss reads as the
            fraction of the zero-flow loss, and its gradient is not distorted by a count that changes
            with the flow).
        canvas_margin_px: splat the warped events into a canvas larger than the image by this margin on
            every side, so that no flow lowers the loss by pushing events out of the image (the
            solver's guard, :mod:`cmax.patch_flow`); 0 keeps the image (the paper).

    Returns:
        ``{"loss": total, "timestamp": sum over scales, "smooth": lambda-weighted sum over scales,
        "timestamp_<s>", "smooth_<s>" (unweighted) for scale s = 0 (coarsest) .. S - 1}``, all scalars.
    """
    if len(flows) == 0:
        raise ValueError("flow_loss needs at least one flow")
    for key in ("x", "y", "tau", "pol", "offsets"):
        if key not in events_batch:
            raise KeyError(f"flow_loss: events_batch has no {key!r} (keys: {sorted(events_batch)})")
    if num_bins is None:
        if "volume" not in events_batch:
            raise ValueError("flow_loss: pass num_bins (events_batch has no 'volume' to read it from)")
        num_bins = int(events_batch["volume"].shape[1])
    if not is_count(num_bins, 2):  # (int() took 5.5 as 5, and the text "5" as 5)
        raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
    weights = [1.0] * len(flows) if scale_weights is None else [float(s) for s in scale_weights]
    if len(weights) != len(flows):
        raise ValueError(f"scale_weights has {len(weights)} entries for {len(flows)} flows")
    finest = flows[-1]
    if finest.dim() != 4 or finest.shape[1] != 2:
        raise ValueError(f"flows must be (B, 2, h, w), the finest is {tuple(finest.shape)}")
    size = (int(finest.shape[2]), int(finest.shape[3]))
    x, y, tau, pol = (events_batch[k] for k in ("x", "y", "tau", "pol"))
    device = finest.device
    x, y, tau, pol = (t.to(device) for t in (x, y, tau, pol))
    offsets = _as_offsets(events_batch["offsets"], x.shape[0], device)
    per_window = float(int(num_bins) - 1)
    modes = {True: "touched", False: "none", "touched": "touched", "none": "none", "soft": "soft",
             "zero_flow": "zero_flow"}
    if not isinstance(normalize, (bool, str)) or normalize not in modes:
        raise ValueError(f"normalize must be True, False, 'touched', 'soft', 'none' or 'zero_flow', got "
                         f"{normalize!r}")
    mode = modes[normalize]
    if not is_count(canvas_margin_px, 0):  # (int() took 1.5 as 1)
        raise ValueError(f"canvas_margin_px must be an integer >= 0, got {canvas_margin_px!r}")
    margin = int(canvas_margin_px)
    canvas = (size[0] + 2 * margin, size[1] + 2 * margin)
    xc, yc = (x + margin, y + margin) if margin else (x, y)

    def time_loss(u, v, reduction):
        return timestamp_loss(xc, yc, tau, pol, u, v, canvas[0], canvas[1], offsets, tau_refs, eps,
                              "none" if mode == "zero_flow" else mode, reduction, backend)

    if mode == "zero_flow":
        with torch.no_grad():
            zero = x.new_zeros(x.shape[0], dtype=finest.dtype)
            base = time_loss(zero, zero, "none").clamp(min=1e-12)
    out: dict[str, Tensor] = {}
    total_time = finest.new_zeros(())
    total_smooth = finest.new_zeros(())
    for s, flow in enumerate(flows):
        if flow.dim() != 4 or flow.shape[:2] != finest.shape[:2]:
            raise ValueError(f"flow {s} has shape {tuple(flow.shape)}; expected ({finest.shape[0]}, 2, h, w)")
        full = upsample_flow(flow, size)
        uv = sample_flow_at_events(full, x, y, offsets) * per_window
        u, v = uv[:, 0].contiguous(), uv[:, 1].contiguous()
        lt = (time_loss(u, v, "none") / base).mean() if mode == "zero_flow" else time_loss(u, v, "mean")
        ls = charbonnier_smoothness_torch(flow, smooth_eps, smooth_normalize).mean()
        out[f"timestamp_{s}"] = lt
        out[f"smooth_{s}"] = ls
        total_time = total_time + weights[s] * lt
        total_smooth = total_smooth + weights[s] * float(lambda_smooth) * ls
    out["timestamp"] = total_time
    out["smooth"] = total_smooth
    out["loss"] = total_time + total_smooth
    return out


def teacher_loss(flows: Sequence[Tensor], events_batch: Mapping[str, Tensor], num_bins: int,
                 eps: float = 1e-2) -> Tensor:
    """Distance of the network's flows to a teacher flow at the events: the mean over scales of the
    mean over events of the Charbonnier ``sqrt(d^2 + eps^2)`` of each component's difference, in pixels
    per window.

    The teacher (``events_batch["teacher"]``, (B, 2, H, W) px per window, from
    :class:`learned.dataset.EventWindowDataset` with ``teacher_files``) is the CMax solver's flow of the
    same events: no ground truth enters. It bootstraps training: the timestamp loss of these scenes
    has local minima near zero flow that gradient descent from a random network does not leave (the
    classical solver escapes them with its global search), while from a flow near the solver's the
    timestamp loss alone keeps the network there (measured: learned/train.py's module docstring).
    """
    if "teacher" not in events_batch:
        raise KeyError("teacher_loss: events_batch has no 'teacher' (use EventWindowDataset(teacher_files=...))")
    if len(flows) == 0:
        raise ValueError("teacher_loss needs at least one flow")
    if not is_count(num_bins, 2):  # (a num_bins of 1 gave 0 px per window: the distance to the teacher alone)
        raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
    finest = flows[-1]
    size = (int(finest.shape[2]), int(finest.shape[3]))
    teacher = events_batch["teacher"].to(finest.device, finest.dtype)
    if teacher.shape != (finest.shape[0], 2, *size):
        raise ValueError(f"teacher has shape {tuple(teacher.shape)}, expected {(finest.shape[0], 2, *size)}")
    x, y = events_batch["x"].to(finest.device), events_batch["y"].to(finest.device)
    offsets = _as_offsets(events_batch["offsets"], x.shape[0], finest.device)
    target = sample_flow_at_events(teacher, x, y, offsets)
    total = finest.new_zeros(())
    for flow in flows:
        uv = sample_flow_at_events(upsample_flow(flow, size), x, y, offsets) * float(int(num_bins) - 1)
        d = uv - target
        total = total + torch.sqrt(d * d + float(eps) ** 2).mean()
    return total / len(flows)
