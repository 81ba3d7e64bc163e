"""``cmax solve --method rotation|egomotion|stereo-egomotion``: end to end with ``cmax evaluate``, bad input."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from cmax.result_file import read_result
from cmax.velocity_smoothing import smooth_velocities
from eval.calibration import MVSEC_INDOOR_FLYING_STEREO, write_camchain
from eval.simulator import simulate
from scripts.cli import main


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A 0.3 s simulated rotation sequence at half MVSEC resolution (130 x 173)."""
    out = tmp_path_factory.mktemp("sim")
    return simulate("rotation", out, duration_s=0.3, seed=0, progress=False, camera_scale=0.5)


def test_rotation_solve_and_evaluate(sim, tmp_path, capsys):
    pred = tmp_path / "rot.h5"
    rc, stdout, err = cli(capsys, "solve", sim["data"], "--out", pred, "--method", "rotation", "--calib",
                          sim["calib_dir"], "--no-progress", "--frame-step", 2)
    assert rc == 0, err
    assert "cmax solve:" in stdout
    res = read_result(pred, load_flow=False)
    assert res.attrs["method"] == "rotation"
    assert res.extras["angular_velocity_rad_per_s"].shape == (len(res), 3)
    rc, stdout, err = cli(capsys, "evaluate", "--data", sim["data"], "--gt", sim["gt"], "--pred", pred, "--dt", 1,
                          "--out", tmp_path / "ev", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    # the evaluation scores exactly the solved windows. The rotation here is ~1 px per window at half
    # resolution, so a window's loss falls by only 2-8 %: the third sits at the 2 % no-motion test (a
    # ratio of 0.979 in one solver version, just flagged in the next; on 96 windows of six such
    # sequences the two versions flagged 27 and 28 with the same ARRE)
    ok = np.array(res.status) == "ok"
    assert m["rotation"]["n_windows"] == ok.sum() >= len(res) - 1
    assert m["rotation"]["arre_rad"] < 0.005
    assert (f"rotation: ARRE {m['rotation']['arre_rad']:.5f} rad (angle norm) over {ok.sum()} windows; "
            f"median {m['rotation']['arre_median_rad']:.5f} rad") in stdout
    # against zero rotation on the same windows (cmax baseline's rotation): measured 0.0040 against 0.0091
    # rad (the rotation here is small: the 0.005 bound alone would pass a solve that found half of it)
    base = tmp_path / "zero.h5"
    rc, _, err = cli(capsys, "baseline", "--like", pred, "--train-gt", sim["gt"], "--calib", sim["calib_dir"],
                     "--out", base)
    assert rc == 0, err
    np.testing.assert_array_equal(read_result(base, load_flow=False).extras["angular_velocity_rad_per_s"][ok], 0.0)
    rc, _, err = cli(capsys, "evaluate", "--data", sim["data"], "--gt", sim["gt"], "--pred", base, "--dt", 1,
                     "--out", tmp_path / "ev0", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    zero = json.loads((tmp_path / "ev0" / "metrics.json").read_text())["rotation"]["arre_rad"]
    assert m["rotation"]["arre_rad"] < 0.5 * zero


def test_egomotion_and_stereo_write_velocities_and_depth(sim, tmp_path, capsys):
    pred = tmp_path / "ego.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", pred, "--method", "egomotion", "--calib",
                     sim["camchain"], "--no-progress", "--frame-step", 6)
    assert rc == 0, err
    res = read_result(pred, load_flow=False)
    ok = np.array(res.status) == "ok"
    assert ok.any()
    np.testing.assert_allclose(np.linalg.norm(res.extras["linear_velocity"][ok], axis=1), 1.0)
    assert "inverse_depth" in res.extras and "relative_inverse_depth" not in res.extras
    assert res.attrs["inverse_depth_unit"].startswith("relative")
    # --smooth-velocity: the same solves, their velocities kept beside the smoothed ones (a resume of the
    # finished run gives the same file)
    smooth = tmp_path / "smooth.h5"
    for again in ((), ("--resume",)):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", smooth, "--method", "egomotion", "--calib",
                         sim["camchain"], "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.5, *again)
        assert rc == 0, err
        sm = read_result(smooth, load_flow=False)
        np.testing.assert_array_equal(sm.extras["linear_velocity_per_window"], res.extras["linear_velocity"])
        centres = 0.5 * (sm.t0_s + sm.t1_s)
        np.testing.assert_allclose(sm.extras["linear_velocity"],
                                   smooth_velocities(centres, res.extras["linear_velocity"], ok, 0.5, unit=True))
        assert sm.attrs["post_processing"]["velocity_smoothing_sigma_s"] == 0.5
    # a run in which no window was solved has no velocity to smooth: said so, not a traceback
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "none.h5", "--method", "egomotion", "--calib",
                     sim["camchain"], "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.5, "--set",
                     "min_events=100000000")
    assert rc == 0 and "nothing to smooth" in err, err
    for method, value, msg in (("rotation", 0.1, "applies to --method egomotion|stereo-egomotion"),
                               ("egomotion", 0.0, "must be a positive number of seconds")):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "bad.h5", "--method", method, "--calib",
                         sim["camchain"], "--no-progress", "--smooth-velocity", value)
        assert rc == 2 and msg in err
    # the plane sweep's start instead, recorded in the file's solver settings
    sweep = tmp_path / "sweep.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", sweep, "--method", "egomotion", "--calib",
                     sim["camchain"], "--no-progress", "--frame-step", 6, "--rigid-init", "sweep")
    assert rc == 0, err
    assert read_result(sweep, load_flow=False).attrs["solver"]["rigid_init"] == "sweep"
    assert res.attrs["solver"]["rigid_init"] == "flow"
    pred = tmp_path / "stereo.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", pred, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 6, "--flicker-filter")
    assert rc == 0, err
    res = read_result(pred, load_flow=False)
    assert res.attrs["linear_velocity_unit"] == "m/s" and res.attrs["flicker_filter"] == "detected"
    assert res.extras["inverse_depth"].shape[1:] == (130, 173)
    assert res.attrs["stereo"]["depth_method"] == "matching" and res.attrs["stereo"]["match_radius"] == [7, 11]
    assert res.attrs["stereo"]["refine_right_weight"] == 1.0
    left_only = tmp_path / "stereo_left_only.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", left_only, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 12, "--stereo-right-weight", 0,
                     "--no-static-depth", "--stereo-match-window", "square", "--stereo-depth-sampling", "reference")
    assert rc == 0, err
    settings = read_result(left_only, load_flow=False).attrs["stereo"]
    assert settings["refine_right_weight"] == 0.0 and not settings["static_depth"]
    assert settings["refine_depth_sampling"] == "reference"
    assert "refine_depth_sampling" not in res.attrs["stereo"]  # the default (pixel) is not recorded
    assert settings["match_radius"] == [11, 11] and settings["match_shift_window"] == [[11, 11], [17, 17]]
    assert res.attrs["stereo"]["match_shift_window"] == [[1, 11], [17, 17]]
    assert res.attrs["stereo"]["static_depth"]
    # the previous method, by name; the matched depth differs from it
    old = tmp_path / "stereo_scale.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", old, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 6, "--flicker-filter",
                     "--stereo-depth", "scale")
    assert rc == 0, err
    res_old = read_result(old, load_flow=False)
    assert res_old.attrs["stereo"]["depth_method"] == "scale"
    both = (np.array(res.status) == "ok") & (np.array(res_old.status) == "ok")
    assert both.any()
    assert not np.allclose(res.extras["inverse_depth"][both], res_old.extras["inverse_depth"][both])


def test_the_velocities_are_smoothed_while_the_result_is_locked(sim, tmp_path, capsys, monkeypatch):
    """cmax solve --smooth-velocity rewrote the result after the run had given up its lock: another run on the
    same --out could start in that gap and write the file the smoothing replaced."""
    import cmax.velocity_smoothing
    from cmax.driver import ResultInUseError, result_lock

    seen = []
    real = cmax.velocity_smoothing.smooth_result_velocities

    def smoothing(path, *args, **kwargs):  # what another run on --out starting now would find
        try:
            with result_lock(out):
                seen.append("free")
        except ResultInUseError:
            seen.append("locked")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(cmax.velocity_smoothing, "smooth_result_velocities", smoothing)
    out = tmp_path / "smooth.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib", sim["camchain"],
                     "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.5)
    assert rc == 0, err
    assert seen == ["locked"]
    assert not out.with_name("smooth.h5.lock").exists()
    with result_lock(out):  # held, a second cmax solve on the file is refused at once
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                         sim["camchain"], "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.5, "--resume")
    assert rc == 2 and err.startswith(f"cmax: error: {out}: another run is writing this result file (process "), err


