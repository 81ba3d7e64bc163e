"""learned.stereo_loss: census vs cmax.census and the naive loops, disparity warping, count images,
consistency by hand, gradcheck of each term (float64, small sizes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmax.census import census_transform, soft_census_transform
from learned.losses import charbonnier_smoothness_torch
from learned.stereo_loss import (
    census_transform_torch,
    event_count_image,
    lr_consistency_loss,
    soft_census_transform_torch,
    stereo_census_loss,
    warp_by_disparity,
)
from tests import naive


def _t(a):
    return torch.tensor(np.asarray(a, dtype=np.float64))


@pytest.mark.parametrize("window", [3, 5, 7])
def test_census_equals_cmax_and_naive(window):
    rng = np.random.default_rng(window)
    counts = rng.integers(0, 3, size=(9, 11)).astype(float)  # integer counts: many ties (sign 0)
    img = _t(counts)[None, None]
    hard = census_transform_torch(img, window)[0].numpy()
    np.testing.assert_array_equal(hard, census_transform(counts, window))
    np.testing.assert_array_equal(hard, naive.census(counts, window))
    smooth = rng.normal(size=(9, 11))
    soft = soft_census_transform_torch(_t(smooth)[None, None], window, 0.3)[0].numpy()
    np.testing.assert_allclose(soft, soft_census_transform(smooth, window, 0.3), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(soft, naive.soft_census(smooth, window, 0.3), rtol=1e-13, atol=1e-15)


def test_soft_census_gradient_equals_cmax_vjp():
    from cmax.census import soft_census_vjp

    rng = np.random.default_rng(1)
    img = rng.normal(size=(6, 7))
    g = rng.normal(size=(24, 6, 7))
    t = _t(img)[None, None].requires_grad_()
    (soft_census_transform_torch(t, 5, 0.2)[0] * _t(g)).sum().backward()
    np.testing.assert_allclose(t.grad[0, 0].numpy(), soft_census_vjp(img, g, 5, 0.2), rtol=1e-10, atol=1e-12)


def test_census_bad_window():
    with pytest.raises(ValueError, match="odd integer >= 3"):
        census_transform_torch(torch.zeros(1, 1, 4, 4), 4)
    # (5.0 passed int()'s test and was range()'s TypeError, NaN int()'s ValueError, True was refused by luck)
    for bad in (5.0, float("nan"), True, "5", None):
        with pytest.raises(ValueError, match=f"census window must be an odd integer >= 3, got {bad!r}"):
            soft_census_transform_torch(torch.zeros(1, 1, 4, 4), bad)
    # (10**5 + 1 built 10**10 offsets: a hang) as cmax.census's bound
    for bad in (53, 10**5 + 1):
        with pytest.raises(ValueError, match=rf"census window must be at most 51 \(cmax.census.MAX_WINDOW: 2600 "
                                             rf"channels\), got {bad}"):
            census_transform_torch(torch.zeros(1, 1, 4, 4), bad)
    assert census_transform_torch(torch.zeros(1, 1, 4, 4), np.int64(3)).shape == (1, 8, 4, 4)


def test_warping_right_by_known_disparity_recovers_left():
    rng = np.random.default_rng(2)
    h, w = 6, 20
    left = rng.normal(size=(h, w))
    d = np.repeat(rng.integers(0, 4, size=(h, 1)), w, 1).astype(float)  # integer disparities per row ...
    d[1, 12:] = 5.0  # ... and a depth step (an occlusion: right pixels written twice are left out below)
    right = np.zeros((h, w))
    xs = np.arange(w)
    for y in range(h):
        for x in xs:
            if x - d[y, x] >= 0:
                right[y, int(x - d[y, x])] = left[y, x]  # the left pixel x is seen at x - d on the right
    got, valid = warp_by_disparity(_t(right)[None, None], _t(d)[None, None], -1.0)
    ok = valid[0, 0].numpy() > 0
    # wherever the right pixel was written by this left pixel alone
    written = np.zeros((h, w), dtype=int)
    for y in range(h):
        for x in xs:
            if x - d[y, x] >= 0:
                written[y, int(x - d[y, x])] += 1
    unique = np.array([[ok[y, x] and written[y, int(x - d[y, x])] == 1 for x in xs] for y in range(h)])
    assert unique.sum() > 0.7 * h * w
    np.testing.assert_allclose(got[0, 0].numpy()[unique], left[unique], atol=1e-14)
    assert not ok[:, 0][d[:, 0] > 0].any()  # samples left of the image are masked


def test_fractional_disparity_on_a_linear_image_both_directions():
    h, w = 3, 16
    xs = np.arange(w, dtype=float)
    g = lambda x: 0.5 + 0.25 * x  # noqa: E731 - linear along x: linear interpolation is exact
    d = 2.6
    left, right = np.tile(g(xs), (h, 1)), np.tile(g(xs + d), (h, 1))  # right(x) = left(x + d)
    disp = torch.full((1, 1, h, w), d, dtype=torch.float64)
    on_left, vl = warp_by_disparity(_t(right)[None, None], disp, -1.0)
    on_right, vr = warp_by_disparity(_t(left)[None, None], disp, 1.0)
    ml, mr = vl[0, 0].numpy() > 0, vr[0, 0].numpy() > 0
    np.testing.assert_allclose(on_left[0, 0].numpy()[ml], left[ml], atol=1e-13)
    np.testing.assert_allclose(on_right[0, 0].numpy()[mr], right[mr], atol=1e-13)
    assert ml.sum() == h * (w - 3) and mr.sum() == h * (w - 3)
    # a principal-point offset is a further shift
    shifted, _ = warp_by_disparity(_t(right)[None, None], disp, -1.0, offset_px=1.0)
    np.testing.assert_allclose(shifted[0, 0, :, 5].numpy(), g(5 - d + 1 + d), atol=1e-13)


def test_count_image_equals_naive_splat_and_gradcheck():
    rng = np.random.default_rng(3)
    x = rng.uniform(-1.5, 9.5, 40)
    y = rng.uniform(-1.5, 6.5, 40)
    img = event_count_image(_t(x), _t(y), [0, 25, 40], 6, 9)
    assert img.shape == (2, 1, 6, 9)
    np.testing.assert_allclose(img[0, 0].numpy(), naive.splat(x[:25], y[:25], 6, 9)[0], atol=1e-12)
    np.testing.assert_allclose(img[1, 0].numpy(), naive.splat(x[25:], y[25:], 6, 9)[0], atol=1e-12)
    xt, yt = _t(x[:8]).requires_grad_(), _t(y[:8]).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: event_count_image(a, b, [0, 8], 6, 9), (xt, yt))
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):  # (was truncated to 25)
        event_count_image(_t(x), _t(y), [0, 25.5, 40], 6, 9)
    for h in (6.5, 0):  # (6.5 was taken as 6, 0 was a raw IndexError)
        with pytest.raises(ValueError, match="image size must be positive whole numbers"):
            event_count_image(_t(x), _t(y), [0, 25, 40], h, 9)
    img, disp = torch.zeros(2, 1, 3, 4), torch.zeros(2, 1, 3, 4)
    with pytest.raises(ValueError, match=r"offset_px must be a number or one per sample \(2,\), got 3 values"):
        warp_by_disparity(img, disp, -1.0, torch.zeros(3))  # (a raw broadcasting error before)
    assert torch.equal(warp_by_disparity(img, disp, -1.0, torch.zeros(2))[0], img)


def _naive_consistency(dl, dr, cx_offset_px=0.0):
    """Both directions of the left-right check written out: the left pixel x reads the right disparity at
    x - d_L(x) - c, the right pixel x the left one at x + d_R(x) + c (c = cx_left - cx_right)."""
    h, w = dl.shape
    total = 0.0
    for a, b, s in ((dl, dr, -1.0), (dr, dl, 1.0)):
        vals = []
        for y in range(h):
            for x in range(w):
                xq = x + s * (a[y, x] + cx_offset_px)
                if 0 <= xq <= w - 1:
                    x0 = min(int(np.floor(xq)), w - 2)
                    f = xq - x0
                    vals.append(abs(a[y, x] - ((1 - f) * b[y, x0] + f * b[y, x0 + 1])))
        total += np.mean(vals)
    return total


def test_consistency_by_hand():
    rng = np.random.default_rng(4)
    dl, dr = rng.uniform(0.2, 3.0, size=(2, 5, 12))
    got = lr_consistency_loss(_t(dl)[None, None], _t(dr)[None, None])
    assert got.item() == pytest.approx(_naive_consistency(dl, dr), rel=1e-12)
    const = torch.full((1, 1, 5, 12), 2.0, dtype=torch.float64)
    assert lr_consistency_loss(const, const).item() == pytest.approx(0.0, abs=1e-14)
    # with principal points that differ, both directions shift by c = cx_left - cx_right (mutant: the right
    # direction shifted by -c, which the c = 0 case above cannot see)
    for c in (1.5, -0.75):
        got = lr_consistency_loss(_t(dl)[None, None], _t(dr)[None, None], c)
        assert got.item() == pytest.approx(_naive_consistency(dl, dr, c), rel=1e-12), c


def test_stereo_census_loss_principal_point_offset_is_a_further_shift_both_ways():
    # right_on_left(x) = right(x - d - c) and left_on_right(x) = left(x + d + c): with constant disparities,
    # (d, c) is the same loss as (d + c, 0) in both directions (mutant: the left warp shifted by +c)
    rng = np.random.default_rng(8)
    cl, cr = _t(rng.normal(size=(2, 2, 1, 6, 14)))
    for d, c in ((1.25, 0.5), (2.0, -0.75)):
        disp = torch.full((2, 1, 6, 14), d, dtype=torch.float64)
        shifted = torch.full((2, 1, 6, 14), d + c, dtype=torch.float64)
        got = stereo_census_loss(cl, cr, disp, disp, 1e-3, c)
        want = stereo_census_loss(cl, cr, shifted, shifted, 1e-3, 0.0)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
        per_sample = stereo_census_loss(cl, cr, disp, disp, 1e-3, torch.tensor([c, 0.0], dtype=torch.float64))
        torch.testing.assert_close(per_sample[0], want[0], rtol=1e-12, atol=0)


def test_stereo_census_loss_is_the_mean_over_channels_and_valid_pixels_by_hand():
    # left census 0, right census 1 in every one of 3 channels: each direction's mean of rho is sqrt(1 + eps^2)
    # whatever the disparity (mutant: the sum over channels divided by the pixels alone, 3 times that)
    h, w, c, eps = 4, 9, 3, 1e-3
    cl, cr = torch.zeros(1, c, h, w, dtype=torch.float64), torch.ones(1, c, h, w, dtype=torch.float64)
    for d in (0.0, 2.5):
        disp = torch.full((1, 1, h, w), d, dtype=torch.float64)
        got = stereo_census_loss(cl, cr, disp, disp, eps).item()
        assert got == pytest.approx(2 * np.sqrt(1 + eps**2), rel=1e-12), d


def test_stereo_census_loss_is_lowest_at_the_true_disparity():
    rng = np.random.default_rng(5)
    h, w, d = 10, 40, 3
    scene = rng.poisson(0.7, size=(h, w + d)).astype(float)
    left, right = scene[:, :w], scene[:, d:w + d]  # right(x) = left(x + d)
    cl = soft_census_transform_torch(_t(left)[None, None], 5, 0.1)
    cr = soft_census_transform_torch(_t(right)[None, None], 5, 0.1)
    losses = {k: stereo_census_loss(cl, cr, torch.full((1, 1, h, w), float(k), dtype=torch.float64),
                                    torch.full((1, 1, h, w), float(k), dtype=torch.float64)).item()
              for k in range(7)}
    assert min(losses, key=losses.get) == d
    assert losses[d] < 0.5 * losses[0]


def test_gradcheck_each_term():
    rng = np.random.default_rng(6)
    h, w = 4, 7
    cl = _t(rng.normal(size=(2, 3, h, w))).requires_grad_()
    cr = _t(rng.normal(size=(2, 3, h, w))).requires_grad_()
    # disparities away from integers and from the borders' clamp (the loss is smooth there)
    dl = _t(rng.uniform(0.1, 0.9, size=(2, 1, h, w)) + 1.0).requires_grad_()
    dr = _t(rng.uniform(0.1, 0.9, size=(2, 1, h, w)) + 1.0).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, c, d: stereo_census_loss(a, b, c, d, 1e-2), (cl, cr, dl, dr))
    assert torch.autograd.gradcheck(lambda c, d: lr_consistency_loss(c, d), (dl, dr))
    assert torch.autograd.gradcheck(lambda c: charbonnier_smoothness_torch(c, 1e-2, True), (dl,))
    img = _t(rng.normal(size=(1, 1, h, w))).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: soft_census_transform_torch(a, 3, 0.5), (img,))


def test_soft_census_beta_and_charbonnier_eps_must_be_finite_positive_numbers():
    """beta = True was taken as 1 and inf gave a census of zeros (the stereo term a constant, silently); eps = 0
    gave a NaN gradient wherever the two census values agree (two empty regions), NaN a NaN loss."""
    img = torch.zeros(1, 1, 6, 6)
    for bad in (True, float("inf"), float("nan"), 0.0, -0.1):
        with pytest.raises(ValueError, match=f"beta must be a finite number > 0, got {bad!r}"):
            soft_census_transform_torch(img, 3, bad)
    c = soft_census_transform_torch(img, 3, np.float64(0.1))
    d = torch.ones(1, 1, 6, 6)
    for bad in (0.0, float("nan"), float("inf"), True, -1e-3):
        with pytest.raises(ValueError, match=f"eps must be a finite number > 0, got {bad!r}"):
            stereo_census_loss(c, c, d, d, bad)
    disp = torch.ones(1, 1, 6, 6, dtype=torch.float64, requires_grad=True)
    cd = c.double()
    stereo_census_loss(cd, cd, disp, disp, 1e-3).sum().backward()
    assert bool(torch.isfinite(disp.grad).all())
