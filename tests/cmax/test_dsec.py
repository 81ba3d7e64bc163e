"""``cmax.dsec``: DSEC event files (events/x, y, t, p in microseconds, t_offset), read lazily."""

from __future__ import annotations

import os
import pickle

import h5py
import numpy as np
import pytest

import cmax.dsec as dsec
from cmax.driver import windows_by_count, windows_by_time
from cmax.dsec import DSEC_SENSOR_SIZE, DsecEvents, DsecFormatError
from cmax.events import from_arrays

OFFSET_US = 1_600_000_000_123_456


def _arrays(n=500, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 200_000, n)).astype(np.uint32)  # 0.2 s, microseconds
    return (rng.integers(0, 640, n).astype(np.uint16), rng.integers(0, 480, n).astype(np.uint16), t,
            rng.integers(0, 2, n).astype(np.uint8))


def _write(path, x, y, t, p, offset=OFFSET_US, **options):
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        for k, v in zip("xytp", (x, y, t, p), strict=True):
            g.create_dataset(k, data=v, **options)
        if offset is not None:
            f["t_offset"] = np.int64(offset) if isinstance(offset, int) else offset
        f["ms_to_idx"] = np.zeros(3, np.uint64)
    return path


def _reference(x, y, t, p, offset=OFFSET_US):
    return from_arrays(x, y, (t.astype(np.int64) + offset) * 1e-6, p, DSEC_SENSOR_SIZE, time_unit="s")


@pytest.mark.parametrize("chunk", [dsec._CHUNK, 7, 64])
def test_windows_and_events_as_the_same_events_in_memory(tmp_path, monkeypatch, chunk):
    """Windows by time and by count, and each window's events, equal those of the events held in memory
    (:mod:`cmax.driver`'s windows), whatever the chunks the passes read the file in."""
    monkeypatch.setattr(dsec, "_CHUNK", chunk)
    arrays = _arrays()
    src = DsecEvents(_write(tmp_path / "events.h5", *arrays, compression="gzip"))
    ref = _reference(*arrays)
    assert src.num_events == len(ref) and src.sensor_size == DSEC_SENSOR_SIZE
    assert src.t_offset_us == OFFSET_US and src.time_s(3) == ref.t[3]
    for window_s in (0.01, 0.0333, 1.0):
        want = [(w.t0_s, w.t1_s, w.e0, w.e1) for w in windows_by_time(ref, window_s)]
        assert src.windows_by_time(window_s) == want
    for count in (1, 50, 77, 500, 1000):
        want = [(w.t0_s, w.t1_s, w.e0, w.e1) for w in windows_by_count(ref, count)]
        assert src.windows_by_count(count) == want
    for i0, i1 in ((0, 10), (123, 400), (490, 600), (5, 5)):
        got, exp = src.events(i0, i1), ref.slice_index(i0, min(i1, len(ref)))
        for k in "xytp":
            np.testing.assert_array_equal(getattr(got, k), getattr(exp, k))


def test_no_offset_pickles_and_a_sensor_size(tmp_path):
    x, y, t, p = _arrays()
    path = _write(tmp_path / "events.h5", x, y, t, p, offset=None)
    src = DsecEvents(path, sensor_size=(500, 700))
    np.testing.assert_array_equal(src.events(0, 5).t, t[:5] * 1e-6)
    clone = pickle.loads(pickle.dumps(src))
    assert clone.sensor_size == (500, 700) and clone.num_events == len(t)
    np.testing.assert_array_equal(clone.events(10, 20).x, x[10:20])
    assert len(DsecEvents(_write(tmp_path / "none.h5", x[:0], y[:0], t[:0], p[:0])).windows_by_time(0.03)) == 0