# `cmax solve` killed outright (SIGKILL: no handler, no clean-up) as it starts to smooth the velocities
_KILLED_AS_IT_SMOOTHS = """
import os, signal, sys
import cmax.velocity_smoothing
def killed(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGKILL)
cmax.velocity_smoothing.smooth_result_velocities = killed
from scripts.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_run_killed_while_it_smooths_leaves_no_unsmoothed_result(sim, tmp_path, capsys):
    """cmax solve --smooth-velocity moved the unsmoothed result onto --out and then rewrote it: a run killed in
    between left a whole result file without its smoothing (its settings asking for it), which cmax evaluate
    scored as the run's; an --overwrite killed there had replaced the earlier result with it. The result is
    smoothed before it is moved into place: a killed run leaves the earlier file (or none) and its parts, from
    which --resume makes what an uninterrupted run makes."""
    root = Path(__file__).resolve().parents[2]
    argv = ["solve", str(sim["data"]), "--method", "egomotion", "--calib", str(sim["camchain"]), "--no-progress",
            "--frame-step", "6", "--smooth-velocity", "0.5"]
    whole = tmp_path / "whole.h5"
    rc, _, err = cli(capsys, *argv, "--out", whole)
    assert rc == 0, err
    earlier = tmp_path / "earlier.h5"
    rc, _, err = cli(capsys, *argv[:-1], "0.25", "--out", earlier)
    assert rc == 0, err
    earlier_bytes = earlier.read_bytes()
    for out, again in ((tmp_path / "fresh.h5", ()), (earlier, ("--overwrite",))):
        done = subprocess.run([sys.executable, "-c", _KILLED_AS_IT_SMOOTHS, *argv, "--out", str(out), *again],
                              cwd=root, capture_output=True, text=True, timeout=300)
        assert done.returncode == -signal.SIGKILL, done.stderr
        if out == earlier:
            assert out.read_bytes() == earlier_bytes  # the earlier result, whole and untouched
        else:
            assert not out.exists()
        assert (out.parent / (out.name + ".parts")).is_dir()  # the solved windows are kept
        rc, _, err = cli(capsys, *argv, "--out", out, "--resume")
        assert rc == 0, err
        with h5py.File(out, "r") as got, h5py.File(whole, "r") as want:
            assert sorted(got) == sorted(want)
            for key in want:
                if key != "seconds":  # (the solver's wall time)
                    np.testing.assert_array_equal(got[key][()], want[key][()], err_msg=key)
            assert got.attrs["attrs_json"] == want.attrs["attrs_json"]


@pytest.mark.parametrize("extra", [(), ("--stereo-depth-sampling", "reference", "--min-window-events", 4000)])
def test_stereo_smooth_refine(sim, tmp_path, capsys, extra):
    """``--smooth-velocity S --smooth-refine``: each ok window refined again from its neighbours' mean; the
    refined windows' flow is their motion's rigid flow on their matched depth, their loss within 2 % of their
    own; a resume of the finished run leaves the file as it is. Also with the reference depth sampling and
    windows solved on longer spans."""
    from cmax.camera import PinholeCamera
    from cmax.motion_models import rigid_flow_dense
    from eval.calibration import find_camchain, read_camchain

    out = tmp_path / "refined.h5"
    files = []
    for again in ((), ("--resume",)):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "stereo-egomotion", "--calib",
                         sim["calib_dir"], "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.1,
                         "--smooth-refine", *extra, *again)
        assert rc == 0, err
        files.append(out.read_bytes())
    assert files[1] == files[0]
    r = read_result(out)
    flags = r.extras["smoothing_refined"]
    ok = np.array(r.status) == "ok"
    np.testing.assert_array_equal(flags < 0, ~ok)
    assert (flags == 1).any()
    assert r.attrs["post_processing"]["velocity_smoothing_refined"] and r.attrs["smooth_refine_requested"]
    left = PinholeCamera.from_calibration(read_camchain(find_camchain(sim["calib_dir"])).left)
    for k in np.flatnonzero(flags == 1):
        w, v = r.extras["angular_velocity_rad_per_s"][k], r.extras["linear_velocity"][k]
        np.testing.assert_allclose(r.flow_px_per_s[k], rigid_flow_dense(left, w, v, r.extras["inverse_depth"][k]),
                                   rtol=1e-5, atol=1e-3)
        assert r.loss_after[k] <= 1.02 * r.extras["loss_after_per_window"][k]
    own = flags == 0
    np.testing.assert_array_equal(r.extras["linear_velocity"][own], r.extras["linear_velocity_per_window"][own])
    np.testing.assert_array_equal(r.extras["angular_velocity_rad_per_s"][own],
                                  r.extras["angular_velocity_per_window"][own])
    if extra:
        assert r.attrs["stereo"]["refine_depth_sampling"] == "reference"
        assert np.any(r.num_events[ok] == 4000)  # some windows were solved on a longer span
    else:  # the pass on two worker processes gives the same answers
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "two.h5", "--method", "stereo-egomotion",
                         "--calib", sim["calib_dir"], "--no-progress", "--frame-step", 6, "--smooth-velocity", 0.1,
                         "--smooth-refine", "--jobs", 2)
        assert rc == 0, err
        two = read_result(tmp_path / "two.h5")
        for key in ("linear_velocity", "angular_velocity_rad_per_s", "smoothing_refined"):
            np.testing.assert_array_equal(two.extras[key], r.extras[key])
        np.testing.assert_array_equal(two.flow_px_per_s, r.flow_px_per_s)
    for extra, msg in ((("--method", "stereo-egomotion"), "--smooth-refine needs --smooth-velocity"),
                       (("--method", "egomotion", "--smooth-velocity", 0.1),
                        "--smooth-refine applies to --method stereo-egomotion --stereo-depth matching"),
                       (("--method", "stereo-egomotion", "--smooth-velocity", 0.1, "--flicker-filter"),
                        "--smooth-refine does not combine with --flicker-filter")):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "bad.h5", "--calib", sim["calib_dir"],
                         "--no-progress", "--smooth-refine", *extra)
        assert rc == 2 and msg in err, err


def test_bad_input(sim, tmp_path, capsys):
    out = tmp_path / "x.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--no-progress")
    assert rc == 2 and "needs --calib" in err
    wrong = write_camchain(tmp_path / "mvsec" / "camchain-mvsec.yaml", MVSEC_INDOOR_FLYING_STEREO)
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib", wrong,
                     "--no-progress")
    assert rc == 2 and "wrong calibration" in err and "260x346" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--calib", sim["calib_dir"], "--no-progress")
    assert rc == 2 and "--calib applies to the egomotion methods" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib",
                     tmp_path / "nowhere", "--no-progress")
    assert rc == 2 and "no such calibration file or folder" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib",
                     sim["calib_dir"], "--flicker-hz", 120, "--no-progress")
    assert rc == 2 and "--flicker-hz needs --flicker-filter" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib",
                     sim["calib_dir"], "--rigid-init", "sweep", "--no-progress")
    assert rc == 2 and "--rigid-init applies to --method egomotion" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--stereo-depth", "scale", "--no-progress")
    assert rc == 2 and "--stereo-depth applies to --method stereo-egomotion" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--stereo-right-weight", 0, "--no-progress")
    assert rc == 2 and "--stereo-right-weight applies to --method stereo-egomotion" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--stereo-right-weight", -1, "--no-progress")
    assert rc == 2 and "--stereo-right-weight must be a finite weight >= 0" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--stereo-depth", "scale", "--no-static-depth", "--no-progress")
    assert rc == 2 and "--no-static-depth applies to --method stereo-egomotion --stereo-depth matching" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--stereo-match-window", "square", "--no-progress")
    assert rc == 2 and "--stereo-match-window applies to --method stereo-egomotion" in err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "stereo-egomotion", "--calib",
                     sim["calib_dir"], "--stereo-depth", "scale", "--stereo-depth-sampling", "reference",
                     "--no-progress")
    assert rc == 2 and "--stereo-depth-sampling applies to --method stereo-egomotion --stereo-depth matching" in err
    assert not out.exists()


def test_set_changes_the_solver_and_is_recorded(sim, tmp_path, capsys):
    """``--set FIELD=VALUE``: any config field, recorded in the result's solver settings, and the solve
    really runs with it (a rotation solve capped at one iteration per level differs from the default)."""
    base, capped = tmp_path / "base.h5", tmp_path / "capped.h5"
    common = ["--method", "rotation", "--calib", sim["calib_dir"], "--no-progress", "--frame-step", 3]
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", base, *common)
    assert rc == 0, err
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", capped, *common, "--set", "max_iter=(1, 1)",
                     "--set", "search_steps=0", "--set", "rotation_optimizer=lbfgsb")  # (a bare word: a text field)
    assert rc == 0, err
    a, b = read_result(base, load_flow=False), read_result(capped, load_flow=False)
    assert list(b.attrs["solver"]["max_iter"]) == [1, 1] and b.attrs["solver"]["search_steps"] == 0
    # (not the default "bfgs": a --set that was dropped would leave the recorded value as it is)
    assert a.attrs["solver"]["rotation_optimizer"] == "bfgs" and b.attrs["solver"]["rotation_optimizer"] == "lbfgsb"
    assert list(a.attrs["solver"]["max_iter"]) == [30, 8]
    assert np.all(b.iterations <= 2) and not np.allclose(a.extras["angular_velocity_rad_per_s"],
                                                         b.extras["angular_velocity_rad_per_s"])
    # the patch solver's config takes it too
    patch = tmp_path / "patch.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", patch, "--no-progress", "--frame-step", 3,
                     "--set", "eps=0.02")
    assert rc == 0, err
    assert read_result(patch, load_flow=False).attrs["solver"]["eps"] == 0.02


@pytest.mark.parametrize(("item", "message"), [
    ("nofield=1", "EgomotionConfig has no field 'nofield'; its fields: "),
    ("eps", "expected FIELD=VALUE"),
    ("eps=abc", "'abc' is not a Python literal"),
    ("rigid_max_iter=5", "rigid_max_iter takes a tuple"),
    ("max_iter=(30,)", "need one entry per level"),
    ("eps=-1", "must be >= 0"),
])
def test_set_bad_items(sim, tmp_path, capsys, item, message):
    out = tmp_path / "bad.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--set", item)
    assert rc == 2 and message in err and not out.exists()


def _copy_with(src, dst, edit):
    """A copy of the HDF5 file ``src`` at ``dst``, changed by ``edit(h5py.File)``."""
    import shutil

    import h5py

    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def test_stereo_needs_the_right_cameras_events_up_front(sim, tmp_path, capsys):
    def drop_right(f):
        del f["davis/right"]

    def empty_right(f):
        del f["davis/right/events"]
        f["davis/right"].create_dataset("events", shape=(0, 4), dtype="f8")

    for name, edit, message in (("noright", drop_right, "camera 'right' absent"),
                                ("emptyright", empty_right, "davis/right/events holds no events")):
        data = _copy_with(sim["data"], tmp_path / f"{name}_data.hdf5", edit)
        out = tmp_path / f"{name}.h5"
        rc, _, err = cli(capsys, "solve", data, "--out", out, "--method", "stereo-egomotion", "--calib",
                         sim["camchain"], "--no-progress", "--frame-step", 6)
        assert rc == 2 and "needs the right camera's events" in err and message in err, err
        assert not out.exists() and not (tmp_path / f"{name}.h5.parts").exists()


def test_stereo_right_events_that_share_no_time_with_the_left_are_an_error(sim, tmp_path, capsys):
    # (a right stream 1000 s late: every window had no right events, flagged, and the run ended rc 0)
    def late_right(f):
        ev = f["davis/right/events"]
        e = ev[...]
        e[:, 2] += 1000.0
        ev[...] = e

    data = _copy_with(sim["data"], tmp_path / "late_data.hdf5", late_right)
    out = tmp_path / "late.h5"
    rc, _, err = cli(capsys, "solve", data, "--out", out, "--method", "stereo-egomotion", "--calib",
                     sim["camchain"], "--no-progress", "--frame-step", 6)
    assert rc == 2 and "late_data.hdf5: davis/right/events span" in err and "share no time" in err, err
    assert not out.exists()


def test_a_corrupt_row_flags_its_window_and_the_run_goes_on(sim, tmp_path, capsys):
    def nan_row(f):
        ev = f["davis/left/events"]
        ev[ev.shape[0] // 2, 0] = np.nan  # a row in the middle of the sequence

    data = _copy_with(sim["data"], tmp_path / "nan_data.hdf5", nan_row)
    out = tmp_path / "nan.h5"
    rc, stdout, err = cli(capsys, "solve", data, "--out", out, "--method", "rotation", "--calib", sim["calib_dir"],
                          "--no-progress")
    assert rc == 0, err
    res = read_result(out, load_flow=False)
    bad = [k for k, s in enumerate(res.status) if s.startswith("invalid_events")]
    assert len(bad) == 1 and sum(s == "ok" for s in res.status) >= len(res) - 2
    status = res.status[bad[0]]
    assert "nan_data.hdf5: davis/left/events: rows [" in status and "holds 1 NaN/inf" in status
    assert f"first invalid_events (window {bad[0]}): {status}" in stdout


def test_every_window_failing_is_an_error(sim, tmp_path, capsys, monkeypatch):
    from cmax.egomotion import RotationSolver

    def boom(self, events, t0_s, t1_s):
        raise RuntimeError("boom")

    monkeypatch.setattr(RotationSolver, "_solve", boom)
    out = tmp_path / "boom.h5"
    rc, stdout, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib",
                          sim["calib_dir"], "--no-progress", "--frame-step", 3)
    assert rc == 1 and "the solver failed on every window (the first, window 0: error: RuntimeError: boom)" in err
    assert "first error (window 0): error: RuntimeError: boom" in stdout
    assert all(s == "error: RuntimeError: boom" for s in read_result(out, load_flow=False).status)


def test_monocular_methods_take_a_one_camera_calibration(sim, tmp_path, capsys):
    mono = tmp_path / "camchain-mono.yaml"
    mono.write_text(open(sim["camchain"]).read().split("cam1:")[0])
    out = tmp_path / "rot.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib", mono,
                     "--no-progress", "--frame-step", 6)
    assert rc == 0, err
    assert read_result(out, load_flow=False).attrs["calibration_file"] == str(mono.resolve())
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "st.h5", "--method", "stereo-egomotion",
                     "--calib", mono, "--no-progress", "--frame-step", 6)
    assert rc == 2 and "missing key cam1" in err


def _plain_kalibr(sim, path: Path, cameras=("cam0",), model="radtan", coeffs=(0.0, 0.0, 0.0, 0.0), extra="") -> Path:
    """A Kalibr camchain of the simulator's cameras as a plain calibration: camera_model pinhole, ``model`` with
    ``coeffs``, no rectification_matrix / projection_matrix (``extra``: lines added to each entry)."""
    from eval.calibration import read_camchain

    st = read_camchain(sim["camchain"])
    lines = []
    for name, cam in zip(("cam0", "cam1"), (st.left, st.right), strict=True):
        if name in cameras:
            lines += [f"{name}:", "  camera_model: pinhole", f"  distortion_model: {model}",
                      "  distortion_coeffs: [" + ", ".join(repr(float(c)) for c in coeffs) + "]",
                      "  intrinsics: [" + ", ".join(repr(v) for v in cam.intrinsics) + "]",
                      f"  resolution: [{cam.resolution[0]}, {cam.resolution[1]}]", *extra.splitlines()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _same_baseline(capsys, sim, tmp_path, like, calib) -> None:
    """``cmax baseline --like LIKE`` gives the same flow with ``calib`` as with the simulator's own calibration."""
    bases = []
    for cal in (sim["calib_dir"], calib):
        base = tmp_path / f"base_{len(bases)}.h5"
        rc, _, err = cli(capsys, "baseline", "--like", like, "--train-gt", sim["gt"], "--calib", cal, "--out", base)
        assert rc == 0, err
        bases.append(read_result(base))
    np.testing.assert_array_equal(bases[0].flow_px_per_s, bases[1].flow_px_per_s)


