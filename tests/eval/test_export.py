"""``cmax convert`` (``eval.export``): an MVSEC-format sequence in the Event Camera Dataset's and DSEC's layouts,
read back by this toolkit's own readers of those layouts to the same events, camera, IMU and poses."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import eval.export as export
from cmax.dsec import DsecEvents
from cmax.events import load_txt
from cmax.gyro import read_imu_txt
from cmax.mvsec import MvsecData
from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, read_calib_txt, read_camera, write_camchain
from eval.mvsec_gt import MvsecGT
from eval.poses import read_tum_poses
from eval.simulator import simulate
from scripts.cli import main


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate("rotation", tmp_path_factory.mktemp("sim"), duration_s=0.2, seed=0, progress=False,
                    camera_scale=0.25)


def test_a_dsec_file_of_another_sensor_keeps_its_size(sim, tmp_path, capsys):
    """DSEC's format holds no sensor size: the file of a sequence that is not 480 x 640 (the simulator's) was read
    back, and solved by ``cmax solve events.h5``, as DSEC's 480 x 640 unless --sensor-size was given."""
    from cmax.dsec import DSEC_SENSOR_SIZE, SENSOR_SIZE_ATTR
    from cmax.result_file import read_result

    with MvsecData(sim["data"]) as d:
        size = d.sensor_size
    assert size != DSEC_SENSOR_SIZE
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(tmp_path)]) == 0
    path = tmp_path / "events.h5"
    with h5py.File(path, "r") as f:
        stored = f["events"].attrs[SENSOR_SIZE_ATTR]
    assert stored.dtype == np.int64 and stored.tolist() == list(size)
    with DsecEvents(path) as ev:
        assert ev.sensor_size == ev.stored_sensor_size == size
    capsys.readouterr()
    assert main(["solve", str(path), "--out", str(tmp_path / "r.h5"), "--window-events", "4000", "--no-progress"]) == 0
    assert "DSEC's (the file holds none)" not in capsys.readouterr().err
    assert read_result(tmp_path / "r.h5", load_flow=False).sensor_size == size
    assert main(["info", str(path)]) == 0
    assert f"sensor {size[0]} x {size[1]} (H x W, the file's sensor_size attribute)" in capsys.readouterr().out


def test_ecd_folder_reads_back(sim, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(export, "_CHUNK", 1000)  # (several chunks)
    out = tmp_path / "ecd"
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(out), "--gt", str(sim["gt"]), "--calib",
                 str(sim["calib_dir"])]) == 0
    assert "events.txt, " in capsys.readouterr().out
    with MvsecData(sim["data"]) as d:
        ev, (imu, imu_ts) = d.events(0, d.num_events), d.imu()
    got = load_txt(out / "events.txt", ev.sensor_size)
    assert len(got) == len(ev) > 3000
    for k in "xyp":
        np.testing.assert_array_equal(getattr(got, k), getattr(ev, k))
    np.testing.assert_allclose(got.t, ev.t, rtol=0, atol=1e-9)
    cam = read_calib_txt(out / "calib.txt", ev.sensor_size)
    p = read_camera(sim["camchain"]).projection_matrix
    assert cam.intrinsics == (p[0, 0], p[1, 1], p[0, 2], p[1, 2]) and not np.any(cam.distortion_coeffs)
    rows, ts = read_imu_txt(out / "imu.txt")
    np.testing.assert_allclose(ts, imu_ts, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rows, imu, rtol=0, atol=1e-9)
    pts, poses = read_tum_poses(out / "groundtruth.txt")
    with MvsecGT(sim["gt"]) as gt:
        np.testing.assert_allclose(pts, gt.pose_ts, rtol=0, atol=1e-9)
        np.testing.assert_allclose(poses, gt.poses(), rtol=0, atol=1e-8)
    # again: refused, then replaced
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(out)]) == 2
    assert "events.txt exists; pass --overwrite" in capsys.readouterr().err


