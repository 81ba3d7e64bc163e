"""cmax.objectives: IWE variance / gradient magnitude losses against naive values and finite differences."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cmax.objectives import (
    gaussian_iwe,
    gradient_magnitude,
    image_variance,
    iwe,
    iwe_contrast,
    iwe_gradient_magnitude_loss,
    iwe_variance_loss,
    multi_reference_loss,
)
from tests import naive

H, W = 8, 10
FD_STEP = 1e-6


def _window(seed: int, n: int = 30):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, W, n)
    y = rng.uniform(-1.0, H, n)
    tau = rng.uniform(0, 1, n)
    u = rng.uniform(-3, 3, n)
    v = rng.uniform(-3, 3, n)
    p = rng.choice([-1.0, 1.0], n)
    return x, y, tau, u, v, p


def _fd_flow(f, u, v, h=FD_STEP):
    fd_u = np.empty(u.size)
    fd_v = np.empty(v.size)
    for i in range(u.size):
        e = np.zeros(u.size)
        e[i] = h
        fd_u[i] = (f(u + e, v) - f(u - e, v)) / (2 * h)
        fd_v[i] = (f(u, v + e) - f(u, v - e)) / (2 * h)
    return fd_u, fd_v


def _assert_no_crossing(x, y, tau, u, v, tau_refs, h=FD_STEP):
    for tr in tau_refs:
        dt = tr - tau
        for base, flow in ((x, u), (y, v)):
            assert np.array_equal(np.floor(base + dt * (flow - h)), np.floor(base + dt * (flow + h)))


def test_image_measures_and_their_gradients():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(5, 6))
    value, grad = image_variance(img)
    assert value == pytest.approx(np.var(img))
    value_g, grad_g = gradient_magnitude(img)
    want = (np.sum((img[:, 1:] - img[:, :-1]) ** 2) + np.sum((img[1:] - img[:-1]) ** 2)) / img.size
    assert value_g == pytest.approx(want)
    h = 1e-6
    for measure, g in ((image_variance, grad), (gradient_magnitude, grad_g)):
        for r, c in ((0, 0), (2, 3), (4, 5), (1, 5)):
            e = np.zeros_like(img)
            e[r, c] = h
            fd = (measure(img + e)[0] - measure(img - e)[0]) / (2 * h)
            assert g[r, c] == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_image_measures_refuse_empty_and_not_2d_images():
    """image_variance of an empty image was NaN (numpy's "Mean of empty slice"), gradient_magnitude's 0 / 0;
    a 1-D image was an IndexError of the latter."""
    for measure in (image_variance, gradient_magnitude):
        for shape in ((0, 5), (4, 0), (0, 0), (5,), (2, 3, 4), ()):
            with pytest.raises(ValueError, match=r"image must be a non-empty \(H, W\) array, got shape "
                                                 + re.escape(str(shape))):
                measure(np.ones(shape))
        value, grad = measure([[2.0]])  # one pixel: no spread, no differences
        assert value == 0.0 and grad.shape == (1, 1)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("signed", [False, True])
def test_iwe_matches_naive(seed, signed):
    x, y, tau, u, v, p = _window(seed)
    pw = p if signed else None
    got = iwe(x, y, tau, u, v, 0.3, (H, W), p=pw)
    want = naive.splat(x + (0.3 - tau) * u, y + (0.3 - tau) * v, H, W, weight=pw)[0]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("tau_ref", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("objective, reference", [
    (iwe_variance_loss, naive.iwe_variance_loss),
    (iwe_gradient_magnitude_loss, naive.iwe_gradient_magnitude_loss),
])
def test_objective_values_and_gradients(seed, signed, tau_ref, objective, reference):
    x, y, tau, u, v, p = _window(seed)
    pw = p if signed else None
    _assert_no_crossing(x, y, tau, u, v, (tau_ref,))
    value, gu, gv = objective(x, y, tau, u, v, (H, W), tau_ref=tau_ref, p=pw)
    assert value == pytest.approx(reference(x, y, tau, u, v, H, W, tau_ref=tau_ref, p=pw), rel=1e-10)
    assert value < 0

    def f(uu, vv):
        return objective(x, y, tau, uu, vv, (H, W), tau_ref=tau_ref, p=pw)[0]

    fd_u, fd_v = _fd_flow(f, u, v)
    np.testing.assert_allclose(gu, fd_u, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(gv, fd_v, rtol=1e-5, atol=1e-8)
    assert np.abs(gu).max() > 1e-3


@pytest.mark.parametrize("objective", [iwe_variance_loss, iwe_gradient_magnitude_loss])
def test_multi_reference(objective):
    x, y, tau, u, v, p = _window(4)
    refs = (0.0, 0.5, 1.0)
    _assert_no_crossing(x, y, tau, u, v, refs)
    value, gu, gv = multi_reference_loss(objective, x, y, tau, u, v, (H, W), tau_refs=refs, p=p)
    parts = [objective(x, y, tau, u, v, (H, W), tau_ref=tr, p=p) for tr in refs]
    assert value == pytest.approx(sum(part[0] for part in parts), rel=1e-12)

    def f(uu, vv):
        return multi_reference_loss(objective, x, y, tau, uu, vv, (H, W), tau_refs=refs, p=p)[0]

    fd_u, fd_v = _fd_flow(f, u, v)
    np.testing.assert_allclose(gu, fd_u, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(gv, fd_v, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("objective", [iwe_variance_loss, iwe_gradient_magnitude_loss])
def test_true_flow_is_sharpest(seed, objective):
    u, v = 2.3, -1.7
    x, y, tau, _ = naive.synthetic_constant_flow(seed, u, v)
    ones = np.ones(x.size)
    true = objective(x, y, tau, u * ones, v * ones, (32, 32))[0]
    rng = np.random.default_rng(seed)
    for angle in rng.uniform(0, 2 * np.pi, 4):
        du, dv = 2 * np.cos(angle), 2 * np.sin(angle)
        wrong = objective(x, y, tau, (u + du) * ones, (v + dv) * ones, (32, 32))[0]
        assert true < wrong


@pytest.mark.parametrize("sigma", [0.6, 1.0, 1.7])
def test_gaussian_iwe_matches_naive(sigma):
    x, y, _, _, _, p = _window(4, 25)
    np.testing.assert_allclose(gaussian_iwe(x, y, (H, W), sigma, weight=p),
                               naive.gaussian_iwe(x, y, H, W, sigma, weight=p), rtol=1e-12, atol=1e-15)


def test_gaussian_iwe_sees_no_subpixel_phase():
    """A point's image has the same sum of squares wherever it lies within a pixel (the bilinear splat's
    does not: 1 on a pixel centre, 4/9 between four pixels), and unit mass away from the border."""
    sums, bilinear = [], []
    for f in np.linspace(0.0, 1.0, 11):
        img = gaussian_iwe(np.array([20.0 + f]), np.array([15.0 + 0.5 * f]), (32, 40))
        sums.append((img ** 2).sum())
        assert abs(img.sum() - 1.0) < 2e-3  # truncation 2.5-3.5 sigma from the point
        bilinear.append((iwe(np.array([20.0 + f]), np.array([15.0 + f]), np.zeros(1), np.zeros(1), np.zeros(1),
                             0.0, (32, 40)) ** 2).sum())
    assert np.ptp(sums) / np.mean(sums) < 1e-3
    assert np.ptp(bilinear) / np.mean(bilinear) > 0.5


def test_iwe_contrast_is_highest_at_the_true_flow():
    """Integer-coordinate events of a constant flow: the contrast of the true flow beats zero flow's (whose
    points the bilinear splat favours: all on pixel centres) and perturbed flows'."""
    u0, v0 = 2.6, -1.7
    x, y, tau, _ = naive.synthetic_constant_flow(3, u0, v0, shape=(40, 48), points=30, per_point=20)
    xi, yi = np.round(x), np.round(y)
    shape = (40, 48)
    n = xi.size

    def c(u, v):
        return iwe_contrast(xi, yi, tau, np.full(n, u), np.full(n, v), shape)

    best = c(u0, v0)
    assert best > 1.2 * c(0.0, 0.0)
    # its value: the variance of the Gaussian IWE of the events warped to tau_ref (a factor on it passed above)
    k = 60
    for tau_ref, sigma in ((0.5, 1.0), (0.0, 1.5)):
        xw, yw = naive._warp(xi[:k], yi[:k], tau[:k], np.full(k, u0), np.full(k, v0), tau_ref)
        got = iwe_contrast(xi[:k], yi[:k], tau[:k], np.full(k, u0), np.full(k, v0), shape, tau_ref, sigma)
        assert got == pytest.approx(naive.gaussian_iwe(xw, yw, *shape, sigma).var(), rel=1e-12)
    for du, dv in ((0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5)):
        assert best > c(u0 + du, v0 + dv)


