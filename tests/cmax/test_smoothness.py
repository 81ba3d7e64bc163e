"""cmax.smoothness: Charbonnier smoothness (paper eq. 9) against the literal double sum, and its gradient."""

from __future__ import annotations

import numpy as np
import pytest

from cmax.smoothness import charbonnier, charbonnier_smoothness
from tests import naive


def test_charbonnier():
    np.testing.assert_allclose(charbonnier(np.array([0.0, 3.0, -4.0]), eps=0.0), [0.0, 3.0, 4.0])
    assert charbonnier(0.0, eps=1e-3) == pytest.approx(1e-3)
    assert charbonnier(np.array([0.3]), eps=0.4)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shape", [(2, 5, 6), (1, 4, 3), (3, 1, 5), (2, 6, 1), (2, 1, 1)])
@pytest.mark.parametrize("eps", [1e-3, 0.5])
def test_matches_literal_double_sum(seed, shape, eps):
    flow = np.random.default_rng(seed).normal(size=shape)
    value, grad = charbonnier_smoothness(flow, eps=eps)
    assert value == pytest.approx(naive.charbonnier_smoothness(flow, eps=eps), rel=1e-12)
    assert grad.shape == flow.shape


def test_constant_field_hand_computed():
    # every ordered neighbour pair contributes eps: 2 C (H (W - 1) + (H - 1) W) eps
    c, h, w, eps = 2, 4, 5, 0.01
    value, grad = charbonnier_smoothness(np.full((c, h, w), 3.0), eps=eps)
    assert value == pytest.approx(2 * c * (h * (w - 1) + (h - 1) * w) * eps)
    assert np.all(grad == 0.0)
    # a single step between two pixels of one channel: both ordered pairs see |a| = 1
    f = np.zeros((1, 1, 2))
    f[0, 0, 1] = 1.0
    value, grad = charbonnier_smoothness(f, eps=0.0)
    assert value == pytest.approx(2.0)
    np.testing.assert_allclose(grad, [[[-2.0, 2.0]]])


def test_eps_zero_gives_a_finite_gradient_where_neighbours_are_equal():
    """With eps = 0 (rho = |a|) the gradient was d / r = 0 / 0, NaN, at every pair of equal neighbours (a constant
    field, or a plateau of a solved one), and NaN spread into the solver's step; it is now 0 there (the limit of
    the eps > 0 gradient), and unchanged elsewhere."""
    f = np.zeros((1, 2, 3))
    f[0, 0, 2] = 1.0  # one step; the rest of the field is flat
    value, grad = charbonnier_smoothness(f, eps=0.0)
    assert value == pytest.approx(4.0)  # two unordered pairs of |a| = 1, each counted twice
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, [[[0.0, -2.0, 4.0], [0.0, 0.0, -2.0]]])
    # the eps -> 0 limit of the smooth gradient
    np.testing.assert_allclose(grad, charbonnier_smoothness(f, eps=1e-12)[1], atol=1e-9)
    value, grad = charbonnier_smoothness(np.full((2, 3, 3), 5.0), eps=0.0)
    assert value == 0.0 and np.all(grad == 0.0)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("eps", [1e-3, 0.3])
def test_gradient_finite_differences(seed, eps):
    flow = np.random.default_rng(seed).normal(size=(2, 4, 5))
    weight = 0.7
    value, grad = charbonnier_smoothness(flow, eps=eps, weight=weight)
    assert value == pytest.approx(weight * naive.charbonnier_smoothness(flow, eps=eps), rel=1e-12)
    h = 1e-6
    fd = np.empty_like(flow)
    for idx in np.ndindex(flow.shape):
        e = np.zeros_like(flow)
        e[idx] = h
        fd[idx] = (charbonnier_smoothness(flow + e, eps, weight)[0]
                   - charbonnier_smoothness(flow - e, eps, weight)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_does_not_modify_input_and_bad_shape():
    flow = np.random.default_rng(3).normal(size=(2, 3, 3))
    copy = flow.copy()
    charbonnier_smoothness(flow)
    np.testing.assert_array_equal(flow, copy)
    with pytest.raises(ValueError, match=r"shape \(C, H, W\)"):
        charbonnier_smoothness(np.zeros((3, 3)))


def test_fields_that_hold_no_real_numbers_are_refused():
    """A complex field lost its imaginary part with only numpy's ComplexWarning, a bool one was smoothed as 0 / 1."""
    flow = np.random.default_rng(4).normal(size=(2, 3, 3))
    for bad, kind in ((flow + 1j, "complex128"), (flow > 0, "bool")):
        with pytest.raises(TypeError, match=f"^flow must hold real numbers, got {kind} values"):
            charbonnier_smoothness(bad)
        with pytest.raises(TypeError, match=f"^a must hold real numbers, got {kind} values"):
            charbonnier(bad)
    assert charbonnier_smoothness(flow.astype(np.float32))[0] == pytest.approx(charbonnier_smoothness(flow)[0])