def test_dsec_file_reads_back(sim, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(export, "_CHUNK", 777)
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(tmp_path)]) == 0
    path = tmp_path / "events.h5"
    with MvsecData(sim["data"]) as d:
        ev = d.events(0, d.num_events)
    got = DsecEvents(path, ev.sensor_size).events(0, len(ev))
    for k in "xyp":
        np.testing.assert_array_equal(getattr(got, k), getattr(ev, k))
    np.testing.assert_allclose(got.t, ev.t, rtol=0, atol=0.5e-6 + 1e-9)  # (DSEC's microseconds)
    with h5py.File(path, "r") as f:
        t, idx = f["events/t"][:].astype(np.int64), f["ms_to_idx"][:].astype(np.int64)
    assert idx.size == t[-1] // 1000 + 1
    for ms, i in enumerate(idx):  # DSEC's definition: t[i] >= ms * 1000 > t[i - 1]
        assert (i == t.size or t[i] >= ms * 1000) and (i == 0 or t[i - 1] < ms * 1000)
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(tmp_path / "x" / "x.h5"), "--gt",
                 str(sim["gt"])]) == 2
    assert "--gt with --to dsec needs --calib" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # (refused before anything is written)


def test_dsec_flow_gt_and_rectify_map(sim, tmp_path, monkeypatch, capsys):
    """With --gt and --calib: rectify_map.h5 (the simulator's identity maps) and the GT flow_dist as DSEC's flow
    PNGs, each equal to the GT file's frame to DSEC's 1/128 px, valid where nonzero, with their windows."""
    from cmax.dsec import read_rectify_map, read_window_spans
    from eval.calibration import calibration_maps
    from eval.dsec_flow import find_flow_gt, read_flow_png

    out = tmp_path / "seq" / "events.h5"
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(out), "--gt", str(sim["gt"]), "--calib",
                 str(sim["calib_dir"])]) == 0
    text = capsys.readouterr().out
    assert "rectify_map.h5" in text and "flow PNGs in" in text
    with MvsecGT(sim["gt"]) as gt:
        size, ts = gt.sensor_size, gt.flow_dist_ts
        flows = [gt.flow_dist(i) for i in range(ts.size - 1)]
    mx, my = read_rectify_map(tmp_path / "seq" / "rectify_map.h5", size)
    maps = calibration_maps(sim["camchain"], need_right=False)
    np.testing.assert_allclose(mx, maps.left_x, rtol=0, atol=1e-4)
    np.testing.assert_allclose(my, maps.left_y, rtol=0, atol=1e-4)
    files, spans = find_flow_gt(tmp_path / "seq" / "flow")
    assert len(files) == len(flows) == ts.size - 1 >= 3
    np.testing.assert_array_equal(spans.from_us, np.round(ts[:-1] * 1e6).astype(np.int64))
    np.testing.assert_array_equal(spans.to_us, np.round(ts[1:] * 1e6).astype(np.int64))
    for path, flow in zip(files, flows, strict=True):
        got, valid = read_flow_png(path)
        np.testing.assert_array_equal(valid, np.any(flow != 0, axis=0))
        np.testing.assert_allclose(got[:, valid], flow[:, valid], rtol=0, atol=0.5 / 128 + 1e-6)
    assert any(np.any(f) for f in flows)
    # written again over a longer GT's (--overwrite): the PNGs beyond it go, so PNGs and windows stay paired
    (tmp_path / "seq" / "flow" / "forward" / "000099.png").write_bytes(files[0].read_bytes())
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(out), "--gt", str(sim["gt"]), "--calib",
                 str(sim["calib_dir"]), "--overwrite"]) == 0
    assert [p.name for p in find_flow_gt(tmp_path / "seq" / "flow")[0]] == [p.name for p in files]
    assert read_window_spans(tmp_path / "seq" / "flow" / "forward_timestamps.txt").from_us.size == len(files)
    # a calibration whose rectification moves pixels: no flow GT (raw grid and rectified image differ)
    monkeypatch.setattr(export, "_camera_maps", lambda calib, camera, size: (mx + 0.5, my, 0.5))
    rc = main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(tmp_path / "fish" / "events.h5"), "--gt",
               str(sim["gt"]), "--calib", str(sim["calib_dir"])])
    err = capsys.readouterr().err
    assert rc == 2 and "moves raw pixels by up to 0.50 px" in err and not (tmp_path / "fish").exists()
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(out), "--calib",
                 str(sim["calib_dir"])]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_a_fisheye_has_no_calib_txt(sim, tmp_path, capsys):
    yaml = write_camchain(tmp_path / "camchain-mvsec.yaml", MVSEC_INDOOR_FLYING_STEREO)
    rc = main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(tmp_path / "ecd"), "--calib", str(yaml)])
    err = capsys.readouterr().err
    assert rc == 2 and "cam0 (equidistant distortion, its rectification moving pixels by up to" in err, err
    assert "has no calib.txt form" in err and not (tmp_path / "ecd").exists()  # (nothing written)


