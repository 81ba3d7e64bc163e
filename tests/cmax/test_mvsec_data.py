"""MVSEC data files: writer/reader round trip, lazy slicing, time search, frame windows, bad files."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest

from cmax.events import EventsError
from cmax.mvsec import DEFAULT_SENSOR_SIZE, MvsecData, MvsecFormatError, write_mvsec_data

H, W = 12, 16


def _events(n: int, seed: int, t_start: float = 1.5e9) -> np.ndarray:
    """(n, 4) MVSEC rows with repeated timestamps (microsecond grid) to exercise ties."""
    rng = np.random.default_rng(seed)
    t = t_start + np.sort(rng.integers(0, 200_000, n)) * 1e-6
    return np.stack([rng.integers(0, W, n), rng.integers(0, H, n), t, rng.choice([-1.0, 1.0], n)], axis=1)


def _sequence(tmp_path, n: int = 6000, frames: int = 9, right: bool = True, name: str = "seq_data.hdf5"):
    ev = _events(n, 0)
    t = ev[:, 2]
    # the first frame comes before any event (index -1), one frame sits exactly on an event time
    ts = np.linspace(t[0] - 0.01, t[-1] - 0.001, frames)
    ts[4] = t[n // 2]
    ts.sort()
    img = np.random.default_rng(1).integers(0, 256, (frames, H, W)).astype(np.uint8)
    cams = {"left": {"events": ev, "image_raw": img, "image_raw_ts": ts}}
    if right:
        cams["right"] = {"events": _events(n // 2, 2), "image_raw": None, "image_raw_ts": None}
    imu = (np.random.default_rng(3).normal(size=(20, 6)), np.linspace(t[0], t[-1], 20))
    path = write_mvsec_data(tmp_path / name, cams, imu=imu)
    return path, ev, ts, img, imu


def test_round_trip(tmp_path):
    path, ev, ts, img, imu = _sequence(tmp_path)
    with h5py.File(path, "r") as f:
        assert f["davis/left/events"].dtype == np.float64 and f["davis/left/events"].shape == ev.shape
        assert f["davis/left/image_raw"].compression == "lzf" and f["davis/left/image_raw"].chunks == (
            1,
            H,
            W,
        )
        assert f["davis/left/image_raw_event_inds"].dtype == np.int64
        assert "image_raw" not in f["davis/right"]
    with MvsecData(path) as data:
        assert data.sensor_size == (H, W) and data.num_events == len(ev)
        np.testing.assert_array_equal(data.image_ts, ts)
        np.testing.assert_array_equal(data.images(2, 5), img[2:5])
        naive = np.array([np.count_nonzero(ev[:, 2] < s) - 1 for s in ts])  # last event before each frame
        np.testing.assert_array_equal(data.image_event_inds, naive)
        assert naive[0] == -1
        e = data.events(100, 250)
        np.testing.assert_array_equal(e.x, ev[100:250, 0].astype(np.float32))
        np.testing.assert_array_equal(e.y, ev[100:250, 1].astype(np.float32))
        np.testing.assert_array_equal(e.t, ev[100:250, 2])
        np.testing.assert_array_equal(e.p, ev[100:250, 3].astype(np.int8))
        assert e.sensor_size == (H, W)
        got_imu = data.imu()
        np.testing.assert_array_equal(got_imu[0], imu[0])
        np.testing.assert_array_equal(got_imu[1], imu[1])
    right = MvsecData(path, "right")
    assert (
        right.sensor_size == DEFAULT_SENSOR_SIZE and right.num_events == len(ev) // 2 and right.imu() is None
    )
    right.close()


def test_search_time_matches_numpy_and_reads_little(tmp_path, monkeypatch):
    path, ev, _, _, _ = _sequence(tmp_path, n=20000)
    t = ev[:, 2]
    data = MvsecData(path)
    queries = np.concatenate(
        [t[[0, 1, 7, 4095, 4096, 9999, len(t) - 1]], t[[0, 5000]] + 5e-7, [t[0] - 1, t[-1] + 1]]
    )
    reads = []
    original = h5py.Dataset.__getitem__

    def counting(self, sel):
        out = original(self, sel)
        if self.name.endswith("/events"):
            reads.append(np.size(out))
        return out

    monkeypatch.setattr(h5py.Dataset, "__getitem__", counting)
    for q in queries:
        assert data.search_time(q) == np.searchsorted(t, q, side="left"), q
    # per query: single values while bisecting, then one block of at most 4096 times
    assert max(reads) <= 4096 and sum(reads) <= len(queries) * (4096 + 40)
    reads.clear()
    e = data.events_between_times(t[300], t[900])
    np.testing.assert_array_equal(e.t, t[(t >= t[300]) & (t < t[900])])
    # slicing reads exactly the requested rows, never the whole dataset
    assert reads[-1] == 4 * len(e) and max(reads) <= 4096
    data.close()


def test_frame_windows_hold_the_events_of_the_half_open_span(tmp_path):
    path, ev, ts, _, _ = _sequence(tmp_path)
    t = ev[:, 2]
    data = MvsecData(path)
    for dt in (1, 4):
        windows = data.frame_windows(dt)
        assert len(windows) == len(ts) - dt
        for i, (t0, t1, e0, e1) in enumerate(windows):
            assert (t0, t1) == (ts[i], ts[i + dt])
            mask = (t >= t0) & (t < t1)
            assert (e0, e1) == (np.flatnonzero(mask)[0], np.flatnonzero(mask)[-1] + 1)
            np.testing.assert_array_equal(data.events(e0, e1).t, t[mask])
    assert [w[0] for w in data.frame_windows(1, step=3, start=1)] == [ts[1], ts[4], ts[7]]
    assert len(data.frame_windows(1, stop=3)) == 3
    with pytest.raises(ValueError, match="dt must be >= 1"):
        data.frame_windows(0)
    data.close()


def test_frame_windows_refuse_frame_counts_that_are_not_integers(tmp_path):
    """int() truncated a dt of 2.5 to 2 (the windows of dt = 2, unsaid) and took "2" and True as frame counts."""
    path, _, ts, _, _ = _sequence(tmp_path)
    with MvsecData(path) as data:
        for name, bad in (("dt", 2.5), ("dt", True), ("step", "2"), ("start", 1.5), ("stop", 3.9), ("dt", None)):
            with pytest.raises(TypeError, match=f"{name} must be an integer, got {bad!r}"):
                data.frame_windows(**{"dt": 1, name: bad})
        # numpy integers are integers
        windows = data.frame_windows(np.int64(2), step=np.int32(3), start=np.uint8(1), stop=np.int64(5))
        assert [w[:2] for w in windows] == [(ts[1], ts[3]), (ts[4], ts[6])]


def test_frame_windows_of_indices_of_another_convention_past_the_last_event(tmp_path):
    """``image_raw_event_inds`` written as ``searchsorted(t, ts)`` (the first event at or after each frame, not the
    last one before it) is N at a frame after the last event: the windows come from the event times, with the
    warning of any other disagreeing index, as where no frame follows the last event (the out-of-range index was
    an error that refused the whole file). The property itself still holds the documented range."""
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)
    t = ev[:, 2]
    later = np.append(ts, t[-1] + 0.01)  # a last frame after the last event

    def other_convention(f):
        for key, values in (("image_raw_ts", later), ("image_raw_event_inds", np.searchsorted(t, later))):
            del f[f"davis/left/{key}"]
            f[f"davis/left/{key}"] = values
        del f["davis/left/image_raw"]

    _edit(path, other_convention)
    assert np.searchsorted(t, later)[-1] == len(t)
    with MvsecData(path) as data:
        for dt, step in ((1, 1), (3, 2)):
            with pytest.warns(UserWarning, match=r"image_raw_event_inds: frame \d+: index \d+ is not the last event"):
                windows = data.frame_windows(dt, step=step)
            assert windows == [(later[i], later[i + dt], np.count_nonzero(t < later[i]),
                                np.count_nonzero(t < later[i + dt])) for i in range(0, len(later) - dt, step)]
        assert windows[-1][3] == len(t)
        with pytest.raises(MvsecFormatError, match=r"image_raw_event_inds: values must lie in \[-1, N-1\]"):
            _ = data.image_event_inds


@pytest.mark.parametrize("size", [(12.5, 16), (0, 0), (12, 16, 3), ("12", "16"), (True, 16)])
def test_a_sensor_size_that_is_no_two_positive_integers_is_refused(tmp_path, size):
    """int() truncated (12.5, 16) to the frames' 12 x 16 unsaid, and a size of (0, 0) was said not to match the
    frames; refused as DsecEvents refuses it, naming the file. Two whole numbers are taken (numpy's too)."""
    path, *_ = _sequence(tmp_path, right=False)
    with pytest.raises(MvsecFormatError, match=r"seq_data.hdf5: sensor_size must be \(height, width\), two positive"):
        MvsecData(path, sensor_size=size)
    assert MvsecData(path, sensor_size=(np.int64(H), 16.0)).sensor_size == (H, W)


def test_pickles_as_path_and_reopens(tmp_path):
    path, ev, _, _, _ = _sequence(tmp_path)
    data = MvsecData(path, "left").open()
    clone = pickle.loads(pickle.dumps(data))
    assert clone._file is None  # no handle travels
    np.testing.assert_array_equal(clone.events(10, 20).t, ev[10:20, 2])
    clone.close()
    data.close()


def test_bad_files_give_clear_errors(tmp_path):
    path, ev, _, _, _ = _sequence(tmp_path, right=False)
    with pytest.raises(MvsecFormatError, match="no such file"):
        MvsecData(tmp_path / "missing_data.hdf5").open()
    text = tmp_path / "text_data.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(MvsecFormatError, match="text_data.hdf5: cannot open as HDF5"):
        MvsecData(text).open()
    half = tmp_path / "half_data.hdf5"
    blob = path.read_bytes()
    half.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(MvsecFormatError, match="half_data.hdf5"):
        with MvsecData(half) as d:
            d.events(0, d.num_events)
    with pytest.raises(MvsecFormatError, match=r"camera 'right' absent .*cameras present: \['left'\]"):
        MvsecData(path, "right").open()
    with pytest.raises(MvsecFormatError, match="camera must be one of"):
        MvsecData(path, "center")
    with pytest.raises(
        MvsecFormatError, match=r"sensor size 10x16 \(H x W\) does not match the file's frames, 12x16"
    ):
        MvsecData(path, sensor_size=(10, 16)).open()


def _edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f.__delitem__("davis/left/events"), "davis/left/events: missing key"),
        (
            lambda f: (
                f.__delitem__("davis/left/events"),
                f.create_dataset("davis/left/events", data=np.zeros((5, 3))),
            ),
            r"davis/left/events: must have shape \(N, 4\)",
        ),
        (
            lambda f: (
                f.__delitem__("davis/left/events"),
                f.create_dataset("davis/left/events", data=np.zeros((5, 4), np.int32)),
            ),
            "davis/left/events: must be floating point",
        ),
        (
            lambda f: (
                f.__delitem__("davis/left/image_raw"),
                f.create_dataset("davis/left/image_raw", data=np.zeros((9, H, W), np.float32)),
            ),
            "davis/left/image_raw: must be uint8",
        ),
        (
            lambda f: (
                f.__delitem__("davis/left/image_raw_ts"),
                f.create_dataset("davis/left/image_raw_ts", data=np.zeros(4)),
            ),
            "image_raw_ts: has 4 entries but image_raw has 9 frames",
        ),
    ],
)
def test_wrong_keys_shapes_dtypes(tmp_path, edit, message):
    path, _, _, _, _ = _sequence(tmp_path, right=False)
    _edit(path, edit)
    with pytest.raises(MvsecFormatError, match=message):
        MvsecData(path).open()


