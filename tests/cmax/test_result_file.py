"""The result file: exact round trip, layout, atomic writing, validation errors, summary."""

from __future__ import annotations

import dataclasses
import os
import re

import h5py
import numpy as np
import pytest

from cmax.result_file import (
    REQUIRED_KEYS,
    ResultFileError,
    ResultWriter,
    SolveResult,
    WindowArray,
    WindowRecord,
    read_result,
    read_window_array,
    read_window_flow,
    summarize,
    update_result,
    write_result,
)

H, W, K = 6, 5, 4


def _result(seed: int = 0) -> SolveResult:
    rng = np.random.default_rng(seed)
    t0 = np.cumsum(rng.uniform(0.01, 0.02, K)) + 1.5e9
    return SolveResult(
        t0_s=t0,
        t1_s=t0 + 0.03,
        flow_px_per_s=rng.normal(size=(K, 2, H, W)).astype(np.float32),
        loss_before=rng.uniform(1, 2, K),
        loss_after=np.array([0.5, np.nan, 0.9, 1.2]),
        seconds=rng.uniform(0, 1, K),
        iterations=np.array([3, 0, 7, 11]),
        num_events=np.array([100, 2, 300, 40]),
        status=("ok", "too_few_events", "ok", "error: RuntimeError: b\u00e4d"),
        sensor_size=(H, W),
        event_i0=np.array([0, 100, 102, 402]),
        event_i1=np.array([100, 102, 402, 442]),
        extras={
            "angular_velocity_rad_per_s": rng.normal(size=(K, 3)),
            "patch_flow_px_per_s": rng.normal(size=(K, 2, 2, 3)).astype(np.float32),
            "evaluations": np.array([4, -1, 9, 12]),
        },
        attrs={
            "method": "patch_flow",
            "solver": {"patch_size": 16, "tau_refs": [0.0, 1.0], "seed": None, "names": ["a", "b"]},
            "source_file": "/x/y_data.hdf5",
            "dt_frames": 1,
        },
    )