def test_gaussian_iwe_bad_input():
    with pytest.raises(ValueError, match="sigma"):
        gaussian_iwe(np.zeros(2), np.zeros(2), (4, 4), sigma=0.0)
    with pytest.raises(ValueError, match="finite"):
        gaussian_iwe(np.array([np.nan]), np.zeros(1), (4, 4))
    with pytest.raises(ValueError, match="one length"):
        gaussian_iwe(np.zeros(2), np.zeros(3), (4, 4))
    # a sigma too small for floats (a bare ZeroDivisionError in the kernel before) or larger than the image
    # (a 300-digit truncation radius), and NaN weights (a NaN image)
    for sigma in (1e-300, 1e300, 5.0):
        with pytest.raises(ValueError, match=r"sigma must be a number of pixels in \[0.001, 4\]"):
            gaussian_iwe(np.zeros(2), np.zeros(2), (4, 4), sigma=sigma)
    with pytest.raises(ValueError, match="weight must be finite"):
        gaussian_iwe(np.zeros(2), np.zeros(2), (4, 4), weight=np.array([1.0, np.nan]))
    # a fractional size was truncated (4.7 rows: a 4-row image), a third entry ignored, NaN a bare int() error
    for shape in ((4.7, 4), (4, 4, 3), (float("nan"), 4), (0, 4)):
        with pytest.raises(ValueError, match="shape must be positive: two whole numbers"):
            gaussian_iwe(np.zeros(2), np.zeros(2), shape)
    assert gaussian_iwe(np.zeros(2), np.zeros(2), (4.0, np.int32(5))).shape == (4, 5)


