"""Learned motion estimation on the shared loss kernels (torch): the timestamp-loss op over the numba
kernel (:mod:`learned.ops`), its torch-native twin and the backend selector (:mod:`learned.torch_loss`),
and the event volume in torch (:mod:`learned.volume`). ``cmax`` never imports this package."""

from .ops import (
    NumbaTimestampLoss,
    batched_timestamp_loss_op,
    concat_samples,
    offsets_from_sizes,
    timestamp_loss_op,
)
from .torch_loss import TimestampLossModule, pick_backend, timestamp_loss, timestamp_loss_torch
from .volume import batched_event_volume, event_volume, event_volume_from_events

__all__ = [
    "NumbaTimestampLoss",
    "TimestampLossModule",
    "batched_event_volume",
    "batched_timestamp_loss_op",
    "concat_samples",
    "event_volume",
    "event_volume_from_events",
    "offsets_from_sizes",
    "pick_backend",
    "timestamp_loss",
    "timestamp_loss_op",
    "timestamp_loss_torch",
]

# the flow network and its training loss (learned.dataset is imported on its own: it reads files through eval.mvsec)
from .losses import charbonnier_smoothness_torch, flow_loss, sample_flow_at_events, upsample_flow  # noqa: E402
from .network import WIDTHS, FlowNet, count_parameters  # noqa: E402

__all__ += ["WIDTHS", "FlowNet", "charbonnier_smoothness_torch", "count_parameters", "flow_loss",
            "sample_flow_at_events", "upsample_flow"]
