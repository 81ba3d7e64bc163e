"""``cmax info``: every kind of file it knows, JSON output, and paths it does not know."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from scripts.cli import main
from tests._h5reads import recorded_reads
from tests.eval.test_evaluate import V, make_pred, make_sequence

ROOT = Path(__file__).resolve().parents[2]


def cli(capsys, *argv):
    rc = main(["info", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("info")
    seq = make_sequence(tmp)
    pred = make_pred(tmp / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([1.0, 0]) / (t1 - t0))
    assert main(["evaluate", "--data", str(seq["data"]), "--gt", str(seq["gt"]), "--pred", str(pred), "--dt", "1",
                 "--out", str(tmp / "ev"), "--no-progress", "--figures", "0", "--all-windows"]) == 0
    return {**seq, "pred": pred, "eval": tmp / "ev", "tmp": tmp}


def test_events_data_gt_result_and_evaluation(files, capsys):
    rc, out, err = cli(capsys, ROOT / "tests" / "data" / "davis346_sample.npz", files["data"], files["gt"],
                       files["pred"], files["eval"])
    assert rc == 0, err
    assert "davis346_sample.npz: events (npz)\n  78,830 events, 1589163147.368868-1589163149.728813 s (2.360 s)" in out
    with h5py.File(files["data"]) as f:
        n = f["davis/left/events"].shape[0]
        frames = f["davis/left/image_raw_ts"].shape[0]
    assert f"MVSEC data file\n  left: {n:,} events" in out and f"{frames} grayscale frames" in out
    with h5py.File(files["gt"]) as f:
        flows = f["davis/left/flow_dist"].shape
    assert "MVSEC ground truth (davis/left)" in out and f"  flow_dist: {' x '.join(map(str, flows))}" in out
    with h5py.File(files["pred"]) as f:
        k = f["status"].shape[0]
    assert "result file, method" in out and f"  {k} windows" in out and f"  ok {k}" in out
    assert "  flow: aee 1, outlier_pct 0" in out  # the evaluation's AEE: the prediction is 1 px off
    # the evaluation's metrics.json itself reads as its folder (it was tried as HDF5 and refused as such)
    rc, by_file, err = cli(capsys, files["eval"] / "metrics.json")
    rc2, by_folder, _ = cli(capsys, files["eval"])
    assert rc == rc2 == 0 and by_file.replace(str(files["eval"] / "metrics.json"), str(files["eval"])) == by_folder


def test_an_evaluation_s_rotation_score_is_described(files, tmp_path, capsys):
    # a rotation result's evaluation (or an egomotion one with no translation to score) has its ARRE under
    # "rotation", not "egomotion": cmax info said nothing of it
    m = json.loads((files["eval"] / "metrics.json").read_text())
    m.pop("egomotion", None)
    m["rotation"] = {"arre_rad": 0.0123, "arre_norm": "angle", "n_windows": 7, "arre_median_rad": 0.011}
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "metrics.json").write_text(json.dumps(m))
    rc, out, err = cli(capsys, tmp_path / "ev")
    assert rc == 0, err
    assert "\n  rotation: arre_rad 0.0123, n_windows 7\n" in out, out
    rc, out, _ = cli(capsys, "--json", tmp_path / "ev")
    assert rc == 0 and json.loads(out)["rotation"] == {"arre_rad": 0.0123, "n_windows": 7}
    # an egomotion score: its ARPE, ARRE and the windows they are over (not its medians), and no rotation line
    m["egomotion"] = {"arpe_deg": 1.5, "arre_rad": 0.02, "arre_norm": "angle", "n_windows": 9, "arpe_median_deg": 1.0}
    (tmp_path / "ev" / "metrics.json").write_text(json.dumps(m))
    rc, out, err = cli(capsys, tmp_path / "ev")
    assert rc == 0 and "\n  egomotion: arpe_deg 1.5, arre_rad 0.02, n_windows 9\n" in out and "rotation:" not in out
    rc, out, _ = cli(capsys, "--json", tmp_path / "ev")
    assert rc == 0 and json.loads(out)["egomotion"] == {"arpe_deg": 1.5, "arre_rad": 0.02, "n_windows": 9}


def test_an_evaluation_that_scored_no_flow_says_so(files, tmp_path, capsys):
    # no window scored: cmax evaluate writes flow_not_evaluated instead of sequence_metrics, and cmax info
    # printed an empty "  flow: " line
    m = json.loads((files["eval"] / "metrics.json").read_text())
    m.pop("sequence_metrics")
    m["flow_not_evaluated"] = {"n_windows_total": 4, "status_counts": {"pred_not_ok": 3, "outside_section": 1},
                               "n_data_frame_windows": 4}
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "metrics.json").write_text(json.dumps(m))
    rc, out, err = cli(capsys, tmp_path / "ev")
    assert rc == 0, err
    assert "\n  flow: no window could be scored (outside_section: 1, pred_not_ok: 3)\n" in out, out
    rc, out, _ = cli(capsys, "--json", tmp_path / "ev")
    assert rc == 0 and json.loads(out)["flow_not_evaluated"] == {"pred_not_ok": 3, "outside_section": 1}


def test_a_result_s_dense_per_window_maps_are_not_read(files, tmp_path, capsys, monkeypatch):
    """``cmax info`` of an egomotion result read its dense (K, H, W) inverse depth whole to print its shape: 0.93 GB
    peak for 2,169 windows at 260 x 346 (a 10-minute sequence's frame windows: 6.7 GB). The shape is printed as
    before, the map not read."""
    k = 16
    pred = make_pred(tmp_path / "d.h5", files["data"], 1, lambda k, t0, t1: V,
                     extras={"inverse_depth": np.full((k, *files_size(files)), 0.25, np.float32),
                             "angular_velocity_rad_per_s": np.zeros((k, 3))})
    reads = recorded_reads(monkeypatch)
    rc, out, err = cli(capsys, pred, "--json")
    assert rc == 0, err
    extras = json.loads(out)["extras"]
    assert extras["inverse_depth"] == [k, *files_size(files)] and extras["angular_velocity_rad_per_s"] == [k, 3]
    names = {r.name for r in reads}
    assert "/status" in names and "/inverse_depth" not in names, reads


def files_size(files) -> tuple[int, int]:
    with h5py.File(files["data"]) as f:
        return tuple(int(s) for s in f["davis/left/image_raw"].shape[1:])


def test_counts_of_one_are_singular(tmp_path, capsys):
    """cmax info printed "1 events", "1 windows", "1 channel(s)": a count of one takes the singular."""
    one = tmp_path / "one.npz"
    np.savez(one, t=np.array([0.5]), x=np.array([1.0]), y=np.array([2.0]), p=np.array([1]),
             sensor_size=np.array([4, 8]))
    rc, out, err = cli(capsys, one)
    assert rc == 0 and "\n  1 event, 0.500000-0.500000 s" in out, (out, err)
    two = tmp_path / "two.npz"
    np.savez(two, t=np.array([0.5, 0.7]), x=np.array([1.0, 2.0]), y=np.array([2.0, 3.0]), p=np.array([1, 0]),
             sensor_size=np.array([4, 8]))
    rc, out, err = cli(capsys, two)
    assert rc == 0 and "\n  2 events, " in out, (out, err)
    zero = tmp_path / "zero.npz"  # (and none the plural)
    np.savez(zero, t=np.array([], float), x=np.array([], float), y=np.array([], float), p=np.array([], int),
             sensor_size=np.array([4, 8]))
    rc, out, err = cli(capsys, zero)
    assert rc == 0 and "\n  0 events, 4 x 8 (H x W)" in out, (out, err)


def test_json_is_strict_and_matches_the_files(files, capsys):
    rc, out, err = cli(capsys, "--json", files["pred"], files["gt"])
    assert rc == 0, err
    result, gt = (json.loads(line) for line in out.splitlines())  # json.loads refuses NaN only if asked; check
    assert "NaN" not in out
    assert result["kind"] == "result" and result["windows"] == result["ok"] and result["flagged"] == {}
    assert gt["kind"] == "mvsec_gt" and set(gt["keys"]) >= {"flow_dist"}


def test_an_evaluation_without_some_figures(files, tmp_path, capsys):
    import shutil

    ev = tmp_path / "ev"
    shutil.copytree(files["eval"], ev)
    m = json.loads((ev / "metrics.json").read_text())
    m["depth"] = {"10": None, "20": 0.5}  # no GT depth below 10 m: null, as evaluate writes NaN
    (ev / "metrics.json").write_text(json.dumps(m))
    rc, out, err = cli(capsys, ev)
    assert rc == 0, err
    assert "  depth error (m) at 10 m n/a, 20 m 0.5" in out


def test_checkpoints_and_calibration(capsys):
    rc, out, err = cli(capsys, ROOT / "learned" / "checkpoints" / "flownet_quarter_sim.pt",
                       ROOT / "learned" / "checkpoints" / "egodepth_quarter_sim.pt")
    assert rc == 0, err
    assert "flownet_quarter_sim.pt: flow network checkpoint\n  step 4000 of 4000" in out
    assert "egodepth_quarter_sim.pt: egodepth network checkpoint" in out
    assert "weights only (not resumable)" in out


def test_calibration_folder(tmp_path, capsys):
    from eval.simulator import simulate

    sim = simulate("indoor_flying", tmp_path, duration_s=0.05, seed=0, progress=False, camera_scale=0.25)
    rc, out, err = cli(capsys, "--json", sim["calib_dir"])
    assert rc == 0, err
    facts = json.loads(out)
    assert facts["kind"] == "calibration" and facts["cameras"]["right"]["baseline_m"] == pytest.approx(0.1, rel=0.01)
    assert facts["rectification_maps"] == ["left_x", "left_y", "right_x", "right_y"]
    # the simulator's pinhole: its (equidistant-fitted) rectification is the identity to < 0.01 px
    assert facts["cameras"]["left"]["rectification_shift_px"]["max"] < 0.01
    rc, out, err = cli(capsys, sim["camchain"])
    assert rc == 0, err
    left, right = facts["cameras"]["left"], facts["cameras"]["right"]
    assert f"  left: {left['resolution_wh'][0]} x {left['resolution_wh'][1]} px (W x H), fx " in out
    assert f"rectified, baseline {right['baseline_m']:.4f} m" in out


def test_an_imu_that_starts_still(tmp_path, capsys):
    """``cmax info`` of an MVSEC data file names its IMU's samples and rate, and the span its gyro looks still
    in from the start, as ``cmax solve``'s --gyro-bias still option; a camera moving from the start has none."""
    from eval.simulator import simulate

    moving = simulate("rotation", tmp_path, name="m", duration_s=0.4, seed=0, progress=False, camera_scale=0.2)
    still = simulate("rotation", tmp_path, name="s", duration_s=0.6, seed=0, progress=False, camera_scale=0.2,
                     still_start_s=0.3, gyro_noise_density=float(np.deg2rad(0.005)))
    rc, out, err = cli(capsys, moving["data"], still["data"])
    assert rc == 0, err
    assert "IMU (401 samples, 1000 Hz)" in out
    assert "IMU (601 samples, 1000 Hz; its gyro looks still for the first 0.3 s: cmax solve --gyro --gyro-bias " \
           "still 0 0.25)" in out
    rc, out, _ = cli(capsys, "--json", still["data"])
    left = json.loads(out)["cameras"]["left"]
    assert left["imu_still_start_s"] == 0.3 and left["imu_samples"] == 601
    # the calibration folder's IMU noise file (Kalibr's imu.yaml keys) is described as such, not as a camchain
    rc, out, err = cli(capsys, still["calib_dir"] / "imu-s.yaml")
    assert rc == 0, err
    assert "imu-s.yaml: IMU noise (Kalibr's imu.yaml)" in out
    assert f"  gyroscope_noise_density: {float(np.deg2rad(0.005))!r}" in out and "  update_rate: 1000.0" in out
    # and the folder's description names it (an ideal IMU's folder has none)
    rc, out, err = cli(capsys, still["calib_dir"])
    assert rc == 0, err
    assert "rectification maps: left_x, left_y, right_x, right_y; IMU noise: imu-s.yaml)" in out
    rc, out, err = cli(capsys, "--json", still["calib_dir"], moving["calib_dir"])
    assert rc == 0, err
    assert [json.loads(line)["imu_noise"] for line in out.splitlines()] == [["imu-s.yaml"], []]


def test_an_imu_with_bad_samples(tmp_path, capsys):
    """An IMU whose times hold NaN, go back or jump far is described (no still start: ``cmax solve --gyro``
    refuses such samples), not an IndexError or MemoryError."""
    rng = np.random.default_rng(0)
    ts = 10.0 + np.arange(300) / 1000.0
    for name, bad in (("nan", np.append(ts[:-1], np.nan)), ("back", ts[::-1]), ("gap", np.append(ts[:-1], 1e12))):
        with h5py.File(tmp_path / f"{name}_data.hdf5", "w") as f:
            f["davis/left/events"] = np.array([[1.0, 1.0, 10.0, 1.0], [2.0, 2.0, 10.2, -1.0]])
            f["davis/left/imu"] = rng.normal(0.0, 1e-3, (ts.size, 6))
            f["davis/left/imu_ts"] = bad
        rc, out, err = cli(capsys, "--json", tmp_path / f"{name}_data.hdf5")
        assert rc == 0 and "Traceback" not in err, err
        assert json.loads(out)["cameras"]["left"]["imu_samples"] == ts.size
        assert json.loads(out)["cameras"]["left"]["imu_still_start_s"] == (0.0 if name != "gap" else 0.3)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("davis/left/events", np.arange(8.0), "davis/left/events: must have shape (N, 4) [x, y, t, p], got (8,)"),
    ("davis/left/events", np.zeros((2, 3)), "davis/left/events: must have shape (N, 4) [x, y, t, p], got (2, 3)"),
    ("davis/left/events", np.zeros((4, 6)), "davis/left/events: must have shape (N, 4) [x, y, t, p], got (4, 6) "
                                            "(transposed: one row per field x, y, t, p; store its transpose, shape "
                                            "(6, 4))"),
    ("davis/left/image_raw", np.zeros((2, 3), np.uint8), "davis/left/image_raw: must have shape (M, H, W), got (2, 3)"),
    ("davis/left/image_raw_ts", 1.0, "davis/left/image_raw_ts: must have shape (M,), got ()"),
    ("davis/left/pose_ts", 1.0, "davis/left/pose_ts: must have shape (M,), got ()"),
    # (was read as 6 IMU samples: the times raveled)
    ("davis/left/imu_ts", np.zeros((3, 2)), "davis/left/imu_ts: must have shape (K,), got (3, 2)"),
])
def test_mvsec_files_of_another_shape(tmp_path, capsys, key, value, message):
    """A data or ground-truth file whose datasets have another shape is an error naming the file, the key and
    the shape (it was an IndexError, or an error naming neither)."""
    path = tmp_path / "odd_data.hdf5"
    with h5py.File(path, "w") as f:
        if key == "davis/left/pose_ts":
            f["davis/left/pose"] = np.zeros((3, 4, 4))
        elif key == "davis/left/imu_ts":
            f["davis/left/imu"] = np.zeros((3, 6))
            f["davis/left/events"] = np.array([[1.0, 1.0, 10.0, 1.0], [2.0, 2.0, 10.2, -1.0]])
        elif key != "davis/left/events":
            f["davis/left/events"] = np.array([[1.0, 1.0, 10.0, 1.0], [2.0, 2.0, 10.2, -1.0]])
        f[key] = value
    rc, out, err = cli(capsys, path)
    assert rc == 2 and out == "" and err == f"cmax: error: {path}: {message}\n", err


