"""DSEC's optical-flow benchmark end to end: ``cmax convert --to dsec --gt`` of a simulated sequence, ``cmax solve
--windows forward_timestamps.txt --rectify-map rectify_map.h5``, ``cmax evaluate-dsec-flow`` against a naive score
of the GT file's own flow, and ``cmax export-dsec-flow``."""

from __future__ import annotations

import numpy as np
import pytest

from cmax.result_file import read_result
from eval.dsec_flow import read_flow_png
from eval.mvsec_gt import MvsecGT
from eval.simulator import simulate
from scripts.cli import main
from tests.scripts.test_cli import H, W, _moving_events


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec")
    sim = simulate("indoor_flying", root / "sim", duration_s=0.35, seed=0, progress=False, camera_scale=0.5)
    assert main(["convert", str(sim["data"]), "--to", "dsec", "--out", str(root / "seq" / "events.h5"), "--gt",
                 str(sim["gt"]), "--calib", str(sim["calib_dir"])]) == 0
    with MvsecGT(sim["gt"]) as gt:
        size = gt.sensor_size
    return sim, root / "seq", size


def _solve(capsys, *argv):
    rc = main(["solve", *map(str, argv), "--no-progress"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_solve_on_dsecs_windows_and_score(seq, tmp_path, capsys):
    sim, d, size = seq
    stamps = d / "flow" / "forward_timestamps.txt"
    out = tmp_path / "r.h5"
    rc, stdout, err = _solve(capsys, d / "events.h5", "--windows", stamps, "--rectify-map", d / "rectify_map.h5",
                             "--sensor-size", *size, "--out", out, "--jobs", 2)
    assert rc == 0, err
    r = read_result(out)
    assert r.attrs["windowing"] == "list" and r.attrs["flow_grid"] == "rectified"
    assert r.attrs["rectify_map_file"].endswith("rectify_map.h5")
    with MvsecGT(sim["gt"]) as gt:
        ts = gt.flow_dist_ts
        flows = [gt.flow_dist(i) for i in range(ts.size - 1)]
    assert len(r) == len(flows) >= 5
    np.testing.assert_allclose(r.t0_s, ts[:-1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(r.t1_s, ts[1:], rtol=0, atol=1e-6)
    assert r.status.count("ok") >= len(r) - 1
    # the score, naively: the result's displacement against the GT file's flow_dist, on its nonzero pixels
    rc = main(["evaluate-dsec-flow", "--pred", str(out), "--gt", str(d / "flow"), "--out", str(tmp_path / "m.json")])
    text = capsys.readouterr().out
    assert rc == 0 and f"{len(r)} of {len(r)} GT windows scored" in text
    import json

    m = json.loads((tmp_path / "m.json").read_text())
    ee = []
    for k, flow in enumerate(flows):
        valid = np.any(flow != 0, axis=0)
        disp = r.flow_px_per_s[k].astype(np.float64) * (r.t1_s[k] - r.t0_s[k])
        ee.append(np.hypot(*(disp - flow))[valid])
    ee = np.concatenate(ee)
    # (to DSEC's PNG resolution, 1/256 px per component)
    assert m["pooled"]["epe_px"] == pytest.approx(float(ee.mean()), abs=0.005)
    assert m["pooled"]["1pe_percent"] == pytest.approx(100 * float(np.mean(ee > 1)), abs=0.5)
    gt_speed = np.concatenate([np.hypot(*f)[np.any(f != 0, axis=0)] for f in flows]).mean()
    assert m["pooled"]["epe_px"] < 0.5 * gt_speed  # (the solve found the motion: a zero flow scores gt_speed)
    # a submission for the same windows, named by a test csv's file_index
    csv = tmp_path / "seq.csv"
    rows = [f"{round(a * 1e6)}, {round(b * 1e6)}, {10 * (k + 1)}\n"
            for k, (a, b) in enumerate(zip(ts[:-1], ts[1:], strict=True))]
    csv.write_text("# from_timestamp_us, to_timestamp_us, file_index\n" + "".join(rows))
    assert main(["export-dsec-flow", "--pred", str(out), "--windows", str(csv), "--out", str(tmp_path / "sub")]) == 0
    assert f"{len(r)} flow PNGs" in capsys.readouterr().out
    got, _ = read_flow_png(tmp_path / "sub" / "000010.png")
    np.testing.assert_allclose(got, r.flow_px_per_s[0] * (r.t1_s[0] - r.t0_s[0]), rtol=0, atol=0.5 / 128 + 1e-4)
    assert main(["export-dsec-flow", "--pred", str(out), "--windows", str(csv), "--out", str(tmp_path / "sub")]) == 2
    assert "000010.png exists; pass --overwrite" in capsys.readouterr().err


def test_windows_option_on_an_npz_and_refusals(seq, tmp_path, capsys):
    """--windows on an .npz: the listed spans, each with its events; the options' refusals."""
    x, y, t, p = _moving_events()
    t_us = (t * 1e6).astype(np.int64) + 1_600_000_000_000_000
    npz = tmp_path / "e.npz"
    np.savez(npz, t=t_us, x=x, y=y, p=p, sensor_size=np.array([H, W]))
    spans = [(int(t_us[10]), int(t_us[900])), (int(t_us[500]), int(t_us[2000])), (int(t_us[0]) - 5, int(t_us[0]))]
    stamps = tmp_path / "w.txt"
    stamps.write_text("".join(f"{a}, {b}\n" for a, b in spans))
    rc, _, err = _solve(capsys, npz, "--windows", stamps, "--out", tmp_path / "r.h5")
    assert rc == 0, err
    r = read_result(tmp_path / "r.h5", load_flow=False)
    for k, (a, b) in enumerate(spans):
        assert (round(r.t0_s[k] * 1e6), round(r.t1_s[k] * 1e6)) == (a, b)
        assert r.num_events[k] == np.count_nonzero((t_us >= a) & (t_us < b))
    assert r.status[2] == "too_few_events"
    far = tmp_path / "far.txt"
    far.write_text("1000, 2000\n")
    rc, _, err = _solve(capsys, npz, "--windows", far, "--out", tmp_path / "f.h5")
    assert rc == 2 and "its one window (1000 to 2000 us) holds no event" in err, err
    sim, d, size = seq
    rc, _, err = _solve(capsys, sim["data"], "--windows", stamps, "--out", tmp_path / "m.h5")
    assert rc == 2 and "--windows applies to event files" in err, err
    rc, _, err = _solve(capsys, npz, "--rectify-map", d / "rectify_map.h5", "--method", "rotation", "--calib",
                        sim["calib_dir"], "--out", tmp_path / "g.h5")
    assert rc == 2 and "--rectify-map applies to --method patch" in err, err
    rc, _, err = _solve(capsys, npz, "--rectify-map", d / "rectify_map.h5", "--out", tmp_path / "g.h5")
    assert rc == 2 and f"sensor {H} x {W}" in err, err
    with pytest.raises(SystemExit) as exc:
        _solve(capsys, npz, "--windows", stamps, "--window-ms", "30", "--out", tmp_path / "g.h5")
    assert exc.value.code == 2 and "not allowed with argument --windows" in capsys.readouterr().err


def test_figure_count_without_figures_is_refused(tmp_path, capsys):
    """``--figure-count N`` draws N windows into ``--figures DIR``; without that folder no figure was drawn and
    nothing said so. Refused before any file is read (these need not exist); with ``--figures`` it is taken."""
    args = ["evaluate-dsec-flow", "--pred", str(tmp_path / "r.h5"), "--gt", str(tmp_path / "flow"), "--out",
            str(tmp_path / "s.json")]
    assert main([*args, "--figure-count", "3"]) == 2
    err = capsys.readouterr().err
    assert "cmax: error: --figure-count 3 needs --figures DIR (the folder the windows are drawn in)" in err, err
    assert main([*args, "--figure-count", "3", "--figures", str(tmp_path / "figs")]) == 2
    err = capsys.readouterr().err
    assert "needs --figures" not in err and "no forward_timestamps.txt" in err, err  # (past the options: the GT)
    assert main([*args, "--figure-count", "-1", "--figures", str(tmp_path / "figs")]) == 2
    assert "--figure-count must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists() and not (tmp_path / "figs").exists()


@pytest.mark.parametrize("option", [["--published"], ["--sequences", "zurich_city_11_a"], ["--allow-mixed-protocols"]])
def test_tables_of_dsec_scores_only_refuse_the_mvsec_tables_options(tmp_path, capsys, option):
    """``cmax tables`` of folders holding only DSEC score files printed their table and dropped ``--published`` (the
    paper's MVSEC rows), ``--sequences`` (the MVSEC tables' columns) and ``--allow-mixed-protocols`` (the MVSEC
    evaluations' protocols; the DSEC table has one) without a word; now refused, naming the option. Without them
    the DSEC table is printed."""
    import json

    from eval.tables import DSEC_FLOW_PROTOCOL

    pooled = {"epe_px": 1.0, "1pe_percent": 20.0, "2pe_percent": 10.0, "3pe_percent": 5.0, "ae_deg": 3.0}
    scores = tmp_path / "scores" / "a.json"
    scores.parent.mkdir()
    scores.write_text(json.dumps({"protocol": DSEC_FLOW_PROTOCOL, "method": "patch_flow",
                                  "sequence": "zurich_city_11_a", "pooled": pooled, "window_mean": pooled,
                                  "n_scored": 3, "n_gt_windows": 3}))
    assert main(["tables", str(scores.parent), *option]) == 2
    out, err = capsys.readouterr()
    assert f"cmax: error: {option[0]} applies to the MVSEC tables" in err and "only DSEC score files" in err, err
    assert not out
    assert main(["tables", str(scores.parent)]) == 0
    assert "zurich_city_11_a" in capsys.readouterr().out


def test_figure_with_rectify_map_draws_the_rectified_events(tmp_path, capsys, monkeypatch):
    """``--figure`` with ``--rectify-map``: the flow is on the rectified image, and the figure (and the contrast
    line printed with it) moved the raw events by it, each by the flow of another pixel; now the events drawn are
    those the solver saw, rectified by the map (here a shift of 25 px in x, the events it moves off the image
    dropped)."""
    import h5py

    from tests.eval._figures import solve_figure_sources

    x, y, t, p = _moving_events()
    npz = tmp_path / "e.npz"
    np.savez(npz, t=t, x=x, y=y, p=p, sensor_size=np.array([H, W]))
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    with h5py.File(tmp_path / "rectify_map.h5", "w") as f:
        f["rectify_map"] = np.stack([xs + 25.0, ys], axis=2)
    seen = solve_figure_sources(monkeypatch)
    rc, stdout, err = _solve(capsys, npz, "--rectify-map", tmp_path / "rectify_map.h5", "--window-ms", 30,
                             "--figure", tmp_path / "f.png", "--out", tmp_path / "r.h5")
    assert rc == 0, err
    assert "figure ->" in stdout and (tmp_path / "f.png").is_file()
    r = read_result(tmp_path / "r.h5", load_flow=False)
    assert r.attrs["flow_grid"] == "rectified" and r.ok.any()
    assert np.any(x + 25 > W - 0.5)  # (the map moves some events off the image)
    for source in (seen["figure"], seen["contrast"]):
        for k in range(len(r)):
            i0, i1 = int(r.event_i0[k]), int(r.event_i1[k])
            keep = x[i0:i1] + 25 <= W - 0.5  # (more than half a pixel past the border: dropped)
            ev = source.events(i0, i1)
            np.testing.assert_array_equal(ev.x, x[i0:i1][keep] + 25.0)
            np.testing.assert_array_equal(ev.y, y[i0:i1][keep])
