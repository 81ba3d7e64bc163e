"""The rigid fit to a flow field (the 6-DoF solver's start) on exact and noisy rigid fields."""

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.motion_models import rotation_basis, translation_basis
from cmax.rigid_fit import fit_rigid_to_flow, sphere_directions

SHAPE = (260, 346)
CAM = PinholeCamera(226.0, 226.0, 173.0, 130.0, SHAPE)


def _field(w, d, rho, x, y):
    bu, bv = rotation_basis(CAM, x, y)
    au, av = translation_basis(CAM, x, y)
    return rho * (au @ d) + bu @ w, rho * (av @ d) + bv @ w


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_rigid_field_is_recovered(seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, SHAPE[1] - 1, 300)
    y = rng.uniform(0, SHAPE[0] - 1, 300)
    w = rng.normal(0, 0.02, 3)
    d = rng.normal(0, 1, 3)
    d /= np.linalg.norm(d)
    rho = rng.uniform(0.005, 0.05, 300)
    fit = fit_rigid_to_flow(CAM, x, y, *_field(w, d, rho, x, y))
    assert _angle_deg(fit.direction, d) < 0.1  # the sign too: the points lie in front of the camera
    np.testing.assert_allclose(fit.omega, w, atol=2e-4)
    np.testing.assert_allclose(fit.inverse_depth, rho, atol=2e-3)
    assert fit.rms < 0.01


def test_noisy_forward_motion_and_weights():
    rng = np.random.default_rng(5)
    x = rng.uniform(0, SHAPE[1] - 1, 400)
    y = rng.uniform(0, SHAPE[0] - 1, 400)
    w = np.array([0.002, -0.01, 0.001])
    d = np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])
    rho = rng.uniform(0.02, 0.1, 400)
    du, dv = _field(w, d, rho, x, y)
    du = du + rng.normal(0, 0.2, 400)
    dv = dv + rng.normal(0, 0.2, 400)
    fit = fit_rigid_to_flow(CAM, x, y, du, dv)
    assert _angle_deg(fit.direction, d) < 3.0
    # a corrupted half with zero weight leaves the fit to the clean half
    bad = np.arange(400) < 200
    du2 = np.where(bad, rng.normal(0, 5, 400), du)
    weights = np.where(bad, 0.0, 1.0)
    fit2 = fit_rigid_to_flow(CAM, x, y, du2, dv, weights)
    assert _angle_deg(fit2.direction, d) < 4.0
    assert _angle_deg(fit_rigid_to_flow(CAM, x, y, du2, dv).direction, d) > _angle_deg(fit2.direction, d)


def test_the_sign_and_the_rms_are_weighted():
    """``d`` and ``-d`` fit alike; the sign is the one that puts most of the *weight* in front of the camera, and
    ``rms`` is the weighted RMS of the residual ``f - rho A d - B w``. Here 60 points of weight 0.01 have their
    flow along the translation reversed (a negative inverse depth: most points by count) and 40 of weight 1 have
    it as it is; with noise, so that the residual is no zero."""
    rng = np.random.default_rng(9)
    n = 100
    x = rng.uniform(0, SHAPE[1] - 1, n)
    y = rng.uniform(0, SHAPE[0] - 1, n)
    w = np.array([0.004, -0.006, 0.002])
    d = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    rho = rng.uniform(0.01, 0.05, n)
    light = np.arange(n) < 60
    rho[light] *= -1.0
    du, dv = _field(w, d, rho, x, y)
    du, dv = du + rng.normal(0, 0.05, n), dv + rng.normal(0, 0.05, n)
    weights = np.where(light, 0.01, 1.0)
    fit = fit_rigid_to_flow(CAM, x, y, du, dv, weights)
    assert _angle_deg(fit.direction, d) < 2.0
    assert np.all(fit.inverse_depth[~light] > 0) and np.mean(fit.inverse_depth[light] < 0) > 0.9
    bu, bv = rotation_basis(CAM, x, y)
    au, av = translation_basis(CAM, x, y)
    ru = du - fit.inverse_depth * (au @ fit.direction) - bu @ fit.omega
    rv = dv - fit.inverse_depth * (av @ fit.direction) - bv @ fit.omega
    assert fit.rms == pytest.approx(np.sqrt(np.sum(weights * (ru ** 2 + rv ** 2)) / weights.sum()), rel=1e-6)
    assert fit.rms > 0.01


def test_sphere_directions_cover_the_sphere():
    """The first search's directions are unit vectors spread evenly over the sphere (a Fibonacci lattice): every
    direction lies within 0.7 of the lattice's spacing sqrt(4 pi / n) of one of them or of its opposite (d and -d
    fit alike), and they balance (mean ~ 0). The lattice's golden angle halved still made unit vectors, and
    recovered the exact fields above, with 19 % larger holes (0.78 of the spacing)."""
    rng = np.random.default_rng(4)
    probes = rng.normal(size=(20000, 3))
    probes /= np.linalg.norm(probes, axis=1, keepdims=True)
    for n in (100, 600):
        d = sphere_directions(n)
        assert d.shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
        hole = np.arccos(np.clip(np.abs(probes @ d.T).max(axis=1), -1.0, 1.0)).max()
        assert hole < 0.7 * np.sqrt(4.0 * np.pi / n)
        assert np.abs(d.mean(axis=0)).max() < 0.02  # the whole sphere, not a half (which |d . probe| would pass)
    cube = sphere_directions(26)
    assert cube.shape == (26, 3) and np.unique(np.round(cube, 12), axis=0).shape == (26, 3)