def test_paths_it_does_not_know(files, tmp_path, capsys):
    rc, out, err = cli(capsys, tmp_path / "missing.h5", files["gt"])
    assert rc == 2 and "missing.h5: no such file or folder" in err
    assert "MVSEC ground truth" in out  # the other paths are still described
    (tmp_path / "notes.txt").write_text("hello")  # (a .txt is read as events 't x y p')
    rc, _, err = cli(capsys, tmp_path / "notes.txt")
    assert rc == 2 and "notes.txt: line 1: expected an event 't x y p' (4 values), got 1: 'hello'" in err
    (tmp_path / "notes.md").write_text("hello")
    rc, _, err = cli(capsys, tmp_path / "notes.md")
    assert rc == 2 and "notes.md: not an .npz, .txt, .pt, .yaml or readable HDF5 file" in err
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = [1]
    rc, _, err = cli(capsys, tmp_path / "other.h5")
    assert rc == 2 and "an HDF5 file that is no result file" in err and "top-level keys ['x']" in err
    (tmp_path / "empty").mkdir()
    rc, _, err = cli(capsys, tmp_path / "empty")
    assert rc == 2 and "a folder without metrics.json" in err
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "metrics.json").write_text("[1, 2]")
    rc, _, err = cli(capsys, tmp_path / "ev")
    assert rc == 2 and "metrics.json: not an evaluation (a JSON list, not an object)" in err
    for key, value, kind in (("sequence_metrics", [1, 2], "list"), ("files", "pred.h5", "str")):
        (tmp_path / "ev" / "metrics.json").write_text(json.dumps({"method": "m", key: value}))
        rc, out, err = cli(capsys, tmp_path / "ev")
        assert rc == 2 and out == "" and err == (f"cmax: error: {tmp_path / 'ev' / 'metrics.json'}: not an evaluation "
                                                 f"({key} is a JSON {kind}, not an object)\n"), err
    (tmp_path / "stats.json").write_text(json.dumps({"mean_depth_m": 8.0}))  # (baseline --save-stats')
    rc, _, err = cli(capsys, tmp_path / "stats.json")
    assert rc == 2 and "stats.json: a JSON file that is no evaluation's metrics.json" in err, err
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    rc, _, err = cli(capsys, tmp_path / "bad.pt")
    assert rc == 2 and "bad.pt: not a torch checkpoint (torch.save's zip archive); it is a file starting" in err


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_named_pipe_is_named_not_read(tmp_path, capsys):
    """A named pipe (of any suffix) is said not to be a regular file; opening it waited for a writer."""
    for name in ("pipe.h5", "pipe.npz"):
        os.mkfifo(tmp_path / name)
    rc, out, err = cli(capsys, tmp_path / "pipe.h5", tmp_path / "pipe.npz")
    assert rc == 2 and out == ""
    assert err.splitlines() == [f"cmax: error: {tmp_path / n}: not a regular file or folder" for n in ("pipe.h5",
                                                                                                         "pipe.npz")]


