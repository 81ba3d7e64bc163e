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
    with pytest.raises(ValueError, match="maps are"):
        wrap.to_raw(_Result(np.ones((2, H + 1, W), np.float32)))
    with pytest.raises(ValueError, match="both be"):
        RectifiedSolver(None, None, mx, my[:-1])
