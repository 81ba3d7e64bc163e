"""benchmarks/stereo_sync.py: a smoke run on a small simulated stereo pair, the right stream shifted in memory."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from eval.simulator import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from stereo_sync import main  # noqa: E402


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    # 1.5 s: over the estimator's 1.1 s of shared time (a shorter pair gets no estimate, '-')
    return simulate("outdoor_driving", tmp_path_factory.mktemp("sim"), duration_s=1.5, seed=1, progress=False,
                    camera_scale=0.25)


@pytest.fixture(scope="module")
def data(paths):
    return paths["data"]


def test_one_cell_per_shift_and_the_estimate_follows_the_shift(data, capsys):
    """The script reads both cameras and hands the estimator stand-ins for MvsecData (its ``_Shifted``): a change
    in what the estimator calls would break it, and nothing else runs it."""
    assert main([str(data), "--shifts-ms", "0", "80", "-80"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{Path(data).name}: ") and lines[1].startswith("(shift: estimate ms")
    cells = re.findall(r"([+-]\d+): ([+-]\d+)[!?]? \((\d\.\d\d)/(\d\.\d\d)\)", lines[0])
    assert [c[0] for c in cells] == ["+0", "+80", "-80"]  # every shift got an estimate
    est = {int(s): int(e) for s, e, _, _ in cells}
    # shifting the right stream by the shift moves the estimated offset by as much (the pair's own offset aside)
    assert abs(est[80] - est[0] - 80) <= 5 and abs(est[-80] - est[0] + 80) <= 5


def test_a_file_that_cannot_be_read_is_one_line_naming_it(paths, tmp_path):
    """A missing file, or a GT file given as the data, was a traceback (the reader's MvsecFormatError)."""
    with pytest.raises(SystemExit, match=r"^stereo_sync: .*nothere\.hdf5: no such file"):
        main([str(tmp_path / "nothere.hdf5")])
    with pytest.raises(SystemExit, match=r"^stereo_sync: .*_gt\.hdf5: davis/left/events: missing key"):
        main([str(paths["gt"])])