def test_training_run_folder(tmp_path, capsys):
    from eval.simulator import simulate
    from learned.train import TrainConfig, train

    sim = simulate("indoor_flying", tmp_path / "sim", duration_s=0.2, seed=0, progress=False, camera_scale=0.25)
    cfg = TrainConfig(num_events=600, crop=(32, 64), num_bins=5, batch_size=2, steps=2, checkpoint_every=2, seed=3)
    train(cfg, sim["data"], tmp_path / "run", progress=False)
    rc, out, err = cli(capsys, tmp_path / "run")
    assert rc == 0, err
    assert "run: training run (checkpoint.pt, config.json, metrics.csv)" in out
    assert "  step 2 of 2, epoch 0; resumable" in out and "num_events = 600, crop = [32, 64]" in out
    # what a killed trainer leaves (its lock file, a checkpoint's temporary) is no file of the run's
    (tmp_path / "run" / ".train.lock").write_text("1 host\n")
    (tmp_path / "run" / ".checkpoint.pt.abc123.tmp").write_bytes(b"cut")
    rc, out, err = cli(capsys, tmp_path / "run")
    assert rc == 0, err
    assert out.splitlines()[0].endswith("run: training run (checkpoint.pt, config.json, metrics.csv)"), out
    assert ("  1 temporary file a killed run left (.checkpoint.pt.abc123.tmp): the next run removes them"
            in out.splitlines())
    assert "in use" not in out
    from learned.train import run_lock

    with run_lock(tmp_path / "run"):  # a trainer at work
        rc, out, err = cli(capsys, "--json", tmp_path / "run")
    facts = json.loads(out)
    assert rc == 0 and facts["in_use_by"].startswith(f"process {os.getpid()} ") and facts["lock"].endswith(
        ".train.lock")
    assert facts["files"] == ["checkpoint.pt", "config.json", "metrics.csv"]


