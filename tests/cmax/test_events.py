"""cmax.events: constructors, converters, slicing, windows, and bad input (each an EventsError)."""

from __future__ import annotations

import os
import re
import warnings
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from cmax import events as E
from cmax.events import Events, EventsError

DATA = Path(__file__).resolve().parents[1] / "data" / "davis346_sample.npz"


def _arrays(n: int = 10, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 30, n)
    y = rng.uniform(0, 20, n)
    t = np.sort(rng.uniform(0, 1, n))
    p = rng.choice([-1, 1], n)
    return x, y, t, p


def _check_dtypes(ev: Events) -> None:
    assert ev.x.dtype == np.float32 and ev.y.dtype == np.float32
    assert ev.t.dtype == np.float64 and ev.p.dtype == np.int8
    assert set(np.unique(ev.p)).issubset({-1, 1})


# ---------------------------------------------------------------- constructors


def test_from_arrays_converts_and_is_read_only():
    x, y, t, p = _arrays()
    ev = E.from_arrays(x, y, t, p, sensor_size=(20, 30))
    _check_dtypes(ev)
    assert len(ev) == 10 and ev.sensor_size == (20, 30)
    np.testing.assert_array_equal(ev.x, x.astype(np.float32))
    np.testing.assert_array_equal(ev.t, t)
    np.testing.assert_array_equal(ev.p, p)
    assert ev.duration_s == pytest.approx(t[-1] - t[0])
    # two events have a duration, one or none 0
    assert ev.slice_index(3, 5).duration_s == pytest.approx(t[4] - t[3]) and t[4] > t[3]
    assert ev.slice_index(3, 4).duration_s == 0.0 and ev.slice_index(3, 3).duration_s == 0.0
    with pytest.raises(ValueError):
        ev.x[0] = 1.0  # read-only
    with pytest.raises(AttributeError):
        ev.x = ev.y  # frozen
    assert "n=10" in repr(ev)


def test_from_arrays_time_units():
    t_us = np.array([1_000_000, 1_000_250, 1_002_000], dtype=np.int64)
    ev = E.from_arrays([0, 1, 2], [0, 0, 0], t_us, [1, 0, 1])
    np.testing.assert_allclose(ev.t, [1.0, 1.00025, 1.002], rtol=0, atol=1e-12)  # integer t = microseconds
    np.testing.assert_array_equal(ev.p, [1, -1, 1])
    ev_ms = E.from_arrays([0, 1], [0, 0], np.array([5, 7]), [1, 1], time_unit="ms")
    np.testing.assert_allclose(ev_ms.t, [0.005, 0.007])
    ev_ns = E.from_arrays([0], [0], np.array([3_000_000_000]), [1], time_unit="ns")
    assert ev_ns.t[0] == pytest.approx(3.0)
    ev_s = E.from_arrays([0], [0], np.array([2.5]), [1])  # floating t = seconds
    assert ev_s.t[0] == 2.5
    with pytest.raises(EventsError, match="unknown time unit"):
        E.from_arrays([0], [0], [1], [1], time_unit="minutes")


def test_timedelta_times_are_read_in_their_own_unit():
    """numpy counts timedelta64 an integer dtype: its values were taken as microseconds whatever its unit
    (10 ms became 10 us; a structured array's t in nanoseconds, 1000x too late)."""
    ev = E.from_arrays([0, 1], [0, 0], np.array([10, 20], "timedelta64[ms]"), [1, 1])
    np.testing.assert_allclose(ev.t, [0.010, 0.020], rtol=1e-15)
    a = np.zeros(2, dtype=[("x", "u2"), ("y", "u2"), ("t", "m8[ns]"), ("p", "u1")])
    a["t"] = [1000, 2500]
    np.testing.assert_allclose(E.from_structured(a).t, [1e-6, 2.5e-6], rtol=1e-15)
    with pytest.raises(EventsError, match="carries its own unit"):
        E.from_arrays([0], [0], np.array([1], "timedelta64[us]"), [1], time_unit="ms")
    for dtype in ("timedelta64", "timedelta64[M]"):
        with pytest.raises(EventsError, match="needs a unit of fixed length"):
            E.from_arrays([0], [0], np.array([1], dtype), [1])
    with pytest.raises(EventsError, match="NaN/inf"):
        E.from_arrays([0, 1], [0, 0], np.array([1, "NaT"], "timedelta64[us]"), [1, 1])


def test_times_centuries_past_now_in_the_assumed_unit_are_refused(tmp_path):
    """Integer epoch nanoseconds were read as microseconds (50,000 years after 1970, no error); times that
    the unit assumed for their dtype puts beyond MAX_GUESSED_TIME_S are refused, naming the unit they fit;
    a time_unit given reads them, and microsecond and second clocks of now are read as before."""
    t_ns = 1_600_000_000_000_000_000 + np.array([0, 250_000, 2_000_000], dtype=np.int64)
    with pytest.raises(EventsError) as info:
        E.from_arrays([0, 1, 2], [0, 0, 0], t_ns, [1, 0, 1])
    assert str(info.value) == (
        "t: times up to 1.6e+18, read as us (the unit assumed for integers), reach 1.6e+12 s, 50,701 years after "
        "1970: they are in another unit; as ns they reach 1.6e+09 s (the year 2021): give the unit "
        "(time_unit='ns'; cmax solve --time-unit ns)")
    ev = E.from_arrays([0, 1, 2], [0, 0, 0], t_ns, [1, 0, 1], time_unit="ns")
    np.testing.assert_allclose(ev.t - 1.6e9, [0.0, 2.5e-4, 2e-3], atol=1e-6)
    with pytest.raises(EventsError, match=r"read as s \(the unit assumed for floating-point times\).*as us they "
                                          r"reach 1\.7e\+09 s"):
        E.from_arrays([0], [0], np.array([1.7e15]), [1])  # float microseconds
    path = tmp_path / "ns.npz"
    np.savez(path, t=t_ns, x=np.array([0, 1, 2]), y=np.zeros(3), p=np.ones(3))
    with pytest.raises(EventsError, match=f"^{re.escape(str(path))}: t: times up to 1.6e\\+18, read as us"):
        E.load_npz(path)
    assert E.load_npz(path, time_unit="ns").t[0] == pytest.approx(1.6e9)
    # microseconds and seconds of a clock of now, the largest times either reads (int64), still fine
    assert E.from_arrays([0], [0], np.array([1_589_163_147_368_868]), [1]).t[0] == pytest.approx(1589163147.368868)
    assert E.from_arrays([0], [0], np.array([1.7e9]), [1]).t[0] == 1.7e9
    assert E.from_arrays([0], [0], np.array([10**17]), [1]).t[0] == pytest.approx(1e11)  # the limit itself
    with pytest.raises(EventsError, match="give their unit"):  # no finer unit fits: none is named
        E.from_arrays([0], [0], np.array([1e30]), [1])
    assert E.load_npz(DATA).t[0] == pytest.approx(1589163147.368868)  # the bundled recording, microseconds


