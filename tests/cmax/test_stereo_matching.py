"""Dense disparity by windowed NCC (cmax.stereo_matching) against the naive reference and known shifts."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, maximum_filter

from cmax.loss_kernels import splat
from cmax.stereo_matching import _best, _shift_max, fill_background, fill_nearest, match_disparity, ncc_cost_volume
from tests import naive


def test_cost_volume_matches_naive():
    rng = np.random.default_rng(0)
    a = rng.random((2, 11, 17))
    b = rng.random((2, 11, 17))
    b[:, :, :4] = 0.0  # a textureless block: no variance there for small shifts
    a[1, 5:, :] = 0.0
    np.testing.assert_allclose(ncc_cost_volume(a, b, 6, 2), naive.ncc_cost_volume(a, b, 6, 2), atol=1e-9)
    # a single-channel (H, W) pair is one channel
    np.testing.assert_allclose(ncc_cost_volume(a[0], b[0], 3, 1), naive.ncc_cost_volume(a[:1], b[:1], 3, 1),
                               atol=1e-9)
    # rectangular windows: (row radius, column radius)
    for radius in ((1, 3), (3, 1)):
        np.testing.assert_allclose(ncc_cost_volume(a, b, 6, radius), naive.ncc_cost_volume(a, b, 6, radius),
                                   atol=1e-9)
    # radii past the 11 x 17 image: the whole image's window (2**63 - 1 was an OverflowError into the kernel)
    whole = naive.ncc_cost_volume(a, b, 6, (11, 17))
    for radius in ((12, 30), 2**63 - 1, (2**70, 2**63)):
        np.testing.assert_allclose(ncc_cost_volume(a, b, 6, radius), whole, atol=1e-9)


def _dots(shape, disparity, seed=0, n=3000):
    """Blurred (2, H, W) images of random dots: left at (x, y), right at (x - d(x, y), y)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    x = rng.uniform(0, w - 1, n)
    y = rng.uniform(0, h - 1, n)
    p = rng.integers(0, 2, n)
    d = disparity(x, y)
    left = gaussian_filter(splat(x, y, shape, p, num_channels=2), (0, 1, 1))
    right = gaussian_filter(splat(x - d, y, shape, p, num_channels=2), (0, 1, 1))
    return left, right


def test_match_recovers_subpixel_disparity_of_two_planes():
    shape = (90, 140)
    # a near box (9.35 px) over a far wall (3.6 px)
    box = lambda x, y: (abs(x - 75) < 30) & (abs(y - 45) < 25)  # noqa: E731
    left, right = _dots(shape, lambda x, y: np.where(box(x, y), 9.35, 3.6))
    d, peak = match_disparity(left, right, max_disparity=20, radius=5, shift_window=5)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    inner_box = (abs(xx - 75) < 22) & (abs(yy - 45) < 17)
    inner_wall = ~((abs(xx - 75) < 40) & (abs(yy - 45) < 35)) & (xx > 25)
    assert np.isfinite(d[inner_box]).mean() > 0.95 and np.isfinite(d[inner_wall]).mean() > 0.9
    assert np.nanmedian(np.abs(d[inner_box] - 9.35)) < 0.1
    assert np.nanmedian(np.abs(d[inner_wall] - 3.6)) < 0.1
    assert peak.shape == shape and np.nanmax(peak) <= 1.0 + 1e-9


def test_shiftable_window_sharpens_a_depth_edge():
    shape = (60, 160)
    true = lambda x, y: np.where(x < 80, 12.0, 4.0)  # noqa: E731
    left, right = _dots(shape, true, seed=3, n=4000)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    near_edge = (abs(xx - 80) <= 8) & (xx > 30)
    errs = []
    for shift_window in (1, 9):
        d, _ = match_disparity(left, right, max_disparity=24, radius=6, shift_window=shift_window)
        err = np.abs(d - true(xx, yy))[near_edge]
        errs.append(np.nanmean(np.where(np.isfinite(err), err, 8.0)))  # unmatched counts as a miss
    assert errs[1] < 0.6 * errs[0]  # measured 1.02 -> 0.42 px


