"""Rotation and rigid egomotion solvers on synthetic windows with known motion and a short simulation."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from cmax.camera import CameraError, PinholeCamera
from cmax.egomotion import (
    RIGID_FIELDS,
    EgomotionConfig,
    EgomotionSolver,
    RotationSolver,
    solve_egomotion,
    solve_rotation,
    sphere_directions,
)
from cmax.events import EventsError, distinct_pixels, from_arrays
from cmax.motion_models import rigid_flow_dense
from cmax.patch_flow import PatchFlowConfig, PatchFlowSolver
from cmax.stereo import StereoEgomotionSolver
from cmax.synthetic import make_texture, make_window

SHAPE = (180, 240)
CAM = PinholeCamera(200.0, 200.0, (SHAPE[1] - 1) / 2, (SHAPE[0] - 1) / 2, SHAPE)


def _aee(pred, gt):
    has = np.isfinite(gt[0])
    return (float(np.mean(np.linalg.norm(pred[:, has] - gt[:, has], axis=0))),
            float(np.mean(np.linalg.norm(gt[:, has], axis=0))))


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def _field_window(flow, seed=0, contrast=0.2, steps=40, shift_x=0.0, field_at="pixel"):
    """Events on integer pixels of a texture moving with the constant (2, H, W) field ``flow`` (px per
    window, window [0, 1) s): intensity at q and time s is texture(q + (shift_x, 0) - s f(q)) (a
    right camera of a rectified pair sees the left texture shifted by the disparity ``shift_x``): the field
    of the event's own pixel. ``field_at="start"``: the field of the point's position at the window's start
    instead (a point at q0 is at q0 + s f(q0) at time s; rendered through the inverse map by fixed-point
    rounds, so ``flow`` should be smooth)."""
    h, w = SHAPE
    m = 40
    tex = make_texture((h + 2 * m, w + 2 * m), seed=seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(seed)

    def source(s):  # where the texture point seen at each pixel at time s was at the start
        if field_at == "pixel":
            return xx - s * flow[0], yy - s * flow[1]
        x0, y0 = xx, yy
        for _ in range(8):
            x0 = xx - s * map_coordinates(flow[0], [y0, x0], order=1, mode="nearest")
            y0 = yy - s * map_coordinates(flow[1], [y0, x0], order=1, mode="nearest")
        return x0, y0

    def render(s):
        x0, y0 = source(s)
        return map_coordinates(tex, [y0 + m, x0 + shift_x + m], order=1, mode="reflect")

    ref = render(0.0) + rng.uniform(-0.5, 0.5, (h, w)) * contrast
    xs, ys, ts, ps = [], [], [], []
    for k in range(1, steps + 1):
        cur = render(k / steps)
        for sign in (1, -1):
            hit = sign * (cur - ref) >= contrast
            iy, ix = np.nonzero(hit)
            xs.append(ix)
            ys.append(iy)
            ts.append(np.full(ix.size, (k - 0.5) / steps))
            ps.append(np.full(ix.size, sign))
            ref[hit] += sign * contrast
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return from_arrays(np.concatenate(xs)[order], np.concatenate(ys)[order], t[order],
                       np.concatenate(ps)[order], SHAPE, time_unit="s")


def test_sphere_directions_are_unit_and_spread():
    for n in (26, 40):
        d = sphere_directions(n)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
        assert abs(d.mean(axis=0)).max() < 0.05


def test_rotation_recovers_roll_of_synthetic_window():
    # make_window's in-plane rotation w (rad per window) about the image centre is a camera roll -w
    win = make_window("rotation", SHAPE, omega=0.06, seed=1)
    r = RotationSolver(CAM).solve(win.events, win.t0_s, win.t1_s)
    assert r.status == "ok"
    np.testing.assert_allclose(r.angular_velocity_rad_per_s, [0.0, 0.0, -0.06], atol=0.003)
    aee, mean = _aee(r.flow_px_per_s, win.flow_px_per_s)
    assert aee <= 0.05 * mean
    assert r.loss_after < r.loss_before
    assert "inverse_depth" not in r.extra_arrays() and "linear_velocity" not in r.extra_arrays()


def test_the_rotation_solve_reads_none_of_the_rigid_fields():
    # RIGID_FIELDS (which cmax solve --method rotation refuses in --set) are the rigid solves' alone: all of
    # them changed at once leave the rotation answer bit for bit
    changed = dict(depth_patch_sizes=(48, 24, 12), rigid_scales=(0.25, 0.5, 1.0), rigid_max_events=(500, 900, 0),
                   rigid_max_iter=(3, 4, 5), rigid_ftol=1e-3, num_directions=5, rigid_starts=2,
                   sweep_flows_px=(1.0, 3.0), sweep_min_events=3, sweep_scale=0.5, sweep_max_events=700,
                   depth_smooth_weight=0.5, depth_smooth_eps=0.2, rigid_init="sweep", init_patch_size=24,
                   init_min_events=5, init_directions=7, warm_chain=3)
    assert set(changed) == set(RIGID_FIELDS)
    default = EgomotionConfig()
    assert all(getattr(default, k) != v for k, v in changed.items())
    ev = _field_window(rigid_flow_dense(CAM, np.array([0.03, -0.02, 0.04])), seed=3)
    a = RotationSolver(CAM).solve(ev, 0.0, 1.0)
    b = RotationSolver(CAM, dataclasses.replace(default, **changed)).solve(ev, 0.0, 1.0)
    assert a.status == b.status == "ok"
    np.testing.assert_array_equal(a.angular_velocity_rad_per_s, b.angular_velocity_rad_per_s)
    np.testing.assert_array_equal(a.flow_px_per_s, b.flow_px_per_s)
    assert (a.loss_after, a.evaluations) == (b.loss_after, b.evaluations)
    # (a field the rotation solve does read does change it: the test can tell)
    c = RotationSolver(CAM, dataclasses.replace(default, eps=0.2)).solve(ev, 0.0, 1.0)
    assert not np.array_equal(a.angular_velocity_rad_per_s, c.angular_velocity_rad_per_s)


def test_rotation_recovers_3d_rotation_from_zero_start():
    w_true = np.array([0.03, -0.02, 0.04])  # rad per window (window = 1 s)
    ev = _field_window(rigid_flow_dense(CAM, w_true), seed=2)
    r = RotationSolver(CAM).solve(ev, 0.0, 1.0)
    assert np.linalg.norm(r.angular_velocity_rad_per_s - w_true) < 0.004
    # the search is not what finds it: BFGS alone from zero (dither + eps in T) gets there too (measured
    # 0.0022 rad; 0.0090 while its convergence test also stopped after backtracked steps)
    r2 = RotationSolver(CAM, EgomotionConfig(search_steps=0)).solve(ev, 0.0, 1.0)
    assert np.linalg.norm(r2.angular_velocity_rad_per_s - w_true) < 0.004
    # the one-call API (cmax.egomotion.solve_rotation) is the solver's own answer, config included
    cfg = EgomotionConfig(search_steps=0)
    np.testing.assert_array_equal(solve_rotation(ev, 0.0, 1.0, CAM, cfg).angular_velocity_rad_per_s,
                                  r2.angular_velocity_rad_per_s)


@pytest.mark.parametrize("roll_steps", [0, 1])
def test_roll_steps_under_two_search_pitch_and_yaw_only(roll_steps):
    """``roll_steps`` < 2 leaves roll out of the search grid (roll 0); it searched roll = -search_range_px
    alone (``np.linspace(-r, r, 1)``), so every candidate rolled the camera, zero motion included."""
    w_true = np.array([0.03, -0.02, 0.0])  # pitch and yaw only (rad per window, window = 1 s)
    ev = _field_window(rigid_flow_dense(CAM, w_true), seed=2)
    solver = RotationSolver(CAM, EgomotionConfig(roll_steps=roll_steps))
    best = solver._search(solver._prepare(ev, 0.0, 1.0), [0])
    assert best[2] == 0.0
    # the pitch / yaw grid still runs (a candidate off zero scores best on this window)
    assert np.any(best[:2] != 0.0)


# (rigid_init, bounds on the median and max direction error (deg), median w error (rad), median flow
# AEE / mean flow), measured over dither seeds 0-4 on the box scene below.
# One solve is a draw, and the objective's own minimum (L-BFGS started at the true motion ends there) is
# ~24 deg off on this scene. The flow start (the rigid fit to the patch-flow solution is itself 12-17 deg
# off) ends at that minimum every time: 22.2 / 21.9 / 22.3 / 24.5 / 24.6 deg, w error 0.017-0.019 rad,
# flow AEE 0.19-0.24 of the mean flow. The sweep's start (from the rotation solve) ends there too on
# three seeds since that solve's compiled BFGS: 9.6 / 26.4 / 26.4 / 27.9 / 22.9 deg, w error 0.0014-0.032
# rad (median 0.0047), flow 0.21-0.27, each at a lower objective than before. With scipy's L-BFGS-B in the
# rotation solve it stopped short of the minimum by chance: 6.4 / 15.3 / 9.4 / 22.5 / 13.5 deg (the
# configuration before the speed work: 7.0 / 24.5 / 28.8 deg on seeds 0-2). On the simulated driving
# sequence the flow start is the better one (cmax.egomotion.EgomotionConfig).
# The direction bounds reject the plain forward answer (37 deg off). The flow start's rotation is no better
# than zero rotation here (0.017-0.019 rad against |w_true| = 0.015), so it is not bounded; the sweep's
# bound is below |w_true|, so zero rotation fails it.
RIGID_BOUNDS = {"flow": (26.0, 30.0, None, 0.25), "sweep": (28.0, 35.0, 0.012, 0.3)}


@pytest.mark.parametrize("init", sorted(RIGID_BOUNDS))
def test_rigid_motion_direction_and_depth_order(init):
    # camera moving forward and sideways past a near box in front of a far wall: the parallax between
    # them tells translation from rotation (a single plane leaves that nearly ambiguous)
    w_true = np.array([0.005, 0.01, -0.01])
    v_true = np.array([0.6, 0.0, 0.8])
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    box = (abs(xx - 120) < 50) & (abs(yy - 90) < 40)
    rho = np.where(box, 0.12, 0.03)  # per window, |v| = 1 per window
    ev = _field_window(rigid_flow_dense(CAM, w_true, v_true, rho), seed=3)
    angles, w_errors, flow_errors = [], [], []
    for seed in range(5):
        solver = EgomotionSolver(CAM, EgomotionConfig(dither_seed=seed, rigid_init=init))
        starts = []
        flow_start = solver._flow_start
        solver._flow_start = lambda *a, f=flow_start, s=starts: s.append(f(*a)) or s[-1]
        r = solver.solve(ev, 0.0, 1.0)
        assert r.status == "ok"
        # "flow" really starts from the rigid fit to the patch flow (it falls back to the sweep without one)
        assert len(starts) == (init == "flow") and all(s is not None for s in starts)
        v = r.linear_velocity
        assert np.linalg.norm(v) == pytest.approx(1.0)
        angles.append(np.degrees(np.arccos(np.clip(v @ v_true, -1, 1))))
        w_errors.append(np.linalg.norm(r.angular_velocity_rad_per_s - w_true))
        flow_aee, mean = _aee(r.flow_px_per_s, rigid_flow_dense(CAM, w_true, v_true, rho))
        flow_errors.append(flow_aee / mean)
    # the one-call API (cmax.egomotion.solve_egomotion) is the solver's own answer
    again = solve_egomotion(ev, 0.0, 1.0, CAM, EgomotionConfig(dither_seed=4, rigid_init=init))
    np.testing.assert_array_equal(again.linear_velocity, r.linear_velocity)
    median_deg, max_deg, w_bound, flow_bound = RIGID_BOUNDS[init]
    assert np.median(angles) < median_deg
    assert max(angles) < max_deg
    if w_bound is not None:
        assert w_bound < np.linalg.norm(w_true) and np.median(w_errors) < w_bound
    assert np.median(flow_errors) < flow_bound
    extras = r.extra_arrays()
    # the monocular depth is the file's inverse_depth (its unit attribute says relative; cmax solve)
    assert extras["inverse_depth"].shape == SHAPE and "relative_inverse_depth" not in extras
    # the inverse depth puts the box in front of the wall (true ratio 4; the 64 / 32 px bilinear depth
    # grid blurs the box edges): measured box / wall median 1.30-1.78 (flow start), 1.09-2.26 (sweep);
    # the assert is on the last seed's
    d = extras["inverse_depth"]
    assert np.median(d[box]) > 1.1 * np.median(d[~box])


@pytest.mark.parametrize("method", ["matching", "scale"])
def test_stereo_makes_speed_and_depth_metric(method):
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
    w_true = np.array([0.005, 0.01, -0.01])
    v_true = np.array([0.6, 0.0, 0.8])  # m/s, window 1 s
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = np.where((abs(xx - 120) < 50) & (abs(yy - 90) < 40), 0.12, 0.03)  # 1/m
    flow = rigid_flow_dense(CAM, w_true, v_true, rho)
    left = _field_window(flow, seed=4)
    right = _field_window(flow, seed=4, shift_x=CAM.fx * 1.0 * rho)  # disparity fx b rho: 6 and 24 px
    # the median of three dither seeds (see test_rigid_motion_direction_and_depth_order). Measured over
    # seeds 0-4 (2026-12-13, with the left-right check and the two shift windows): matching (motion refined
    # on the matched depth): speed 0.966-0.996 m/s, direction 0.8-2.9 deg off, |w error| 0.0003-0.0014
    # rad/s (with the direction search, 23:45 UTC: 0.990-1.000 m/s, 0.7-1.6 deg, 0.0006-0.0019 rad/s; with
    # the right window's loss added as well, the default since 23:45 UTC: 0.979-0.997 m/s, 0.4-2.0 deg,
    # 0.0003-0.0008 rad/s, although this right window moves with the left flow, not the right camera's),
    # box 0.1236-0.1250 1/m, wall 0.0299-0.0300 1/m (93 % of the event pixels matched; before the
    # checks 0.945-0.991 m/s, 0.6-2.8 deg, 99 %); without the refinement the monocular direction stays 22-25
    # deg off (speed 1.16-1.36); scale: speed 1.15-1.36 m/s, box 0.136-0.145 1/m, wall 0.0305-0.0314 1/m
    # matching: the true values; scale: its measured bias (a looser bound there would pass a speed off by half)
    (speed, speed_tol), (box, box_tol), (wall, wall_tol) = {
        "matching": ((1.0, 0.15), (0.12, 0.06), (0.03, 0.02)),
        "scale": ((1.25, 0.15), (0.14, 0.08), (0.031, 0.05))}[method]
    speeds, boxes, walls, angles, w_errors = [], [], [], [], []
    for seed in (0, 1, 2):
        solver = StereoEgomotionSolver(CAM, right_cam, right, config=EgomotionConfig(dither_seed=seed),
                                       depth_method=method)
        r = solver.solve(left, 0.0, 1.0)
        assert r.status == "ok" and r.metric
        extras = r.extra_arrays()
        assert "inverse_depth" in extras and "relative_inverse_depth" not in extras
        speeds.append(np.linalg.norm(r.linear_velocity))
        boxes.append(np.median(r.inverse_depth[70:110, 90:150]))
        walls.append(np.median(r.inverse_depth[:, :30]))
        angles.append(_angle_deg(r.linear_velocity, v_true))
        if method == "matching":  # the refinement passed its loss test (within 1 % of the monocular loss)
            assert r.extras["stereo_motion_refined"] == 1
        w_errors.append(np.linalg.norm(r.angular_velocity_rad_per_s - w_true))
    assert np.median(speeds) == pytest.approx(speed, rel=speed_tol)
    assert np.median(boxes) == pytest.approx(box, rel=box_tol)
    assert np.median(walls) == pytest.approx(wall, rel=wall_tol)
    if method == "matching":
        assert np.median(angles) < 6.0 and np.median(w_errors) < 0.005
        plain = StereoEgomotionSolver(CAM, right_cam, right, refine_motion=False).solve(left, 0.0, 1.0)
        assert "stereo_motion_refined" not in plain.extras
        assert _angle_deg(plain.linear_velocity, v_true) > 15.0  # the monocular direction (measured 25.3)
    # a right window without events: the monocular answer, flagged
    empty = right.slice_index(0, 0)
    assert solver.solve(left, 0.0, 1.0, right_events=empty).status == "no_right_events"
    with pytest.raises(CameraError, match="positive baseline"):
        StereoEgomotionSolver(CAM, CAM, right)
    with pytest.raises(CameraError, match="differ in size"):
        StereoEgomotionSolver(CAM, PinholeCamera(200.0, 200.0, 10.0, 10.0, (20, 20), baseline_m=0.1))
    if method == "matching":
        # a right window of another texture: no convincing match (measured: 33 % "matched" at median 0.59)
        other = _field_window(flow, seed=9, shift_x=CAM.fx * 1.0 * rho)
        r = StereoEgomotionSolver(CAM, right_cam, other).solve(left, 0.0, 1.0)
        assert r.status == "stereo_ambiguous" and not r.metric and r.extras["stereo_ncc"] < 0.7
    with pytest.raises(ValueError, match="unknown depth_method"):
        StereoEgomotionSolver(CAM, right_cam, right, depth_method="sgm")
    with pytest.raises(ValueError, match="max_disparity_px"):
        StereoEgomotionSolver(CAM, right_cam, right, max_disparity_px=SHAPE[1])
    for bad in (5.7, True, "8"):  # (5.7 was taken as 5)
        with pytest.raises(ValueError, match=r"max_disparity_px must be a whole number in \[2, "):
            StereoEgomotionSolver(CAM, right_cam, right, max_disparity_px=bad)
    for bad in (np.nan, -1.0, np.inf):  # (NaN turned the blur off)
        with pytest.raises(ValueError, match="blur_px must be a finite number >= 0 of pixels"):
            StereoEgomotionSolver(CAM, right_cam, right, blur_px=bad)
    assert StereoEgomotionSolver(CAM, right_cam, right, max_disparity_px=np.int64(8)).max_disparity_px == 8
    with pytest.raises(ValueError, match="refine_max_loss_increase"):
        StereoEgomotionSolver(CAM, right_cam, right, refine_max_loss_increase=-0.1)


@pytest.mark.parametrize("kw, message", [
    ({"patch_px": 4.5}, r"patch_px must be a whole number in \[4, 65536\].*got 4.5"),  # (int() made it 4)
    ({"refine_max_events": 2.5}, r"refine_max_events must be a whole number in \[1, "),  # (2)
    ({"refine_max_iter": True}, r"refine_max_iter must be a whole number in \[1, 100000\]"),  # (1 iteration)
    ({"refine_max_iter": 10 ** 9}, r"refine_max_iter must be a whole number in \[1, 100000\]"),
    ({"refine_search_keep": 2.5}, r"refine_search_keep must be a whole number in \[0, 100000\]"),
    ({"refine_search_directions": 10 ** 9}, r"refine_search_directions must be a whole number in \[1, 100000\]"),
    ({"refine_search_events": 7500.5}, r"refine_search_events must be a whole number"),
    ({"refine_motion": "False"}, r"refine_motion must be True or False, got 'False'"),  # (bool(): True)
    ({"static_depth": 0}, r"static_depth must be True or False, got 0"),
    ({"blur_px": 1e9}, r"blur_px must be at most 240 pixels \(the image's larger side"),  # (60 GiB kernel)
    ({"blur_px": True}, r"blur_px must be a real number, got True"),  # (taken as 1 px)
    ({"match_min_ncc": True}, r"match_min_ncc must be a real number, got True"),
    ({"refine_right_weight": np.inf}, r"refine_right_weight must be a finite number >= 0"),  # (an inf loss)
])
def test_stereo_solver_refuses_settings_it_truncated_or_took_as_others(kw, message):
    """Accepted before: int() truncated a fractional count (4.5 px patches as 4) and took True as 1, bool() took
    the string "False" as True, 10**9 search directions allocated until the process was killed, a 1e9 px blur asked
    scipy for a 60 GiB kernel, and an inf right-window weight made the refinement's loss inf. Refused when the
    solver is made, naming the setting and its range; the bounds and numpy's integers are fine."""
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
    with pytest.raises(ValueError, match=message):
        StereoEgomotionSolver(CAM, right_cam, None, **kw)
    ok = StereoEgomotionSolver(CAM, right_cam, None, patch_px=np.int64(4), refine_max_iter=100000,
                               refine_search_directions=np.int64(7), refine_motion=np.bool_(False), blur_px=240.0,
                               static_depth=False)
    assert ok.patch_px == 4 and ok.settings()["refine_search_directions"] == 7 and ok.refine_motion is False
    # the search off: its counts are not read (as before)
    off = StereoEgomotionSolver(CAM, right_cam, None, refine_search_keep=0, refine_search_directions=0)
    assert off.settings()["refine_search_directions"] == 0