def test_timestamp_images_bad_shape_and_eps():
    from cmax.loss_kernels import timestamp_images
    ev = (np.ones(3), np.ones(3), np.linspace(0, 1, 3), np.array([1, 0, 1]), np.zeros(3), np.zeros(3), 0.5)
    assert timestamp_images(*ev, (4, 5))[0].shape == (2, 4, 5)
    for shape in ((-2, 4), (2.9, 4), (4,)):
        with pytest.raises(ValueError, match=r"shape must be \(height, width\), two positive integers"):
            timestamp_images(*ev, shape)
    with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
        timestamp_images(*ev, (4, 5), eps=-1.0)
    s1, t_img = timestamp_images(*ev, (4, 5), eps=0.0)  # the paper's T: no NaN where no event landed
    assert np.all(np.isfinite(t_img)) and np.all(t_img[s1 == 0] == 0) and (s1 == 0).any()


@pytest.mark.parametrize("name", ["x", "y", "tau", "u", "v", "tau_ref"])
def test_timestamp_images_refuse_nan_events_and_reference_time(name):
    """A NaN event, flow or reference time was dropped without a word (its warped position lands in no cell; a
    NaN tau_ref gave two empty images), where timestamp_loss and splat refuse it."""
    from cmax.loss_kernels import timestamp_images
    args = {"x": np.array([1.2, 2.5, 3.0]), "y": np.array([1.0, 2.2, 0.5]), "tau": np.array([0.1, 0.5, 0.9]),
            "pol": np.array([0, 1, 0]), "u": np.array([0.5, -1.0, 0.2]), "v": np.zeros(3), "tau_ref": 0.5}
    s1, _ = timestamp_images(**args, shape=(4, 5))
    assert s1.sum() == pytest.approx(3.0)  # every event inside: all its weight lands
    if name == "tau_ref":
        args[name] = np.nan
    else:
        args[name] = args[name].copy()
        args[name][1] = np.nan
    with pytest.raises(ValueError, match=f"{name} (holds NaN/inf|must be a finite)"):
        timestamp_images(**args, shape=(4, 5))


_CALLS = {
    "iwe_variance_loss": lambda x, y, tau, u, v, p: iwe_variance_loss(x, y, tau, u, v, (H, W)),
    "iwe_gradient_magnitude_loss": lambda x, y, tau, u, v, p: iwe_gradient_magnitude_loss(x, y, tau, u, v, (H, W), p=p),
    "multi_reference_loss": lambda x, y, tau, u, v, p: multi_reference_loss(iwe_variance_loss, x, y, tau, u, v, (H, W)),
    "iwe": lambda x, y, tau, u, v, p: iwe(x, y, tau, u, v, 0.5, (H, W)),
    "iwe_contrast": lambda x, y, tau, u, v, p: iwe_contrast(x, y, tau, u, v, (H, W)),
}


