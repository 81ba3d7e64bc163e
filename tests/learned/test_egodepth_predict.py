"""learned.predict_egodepth and the CLI (cmax train / predict --model egodepth): the result file holds
velocities, metric depth and the rigid flow, consistent with each other, and cmax evaluate scores flow,
ARPE / ARRE and depth from it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmax.result_file import read_result
from cmax.se3 import twist_to_pose
from eval.evaluate import evaluate_flow
from learned.predict_egodepth import predict_egodepth
from learned.train_egodepth import EgoDepthConfig, train_egodepth
from scripts.cli import main
from tests.learned._egodepth_data import CROP, small_stereo_sequence


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    seq = small_stereo_sequence(tmp_path_factory.mktemp("sim"))
    run = tmp_path_factory.mktemp("run")
    cfg = EgoDepthConfig(num_events=800, crop=CROP, num_bins=5, batch_size=2, steps=2, lr=1e-3, seed=0,
                         census_window=3, calib=str(seq["calib_dir"]))
    train_egodepth(cfg, seq["data"], run, progress=False)
    return seq, run / "checkpoint.pt"


def test_result_is_consistent_and_scored_by_evaluate(trained, tmp_path):
    seq, ckpt = trained
    out = predict_egodepth(ckpt, seq["data"], 1, tmp_path / "pred.h5", progress=False)
    res = read_result(out)
    assert res.attrs["method"] == "learned_egodepth" and res.ok.all() and len(res) > 3
    for key in ("angular_velocity_rad_per_s", "linear_velocity", "depth_m", "pose_euler_rad", "pose_translation_m"):
        assert key in res.extras and np.all(np.isfinite(res.extras[key]))
    assert {key: str(v.dtype) for key, v in res.extras.items()} == {
        "angular_velocity_rad_per_s": "float64", "linear_velocity": "float64", "depth_m": "float32",
        "pose_euler_rad": "float64", "pose_translation_m": "float64", "input_t0_s": "float64",
        "input_t1_s": "float64", "input_num_events": "int64"}
    assert res.extras["depth_m"].shape == (len(res), 65, 86)
    fx, fy, cx, cy = 49.7689951222694, 49.7689951222694, 43.72606266936877, 31.32803921091476
    assert res.attrs["focal_px"] == pytest.approx(fx) and res.attrs["baseline_m"] == pytest.approx(0.0999)
    k = 2
    span = res.extras["input_t1_s"][k] - res.extras["input_t0_s"][k]
    eul, trans = res.extras["pose_euler_rad"][k], res.extras["pose_translation_m"][k]
    r = Rotation.from_euler("xyz", eul).as_matrix()
    # the camera's velocities give back the network's pose (R_rel = R^T, t_rel = -R^T T) as cmax evaluate
    # reads them: their SE(3) exponential over the span
    r_rel, t_rel = twist_to_pose(res.extras["angular_velocity_rad_per_s"][k], res.extras["linear_velocity"][k], span)
    np.testing.assert_allclose(r_rel, r.T, atol=1e-9)
    np.testing.assert_allclose(t_rel, -r.T @ trans, atol=1e-9)
    # the flow is the reprojection of the written depth with that pose, at a few pixels, by hand
    depth = res.extras["depth_m"][k].astype(np.float64)
    for y, x in ((0, 0), (30, 40), (64, 85), (10, 70)):
        z = depth[y, x]
        p = z * np.array([(x - cx) / fx, (y - cy) / fy, 1.0])
        q = r @ p + trans
        want = np.array([fx * q[0] / q[2] + cx - x, fy * q[1] / q[2] + cy - y]) / span
        np.testing.assert_allclose(res.flow_px_per_s[k][:, y, x], want, rtol=2e-3, atol=1e-3)
    m = evaluate_flow(seq["data"], seq["gt"], out, 1, "standard", tmp_path / "eval", progress=False, section="all",
                      figures=1)
    assert m["sequence_metrics"]["n_windows"] == len(res)
    assert np.isfinite(m["egomotion"]["arpe_deg"]) and np.isfinite(m["egomotion"]["arre_rad"])
    assert m["egomotion"]["n_windows"] > 0
    assert all(np.isfinite(m["depth"][c]) for c in ("10", "20", "30"))
    assert "figures/trajectory.png" in m["figures"]
    full = read_result(predict_egodepth(ckpt, seq["data"], 1, tmp_path / "full.h5", region="full", progress=False))
    np.testing.assert_allclose(full.extras["depth_m"], res.extras["depth_m"])  # disparity: whole sensor either way
    assert not np.allclose(full.extras["pose_euler_rad"], res.extras["pose_euler_rad"])
    # resume: the finished file is kept as it is; a run of other options is refused, naming them
    stamp = out.stat().st_mtime_ns
    assert predict_egodepth(ckpt, seq["data"], 1, out, progress=False, resume=True) == out
    assert out.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"exists and was made with other windows or settings .*region"):
        predict_egodepth(ckpt, seq["data"], 1, out, region="full", progress=False, resume=True)


def test_cli_train_and_predict_egodepth(trained, tmp_path, capsys):
    seq, ckpt = trained
    cfg = tmp_path / "ego.toml"
    cfg.write_text('[train]\nnum_events = 800\ncrop = [48, 64]\nnum_bins = 5\nbatch_size = 2\nsteps = 1\n'
                   'census_window = 3\n')
    run = tmp_path / "run"
    slim = tmp_path / "slim.pt"
    assert main(["train", "--model", "egodepth", "--data", str(seq["data"]), "--out", str(run), "--config", str(cfg),
                 "--calib", str(seq["calib_dir"]), "--no-progress", "--export", str(slim), "--threads", "1"]) == 0
    assert (run / "checkpoint.pt").is_file()
    assert json.loads((run / "config.json").read_text())["threads"] == 1
    out = tmp_path / "pred.h5"
    assert main(["predict", "--model", "egodepth", "--checkpoint", str(run / "checkpoint.pt"), "--data",
                 str(seq["data"]), "--dt", "1", "--out", str(out), "--no-progress"]) == 0
    full = read_result(out)
    assert "depth_m" in full.extras
    # the weights-only copy keeps the cameras (no --calib needed) and predicts the same
    assert slim.stat().st_size < 0.6 * (run / "checkpoint.pt").stat().st_size
    assert main(["predict", "--model", "egodepth", "--checkpoint", str(slim), "--data", str(seq["data"]), "--dt",
                 "1", "--out", str(tmp_path / "slim.h5"), "--no-progress"]) == 0
    copy = read_result(tmp_path / "slim.h5")
    np.testing.assert_array_equal(copy.extras["depth_m"], full.extras["depth_m"])
    np.testing.assert_array_equal(copy.flow_px_per_s, full.flow_px_per_s)
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(seq["data"]), "--dt", "1", "--out",
                 str(tmp_path / "flow.h5"), "--no-progress"]) == 2
    assert "use --model egodepth" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(seq["data"]), "--dt", "1", "--out",
                 str(tmp_path / "flow.h5"), "--no-progress", "--no-rectify"]) == 2
    assert "--no-rectify applies to --model egodepth" in capsys.readouterr().err
    # --rectify with the data's own (identity) maps: the same prediction, recorded as rectified
    assert main(["predict", "--model", "egodepth", "--checkpoint", str(slim), "--data", str(seq["data"]), "--dt",
                 "1", "--out", str(tmp_path / "rect.h5"), "--no-progress", "--rectify", "--calib",
                 str(seq["calib_dir"])]) == 0
    rect = read_result(tmp_path / "rect.h5")
    assert rect.attrs["rectified_events"]
    np.testing.assert_array_equal(rect.extras["depth_m"], full.extras["depth_m"])
    assert main(["train", "--model", "egodepth", "--data", str(seq["data"]), "--out", str(tmp_path / "r2"),
                 "--config", str(cfg), "--no-progress"]) == 2
    assert "calib" in capsys.readouterr().err
    assert main(["train", "--data", str(seq["data"]), "--out", str(tmp_path / "r3"), "--calib", "x"]) == 2
    assert "--calib applies to --model egodepth" in capsys.readouterr().err
    # a second stage from the run's checkpoint (--init); refused for the flow network
    assert main(["train", "--model", "egodepth", "--data", str(seq["data"]), "--out", str(tmp_path / "r4"),
                 "--config", str(cfg), "--calib", str(seq["calib_dir"]), "--init", str(run / "checkpoint.pt"),
                 "--no-progress"]) == 0
    assert json.loads((tmp_path / "r4" / "config.json").read_text())["init_checkpoint"] == str(run / "checkpoint.pt")
    capsys.readouterr()
    # resumed, the run continues from its own checkpoint: --init again is refused, not recorded unused
    before = (tmp_path / "r4" / "config.json").read_text()
    assert main(["train", "--model", "egodepth", "--data", str(seq["data"]), "--out", str(tmp_path / "r4"),
                 "--resume", "--steps", "2", "--init", str(slim), "--no-progress"]) == 2
    assert "a resumed run continues from its own checkpoint" in capsys.readouterr().err
    assert (tmp_path / "r4" / "config.json").read_text() == before
    assert main(["train", "--data", str(seq["data"]), "--out", str(tmp_path / "r5"), "--init", "x"]) == 2
    assert "--init applies to --model egodepth" in capsys.readouterr().err


def test_a_calibration_of_another_size_is_named(trained, tmp_path, capsys):
    from eval.simulator import simulate

    seq, ckpt = trained
    other = simulate("outdoor_driving", tmp_path / "half", duration_s=0.2, seed=2, progress=False, camera_scale=0.5)
    with pytest.raises(ValueError, match=r"the checkpoint's training cameras \(.*\): .*wrong calibration for "
                                         r".*sim_outdoor_driving_s2_data.hdf5; pass the data's own calibration"):
        predict_egodepth(ckpt, other["data"], 1, tmp_path / "p.h5", progress=False)
    assert not (tmp_path / "p.h5").exists()
    # with the data's own calibration it predicts
    out = predict_egodepth(ckpt, other["data"], 1, tmp_path / "q.h5", calib=other["calib_dir"], progress=False)
    assert len(read_result(out, load_flow=False)) > 0
    with pytest.raises(ValueError, match=r"--calib .*camchain.*: .*wrong calibration"):
        predict_egodepth(ckpt, other["data"], 1, tmp_path / "p.h5", calib=seq["calib_dir"], progress=False)
    cfg = EgoDepthConfig(num_events=800, crop=CROP, num_bins=5, batch_size=2, steps=1, census_window=3,
                         calib=str(seq["calib_dir"]))
    with pytest.raises(ValueError, match=r"calibration .*camchain.*: StereoEventWindowDataset: .*"
                                         r"sim_outdoor_driving_s2_data.hdf5: .*wrong calibration"):
        train_egodepth(cfg, other["data"], tmp_path / "run", progress=False)


def test_rectified_prediction_returns_raw_grid_outputs(trained, tmp_path):
    """Events mirrored left-right with maps that mirror them back: rectify=True gives the original file's
    prediction, its depth and flow mirrored onto the raw grid (the flow's x component negated, the maps'
    Jacobian); identity maps (the simulator's) change nothing."""
    import shutil

    import h5py

    from eval.calibration import write_rectification_maps

    seq, ckpt = trained
    base = read_result(predict_egodepth(ckpt, seq["data"], 1, tmp_path / "base.h5", progress=False))
    same = read_result(predict_egodepth(ckpt, seq["data"], 1, tmp_path / "same.h5", progress=False, rectify=True,
                                        calib=seq["calib_dir"]))
    assert same.attrs["rectified_events"] and not base.attrs["rectified_events"]
    np.testing.assert_array_equal(same.flow_px_per_s, base.flow_px_per_s)
    np.testing.assert_array_equal(same.extras["depth_m"], base.extras["depth_m"])
    h, w = base.sensor_size
    data = tmp_path / "mirrored_data.hdf5"
    shutil.copyfile(seq["data"], data)
    with h5py.File(data, "r+") as f:
        for side in ("left", "right"):
            f[f"davis/{side}/events"][:, 0] = (w - 1) - f[f"davis/{side}/events"][:, 0]
    calib = tmp_path / "mirrored_calib"
    shutil.copytree(seq["calib_dir"], calib)
    for f in calib.glob("*_map.txt"):
        f.unlink()
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    write_rectification_maps(calib, "mirrored", (w - 1) - xx, yy, (w - 1) - xx, yy)
    mir = read_result(predict_egodepth(ckpt, data, 1, tmp_path / "mir.h5", progress=False, rectify=True,
                                       calib=calib))
    np.testing.assert_array_equal(mir.extras["depth_m"], base.extras["depth_m"][..., ::-1])
    np.testing.assert_array_equal(mir.flow_px_per_s[:, 0], -base.flow_px_per_s[:, 0, :, ::-1])
    np.testing.assert_array_equal(mir.flow_px_per_s[:, 1], base.flow_px_per_s[:, 1, :, ::-1])
    np.testing.assert_array_equal(mir.extras["angular_velocity_rad_per_s"], base.extras["angular_velocity_rad_per_s"])
    np.testing.assert_array_equal(same.extras["input_num_events"], base.extras["input_num_events"])
    # maps that put the right half of the image beyond it: the input counts the events the rectification kept
    half = tmp_path / "half_calib"
    shutil.copytree(calib, half)
    for f in half.glob("*_map.txt"):
        f.unlink()
    write_rectification_maps(half, "half", xx + w / 2, yy, xx + w / 2, yy)
    cut = read_result(predict_egodepth(ckpt, seq["data"], 1, tmp_path / "cut.h5", progress=False, rectify=True,
                                       calib=half))
    kept, whole = cut.extras["input_num_events"], base.extras["input_num_events"]
    assert np.all(kept < 0.75 * whole) and np.all(kept > 0.25 * whole), (kept, whole)
    nomaps = tmp_path / "nomaps"
    nomaps.mkdir()
    shutil.copy(next(calib.glob("camchain*.yaml")), nomaps)
    # (the checkpoint was trained with rectify = false: the message names the option that asked for it)
    with pytest.raises(ValueError, match=r"rectifying the events \(--rectify was given\) needs the calibration "
                                         "folder's maps"):
        predict_egodepth(ckpt, data, 1, tmp_path / "x.h5", progress=False, rectify=True, calib=nomaps)


def test_the_recorded_hash_is_of_the_bytes_the_weights_came_from(trained, tmp_path, monkeypatch):
    """As learned.predict: the checkpoint replaced after it was loaded does not change the recorded hash."""
    import hashlib
    import shutil

    import learned.predict_egodepth as lpe

    seq, ckpt_path = trained
    ckpt = tmp_path / "checkpoint.pt"
    shutil.copy(ckpt_path, ckpt)
    used = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    real = lpe.egodepth_model_from_checkpoint

    def then_another_file(state, path):
        model = real(state, path)
        ckpt.write_bytes(b"replaced by a live run")  # (whatever replaces it; the weights are loaded already)
        return model

    monkeypatch.setattr(lpe, "egodepth_model_from_checkpoint", then_another_file)
    out = predict_egodepth(ckpt, seq["data"], 4, tmp_path / "p.h5", frame_step=4, progress=False)
    assert read_result(out, load_flow=False).attrs["checkpoint_sha256"] == used


def test_hand_edited_training_cameras_are_named_with_their_file_and_field(trained, tmp_path, capsys):
    """A checkpoint's cameras or rectify setting edited by hand gave a KeyError / TypeError traceback or
    float()'s bare words (the text "no" for rectify counted as true)."""
    import re

    import torch

    from learned.train import CheckpointError

    seq, ckpt_path = trained
    ckpt = torch.load(ckpt_path, weights_only=False)
    cams = ckpt["cameras"]
    path = tmp_path / "edited.pt"
    for edited, why in (
            ({**ckpt, "cameras": [1, 2]}, r"'cameras' = \[1, 2\]: must be a table with the tables 'left' and 'right'"),
            ({**ckpt, "cameras": {**cams, "right": {**cams["right"], "baseline_m": "x"}}},
             r"cameras right 'baseline_m' = 'x': must be a finite number"),
            ({**ckpt, "cameras": {**cams, "left": {k: v for k, v in cams["left"].items() if k != "fx"}}},
             r"cameras left 'fx' = '<missing>': must be a finite number"),
            ({**ckpt, "cameras": {**cams, "left": {**cams["left"], "sensor_size": 5}}},
             r"cameras left 'sensor_size' = 5: must be \[H, W\]"),
            ({**ckpt, "config": {**ckpt["config"], "rectify": "no"}},
             r"config 'rectify' = 'no': must be true or false"),
            ({**ckpt, "step": None}, r"'step' = None: must be a non-negative integer"),
            ({**ckpt, "arch": {**ckpt["arch"], "num_bins": 9.5}}, r"arch 'num_bins' = 9.5: must be an integer >= 2")):
        torch.save(edited, path)
        message = rf"edited.pt: checkpoint's {why}.* \(a hand-edited or damaged checkpoint"
        with pytest.raises(CheckpointError, match=message):
            predict_egodepth(path, seq["data"], 1, tmp_path / "p.h5", progress=False)
        assert main(["predict", "--model", "egodepth", "--checkpoint", str(path), "--data", str(seq["data"]), "--dt",
                     "1", "--out", str(tmp_path / "p.h5"), "--no-progress"]) == 2
        assert re.search(message, capsys.readouterr().err)


def test_a_hand_edited_arch_number_is_named_not_read_with_float(trained, tmp_path, capsys):
    """The network was rebuilt with float() of the checkpoint's arch: a max_disparity_px of the text "64" or a
    rotation_scale of true built a network without a word, and a translation_scale of inf gave inf poses."""
    import re

    import torch

    from learned.train import CheckpointError
    from learned.train_egodepth import load_egodepth_checkpoint

    seq, ckpt_path = trained
    ckpt = torch.load(ckpt_path, weights_only=False)
    path = tmp_path / "edited.pt"
    for key, value, why in (
            ("max_disparity_px", "64", r"'max_disparity_px' = '64': must be a finite number > 0 \(the disparity"),
            ("max_disparity_px", 0.0, r"'max_disparity_px' = 0.0: must be a finite number > 0"),
            ("max_disparity_px", None, r"'max_disparity_px' = '<missing>': must be a finite number > 0"),
            ("init_disparity_fraction", "0.01", r"'init_disparity_fraction' = '0.01': must be a number in \(0, 1\)"),
            ("init_disparity_fraction", 1.0, r"'init_disparity_fraction' = 1.0: must be a number in \(0, 1\)"),
            ("init_disparity_fraction", float("nan"), r"'init_disparity_fraction' = nan: must be a number in"),
            ("rotation_scale", True, r"'rotation_scale' = True: must be a finite number > 0 \(radians"),
            ("rotation_scale", -0.01, r"'rotation_scale' = -0.01: must be a finite number > 0"),
            ("translation_scale", float("inf"), r"'translation_scale' = inf: must be a finite number > 0 \(metres")):
        arch = {k: v for k, v in ckpt["arch"].items() if k != key}
        torch.save({**ckpt, "arch": arch if value is None else {**arch, key: value}}, path)
        message = rf"edited.pt: checkpoint's arch {why}.* \(a hand-edited or damaged checkpoint"
        with pytest.raises(CheckpointError, match=message):
            load_egodepth_checkpoint(path)
    assert main(["predict", "--model", "egodepth", "--checkpoint", str(path), "--data", str(seq["data"]), "--dt",
                 "1", "--out", str(tmp_path / "p.h5"), "--no-progress"]) == 2
    assert re.search(r"edited.pt: checkpoint's arch 'translation_scale' = inf", capsys.readouterr().err)
    assert not (tmp_path / "p.h5").exists()


def test_a_hand_edited_sensor_size_of_zero_or_a_calib_that_is_no_path_is_named(trained, tmp_path):
    """The training camera's sensor_size holds two integers >= 1 (a 0 x W sensor passed), and its calib, where
    present, is a path (the number 5 passed)."""
    import torch

    from learned.train import CheckpointError
    from learned.train_egodepth import load_egodepth_checkpoint

    _, ckpt_path = trained
    ckpt = torch.load(ckpt_path, weights_only=False)
    cams = ckpt["cameras"]
    path = tmp_path / "edited.pt"
    for edited, why in (
            ({**cams, "left": {**cams["left"], "sensor_size": [0, 346]}},
             r"cameras left 'sensor_size' = \[0, 346\]: must be \[H, W\], two positive integers"),
            ({**cams, "calib": 5}, r"cameras 'calib' = 5: must be a path \(text\)")):
        torch.save({**ckpt, "cameras": edited}, path)
        with pytest.raises(CheckpointError, match=rf"edited.pt: checkpoint's {why} \(a hand-edited or damaged"):
            load_egodepth_checkpoint(path)
    torch.save({**ckpt, "cameras": {**cams, "left": {**cams["left"], "sensor_size": [1, 1]}}}, path)
    assert load_egodepth_checkpoint(path)["cameras"]["left"]["sensor_size"] == [1, 1]
