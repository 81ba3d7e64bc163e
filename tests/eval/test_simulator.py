"""Tests of the event-camera simulator (eval/simulator): exact GT, events consistent with it, stereo,
determinism, MVSEC round trip and the 120 Hz flashing light."""

from __future__ import annotations

import importlib
import os
import re
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from cmax.loss_kernels import polarity_channel, timestamp_loss
from eval.simulator import SimConfig, build_scene, list_scenes, run_simulation, simulate
from eval.simulator.camera import (
    PinholeCamera,
    StereoRig,
    exp_so3,
    flow_from_depth,
    make_pose,
    project_points,
)
from eval.simulator.dvs import DvsPixels
from eval.simulator.renderer import render

SMALL = SimConfig(camera_scale=0.3, progress=False)


@pytest.fixture(scope="module")
def indoor():
    return run_simulation("indoor_flying", 0.3, seed=0, config=SimConfig(camera_scale=0.3, speed_scale=2.0,
                                                                         progress=False))


def _naive_depth(scene, cam, T, x, y):
    """Reference ray cast for one pixel: loop over every rectangle, keep the nearest hit."""
    R, c = T[:3, :3], T[:3, 3]
    d = R @ np.array([(x - cam.cx) / cam.f, (y - cam.cy) / cam.f, 1.0])
    best = np.nan
    for row in scene.planes:
        p0, eu, ev, su, sv = row[0:3], row[3:6], row[6:9], row[9], row[10]
        n = np.cross(eu, ev)
        den = n @ d
        if abs(den) < 1e-12:
            continue
        s = n @ (p0 - c) / den
        hit = c + s * d - p0
        if s > 0.05 and 0 <= hit @ eu <= su and 0 <= hit @ ev <= sv and not (s >= best):
            best = s
    return best


def test_scenes_listed():
    assert set(list_scenes()) >= {"indoor_flying", "outdoor_driving", "rotation", "flashing"}
    with pytest.raises(ValueError, match="unknown scene"):
        build_scene("nope", 1.0)
    with pytest.raises(ValueError, match="duration_s"):
        run_simulation("rotation", -1.0, config=SMALL)
    with pytest.raises(ValueError, match="contrast_threshold"):
        SimConfig(contrast_threshold=0.0)
    with pytest.raises(ValueError, match="seed"):
        run_simulation("rotation", 0.1, seed=-3, config=SMALL)


@pytest.mark.parametrize("scene", ["indoor_flying", "outdoor_driving", "rotation"])
def test_render_depth_matches_naive_ray_cast(scene):
    sc, traj = build_scene(scene, 1.0, seed=3)
    cam = SMALL.camera
    T = traj.pose(0.37)
    _, Z = render(sc, cam, T, 0.37)
    hood = cam.height if sc.hood_from_row is None else int(round(sc.hood_from_row * cam.height))
    assert (scene == "outdoor_driving") == (hood < cam.height)
    assert np.all(np.isnan(Z[hood:]))
    rng = np.random.default_rng(0)
    for x, y in zip(rng.integers(0, cam.width, 25), rng.integers(0, hood, 25), strict=True):
        ref = _naive_depth(sc, cam, T, float(x), float(y))
        if np.isnan(ref):
            assert np.isnan(Z[y, x])
        else:
            assert Z[y, x] == pytest.approx(ref, rel=1e-9)


def test_flow_from_depth_hand_projection():
    cam = PinholeCamera(40, 30, 35.0, 19.2, 14.7)
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.0, 5.0, cam.shape)
    depth[3, 4] = np.nan
    T0 = make_pose(exp_so3([0.1, -0.2, 0.05]), [0.3, -0.1, 0.2])
    T1 = make_pose(exp_so3([0.12, -0.18, 0.02]), [0.35, -0.05, 0.1])
    flow = flow_from_depth(cam, depth, T0, T1)
    for x, y in [(0, 0), (39, 29), (7, 21), (20, 15)]:
        Z = depth[y, x]
        Pc = np.array([(x - cam.cx) * Z / cam.f, (y - cam.cy) * Z / cam.f, Z])
        Pw = T0[:3, :3] @ Pc + T0[:3, 3]
        Q = T1[:3, :3].T @ (Pw - T1[:3, 3])
        u = cam.f * Q[0] / Q[2] + cam.cx - x
        v = cam.f * Q[1] / Q[2] + cam.cy - y
        assert flow[:, y, x] == pytest.approx([u, v], abs=1e-9)
    assert np.all(flow[:, 3, 4] == 0)



def test_flow_from_depth_is_zero_where_the_point_is_behind_the_camera_at_time_1():
    """A point the camera has passed (behind it at time 1) has no GT flow (0), not its projection through the
    centre; the points still in front are projected."""
    cam = PinholeCamera(8, 6, 10.0, 3.5, 2.5)
    depth = np.full(cam.shape, 3.0)
    depth[:, :4] = 1.0  # the left half 1 m away, the right half 3 m
    T1 = make_pose(np.eye(3), [0.0, 0.0, 2.0])  # 2 m forward: the 1 m points are behind, the 3 m ones 1 m ahead
    flow = flow_from_depth(cam, depth, np.eye(4), T1)
    assert np.all(flow[:, :, :4] == 0)
    xx, yy = cam.pixel_grid()
    np.testing.assert_allclose(flow[0, :, 4:], 2.0 * (xx[:, 4:] - cam.cx), atol=1e-12)  # Z 3 -> 1: 3x from the centre
    np.testing.assert_allclose(flow[1, :, 4:], 2.0 * (yy[:, 4:] - cam.cy), atol=1e-12)