def test_monocular_methods_take_a_calibration_without_rectification(sim, tmp_path, capsys):
    """A plain Kalibr calibration (no rectification_matrix / projection_matrix; here the simulator's ideal pinhole
    as radtan with zero coefficients) was refused ("the calibration has no rectified projection_matrix"); the
    monocular methods now take its rectified camera as the undistorted one, R = identity, P = [K | 0], with a note,
    and solve as on the simulator's own calibration. The stereo method still refuses it, saying why."""
    plain = _plain_kalibr(sim, tmp_path / "plain" / "camchain-davis.yaml")
    runs = {}
    for name, calib in (("sim", sim["calib_dir"]), ("plain", plain)):
        out = tmp_path / f"{name}.h5"
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib", calib,
                         "--no-progress", "--frame-step", 6)
        assert rc == 0, err
        note = ("cmax: note: --calib: cam0 has no rectification_matrix / projection_matrix (a monocular calibration): "
                "its rectified camera is taken to be the undistorted one, R = identity, P = [K | 0]")
        assert (note in err) == (name == "plain"), err
        runs[name] = read_result(out, load_flow=False)
    assert "ok" in runs["sim"].status and runs["plain"].status == runs["sim"].status
    np.testing.assert_array_equal(runs["plain"].extras["angular_velocity_rad_per_s"],
                                  runs["sim"].extras["angular_velocity_rad_per_s"])
    # cmax baseline on such a calibration: the same camera
    _same_baseline(capsys, sim, tmp_path, tmp_path / "plain.h5", plain)
    # stereo: no baseline is made up
    both = _plain_kalibr(sim, tmp_path / "both" / "camchain-davis.yaml", cameras=("cam0", "cam1"))
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "st.h5", "--method", "stereo-egomotion",
                     "--calib", both, "--no-progress")
    assert rc == 2 and ("cam0 has no rectification_matrix / projection_matrix: --method stereo-egomotion needs the "
                        "stereo rectification of both cameras") in err
    # one of the two matrices alone is not completed: a rotation has no P to go with it
    half = _plain_kalibr(sim, tmp_path / "half" / "camchain-davis.yaml",
                         extra="  rectification_matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]")
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "h.h5", "--method", "egomotion",
                     "--calib", half, "--no-progress")
    assert rc == 2 and f"--calib {half}: cam0: the calibration has no rectified projection_matrix" in err, err


def test_calibration_errors_name_the_camera(sim, tmp_path, capsys):
    import dataclasses

    from eval.calibration import read_camchain

    st = read_camchain(sim["camchain"])
    bare = write_camchain(tmp_path / "camchain-bare.yaml", dataclasses.replace(
        st, right=dataclasses.replace(st.right, projection_matrix=None, rectification_matrix=None)))
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "a.h5", "--method", "stereo-egomotion",
                     "--calib", bare, "--no-progress")
    assert rc == 2 and ("cam1 has no rectification_matrix / projection_matrix: --method stereo-egomotion needs the "
                        "stereo rectification of both cameras") in err and "a baseline is never assumed" in err
    assert err.count(str(bare)) == 1  # the path once
    p = st.right.projection_matrix.copy()
    p[0, 3] = 0.0
    flat = write_camchain(tmp_path / "camchain-flat.yaml",
                          dataclasses.replace(st, right=dataclasses.replace(st.right, projection_matrix=p)))
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "b.h5", "--method", "stereo-egomotion",
                     "--calib", flat, "--no-progress")
    assert rc == 2 and "the right camera (cam1) needs a positive baseline" in err and "got 0 m" in err


