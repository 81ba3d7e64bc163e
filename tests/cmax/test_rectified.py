"""cmax.rectified: the dense outputs of a solver on rectified events, moved to the raw pixel grid."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from cmax.rectified import RectifiedSolver, sample_bilinear

H, W = 12, 16


@dataclasses.dataclass(frozen=True)
class _Result:
    flow_px_per_s: np.ndarray
    inverse_depth: np.ndarray | None = None
    extras: dict = dataclasses.field(default_factory=dict)


def _affine_maps(sx=1.1, ox=0.3, sy=0.9, oy=-0.2):
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return sx * xx + ox, sy * yy + oy


def test_sample_bilinear_by_hand():
    img = np.arange(H * W, dtype=np.float64).reshape(H, W)  # img[y, x] = W y + x: bilinear is exact
    qx, qy = np.array([[0.5, 3.25]]), np.array([[0.0, 2.75]])
    np.testing.assert_allclose(sample_bilinear(img, qx, qy), [[0.5, W * 2.75 + 3.25]])
    # clamped at the border; leading axes kept
    np.testing.assert_allclose(sample_bilinear(np.stack([img, -img]), np.array([-3.0]), np.array([99.0])),
                               [[W * (H - 1)], [-W * (H - 1)]])


def test_sample_bilinear_of_bad_or_odd_shapes():
    """A 1-D or empty image was a bare unpacking or reshape error, points of two shapes were paired silently
    (a (2, 3) qx with a (6,) qy), NaN points were named xw; one point (0-d) was a TypeError of reshape, an
    empty leading axis one of np.stack."""
    img = np.arange(H * W, dtype=np.float64).reshape(H, W)
    for bad in (np.ones(5), np.zeros((0, 3)), np.zeros((2, 3, 0))):
        with pytest.raises(ValueError, match=r"image must be \(\.\.\., H, W\) with H, W >= 1"):
            sample_bilinear(bad, np.array([0.0]), np.array([0.0]))
    with pytest.raises(ValueError, match=r"qx and qy must have one shape, got \(2, 3\) and \(6,\)"):
        sample_bilinear(img, np.zeros((2, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="qx / qy hold 1 NaN"):
        sample_bilinear(img, np.array([1.0]), np.array([np.nan]))
    assert sample_bilinear(img, 3.25, 2.75) == pytest.approx(W * 2.75 + 3.25)
    assert sample_bilinear(np.zeros((0, H, W)), np.zeros(4), np.zeros(4)).shape == (0, 4)
    a = np.ascontiguousarray(img.T)[::-1]  # (non-contiguous views and read-only arrays are fine)
    a.setflags(write=False)
    assert sample_bilinear(a[::-1].T, 3.25, 2.75) == pytest.approx(W * 2.75 + 3.25)


def test_flow_through_the_inverse_jacobian_and_depth_resampled():
    mx, my = _affine_maps()
    rng = np.random.default_rng(0)
    # a smooth (affine) rectified flow and inverse depth, so that bilinear sampling is exact
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    flow = np.stack([2.0 + 0.1 * xx - 0.05 * yy, -1.0 + 0.02 * xx + 0.3 * yy]).astype(np.float32)
    inv = (0.5 + 0.01 * xx + 0.02 * yy).astype(np.float32)
    extra = rng.random((H, W)).astype(np.float32)
    wrap = RectifiedSolver(lambda *a, **k: None, lambda e: e, mx, my)
    out = wrap.to_raw(_Result(flow, inv, {"dense": extra, "scalar": np.int64(3)}))
    inside = (mx <= W - 1) & (my >= 0)  # raw pixels whose rectified point lies in the image (no clamping)
    fx = 2.0 + 0.1 * mx - 0.05 * my
    fy = -1.0 + 0.02 * mx + 0.3 * my
    # J = diag(1.1, 0.9): dp/dt = J^-1 dq/dt
    np.testing.assert_allclose(out.flow_px_per_s[0][inside], (fx / 1.1)[inside], rtol=1e-5)
    np.testing.assert_allclose(out.flow_px_per_s[1][inside], (fy / 0.9)[inside], rtol=1e-5)
    np.testing.assert_allclose(out.inverse_depth[inside], (0.5 + 0.01 * mx + 0.02 * my)[inside], rtol=1e-6)
    assert out.flow_px_per_s.dtype == np.float32 and out.inverse_depth.dtype == np.float32
    np.testing.assert_allclose(out.extras["dense"], sample_bilinear(extra.astype(np.float64), mx,
                                                                    np.clip(my, 0, None)), rtol=1e-6)
    assert out.extras["scalar"] == 3
    # zero flow stays zero; no inverse depth stays None; picklable for worker processes
    zero = wrap.to_raw(_Result(np.zeros((2, H, W), np.float32)))
    assert not zero.flow_px_per_s.any() and zero.inverse_depth is None
    assert pickle.loads(pickle.dumps(RectifiedSolver(max, abs, mx, my))).map_x.shape == (H, W)


def test_non_finite_map_entries_give_zero_flow_and_bad_shapes_fail():
    mx, my = _affine_maps()
    mx[3, 4] = np.nan
    wrap = RectifiedSolver(None, None, mx, my)
    out = wrap.to_raw(_Result(np.ones((2, H, W), np.float32)))
    assert np.all(out.flow_px_per_s[:, 3, 4] == 0) and np.all(np.isfinite(out.flow_px_per_s))
    with pytest.raises(ValueError, match="rectified canvas is"):
        wrap.to_raw(_Result(np.ones((2, H + 1, W), np.float32)))
    with pytest.raises(ValueError, match="both be"):
        RectifiedSolver(None, None, mx, my[:-1])


def test_fields_and_maps_that_hold_no_real_numbers_are_named():
    """Complex fields lost their imaginary part with only a ComplexWarning (and came back complex), a bool mask
    came back True wherever the bilinear sample touched a True pixel, a complex map lost its imaginary part."""
    from cmax.camera import PinholeCamera
    from cmax.rectified import RawGrid

    mx, my = _affine_maps()
    grid = RawGrid(mx, my, depth_ratio=np.ones((H, W)))
    cam = PinholeCamera(14.0, 14.0, 7.3, 5.6, (H, W))
    field = np.random.default_rng(1).random((H, W))
    for bad, kind in ((field + 1j, "complex128"), (field > 0.5, "bool")):
        with pytest.raises(TypeError, match=f"image must hold real numbers, got {kind} values"):
            grid.field(bad)
        with pytest.raises(TypeError, match=f"inverse depth must hold real numbers, got {kind} values"):
            grid.inverse_depth(bad)
        with pytest.raises(TypeError, match=f"depth must hold real numbers, got {kind} values"):
            grid.depth(bad)
        with pytest.raises(TypeError, match=f"flow must hold real numbers, got {kind} values"):
            grid.flow(np.stack([bad, bad]))
        with pytest.raises(TypeError, match=f"flow must hold real numbers, got {kind} values"):
            grid.rotating_flow(np.stack([bad, bad]), cam, np.zeros(3))
        with pytest.raises(TypeError, match=f"image must hold real numbers, got {kind} values"):
            sample_bilinear(bad, mx, my)
        for name in ("map_x", "map_y", "depth_ratio"):
            given = {"map_x": mx, "map_y": my, "depth_ratio": np.ones((H, W)), name: bad}
            with pytest.raises(TypeError, match=f"{name} must hold real numbers, got {kind} values"):
                RawGrid(**given)
        wrap = RectifiedSolver(None, None, mx, my)
        with pytest.raises(TypeError, match=r"the result's extras\['mask'\] must hold real numbers"):
            wrap.to_raw(_Result(np.ones((2, H, W)), extras={"mask": bad}))
    with pytest.raises(TypeError, match="the result's flow_px_per_s must hold real numbers, got complex128"):
        RectifiedSolver(None, None, mx, my).to_raw(_Result(np.zeros((2, H, W), complex)))
    with pytest.raises(TypeError, match="w must hold real numbers, got complex128"):
        grid.rotating_flow(np.stack([field, field]), cam, np.zeros(3) + 1j)
    with pytest.raises(TypeError, match="qx must hold real numbers, got complex128"):
        sample_bilinear(field, mx + 0j, my)
    # float fields keep their dtype (integer ones come back float64: test_integer_fields_are_not_truncated)
    assert grid.field(field.astype(np.float32)).dtype == np.float32


def test_integer_fields_are_not_truncated():
    """An integer field kept its dtype, so its bilinear values were truncated (W y + x + 0.5 came back W y + x);
    they come back float64, as the hand-computed values of img[y, x] = W y + x at (x + 0.5, y)."""
    from cmax.camera import PinholeCamera
    from cmax.rectified import RawGrid

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    grid = RawGrid(xx + 0.5, yy, depth_ratio=np.full((H, W), 2.0))
    img = (W * yy + xx).astype(np.int32)
    want = W * yy + np.minimum(xx + 0.5, W - 1.0)  # (the last column's point clamped to the image)
    for out in (grid.field(img), RawGrid(xx + 0.5, yy).inverse_depth(img)):
        assert out.dtype == np.float64
        np.testing.assert_allclose(out, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid.inverse_depth(img), want / 2.0, rtol=0, atol=1e-12)
    ones = np.ones((H, W), np.int64)
    assert grid.depth(ones).dtype == np.float64
    np.testing.assert_array_equal(grid.depth(ones), 2.0)  # (int(1 * 2.0) was 2 by luck; 3 * 0.5 is not)
    np.testing.assert_array_equal(RawGrid(xx + 0.5, yy, np.full((H, W), 0.5)).depth(3 * ones), 1.5)
    # a flow of integers: the maps are a shift, J = I, so the flow is the field's own at the shifted points
    flow = np.stack([img, -img])
    cam = PinholeCamera(14.0, 14.0, 7.3, 5.6, (H, W))
    for out in (grid.flow(flow), grid.rotating_flow(flow, cam, np.zeros(3))):
        assert out.dtype == np.float64
        np.testing.assert_allclose(out, np.stack([want, -want]), rtol=0, atol=1e-9)
    wrap = RectifiedSolver(None, None, xx + 0.5, yy)
    moved = wrap.to_raw(_Result(flow, inverse_depth=img, extras={"count": img}))
    assert moved.flow_px_per_s.dtype == moved.inverse_depth.dtype == moved.extras["count"].dtype == np.float64
    np.testing.assert_allclose(moved.extras["count"], want, rtol=0, atol=1e-12)
    assert wrap.to_raw(_Result(np.zeros((2, H, W), np.int64))).flow_px_per_s.dtype == np.float64


def test_bad_grid_settings_are_named():
    """A canvas_size of (4.7, 6.2) was truncated, ("12", "16") and (True, 16) taken, NaN / inf int()'s own
    errors; an offset of three, one or a scalar a bare unpacking error, a string float()'s; maps of one row
    np.gradient's 'too small' error; a sensor_size of one int tuple()'s TypeError."""
    mx, my = _affine_maps()
    for canvas in ((12.7, 16.2), ("12", "16"), (True, 16), (np.nan, 16), (np.inf, 16), 12, (12, 16, 2), (0, 16)):
        with pytest.raises(ValueError, match="canvas_size"):
            RectifiedSolver(None, None, mx, my, canvas_size=canvas)
    with pytest.raises(ValueError, match="canvas_size .H, W. two positive whole numbers, got .* and .12.7, 16.2.$"):
        RectifiedSolver(None, None, mx, my, canvas_size=(12.7, 16.2))  # (it said "positive" alone)
    for offset in ((1.0, 2.0, 3.0), (1.0,), 1.0, ("a", 0.0), (np.nan, 0.0), (True, 0.0), ((1.0, 2.0), 3.0)):
        with pytest.raises((ValueError, TypeError), match="offset"):  # (a ragged one: numpy's own error)
            RectifiedSolver(None, None, mx, my, offset=offset)
    with pytest.raises(ValueError, match=r"H, W >= 2, got \(1, 16\)"):
        RectifiedSolver(None, None, mx[:1], my[:1])
    wrap = RectifiedSolver(None, None, mx, my, offset=np.array([1.0, 2.0]), canvas_size=(12.0, 16.0))
    assert wrap._grid.offset == (1.0, 2.0) and wrap._grid.canvas_shape == (12, 16)  # (whole floats, arrays: fine)
    with pytest.raises(ValueError, match="the events' sensor is 12, the maps are"):
        wrap(None, 0.0, 1.0, 12)


@dataclasses.dataclass(frozen=True)
class _Rigid:
    flow_px_per_s: np.ndarray
    angular_velocity_rad_per_s: np.ndarray
    linear_velocity: np.ndarray
    inverse_depth: np.ndarray | None = None
    extras: dict = dataclasses.field(default_factory=dict)


def _field_at(cam, qx, qy, w, v=None, rho=0.0):
    """The rigid field at the points (qx, qy) by the motion-field equations written out (pixels)."""
    xn, yn = (qx - cam.cx) / cam.fx, (qy - cam.cy) / cam.fy
    u = cam.fx * (xn * yn * w[0] - (1 + xn * xn) * w[1] + yn * w[2])
    vv = cam.fy * ((1 + yn * yn) * w[0] - xn * yn * w[1] - xn * w[2])
    if v is not None:
        u = u + cam.fx * rho * (-v[0] + xn * v[2])
        vv = vv + cam.fy * rho * (-v[1] + yn * v[2])
    return u, vv


def _magnifying_maps():
    """A map whose raw periphery looks up to 3 px beyond the rectified image on every side; (mx, my, beyond)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    mx, my = 1.4 * (xx - 7.5) + 7.5, 1.5 * (yy - 5.5) + 5.5
    return mx, my, (mx < 0) | (mx > W - 1) | (my < 0) | (my > H - 1)