def _assert_same(a: SolveResult, b: SolveResult) -> None:
    for name in (
        "t0_s",
        "t1_s",
        "flow_px_per_s",
        "loss_before",
        "loss_after",
        "seconds",
        "iterations",
        "num_events",
        "event_i0",
        "event_i1",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.status == b.status
    assert a.sensor_size == b.sensor_size
    assert a.attrs == b.attrs
    assert sorted(a.extras) == sorted(b.extras)
    for name in a.extras:
        np.testing.assert_array_equal(a.extras[name], b.extras[name], err_msg=name)
        assert a.extras[name].dtype == b.extras[name].dtype


def test_round_trip_is_exact_and_layout_as_documented(tmp_path):
    src = _result()
    path = write_result(tmp_path / "r.h5", src)
    back = read_result(path)
    _assert_same(src, back)
    assert back.ok.tolist() == [True, False, True, False]
    assert len(back) == K
    with h5py.File(path, "r") as f:
        for key in REQUIRED_KEYS:
            assert key in f
        flow = f["flow_px_per_s"]
        assert flow.dtype == np.float32 and flow.shape == (K, 2, H, W)
        assert flow.chunks == (1, 2, H, W) and flow.compression == "lzf"
        assert (
            f["status"].dtype.kind == "O" and h5py.check_string_dtype(f["status"].dtype).encoding == "utf-8"
        )
        assert f["iterations"].dtype.kind == "i" and f["num_events"].dtype.kind == "i"
        assert f["angular_velocity_rad_per_s"].shape == (K, 3)
        # settings are also plain, flattened attributes
        assert f.attrs["method"] == "patch_flow"
        assert int(f.attrs["solver.patch_size"]) == 16
        assert f.attrs["solver.seed"] == "None"
        np.testing.assert_array_equal(f.attrs["solver.tau_refs"], [0.0, 1.0])
        assert f.attrs["format"] == "cmax-result"
    assert [p.name for p in tmp_path.iterdir()] == ["r.h5"]  # no temporary file left behind



def _dataset_attrs(path) -> dict:
    with h5py.File(path, "r") as f:
        return {name: {k: str(v) for k, v in ds.attrs.items()} for name, ds in f.items()}


def test_the_datasets_say_their_units_and_conventions_to_a_plain_hdf5_reader(tmp_path):
    """A tool reading a result with plain h5py found the velocities' and depths' units only in file attributes
    whose names it had to know from the README, and nowhere what the flow is a rate of, which frame the velocities
    are in or how a monocular inverse depth is scaled: each dataset now has ``unit`` and ``description`` (the
    velocities ``frame``), from the file's settings; arrays update_result adds get them too."""
    from cmax.result_file import CAMERA_FRAME, METRIC_INVERSE_DEPTH_UNIT, RECTIFIED_FRAME, RELATIVE_INVERSE_DEPTH_UNIT

    src = _result()
    mono = dataclasses.replace(
        src, extras={**src.extras, "linear_velocity": np.ones((K, 3)), "inverse_depth": np.ones((K, H, W), np.float32)},
        attrs={"method": "egomotion", "linear_velocity_unit": "unit vector (direction only; monocular scale |v| = 1)",
               "inverse_depth_unit": RELATIVE_INVERSE_DEPTH_UNIT})
    got = _dataset_attrs(write_result(tmp_path / "mono.h5", mono))
    assert got["flow_px_per_s"]["unit"] == "px/s"
    assert "at t0_s, divided by t1_s - t0_s" in got["flow_px_per_s"]["description"]
    assert got["t0_s"]["unit"] == got["t1_s"]["unit"] == got["seconds"]["unit"] == "s"
    assert got["angular_velocity_rad_per_s"]["unit"] == "rad/s"
    assert got["angular_velocity_rad_per_s"]["frame"] == got["linear_velocity"]["frame"] == CAMERA_FRAME
    assert "SE(3) exponential" in got["linear_velocity"]["description"]
    assert got["linear_velocity"]["unit"].startswith("unit vector")
    assert got["inverse_depth"]["unit"] == RELATIVE_INVERSE_DEPTH_UNIT
    assert "|v| / z" in got["inverse_depth"]["description"]
    assert "evaluations" not in got or got["evaluations"] == {}  # (no meaning known: nothing said)
    stereo = dataclasses.replace(mono, attrs={"method": "stereo_egomotion", "linear_velocity_unit": "m/s",
                                              "inverse_depth_unit": METRIC_INVERSE_DEPTH_UNIT,
                                              "rectified_events": True})
    path = write_result(tmp_path / "stereo.h5", stereo)
    got = _dataset_attrs(path)
    assert (got["linear_velocity"]["unit"], got["inverse_depth"]["unit"]) == ("m/s", "1/m")
    assert "|v| / z" not in got["inverse_depth"]["description"]
    assert got["angular_velocity_rad_per_s"]["frame"] == RECTIFIED_FRAME
    update_result(path, {"linear_velocity_per_window": np.zeros((K, 3)), "linear_velocity": np.ones((K, 3))})
    got = _dataset_attrs(path)
    assert got["linear_velocity_per_window"]["unit"] == got["linear_velocity"]["unit"] == "m/s"
    assert got["linear_velocity"]["frame"] == RECTIFIED_FRAME
    assert got["flow_px_per_s"]["unit"] == "px/s"  # (kept through the copy)
    assert read_result(path).attrs == stereo.attrs  # (the settings are unchanged by them)

def test_read_without_flow_and_one_window(tmp_path):
    src = _result(1)
    path = write_result(tmp_path / "r.h5", src)
    light = read_result(path, load_flow=False)
    assert light.flow_px_per_s is None
    np.testing.assert_array_equal(light.loss_before, src.loss_before)
    np.testing.assert_array_equal(read_window_flow(path, 2), src.flow_px_per_s[2])
    with pytest.raises(ResultFileError, match="window 4 outside"):
        read_window_flow(path, 4)
    # any per-window array, one window only
    np.testing.assert_array_equal(read_window_array(path, "patch_flow_px_per_s", 1),
                                  src.extras["patch_flow_px_per_s"][1])
    with pytest.raises(ResultFileError, match="missing key 'inverse_depth'"):
        read_window_array(path, "inverse_depth", 0)


def test_streaming_writer_fills_extras_of_windows_without_them(tmp_path):
    path = tmp_path / "s.h5"
    with ResultWriter(
        path,
        2,
        (H, W),
        {"m": 1},
        {"angular_velocity_rad_per_s": ((3,), np.float64), "evaluations": ((), np.int64)},
    ) as writer:
        writer.write(
            1,
            WindowRecord(
                1.0,
                2.0,
                np.ones((2, H, W)),
                1.0,
                0.5,
                0.1,
                3,
                10,
                "ok",
                0,
                10,
                {"angular_velocity_rad_per_s": [1.0, 2.0, 3.0], "evaluations": 7},
            ),
        )
        writer.write(
            0, WindowRecord(0.0, 1.0, np.zeros((2, H, W)), np.nan, np.nan, 0.0, 0, 1, "too_few_events")
        )
    r = read_result(path)
    assert r.status == ("too_few_events", "ok")
    np.testing.assert_array_equal(r.extras["angular_velocity_rad_per_s"][1], [1, 2, 3])
    assert np.all(np.isnan(r.extras["angular_velocity_rad_per_s"][0]))
    assert r.extras["evaluations"].tolist() == [-1, 7]
    np.testing.assert_array_equal(r.flow_px_per_s[1], 1.0)


def test_bool_and_unsigned_extras_need_an_explicit_fill(tmp_path):
    """A window without an extra was filled with -1 whatever the dtype: a bool extra stored it as True and a uint8
    one as 255 (or 0), values a real window holds, so a flagged window read as real data. Such extras are refused
    (naming the extra, suggesting int64 or a float) unless their fill is given; a fill the dtype cannot hold too."""
    flagged = WindowRecord(0.0, 1.0, np.zeros((2, H, W)), np.nan, np.nan, 0.0, 0, 1, "too_few_events")
    for dtype, shown in ((np.bool_, "False"), (np.uint8, "0"), (np.uint64, "0")):
        with pytest.raises(ResultFileError, match=(
                rf"^extra array 'hit' has dtype {np.dtype(dtype)}, which holds no value for a window without it \(a "
                rf"flagged window would read as {shown}, a real answer\); store it as int64 \(-1 there\) or as a "
                r"float \(NaN there\), or give the writer its fill explicitly$")):
            ResultWriter(tmp_path / "b.h5", 1, (H, W), extra_specs={"hit": ((), dtype)})
        assert not list(tmp_path.iterdir())  # (refused before any file)
    for dtype, fill in ((np.uint8, -1), (np.int64, 1.5), (np.bool_, 2), (np.uint8, "x")):
        with pytest.raises(ResultFileError, match=rf"^extra array 'hit': fill {re.escape(repr(fill))} is not a value "
                                                  rf"of its dtype {np.dtype(dtype)}$"):
            ResultWriter(tmp_path / "b.h5", 1, (H, W), extra_specs={"hit": ((), dtype)}, fill={"hit": fill})
    path = tmp_path / "u.h5"  # an explicit fill is the caller's: stored as given
    with ResultWriter(path, 2, (H, W), extra_specs={"hit": ((), np.uint8)}, fill={"hit": 200}) as writer:
        writer.write(0, flagged)
        writer.write(1, dataclasses.replace(flagged, status="ok", extras={"hit": np.uint8(3)}))
    assert read_result(path, load_flow=False).extras["hit"].tolist() == [200, 3]
    # a whole in-memory result has every window's value: written as it is, with its dtype
    whole = read_result(path)
    whole.extras["mask"] = np.array([True, False])
    write_result(tmp_path / "w.h5", whole)
    back = read_result(tmp_path / "w.h5", load_flow=False)
    assert back.extras["mask"].dtype == np.bool_ and back.extras["mask"].tolist() == [True, False]
    assert back.extras["hit"].dtype == np.uint8 and back.extras["hit"].tolist() == [200, 3]


def test_writer_errors_leave_nothing_behind(tmp_path):
    path = tmp_path / "w.h5"
    rec = WindowRecord(0.0, 1.0, np.zeros((2, H, W)), 1.0, 1.0, 0.0, 0, 5, "ok")
    with pytest.raises(ResultFileError, match=r"windows \[1\] were never written"):
        with ResultWriter(path, 2, (H, W)) as writer:
            writer.write(0, rec)
    with pytest.raises(ResultFileError, match="flow_px_per_s has shape"):
        with ResultWriter(path, 1, (H, W)) as writer:
            writer.write(0, WindowRecord(0.0, 1.0, np.zeros((2, H + 1, W)), 1.0, 1.0, 0.0, 0, 5, "ok"))
    with pytest.raises(ResultFileError, match="not declared"):
        with ResultWriter(path, 1, (H, W)) as writer:
            writer.write(
                0,
                WindowRecord(
                    0.0, 1.0, np.zeros((2, H, W)), 1.0, 1.0, 0.0, 0, 5, "ok", 0, 5, {"omega": np.zeros(3)}
                ),
            )
    with pytest.raises(ResultFileError, match="expected \\(3,\\)"):
        with ResultWriter(path, 1, (H, W), extra_specs={"omega": ((3,), float)}) as writer:
            writer.write(
                0,
                WindowRecord(
                    0.0, 1.0, np.zeros((2, H, W)), 1.0, 1.0, 0.0, 0, 5, "ok", 0, 5, {"omega": np.zeros(4)}
                ),
            )
    with pytest.raises(ResultFileError, match="reserved"):
        ResultWriter(path, 1, (H, W), extra_specs={"status": ((), float)})
    with pytest.raises(ResultFileError, match="cannot be stored"):
        ResultWriter(path, 1, (H, W), attrs={"f": object()})
    with pytest.raises(ResultFileError, match=r"w\.h5: attribute name 'format' is reserved"):  # (names the file)
        ResultWriter(path, 1, (H, W), attrs={"format": "mine"})
    assert list(tmp_path.iterdir()) == []


def test_a_file_the_disk_cannot_hold_is_refused_before_hdf5_starts(tmp_path, monkeypatch):
    import errno
    import shutil

    import cmax.atomic as atomic

    need = 10 * (2 * H * W * 4 + 3 * 8)  # 10 windows: the flow and a (3,) float64 extra each
    real = shutil.disk_usage
    monkeypatch.setattr(atomic.shutil, "disk_usage", lambda p: real(p)._replace(free=need - 1))
    message = rf"w.h5: the result file \(uncompressed\) needs up to {need / 1e9:.3g} GB, but its disk has"
    with pytest.raises(OSError, match=message) as e:
        ResultWriter(tmp_path / "w.h5", 10, (H, W), extra_specs={"omega": ((3,), float)})
    assert e.value.errno == errno.ENOSPC and list(tmp_path.iterdir()) == []
    monkeypatch.setattr(atomic.shutil, "disk_usage", lambda p: real(p)._replace(free=need))
    ResultWriter(tmp_path / "w.h5", 10, (H, W), extra_specs={"omega": ((3,), float)}).abort()


def test_a_write_that_fails_at_close_leaves_nothing_and_names_a_full_disk(tmp_path, monkeypatch):
    import errno

    rec = WindowRecord(0.0, 1.0, np.zeros((2, H, W)), 1.0, 1.0, 0.0, 0, 5, "ok")
    writer = ResultWriter(tmp_path / "w.h5", 1, (H, W))
    writer.write(0, rec)
    real_close = writer._f.close

    def close():  # HDF5 flushes its cache at close: where a full disk shows
        real_close()
        raise RuntimeError("Disable slist on flush dest failure failed (file write failed: errno = 28, "
                           "error message = 'No space left on device')")

    monkeypatch.setattr(writer._f, "close", close)
    with pytest.raises(OSError, match=r"No space left on device \(or quota\) writing .*w.h5") as e:
        writer.commit()
    assert e.value.errno == errno.ENOSPC and list(tmp_path.iterdir()) == []


def test_existing_file_is_replaced_only_on_commit(tmp_path):
    path = write_result(tmp_path / "r.h5", _result(0))
    with pytest.raises(RuntimeError):
        with ResultWriter(path, 1, (H, W)):
            raise RuntimeError("interrupted")
    _assert_same(read_result(path), _result(0))  # the old file is intact


def test_missing_key_is_named(tmp_path):
    path = write_result(tmp_path / "r.h5", _result())
    with h5py.File(path, "a") as f:
        del f["loss_after"]
    with pytest.raises(ResultFileError, match=r"missing key\(s\) \['loss_after'\]") as info:
        read_result(path)
    assert "the file is" not in str(info.value)  # a result file, damaged: no other kind named
    # MVSEC event data given as a result: the error says what it is
    data = tmp_path / "seq_data.hdf5"
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = np.zeros((3, 4))
    with pytest.raises(ResultFileError, match=r"the file is MVSEC event data \(\*_data\.hdf5\), not a 'cmax-result'"):
        read_result(data)


def test_inconsistent_number_of_windows_is_named(tmp_path):
    path = write_result(tmp_path / "r.h5", _result())
    with h5py.File(path, "a") as f:
        del f["seconds"]
        f["seconds"] = np.zeros(K + 1)
    with pytest.raises(ResultFileError, match=r"seconds has shape \(5,\), expected \(4,\)"):
        read_result(path)
    path2 = write_result(tmp_path / "r2.h5", _result())
    with h5py.File(path2, "a") as f:
        del f["angular_velocity_rad_per_s"]
        f["angular_velocity_rad_per_s"] = np.zeros((K - 1, 3))
    with pytest.raises(ResultFileError, match="extra array angular_velocity_rad_per_s"):
        read_result(path2)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda f: f.attrs.__setitem__("attrs_json", "{bad"), "attribute attrs_json is not JSON (Expecting property"),
    (lambda f: f.attrs.__setitem__("attrs_json", "[1, 2]"),
     "attribute attrs_json must be a JSON object, got a JSON list"),
    (lambda f: (f.__delitem__("status"), f.create_dataset("status", data=np.arange(K))),
     "status must hold strings (variable-length UTF-8), got int64"),
    (lambda f: (f.__delitem__("seconds"), f.create_dataset("seconds", data=np.array([b"x"] * K))),
     "seconds must hold float64 numbers, got |S1"),
    (lambda f: (f.__delitem__("flow_px_per_s"), f.create_dataset("flow_px_per_s", data=np.full((K, 2, H, W), b"x"))),
     "flow_px_per_s must hold numbers (float32 px/s), got |S1"),
])
def test_damaged_columns_and_settings_are_named(tmp_path, edit, message):
    """A result file whose settings or columns are damaged is a ResultFileError naming the file and the key (a
    JSONDecodeError without the file, or an AttributeError / TypeError traceback in cmax info and cmax solve
    --resume before)."""
    path = write_result(tmp_path / "r.h5", _result())
    with h5py.File(path, "a") as f:
        edit(f)
    with pytest.raises(ResultFileError) as info:
        read_result(path)
    assert str(info.value).startswith(f"{path}: {message}"), info.value


