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
    # ok of 0.5, NaN or "False" was taken as True; complex times or velocities lost their imaginary parts; a
    # string or None sigma reached numpy's isfinite
    t, v = [0.0, 1.0], [[1.0, 0, 0], [0.0, 1.0, 0]]
    for bad in ([0.5, 1.0], [np.nan, 1.0], [2, 0]):
        with pytest.raises(ValueError, match=r"ok must hold bools \(or 0 / 1\), got values"):
            smooth_velocities(t, v, bad, 1.0)
    with pytest.raises(ValueError, match="ok must hold bools, got <U5 values"):
        smooth_velocities(t, v, ["False", "True"], 1.0)
    with pytest.raises(ValueError, match="velocity must hold real numbers, got complex128"):
        smooth_velocities(t, np.array(v) + 1j, [True, True], 1.0)
    with pytest.raises(ValueError, match="t_s must hold real numbers, got <U1"):
        smooth_velocities(["0", "1"], v, [True, True], 1.0)
    for bad in ("1.0", None, True, np.array([1.0, 2.0])):
        with pytest.raises(TypeError, match="sigma_s must be a real number"):
            smooth_velocities(t, v, [True, True], bad)
    # 0 / 1 integers and floats are fine, as are integer times
    np.testing.assert_array_equal(smooth_velocities([0, 1], v, [1.0, 0.0], 10.0), v)
    # unit of "False" (or 0) was truthy or not by Python's rules: the text renormalised metric velocities
    for bad in ("False", 0, None):
        with pytest.raises(ValueError, match=f"unit must be True or False, got {bad!r}"):
            smooth_velocities(t, [[2.0, 0, 0], [2.0, 0, 0]], [True, True], 1.0, unit=bad)
    np.testing.assert_allclose(smooth_velocities(t, [[2.0, 0, 0], [2.0, 0, 0]], [True, True], 1.0,
                                                 unit=np.bool_(False)), [[2.0, 0, 0], [2.0, 0, 0]])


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
    # a reserved attribute name is named with the file, as the docstring says of every reserved name
    with pytest.raises(ResultFileError, match=r"r\.h5: attribute name 'format_version' is reserved"):
        update_result(path, attrs={"format_version": 2})
    assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))  # nothing half-written
    update_result(path, {"x": np.arange(6.0)}, {"note": {"a": 1}})
    r = read_result(path)
    np.testing.assert_array_equal(r.extras["x"], np.arange(6.0))
    assert r.attrs["note"] == {"a": 1} and r.attrs["linear_velocity_unit"] == "m/s"
    assert read_result(path, load_flow=False, extras=("x",)).extras.keys() == {"x"}


def test_update_result_rewrites_single_windows_of_flow_and_loss(tmp_path):
    path, res = _result(tmp_path / "r.h5")
    flow = np.full((2, 4, 5), 7.0, np.float32)
    update_result(path, rows=iter([("flow_px_per_s", 2, flow), ("loss_after", 2, 0.125), ("loss_after", 4, 0.25)]))
    r = read_result(path)
    np.testing.assert_array_equal(r.flow_px_per_s[2], flow)
    np.testing.assert_array_equal(np.delete(r.flow_px_per_s, 2, axis=0), np.delete(res.flow_px_per_s, 2, axis=0))
    np.testing.assert_array_equal(r.loss_after, [0.5, 0.5, 0.125, 0.5, 0.25, 0.5])
    before = path.read_bytes()
    with pytest.raises(ResultFileError, match="cannot be rewritten by window"):
        update_result(path, rows=[("status", 0, "ok")])
    with pytest.raises(ResultFileError, match=r"window 1 of shape \(2, 4\)"):
        update_result(path, rows=[("flow_px_per_s", 1, np.zeros((2, 4)))])
    with pytest.raises(ResultFileError, match="window 6 of shape"):
        update_result(path, rows=[("loss_after", 6, 1.0)])
    assert path.read_bytes() == before and not list(tmp_path.glob(".*.tmp"))
    # extras computed from what the rows did: called after the rows are written
    seen = []

    def rows():
        seen.append(1)
        yield "loss_after", 0, 0.75

    update_result(path, lambda: {"n_rows": np.full(6, len(seen))}, rows=rows())
    r = read_result(path)
    assert r.loss_after[0] == 0.75 and np.all(r.extras["n_rows"] == 1)