def test_unfinished_runs_and_a_folder_of_sequences(files, tmp_path, capsys, monkeypatch):
    import cmax.driver
    from cmax.driver import InMemorySource, run_windows, windows_by_time
    from tests.cmax.test_driver import _events, fake_solver

    ev = _events()
    windows = windows_by_time(ev, 0.02)
    real = cmax.driver._write_part

    def stop_after_three(parts, k, record):
        if k == 3:
            raise KeyboardInterrupt
        real(parts, k, record)

    monkeypatch.setattr(cmax.driver, "_write_part", stop_after_three)
    with pytest.raises(KeyboardInterrupt):
        run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "r.h5", attrs={"method": "fake"},
                    progress=False)
    rc, out, err = cli(capsys, tmp_path / "r.h5.parts", files["data"].parent)
    assert rc == 0, err
    assert ("r.h5.parts: part files of an unfinished run (method fake): 3 of 10 windows done; run the command again "
            "with --resume to finish it") in out
    assert f"{files['data'].parent}: a folder of 1 sequence: {files['data'].name[:-len('_data.hdf5')]}" in out
    (tmp_path / "ev" / ".evaluate_parts").mkdir(parents=True)
    (tmp_path / "ev" / ".evaluate_parts" / "windows.jsonl").write_text('{"k": 0}\n{"k": 1}\n')
    rc, out, _ = cli(capsys, tmp_path / "ev")
    assert rc == 0 and "ev: an unfinished evaluation: 2 windows done; run cmax evaluate again with --resume" in out
    # damaged parts (what a power loss leaves of a part not flushed: empty, truncated) were counted as done
    parts = tmp_path / "r.h5.parts"
    (parts / "0000001.npz").write_bytes(b"")
    whole = (parts / "0000002.npz").read_bytes()
    (parts / "0000002.npz").write_bytes(whole[:len(whole) // 2])
    rc, out, err = cli(capsys, parts)
    assert rc == 0 and out == (f"{parts}: part files of an unfinished run (method fake): 1 of 10 windows done, 2 "
                               "damaged (solved again on --resume); run the command again with --resume to finish "
                               "it\n"), (out, err)
    rc, out, _ = cli(capsys, "--json", parts)
    facts = json.loads(out)
    assert rc == 0 and (facts["windows_done"], facts["windows_damaged"]) == (1, 2)
    monkeypatch.undo()
    with pytest.warns(UserWarning, match="unreadable or for another window") as caught:  # as the resume finds them
        report = run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "r.h5", attrs={"method": "fake"},
                             progress=False, resume=True)
    assert len(caught) == 2 and (report.reused, report.computed) == (1, 9)


def test_a_metrics_json_of_another_format_or_a_newer_version_is_refused(files, tmp_path, capsys):
    """cmax info described any metrics.json as an evaluation; it now has cmax tables' check of format and
    format_version (eval.tables.check_metrics_format), worded for info."""
    import shutil

    from eval.evaluate import METRICS_VERSION

    ev = tmp_path / "ev"
    shutil.copytree(files["eval"], ev)
    m = json.loads((ev / "metrics.json").read_text())
    assert m["format_version"] == METRICS_VERSION
    for change, message in (
            (dict(format="lightning-metrics"),
             "format 'lightning-metrics' is not a cmax evaluation's ('cmax-metrics')"),
            (dict(format_version=METRICS_VERSION + 1),
             f"format_version {METRICS_VERSION + 1}: written by a newer cmax evaluate, and cmax info reads "
             f"format_version {METRICS_VERSION} (at most); describe it with that cmax, or a later one"),
            (dict(format_version="1"), f"format_version is '1', not a format version (a positive integer; cmax info "
                                       f"reads format_version {METRICS_VERSION})")):
        (ev / "metrics.json").write_text(json.dumps({**m, **change}))
        rc, out, err = cli(capsys, ev)
        assert rc == 2 and out == "" and err == f"cmax: error: {ev / 'metrics.json'}: {message}\n", err


def test_mvsec_times_in_microseconds_are_warned_of(tmp_path, capsys):
    """An MVSEC data file whose event times are microseconds (the format's are seconds), which cmax solve
    refuses, was described without a word; so were GT times in microseconds. A warning line (and a JSON
    "warnings" entry) now says so, by cmax solve's check (cmax.mvsec.seconds_problem)."""
    data, gt = tmp_path / "us_data.hdf5", tmp_path / "us_gt.hdf5"
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = np.array([[1.0, 1.0, 1.5e15, 1.0], [2.0, 2.0, 1.5e15 + 2e6, -1.0]])
    with h5py.File(gt, "w") as f:
        f["davis/left/pose"] = np.tile(np.eye(4), (2, 1, 1))
        f["davis/left/pose_ts"] = np.array([1.5e15, 1.5e15 + 1e5])
    rc, out, err = cli(capsys, data, gt)
    assert rc == 0, err
    assert ("  warning: davis/left/events: times reach 1.5e+15 s, 47,532,132 years after 1970; as us they reach "
            "1.5e+09 s (the year 2018): MVSEC files hold seconds (cmax solve refuses this file)") in out.splitlines()
    assert ("  warning: davis/left/pose_ts: times reach 1.5e+15 s, 47,532,132 years after 1970; as us they reach "
            "1.5e+09 s (the year 2018): MVSEC files hold seconds") in out.splitlines()
    rc, out, err = cli(capsys, "--json", data)
    assert rc == 0 and json.loads(out)["warnings"][0].startswith("davis/left/events: times reach 1.5e+15 s")
    with h5py.File(data, "a") as f:
        f["davis/left/events"][:, 2] = [1.5e9, 1.5e9 + 2.0]  # seconds: no warning
    rc, out, err = cli(capsys, "--json", data)
    assert rc == 0 and json.loads(out)["warnings"] == []


def test_times_in_another_unit_and_integer_mvsec_events_are_warned_of(tmp_path, capsys):
    """What cmax solve notes or refuses, info described without a word: an event file's times at a mean rate no
    event camera gives in the unit they are read in (float microseconds read as seconds), as an MVSEC file's
    (microseconds from 0 stored as its seconds), and an MVSEC file's integer events (solve: "must be floating
    point"; info showed 0 s of events). Warning lines now say so; the file read in its unit gets none."""
    n = 2000
    t_us = np.arange(n) * 50.0  # 0.1 s at 20,000 events/s, in microseconds
    npz = tmp_path / "float_us.npz"
    np.savez(npz, t=t_us, x=np.arange(n) % 8, y=np.zeros(n), p=np.ones(n), sensor_size=np.array([4, 8]))
    rc, out, err = cli(capsys, npz)
    assert rc == 0, err
    assert ("  warning: t: 2,000 events span 1e+05 s read as s, 0.02 events/s: far fewer than any event camera records "
            "over 27.8 hours; as ms they span 100 s, as us they span 0.0999 s, as ns they span 0.0001 s: are the times "
            "in another unit? give their unit with --time-unit (cmax solve notes it too)") in out.splitlines(), out
    rc, out, err = cli(capsys, "--time-unit", "us", npz)
    assert rc == 0 and "warning" not in out, out
    rc, out, err = cli(capsys, "--json", "--time-unit", "us", npz)
    assert rc == 0 and json.loads(out)["warnings"] == []
    data = tmp_path / "us_data.hdf5"
    rows = np.stack([np.arange(n) % 8, np.zeros(n), t_us, np.ones(n)], axis=1)
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = rows
        f["davis/right/events"] = rows.astype(np.int16)
    rc, out, err = cli(capsys, data)
    assert rc == 0, err
    lines = out.splitlines()
    assert any(line.startswith("  warning: davis/left/events: 2,000 events span 1e+05 s read as s") and
               line.endswith("MVSEC files hold seconds (cmax solve notes it too)") for line in lines), out
    assert ("  warning: davis/right/events: stored as int16, not floating point: the format's are float64 (its times "
            "in seconds) (cmax solve refuses this file)") in lines, out


def test_an_npz_of_epoch_nanoseconds_names_the_option_of_info_and_takes_it(tmp_path, capsys):
    """The refusal of epoch nanoseconds read as microseconds named `cmax solve --time-unit`, an option info did
    not have: info now has --time-unit (solve's choices) and its hint names it."""
    path = tmp_path / "ns.npz"
    t = 1_600_000_000_000_000_000 + np.arange(0, 2_000_000_000, 500_000_000, dtype=np.int64)
    np.savez(path, t=t, x=np.arange(4.0), y=np.zeros(4), p=np.array([1, 0, 1, 1]), sensor_size=np.array([4, 8]))
    rc, out, err = cli(capsys, path)
    assert rc == 2 and out == "" and err.endswith(
        "as ns they reach 1.6e+09 s (the year 2021): give the unit (time_unit='ns'; cmax info --time-unit ns, as for "
        "cmax solve)\n"), err
    rc, out, err = cli(capsys, "--time-unit", "ns", path)
    assert rc == 0, err
    assert out.splitlines()[:2] == [f"{path}: events (npz, t read as ns)",
                                    "  4 events, 1600000000.000000-1600000001.500000 s (1.500 s), 4 x 8 (H x W)"]
    with pytest.raises(SystemExit):
        main(["info", "--time-unit", "fortnights", str(path)])
    assert "invalid choice: 'fortnights'" in capsys.readouterr().err


def test_one_camera_calibrations(tmp_path, capsys):
    """A monocular Kalibr camchain (cam0 alone, radtan, no rectification) and the Event Camera Dataset's calib.txt
    (9 numbers) are described, not refused as no stereo camchain / no events; a 4-number .txt reads as one event."""
    yaml = tmp_path / "mono" / "camchain-davis.yaml"
    yaml.parent.mkdir()
    yaml.write_text("cam0:\n  camera_model: pinhole\n  distortion_model: radtan\n  distortion_coeffs: [-0.3, 0.1, 0.0, "
                    "0.001]\n  intrinsics: [199.0, 198.0, 132.0, 110.0]\n  resolution: [240, 180]\n")
    rc, out, err = cli(capsys, "--json", yaml.parent)
    assert rc == 0, err
    facts = json.loads(out)
    assert list(facts["cameras"]) == ["left"] and facts["cameras"]["left"]["distortion_model"] == "radtan"
    assert facts["cameras"]["left"]["resolution_wh"] == [240, 180] and not facts["cameras"]["left"]["rectified"]
    calib = tmp_path / "calib.txt"
    calib.write_text("199.092366542 198.82882047 132.192071378 110.712660011 -0.368436311798 0.150947243557 "
                     "-0.000296130534385 -0.000759431726241 0.0\n")
    rc, out, err = cli(capsys, calib)
    assert rc == 0, err
    assert out.splitlines() == [f"{calib}: calibration ({calib}; rectification maps: none)",
                                "  left: the events' size, fx 199.09, fy 198.83, cx 132.19, cy 110.71, radtan "
                                "distortion; no rectified projection"]
    rc, out, err = cli(capsys, tmp_path)  # (the folder of an Event Camera Dataset sequence)
    assert rc == 0 and out.splitlines()[0] == f"{tmp_path}: calibration ({calib}; rectification maps: none)", err
    calib.write_text("199.0 198.0 132.0 110.0\n")  # (no distortion: not an event either, its polarity is 110)
    rc, out, err = cli(capsys, calib)
    assert rc == 0 and "cx 132.00, cy 110.00, no distortion; no rectified projection" in out, err
    calib.write_text("0.5 10 20 1\n")  # (named calib.txt: a calibration, though it would read as an event)
    rc, out, err = cli(capsys, calib)
    assert rc == 0 and "fx 0.50, fy 10.00" in out, err
    other = tmp_path / "one_event.txt"
    other.write_text("0.5 10 20 1\n")
    rc, out, err = cli(capsys, other)
    assert rc == 0 and f"{other}: events (txt)" in out, err


def test_dsec_flow_files(tmp_path, capsys):
    """DSEC's flow folder, timestamp files, a flow PNG (and another PNG) and rectify_map.h5, each described with
    figures computed here."""
    from eval.dsec_flow import write_flow_png
    from eval.png16 import write_png

    root = tmp_path / "flow"
    (root / "forward").mkdir(parents=True)
    flow = np.zeros((2, 4, 5))
    flow[0, 1, 2], flow[1, 3, 4] = 3.0, -4.0
    valid = np.zeros((4, 5), bool)
    valid[1, 2] = valid[3, 4] = valid[0, 0] = True
    for i in range(2):
        write_flow_png(root / "forward" / f"{2 * i:06d}.png", flow, valid)
    (root / "forward_timestamps.txt").write_text("# from_timestamp_us, to_timestamp_us\n1000000, 1100000\n"
                                                 "1100000, 1250000\n")
    rc, out, err = cli(capsys, root, root / "forward", root / "forward_timestamps.txt", root / "forward" / "000000.png")
    assert rc == 0, err
    assert out.count(": DSEC flow GT\n  2 windows, 1.000000-1.250000 s (0.250 s), each 100.0-150.0 ms\n"
                     "  2 flow PNGs of 4 x 5 (H x W); the first valid on 15.0 % of its pixels") == 2, out
    assert "forward_timestamps.txt: DSEC timestamp file\n  2 windows" in out
    assert "000000.png: DSEC flow PNG (16-bit), 4 x 5 (H x W)\n  valid on 15.0 % of its pixels; flow mean 2.33 px, " \
           "largest 4.00 px" in out
    headerless = tmp_path / "windows.txt"  # (a timestamp file of another name, as cmax solve --windows takes)
    headerless.write_text("1000, 2000\n2000, 3500\n")
    rc, out, err = cli(capsys, headerless)
    assert rc == 0 and "windows.txt: DSEC timestamp file\n  2 windows" in out and "1.0-1.5 ms" in out, err
    csv = tmp_path / "zurich_city_12_a.csv"
    csv.write_text("# from_timestamp_us, to_timestamp_us, file_index\n10, 20, 820\n")
    write_png(tmp_path / "grey.png", np.zeros((3, 2), np.uint8))
    m = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), axis=-1)  # (the identity, then shifted)
    m[..., 0] += 0.75
    m[0, 0] = (-3.0, 0.0)
    with h5py.File(tmp_path / "rectify_map.h5", "w") as f:
        f["rectify_map"] = m
    rc, out, err = cli(capsys, csv, tmp_path / "grey.png", tmp_path / "rectify_map.h5")
    assert rc == 0, err
    assert "DSEC timestamp file (with file_index: a test sequence's)\n  1 window, " in out  # (not "1 windows")
    assert "grey.png: PNG image, 3 x 2 (H x W), 1 channel of 8 bits" in out
    assert "DSEC rectification map, 4 x 5 (H x W)\n  moves raw pixels by up to 3.00 px; 25.0 % of them land outside" \
        in out  # (x + 0.75 puts column 4 beyond 4.5, and (0, 0) goes to -3: 5 of 20)
    (root / "forward" / "000002.png").unlink()
    rc, _, err = cli(capsys, root)
    assert rc == 2 and "1 PNG(s), but" in err


