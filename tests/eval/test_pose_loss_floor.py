"""benchmarks/pose_loss_floor.py: where the timestamp loss with the GT depth puts the translation direction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.mvsec import MvsecData
from cmax.stereo import StereoEgomotionSolver
from eval.calibration import find_camchain, read_camchain
from tests.learned._egodepth_data import small_stereo_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from pose_loss_floor import main, pose_loss_floor  # noqa: E402


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"), duration_s=0.5)


def test_floor_on_a_simulated_drive(seq, capsys):
    r = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300)
    assert r["windows"] >= 3
    for key in ("from_gt", "from_mean", "mean_direction"):
        assert r[key].shape == (r["windows"],) and np.all(np.isfinite(r[key])) and np.all(r[key] >= 0)
    # the car drives straight ahead: the mean direction is within a degree of every window's
    assert r["mean_direction"].max() < 1.0
    # the loss's minimum next to the truth is near it, but not on it (the figure the tool exists for)
    assert 0.2 < r["from_gt"].mean() < 10.0  # measured 1.8 deg (7 windows)
    assert main([str(seq["data"]), str(seq["gt"]), str(seq["calib_dir"]), "--dt", "4", "--step", "2",
                 "--min-events", "300"]) == 0
    out = capsys.readouterr().out
    assert f"{r['windows']} windows (dt = 4, one window in 2)" in out and f"{r['from_gt'].mean():.2f}" in out
    with pytest.raises(SystemExit, match="no window with"):
        main([str(seq["data"]), str(seq["gt"]), str(seq["calib_dir"]), "--min-events", "10000000"])


def test_floor_with_the_right_window_and_another_objective(seq):
    base = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300)
    both = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300,
                           right_weight=1.0)
    assert both["windows"] == base["windows"] and np.all(np.isfinite(both["from_gt"]))
    assert not np.allclose(both["from_gt"], base["from_gt"])  # the right window's loss took part
    var = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300,
                          objective="variance")
    assert var["windows"] == base["windows"] and np.all(np.isfinite(var["from_gt"]))
    assert not np.allclose(var["from_gt"], base["from_gt"])
    np.testing.assert_allclose(var["mean_direction"], base["mean_direction"])
    with pytest.raises(ValueError, match="unknown objective"):
        pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], objective="contrast")
    # the loss's eps reaches the refinement: the default's figures at 0.05, others at another eps
    same = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300, eps=0.05)
    np.testing.assert_array_equal(same["from_gt"], base["from_gt"])
    small = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300, eps=1e-3)
    assert small["windows"] == base["windows"] and not np.allclose(small["from_gt"], base["from_gt"])
    with pytest.raises(ValueError, match="eps must be > 0"):
        pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], eps=0.0)
    # the GT depth read at each event's own pixel (the figures before 2026-12-14) instead of where the GT
    # flow puts it at the depth frame's time
    pix = pose_loss_floor(seq["data"], seq["gt"], seq["calib_dir"], dt=4, step=2, min_events=300,
                          depth_sampling="pixel")
    assert pix["windows"] == base["windows"] and not np.allclose(pix["from_gt"], base["from_gt"])


def test_refine_with_depth_checks_its_depth(seq):
    stereo = read_camchain(find_camchain(seq["calib_dir"]))
    left, right = PinholeCamera.from_calibration(stereo.left), PinholeCamera.from_calibration(stereo.right)
    with MvsecData(seq["data"], "left") as d:
        t0, t1, e0, e1 = d.frame_windows(4)[0]
        ev = d.events(e0, e1)
    solver = StereoEgomotionSolver(left, right, None)
    with pytest.raises(ValueError, match="inverse_depth"):
        solver.refine_with_depth(ev, t0, t1, np.zeros((3, 3)), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    bad = np.zeros(left.sensor_size)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="inverse_depth"):
        solver.refine_with_depth(ev, t0, t1, bad, np.zeros(3), np.array([0.0, 0.0, 1.0]))
