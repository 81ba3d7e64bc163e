"""benchmarks/egodepth_loss_landscape.py: a smoke run on a small simulated drive, and inputs that cannot be read."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tests.learned._egodepth_data import small_stereo_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from egodepth_loss_landscape import main  # noqa: E402


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"))


def _given(seq, **paths):
    p = {"data": seq["data"], "gt": seq["gt"], "calib": seq["calib_dir"], **paths}
    return ["--data", str(p["data"]), "--gt", str(p["gt"]), "--calib", str(p["calib"]), "--crop", "48",
            "--num-events", "1500"]


def test_smoke_every_section_prints(seq, capsys):
    main([*_given(seq), "--samples", "2"])
    out = capsys.readouterr().out
    assert out.startswith("2 samples of 1500 events, 48 px crops")
    assert out.count("stereo term per scale, stereo_resolution = ") == 2
    assert out.count("lowest at ") == 2
    for grid in ("input grid", "1/2 grid", "1/4 grid", "1/8 grid"):
        assert f"temporal term of the left camera on the {grid}" in out
    # one row per stereo factor in both stereo tables, and per translation factor in the four temporal ones
    assert sum(line.strip().startswith("1.00 ") for line in out.splitlines()) == 2 + 4


def test_an_input_that_cannot_be_read_is_one_line_naming_it(seq, tmp_path):
    """A missing --data or --gt, a data file given as --gt, or a calibration folder without a camchain was a
    traceback; it is one line naming the file (the readers' messages)."""
    with pytest.raises(SystemExit, match=r"^egodepth_loss_landscape: .*nothere\.hdf5: no such file"):
        main(_given(seq, data=tmp_path / "nothere.hdf5"))
    with pytest.raises(SystemExit, match=r"^egodepth_loss_landscape: .*expected one camchain"):
        main(_given(seq, calib=tmp_path))
    with pytest.raises(SystemExit, match=r"^egodepth_loss_landscape: .*nothere_gt\.hdf5"):
        main(_given(seq, gt=tmp_path / "nothere_gt.hdf5"))
    with pytest.raises(SystemExit, match=r"^egodepth_loss_landscape: .*_data\.hdf5: missing key davis/left/pose_ts"):
        main(_given(seq, gt=seq["data"]))
