"""benchmarks/stereo_depth.py: the stereo depth table, and its --min-window-events option."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from cmax.result_file import read_result
from tests.learned._egodepth_data import small_stereo_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from stereo_depth import main  # noqa: E402


def test_table_row_and_min_window_events(tmp_path, capsys):
    # a small quarter-scale drive, named as the script's own simulations, so that the script reuses it
    seq = small_stereo_sequence(tmp_path, duration_s=0.5, seed=1)
    assert Path(seq["data"]).name == "sim_outdoor_driving_s1_data.hdf5"
    assert main(["--out", str(tmp_path), "--seed", "1", "--cases", "outdoor_driving:4",
                 "--min-window-events", "3000"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| outdoor_driving dt = 4")]
    assert len(rows) == 1 and rows[0].count("|") == 10
    for method in ("matching", "scale"):
        res = read_result(tmp_path / f"sim_outdoor_driving_s1_dt4_{method}_mwe3000.h5", load_flow=False)
        assert res.attrs["min_window_events"] == 3000 and res.attrs["stereo"]["depth_method"] == method
    with pytest.raises(SystemExit, match="--min-window-events must be >= 0"):
        main(["--out", str(tmp_path), "--min-window-events", "-1"])


def test_methods_set_and_tag(tmp_path, capsys):
    small_stereo_sequence(tmp_path, duration_s=0.5, seed=1)
    assert main(["--out", str(tmp_path), "--seed", "1", "--cases", "outdoor_driving:4", "--methods", "matching",
                 "--set", "rigid_max_iter=(30, 20)", "--tag", "it"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| outdoor_driving dt = 4")]
    assert len(rows) == 1 and rows[0].count("|") == 7  # case, mean, bar and one method's three columns
    res = read_result(tmp_path / "sim_outdoor_driving_s1_dt4_matching_it.h5", load_flow=False)
    assert list(res.attrs["solver"]["rigid_max_iter"]) == [30, 20]
    assert not (tmp_path / "sim_outdoor_driving_s1_dt4_scale_it.h5").exists()
    with pytest.raises(SystemExit, match="--tag must be"):
        main(["--out", str(tmp_path), "--tag", "a b"])