def test_bad_content_is_named(tmp_path):
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)

    # indices that do not follow searchsorted(t, ts) - 1
    def shift(f):
        f["davis/left/image_raw_event_inds"][5] += 3

    _edit(path, shift)
    with pytest.warns(UserWarning, match="frame 5: index .* is not the last event before"):
        windows = MvsecData(path).frame_windows(1)
    t = ev[:, 2]  # the windows come from the event times instead
    assert [(e0, e1) for _, _, e0, e1 in windows] == [
        (np.count_nonzero(t < ts[i]), np.count_nonzero(t < ts[i + 1])) for i in range(len(ts) - 1)
    ]
    # events not sorted by time cannot be searched: named, not windows of the wrong events
    def shuffle(f):
        rows = f["davis/left/events"][:]
        f["davis/left/events"][...] = rows[np.random.default_rng(0).permutation(len(rows))]

    _edit(path, shuffle)
    with pytest.warns(UserWarning, match="is not the last event before"), \
            pytest.raises(MvsecFormatError, match=r"davis/left/events: not sorted by time: t\[\d+\] = .*go back "
                                                  r"in time\); the windows are cut by time: sort the rows by t"):
        MvsecData(path).frame_windows(1)
    # a missing time key is named when it is needed
    _edit(path, lambda f: f.__delitem__("davis/left/image_raw_ts"))
    with pytest.raises(MvsecFormatError, match="davis/left/image_raw_ts: missing key"):
        MvsecData(path).frame_windows(1)
    # events outside the sensor size (no frames: the size is given)
    bad = ev.copy()
    bad[7, 0] = 40
    p2 = write_mvsec_data(tmp_path / "wide_data.hdf5", {"left": {"events": bad}})
    data = MvsecData(p2, sensor_size=(H, W))
    data.events(0, 7)
    with pytest.raises(
        MvsecFormatError, match=r"davis/left/events: rows \[0, 10\): .*outside the sensor 12x16"
    ):
        data.events(0, 10)
    data.close()


