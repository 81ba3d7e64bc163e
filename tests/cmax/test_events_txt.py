"""``cmax.events.load_txt``: event text files ``t x y p`` (the Event Camera Dataset's events.txt layout)."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from cmax.events import (
    EventsError,
    event_file_time_dtype,
    from_arrays,
    load_event_file,
    load_txt,
    txt_time_dtype,
)


def _events(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 2.0, n))
    return t, rng.integers(0, 240, n), rng.integers(0, 180, n), rng.integers(0, 2, n)


def _write(path, lines):
    path.write_text("".join(f"{line}\n" for line in lines))
    return path


def test_ecd_layout_reads_as_the_same_arrays(tmp_path):
    t, x, y, p = _events()
    lines = [f"{a:.9f} {b} {c} {d}" for a, b, c, d in zip(t, x, y, p, strict=True)]
    ev = load_txt(_write(tmp_path / "events.txt", lines))
    ref = from_arrays(x, y, [float(f"{a:.9f}") for a in t], p)
    assert len(ev) == len(t) and ev.sensor_size is None
    for k in "xytp":
        np.testing.assert_array_equal(getattr(ev, k), getattr(ref, k))
    assert set(np.unique(ev.p)) == {-1, 1}  # (0/1 polarity: 0 is negative)


def test_integer_times_are_exact_microseconds_unless_a_unit_is_given(tmp_path):
    t_us = np.array([1468939993067416, 1468939993067417, 1468939993167416])  # epoch microseconds (MVSEC era)
    path = _write(tmp_path / "ev.txt", [f"{v} 3 4 1" for v in t_us])
    assert txt_time_dtype(path) == np.int64 and event_file_time_dtype(path) == np.int64
    ev = load_txt(path)
    np.testing.assert_array_equal(ev.t, t_us.astype(np.float64) * 1e-6)
    small = _write(tmp_path / "ns.txt", ["1000 1 2 1", "2500 1 2 0"])
    np.testing.assert_allclose(load_txt(small, time_unit="ns").t, [1e-6, 2.5e-6])
    np.testing.assert_allclose(load_txt(small).t, [1e-3, 2.5e-3])
    assert txt_time_dtype(_write(tmp_path / "f.txt", ["1.5e-3 1 2 1"])) == np.float64


def test_header_comments_commas_and_gzip(tmp_path):
    lines = ["# from a simulator", "240 180", "", "0.001,1,2,1", "0.002, 3, 4, -1  # a comment", "0.003 5 6 1"]
    ev = load_txt(_write(tmp_path / "ev.txt", lines[:5]))
    assert ev.sensor_size == (180, 240) and len(ev) == 2
    np.testing.assert_array_equal(ev.x, [1, 3])
    np.testing.assert_array_equal(ev.p, [1, -1])
    with pytest.warns(UserWarning, match=r"sensor size 200 x 300 \(H x W\) given, but its 'width height' first "
                                         r"line says 180 x 240; using 200 x 300$"):
        assert load_txt(tmp_path / "ev.txt", sensor_size=(200, 300)).sensor_size == (200, 300)  # (the caller's wins)
    plain = _write(tmp_path / "plain.txt", ["240 180", "0.001 1 2 1", "0.003 5 6 0"])
    gz = tmp_path / "plain.txt.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    a, b = load_txt(plain), load_event_file(gz)
    assert b.sensor_size == a.sensor_size == (180, 240)
    for k in "xytp":
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_one_event_and_none(tmp_path):
    assert len(load_txt(_write(tmp_path / "one.txt", ["0.5 1 2 1"]))) == 1
    empty = load_txt(_write(tmp_path / "none.txt", ["# no events", "240 180"]))
    assert len(empty) == 0 and empty.sensor_size == (180, 240)


@pytest.mark.parametrize(("lines", "message"), [
    (["0.1 1 2"], "line 1: expected an event 't x y p' (4 values), got 3: '0.1 1 2'"),
    (["# c", "0.1 1 2 1 9"], "line 2: expected an event 't x y p' (4 values), got 5"),
    (["0 0", "0.1 1 2 1"], "line 1: the sensor size line '0 0' must give a positive width and height"),
    (["10 1 2 1", "20.5 3 4 0"], "times were read as integers, as the first event's is written"),
    (["0.1 1 2 1", "0.2 1 2"], "not events 't x y p' (numpy: the dtype passed requires 4 columns but 3 were found"),
    (["0.1 1 2 1", "0.2 1 two 1"], "could not convert string 'two'"),
    (["0.1 1 2 1", "0.2 1 2 7"], "polarity values [1.0, 7.0] are not one of the encodings"),
    (["0.2 1 2 1", "0.1 1 2 1"], "sorted"),
])
def test_bad_files_name_the_problem(tmp_path, lines, message):
    path = _write(tmp_path / "bad.txt", lines)
    with pytest.raises(EventsError) as info:
        load_txt(path)
    assert message in str(info.value) and str(path) in str(info.value)
    assert "usecols" not in str(info.value)  # (numpy's hint to its own callers is not passed on)


def test_files_that_are_no_text(tmp_path):
    with pytest.raises(EventsError, match="no such file"):
        load_txt(tmp_path / "missing.txt")
    with pytest.raises(EventsError, match="not a regular file"):
        load_txt(tmp_path)
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(EventsError, match="cannot read as an event text file .UnicodeDecodeError"):
        load_txt(tmp_path / "bin.txt")
    (tmp_path / "bad.txt.gz").write_bytes(b"not gzip at all")
    with pytest.raises(EventsError, match="cannot read as an event text file"):
        load_txt(tmp_path / "bad.txt.gz")


def test_gzip_whatever_the_case_of_its_name(tmp_path):
    """A name ending .GZ (or .Gz) is read through gzip as .gz is: numpy's own decompression of a path looks at a
    lower-case suffix only, and read the compressed bytes as text."""
    plain = _write(tmp_path / "plain.txt", ["240 180", "0.001 1 2 1", "0.003 5 6 0"])
    for name in ("EVENTS.TXT.GZ", "events.txt.Gz"):
        gz = tmp_path / name
        gz.write_bytes(gzip.compress(plain.read_bytes()))
        a, b = load_txt(plain), load_event_file(gz)
        assert b.sensor_size == a.sensor_size == (180, 240) and len(b) == 2
        for k in "xytp":
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


@pytest.mark.parametrize(("lines", "where"), [
    (["# a", "# b", "240 180", "0.1 1 2 1", "", "# c", "0.2 1 x 1"], "line 7: "),
    (["# a", "10 1 2 1", "20 3 4 0", "20.5 3 4 0"], "line 4: "),
    (["0.1,1,2,1", "# c", "0.2,1,2"], "line 3: "),
])
def test_a_bad_event_line_is_named_by_its_line_in_the_file(tmp_path, lines, where):
    """numpy's "at row N" counts the rows after the first event's (from 0 in one message, 1 in another): the
    message names the line in the file, and quotes it, instead."""
    path = _write(tmp_path / "bad.txt", lines)
    with pytest.raises(EventsError) as info:
        load_txt(path)
    text = str(info.value)
    assert text.startswith(f"{path}: {where}not events 't x y p' (numpy: ") and " row " not in text, text
    assert text.endswith(f": {lines[-1]!r}"), text


def test_bytes_past_the_first_event_that_are_no_utf8(tmp_path):
    """Bytes that are no UTF-8 past the first event line are the file's unreadable text (a UnicodeDecodeError is
    a ValueError, which was taken for numpy's refusal of the events)."""
    path = tmp_path / "latin1.txt"
    events = b"".join(b"0.%06d 1 2 1\n" % k for k in range(1000))  # (past the first chunk the layout decodes)
    path.write_bytes(events + b"# caf\xe9\n0.2 1 2 0\n")
    with pytest.raises(EventsError, match=r"latin1.txt: cannot read as an event text file \(UnicodeDecodeError"):
        load_txt(path)


def test_events_after_more_comment_lines_than_are_scanned(tmp_path):
    """Events past the lines the layout is looked for in are an error, not a file of no events (which it read as,
    its events dropped without a word); as many comment lines as are scanned, less one, still read."""
    from cmax.events import _TXT_SCAN_LINES

    many = _write(tmp_path / "many.txt", ["# header"] * _TXT_SCAN_LINES + ["0.1 1 2 1", "0.2 3 4 0"])
    with pytest.raises(EventsError, match=f"many.txt: no event 't x y p' in its first {_TXT_SCAN_LINES} lines"):
        load_txt(many)
    fewer = _write(tmp_path / "fewer.txt", ["# header"] * (_TXT_SCAN_LINES - 1) + ["0.1 1 2 1", "0.2 3 4 0"])
    assert len(load_txt(fewer)) == 2


def test_a_byte_order_mark_is_skipped(tmp_path):
    path = tmp_path / "bom.txt"
    path.write_bytes(b"\xef\xbb\xbf" + b"240 180\n0.5 1 2 1\n0.6 3 4 0\n")
    ev = load_txt(path)
    assert len(ev) == 2 and ev.sensor_size == (180, 240)