def test_rectify_undoes_the_maps_and_returns_raw_grid_outputs(sim, tmp_path, capsys):
    """A file whose raw events are the simulator's mirrored left-right, with maps that mirror them back:
    --rectify reproduces the solve of the original file, its dense outputs mirrored onto the raw grid (the
    flow's x component through the maps' Jacobian, -1)."""
    import shutil

    from eval.calibration import write_rectification_maps

    res0 = {}
    for method in ("rotation", "stereo-egomotion"):
        out = tmp_path / f"{method}_orig.h5"
        assert cli(capsys, "solve", sim["data"], "--out", out, "--method", method, "--calib", sim["calib_dir"],
                   "--no-progress", "--frame-step", 3)[0] == 0
        res0[method] = read_result(out)
    w = res0["rotation"].sensor_size[1]

    def mirror(f):
        for side in ("left", "right"):
            ev = f[f"davis/{side}/events"]
            ev[:, 0] = (w - 1) - ev[:, 0]

    data = _copy_with(sim["data"], tmp_path / "mirrored_data.hdf5", mirror)
    calib = tmp_path / "mirrored_calib"
    shutil.copytree(sim["calib_dir"], calib)
    for f in calib.glob("*_map.txt"):
        f.unlink()
    h = res0["rotation"].sensor_size[0]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    write_rectification_maps(calib, "mirrored", (w - 1) - xx, yy, (w - 1) - xx, yy)
    for method, r0 in res0.items():
        out = tmp_path / f"{method}_rect.h5"
        rc, _, err = cli(capsys, "solve", data, "--out", out, "--method", method, "--calib", calib, "--no-progress",
                         "--frame-step", 3, "--rectify")
        assert rc == 0, err
        r1 = read_result(out)
        assert r1.attrs["rectified_events"] and r1.status == r0.status and "ok" in r0.status
        np.testing.assert_array_equal(r1.extras["angular_velocity_rad_per_s"], r0.extras["angular_velocity_rad_per_s"])
        np.testing.assert_array_equal(r1.flow_px_per_s[:, 0], -r0.flow_px_per_s[:, 0, :, ::-1])
        np.testing.assert_array_equal(r1.flow_px_per_s[:, 1], r0.flow_px_per_s[:, 1, :, ::-1])
        if method == "stereo-egomotion":
            np.testing.assert_array_equal(r1.extras["inverse_depth"], r0.extras["inverse_depth"][..., ::-1])
            np.testing.assert_array_equal(r1.extras["linear_velocity"], r0.extras["linear_velocity"])
    # without --rectify the mirrored file is another motion
    plain = tmp_path / "plain.h5"
    assert cli(capsys, "solve", data, "--out", plain, "--method", "rotation", "--calib", calib, "--no-progress",
               "--frame-step", 3)[0] == 0
    assert not np.array_equal(read_result(plain, load_flow=False).extras["angular_velocity_rad_per_s"],
                              res0["rotation"].extras["angular_velocity_rad_per_s"])
    # bad uses: the patch solver, a folder with some map files but not the left camera's x map
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "p.h5", "--rectify", "--no-progress")
    assert rc == 2 and "--rectify applies to the egomotion methods" in err
    nomaps = tmp_path / "nomaps"
    nomaps.mkdir()
    shutil.copy(next(calib.glob("camchain*.yaml")), nomaps)
    shutil.copy(calib / "mirrored_left_y_map.txt", nomaps)
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "q.h5", "--method", "rotation", "--calib", nomaps,
                     "--rectify", "--no-progress")
    assert rc == 2 and "needs one <scene>_left_x_map.txt in the calibration folder, found 0" in err


def test_rectify_computes_the_maps_of_a_folder_without_map_files(sim, tmp_path, capsys):
    """--rectify needed the folder's <scene>_left_x_map.txt ("rectifying the events needs one ..."); a folder
    without map files now has them computed from the calibration, with a note. The simulator's ideal pinhole as a
    plain Kalibr radtan calibration (zero coefficients, no rectification_matrix / projection_matrix) solves as on
    the simulator's own calibration and its identity map files."""
    plain = _plain_kalibr(sim, tmp_path / "plain" / "camchain-davis.yaml", cameras=("cam0", "cam1"))
    runs = {}
    for name, calib, camera in (("sim", sim["calib_dir"], "left"), ("yaml", plain, "left"),
                                ("folder", plain.parent, "left"), ("sim_right", sim["calib_dir"], "right"),
                                ("right", plain, "right")):
        out = tmp_path / f"{name}.h5"
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "rotation", "--calib", calib,
                         "--camera", camera, "--no-progress", "--frame-step", 3, "--rectify")
        assert rc == 0, err
        note = (f"cmax: note: --rectify: {plain.parent} holds no rectification maps (<scene>_left_x_map.txt ...); "
                "they are computed from the calibration (its radtan distortion and rectification)")
        assert (note in err) == (not name.startswith("sim")), err
        runs[name] = read_result(out)
        assert runs[name].attrs["rectified_events"]
        assert runs[name].attrs.get("rectification_maps") == (None if name.startswith("sim")
                                                              else "computed from the calibration")
    for name, ref in (("yaml", "sim"), ("folder", "sim"), ("right", "sim_right")):
        assert runs[name].status == runs[ref].status and "ok" in runs[ref].status
        np.testing.assert_array_equal(runs[name].extras["angular_velocity_rad_per_s"],
                                      runs[ref].extras["angular_velocity_rad_per_s"])
        np.testing.assert_allclose(runs[name].flow_px_per_s, runs[ref].flow_px_per_s, rtol=1e-9, atol=1e-9)
    assert not np.array_equal(runs["right"].extras["angular_velocity_rad_per_s"],
                              runs["yaml"].extras["angular_velocity_rad_per_s"])  # the right camera's events
    # stereo on a full camchain (its rectification) without map files: both cameras' maps computed
    from eval.calibration import read_camchain

    stereo = write_camchain(tmp_path / "stereo" / "camchain-sim.yaml", read_camchain(sim["camchain"]))
    out = tmp_path / "stereo.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "stereo-egomotion", "--calib", stereo,
                     "--no-progress", "--frame-step", 12, "--rectify")
    assert rc == 0 and "holds no rectification maps" in err, err
    res = read_result(out, load_flow=False)
    assert res.attrs["rectification_maps"] == "computed from the calibration" and "ok" in res.status
    # a lens model that folds back inside the sensor has no maps to compute
    folded = _plain_kalibr(sim, tmp_path / "folded" / "camchain-davis.yaml", coeffs=(-2.0, 0.0, 0.0, 0.0))
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "f.h5", "--method", "rotation", "--calib",
                     folded, "--no-progress", "--rectify")
    assert rc == 2 and re.search(r"cam0: the calibration's radtan distortion cannot be inverted at \d+ of its "
                                 r"22490 raw pixels \(the first at x = 0, y = 0\): no rectification maps can be "
                                 r"computed from it", err), err


def test_neighbour_refiner_solves_each_window_on_its_own_span(tmp_path):
    """The pass refines a window on the events the run solved it on: with ``--min-window-events`` the
    longer span centred on it, the reference time its own start; its matched depth from the file."""
    from types import SimpleNamespace

    from cmax.driver import Window
    from cmax.events import from_arrays
    from cmax.result_file import SolveResult, write_result
    from scripts.cli import _NeighbourRefiner

    k = 2
    res = SolveResult(np.array([0.0, 0.1]), np.array([0.1, 0.2]), np.zeros((k, 2, 3, 4), np.float32), np.ones(k),
                      np.full(k, 0.5), np.zeros(k), np.zeros(k, np.int64), np.full(k, 10), ("ok", "ok"), (3, 4),
                      np.array([0, 10]), np.array([10, 20]),
                      {"inverse_depth": np.stack([np.full((3, 4), 0.25), np.full((3, 4), 0.5)])}, {})
    path = write_result(tmp_path / "r.h5", res)
    t = np.linspace(0.0, 0.38, 40)
    source = SimpleNamespace(num_events=40, events=lambda e0, e1: from_arrays(
        np.zeros(e1 - e0), np.zeros(e1 - e0), t[e0:e1], np.ones(e1 - e0), (3, 4), time_unit="s"))
    seen = []

    def refine_window(ev, t0, t1, rho, omega, vel, reference_t0_s=None, depth_flow=None):
        seen.append((len(ev), t0, t1, float(rho.mean()), reference_t0_s, depth_flow))
        return "answer"

    solver = SimpleNamespace(refine_window=refine_window, refine_depth_sampling="pixel")
    windows = [Window(0.0, 0.1, 0, 10), (0.1, 0.2, 10, 20)]
    assert _NeighbourRefiner(solver, source, windows, path, 0)(1, np.zeros(3), np.ones(3)) == "answer"
    assert seen[-1][:5] == (10, 0.1, 0.2, 0.5, 0.1) and seen[-1][5] is None
    _NeighbourRefiner(solver, source, windows, path, 16)(1, np.zeros(3), np.ones(3))
    n, t0, t1, rho, ref, _ = seen[-1]
    # events 7..23 (16 centred on the window's middle, event 15), the span widened to hold them
    assert n == 16 and t0 == pytest.approx(t[7]) and t1 == pytest.approx(np.nextafter(t[22], np.inf))
    assert rho == 0.5 and ref == 0.1


