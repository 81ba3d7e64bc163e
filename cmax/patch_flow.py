"""Per-patch optical flow for one window of events (interface; solver being written)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from .events import Events

__all__ = ["FlowResult", "PatchFlowConfig", "solve_patch_flow"]


@dataclass(frozen=True)
class PatchFlowConfig:
    """Settings of the patch-flow solver (all recorded as attributes of a result file)."""

    patch_size: int = 16
    model: str = "constant"
    min_events: int = 100

    def to_attrs(self) -> dict:
        """Flat dict of plain values, for HDF5 attributes."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class FlowResult:
    """The solver's answer for one window.

    flow_px_per_s: (2, H, W) float32 dense flow (dx, dy) in pixels per second.
    patch_flow_px_per_s: (2, gh, gw) float32 per-patch parameters in pixels per second.
    """

    t0_s: float
    t1_s: float
    flow_px_per_s: np.ndarray
    patch_flow_px_per_s: np.ndarray
    loss_before: float
    loss_after: float
    iterations: int
    evaluations: int
    seconds: float
    status: str
    num_events: int


def solve_patch_flow(events: Events, t0_s: float, t1_s: float, sensor_size: tuple[int, int],
                     config: PatchFlowConfig = PatchFlowConfig()) -> FlowResult:
    """PLACEHOLDER until the solver lands: returns zero flow."""
    start = time.perf_counter()
    h, w = sensor_size
    gh = -(-h // config.patch_size)
    gw = -(-w // config.patch_size)
    return FlowResult(float(t0_s), float(t1_s), np.zeros((2, h, w), np.float32), np.zeros((2, gh, gw), np.float32),
                      0.0, 0.0, 0, 0, time.perf_counter() - start, "ok", len(events))
