"""learned.stereo_dataset and the stereo calibration: synchronised left / right samples with one crop,
and clear errors (naming the file and the key) for a missing right camera, unsynchronised or truncated
right events, and a calibration without baseline."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from cmax.camera import PinholeCamera
from cmax.mvsec import MvsecData, MvsecFormatError, write_mvsec_data
from eval.calibration import CalibrationError, read_camchain, write_camchain
from learned.stereo_dataset import (
    StereoEventWindowDataset,
    TeacherOnRectifiedGrid,
    check_stereo_file,
    collate_stereo_windows,
)
from learned.train_egodepth import load_stereo_cameras
from tests.learned._egodepth_data import CROP, depth_teacher_file, small_stereo_sequence


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    paths = small_stereo_sequence(tmp_path_factory.mktemp("sim"))
    left, right, _ = load_stereo_cameras(paths["calib_dir"])
    return paths, left, right


def _dataset(seq, **kw):
    paths, left, right = seq
    files = kw.pop("files", paths["data"])
    args = {"num_events": 800, "crop": CROP, "num_bins": 5, "seed": 4} | kw
    return StereoEventWindowDataset(files, left, right, **args)


def test_samples_are_time_synchronised_with_one_crop(seq):
    paths, left, right = seq
    ds = _dataset(seq, random_crop=True, random_start=True)
    s = ds[2]
    t0, t1 = s["left"]["t0_s"], s["left"]["t1_s"]
    assert (s["right"]["t0_s"], s["right"]["t1_s"]) == (t0, t1)
    assert torch.equal(s["left"]["crop_origin"], s["right"]["crop_origin"])
    x0, y0 = s["left"]["crop_origin"].tolist()
    # the right sample is exactly the file's right events in [t0, t1] inside the crop
    with MvsecData(paths["data"], "right") as r:
        ev = r.events_between_times(t0, np.nextafter(t1, np.inf))
    keep = (ev.x - x0 >= 0) & (ev.x - x0 <= CROP[1] - 1) & (ev.y - y0 >= 0) & (ev.y - y0 <= CROP[0] - 1)
    np.testing.assert_array_equal(s["right"]["x"].numpy(), (ev.x[keep] - x0).astype(np.float32))
    np.testing.assert_allclose(s["right"]["tau"].numpy(), (ev.t[keep] - t0) / (t1 - t0), rtol=1e-6, atol=1e-7)
    assert s["right"]["x"].shape[0] > 100 and 0 <= s["right"]["tau"].min() and s["right"]["tau"].max() <= 1
    assert s["right"]["volume"].shape == s["left"]["volume"].shape == (5, *CROP)
    np.testing.assert_allclose(s["intrinsics_left"].numpy(), [left.fx, left.fy, left.cx - x0, left.cy - y0])
    assert s["baseline_m"] == pytest.approx(0.0999)
    # seeded: the same sample again, another seed moves the crop
    again = _dataset(seq, random_crop=True, random_start=True)[2]
    assert torch.equal(again["right"]["x"], s["right"]["x"])
    other = [_dataset(seq, random_crop=True, seed=k)[2]["left"]["crop_origin"].tolist() for k in range(5, 9)]
    assert any(o != [x0, y0] for o in other)
    b = collate_stereo_windows([ds[0], ds[1]])
    assert b["left"]["volume"].shape == (2, 5, *CROP) and b["intrinsics_right"].shape == (2, 4)
    assert b["right"]["offsets"].tolist()[-1] == b["right"]["x"].shape[0]


def _copy_events(src, dst, left_fn=None, right_fn=None, right=True, right_frames=False):
    cams = {}
    with MvsecData(src, "left") as a:
        ev = a.events_array(0, a.num_events)
        cams["left"] = {"events": left_fn(ev) if left_fn else ev, "sensor_size": a.sensor_size}
    if right:
        with MvsecData(src, "right") as b:
            ev = b.events_array(0, b.num_events)
            cams["right"] = {"events": right_fn(ev) if right_fn else ev, "sensor_size": b.sensor_size}
    write_mvsec_data(dst, cams)
    return dst


def test_missing_right_camera_or_events(seq, tmp_path):
    paths, _, _ = seq
    only_left = _copy_events(paths["data"], tmp_path / "left_only_data.hdf5", right=False)
    with pytest.raises(MvsecFormatError, match=r"left_only_data.hdf5: camera 'right' absent .*davis/right"):
        _dataset(seq, files=only_left)
    empty = _copy_events(paths["data"], tmp_path / "empty_right_data.hdf5", right_fn=lambda e: e[:0])
    with pytest.raises(MvsecFormatError, match=r"empty_right_data.hdf5: davis/right/events: no events"):
        _dataset(seq, files=empty)
    # like outdoor_day: right events without right frames are fine
    no_frames = _copy_events(paths["data"], tmp_path / "no_frames_data.hdf5")
    assert len(_dataset(seq, files=no_frames)) > 0
    # ... also without the size attribute write_mvsec_data leaves there: the right camera takes the left's
    # size (this sequence's 65 x 86), not the DAVIS 346 default
    import h5py

    with h5py.File(no_frames, "r+") as f:
        del f["davis/right"].attrs["sensor_size"]
    with MvsecData(no_frames, "right") as r:
        assert r.sensor_size == (260, 346)  # the reader's default when nothing says otherwise
    assert check_stereo_file(no_frames)[0] == _dataset(seq).left.sensor_sizes[0] != (260, 346)
    ds = _dataset(seq, files=no_frames)
    assert ds._reader("right", 0).sensor_size == ds.left.sensor_sizes[0]
    assert ds[0]["right"]["x"].shape[0] > 0


def test_unsynchronised_or_truncated_right_events(seq, tmp_path):
    paths, _, _ = seq

    def shifted(e):
        e = e.copy()
        e[:, 2] += 1.0
        return e

    late = _copy_events(paths["data"], tmp_path / "late_data.hdf5", right_fn=shifted)
    with pytest.raises(MvsecFormatError, match=r"late_data.hdf5: davis/right/events: span .* not time-synchronised"):
        _dataset(seq, files=late)
    short = _copy_events(paths["data"], tmp_path / "short_data.hdf5", right_fn=lambda e: e[: len(e) // 2])
    with pytest.raises(MvsecFormatError, match=r"short_data.hdf5: davis/right/events: span .*0\.1\d\d s\)"):
        check_stereo_file(short)
    # a gap in the right stream, its ends kept (so the spans agree): named with its times

    def gap(e):
        t = e[:, 2]
        a, b = np.quantile(t, [0.3, 0.8])
        return e[(t < a) | (t > b)]

    holed = _copy_events(paths["data"], tmp_path / "holed_data.hdf5", right_fn=gap)
    with pytest.warns(UserWarning, match=r"holed_data.hdf5: davis/right/events: 0 events in "
                                         r"\[[\d.]+, [\d.]+\] s, where .* has \d+ .*a gap in the right"):
        assert len(_dataset(seq, files=holed)) > 0  # a warning: the file still trains
    # a gap of 1.25 bins that fills none of the four bins laid end to end (right events left in 60 % and
    # 15 % of the two it straddles) is found by the sliding bins, and named with the times of the gap

    def straddling(e):
        t = e[:, 2]
        w = (t[-1] - t[0]) / 4
        a, b = t[0] + 0.6 * w, t[0] + 1.85 * w
        return e[(t < a) | (t > b)]

    straddled = _copy_events(paths["data"], tmp_path / "straddled_data.hdf5", right_fn=straddling)
    with pytest.warns(UserWarning, match=r"straddled_data.hdf5: davis/right/events: 0 events in .*a gap in the "):
        assert len(_dataset(seq, files=straddled)) > 0
    # left and right from separate files: the right file named in the error
    right_file = _copy_events(paths["data"], tmp_path / "r_data.hdf5", right_fn=shifted)
    with pytest.raises(MvsecFormatError, match=r"r_data.hdf5: davis/right/events"):
        _dataset(seq, right_files=[right_file])
    ok = _dataset(seq, right_files=[paths["data"]])
    assert len(ok) == len(_dataset(seq))


def test_right_events_wrong_at_a_checked_row_are_named_as_the_file_is_opened(seq, tmp_path):
    """The right camera's events were checked only as each window was read; its evenly spaced rows (the last
    among them) are checked as the file is opened, as the left camera's."""
    import shutil

    import h5py

    paths, _, _ = seq
    bad = tmp_path / "bad_data.hdf5"
    shutil.copyfile(paths["data"], bad)
    with h5py.File(bad, "r+") as f:
        ev = f["davis/right/events"]
        last = ev.shape[0] - 1
        values = ev[last]
        values[1] = 1e6  # a y far outside the sensor
        ev[last] = values
    with pytest.raises(MvsecFormatError, match=rf"bad_data.hdf5: davis/right/events: rows \[{last}, {last + 1}\): "
                                               r"coordinates outside the sensor"):
        _dataset(seq, files=bad)


