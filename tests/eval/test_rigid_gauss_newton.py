"""benchmarks/rigid_gauss_newton.py: the Gauss-Newton terms of the rigid timestamp loss, against naive references."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.loss_kernels import TimestampLoss
from cmax.motion_models import RigidField
from cmax.patch_model import PatchGrid
from tests import naive

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from rigid_gauss_newton import gauss_newton_terms, main  # noqa: E402

H, W = 40, 52
EPS = 0.05


@pytest.fixture(scope="module")
def problem():
    """About 400 events at continuous positions, a 3 x 4 bilinear depth grid."""
    rng = np.random.default_rng(3)
    n = 400
    x = rng.uniform(8.0, W - 9.0, n)
    y = rng.uniform(8.0, H - 9.0, n)
    tau = np.sort(rng.uniform(0.0, 1.0, n))
    pol = (rng.uniform(size=n) < 0.5).astype(np.int64)
    cam = PinholeCamera(40.0, 42.0, W / 2 - 0.3, H / 2 + 0.2, (H, W))
    grid = PatchGrid((H, W), 16.0, "bilinear")
    field = RigidField(cam, x, y, grid)
    w = np.array([0.01, -0.02, 0.015])
    vel = np.array([0.3, -0.2, 0.9])
    rho = rng.uniform(0.02, 0.08, grid.grid_shape)
    # only events whose warped positions (both reference times) stay 1e-3 px off the pixel grid lines: the
    # finite differences below (steps of under 1e-4 px) then cross no kink of the bilinear weights
    u, v = field.flow(w, vel, rho)
    keep = np.ones(n, bool)
    for tr in (0.0, 1.0):
        for c in (x + (tr - tau) * u, y + (tr - tau) * v):
            keep &= np.abs(c - np.round(c)) > 1e-3
    x, y, tau, pol = x[keep], y[keep], tau[keep], pol[keep]
    return x, y, tau, pol, RigidField(cam, x, y, grid), grid, w, vel, rho


def _cell_timestamps(problem, theta) -> np.ndarray:
    """Every cell's T (both polarities and reference times), naively (tests/naive.py), at theta = (w, vel, rho)."""
    x, y, tau, pol, field, grid, *_ = problem
    u, v = field.flow(theta[:3], theta[3:6], theta[6:].reshape(grid.grid_shape))
    return np.concatenate([naive.timestamp_images(x, y, tau, pol, u, v, tr, H, W, EPS)[1].ravel() for tr in (0, 1)])


def test_loss_and_gradient_are_the_fused_kernels(problem):
    x, y, tau, pol, field, grid, w, vel, rho = problem
    loss = TimestampLoss((H, W), (0.0, 1.0), EPS, normalize=False)
    value, gw, gvel, grho = field.timestamp_loss(loss, x, y, tau, pol, w, vel, rho)
    total, g, hess, dropped = gauss_newton_terms(field, loss, x, y, tau, pol, w, vel, rho)
    assert dropped == 0 and hess.shape == (6 + grho.size,) * 2
    assert total == pytest.approx(value, rel=1e-12)
    np.testing.assert_allclose(g, np.concatenate([gw, gvel, grho.ravel()]), rtol=1e-9, atol=1e-12 * np.abs(g).max())
    theta = np.concatenate([w, vel, rho.ravel()])
    assert total == pytest.approx(float(np.sum(_cell_timestamps(problem, theta) ** 2)), rel=1e-12)


def test_hessian_is_two_jt_j_of_the_cells_timestamps(problem):
    x, y, tau, pol, field, grid, w, vel, rho = problem
    loss = TimestampLoss((H, W), (0.0, 1.0), EPS, normalize=False)
    _, g, hess, _ = gauss_newton_terms(field, loss, x, y, tau, pol, w, vel, rho)
    theta = np.concatenate([w, vel, rho.ravel()])
    h = 1e-6
    jac = np.stack([(_cell_timestamps(problem, theta + h * e) - _cell_timestamps(problem, theta - h * e)) / (2 * h)
                    for e in np.eye(theta.size)], axis=1)  # (cells, parameters)
    t = _cell_timestamps(problem, theta)
    np.testing.assert_allclose(g, 2 * jac.T @ t, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    ref = 2 * jac.T @ jac
    np.testing.assert_allclose(hess, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())
    assert np.all(np.linalg.eigvalsh(hess) > -1e-9 * np.abs(hess).max())  # a Gram matrix


def test_checks_and_quick_run(problem, capsys):
    x, y, tau, pol, field, grid, w, vel, rho = problem
    loss = TimestampLoss((H, W), (0.0, 1.0), EPS, normalize=False)
    with pytest.raises(ValueError, match=f"field's {x.size} points"):
        gauss_newton_terms(field, loss, x[:-1], y[:-1], tau[:-1], pol[:-1], w, vel, rho)
    with pytest.raises(ValueError, match="rho must have 12 entries"):
        gauss_newton_terms(field, loss, x, y, tau, pol, w, vel, rho.ravel()[:-1])
    assert main(["--quick"]) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"^\| (\d+) px \| (L-BFGS-B|LM) \| ([0-9.]+) \| (\d+) \| (\d+) \| (\d+) \|", out, re.M)
    assert [(r[0], r[1]) for r in rows] == [("64", "L-BFGS-B"), ("64", "LM"), ("32", "L-BFGS-B"), ("32", "LM")]
    assert all(float(r[2]) > 0 for r in rows) and all(int(r[4]) > 0 for r in rows if r[1] == "LM")
    assert "one GN evaluation = " in out and "GN / actual" in out
