"""``cmax demo``: the whole job on tiny simulated sequences (tables computed by cmax evaluate, the cache
reused with identical numbers), the MVSEC-folder variant on a simulated folder laid out like MVSEC, bad
input."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import h5py
import pytest

from eval.protocols import EVALUATED_SECTIONS, EvaluatedSection
from eval.simulator import simulate
from learned.train import TrainConfig, train
from scripts.cli import main
from scripts.demo import (
    METHOD_BASELINE,
    METHOD_EGO,
    METHOD_EGODEPTH,
    METHOD_NET,
    METHOD_PATCH,
    METHOD_STEREO,
    METHOD_ZERO,
    DemoError,
    DemoSequence,
    run_demo,
)

SEQS = (DemoSequence("indoor_flying", 1, 0.25, "tiny_indoor", camera_scale=0.5),
        DemoSequence("outdoor_driving", 1, 0.2, "tiny_driving", camera_scale=0.5))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A network checkpoint made by the project's own trainer (two steps: the plumbing, not accuracy)."""
    root = tmp_path_factory.mktemp("ckpt")
    sim = simulate("indoor_flying", root / "sim", duration_s=0.2, seed=5, progress=False, camera_scale=0.5)
    cfg = TrainConfig(num_events=2000, crop=(64, 96), batch_size=2, steps=2, checkpoint_every=2)
    return train(cfg, sim["data"], root / "run", progress=False)["checkpoint"]


