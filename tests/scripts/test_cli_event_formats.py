"""``cmax solve`` / ``cmax info`` on event text files (``t x y p``: the Event Camera Dataset's events.txt) and
DSEC event files."""

from __future__ import annotations

import gzip
import os

import h5py
import numpy as np
import pytest

from cmax.result_file import read_result
from scripts.cli import main
from tests._proc import run_python
from tests.scripts.test_cli import H, W, _moving_events, _npz


def _run(capsys, *argv):
    rc = main(["solve", *map(str, argv), "--no-progress"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _txt(tmp_path, header=True, name="events.txt", integer_times=True):
    """The events of ``test_cli._npz``, as lines 't x y p' (integer microseconds, 0/1 polarity)."""
    x, y, t, p = _moving_events()
    t_us = (t * 1e6).astype(np.int64)
    times = [str(v) for v in t_us] if integer_times else [f"{v * 1e-6:.6f}" for v in t_us]
    lines = ([f"{W} {H}"] if header else []) + [f"{a} {b} {c} {d}" for a, b, c, d in zip(times, x, y, p, strict=True)]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_solve_a_text_file_as_the_same_npz(tmp_path, capsys):
    """The same events as a .txt, a .txt.gz and an .npz give the same result (the flows bit for bit); the
    text file's format is recorded; a resume reuses every window."""
    npz, txt = _npz(tmp_path), _txt(tmp_path)
    gz = tmp_path / "events.txt.gz"
    gz.write_bytes(gzip.compress(txt.read_bytes()))
    results = {}
    for name, path in (("npz", npz), ("txt", txt), ("gz", gz)):
        out = tmp_path / f"{name}.h5"
        rc, stdout, err = _run(capsys, path, "--out", out, "--window-ms", 30)
        assert rc == 0, err
        assert "inferred" not in err  # (the header line gave the sensor size)
        results[name] = read_result(out)
    a = results["npz"]
    for name in ("txt", "gz"):
        b = results[name]
        assert b.attrs["input_format"] == "txt" and a.attrs["input_format"] == "npz"
        assert b.sensor_size == a.sensor_size == (H, W)
        np.testing.assert_array_equal(b.t0_s, a.t0_s)
        np.testing.assert_array_equal(b.num_events, a.num_events)
        np.testing.assert_array_equal(b.flow_px_per_s, a.flow_px_per_s)
        np.testing.assert_array_equal(b.loss_after, a.loss_after)
    rc, stdout, err = _run(capsys, txt, "--out", tmp_path / "txt.h5", "--window-ms", 30, "--resume")
    assert rc == 0 and "(0 solved now, 3 reused)" in stdout, err


def test_a_sensor_size_other_than_the_files_is_used_with_a_warning(tmp_path, capsys):
    """``--sensor-size`` that differs from the size an .npz (its sensor_size entry) or a .txt (its 'width height'
    line) states replaced the file's own without a word (a DSEC file's is warned about); now it is used with a
    warning naming both, and the file's own size given again warns of nothing."""
    import warnings

    npz, txt = _npz(tmp_path), _txt(tmp_path)
    for path, where in ((npz, "the sensor_size entry"), (txt, "its 'width height' first line")):
        out = tmp_path / f"{path.suffix[1:]}.h5"
        with pytest.warns(UserWarning) as record:
            rc, _, err = _run(capsys, path, "--out", out, "--window-ms", 30, "--sensor-size", H + 2, W + 3)
        assert rc == 0, err
        assert [str(w.message) for w in record] == [f"{path}: sensor size {H + 2} x {W + 3} (H x W) given, but "
                                                    f"{where} says {H} x {W}; using {H + 2} x {W + 3}"]
        assert read_result(out, load_flow=False).sensor_size == (H + 2, W + 3)
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            rc, _, err = _run(capsys, path, "--out", out, "--window-ms", 30, "--sensor-size", H, W, "--overwrite")
        assert rc == 0, err
        assert not [w for w in record if "given, but" in str(w.message)], [str(w.message) for w in record]


def test_text_without_header_infers_the_size_and_takes_time_unit(tmp_path, capsys):
    txt = _txt(tmp_path, header=False, integer_times=False)  # float seconds
    out = tmp_path / "r.h5"
    rc, _, err = _run(capsys, txt, "--out", out, "--window-events", 1000, "--time-unit", "s")
    assert rc == 0, err
    assert "inferred from the largest coordinates" in err
    r = read_result(out, load_flow=False)
    x, y, _, _ = _moving_events()
    assert r.sensor_size == (y.max() + 1, x.max() + 1) and r.num_events.tolist() == [1000] * 3
    assert "time_unit" not in r.attrs  # (seconds are how float times are read anyway)
    rc, _, err = _run(capsys, txt, "--out", tmp_path / "ms.h5", "--window-events", 1000, "--time-unit", "ms")
    assert rc == 0 and read_result(tmp_path / "ms.h5", load_flow=False).attrs["time_unit"] == "ms", err
    rc, _, err = _run(capsys, txt, "--out", tmp_path / "bad.h5", "--dt", 4)
    assert rc == 2 and "--dt applies to MVSEC .hdf5 input, not to a text file" in err


def test_bad_text_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0.1 1 2 1\n0.2 1 2\n")
    rc, out, err = _run(capsys, bad, "--out", tmp_path / "r.h5")
    assert rc == 2 and err.count("\n") == 1 and err.startswith(f"cmax: error: {bad}: line 2: not events 't x y p'"), err
    assert not (tmp_path / "r.h5").exists()


def test_info_describes_a_text_file(tmp_path, capsys):
    txt = _txt(tmp_path)
    assert main(["info", str(txt)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == f"{txt}: events (txt)"
    assert "3,000 events" in out and f"{H} x {W} (H x W)" in out


def _dsec(tmp_path, name="events.h5", offset_us=1_600_000_000_000_000):
    """The events of ``test_cli._npz`` in DSEC's layout (microseconds after ``t_offset``)."""
    x, y, t, p = _moving_events()
    t_us = (t * 1e6).astype(np.int64)
    path = tmp_path / name
    with h5py.File(path, "w") as f:
        for k, v in (("x", x.astype(np.uint16)), ("y", y.astype(np.uint16)),
                     ("t", (t_us - t_us[0]).astype(np.uint32)), ("p", p.astype(np.uint8))):
            f.create_dataset(f"events/{k}", data=v, compression="gzip")
        f["t_offset"] = np.int64(offset_us + t_us[0])
    return path


def test_solve_a_dsec_file_as_the_same_npz(tmp_path, capsys):
    """A DSEC events.h5 solves as the same events in an .npz on the same clock (bit for bit), on two jobs too
    (the reader pickles); windows by count as well; cmax info describes it."""
    x, y, t, p = _moving_events()
    npz = tmp_path / "same.npz"
    np.savez(npz, t=(t * 1e6).astype(np.int64) + 1_600_000_000_000_000, x=x, y=y, p=p, sensor_size=np.array([H, W]))
    h5 = _dsec(tmp_path)
    for extra in (["--window-ms", "30"], ["--window-events", "1000"]):
        rc, _, err = _run(capsys, npz, "--out", tmp_path / "a.h5", "--overwrite", *extra)
        assert rc == 0, err
        rc, stdout, err = _run(capsys, h5, "--out", tmp_path / "b.h5", "--overwrite", "--sensor-size", H, W,
                               "--jobs", 2, *extra)
        assert rc == 0, err
        a, b = read_result(tmp_path / "a.h5"), read_result(tmp_path / "b.h5")
        assert b.attrs["input_format"] == "dsec" and len(b) == 3
        np.testing.assert_array_equal(b.t0_s, a.t0_s)
        np.testing.assert_array_equal(b.t1_s, a.t1_s)
        np.testing.assert_array_equal(b.num_events, a.num_events)
        np.testing.assert_array_equal(b.flow_px_per_s, a.flow_px_per_s)
    rc, stdout, err = _run(capsys, h5, "--out", tmp_path / "b.h5", "--sensor-size", H, W, "--window-events",
                           1000, "--resume")
    assert rc == 0 and "(0 solved now, 3 reused)" in stdout, err
    # DSEC's own sensor size by default, said so
    rc, _, err = _run(capsys, h5, "--out", tmp_path / "c.h5")
    assert rc == 0 and "sensor size 480x640 (H x W), DSEC's" in err, err
    assert read_result(tmp_path / "c.h5", load_flow=False).sensor_size == (480, 640)
    for flag, value in (("--dt", "4"), ("--time-unit", "us")):
        rc, _, err = _run(capsys, h5, "--out", tmp_path / "d.h5", flag, value)
        assert rc == 2 and f"{flag} does not apply to a DSEC event file" in err, err
    assert main(["info", str(h5)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == f"{h5}: DSEC event file" and "3,000 events" in out



@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_named_pipe_hdf5_is_named_not_read(tmp_path):
    """An .hdf5 / .h5 that is a named pipe is the MVSEC reader's "not a regular file", as before DSEC files were
    read: the probe for DSEC's layout opened it, which waited for a writer for ever (holding the GIL: hence a
    process of its own here)."""
    for name in ("pipe.hdf5", "pipe.h5"):
        pipe = tmp_path / name
        os.mkfifo(pipe)
        code = ("import sys; from scripts.cli import main; "
                f"sys.exit(main(['solve', {str(pipe)!r}, '--out', {str(tmp_path / 'r.h5')!r}, '--no-progress']))")
        done = run_python(code, f"cmax solve {name}")
        assert done.returncode == 2 and done.stderr == f"cmax: error: {pipe}: not a regular file\n", done.stderr
