"""Result files written by another tool with plain h5py, as the README's "Result file (HDF5)" section describes
the format: read and scored as the same content written by cmax's own writer."""

from __future__ import annotations

import re
import shutil

import h5py
import numpy as np
import pytest

from cmax.mvsec import MvsecData
from cmax.result_file import ResultFileError, read_result
from eval.evaluate import evaluate_flow
from tests._proc import ROOT
from tests.eval.test_evaluate import H, V, W, body_velocities, make_pred, make_sequence


@pytest.fixture
def seq(tmp_path):
    return make_sequence(tmp_path)


def _score(seq, pred, out):
    m = evaluate_flow(seq["data"], seq["gt"], pred, 1, out_dir=out, progress=False, figures=0)
    return {key: m.get(key) for key in ("sequence_metrics", "windows", "egomotion", "depth", "depth_scale_aligned",
                                        "depth_details")}


def write_plain(path, like, keys, attrs):
    """A result file written with h5py alone (no cmax writer): the datasets ``keys`` of the cmax file ``like``
    in the dtypes the README gives, and the file attributes ``attrs`` as given."""
    with h5py.File(like, "r") as src, h5py.File(path, "w") as f:
        for key in keys:
            if key == "status":
                f.create_dataset("status", data=list(src["status"].asstr()[()]), dtype=h5py.string_dtype("utf-8"))
            else:
                f.create_dataset(key, data=src[key][()])
        for name, value in attrs.items():
            f.attrs[name] = value
    return path


def test_text_attributes_stored_as_fixed_length_bytes_read_as_text(seq, tmp_path):
    """Another tool's writer (``np.bytes_``, C, MATLAB) stores text attributes as fixed-length strings, which h5py
    reads as bytes: a metric ``inverse_depth_unit`` of b"1/m" was scored as a relative depth (median-scaled) and
    the evaluation failed writing metrics.json (bytes are no JSON); they read as the same text as cmax's own."""
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    w, v = body_velocities(windows)
    k = len(windows)
    pattern = np.where((np.arange(W) // 3) % 2 == 0, 0.15, 0.25).astype(np.float32) * np.ones((k, H, 1), np.float32)
    text = {"method": "theirs", "linear_velocity_unit": "m/s", "inverse_depth_unit": "1/m"}
    extras = {"angular_velocity_rad_per_s": w, "linear_velocity": v, "inverse_depth": pattern}
    ours = make_pred(tmp_path / "ours.h5", seq["data"], 1, lambda k, t0, t1: V, attrs=text, extras=extras)
    keys = ("t0_s", "t1_s", "flow_px_per_s", "loss_before", "loss_after", "seconds", "iterations", "num_events",
            "status", *extras)
    theirs = write_plain(tmp_path / "theirs.h5", ours, keys, {n: np.bytes_(t) for n, t in text.items()})
    with h5py.File(theirs, "r") as f:
        assert isinstance(f.attrs["inverse_depth_unit"], bytes)  # (what such a file holds)
    assert read_result(theirs, load_flow=False).attrs == text
    expected = _score(seq, ours, tmp_path / "e_ours")
    assert "depth" in expected and expected["depth"]["10"] > 0  # (metric: scored as it is, not median-scaled)
    assert _score(seq, theirs, tmp_path / "e_theirs") == expected


def _readme_required_keys() -> list[str]:
    """The keys the README's "Result file (HDF5)" section says a result file must have."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("### Result file (HDF5)", 1)[1].split("\n## ", 1)[0]
    match = re.search(r"Required \([^)]*\): (.*?);", section, flags=re.S)
    assert match, "README's result-file section does not say which keys are required"
    return re.findall(r"`([a-z0-9_]+)`", match.group(1))


def test_a_file_of_the_keys_the_readme_requires_alone_is_read_and_scored(seq, tmp_path):
    """The README's table listed every key cmax writes without saying which a reader needs, so that a file
    written as the README describes it could be refused for a key it does not require, or lack one it does: it
    now names the required keys and what a method without a loss writes there. A file of those alone, written
    with h5py, is scored as cmax's own file of the same flow; without any one of them it is refused."""
    required = _readme_required_keys()
    ours = make_pred(tmp_path / "ours.h5", seq["data"], 1, lambda k, t0, t1: V + 0.1 * k)
    k = len(read_result(ours, load_flow=False))
    theirs = tmp_path / "theirs.h5"
    with h5py.File(ours, "r") as src, h5py.File(theirs, "w") as f:
        for key in required:
            if key == "status":
                f.create_dataset(key, data=list(src[key].asstr()[()]), dtype=h5py.string_dtype("utf-8"))
            elif key in ("loss_before", "loss_after", "seconds"):  # (the README: NaN where a method has none)
                f.create_dataset(key, data=np.full(k, np.nan))
            elif key == "iterations":
                f.create_dataset(key, data=np.zeros(k, np.int64))
            else:
                f.create_dataset(key, data=src[key][()])
    expected = _score(seq, ours, tmp_path / "e_ours")
    assert expected["sequence_metrics"]["aee"] > 0
    assert _score(seq, theirs, tmp_path / "e_theirs") == expected
    for key in required:
        lacking = tmp_path / f"without_{key}.h5"
        shutil.copyfile(theirs, lacking)
        with h5py.File(lacking, "r+") as f:
            del f[key]
        with pytest.raises(ResultFileError, match=f"missing key.*{key}"):
            read_result(lacking, load_flow=False)
