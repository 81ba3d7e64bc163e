"""benchmarks/egomotion_fit_floor.py: the rigid fit to the GT flow and to a result's flow and velocity."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from cmax.result_file import read_result, write_result
from scripts.cli import main as cli
from tests.learned._egodepth_data import small_stereo_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from egomotion_fit_floor import main  # noqa: E402


def _rows(text: str) -> dict[str, list[str]]:
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| ")]
    return {r[0]: r[1:] for r in rows}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"), duration_s=0.5)


def test_fit_floor_with_a_result_of_several_windows(seq, tmp_path, capsys):
    """With ``--pred`` every window after the first was refused (the result's angular velocity took the name
    of the sensor's width, so the next window's event mask could not be made: a TypeError)."""
    solved = tmp_path / "rot.h5"
    assert cli(["solve", str(seq["data"]), "--method", "rotation", "--dt", "4", "--calib", str(seq["calib_dir"]),
                "--out", str(solved), "--no-progress"]) == 0
    r = read_result(solved)
    k = len(r)
    # every window ok, with a linear velocity straight ahead (the drive's direction), so that all three rows print
    lin = np.tile([0.0, 0.0, 8.0], (k, 1))
    pred = write_result(tmp_path / "pred.h5", dataclasses.replace(r, status=("ok",) * k,
                                                                  extras={**r.extras, "linear_velocity": lin}))
    capsys.readouterr()
    assert main([str(seq["data"]), str(seq["gt"]), str(seq["calib_dir"]), "--pred", str(pred), "--step", "1"]) == 0
    rows = _rows(capsys.readouterr().out)
    assert set(rows) >= {"GT flow", "result flow", "result velocity"}
    n = int(rows["GT flow"][0])
    assert n >= 3 and int(rows["result flow"][0]) == n and int(rows["result velocity"][0]) == n
    # straight ahead is the drive's direction: the velocity row is within a few degrees
    assert float(rows["result velocity"][1]) < 5.0


def test_an_input_that_cannot_be_read_is_one_line_naming_it(seq, tmp_path):
    """A missing --pred, or a GT file given as the data, was a traceback (the readers' ResultFileError /
    MvsecFormatError); it is one line naming the file, as pose_loss_floor.py and depth_structure.py say it."""
    with pytest.raises(SystemExit, match=r"^egomotion_fit_floor: .*nothere\.h5: no such file"):
        main([str(seq["data"]), str(seq["gt"]), str(seq["calib_dir"]), "--pred", str(tmp_path / "nothere.h5")])
    with pytest.raises(SystemExit, match=r"^egomotion_fit_floor: .*_gt\.hdf5: davis/left/events: missing key"):
        main([str(seq["gt"]), str(seq["gt"]), str(seq["calib_dir"])])