def test_gt_flow_is_displacement_of_projected_points(indoor):
    r = indoor
    cam = r.rig.camera
    assert r.flow_dist.shape == (len(r.gt_ts), 2) + cam.shape
    assert np.allclose(np.diff(r.gt_ts), 1 / 20)
    i = 2
    Z = r.depth[i].astype(np.float64)
    ys, xs = np.nonzero(np.isfinite(Z))
    sel = np.random.default_rng(0).choice(len(xs), 30, replace=False)
    xs, ys = xs[sel], ys[sel]
    Zs = r.depth[i][ys, xs].astype(np.float64)
    # back-project at ts[i] by hand, project with the pose at ts[i+1] (trajectory evaluated independently)
    T0 = r.trajectory.pose(r.gt_ts[i] - r.config.t_start_s)
    T1 = r.trajectory.pose(r.gt_ts[i + 1] - r.config.t_start_s)
    assert np.allclose(T0, r.pose[i]) and np.allclose(T1, r.pose[i + 1])
    Pc = np.stack([(xs - cam.cx) / cam.f * Zs, (ys - cam.cy) / cam.f * Zs, Zs], axis=1)
    Pw = Pc @ T0[:3, :3].T + T0[:3, 3]
    px, py, _ = project_points(cam, T1, Pw)
    # depth is stored as float32 in the GT: compare the float64 flow against float32-depth points loosely
    assert np.allclose(r.flow_dist[i, 0][ys, xs], px - xs, atol=2e-4)
    assert np.allclose(r.flow_dist[i, 1][ys, xs], py - ys, atol=2e-4)
    assert np.all(r.flow_dist[i][:, ~np.isfinite(r.depth[i])] == 0)
    # and the flow is not trivially zero
    assert np.median(np.hypot(*r.flow_dist[i][:, ys, xs])) > 0.2



def test_gt_starts_at_t0_and_its_depth_is_of_the_pose_at_its_own_time(indoor):
    """The GT is at gt_rate_hz from t = 0 (``t_start_s``), and depth frame i is the scene seen from the pose at
    ``gt_ts[i]`` (an independent ray cast): the flow test back-projects the stored depth, so a GT clock shifted by
    one period, or the depth rendered from the next pose, passed it."""
    r = indoor
    cam = r.rig.camera
    np.testing.assert_allclose(r.gt_ts, r.config.t_start_s + np.arange(len(r.gt_ts)) / r.config.gt_rate_hz,
                               rtol=0, atol=1e-9)
    assert r.depth.dtype == np.float32
    rng = np.random.default_rng(1)
    for i in (0, 3):
        T = r.trajectory.pose(r.gt_ts[i] - r.config.t_start_s)
        hits = 0
        for x, y in zip(rng.integers(0, cam.width, 40), rng.integers(0, cam.height, 40), strict=True):
            ref = _naive_depth(r.scene, cam, T, float(x), float(y))
            if np.isnan(ref):
                assert np.isnan(r.depth[i, y, x])
            else:
                hits += 1
                assert r.depth[i, y, x] == pytest.approx(ref, rel=1e-6)
        assert hits > 20


def test_warping_by_gt_flow_lowers_timestamp_loss(indoor):
    r = indoor
    cam = r.rig.camera
    ev = r.events["left"]
    for i in (1, 3):
        t0, t1 = r.gt_ts[i], r.gt_ts[i + 1]
        w = ev[(ev[:, 2] >= t0) & (ev[:, 2] < t1)]
        assert len(w) > 1000
        x, y = w[:, 0].astype(int), w[:, 1].astype(int)
        # flow_dist[i] is the displacement over [ts[i], ts[i+1]] = this window: px per window already
        u = r.flow_dist[i, 0][y, x]
        v = r.flow_dist[i, 1][y, x]
        tau = (w[:, 2] - t0) / (t1 - t0)
        pol = polarity_channel(w[:, 3])
        args = (w[:, 0], w[:, 1], tau, pol)
        def loss(a, b, args=args):
            return timestamp_loss(*args, a, b, cam.shape, grad=False)

        loss_gt = loss(u, v)
        assert loss_gt < 0.93 * loss(0 * u, 0 * v)
        # the GT sits near the minimum along its own direction, and beats a rotated / reversed flow
        assert loss_gt < loss(0.5 * u, 0.5 * v) and loss_gt < loss(1.5 * u, 1.5 * v)
        assert loss_gt < 0.95 * loss(-v, u) and loss_gt < 0.95 * loss(-u, -v)


def test_stereo_disparity_equals_f_b_over_depth():
    rig = StereoRig(SMALL.camera, 0.0999)
    cam = rig.camera
    sc, traj = build_scene("indoor_flying", 1.0, seed=0)
    Tl = traj.pose(0.2)
    Tr = rig.right_pose(Tl)
    assert np.allclose(np.linalg.inv(Tl) @ Tr[:, 3], [0.0999, 0, 0, 1])
    _, Zl = render(sc, cam, Tl)
    _, Zr = render(sc, cam, Tr)
    ys, xs = np.nonzero(np.isfinite(Zl))
    Z = Zl[ys, xs]
    Pc = np.stack([(xs - cam.cx) / cam.f * Z, (ys - cam.cy) / cam.f * Z, Z], axis=1)
    Pw = Pc @ Tl[:3, :3].T + Tl[:3, 3]
    xr, yr, zr = project_points(cam, Tr, Pw)
    assert np.allclose(xs - xr, cam.f * 0.0999 / Z)     # disparity = f b / Z
    assert np.allclose(yr, ys) and np.allclose(zr, Z)   # rectified: same row, same depth
    # the right render sees the same surface there (up to the nearest-pixel lookup at edges)
    xi = np.round(xr).astype(int)
    ok = (xi >= 0) & (xi < cam.width)
    rel = np.abs(Zr[ys[ok], xi[ok]] - Z[ok]) / Z[ok]
    assert np.mean(rel < 0.02) > 0.9