def test_gyro_holds_the_imus_rotation(sim, tmp_path, capsys):
    """``--gyro``: each window's angular velocity is the file's gyroscope mean over it (the simulator's IMU is
    ideal, in the camera frame: its calibration has no T_cam_imu, which a note says), ``--gyro-bias`` is
    subtracted, and the setting is recorded; the rotation scored against the GT is then the IMU's."""
    import h5py

    from cmax.gyro import GyroRotation
    from cmax.mvsec import MvsecData

    with MvsecData(sim["data"]) as d:
        imu, ts = d.imu()
    gyro = GyroRotation(imu, ts)
    bias = np.array([0.01, -0.02, 0.005])
    for extra, offset in (((), np.zeros(3)), (("--gyro-bias", *bias), -bias)):
        pred = tmp_path / f"gyro{len(extra)}.h5"
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", pred, "--method", "stereo-egomotion", "--calib",
                         sim["calib_dir"], "--no-progress", "--frame-step", 6, "--gyro", *extra)
        assert rc == 0, err
        assert "T_cam_imu" not in err  # the simulator's camchain has one (the identity)
        res = read_result(pred, load_flow=False)
        ok = np.array(res.status) == "ok"
        assert ok.sum() >= len(res) - 1
        for k in np.flatnonzero(ok):
            np.testing.assert_allclose(res.extras["angular_velocity_rad_per_s"][k],
                                       gyro(res.t0_s[k], res.t1_s[k]) + offset, rtol=1e-9, atol=1e-12)
        src = res.attrs["rotation_source"]
        assert src["rotation_source"] == "gyro" and src["imu_camera"] == "left"
        assert res.attrs["method"] == "stereo_egomotion_gyro"  # its own row in the tables
        np.testing.assert_allclose(src["gyro_bias_rad_per_s"], -offset)
    # a camchain without T_cam_imu (the simulator's before 2026-12-15): the identity, with a note
    import dataclasses

    from eval.calibration import find_camchain, read_camchain

    stereo = read_camchain(find_camchain(sim["calib_dir"]))
    bare_left = dataclasses.replace(stereo.left, extras={k: v for k, v in stereo.left.extras.items()
                                                         if k != "T_cam_imu"})
    old_calib = write_camchain(tmp_path / "old_calib" / "camchain-old.yaml",
                               dataclasses.replace(stereo, left=bare_left))
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "old.h5", "--method", "egomotion", "--calib",
                     old_calib, "--no-progress", "--frame-step", 6, "--gyro")
    assert rc == 0 and "cam0 has no T_cam_imu; the IMU is taken to be in the camera's frame" in err, err
    np.testing.assert_array_equal(read_result(tmp_path / "old.h5", load_flow=False).attrs["rotation_source"][
        "imu_to_camera_rotation"], np.eye(3))
    # --gyro-bias auto, on a copy of the file whose gyro reads `true` rad/s too much: the windows solved without
    # the gyro first, the median difference taken off, the estimate recorded and applied
    true = np.array([0.2, -0.1, 0.15])
    biased = tmp_path / "biased_data.hdf5"
    biased.write_bytes(Path(sim["data"]).read_bytes())
    with h5py.File(biased, "a") as f:
        f["davis/left/imu"][:, 3:] = f["davis/left/imu"][:, 3:] + true
    pred = tmp_path / "auto.h5"
    rc, _, err = cli(capsys, "solve", biased, "--out", pred, "--method", "egomotion", "--calib", sim["calib_dir"],
                     "--no-progress", "--gyro", "--gyro-bias", "auto")
    assert rc == 0, err
    res = read_result(pred, load_flow=False)
    src = res.attrs["rotation_source"]
    est = np.array(src["gyro_bias_rad_per_s"])
    stderr = src["gyro_bias_estimate"].pop("standard_error_rad_per_s")
    assert src["gyro_bias_estimate"] == {"windows_used": len(res), "windows_solved": len(res)}  # 9 < 32: all
    assert 0 < stderr < 1 and f"standard error {stderr:.4f} rad/s" in err
    assert "--gyro-bias auto:" in err and f"from {len(res)} of {len(res)} windows solved without the gyro" in err
    assert "--gyro-bias auto with --method egomotion: the monocular solve's rotation is rough" in err
    # this sequence's windows move ~1 px, so each vision rate is rough: measured |est - true| 0.13 of |true| 0.27
    assert np.linalg.norm(est - true) < 0.6 * np.linalg.norm(true)
    with MvsecData(biased) as d:
        raw = GyroRotation(*d.imu())
    for k in np.flatnonzero(np.array(res.status) == "ok"):
        np.testing.assert_allclose(res.extras["angular_velocity_rad_per_s"][k], raw(res.t0_s[k], res.t1_s[k]) - est,
                                   rtol=1e-9, atol=1e-12)
    # with --min-window-events the rates are of longer spans, and the gyro is read over the same spans
    rc, _, err = cli(capsys, "solve", biased, "--out", tmp_path / "mwe.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro", "--gyro-bias", "auto", "--min-window-events",
                     3 * max(int(n) for n in res.num_events))
    assert rc == 0, err
    mwe_src = read_result(tmp_path / "mwe.h5", load_flow=False).attrs["rotation_source"]
    est_mwe = np.array(mwe_src["gyro_bias_rad_per_s"])
    assert np.linalg.norm(est_mwe - true) < 0.6 * np.linalg.norm(true) and not np.allclose(est_mwe, est)
    # --gyro-bias still T0 T1: a copy whose gyro stands still (reads only the bias) for its first 40 ms
    still = tmp_path / "still_data.hdf5"
    still.write_bytes(biased.read_bytes())
    with h5py.File(still, "a") as f:
        quiet = (f["davis/left/imu_ts"][:] - f["davis/left/imu_ts"][0]) <= 0.04
        imu = f["davis/left/imu"][:]
        imu[quiet, 3:] = true
        f["davis/left/imu"][:] = imu
    rc, _, err = cli(capsys, "solve", still, "--out", tmp_path / "still.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro", "--gyro-bias", "still", 0, 0.04)
    assert rc == 0, err
    still_src = read_result(tmp_path / "still.h5", load_flow=False).attrs["rotation_source"]
    np.testing.assert_allclose(still_src["gyro_bias_rad_per_s"], true, rtol=1e-12)
    assert still_src["gyro_bias_estimate"] == {"still_span_s": [0.0, 0.04], "samples": int(quiet.sum()),
                                               "sample_spread_rad_per_s": pytest.approx(0.0, abs=1e-12)}
    assert f"the mean of {int(quiet.sum())} gyro samples over 0-0.04 s (their spread 0.0000 rad/s" in err
    # over a span the camera moves in, the spread says so
    rc, _, err = cli(capsys, "solve", still, "--out", tmp_path / "moving.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro", "--gyro-bias", "still", 0.05, 0.2)
    assert rc == 0, err
    moving = read_result(tmp_path / "moving.h5", load_flow=False).attrs["rotation_source"]["gyro_bias_estimate"]
    assert moving["sample_spread_rad_per_s"] > 0.01
    rc, _, err = cli(capsys, "solve", biased, "--out", tmp_path / "none.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro", "--gyro-bias", "auto", "--set",
                     "min_events=100000000")
    assert rc == 2 and "--gyro-bias auto: no window has both a gyro rate and a vision rate" in err, err
    rc, _, err = cli(capsys, "evaluate", "--data", sim["data"], "--gt", sim["gt"], "--pred", tmp_path / "gyro0.h5",
                     "--dt", 1, "--out", tmp_path / "ev", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    # measured 2.7e-4 rad (the vision solve's: 0.0040, test_rotation_solve_and_evaluate): the GT's 20 Hz poses,
    # interpolated, are that far from the IMU's rotation (integrating the IMU exactly gives the same error)
    assert m["rotation"]["arre_rad"] < 1e-3
    # bad input, refused before any window: the flag's methods, the bias, an input without the IMU
    out = tmp_path / "x.h5"
    base = ["solve", sim["data"], "--out", out, "--calib", sim["calib_dir"], "--no-progress"]
    for extra, message in ((("--method", "rotation", "--gyro"), "--gyro applies to --method egomotion"),
                           (("--method", "egomotion", "--gyro-bias", 0, 0, 0), "--gyro-bias needs --gyro"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", "nan", 0, 0),
                            "--gyro-bias must be three finite rad/s values, auto or still T0 T1, got nan 0 0"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", 0.1),
                            "--gyro-bias must be three finite rad/s values, auto or still T0 T1, got 0.1"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", "automatic"),
                            "--gyro-bias must be three finite rad/s values, auto or still T0 T1"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", "still", 0.5, 0.2),
                            "--gyro-bias still takes T0 T1, seconds from the IMU's first sample with 0 <= T0 < T1, "
                            "got 0.5 0.2"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", "still"),
                            "--gyro-bias still takes T0 T1, seconds from the IMU's first sample with 0 <= T0 < T1, "
                            "got nothing"),
                           (("--method", "egomotion", "--gyro", "--gyro-bias", "still", 0, 1e-4),
                            "still span [0, 0.0001] s holds 1 gyro samples")):
        rc, _, err = cli(capsys, *base, *extra)
        assert rc == 2 and message in err, err
    bare = tmp_path / "noimu_data.hdf5"
    bare.write_bytes(Path(sim["data"]).read_bytes())
    with h5py.File(bare, "a") as f:
        del f["davis/left/imu"], f["davis/left/imu_ts"]
    rc, _, err = cli(capsys, "solve", bare, "--out", out, "--calib", sim["calib_dir"], "--no-progress", "--method",
                     "egomotion", "--gyro")
    assert rc == 2 and f"--gyro: {bare} has no davis/left/imu and imu_ts" in err, err
    with MvsecData(sim["data"]) as d:
        ev = d.events(0, d.num_events)
    npz = tmp_path / "ev.npz"
    np.savez(npz, t=np.round((ev.t - ev.t[0]) * 1e6).astype(np.int64), x=ev.x.astype(np.uint16),
             y=ev.y.astype(np.uint16), p=ev.p > 0, sensor_size=np.array(ev.sensor_size))
    rc, _, err = cli(capsys, "solve", npz, "--out", out, "--calib", sim["calib_dir"], "--no-progress", "--method",
                     "egomotion", "--gyro", "--window-ms", 30)
    assert rc == 2 and "--gyro needs an MVSEC file with the camera's IMU" in err, err
    assert not out.exists()


def test_gyro_imu_reads_another_cameras_imu(sim, tmp_path, capsys):
    """``--gyro-imu left`` with ``--camera right``: the left DAVIS's gyro (the simulator writes only that one),
    turned by the right camera's T_cam_imu (Kalibr's, relative to the one IMU it was calibrated with); without
    it the missing right IMU is named, with the hint."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from cmax.gyro import GyroRotation
    from cmax.mvsec import MvsecData
    from eval.calibration import find_camchain, read_camchain

    with MvsecData(sim["data"]) as d:
        imu, ts = d.imu()
    stereo = read_camchain(find_camchain(sim["calib_dir"]))
    T = np.asarray(stereo.right.extras["T_cam_imu"], np.float64)  # the simulator's: T_cn_cnm1 @ cam0's
    np.testing.assert_allclose(T, np.asarray(stereo.right.T_cn_cnm1) @ np.asarray(stereo.left.extras["T_cam_imu"]))
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.05, 0.02]).as_matrix()  # a turned IMU, so that R's use shows
    calib = write_camchain(tmp_path / "calib" / "camchain-turned.yaml", dataclasses.replace(
        stereo, right=dataclasses.replace(stereo.right, extras={**stereo.right.extras, "T_cam_imu": T.tolist()})))
    gyro = GyroRotation(imu, ts, rotation=T[:3, :3])
    pred = tmp_path / "right.h5"
    base = ["solve", sim["data"], "--out", pred, "--method", "egomotion", "--calib", calib,
            "--no-progress", "--frame-step", 6, "--camera", "right", "--gyro"]
    rc, _, err = cli(capsys, *base)
    assert rc == 2 and (f"--gyro: {sim['data']} has no davis/right/imu and imu_ts (davis/left/imu is there: "
                        "--gyro-imu left reads it") in err, err
    assert not pred.exists()
    rc, _, err = cli(capsys, *base, "--gyro-imu", "left")
    assert rc == 0, err
    res = read_result(pred, load_flow=False)
    ok = np.flatnonzero(np.array(res.status) == "ok")
    assert ok.size >= len(res) - 1
    for k in ok:
        np.testing.assert_allclose(res.extras["angular_velocity_rad_per_s"][k], gyro(res.t0_s[k], res.t1_s[k]),
                                   rtol=1e-9, atol=1e-12)
    assert res.attrs["rotation_source"]["imu_camera"] == "left"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "x.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro-imu", "left")
    assert rc == 2 and "--gyro-imu needs --gyro" in err, err


def test_gyro_rotation_turns_the_imu_into_the_rectified_camera(sim):
    """``_gyro_rotation`` with a camchain's ``T_cam_imu`` (IMU -> raw camera) and ``--rectify``: ``R_rect
    T_cam_imu`` in that order (two rotations that do not commute, unlike the simulator's ``R_rect R_rect^T``),
    the raw camera's ``T_cam_imu`` alone without ``--rectify``; Kalibr's ``timeshift_cam_imu`` as the clock's
    shift and ``--gyro-bias`` as the IMU-frame bias."""
    import argparse
    import dataclasses

    from scipy.spatial.transform import Rotation

    from cmax.mvsec import MvsecData
    from eval.calibration import find_camchain, read_camera
    from scripts.cli import _gyro_rotation

    r_rect = Rotation.from_rotvec([0.02, -0.05, 0.01]).as_matrix()
    r_cam_imu = Rotation.from_rotvec([0.4, 1.2, -0.3]).as_matrix()
    assert not np.allclose(r_rect @ r_cam_imu, r_cam_imu @ r_rect, atol=1e-3)
    T = np.eye(4)
    T[:3, :3] = r_cam_imu
    calib = read_camera(find_camchain(sim["calib_dir"]), "cam0")
    calib = dataclasses.replace(calib, rectification_matrix=r_rect,
                                extras={**calib.extras, "T_cam_imu": T.tolist(), "timeshift_cam_imu": 0.004})
    with MvsecData(sim["data"]) as source:
        for rectify, expected in ((True, r_rect @ r_cam_imu), (False, r_cam_imu)):
            args = argparse.Namespace(events=sim["data"], rectify=rectify, gyro_bias=[0.01, -0.02, 0.03],
                                      gyro_imu=None)
            gyro, estimate = _gyro_rotation(args, source, calib, "left")
            assert estimate == {}  # a bias given, none estimated
            np.testing.assert_allclose(gyro.rotation, expected, atol=1e-12)
            assert gyro.time_shift_s == 0.004
            np.testing.assert_allclose(gyro.bias, [0.01, -0.02, 0.03])


def test_warm_start_chains_give_the_same_file_on_any_number_of_jobs(sim, tmp_path, capsys):
    """``--warm-start L``: each window also solved from the previous one's answer (chains of L windows, the
    first of each cold: ``warm_start_won`` -1 there, 0 / 1 after); recorded in the solver's settings; the same
    file with --jobs 1 and 2."""
    files = {}
    for jobs in (1, 2):
        files[jobs] = tmp_path / f"warm{jobs}.h5"
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", files[jobs], "--method", "egomotion", "--calib",
                         sim["camchain"], "--no-progress", "--frame-step", 2, "--warm-start", 2, "--jobs", jobs)
        assert rc == 0, err
    a, b = read_result(files[1]), read_result(files[2])
    assert a.attrs["solver"]["warm_chain"] == 2 and len(a) >= 4
    np.testing.assert_array_equal(a.flow_px_per_s, b.flow_px_per_s)
    for name in a.extras:
        np.testing.assert_array_equal(a.extras[name], b.extras[name], err_msg=name)
    won = a.extras["warm_start_won"]
    ok = np.array(a.status) == "ok"
    assert np.all(won[0::2] == -1)
    assert np.all(np.isin(won[1::2][ok[0::2][: len(won[1::2])] & ok[1::2]], (0, 1)))  # after an ok window
    for argv, msg in ((["--method", "rotation", "--warm-start", 2], "--warm-start applies to --method egomotion"),
                      (["--method", "egomotion", "--warm-start", 1], "chains of L >= 2 windows")):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "bad.h5", "--calib", sim["camchain"],
                         "--no-progress", *argv)
        assert rc == 2 and msg in err, err


def test_gyro_errors_of_the_calibration_name_its_keys(sim):
    """A ``T_cam_imu`` that is no rotation or a ``timeshift_cam_imu`` that is no finite number is an error of
    the calibration naming the key (it named the MVSEC file, as if its IMU samples were wrong)."""
    import argparse
    import dataclasses

    from cmax.mvsec import MvsecData
    from eval.calibration import find_camchain, read_camera
    from scripts.cli import CliError, _gyro_rotation

    calib = read_camera(find_camchain(sim["calib_dir"]), "cam0")
    args = argparse.Namespace(events=sim["data"], rectify=False, gyro_bias=None, gyro_imu=None)
    cases = (({"T_cam_imu": (2 * np.eye(4)).tolist()},
              "--calib: cam0.T_cam_imu is no rotation: rotation: expected a (3, 3) rotation matrix"),
             ({"timeshift_cam_imu": "abc"}, "--calib: cam0.timeshift_cam_imu must be a finite number of seconds, "
                                            "got 'abc'"),
             ({"timeshift_cam_imu": [1, 2]}, "cam0.timeshift_cam_imu must be a finite number of seconds, got [1, 2]"),
             ({"timeshift_cam_imu": float("nan")}, "cam0.timeshift_cam_imu must be a finite number of seconds"))
    with MvsecData(sim["data"]) as source:
        for extras, message in cases:
            bad = dataclasses.replace(calib, extras={**calib.extras, **extras})
            with pytest.raises(CliError) as info:
                _gyro_rotation(args, source, bad, "left")
            assert message in str(info.value) and str(sim["data"]) not in str(info.value), info.value


def test_gyro_errors_of_the_imu_name_the_file_and_its_keys(sim, tmp_path, capsys):
    """IMU samples ``--gyro`` cannot use are an error naming the file and the IMU's keys, with plain numbers
    (the times were printed as ``np.float64(...)``), before any window is solved."""
    def duplicate(f):
        ts = f["davis/left/imu_ts"][:]
        ts[11] = ts[10]
        del f["davis/left/imu_ts"]
        f["davis/left/imu_ts"] = ts

    data = _copy_with(sim["data"], tmp_path / "dup_data.hdf5", duplicate)
    out = tmp_path / "r.h5"
    rc, _, err = cli(capsys, "solve", data, "--out", out, "--calib", sim["calib_dir"], "--no-progress", "--method",
                     "egomotion", "--gyro")
    assert rc == 2 and f"cmax: error: --gyro: {data}: davis/left/imu, imu_ts: ts: times must increase strictly " \
                       "(ts[10] = " in err and "np.float64" not in err, err
    assert not out.exists() and not (tmp_path / "r.h5.parts").exists()


def test_gyro_dropout_windows_are_flagged_not_bridged(sim, tmp_path, capsys):
    """An IMU dropout (the samples of 0.12 s missing mid-file): the windows that meet it were given the straight
    line between the samples either side as their rotation. They are flagged no_gyro now, the others keep the
    gyro's rate; --gyro-max-gap-ms sets the longest gap allowed (inf bridges it, as before) and is recorded."""
    from cmax.gyro import GyroRotation
    from cmax.mvsec import MvsecData

    with MvsecData(sim["data"]) as d:
        imu, ts = d.imu()
    mid = 0.5 * (ts[0] + ts[-1])
    keep = np.abs(ts - mid) > 0.06

    def dropout(f):
        for key, value in (("imu", imu[keep]), ("imu_ts", ts[keep])):
            del f[f"davis/left/{key}"]
            f[f"davis/left/{key}"] = value

    data = _copy_with(sim["data"], tmp_path / "dropout_data.hdf5", dropout)
    gap_lo, gap_hi = ts[~keep][0] - 1e-3, ts[~keep][-1] + 1e-3  # (the samples either side, 1 kHz)
    out = tmp_path / "r.h5"
    rc, _, err = cli(capsys, "solve", data, "--out", out, "--method", "egomotion", "--calib", sim["calib_dir"],
                     "--no-progress", "--frame-step", 6, "--gyro")
    assert rc == 0, err
    res = read_result(out, load_flow=False)
    meets = (res.t0_s < gap_hi) & (res.t1_s > gap_lo)
    assert meets.any() and not meets.all()
    assert all(st == "no_gyro" for st in np.array(res.status)[meets])
    assert "no_gyro" not in np.array(res.status)[~meets]
    gyro = GyroRotation(imu[keep], ts[keep])
    for k in np.flatnonzero(np.array(res.status) == "ok"):
        np.testing.assert_allclose(res.extras["angular_velocity_rad_per_s"][k], gyro(res.t0_s[k], res.t1_s[k]),
                                   rtol=1e-9, atol=1e-12)
    assert res.attrs["rotation_source"]["max_gap_s"] == 0.05
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "bridged.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 6, "--gyro", "--gyro-max-gap-ms", "200")
    bridged = read_result(tmp_path / "bridged.h5", load_flow=False)
    assert rc == 0 and "no_gyro" not in bridged.status and bridged.attrs["rotation_source"]["max_gap_s"] == 0.2
    for bad, message in ((("--gyro-max-gap-ms", "0"), "--gyro-max-gap-ms must be a positive number of milliseconds"),
                         (("--gyro-max-gap-ms", "nan"), "--gyro-max-gap-ms must be a positive number")):
        rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "x.h5", "--method", "egomotion", "--calib",
                         sim["calib_dir"], "--no-progress", "--gyro", *bad)
        assert rc == 2 and message in err, err
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "x.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--gyro-max-gap-ms", "10")
    assert rc == 2 and "--gyro-max-gap-ms needs --gyro" in err
    # a gap over every window: the run's error says so
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "tight.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 6, "--gyro", "--gyro-max-gap-ms", "1e-3")
    assert rc == 1 and "their longest gap between two samples is" in err and "over --gyro-max-gap-ms 0.001" in err, err


