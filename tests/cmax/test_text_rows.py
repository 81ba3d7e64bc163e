"""The readers of an Event Camera Dataset folder's other text files: imu.txt (:func:`cmax.gyro.read_imu_txt`),
groundtruth.txt (:func:`eval.poses.read_tum_poses`) and calib.txt (:func:`eval.calibration.read_calib_txt`)."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

from cmax.gyro import read_imu_txt
from eval.calibration import read_calib_txt
from eval.poses import read_tum_poses
from tests._proc import run_python

BOM = "\ufeff"


def test_a_byte_order_mark_is_skipped_as_in_event_text(tmp_path):
    """A file a Windows editor saved with a UTF-8 byte-order mark reads as the same file without it (the event
    text reader skips one; these read its first value as '\\ufeff0.5', 'not numbers')."""
    imu = "# t ax ay az gx gy gz\n0.5 0 0 9.81 0.1 0.2 0.3\n0.6 0 0 9.81 0.1 0.2 0.4\n"
    poses = "0.5 1 2 3 0 0 0 1\n0.6 1 2 4 0 0 0.6 0.8\n"
    calib = "200 201 86.5 65.5 -0.1 0.01 0.001 0.002 0\n"
    for name, text, read in (("imu.txt", imu, read_imu_txt), ("groundtruth.txt", poses, read_tum_poses),
                             ("calib.txt", calib, lambda p: read_calib_txt(p, (130, 173)))):
        plain, marked = tmp_path / f"plain_{name}", tmp_path / name
        plain.write_text(text, encoding="utf-8")
        marked.write_text(BOM + text, encoding="utf-8")
        assert marked.read_bytes()[:3] == b"\xef\xbb\xbf"
        a, b = read(plain), read(marked)
        if name == "calib.txt":
            for cam in (a, b):
                np.testing.assert_array_equal(cam.intrinsics, [200.0, 201.0, 86.5, 65.5])
                np.testing.assert_array_equal(cam.distortion_coeffs, [-0.1, 0.01, 0.001, 0.002, 0.0])
                assert tuple(cam.resolution) == (173, 130)
        else:
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(read_imu_txt(tmp_path / "imu.txt")[1], [0.5, 0.6])


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_named_pipe_is_named_not_read(tmp_path):
    """``cmax solve --gyro --imu PIPE`` and ``cmax evaluate-poses --poses PIPE`` say "not a regular file" (they
    opened it and waited for a writer for ever: hence a process of their own here); a folder is named so too."""
    pipe = tmp_path / "pipe.txt"
    os.mkfifo(pipe)
    for name, read in (("read_imu_txt", "from cmax.gyro import read_imu_txt as read"),
                       ("read_tum_poses", "from eval.poses import read_tum_poses as read")):
        code = f"{read}\ntry:\n    read({str(pipe)!r})\nexcept ValueError as exc:\n    print(exc)"
        done = run_python(code, name)
        assert done.returncode == 0 and done.stdout == f"{pipe}: not a regular file\n", done.stderr
    with pytest.raises(ValueError, match=f"^{re.escape(str(tmp_path))}: not a regular file$"):
        read_tum_poses(tmp_path)


def test_times_out_of_order_are_quoted_as_numbers(tmp_path):
    """The two times of a step back are written as numbers, not as numpy's repr ("time np.float64(0.5) is not
    after the one before it (np.float64(1.0))")."""
    imu, poses = tmp_path / "imu.txt", tmp_path / "groundtruth.txt"
    imu.write_text("1.0 0 0 9.81 0 0 0\n0.5 0 0 9.81 0 0 0\n")
    poses.write_text("# t tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    for read, path, line, times in ((read_imu_txt, imu, 2, "0.5 is not after the one before it (1.0)"),
                                    (read_tum_poses, poses, 3, "1.0 is not after the one before it (1.0)")):
        with pytest.raises(ValueError) as info:
            read(path)
        assert str(info.value) == f"{path}: line {line}: time {times}: the times must be strictly increasing"
