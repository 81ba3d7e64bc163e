"""MVSEC ground-truth file: round trip, lazy reads, EV-FlowNet npz, and clear errors."""

import h5py
import numpy as np
import pytest

from eval import mvsec_gt
from eval.mvsec_gt import FlowDistSequence, MvsecGT, MvsecGTError, load_evflownet_flow_npz, write_mvsec_gt

H, W = 6, 8


def sample(rng, n_depth=3, n_pose=4, n_flow=5):
    depth = rng.uniform(1, 30, (n_depth, H, W)).astype(np.float32)
    depth[0, 0, 0] = np.nan
    depth[1, 2, 3] = np.inf
    pose = np.tile(np.eye(4), (n_pose, 1, 1))
    pose[:, :3, 3] = rng.normal(size=(n_pose, 3))
    return dict(
        depth_image_rect=depth, depth_image_rect_ts=10.0 + np.arange(n_depth) * 0.05,
        pose=pose, pose_ts=10.0 + np.arange(n_pose) * 0.01,
        flow_dist=rng.normal(size=(n_flow, 2, H, W)), flow_dist_ts=10.0 + np.arange(n_flow) * 0.05,
    )


def test_round_trip_required_and_optional(tmp_path):
    rng = np.random.default_rng(0)
    d = sample(rng)
    odo = d["pose"].copy()
    odo[:, 0, 3] += 1.0
    raw = d["depth_image_rect"] + 1.0
    blended = rng.integers(0, 255, (3, H, W, 3), dtype=np.uint8)
    path = write_mvsec_gt(tmp_path / "seq_gt.hdf5", **d, odometry=odo, odometry_ts=d["pose_ts"],
                          depth_image_raw=raw, blended_image_rect=blended)
    with h5py.File(path) as f:
        keys = set(f["davis/left"].keys())
        assert f["davis/left/flow_dist"].dtype == np.float64
        assert f["davis/left/depth_image_rect"].dtype == np.float32
    assert {"depth_image_rect", "depth_image_rect_ts", "depth_image_raw", "depth_image_raw_ts", "pose",
            "pose_ts", "odometry", "odometry_ts", "flow_dist", "flow_dist_ts", "blended_image_rect",
            "blended_image_rect_ts"} == keys
    with MvsecGT(path) as gt:
        assert gt.sensor_size == (H, W)
        assert gt.n_flow == 5 and gt.n_depth == 3
        np.testing.assert_array_equal(gt.flow_dist_ts, d["flow_dist_ts"])
        for i in range(5):
            np.testing.assert_array_equal(gt.flow_dist(i), d["flow_dist"][i])
        np.testing.assert_array_equal(gt.depth_ts, d["depth_image_rect_ts"])
        np.testing.assert_array_equal(gt.depth(1), d["depth_image_rect"][1])  # NaN/inf kept
        np.testing.assert_array_equal(gt.depth(1, raw=True), raw[1])
        np.testing.assert_array_equal(gt.pose_ts, d["pose_ts"])
        np.testing.assert_array_equal(gt.poses(), d["pose"])
        np.testing.assert_array_equal(gt.odometry(), odo)
        np.testing.assert_array_equal(gt.odometry_ts, d["pose_ts"])
        assert gt.flow_dist(2).shape == (2, H, W)


def test_missing_key_named(tmp_path):
    rng = np.random.default_rng(1)
    path = write_mvsec_gt(tmp_path / "a_gt.hdf5", **sample(rng))
    with h5py.File(path, "a") as f:
        del f["davis/left/flow_dist_ts"]
    with MvsecGT(path) as gt:
        with pytest.raises(MvsecGTError, match=r"a_gt\.hdf5.*davis/left/flow_dist_ts"):
            _ = gt.flow_dist_ts
        with pytest.raises(MvsecGTError, match="davis/left/odometry"):
            gt.odometry()
        with pytest.raises(MvsecGTError, match="out of range"):
            gt.flow_dist(5)


