"""cmax.loss_kernels: warp, splat (+ vjp), timestamp images and the timestamp loss (paper eqs. 4-8).

Values against tests/naive.py, gradients against central finite differences, hand-computed cases, and
hypothesis properties (event order, integer shifts, the true flow of synthetic events is the best).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmax.loss_kernels import (
    TimestampLoss,
    polarity_channel,
    sample,
    splat,
    splat_vjp,
    timestamp_images,
    timestamp_loss,
    warp,
)
from tests import naive

H, W = 8, 10
FD_STEP = 1e-6


def _window(seed: int, n: int = 30, integer: bool = False, margin: float = 1.5, flow: float = 3.0):
    """Random events (some near or beyond the border), random per-event flow in px per window."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-margin, W - 1 + margin, n)
    y = rng.uniform(-margin, H - 1 + margin, n)
    if integer:
        x, y = np.round(x), np.round(y)
    tau = rng.uniform(0, 1, n)
    pol = rng.integers(0, 2, n)
    u = rng.uniform(-flow, flow, n)
    v = rng.uniform(-flow, flow, n)
    return x, y, tau, pol, u, v


# ---------------------------------------------------------------- warp, polarity, splat


def test_warp_hand_computed():
    xw, yw = warp([1.0, 2.0], [3.0, 4.0], [0.25, 1.0], [4.0, -2.0], [8.0, 1.0], tau_ref=0.75)
    np.testing.assert_allclose(xw, [1.0 + 0.5 * 4.0, 2.0 + (-0.25) * (-2.0)])
    np.testing.assert_allclose(yw, [3.0 + 0.5 * 8.0, 4.0 - 0.25 * 1.0])
    assert xw.dtype == np.float64


def test_polarity_channel():
    np.testing.assert_array_equal(polarity_channel(np.array([1, -1, 1, -1], np.int8)), [0, 1, 0, 1])
    np.testing.assert_array_equal(polarity_channel([True, False]), [0, 1])
    assert polarity_channel([1]).dtype == np.int64


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("integer", [False, True])
def test_splat_matches_naive(seed, integer):
    x, y, _, pol, _, _ = _window(seed, n=40, integer=integer)
    rng = np.random.default_rng(100 + seed)
    weight = rng.uniform(-2, 2, x.size)
    got = splat(x, y, (H, W), channel=pol, weight=weight, num_channels=2)
    want = naive.splat(x, y, H, W, channel=pol, weight=weight, num_channels=2)
    assert got.shape == (2, H, W)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    plain = splat(x, y, (H, W))
    np.testing.assert_allclose(plain, naive.splat(x, y, H, W), rtol=1e-12, atol=1e-12)
    assert plain.sum() < x.size - 1  # some weight really fell outside


def test_splat_drops_weight_outside():
    # x = -0.25: 0.75 on column 0, the 0.25 left of it is dropped (not wrapped to column W-1)
    img = splat([-0.25, W - 0.5, 3.0, -1.0, 4.0], [2.0, 5.0, -0.5, 3.0, H + 0.0], (H, W))[0]
    want = np.zeros((H, W))
    want[2, 0] = 0.75
    want[5, W - 1] = 0.5
    want[0, 3] = 0.5
    np.testing.assert_allclose(img, want, atol=1e-15)
    assert splat([-1e6, 1e6], [0.0, 0.0], (H, W)).sum() == 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_splat_vjp_finite_differences(seed):
    x, y, _, pol, _, _ = _window(seed, n=25)
    rng = np.random.default_rng(seed + 7)
    grad_img = rng.normal(size=(2, H, W))
    weight = rng.uniform(0.5, 2.0, x.size)
    gx, gy = splat_vjp(x, y, grad_img, channel=pol, weight=weight)

    def f(xx, yy):
        return float((grad_img * naive.splat(xx, yy, H, W, channel=pol, weight=weight, num_channels=2)).sum())

    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = FD_STEP
        assert np.floor(x[i] + FD_STEP) == np.floor(x[i] - FD_STEP)
        assert np.floor(y[i] + FD_STEP) == np.floor(y[i] - FD_STEP)
        fx = (f(x + e, y) - f(x - e, y)) / (2 * FD_STEP)
        fy = (f(x, y + e) - f(x, y - e)) / (2 * FD_STEP)
        assert gx[i] == pytest.approx(fx, rel=1e-6, abs=1e-7)
        assert gy[i] == pytest.approx(fy, rel=1e-6, abs=1e-7)
    assert np.abs(gx).max() > 0.1
    # a 2-D grad image is taken as one channel
    g2x, _ = splat_vjp(x, y, grad_img[0])
    g1x, _ = splat_vjp(x, y, grad_img[:1])
    np.testing.assert_array_equal(g2x, g1x)


@pytest.mark.parametrize("seed", [0, 1])
def test_sample_matches_naive_and_is_the_adjoint_of_splat(seed):
    """sample had tests of its input checks only: its values (a channel's offset, a corner's weight) against the
    definition, and <splat(p, w), G> = <w, sample(G, p)> on two channels, points partly outside the image."""
    x, y, _, pol, _, _ = _window(seed, n=40)
    rng = np.random.default_rng(200 + seed)
    image = rng.normal(size=(2, H, W))
    got = sample(image, x, y, channel=pol)
    np.testing.assert_allclose(got, naive.sample(image, x, y, channel=pol), rtol=1e-12, atol=1e-12)
    assert np.any(pol == 1) and np.abs(got[pol == 1]).max() > 0.1
    np.testing.assert_allclose(sample(image[1], x, y), naive.sample(image[1], x, y), rtol=1e-12, atol=1e-12)
    weight = rng.uniform(-2, 2, x.size)
    splatted = splat(x, y, (H, W), channel=pol, weight=weight, num_channels=2)
    assert float((splatted * image).sum()) == pytest.approx(float(weight @ got), rel=1e-12, abs=1e-12)


