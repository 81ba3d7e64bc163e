"""benchmarks/stereo_depth.py: the stereo depth table, and its --min-window-events option."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from cmax.result_file import read_result
from tests.learned._egodepth_data import quarter_scale_simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import _cases  # noqa: E402
from stereo_depth import main  # noqa: E402


def test_table_row_and_min_window_events(tmp_path, capsys, monkeypatch):
    # the script's own 0.5 s drive, simulated at a quarter of the resolution
    monkeypatch.setattr(_cases, "simulate", quarter_scale_simulate)
    assert main(["--out", str(tmp_path), "--seed", "1", "--cases", "outdoor_driving:4", "--duration", "0.5",
                 "--min-window-events", "3000"]) == 0
    assert (tmp_path / "sim_outdoor_driving_s1_data.hdf5").is_file()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| outdoor_driving dt = 4")]
    assert len(rows) == 1 and rows[0].count("|") == 10
    for method in ("matching", "scale"):
        res = read_result(tmp_path / f"sim_outdoor_driving_s1_dt4_{method}_mwe3000.h5", load_flow=False)
        assert res.attrs["min_window_events"] == 3000 and res.attrs["stereo"]["depth_method"] == method
    with pytest.raises(SystemExit, match="--min-window-events must be >= 0"):
        main(["--out", str(tmp_path), "--min-window-events", "-1"])


def test_methods_set_and_tag(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(_cases, "simulate", quarter_scale_simulate)
    assert main(["--out", str(tmp_path), "--seed", "1", "--cases", "outdoor_driving:4", "--duration", "0.5",
                 "--methods", "matching",
                 "--set", "rigid_max_iter=(30, 20)", "--tag", "it"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| outdoor_driving dt = 4")]
    assert len(rows) == 1 and rows[0].count("|") == 7  # case, mean, bar and one method's three columns
    res = read_result(tmp_path / "sim_outdoor_driving_s1_dt4_matching_it.h5", load_flow=False)
    assert list(res.attrs["solver"]["rigid_max_iter"]) == [30, 20]
    assert not (tmp_path / "sim_outdoor_driving_s1_dt4_scale_it.h5").exists()
    with pytest.raises(SystemExit, match="--tag must be"):
        main(["--out", str(tmp_path), "--tag", "a b"])


def test_fisheye_case_is_rectified_and_its_mean_depth_raw(tmp_path, capsys, monkeypatch):
    """``--lens mvsec``: the fisheye sequence solved with --rectify; the GT mean beside the error is taken from
    ``depth_image_raw``, the grid of the events (and of what cmax evaluate scores)."""
    from cmax.mvsec import MvsecData
    from eval.metrics import event_count_image
    from eval.mvsec_gt import MvsecGT
    monkeypatch.setattr(_cases, "simulate", quarter_scale_simulate)
    assert main(["--out", str(tmp_path), "--seed", "1", "--cases", "outdoor_driving:4", "--methods", "matching",
                 "--duration", "0.5", "--lens", "mvsec"]) == 0
    sim = {k: str(tmp_path / f"sim_outdoor_driving_s1_mvsec_{k}.hdf5") for k in ("data", "gt")}
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| outdoor_driving dt = 4")]
    res = read_result(tmp_path / "sim_outdoor_driving_s1_mvsec_dt4_matching.h5", load_flow=False)
    assert res.attrs["rectified_events"]
    # the mean of the row, recomputed by hand on the raw grid for the scored windows
    from stereo_depth import mean_gt_depth

    ok = [k for k, s in enumerate(res.status) if s in ("ok", "no_motion_depth")]
    g, src = MvsecGT(sim["gt"]), MvsecData(sim["data"], "left")
    frames = src.frame_windows(4, 4)
    vals = []
    for k in ok:
        t0, _, e0, e1 = frames[k]
        ev = src.events(e0, e1)
        d = g.depth(int(abs(g.depth_raw_ts - t0).argmin()), raw=True)
        keep = (event_count_image(ev.x, ev.y, src.sensor_size) > 0) & (d > 0) & (d < 10)
        vals.append(d[keep].mean())
    mean = mean_gt_depth(sim["data"], sim["gt"], 4, 4, ok)
    assert mean == pytest.approx(sum(vals) / len(vals), rel=1e-6)
    assert f"| {mean:.2f} m |" in row


@pytest.mark.parametrize("case", ["indoor_flying", "indoor_flying:2", "indoorflying:4"])
def test_a_bad_case_is_named_before_anything_runs(tmp_path, capsys, case):
    """``--cases indoor_flying`` stopped on a ValueError traceback, an unknown scene on the simulator's after
    printing the header, and DT 2 simulated the sequence before cmax solve refused it."""
    with pytest.raises(SystemExit, match=f"--cases: '{case}' is not SCENE:DT"):
        main(["--out", str(tmp_path), "--cases", "outdoor_driving:4", case])
    assert capsys.readouterr().out == "" and list(tmp_path.iterdir()) == []


def test_an_out_that_cannot_be_a_folder_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    """--out naming a file, or a folder below one, was a traceback of mkdir (FileExistsError, NotADirectoryError);
    it is one line naming --out (cmax's rule for an output folder), before anything is simulated."""
    monkeypatch.setattr(_cases, "simulate", lambda *a, **k: pytest.fail("simulated"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit, match=re.escape(f"--out {blocker} is a file; name a folder to write into")):
        main(["--out", str(blocker), "--cases", "outdoor_driving:4"])
    below = re.escape(f"--out {blocker}/runs: {blocker} is a file, so no folder can be made there")
    with pytest.raises(SystemExit, match=below):
        main(["--out", str(blocker / "runs"), "--cases", "outdoor_driving:4"])
    assert capsys.readouterr().out == ""
