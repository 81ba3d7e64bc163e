"""Learned motion estimation on the shared loss kernels (torch): the timestamp-loss op over the numba
kernel (:mod:`learned.ops`), its torch-native twin and the backend selector (:mod:`learned.torch_loss`),
the event volume in torch (:mod:`learned.volume`), the flow network (:mod:`learned.network`), its
multi-scale training loss (:mod:`learned.losses`) and the event-window dataset (:mod:`learned.dataset`,
imported on its own: it opens HDF5 files); the egomotion + depth network
(:mod:`learned.egodepth_network`), its camera geometry (:mod:`learned.egodepth_geometry`), stereo terms
(:mod:`learned.stereo_loss`) and loss (:mod:`learned.egodepth_loss`), with its stereo dataset, trainer
and predictor imported on their own (:mod:`learned.stereo_dataset`, :mod:`learned.train_egodepth`,
:mod:`learned.predict_egodepth`). ``cmax`` never imports this package."""

from .egodepth_geometry import euler_to_matrix, flow_from_disparity_pose, upsample_disparity
from .egodepth_loss import EGODEPTH_TERMS, egodepth_loss
from .egodepth_network import EgoDepthNet
from .losses import charbonnier_smoothness_torch, flow_loss, sample_flow_at_events, upsample_flow
from .network import WIDTHS, FlowNet, count_parameters
from .ops import (
    NumbaTimestampLoss,
    batched_timestamp_loss_op,
    concat_samples,
    offsets_from_sizes,
    timestamp_loss_op,
)
from .stereo_loss import (
    census_transform_torch,
    event_count_image,
    lr_consistency_loss,
    soft_census_transform_torch,
    stereo_census_loss,
    warp_by_disparity,
)
from .torch_loss import TimestampLossModule, pick_backend, timestamp_loss, timestamp_loss_torch
from .volume import batched_event_volume, event_volume, event_volume_from_events

__all__ = [
    "EGODEPTH_TERMS",
    "WIDTHS",
    "EgoDepthNet",
    "FlowNet",
    "NumbaTimestampLoss",
    "TimestampLossModule",
    "batched_event_volume",
    "batched_timestamp_loss_op",
    "census_transform_torch",
    "charbonnier_smoothness_torch",
    "concat_samples",
    "count_parameters",
    "egodepth_loss",
    "euler_to_matrix",
    "event_count_image",
    "event_volume",
    "event_volume_from_events",
    "flow_from_disparity_pose",
    "flow_loss",
    "lr_consistency_loss",
    "offsets_from_sizes",
    "pick_backend",
    "sample_flow_at_events",
    "soft_census_transform_torch",
    "stereo_census_loss",
    "timestamp_loss",
    "timestamp_loss_op",
    "timestamp_loss_torch",
    "upsample_disparity",
    "upsample_flow",
    "warp_by_disparity",
]