def test_splat_bad_input():
    with pytest.raises(ValueError, match="yw has 2 entries, expected 3"):
        splat([0, 1, 2], [0, 1], (H, W))
    with pytest.raises(ValueError, match="xw must be 1-D"):
        splat(np.zeros((2, 2)), np.zeros(4), (H, W))
    with pytest.raises(ValueError, match=r"channel must hold channel indices in \[0, 2\)"):
        splat([0.0], [0.0], (H, W), channel=[2], num_channels=2)
    # sizes that sent the kernels outside their arrays (a segfault or garbage before)
    with pytest.raises(ValueError, match="num_channels must be an integer >= 1"):
        splat([1.0], [1.0], (H, W), num_channels=0)
    for shape in ((-6, 8), (6, 8, 3), (6.5, 8)):
        with pytest.raises(ValueError, match="shape must be \\(height, width\\)"):
            splat([1.0], [1.0], shape)
    for bad in (np.zeros((0, 5, 5)), np.zeros(5), np.zeros((1, 1, 5, 5))):
        with pytest.raises(ValueError, match="must be \\(C, H, W\\) or \\(H, W\\)"):
            sample(bad, [1.0], [1.0])
        with pytest.raises(ValueError, match="must be \\(C, H, W\\) or \\(H, W\\)"):
            splat_vjp([1.0], [1.0], bad)
    # NaN / inf points were dropped without a word (a NaN flow upstream went unnoticed)
    with pytest.raises(ValueError, match=r"xw holds NaN/inf \(1 of 3 entries, the first at index 1\)"):
        splat([1.0, np.nan, 2.0], [1.0, 1.0, 1.0], (H, W))
    with pytest.raises(ValueError, match="yw holds NaN/inf"):
        sample(np.ones((H, W)), [1.0], [np.inf])
    with pytest.raises(ValueError, match="weight holds NaN/inf"):
        splat([1.0], [1.0], (H, W), weight=[np.nan])
    with pytest.raises(ValueError, match="xw holds NaN/inf"):
        splat_vjp([-np.inf], [1.0], np.ones((H, W)))


def test_kernels_refuse_complex_and_bool_inputs_naming_the_argument():
    """np.ascontiguousarray(a, dtype=np.float64) took a complex array with only a ComplexWarning (its imaginary
    part dropped) and bools as 0 / 1 (a bool weight, such as p > 0, dropped the False events without a word)."""
    pts, z = [1.0, 2.0], [1.0, 1.0]
    with pytest.raises(ValueError, match=r"xw must hold real numbers, got complex128 .*imaginary"):
        splat(np.array([1.0 + 1j, 2.0]), z, (H, W))
    with pytest.raises(ValueError, match=r"yw must hold real numbers, got complex128"):
        sample(np.ones((H, W)), pts, np.array(z, complex))
    with pytest.raises(ValueError, match=r"weight must hold real numbers, got bool .*0 / 1"):
        splat(pts, z, (H, W), weight=np.array([True, False]))
    with pytest.raises(ValueError, match=r"weight must hold real numbers, got bool"):
        splat_vjp(pts, z, np.ones((H, W)), weight=[True, False])
    with pytest.raises(ValueError, match=r"image must hold real numbers, got complex128"):
        sample(np.ones((H, W), complex), pts, z)
    with pytest.raises(ValueError, match=r"grad_image must hold real numbers, got bool"):
        splat_vjp(pts, z, np.ones((H, W), bool))
    pol = np.zeros(2, np.int64)
    with pytest.raises(ValueError, match=r"tau must hold real numbers, got complex128"):
        timestamp_loss(pts, z, np.array([0.0, 1j]), pol, z, z, (H, W))
    with pytest.raises(ValueError, match=r"u must hold real numbers, got bool"):
        timestamp_images(pts, z, z, pol, [True, False], z, 0.0, (H, W))
    with pytest.raises(ValueError, match=r"tau_refs must hold real numbers, got complex128"):
        TimestampLoss((H, W), tau_refs=[0.0, 1.0 + 0.5j])
    with pytest.raises(ValueError, match=r"v must hold real numbers, got complex128"):
        warp(np.array(pts), np.array(z), np.zeros(2), np.zeros(2), np.array(z, complex), 0.0)
    # integer inputs are still numbers (the weights of 1 / -1 polarities, integer event coordinates)
    np.testing.assert_array_equal(splat([1, 2], [1, 1], (H, W), weight=[1, -1])[0, 1, 1:3], [1.0, -1.0])