@pytest.mark.parametrize("kwargs,match", [
    (dict(n=5), "at least 6"),
    (dict(weights=-1.0), "weights"),
    (dict(nan=True), "finite"),
])
def test_bad_input(kwargs, match):
    n = kwargs.get("n", 10)
    x = np.linspace(0, 300, n)
    y = np.linspace(0, 200, n)
    du = np.zeros(n)
    if kwargs.get("nan"):
        du[0] = np.nan
    weights = None if "weights" not in kwargs else np.full(n, kwargs["weights"])
    with pytest.raises(ValueError, match=match):
        fit_rigid_to_flow(CAM, x, y, du, np.zeros(n), weights)


def test_bad_camera_and_points_are_named():
    """A camera that is none was an AttributeError inside the motion bases, 0-d points an IndexError, NaN / inf
    points numba's LinAlgError of the 3 x 3 solve ("Array must not contain infs or NaNs")."""
    x, y = np.linspace(0, 300, 10), np.linspace(0, 200, 10)
    zero = np.zeros(10)
    for bad in (None, np.eye(3)):
        with pytest.raises(TypeError, match="camera must be a cmax.camera.PinholeCamera"):
            fit_rigid_to_flow(bad, x, y, zero, zero)
    with pytest.raises(ValueError, match="1-D arrays of one length"):
        fit_rigid_to_flow(CAM, 1.0, 1.0, 1.0, 1.0)
    for value in (np.nan, np.inf):
        bad = x.copy()
        bad[3] = value
        with pytest.raises(ValueError, match="the points x, y must be finite"):
            fit_rigid_to_flow(CAM, bad, y, zero, zero)
        with pytest.raises(ValueError, match="the points x, y must be finite"):
            fit_rigid_to_flow(CAM, x, bad, zero, zero)


def test_points_that_hold_no_real_numbers_are_named():
    """Complex points or displacements lost their imaginary parts with only a ComplexWarning, bool weights (a
    mask) were read as 0 / 1 weights, strings of digits were parsed."""
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 346, 20), rng.uniform(0, 260, 20)
    du, dv = rng.normal(size=20), rng.normal(size=20)
    args = {"x": x, "y": y, "du": du, "dv": dv}
    for name in ("x", "y", "du", "dv", "weights"):
        for bad, kind in ((args.get(name, np.ones(20)) + 0.5j, "complex128"), (np.ones(20, bool), "bool"),
                          (np.full(20, "1.5"), "<U3")):
            given = {**args, "weights": None, name: bad}
            with pytest.raises(TypeError, match=f"{name} must hold real numbers, got {kind} values"):
                fit_rigid_to_flow(CAM, given["x"], given["y"], given["du"], given["dv"], given["weights"],
                                  num_directions=20, refine_rounds=0)


def test_counts_that_are_no_counts_are_named():
    """num_directions, refine_rounds and refine_steps below their least were clipped to it (0 directions made
    one), fractions truncated or range()'s TypeError, strings int()'s or a comparison's error; 10**9 rounds
    ran on long after the grid's step had underflowed to 0 (a hang). sphere_directions(0) gave no direction."""
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 346, 40), rng.uniform(0, 260, 40)
    du, dv = rng.normal(size=40), rng.normal(size=40)
    for name, least in (("num_directions", 1), ("refine_rounds", 0), ("refine_steps", 2)):
        with pytest.raises(ValueError, match=f"{name} must be >= {least}, got {least - 1}"):
            fit_rigid_to_flow(CAM, x, y, du, dv, **{name: least - 1})
        for bad in (2.5, "7", True):
            with pytest.raises(TypeError, match=f"{name} must be an integer"):
                fit_rigid_to_flow(CAM, x, y, du, dv, **{name: bad})
    for bad in (0, -3):
        with pytest.raises(ValueError, match="n must be >= 1"):
            sphere_directions(bad)
    with pytest.raises(TypeError, match="n must be an integer"):
        sphere_directions(5.5)
    # rounds past the step's underflow change nothing (and end)
    many = fit_rigid_to_flow(CAM, x, y, du, dv, num_directions=20, refine_rounds=10**9, refine_steps=3)
    some = fit_rigid_to_flow(CAM, x, y, du, dv, num_directions=20, refine_rounds=800, refine_steps=3)
    np.testing.assert_array_equal(many.direction, some.direction)
    assert sphere_directions(np.int64(26)).shape == (26, 3)