def test_a_dsec_camera_folder(tmp_path, capsys):
    """A folder holding a DSEC events.h5 (and its rectify_map.h5 and flow/, as cmax convert --to dsec writes them):
    each part described, and a map of another size than DSEC's sensor named with the option to give."""
    from eval.dsec_flow import write_flow_png

    d = tmp_path / "thun_00_a" / "events" / "left"
    d.mkdir(parents=True)
    with h5py.File(d / "events.h5", "w") as f:
        for k, v in (("x", [1, 2]), ("y", [3, 4]), ("t", [0, 10]), ("p", [0, 1])):
            f[f"events/{k}"] = np.asarray(v, np.uint16 if k in "xy" else np.uint32 if k == "t" else np.uint8)
        f["t_offset"] = np.int64(5_000_000)
    rc, out, err = cli(capsys, d)
    assert rc == 0 and out.startswith(f"{d}: a DSEC camera's folder (events.h5)\n  {d / 'events.h5'}: DSEC event "
                                      "file\n    2 events"), (out, err)
    m = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), axis=-1)
    with h5py.File(d / "rectify_map.h5", "w") as f:
        f["rectify_map"] = m
    (d / "flow" / "forward").mkdir(parents=True)
    write_flow_png(d / "flow" / "forward" / "000000.png", np.ones((2, 4, 5)))
    (d / "flow" / "forward_timestamps.txt").write_text("5000000, 5000010\n")
    rc, out, err = cli(capsys, d)
    assert rc == 0 and "(events.h5, rectify_map.h5, flow/)" in out and "DSEC rectification map, 4 x 5" in out
    assert "DSEC flow GT\n    1 window, " in out and "    1 flow PNG of 4 x 5" in out
    assert "the maps are 4 x 5, not DSEC's 480 x 640: give cmax solve --sensor-size 4 5" in out