def test_stereo_direction_search_escapes_a_wrong_start():
    """The motion refinement with the depth known, from a start pointing backwards: on its own it stops in
    a minimum 22.7 deg off (measured 2026-12-13); with the direction search (the solver's default) it
    reaches the truth (3.1 deg; 0.7-3.3 deg from four starts)."""
    right_cam = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
    w_true = np.array([0.005, 0.01, -0.01])
    v_true = np.array([0.6, 0.0, 0.8])
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = np.where((abs(xx - 120) < 50) & (abs(yy - 90) < 40), 0.12, 0.03)
    left = _field_window(rigid_flow_dense(CAM, w_true, v_true, rho), seed=4)
    solver = StereoEgomotionSolver(CAM, right_cam, None)
    start = (np.zeros(3), np.array([0.0, 0.0, -1.0]))
    w0, v0, loss0 = solver.refine_with_depth(left, 0.0, 1.0, rho, *start)
    assert _angle_deg(v0, v_true) > 12.0
    w1, v1, loss1 = solver.refine_with_depth(left, 0.0, 1.0, rho, *start, search=True)
    assert _angle_deg(v1, v_true) < 6.0 and loss1 < loss0
    assert np.linalg.norm(v1) == pytest.approx(1.0, rel=0.1) and np.linalg.norm(w1 - w_true) < 0.005
    # off: the start's own minimum
    off = StereoEgomotionSolver(CAM, right_cam, None, refine_search_keep=0)
    assert off.settings()["refine_search_directions"] == 0
    np.testing.assert_allclose(off.refine_with_depth(left, 0.0, 1.0, rho, *start, search=True)[1], v0)
    for bad in ({"refine_search_keep": -1}, {"refine_search_directions": 0}, {"refine_search_flow_px": (0.0,)},
                {"refine_search_separation_deg": 180.0}):
        with pytest.raises(ValueError, match="refine_search"):
            StereoEgomotionSolver(CAM, right_cam, None, **bad)


