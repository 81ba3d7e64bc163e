"""Stereo depth of windows the monocular solve calls ``no_motion``: matching needs no motion."""

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.motion_models import rigid_flow_dense
from cmax.stereo import NO_MOTION_DEPTH, StereoEgomotionSolver
from tests.cmax.test_egomotion import CAM, SHAPE, _field_window

RIGHT = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
YY, XX = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
BOX = (abs(XX - 120) < 50) & (abs(YY - 90) < 40)
RHO = np.where(BOX, 0.12, 0.03)  # 1/m: disparities 24 and 6 px


def _barely_moving(seed=4):
    """A pair drifting sideways by 0.02 m in the window (at most 0.48 px of flow, on the box): measured,
    the monocular solve finds no 2 % loss decrease (``no_motion``) on about 12,000 events."""
    flow = rigid_flow_dense(CAM, np.zeros(3), np.array([0.02, 0.0, 0.0]), RHO)
    left = _field_window(flow, seed=seed, contrast=0.05)
    right = _field_window(flow, seed=seed, contrast=0.05, shift_x=CAM.fx * 1.0 * RHO)
    return left, right


def test_no_motion_windows_get_matched_depth():
    left, right = _barely_moving()
    r = StereoEgomotionSolver(CAM, RIGHT, right).solve(left, 0.0, 1.0)
    assert r.status == NO_MOTION_DEPTH and r.metric
    assert np.all(r.angular_velocity_rad_per_s == 0) and np.all(r.linear_velocity == 0)
    assert np.all(r.flow_px_per_s == 0) and r.loss_after == r.loss_before
    # measured 2026-12-13: box 0.1199, wall 0.0298 1/m, 92 % of the event pixels matched
    assert np.median(r.inverse_depth[BOX]) == pytest.approx(0.12, rel=0.02)
    assert np.median(r.inverse_depth[:, :30]) == pytest.approx(0.03, rel=0.02)
    extras = r.extra_arrays()
    assert "inverse_depth" in extras and "relative_inverse_depth" not in extras
    assert extras["stereo_matched_fraction"] > 0.8
    assert extras["stereo_motion_refined"] == 0  # no motion found from rest either
    # the monocular flag without depth: turned off, with the "scale" method (it needs the monocular
    # depth), with an empty right window, with a right window that does not match
    for solver, events in ((StereoEgomotionSolver(CAM, RIGHT, right, static_depth=False), right),
                           (StereoEgomotionSolver(CAM, RIGHT, right, depth_method="scale"), right),
                           (StereoEgomotionSolver(CAM, RIGHT, right), right.slice_index(0, 0)),
                           (StereoEgomotionSolver(CAM, RIGHT, right), _barely_moving(seed=9)[1])):
        flagged = solver.solve(left, 0.0, 1.0, right_events=events)
        assert flagged.status == "no_motion" and not flagged.metric
        # its monocular depth is kept apart from the file's metric inverse_depth
        assert "inverse_depth" not in flagged.extra_arrays() and "relative_inverse_depth" in flagged.extra_arrays()
    assert StereoEgomotionSolver(CAM, RIGHT, right, static_depth=False).settings()["static_depth"] is False


def test_refinement_from_rest_finds_motion_the_monocular_solve_missed():
    """A moving pair whose monocular solve is made to report ``no_motion`` (as it does on sparse windows):
    the refinement on the matched depth from rest finds the motion, and the window is ``ok``."""
    from dataclasses import replace

    from tests.cmax.test_stereo_right_window import _pair

    right_cam, w_true, v_true, rho, left, right = _pair()
    solver = StereoEgomotionSolver(CAM, right_cam, right)
    real = solver.mono.solve(left, 0.0, 1.0)
    missed = replace(real, status="no_motion", angular_velocity_rad_per_s=np.zeros(3), linear_velocity=np.zeros(3),
                     flow_px_per_s=np.zeros_like(real.flow_px_per_s), inverse_depth=np.zeros_like(real.inverse_depth),
                     loss_after=real.loss_before)
    solver.mono.solve = lambda events, t0, t1: missed
    r = solver.solve(left, 0.0, 1.0)
    assert r.status == "ok" and r.metric and r.extras["stereo_motion_refined"] == 1
    v = r.linear_velocity
    assert np.degrees(np.arccos(v @ v_true / (np.linalg.norm(v) * np.linalg.norm(v_true)))) < 6.0
    assert np.linalg.norm(v) == pytest.approx(1.0, rel=0.15)
    assert r.loss_after < missed.loss_before * 0.98 and np.any(r.flow_px_per_s)
    # without the refinement: the depth only
    plain = StereoEgomotionSolver(CAM, right_cam, right, refine_motion=False)
    plain.mono.solve = lambda events, t0, t1: missed
    assert plain.solve(left, 0.0, 1.0).status == NO_MOTION_DEPTH


def _plus_hot_pixel(events, pixel, seed):
    """``events`` and as many again on ``pixel`` (x, y) at random times: a hot pixel."""
    from cmax.events import from_arrays

    n = len(events)
    t = np.concatenate([events.t, np.random.default_rng(seed).uniform(0.0, 1.0, n)])
    order = np.argsort(t, kind="stable")
    return from_arrays(np.concatenate([events.x, np.full(n, pixel[0], np.float32)])[order],
                       np.concatenate([events.y, np.full(n, pixel[1], np.float32)])[order], t[order],
                       np.concatenate([events.p, np.ones(n, np.int8)])[order], sensor_size=SHAPE)


def test_hot_pixels_do_not_enter_the_matched_depth():
    """The monocular solve drops hot pixels' events (``hot_pixel_factor``); the stereo step's images and
    refinement do too, on both cameras: a hot pixel in each, with half of its window's events, leaves the
    matched depth as it is without them."""
    left, right = _barely_moving()
    free = [(x, y) for x in range(60, 200) for y in (85, 90, 95)
            if not np.any((left.x == x) & (left.y == y)) and not np.any((right.x == x) & (right.y == y))]
    hot_left, hot_right = _plus_hot_pixel(left, free[0], 1), _plus_hot_pixel(right, free[-1], 2)
    clean = StereoEgomotionSolver(CAM, RIGHT, right).solve(left, 0.0, 1.0)
    r = StereoEgomotionSolver(CAM, RIGHT, hot_right).solve(hot_left, 0.0, 1.0)
    assert r.status == clean.status == NO_MOTION_DEPTH and r.num_events == 2 * len(left)
    np.testing.assert_array_equal(r.inverse_depth, clean.inverse_depth)