def test_reader_rejects_other_files(tmp_path):
    with pytest.raises(MvsecGTError, match="not found"):
        MvsecGT(tmp_path / "none.hdf5")
    (tmp_path / "text.hdf5").write_text("hello")
    with pytest.raises(MvsecGTError, match="not a readable HDF5"):
        MvsecGT(tmp_path / "text.hdf5")
    with h5py.File(tmp_path / "other.hdf5", "w") as f:
        f["x"] = 1
    with pytest.raises(MvsecGTError, match="missing group 'davis/left'; not an MVSEC ground-truth file"):
        MvsecGT(tmp_path / "other.hdf5")
    # an MVSEC event-data file, or a cmax output, given as GT: the error says what it is
    with h5py.File(tmp_path / "seq_data.hdf5", "w") as f:
        f["davis/left/events"] = np.zeros((3, 4))
    with MvsecGT(tmp_path / "seq_data.hdf5") as gt:
        with pytest.raises(MvsecGTError, match=r"flow_dist_ts; the file is MVSEC event data \(\*_data\.hdf5\), "
                                               r"not an MVSEC ground-truth file"):
            _ = gt.flow_dist_ts
    with h5py.File(tmp_path / "pred.h5", "w") as f:
        f.attrs["format"] = "cmax-result"
    with pytest.raises(MvsecGTError, match=r"the file is a 'cmax-result' file \(a cmax output\), not an MVSEC gr"):
        MvsecGT(tmp_path / "pred.h5")


def test_reader_flags_mismatched_resolution_and_ts_length(tmp_path):
    rng = np.random.default_rng(2)
    path = write_mvsec_gt(tmp_path / "b_gt.hdf5", **sample(rng))
    with h5py.File(path, "a") as f:
        del f["davis/left/depth_image_rect"]
        f["davis/left/depth_image_rect"] = np.ones((3, H + 1, W), np.float32)
        del f["davis/left/pose_ts"]
        f["davis/left/pose_ts"] = np.arange(3.0)
    with MvsecGT(path) as gt:
        with pytest.raises(MvsecGTError, match="mismatched resolution"):
            _ = gt.sensor_size
        with pytest.raises(MvsecGTError, match="pose_ts has shape"):
            _ = gt.pose_ts


@pytest.mark.parametrize("change, message", [
    (dict(flow_dist=np.zeros((5, 2, H, W + 1))), "resolution"),
    (dict(flow_dist=np.zeros((5, 3, H, W))), r"\(F, 2, H, W\)"),
    (dict(flow_dist_ts=np.arange(4.0)), "flow_dist_ts: expected shape"),
    (dict(flow_dist_ts=np.array([0.0, 1.0, 1.0, 2.0, 3.0])), "strictly increasing"),
    (dict(pose=np.zeros((4, 4, 4))), "last row"),
    (dict(pose=np.tile(np.diag([1.0, 1.0, 1.5, 1.0]), (4, 1, 1))), r"pose\[0\] has max \|R\^T R - I\| = 1\.25"),
    (dict(pose_ts=np.array([0.0, 2.0, 1.0, 3.0])), r"pose_ts: timestamps must be strictly increasing \(1 step\(s\) "
                                                   r"repeat or go back; pose_ts\[1\] = 2\.0, pose_ts\[2\] = 1\.0\)"),
    # repeated times: the evaluation refuses them (it only checked they did not decrease)
    (dict(pose_ts=np.array([0.0, 1.0, 1.0, 3.0])), r"pose_ts: timestamps must be strictly .*pose_ts\[1\] = 1\.0"),
    (dict(depth_image_rect_ts=np.array([0.0, 0.5, 0.5])), r"depth_image_rect_ts: timestamps must be strictly"),
    (dict(odometry=np.tile(np.eye(4), (3, 1, 1)), odometry_ts=np.array([0.0, 0.0, 1.0])),
     r"odometry_ts: timestamps must be strictly increasing \(1 step\(s\).*odometry_ts\[0\] = 0\.0"),
    (dict(depth_image_rect=np.zeros((3, H))), r"\(D, H, W\)"),
    (dict(depth_image_rect_ts=np.array([0.0, np.nan, 1.0])), "NaN"),
    (dict(odometry=np.tile(np.eye(4), (2, 1, 1))), "together"),
    (dict(depth_image_raw=np.zeros((3, H, W + 1))), "depth_image_raw"),
])
def test_writer_rejects_bad_input_and_writes_nothing(tmp_path, change, message):
    rng = np.random.default_rng(3)
    d = sample(rng)
    d.update(change)
    with pytest.raises(MvsecGTError, match=message):
        write_mvsec_gt(tmp_path / "bad_gt.hdf5", **d)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("rotation, measures", [(np.diag([1.0, 1.0, 1.5]), "= 1.25, det = 1.5"),
                                                (np.diag([-1.0, 1.0, 1.0]), "= 0, det = -1")])
