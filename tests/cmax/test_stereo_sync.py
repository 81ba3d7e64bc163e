"""cmax.stereo_sync: the right camera's clock offset from the correlation of the two event rates, and the
checks that refuse a clearly shifted stream (``check_stereo_file``, ``cmax solve --method stereo-egomotion``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cmax.mvsec import MvsecData, MvsecFormatError, write_mvsec_data
from cmax.stereo_sync import BIN_S, check_stereo_sync, estimate_stereo_offset, sync_note
from eval.simulator import simulate
from learned.stereo_dataset import check_stereo_file
from scripts.cli import main

T0 = 1000.0


def _rate_profile(seed: int, seconds: float) -> np.ndarray:
    """A positive rate per 1 ms bin with changes at 10-300 ms scales (events per bin, mean ~ 40)."""
    rng = np.random.default_rng(seed)
    n = round(seconds / BIN_S)
    r = np.zeros(n)
    for width in (10, 40, 150):
        k = np.ones(width) / width
        r += np.convolve(rng.normal(size=n + width), k, "valid")[:n] * np.sqrt(width)
    return 40.0 * np.exp(0.3 * r / r.std())


def _events(counts: np.ndarray, seed: int, shift_bins: int = 0, jitter: bool = True) -> np.ndarray:
    """(N, 4) MVSEC rows: ``counts[i]`` events in bin ``i + shift_bins`` (inside the bin's middle half)."""
    rng = np.random.default_rng(seed)
    bins = np.repeat(np.arange(counts.size), counts)
    frac = 0.25 + 0.5 * rng.random(bins.size) if jitter else np.full(bins.size, 0.5)
    t = np.sort(T0 + (bins + shift_bins + frac) * BIN_S)
    pol = 2.0 * rng.integers(0, 2, t.size) - 1.0
    return np.stack([rng.integers(0, 32, t.size), rng.integers(0, 24, t.size), t, pol], axis=1).astype(np.float64)


def _pair(tmp_path, name, left_rows, right_rows) -> MvsecData:
    path = tmp_path / f"{name}_data.hdf5"
    write_mvsec_data(path, {"left": {"events": left_rows, "sensor_size": (24, 32)},
                            "right": {"events": right_rows, "sensor_size": (24, 32)}})
    return path


def test_a_whole_bin_shift_of_the_same_stream_correlates_exactly(tmp_path):
    counts = np.random.default_rng(0).poisson(_rate_profile(1, 3.0))
    for shift in (0, 37, -61):
        path = _pair(tmp_path, f"same{shift}", _events(counts, 2), _events(counts, 2, shift))
        with MvsecData(path, "left") as left, MvsecData(path, "right") as right:
            est = estimate_stereo_offset(left, right)
        assert est.offset_s == pytest.approx(shift * BIN_S, abs=1e-9)
        assert est.correlation == pytest.approx(1.0, abs=1e-9)  # the filters are shift-equivariant
        assert est.lags_s[np.argmax(est.correlations)] == pytest.approx(shift * BIN_S)
        assert est.segments == 1 and est.correlations.shape == (301,)


def test_max_lag_must_be_finite_and_positive(tmp_path):
    counts = np.random.default_rng(0).poisson(_rate_profile(1, 3.0))
    path = _pair(tmp_path, "lag", _events(counts, 2), _events(counts, 2))
    with MvsecData(path, "left") as left, MvsecData(path, "right") as right:
        for bad in (np.inf, 0.0, -1.0, np.nan):  # (inf was round()'s bare OverflowError)
            with pytest.raises(ValueError, match=r"max_lag_s must be a finite number > 0 of seconds"):
                estimate_stereo_offset(left, right, max_lag_s=bad)


def test_independent_poisson_streams_of_one_rate_give_the_offset(tmp_path):
    profile = _rate_profile(3, 12.0)  # long enough for several stretches
    rng = np.random.default_rng(4)
    left = _events(rng.poisson(profile), 5)
    for shift_ms in (0, 8, 30, 60, -70):
        right = _events(rng.poisson(profile), 6, shift_ms)
        path = _pair(tmp_path, f"poisson{shift_ms}", left, right)
        with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
            est = estimate_stereo_offset(lf, rf)
            assert est.segments >= 2
            assert est.offset_s == pytest.approx(shift_ms * 1e-3, abs=2e-3)
            if abs(shift_ms) <= 40:
                assert check_stereo_sync(lf, rf).offset_s == est.offset_s  # within the tolerance: passes
                assert re.fullmatch(rf"the cameras' event rates agree within 40 ms \(estimated offset "
                                    rf"{re.escape(f'{shift_ms:+d}')} ms, correlation 0\.\d\d\)",
                                    sync_note(est, 0.04))
            else:
                with pytest.raises(MvsecFormatError, match=rf"{path.name}: davis/right/events: .*"
                                   rf"offset of {re.escape(f'{shift_ms:+d}')} ms .*not synchronised"):
                    check_stereo_sync(lf, rf)
                assert check_stereo_sync(lf, rf, tolerance_s=0.1) is not None  # a wider tolerance passes
                assert check_stereo_sync(lf, rf, tolerance_s=np.inf) is None  # off
            with pytest.raises(ValueError, match="tolerance must be > 0"):
                check_stereo_sync(lf, rf, tolerance_s=0.0)


def test_unrelated_or_short_streams_are_not_refused(tmp_path):
    rng = np.random.default_rng(7)
    a, b = _events(rng.poisson(_rate_profile(8, 6.0)), 9), _events(rng.poisson(_rate_profile(10, 6.0)), 11)
    path = _pair(tmp_path, "unrelated", a, b)
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
        est = check_stereo_sync(lf, rf)  # no error: nothing says the clocks differ
        assert est.correlation < est.required_correlation
        assert sync_note(est).startswith("the cameras' clocks could not be checked: their event rates correlate")
    assert sync_note(None).startswith("the cameras' clocks were not checked")
    short = _events(rng.poisson(_rate_profile(12, 0.6)), 13)
    path = _pair(tmp_path, "short", short, short)
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
        assert estimate_stereo_offset(lf, rf) is None  # too short for the lags and the filters


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate("indoor_flying", tmp_path_factory.mktemp("sync"), duration_s=1.5, seed=2, progress=False,
                    camera_scale=0.5)


def _shifted(src, dst, shift_s):
    cams = {}
    for name in ("left", "right"):
        with MvsecData(src, name) as d:
            ev = d.events_array(0, d.num_events)
            if name == "right":
                ev[:, 2] += shift_s
            cams[name] = {"events": ev, "sensor_size": d.sensor_size}
    write_mvsec_data(dst, cams)
    return dst


def test_a_simulated_pair_and_its_right_stream_shifted_by_50_ms(sim, tmp_path, capsys):
    assert check_stereo_file(sim["data"])[0] == (130, 173)  # the simulator's clocks agree
    with MvsecData(sim["data"], "left") as lf, MvsecData(sim["data"], "right") as rf:
        assert abs(check_stereo_sync(lf, rf).offset_s) <= 0.005
    late = _shifted(sim["data"], tmp_path / "late_data.hdf5", 0.05)
    # the spans differ by 50 ms, inside the ends' 0.1 s tolerance: only the rates see it
    with pytest.raises(MvsecFormatError, match=r"late_data.hdf5: davis/right/events: .*offset of \+5\d ms"):
        check_stereo_file(late)
    assert check_stereo_file(late, max_sync_offset_s=np.inf)[1] > 0
    out = tmp_path / "r.h5"
    args = ["solve", str(late), "--method", "stereo-egomotion", "--calib", str(sim["calib_dir"]), "--out", str(out),
            "--window-events", "100000", "--no-progress"]
    assert main(args) == 2
    assert re.search(r"--method stereo-egomotion: .*late_data.hdf5: davis/right/events: .*offset of \+5\d ms.*"
                     r"--stereo-max-offset-ms", capsys.readouterr().err)
    assert not out.exists()
    assert main([*args, "--stereo-max-offset-ms", "0"]) == 2
    assert "--stereo-max-offset-ms must be > 0" in capsys.readouterr().err
    assert main([*args, "--method", "egomotion", "--stereo-max-offset-ms", "30"]) == 2
    assert "applies to --method stereo-egomotion" in capsys.readouterr().err


def test_a_real_recording_split_in_two_is_not_refused(tmp_path):
    """The DAVIS 346 sample (one camera, 2.4 s, a 25 Hz component in its rate) split at random into a
    left and a right half: the same clock, but little common rate change survives the filters. The
    chance peaks (about 40 ms away) must not read as an offset. (One recording: it guards against a
    false refusal of this one, which the 4-sigma rule avoids and a 3-sigma one nearly did not, not the
    false-refusal rate in general.)"""
    z = np.load(Path(__file__).resolve().parents[1] / "data" / "davis346_sample.npz")
    rows = np.stack([z["x"], z["y"], z["t"] * 1e-6, np.where(z["p"], 1.0, -1.0)], axis=1).astype(np.float64)
    rows = rows[np.argsort(rows[:, 2], kind="stable")]
    half = np.random.default_rng(0).random(len(rows)) < 0.5
    path = tmp_path / "split_data.hdf5"
    write_mvsec_data(path, {"left": {"events": rows[half], "sensor_size": (260, 346)},
                            "right": {"events": rows[~half], "sensor_size": (260, 346)}})
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
        est = check_stereo_sync(lf, rf)
    assert est is not None and est.correlation < est.required_correlation  # inconclusive, so passed


def _noisy_pair(tmp_path, name, seconds, seed, shift_bins=70, noise=1.3):
    """Poisson events of one rate plus, in each camera, an independent rate of its own (``noise`` times
    as strong): the same clock up to ``shift_bins``, but correlated only in part."""
    rng = np.random.default_rng(seed)
    common = _rate_profile(40 + seed, seconds)
    left = rng.poisson(common + noise * _rate_profile(50 + seed, seconds))
    right = rng.poisson(common + noise * _rate_profile(60 + seed, seconds))
    return _pair(tmp_path, name, _events(left, 1), _events(right, 2, shift_bins))


def test_each_condition_of_a_refusal_is_needed(tmp_path):
    from cmax.stereo_sync import MARGIN, MIN_CORRELATION

    # a rate with a strong 25 ms period, shifted by exactly 60 ms: the correlation is 1 there, but
    # nearly as high at lags within the tolerance (10 and 35 ms, a whole number of periods from 60),
    # so the margin is not met and the pair passes
    t = np.arange(3000) * BIN_S
    counts = np.round(40 * (1 + 0.8 * np.sin(2 * np.pi * t / 0.025))
                      * (_rate_profile(21, 3.0) / 40) ** 0.3).astype(int)
    path = _pair(tmp_path, "periodic", _events(counts, 2), _events(counts, 2, 60))
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
        est = check_stereo_sync(lf, rf)
    assert est.offset_s == pytest.approx(0.06) and est.correlation == pytest.approx(1.0)
    assert est.correlation >= est.required_correlation and est.correlation - est.best_within(0.04) < MARGIN
    # a 70 ms shift of partly correlated rates over 2 s: a clear peak (margin met, correlation above
    # MIN_CORRELATION) but under what chance reaches over so short a recording: passes ...
    path = _noisy_pair(tmp_path, "short_noisy", 2.0, 0)
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
        est = check_stereo_sync(lf, rf)
    assert est.offset_s == pytest.approx(0.07, abs=2e-3)
    assert MIN_CORRELATION <= est.correlation < est.required_correlation
    assert est.correlation - est.best_within(0.04) >= MARGIN
    # ... while the same over 10 s (three stretches) is refused
    path = _noisy_pair(tmp_path, "long_noisy", 10.0, 0)
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf, \
            pytest.raises(MvsecFormatError, match=r"offset of \+(69|7[01]) ms"):
        check_stereo_sync(lf, rf)


def _estimate(offset_s, correlations, seconds=100.0):
    """A StereoOffset on the lags estimate_stereo_offset compares (+-150 ms in 1 ms bins), ``correlations`` a
    {lag in ms: correlation} (0 elsewhere), its offset the given one."""
    from cmax.stereo_sync import StereoOffset

    lags = (np.arange(301) - 150) * BIN_S
    corr = np.zeros(301)
    for ms, c in correlations.items():
        corr[150 + ms] = c
    return StereoOffset(offset_s, float(corr[150 + round(offset_s / BIN_S)]), lags, corr, seconds, 3)


def test_best_within_takes_the_lag_at_the_tolerance_though_its_float_is_above_it():
    """The lag of 36 bins is 0.036000000000000004 s, above the float 0.036: a tolerance of 36 ms still takes it
    (half a bin of slack), 35 ms does not."""
    est = _estimate(0.036, {36: 0.9, -36: 0.5})
    assert est.lags_s[150 + 36] > 0.036  # (the case this is about)
    assert est.best_within(0.036) == 0.9
    assert est.best_within(0.035) == 0.0
    assert _estimate(0.0, {}).best_within(-1.0) == -np.inf


def test_a_refusal_at_exactly_the_margin_and_a_note_at_exactly_the_required_correlation(tmp_path, monkeypatch):
    """``check_stereo_sync`` refuses where the correlation is MARGIN (or more) above the best within the tolerance,
    and ``sync_note`` calls a correlation of exactly the required one conclusive (both "at least")."""
    import cmax.stereo_sync as sync

    counts = np.random.default_rng(0).poisson(_rate_profile(1, 3.0))
    path = _pair(tmp_path, "any", _events(counts, 2), _events(counts, 2))
    top, near = 0.3000069000690007, 0.2000069000690007
    assert top - near == sync.MARGIN  # (exact in floats: the boundary itself)
    est = _estimate(0.1, {100: top, 0: near})
    assert est.required_correlation == sync.MIN_CORRELATION < top
    monkeypatch.setattr(sync, "estimate_stereo_offset", lambda left, right, max_lag_s: est)
    with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf, \
            pytest.raises(MvsecFormatError, match=r"offset of \+100 ms"):
        sync.check_stereo_sync(lf, rf)
    at = _estimate(0.0, {0: sync.MIN_CORRELATION})
    assert at.correlation == at.required_correlation
    assert sync_note(at).startswith("the cameras' event rates agree within 40 ms")


def test_too_few_events_on_the_left_alone_is_no_estimate(tmp_path):
    """Either camera under MIN_EVENTS (here the left one, the right one has plenty), or with no event at all: None."""
    counts = np.random.default_rng(0).poisson(_rate_profile(1, 3.0))
    full = _events(counts, 2)
    sparse = full[::100]
    assert sparse.shape[0] < 2000 < full.shape[0]
    for name, left in (("sparse", sparse), ("empty", full[:0])):
        path = _pair(tmp_path, name, left, full)
        with MvsecData(path, "left") as lf, MvsecData(path, "right") as rf:
            assert estimate_stereo_offset(lf, rf) is None, name
