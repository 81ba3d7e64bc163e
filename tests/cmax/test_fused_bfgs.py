"""The compiled box-bounded BFGS over linear flow fields (cmax.fused_bfgs)."""

import numpy as np
import pytest
from scipy.optimize import minimize

from cmax.fused_bfgs import minimize_linear_field
from cmax.loss_kernels import TimestampLoss
from cmax.synthetic import make_window

SHAPE = (120, 160)
FLOW = (6.0, -4.0)  # px per window
M = 16  # canvas margin


def _translation_problem(seed=0):
    """A translating window on a padded canvas as a 2-parameter linear field (u = theta0, v = theta1)."""
    win = make_window("translation", SHAPE, flow=FLOW, seed=seed, max_events=8000)
    ev = win.events
    rng = np.random.default_rng(seed)
    n = len(ev)
    x = ev.x + M + (rng.random(n) - 0.5) * 0.7  # the solvers' sub-pixel dither
    y = ev.y + M + (rng.random(n) - 0.5) * 0.7
    tau = (ev.t - win.t0_s) / (win.t1_s - win.t0_s)
    pol = (ev.p <= 0).astype(np.int64)
    loss = TimestampLoss((SHAPE[0] + 2 * M, SHAPE[1] + 2 * M), eps=0.05, normalize=False)
    idx = np.zeros((n, 1), np.int64)
    wts = np.ones((n, 1))
    zero = np.zeros(n)
    norm = float(loss(x, y, tau, pol, zero, zero, grad=False))  # zero flow scores 1
    return loss, (x, y, tau, pol, idx, wts, idx, wts), norm


def _value(loss, args, theta, norm):
    return loss.linear_field(*args, theta, v_offset=1)[0] / norm


def test_recovers_translation_and_reports_its_own_loss():
    loss, args, norm = _translation_problem()
    bounds = [(-M, M), (-M, M)]
    theta, value, nit, nfev = minimize_linear_field(loss, *args, np.zeros(2), bounds, np.ones(2), norm=norm,
                                                    v_offset=1, max_iter=40)
    # measured: (5.99, -3.38), at a loss 0.2 % above the true flow's (a kink of the bilinear splat stops v;
    # seed 1 ends at (5.97, -3.92)); scipy's L-BFGS-B from zero stays at (0.28, -0.19), loss 0.984
    np.testing.assert_allclose(theta, FLOW, atol=0.7)
    assert value <= 1.005 * _value(loss, args, np.array(FLOW), norm)
    assert 0 < nit <= 40 and nfev >= nit + 1
    # the value returned is the loss at the returned parameters
    assert value == pytest.approx(_value(loss, args, theta, norm), rel=1e-12)
    assert value < 0.9  # well below zero flow's 1

    # no worse than scipy's L-BFGS-B on the same objective, from the same start
    def fun(t):
        f, g = loss.linear_field(*args, t, v_offset=1)
        return f / norm, g / norm

    ref = minimize(fun, np.zeros(2), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": 40, "ftol": 1e-5, "gtol": 1e-12})
    assert value <= ref.fun + 0.01 * abs(ref.fun)


def test_bounds_hold_and_start_is_clipped():
    loss, args, norm = _translation_problem(seed=1)
    # a box that excludes the true u = 6: the solution sits on the upper bound of u
    bounds = np.array([[-2.0, 3.0], [-M, M]])
    theta, value, _, _ = minimize_linear_field(loss, *args, np.array([10.0, 0.0]), bounds, np.ones(2),
                                               norm=norm, v_offset=1, max_iter=40)
    assert np.all(theta >= bounds[:, 0]) and np.all(theta <= bounds[:, 1])
    assert theta[0] == pytest.approx(3.0)
    assert value < _value(loss, args, np.array([3.0, FLOW[1]]), norm)  # measured v -5.1: u's error compensated
    # no iterations: the start clipped to the box, one evaluation
    theta0, value0, nit, nfev = minimize_linear_field(loss, *args, np.array([10.0, -40.0]), bounds, np.ones(2),
                                                      norm=norm, v_offset=1, max_iter=0)
    np.testing.assert_array_equal(theta0, [3.0, -M])
    assert (nit, nfev) == (0, 1)
    assert value0 == pytest.approx(_value(loss, args, theta0, norm), rel=1e-12)


def test_bad_input():
    loss, args, norm = _translation_problem()
    bounds = [(-M, M), (-M, M)]
    with pytest.raises(ValueError, match="scale needs 2 positive"):
        minimize_linear_field(loss, *args, np.zeros(2), bounds, np.ones(3), norm=norm, v_offset=1)
    with pytest.raises(ValueError, match="scale needs 2 positive"):
        minimize_linear_field(loss, *args, np.zeros(2), bounds, np.array([1.0, 0.0]), norm=norm, v_offset=1)
    with pytest.raises(ValueError, match="norm and step0 must be > 0"):
        minimize_linear_field(loss, *args, np.zeros(2), bounds, np.ones(2), norm=0.0, v_offset=1)
    with pytest.raises(ValueError, match="bounds"):
        minimize_linear_field(loss, *args, np.zeros(2), [(-M, M)], np.ones(2), norm=norm, v_offset=1)
    # what the compiled kernel would index unchecked (a channel of 10**7: a segfault before)
    x, y, tau, pol, idx, wts, _, _ = args
    bad_pol = np.full_like(pol, 10**7)
    with pytest.raises(ValueError, match="pol must hold channel indices 0 or 1"):
        minimize_linear_field(loss, x, y, tau, bad_pol, idx, wts, idx, wts, np.zeros(2), bounds, np.ones(2),
                              norm=norm, v_offset=1)
    with pytest.raises(ValueError, match=r"iv \+ v_offset must index theta's 2 entries"):
        minimize_linear_field(loss, *args, np.zeros(2), bounds, np.ones(2), norm=norm, v_offset=2)


def test_xtol_stops_at_the_first_short_backtracked_step():
    loss, args, norm = _translation_problem()
    bounds = [(-M, M), (-M, M)]

    def solve(max_iter, xtol):
        return minimize_linear_field(loss, *args, np.zeros(2), bounds, np.ones(2), norm=norm, v_offset=1,
                                     max_iter=max_iter, xtol=xtol)

    full = solve(40, 0.0)
    # an unbounded xtol stops after the first iteration whose step was backtracked, at any length
    theta, value, k, nfev = solve(40, np.inf)
    assert 1 <= k < full[2] and nfev < full[3]
    # the same path as without xtol, cut after k iterations
    cut = solve(k, 0.0)
    np.testing.assert_array_equal(theta, cut[0])
    assert (value, nfev) == (cut[1], cut[3])
    # ... and the k-th was the first to backtrack: the iterations before took one evaluation each
    assert nfev > k + 1 and solve(k - 1, 0.0)[3] == k
    # a tolerance below every step's length changes nothing
    tiny = solve(40, 1e-12)
    np.testing.assert_array_equal(tiny[0], full[0])
    assert tiny[2:] == full[2:]
    with pytest.raises(ValueError, match="xtol >= 0"):
        solve(40, -1.0)
