"""EV-FlowNet-style flow network (Zhu et al. 2018/2019): event volume in, multi-scale flow out.

Architecture, with ``c = base_channels`` (64 at full width) and an input of (N, B, H, W), H and W
divisible by 16:

* encoder: four stages ``conv 3x3 stride 2 + ReLU`` with c, 2c, 4c, 8c channels
  (H/2, H/4, H/8, H/16);
* two residual blocks at H/16 (``x + conv(relu(conv(x)))``, 3x3, 8c channels, ReLU after the sum);
* decoder: four stages; stage k concatenates its input with the encoder skip of the same resolution,
  upsamples x2 (nearest) and applies ``conv 3x3 + ReLU`` (4c, 2c, c, c/2 channels), then predicts a
  flow with a 1x1 conv (2 channels); that flow is concatenated to the features fed to the next stage.

Output: a list of four flows (N, 2, h, w), coarse to fine, at H/8, H/4, H/2 and H (the finest at the
input resolution). Units: **pixels per bin of the scale's own grid** (a flow at H/8 is in H/8-grid
pixels; the loss scales it by 8 when bringing it to the input resolution), (dx, dy) in channels
(0, 1). The flow head is **linear** by default (``max_flow_px_per_bin=None``); with a number ``m`` it
is ``m * tanh(raw / m)`` (identity near zero, saturating at +-m), in each scale's own units: brought to
the input resolution, the H/8 flow saturates at +-8 m px per bin, the finest at +-m. (The paper does not
state the flow head's activation.)

Everything is convolutions, concatenations and nearest upsampling, so the model runs in
``torch.channels_last`` memory format (``model.to(memory_format=torch.channels_last)`` and a
channels_last input), which was 1.4-2.1x faster on CPU (../shared/DESIGN.md).

Parameter counts at B = 9 (tests hold them): full (c = 64) 14,132,584; half (32) 3,536,568;
quarter (16) 885,856 (../shared/DESIGN.md: 14.1 M, 3.5 M, 0.89 M).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ._checks import is_count, is_number

__all__ = ["WIDTHS", "FlowNet", "count_parameters"]

WIDTHS = {"full": 64, "half": 32, "quarter": 16}
"""Named widths: base channel counts (the encoder has base .. 8 x base channels)."""

_DIVISOR = 16


def _global_rng_kept():
    """A context in which torch's global CPU RNG is saved and restored: ``nn.Conv2d``'s constructor draws
    its default initialisation from that RNG, which :meth:`FlowNet.reset_parameters` then overwrites from
    the network's own seed. Without it, building a network advanced the global RNG (a later
    ``torch.rand`` drew other numbers than without the network), which the class says it does not touch."""
    return torch.random.fork_rng(devices=[])


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class _DecoderStage(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, head_channels: int = 2) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.flow = nn.Conv2d(out_channels, head_channels, 1)  # the per-scale prediction (named for the flow net)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = F.relu(self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest")))
        return x, self.flow(x)


class FlowNet(nn.Module):
    """EV-FlowNet-style encoder-decoder (see the module docstring).

    Args:
        num_bins: B, input channels (the event volume's bins).
        base_channels: c (64 full, 32 half, 16 quarter; :data:`WIDTHS`); must be even and >= 2.
        width: a name of :data:`WIDTHS` overriding ``base_channels`` (e.g. ``"quarter"``), or None.
        num_residual: residual blocks at the bottleneck (2 in EV-FlowNet).
        max_flow_px_per_bin: None for a linear flow head, else the tanh saturation value.
        seed: the initialisation seed (same seed, same weights; the global RNG is not touched).

    ``forward(volume)``: volume (N, B, H, W) float, H and W divisible by 16; returns the list of four
    flows (N, 2, H / 2^k, W / 2^k) for k = 3, 2, 1, 0 (coarse to fine), px per bin of their own grid.
    """

    head_channels = 2
    """Channels predicted at every decoder scale (2: the flow; a subclass may predict another quantity)."""

    def __init__(self, num_bins: int = 9, base_channels: int = 64, *, width: str | None = None,
                 num_residual: int = 2, max_flow_px_per_bin: float | None = None, seed: int = 0) -> None:
        super().__init__()
        if width is not None:
            if width not in WIDTHS:
                raise ValueError(f"width must be one of {sorted(WIDTHS)}, got {width!r}")
            base_channels = WIDTHS[width]
        # (checked, not passed through int(): a num_bins of 9.5 built the 9-bin network, the text "9" one too)
        if not is_count(num_bins, 1):
            raise ValueError(f"num_bins must be an integer >= 1, got {num_bins!r}")
        if not is_count(base_channels, 2) or base_channels % 2:
            raise ValueError(f"base_channels must be an even integer >= 2, got {base_channels!r}")
        if not is_count(num_residual, 0):
            raise ValueError(f"num_residual must be an integer >= 0, got {num_residual!r}")
        if max_flow_px_per_bin is not None and not (is_number(max_flow_px_per_bin) and max_flow_px_per_bin > 0):
            raise ValueError(f"max_flow_px_per_bin must be a finite number > 0 or None, got {max_flow_px_per_bin!r}")
        self.num_bins = int(num_bins)  # (a numpy integer as a Python int)
        self.base_channels = c = int(base_channels)
        num_residual = int(num_residual)
        self.max_flow_px_per_bin = None if max_flow_px_per_bin is None else float(max_flow_px_per_bin)
        enc = [c, 2 * c, 4 * c, 8 * c]
        with _global_rng_kept():
            self.encoder = nn.ModuleList()
            cin = self.num_bins
            for cout in enc:
                self.encoder.append(nn.Conv2d(cin, cout, 3, stride=2, padding=1))
                cin = cout
            self.residual = nn.Sequential(*[_ResidualBlock(8 * c) for _ in range(num_residual)])
            dec = [4 * c, 2 * c, c, c // 2]
            skips = enc[::-1]  # 8c, 4c, 2c, c: the encoder outputs from coarse to fine
            self.decoder = nn.ModuleList()
            cin = 8 * c
            hc = self.head_channels
            for k, cout in enumerate(dec):
                self.decoder.append(_DecoderStage(cin + skips[k], cout, hc))
                cin = cout + hc  # features + the predicted flow
        self.reset_parameters(seed)

    def reset_parameters(self, seed: int = 0) -> None:
        """Re-initialise every weight from ``seed`` (Kaiming-uniform as torch's default conv init, drawn
        from a private generator, in module order)."""
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_uniform_(m.weight, a=5 ** 0.5, generator=gen)
                    fan_in = m.weight.shape[1] * m.weight.shape[2] * m.weight.shape[3]
                    bound = 1.0 / fan_in ** 0.5
                    nn.init.uniform_(m.bias, -bound, bound, generator=gen)

    def _check(self, volume: Tensor) -> None:
        if not isinstance(volume, Tensor):
            raise TypeError(f"FlowNet input must be a torch.Tensor, got {type(volume).__name__}")
        if volume.dim() != 4:
            raise ValueError(f"FlowNet input must be (N, B, H, W), got shape {tuple(volume.shape)}")
        if volume.shape[1] != self.num_bins:
            raise ValueError(f"FlowNet input has {volume.shape[1]} channels, the network expects num_bins="
                             f"{self.num_bins}")
        h, w = volume.shape[2], volume.shape[3]
        if h % _DIVISOR or w % _DIVISOR or h == 0 or w == 0:
            raise ValueError(f"FlowNet input size {h} x {w} (H x W) must be a positive multiple of {_DIVISOR} in "
                             f"both dimensions (crop it, e.g. to {max(h // 16, 1) * 16} x {max(w // 16, 1) * 16})")

    def _head(self, raw: Tensor) -> Tensor:
        if self.max_flow_px_per_bin is None:
            return raw
        m = self.max_flow_px_per_bin
        return m * torch.tanh(raw / m)

    def forward(self, volume: Tensor) -> list[Tensor]:
        self._check(volume)
        return self.decode(*self.encode(volume))

    def encode(self, volume: Tensor) -> tuple[Tensor, list[Tensor]]:
        """(bottleneck (N, 8c, H/16, W/16) after the residual blocks, encoder skips fine to coarse); no
        input check (``forward`` does it)."""
        skips = []
        x = volume
        for conv in self.encoder:
            x = F.relu(conv(x))
            skips.append(x)
        return self.residual(x), skips

    def decode(self, x: Tensor, skips: list[Tensor]) -> list[Tensor]:
        """The decoder's per-scale predictions (coarse to fine) from :meth:`encode`'s output."""
        flows = []
        for k, stage in enumerate(self.decoder):
            x, raw = stage(torch.cat([x, skips[3 - k]], dim=1))
            flow = self._head(raw)
            flows.append(flow)
            if k < 3:
                x = torch.cat([x, flow], dim=1)
        return flows

    def extra_repr(self) -> str:
        return (f"num_bins={self.num_bins}, base_channels={self.base_channels}, "
                f"max_flow_px_per_bin={self.max_flow_px_per_bin}")