def test_a_newer_or_unknown_format_version_is_refused_and_a_missing_one_read(tmp_path):
    """A result of a newer format_version (a later cmax's layout) was read without a word: every reader refuses it,
    naming the file, its version and the version this cmax reads, and update_result leaves it as it was; a version
    that is no positive integer is refused alike; a file without the attribute (written by hand) is read."""
    from cmax.result_file import FORMAT_VERSION

    path = write_result(tmp_path / "r.h5", _result())
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    before = path.read_bytes()
    newer = (rf"r\.h5: format_version {FORMAT_VERSION + 1}: the file was written by a newer cmax, and this cmax "
             rf"reads format_version {FORMAT_VERSION} \(at most\)")
    for read in (read_result, lambda p: read_result(p, load_flow=False), lambda p: read_window_flow(p, 0),
                 lambda p: read_window_array(p, "angular_velocity_rad_per_s", 0),
                 lambda p: update_result(p, attrs={"note": "x"})):
        with pytest.raises(ResultFileError, match=newer):
            read(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]
    for bad in (0, -1, 1.5, "1", np.array([1, 2])):
        with h5py.File(path, "a") as f:
            f.attrs["format_version"] = bad
        with pytest.raises(ResultFileError, match=r"r\.h5: attribute format_version is .*, not a format version "
                                                  rf"\(a positive integer; this cmax reads format_version "
                                                  rf"{FORMAT_VERSION}\)"):
            read_result(path)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = np.int32(FORMAT_VERSION)
    _assert_same(read_result(path), _result())
    with h5py.File(path, "a") as f:
        del f.attrs["format_version"]
    _assert_same(read_result(path), _result())