def test_calibration_without_baseline(seq, tmp_path):
    paths, _, _ = seq
    st = read_camchain(paths["camchain"])
    p = st.right.projection_matrix.copy()
    p[0, 3] = 0.0
    flat = write_camchain(tmp_path / "camchain-flat.yaml",
                          dataclasses.replace(st, right=dataclasses.replace(st.right, projection_matrix=p)))
    with pytest.raises(CalibrationError, match=r"camchain-flat.yaml: cam1/projection_matrix: P\[0\]\[3\] = 0.0"):
        load_stereo_cameras(flat)
    bare = write_camchain(tmp_path / "camchain-bare.yaml", dataclasses.replace(
        st, right=dataclasses.replace(st.right, projection_matrix=None, rectification_matrix=None)))
    with pytest.raises(CalibrationError, match=r"camchain-bare.yaml: cam1/projection_matrix: missing key"):
        load_stereo_cameras(bare)
    with pytest.raises(ValueError, match="no such calibration"):
        load_stereo_cameras(tmp_path / "nowhere")
    left, right, _ = load_stereo_cameras(paths["camchain"])
    with pytest.raises(ValueError, match="baseline_m must be > 0"):
        StereoEventWindowDataset(paths["data"], left, left, num_events=800, crop=CROP)
    wrong = PinholeCamera(left.fx, left.fy, left.cx, left.cy, (260, 346))
    name = Path(paths["data"]).name
    with pytest.raises(ValueError, match=rf"StereoEventWindowDataset: .*{name}: .*wrong calibration"):
        StereoEventWindowDataset(paths["data"], wrong, right, num_events=800, crop=CROP)


