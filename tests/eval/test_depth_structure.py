"""benchmarks/depth_structure.py: the per-window depth-structure figures on results made from the GT."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from cmax.mvsec import MvsecData
from cmax.result_file import ResultWriter, WindowRecord, read_result
from eval.mvsec_gt import MvsecGT
from tests.learned._egodepth_data import small_stereo_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from depth_structure import depth_structure, main  # noqa: E402


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"))


def _depth_result(seq, path, fn, attrs=None):
    """A result on the frame windows whose depth_m is ``fn(GT depth frame nearest the window's start)``
    (file attributes ``attrs``, default ``{"method": "test"}``)."""
    with MvsecData(seq["data"], "left") as d:
        windows, size = d.frame_windows(1), d.sensor_size
    gt = MvsecGT(seq["gt"])
    with ResultWriter(path, len(windows), size, attrs or {"method": "test"}, {"depth_m": (size, np.float32)}) as w:
        for k, (t0, t1, e0, e1) in enumerate(windows):
            g = gt.depth(int(np.argmin(np.abs(gt.depth_ts - t0))))
            depth = np.nan_to_num(fn(g), nan=1e3, posinf=1e3).astype(np.float32)
            w.write(k, WindowRecord(t0, t1, np.zeros((2, *size), np.float32), np.nan, np.nan, 0.0, 0, e1 - e0,
                                    "ok", e0, e1, {"depth_m": depth}))
    return path


def test_exact_doubled_and_constant_depths(seq, tmp_path, capsys):
    exact = depth_structure(seq["data"], seq["gt"], _depth_result(seq, tmp_path / "a.h5", lambda g: g))
    assert exact["windows"] > 3
    assert exact["corr"] == pytest.approx(1.0) and exact["error"] == pytest.approx(0.0, abs=1e-5)
    assert exact["oracle_scale"] == pytest.approx(0.0, abs=1e-5) and exact["oracle_constant"] > 0.1
    double = depth_structure(seq["data"], seq["gt"], _depth_result(seq, tmp_path / "b.h5", lambda g: 2 * g))
    assert double["corr"] == pytest.approx(1.0) and double["oracle_scale"] == pytest.approx(0.0, abs=1e-5)
    assert double["error"] > double["oracle_constant"]  # all structure, wrong scale
    const = depth_structure(seq["data"], seq["gt"], _depth_result(seq, tmp_path / "c.h5",
                                                                  lambda g: np.full_like(g, 5.0)))
    assert np.isnan(const["corr"]) and const["oracle_scale"] == pytest.approx(const["oracle_constant"], rel=1e-6)
    assert main([str(seq["data"]), str(seq["gt"]), str(tmp_path / "a.h5")]) == 0
    assert "| 1.00 | 0.00 m |" in capsys.readouterr().out
    # a result without depth: a one-line error, no traceback
    from cmax.result_file import write_result

    nodepth = tmp_path / "nodepth.h5"
    r = read_result(tmp_path / "a.h5", load_flow=True)
    r.extras.clear()
    write_result(nodepth, r)
    assert main([str(seq["data"]), str(seq["gt"]), str(nodepth)]) == 2
    assert "neither 'depth_m' nor 'inverse_depth'" in capsys.readouterr().err


def test_a_depth_m_of_another_stated_unit_is_refused(seq, tmp_path, capsys):
    """``depth_m`` is metres whatever the file's ``depth_unit`` says (as ``cmax evaluate`` holds it): a depth in
    millimetres that said so was scored as metres, 1000 times off, without a word. It is refused, naming the file and
    the attribute; ``depth_unit`` "m" is scored as before."""
    mm = _depth_result(seq, tmp_path / "mm.h5", lambda g: 1e3 * g, attrs={"method": "test", "depth_unit": "mm"})
    with pytest.raises(ValueError, match=r"mm\.h5: attribute depth_unit is 'mm', but depth_m is depth in metres"):
        depth_structure(seq["data"], seq["gt"], mm)
    capsys.readouterr()
    assert main([str(seq["data"]), str(seq["gt"]), str(mm)]) == 2
    assert "attribute depth_unit is 'mm'" in capsys.readouterr().err
    metres = _depth_result(seq, tmp_path / "m.h5", lambda g: g, attrs={"method": "test", "depth_unit": "m"})
    assert depth_structure(seq["data"], seq["gt"], metres)["error"] == pytest.approx(0.0, abs=1e-5)


def test_a_relative_inverse_depth_without_a_unit_attribute_is_refused_in_one_line(seq, tmp_path, capsys):
    """A monocular ``egomotion`` result written without ``inverse_depth_unit`` (by hand, or before the attribute) is
    read as relative depth; the refusal looked the missing attribute up for its message: a KeyError, a traceback."""
    with MvsecData(seq["data"], "left") as d:
        windows, size = d.frame_windows(1)[:2], d.sensor_size
    path = tmp_path / "mono.h5"
    with ResultWriter(path, len(windows), size, {"method": "egomotion"}, {"inverse_depth": (size, np.float32)}) as w:
        for k, (t0, t1, e0, e1) in enumerate(windows):
            w.write(k, WindowRecord(t0, t1, np.zeros((2, *size), np.float32), np.nan, np.nan, 0.0, 0, e1 - e0, "ok",
                                    e0, e1, {"inverse_depth": np.full(size, 0.2, np.float32)}))
    assert "inverse_depth_unit" not in read_result(path, load_flow=False).attrs
    with pytest.raises(ValueError, match=r"mono\.h5: its inverse_depth is not metric: the file has no "
                                         r"inverse_depth_unit attribute, and its method 'egomotion'"):
        depth_structure(seq["data"], seq["gt"], path)
    capsys.readouterr()
    assert main([str(seq["data"]), str(seq["gt"]), str(path)]) == 2
    assert "no inverse_depth_unit attribute" in capsys.readouterr().err