def test_the_format_version_is_checked_once_per_file_not_per_window(tmp_path, monkeypatch):
    """read_window_flow / read_window_array open the file for every window (the evaluation, the teacher datasets):
    the version check, about as long as reading a 260 x 346 window's flow, was made every time. It is made once
    per file, and again for a file replaced or edited since."""
    import cmax.result_file as rf
    from cmax.result_file import FORMAT_VERSION

    calls = []
    real = rf._version_problem
    monkeypatch.setattr(rf, "_version_problem", lambda path, f: calls.append(path) or real(path, f))
    path = write_result(tmp_path / "r.h5", _result())
    for k in range(K):
        read_window_flow(path, k)
        read_window_array(path, "angular_velocity_rad_per_s", k)
    assert len(calls) == 1
    with h5py.File(path, "a") as f:  # edited in place: checked again, and refused
        f.attrs["format_version"] = FORMAT_VERSION + 1
    st = path.stat()  # (its change time: on a file system of coarse timestamps the edit may share the write's tick)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(ResultFileError, match="written by a newer cmax"):
        read_window_flow(path, 0)
    write_result(path, _result())  # replaced (atomically: a new file)
    read_window_flow(path, 0)  # checked again
    assert len(calls) == 3


def test_a_window_of_an_array_that_holds_no_numbers_is_named(tmp_path):
    """read_window_array of an extra array of strings (or a scalar dataset) named neither file nor key (a bare
    ValueError, or h5py's TypeError for the scalar)."""
    path = write_result(tmp_path / "r.h5", _result())
    with h5py.File(path, "a") as f:
        f["note"] = np.array([b"a"] * K)
        f["scalar"] = 1.0
    with pytest.raises(ResultFileError, match=r"r\.h5: note must hold numbers, got \|S1"):
        read_window_array(path, "note", 0)
    with pytest.raises(ResultFileError, match=r"r\.h5: scalar: window 0 outside \[0, 0\)"):
        read_window_array(path, "scalar", 0)