def test_gyro_that_covers_no_window_fails_the_run(sim, tmp_path, capsys):
    """An IMU on another clock (its samples 1000 s after the events): every window is flagged no_gyro, and the
    run says so and exits 1, as a run whose every window failed does (it exited 0, as if it had worked); the
    flagged windows are kept in the result file."""
    def shift(f):
        f["davis/left/imu_ts"][:] = f["davis/left/imu_ts"][:] + 1000.0

    data = _copy_with(sim["data"], tmp_path / "late_data.hdf5", shift)
    out = tmp_path / "r.h5"
    rc, stdout, err = cli(capsys, "solve", data, "--out", out, "--method", "egomotion", "--calib", sim["calib_dir"],
                          "--no-progress", "--frame-step", 6, "--gyro")
    res = read_result(out, load_flow=False)
    assert rc == 1 and set(res.status) == {"no_gyro"}, err
    assert f"flagged {len(res)} (no_gyro: {len(res)})" in stdout
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"cmax: error: --gyro: the IMU's samples cover none of the windows ({len(res)} of "
                           f"{len(res)} flagged no_gyro"), err
    assert (f"flagged no_gyro): the samples span 2000.000000 to 2000.300000 s, the windows {res.t0_s.min():.6f} to "
            f"{res.t1_s.max():.6f} s (an IMU on another clock") in line and f"the flagged windows are in {out}" in line
    # windows flagged for their events (before the gyro is asked) do not count as covered
    rc, _, err = cli(capsys, "solve", data, "--out", tmp_path / "few.h5", "--method", "egomotion", "--calib",
                     sim["calib_dir"], "--no-progress", "--frame-step", 6, "--gyro", "--set", "min_events=100000000")
    assert rc == 0 and "cover none" not in err, err  # no window asked the gyro: nothing said of it
    # --gyro-bias auto: said before its windows are solved without the gyro, not "no window has both a gyro rate
    # and a vision rate ... (of the N windows solved without the gyro, N were ok)", which named no clock
    out = tmp_path / "auto.h5"
    rc, _, err = cli(capsys, "solve", data, "--out", out, "--method", "egomotion", "--calib", sim["calib_dir"],
                     "--no-progress", "--frame-step", 6, "--gyro", "--gyro-bias", "auto")
    line = err.strip().splitlines()[-1]
    assert rc == 2 and line == (f"cmax: error: --gyro-bias auto: the IMU's samples cover none of the {len(res)} "
                                f"windows it would solve without the gyro: the samples span 2000.000000 to "
                                f"2000.300000 s, the windows {res.t0_s.min():.6f} to {res.t1_s.max():.6f} s (an IMU "
                                "on another clock, or times in other units?)"), err
    assert not out.exists() and not (tmp_path / "auto.h5.parts").exists()