def test_dvs_pixel_matches_hand_computed_crossings():
    rng = np.random.default_rng(0)
    px = DvsPixels.create(np.zeros((1, 1)), rng, threshold=0.25, sigma=0.0, refractory_s=0.0)
    px.L_ref[:] = 0.0
    x, y, t, p = px.step(np.zeros((1, 1)), np.ones((1, 1)), 10.0, 11.0)
    assert np.allclose(t, [10.25, 10.5, 10.75, 11.0]) and np.all(p == 1) and np.all(x == 0)
    x, y, t, p = px.step(np.ones((1, 1)), np.full((1, 1), 0.4), 11.0, 12.0)  # down by 0.6: 2 crossings
    assert np.allclose(t, [11.0 + 0.25 / 0.6, 11.0 + 0.5 / 0.6]) and np.all(p == -1)
    assert px.L_ref[0] == pytest.approx(0.5)
    # refractory 0.3 s: crossings at 0.25, 0.5, 0.75, 1.0 -> 0.25 and 0.75 survive
    px = DvsPixels.create(np.zeros((1, 1)), rng, threshold=0.25, sigma=0.0, refractory_s=0.3)
    px.L_ref[:] = 0.0
    _, _, t, _ = px.step(np.zeros((1, 1)), np.ones((1, 1)), 0.0, 1.0)
    assert np.allclose(t, [0.25, 0.75])


def test_events_layout(indoor):
    r = indoor
    H, W = r.rig.camera.shape
    for side in ("left", "right"):
        ev = r.events[side]
        assert ev.dtype == np.float64 and ev.shape[1] == 4 and len(ev) > 10000
        assert np.all(np.diff(ev[:, 2]) >= 0)
        assert np.all(ev[:, 0] == np.round(ev[:, 0])) and ev[:, 0].min() >= 0 and ev[:, 0].max() <= W - 1
        assert ev[:, 1].min() >= 0 and ev[:, 1].max() <= H - 1
        assert set(np.unique(ev[:, 3])) == {-1.0, 1.0}
        assert ev[0, 2] >= 1000.0 and ev[-1, 2] <= 1000.3 + 1e-9
        us = (ev[:, 2] - 1000.0) * 1e6
        assert np.allclose(us, np.round(us), atol=1e-3)   # microsecond timestamps
    assert r.frames["left"].shape == (len(r.frame_ts), H, W) and r.frames["left"].dtype == np.uint8
    assert np.allclose(np.diff(r.frame_ts), 1 / 32)


def test_determinism():
    cfg = SimConfig(camera_scale=0.2, progress=False)
    a = run_simulation("rotation", 0.1, seed=5, config=cfg)
    b = run_simulation("rotation", 0.1, seed=5, config=cfg)
    c = run_simulation("rotation", 0.1, seed=6, config=cfg)
    for side in ("left", "right"):
        assert np.array_equal(a.events[side], b.events[side])
        assert np.array_equal(a.frames[side], b.frames[side])
    assert np.array_equal(a.flow_dist, b.flow_dist) and np.array_equal(a.depth, b.depth, equal_nan=True)
    assert not (a.events["left"].shape == c.events["left"].shape
                and np.array_equal(a.events["left"], c.events["left"]))
    assert not np.array_equal(a.frames["left"], c.frames["left"])