def test_no_motion_is_flagged_not_diverged():
    win = make_window("static", SHAPE, seed=0)
    for solver in (RotationSolver(CAM), EgomotionSolver(CAM)):
        r = solver.solve(win.events, win.t0_s, win.t1_s)
        assert r.status == "no_motion"
        assert np.all(r.angular_velocity_rad_per_s == 0) and np.all(r.flow_px_per_s == 0)
        assert r.loss_after == r.loss_before
    # the patch-flow start finds no motion either, so the solve went on from the sweep (the fallback)
    s = EgomotionSolver(CAM)
    assert s._flow_start(win.events, win.t0_s, win.t1_s, s._prepare(win.events, win.t0_s, win.t1_s), [0]) is None


def test_hot_pixels_are_flagged_not_solved():
    # 3,000 events at random times on a line of 3 pixels: before the check the 6-DoF solve spread them
    # apart with its per-patch depths (loss 0.51 -> 0.40) and called that motion, as did the patch solver
    rng = np.random.default_rng(0)
    n = 3000
    x = rng.integers(100, 103, n).astype(np.float32)
    t = np.sort(rng.random(n)) * 0.05
    p = np.where(rng.random(n) < 0.5, 1, -1)
    hot = from_arrays(x, np.full(n, 90.0, np.float32), t, p, sensor_size=SHAPE)
    for solver in (RotationSolver(CAM), EgomotionSolver(CAM)):
        r = solver.solve(hot, 0.0, 0.05)
        assert r.status == "too_few_pixels" and np.all(np.isnan(r.angular_velocity_rad_per_s))
    assert PatchFlowSolver(SHAPE).solve(hot, 0.0, 0.05).status == "too_few_pixels"
    # off (0): the window is solved, and the 6-DoF answer is the spread the check guards against
    off = EgomotionSolver(CAM, EgomotionConfig(min_pixels=0)).solve(hot, 0.0, 0.05)
    assert off.status == "ok" and off.loss_after < 0.9 * off.loss_before
    # 32 distinct pixels are enough, wherever the subsample falls (the exact count of all events decides)
    # (6,029 events: the stride-23 subsample holds only some of the 29 line pixels)
    x2 = np.concatenate([x, x, np.arange(29, dtype=np.float32) * 3 + 10])
    y2 = np.concatenate([np.full(2 * n, 90.0, np.float32), np.full(29, 20.0, np.float32)])
    t2 = np.concatenate([t, t, np.linspace(0, 0.05, 29)])
    order = np.argsort(t2, kind="stable")
    p2 = np.concatenate([p, p, np.ones(29, int)])[order]
    ev2 = from_arrays(x2[order], y2[order], t2[order], p2, sensor_size=SHAPE)
    sub = ev2.y[::23].astype(np.int64) * SHAPE[1] + ev2.x[::23].astype(np.int64)
    assert np.unique(sub).shape[0] < 32
    assert distinct_pixels(ev2, SHAPE[1], 32) == 32
    assert RotationSolver(CAM).solve(ev2, 0.0, 0.05).status != "too_few_pixels"
    with pytest.raises(ValueError, match="min_pixels must be >= 0"):
        EgomotionConfig(min_pixels=-1)
    with pytest.raises(ValueError, match="min_pixels must be >= 0"):
        PatchFlowConfig(min_pixels=-1)


