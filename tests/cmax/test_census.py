"""cmax.census: hard and soft census transforms against naive loops; soft vjp against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from cmax.census import MAX_WINDOW, census_offsets, census_transform, soft_census_transform, soft_census_vjp
from tests import naive


def test_offsets():
    assert census_offsets(3) == [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    assert len(census_offsets(7)) == 48 and (0, 0) not in census_offsets(7)
    for bad in (1, 2, 4):
        with pytest.raises(ValueError, match="odd integer >= 3"):
            census_offsets(bad)


@pytest.mark.parametrize("window", [3, 5, 7])
@pytest.mark.parametrize("seed", [0, 1])
def test_hard_census_matches_naive(window, seed):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 4, size=(6, 7)).astype(float)  # few levels: many ties (sign 0)
    got = census_transform(img, window)
    want = naive.census(img, window)
    assert got.shape == (window * window - 1, 6, 7)
    np.testing.assert_array_equal(got, want)
    assert (got == 0).any() and (got == 1).any() and (got == -1).any()


def test_hard_census_hand_computed():
    img = np.array([[0.0, 5.0], [2.0, 2.0]])
    c = census_transform(img, 3)
    # pixel (0, 0): neighbours (0, 1) = 5 > 0, (1, 0) = 2 > 0, (1, 1) = 2 > 0, the rest outside -> 0
    np.testing.assert_array_equal(c[:, 0, 0], [0, 0, 0, 0, 1, 0, 1, 1])
    # pixel (1, 1): (0, 0) = 0 < 2, (0, 1) = 5 > 2, (1, 0) = 2 == 2
    np.testing.assert_array_equal(c[:, 1, 1], [-1, 1, 0, 0, 0, 0, 0, 0])


@pytest.mark.parametrize("window", [3, 5])
@pytest.mark.parametrize("beta", [0.05, 0.5])
def test_soft_census_matches_naive(window, beta):
    img = np.random.default_rng(2).normal(size=(5, 6))
    got = soft_census_transform(img, window, beta)
    np.testing.assert_allclose(got, naive.soft_census(img, window, beta), rtol=1e-12, atol=1e-15)
    assert np.abs(got).max() < 1.0


def test_soft_tends_to_hard():
    img = np.random.default_rng(3).normal(size=(5, 5))
    hard = census_transform(img, 3)
    soft = soft_census_transform(img, 3, beta=1e-9)
    np.testing.assert_allclose(soft, hard, atol=1e-6)


@pytest.mark.parametrize("window", [3, 5])
@pytest.mark.parametrize("seed", [0, 1])
def test_soft_census_vjp_finite_differences(window, seed):
    rng = np.random.default_rng(seed)
    img = rng.normal(size=(5, 6))
    beta = 0.3
    g = rng.normal(size=(window * window - 1, 5, 6))
    grad = soft_census_vjp(img, g, window, beta)
    assert grad.shape == img.shape
    h = 1e-6
    fd = np.empty_like(img)
    for idx in np.ndindex(img.shape):
        e = np.zeros_like(img)
        e[idx] = h
        fd[idx] = (np.sum(g * soft_census_transform(img + e, window, beta))
                   - np.sum(g * soft_census_transform(img - e, window, beta))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_bad_input():
    img = np.zeros((4, 4))
    with pytest.raises(ValueError, match="beta must be > 0"):
        soft_census_transform(img, 3, beta=0.0)
    with pytest.raises(ValueError, match=r"shape \(H, W\)"):
        census_transform(np.zeros((2, 4, 4)), 3)
    with pytest.raises(ValueError, match="grad_out must have shape"):
        soft_census_vjp(img, np.zeros((8, 4, 5)), 3)
    with pytest.raises(ValueError, match="odd integer"):
        census_transform(img, 4)
    # the vjp's beta as the transform's (0 gave NaN, -0.1 the gradient of beta = 0.1, NaN NaN)
    for bad in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="beta must be > 0"):
            soft_census_vjp(img, np.zeros((8, 4, 4)), 3, bad)
    for bad in ("0.1", True, np.array([0.1, 0.2])):
        with pytest.raises(TypeError, match="beta must be a real number"):
            soft_census_transform(img, 3, bad)
        with pytest.raises(TypeError, match="beta must be a real number"):
            soft_census_vjp(img, np.zeros((8, 4, 4)), 3, bad)
    # a window that is no integer (a string was a bare comparison error, 3.0 range()'s, True was 1)
    for bad in ("3", 3.0, True, np.nan):
        with pytest.raises(TypeError, match="census window must be an integer"):
            census_transform(img, bad)
    assert census_transform(img, np.int64(3)).shape == (8, 4, 4)


def test_images_that_hold_no_real_numbers_are_refused():
    """A complex image lost its imaginary part with only a ComplexWarning, a bool one (a mask) was read as 0 / 1,
    a string image was parsed."""
    img = np.random.default_rng(4).normal(size=(4, 5))
    for bad, kind in ((img + 1j, "complex128"), (img > 0, "bool"), (img.astype(str), "<U")):
        for call in (lambda a: census_transform(a, 3), lambda a: soft_census_transform(a, 3),
                     lambda a: soft_census_vjp(a, np.zeros((8, 4, 5)), 3)):
            with pytest.raises(TypeError, match=f"image must hold real numbers, got {kind}"):
                call(bad)
    with pytest.raises(TypeError, match=r"grad_out must hold real numbers, got complex128 values \(complex: its "
                                        "imaginary part would be dropped\\)"):
        soft_census_vjp(img, np.zeros((8, 4, 5), complex), 3)
    # integer images are real numbers: the same descriptor as their float copy
    ints = np.arange(20, dtype=np.int16).reshape(4, 5) % 3
    np.testing.assert_array_equal(census_transform(ints, 3), census_transform(ints.astype(float), 3))


def test_a_huge_window_is_refused_before_anything_is_built():
    """census_offsets(10**5 + 1) built 10**10 offsets (a hang); a window of 1001 asked for 720 GB of a DAVIS image."""
    assert MAX_WINDOW == 51 and len(census_offsets(MAX_WINDOW)) == 2600
    for bad in (53, 1001, 10**5 + 1, 10**30 + 1):
        with pytest.raises(ValueError, match=f"census window must be at most 51 \\(cmax.census.MAX_WINDOW: 2600 "
                                             f"channels\\), got {bad}"):
            census_offsets(bad)
        with pytest.raises(ValueError, match="census window must be at most 51"):
            soft_census_transform(np.zeros((4, 4)), bad)


def test_the_window_must_fit_the_image():
    """Offsets that reach no pixel gave channels of zeros (and took their memory) for nothing."""
    img = np.random.default_rng(6).normal(size=(3, 8))
    assert census_transform(img, 5).shape == (24, 3, 8)  # radius 2 < 3 rows: each offset reaches a pixel
    for call in (census_transform, soft_census_transform, lambda a, w: soft_census_vjp(a, np.zeros((48, 3, 8)), w)):
        with pytest.raises(ValueError, match=r"census window 7 does not fit a 3 x 8 image: each offset must reach a "
                                             r"pixel of it \(a window of at most 2 min\(H, W\) - 1 = 5\)"):
            call(img, 7)