@pytest.fixture(scope="module")
def demo_run(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    first = run_demo(out, checkpoint=checkpoint, jobs=1, progress=False, real=False, sequences=SEQS, figures=0)
    return out, first


def _metrics(out):
    files = (out / "eval").rglob("metrics.json")
    return {p.relative_to(out / "eval").as_posix(): json.loads(p.read_text()) for p in files}


def test_demo_tables_hold_every_method_on_every_sequence(demo_run):
    out, first = demo_run
    md = (out / "tables.md").read_text()
    tex = (out / "tables.tex").read_text()
    for method in (METHOD_PATCH, METHOD_EGO, METHOD_STEREO, METHOD_NET, METHOD_ZERO):
        assert method in md and method.replace("_", r"\_") in tex
    for seq in ("tiny_indoor", "tiny_driving"):
        assert seq in md
    assert "ARPE" in md and "dt = 1 frame" in md and "dt = 4 frames" in md
    metrics = _metrics(out)
    # every (sequence, method, dt) was scored by cmax evaluate, and the table shows those numbers
    for seq in ("tiny_indoor", "tiny_driving"):
        for key in ("0_zero_dt1", "1_patch_dt1", "3_network_dt1", "0_zero_dt4", "1_patch_dt4", "2_egomotion_dt4",
                    "2_stereo_dt4", "3_network_dt4"):
            m = metrics[f"{seq}/{key}/metrics.json"]
            assert m["sequence"] == seq and m["sequence_metrics"]["n_windows"] > 0
        patch = metrics[f"{seq}/1_patch_dt4/metrics.json"]["sequence_metrics"]["aee"]
        assert f"{patch:.2f}" in md
        assert "egomotion" in metrics[f"{seq}/2_egomotion_dt4/metrics.json"]
        stereo = metrics[f"{seq}/2_stereo_dt4/metrics.json"]
        assert "egomotion" in stereo
        if "depth" in stereo:  # windows the solve reports ok, with GT depth
            assert f"{stereo['depth']['10']:.2f}" in md
    assert "Average depth error" in md
    # the solver does better than doing nothing on the indoor sequence (the figures are real)
    zero = metrics["tiny_indoor/0_zero_dt4/metrics.json"]["sequence_metrics"]["aee"]
    solved = metrics["tiny_indoor/1_patch_dt4/metrics.json"]["sequence_metrics"]["aee"]
    assert solved < zero
    assert sorted(p.name for p in (out / "figures").glob("*.png")) == sorted(
        f"{s}_dt{d}_comparison.png" for s in ("tiny_indoor", "tiny_driving") for d in (1, 4))
    assert first["sequences"] == ["tiny_indoor", "tiny_driving"]


def test_demo_runs_the_egodepth_network_beside_the_stereo_solver_and_the_baseline(checkpoint, tmp_path):
    ego = DemoSequence("outdoor_driving", 23, 0.3, "tiny_half", camera_scale=0.5)
    res = run_demo(tmp_path, checkpoint=checkpoint, jobs=1, progress=False, real=False, sequences=SEQS[:1],
                   figures=0, egodepth_sequence=ego)
    assert res["sequences"] == ["tiny_indoor", "tiny_half"]
    metrics = _metrics(tmp_path)
    for key in ("0_baseline_dt1", "2_stereo_dt1", "4_egodepth_dt1"):
        m = metrics[f"tiny_half/{key}/metrics.json"]
        assert m["sequence"] == "tiny_half" and m["sequence_metrics"]["n_windows"] > 0
    net = metrics["tiny_half/4_egodepth_dt1/metrics.json"]
    base = metrics["tiny_half/0_baseline_dt1/metrics.json"]
    assert "egomotion" in net and "depth" in net and "egomotion" in base and "depth" in base
    md = (tmp_path / "tables.md").read_text()
    assert METHOD_EGODEPTH in md and METHOD_BASELINE in md and "tiny_half 10 m" in md
    assert f"{net['depth']['10']:.2f}" in md and f"{base['egomotion']['arpe_deg']:.2f}" in md
    # rows in the evaluation folders' order (references, CMax, networks) across the sequences
    dt1 = [line.split(" | ")[1] for line in md.splitlines() if line.startswith("| dt = 1 frame |")]
    assert dt1 == [METHOD_BASELINE, METHOD_ZERO, METHOD_PATCH, METHOD_STEREO, METHOD_NET, METHOD_EGODEPTH]
    # the baseline is the kept training statistics': 18.9 m everywhere
    from cmax.result_file import read_result

    depth = read_result(tmp_path / "runs" / "tiny_half" / "baseline_dt1.h5").extras["depth_m"]
    assert float(depth.min()) == pytest.approx(18.877, abs=1e-3) == float(depth.max())
    with pytest.raises(DemoError, match="has the name of a flow sequence"):
        run_demo(tmp_path / "o", checkpoint=checkpoint, progress=False, real=False, sequences=SEQS[:1],
                 egodepth_sequence=DemoSequence("outdoor_driving", 23, 0.3, "tiny_indoor", camera_scale=0.5))


def test_demo_rerun_reuses_the_cache_with_identical_numbers(demo_run, checkpoint, capsys):
    out, first = demo_run
    before = _metrics(out)
    data = out / "cache" / "custom" / "tiny_indoor" / "tiny_indoor_data.hdf5"
    stamp = data.stat().st_mtime_ns
    capsys.readouterr()
    again = run_demo(out, checkpoint=checkpoint, jobs=1, progress=False, real=False, sequences=SEQS, figures=0)
    said = capsys.readouterr().out
    assert said.count("reusing the cached simulation") == 2
    assert data.stat().st_mtime_ns == stamp
    assert again["tables"] == first["tables"]
    after = _metrics(out)
    assert after.keys() == before.keys()
    for key, m in before.items():
        assert after[key]["sequence_metrics"] == m["sequence_metrics"], key


def test_demo_on_a_folder_laid_out_like_mvsec(checkpoint, tmp_path, capsys):
    root = tmp_path / "mvsec"
    # with MVSEC's fisheye lenses, as the real recordings are (its events on the raw grid)
    sim = simulate("indoor_flying", root, name="indoor_flying1", duration_s=0.25, seed=2, progress=False,
                   camera_scale=0.5, lens="mvsec")
    shutil.move(str(sim["calib_dir"]), str(root / "indoor_flying_calib"))
    out = tmp_path / "out"
    rc = main(["demo", "--mvsec", str(root), "--out", str(out), "--checkpoint", str(checkpoint), "--jobs", "1",
               "--all-windows", "--no-progress"])
    said = capsys.readouterr()
    assert rc == 0, said.err
    assert "skipping outdoor_day1 (missing outdoor_day1_data.hdf5, outdoor_day1_gt.hdf5)" in said.out
    md = (out / "tables.md").read_text()
    assert "indoor_flying1" in md and METHOD_EGO in md and METHOD_NET in md
    assert "Scored on every window (--all-windows), not only MVSEC's evaluated sections." in md
    from cmax.result_file import read_result

    # the calibration folder has rectification maps: the egomotion solvers ran on rectified events
    ego = read_result(out / "runs" / "indoor_flying1" / "egomotion_dt4.h5", load_flow=False)
    assert ego.attrs["rectified_events"] and "ok" in ego.status
    assert not any(s.startswith("error") for s in ego.status), ego.status
    assert not (out / "davis346_flow.h5").exists()  # the real recording belongs to the simulated default
    assert sorted(p.name for p in (out / "figures").glob("*_comparison.png")) == [
        "indoor_flying1_dt1_comparison.png", "indoor_flying1_dt4_comparison.png"]

    # without --all-windows the 0.25 s sequence lies outside indoor_flying1's evaluated section: found before
    # anything is solved, with the flag that helps, and the earlier run's outputs are left alone
    stamp = (out / "tables.md").stat().st_mtime_ns
    with pytest.raises(DemoError, match=r"indoor_flying1 \(.*section.*cmax demo --all-windows scores every window"):
        run_demo(out, mvsec=root, checkpoint=checkpoint, progress=False, jobs=1)
    assert (out / "tables.md").stat().st_mtime_ns == stamp
    # found before any solve, with a note each: a camchain that does not parse (the egomotion solver is
    # skipped), a GT without poses or depth (no row in those tables)
    from scripts.demo import _mvsec_inputs

    camchain = root / "indoor_flying_calib" / "camchain-imucam-indoor_flying1.yaml"
    good = camchain.read_text()
    camchain.write_text("cam0: [garbage\n")
    gt_copy = tmp_path / "gt_copy.hdf5"
    shutil.copyfile(root / "indoor_flying1_gt.hdf5", gt_copy)
    with h5py.File(root / "indoor_flying1_gt.hdf5", "a") as f:
        for key in ("pose", "depth_image_raw", "depth_image_rect"):
            if f"davis/left/{key}" in f:
                del f[f"davis/left/{key}"]
    capsys.readouterr()
    (name, paths), = _mvsec_inputs(root, all_windows=True)
    said = capsys.readouterr().out
    assert name == "indoor_flying1" and paths["calib"] is None
    assert "camchain-imucam-indoor_flying1.yaml:1" in said and "the egomotion solver is skipped for it" in said
    assert "no davis/left/pose, so indoor_flying1 has no row in the egomotion table" in said
    assert "no davis/left/depth_image_raw or depth_image_rect, so indoor_flying1 has no row in the depth table" in said
    camchain.write_text(good)
    shutil.copyfile(gt_copy, root / "indoor_flying1_gt.hdf5")
    # a calibration folder without its camchain: the egomotion solver skipped, with a note
    camchain.unlink()
    capsys.readouterr()
    rc = main(["demo", "--mvsec", str(root), "--out", str(out), "--checkpoint", str(checkpoint), "--jobs", "1",
               "--all-windows", "--no-progress"])
    said = capsys.readouterr()
    assert rc == 0, said.err
    assert "indoor_flying1: " in said.out and "expected one camchain*.yaml" in said.out
    assert "the egomotion solver is skipped for it" in said.out
    assert "replacing the evaluations, tables and comparison figures of an earlier run" in said.out
    assert METHOD_EGO not in (out / "tables.md").read_text()
    # an unreadable GT file: named before anything is solved
    (root / "indoor_flying1_gt.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DemoError, match=r"indoor_flying1 \(.*indoor_flying1_gt.hdf5"):
        run_demo(tmp_path / "o5", mvsec=root, checkpoint=checkpoint, progress=False, all_windows=True)
    assert not (tmp_path / "o5").exists()


def _mvsec_folder(root, duration_s=0.25):
    """A folder laid out like MVSEC: indoor_flying1 (MVSEC's fisheye lenses, half scale) and its
    ``indoor_flying_calib/``."""
    sim = simulate("indoor_flying", root, name="indoor_flying1", duration_s=duration_s, seed=2, progress=False,
                   camera_scale=0.5, lens="mvsec")
    shutil.move(str(sim["calib_dir"]), str(root / "indoor_flying_calib"))
    return root


#: indoor_flying1's evaluated section in the demo_on_a_section run: GT frames 0:3 of its 0.25 s (MVSEC's
#: 60:1340 lies beyond a short file)
SHORT_SECTION = EvaluatedSection("indoor_flying1", "gt_frames", 0, 3)


@pytest.fixture(scope="module")
def demo_on_a_section(checkpoint, tmp_path_factory):
    """``run_demo --mvsec`` scoring indoor_flying1's evaluated section (:data:`SHORT_SECTION`), without
    --all-windows: ``{"root": the folder, "out", "drawn": the (t0, t1) each comparison figure drew, "section":
    (t_start, t_end), "said": what the demo printed}``."""
    import eval.figures_compare as compare

    base = tmp_path_factory.mktemp("demo_section")
    root, out = _mvsec_folder(base / "mvsec"), base / "out"
    drawn = []
    real = compare.propagate_flow_gt

    def spy(ts, flow, t0, t1, *args, **kwargs):
        drawn.append((t0, t1))
        return real(ts, flow, t0, t1, *args, **kwargs)

    said = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(said):
        mp.setitem(EVALUATED_SECTIONS, "indoor_flying1", SHORT_SECTION)
        mp.setattr(compare, "propagate_flow_gt", spy)
        run_demo(out, mvsec=root, checkpoint=checkpoint, progress=False, jobs=1, figures=0)
    with h5py.File(root / "indoor_flying1_gt.hdf5", "r") as f:
        ts = f["davis/left/flow_dist_ts"][:]
    return {"root": root, "out": out, "drawn": drawn, "section": (float(ts[0]), float(ts[3])),
            "said": said.getvalue()}


def test_demo_mvsec_comparison_figures_draw_a_window_of_the_evaluated_section(demo_on_a_section):
    """The side-by-side figures draw a window that the tables score: one inside the evaluated section (they
    drew the middle of the whole recording, on real outdoor_day1 a hundred seconds before its section)."""
    out, drawn, (s0, s1) = (demo_on_a_section[k] for k in ("out", "drawn", "section"))
    assert sorted(p.name for p in (out / "figures").glob("*_comparison.png")) == [
        "indoor_flying1_dt1_comparison.png", "indoor_flying1_dt4_comparison.png"]
    assert len(drawn) == 2
    for t0, t1 in drawn:
        assert s0 <= t0 and t1 <= s1, (drawn, s0, s1)
    scored = {json.loads(p.read_text())["dt"]: json.loads(p.read_text())["windows"]
              for p in (out / "eval" / "indoor_flying1").glob("1_patch_dt*/metrics.json")}
    for (t0, _), dt in zip(drawn, (1, 4), strict=True):  # a window the table's cell averages
        assert any(w["status"] == "ok" and w["t0_s"] == t0 for w in scored[dt]), (dt, t0)


def test_demo_a_comparison_figure_that_cannot_be_drawn_is_a_note(demo_on_a_section, tmp_path, capsys):
    """A method that flagged every window leaves no window to draw: the demo says so and goes on to the
    tables (the FigureError was a traceback, after every solve and evaluation, and no tables were written)."""
    import numpy as np

    from cmax.result_file import ResultWriter, WindowRecord, read_result
    from scripts.demo import _comparison_figures

    out, root = demo_on_a_section["out"], demo_on_a_section["root"]
    runs = out / "runs" / "indoor_flying1"
    src = read_result(runs / "patch_dt1.h5", load_flow=False)
    flagged = tmp_path / "flagged_dt1.h5"
    with ResultWriter(flagged, len(src), src.sensor_size, dict(src.attrs)) as writer:
        for k in range(len(src)):
            writer.write(k, WindowRecord(float(src.t0_s[k]), float(src.t1_s[k]),
                                         np.zeros((2, *src.sensor_size), np.float32), float("nan"), float("nan"),
                                         0.0, 0, int(src.num_events[k]), "flagged: too_few_events"))
    paths = {"data": root / "indoor_flying1_data.hdf5", "gt": root / "indoor_flying1_gt.hdf5", "section": None}
    capsys.readouterr()
    written = _comparison_figures(tmp_path, "indoor_flying1", paths, {
        (METHOD_PATCH, 1): flagged, (METHOD_NET, 1): runs / "network_dt1.h5", (METHOD_NET, 4): runs / "network_dt4.h5"})
    said = capsys.readouterr().out
    assert written == [tmp_path / "figures" / "indoor_flying1_dt4_comparison.png"] and written[0].is_file()
    assert ("cmax demo: note: indoor_flying1, dt = 1: no comparison figure (no window solved by every method and "
            "covered by the GT); the tables are unaffected") in said


def test_demo_mvsec_tables_say_which_section_of_each_sequence_they_score(demo_on_a_section, capsys):
    """Without --all-windows the tables name each sequence's evaluated section (they said nothing of what was
    scored), and files that end inside it (a short or cut download) are named, before anything is solved,
    with the part that is scored."""
    from scripts.demo import _mvsec_inputs

    out, root = demo_on_a_section["out"], demo_on_a_section["root"]
    said = ("Scored on MVSEC's evaluated sections: indoor_flying1 GT frames 0:3 (0.00-0.15 s after its first "
            "event).")
    assert said in (out / "tables.md").read_text()
    assert f"% {said}" in (out / "tables.tex").read_text()
    assert "hold only" not in demo_on_a_section["said"]
    # a section past the files' end (MVSEC's own stops at GT frame 1340, 67 s in)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(EVALUATED_SECTIONS, "indoor_flying1", EvaluatedSection("indoor_flying1", "gt_frames", 2, 1340))
        capsys.readouterr()
        (name, paths), = _mvsec_inputs(root)
    note = capsys.readouterr().out
    with h5py.File(root / "indoor_flying1_data.hdf5", "r") as f:
        t = f["davis/left/events"][:, 2]
    held = f"0.10-{t[-1] - t[0]:.2f} s after its first event"
    assert (f"cmax demo: note: indoor_flying1: its evaluated section is GT frames 2:1340 (from 0.10 s after its "
            f"first event), but its files end inside it (events at {t[-1] - t[0]:.2f} s, GT flow at 0.25 s after its "
            f"first event): only {held} is scored") in note
    assert paths["section_said"] == ("indoor_flying1 GT frames 2:1340 (from 0.10 s after its first event), of "
                                     f"which its files hold only {held}")


def test_demo_mvsec_rectifies_with_maps_computed_from_a_calibration_without_map_files(demo_on_a_section, tmp_path,
                                                                                       capsys):
    """A calibration folder with the camchain and no map files: the egomotion solvers rectify the events with
    maps computed from the calibration, as cmax solve --rectify does (the demo ran them on the raw fisheye
    pixels, where cmax solve itself says to pass --rectify: ARPE 43 deg against 27 with the maps, on a 0.3 s
    simulated indoor_flying1). A calibration whose maps cannot be computed keeps the raw pixels, with a note."""
    from scripts.demo import _mvsec_inputs

    root = tmp_path / "mvsec"
    shutil.copytree(demo_on_a_section["root"], root)
    for p in (root / "indoor_flying_calib").glob("*_map.txt"):
        p.unlink()
    capsys.readouterr()
    (name, paths), = _mvsec_inputs(root, all_windows=True)
    said = capsys.readouterr().out
    assert paths["calib"] == root / "indoor_flying_calib" and paths.get("rectify") is True
    assert (f"cmax demo: note: indoor_flying1: {root / 'indoor_flying_calib'} holds no rectification maps; the "
            "egomotion solvers rectify its events with maps computed from the calibration") in said
    # the solve the demo then runs: on events rectified with the computed maps
    out = tmp_path / "ego.h5"
    assert main(["solve", str(paths["data"]), "--dt", "4", "--method", "egomotion", "--calib", str(paths["calib"]),
                 "--out", str(out), "--rectify", "--no-progress"]) == 0
    from cmax.result_file import read_result

    ego = read_result(out, load_flow=False)
    assert ego.attrs["rectified_events"] and ego.attrs["rectification_maps"] == "computed from the calibration"
    # distortion coefficients that cannot be inverted over the sensor: no maps, the raw pixels, a note
    camchain = next((root / "indoor_flying_calib").glob("camchain-*.yaml"))
    text = camchain.read_text()
    start = text.index("distortion_coeffs")
    end = text.index("]", start)
    # (k1 = -5: theta_d stops increasing at 0.26 rad, reaching 0.17, well inside the sensor's raw radii; the
    # (5, -9, 9, -9) first used here has an inverse over the sensor, which the bracketed undistortion finds)
    camchain.write_text(text[:start] + "distortion_coeffs: [-5.0, 0.0, 0.0, 0.0" + text[end:])
    capsys.readouterr()
    (name, paths), = _mvsec_inputs(root, all_windows=True)
    said = capsys.readouterr().out
    assert paths["calib"] is not None and not paths.get("rectify")
    assert "cannot be inverted" in said and "(no --rectify)" in said


def test_demo_an_evaluation_that_scores_no_window_is_a_note(demo_on_a_section, tmp_path, capsys):
    """An evaluated section that no dt = 4 window fits in (files ending just inside it), or a method that
    flagged every window there: cmax evaluate scores nothing and exits with status 1; the demo says so and
    the tables are written without those cells (the demo failed, after every solve, with no tables)."""
    from scripts.demo import _evaluate, _mvsec_inputs, _tables

    root, out = demo_on_a_section["root"], demo_on_a_section["out"]
    with pytest.MonkeyPatch.context() as mp:  # 0.05-0.15 s: two dt = 1 windows, no 0.125 s dt = 4 window
        mp.setitem(EVALUATED_SECTIONS, "indoor_flying1", EvaluatedSection("indoor_flying1", "gt_frames", 1, 3))
        (name, paths), = _mvsec_inputs(root)
        runs = out / "runs" / name
        capsys.readouterr()
        for dt in (1, 4):
            _evaluate(name, paths, runs / f"patch_dt{dt}.h5", dt, METHOD_PATCH, tmp_path / "eval" / name /
                      f"1_patch_dt{dt}", False, False, 0)
    said = capsys.readouterr().out
    folder = tmp_path / "eval" / name / "1_patch_dt4"
    assert (f"cmax demo: note: {METHOD_PATCH} on indoor_flying1, dt = 4: no window could be scored (the statuses "
            f"are above and in {folder / 'metrics.json'}); its cells in the tables are empty") in said
    assert "dt = 1: no window" not in said
    assert json.loads((folder / "metrics.json").read_text())["flow_not_evaluated"]["status_counts"] == {
        "outside_section": 5}
    table = _tables(tmp_path, [name])
    # (the dt = 4 row's cells are '-', and the caption says why: cmax tables keeps an evaluation that scored nothing)
    assert f"| dt = 1 frame | {METHOD_PATCH} |" in table and f"| dt = 4 frames | {METHOD_PATCH} | - | - |" in table
    assert "A '-' cell: evaluated, no window scored (outside_section 5)" in table


def test_demo_mvsec_data_without_frame_windows_is_skipped_before_anything_is_solved(demo_on_a_section, tmp_path,
                                                                                    capsys):
    """A data file without the grayscale frames' times, or with too few frames for a dt = 4 window, is skipped
    with the reason at the input check, and the other sequences run (cmax solve failed on it, after the
    sequences before it were solved, and the demo stopped without tables)."""
    import numpy as np

    from scripts.demo import _mvsec_inputs

    root = tmp_path / "mvsec"
    shutil.copytree(demo_on_a_section["root"], root)
    for kind in ("data", "gt"):  # a second, complete sequence
        shutil.copyfile(root / f"indoor_flying1_{kind}.hdf5", root / f"indoor_flying2_{kind}.hdf5")
    with h5py.File(root / "indoor_flying1_data.hdf5", "a") as f:
        del f["davis/left/image_raw_ts"]
    capsys.readouterr()
    assert [name for name, _ in _mvsec_inputs(root, all_windows=True)] == ["indoor_flying2"]
    said = capsys.readouterr().out
    assert (f"skipping outdoor_day1 (missing outdoor_day1_data.hdf5, outdoor_day1_gt.hdf5); indoor_flying1 "
            f"({root / 'indoor_flying1_data.hdf5'}: davis/left/image_raw_ts: missing key (the solvers' frame "
            "windows))") in said
    with h5py.File(root / "indoor_flying2_data.hdf5", "a") as f:
        g = f["davis/left"]
        ts, inds = g["image_raw_ts"][:4], g["image_raw_event_inds"][:4]
        for key, value in (("image_raw_ts", ts), ("image_raw_event_inds", inds), ("image_raw", g["image_raw"][:4])):
            del g[key]
            g.create_dataset(key, data=np.asarray(value))
    with pytest.raises(DemoError, match=r"indoor_flying2 \(.*indoor_flying2_data.hdf5: davis/left/image_raw_ts "
                                        r"holds 4 grayscale frames, fewer than the 5 of a dt = 4 window\)"):
        _mvsec_inputs(root, all_windows=True)


def test_demo_bad_input(checkpoint, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DemoError, match="none of outdoor_day1, indoor_flying1.*missing indoor_flying1_data.hdf5"):
        run_demo(tmp_path / "o1", mvsec=empty, checkpoint=checkpoint, progress=False)
    with pytest.raises(DemoError, match="no such folder"):
        run_demo(tmp_path / "o2", mvsec=tmp_path / "nowhere", checkpoint=checkpoint, progress=False)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DemoError, match="afile: not a folder"):
        run_demo(tmp_path / "o2", mvsec=tmp_path / "afile", checkpoint=checkpoint, progress=False)
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
    with pytest.raises(DemoError, match="does not exist"):
        run_demo(tmp_path / "o3", checkpoint=tmp_path / "missing.pt", progress=False)
    rc = main(["demo", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o4")])
    assert rc == 2 and "cmax: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    assert "--mvsec" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "demo" in capsys.readouterr().out


def test_an_interrupted_step_leaves_the_message_to_the_demo(tmp_path, capsys, monkeypatch):
    import scripts.cli
    from scripts.demo import _cmax

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(scripts.cli, "load_results", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _cmax(["tables", str(tmp_path)], "the tables")
    assert "cmax: interrupted" not in capsys.readouterr().err  # not the step's own advice (e.g. a --resume)
    assert scripts.cli.main(["tables", str(tmp_path)]) == 130  # run alone, it says what it kept
    assert "cmax: interrupted; nothing was written" in capsys.readouterr().err


def test_a_ctrl_c_that_came_back_as_another_error_is_an_interrupt(tmp_path, capsys, monkeypatch):
    import scripts.cli

    def kernel(*args, **kwargs):  # numba hands a Ctrl-C inside a kernel back as this SystemError
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise SystemError("CPUDispatcher(<function k>) returned a result with an exception set")  # noqa: B904

    monkeypatch.setattr(scripts.cli, "load_results", kernel)
    assert scripts.cli.main(["tables", str(tmp_path)]) == 130
    assert "cmax: interrupted; nothing was written" in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):
        scripts.cli.main(["tables", str(tmp_path)], nested=True)

    def bug(*args, **kwargs):
        raise SystemError("a bug")

    monkeypatch.setattr(scripts.cli, "load_results", bug)
    with pytest.raises(SystemError, match="a bug"):  # not an interrupt: its traceback is kept
        scripts.cli.main(["tables", str(tmp_path)])


def test_the_steps_of_a_sequence_and_the_options_they_are_given(tmp_path, monkeypatch):
    """Which subcommands a sequence runs, with which windows and event counts (the slow demo tests only see the
    tables these make): the patch solver's dt = 1 on 15,000 events at least (dt = 4 on its own), the network on
    15,000 events indoors at dt = 1 and 30,000 otherwise, the egomotion solvers only with a calibration and the
    stereo one only with right-camera events; each result is evaluated under its (method, dt)."""
    import scripts.demo as demo

    calls, evaluated = [], {}
    monkeypatch.setattr(demo, "_cmax", lambda args, what, allowed=(0,): calls.append(list(args)) or 0)
    monkeypatch.setattr(demo, "_zero_result", lambda like, out: out)
    monkeypatch.setattr(demo, "_evaluate_all", lambda name, paths, results, *rest: evaluated.update(results))

    def option(args, name):
        return args[args.index(name) + 1] if name in args else None

    for name, calib, right in (("sim_indoor_flying", tmp_path / "calib", True),
                               ("sim_outdoor_driving", tmp_path / "calib", False), ("indoor_flying1", None, True)):
        calls.clear()
        evaluated.clear()
        monkeypatch.setattr(demo, "_has_right_events", lambda data, right=right: right)
        out = tmp_path / name
        results = demo._run_sequence(name, {"data": tmp_path / "d.hdf5", "calib": calib}, out, tmp_path / "c.pt", 3,
                                     False, False, 1)
        solves = [a for a in calls if a[0] == "solve"]
        patch = {option(a, "--dt"): a for a in solves if option(a, "--method") is None}
        assert option(patch["1"], "--min-window-events") == "15000" and "--min-window-events" not in patch["4"]
        assert all(option(a, "--jobs") == "3" and "--no-progress" in a for a in solves)
        methods = sorted(option(a, "--method") for a in solves if option(a, "--method"))
        assert methods == (["egomotion", "stereo-egomotion"] if calib and right else ["egomotion"] if calib else [])
        assert all(option(a, "--dt") == "4" and option(a, "--calib") == str(calib) for a in solves
                   if option(a, "--method"))
        nets = {option(a, "--dt"): option(a, "--num-events") for a in calls if a[0] == "predict"}
        assert nets == {"1": "15000" if name.startswith("sim_indoor") or name == "indoor_flying1" else "30000",
                        "4": "30000"}
        expected = {(demo.METHOD_PATCH, 1), (demo.METHOD_PATCH, 4), (demo.METHOD_ZERO, 1), (demo.METHOD_ZERO, 4),
                    (demo.METHOD_NET, 1), (demo.METHOD_NET, 4)}
        expected |= {(demo.METHOD_EGO, 4)} if calib else set()
        expected |= {(demo.METHOD_STEREO, 4)} if calib and right else set()
        assert set(results) == expected and evaluated == results
        assert results[(demo.METHOD_PATCH, 1)] == out / "runs" / name / "patch_dt1.h5"


def test_an_evaluation_step_is_given_the_windows_figures_and_dt_asked_for(tmp_path, monkeypatch, capsys):
    """``--all-windows`` and the figure count reach ``cmax evaluate``; its status 1 (no window scored) is a note,
    not a failure."""
    import scripts.demo as demo

    calls = []
    monkeypatch.setattr(demo, "_cmax", lambda args, what, allowed=(0,): calls.append((list(args), allowed)) or 1)
    paths = {"data": tmp_path / "d.hdf5", "gt": tmp_path / "g.hdf5"}
    for all_windows in (True, False):
        calls.clear()
        demo._evaluate("seq", paths, tmp_path / "p.h5", 4, demo.METHOD_PATCH, tmp_path / "ev", False, all_windows, 2)
        (args, allowed), = calls
        assert args[:1] == ["evaluate"] and ("--all-windows" in args) == all_windows and "--no-progress" in args
        assert args[args.index("--dt") + 1] == "4" and args[args.index("--figures") + 1] == "2"
        assert args[args.index("--sequence") + 1] == "seq" and 1 in allowed
    assert "no window could be scored" in capsys.readouterr().out