def test_one_event_is_never_solved():
    # min_events / min_pixels at 0 (off) or 1 let a window of one event be solved ("ok" for the rigid solve)
    one = from_arrays([10.0], [20.0], [0.004], [1], sensor_size=SHAPE)
    two = from_arrays([10.0, 13.0], [20.0, 20.0], [0.002, 0.008], [1, 1], sensor_size=SHAPE)
    for min_events, min_pixels in ((0, 0), (1, 1), (1, 0)):
        config = EgomotionConfig(min_events=min_events, min_pixels=min_pixels)
        for solver in (RotationSolver(CAM, config), EgomotionSolver(CAM, config)):
            r = solver.solve(one, 0.0, 0.01)
            assert r.status == "too_few_events" and np.all(np.isnan(r.angular_velocity_rad_per_s))
            assert solver.solve(two, 0.0, 0.01).status != "too_few_events"
    with pytest.raises(ValueError, match="min_events must be >= 0"):
        EgomotionConfig(min_events=-1)


def test_sensor_too_small_for_the_rotation_solve():
    # a 1x1 sensor on its principal point: a roll moves no corner, so the omega bounds were infinite and
    # the solve failed inside cmax.fused_bfgs ("scale needs 3 positive entries")
    tiny = PinholeCamera(50.0, 50.0, 0.0, 0.0, (1, 1))
    for solver in (RotationSolver, EgomotionSolver):
        with pytest.raises(CameraError, match=r"^a 1x1 \(H x W\) sensor is too small for the rotation solve"):
            solver(tiny)
    # the smallest that works: 2 pixels (or one pixel off the principal point)
    ev = from_arrays(np.array([0, 1, 0, 1] * 50), np.zeros(200), np.linspace(0, 0.01, 200), np.tile([1, -1], 100),
                     sensor_size=(1, 2))
    config = EgomotionConfig(min_events=1, min_pixels=1)
    assert RotationSolver(PinholeCamera(50.0, 50.0, 0.5, 0.0, (1, 2)), config).solve(ev, 0.0, 0.01).status in (
        "ok", "no_motion")
    RotationSolver(PinholeCamera(50.0, 50.0, 0.5, 0.5, (1, 1)))