def test_truncated_and_missing_files(tmp_path):
    path = write_result(tmp_path / "r.h5", _result())
    data = path.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ResultFileError, match="cut.h5"):
        read_result(cut)
    with pytest.raises(ResultFileError, match="no such file"):
        read_result(tmp_path / "nope.h5")
    text = tmp_path / "text.h5"
    text.write_text("hello")
    with pytest.raises(ResultFileError, match="cannot open as HDF5"):
        read_result(text)


def test_summarize_hand_computed():
    r = _result()
    s = summarize(r)
    # ok windows 0 and 2: 1 - after/before
    expected = np.mean([1 - 0.5 / r.loss_before[0], 1 - 0.9 / r.loss_before[2]])
    assert s["windows"] == 4 and s["ok"] == 2 and s["flagged"] == 2
    assert s["status_counts"] == {"too_few_events": 1, "error": 1}
    assert s["mean_loss_reduction"] == pytest.approx(expected, rel=1e-12)
    assert s["mean_seconds"] == pytest.approx((r.seconds[0] + r.seconds[2]) / 2, rel=1e-12)
    assert s["unchanged"] == 0
    # an ok window returned as zero flow keeps its loss: counted apart (a flagged one is not)
    r.loss_after[2] = r.loss_before[2]
    r.loss_after[1] = r.loss_before[1]
    assert summarize(r)["unchanged"] == 1