def test_beyond_the_rectified_image_a_rotation_s_own_field():
    """A raw pixel whose rectified point lies beyond the image (a fisheye's periphery) gets the rotational
    field at that point, not the border's."""
    from cmax.camera import PinholeCamera
    from cmax.motion_models import rigid_flow_dense
    from cmax.rectified import RawGrid

    cam = PinholeCamera(14.0, 14.0, 7.3, 5.6, (H, W))
    mx, my, beyond = _magnifying_maps()
    assert 0.3 < beyond.mean() < 0.7
    w = np.array([0.02, -0.05, 0.03])
    res = _Rigid(rigid_flow_dense(cam, w).astype(np.float32), w, np.full(3, np.nan))
    clamped = RectifiedSolver(None, None, mx, my).to_raw(res).flow_px_per_s
    out = RectifiedSolver(None, None, mx, my, camera=cam).to_raw(res).flow_px_per_s
    u, vv = _field_at(cam, mx, my, w)
    want = np.stack([u / 1.4, vv / 1.5])  # J^-1 of the rectified field at q
    err = np.abs(out - want)[:, beyond].max()
    # (the field is sampled bilinearly between pixel centres, at the border too: not quite exact)
    assert err < 0.01 * np.abs(want).max()
    np.testing.assert_array_equal(out[:, ~beyond], clamped[:, ~beyond])  # inside the image nothing changes
    assert np.abs(clamped - want)[:, beyond].max() > 100 * err  # the border's flow is far off out there
    # a camera that is none was an AttributeError, of rotating_flow only where a point lies beyond the canvas,
    # of RectifiedSolver at its first window's result
    for bad in (None, cam.K):
        with pytest.raises(TypeError, match="camera must be a cmax.camera.PinholeCamera"):
            RawGrid(mx, my).rotating_flow(res.flow_px_per_s, bad, w)
    with pytest.raises(TypeError, match="camera must be a cmax.camera.PinholeCamera or None, got ndarray"):
        RectifiedSolver(None, None, mx, my, camera=cam.K)