def test_a_canvas_margin_under_the_flow_starts_search_range_is_solved():
    """EgomotionConfig(canvas_margin_px=10) was taken, and the flow start failed at every window: its patch-flow
    solve kept PatchFlowConfig's default 24 px search range, past the margin ("search_range_px must not exceed
    canvas_margin_px"). Its search is held within the margin (the flow's bound) now."""
    win = make_window("translation", SHAPE, flow=(3.0, -2.0), seed=1, max_events=8000)
    solver = EgomotionSolver(CAM, EgomotionConfig(canvas_margin_px=10, search_range_px=5.0, rigid_starts=1))
    r = solver.solve(win.events, win.t0_s, win.t1_s)
    assert r.status == "ok" and solver._flow_solver().config.search_range_px == 10.0
    assert EgomotionSolver(CAM)._flow_solver().config.search_range_px == PatchFlowConfig().search_range_px  # (24)


def test_bad_input():
    win = make_window("rotation", SHAPE, omega=0.05, seed=0, max_events=500)
    wrong = PinholeCamera(200.0, 200.0, 170.0, 130.0, (260, 346))
    with pytest.raises(CameraError, match="wrong calibration"):
        RotationSolver(wrong).solve(win.events, win.t0_s, win.t1_s)
    with pytest.raises(CameraError, match="wrong calibration"):
        RotationSolver(wrong)(win.events, win.t0_s, win.t1_s, (180, 240))
    few = win.events.slice_index(0, 10)
    r = EgomotionSolver(CAM).solve(few, win.t0_s, win.t1_s)
    assert r.status == "too_few_events" and np.all(np.isnan(r.angular_velocity_rad_per_s))
    assert RotationSolver(CAM).solve(win.events, 1.0, 1.0).status == "zero_duration"
    # a window that is not the events': an error, not an "ok" rotation from the wrong data
    with pytest.raises(EventsError, match="outside the window"):
        RotationSolver(CAM).solve(win.events, win.t0_s + 10.0, win.t1_s + 10.0)
    # an (N, 4) array for the events: named, not an AttributeError ('no attribute sensor_size')
    for solver in (RotationSolver(CAM), EgomotionSolver(CAM)):
        with pytest.raises(TypeError, match="events must be a cmax.events.Events, got ndarray"):
            solver.solve(np.zeros((5, 4)), win.t0_s, win.t1_s)
    with pytest.raises(EventsError, match="window bounds must be finite"):
        EgomotionSolver(CAM).solve(win.events, -np.inf, win.t1_s)
    with pytest.raises(TypeError, match="PinholeCamera"):
        RotationSolver((200.0, 200.0))
    with pytest.raises(ValueError, match="one entry per level"):
        EgomotionConfig(max_iter=(1,))
    with pytest.raises(ValueError, match="bfgs_xtol_px must be >= 0"):
        EgomotionConfig(bfgs_xtol_px=-0.01)