def test_the_files_own_sensor_size_attribute(tmp_path):
    """The events group's sensor_size attribute (this toolkit's addition, written by cmax convert --to dsec) is the
    sensor where none is given (it was DSEC's 480 x 640 whatever the file's events); an explicit size that differs
    is used, with one warning naming both; a bad attribute names the file; a file without one is DSEC's."""
    import warnings

    x, y, t, p = (a[:50] for a in _arrays())
    path = _write(tmp_path / "events.h5", x % 346, y % 260, t, p)
    with h5py.File(path, "a") as f:
        f["events"].attrs[dsec.SENSOR_SIZE_ATTR] = np.array([260, 346], np.int64)
    src = DsecEvents(path)
    assert src.sensor_size == src.stored_sensor_size == (260, 346)
    assert src.events(0, 50).sensor_size == (260, 346)
    assert pickle.loads(pickle.dumps(src)).sensor_size == (260, 346)
    with pytest.warns(UserWarning, match=r"events\.h5: sensor size 480 x 640 \(H x W\) given, but the file's events "
                                         r"attribute sensor_size says 260 x 346; using 480 x 640$"):
        given = DsecEvents(path, DSEC_SENSOR_SIZE).open()
    assert given.sensor_size == DSEC_SENSOR_SIZE and given.stored_sensor_size == (260, 346)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once: not again by a worker's copy, nor for the same size
        assert pickle.loads(pickle.dumps(given)).events(0, 5).sensor_size == DSEC_SENSOR_SIZE
        assert DsecEvents(path, (260, 346)).open().sensor_size == (260, 346)
    for i, bad in enumerate((np.array([260, 0]), np.array([260.0, 346.0]), np.array([1, 2, 3]))):
        bad_path = _write(tmp_path / f"bad{i}.h5", x, y, t, p)
        with h5py.File(bad_path, "a") as f:
            f["events"].attrs[dsec.SENSOR_SIZE_ATTR] = bad
        with pytest.raises(DsecFormatError, match=rf"bad{i}\.h5: events attribute sensor_size: must be two positive "
                                                  r"integers \[H, W\]"):
            DsecEvents(bad_path).open()
    plain = DsecEvents(_write(tmp_path / "plain.h5", x, y, t, p))
    assert plain.stored_sensor_size is None and plain.sensor_size == DSEC_SENSOR_SIZE


def test_bad_files_name_the_file_and_key(tmp_path):
    x, y, t, p = _arrays()
    with pytest.raises(DsecFormatError, match="no such file"):
        DsecEvents(tmp_path / "missing.h5").open()
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(DsecFormatError, match="cannot open as HDF5"):
        DsecEvents(tmp_path / "junk.h5").open()
    with h5py.File(tmp_path / "partial.h5", "w") as f:
        f["events/x"] = x
    with pytest.raises(DsecFormatError, match=r"not a DSEC event file .*events has \['x'\]"):
        DsecEvents(tmp_path / "partial.h5").open()
    with pytest.raises(DsecFormatError, match="events/t: must be integer microseconds, got float64"):
        DsecEvents(_write(tmp_path / "float.h5", x, y, t * 1e-6, p)).open()
    with pytest.raises(DsecFormatError, match="different lengths"):
        DsecEvents(_write(tmp_path / "len.h5", x, y[:-1], t, p)).open()
    with pytest.raises(DsecFormatError, match="t_offset: must be one integer"):
        DsecEvents(_write(tmp_path / "off.h5", x, y, t, p, offset=0.5)).open()
    shuffled = t.copy()
    shuffled[300], shuffled[301] = t[301] + 5, t[300]
    with pytest.raises(DsecFormatError, match=r"events/t: not sorted \(event 301 is earlier than event 300\); the "
                                              r"windows are cut by time: sort the events by t"):
        DsecEvents(_write(tmp_path / "order.h5", x, y, shuffled, p)).windows_by_time(0.03)
    wide = DsecEvents(_write(tmp_path / "wide.h5", x + 1000, y, t, p))
    with pytest.raises(DsecFormatError, match="taken to be DSEC's, 480 x 640: give the file's size"):
        wide.events(0, 10)


def test_times_that_are_no_microseconds_are_refused_on_opening(tmp_path):
    """Nanoseconds since 1970 written as events/t (or a t_offset that makes them so) read as microseconds lie
    47,000 years from now: every window of --window-ms 30 held 30 us of events and its flow came out a thousand
    times too fast, unsaid. Refused on opening, naming the file, the key and the unit they read plausibly in (the
    rule of MVSEC files' seconds); microseconds since 1970 (DSEC's t plus t_offset) are read as before."""
    x, y, t, p = _arrays()
    ns = t.astype(np.int64) * 1000 + 1_600_000_000_000_000_000
    for name, times, offset in (("ns.h5", ns, None), ("ns_offset.h5", t.astype(np.int64) * 1000,
                                                      1_600_000_000_000_000_000)):
        src = DsecEvents(_write(tmp_path / name, x, y, times, p, offset=offset))
        with pytest.raises(DsecFormatError, match=rf"{name}: events/t: times \(plus t_offset\) reach 1.6e\+12 s, "
                                                  r".*as ns they reach 1.6e\+09 s.*microseconds"):
            src.open()
    ok = DsecEvents(_write(tmp_path / "us.h5", x, y, t.astype(np.int64) + OFFSET_US, p, offset=None))
    assert ok.num_events == len(t) and ok.time_s(0) == (int(t[0]) + OFFSET_US) * 1e-6