def test_textureless_and_bad_input():
    flat = np.zeros((2, 20, 30))
    d, peak = match_disparity(flat, flat, max_disparity=5, radius=2)
    assert np.all(np.isnan(d)) and np.all(peak == -1.0)
    with pytest.raises(ValueError, match="one shape"):
        match_disparity(np.zeros((20, 30)), np.zeros((20, 31)))
    with pytest.raises(ValueError, match="NaN"):
        match_disparity(np.full((20, 30), np.nan), np.zeros((20, 30)), max_disparity=5)
    with pytest.raises(ValueError, match="max_disparity"):
        ncc_cost_volume(flat, flat, 30, 2)
    with pytest.raises(ValueError, match="radius"):
        ncc_cost_volume(flat, flat, 5, 0)
    for radius in ((2, 0), (1, 2, 3), 1.5):
        with pytest.raises(ValueError, match="radius"):
            ncc_cost_volume(flat, flat, 5, radius)
    for shift in (0, (3, (1, 0)), ((1, 2, 3),), ()):
        with pytest.raises(ValueError, match="shift_window"):
            match_disparity(flat, flat, max_disparity=5, shift_window=shift)
    # NaN/inf (int()'s own ValueError or OverflowError before), strings and bools (int() took them), a
    # fraction (truncated before)
    for bad in (np.nan, np.inf, "5", True, 5.7, np.array([5, 6])):
        with pytest.raises((ValueError, TypeError), match="max_disparity"):
            ncc_cost_volume(flat, flat, bad, 2)
    assert ncc_cost_volume(flat, flat, 5.0, 2).shape == (6, 20, 30)  # (a whole float is still one)
    for bad in (np.nan, np.inf, "2", True, (2, np.inf), (True, 2)):
        with pytest.raises(ValueError, match="radius"):
            ncc_cost_volume(flat, flat, 5, bad)
        with pytest.raises(ValueError, match="shift_window"):
            match_disparity(flat, flat, max_disparity=5, shift_window=bad)
    for name in ("lr_tolerance", "agree_tolerance", "min_ncc"):
        with pytest.raises(TypeError, match=f"{name} must be a real number"):
            match_disparity(flat, flat, max_disparity=5, **{name: "1"})
        with pytest.raises(TypeError, match=f"{name} must be a real number"):
            match_disparity(flat, flat, max_disparity=5, **{name: True})
    with pytest.raises(ValueError, match="min_ncc must be a number, got nan"):
        match_disparity(flat, flat, max_disparity=5, min_ncc=np.nan)


def test_fill_nearest():
    v = np.full((3, 5), np.nan)
    v[0, 0] = 1.0
    v[2, 4] = 5.0
    f = fill_nearest(v)
    assert f[0, 1] == 1.0 and f[2, 3] == 5.0 and f[0, 0] == 1.0 and np.all(np.isfinite(f))
    with pytest.raises(ValueError, match="no finite"):
        fill_nearest(np.full((2, 2), np.nan))


def _occluding_box(seed=1, n=5000, shape=(90, 160)):
    """A near box (12 px of disparity, left x in [60, 110)) over a far wall (3 px), with occlusion: the
    wall dots that the box hides from the right camera are not in the right image."""
    rng = np.random.default_rng(seed)
    h, w = shape
    x, y = rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)
    p = rng.integers(0, 2, n)
    rows = abs(y - 45) < 30
    on_box = rows & (x >= 60) & (x < 110)
    d = np.where(on_box, 12.0, 3.0)
    xr = x - d
    hidden = ~on_box & rows & (xr >= 60 - 12.0) & (xr < 110 - 12.0)
    left = gaussian_filter(splat(x, y, shape, p, num_channels=2), (0, 1, 1))
    right = gaussian_filter(splat(xr[~hidden], y[~hidden], shape, p[~hidden], num_channels=2), (0, 1, 1))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    truth = np.where((abs(yy - 45) < 30) & (xx >= 60) & (xx < 110), 12.0, 3.0)
    return left, right, truth, (abs(yy - 45) < 25) & (xx >= 40) & (xx < 60)


def test_left_right_check_and_background_fill_at_an_occluding_edge():
    """Left of the box the wall is seen by the left camera only (9 px wide), and windows reaching the box
    give it the box's disparity: the left-right check rejects them, and filling along the row from the
    farther side gives them the wall's."""
    left, right, truth, band = _occluding_box()
    kw = dict(max_disparity=24, radius=6, shift_window=7)
    plain, _ = match_disparity(left, right, **kw)
    checked, _ = match_disparity(left, right, lr_tolerance=1.0, **kw)
    assert np.isfinite(checked).sum() < np.isfinite(plain).sum()
    assert np.isnan(checked[band]).mean() > np.isnan(plain[band]).mean() + 0.2
    err_plain = np.abs(fill_nearest(plain) - truth)[band].mean()
    err_checked = np.abs(fill_nearest(fill_background(checked)) - truth)[band].mean()
    assert err_checked < 0.5 * err_plain, (err_plain, err_checked)  # measured 1.28 -> 0.09 px (1.31 nearest fill)
    # away from the edge the check keeps the matches
    inner = (abs(np.mgrid[0:90, 0:160][0] - 45) < 20) & (np.mgrid[0:90, 0:160][1] >= 75) & \
        (np.mgrid[0:90, 0:160][1] < 100)
    assert np.isfinite(checked[inner]).mean() > 0.95
    with pytest.raises(ValueError, match="lr_tolerance"):
        match_disparity(left, right, lr_tolerance=-1.0, **kw)