def test_the_unit_check_reads_the_times_without_copying_them():
    """The check of the guessed unit made a float64 copy of the times, its absolute value and its finite part: the
    reading's memory tripled (a 100M-event .npz: 2.4 GB more) and integer times took 20 times as long. Beyond the
    float64 seconds themselves it now holds nothing of the file's size; the NaN and inf it skips as before."""
    import tracemalloc

    n = 2_000_000
    for t in (1_589_163_147_368_868 + np.arange(n, dtype=np.int64), 1.5e9 + np.arange(n) * 1e-6):
        tracemalloc.start()
        try:
            E._convert_time(t, None)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 1.25 * 8 * n, (t.dtype, peak)  # the float64 seconds (8 bytes each), and little more
    with pytest.raises(EventsError, match=r"times up to 1\.7e\+15, read as s"):  # the finite ones, NaN and inf apart
        E._convert_time(np.array([np.nan, -np.inf, 1.7e15, np.inf, 3.0]), None)
    assert E._convert_time(np.array([np.nan, np.nan]), None).shape == (2,)


def test_from_mvsec():
    x, y, t, p = _arrays(8)
    arr = np.stack([x, y, t, p.astype(float)], axis=1)
    ev = E.from_mvsec(arr, sensor_size=(20, 30))
    _check_dtypes(ev)
    np.testing.assert_array_equal(ev.t, t)
    np.testing.assert_array_equal(ev.p, p)
    np.testing.assert_allclose(ev.y, y.astype(np.float32))
    assert E.from_mvsec(arr).sensor_size == (260, 346)  # the DAVIS 346 default
    with pytest.raises(EventsError, match=r"shape \(N, 4\)"):
        E.from_mvsec(arr[:, :3])
    with pytest.raises(EventsError, match=r"shape \(N, 4\)"):
        E.from_mvsec(arr.ravel())
    # a transposed (4, N) array, and a structured one, are named as such (the bare shape was all the error said)
    with pytest.raises(EventsError, match=re.escape(f"got (4, {len(arr)}) (transposed: one row per field x, y, t, p; "
                                                    f"store its transpose, shape ({len(arr)}, 4))")):
        E.from_mvsec(arr.T)
    rows = np.zeros(3, [("x", "f8"), ("y", "f8"), ("t", "f8"), ("p", "f8")])
    with pytest.raises(EventsError, match=re.escape("got (3,) (a structured array: read it with from_structured)")):
        E.from_mvsec(rows)
    assert E.mvsec_shape_hint((4, 4)) == "" and E.mvsec_shape_hint((5, 3)) == ""  # (a (4, 4) is no sign of it)


def test_from_mvsec_refuses_times_that_are_no_seconds():
    """from_mvsec's layout fixes the unit (seconds), so from_arrays made no check of a guessed one: epoch microseconds
    in the time column were taken as seconds 50 million years after 1970, every window a million times too long,
    though the MVSEC reader refuses them. from_mvsec refuses them too, naming the unit they fit."""
    t_us = 1.589e15 + np.arange(5) * 1000.0
    rows = np.stack([np.zeros(5), np.zeros(5), t_us, np.ones(5)], axis=1)
    with pytest.raises(EventsError, match=r"^MVSEC events: t \(column 2\) reach 1\.59e\+15 s, 50,352,372 years "
                                          r"after 1970; as us they reach 1\.589e\+09 s \(the year 2020\): the \(N, 4\) "
                                          r"layout holds seconds"):
        E.from_mvsec(rows)
    rows[:, 2] *= 1e-6
    np.testing.assert_allclose(E.from_mvsec(rows).t, t_us * 1e-6)


@pytest.mark.parametrize("pol_dtype, pol_values", [
    (np.bool_, [True, False, True, True]),
    (np.uint8, [1, 0, 1, 1]),
    (np.int8, [1, -1, 1, 1]),
    (np.int16, [1, -1, 1, 1]),
])
def test_from_structured_polarity_encodings(pol_dtype, pol_values):
    dtype = np.dtype([("t", np.int64), ("x", np.uint16), ("y", np.uint16), ("p", pol_dtype)])
    arr = np.zeros(4, dtype=dtype)
    arr["t"] = [100, 200, 200, 350]  # integer microseconds
    arr["x"] = [0, 5, 9, 3]
    arr["y"] = [1, 2, 3, 4]
    arr["p"] = pol_values
    ev = E.from_structured(arr, sensor_size=(5, 10))
    _check_dtypes(ev)
    np.testing.assert_array_equal(ev.p, [1, -1, 1, 1])
    np.testing.assert_allclose(ev.t, [100e-6, 200e-6, 200e-6, 350e-6], rtol=1e-12)
    np.testing.assert_array_equal(ev.x, [0, 5, 9, 3])


def test_from_structured_aliases_and_errors():
    dtype = np.dtype([("timestamp", np.float64), ("x", np.float32), ("y", np.float32), ("polarity", np.int8)])
    arr = np.zeros(2, dtype=dtype)
    arr["timestamp"] = [0.5, 0.6]
    arr["polarity"] = [1, -1]
    ev = E.from_structured(arr)
    np.testing.assert_array_equal(ev.t, [0.5, 0.6])
    np.testing.assert_array_equal(ev.p, [1, -1])
    no_p = np.zeros(2, dtype=[("t", np.float64), ("x", np.float32), ("y", np.float32)])
    with pytest.raises(EventsError, match="lacks field 'p'"):
        E.from_structured(no_p)
    with pytest.raises(EventsError, match="structured array"):
        E.from_structured(np.zeros((3, 4)))


