"""Temporal smoothing of per-window linear velocities: against a naive reference, and on result files."""

import numpy as np
import pytest

from cmax.result_file import ResultFileError, SolveResult, read_result, update_result, write_result
from cmax.velocity_smoothing import RAW_KEY, smooth_result_velocities, smooth_velocities


def _naive(t, v, ok, sigma, unit):
    out = v.copy()
    for k in range(len(t)):
        if not ok[k] or not np.all(np.isfinite(v[k])):
            continue
        num, den = np.zeros(3), 0.0
        for j in range(len(t)):
            if ok[j] and np.all(np.isfinite(v[j])) and abs(t[j] - t[k]) <= 3 * sigma:
                g = np.exp(-((t[j] - t[k]) ** 2) / (2 * sigma**2))
                num, den = num + g * v[j], den + g
        out[k] = num / den
        if unit:
            out[k] /= np.linalg.norm(out[k])
    return out


def test_matches_the_naive_weighted_mean():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 2, 40))
    v = rng.normal(size=(40, 3))
    ok = rng.random(40) > 0.2
    v[3] = np.nan  # a flagged window's NaN takes no part and stays
    ok[3] = True
    for unit in (False, True):
        got = smooth_velocities(t, v, ok, 0.15, unit=unit)
        np.testing.assert_allclose(got, _naive(t, v, ok, 0.15, unit), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(got[~ok], v[~ok])
    assert np.all(np.isnan(got[3]))
    # a constant velocity is a fixed point; a tiny sigma leaves each window alone
    const = np.tile([0.3, -0.1, 2.0], (40, 1))
    np.testing.assert_allclose(smooth_velocities(t, const, ok, 0.5), const, rtol=1e-12)
    np.testing.assert_array_equal(smooth_velocities(t, v, ok, 1e-9)[ok], v[ok])


def test_noise_of_a_slowly_turning_velocity_falls():
    """A velocity turning by 20 deg per second, sampled every 0.125 s with 5 deg of direction noise per
    window: the smoothed directions are closer to the truth on average (the issue's ARPE, in degrees)."""
    rng = np.random.default_rng(1)
    t = np.arange(48) * 0.125
    a = np.radians(20.0) * t
    truth = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1)
    noisy = truth + rng.normal(scale=np.tan(np.radians(5.0)) / np.sqrt(2), size=truth.shape) * [1, 1, 0]
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)

    def arpe(v):
        return np.degrees(np.arccos(np.clip(np.sum(v * truth, axis=1), -1, 1))).mean()

    smoothed = smooth_velocities(t, noisy, np.ones(48, bool), 0.2, unit=True)
    assert arpe(smoothed) < 0.6 * arpe(noisy)
    np.testing.assert_allclose(np.linalg.norm(smoothed, axis=1), 1.0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="sigma_s must be a positive"):
        smooth_velocities([0.0], [[1.0, 0, 0]], [True], 0.0)
    with pytest.raises(ValueError, match=r"need t_s \(K,\), velocity \(K, 3\)"):
        smooth_velocities([0.0, 1.0], [[1.0, 0, 0]], [True, True], 0.1)


def _result(path, k=6, unit="m/s", extras=None):
    rng = np.random.default_rng(2)
    v = rng.normal(size=(k, 3))
    res = SolveResult(np.arange(k) * 0.1, np.arange(k) * 0.1 + 0.05, rng.normal(size=(k, 2, 4, 5)).astype(np.float32),
                      np.ones(k), np.full(k, 0.5), np.zeros(k), np.zeros(k, np.int64), np.full(k, 100),
                      ("ok",) * (k - 1) + ("no_motion",), (4, 5), None, None,
                      extras if extras is not None else {"linear_velocity": v,
                                                         "angular_velocity_rad_per_s": rng.normal(size=(k, 3))},
                      {"method": "stereo_egomotion", "linear_velocity_unit": unit})
    return write_result(path, res), res


def test_result_file_in_place_twice_is_once(tmp_path):
    path, res = _result(tmp_path / "r.h5")
    smooth_result_velocities(path, 0.1)
    once = read_result(path)
    v = res.extras["linear_velocity"]
    centres = 0.5 * (res.t0_s + res.t1_s)
    np.testing.assert_allclose(once.extras["linear_velocity"], smooth_velocities(centres, v, res.ok, 0.1))
    np.testing.assert_array_equal(once.extras[RAW_KEY], v)
    np.testing.assert_array_equal(once.extras["angular_velocity_rad_per_s"], res.extras["angular_velocity_rad_per_s"])
    assert once.attrs["post_processing"]["velocity_smoothing_sigma_s"] == 0.1 and once.status == res.status
    assert once.attrs["method"] == "stereo_egomotion"  # the file's other settings kept
    np.testing.assert_array_equal(once.flow_px_per_s, res.flow_px_per_s)
    smooth_result_velocities(path, 0.1)  # from the kept per-window velocities again: the same file contents
    twice = read_result(path)
    np.testing.assert_array_equal(twice.extras["linear_velocity"], once.extras["linear_velocity"])
    # a monocular file's unit directions stay unit
    mono, _ = _result(tmp_path / "m.h5", unit="unit vector (direction only; monocular scale |v| = 1)")
    smooth_result_velocities(mono, 0.3)
    m = read_result(mono)
    np.testing.assert_allclose(np.linalg.norm(m.extras["linear_velocity"][m.ok], axis=1), 1.0)
    rot, _ = _result(tmp_path / "rot.h5", extras={"angular_velocity_rad_per_s": np.zeros((6, 3))})
    with pytest.raises(ValueError, match="no linear_velocity to smooth"):
        smooth_result_velocities(rot, 0.1)


def test_update_result_checks_names_and_window_counts(tmp_path):
    path, res = _result(tmp_path / "r.h5")
    before = path.read_bytes()
    with pytest.raises(ResultFileError, match="reserved or invalid"):
        update_result(path, {"status": np.zeros(6)})
    with pytest.raises(ResultFileError, match=r"extra array x has shape \(5,\), expected first dimension 6"):
        update_result(path, {"x": np.zeros(5)})
    assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))  # nothing half-written
    update_result(path, {"x": np.arange(6.0)}, {"note": {"a": 1}})
    r = read_result(path)
    np.testing.assert_array_equal(r.extras["x"], np.arange(6.0))
    assert r.attrs["note"] == {"a": 1} and r.attrs["linear_velocity_unit"] == "m/s"
    assert read_result(path, load_flow=False, extras=("x",)).extras.keys() == {"x"}