def test_unsorted_across_a_chunk_boundary(tmp_path, monkeypatch):
    monkeypatch.setattr(dsec, "_CHUNK", 100)
    x, y, t, p = _arrays()
    bad = t.copy()
    bad[100] = 0  # (the first time of the second chunk, earlier than the last of the first)
    with pytest.raises(DsecFormatError, match=r"event 100 is earlier than event 99"):
        DsecEvents(_write(tmp_path / "order.h5", x, y, bad, p)).windows_by_count(10)


def test_a_missing_compression_filter_is_said_with_the_advice(tmp_path, monkeypatch):
    """h5py's error for a dataset whose filter is not registered (DSEC's Blosc without hdf5plugin) becomes one
    naming the key and the package."""
    path = _write(tmp_path / "events.h5", *_arrays())
    src = DsecEvents(path).open()

    class Unreadable:
        def __getitem__(self, _):
            raise OSError("Can't read data (can't open directory: /usr/local/hdf5/lib/plugin)")

    class Group(dict):
        pass

    monkeypatch.setattr(src, "_file", {"events": Group(x=Unreadable())})
    monkeypatch.setattr(dsec, "_register_filters", lambda: False)
    with pytest.raises(DsecFormatError, match=r"events/x: compressed with a filter .*pip install hdf5plugin"):
        src._read_raw("x", 0, 5)


def test_windows_by_count_takes_an_integer_as_events_do(tmp_path):
    """A count of 2.5 events (or True, or a string) is the TypeError of Events.windows_by_count, not 2 events."""
    arrays = _arrays(20)
    src, ref = DsecEvents(_write(tmp_path / "events.h5", *arrays)), _reference(*arrays)
    for bad in (2.5, True, "4"):
        with pytest.raises(TypeError, match="count must be an integer"):
            ref.windows_by_count(bad)
        with pytest.raises(TypeError, match="count must be an integer"):
            src.windows_by_count(bad)
    assert src.windows_by_count(np.int64(7)) == [(w.t0_s, w.t1_s, w.e0, w.e1) for w in windows_by_count(ref, 7)]


# -- windows listed in a timestamp file, and the rectification map -------------------------------------------------

@pytest.mark.parametrize("chunk", [dsec._CHUNK, 7])
def test_windows_at_hold_the_events_of_their_spans(tmp_path, monkeypatch, chunk):
    """Listed windows (overlapping, with gaps, one before the first event and one empty) hold exactly the events
    t0 <= t < t1, counted naively, on the file as in memory."""
    from cmax.driver import windows_at

    monkeypatch.setattr(dsec, "_CHUNK", chunk)
    arrays = _arrays()
    src = DsecEvents(_write(tmp_path / "events.h5", *arrays))
    ref = _reference(*arrays)
    t = ref.t
    spans = [(t[0] - 1.0, t[0] + 0.01), (t[10], t[200]), (t[100], t[300]), (t[-1] + 1.0, t[-1] + 2.0),
             (t[50] + 1e-7, t[50] + 2e-7), (t[0], t[-1] + 1e-6)]
    got = src.windows_at(spans)
    assert got == [(w.t0_s, w.t1_s, w.e0, w.e1) for w in windows_at(ref, spans)]
    for (a, b), (t0, t1, e0, e1) in zip(spans, got, strict=True):
        inside = np.flatnonzero((t >= a) & (t < b))
        assert (t0, t1) == (a, b) and e1 - e0 == inside.size
        if inside.size:
            assert (e0, e1 - 1) == (inside[0], inside[-1])
    assert got[-1][2:] == (0, len(ref)) and got[3][3] == got[3][2]