def test_warm_start_solves_from_the_previous_answer_and_keeps_the_lower_objective():
    """With ``warm_chain`` > 0 a window is solved twice, cold and from the previous window's ``warm_motion`` /
    ``warm_depth_grid`` (rad/s, unit direction, per-second inverse depth on the last depth grid, resampled to the
    first), on the same depth levels; the lower objective wins (``warm_start_won``). A previous result that is
    no motion (flagged, zero, NaN or of another grid) gives the cold answer alone (-1)."""
    from cmax.patch_model import PatchGrid

    w_true, v_true = np.array([0.005, 0.01, -0.01]), np.array([0.6, 0.0, 0.8])
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rho = np.where((abs(xx - 120) < 50) & (abs(yy - 90) < 40), 0.12, 0.03)
    ev = _field_window(rigid_flow_dense(CAM, w_true, v_true, rho), seed=3)
    cold = EgomotionSolver(CAM, EgomotionConfig()).solve(ev, 0.0, 1.0)
    solver = EgomotionSolver(CAM, EgomotionConfig(warm_chain=4))
    first = solver.solve(ev, 0.0, 1.0)
    # without a previous window: the cold answer, bit for bit, with the warm start's state beside it
    np.testing.assert_array_equal(first.linear_velocity, cold.linear_velocity)
    np.testing.assert_array_equal(first.flow_px_per_s, cold.flow_px_per_s)
    last = PatchGrid(SHAPE, float(solver.config.depth_patch_sizes[-1]), "bilinear")
    ex = first.extra_arrays()
    assert ex["warm_start_won"] == -1 and ex["warm_depth_grid"].shape == last.grid_shape
    np.testing.assert_array_equal(ex["warm_motion"], np.concatenate([first.angular_velocity_rad_per_s,
                                                                     first.linear_velocity]))
    assert "warm_start_won" not in cold.extra_arrays()
    # from a previous window (here: a start near the truth, as a neighbouring window's answer would be)
    calls = []
    levels = solver._rigid_levels

    def spy(*a, **k):  # (window, w, direction, inverse depth, counter) -> (w, v, rho, grid, its, objective)
        calls.append((a, levels(*a, **k)))
        return calls[-1][1]

    solver._rigid_levels = spy
    prev = SimpleNamespace(extras={"warm_motion": np.concatenate([w_true * 0.9, 2.0 * v_true]),
                                   "warm_depth_grid": np.full(last.grid_shape, 0.05)})
    r = solver.solve(ev, 0.0, 2.0, previous=prev)  # a window twice as long: the start's per-window values double
    (cold_args, cold_out), (warm_args, warm_out) = calls
    np.testing.assert_allclose(warm_args[1], 2.0 * 0.9 * w_true)
    np.testing.assert_allclose(warm_args[2], v_true)  # the unit direction
    np.testing.assert_allclose(warm_args[3], 0.1)  # 0.05 / s over 2 s, on the first (64 px) grid
    assert warm_args[3].shape == PatchGrid(SHAPE, 64.0, "bilinear").grid_shape
    won = int(warm_out[5] < cold_out[5])
    assert r.extra_arrays()["warm_start_won"] == won
    np.testing.assert_array_equal(r.linear_velocity, (warm_out if won else cold_out)[1])
    # unusable previous windows: the cold answer only
    solver._rigid_levels = levels
    again = solver.solve(ev, 0.0, 2.0)
    for bad in ({}, {"warm_motion": np.zeros(6), "warm_depth_grid": np.zeros(last.grid_shape)},
                {"warm_motion": np.full(6, np.nan), "warm_depth_grid": np.zeros(last.grid_shape)},
                {"warm_motion": np.ones(6), "warm_depth_grid": np.zeros((2, 2))}):
        r = solver.solve(ev, 0.0, 2.0, previous=SimpleNamespace(extras=bad))
        assert r.extra_arrays()["warm_start_won"] == -1
        np.testing.assert_array_equal(r.linear_velocity, again.linear_velocity)
    with pytest.raises(ValueError, match="warm_chain must be >= 0"):
        EgomotionConfig(warm_chain=-1)