def test_empty_result_round_trip(tmp_path):
    empty = SolveResult(
        np.zeros(0),
        np.zeros(0),
        np.zeros((0, 2, H, W), np.float32),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0, np.int64),
        np.zeros(0, np.int64),
        (),
        (H, W),
    )
    back = read_result(write_result(tmp_path / "e.h5", empty))
    assert len(back) == 0 and back.sensor_size == (H, W)
    assert np.isnan(summarize(back)["mean_loss_reduction"])
    assert os.listdir(tmp_path) == ["e.h5"]


def test_lazy_extras_leave_the_per_window_maps_on_the_disk(tmp_path):
    """``lazy_extras``: extras of two or more dimensions per window are :class:`WindowArray` objects, each index
    reading that one window (in the stored dtype); the others are the arrays ``read_result`` always gave."""
    depth = np.arange(K * H * W, dtype=np.float32).reshape(K, H, W)
    res = dataclasses.replace(_result(), extras={**_result().extras, "inverse_depth": depth})
    path = write_result(tmp_path / "r.h5", res)
    lazy = read_result(path, load_flow=False, lazy_extras=True)
    whole = read_result(path, load_flow=False)
    for name in ("patch_flow_px_per_s", "inverse_depth"):
        arr = lazy.extras[name]
        assert isinstance(arr, WindowArray) and arr.shape == whole.extras[name].shape and len(arr) == K
        assert arr.dtype == whole.extras[name].dtype and arr.ndim == whole.extras[name].ndim
        for k in (0, 2, -1, np.int64(3)):
            got = arr[k]
            assert got.dtype == whole.extras[name].dtype
            np.testing.assert_array_equal(got, whole.extras[name][k])
    for name in ("angular_velocity_rad_per_s", "evaluations"):
        assert isinstance(lazy.extras[name], np.ndarray)
        np.testing.assert_array_equal(lazy.extras[name], whole.extras[name])
    arr = lazy.extras["inverse_depth"]
    with pytest.raises(IndexError, match=r"inverse_depth: window 4 outside \[0, 4\)"):
        arr[K]
    for index in (slice(0, 2), [0, 1], 1.0, True):  # (one window a read: no slice of the whole)
        with pytest.raises(TypeError, match="one window at a time"):
            arr[index]