# ---------------------------------------------------------------- timestamp images and loss values


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("tau_ref", [0.0, 0.4, 1.0])
def test_timestamp_images_match_naive(seed, tau_ref):
    x, y, tau, pol, u, v = _window(seed)
    s1, tmap = timestamp_images(x, y, tau, pol, u, v, tau_ref, (H, W), eps=1e-3)
    ns1, ntmap = naive.timestamp_images(x, y, tau, pol, u, v, tau_ref, H, W, eps=1e-3)
    assert s1.shape == tmap.shape == (2, H, W)
    np.testing.assert_allclose(s1, ns1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tmap, ntmap, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("integer", [False, True])
@pytest.mark.parametrize("normalize", [False, True, "soft"])
@pytest.mark.parametrize("tau_refs", [(0.0, 1.0), (0.0, 0.5, 1.0), (0.3,)])
def test_timestamp_loss_matches_naive(seed, integer, normalize, tau_refs):
    x, y, tau, pol, u, v = _window(seed, integer=integer)
    if integer:
        u, v = np.round(u), np.round(v)  # warped coordinates then often land on integers too
    for eps in (1e-9, 0.1):
        got = timestamp_loss(x, y, tau, pol, u, v, (H, W), tau_refs, eps=eps, normalize=normalize, grad=False)
        want = naive.timestamp_loss(x, y, tau, pol, u, v, H, W, tau_refs, eps=eps, normalize=normalize)
        assert got == pytest.approx(want, rel=1e-10, abs=1e-12)
        assert want > 0


def test_the_loss_object_defaults_are_the_papers_start_and_end_touched():
    """TimestampLoss(shape) is eq. 8's pair of references, start and end, normalised by the touched cells, as
    timestamp_loss's defaults (no caller in the package gave the object none: a changed default passed)."""
    fn = TimestampLoss((H, W))
    assert fn.tau_refs.tolist() == [0.0, 1.0] and fn.eps == 1e-9 and fn.normalize == "touched"
    x, y, tau, pol, u, v = _window(5)
    pol = np.asarray(pol, np.int64)
    assert fn(x, y, tau, pol, u, v, grad=False) == timestamp_loss(x, y, tau, pol, u, v, (H, W), grad=False)
    want = naive.timestamp_loss(x, y, tau, pol, u, v, H, W, (0.0, 1.0), eps=1e-9, normalize=True)
    assert fn(x, y, tau, pol, u, v, grad=False) == pytest.approx(want, rel=1e-10)


def test_timestamp_loss_per_reference_and_object_reuse():
    fn = TimestampLoss((H, W), tau_refs=(0.0, 0.5, 1.0), eps=1e-6, normalize=True)
    a = _window(0, n=10)
    b = _window(1, n=300)  # more events than the initial touched list holds per cell
    first = fn(*a, grad=False)
    np.testing.assert_allclose(fn.last_losses, naive.timestamp_loss_per_ref(*a, H, W, (0.0, 0.5, 1.0), 1e-6),
                               rtol=1e-10)
    loss_b, gu_b, gv_b = fn(*b)
    assert loss_b == pytest.approx(naive.timestamp_loss(*b, H, W, (0.0, 0.5, 1.0), 1e-6), rel=1e-10)
    # the workspace is left clean: the same call again, and a fresh object, give identical results
    assert fn(*a, grad=False) == first
    fresh = TimestampLoss((H, W), tau_refs=(0.0, 0.5, 1.0), eps=1e-6)(*b)
    assert fresh[0] == loss_b
    np.testing.assert_array_equal(fresh[1], gu_b)
    np.testing.assert_array_equal(fresh[2], gv_b)


def test_grad_flag():
    x, y, tau, pol, u, v = _window(3)
    loss, gu, gv = timestamp_loss(x, y, tau, pol, u, v, (H, W))
    assert timestamp_loss(x, y, tau, pol, u, v, (H, W), grad=False) == loss
    assert gu.shape == gv.shape == (x.size,) and gu.dtype == np.float64


def test_timestamp_loss_hand_computed():
    # two events on the same pixel, same polarity, zero flow: T = (0.2 + 0.6) / 2 at both references
    args = ([3.0, 3.0], [2.0, 2.0], [0.2, 0.6], [0, 0], [0.0, 0.0], [0.0, 0.0], (H, W))
    assert timestamp_loss(*args, eps=0.0, normalize=False, grad=False) == pytest.approx(2 * 0.4 ** 2)
    assert timestamp_loss(*args, eps=0.0, normalize=True, grad=False) == pytest.approx(2 * 0.4 ** 2)
    # eps enters the denominator: T = 0.8 / (2 + eps)
    assert timestamp_loss(*args, eps=0.5, normalize=False, grad=False) == pytest.approx(2 * (0.8 / 2.5) ** 2)
    # opposite polarities: separate images, two cells
    args = ([3.0, 3.0], [2.0, 2.0], [0.2, 0.6], [0, 1], [0.0, 0.0], [0.0, 0.0], (H, W))
    assert timestamp_loss(*args, eps=0.0, normalize=False, grad=False) == pytest.approx(2 * (0.04 + 0.36))
    assert timestamp_loss(*args, eps=0.0, normalize=True, grad=False) == pytest.approx(0.04 + 0.36)
    # one event half way between two pixels: T = tau on both, Z = 2
    args = ([3.5], [2.0], [0.3], [0], [0.0], [0.0], (H, W))
    assert timestamp_loss(*args, eps=0.0, normalize=False, grad=False) == pytest.approx(2 * 2 * 0.09)
    assert timestamp_loss(*args, eps=0.0, normalize=True, grad=False) == pytest.approx(2 * 0.09)
    # flow moves the event at tau = 0.5 by -u/2 at tau_ref 0 and +u/2 at tau_ref 1, out of the image at 1
    args = ([0.0], [2.0], [0.5], [0], [4.0], [0.0], (H, W))
    assert timestamp_loss(*args, tau_refs=(0.0,), eps=0.0, grad=False) == 0.0  # x' = -2: outside
    assert timestamp_loss(*args, tau_refs=(1.0,), eps=0.0, grad=False) == pytest.approx(0.25)  # x' = 2
    # no events: zero loss, empty gradient
    loss, gu, gv = timestamp_loss([], [], [], [], [], [], (H, W))
    assert loss == 0.0 and gu.size == 0 and gv.size == 0


def test_timestamp_loss_weight_outside_is_dropped():
    # x' = -0.5 at both references: half the weight on column 0, the other half dropped, not wrapped to W-1
    x, y, tau, pol = [-0.5, 4.0], [3.0, 5.0], [0.4, 0.9], [0, 1]
    shape = (H, W)
    for tr in (0.0, 1.0):
        s1, tmap = timestamp_images(x, y, tau, pol, [0.0, 0.0], [0.0, 0.0], tr, shape, eps=0.0)
        assert s1[0, 3, 0] == 0.5 and s1[0].sum() == 0.5 and s1[:, :, W - 1].sum() == 0.0
        assert tmap[0, 3, 0] == pytest.approx(0.4)
    loss = timestamp_loss(x, y, tau, pol, [0.0, 0.0], [0.0, 0.0], shape, eps=0.0, normalize=False, grad=False)
    assert loss == pytest.approx(2 * (0.4 ** 2 + 0.9 ** 2))
    normalized = timestamp_loss(x, y, tau, pol, [0.0, 0.0], [0.0, 0.0], shape, eps=0.0, grad=False)
    assert normalized == pytest.approx(2 * (0.4 ** 2 + 0.9 ** 2) / 2)  # Z = 2 cells per reference


def test_timestamp_images_refuse_a_shape_of_bools_or_texts():
    # (their own check took (True, 80) as a 1-row image and ("6", "8") as 6 x 8; now the sizes' one rule)
    x, y, tau, pol = [1.0], [1.0], [0.5], [0]
    for shape in ((True, W), ("6", "8"), (H, W, 3), (H + 0.5, W), None):
        with pytest.raises(ValueError, match=r"shape must be \(height, width\), two positive integers, got "):
            timestamp_images(x, y, tau, pol, [0.0], [0.0], 0.0, shape)
    s1, _ = timestamp_images(x, y, tau, pol, [0.0], [0.0], 0.0, (np.int64(H), float(W)))
    assert s1.shape == (2, H, W) and s1[0, 1, 1] == 1.0


def test_zero_flow_is_discontinuous_on_integer_coordinates():
    # the DESIGN note's trap: at zero flow each event lights one pixel; a tiny flow spills weight into empty
    # neighbours whose T jumps to the event's tau, so the loss jumps (the solver must not start there)
    x, y, tau, pol, _, _ = _window(5, n=60, integer=True, margin=0.0)
    zero = np.zeros(x.size)
    at_zero = timestamp_loss(x, y, tau, pol, zero, zero, (H, W), normalize=False, grad=False)
    nudged = timestamp_loss(x, y, tau, pol, zero + 1e-9, zero + 1e-9, (H, W), normalize=False, grad=False)
    assert nudged - at_zero > 0.1


def test_timestamp_loss_bad_input():
    x, y, tau, pol, u, v = _window(0, n=5)
    bad_u = u.copy()
    bad_u[2] = np.nan
    with pytest.raises(ValueError, match="u holds NaN/inf"):
        timestamp_loss(x, y, tau, pol, bad_u, v, (H, W))
    with pytest.raises(ValueError, match=r"polarity_channel"):
        timestamp_loss(x, y, tau, pol * 2 - 1, u, v, (H, W))  # -1/+1 instead of channels
    with pytest.raises(ValueError, match="tau has 4 entries, expected 5"):
        timestamp_loss(x, y, tau[:4], pol, u, v, (H, W))
    with pytest.raises(ValueError, match="image shape must be positive"):
        timestamp_loss(x, y, tau, pol, u, v, (0, W))
    # a fractional size was truncated (6.7 rows: a 6-row image) and a third entry ignored
    for shape in ((H + 0.7, W), (H, W, 3), (float("nan"), W), ("a", W), None):
        with pytest.raises(ValueError, match="image shape must be positive: two whole numbers"):
            timestamp_loss(x, y, tau, pol, u, v, shape)
    assert timestamp_loss(x, y, tau, pol, u, v, (float(H), np.int64(W)))[0] == timestamp_loss(x, y, tau, pol, u, v,
                                                                                              (H, W))[0]
    with pytest.raises(ValueError, match="at least one reference"):
        timestamp_loss(x, y, tau, pol, u, v, (H, W), tau_refs=())
    for eps in (-1.0, np.inf):
        with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
            timestamp_loss(x, y, tau, pol, u, v, (H, W), eps=eps)
    with pytest.raises(ValueError, match="tau_refs must be finite"):
        timestamp_loss(x, y, tau, pol, u, v, (H, W), tau_refs=(np.nan,))
    with pytest.raises(ValueError, match="integer channel indices"):
        timestamp_loss(x, y, tau, pol * 0.9, u, v, (H, W))  # silently truncated to 0 before
    # the reusable TimestampLoss checks what keeps its kernel in its buffers (a segfault before)
    fn = TimestampLoss((H, W))
    xs, ys, ts, us, vs = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, y, tau, u, v))
    with pytest.raises(ValueError, match="pol must hold channel indices 0 or 1, got"):
        fn(xs, ys, ts, np.asarray(pol, np.int64) + 5, us, vs)
    with pytest.raises(ValueError, match="one length"):
        fn(xs, ys[:-1], ts, np.asarray(pol, np.int64), us, vs)
    with pytest.raises(TypeError, match="pol must be int64"):
        fn(xs, ys, ts, np.asarray(pol, np.float64), us, vs)
    with pytest.raises(ValueError, match="out must be two"):
        fn(xs, ys, ts, np.asarray(pol, np.int64), us, vs, out=(np.empty(2), np.empty(2)))