def test_from_structured_takes_columns_by_name(tmp_path):
    """A mapping of columns (a dict, a pandas DataFrame, a DSEC file's h5py ``events`` group) is read by name: it
    had been one object array for numpy, or a DataFrame its 2-D array of columns in their own order, refused as
    "a plain array" with from_mvsec suggested, which reads columns x, y, t, p whatever their names."""
    h5py = pytest.importorskip("h5py")

    class Frame:  # what from_structured needs of a pandas DataFrame: keys(), a column by name, and its 2-D array
        def __init__(self, columns):
            self.columns = columns

        def keys(self):
            return list(self.columns)

        def __getitem__(self, name):
            return self.columns[name]

        def __array__(self, dtype=None, copy=None):
            return np.stack([np.asarray(v, dtype=np.float64) for v in self.columns.values()], axis=1)

    cols = {"t": np.array([1000, 2000, 4000]), "x": np.array([3, 1, 2], np.uint16),
            "y": np.array([0, 2, 1], np.uint16), "p": np.array([0, 1, 1], np.uint8)}
    want = E.from_arrays(cols["x"], cols["y"], cols["t"], cols["p"], (3, 4))
    with h5py.File(tmp_path / "events.h5", "w") as f:
        for k, v in cols.items():
            f[f"events/{k}"] = v
    with h5py.File(tmp_path / "events.h5", "r") as f:
        from_group = E.from_structured(f["events"], (3, 4))
    for ev in (E.from_structured(cols, (3, 4)), E.from_structured(Frame(cols), (3, 4)), from_group,
               E.from_structured({"timestamp": cols["t"], "x": cols["x"], "y": cols["y"], "polarity": cols["p"] > 0},
                                 (3, 4))):
        for name in "xytp":
            np.testing.assert_array_equal(getattr(ev, name), getattr(want, name))
    np.testing.assert_array_equal(want.t, [1e-3, 2e-3, 4e-3])
    with pytest.raises(EventsError, match=r"^columns lack field 'p' \(has \['t', 'x', 'y'\]\)$"):
        E.from_structured({k: cols[k] for k in "txy"})


def test_npz_round_trip(tmp_path):
    x, y, t, p = _arrays(12, seed=3)
    path = tmp_path / "ev.npz"
    np.savez(path, t=(t * 1e6).astype(np.int64), x=x.astype(np.float32), y=y.astype(np.float32),
             p=(p > 0), sensor_size=np.array([20, 30]))
    ev = E.load_npz(path)
    _check_dtypes(ev)
    assert ev.sensor_size == (20, 30)
    np.testing.assert_array_equal(ev.x, x.astype(np.float32))
    np.testing.assert_array_equal(ev.p, p)
    np.testing.assert_allclose(ev.t, (t * 1e6).astype(np.int64) * 1e-6, rtol=0, atol=1e-12)
    # height / width entries are used too; an explicit sensor_size wins, with a warning where it differs
    path2 = tmp_path / "ev2.npz"
    np.savez(path2, t=t, x=x, y=y, p=p, height=np.array(20), width=np.array(30))
    assert E.load_npz(path2).sensor_size == (20, 30)
    with pytest.warns(UserWarning, match=r"ev2\.npz: sensor size 25 x 35 \(H x W\) given, but the height and width "
                                         r"entries say 20 x 30; using 25 x 35$"):
        assert E.load_npz(path2, sensor_size=(25, 35)).sensor_size == (25, 35)
    np.testing.assert_array_equal(E.load_npz(path2).t, t)


@pytest.mark.parametrize("entries", [
    {"sensor_size": np.array("abc")}, {"sensor_size": np.array([20, 30, 3])},
    {"sensor_size": np.array([[20, 30], [1, 1]])}, {"sensor_size": np.array([np.nan, 30.0])},
    {"sensor_size": np.array([20.5, 30.0])}, {"sensor_size": np.array(["20", "30"])},
    {"height": np.array(20.5), "width": np.array(30)}, {"height": np.array([20, 1]), "width": np.array(30)},
])
def test_npz_malformed_sensor_size(tmp_path, entries):
    # a TypeError / NaN conversion message, or a silent truncation of 20.5, before
    x, y, t, p = _arrays()
    path = tmp_path / "ev.npz"
    np.savez(path, t=t, x=x, y=y, p=p, **entries)
    which = "sensor_size entry" if "sensor_size" in entries else "height and width entries"
    with pytest.raises(EventsError, match=rf"^{re.escape(str(path))}: the {which} must give the sensor's "
                                          r"\(height, width\) as two positive integers"):
        E.load_npz(path)
    assert E.load_npz(path, sensor_size=(20, 30)).sensor_size == (20, 30)  # an explicit size wins


def test_bundled_davis346_sample():
    ev = E.load_npz(DATA, sensor_size=(260, 346))
    assert len(ev) == 78830
    _check_dtypes(ev)
    assert set(np.unique(ev.p)) == {-1, 1}
    assert ev.x.min() >= 0 and ev.x.max() <= 345 and ev.y.max() <= 259
    assert np.all(np.diff(ev.t) >= 0)
    assert 2.0 < ev.duration_s < 2.5  # about 2.36 s of recording
    assert np.all(ev.x == np.round(ev.x))  # raw sensor events sit on pixel centres


# ---------------------------------------------------------------- slicing and windows


def test_slice_index_and_time():
    t = np.array([0.0, 0.1, 0.1, 0.2, 0.3, 0.5])
    n = t.size
    ev = E.from_arrays(np.arange(n), np.zeros(n), t, np.ones(n))
    np.testing.assert_array_equal(ev.slice_index(1, 4).t, [0.1, 0.1, 0.2])
    assert len(ev.slice_index(-5, 100)) == n and len(ev.slice_index(4, 2)) == 0
    # half open: [0.1, 0.3) holds the two events at 0.1 and the one at 0.2, not the one at 0.3
    np.testing.assert_array_equal(ev.slice_time(0.1, 0.3).t, [0.1, 0.1, 0.2])
    np.testing.assert_array_equal(ev.slice_time(0.1, 0.3).x, [1, 2, 3])
    assert len(ev.slice_time(0.3, 0.3)) == 0
    assert len(ev.slice_time(-1, 0.0)) == 0 and len(ev.slice_time(0.0, 10)) == n
    # consecutive windows never share an event
    assert len(ev.slice_time(0.0, 0.2)) + len(ev.slice_time(0.2, 0.6)) == n
    with pytest.raises(EventsError, match="before its start"):
        ev.slice_time(0.3, 0.1)
    with pytest.raises(EventsError, match="finite"):
        ev.slice_time(0.0, np.nan)


def test_windows_by_count():
    n = 10
    ev = E.from_arrays(np.zeros(n), np.zeros(n), np.arange(n) * 0.1, np.ones(n))
    assert ev.windows_by_count(4) == [(0, 4), (4, 8), (8, 10)]
    assert ev.windows_by_count(5) == [(0, 5), (5, 10)]
    assert ev.windows_by_count(100) == [(0, 10)]
    assert ev.slice_index(0, 0).windows_by_count(3) == []
    with pytest.raises(EventsError, match=">= 1"):
        ev.windows_by_count(0)