def test_float32_times_warn_where_they_lose_microseconds(tmp_path):
    """float32 event times: near t = 1000 s (the simulator's clock) they are 61 us apart, a warning; the
    refusal for times whose steps exceed a millisecond (MVSEC's epoch clock) is in tests/scripts/test_cli.py."""
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)

    def narrow(f):
        rows = f["davis/left/events"][:]
        del f["davis/left/events"]
        rows[:, 2] += 1000.0 - rows[0, 2]  # the simulator's clock starts at 1000 s
        f["davis/left/events"] = rows.astype(np.float32)

    _edit(path, narrow)
    with pytest.warns(UserWarning, match=r"times stored as float32 are 6.1e-05 s apart at t = 100\d"):
        MvsecData(path).open().close()


def test_float32_frame_times_are_held_to_the_events_rule(tmp_path):
    """image_raw_ts stored as float32: the frame windows' bounds are those times, so the events' rule holds
    (MVSEC's epoch clock, 128 s apart: refused; every window was zero_duration, after a warning about the
    indices), the simulator's clock at 1000 s warns."""
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)

    def narrow(offset):
        def edit(f):
            del f["davis/left/image_raw_ts"]
            f["davis/left/image_raw_ts"] = (ts + offset).astype(np.float32)
        return edit

    _edit(path, narrow(0.0))
    with pytest.raises(MvsecFormatError, match=r"davis/left/image_raw_ts: times stored as float32 are 128 s apart at "
                                               r"t = 1\.5e\+09 s; store the frame times as float64 \(the frame "
                                               r"windows' bounds are lost\)"):
        MvsecData(path).open()
    _edit(path, narrow(1000.0 - ts[0]))
    with pytest.warns(UserWarning, match=r"image_raw_ts: times stored as float32 are 6.1e-05 s apart at t = 100\d"):
        MvsecData(path).open().close()


