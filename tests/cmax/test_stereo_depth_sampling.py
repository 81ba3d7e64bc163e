"""Where the stereo motion refinement reads each event's inverse depth (``refine_depth_sampling``): at its own
pixel, or where the flow puts it at the depth map's time."""

import numpy as np
import pytest

from cmax.motion_models import rigid_flow_dense
from cmax.stereo import DEPTH_SAMPLINGS, StereoEgomotionSolver
from tests.cmax.test_egomotion import CAM, SHAPE, _angle_deg, _field_window
from tests.cmax.test_stereo_right_window import _pair


def _bilinear(image, x, y):
    """Naive bilinear sample with edge clamping, one point at a time."""
    h, w = image.shape
    out = np.empty(len(x))
    for i, (a, b) in enumerate(zip(x, y, strict=True)):
        a = min(max(a, 0.0), w - 1.0)
        b = min(max(b, 0.0), h - 1.0)
        x0, y0 = min(int(np.floor(a)), w - 2), min(int(np.floor(b)), h - 2)
        fx, fy = a - x0, b - y0
        out[i] = ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x0 + 1]
                  + (1 - fx) * fy * image[y0 + 1, x0] + fx * fy * image[y0 + 1, x0 + 1])
    return out


def test_event_inverse_depth_reads_the_map_where_the_flow_puts_the_event():
    right_cam, *_ = _pair()
    rng = np.random.default_rng(3)
    rho_map = rng.uniform(0.05, 0.5, SHAPE)
    flow = np.stack([np.full(SHAPE, 40.0), np.full(SHAPE, -20.0)])  # px/s
    flow[0, :, 100:] = 10.0
    n = 200
    x, y = rng.uniform(20, SHAPE[1] - 20, n), rng.uniform(20, SHAPE[0] - 20, n)
    tau = rng.uniform(0, 1, n)
    duration, tau_ref = 0.25, 0.3
    ref = StereoEgomotionSolver(CAM, right_cam, None, refine_depth_sampling="reference")
    got = ref._event_inverse_depth(rho_map, x, y, tau, duration, flow, tau_ref)
    fu, fv = _bilinear(flow[0], x, y), _bilinear(flow[1], x, y)
    dt = (tau_ref - tau) * duration
    np.testing.assert_allclose(got, _bilinear(rho_map, x + dt * fu, y + dt * fv), rtol=1e-12)
    at_pixel = _bilinear(rho_map, x, y)
    assert not np.allclose(got, at_pixel)
    # without a flow, or with "pixel" (the default), the map is read at the event's own pixel
    np.testing.assert_allclose(ref._event_inverse_depth(rho_map, x, y, tau, duration, None, tau_ref), at_pixel,
                               rtol=1e-12)
    pix = StereoEgomotionSolver(CAM, right_cam, None)
    assert pix.refine_depth_sampling == "pixel" == DEPTH_SAMPLINGS[0]
    assert "refine_depth_sampling" not in pix.settings()  # the default: the settings of earlier runs
    assert ref.settings()["refine_depth_sampling"] == "reference"
    np.testing.assert_allclose(pix._event_inverse_depth(rho_map, x, y, tau, duration, flow, tau_ref), at_pixel,
                               rtol=1e-12)
    with pytest.raises(ValueError, match="refine_depth_sampling"):
        StereoEgomotionSolver(CAM, right_cam, None, refine_depth_sampling="warped")


@pytest.mark.parametrize("seed", [5, 6])
def test_reading_the_depth_at_the_start_explains_a_motion_whose_depth_is_the_starts(seed):
    """A floor-like depth (rho growing down the image) and a camera moving forward: the flow of a point
    changes along its path, so an event at time s reads, at its own pixel, the depth of another point. With
    the depth map of the window's start and the true flow, reading it where each event was at the start
    gives the true motion a lower loss (measured 4.3 / 4.8 % lower on seeds 5 / 6; this is what tells the two
    readings apart), and the refinement from half the true motion ends near the truth (a check that the
    option refines at all: from 17 deg off, measured 0.05 / 0.61 deg, and 0.82 / 0.81 at the pixel)."""
    right_cam, *_ = _pair()
    w_true, v_true = np.zeros(3), np.array([0.0, 0.0, 1.0])
    yy, _ = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = 0.02 + 0.2 * yy / SHAPE[0]
    flow = rigid_flow_dense(CAM, w_true, v_true, rho)  # px per window (the window lasts 1 s); up to 26 px
    events = _field_window(flow, seed=seed, field_at="start")
    theta = np.concatenate([w_true, v_true])
    at_truth = {}
    for mode in DEPTH_SAMPLINGS:
        solver = StereoEgomotionSolver(CAM, right_cam, None, refine_depth_sampling=mode, refine_search_keep=0)
        win = solver.mono._prepare(events, 0.0, 1.0)
        fun = solver._rigid_objective(win, rho, solver.refine_max_events, depth_flow=flow, tau_ref=0.0)[0]
        at_truth[mode] = fun(theta, grad=False)
    assert at_truth["reference"] < 0.98 * at_truth["pixel"]
    # from half the speed, 17 deg off the true direction (measured: 0.05 / 0.61 deg, |v| 0.90 / 0.90)
    start = 0.5 * np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    out = solver.refine_with_depth(events, 0.0, 1.0, rho, np.zeros(3), start, depth_flow=flow)
    assert _angle_deg(out[1], v_true) < 2.0 < _angle_deg(start, v_true)
    assert 0.75 < np.linalg.norm(out[1]) < 1.1 and np.linalg.norm(out[0]) < 0.005
    with pytest.raises(ValueError, match="depth_flow"):
        solver.refine_with_depth(events, 0.0, 1.0, rho, w_true, v_true, depth_flow=flow[:, :10])


def test_refine_window_reads_the_right_window_itself_and_returns_the_rigid_flow():
    """:meth:`StereoEgomotionSolver.refine_window` (the refinement of ``--smooth-refine``): the right events
    from ``right_source``, the answer's dense flow the rigid flow of that motion and the depth."""
    right_cam, w_true, v_true, rho, left, right = _pair()
    solver = StereoEgomotionSolver(CAM, right_cam, right, refine_search_keep=0)
    # from zero rotation and a direction 37 deg off (measured: 0.90 deg, |w - w_true| 0.0011 of |w_true| 0.054)
    start = np.array([0.0, 0.0, 1.0])
    w, v, loss, flow = solver.refine_window(left, 0.0, 1.0, rho, np.zeros(3), start)
    assert _angle_deg(v, v_true) < 3.0 and np.linalg.norm(w - w_true) < 0.005
    assert np.linalg.norm(v) == pytest.approx(1.0, rel=0.1)
    assert np.isfinite(loss) and flow.dtype == np.float32
    np.testing.assert_allclose(flow, rigid_flow_dense(CAM, w, v, rho).astype(np.float32), rtol=1e-6, atol=1e-4)
    # the same as refine_with_depth given the right window
    same = solver.refine_with_depth(left, 0.0, 1.0, rho, np.zeros(3), start, right_events=right)
    np.testing.assert_allclose(same[1], v)
    empty = StereoEgomotionSolver(CAM, right_cam, right.slice_time(5.0, 6.0), refine_search_keep=0)
    assert empty.refine_window(left, 0.0, 1.0, rho, np.zeros(3), 0.5 * v_true) is None
    with pytest.raises(ValueError, match="reference_t0_s"):
        solver.refine_window(left, 0.0, 1.0, rho, np.zeros(3), v_true, reference_t0_s=2.0)