@pytest.mark.parametrize("to", ["ecd", "dsec"])
def test_a_calibration_that_cannot_be_read_is_a_one_line_error(sim, tmp_path, capsys, to):
    """A --calib file that is no calibration, or a path that is none, was a CalibrationError traceback with --to ecd
    (--to dsec named it): one line naming the option and the file, nothing written, for both."""
    bad = tmp_path / "not_a_camchain.yaml"
    bad.write_text("1, 2, 0\n")
    for calib in (bad, tmp_path / "no_such_calib"):
        out = tmp_path / f"{to}_{calib.name}"
        rc = main(["convert", str(sim["data"]), "--to", to, "--out", str(out), "--calib", str(calib)])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith(f"cmax: error: --calib {calib}: ") and err.count("\n") == 1, err
        assert not out.exists()


def test_an_out_that_cannot_be_written_is_refused_before_the_conversion(sim, tmp_path, capsys):
    """--out naming a file where a folder is written (--to ecd, --to dsec with a folder), or a folder where the
    events.h5 is (--to dsec --out X.h5): refused before anything is converted, naming --out (an OSError "File
    exists" or, for the folder, "Is a directory" once the whole sequence had been converted)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder\n")
    (tmp_path / "folder.h5").mkdir()
    for to, out, extra, says in (("ecd", a_file, [], f"--out {a_file} is a file"),
                                 ("dsec", a_file, [], f"--out {a_file} is a file"),
                                 ("dsec", a_file / "events.h5", [],
                                  f"--out {a_file / 'events.h5'}: {a_file} is a file"),
                                 ("dsec", tmp_path / "folder.h5", ["--overwrite"],
                                  f"--out {tmp_path / 'folder.h5'} is a folder")):
        rc = main(["convert", str(sim["data"]), "--to", to, "--out", str(out), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and says in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder.h5"]  # (nothing written, no temporary)
    assert not any((tmp_path / "folder.h5").iterdir())


def test_a_camera_the_file_lacks_leaves_no_folder(tmp_path, capsys):
    """--camera right of a file with the left camera only: refused, and no (empty) ECD folder left behind (it was
    made before the file was opened)."""
    from tests.scripts.test_cli import _mvsec

    data, _ = _mvsec(tmp_path)
    for to in ("ecd", "dsec"):
        out = tmp_path / f"{to}_right"
        assert main(["convert", str(data), "--to", to, "--out", str(out), "--camera", "right"]) == 2
        assert "camera 'right' absent" in capsys.readouterr().err
        assert not out.exists()


def test_dsec_flow_gt_checked_before_anything_is_written(sim, tmp_path, capsys):
    """A GT file without flow_dist, or of another sensor size, or missing: refused with nothing written (events.h5
    and rectify_map.h5 were written first, and a missing file was a traceback)."""
    import shutil

    no_flow = tmp_path / "no_flow_gt.hdf5"
    shutil.copy(sim["gt"], no_flow)
    with h5py.File(no_flow, "a") as f:
        del f["davis/left/flow_dist"], f["davis/left/flow_dist_ts"]
    other = tmp_path / "other_gt.hdf5"
    shutil.copy(sim["gt"], other)
    with h5py.File(other, "a") as f:
        flow = f["davis/left/flow_dist"][()]
        del f["davis/left/flow_dist"], f["davis/left/depth_image_rect"], f["davis/left/depth_image_rect_ts"]
        f["davis/left/flow_dist"] = flow[:, :, :-1, :]
    for gt, message in ((no_flow, "no davis/left/flow_dist"), (other, "its flow is"),
                        (tmp_path / "missing_gt.hdf5", "ground-truth file not found")):
        out = tmp_path / gt.stem / "events.h5"
        rc = main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(out), "--gt", str(gt), "--calib",
                   str(sim["calib_dir"])])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and gt.name in err, err
        assert not out.parent.exists()


@pytest.mark.parametrize("fmt", ["ecd", "dsec"])
def test_convert_shows_its_progress(sim, tmp_path, monkeypatch, capsys, fmt):
    """A long sequence takes minutes to convert (100 M events: 73 s to events.h5, text about 5 times as long) and
    ``cmax convert`` said nothing until it was done: a bar counts the events written (drawn where stderr is a
    terminal or ``CMAX_PROGRESS=1``, off with ``--no-progress``)."""
    monkeypatch.setattr(export, "_CHUNK", 777)
    monkeypatch.setenv("CMAX_PROGRESS", "1")
    with MvsecData(sim["data"]) as d:
        n = d.num_events
    assert n > 2 * 777
    out = tmp_path / "a"
    assert main(["convert", str(sim["data"]), "--to", fmt, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    name = "events.txt" if fmt == "ecd" else "events.h5"
    assert f"cmax convert {name}" in err and "100%" in err, err
    assert main(["convert", str(sim["data"]), "--to", fmt, "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert "cmax convert" not in capsys.readouterr().err


def test_a_conversion_over_an_earlier_one_leaves_none_of_its_files(sim, tmp_path, capsys):
    """--overwrite without --calib / --gt left the earlier conversion's calib.txt and groundtruth.txt (ECD), or its
    rectify_map.h5 and flow GT (DSEC), beside the new events, to be read with them; and a DSEC conversion without
    --calib was not even refused over an earlier rectify_map.h5. They are refused without --overwrite, removed with
    it (and the run says so)."""
    ecd = tmp_path / "ecd"
    full = ["--gt", str(sim["gt"]), "--calib", str(sim["calib_dir"])]
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(ecd), *full]) == 0
    assert {p.name for p in ecd.iterdir()} == {"events.txt", "calib.txt", "imu.txt", "groundtruth.txt"}
    capsys.readouterr()
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(ecd), "--overwrite"]) == 0
    err = capsys.readouterr().err
    assert {p.name for p in ecd.iterdir()} == {"events.txt", "imu.txt"}  # (the simulator's IMU: written again)
    assert f"removed {ecd / 'calib.txt'}, {ecd / 'groundtruth.txt'}: an earlier conversion's" in err

    seq = tmp_path / "seq"
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(seq / "events.h5"), *full]) == 0
    (seq / "notes.txt").write_text("the user's")
    (seq / "events.h5").unlink()  # (an earlier conversion's maps and flow GT without its events)
    capsys.readouterr()
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(seq / "events.h5")]) == 2
    assert "rectify_map.h5 exists; pass --overwrite" in capsys.readouterr().err
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(seq / "events.h5"), "--overwrite"]) == 0
    assert f"removed {seq / 'rectify_map.h5'}, {seq / 'flow'}: an earlier conversion's" in capsys.readouterr().err
    assert {p.name for p in seq.iterdir()} == {"events.h5", "notes.txt"}
    # written again with them: nothing is removed
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(seq / "events.h5"), *full,
                 "--overwrite"]) == 0
    assert "removed" not in capsys.readouterr().err and (seq / "rectify_map.h5").is_file()


# `cmax convert` killed outright (SIGKILL) once its first file (events.txt; events.h5) is written whole: as it reads
# the IMU for imu.txt (ECD) or starts rectify_map.h5 (DSEC)
_KILLED_AFTER_THE_EVENTS = """
import os, signal, sys
import eval.export
def killed(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGKILL)
eval.export.MvsecData.imu = eval.export.export_rectify_map = killed
from scripts.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("to", ["ecd", "dsec"])
def test_a_conversion_killed_midway_leaves_the_earlier_one_whole(sim, tmp_path, capsys, to):
    """cmax convert --overwrite wrote each file of the layout in place as it went: one killed midway left the new
    events beside the earlier conversion's calib.txt and groundtruth.txt (ECD), or rectify_map.h5 and flow GT
    (DSEC), each file whole, to be read together (and a first conversion killed so left the events alone). The
    files are written into a temporary folder beside them and moved in together at the end: a killed run leaves
    the earlier conversion (or none) and a temporary the next run into the folder removes."""
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "out"
    full = ["--gt", str(sim["gt"]), "--calib", str(sim["calib_dir"])]
    assert main(["convert", str(sim["data"]), "--to", to, "--out", str(out), *full, "--camera", "left"]) == 0
    earlier = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    argv = ["convert", str(sim["data"]), "--to", to, "--out", str(out), "--calib", str(sim["calib_dir"]),
            "--camera", "right", "--overwrite"]
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", _KILLED_AFTER_THE_EVENTS, *argv], cwd=root, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == -9, done.stderr
    left = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and ".tmp" not in str(p)}
    assert left == earlier  # the earlier conversion, whole, and nothing of the new one in its place
    capsys.readouterr()
    assert main(argv) == 0
    with MvsecData(sim["data"], "right") as d:
        n = d.num_events
    if to == "ecd":
        assert len(load_txt(out / "events.txt")) == n
    else:
        with DsecEvents(out / "events.h5") as ev:
            assert ev.num_events == n