def test_reader_refuses_a_pose_whose_rotation_is_none(tmp_path, rotation, measures):
    """A finite GT pose whose rotation part is scaled or reflected: an error naming the file, the key and the pose
    (the evaluation's slerp projected a scaled one onto a rotation without a word; a reflected one raised scipy's
    bare ValueError); a NaN pose is kept (no GT pose there), as the evaluation expects."""
    d = sample(np.random.default_rng(5))
    path = write_mvsec_gt(tmp_path / "r_gt.hdf5", **d, odometry=d["pose"], odometry_ts=d["pose_ts"])
    with h5py.File(path, "r+") as f:
        f["davis/left/pose"][0] = np.nan
        f["davis/left/odometry"][1, :3, :3] = rotation
    with MvsecGT(path) as gt:
        assert np.all(np.isnan(gt.poses()[0])) and np.all(np.isfinite(gt.poses()[1:]))
        with pytest.raises(MvsecGTError, match=rf"r_gt\.hdf5: davis/left/odometry: 1 of 4 matrices are not rotations "
                                               rf".*davis/left/odometry\[1\] has max \|R\^T R - I\| {measures}"):
            gt.odometry()
    with h5py.File(path, "r+") as f:
        f["davis/left/pose"][2, :3, :3] = rotation
    with MvsecGT(path) as gt, pytest.raises(MvsecGTError, match=r"r_gt\.hdf5: davis/left/pose: .*/pose\[2\]"):
        gt.poses()


def test_reader_keeps_a_pose_interpolated_elementwise(tmp_path):
    """A GT pose interpolated elementwise half-way between two samples 0.1 rad apart is 2.5e-3 from orthonormal
    (sin^2(0.05)): still a rotation to score against (GT_ROTATION_TOL, 1e-2), not refused as a broken file."""
    from scipy.spatial.transform import Rotation

    d = sample(np.random.default_rng(7))
    a, b = np.eye(3), Rotation.from_rotvec([0.0, 0.1, 0.0]).as_matrix()
    half = 0.5 * (a + b)
    assert np.abs(half.T @ half - np.eye(3)).max() == pytest.approx(np.sin(0.05) ** 2)
    d["pose"][1, :3, :3] = half
    path = write_mvsec_gt(tmp_path / "h_gt.hdf5", **d)
    with MvsecGT(path) as gt:
        np.testing.assert_array_equal(gt.poses()[1, :3, :3], half)


def test_reader_refuses_a_pose_whose_last_row_is_not_0001(tmp_path):
    """A finite GT pose whose last row is not [0, 0, 0, 1]: an error naming the file, the key and the pose (the
    evaluation, cmax trajectory and cmax baseline stopped on a bare MetricsError "poses: last row must be ...")."""
    d = sample(np.random.default_rng(6))
    path = write_mvsec_gt(tmp_path / "l_gt.hdf5", **d)
    with h5py.File(path, "r+") as f:
        f["davis/left/pose"][0] = np.nan  # (no GT pose there: kept)
        f["davis/left/pose"][2, 3] = [0.0, 0.0, 0.5, 1.0]
    with MvsecGT(path) as gt, pytest.raises(MvsecGTError, match=r"l_gt\.hdf5: davis/left/pose: the last row of 1 of 4 "
                                                                r"poses is not \[0, 0, 0, 1\]: davis/left/pose\[2\] "
                                                                r"has \[0\.0, 0\.0, 0\.5, 1\.0\]"):
        gt.poses()