def test_float32_imu_times_are_held_to_the_events_rule(tmp_path):
    """imu_ts stored as float32 on MVSEC's epoch clock (128 s apart) is named as such, not left to ``--gyro``'s
    'times must increase strictly (ts[0] = 1500000000.0, ts[1] = 1500000000.0)'."""
    ev = _events(200, 7)
    ts = 1.5e9 + np.arange(50) / 1000.0
    path = write_mvsec_data(tmp_path / "i_data.hdf5", {"left": {"events": ev, "sensor_size": (H, W)}},
                            imu=(np.zeros((50, 6)), ts))
    with MvsecData(path) as data:
        np.testing.assert_array_equal(data.imu()[1], ts)

    def narrow(f):
        del f["davis/left/imu_ts"]
        f["davis/left/imu_ts"] = ts.astype(np.float32)

    _edit(path, narrow)
    with MvsecData(path) as data, pytest.raises(MvsecFormatError, match=r"i_data.hdf5: davis/left/imu_ts: times stored "
                                                                        r"as float32 are 128 s apart"):
        data.imu()


def test_imu_arrays_of_other_shapes_are_named(tmp_path):
    """An imu that is not (K, 6) beside imu_ts (K,) is refused naming the file and key (it reached --gyro's reader,
    whose error named no file)."""
    ev = _events(200, 7)
    ts = 1000.0 + np.arange(50) / 1000.0
    path = write_mvsec_data(tmp_path / "i_data.hdf5", {"left": {"events": ev, "sensor_size": (H, W)}},
                            imu=(np.zeros((50, 6)), ts))

    def gyro_only(f):
        del f["davis/left/imu"]
        f["davis/left/imu"] = np.zeros((50, 3))

    _edit(path, gyro_only)
    with MvsecData(path) as data, pytest.raises(MvsecFormatError, match=r"i_data.hdf5: davis/left/imu: must have "
                                                                        r"shape \(50, 6\).*got \(50, 3\)"):
        data.imu()

    def column(f):
        del f["davis/left/imu"]
        f["davis/left/imu"] = np.zeros((50, 6))
        del f["davis/left/imu_ts"]
        f["davis/left/imu_ts"] = ts[:, None]

    _edit(path, column)
    with MvsecData(path) as data, pytest.raises(MvsecFormatError, match=r"davis/left/imu_ts: must be 1-D"):
        data.imu()