@pytest.mark.parametrize("name", sorted(_CALLS))
def test_flows_of_another_length_are_refused(name):
    # a length-1 flow was broadcast against the 30 events (and got 30 gradient entries)
    call = _CALLS[name]
    x, y, tau, u, v, p = _window(0)
    for uu, vv, which in ((u[:1], v, "u"), (u, v[:1], "v"), (u, np.float64(0.5), "v"), (u, v[:-1], "v")):
        with pytest.raises(ValueError, match=rf"^{which} must be 1-D with one entry per event \(30, as x\)"):
            call(x, y, tau, uu, vv, p)
    with pytest.raises(ValueError, match=r"^tau must be 1-D"):
        call(x, y, tau[:1], u, v, p)
    call(x, y, tau, u, v, p)  # the right length still runs


@pytest.mark.parametrize("name", sorted(_CALLS))
def test_times_that_hold_no_real_numbers_are_refused(name):
    """The IWE losses converted tau with np.asarray(tau, dtype=np.float64) before warp's check saw it: a complex tau
    lost its imaginary part with only a ComplexWarning, a bool one was taken as times 0 / 1 (iwe and iwe_contrast,
    through warp, refused both)."""
    call = _CALLS[name]
    x, y, tau, u, v, p = _window(3)
    for bad, kind in ((tau + 0.5j, "complex128"), (tau > 0.5, "bool")):
        with pytest.raises(ValueError, match=f"^tau must hold real numbers, got {kind} values"):
            call(x, y, bad, u, v, p)


def test_arrays_that_hold_no_real_numbers_are_named():
    """A bool polarity was read as 0 / 1 (the negative events dropped from the signed IWE, not weighted -1),
    complex images and points lost their imaginary parts with only a ComplexWarning."""
    x, y, tau, u, v, p = _window(11)
    for call in (lambda q: iwe(x, y, tau, u, v, 0.5, (H, W), q),
                 lambda q: iwe_variance_loss(x, y, tau, u, v, (H, W), p=q),
                 lambda q: multi_reference_loss(iwe_gradient_magnitude_loss, x, y, tau, u, v, (H, W), p=q)):
        with pytest.raises(TypeError, match=r"p must hold real numbers, got bool values"):
            call(p > 0)
    img = np.random.default_rng(2).random((H, W))
    for measure in (image_variance, gradient_magnitude):
        for bad, kind in ((img + 1j, "complex128"), (img > 0.5, "bool")):
            with pytest.raises(TypeError, match=f"image must hold real numbers, got {kind} values"):
                measure(bad)
    for name in ("x", "y", "weight"):
        given = {"x": np.zeros(2), "y": np.zeros(2), "weight": np.ones(2), name: np.zeros(2) + 1j}
        with pytest.raises(TypeError, match=f"{name} must hold real numbers, got complex128 values"):
            gaussian_iwe(given["x"], given["y"], (4, 4), weight=given["weight"])
    for bad in ("1", True, None):
        with pytest.raises(TypeError, match="sigma must be a real number"):
            gaussian_iwe(np.zeros(2), np.zeros(2), (4, 4), sigma=bad)
    # the signed IWE of a +-1 polarity as before: the sum of each polarity's image, the negative one subtracted
    signed = iwe(x, y, tau, u, v, 0.5, (H, W), p)
    pos, neg = (iwe(x[m], y[m], tau[m], u[m], v[m], 0.5, (H, W)) for m in (p > 0, p < 0))
    np.testing.assert_allclose(signed, pos - neg, atol=1e-12)


def test_multi_reference_needs_a_finite_reference_time():
    """No reference time gave a loss of 0 and a zero gradient, unsaid; NaN a NaN-position error naming xw."""
    x, y, tau, u, v, _ = _window(12)
    for bad in ((), [], (0.0, np.nan), (np.inf,)):
        with pytest.raises(ValueError, match="tau_refs must be at least one finite reference time"):
            multi_reference_loss(iwe_variance_loss, x, y, tau, u, v, (H, W), tau_refs=bad)
    for bad in (0.5, ("0.5",), (True,)):
        with pytest.raises(TypeError, match="tau_refs must be a sequence of real numbers"):
            multi_reference_loss(iwe_variance_loss, x, y, tau, u, v, (H, W), tau_refs=bad)
    one = multi_reference_loss(iwe_variance_loss, x, y, tau, u, v, (H, W), tau_refs=np.array([0.25]))
    want = iwe_variance_loss(x, y, tau, u, v, (H, W), tau_ref=0.25)
    assert one[0] == want[0] and np.array_equal(one[1], want[1]) and np.array_equal(one[2], want[2])