def test_an_unfinished_evaluation_counts_no_cut_last_line(tmp_path, capsys):
    # what a SIGKILL leaves: the last record cut mid-line (cmax evaluate --resume skips it, so must cmax info)
    parts = tmp_path / "ev" / ".evaluate_parts"
    parts.mkdir(parents=True)
    (parts / "windows.jsonl").write_text('{"k": 0, "aee": 1.0}\n{"k": 1, "aee": 2.0}\n{"k": 2, "ae')
    rc, out, err = cli(capsys, "--json", tmp_path / "ev")
    assert rc == 0, err
    assert json.loads(out)["windows_done"] == 2
    rc, out, err = cli(capsys, tmp_path / "ev")
    assert rc == 0 and "ev: an unfinished evaluation: 2 windows done;" in out, (out, err)
    # a window recorded twice is one window done, and a line that is no record of a window none (cmax evaluate's
    # _Parts rule)
    (parts / "windows.jsonl").write_text('{"k": 0}\n{"k": 0}\n{"aee": 2.0}\n[1]\n{"k": "x"}\n{"k": 1}\n')
    rc, out, err = cli(capsys, "--json", tmp_path / "ev")
    assert rc == 0 and json.loads(out)["windows_done"] == 2, (out, err)


def test_an_evaluations_parts_folder_itself_is_described(tmp_path, capsys, files):
    # the module docstring names ``.evaluate_parts`` among the kinds described; named itself, it was refused as "a
    # folder without metrics.json ..."; now it is its evaluation folder's: unfinished, or finished (the cache kept)
    parts = tmp_path / "ev" / ".evaluate_parts"
    parts.mkdir(parents=True)
    (parts / "windows.jsonl").write_text('{"k": 0}\n{"k": 1}\n{"k": 2}\n')
    rc, out, err = cli(capsys, parts)
    assert rc == 0, err
    assert out.startswith(f"{tmp_path / 'ev'}: an unfinished evaluation: 3 windows done; run cmax evaluate again "
                          "with --resume"), out
    finished = files["eval"] / ".evaluate_parts"
    assert finished.is_dir()
    rc, out, err = cli(capsys, finished)
    assert rc == 0, err
    assert out.startswith(f"{files['eval']}: evaluation of "), out