def test_config_holds_the_fields_it_passes_to_patch_flow_to_its_bounds():
    """canvas_margin_px, init_patch_size and dither_seed go on to a PatchFlowConfig (the rotation levels', the flow
    start's): past its bounds that one's ValueError came when the solver was made (a traceback of cmax solve
    --method rotation --set canvas_margin_px=3000) or at every window; now when the EgomotionConfig is made."""
    for kw, message in (({"canvas_margin_px": 2049}, r"EgomotionConfig.canvas_margin_px must be at most 2048"),
                        ({"init_patch_size": 65537}, r"EgomotionConfig.init_patch_size must be at most 65536"),
                        ({"dither_seed": -1}, r"EgomotionConfig.dither_seed must be an integer >= 0, got -1"),
                        ({"dither_seed": 2 ** 63}, r"EgomotionConfig.dither_seed must be at most")):
        with pytest.raises(ValueError, match=message):
            EgomotionConfig(**kw)
    c = EgomotionConfig(canvas_margin_px=2048, init_patch_size=65536, dither_seed=2 ** 63 - 1)
    PatchFlowConfig(canvas_margin_px=c.canvas_margin_px, patch_size=c.init_patch_size, dither_seed=c.dither_seed)
    cam = PinholeCamera(fx=40.0, fy=40.0, cx=20.0, cy=15.0, sensor_size=(30, 40))
    RotationSolver(cam, EgomotionConfig(canvas_margin_px=2048))  # (the bound itself: the solver is made)


def test_config_bounds_the_search_grids_and_refuses_negative_counts():
    """search_steps = 100000 was taken (a grid of 1e10 rotations to score) and a negative event count or roll_steps
    taken as 0 (all events; roll 0): refused when the config is made, naming the field; the bounds are fine."""
    for kw, message in (({"search_steps": 102}, r"EgomotionConfig.search_steps must be at most 101 \(rotations"),
                        ({"roll_steps": 102}, r"EgomotionConfig.roll_steps must be at most 101"),
                        ({"num_directions": 100001}, r"EgomotionConfig.num_directions must be at most 100000"),
                        ({"init_directions": 100001}, r"EgomotionConfig.init_directions must be at most 100000"),
                        ({"roll_steps": -1}, r"EgomotionConfig.roll_steps must be >= 0, got -1"),
                        ({"search_max_events": -5}, r"EgomotionConfig.search_max_events must be >= 0"),
                        ({"sweep_max_events": -1}, r"EgomotionConfig.sweep_max_events must be >= 0"),
                        ({"score_max_events": -1}, r"EgomotionConfig.score_max_events must be >= 0"),
                        ({"level_max_events": (3000, -1)}, r"EgomotionConfig.level_max_events must hold numbers >= 0"),
                        ({"rigid_max_events": (-1, 0)}, r"EgomotionConfig.rigid_max_events must hold numbers >= 0")):
        with pytest.raises(ValueError, match=message):
            EgomotionConfig(**kw)
    EgomotionConfig(search_steps=101, roll_steps=101, num_directions=100000, init_directions=100000,
                    search_max_events=0, level_max_events=(0, 0))


@pytest.mark.parametrize("kw, message", [
    ({"tau_refs": ()}, r"tau_refs must hold one or more times in \[0, 1\].*got \(\)"),  # (solver: a traceback)
    ({"tau_refs": (0.0, 1.5)}, r"tau_refs must hold one or more times in \[0, 1\]"),
    ({"ftol": -1.0}, r"ftol must be >= 0, got -1.0"),  # (every window: "error: ValueError: ... ftol")
    ({"rigid_ftol": -1e-9}, r"rigid_ftol must be >= 0"),
    ({"search_range_px": -1.0}, r"search_range_px must be >= 0, got -1.0"),  # (the grid mirrored)
    ({"dither": 1e9}, r"dither must be an amplitude in \[0, canvas_margin_px = 48\]"),  # (no_motion, loss 0)
    ({"min_improvement": -1.0}, r"min_improvement must be a fraction in \[0, 1\], got -1.0"),  # (all ok)
    ({"min_improvement": 2.0}, r"min_improvement must be a fraction in \[0, 1\]"),  # (all no_motion)
    ({"rigid_starts": 0}, r"rigid_starts must be >= 1"),  # (one start, as 1)
    ({"rigid_starts": -1}, r"rigid_starts must be >= 1"),
    ({"sweep_flows_px": ()}, r"sweep_flows_px must hold one or more"),  # (numpy's "zero-size array")
    ({"sweep_scale": 1e9}, r"sweep_scale must be in \(0, 1\]"),  # ("Maximum allowed dimension exceeded")
    ({"sweep_scale": -1.0}, r"sweep_scale must be in \(0, 1\]"),
])
def test_config_refuses_settings_that_failed_or_changed_meaning_in_the_solve(kw, message):
    """Each was taken by the config and then failed in the solve (the solver's construction, or every window,
    naming no setting) or did something else without a word (see the comments); refused when it is made. The
    bounds themselves are fine, and a solver is made with them."""
    with pytest.raises(ValueError, match=f"EgomotionConfig.{message}"):
        EgomotionConfig(**kw)
    c = EgomotionConfig(tau_refs=(0.0, 0.5, 1.0), ftol=0.0, rigid_ftol=0.0, search_range_px=0.0, dither=48.0,
                        min_improvement=1.0, rigid_starts=1, sweep_flows_px=(4.0,), sweep_scale=1.0)
    EgomotionSolver(PinholeCamera(fx=40.0, fy=40.0, cx=20.0, cy=15.0, sensor_size=(30, 40)), c)