def test_writer_rejects_nan_flow(tmp_path):
    d = sample(np.random.default_rng(4))
    d["flow_dist"][1, 0, 2, 2] = np.nan
    with pytest.raises(MvsecGTError, match="flow_dist: holds NaN"):
        write_mvsec_gt(tmp_path / "n_gt.hdf5", **d)


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    path = write_mvsec_gt(tmp_path / "c_gt.hdf5", **sample(rng))
    before = path.read_bytes()

    class Boom(RuntimeError):
        pass

    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise Boom("disk full")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(mvsec_gt.h5py.Group, "create_dataset", failing)
    with pytest.raises(Boom):
        write_mvsec_gt(path, **sample(rng))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c_gt.hdf5"]


def test_evflownet_npz(tmp_path):
    rng = np.random.default_rng(6)
    ts = 5.0 + np.arange(4) * 0.05
    x = rng.normal(size=(4, H, W))
    y = rng.normal(size=(4, H, W))
    np.savez(tmp_path / "s_gt_flow_dist.npz", timestamps=ts, x_flow_dist=x, y_flow_dist=y)
    seq = load_evflownet_flow_npz(tmp_path / "s_gt_flow_dist.npz")
    assert isinstance(seq, FlowDistSequence)
    assert seq.sensor_size == (H, W) and seq.n_flow == 4
    np.testing.assert_array_equal(seq.flow_dist_ts, ts)
    np.testing.assert_array_equal(seq.flow_dist(2), np.stack([x[2], y[2]]))
    with pytest.raises(MvsecGTError, match="out of range"):
        seq.flow_dist(4)
    np.savez(tmp_path / "bad.npz", timestamps=ts, x_flow_dist=x)
    with pytest.raises(MvsecGTError, match=r"bad\.npz: missing key 'y_flow_dist'"):
        load_evflownet_flow_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", timestamps=ts[:3], x_flow_dist=x, y_flow_dist=y)
    with pytest.raises(MvsecGTError, match="timestamps has shape"):
        load_evflownet_flow_npz(tmp_path / "short.npz")
    with pytest.raises(MvsecGTError, match="not found"):
        load_evflownet_flow_npz(tmp_path / "none.npz")


def test_frame_index_must_be_an_integer(tmp_path):
    """int() read frame 0.9 as frame 0 (another frame than asked for, without a word), True as 1 and a string or an
    array as numpy's bare errors."""
    rng = np.random.default_rng(3)
    data = sample(rng)
    write_mvsec_gt(tmp_path / "g.hdf5", **data)
    seq = FlowDistSequence(data["flow_dist_ts"], data["flow_dist"][:, 0], data["flow_dist"][:, 1])
    with MvsecGT(tmp_path / "g.hdf5") as gt:
        for read in (gt.flow_dist, gt.depth, seq.flow_dist):
            for bad in (0.9, True, "1", np.array([0, 1])):
                with pytest.raises(TypeError, match=r"i must be an integer"):
                    read(bad)
        np.testing.assert_array_equal(gt.flow_dist(np.int64(1)), data["flow_dist"][1])
        np.testing.assert_array_equal(seq.flow_dist(np.int32(1)), data["flow_dist"][1])


def test_flow_dist_sequence_refuses_nan_stamps_and_flows_that_are_no_numbers():
    """NaN stamps passed the strictly-increasing check (propagate_flow_gt then served a window by the wrong interval);
    string flows failed at the first flow_dist(i) as numpy's bare ValueError, complex ones lost their imaginary
    part with only a ComplexWarning."""
    ones = np.ones((2, 3, 3))
    with pytest.raises(MvsecGTError, match=r"<arrays>: timestamps must be finite and strictly increasing \(1 not "
                                           r"finite, 0 steps not increasing\)"):
        FlowDistSequence([0.0, np.nan], ones, ones)
    for bad in (np.full((2, 3, 3), "a"), ones + 1j, ones.astype(object), ones > 0):
        with pytest.raises(MvsecGTError, match=r"<arrays>: x_flow_dist must hold real numbers"):
            FlowDistSequence([0.0, 1.0], bad, ones)
    seq = FlowDistSequence([0.0, 1.0], ones.astype(np.float32), ones.astype(np.int16))
    np.testing.assert_array_equal(seq.flow_dist(0), np.ones((2, 3, 3)))


