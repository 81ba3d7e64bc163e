"""The egomotion + depth network (Zhu et al. 2019, sec. 3.4): the flow network's encoder-decoder
predicting disparity at every decoder scale, and a pose head on the shared encoder.

* Disparity: :class:`learned.network.FlowNet`'s encoder, residual blocks and decoder (same widths,
  skips, upsampling; :meth:`FlowNet.encode` / :meth:`FlowNet.decode`), with one channel per decoder
  scale and the final activation a **sigmoid scaled by the image width**: at a scale of grid width
  ``w_s`` the disparity is ``max_disparity_px * (w_s / W) * sigmoid(raw)`` px of that grid (W the
  input width), with ``max_disparity_px`` the training input's width (256 in the paper), fixed in the
  architecture so that a larger input at prediction time keeps the units. The sigmoid value (a fraction of the width)
  is what is concatenated into the next decoder stage. The heads' biases start at
  ``logit(init_disparity_fraction)`` (default 1 % of the width: about 2.6 px at 256 px, 7.8 m with
  MVSEC's f b = 20 px m), so that training starts from plausible depths rather than 0.16 m.
* Pose: strided ``3 x 3`` convolutions (stride 2, ReLU between) from the bottleneck (H/16: 16 x 16 for
  a 256 x 256 input) down to 1 x 1 with 6 channels (4 stride-2 stages: 16, 8, 4, 2, 1; a larger input
  is averaged over what remains; a 128 x 128 input, the kept checkpoint's training crop, has an 8 x 8
  bottleneck, 8, 4, 2, 1, 1, and its last stage sees only its kernel's centre tap), scaled: Euler
  angles ``(psi, beta, phi) = rotation_scale * out[:3]`` [rad] and translation
  ``T = translation_scale * out[3:]`` [m] of the motion over the window (conventions:
  :mod:`learned.egodepth_geometry`). The two scales are not in the paper, whose six channels are the
  angles and the translation themselves (``rotation_scale = translation_scale = 1``): they set how far
  one unit of the head's output turns and moves the camera (defaults 0.01 rad and 0.1 m), a scaling of
  the pose's gradient steps against the disparity's; the paper's Euler order is not stated either (here
  ``R_z R_y R_x``).

``forward(volume)`` returns ``{"disparity": [(N, 1, H/8, W/8), (N, 1, H/4, W/4), (N, 1, H/2, W/2),
(N, 1, H, W)] (px of each grid, coarse to fine), "pose": (N, 6)}``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ._checks import is_count, is_number
from .network import FlowNet, _global_rng_kept

__all__ = ["EgoDepthNet"]

_POSE_STAGES = 4


class EgoDepthNet(FlowNet):
    """Disparity + pose network (see the module docstring).

    Args:
        num_bins, base_channels, width, num_residual, seed: as :class:`learned.network.FlowNet`.
        max_disparity_px: disparity of a sigmoid of 1 at the finest scale (the training input's width).
        init_disparity_fraction: initial sigmoid value of the disparity heads (in (0, 1)).
        rotation_scale: radians per unit of the pose head's angle outputs.
        translation_scale: metres per unit of its translation outputs.
        pose_channels: channels of the pose head's strided convolutions (default 4 c).
    """

    head_channels = 1

    def __init__(self, num_bins: int = 9, base_channels: int = 64, *, width: str | None = None,
                 num_residual: int = 2, max_disparity_px: float = 256.0, init_disparity_fraction: float = 0.01,
                 rotation_scale: float = 0.01, translation_scale: float = 0.1, pose_channels: int | None = None,
                 seed: int = 0) -> None:
        for name, v in (("max_disparity_px", max_disparity_px), ("rotation_scale", rotation_scale),
                        ("translation_scale", translation_scale)):
            if not (is_number(v) and v > 0):  # (a bool was taken as 1)
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (is_number(init_disparity_fraction) and 0 < init_disparity_fraction < 1):  # (float() took text)
            raise ValueError(f"init_disparity_fraction must be a number in (0, 1), got {init_disparity_fraction!r}")
        if pose_channels is not None and not is_count(pose_channels, 1):
            raise ValueError(f"pose_channels must be an integer >= 1 or None, got {pose_channels!r}")
        super().__init__(num_bins, base_channels, width=width, num_residual=num_residual, seed=seed)
        self.max_disparity_px = float(max_disparity_px)
        self.init_disparity_fraction = float(init_disparity_fraction)
        self.rotation_scale = float(rotation_scale)
        self.translation_scale = float(translation_scale)
        self.pose_channels = pc = 4 * self.base_channels if pose_channels is None else int(pose_channels)
        convs = []
        cin = 8 * self.base_channels
        with _global_rng_kept():  # (the seeded reset_parameters below draws the weights)
            for k in range(_POSE_STAGES):
                convs.append(nn.Conv2d(cin, 6 if k == _POSE_STAGES - 1 else pc, 3, stride=2, padding=1))
                cin = pc
        self.pose = nn.ModuleList(convs)
        self._pose_built = True
        self.reset_parameters(seed)

    def reset_parameters(self, seed: int = 0) -> None:
        """FlowNet's seeded initialisation of every convolution (pose head included, in module order),
        then the disparity heads' biases set to ``logit(init_disparity_fraction)``."""
        if not getattr(self, "_pose_built", False):
            return  # FlowNet.__init__'s call: the pose head is not there yet; __init__ calls again
        super().reset_parameters(seed)
        p = self.init_disparity_fraction
        with torch.no_grad():
            for stage in self.decoder:
                stage.flow.bias.fill_(math.log(p / (1.0 - p)))

    def _head(self, raw: Tensor) -> Tensor:
        return torch.sigmoid(raw)

    def forward(self, volume: Tensor) -> dict:
        self._check(volume)
        x, skips = self.encode(volume)
        fractions = self.decode(x, skips)
        w = volume.shape[3]
        disp = [f * (self.max_disparity_px * f.shape[3] / w) for f in fractions]
        p = x
        for k, conv in enumerate(self.pose):
            p = conv(p)
            if k < len(self.pose) - 1:
                p = F.relu(p)
        p = p.mean(dim=(2, 3))
        pose = torch.cat([p[:, :3] * self.rotation_scale, p[:, 3:] * self.translation_scale], 1)
        return {"disparity": disp, "pose": pose}

    def extra_repr(self) -> str:
        return (f"num_bins={self.num_bins}, base_channels={self.base_channels}, "
                f"max_disparity_px={self.max_disparity_px}, rotation_scale={self.rotation_scale}, "
                f"translation_scale={self.translation_scale}")