# ---------------------------------------------------------------- gradients


def _assert_no_crossing(x, y, tau, u, v, tau_refs, h):
    """No event's warped coordinate crosses a pixel boundary when its u or v moves by +-h."""
    for tr in tau_refs:
        dt = tr - tau
        for base, flow in ((x, u), (y, v)):
            lo = np.floor(base + dt * (flow - h))
            hi = np.floor(base + dt * (flow + h))
            assert np.array_equal(lo, hi), "a finite-difference step crosses a pixel boundary"


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("normalize", [False, True, "soft"])
@pytest.mark.parametrize("tau_refs", [(0.0, 1.0), (0.0, 0.5, 1.0)])
@pytest.mark.parametrize("eps", [1e-9, 0.05])
def test_timestamp_loss_gradient_finite_differences(seed, normalize, tau_refs, eps):
    x, y, tau, pol, u, v = _window(seed, n=25)
    _assert_no_crossing(x, y, tau, u, v, tau_refs, FD_STEP)
    shape = (H, W)
    loss, gu, gv = timestamp_loss(x, y, tau, pol, u, v, shape, tau_refs, eps=eps, normalize=normalize)
    fn = TimestampLoss(shape, tau_refs, eps=eps, normalize=normalize)
    fd_u = np.empty(x.size)
    fd_v = np.empty(x.size)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = FD_STEP
        fd_u[i] = (fn(x, y, tau, pol, u + e, v, grad=False)
                   - fn(x, y, tau, pol, u - e, v, grad=False)) / (2 * FD_STEP)
        fd_v[i] = (fn(x, y, tau, pol, u, v + e, grad=False)
                   - fn(x, y, tau, pol, u, v - e, grad=False)) / (2 * FD_STEP)
    np.testing.assert_allclose(gu, fd_u, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(gv, fd_v, rtol=1e-5, atol=1e-7)
    assert np.abs(gu).max() > 1e-3 and np.abs(gv).max() > 1e-3  # the check is not vacuous


def test_gradient_one_sided_at_integer_coordinates():
    # event A at an integer pixel moves right (tau_ref = 1 > tau): its neighbour's cell is already lit by
    # event B, so the right-hand derivative exists; the kernel uses the derivative of A's own cell
    x = np.array([3.0, 4.0, 6.0])
    y = np.array([2.0, 2.0, 5.0])
    tau = np.array([0.2, 0.7, 0.4])
    pol = np.array([0, 0, 1])
    u = np.zeros(3)
    v = np.zeros(3)
    fn = TimestampLoss((H, W), tau_refs=(1.0,), eps=1e-9, normalize=False)
    _, gu, _ = fn(x, y, tau, pol, u, v)
    h = 1e-7
    e = np.array([h, 0.0, 0.0])
    right = (fn(x, y, tau, pol, u + e, v, grad=False) - fn(x, y, tau, pol, u, v, grad=False)) / h
    assert gu[0] == pytest.approx(right, rel=1e-5)
    assert abs(gu[0]) > 0.1
    # hand value: B's cell gets weight a = 0.8 du of A: T_B = (0.7 + 0.2 a) / (1 + a), so
    # dL/du = 2 T_B (dT_B/da) 0.8 = 2 * 0.7 * (0.2 - 0.7) * 0.8
    assert gu[0] == pytest.approx(2 * 0.7 * (0.2 - 0.7) * 0.8, rel=1e-6)


# ---------------------------------------------------------------- properties (hypothesis)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), normalize=st.sampled_from([False, True, "soft"]), n=st.integers(1, 60))
def test_event_order_does_not_matter(seed, normalize, n):
    x, y, tau, pol, u, v = _window(seed, n=n)
    perm = np.random.default_rng(seed + 1).permutation(n)
    refs = (0.0, 0.5, 1.0)
    loss, gu, gv = timestamp_loss(x, y, tau, pol, u, v, (H, W), refs, normalize=normalize)
    loss_p, gu_p, gv_p = timestamp_loss(x[perm], y[perm], tau[perm], pol[perm], u[perm], v[perm], (H, W),
                                        refs, normalize=normalize)
    assert loss_p == pytest.approx(loss, rel=1e-12, abs=1e-14)
    np.testing.assert_allclose(gu_p, gu[perm], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gv_p, gv[perm], rtol=1e-9, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dx=st.integers(-4, 4), dy=st.integers(-4, 4), normalize=st.booleans())
def test_integer_shift_does_not_change_the_loss(seed, dx, dy, normalize):
    # events well inside a 20 x 24 image (margin 7 > |shift| + |flow| + 1): nothing leaves it
    rng = np.random.default_rng(seed)
    n, h, w = 40, 20, 24
    x = rng.uniform(7, w - 8, n)
    y = rng.uniform(7, h - 8, n)
    tau = rng.uniform(0, 1, n)
    pol = rng.integers(0, 2, n)
    u = rng.uniform(-2, 2, n)
    v = rng.uniform(-2, 2, n)
    refs = (0.0, 1.0)
    loss, gu, gv = timestamp_loss(x, y, tau, pol, u, v, (h, w), refs, normalize=normalize)
    loss_s, gu_s, gv_s = timestamp_loss(x + dx, y + dy, tau, pol, u, v, (h, w), refs, normalize=normalize)
    assert loss_s == pytest.approx(loss, rel=1e-9)
    np.testing.assert_allclose(gu_s, gu, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(gv_s, gv, rtol=1e-6, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), u=st.floats(-4, 4), v=st.floats(-4, 4),
       angle=st.floats(0, 2 * np.pi), size=st.floats(2.0, 4.0), normalize=st.booleans())
def test_true_flow_beats_perturbed_flow(seed, u, v, angle, size, normalize):
    shape = (32, 32)
    x, y, tau, pol = naive.synthetic_constant_flow(seed, u, v, shape)
    ones = np.ones(x.size)

    def loss(fu, fv):
        return timestamp_loss(x, y, tau, pol, fu * ones, fv * ones, shape, (0.0, 1.0), normalize=normalize,
                              grad=False)

    true = loss(u, v)
    wrong = loss(u + size * np.cos(angle), v + size * np.sin(angle))
    assert true < wrong


def test_linear_field_equals_flow_then_chain_rule():
    rng = np.random.default_rng(11)
    n, shape, k = 2000, (40, 50), 7
    x, y = rng.uniform(-2, 52, n), rng.uniform(-2, 42, n)
    tau = np.sort(rng.random(n))
    pol = rng.integers(0, 2, n).astype(np.int64)
    theta = rng.normal(0, 2, k)
    iu = rng.integers(0, k, (n, 3)).astype(np.int64)
    iv = rng.integers(0, k, (n, 2)).astype(np.int64)
    wu, wv = rng.random((n, 3)), rng.normal(size=(n, 2))
    u = (wu * theta[iu]).sum(axis=1)
    v = (wv * theta[iv]).sum(axis=1)
    loss = TimestampLoss(shape, (0.0, 0.5, 1.0), eps=0.05, normalize=True)
    value, gu, gv = loss(x, y, tau, pol, u, v)
    expected = np.zeros(k)
    np.add.at(expected, iu, wu * gu[:, None])
    np.add.at(expected, iv, wv * gv[:, None])
    fused, grad = loss.linear_field(x, y, tau, pol, iu, wu, iv, wv, theta)
    assert fused == pytest.approx(value, rel=1e-12)
    np.testing.assert_allclose(grad, expected, rtol=1e-10, atol=1e-14)
    assert grad.shape == (k,) and np.any(grad != 0)

    # one row of indices shared by every event (a global model): the same loss and gradient as the rows
    # written out, also with a v offset
    row_u, row_v = np.array([[4, 0, 2]]), np.array([[1, 3]])
    full_u, full_v = np.repeat(row_u, n, axis=0), np.repeat(row_v, n, axis=0)
    for off in (0, 2):
        a = loss.linear_field(x, y, tau, pol, full_u, wu, full_v, wv, theta, v_offset=off)
        b = loss.linear_field(x, y, tau, pol, row_u, wu, row_v, wv, theta, v_offset=off)
        assert b[0] == pytest.approx(a[0], rel=1e-12)
        np.testing.assert_allclose(b[1], a[1], rtol=1e-10, atol=1e-14)
        assert np.count_nonzero(b[1]) == 5

    # the value alone: bit for bit the value of the call with the gradient, for both index layouts and
    # every normalisation (the soft count's gradient terms must not leak into the value)
    for mode in ("none", "touched", "soft"):
        other = TimestampLoss(shape, (0.0, 0.5, 1.0), eps=0.05, normalize=mode)
        for a_u, a_v in ((iu, iv), (row_u, row_v)):
            with_grad = other.linear_field(x, y, tau, pol, a_u, wu, a_v, wv, theta)[0]
            alone = other.linear_field(x, y, tau, pol, a_u, wu, a_v, wv, theta, grad=False)
            assert isinstance(alone, float) and alone == with_grad


def test_linear_field_of_a_patch_grid_equals_the_general_path():
    """A patch grid passes one (idx, wts) of four columns for u and v with v_offset = the number of patches: the
    kernel unrolls that case (its own flow and chain rule). It gives the general loops' loss and gradient (copies
    of the same arrays take those), the v half of the gradient included."""
    rng = np.random.default_rng(12)
    n, shape, patches = 1500, (40, 50), 6
    x, y = rng.uniform(-2, 52, n), rng.uniform(-2, 42, n)
    tau = np.sort(rng.random(n))
    pol = rng.integers(0, 2, n).astype(np.int64)
    idx = rng.integers(0, patches, (n, 4)).astype(np.int64)
    wts = rng.random((n, 4))
    wts /= wts.sum(axis=1, keepdims=True)
    theta = rng.normal(0, 2, 2 * patches)
    loss = TimestampLoss(shape, (0.0, 0.5, 1.0), eps=0.05, normalize=True)
    shared = loss.linear_field(x, y, tau, pol, idx, wts, idx, wts, theta, v_offset=patches)
    general = loss.linear_field(x, y, tau, pol, idx, wts, idx.copy(), wts.copy(), theta, v_offset=patches)
    assert shared[0] == pytest.approx(general[0], rel=1e-12)
    np.testing.assert_allclose(shared[1], general[1], rtol=1e-10, atol=1e-14)
    assert np.count_nonzero(shared[1][:patches]) == patches and np.count_nonzero(shared[1][patches:]) == patches


def test_linear_field_refuses_what_would_take_its_kernel_out_of_its_buffers():
    """Lengths, channels, index shapes and the indices' range are checked before the unchecked kernel runs
    (a channel of 10**7 wrote far outside the workspace: a segfault)."""
    rng = np.random.default_rng(3)
    n, k = 300, 4
    x, y, tau = rng.uniform(0, 7, n), rng.uniform(0, 5, n), np.sort(rng.random(n))
    pol = rng.integers(0, 2, n).astype(np.int64)
    idx, w, theta = rng.integers(0, k, (n, 2)).astype(np.int64), rng.random((n, 2)), np.zeros(k)
    loss = TimestampLoss((6, 8))
    ok = loss.linear_field(x, y, tau, pol, idx, w, idx, w, theta)[0]
    bad_pol = np.full(n, 10**7, np.int64)
    for args, message in (
            ((x, y, tau, bad_pol, idx, w, idx, w, theta), "pol must hold channel indices 0 or 1"),
            ((x, y[:10], tau, pol, idx, w, idx, w, theta), "1-D arrays of one length"),
            ((x, y, tau, pol, idx + k, w, idx, w, theta), r"iu must index theta's 4 entries, got \[4, 7\]"),
            ((x, y, tau, pol, idx, w, idx - 1, w, theta), r"iv \+ v_offset must index theta's 4 entries"),
            ((x, y, tau, pol, idx, w[:3], idx, w, theta), r"wu \(N, Ku\) with N = 300"),
            ((x, y, tau, pol, idx.astype(np.int32), w, idx, w, theta), "iu must be int64")):
        with pytest.raises((ValueError, TypeError), match=message):
            loss.linear_field(*args)
    # one row of indices for u and one per event for v (or the reverse): the kernel read the one row's array
    # by every event's row, far past its end (a segfault)
    for iu, iv in ((idx[:1], idx), (idx, idx[:1])):
        with pytest.raises(ValueError, match=r"iu and iv must both have one row per event or both one row"):
            loss.linear_field(x, y, tau, pol, iu, w, iv, w, theta)
    with pytest.raises(ValueError, match=r"iv \+ v_offset must index theta's 4 entries, got \[2, 5\]"):
        loss.linear_field(x, y, tau, pol, idx, w, idx, w, theta, v_offset=2)
    # the checks leave a good call as it was
    assert loss.linear_field(x, y, tau, pol, idx, w, idx, w, theta)[0] == ok
    # an out= of another dtype would be written as float64 bits into integers: refused
    with pytest.raises(ValueError, match="writable, contiguous float64"):
        loss(x, y, tau, pol, np.zeros(n), np.zeros(n), out=(np.zeros(n, np.int64), np.zeros(n, np.int64)))


def test_the_loss_object_refuses_arrays_its_kernel_cannot_type():
    """TimestampLoss's own call checked the lengths of y .. v against x but not x itself: a 2-D x, a complex
    array or a list reached numba and failed there (a TypingError, an AttributeError)."""
    rng = np.random.default_rng(5)
    n = 20
    x, y, tau = rng.uniform(0, 7, n), rng.uniform(0, 5, n), np.sort(rng.random(n))
    pol, zero = rng.integers(0, 2, n).astype(np.int64), np.zeros(n)
    loss = TimestampLoss((6, 8))
    ok = loss(x, y, tau, pol, zero, zero, grad=False)
    for bad_x in (np.stack([x, x], axis=1), list(x)):
        with pytest.raises(ValueError, match="x must be a 1-D numpy array"):
            loss(bad_x, y, tau, pol, zero, zero, grad=False)
        with pytest.raises(ValueError, match="x must be a 1-D numpy array"):
            loss.zero_flow(bad_x, y, tau, pol)
    with pytest.raises(ValueError, match="1-D arrays of one length"):
        loss(x, list(y), tau, pol, zero, zero)
    for args in ((x.astype(complex), y, tau, pol, zero, zero), (x, y, tau, pol, zero, zero.astype(object)),
                 (x.astype(">f8"), y, tau, pol, zero, zero), (x, y, tau.astype(np.float16), pol, zero, zero)):
        with pytest.raises(TypeError, match="x, y, tau, u, v must be real numbers"):
            loss(*args)
    assert loss(x, y, tau, pol, zero, zero, grad=False) == ok


@pytest.mark.parametrize("normalize", ["none", "touched", "soft"])
@pytest.mark.parametrize("refs", [(0.0, 1.0), (0.0, 0.5, 1.0), (0.3,)])
def test_zero_flow_is_the_call_at_zero_flow_bit_for_bit(normalize, refs):
    rng = np.random.default_rng(7)
    n = 3000
    x = rng.uniform(-2.0, 41.0, n)  # some events on and beyond the border
    y = rng.uniform(-2.0, 31.0, n)
    x[:500] = np.round(x[:500])  # integer coordinates too (touching fewer cells)
    tau = rng.random(n)
    pol = rng.integers(0, 2, n)
    a = TimestampLoss((30, 40), refs, 0.05, normalize)
    b = TimestampLoss((30, 40), refs, 0.05, normalize)
    zero = np.zeros(n)
    expected = a(x, y, tau, pol, zero, zero, grad=False)
    assert b.zero_flow(x, y, tau, pol) == expected
    np.testing.assert_array_equal(b.last_losses, a.last_losses)
    np.testing.assert_array_equal(b.last_counts, a.last_counts)
    assert not b._s1.any() and not b._st.any()  # the workspace is left zeroed
    moved = b(x, y, tau, pol, zero + 0.7, zero - 0.2, grad=False)
    assert moved == a(x, y, tau, pol, zero + 0.7, zero - 0.2, grad=False)


@pytest.mark.parametrize("normalize", ["none", "touched", "soft"])
@pytest.mark.parametrize("eps", [0.0, 1e-9])
def test_a_corner_weight_that_underflows_is_no_touched_cell(normalize, eps):
    """Two events 1e-200 px from pixel (0, 0): their far corner's weight fx fy underflows to 0, which the
    straight-line splat's touched list counted as a touched cell, and listed again for the second event: the
    touched count was 9, not 7, and with eps = 0 that cell's T was 0 / 0, a NaN loss (and NaN patch scores).
    The loss must agree with the S1 and T of timestamp_images (the bounds-checked loop, which skips zero
    weights)."""
    from cmax.patch_scores import patch_scores
    x = np.array([1e-200, 1e-200, 3.3, 2.0])
    y = np.array([1e-200, 1e-200, 2.2, 4.0])
    tau = np.array([0.2, 0.4, 0.5, 0.7])
    pol = np.array([0, 0, 0, 1])
    zero = np.zeros(4)
    loss = TimestampLoss((H, W), (0.0, 1.0), eps, normalize)
    value = loss(x, y, tau, pol, zero, zero, grad=False)
    s1, t_img = timestamp_images(x, y, tau, pol, zero, zero, 0.0, (H, W), eps)
    cells = int((s1 > 0).sum())
    assert cells == 8 and list(loss.last_counts) == [cells, cells]
    weights = s1[s1 > 0]
    z = {"none": 1.0, "touched": cells, "soft": (weights / (weights + eps)).sum()}[normalize]
    assert np.isfinite(value) and value == pytest.approx(2 * (t_img ** 2).sum() / z, rel=1e-12)
    scores = patch_scores(x, y, tau, pol, zero[None], zero[None], np.zeros(4, np.int64), 1, (H, W), eps)
    assert scores[0, 0] == pytest.approx((timestamp_images(x, y, tau, pol, zero, zero, 0.5, (H, W), eps)[1] ** 2)
                                         .sum(), rel=1e-12)


def test_splat_names_a_missing_shape():
    """splat(xw, yw, None) was Python's bare "cannot unpack non-iterable NoneType object" (timestamp_images says
    what is wrong)."""
    with pytest.raises(ValueError, match=r"^shape must be \(height, width\), two positive integers, got None"):
        splat([1.0], [1.0], None)


def test_eps_must_be_one_real_number():
    """A string eps was a bare comparison / isfinite TypeError naming nothing, and True was taken as an eps of 1."""
    x, y, tau, pol, u, v = _window(4)
    for bad in ("0.1", True, None, np.array([0.1, 0.2])):
        with pytest.raises(TypeError, match="^eps must be a real number"):
            TimestampLoss((H, W), eps=bad)
        with pytest.raises(TypeError, match="^eps must be a real number"):
            timestamp_loss(x, y, tau, pol, u, v, (H, W), eps=bad)
        with pytest.raises(TypeError, match="^eps must be a real number"):
            timestamp_images(x, y, tau, pol, u, v, 0.5, (H, W), eps=bad)
    assert TimestampLoss((H, W), eps=np.float32(0.5)).eps == 0.5


def test_out_must_not_share_memory_with_the_inputs_or_itself():
    """The kernel zeroes the gradient before it warps the events: out=(u, v) computed the loss of a flow zeroed
    part-way through (silently another loss), and out=(g, g) returned dL/du + dL/dv as both."""
    x, y, tau, pol, u, v = _window(1)
    loss = TimestampLoss((H, W))
    value, gu, gv = loss(x, y, tau, pol, u, v)
    buf = np.empty(2 * u.size)
    for case in ("flow", "one array", "overlapping halves", "x"):
        uu, vv = u.copy(), v.copy()  # (the flow as out is overwritten unless refused)
        out = {"flow": (uu, vv), "one array": (gu.copy(),) * 2, "overlapping halves": (buf[:u.size],
               buf[u.size - 1:-1]), "x": (np.empty_like(u), x)}[case]
        with pytest.raises(ValueError, match="^out must be two arrays of their own"):
            loss(x, y, tau, pol, uu, vv, out=out)
    a, b = buf[:u.size], buf[u.size:]  # two halves of one buffer: their own memory
    got = loss(x, y, tau, pol, u, v, out=(a, b))
    assert got[0] == value and got[1] is a and got[2] is b
    np.testing.assert_array_equal(a, gu)
    np.testing.assert_array_equal(b, gv)


def test_warp_reference_time_must_be_one_real_number():
    """float(tau_ref) read the string "0.0" as a time and True as 1 (the IWE objectives reach warp with theirs)."""
    one = [1.0]
    for bad in ("0.0", True, None, [0.0]):
        with pytest.raises(TypeError, match="^tau_ref must be a real number"):
            warp(one, one, [0.5], one, one, bad)
    assert warp(one, one, [0.5], one, one, np.float32(1.0))[0][0] == 1.5


def test_times_in_seconds_or_microseconds_as_tau_are_refused():
    """tau is the window's normalised time. Absolute seconds given as tau (an Events' t) warped every event off the
    image: a loss of exactly 0 and a zero gradient, a perfect score; relative microseconds moved them by a million
    times the flow. timestamp_loss, timestamp_images and the IWE objectives refuse a tau more than one window's
    length outside [0, 1], naming it; the slack keeps a boundary event, and a longer span, as they were."""
    from cmax import objectives

    rng = np.random.default_rng(3)
    n = 200
    x, y = rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)
    t = 1.5e9 + np.sort(rng.uniform(0.0, 0.03, n))
    pol, u, v = rng.integers(0, 2, n), np.full(n, 2.0), np.zeros(n)
    calls = {
        "timestamp_loss": lambda tau: timestamp_loss(x, y, tau, pol, u, v, (H, W)),
        "timestamp_images": lambda tau: timestamp_images(x, y, tau, pol, u, v, 0.0, (H, W)),
        "iwe": lambda tau: objectives.iwe(x, y, tau, u, v, 0.5, (H, W)),
        "iwe_variance_loss": lambda tau: objectives.iwe_variance_loss(x, y, tau, u, v, (H, W)),
        "iwe_gradient_magnitude_loss": lambda tau: objectives.iwe_gradient_magnitude_loss(x, y, tau, u, v, (H, W)),
        "iwe_contrast": lambda tau: objectives.iwe_contrast(x, y, tau, u, v, (H, W)),
    }
    for call in calls.values():
        for tau in (t, (t - t[0]) * 1e6, -(t - t[0]) * 1e3):
            with pytest.raises(ValueError, match=r"^tau holds values in \[.*\]: it is the window's normalised time "
                                                 r"\(t - t0\) / \(t1 - t0\), in \[0, 1\]"):
                call(tau)
        # a normalised time, and one a window's length either side of [0, 1], are taken
        call((t - t[0]) / 0.03)
        call(np.linspace(-1.0, 2.0, n))
        # and half a window beyond that slack, either side, is refused (the bound, not only far-off clocks)
        for tau in (np.linspace(-1.5, 1.0, n), np.linspace(0.0, 2.5, n)):
            with pytest.raises(ValueError, match=r"^tau holds values in \["):
                call(tau)
    assert timestamp_loss(x, y, np.linspace(-0.05, 1.05, n), pol, u, v, (H, W))[0] > 0