def test_windows_by_time():
    t = np.array([1.0, 1.05, 1.2, 1.25, 1.49])
    ev = E.from_arrays(np.zeros(5), np.zeros(5), t, np.ones(5))
    wins = ev.windows_by_time(0.2)
    assert len(wins) == 3
    np.testing.assert_allclose(wins, [(1.0, 1.2), (1.2, 1.4), (1.4, 1.6)])
    assert [len(ev.slice_time(a, b)) for a, b in wins] == [2, 2, 1]
    assert ev.slice_index(0, 0).windows_by_time(0.1) == []
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(EventsError, match="positive"):
            ev.windows_by_time(bad)
    with pytest.raises(EventsError, match="makes 4.9e[+]07 windows of the events. 0.49 s .at most 10,000,000."):
        ev.windows_by_time(1e-8)  # 0.49 s of events
    late = E.from_arrays(np.zeros(2), np.zeros(2), np.array([1e6, 1e6 + 1.0]), np.ones(2))
    with pytest.raises(EventsError, match="below the resolution of the events' times"):
        late.windows_by_time(1e-12)  # 1e6 + 1e-12 == 1e6 in float64
    across = E.from_arrays(np.zeros(2), np.zeros(2), np.array([2.0**30 - 0.2, 2.0**30 + 0.2]), np.ones(2))
    with pytest.raises(EventsError, match=r"below the resolution .* at t = 1073741824.2"):
        across.windows_by_time(1.5e-7)  # fine at the start, but windows of equal bounds past 2**30
    with pytest.raises(EventsError, match=r"below the resolution .* at t = 1073741824.2"):
        across.windows_by_time(3e-7)  # above 2 steps of the start's times (2.4e-7), below 2 of the last's (4.8e-7)


@pytest.mark.parametrize("seed", range(6))
def test_windows_by_time_cover_every_event_once(seed):
    # the last event exactly k windows after the first (a common case with integer-microsecond data):
    # (t_last - t0) / w can round to just below k while t0 + k w rounds to t_last, so a window count of
    # floor(.) + 1 would end the last window exactly at the last event and drop it (half-open windows)
    rng = np.random.default_rng(seed)
    for _ in range(200):
        w = rng.uniform(0.001, 1.0)
        k = int(rng.integers(1, 6))
        t0 = rng.uniform(0.0, 1e4)
        t = np.sort(np.concatenate([[t0], t0 + rng.uniform(0.0, k * w, 5), [t0 + k * w]]))
        ev = E.from_arrays(np.zeros(t.size), np.zeros(t.size), t, np.ones(t.size))
        wins = ev.windows_by_time(w)
        assert sum(len(ev.slice_time(a, b)) for a, b in wins) == t.size, (t0, w, k)
        assert len(ev.slice_time(*wins[-1])) > 0  # no empty trailing window
        assert all(b == pytest.approx(a + w) for a, b in wins)


def test_windows_by_time_of_a_float32_length_keeps_float64_bounds():
    """start + k w with w an np.float32 was float32 (numpy 2's promotion): at t = 1.5e9 s every bound was 1.5e9
    and 1.5e9 + 128, so a second of events gave 300 windows, all but the last empty."""
    t = 1.5e9 + np.linspace(0.0, 1.0, 10)
    ev = E.from_arrays(np.zeros(10), np.zeros(10), t, np.ones(10))
    wins = ev.windows_by_time(np.float32(0.25))
    assert wins == ev.windows_by_time(0.25) and len(wins) == 5
    assert all(type(a) is float and type(b) is float for a, b in wins)
    assert [len(ev.slice_time(a, b)) for a, b in wins] == [3, 2, 2, 2, 1]


def test_windows_by_time_failing_case():
    # found by the test above: (t_last - t0) / w = 0.9999999999982934 but t0 + w == t_last
    t0, w = 5803.323859868507, 0.09166229257350278
    t = np.array([t0, t0 + w])
    ev = E.from_arrays(np.zeros(2), np.zeros(2), t, np.ones(2))
    wins = ev.windows_by_time(w)
    assert sum(len(ev.slice_time(a, b)) for a, b in wins) == 2


def test_window_arguments_that_are_no_numbers_are_a_type_error_naming_them():
    """slice_time("0", 1) was numpy's raw "ufunc 'isfinite' not supported", an array bound its "truth value ... is
    ambiguous"; True was a bound of 1 s, a count of 1 and an index of 1, and slice_index(1.7, 5) started at 1."""
    t = np.array([0.0, 0.1, 0.1, 0.2, 0.3, 0.5])
    ev = E.from_arrays(np.zeros(6), np.zeros(6), t, np.ones(6))
    not_reals = ("0", b"0", None, True, np.bool_(False), 1j, np.array([0.0, 1.0]), [[0.0], [1.0, 2.0]])
    for bad in not_reals:
        for call, name in ((lambda b: ev.slice_time(b, 1.0), "t0_s"), (lambda b: ev.slice_time(0.0, b), "t1_s"),
                           (lambda b: ev.windows_by_time(b), "window_s"),
                           (lambda b: E.check_window(ev, b, 1.0, (1, 1)), "t0_s"),
                           (lambda b: E.normalised_time(t, 0.0, b), "t1_s")):
            with pytest.raises(TypeError, match=f"^{name} must be a real number, got "):
                call(bad)
    for bad in not_reals + (1.7, 3.0, np.float64(2.0), float("nan")):
        for call, name in ((lambda b: ev.slice_index(b, 5), "start"), (lambda b: ev.slice_index(0, b), "stop"),
                           (lambda b: ev.windows_by_count(b), "count")):
            with pytest.raises(TypeError, match=f"^{name} must be an integer, got "):
                call(bad)
    # numbers of any numpy kind (and 0-d arrays) serve as before
    assert len(ev.slice_time(np.float32(0.0), np.array(0.3))) == 4 and len(ev.slice_time(0, 1)) == 6
    assert len(ev.slice_index(np.int64(1), np.uint8(4))) == 3 and len(ev.slice_index(0, 2**70)) == 6
    assert ev.windows_by_count(np.int32(4)) == [(0, 4), (4, 6)]
    assert all(type(i) is int for w in ev.windows_by_count(np.int64(4)) for i in w)
    assert len(ev.windows_by_time(np.int64(1))) == 1
    E.check_window(ev, np.float64(0.0), np.array(0.5), (1, 1))
    np.testing.assert_allclose(E.normalised_time(t, np.float32(0.0), 1), t)
    # a real number of Python's other kinds (numbers.Real) too: a Fraction was "no real number"
    assert len(ev.slice_time(Fraction(1, 20), Fraction(3, 10))) == 3 and len(ev.windows_by_time(Fraction(1, 4))) == 3
    E.check_window(ev, Fraction(0), Fraction(1, 2), (1, 1))
    with pytest.raises(TypeError, match=r"^start must be an integer, got Fraction\(1, 2\) \(Fraction\)"):
        ev.slice_index(Fraction(1, 2), 5)


