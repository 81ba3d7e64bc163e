"""cmax.patch_scores: the per-patch scores of candidate fields (their input checks; the scores themselves are
checked against the timestamp loss in tests/cmax/test_patch_flow.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cmax.patch_scores import affine_patch_scores, constant_patch_scores, patch_scores

SHAPE = (20, 30)


def _events(n=200, seed=0):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(2, 27, n), rng.uniform(2, 17, n)
    return x, y, rng.uniform(0, 1, n), rng.integers(0, 2, n), rng.integers(0, 3, n)


def test_a_nan_field_is_refused_not_scored_best():
    """An event warped by a NaN flow lands in no cell and adds nothing to its patch's score: a NaN candidate scored
    0 on every patch, better than every real field, and a search took it."""
    x, y, tau, pol, owner = _events()
    n = x.shape[0]
    rng = np.random.default_rng(1)
    u, v = rng.normal(0, 1, (2, n)), rng.normal(0, 1, (2, n))
    flows = rng.normal(0, 1, (2, 2))
    dirs = rng.normal(0, 1, (2, n))
    calls = {
        "u": lambda bad: patch_scores(x, y, tau, pol, bad, v, owner, 3, SHAPE, 0.05),
        "v": lambda bad: patch_scores(x, y, tau, pol, u, bad, owner, 3, SHAPE, 0.05),
        "flows": lambda bad: constant_patch_scores(x, y, tau, pol, bad, owner, 3, SHAPE, 0.05),
        "base_u": lambda bad: affine_patch_scores(x, y, tau, pol, bad, v[0], dirs, dirs, [0.0, 1.0], 1.0, owner, 3,
                                                  SHAPE, 0.05),
        "dir_v": lambda bad: affine_patch_scores(x, y, tau, pol, u[0], v[0], dirs, bad, [0.0, 1.0], 1.0, owner, 3,
                                                 SHAPE, 0.05),
        "coefs": lambda bad: affine_patch_scores(x, y, tau, pol, u[0], v[0], dirs, dirs, bad, 1.0, owner, 3,
                                                 SHAPE, 0.05),
    }
    good = {"u": u, "v": v, "flows": flows, "base_u": u[0], "dir_v": dirs, "coefs": np.array([0.0, 1.0])}
    for name, call in calls.items():
        scores = call(good[name])
        assert np.all(np.isfinite(scores)) and np.all(scores.sum(axis=-1) > 0), name
        bad = good[name].copy()
        if name == "u":
            bad[0] = np.nan  # the whole first field
        else:
            bad.flat[0] = np.nan
        with pytest.raises(ValueError, match=f"^{name} must be finite"):
            call(bad)
    with pytest.raises(ValueError, match="^scale must be finite"):
        affine_patch_scores(x, y, tau, pol, u[0], v[0], dirs, dirs, [0.0, 1.0], np.inf, owner, 3, SHAPE, 0.05)


def test_what_int_would_have_truncated_and_a_bad_eps_are_refused():
    """int() truncated a canvas of 19.9 rows to 19 (and its events in the last row were scored against a canvas
    they lie outside) and a pol of 0.5 to channel 0; a negative eps could make S1 + eps 0, a NaN one every score
    NaN."""
    x, y, tau, pol, owner = _events()
    n = x.shape[0]
    u = v = np.zeros((1, n))
    flows = np.zeros((1, 2))
    calls = {"patch": lambda *a: patch_scores(*a[:4], u, v, owner, 3, a[4], a[5]),
             "constant": lambda *a: constant_patch_scores(*a[:4], flows, owner, 3, a[4], a[5]),
             "affine": lambda *a: affine_patch_scores(*a[:4], u[0], v[0], u, v, [0.0], 1.0, owner, 3, a[4], a[5])}
    for call in calls.values():
        ok = call(x, y, tau, pol, SHAPE, 0.05)
        np.testing.assert_array_equal(call(x, y, tau, pol.astype(float), (20.0, np.int64(30)), 0.05), ok)
        np.testing.assert_array_equal(call(x, y, tau, pol, SHAPE, 0.0) >= 0, True)
        for shape in ((19.9, 30), (20, 30, 3), (0, 30), (20,)):
            with pytest.raises(ValueError, match="shape must be two positive whole numbers"):
                call(x, y, tau, pol, shape, 0.05)
        for eps in (-0.05, np.nan, np.inf):
            with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
                call(x, y, tau, pol, SHAPE, eps)
        half = pol.astype(float)
        half[3] = 0.5
        with pytest.raises(ValueError, match="pol must hold channel indices 0 or 1, got fractional"):
            call(x, y, tau, half, SHAPE, 0.05)