def _h5_contents(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def test_write_and_read_back(tmp_path, monkeypatch):
    from cmax.mvsec import MvsecData
    from eval.calibration import raw_to_rectified, read_camchain, read_rectification_maps
    from eval.mvsec_gt import MvsecGT
    from eval.simulator.simulate import _calibration

    full = SimConfig().camera   # the fitted pinhole-as-equidistant coefficients at MVSEC's geometry
    st_full = _calibration(StereoRig(full, 0.0999))
    xx, yy = full.pixel_grid()
    xr, yr = raw_to_rectified(st_full.left, xx.ravel(), yy.ravel())
    assert np.abs(xr - xx.ravel()).max() < 0.01 and np.abs(yr - yy.ravel()).max() < 0.01
    cfg = SimConfig(camera_scale=0.2, progress=False)
    paths = simulate("outdoor_driving", tmp_path / "a", name="drv", duration_s=0.15, seed=2, config=cfg)
    mem = run_simulation("outdoor_driving", 0.15, seed=2, config=cfg)
    assert paths["data"].name == "drv_data.hdf5" and paths["gt"].name == "drv_gt.hdf5"
    for side in ("left", "right"):
        with MvsecData(paths["data"], side) as d:
            assert d.num_events == len(mem.events[side]) == paths["num_events"][side]
            assert np.array_equal(d.events_array(0, d.num_events), mem.events[side])
            assert np.array_equal(d.image_ts, mem.frame_ts)
            if side == "left":
                imu, imu_ts = d.imu()
                assert np.array_equal(imu, mem.imu) and np.array_equal(imu_ts, mem.imu_ts)
            assert np.array_equal(d.image_event_inds,
                                  np.searchsorted(mem.events[side][:, 2], mem.frame_ts) - 1)
    with MvsecGT(paths["gt"]) as g:
        assert np.array_equal(g.flow_dist_ts, mem.gt_ts)
        assert np.array_equal(g.flow_dist(1), mem.flow_dist[1])
        assert np.array_equal(g.depth(1), mem.depth[1], equal_nan=True)
        assert np.array_equal(g.poses(), mem.pose) and np.array_equal(g.odometry(), mem.pose)
        assert np.array_equal(g.pose_ts, mem.gt_ts) and np.array_equal(g.depth_ts, mem.gt_ts)
        assert g.pose_frame == "rectified"  # (the rectified left camera's poses: eval.simulator.lens)
    stereo = read_camchain(paths["camchain"])
    cam = cfg.camera
    assert stereo.left.rectified_intrinsics == pytest.approx((cam.f, cam.f, cam.cx, cam.cy))
    assert stereo.baseline_m == pytest.approx(0.0999)
    maps = read_rectification_maps(paths["calib_dir"], "drv")
    xx, yy = cam.pixel_grid()
    assert np.array_equal(maps.left_x, xx) and np.array_equal(maps.right_y, yy)
    # the camchain is consistent with the identity maps: raw = rectified for this simulated camera
    for side in (stereo.left, stereo.right):
        xr, yr = raw_to_rectified(side, xx[::7, ::5].ravel(), yy[::7, ::5].ravel())
        assert np.abs(xr - xx[::7, ::5].ravel()).max() < 0.01
        assert np.abs(yr - yy[::7, ::5].ravel()).max() < 0.01
    # same seed, second folder: identical dataset contents
    paths2 = simulate("outdoor_driving", tmp_path / "b", name="drv", duration_s=0.15, seed=2, config=cfg)
    for key in ("data", "gt"):
        a, b = _h5_contents(paths[key]), _h5_contents(paths2[key])
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
        assert paths[key].read_bytes() == paths2[key].read_bytes()   # byte-identical files
    assert paths["camchain"].read_text() == paths2["camchain"].read_text()
    # a write that fails part way leaves the earlier sequence whole and no part of the new one
    import eval.mvsec_gt
    from eval.simulator.simulate import write_result

    before = {p.name: p.read_bytes() for p in (paths["data"], paths["gt"], paths["camchain"])}

    def failing(*args, **kwargs):
        raise OSError("disk full (test)")

    monkeypatch.setattr(eval.mvsec_gt, "write_mvsec_gt", failing)
    with pytest.raises(OSError, match="disk full"):
        write_result(mem, tmp_path / "a", "drv")
    assert {p.name: p.read_bytes() for p in (paths["data"], paths["gt"], paths["camchain"])} == before
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["drv_calib", "drv_data.hdf5", "drv_gt.hdf5"]
    monkeypatch.undo()
    # a move into place that fails part way puts the earlier three back
    real_replace = os.replace

    def replace(src, dst):  # the new calibration folder's move fails
        if Path(dst).name == "drv_calib" and Path(src).parent.name.endswith(".tmp"):
            raise OSError("cross-device link (test)")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="cross-device"):
        write_result(mem, tmp_path / "a", "drv")
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in (paths["data"], paths["gt"], paths["camchain"])} == before
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["drv_calib", "drv_data.hdf5", "drv_gt.hdf5"]
    # a Ctrl-C during the moves waits for them: the new three are all in place, then it is raised
    import signal

    (tmp_path / "a" / "drv_gt.hdf5").write_bytes(b"an earlier GT file")
    pressed = []

    def replace_ctrl_c(src, dst):
        if Path(dst).parent == tmp_path / "a" and Path(src).parent.name.endswith(".tmp") and not pressed:
            # the first move of a new file into place
            pressed.append(dst)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100):  # the handler runs at the next bytecodes
                sum(range(1000))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_ctrl_c)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            write_result(mem, tmp_path / "a", "drv")
    finally:
        signal.signal(signal.SIGINT, outer)
        monkeypatch.undo()
    assert pressed and {p.name: p.read_bytes() for p in (paths["data"], paths["gt"], paths["camchain"])} == before
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["drv_calib", "drv_data.hdf5", "drv_gt.hdf5"]
    # the temporary folder of a killed run is removed by the next write; a running process's is kept
    from cmax.atomic import host_tag

    dead = tmp_path / "a" / f".drv.999999999-{host_tag()}.abcd1234.tmp"
    dead.mkdir()
    os.utime(dead, (0, 0))  # untouched for long
    (tmp_path / "a" / f".drv.{os.getpid()}-{host_tag()}.abcd1234.tmp").mkdir()
    # and a successful one replaces all three (the calibration folder too)
    (paths["calib_dir"] / "stale.txt").write_text("x")
    again = write_result(mem, tmp_path / "a", "drv")
    assert again["camchain"].read_bytes() == before[paths["camchain"].name]
    assert not (again["calib_dir"] / "stale.txt").exists()
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [f".drv.{os.getpid()}-{host_tag()}.abcd1234.tmp",
                                                                   "drv_calib", "drv_data.hdf5", "drv_gt.hdf5"]


def test_flashing_light_makes_120hz_events():
    cfg = SimConfig(camera_scale=0.3, progress=False, speed_scale=1e-3, noise_rate_hz=0.0,
                    hot_pixel_fraction=0.0, refractory_s=0.0)
    r = run_simulation("flashing", 0.1, seed=0, config=cfg)
    ev = r.events["left"]
    assert len(ev) > 500
    t = ev[:, 2] - cfg.t_start_s
    # nearly static camera: the events are the lamps, positive while sin(2 pi 120 t) rises
    rising = np.cos(2 * np.pi * 120.0 * t) > 0
    assert np.mean(rising == (ev[:, 3] > 0)) > 0.97
    # event rate spectrum peaks at 120 Hz
    counts, _ = np.histogram(t, bins=1000, range=(0.0, 0.1))
    spec = np.abs(np.fft.rfft(counts - counts.mean()))
    freqs = np.fft.rfftfreq(1000, d=1e-4)
    peak = freqs[np.argmax(spec)]
    assert peak in (120.0, 240.0)   # events at both half-cycles: 240 Hz in the rate, 120 Hz per polarity
    pos, _ = np.histogram(t[ev[:, 3] > 0], bins=1000, range=(0.0, 0.1))
    spec_p = np.abs(np.fft.rfft(pos - pos.mean()))
    assert freqs[np.argmax(spec_p)] == 120.0
    # the events sit on the lamp pixels: the same scene without lamps is nearly silent
    r0 = run_simulation("indoor_flying", 0.1, seed=0, config=cfg)
    assert len(r0.events["left"]) < 0.05 * len(ev)