def test_flow_dist_sequence_leaves_the_callers_timestamps_writable():
    """The float64 timestamps were kept as given and made read-only: the caller's own array too."""
    ts = np.array([0.0, 1.0])
    seq = FlowDistSequence(ts, np.ones((2, 3, 3)), np.ones((2, 3, 3)))
    assert ts.flags.writeable and not seq.flow_dist_ts.flags.writeable
    ts[0] = 5.0
    assert seq.flow_dist_ts[0] == 0.0


def test_writer_refuses_complex_bool_and_string_arrays_and_writes_nothing(tmp_path):
    """The writer took a complex depth, pose, flow or time array with only numpy's ComplexWarning (written without
    its imaginary part), a bool one as 0 / 1 and numeric strings as numbers."""
    rng = np.random.default_rng(5)
    d = sample(rng)
    d["depth_image_raw"] = d["depth_image_rect"].copy()
    d["odometry"], d["odometry_ts"] = d["pose"].copy(), d["pose_ts"].copy()
    for key in ("depth_image_rect", "depth_image_rect_ts", "pose", "pose_ts", "flow_dist", "flow_dist_ts",
                "odometry", "odometry_ts", "depth_image_raw"):
        for bad, shown in ((d[key] + 1e-3j, r"complex\d+ values \(complex: its imaginary part would be dropped\)"),
                           (d[key] != 0, r"bool values \(bool: it would be read as 0 / 1\)"),
                           (d[key].astype(str), r"<U\d+ values \(strings")):
            with pytest.raises(MvsecGTError, match=rf"^{key} must hold real numbers, got {shown}"):
                write_mvsec_gt(tmp_path / "bad_gt.hdf5", **{**d, key: bad})
            assert list(tmp_path.iterdir()) == []
    write_mvsec_gt(tmp_path / "ok_gt.hdf5", **{**d, "pose_ts": np.arange(4), "flow_dist": np.zeros((5, 2, H, W), int)})


@pytest.mark.parametrize("key", ["pose", "pose_ts", "flow_dist", "flow_dist_ts", "depth_image_rect",
                                 "depth_image_rect_ts"])
def test_reader_refuses_a_complex_dataset_naming_file_and_key(tmp_path, key):
    """A GT file's complex dataset was read without its imaginary part, with only numpy's ComplexWarning."""
    path = write_mvsec_gt(tmp_path / "x_gt.hdf5", **sample(np.random.default_rng(6)))
    with h5py.File(path, "a") as f:
        data = f[f"davis/left/{key}"][...]
        del f[f"davis/left/{key}"]
        f[f"davis/left/{key}"] = data + 1e-3j
    with MvsecGT(path) as gt:
        read = {"pose": gt.poses, "pose_ts": lambda: gt.pose_ts, "flow_dist": lambda: gt.flow_dist(0),
                "flow_dist_ts": lambda: gt.flow_dist_ts, "depth_image_rect": lambda: gt.depth(0),
                "depth_image_rect_ts": lambda: gt.depth_ts}[key]
        with pytest.raises(MvsecGTError, match=rf"^{path}: davis/left/{key} must hold real numbers, got complex"):
            read()


def test_flow_dist_sequence_refuses_complex_timestamps():
    """Complex timestamps lost their imaginary part with only numpy's ComplexWarning."""
    ones = np.ones((2, 3, 3))
    with pytest.raises(MvsecGTError, match=r"^<arrays>: timestamps must hold real numbers, got complex128"):
        FlowDistSequence([0.0, 1.0 + 1j], ones, ones)
    with pytest.raises(MvsecGTError, match=r"^<arrays>: timestamps must hold real numbers, got bool"):
        FlowDistSequence([False, True], ones, ones)


def test_depth_raw_must_be_a_bool(tmp_path):
    """depth(i, raw="no") read the raw grid's depth_image_raw."""
    d = sample(np.random.default_rng(7))
    path = write_mvsec_gt(tmp_path / "x_gt.hdf5", **d, depth_image_raw=d["depth_image_rect"] + 1.0)
    with MvsecGT(path) as gt:
        with pytest.raises(MvsecGTError, match=r"^raw must be True or False, got 'no' \(str\)"):
            gt.depth(0, raw="no")
        np.testing.assert_array_equal(gt.depth(0, raw=np.bool_(False)), d["depth_image_rect"][0])