def test_check_window_allows_events_five_percent_of_the_window_outside_it():
    """check_window takes events up to 5 % of the window's length outside its bounds (a boundary event of an index
    convention), either side, and refuses any further out."""
    for t in ([-0.04, 0.5, 1.0], [0.0, 0.5, 1.04]):
        E.check_window(E.from_arrays(np.zeros(3), np.zeros(3), t, np.ones(3)), 0.0, 1.0, (1, 1))
    for t in ([-0.06, 0.5, 1.0], [0.0, 0.5, 1.06]):
        with pytest.raises(EventsError, match=r"^the events span \[.*\] s, outside the window \[0.0, 1.0\] s"):
            E.check_window(E.from_arrays(np.zeros(3), np.zeros(3), t, np.ones(3)), 0.0, 1.0, (1, 1))


def test_normalised_time():
    np.testing.assert_allclose(E.normalised_time(np.array([2.0, 2.5, 3.0]), 2.0, 3.0), [0.0, 0.5, 1.0])
    with pytest.raises(EventsError, match="zero_duration"):
        E.normalised_time(np.array([1.0]), 1.0, 1.0)


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("field", ["x", "y", "t"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_values(field, value):
    x, y, t, p = _arrays()
    arrays = {"x": x.copy(), "y": y.copy(), "t": t.copy()}
    arrays[field][-1] = value
    with pytest.raises(EventsError, match=f"'{field}' holds 1 NaN/inf"):
        E.from_arrays(arrays["x"], arrays["y"], arrays["t"], p)
    # the message says where the first one is and what to do (an .npz's were refused naming neither)
    with pytest.raises(EventsError, match=re.escape(
            f"field '{field}' holds 1 NaN/inf value(s), the first at index 9 of these 10 events ({field}[9] = "
            f"{float(value)}): drop those events (keep = np.isfinite({field})) or mend them")):
        E.from_arrays(arrays["x"], arrays["y"], arrays["t"], p)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_polarity(value):
    x, y, t, p = _arrays()
    pf = p.astype(float)
    pf[3] = value
    with pytest.raises(EventsError, match="polarity holds NaN/inf"):
        E.from_arrays(x, y, t, pf)


def test_unsorted_time():
    x, y, t, p = _arrays()
    t = t.copy()
    t[[2, 5]] = t[[5, 2]]
    with pytest.raises(EventsError, match=r"not sorted: t\[2\]"):
        E.from_arrays(x, y, t, p)


@pytest.mark.parametrize("field, value", [("x", 30.0), ("x", -0.6), ("y", 19.6), ("y", -3.0)])
def test_coordinates_outside_sensor(field, value):
    x, y, t, p = _arrays()
    arrays = {"x": x.copy(), "y": y.copy()}
    arrays[field][0] = value
    with pytest.raises(EventsError, match=r"outside the sensor 20x30"):
        E.from_arrays(arrays["x"], arrays["y"], t, p, sensor_size=(20, 30))
    # half a pixel outside is still a valid (rectified) coordinate
    ok = {"x": x.copy(), "y": y.copy()}
    ok["x"][0], ok["y"][0] = 29.5, -0.5
    assert len(E.from_arrays(ok["x"], ok["y"], t, p, sensor_size=(20, 30))) == 10


def test_sensor_size_given_as_width_height_is_named(tmp_path):
    """Coordinates off the (H, W) given that fit (W, H): the message says the size looks transposed and what to
    give (a DAVIS 346's (346, 260) stated for its (260, 346): only the numbers were shown)."""
    x, y, t, p = _arrays()  # x in [0, 30), y in [0, 20)
    with pytest.raises(EventsError, match=r"outside the sensor 30x20 .*; they fit a 20x30 sensor: a sensor size is "
                                          r"\(height, width\), rows first: was it given as \(width, height\)\? "
                                          r"\(sensor_size=\(20, 30\); cmax solve --sensor-size 20 30\)"):
        E.from_arrays(x, y, t, p, sensor_size=(30, 20))
    path = tmp_path / "wh.npz"  # (an .npz's own sensor_size entry alike, the file named)
    np.savez(path, t=np.arange(10), x=x, y=y, p=p, sensor_size=np.array([30, 20]))
    with pytest.raises(EventsError, match=r"wh\.npz: coordinates outside .*was it given as \(width, height\)"):
        E.load_npz(path)
    # the solvers' own size, for events without one
    events = E.from_arrays(x, y, t, p)
    with pytest.raises(EventsError, match=r"outside the solver's 30x20 sensor; they fit a 20x30 sensor"):
        E.check_window(events, 0.0, 1.0, (30, 20))
    # coordinates that fit neither way: no such hint
    x[0] = 35.0
    with pytest.raises(EventsError, match=r"outside the sensor 30x20") as info:
        E.from_arrays(x, y, t, p, sensor_size=(30, 20))
    assert "they fit" not in str(info.value)


def test_bad_sensor_size():
    x, y, t, p = _arrays()
    for bad in ((0, 30), (60, 80, 3), (60.7, 80.2), ("a", 3), 5):  # the last three were truncated before
        with pytest.raises(EventsError, match="sensor_size"):
            E.from_arrays(x, y, t, p, sensor_size=bad)
    assert E.from_arrays(x, y, t, p, sensor_size=(60.0, np.int64(80))).sensor_size == (60, 80)


def test_constructor_checks_sensor_size():
    # Events(...) itself, not only from_arrays: a fractional size was stored as given before
    x, y, t, p = _arrays()
    x, y, p = x.astype(np.float32), y.astype(np.float32), p.astype(np.int8)
    for bad in ((260.5, 346), (0, 346), (-1, 346), (260, 346, 3), (float("nan"), 346), ("a", 3), 5):
        with pytest.raises(EventsError, match="sensor_size must be .height, width., two positive integers"):
            Events(x, y, t, p, bad)
    ev = Events(x, y, t, p, (260.0, np.int64(346)))
    assert ev.sensor_size == (260, 346) and all(type(v) is int for v in ev.sensor_size)
    assert ev.x is x  # the arrays are not copied


def test_sensor_sizes_of_strings_or_bools_are_refused():
    """float() read ("260", "346") as a size, True as 1 row, the string "26" as a 2 x 6 sensor (b"26": 50 x 54)."""
    x, y, t, p = _arrays()
    for bad in (("60", "80"), "26", b"26", (True, 80), (60, np.bool_(True)), np.array(["60", "80"]),
                np.array([True, True])):
        with pytest.raises(EventsError, match="sensor_size must be .height, width., two positive integers"):
            E.from_arrays(x, y, t, p, sensor_size=bad)
    assert E.from_arrays(x, y, t, p, sensor_size=np.array([60, 80])).sensor_size == (60, 80)


@pytest.mark.parametrize("pol", [[0, 2, 0, 2], [-1, 0, 1, 1], [1, 1, 3, 1], [0.5, 1, 1, 1]])
def test_bad_polarity_encoding(pol):
    with pytest.raises(EventsError, match="not one of the encodings"):
        E.from_arrays([0, 1, 2, 3], [0, 0, 0, 0], [0.0, 0.1, 0.2, 0.3], pol)


def test_wrong_shapes_and_lengths():
    x, y, t, p = _arrays()
    with pytest.raises(EventsError, match="'x' must be 1-D"):
        E.from_arrays(x.reshape(2, 5), y, t, p)
    with pytest.raises(EventsError, match="'p' must be 1-D"):
        E.from_arrays(x, y, t, p.reshape(5, 2))
    with pytest.raises(EventsError, match="different lengths"):
        E.from_arrays(x, y[:-1], t, p)
    with pytest.raises(EventsError, match="different lengths"):
        E.from_arrays(x, y, t, p[:3])


def test_non_numeric_dtypes():
    x, y, t, p = _arrays(3)
    with pytest.raises(EventsError, match="'x' has a non-numeric dtype"):
        E.from_arrays(np.array(["a", "b", "c"]), y, t, p)
    with pytest.raises(EventsError, match="'y' has a non-numeric dtype"):
        E.from_arrays(x, np.array([True, False, True]), t, p)
    with pytest.raises(EventsError, match="time has a non-numeric dtype"):
        E.from_arrays(x, y, np.array(["0", "1", "2"]), p)
    with pytest.raises(EventsError, match="polarity has a non-numeric dtype"):
        E.from_arrays(x, y, t, np.array(["+", "-", "+"]))
    # complex values were cast to their real part, with numpy's warning only (complex times of integer
    # microseconds were then read as seconds)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for args, what in (((x.astype(complex), y, t, p), "'x' has a non-numeric dtype complex128 (complex"),
                           ((x, y.astype(complex), t, p), "'y' has a non-numeric dtype complex128"),
                           ((x, y, t.astype(complex), p), "time has a non-numeric dtype complex128 (complex"),
                           ((x, y, t, p.astype(complex)), "polarity has a non-numeric dtype complex128")):
            with pytest.raises(EventsError, match=re.escape(what)):
                E.from_arrays(*args)


def test_npz_missing_field(tmp_path):
    path = tmp_path / "no_p.npz"
    np.savez(path, t=np.arange(3), x=np.zeros(3), y=np.zeros(3))
    with pytest.raises(EventsError, match=r"missing array\(s\) \['p'\]"):
        E.load_npz(path)


def test_jittered_time_says_how_far_back_and_what_to_do(tmp_path):
    """A sensor's timestamps a few microseconds out of order (its readout's packets merged out of order) are
    refused, as any unsorted times, but the message says how many steps go back and how far (jitter, not a file of
    shuffled rows) and how to sort them; it said only the first pair."""
    n = 1000
    t = 1000 + np.arange(n) * 10  # integer microseconds
    t[[100, 500, 900]] += 13  # 3 us after the next event
    path = tmp_path / "jitter.npz"
    np.savez(path, t=t, x=np.zeros(n), y=np.zeros(n), p=np.ones(n))
    with pytest.raises(EventsError) as info:
        E.load_npz(path)
    message = str(info.value)
    assert message.startswith(f"{path}: timestamps are not sorted: t[100]=0.002013 > t[101]=0.00201 (")
    assert "3 of 999 steps go back in time, by at most 3e-06 s" in message
    assert "sort the events by t" in message and "np.argsort(t, kind='stable')" in message


def test_implausible_rate():
    """The rule of the event rate: a mean rate no event camera gives (over 1e10 events/s, or under 100 over more
    than 1e4 s) is named with the units the times fit; ordinary rates, few events or no span are not judged."""
    assert E.implausible_rate(1_000_000, 0.0, 10.0) is None  # 1e5 events/s
    assert E.implausible_rate(100_000, 1.5e9, 1.5e9 + 7200) is None  # 13.9 events/s, but over 2 hours only
    assert E.implausible_rate(999, 0.0, 1e-9) is None and E.implausible_rate(5000, 3.0, 3.0) is None
    note = E.implausible_rate(1_000_001, 0.0, 1e6, "s")  # a microsecond clock read as seconds
    assert note.startswith("1,000,001 events span 1e+06 s read as s, 1 events/s: far fewer than any event camera")
    assert "as ms they span 1e+03 s, as us they span 1 s, as ns they span 0.001 s" in note
    note = E.implausible_rate(1_000_001, 0.0, 1e-5, "us")  # seconds read as microseconds
    assert "1e+11 events/s: more than any event camera records" in note and note.endswith("as s they span 10 s, "
                                                                                         "as ms they span 0.01 s")


def test_npz_of_another_layout_names_the_way_to_read_it(tmp_path):
    """An .npz holding the events in another common layout was refused with the arrays it lacks alone: one
    structured array (tonic's), one (N, 4) array (MVSEC's columns), the columns under from_structured's aliases,
    or a column vector t. The error now says how to read each; the ways it names give the canonical events."""
    n = 50
    t, x, y, p = np.arange(n) * 100, np.arange(n) % 30, np.arange(n) % 20, np.arange(n) % 2
    want = E.from_arrays(x, y, t, p)
    rows = np.zeros(n, [("t", "<i8"), ("x", "<i2"), ("y", "<u2"), ("p", "?")])
    rows["t"], rows["x"], rows["y"], rows["p"] = t, x, y, p
    cases = {
        "struct": ({"events": rows}, r"'events' is a structured array of the events' fields: read it with "
                                     r"cmax\.events\.from_structured\(np\.load\(path\)\['events'\]\)",
                   lambda d: E.from_structured(d["events"])),
        "mvsec": ({"ev": np.stack([x, y, t * 1e-6, np.where(p > 0, 1.0, -1.0)], axis=1)},
                  r"'ev' is an \(N, 4\) array: if its columns are x, y, t \[s\], p \(MVSEC's layout\), read it with "
                  r"cmax\.events\.from_mvsec\(np\.load\(path\)\['ev'\]\)", lambda d: E.from_mvsec(d["ev"], None)),
        "aliases": ({"ts": t, "x": x, "y": y, "polarity": p}, r"missing array\(s\) \['t', 'p'\] .*it holds them under "
                    r"other names: rename them t, x, y, p, or read it with cmax\.events\.from_structured\(np\.load\("
                    r"path\)\)", E.from_structured),
        "column": ({"t": t[:, None], "x": x, "y": y, "p": p}, r"field 't' must be 1-D, got shape \(50, 1\) \(a column: "
                   r"store or pass it flat, t\.ravel\(\)\)", None),
    }
    for name, (arrays, message, read) in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)
        with pytest.raises(EventsError, match=message):
            E.load_npz(path)
        if read is not None:
            with np.load(path) as data:
                got = read(data)
            assert all(np.array_equal(getattr(got, k), getattr(want, k)) for k in "xytp"), name
    path = tmp_path / "other.npz"  # (arrays of no such layout: no hint)
    np.savez(path, a=np.zeros((3, 5)))
    with pytest.raises(EventsError, match=r"missing array\(s\) \['t', 'x', 'y', 'p'\] \(has \['a'\]\)$"):
        E.load_npz(path)


