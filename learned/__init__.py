"""Learned motion estimation on the shared loss kernels (torch): the timestamp-loss op over the numba
kernel (:mod:`learned.ops`), its torch-native twin and the backend selector (:mod:`learned.torch_loss`),
the event volume in torch (:mod:`learned.volume`), the flow network (:mod:`learned.network`), its
multi-scale training loss (:mod:`learned.losses`) and the event-window dataset (:mod:`learned.dataset`,
imported on its own: it opens HDF5 files). ``cmax`` never imports this package."""

from .losses import charbonnier_smoothness_torch, flow_loss, sample_flow_at_events, upsample_flow
from .network import WIDTHS, FlowNet, count_parameters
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
    "WIDTHS",
    "FlowNet",
    "NumbaTimestampLoss",
    "TimestampLossModule",
    "batched_event_volume",
    "batched_timestamp_loss_op",
    "charbonnier_smoothness_torch",
    "concat_samples",
    "count_parameters",
    "event_volume",
    "event_volume_from_events",
    "flow_loss",
    "offsets_from_sizes",
    "pick_backend",
    "sample_flow_at_events",
    "timestamp_loss",
    "timestamp_loss_op",
    "timestamp_loss_torch",
    "upsample_flow",
]