def test_transposed_events_are_named(tmp_path):
    """A file holding MVSEC's events as (4, N), one row per field, was refused naming the shape alone."""
    ev = _events(100, 5)
    transposed = tmp_path / "t_data.hdf5"
    with h5py.File(transposed, "w") as f:
        f["davis/left/events"] = ev.T
    with pytest.raises(MvsecFormatError, match=r"t_data.hdf5: davis/left/events: must have shape \(N, 4\) \[x, y, t, "
                                               r"p\], got \(4, 100\) \(transposed: .* store its transpose, shape "
                                               r"\(100, 4\)\)"):
        MvsecData(transposed).open()


def test_writer_validates_and_is_atomic(tmp_path):
    ev = _events(100, 5)
    with pytest.raises(MvsecFormatError, match="not sorted"):
        write_mvsec_data(tmp_path / "a_data.hdf5", {"left": {"events": ev[::-1]}})
    bad = ev.copy()
    bad[3, 3] = 0
    with pytest.raises(MvsecFormatError, match="polarity"):
        write_mvsec_data(tmp_path / "a_data.hdf5", {"left": {"events": bad}})
    with pytest.raises(MvsecFormatError, match=r"shape \(N, 4\)"):
        write_mvsec_data(tmp_path / "a_data.hdf5", {"left": {"events": ev[:, :3]}})
    with pytest.raises(MvsecFormatError, match=r"shape \(N, 4\) \[x, y, t, p\], got \(4, \d+\) \(transposed: one row "):
        write_mvsec_data(tmp_path / "a_data.hdf5", {"left": {"events": ev.T}})
    with pytest.raises(MvsecFormatError, match="image_raw given without image_raw_ts"):
        write_mvsec_data(
            tmp_path / "a_data.hdf5", {"left": {"events": ev, "image_raw": np.zeros((1, H, W), np.uint8)}}
        )
    with pytest.raises(MvsecFormatError, match="camera must be one of"):
        write_mvsec_data(tmp_path / "a_data.hdf5", {"top": {"events": ev}})
    assert list(tmp_path.iterdir()) == []
    path = write_mvsec_data(
        tmp_path / "a_data.hdf5", {"left": {"events": ev, "image_raw_ts": ev[[0, 50], 2]}}
    )
    assert [p.name for p in tmp_path.iterdir()] == ["a_data.hdf5"]
    with MvsecData(path) as d:
        assert d.image_event_inds.tolist() == [-1, np.count_nonzero(ev[:, 2] < ev[50, 2]) - 1]
        assert d.frame_windows(1) == [(ev[0, 2], ev[50, 2], 0, np.count_nonzero(ev[:, 2] < ev[50, 2]))]