def test_flicker_substeps_match_brute_force_rendering():
    """The flicker is sub-stepped analytically between renders; forcing a render at every sub-step
    (tiny motion steps) must give the same events up to the sampling of the sine."""
    base = dict(camera_scale=0.2, progress=False, speed_scale=0.5, noise_rate_hz=0.0, hot_pixel_fraction=0.0)
    a = run_simulation("flashing", 0.05, seed=1, config=SimConfig(**base))
    b = run_simulation("flashing", 0.05, seed=1, config=SimConfig(**base, max_px_per_step=1e-6,
                                                                  max_steps_per_chunk=64))
    assert b.render_steps == 64 * 10 and a.render_steps < b.render_steps / 4
    ea, eb = a.events["left"], b.events["left"]
    assert abs(len(ea) - len(eb)) < 0.03 * len(eb)
    H, W = a.rig.camera.shape
    ca = np.bincount((ea[:, 1] * W + ea[:, 0]).astype(int), minlength=H * W)
    cb = np.bincount((eb[:, 1] * W + eb[:, 0]).astype(int), minlength=H * W)
    assert np.mean(np.abs(ca - cb) <= 1) > 0.97


def test_imu_matches_trajectory():
    from eval.simulator.camera import log_so3

    _, traj = build_scene("indoor_flying", 1.0, seed=4)
    t = np.array([0.2, 0.5])
    imu = traj.imu(t)
    for ti, row in zip(t, imu, strict=True):
        # gyro: integrate over a short interval and compare with the relative rotation of the poses
        h = 1e-4
        R0, R1 = traj.pose(ti)[:3, :3], traj.pose(ti + h)[:3, :3]
        assert np.allclose(row[3:], log_so3(R0.T @ R1) / h, atol=2e-3)
        # accelerometer: second difference of the centre, minus gravity, in the camera frame
        c = [traj.pose(ti + d)[:3, 3] for d in (-1e-2, 0.0, 1e-2)]
        acc = (c[0] - 2 * c[1] + c[2]) / 1e-4
        assert np.allclose(row[:3], R0.T @ (acc - [0, 0, -9.81]), atol=2e-2)
    # a camera at rest with the base orientation (looking along +x, y down) reads +g along -y
    _, rot = build_scene("rotation", 1.0, seed=0)
    r0 = rot.imu([0.0])[0]
    assert np.allclose(r0[:3], [0.0, -9.81, 0.0], atol=1e-6)


def test_imu_errors_follow_kalibrs_noise_model():
    """White noise of std density / sqrt(dt), a bias walking from zero with variance walk^2 k dt after k
    steps, a constant gyro bias; measured over many seeds' draws against those figures."""
    from eval.simulator.simulate import imu_errors

    rate, n = 200.0, 400
    cfg = SimConfig(gyro_noise_density=1e-3, accel_noise_density=2e-2, progress=False)
    e = imu_errors(20000, rate, cfg, np.random.default_rng(0))
    np.testing.assert_allclose(e.std(axis=0), [2e-2 * np.sqrt(rate)] * 3 + [1e-3 * np.sqrt(rate)] * 3, rtol=0.03)
    assert np.all(np.abs(e.mean(axis=0)) < 4 * e.std(axis=0) / np.sqrt(20000))
    walk = SimConfig(gyro_random_walk=1e-4, gyro_bias_rad_per_s=(0.01, -0.02, 0.03), progress=False)
    runs = np.stack([imu_errors(n, rate, walk, np.random.default_rng(k)) for k in range(400)])  # (400, n, 6)
    assert np.all(runs[:, :, :3] == 0)  # no accelerometer error asked for
    np.testing.assert_array_equal(runs[:, 0, 3:], np.tile([0.01, -0.02, 0.03], (400, 1)))  # the walk starts at 0
    drift = runs[:, :, 3:] - np.array([0.01, -0.02, 0.03])
    np.testing.assert_allclose(drift[:, -1].var(axis=0), [1e-8 * (n - 1) / rate] * 3, rtol=0.2)
    steps = np.diff(drift, axis=1)
    np.testing.assert_allclose(steps.std(), 1e-4 / np.sqrt(rate), rtol=0.02)
    # an ideal IMU draws nothing
    rng = np.random.default_rng(5)
    assert np.all(imu_errors(10, rate, SimConfig(progress=False), rng) == 0)
    assert rng.random() == np.random.default_rng(5).random()
    for bad in ({"gyro_noise_density": -1.0}, {"accel_random_walk": float("nan")},
                {"gyro_bias_rad_per_s": (0.0, 0.1)}, {"gyro_bias_rad_per_s": (0.0, 0.1, float("inf"))}):
        with pytest.raises(ValueError, match="SimConfig"):
            SimConfig(**bad)



def test_imu_errors_no_imu_has_are_refused_naming_the_field():
    """SimConfig took any finite IMU error (gyro_random_walk=1e300 gave gyro samples of about 1e299 rad/s):
    each is refused beyond its IMU_ERROR_BOUNDS, the message naming the field and the bound; the bounds
    themselves are taken, and the presets lie within them."""
    from eval.simulator.simulate import IMU_ERROR_BOUNDS, IMU_NOISE_PRESETS

    assert set(IMU_ERROR_BOUNDS) == {"gyro_noise_density", "gyro_random_walk", "gyro_bias_rad_per_s",
                                     "accel_noise_density", "accel_random_walk"}
    for name, (bound, units, _) in IMU_ERROR_BOUNDS.items():
        at, beyond = ((bound, -bound, 0.0), (0.0, -1.5 * bound, 0.0)) if name == "gyro_bias_rad_per_s" else \
            (bound, 1.5 * bound)
        SimConfig(**{name: at}, progress=False)
        with pytest.raises(ValueError, match=rf"SimConfig\.{name} must be at most {bound:g} {re.escape(units)}"):
            SimConfig(**{name: beyond}, progress=False)
    with pytest.raises(ValueError, match="SimConfig.gyro_random_walk must be at most 1 "):
        SimConfig(gyro_random_walk=1e300)
    for preset in IMU_NOISE_PRESETS.values():
        SimConfig(**preset)