def test_refined_from_the_mean_keeps_a_window_only_within_the_loss_tolerance(tmp_path):
    """``refine``: each ok window is refined from (its own rotation, the mean velocity); the answer replaces
    the window's motion, loss and flow only where its loss is at most 2 % above the window's own (0.5)."""
    path, res = _result(tmp_path / "r.h5")
    v, w = res.extras["linear_velocity"], res.extras["angular_velocity_rad_per_s"]
    mean = smooth_velocities(0.5 * (res.t0_s + res.t1_s), v, res.ok, 0.1)
    calls = []
    losses = {0: 0.4, 1: 0.509, 2: 0.511, 3: None}  # 3: no lower point from the start; 4: the default below

    def refine(k, omega, velocity):
        calls.append(k)
        np.testing.assert_array_equal(omega, w[k])  # its own rotation ...
        np.testing.assert_allclose(velocity, mean[k])  # ... and the neighbours' mean velocity
        loss = losses.get(k, 0.45)
        if loss is None:
            return None
        return omega + 1.0, velocity * 2.0, loss, np.full((2, 4, 5), float(k), np.float32)

    smooth_result_velocities(path, 0.1, refine=refine)
    assert calls == [0, 1, 2, 3, 4]  # the ok windows (the last is no_motion)
    r = read_result(path)
    kept = np.array([1, 1, 0, 0, 1, -1])
    np.testing.assert_array_equal(r.extras["smoothing_refined"], kept)
    took = kept == 1
    np.testing.assert_allclose(r.extras["linear_velocity"][took], 2.0 * mean[took])
    np.testing.assert_array_equal(r.extras["linear_velocity"][~took], v[~took])
    np.testing.assert_allclose(r.extras["angular_velocity_rad_per_s"][took], w[took] + 1.0)
    np.testing.assert_array_equal(r.extras["angular_velocity_rad_per_s"][~took], w[~took])
    np.testing.assert_array_equal(r.loss_after, [0.4, 0.509, 0.5, 0.5, 0.45, 0.5])
    for k in range(6):
        np.testing.assert_array_equal(r.flow_px_per_s[k], np.full((2, 4, 5), float(k)) if took[k]
                                      else res.flow_px_per_s[k])
    np.testing.assert_array_equal(r.extras["angular_velocity_per_window"], w)
    np.testing.assert_array_equal(r.extras["loss_after_per_window"], res.loss_after)
    np.testing.assert_array_equal(r.extras[RAW_KEY], v)
    post = r.attrs["post_processing"]
    assert post["velocity_smoothing_refined"] and post["velocity_smoothing_max_loss_increase"] == 0.02
    # again with the same settings (a resume of the finished run): done already, the file untouched
    calls.clear()
    before = path.read_bytes()
    smooth_result_velocities(path, 0.1, refine=refine)
    assert calls == [] and path.read_bytes() == before
    # other settings, or plain smoothing, would leave the changed rotations and flows behind: refused
    for kwargs in ({"refine": refine, "sigma_s": 0.2}, {"sigma_s": 0.1}):
        with pytest.raises(ValueError, match="already refined from their neighbours' mean"):
            smooth_result_velocities(path, **kwargs)
    assert path.read_bytes() == before
    mono, _ = _result(tmp_path / "m.h5", unit="unit vector (direction only; monocular scale |v| = 1)")
    with pytest.raises(ValueError, match="needs metric velocities"):
        smooth_result_velocities(mono, 0.1, refine=refine)


def test_a_window_whose_refinement_fails_keeps_its_own_answer(tmp_path):
    path, res = _result(tmp_path / "r.h5")

    def refine(k, omega, velocity):
        if k == 1:
            raise FloatingPointError("no finite loss")
        return omega, velocity, 0.1, np.zeros((2, 4, 5), np.float32)

    with pytest.warns(RuntimeWarning, match="window 1: the refinement from the neighbours' mean failed"):
        smooth_result_velocities(path, 0.1, refine=refine)
    r = read_result(path)
    np.testing.assert_array_equal(r.extras["smoothing_refined"], [1, 0, 1, 1, 1, -1])
    np.testing.assert_array_equal(r.extras["linear_velocity"][1], res.extras["linear_velocity"][1])
    np.testing.assert_array_equal(r.flow_px_per_s[1], res.flow_px_per_s[1])
    assert r.loss_after[1] == 0.5 and r.loss_after[0] == 0.1


class _ScaledRefine:
    """A picklable stand-in for the stereo solver's refinement (the worker processes get copies)."""

    def __call__(self, k, omega, velocity):
        if k == 3:
            raise FloatingPointError("no finite loss")
        return omega * 0.5, velocity * 3.0, 0.49, np.full((2, 4, 5), float(k), np.float32)