def test_sensor_size_of_a_camera_without_frames(tmp_path):
    ev = _events(200, 7)
    path = write_mvsec_data(
        tmp_path / "s_data.hdf5",
        {
            "left": {"events": ev, "image_raw_ts": ev[[0, 100], 2], "sensor_size": (H, W)},
            "right": {"events": ev},
        },
    )
    assert MvsecData(path).sensor_size == (H, W)
    assert MvsecData(path, "right").sensor_size == DEFAULT_SENSOR_SIZE
    with pytest.raises(MvsecFormatError, match="outside the sensor 5x16"):
        write_mvsec_data(tmp_path / "t_data.hdf5", {"left": {"events": ev, "sensor_size": (5, W)}})
    with pytest.raises(MvsecFormatError, match="differs from the frames"):
        write_mvsec_data(
            tmp_path / "t_data.hdf5",
            {
                "left": {
                    "events": ev,
                    "image_raw": np.zeros((1, H, W), np.uint8),
                    "image_raw_ts": ev[:1, 2],
                    "sensor_size": (H, W + 1),
                }
            },
        )


@pytest.mark.parametrize("value", [np.array([b"48", b"64"]), np.array([np.nan, 64.0]), np.array([48.5, 64.0]),
                                   np.array([-48, 64]), 5])
def test_a_malformed_sensor_size_attribute_is_named(tmp_path, value):
    """The camera group's ``sensor_size`` attribute must be two positive whole numbers: strings or NaN gave a
    numpy traceback, 48.5 was truncated to 48 without a word."""
    ev = _events(200, 7)
    path = write_mvsec_data(tmp_path / "s_data.hdf5", {"left": {"events": ev, "sensor_size": (H, W)}})
    _edit(path, lambda f: f["davis/left"].attrs.__setitem__("sensor_size", value))
    with pytest.raises(MvsecFormatError, match=r"s_data.hdf5: davis/left: attribute sensor_size must be \(H, W\)"):
        MvsecData(path).open()


def test_count_windows_with_a_nan_time_at_an_edge(tmp_path):
    """A window of ``count_windows`` whose first or last event's time is NaN spans its finite times (it is
    flagged invalid_events when solved); one with no finite time has no span. Before, its bounds were NaN,
    and ``cmax solve --window-events`` stopped on them."""
    ev = _events(400, 3)
    path = write_mvsec_data(tmp_path / "n_data.hdf5", {"left": {"events": ev, "sensor_size": (H, W)}})
    with MvsecData(path) as data:
        clean = data.count_windows(100)

    def nan_times(f):
        a = f["davis/left/events"][()]
        a[100, 2] = a[299, 2] = np.nan  # window 1's first event, window 2's last
        a[300:400, 2] = np.nan  # all of window 3
        del f["davis/left/events"]
        f["davis/left/events"] = a

    _edit(path, nan_times)
    with MvsecData(path) as data:
        windows = data.count_windows(100)
    assert windows[0] == clean[0]
    assert windows[1] == (float(ev[101, 2]), clean[1][1], 100, 200)
    assert windows[2] == (clean[2][0], float(ev[298, 2]), 200, 300)
    assert windows[3] == (windows[2][1], windows[2][1], 300, 400)


def test_other_kinds_of_file_are_named(tmp_path):
    """A cmax result file or an MVSEC ground-truth file given as event data: the error says what it is."""
    result = tmp_path / "pred.h5"
    with h5py.File(result, "w") as f:
        f.attrs["format"] = "cmax-result"
        f.create_dataset("t0_s", data=np.zeros(2))
    with pytest.raises(MvsecFormatError, match=r"camera 'left' absent .*'cmax-result' file .*not MVSEC event data"):
        MvsecData(result).open()
    gt = tmp_path / "seq_gt.hdf5"
    with h5py.File(gt, "w") as f:
        f.create_dataset("davis/left/depth_image_rect", data=np.zeros((2, H, W), np.float32))
        f.create_dataset("davis/left/pose", data=np.zeros((2, 4, 4)))
    with pytest.raises(MvsecFormatError, match=r"events: missing key .*ground-truth file .*_data.hdf5"):
        MvsecData(gt).open()
    # a data file that merely lacks its events keeps the plain message
    path = _sequence(tmp_path)[0]
    _edit(path, lambda f: f.__delitem__("davis/left/events"))
    with pytest.raises(MvsecFormatError, match="missing key") as info:
        MvsecData(path).open()
    assert "ground-truth" not in str(info.value) and "cmax output" not in str(info.value)