def test_window_indices_at_both_ends(tmp_path):
    """A WindowArray takes -K (the first window) and refuses -K - 1; the writer and update_result refuse an index
    of K and of -1 (the last window, rewritten unsaid) with a ResultFileError naming the range."""
    depth = np.arange(K * H * W, dtype=np.float32).reshape(K, H, W)
    res = dataclasses.replace(_result(), extras={**_result().extras, "inverse_depth": depth})
    path = write_result(tmp_path / "r.h5", res)
    arr = read_result(path, load_flow=False, lazy_extras=True).extras["inverse_depth"]
    np.testing.assert_array_equal(arr[-K], depth[0])
    with pytest.raises(IndexError, match=r"window -5 outside \[0, 4\)"):
        arr[-K - 1]
    record = WindowRecord(0.0, 1.0, np.zeros((2, H, W)), 1.0, 1.0, 0.0, 0, 2, "ok", 0, 2)
    with ResultWriter(tmp_path / "w.h5", 2, (H, W)) as writer:
        for k in (2, -1):
            with pytest.raises(ResultFileError, match=rf"window index {k} outside \[0, 2\)"):
                writer.write(k, record)
        writer.write(0, record)
        writer.write(1, record)
    before = read_result(path).loss_after.copy()
    for j in (K, -1):
        with pytest.raises(ResultFileError, match=f"loss_after: window {j} of shape"):
            update_result(path, rows=[("loss_after", j, 0.25)])
    np.testing.assert_array_equal(read_result(path).loss_after, before)


def test_summarize_skips_zero_losses_and_lists_only_messages():
    """The mean loss reduction leaves out ok windows with ``loss_before`` 0 (no reduction to speak of, a division
    by zero); ``first_messages`` holds only the statuses carrying a message (``error: ...``), not the plain ones."""
    r = _result()
    r.loss_before[2] = 0.0
    s = summarize(r)
    assert s["mean_loss_reduction"] == pytest.approx(1 - 0.5 / r.loss_before[0], rel=1e-12)
    assert s["first_messages"] == {"error": (3, "error: RuntimeError: b\u00e4d")}