def test_a_noisy_imu_leaves_the_rest_of_the_sequence_alone(tmp_path):
    """The IMU's errors come from their own random stream: events, frames and GT are those of the ideal IMU's
    run; the IMU differs from the trajectory's by the errors of that stream, and imu-NAME.yaml records them."""
    from eval.calibration import parse_simple_yaml
    from eval.simulator.simulate import IMU_NOISE_PRESETS, imu_errors

    base = SimConfig(camera_scale=0.2, progress=False)
    noisy = replace(base, gyro_bias_rad_per_s=(0.01, 0.0, -0.02), gyro_random_walk=1e-4,
                    **IMU_NOISE_PRESETS["mpu6150"])
    a = run_simulation("rotation", 0.1, seed=5, config=base)
    b = run_simulation("rotation", 0.1, seed=5, config=noisy)
    for side in ("left", "right"):
        assert np.array_equal(a.events[side], b.events[side]) and np.array_equal(a.frames[side], b.frames[side])
    assert np.array_equal(a.flow_dist, b.flow_dist) and np.array_equal(a.imu_ts, b.imu_ts)
    ideal = a.trajectory.imu(np.arange(len(a.imu_ts)) / base.imu_rate_hz)  # the simulator's IMU times
    assert np.array_equal(a.imu, ideal)
    rng = np.random.SeedSequence(5).spawn(5)[4]  # the simulator's "imu" stream of seed 5
    expected = imu_errors(len(a.imu_ts), base.imu_rate_hz, noisy, np.random.default_rng(rng))
    np.testing.assert_allclose(b.imu - a.imu, expected, rtol=0, atol=1e-12)
    assert np.abs(b.imu[:, 3:] - a.imu[:, 3:] - [0.01, 0.0, -0.02]).max() > 1e-4  # the noise is there
    paths = simulate("rotation", tmp_path, name="n", duration_s=0.1, seed=5, config=noisy)
    yaml = parse_simple_yaml((paths["calib_dir"] / "imu-n.yaml").read_text())
    assert yaml["gyroscope_noise_density"] == IMU_NOISE_PRESETS["mpu6150"]["gyro_noise_density"]
    assert yaml["gyroscope_random_walk"] == 1e-4 and yaml["accelerometer_random_walk"] == 0.0
    assert yaml["update_rate"] == base.imu_rate_hz and yaml["rostopic"] == "/davis/left/imu"
    assert yaml["simulated_gyro_bias_rad_per_s"] == [0.01, 0.0, -0.02]
    text = (paths["calib_dir"] / "imu-n.yaml").read_text()
    assert text.startswith("# zero densities")  # accelerometer_random_walk was not simulated
    # an ideal IMU has no noise file, and a rerun with one into the same folder removes the noisy run's
    paths = simulate("rotation", tmp_path, name="n", duration_s=0.1, seed=5, config=base)
    assert not (paths["calib_dir"] / "imu-n.yaml").exists() and paths["camchain"].exists()


def test_a_still_start_holds_the_camera_then_starts_it_smoothly():
    from eval.simulator.trajectories import StillStart

    _, inner = build_scene("indoor_flying", 2.0, seed=4)
    still = StillStart(inner, 0.3, ramp_s=0.2)
    for t in (0.0, 0.1, 0.3):
        np.testing.assert_array_equal(still.pose(t), inner.pose(0.0))
    for t in (0.5, 0.77, 1.4):  # after the ramp: the inner trajectory, 0.3 + 0.1 s late
        np.testing.assert_allclose(still.pose(t), inner.pose(t - 0.4), atol=1e-12)
    # the time warp and its rate are continuous (its rate 0 -> 1 over the ramp), so the velocity is
    ts = np.linspace(0.25, 0.55, 3001)
    s = np.array([still.warp(t) for t in ts])
    rate = np.gradient(s, ts)
    assert np.all(np.diff(s) >= 0) and np.abs(np.diff(rate)).max() < 2e-3
    assert rate[0] == 0 and rate[-1] == pytest.approx(1.0, abs=1e-9)
    # the IMU: no rotation, gravity alone while still
    imu = still.imu([0.05, 0.2])
    np.testing.assert_allclose(imu[:, 3:], 0.0, atol=1e-12)
    np.testing.assert_allclose(imu[:, :3], np.tile(inner.pose(0.0)[:3, :3].T @ [0, 0, 9.81], (2, 1)), atol=1e-6)
    # a simulation with it (no noise events): GT flow zero and no events while still
    cfg = SimConfig(camera_scale=0.2, progress=False, still_start_s=0.1, noise_rate_hz=0.0, hot_pixel_fraction=0.0)
    r = run_simulation("indoor_flying", 0.2, seed=1, config=cfg)
    quiet = r.gt_ts - cfg.t_start_s < 0.1 - 1 / cfg.gt_rate_hz
    assert quiet.any() and np.abs(r.flow_dist[quiet]).max() < 1e-9  # (the projection round trip's rounding)
    moving = np.abs(r.flow_dist[~quiet]).max()
    assert moving > 0.1
    t = r.events["left"][:, 2] - cfg.t_start_s
    assert np.sum(t < 0.1) == 0 and np.sum(t >= 0.1) > 50
    with pytest.raises(ValueError, match="still_start_s"):
        SimConfig(still_start_s=-1.0)