def test_beyond_the_image_the_translation_s_part_stays_the_border_s():
    """With a translation, only the rotational part is carried out: R(q) w + (f(c) - R(c) w), the rest of
    the field (which needs the depth beyond the image) the nearest border point's."""
    from cmax.camera import PinholeCamera
    from cmax.motion_models import rigid_flow_dense
    from cmax.rectified import RawGrid

    cam = PinholeCamera(14.0, 14.0, 7.3, 5.6, (H, W))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    mx, my = xx + 0.0, yy + 4.0  # the bottom 4 rows of raw pixels look below the image
    w, v = np.array([0.01, 0.02, -0.01]), np.array([0.1, 0.05, 1.0])
    rho = 0.2 + 0.03 * yy  # the inverse depth grows down the image (a floor)
    flow = rigid_flow_dense(cam, w, v, rho)
    grid = RawGrid(mx, my)
    out = grid.rotating_flow(flow, cam, w)
    below = my > H - 1
    cy = np.minimum(my, H - 1)
    ru, rv = _field_at(cam, mx, my, w)
    cu, cv = _field_at(cam, mx, cy, w, v, 0.2 + 0.03 * cy)
    bu, bv = _field_at(cam, mx, cy, w)
    np.testing.assert_allclose(out[0][below], (ru + cu - bu)[below], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out[1][below], (rv + cv - bv)[below], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(out[:, ~below], grid.flow(flow)[:, ~below])
    # no rotation estimated (NaN): the flow at the nearest point, as RawGrid.flow
    np.testing.assert_array_equal(grid.rotating_flow(flow, cam, np.full(3, np.nan)), grid.flow(flow))
    with pytest.raises(ValueError, match="rectified canvas is"):
        grid.rotating_flow(flow[:, :-1], cam, w)
    # a w of another shape was taken as no rotation, a depth of another shape broadcast against the ratio
    for bad in (w[:2], np.concatenate([w, w])):
        with pytest.raises(ValueError, match=r"w must be the \(3,\) angular velocity"):
            grid.rotating_flow(flow, cam, bad)
    ratio = RawGrid(mx, my, np.full((H, W), 1.01))
    np.testing.assert_allclose(ratio.depth(np.ones((3, H, W))), 1.01)
    for bad in (np.ones(W), np.ones((H - 1, W))):
        with pytest.raises(ValueError, match=r"the depth is .*, the raw grid is \(12, 16\)"):
            ratio.depth(bad)


def test_a_canvas_larger_than_the_image_with_an_offset():
    """Fields on a covering canvas (eval.calibration.covering_canvas): a raw pixel reads the canvas at its
    rectified point plus the offset; the solver is handed the canvas's size, the outputs come back raw."""
    from eval.calibration import covering_canvas, rectify_events

    mx, my, beyond = _magnifying_maps()
    (ox, oy), (hc, wc) = covering_canvas((mx, my), (mx + 0.7, my - 0.4))
    qx, qy = mx + ox, my + oy
    # every rectified point of both pairs, and the rectified image itself, lie inside the canvas
    for dx, dy in ((0.0, 0.0), (0.7, -0.4)):
        assert (qx + dx).min() >= 0.5 and (qy + dy).min() >= 0.5
        assert (qx + dx).max() <= wc - 1.5 and (qy + dy).max() <= hc - 1.5
    assert (ox, oy) == (4, 5) and (hc, wc) == (21, 25)  # (the map reaches 2.8 px left, 3.75 px above)
    yy, xx = np.mgrid[0:hc, 0:wc].astype(np.float64)
    seen = {}

    def solver(events, t0, t1, sensor_size):
        seen["size"], seen["events"] = sensor_size, events
        flow = np.stack([0.2 * xx - 1.0, 0.1 * yy + 0.5]).astype(np.float32)  # linear: bilinear is exact
        return _Result(flow, (0.3 + 0.01 * xx + 0.02 * yy).astype(np.float32))

    from functools import partial

    from cmax.events import Events

    wrap = RectifiedSolver(solver, partial(rectify_events, map_x=mx, map_y=my, offset=(ox, oy), canvas_size=(hc, wc)),
                           mx, my, offset=(ox, oy), canvas_size=(hc, wc))
    ev = Events(np.array([0.0, 15.0, 7.0], np.float32), np.array([0.0, 11.0, 5.0], np.float32),
                np.array([0.0, 0.1, 0.2]), np.array([1, -1, 1], np.int8), (H, W))
    out = wrap(ev, 0.0, 0.3, (H, W))
    assert seen["size"] == (hc, wc) and seen["events"].sensor_size == (hc, wc)
    np.testing.assert_allclose(seen["events"].x, qx[[0, 11, 5], [0, 15, 7]], rtol=1e-6)  # corner events kept
    np.testing.assert_allclose(seen["events"].y, qy[[0, 11, 5], [0, 15, 7]], rtol=1e-6)
    assert out.flow_px_per_s.shape == (2, H, W) and out.inverse_depth.shape == (H, W)
    np.testing.assert_allclose(out.flow_px_per_s[0], (0.2 * qx - 1.0) / 1.4, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.flow_px_per_s[1], (0.1 * qy + 0.5) / 1.5, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.inverse_depth, 0.3 + 0.01 * qx + 0.02 * qy, rtol=1e-6)
    with pytest.raises(ValueError, match="the events' sensor is"):
        wrap(ev, 0.0, 0.3, (H + 1, W))
    with pytest.raises(ValueError, match="rectified canvas is"):
        wrap.to_raw(_Result(np.ones((2, H, W), np.float32)))  # the image's size, not the canvas's
    # the image itself (the default): events beyond it are dropped
    plain = rectify_events(ev, mx, my)
    assert len(plain) == 1 and plain.sensor_size == (H, W)


def test_covering_canvas_refuses_a_lens_wider_than_it_can_hold():
    from eval.calibration import MAX_CANVAS_AREA_RATIO, CalibrationError, covering_canvas

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    wide = 5.0  # the raw periphery 5x as far out as the image: 25x its area
    assert wide * wide > MAX_CANVAS_AREA_RATIO
    with pytest.raises(CalibrationError, match="over 16 times the 12 x 16 image"):
        covering_canvas((wide * (xx - 7.5) + 7.5, wide * (yy - 5.5) + 5.5))
    with pytest.raises(CalibrationError, match="at least one"):
        covering_canvas()
    # NaN map entries (no rectified point) are left out
    mx, my = xx.copy(), yy.copy()
    mx[0, 0] = np.nan
    assert covering_canvas((mx, my)) == ((1, 1), (H + 2, W + 2))


def test_on_rectified_grid_hands_the_solver_rectified_events():
    """``OnRectifiedGrid``: the solver sees the rectified events (a map shifting and scaling the pixels), on the
    same sensor size, and its result comes back as it is (no move to the raw grid)."""
    from functools import partial

    from cmax.events import from_arrays
    from cmax.rectified import OnRectifiedGrid
    from eval.calibration import rectify_events

    h, w = 8, 10
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    map_x, map_y = 0.5 * xx + 1.25, yy - 0.5  # (row 0 lands half a pixel above the image: kept)
    seen = {}

    def solver(events, t0_s, t1_s, sensor_size, **kwargs):
        seen.update(x=events.x.copy(), y=events.y.copy(), size=sensor_size, kwargs=kwargs)
        return "the result"

    ev = from_arrays(np.array([0, 3, 9]), np.array([0, 2, 7]), np.array([0.0, 0.1, 0.2]), np.array([1, -1, 1]),
                     (h, w), time_unit="s")
    wrapped = OnRectifiedGrid(solver, partial(rectify_events, map_x=map_x, map_y=map_y))
    assert wrapped(ev, 0.0, 0.3, (h, w), reference_t0_s=0.0) == "the result"
    np.testing.assert_array_equal(seen["x"], [1.25, 2.75, 5.75])
    np.testing.assert_array_equal(seen["y"], [-0.5, 1.5, 6.5])
    assert seen["size"] == (h, w) and seen["kwargs"] == {"reference_t0_s": 0.0}
    assert not wrapped.takes_reference_time


@dataclasses.dataclass
class _WarmResult:
    flow_px_per_s: np.ndarray
    loss_before: float = 1.0
    loss_after: float = 0.5
    iterations: int = 1
    seconds: float = 0.0
    status: str = "ok"
    num_events: int = 0
    extras: dict = dataclasses.field(default_factory=dict)

    def extra_arrays(self) -> dict:
        return dict(self.extras)


class _WarmSolver:
    """A warm-start solver (``warm_chain`` 2): its extra ``seen_previous`` says which window's answer it was
    handed as ``previous`` (-1: none), its ``window`` which window it solved."""

    warm_chain = 2

    def __call__(self, events, t0_s, t1_s, sensor_size, previous=None):
        seen = -1.0 if previous is None else float(previous.extras["window"][0])
        return _WarmResult(np.zeros((2, *sensor_size), np.float32),
                           extras={"window": np.array([t0_s]), "seen_previous": np.array([seen])})


@pytest.mark.parametrize("wrapper", ["RectifiedSolver", "OnRectifiedGrid"])
def test_the_rectifying_wrappers_keep_the_warm_start(tmp_path, wrapper):
    """A solver with a warm start (``--warm-start L``) wrapped to see rectified events (``--rectify``) was
    solved without it: the wrappers did not say the solver's ``warm_chain``, so the driver handed no window its
    predecessor's answer (every ``warm_start_won`` -1), while the result's settings named the warm start."""
    from cmax.driver import InMemorySource, Window, run_windows
    from cmax.events import from_arrays
    from cmax.rectified import OnRectifiedGrid
    from cmax.result_file import read_result

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    n = 400
    ev = from_arrays(np.arange(n) % W, np.arange(n) % H, np.linspace(0.0, 0.4, n), np.ones(n), (H, W),
                     time_unit="s")

    def rectify(events):
        return events

    solver = (RectifiedSolver(_WarmSolver(), rectify, xx, yy) if wrapper == "RectifiedSolver"
              else OnRectifiedGrid(_WarmSolver(), rectify))
    windows = [Window(0.1 * k, 0.1 * (k + 1), 100 * k, 100 * (k + 1)) for k in range(4)]
    out = tmp_path / "r.h5"
    run_windows(solver, InMemorySource(ev), windows, out, progress=False)
    r = read_result(out)
    # each chain's second window is handed its first's answer, each chain's first none
    np.testing.assert_array_equal(r.extras["seen_previous"][:, 0], [-1.0, 0.0, -1.0, 0.2])
    assert solver.warm_chain == 2


def test_raw_flow_of_a_rigid_motion_is_the_projection_of_the_moving_points():
    """The rigid flow of the rectified camera on a covering canvas, moved to the raw grid of MVSEC's left fisheye,
    against the naive raw flow: each raw pixel's ray (undistorted, rotated by R) to a point at Z_rect = 3 m, moved
    by the camera's motion over 10 us and projected back through the raw camera (R^T, distortion, K). The maps'
    Jacobian at the image's outer rows and columns was numpy's one-sided first-order difference there: their
    flow was up to 1.3 px/s off (of about 100 px/s), against 0.02 px/s inside."""
    from scipy.spatial.transform import Rotation

    from cmax.camera import PinholeCamera
    from cmax.motion_models import rotation_basis, translation_basis
    from cmax.rectified import RawGrid
    from eval.calibration import (
        MVSEC_INDOOR_FLYING_LEFT,
        covering_canvas,
        distort_equidistant,
        rectification_maps,
        undistort_equidistant,
    )

    cal = MVSEC_INDOOR_FLYING_LEFT
    mx, my = rectification_maps(cal)
    (ox, oy), canvas = covering_canvas((mx, my))
    cam = PinholeCamera.from_calibration(cal)
    cam = dataclasses.replace(cam, cx=cam.cx + ox, cy=cam.cy + oy, sensor_size=canvas)
    w, v, depth = np.array([0.3, -0.5, 0.2]), np.array([0.4, 0.1, 0.8]), 3.0
    yy, xx = np.mgrid[0:canvas[0], 0:canvas[1]].astype(np.float64)
    (bu, bv), (au, av) = rotation_basis(cam, xx, yy), translation_basis(cam, xx, yy)
    rect = np.stack([bu @ w + au @ v / depth, bv @ w + av @ v / depth]).reshape(2, *canvas)
    raw = RawGrid(mx, my, offset=(ox, oy), canvas_size=canvas).flow(rect)
    # the naive reference
    dt, R = 1e-5, cal.rectification_matrix
    fx, fy, cx, cy = cal.intrinsics
    ys, xs = np.mgrid[0:mx.shape[0], 0:mx.shape[1]].astype(np.float64)
    xn, yn = undistort_equidistant((xs - cx) / fx, (ys - cy) / fy, cal.distortion_coeffs)
    ray = np.stack([xn, yn, np.ones_like(xn)], axis=-1) @ R.T
    points = ray / ray[..., 2:] * depth
    moved = points @ Rotation.from_rotvec(-w * dt).as_matrix().T - v * dt
    in_raw = moved @ R  # (R^T X, row-wise)
    xd, yd = distort_equidistant(in_raw[..., 0] / in_raw[..., 2], in_raw[..., 1] / in_raw[..., 2],
                                 cal.distortion_coeffs)
    want = np.stack([(fx * xd + cx - xs) / dt, (fy * yd + cy - ys) / dt])
    assert np.median(np.hypot(*want)) > 50
    err = np.hypot(*(raw - want))
    assert err.max() < 0.1, (err.max(), np.unravel_index(err.argmax(), err.shape))