def test_rectification_maps_are_applied(seq):
    """The simulator's maps are the identity: rectifying gives the same samples; a shifted map moves both
    cameras' events."""
    from functools import partial

    from eval.calibration import read_rectification_maps, rectify_events
    from learned.train_egodepth import _rectifiers

    paths, _, _ = seq
    plain = _dataset(seq)[1]
    same = _dataset(seq, rectify=_rectifiers(paths["camchain"]))[1]
    for cam in ("left", "right"):
        assert torch.equal(plain[cam]["x"], same[cam]["x"]) and torch.equal(plain[cam]["volume"], same[cam]["volume"])
    maps = read_rectification_maps(paths["calib_dir"], paths["data"].name[: -len("_data.hdf5")])
    shift = {"left": partial(rectify_events, map_x=maps.left_x + 0.25, map_y=maps.left_y),
             "right": partial(rectify_events, map_x=maps.right_x + 0.25, map_y=maps.right_y)}
    moved = _dataset(seq, rectify=shift)[1]
    for cam in ("left", "right"):
        assert np.isclose(np.median(moved[cam]["x"].numpy() % 1.0), 0.25)


def test_depth_teacher_follows_the_crop_and_skips_flagged_windows(seq, tmp_path):
    paths, left, right = seq
    teacher, solved, rho = depth_teacher_file(paths, tmp_path, 800)
    with pytest.raises(ValueError, match=r"no metric 'inverse_depth' \(1/m\) .*monocular relative_inverse_depth"):
        _dataset(seq, teacher_files=[solved])
    ds = _dataset(seq, random_crop=True, random_start=True, teacher_files=[teacher])
    for i in range(len(ds)):
        s = ds[i]
        x0, y0 = s["left"]["crop_origin"].tolist()
        want = left.fx * right.baseline_m * rho[i, y0:y0 + CROP[0], x0:x0 + CROP[1]]
        got = s["teacher_disparity"].numpy()
        assert got.shape == (1, *CROP)
        if i == 1:  # flagged by the solver: no teacher
            assert np.isnan(got).all()
        else:
            np.testing.assert_allclose(got[0], want, rtol=1e-6)  # NaN where the file has NaN
    b = collate_stereo_windows([ds[0], ds[2]])
    assert b["teacher_disparity"].shape == (2, 1, *CROP)
    assert "teacher_disparity" not in collate_stereo_windows([_dataset(seq)[0]])
    with pytest.raises(ValueError, match="2 teacher files for 1 data files"):
        _dataset(seq, teacher_files=[teacher, teacher])
    with pytest.raises(ValueError, match="num_events=900"):
        _dataset(seq, num_events=900, teacher_files=[teacher])