def test_a_sequence_the_disk_cannot_hold_is_refused_before_hdf5_starts(tmp_path, monkeypatch):
    import errno
    import shutil

    import cmax.atomic

    real = shutil.disk_usage
    monkeypatch.setattr(cmax.atomic.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    message = r"sim: the simulated sequence.* \(uncompressed.*\) needs up to .* GB, but its disk has 1e-06 GB"
    with pytest.raises(OSError, match=message) as e:
        simulate("indoor_flying", tmp_path / "out", duration_s=0.05, seed=0, progress=False, camera_scale=0.25,
                 name="sim")
    assert e.value.errno == errno.ENOSPC and not (tmp_path / "out").exists()


def test_a_refused_write_leaves_no_new_folder(tmp_path, monkeypatch):
    """The output folder was made before the disk check, so a sequence refused for the disk left an empty new
    folder (and its parents) behind."""
    import errno
    import shutil

    import cmax.atomic
    sim = importlib.import_module("eval.simulator.simulate")  # (the package's name simulate is the function)

    real = shutil.disk_usage
    cfg = SimConfig(camera_scale=0.25, progress=False)
    # room for the frames and GT (the check before the simulation), not for the events on top
    free = sim._fixed_output_bytes(0.05, cfg) + 1
    monkeypatch.setattr(cmax.atomic.shutil, "disk_usage", lambda p: real(p)._replace(free=free))
    with pytest.raises(OSError, match=r"sim: the simulated sequence \(uncompressed\) needs up to") as e:
        simulate("indoor_flying", tmp_path / "new" / "out", duration_s=0.05, seed=0, config=cfg, name="sim")
    assert e.value.errno == errno.ENOSPC and list(tmp_path.iterdir()) == []


def test_a_sequence_too_large_for_the_disk_is_refused_before_it_is_simulated(tmp_path, monkeypatch):
    """The disk was checked only once the simulation was done: ``cmax simulate --duration 3600`` (150 GB of frames
    and GT at full scale) would have simulated for hours before being refused. The frames and GT, whose size the
    duration fixes, are checked first."""
    import errno
    import shutil

    import cmax.atomic
    sim = importlib.import_module("eval.simulator.simulate")  # (the package's name simulate is the function)

    cfg = SimConfig(progress=False)
    assert sim._fixed_output_bytes(3600.0, cfg) > 100e9
    real = shutil.disk_usage
    monkeypatch.setattr(cmax.atomic.shutil, "disk_usage", lambda p: real(p)._replace(free=10**9))

    def run_simulation(*args, **kwargs):
        raise AssertionError("simulated before the disk check")

    monkeypatch.setattr(sim, "run_simulation", run_simulation)
    with pytest.raises(OSError, match=r"sim: the simulated sequence's frames and GT \(uncompressed; its events come "
                                      r"on top\) needs up to 150 GB, but its disk has 1 GB free") as e:
        simulate("indoor_flying", tmp_path / "out", duration_s=3600.0, seed=0, config=cfg, name="sim")
    assert e.value.errno == errno.ENOSPC and not (tmp_path / "out").exists()
    # what it counts is what write_result counts for those arrays
    monkeypatch.undo()
    small = SimConfig(camera_scale=0.2, progress=False, lens="mvsec")
    r = sim.run_simulation("indoor_flying", 0.1, seed=0, config=small)
    arrays = [*r.frames.values(), r.depth, r.flow_dist, r.pose, r.depth_raw]
    assert sim._fixed_output_bytes(0.1, small) == sum(a.nbytes for a in arrays)


def test_a_still_start_as_long_as_the_sequence_is_refused(tmp_path):
    """``SimConfig.still_start_s`` at or past the duration gave a sequence whose camera never moved (noise
    events only); ``cmax simulate --still-start`` refused it, the library did not."""
    cfg = SimConfig(camera_scale=0.2, progress=False, still_start_s=0.2)
    for duration in (0.2, 0.1):
        with pytest.raises(ValueError, match=r"SimConfig.still_start_s \(0.2 s\) must be shorter than duration_s "
                                             rf"\({duration:g} s\): the camera would never move"):
            run_simulation("indoor_flying", duration, seed=0, config=cfg)
        with pytest.raises(ValueError, match="still_start_s"):
            simulate("indoor_flying", tmp_path / "out", duration_s=duration, seed=0, config=cfg)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="duration_s must be a finite number > 0, got True"):
        run_simulation("indoor_flying", True, seed=0, config=cfg)