def test_a_run_under_way_is_not_called_unfinished(tmp_path, capsys):
    # a solve's parts folder and an evaluation's, while another holder has their lock: no "--resume" advice
    from cmax.driver import result_lock
    from eval.evaluate import evaluation_lock

    parts = tmp_path / "r.h5.parts"
    parts.mkdir()
    (parts / "manifest.json").write_text(json.dumps({"attrs": {"method": "fake"}}))
    (tmp_path / "ev" / ".evaluate_parts").mkdir(parents=True)
    (tmp_path / "ev" / ".evaluate_parts" / "windows.jsonl").write_text('{"k": 0}\n')
    with result_lock(tmp_path / "r.h5"), evaluation_lock(tmp_path / "ev"):
        rc, out, err = cli(capsys, parts, tmp_path / "ev")
        assert rc == 0, err
        assert "--resume to finish" not in out, out
        assert f"{parts}: part files of a run under way (method fake): 0 windows done; process {os.getpid()}" in out
        assert f"holds {tmp_path / 'r.h5.lock'}: wait for it to finish" in out
        assert f"{tmp_path / 'ev'}: an evaluation under way: 1 window done; process {os.getpid()}" in out
        rc, out, _ = cli(capsys, "--json", parts)
        assert rc == 0 and json.loads(out)["in_use_by"].startswith(f"process {os.getpid()} ")
    # what a killed run leaves: the lock files, locking nothing (an unfinished run again)
    (tmp_path / "r.h5.lock").write_text(f"{os.getpid()} host\n")
    (tmp_path / "ev" / ".evaluate.lock").write_text(f"{os.getpid()} host\n")
    rc, out, err = cli(capsys, parts, tmp_path / "ev")
    assert rc == 0, err
    assert f"{parts}: part files of an unfinished run (method fake): 0 windows done; run the command again" in out
    assert f"{tmp_path / 'ev'}: an unfinished evaluation: 1 window done; run cmax evaluate again" in out
    rc, out, _ = cli(capsys, "--json", parts)
    assert rc == 0 and json.loads(out)["in_use_by"] is None