def test_fill_background_matches_a_row_by_row_loop():
    rng = np.random.default_rng(5)
    v = rng.uniform(1, 20, (7, 30))
    v[rng.random(v.shape) < 0.6] = np.nan
    v[3] = np.nan  # a row with nothing stays NaN
    got = fill_background(v)
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if np.isfinite(v[i, j]):
                assert got[i, j] == v[i, j]
                continue
            lefts = [v[i, k] for k in range(j - 1, -1, -1) if np.isfinite(v[i, k])][:1]
            rights = [v[i, k] for k in range(j + 1, v.shape[1]) if np.isfinite(v[i, k])][:1]
            want = min(lefts + rights) if lefts + rights else np.nan
            assert got[i, j] == want or (np.isnan(want) and np.isnan(got[i, j]))
    with pytest.raises(ValueError, match="H, W"):
        fill_background(np.zeros(3))
    for shape in ((3,), (2, 3, 4)):  # (a bare "not enough / too many values to unpack" before)
        with pytest.raises(ValueError, match=r"values must be \(H, W\), got shape"):
            fill_nearest(np.ones(shape))


def test_shift_windows_must_agree():
    """Several shift-window sizes: a match must come out the same with each; the kept set is a subset of the
    first size's, the disparity is the first size's where kept, and the filled map is closer to the truth."""
    left, right, truth, _ = _occluding_box()
    kw = dict(max_disparity=24, radius=6, lr_tolerance=1.0)
    one, peak_one = match_disparity(left, right, shift_window=7, **kw)
    two, peak_two = match_disparity(left, right, shift_window=(7, 13), **kw)
    assert np.all(np.isfinite(one)[np.isfinite(two)]) and np.isfinite(two).sum() < np.isfinite(one).sum()
    kept = np.isfinite(two)
    np.testing.assert_array_equal(two[kept], one[kept])
    np.testing.assert_array_equal(peak_two, peak_one)
    err_one = np.abs(fill_nearest(fill_background(one)) - truth).mean()
    err_two = np.abs(fill_nearest(fill_background(two)) - truth).mean()
    assert err_two < 0.85 * err_one, (err_one, err_two)  # measured 0.182 -> 0.138 px
    with pytest.raises(ValueError, match="shift_window"):
        match_disparity(left, right, shift_window=(7, 0), **kw)
    with pytest.raises(ValueError, match="agree_tolerance"):
        match_disparity(left, right, shift_window=(7, 13), agree_tolerance=-1.0, **kw)


def _naive_best(cost):
    """The best disparity of a (D, H, W) volume with numpy's argmax and gathers (the reference)."""
    nd = cost.shape[0]
    j = np.argmax(cost, axis=0)
    peak = np.take_along_axis(cost, j[None], 0)[0]
    lo = np.take_along_axis(cost, np.clip(j - 1, 0, nd - 1)[None], 0)[0]
    hi = np.take_along_axis(cost, np.clip(j + 1, 0, nd - 1)[None], 0)[0]
    inner = (j > 0) & (j < nd - 1)
    curv = lo - 2.0 * peak + hi
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(inner & (curv < 0), 0.5 * (lo - hi) / np.where(curv < 0, curv, -1.0), 0.0)
    return j + np.clip(offset, -0.5, 0.5), peak, inner


def _naive_right_view(cost):
    nd, _, w = cost.shape
    out = np.full_like(cost, -1.0)
    for d in range(nd):
        out[d, :, : w - d] = cost[d, :, d:]
    return out


@pytest.mark.parametrize("right_view", [False, True])
def test_best_disparity_kernel_matches_numpy(right_view):
    rng = np.random.default_rng(5)
    # values on a coarse grid (many ties: the first maximum must win, as argmax's), plus -1 cells
    cost = np.round(rng.uniform(-1.0, 1.0, (9, 7, 12)), 1)
    cost[:, 2, 3] = 0.5  # a flat pixel: every disparity ties
    cost[0, 4, 5], cost[-1, 5, 6] = 2.0, 2.0  # peaks at either end of the range
    ref = _naive_best(_naive_right_view(cost) if right_view else cost)
    got = _best(cost, right_view=right_view)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("size", [1, 2, 3, 5, 11, 17, (1, 11), (3, 1), (5, 17), (2, 5), 25, 27, 37, 39, (27, 1),
                                  (1, 39), 26, 28, (1, 38), (1, 40), 10**9 + 1, (3, 2 * 10**9 + 1), 10**9,
                                  (2 * 10**9, 5)])