def test_a_camera_too_small_to_use_is_refused_by_simconfig_and_the_cli(tmp_path, capsys):
    """camera_scale 0.001 gave a 2 x 2 camera and wrote a sequence of no events: a camera needs 16 px on a
    side (the solvers' default patch), in SimConfig and in ``cmax simulate --camera-scale`` alike."""
    from scripts.cli import main

    with pytest.raises(ValueError, match=r"SimConfig.camera_scale 0.001 gives a 2 x 2 \(W x H\) camera, too small: "
                                         r"it needs at least 16 px on a side .*a scale of 0.062 or more"):
        SimConfig(camera_scale=0.001)
    with pytest.raises(ValueError, match=r"camera_scale 0.059 gives a 20 x 15 \(W x H\) camera"):
        SimConfig(camera_scale=0.059)
    assert SimConfig(camera_scale=0.062).camera.shape == (16, 21)  # the scale the message names is enough
    for scale in ("0.001", "0.059"):
        rc = main(["simulate", "rotation", "--out", str(tmp_path / "cli"), "--camera-scale", scale, "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and f"cmax: error: --camera-scale {scale} gives a " in err and "too small" in err, err
    assert not (tmp_path / "cli").exists()


def test_a_simulation_in_which_no_event_fires_writes_nothing(tmp_path, capsys):
    """A contrast threshold nothing crosses, without noise, gave an MVSEC file of no events: refused, naming
    the settings, before anything is written (also from the CLI: a simulation too short to fire)."""
    from scripts.cli import main

    with pytest.raises(ValueError, match=r"simulate 'rotation', 0.02 s: the left and right cameras fired no event "
                                         r"\(no pixel crossed contrast_threshold=1e\+06, and noise_rate_hz=0 and "
                                         r"hot_pixel_fraction=0 gave no noise\): nothing was written"):
        simulate("rotation", tmp_path / "out", duration_s=0.02, seed=0, progress=False, camera_scale=0.1,
                 contrast_threshold=1e6, noise_rate_hz=0.0, hot_pixel_fraction=0.0)
    assert not (tmp_path / "out").exists()
    rc = main(["simulate", "rotation", "--out", str(tmp_path / "cli"), "--duration", "0.0005", "--camera-scale",
               "0.07", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "cameras fired no event" in err and "Traceback" not in err, err
    assert not (tmp_path / "cli").exists()


@pytest.mark.skipif(not hasattr(os, "O_DIRECTORY"), reason="no folder can be flushed here (cmax.atomic.fsync_path)")
def test_the_written_sequence_is_flushed_to_the_disk(tmp_path, monkeypatch):
    """The HDF5 files (and the calibration) are flushed before they are moved into place, and the output folder
    after the moves, as cmax.atomic's writes are: after a power loss the folder holds a whole sequence."""
    from eval.simulator.simulate import write_result

    mem = run_simulation("rotation", 0.05, seed=0, config=SimConfig(camera_scale=0.1, progress=False))
    out = tmp_path / "out"
    names = ("s_data.hdf5", "s_gt.hdf5", "s_calib")
    synced = []  # (device, inode) of each file or folder flushed, and whether the three were in place then
    real_fsync = os.fsync

    def fsync(fd):
        st = os.fstat(fd)
        synced.append(((st.st_dev, st.st_ino), all((out / n).exists() for n in names)))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    paths = write_result(mem, out, "s")
    monkeypatch.undo()

    def inode(path):
        st = os.stat(path)
        return st.st_dev, st.st_ino

    flushed = {key for key, _ in synced}
    for path in (paths["data"], paths["gt"], paths["camchain"], *paths["rectification_maps"], paths["calib_dir"]):
        assert inode(path) in flushed, path
    assert (inode(out), True) in synced  # the folder, once the three are in it


def test_simconfig_takes_numpy_numbers_as_the_numbers_they_are():
    """A numpy number (np.float32(0.5), an np.arange sweep's np.int64) was refused as "SimConfig.camera_scale must be
    a finite number > 0, got np.float32(0.5)", which it is; it is held as the Python number it stands for."""
    cfg = SimConfig(camera_scale=np.float32(0.5), frame_rate_hz=np.int64(40), noise_rate_hz=np.float32(0.25),
                    motion_percentile=np.float32(90.0), t_start_s=np.int64(2000), progress=False)
    assert cfg == SimConfig(camera_scale=0.5, frame_rate_hz=40, noise_rate_hz=0.25, motion_percentile=90.0,
                            t_start_s=2000, progress=False)
    for name, value in (("camera_scale", 0.5), ("frame_rate_hz", 40), ("noise_rate_hz", 0.25),
                        ("motion_percentile", 90.0), ("t_start_s", 2000)):
        assert type(getattr(cfg, name)) is type(value), name
    with pytest.raises(ValueError, match=r"^SimConfig.camera_scale must be a finite number > 0, got -0.5$"):
        SimConfig(camera_scale=np.float32(-0.5))
    with pytest.raises(ValueError, match=r"^SimConfig.noise_rate_hz must be a finite number >= 0, got np.True_$"):
        SimConfig(noise_rate_hz=np.bool_(True))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("max_steps_per_chunk", 2.5, r"SimConfig.max_steps_per_chunk must be an integer >= 1, got 2.5"),
    ("num_lamps", 1.9, r"SimConfig.num_lamps must be an integer >= 1, got 1.9"),
    ("num_lamps", 0, r"SimConfig.num_lamps must be an integer >= 1, got 0"),
    ("num_lamps", True, r"SimConfig.num_lamps must be an integer >= 1, got True"),
    ("camera_scale", True, r"SimConfig.camera_scale must be a finite number > 0, got True"),
    ("noise_rate_hz", False, r"SimConfig.noise_rate_hz must be a finite number >= 0, got False"),
    ("lens", ["mvsec"], r"SimConfig.lens must be one of \['mvsec', 'pinhole'\], got \['mvsec'\]"),
    ("motion_percentile", True, r"SimConfig.motion_percentile must be a number, got True"),  # (the 1st percentile)
    ("t_start_s", True, r"SimConfig.t_start_s must be a number, got True"),  # (t = 0 at 1 s)
    ("max_log_per_step", True, r"SimConfig.max_log_per_step must be a number, got True"),
    ("right_frames", "no", r"SimConfig.right_frames must be True or False, got 'no'"),  # (wrote right frames)
    ("flow_frame0_quirk", 1, r"SimConfig.flow_frame0_quirk must be True or False, got 1"),
    ("progress", "False", r"SimConfig.progress must be True or False, got 'False'"),
    ("camera_scale", 1e3, r"SimConfig.camera_scale must be at most 4 \(a 1384 x 1040 camera"),  # (670 GiB)
])
def test_simconfig_names_a_value_of_the_wrong_kind(field, value, message):
    """``int()`` made 2.5 render steps 2 and 1.9 lamps 1 without a word, a bool passed as a number (True: a
    scale of 1, a 1st motion percentile, t = 0 at 1 s) and a list as the lens stopped on a TypeError (unhashable)
    that named no field; a switch took any value (the text "no" wrote right frames), and a camera_scale of 1000
    asked numpy for 670 GiB when the scene was rendered, naming no setting (cmax simulate's bound, 4, is
    SimConfig's own now)."""
    with pytest.raises(ValueError, match=message):
        SimConfig(**{field: value})
    assert SimConfig(max_steps_per_chunk=np.int64(8), num_lamps=2).num_lamps == 2
    ok = SimConfig(camera_scale=4.0, motion_percentile=np.float64(90.0), right_frames=np.bool_(False), progress=False)
    assert ok.camera_scale == 4.0 and not ok.right_frames