def test_refined_in_worker_processes_as_in_one(tmp_path):
    one, _ = _result(tmp_path / "one.h5")
    two, _ = _result(tmp_path / "two.h5")
    with pytest.warns(RuntimeWarning, match="window 3: the refinement .* failed .*FloatingPointError"):
        smooth_result_velocities(one, 0.1, refine=_ScaledRefine())
    with pytest.warns(RuntimeWarning, match="window 3: the refinement .* failed .*FloatingPointError"):
        smooth_result_velocities(two, 0.1, refine=_ScaledRefine(), jobs=2)
    a, b = read_result(one), read_result(two)
    np.testing.assert_array_equal(a.extras["smoothing_refined"], [1, 1, 1, 0, 1, -1])
    for key in ("linear_velocity", "angular_velocity_rad_per_s", "smoothing_refined"):
        np.testing.assert_array_equal(b.extras[key], a.extras[key])
    np.testing.assert_array_equal(b.flow_px_per_s, a.flow_px_per_s)
    np.testing.assert_array_equal(b.loss_after, a.loss_after)


def test_result_file_settings_are_real_numbers_checked_before_the_file_is_read(tmp_path):
    """max_loss_increase=True was taken as a tolerance of 100 % (and recorded as 1.0), inf took any refined
    answer, a string reached a raw '>=' TypeError; a None sigma_s failed in float() without its name."""
    path, _ = _result(tmp_path / "r.h5")
    before = path.read_bytes()
    refine = lambda k, omega, velocity: None  # noqa: E731
    for kwargs, error, match in (({"max_loss_increase": True}, TypeError, "max_loss_increase must be a real number"),
                                 ({"max_loss_increase": "0.02"}, TypeError, "max_loss_increase must be a real number"),
                                 ({"max_loss_increase": np.inf}, ValueError, "max_loss_increase must be a finite"),
                                 ({"max_loss_increase": -0.1}, ValueError, "max_loss_increase must be a finite"),
                                 ({"sigma_s": None}, TypeError, "sigma_s must be a real number"),
                                 ({"sigma_s": "0.1"}, TypeError, "sigma_s must be a real number"),
                                 ({"sigma_s": 0.0}, ValueError, "sigma_s must be a positive number"),
                                 ({"unit": "False"}, ValueError, r"unit must be True, False or None \(the file's")):
        with pytest.raises(error, match=match):
            smooth_result_velocities(path, **{"sigma_s": 0.1, **kwargs}, refine=refine)
        with pytest.raises(error, match=match):
            smooth_result_velocities(tmp_path / "missing.h5", **{"sigma_s": 0.1, **kwargs})
    assert path.read_bytes() == before
    smooth_result_velocities(path, 1, refine=refine, max_loss_increase=0)  # (ints: fine)
    assert read_result(path).attrs["post_processing"]["velocity_smoothing_max_loss_increase"] == 0.0


def test_the_window_edges_of_the_mean_by_hand():
    """By hand (sigma 1 s): a window exactly 3 sigma away takes part (weight exp(-4.5)); a window without a finite
    centre neither takes part nor changes; unit directions whose mean is zero keep their own."""
    t = np.array([0.0, 3.0, np.nan, 10.0, 10.0])
    v = np.array([[1.0, 0, 0], [0, 1.0, 0], [5.0, 5.0, 5.0], [1.0, 0, 0], [-1.0, 0, 0]])
    out = smooth_velocities(t, v, np.ones(5, bool), 1.0)
    g = np.exp(-4.5)
    np.testing.assert_allclose(out[0], [1 / (1 + g), g / (1 + g), 0.0])
    np.testing.assert_allclose(out[1], [g / (1 + g), 1 / (1 + g), 0.0])
    np.testing.assert_array_equal(out[2], v[2])  # NaN centre: its own velocity, and no weight for the others
    np.testing.assert_array_equal(out[3:], [[0.0, 0, 0], [0.0, 0, 0]])  # opposite metric velocities: mean zero
    unit = smooth_velocities(t, v, np.ones(5, bool), 1.0, unit=True)
    np.testing.assert_array_equal(unit[3:], v[3:])  # a zero mean has no direction: each keeps its own
    np.testing.assert_allclose(np.linalg.norm(unit[:2], axis=1), 1.0)


def test_a_refined_loss_exactly_at_the_tolerance_is_kept(tmp_path):
    """``loss_after`` at most ``max_loss_increase`` above the window's own: a loss exactly at the bound is kept."""
    path, res = _result(tmp_path / "r.h5")
    bound = 0.5 * (1.0 + 0.02)

    def refine(k, omega, velocity):
        loss = bound if k == 0 else np.nextafter(bound, 1.0)  # window 0 at the bound, the others just above
        return omega, velocity, loss, np.zeros((2, 4, 5), np.float32)

    smooth_result_velocities(path, 0.1, refine=refine)
    r = read_result(path, load_flow=False)
    np.testing.assert_array_equal(r.extras["smoothing_refined"], [1, 0, 0, 0, 0, -1])
    assert r.loss_after[0] == bound