def test_config_integers_must_fit_64_bits():
    """An integer past int64 in any numeric field (a typo such as 2**70) was taken by EgomotionConfig: numba's
    OverflowError came in the solve, or h5py's when the result file's attributes were written after the whole
    run. It is refused when the config is made, naming the field; the bound itself is fine."""
    for kw, message in (({"rigid_max_iter": (100, 2 ** 63)}, r"EgomotionConfig.rigid_max_iter must be at most "
                                                             r"9223372036854775807 \(the largest integer"),
                        ({"eps": 10 ** 30}, r"EgomotionConfig.eps must be at most 9223372036854775807"),
                        ({"min_events": -2 ** 63 - 1}, r"EgomotionConfig.min_events must be at least "
                                                       r"-9223372036854775808")):
        with pytest.raises(ValueError, match=message):
            EgomotionConfig(**kw)
    assert EgomotionConfig(rigid_max_iter=(100, 2 ** 63 - 1), eps=1e30).eps == 1e30  # (a float may be large)


def test_a_hot_pixel_does_not_hide_the_rotation():
    """A pixel firing at random times with half of the window's events made both solvers call a rotating
    window ``no_motion``; its events are dropped first (``hot_pixel_factor``): the answer is the clean window's."""
    win = make_window("rotation", SHAPE, omega=0.02, max_events=15000, seed=2)
    e = win.events
    n = len(e)
    pixel = (float(e.x[0]) + 1.0, float(e.y[0]))  # (any pixel: the clean window's own events there go too)
    t = np.concatenate([e.t, np.random.default_rng(0).uniform(win.t0_s, win.t1_s, n)])
    order = np.argsort(t, kind="stable")
    hot = from_arrays(np.concatenate([e.x, np.full(n, pixel[0], np.float32)])[order],
                      np.concatenate([e.y, np.full(n, pixel[1], np.float32)])[order], t[order],
                      np.concatenate([e.p, np.ones(n, np.int8)])[order], sensor_size=SHAPE)
    own = ~((e.x == pixel[0]) & (e.y == pixel[1]))
    clean = from_arrays(e.x[own], e.y[own], e.t[own], e.p[own], sensor_size=SHAPE)
    for solver in (RotationSolver(CAM), EgomotionSolver(CAM)):
        r = solver.solve(hot, win.t0_s, win.t1_s)
        assert r.status == "ok" and r.num_events == 2 * n
        np.testing.assert_array_equal(r.angular_velocity_rad_per_s,
                                      solver.solve(clean, win.t0_s, win.t1_s).angular_velocity_rad_per_s)
        assert abs(r.angular_velocity_rad_per_s[2] + 0.02) < 0.002  # the roll (about the image centre)
    off = RotationSolver(CAM, EgomotionConfig(hot_pixel_factor=0.0)).solve(hot, win.t0_s, win.t1_s)
    assert off.status == "no_motion"  # what the filter prevents
    with pytest.raises(ValueError, match="hot_pixel_factor"):
        EgomotionConfig(hot_pixel_factor=-1.0)


def test_the_6dof_flow_start_filters_hot_pixels_by_the_egomotion_config_alone(monkeypatch):
    """The 6-DoF solve's patch-flow start is given the window's events less their hot pixels' (by the
    EgomotionConfig's factor); its own PatchFlowConfig filtered them again with the patch solver's default, so
    hot_pixel_factor=0 (off) still dropped hot pixels there, and every window paid a second pass."""
    import cmax.patch_flow as patch_flow

    win = make_window("rotation", SHAPE, omega=0.02, max_events=4000, seed=2)
    factors = []
    real = patch_flow.without_hot_pixels
    monkeypatch.setattr(patch_flow, "without_hot_pixels", lambda ev, w, f: factors.append(f) or real(ev, w, f))
    for factor in (0.0, 50.0):
        factors.clear()
        EgomotionSolver(CAM, EgomotionConfig(hot_pixel_factor=factor, rigid_max_iter=(2, 2))).solve(
            win.events, win.t0_s, win.t1_s)
        assert factors and set(factors) == {0.0}, factors  # (the flow start: no filter of its own)


def test_a_loss_exactly_min_improvement_lower_is_no_motion():
    """``min_improvement``: the rotation is kept only where its loss is *more* than that fraction below zero
    motion's; a loss exactly at ``loss_before * (1 - min_improvement)`` is no_motion."""
    ev = _field_window(rigid_flow_dense(CAM, np.array([0.03, -0.02, 0.04])), seed=3)
    a = RotationSolver(CAM).solve(ev, 0.0, 1.0)
    assert a.status == "ok"
    before, after = a.loss_before, a.loss_after
    # the fraction whose bound is the solved loss itself, to the last bit
    at = 1.0 - after / before
    for _ in range(64):
        if before * (1.0 - at) == after:
            break
        at = np.nextafter(at, 1.0 if before * (1.0 - at) > after else 0.0)
    assert before * (1.0 - at) == after
    r = RotationSolver(CAM, EgomotionConfig(min_improvement=float(at))).solve(ev, 0.0, 1.0)
    assert r.status == "no_motion" and r.loss_after == before and np.all(r.angular_velocity_rad_per_s == 0)
    below = float(np.nextafter(at, 0.0))
    while before * (1.0 - below) <= after:
        below = float(np.nextafter(below, 0.0))
    r = RotationSolver(CAM, EgomotionConfig(min_improvement=below)).solve(ev, 0.0, 1.0)
    assert r.status == "ok" and r.loss_after == after