def test_teacher_on_rectified_grid_is_the_rectified_cameras_inverse_depth_of_a_plane():
    """A result file's inverse depth is on the raw grid, as the raw camera's z; rectified events need it on
    the rectified grid, as the rectified camera's z (the dataset cropped the raw one at the rectified crop's
    origin). A plane n . X = d seen through MVSEC's fisheye and a rectifying turn: each camera's inverse depth
    in closed form (raw pixel p: n . (undistort(p), 1) / d; rectified pixel q: n . (R^T K_rect^-1 q) / d)."""
    from eval.calibration import MVSEC_INDOOR_FLYING_LEFT, CameraCalibration, undistort_equidistant

    h, w = 90, 120
    turn = np.deg2rad(2.0)
    rot = np.array([[np.cos(turn), 0.0, np.sin(turn)], [0.0, 1.0, 0.0], [-np.sin(turn), 0.0, np.cos(turn)]])
    k_rect = np.array([[35.0, 0.0, 58.0], [0.0, 35.0, 46.0], [0.0, 0.0, 1.0]])  # (wider: corners off the raw image)
    cal = CameraCalibration((62.0, 62.0, 60.0, 44.0), "equidistant", MVSEC_INDOOR_FLYING_LEFT.distortion_coeffs,
                            (w, h), rot, np.hstack([k_rect, np.zeros((3, 1))]))
    n, d = np.array([0.2, -0.1, 1.0]), 3.0
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xn, yn = undistort_equidistant((xs - 60.0) / 62.0, (ys - 44.0) / 62.0, cal.distortion_coeffs)
    rho_raw = (n[0] * xn + n[1] * yn + n[2]) / d
    ray = np.einsum("ij,jhw->ihw", rot.T @ np.linalg.inv(k_rect), np.stack([xs, ys, np.ones_like(xs)]))
    want = np.einsum("i,ihw->hw", n, ray) / d
    got = TeacherOnRectifiedGrid(cal)(rho_raw)
    inside = np.isfinite(got)
    assert got.dtype == np.float32 and 0.6 < inside.mean() < 1.0  # (the corners see beyond the raw image)
    np.testing.assert_allclose(got[inside], want[inside], rtol=2e-3)
    assert np.nanmax(np.abs(rho_raw / want - 1.0)) > 0.02  # the raw grid as it was: off by more than that
    with pytest.raises(ValueError, match=r"shape \(90, 121\) for a calibration of \(90, 120\)"):
        TeacherOnRectifiedGrid(cal)(np.zeros((90, 121)))


def test_rectified_events_take_the_teacher_through_teacher_grid(seq, tmp_path):
    from functools import partial

    from eval.calibration import calibration_maps, rectify_events

    paths, left, right = seq
    teacher, _, rho = depth_teacher_file(paths, tmp_path, 800)
    maps = calibration_maps(paths["camchain"], need_right=True)
    rect = {"left": partial(rectify_events, map_x=maps.left_x, map_y=maps.left_y),
            "right": partial(rectify_events, map_x=maps.right_x, map_y=maps.right_y)}
    with pytest.raises(ValueError, match=r"teacher_files with rectify need teacher_grid: a result file's "
                                         r"inverse_depth is on the raw pixel grid"):
        _dataset(seq, teacher_files=[teacher], rectify=rect)
    ds = _dataset(seq, random_crop=True, teacher_files=[teacher], rectify=rect,
                  teacher_grid=lambda r: np.roll(r, 3, axis=1))  # (a grid change the crop must come after)
    s = ds[2]
    x0, y0 = s["left"]["crop_origin"].tolist()
    want = left.fx * right.baseline_m * np.roll(rho[2], 3, axis=1)[y0:y0 + CROP[0], x0:x0 + CROP[1]]
    np.testing.assert_allclose(s["teacher_disparity"].numpy()[0], want, rtol=1e-6)