def test_an_empty_rectify_map_is_named(tmp_path, capsys):
    # a damaged rectify_map.h5 of no pixel: the file named (it was numpy's "zero-size array to reduction ...")
    with h5py.File(tmp_path / "rectify_map.h5", "w") as f:
        f["rectify_map"] = np.zeros((0, 0, 2))
    rc, out, err = cli(capsys, tmp_path / "rectify_map.h5")
    assert rc == 2 and out == ""
    assert err.startswith(f"cmax: error: {tmp_path / 'rectify_map.h5'}: rectify_map: empty, shape (0, 0, 2)"), err


def test_an_evaluation_folder_being_written_again_says_so(files, capsys):
    from eval.evaluate import evaluation_lock

    rc, out, err = cli(capsys, files["eval"])
    assert rc == 0 and "under way" not in out, (out, err)
    with evaluation_lock(files["eval"]):  # a second evaluation into the folder, at work
        rc, out, err = cli(capsys, files["eval"])
        assert rc == 0, err
        assert (f"  an evaluation into this folder is under way (process {os.getpid()} ") in out
        assert "these are the earlier evaluation's figures until it finishes" in out.splitlines()[-1]
        rc, out, _ = cli(capsys, "--json", files["eval"] / "metrics.json")
        assert rc == 0 and json.loads(out)["in_use_by"].startswith(f"process {os.getpid()} ")


def test_json_nested_too_deep_is_named_not_a_traceback(tmp_path, capsys):
    # json's decoder recurses: a damaged file of deeply nested brackets raised RecursionError (exit 1, traceback)
    deep = "[" * 100_000 + "]" * 100_000
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "metrics.json").write_text(deep)
    (tmp_path / "r.h5.parts").mkdir()
    (tmp_path / "r.h5.parts" / "manifest.json").write_text(deep)
    rc, out, err = cli(capsys, tmp_path / "ev", tmp_path / "r.h5.parts")
    assert rc == 2 and out == ""
    assert [line.split(" (")[0] for line in err.splitlines()] == [
        f"cmax: error: {tmp_path / 'ev' / 'metrics.json'}: not JSON",
        f"cmax: error: {tmp_path / 'r.h5.parts' / 'manifest.json'}: not JSON"], err
    (tmp_path / "ev2" / ".evaluate_parts").mkdir(parents=True)  # a damaged line is no finished window
    (tmp_path / "ev2" / ".evaluate_parts" / "windows.jsonl").write_text('{"k": 0}\n' + deep + "\n")
    rc, out, err = cli(capsys, tmp_path / "ev2")
    assert rc == 0 and "an unfinished evaluation: 1 window done" in out, (out, err)


def test_every_unit_of_a_result_is_shown(files, tmp_path, capsys):
    """The README says cmax info shows a result's units: ``linear_velocity_unit`` and ``inverse_depth_unit`` had lines
    of their own, but a network's or baseline's ``depth_unit`` and the stereo solver's ``relative_inverse_depth_unit``
    were shown only inside the settings line, and were no key of the ``--json`` object."""
    k = 16
    units = {"linear_velocity_unit": "m/s", "inverse_depth_unit": "1/m", "depth_unit": "m",
             "relative_inverse_depth_unit": "relative (windows the stereo step flagged)"}
    pred = make_pred(tmp_path / "u.h5", files["data"], 1, lambda k, t0, t1: V, attrs={"method": "toy", **units},
                     extras={"depth_m": np.full((k, *files_size(files)), 5.0, np.float32)})
    rc, out, err = cli(capsys, pred)
    assert rc == 0, err
    for key, value in units.items():
        assert f"\n  {key}: {value}\n" in out, (key, out)
    rc, out, err = cli(capsys, pred, "--json")
    facts = json.loads(out)
    assert rc == 0 and all(facts[key] == value for key, value in units.items()), facts


def test_a_result_without_a_method_attribute_says_so(files, tmp_path, capsys):
    """A result written by another tool without ``method`` was described as "method None"."""
    import shutil

    pred = shutil.copy(files["pred"], tmp_path / "other.h5")
    with h5py.File(pred, "r+") as f:  # (as a file written with plain h5py holds them: no attrs_json either)
        del f.attrs["method"], f.attrs["attrs_json"]
    rc, out, err = cli(capsys, pred)
    assert rc == 0, err
    assert out.splitlines()[0] == f"{pred}: result file, no method attribute" and "None" not in out


def test_an_mvsec_files_float32_times_are_warned_of(tmp_path, capsys):
    """An MVSEC file whose events are float32: cmax solve refuses its times where they are over a millisecond
    apart (MVSEC's epoch seconds: 128 s) and warns of them over a microsecond; cmax info said nothing. Its
    warning lines now say which, and float32 times near 0 (spaced under a microsecond) get none."""
    n = 2000
    rows = np.stack([np.arange(n) % 8, np.zeros(n), 1.5e9 + np.arange(n) * 5e-5, np.ones(n)], axis=1)
    data = tmp_path / "f32_data.hdf5"
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = rows.astype(np.float32)
        near = rows.copy()
        near[:, 2] = 0.5 + np.arange(n) * 5e-5  # (float32 spacing at 0.6 s: 6e-8 s)
        f["davis/right/events"] = near.astype(np.float32)
    rc, out, err = cli(capsys, data)
    assert rc == 0, err
    lines = out.splitlines()
    assert ("  warning: davis/left/events: times stored as float32 are 128 s apart at t = 1.5e+09 s; store the events "
            "as float64 (cmax solve refuses this file)") in lines, out
    assert not any("davis/right/events: times stored" in line for line in lines), out
    with h5py.File(data, "r+") as f:
        del f["davis/left/events"]
        mid = rows.copy()
        mid[:, 2] = 30.0 + np.arange(n) * 5e-5  # (float32 spacing at 30 s: 1.9e-6 s)
        f["davis/left/events"] = mid.astype(np.float32)
    rc, out, err = cli(capsys, data)
    assert rc == 0, err
    assert any(line.startswith("  warning: davis/left/events: times stored as float32 are 1.91e-06 s apart at t = 30.1")
               and line.endswith("(cmax solve warns of this file)") for line in out.splitlines()), out
