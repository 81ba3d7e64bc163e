"""Event-camera simulator writing MVSEC-layout sequences with exact ground truth.

Modules: :mod:`.camera` (rectified stereo pinhole, poses, exact flow from depth), :mod:`.textures`,
:mod:`.scenes` (textured rectangles), :mod:`.trajectories`, :mod:`.renderer` (ray casting, numba),
:mod:`.dvs` (threshold-crossing pixel model), :mod:`.simulate` (driver and MVSEC writer glue).

Entry points: :func:`simulate` (writes files), :func:`run_simulation` (in memory), :func:`list_scenes`.
"""

import os as _os

from cmax._numba_setup import drop_stale_caches as _drop_stale_caches

from .camera import MVSEC_BASELINE_M, PinholeCamera, StereoRig, flow_from_depth, project_points
from .simulate import (
    SCENES,
    SimConfig,
    SimResult,
    build_scene,
    list_scenes,
    run_simulation,
    simulate,
    write_result,
)

__all__ = [
    "MVSEC_BASELINE_M",
    "PinholeCamera",
    "SCENES",
    "SimConfig",
    "SimResult",
    "StereoRig",
    "build_scene",
    "flow_from_depth",
    "list_scenes",
    "project_points",
    "run_simulation",
    "simulate",
    "write_result",
]

# before any kernel of the package runs (they compile at their first call): recompile those whose
# callees' sources changed (see cmax._numba_setup)
_drop_stale_caches(_os.path.dirname(_os.path.abspath(__file__)), "eval.simulator")