def _few_events(tmp_path, t, p, name="two.hdf5"):
    from cmax.mvsec import write_mvsec_data

    ev = np.stack([np.arange(len(t)) % 5, np.zeros(len(t)), np.asarray(t, np.float64), np.asarray(p, np.float64)],
                  axis=1)
    return write_mvsec_data(tmp_path / name, {"left": {"events": ev, "image_raw": None, "image_raw_ts": None,
                                                      "sensor_size": (4, 6)}})


def test_ecd_polarity_column_is_0_or_1(tmp_path):
    """MVSEC's polarities are -1 / +1; events.txt's fourth column is the Event Camera Dataset's 0 / 1 (read back by
    any reader of that layout, not only one that takes p > 0 for positive)."""
    data = _few_events(tmp_path, [0.1, 0.2, 0.3, 0.4], [-1, 1, 1, -1])
    export.export_ecd(data, tmp_path / "ecd")
    rows = np.loadtxt(tmp_path / "ecd" / "events.txt")
    assert rows[:, 3].tolist() == [0.0, 1.0, 1.0, 0.0]


def test_dsec_time_span_of_exactly_2_to_the_32_microseconds_is_refused(tmp_path):
    """events/t is uint32 microseconds after t_offset: a span of 2**32 - 1 us is the most it holds (written), one of
    2**32 us would wrap the last event's time to 0 (refused)."""
    ok = _few_events(tmp_path, [0.0, (2**32 - 1) * 1e-6], [1, -1], "ok.hdf5")
    export.export_dsec(ok, tmp_path / "ok.h5")
    with h5py.File(tmp_path / "ok.h5", "r") as f:
        assert f["events/t"][:].tolist() == [0, 2**32 - 1]
    bad = _few_events(tmp_path, [0.0, 2**32 * 1e-6], [1, -1], "bad.hdf5")
    with pytest.raises(export.ExportError, match="beyond the uint32 microseconds"):
        export.export_dsec(bad, tmp_path / "bad.h5")


def test_dsec_flow_gt_valid_where_either_component_is_nonzero(tmp_path):
    """MVSEC's flow_dist marks "no GT" by a zero flow: a pixel moving along one axis only (u = 0 or v = 0) has GT."""
    from eval.dsec_flow import read_flow_png
    from eval.mvsec_gt import write_mvsec_gt

    flow = np.zeros((2, 2, 3, 4))
    flow[0, 0, 0, 1], flow[0, 1, 1, 2], flow[0, :, 2, 3] = 1.5, -2.0, (0.25, 0.5)
    gt = write_mvsec_gt(tmp_path / "gt.hdf5", depth_image_rect=np.ones((1, 3, 4)), depth_image_rect_ts=[0.0],
                        pose=np.eye(4)[None], pose_ts=[0.0], flow_dist=flow, flow_dist_ts=[1.0, 1.05])
    files = export.export_dsec_flow_gt(gt, tmp_path / "flow", (3, 4))
    got, valid = read_flow_png(files[0])
    want = np.zeros((3, 4), dtype=bool)
    want[0, 1] = want[1, 2] = want[2, 3] = True
    np.testing.assert_array_equal(valid, want)
    np.testing.assert_array_equal(got, flow[0])