def test_shift_window_maximum_matches_scipy(size):
    # (windows reaching past the 13 x 19 volume: the whole of it; a half-size of 10**9 was a padding of that
    # many rows or columns, a MemoryError from inside the kernel, or 8 GiB of scipy's buffer)
    rows, cols = (size, size) if np.ndim(size) == 0 else size
    rng = np.random.default_rng(rows * 100 + cols)
    cost = np.round(rng.uniform(-1.0, 1.0, (4, 13, 19)), 2)  # ties included
    # (scipy's own filter pads by the half-size too: the reference of a huge window is the 40 x 40 one, the
    # sizes from 26 up to it reference the same)
    ref = maximum_filter(cost, size=(1, min(rows, 40 + rows % 2), min(cols, 40 + cols % 2)), mode="nearest")
    np.testing.assert_array_equal(_shift_max(cost, rows, cols), ref)


def test_rectangular_shift_window_keeps_the_rows_of_a_slanted_plane():
    """A plane whose disparity grows down the image (a road seen from a car): a square shift window lets a
    pixel take a window centred rows away, at another disparity; one that shifts along the row does not."""
    shape = (64, 96)
    slant = lambda x, y: 4.0 + 0.08 * y  # noqa: E731  (px of disparity per row)
    left, right = _dots(shape, slant, seed=3, n=2500)
    truth = slant(0.0, np.arange(shape[0]))[:, None] * np.ones(shape)
    kw = dict(max_disparity=16, radius=(3, 7), lr_tolerance=1.0)
    errors = {}
    for name, shift in (("square", 11), ("rows", (1, 11))):
        d, _ = match_disparity(left, right, shift_window=shift, **kw)
        inside = np.isfinite(d)
        inside[:8], inside[-8:], inside[:, :24], inside[:, -8:] = False, False, False, False
        errors[name] = float(np.mean(np.abs(d - truth)[inside]))
    assert errors["rows"] < 0.8 * errors["square"], errors


def test_images_and_values_that_hold_no_real_numbers_are_refused():
    """Complex images lost their imaginary parts with only a ComplexWarning, bool ones (masks) were read as 0 / 1."""
    rng = np.random.default_rng(8)
    img = rng.random((12, 20))
    for bad, kind in ((img + 1j, "complex128"), (img > 0.5, "bool")):
        with pytest.raises(TypeError, match=f"left must hold real numbers, got {kind} values"):
            ncc_cost_volume(bad, img, 4, 2)
        with pytest.raises(TypeError, match=f"right must hold real numbers, got {kind} values"):
            match_disparity(img, bad, 4, 2, 1)
        for fill in (fill_background, fill_nearest):
            with pytest.raises(TypeError, match=f"values must hold real numbers, got {kind} values"):
                fill(bad)
    with pytest.raises(TypeError, match="left must be an array of real numbers, got a ragged list"):
        ncc_cost_volume([[1.0, 2.0], [3.0]], img, 4, 2)
    ints = (img * 10).astype(np.int32)
    np.testing.assert_array_equal(ncc_cost_volume(ints, ints, 4, 2), ncc_cost_volume(ints * 1.0, ints * 1.0, 4, 2))


def test_a_best_disparity_at_the_end_of_the_range_is_no_match():
    """A correlation that is highest at d = 0 (or d = max_disparity) is no peak: not matched, however well it
    correlates (mutant: the interior test dropped). The same pair shifted by an interior disparity matches."""
    shape = (40, 80)
    inner = np.s_[8:-8, 16:-8]
    left, _ = _dots(shape, lambda x, y: np.zeros_like(x))
    d, peak = match_disparity(left, left, max_disparity=8, radius=4, shift_window=1)
    assert np.all(peak[inner] > 0.999)  # a perfect correlation at d = 0 ...
    assert np.isnan(d).all()  # ... is not matched
    left, right = _dots(shape, lambda x, y: np.full_like(x, 4.0))
    d, _ = match_disparity(left, right, max_disparity=8, radius=4, shift_window=1)
    assert np.isfinite(d[inner]).mean() > 0.95 and np.nanmedian(np.abs(d - 4.0)) < 0.1


def test_a_constant_right_window_is_textureless_despite_rounding():
    """The summed-area tables of a constant 0.1 leave its windows a variance of rounding, a few 1e-16, of either
    sign; a textured left window over such a right one is no match, -1 (mutant: only the left window's
    variance tested, the right's rounding read as a correlation)."""
    rng = np.random.default_rng(9)
    a = rng.random((1, 40, 60))
    b = np.full((1, 40, 60), 0.1)
    cost = ncc_cost_volume(a, b, 4, 3)
    for d in range(5):
        np.testing.assert_array_equal(cost[d, :, d + 3:], -1.0)  # (columns whose window has no shifted-in zero)