def test_npz_bad_data_names_the_file(tmp_path):
    path = tmp_path / "unsorted.npz"
    np.savez(path, t=np.array([3, 1, 2]), x=np.zeros(3), y=np.zeros(3), p=np.ones(3))
    with pytest.raises(EventsError, match=r"unsorted\.npz: timestamps are not sorted"):
        E.load_npz(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_npz_that_is_no_regular_file(tmp_path):
    """A folder or a named pipe named like an .npz is refused at once (reading the pipe waited for a writer)."""
    os.mkfifo(tmp_path / "pipe.npz")
    (tmp_path / "dir.npz").mkdir()
    for name in ("pipe.npz", "dir.npz"):
        with pytest.raises(EventsError, match=rf"^{re.escape(str(tmp_path / name))}: not a regular file$"):
            E.load_npz(tmp_path / name)


def test_npz_narrow_float_times(tmp_path):
    """Float32 seconds of an absolute clock are refused as MVSEC files' are (they had collapsed silently into
    one window of no duration), float32 seconds of a short relative clock warn, float64 ones are fine."""
    path = tmp_path / "f32.npz"
    t = 1.5e9 + np.linspace(0.0, 0.09, 5)
    np.savez(path, t=t.astype(np.float32), x=np.zeros(5), y=np.zeros(5), p=np.ones(5))
    with pytest.raises(EventsError, match=rf"^{re.escape(str(path))}: t: times stored as float32 are 128 s apart "
                                          r"at t = 1\.5e\+09; store them as float64 seconds or integer microseconds "
                                          r"\(the windows' event timing is lost\)$"):
        E.load_npz(path)
    np.savez(path, t=(t - 1.5e9 + 100.0).astype(np.float32), x=np.zeros(5), y=np.zeros(5), p=np.ones(5))
    with pytest.warns(UserWarning, match="times stored as float32 are 7.63e-06 s apart at t = 100.09"):
        assert len(E.load_npz(path)) == 5
    np.savez(path, t=np.linspace(0.0, 0.09, 5).astype(np.float32), x=np.zeros(5), y=np.zeros(5), p=np.ones(5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(E.load_npz(path)) == 5
        np.savez(path, t=t, x=np.zeros(5), y=np.zeros(5), p=np.ones(5))
        assert len(E.load_npz(path)) == 5


def test_from_arrays_narrow_float_times():
    """The .npz rule holds for arrays given in memory too: float32 seconds of an absolute clock (numpy's, or a
    torch.tensor of a list, float32 by default) had collapsed silently into one time, every event in one window
    of no duration; from_structured and from_mvsec read through from_arrays. A short relative clock warns."""
    torch = pytest.importorskip("torch")
    t = 1.5e9 + np.linspace(0.0, 0.09, 5)
    zeros, ones = np.zeros(5), np.ones(5)
    lost = (r"^t: times stored as float32 are 128 s apart at t = 1\.5e\+09; store them as float64 seconds or "
            r"integer microseconds \(the windows' event timing is lost\)$")
    structured = np.zeros(5, dtype=[("x", np.uint16), ("y", np.uint16), ("t", np.float32), ("p", np.int8)])
    structured["t"], structured["p"] = t, 1
    for make in (lambda: E.from_arrays(zeros, zeros, t.astype(np.float32), ones),
                 lambda: E.from_arrays(zeros, zeros, torch.tensor(t.tolist()), ones),
                 lambda: E.from_structured(structured),
                 lambda: E.from_mvsec(np.stack([zeros, zeros, t, ones], axis=1).astype(np.float32))):
        with pytest.raises(EventsError, match=lost):
            make()
    with pytest.warns(UserWarning, match=r"^t: times stored as float32 are 7.63e-06 s apart at t = 100.09"):
        assert len(E.from_arrays(zeros, zeros, (t - 1.5e9 + 100.0).astype(np.float32), ones)) == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ev = E.from_arrays(zeros, zeros, np.linspace(0.0, 0.09, 5).astype(np.float32), ones)
        np.testing.assert_array_equal(ev.t, np.linspace(0.0, 0.09, 5).astype(np.float32).astype(np.float64))
        assert np.unique(E.from_arrays(zeros, zeros, t, ones).t).size == 5
        # microseconds in float32 are read at their own scale: 1e8 us is 8 us apart in float32, 8e-6 s
        with pytest.warns(UserWarning, match="are 8e-06 s apart"):
            E.from_arrays(zeros, zeros, np.full(5, 1e8, np.float32), ones, time_unit="us")


def test_float32_window_bounds_at_an_absolute_time_are_refused():
    """A float32 bound (np.float32, or torch.tensor(t0), float32 by default) at 1.5e9 s is a multiple of 128 s: the
    bounds of a 30 ms window either met (a window of no duration, flagged zero_duration) or, straddling a multiple
    of 64 s, made [1.5e9, 1.5e9 + 128): slice_time gave the events of 128 s and a solver took them as one window,
    silently. The bounds of slice_time, check_window (every solver's), normalised_time and event_volume are
    refused there; a float32 bound of a short relative clock is fine (a warning where it is coarser than 1 us)."""
    from cmax.patch_flow import PatchFlowSolver
    from cmax.volume import event_volume

    torch = pytest.importorskip("torch")
    t = 1.5e9 + np.arange(0.0, 200.0, 0.01)
    ev = E.from_arrays(np.zeros(t.size), np.zeros(t.size), t, np.ones(t.size), (4, 4))
    t0, t1 = 1.5e9 + 63.99, 1.5e9 + 64.02  # (float32: 1.5e9 and 1.5e9 + 128)
    window = ev.slice_time(t0, t1)
    assert len(window) == 3
    lost = (r"^t0_s = 1500000000\.0 is float32, whose values are 128 s apart there; pass it as a float64 \(a Python "
            r"float, or a float64 array's element\) \(the window's bounds are lost\)$")
    for b0, b1 in ((np.float32(t0), np.float32(t1)), (torch.tensor(t0), torch.tensor(t1)),
                   (np.array(t0, np.float32), np.array(t1, np.float32))):
        with pytest.raises(EventsError, match=lost):
            ev.slice_time(b0, b1)
        with pytest.raises(EventsError, match=lost):
            E.check_window(window, b0, b1, (4, 4))
        with pytest.raises(EventsError, match=lost):
            PatchFlowSolver((4, 4)).solve(window, b0, b1)
        with pytest.raises(EventsError, match=lost):
            E.normalised_time(window.t, b0, b1)
        with pytest.raises(EventsError, match=lost):
            event_volume(window, 3, t0_s=b0, t1_s=b1)
    with pytest.raises(EventsError, match=r"^t1_s = 1500000128\.0 is float32"):
        ev.slice_time(t0, np.float32(t1))
    # float64 numpy / torch bounds, and float32 ones of a short relative clock, are taken as they are
    assert len(ev.slice_time(np.float64(t0), torch.tensor(t1, dtype=torch.float64))) == 3
    rel = E.from_arrays(np.zeros(4), np.zeros(4), [0.0, 0.01, 0.02, 0.03], np.ones(4), (4, 4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(rel.slice_time(np.float32(0.0), torch.tensor(0.025))) == 3
        E.check_window(rel, np.float32(0.0), np.float32(0.03), (4, 4))
    with pytest.warns(UserWarning, match=r"^t1_s = 100\.0 is float32, whose values are 7\.63e-06 s apart there"):
        rel.slice_time(0.0, np.float32(100.0))


def test_npz_truncated_and_corrupt(tmp_path):
    good = tmp_path / "good.npz"
    np.savez(good, t=np.arange(100), x=np.zeros(100), y=np.zeros(100), p=np.ones(100))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(EventsError, match=r"truncated\.npz: cannot read as \.npz"):
        E.load_npz(truncated)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8)))
    with pytest.raises(EventsError, match=r"garbage\.npz: not an \.npz file .* it starts with b"):
        E.load_npz(garbage)
    # a text file renamed .npz is not offered to the pickle loader, nor is an empty file
    text = tmp_path / "text.npz"
    text.write_text("t,x,y,p\n1,2,3,1\n")
    with pytest.raises(EventsError, match=r"text\.npz: not an \.npz file .*starts with b't,x,'") as info:
        E.load_npz(text)
    assert "pickle" not in str(info.value)
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(EventsError, match=r"empty\.npz: not an \.npz file .* it is empty"):
        E.load_npz(tmp_path / "empty.npz")
    with pytest.raises(EventsError, match="no such file"):
        E.load_npz(tmp_path / "absent.npz")


def test_direct_construction_validates():
    x, y, t, p = _arrays(4)
    x32, y32, p8 = x.astype(np.float32), y.astype(np.float32), p.astype(np.int8)
    ok = Events(x32, y32, t, p8, (20, 30))
    assert len(ok) == 4
    with pytest.raises(EventsError, match="'x' must be float32, got float64"):
        Events(x, y32, t, p8)
    with pytest.raises(EventsError, match="'t' must be float64, got float32"):
        Events(x32, y32, t.astype(np.float32), p8)
    with pytest.raises(EventsError, match="'p' must be int8, got int64"):
        Events(x32, y32, t, p)
    with pytest.raises(EventsError, match="must be a numpy array"):
        Events(list(x32), y32, t, p8)
    with pytest.raises(EventsError, match="polarity must be -1 or \\+1"):
        Events(x32, y32, t, np.zeros(4, np.int8))
    with pytest.raises(EventsError, match="different lengths"):
        Events(x32, y32[:3], t, p8)


def test_without_hot_pixels_drops_only_pixels_far_above_the_mean():
    ev = E.load_npz(DATA, sensor_size=(260, 346))
    t0 = float(ev.t[0])
    # ordinary windows (the bundled recording's busiest pixel holds 4-7 times the mean) are returned as given
    for k in range(0, 70, 10):
        win = ev.slice_time(t0 + 0.03 * k, t0 + 0.03 * (k + 1))
        assert E.without_hot_pixels(win, 346, 50.0) is win
    # a pixel firing as often as all the others together: its events go, all others stay, in order
    win = ev.slice_time(t0, t0 + 0.03)
    n = len(win)
    rng = np.random.default_rng(0)
    t = np.concatenate([win.t, np.sort(rng.uniform(t0, t0 + 0.03, n))])
    order = np.argsort(t, kind="stable")
    x = np.concatenate([win.x, np.full(n, 5.0, np.float32)])[order]
    y = np.concatenate([win.y, np.full(n, 7.0, np.float32)])[order]
    p = np.concatenate([win.p, np.ones(n, np.int8)])[order]
    hot = E.from_arrays(x, y, t[order], p, sensor_size=(260, 346))
    kept = E.without_hot_pixels(hot, 346, 50.0)
    own = ~((win.x == 5) & (win.y == 7))
    np.testing.assert_array_equal(kept.t, win.t[own])
    np.testing.assert_array_equal(kept.x, win.x[own])
    assert E.without_hot_pixels(hot, 346, 0.0) is hot  # 0: off
    # events on a few pixels only each hold the mean: kept (the solvers flag them too_few_pixels)
    few = E.from_arrays(np.tile(np.arange(3, dtype=np.float32), 100), np.zeros(300, np.float32),
                        np.linspace(0, 0.01, 300), np.ones(300), sensor_size=(260, 346))
    assert E.without_hot_pixels(few, 346, 50.0) is few
    # "more than factor times the mean": a pixel of exactly factor times it stays (3 events against 1.5 a pixel)
    exact = E.from_arrays(np.array([0, 0, 0, 1, 2, 3], np.float32), np.zeros(6, np.float32), np.linspace(0, 0.01, 6),
                          np.ones(6), sensor_size=(260, 346))
    assert E.without_hot_pixels(exact, 346, 2.0) is exact
    assert len(E.without_hot_pixels(exact, 346, 1.9)) == 3