def test_the_spans_of_an_imu_that_covers_no_window_are_told_apart_at_ros_times():
    """MVSEC's times are ROS times of about 1.5e9 s: the message of an IMU that covers none of the windows
    printed both spans with six significant digits, all four ends as 1.50612e+09 (the IMU 100 s before the
    windows read as the same span); now to the microsecond, as cmax info prints a file's times."""
    from cmax.gyro import GyroRotation
    from scripts.cli import _spans_text

    t = 1506117900.0
    gyro = GyroRotation(np.zeros((100, 3)), t + np.arange(100) / 1000.0, time_shift_s=0.25)
    text = _spans_text(gyro, [t + 100.5, t + 100.6], [t + 100.55, t + 100.65])
    assert text.startswith("the samples span 1506117899.750000 to 1506117899.849000 s with timeshift_cam_imu "
                           "0.25 s, the windows 1506118000.500000 to 1506118000.650000 s (an IMU on another "
                           "clock"), text


def test_the_event_camera_datasets_layout_events_txt_and_calib_txt(sim, tmp_path, capsys):
    """The Event Camera Dataset's files (events.txt, lines 't x y p' in seconds; calib.txt, one line 'fx fy cx cy
    k1 k2 p1 p2 k3') solve as the same events in an .npz with the simulator's own calibration: the same angular
    velocities bit for bit (the ideal pinhole as radtan with zero coefficients, completed as R = identity, P = [K |
    0]); with --rectify (maps computed from the calibration, which move no pixel here) to 1e-6 rad/s. A calib.txt
    is one camera: the stereo method refuses it. cmax baseline takes it too."""
    from cmax.mvsec import MvsecData
    from eval.calibration import read_camera

    with MvsecData(sim["data"]) as data:
        ev = data.events(0, data.num_events)
    h, w = ev.sensor_size
    txt = tmp_path / "ecd" / "events.txt"
    txt.parent.mkdir()
    rows = zip(ev.t.tolist(), ev.x.tolist(), ev.y.tolist(), ev.p.tolist(), strict=True)
    txt.write_text("".join(f"{t!r} {int(x)} {int(y)} {int(p > 0)}\n" for t, x, y, p in rows))
    npz = tmp_path / "same.npz"
    np.savez(npz, t=ev.t, x=ev.x, y=ev.y, p=ev.p, sensor_size=np.array([h, w]))
    fx, fy, cx, cy = read_camera(sim["camchain"]).intrinsics
    calib = tmp_path / "ecd" / "calib.txt"
    calib.write_text(f"{fx!r} {fy!r} {cx!r} {cy!r} 0 0 0 0 0\n")
    runs = {}
    for name, events, cal, extra in (("sim", npz, sim["calib_dir"], []), ("ecd", txt, calib, []),
                                     ("ecd_rectified", txt, calib.parent, ["--rectify"])):  # (the folder too)
        out = tmp_path / f"{name}.h5"
        rc, _, err = cli(capsys, "solve", events, "--out", out, "--method", "rotation", "--calib", cal, "--window-ms",
                         50, "--sensor-size", h, w, "--no-progress", *extra)
        assert rc == 0, err
        assert ("calib.txt has no rectification_matrix / projection_matrix" in err) == name.startswith("ecd"), err
        runs[name] = read_result(out, load_flow=False)
    assert runs["sim"].status.count("ok") >= 4 and runs["ecd"].status == runs["sim"].status
    assert runs["ecd"].attrs["input_format"] == "txt"
    np.testing.assert_array_equal(runs["ecd"].extras["angular_velocity_rad_per_s"],
                                  runs["sim"].extras["angular_velocity_rad_per_s"])
    ok = np.array(runs["sim"].status) == "ok"
    np.testing.assert_allclose(runs["ecd_rectified"].extras["angular_velocity_rad_per_s"][ok],
                               runs["sim"].extras["angular_velocity_rad_per_s"][ok], rtol=0, atol=1e-6)
    rc, _, err = cli(capsys, "solve", txt, "--out", tmp_path / "st.h5", "--method", "stereo-egomotion", "--calib",
                     calib, "--sensor-size", h, w, "--no-progress")
    assert rc == 2 and "a calib.txt calibrates one camera; --method stereo-egomotion needs a stereo camchain" in err
    _same_baseline(capsys, sim, tmp_path, tmp_path / "ecd.h5", calib)
    for text, message in (("1 2 3", "got 3"), ("a b c d", "numbers only")):
        calib.write_text(text)
        rc, _, err = cli(capsys, "solve", txt, "--out", tmp_path / "bad.h5", "--method", "rotation", "--calib", calib,
                         "--sensor-size", h, w, "--no-progress")
        assert rc == 2 and str(calib) in err and message in err, err