def test_read_window_spans_both_layouts(tmp_path):
    train = tmp_path / "forward_timestamps.txt"
    train.write_text("# from_timestamp_us, to_timestamp_us\n49599300523, 49599400524\n\n49599400524, 49599500525\n")
    s = dsec.read_window_spans(train)
    assert len(s) == 2 and s.file_index is None and s.lines == (2, 4)
    np.testing.assert_array_equal(s.from_us, [49599300523, 49599400524])
    np.testing.assert_array_equal(s.to_us, [49599400524, 49599500525])
    assert s.seconds()[0] == (49599300523 * 1e-6, 49599400524 * 1e-6)
    test = tmp_path / "thun_01_a.csv"
    test.write_text("# from_timestamp_us, to_timestamp_us, file_index\n10, 20, 820\n15,30,830\n")
    s = dsec.read_window_spans(test)
    np.testing.assert_array_equal(s.file_index, [820, 830])


@pytest.mark.parametrize("text, message", [
    ("1, 2\n3\n", "line 2: expected 'from_timestamp_us, to_timestamp_us[, file_index]' (2 values, as the lines"),
    ("1, 2, 3\n4, 5\n", "line 2: expected"),
    ("1, 2, 3, 4\n", "line 1: expected"),
    ("1.5, 2\n", "line 1: not whole numbers"),
    ("5, 5\n", "line 1: the window ends at 5 us, not after its start 5 us"),
    ("# header only\n", "no window"),
    ("1, 99999999999999999999\n", "line 1: a value beyond 64-bit integers"),
    ("1, 2, 7\n3, 4, -1\n", "line 2: file_index -1 is negative"),
])
def test_read_window_spans_refuses(tmp_path, text, message):
    path = tmp_path / "w.txt"
    path.write_text(text)
    with pytest.raises(DsecFormatError, match="w.txt") as err:
        dsec.read_window_spans(path)
    assert message in str(err.value)


def test_read_rectify_map(tmp_path):
    rng = np.random.default_rng(1)
    m = rng.uniform(-5, 600, (4, 6, 2)).astype(np.float32)
    path = tmp_path / "rectify_map.h5"
    with h5py.File(path, "w") as f:
        f["rectify_map"] = m
    mx, my = dsec.read_rectify_map(path, (4, 6))
    np.testing.assert_array_equal(mx, m[..., 0])
    np.testing.assert_array_equal(my, m[..., 1])
    with pytest.raises(DsecFormatError, match="rectify_map is 4 x 6 .* sensor 480 x 640"):
        dsec.read_rectify_map(path, (480, 640))
    m[2, 3, 1] = np.nan
    with h5py.File(path, "w") as f:
        f["rectify_map"] = m
    with pytest.raises(DsecFormatError, match="NaN/inf at 1 pixel.*x = 3, y = 2"):
        dsec.read_rectify_map(path)
    with h5py.File(path, "w") as f:
        f["map"] = m
    with pytest.raises(DsecFormatError, match="no dataset rectify_map"):
        dsec.read_rectify_map(path)
    with h5py.File(path, "w") as f:
        f["rectify_map"] = m[..., 0]
    with pytest.raises(DsecFormatError, match=r"must be \(H, W, 2\)"):
        dsec.read_rectify_map(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_read_rectify_map_names_a_named_pipe(tmp_path):
    """``cmax solve --rectify-map PIPE``: h5py's open waited for a writer for ever (hence a process of its own here)."""
    from tests._proc import reader_error_on

    pipe = tmp_path / "rectify_map.h5"
    os.mkfifo(pipe)
    assert reader_error_on(pipe, "cmax.dsec", "read_rectify_map") == f"{pipe}: not a regular file\n"


def test_a_blosc_zstd_file_reads_where_hdf5plugin_is_installed(tmp_path):
    """DSEC's own compression (Blosc with ZSTD): the reader registers the filter itself once hdf5plugin is importable
    (``pip install -e '.[dsec]'``; checked with hdf5plugin 7.1.0)."""
    hdf5plugin = pytest.importorskip("hdf5plugin")
    arrays = _arrays()
    blosc = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)
    src = DsecEvents(_write(tmp_path / "events.h5", *arrays, **blosc))
    got, ref = src.events(0, len(arrays[0])), _reference(*arrays)
    for k in "xytp":
        np.testing.assert_array_equal(getattr(got, k), getattr(ref, k))