def test_pose_teacher_is_the_solvers_motion_over_the_sample_span(seq, tmp_path):
    from cmax.result_file import read_result
    from cmax.se3 import pose_to_twist
    from learned.egodepth_geometry import pose_to_relative_motion

    paths, _, _ = seq
    teacher, _, _ = depth_teacher_file(paths, tmp_path, 800)
    r = read_result(teacher, load_flow=False)
    w, v = r.extras["angular_velocity_rad_per_s"], r.extras["linear_velocity"]
    ds = _dataset(seq, random_crop=True, random_start=True, teacher_files=[teacher])
    for i in range(len(ds)):
        s = ds[i]
        got = s["teacher_pose"].numpy()
        assert got.shape == (6,) and got.dtype == np.float32
        if i == 1:  # flagged by the solver: no teacher
            assert np.isnan(got).all()
            continue
        span = s["left"]["t1_s"] - s["left"]["t0_s"]
        r_rel, t_rel = pose_to_relative_motion(got[None].astype(np.float64))
        w_rel, v_rel = pose_to_twist(r_rel[0], t_rel[0], span)  # the relative pose of the constant velocities
        np.testing.assert_allclose(w_rel, w[i], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(v_rel, v[i], rtol=1e-4, atol=1e-5)
    assert collate_stereo_windows([ds[0], ds[2]])["teacher_pose"].shape == (2, 6)
    # a window the camera barely moves in, with the stereo solver's matched depth: a depth teacher, no pose
    import dataclasses

    from cmax.result_file import write_result
    status = list(r.status)
    status[2] = "no_motion_depth"
    static = write_result(tmp_path / "static.h5", dataclasses.replace(read_result(teacher), status=tuple(status)))
    s = _dataset(seq, random_crop=True, random_start=True, teacher_files=[static])[2]
    assert np.isnan(s["teacher_pose"].numpy()).all()
    np.testing.assert_allclose(s["teacher_disparity"].numpy(), ds[2]["teacher_disparity"].numpy())
    assert np.isfinite(s["teacher_disparity"].numpy()).all()
    assert "teacher_pose" not in collate_stereo_windows([_dataset(seq)[0]])


def test_principal_point_offset_and_right_intrinsics_are_the_right_cameras(seq):
    """cx_offset_px is cx_left - cx_right and intrinsics_right the right camera's, at the crop (the simulated
    pair's principal points agree, so a right camera with its cx moved 2 px: mutant, the sign of the offset)."""
    paths, left, right = seq
    moved = dataclasses.replace(right, cx=right.cx - 2.0, cy=right.cy + 1.0)
    ds = StereoEventWindowDataset(paths["data"], left, moved, num_events=800, crop=CROP, num_bins=5, seed=4)
    s = ds[1]
    x0, y0 = s["left"]["crop_origin"].tolist()
    assert s["cx_offset_px"] == pytest.approx(left.cx - moved.cx) and s["cx_offset_px"] == pytest.approx(2.0)
    np.testing.assert_allclose(s["intrinsics_right"].numpy(), [moved.fx, moved.fy, moved.cx - x0, moved.cy - y0])


def test_right_events_at_the_windows_last_time_are_in_the_sample(seq, tmp_path):
    """The right events of a sample are those with t0 <= t <= t1, the last left event's time included: right
    events given exactly that time (the first later ones up to one inside the crop) must be in it (mutant: the
    right window cut at t < t1)."""
    paths, _, _ = seq
    ds = _dataset(seq)
    i = 2
    s = ds[i]
    t1 = s["left"]["t1_s"]
    x0, y0 = s["left"]["crop_origin"].tolist()

    def at_t1(e):
        e = e.copy()
        later = np.flatnonzero(e[:, 2] > t1)
        inside = later[(e[later, 0] >= x0) & (e[later, 0] <= x0 + CROP[1] - 1) & (e[later, 1] >= y0)
                       & (e[later, 1] <= y0 + CROP[0] - 1)]
        e[later[0]:inside[0] + 1, 2] = t1  # (the times stay sorted)
        return e

    edited = _copy_events(paths["data"], tmp_path / "at_t1_data.hdf5", right_fn=at_t1)
    got = _dataset(seq, files=edited)[i]
    assert got["left"]["t1_s"] == t1
    tau = got["right"]["tau"].numpy()
    assert tau.max() == 1.0 and got["right"]["x"].shape[0] > s["right"]["x"].shape[0]