def test_search_time_refuses_float32_times_of_the_absolute_clock(tmp_path):
    """A float32 time at 1.5e9 s is a multiple of 128 s: search_time and events_between_times took it as it was (the
    events of a 128 s span for a 30 ms window, or none), and float() read the text "5" as 5 s. They read their times
    as Events.slice_time does."""
    path, ev, _, _, _ = _sequence(tmp_path, n=2000)
    t = ev[:, 2]
    data = MvsecData(path)
    t0, t1 = t[100], t[100] + 0.03
    with pytest.raises(EventsError, match=r"^t0_s = 1500000000\.0 is float32, whose values are 128 s apart there"):
        data.events_between_times(np.float32(t0), np.float32(t1))
    with pytest.raises(EventsError, match=r"^t_s = 1500000000\.0 is float32"):
        data.search_time(np.float32(t0))
    with pytest.raises(TypeError, match=r"^t_s must be a real number, got '5' \(str\)$"):
        data.search_time("5")
    e = data.events_between_times(np.float64(t0), t1)
    np.testing.assert_array_equal(e.t, t[(t >= t0) & (t < t1)])
    data.close()


def _with_inds(path, inds):
    def edit(f):
        del f["davis/left/image_raw_event_inds"]
        f["davis/left/image_raw_event_inds"] = inds

    _edit(path, edit)


def test_an_index_at_an_event_on_the_frame_time_disagrees(tmp_path):
    """``image_raw_event_inds`` is the last event *before* each frame (``searchsorted(t, ts) - 1``): an index of an
    event exactly at the frame time (``searchsorted(t, ts, 'right') - 1``, which put that event in the window
    ending there) disagrees, and the windows come from the event times."""
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)
    t = ev[:, 2]
    right = np.searchsorted(t, ts, side="right") - 1
    assert np.flatnonzero(right != np.searchsorted(t, ts) - 1).tolist() == [4]  # only the frame on an event time
    _with_inds(path, right)
    with MvsecData(path) as data, pytest.warns(UserWarning, match=r"frame 4: index \d+ is not the last event"):
        windows = data.frame_windows(1)
    assert windows == [(ts[i], ts[i + 1], np.count_nonzero(t < ts[i]), np.count_nonzero(t < ts[i + 1]))
                       for i in range(len(ts) - 1)]


def test_an_index_past_the_last_event_at_one_frame_disagrees(tmp_path):
    """An index of N (no such event) at the last frame, the others right: that frame disagrees (it is not read
    as an event index), and the windows come from the event times."""
    path, ev, ts, _, _ = _sequence(tmp_path, right=False)
    t = ev[:, 2]
    inds = np.searchsorted(t, ts) - 1
    inds[-1] = len(t)
    _with_inds(path, inds)
    with MvsecData(path) as data, pytest.warns(UserWarning, match=rf"frame {len(ts) - 1}: index {len(t)} is not"):
        windows = data.frame_windows(2)
    assert windows[-1] == (ts[-3], ts[-1], np.count_nonzero(t < ts[-3]), np.count_nonzero(t < ts[-1]))


def test_events_between_equal_times_are_none(tmp_path):
    path, ev, _, _, _ = _sequence(tmp_path, right=False)
    t = ev[:, 2]
    with MvsecData(path) as data:
        assert len(data.events_between_times(t[10], t[10])) == 0
        assert len(data.events_between_times(t[10], np.nextafter(t[10], np.inf))) == np.count_nonzero(t == t[10])
        with pytest.raises(ValueError, match="before its start"):
            data.events_between_times(t[10], t[9] - 1e-3)