def _tum(path, ts, poses):
    """Poses as a TUM-format text file 't tx ty tz qx qy qz qw' (scipy's quaternion, scalar last)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    path.write_text("# t tx ty tz qx qy qz qw\n" + "".join(
        " ".join(repr(float(v)) for v in (t, *T[:3, 3], *qk)) + "\n" for t, T, qk in zip(ts, poses, q, strict=True)))
    return path


def test_evaluate_poses_scores_as_evaluate_does_on_the_same_poses(sim, tmp_path, capsys):
    """``cmax evaluate-poses`` against the GT poses written as a TUM file gives ``cmax evaluate``'s ARRE, window by
    window (to 1e-9 rad: the text round-trips the poses); errors name the file and line."""
    from eval.mvsec_gt import MvsecGT

    pred = tmp_path / "rot.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", pred, "--method", "rotation", "--calib", sim["calib_dir"],
                     "--no-progress", "--frame-step", 3)
    assert rc == 0, err
    rc, _, err = cli(capsys, "evaluate", "--data", sim["data"], "--gt", sim["gt"], "--pred", pred, "--dt", 1,
                     "--out", tmp_path / "ev", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    with MvsecGT(sim["gt"]) as gt:
        tum = _tum(tmp_path / "groundtruth.txt", gt.pose_ts, gt.poses())
    out = tmp_path / "scores.json"
    rc, stdout, err = cli(capsys, "evaluate-poses", "--pred", pred, "--poses", tum, "--out", out)
    assert rc == 0, err
    scores = json.loads(out.read_text())
    n = m["rotation"]["n_windows"]
    assert n >= 3 and scores["rotation"]["n_windows"] == n
    assert scores["rotation"]["arre_rad"] == pytest.approx(m["rotation"]["arre_rad"], rel=0, abs=1e-9)
    mine = {int(k): v["arre_rad"] for k, v in scores["per_window"].items()}
    theirs = {w["k"]: w["arre_rad"] for w in m["windows"] if "arre_rad" in w}
    assert mine.keys() == theirs.keys() and all(abs(mine[k] - theirs[k]) < 1e-9 for k in mine)
    assert f"{n} of " in stdout and "rotation: ARRE" in stdout
    rc, _, err = cli(capsys, "evaluate-poses", "--pred", pred, "--poses", tum, "--out", out)
    assert rc == 2 and "exists; pass --overwrite" in err
    # bad files
    lines = tum.read_text().splitlines()
    for text, message in (("\n".join(lines[:1] + [lines[1] + " 7"]),
                           "line 2: expected one pose 't tx ty tz qx qy qz qw' (8 values), got 9"),
                          ("\n".join([lines[0], lines[2], lines[1]]), "line 3: time"),
                          ("1 0 0 0 0 0 0 2\n2 0 0 0 0 0 0 1\n", "line 1: the quaternion (qx qy qz qw) has norm 2"),
                          ("1 0 0 0 0 0 0 1\n", "1 pose(s)")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text + "\n")
        rc, _, err = cli(capsys, "evaluate-poses", "--pred", pred, "--poses", bad)
        assert rc == 2 and str(bad) in err and message in err, err
    late = _tum(tmp_path / "late.txt", np.array([1e6, 1e6 + 1.0]), np.tile(np.eye(4), (2, 1, 1)))
    rc, _, err = cli(capsys, "evaluate-poses", "--pred", pred, "--poses", late)
    assert rc == 2 and "lies inside: the two are on different clocks" in err, err


def test_gyro_from_an_imu_text_file(sim, tmp_path, capsys):
    """``--imu IMU.txt`` (lines 't ax ay az gx gy gz', the Event Camera Dataset's imu.txt) gives the solve the gyro
    of the MVSEC file's davis/left/imu bit for bit when it holds the same samples, and gives one to an input that
    has none (an events.txt); its file is recorded; bad files and misuse are one-line errors."""
    from cmax.mvsec import MvsecData

    with MvsecData(sim["data"]) as d:
        imu, ts = d.imu()
        ev = d.events(0, d.num_events)
    txt_imu = tmp_path / "imu.txt"
    txt_imu.write_text("".join(" ".join(repr(float(v)) for v in (t, *row)) + "\n" for t, row in zip(ts, imu,
                                                                                                      strict=True)))
    runs = {}
    for name, extra in (("mvsec", []), ("file", ["--imu", txt_imu])):
        out = tmp_path / f"{name}.h5"
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--calib", sim["calib_dir"], "--no-progress",
                         "--method", "egomotion", "--gyro", "--frame-step", 8, *extra)
        assert rc == 0, err
        runs[name] = read_result(out, load_flow=False)
    assert "ok" in runs["mvsec"].status and runs["file"].status == runs["mvsec"].status
    np.testing.assert_array_equal(runs["file"].extras["angular_velocity_rad_per_s"],
                                  runs["mvsec"].extras["angular_velocity_rad_per_s"])
    np.testing.assert_array_equal(runs["file"].extras["linear_velocity"], runs["mvsec"].extras["linear_velocity"])
    assert runs["file"].attrs["rotation_source"]["imu_file"] == str(txt_imu.resolve())
    assert runs["mvsec"].attrs["rotation_source"]["imu_camera"] == "left"
    # an input without an IMU of its own
    events = tmp_path / "events.txt"
    rows = zip(ev.t.tolist(), ev.x.tolist(), ev.y.tolist(), ev.p.tolist(), strict=True)
    events.write_text("".join(f"{t!r} {int(x)} {int(y)} {int(p > 0)}\n" for t, x, y, p in rows))
    rc, _, err = cli(capsys, "solve", events, "--out", tmp_path / "txt.h5", "--calib", sim["calib_dir"],
                     "--sensor-size", *ev.sensor_size, "--no-progress", "--method", "egomotion", "--gyro", "--imu",
                     txt_imu, "--window-ms", 60)
    assert rc == 0, err
    r = read_result(tmp_path / "txt.h5", load_flow=False)
    ok = np.array(r.status) == "ok"
    w = r.extras["angular_velocity_rad_per_s"]
    assert ok.sum() >= 3 and np.all(np.isfinite(w[ok])) and np.abs(w[ok]).max() > 0, r.status
    for extra, message in ((["--imu", txt_imu], "--imu needs --gyro"),
                           (["--gyro", "--imu", txt_imu, "--gyro-imu", "left"], "give one")):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "x.h5", "--calib", sim["calib_dir"],
                         "--no-progress", "--method", "egomotion", *extra)
        assert rc == 2 and message in err, err
    bad = tmp_path / "bad_imu.txt"
    bad.write_text("1 2 3\n")
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", tmp_path / "x.h5", "--calib", sim["calib_dir"],
                     "--no-progress", "--method", "egomotion", "--gyro", "--imu", bad)
    assert rc == 2 and f"--imu: {bad}: line 1: expected one IMU sample 't ax ay az gx gy gz' (7 values), got 3" in err


def test_a_flow_start_patch_larger_than_the_sensor_is_refused(sim, tmp_path, capsys):
    """--set init_patch_size=1000 on the 130 x 173 sensor was taken: one patch, fewer than the rigid fit's six, so
    every window fell back to the sweep without a word (as --set patch_size=1000 of --method patch is refused).
    With the sweep start it is not read, and the sensor's own size is fine."""
    out = tmp_path / "r.h5"
    rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib", sim["camchain"],
                     "--no-progress", "--set", "init_patch_size=1000")
    assert rc == 2 and err.strip() == ("cmax: error: --set 'init_patch_size=1000' is larger than the 130 x 173 sensor "
                                       "(the flow start's patches: with one patch every window would fall back to "
                                       "the sweep; --rigid-init sweep starts there)"), err
    assert not out.exists()
    for extra in (["--rigid-init", "sweep", "--set", "init_patch_size=1000"], ["--set", "init_patch_size=173"]):
        rc, _, err = cli(capsys, "solve", sim["data"], "--out", out, "--method", "egomotion", "--calib",
                         sim["camchain"], "--no-progress", "--frame-step", 8, "--overwrite", *extra)
        assert rc == 0, err


def test_a_resume_after_the_calibration_was_edited_in_place_is_refused(sim, tmp_path, capsys):
    """The result recorded its calibration by path only (calibration_file): a --resume after the camchain YAML
    was edited in place found the run finished (or went on from its parts) with the windows of the old camera
    beside those of the new one, without a word. The files' contents are recorded (calibration_files, as cmax
    train compares its calib), so the resume is refused naming them; an unedited one resumes as before."""
    import shutil

    calib = tmp_path / "calib"
    shutil.copytree(sim["calib_dir"], calib)
    out = tmp_path / "rot.h5"
    argv = ("solve", sim["data"], "--out", out, "--method", "rotation", "--calib", calib, "--no-progress",
            "--frame-step", 4)
    rc, _, err = cli(capsys, *argv)
    assert rc == 0, err
    files = read_result(out, load_flow=False).attrs["calibration_files"]
    assert [name for name, _ in files][0] == Path(sim["camchain"]).name and all(len(h) == 64 for _, h in files)
    before = out.read_bytes()
    rc, _, err = cli(capsys, *argv, "--resume")
    assert rc == 0, err
    assert out.read_bytes() == before
    yaml = calib / Path(sim["camchain"]).name
    text = yaml.read_text()
    fx = re.search(r"intrinsics: \[([0-9.]+),", text).group(1)
    yaml.write_text(text.replace(fx, repr(float(fx) * 1.05)))
    rc, _, err = cli(capsys, *argv, "--resume")
    assert rc != 0
    assert "made with other windows or settings" in err and "calibration_files" in err
    assert out.read_bytes() == before
