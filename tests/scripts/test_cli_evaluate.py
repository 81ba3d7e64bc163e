"""``cmax evaluate``, ``cmax tables`` and ``cmax simulate``: end to end, output, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cmax.mvsec import MvsecData
from eval.mvsec_gt import MvsecGT
from scripts.cli import main
from tests.eval.test_evaluate import PNG, V, body_velocities, make_pred, make_sequence


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture
def evaluated(tmp_path, capsys):
    seq = make_sequence(tmp_path)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([1.0, 0]) / (t1 - t0))
    out = tmp_path / "eval_ours"
    rc, stdout, err = cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred,
                          "--dt", 1, "--out", out, "--no-progress", "--method", "ours",
                          "--sequence", "indoor_flying1", "--all-windows", "--figures", 1)
    return seq, pred, out, rc, stdout, err


def test_evaluate_end_to_end(evaluated):
    seq, pred, out, rc, stdout, err = evaluated
    assert rc == 0, err
    assert "ours on indoor_flying1, dt = 1, protocol standard: AEE 1.000 px, 0.00 % outliers over 16 of 16" \
        in stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "ours" and m["sequence_metrics"]["aee"] == pytest.approx(1.0, abs=1e-3)
    assert (out / m["figures"][0]).read_bytes()[:8] == PNG


def test_evaluate_prints_the_egomotion_means_and_medians(tmp_path, capsys):
    seq = make_sequence(tmp_path)
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    w, v = body_velocities(windows)
    v[3] = v[3] + 0.5 * np.linalg.norm(v[3]) * np.array([0.0, 0.0, 1.0])  # one window's direction off
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V,
                     extras={"angular_velocity_rad_per_s": w, "linear_velocity": v})
    rc, stdout, err = cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1,
                          "--out", tmp_path / "ev", "--no-progress", "--all-windows", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    e = m["egomotion"]
    assert e["arpe_deg"] > 1.0 and e["arpe_median_deg"] < 1e-3  # the mean is the off window's, the median not
    assert (f"egomotion: ARPE {e['arpe_deg']:.3f} deg, ARRE {e['arre_rad']:.5f} rad (angle norm) over 16 windows; "
            f"medians {e['arpe_median_deg']:.3f} deg, {e['arre_median_rad']:.5f} rad") in stdout
    assert max(m["windows"], key=lambda r: r["arpe_deg"])["k"] == 3


def test_evaluate_says_when_the_result_holds_part_of_the_data_windows(tmp_path, capsys):
    """A result of 2 of the data's 16 frame windows scored "over 2 of 2 windows", as a whole one would; the
    data's count is now in metrics.json and the summary says it."""
    seq = make_sequence(tmp_path)
    with MvsecData(seq["data"]) as d:
        windows = d.frame_windows(1)
    part = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V, windows=windows[:2])
    whole = make_pred(tmp_path / "w.h5", seq["data"], 1, lambda k, t0, t1: V)
    for pred, said in ((part, True), (whole, False)):
        rc, stdout, err = cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1,
                              "--out", tmp_path / pred.stem, "--no-progress", "--figures", 0)
        assert rc == 0, err
        assert ("the result holds 2 of the data's 16 frame windows" in stdout) == said
        assert ("the result holds" in stdout) == said  # (a whole one is not said to hold 16 of the 16)
        m = json.loads((tmp_path / pred.stem / "metrics.json").read_text())
        assert m["sequence_metrics"]["n_data_frame_windows"] == 16

def test_tables_prints_the_method_row(evaluated, tmp_path, capsys):
    _, _, out, rc, _, _ = evaluated
    assert rc == 0
    rc, stdout, err = cli(capsys, "tables", out)
    assert rc == 0, err
    row = next(line for line in stdout.splitlines() if "| ours |" in line)
    assert row == "| dt = 1 frame | ours | - | - | 1.00 | 0.0 | - | - | - | - |"
    assert "(published)" not in stdout
    rc, stdout, err = cli(capsys, "tables", out, "--published", "--format", "latex", "--out", tmp_path / "t.tex")
    assert rc == 0
    assert r"ours & - & - & 1.00 & 0.0" in stdout and "Zhu et al. 2019 (published)" in stdout
    assert (tmp_path / "t.tex").read_text() == stdout
    assert "(replaced)" not in err
    rc, again, err = cli(capsys, "tables", out, "--out", tmp_path / "t.tex")  # markdown over the LaTeX file
    assert rc == 0 and err.strip().endswith("t.tex (replaced)") and (tmp_path / "t.tex").read_text() == again


def test_tables_out_is_never_an_evaluation_it_reads(evaluated, capsys):
    """``--out`` naming a metrics.json the tables are made from is refused: the table replaced the evaluation
    (and the folder could not be tabulated again)."""
    _, _, out, rc, _, _ = evaluated
    assert rc == 0
    before = (out / "metrics.json").read_text()
    for source in (out, out / "metrics.json"):
        rc, stdout, err = cli(capsys, "tables", source, "--out", out / "metrics.json")
        assert rc == 2 and "is one of the metrics.json files the tables are made from" in err and not stdout
    assert (out / "metrics.json").read_text() == before

def test_tables_other_sequences(tmp_path, capsys):
    seq = make_sequence(tmp_path)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([0, 2.0]) / (t1 - t0))
    assert cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1,
               "--out", tmp_path / "ev", "--no-progress", "--figures", 0)[0] == 0
    rc, stdout, err = cli(capsys, "tables", tmp_path / "ev")
    assert rc == 0 and "| toy |" not in stdout and "not in the paper's columns" in err and "seq" in err
    rc, stdout, _ = cli(capsys, "tables", tmp_path / "ev", "--sequences", "seq")
    assert rc == 0 and "| dt = 1 frame | toy | 2.00 | 0.0 |" in stdout


def test_tables_published_needs_a_column_of_the_papers(tmp_path, capsys):
    """``--published`` with ``--sequences`` none of which the paper's rows are of: the rows were dropped without a
    word (the caption still said "Published rows: ..."); now refused, naming both options. With one of the paper's
    sequences among the columns the published rows are shown."""
    seq = make_sequence(tmp_path)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V + np.array([0, 2.0]) / (t1 - t0))
    assert cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1,
               "--out", tmp_path / "ev", "--no-progress", "--figures", 0)[0] == 0
    rc, stdout, err = cli(capsys, "tables", tmp_path / "ev", "--sequences", "seq", "--published")
    assert rc == 2 and not stdout, (stdout, err)
    assert "cmax: error: --published adds the paper's rows, which are of " in err and "indoor_flying1" in err, err
    assert "none of them is a --sequences column (seq)" in err, err
    rc, stdout, err = cli(capsys, "tables", tmp_path / "ev", "--sequences", "seq", "indoor_flying1", "--published")
    assert rc == 0, err
    assert "| dt = 1 frame | toy | 2.00 | 0.0 |" in stdout and "| Zhu et al. 2019 (published) |" in stdout, stdout


def test_evaluate_resume_and_protocol(evaluated, capsys):
    seq, pred, out, *_ = evaluated
    base = ["evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1, "--out", out,
            "--no-progress", "--method", "ours", "--sequence", "indoor_flying1", "--all-windows",
            "--figures", 0]
    rc, stdout, _ = cli(capsys, *base, "--resume")
    assert rc == 0 and "AEE 1.000 px" in stdout
    other = [a if a != "indoor_flying1" else "indoor_flying2" for a in base]
    rc, _, err = cli(capsys, *other, "--resume")
    assert rc == 2 and err.startswith("cmax: error:") and "cannot resume" in err and "sequence" in err
    rc, _, err = cli(capsys, *base, "--protocol", "evflownet")  # its 256 x 256 crop exceeds 30 x 40
    assert rc == 2 and "does not fit a 30x40 frame" in err


def test_evaluate_protocol_set_changes_and_names_the_protocol(evaluated, tmp_path, capsys):
    """``--protocol-set FIELD=VALUE`` scores under the changed preset (MVSEC.md's variants from the command line):
    every pixel's EE is 1 px, so a 0.5 px threshold makes 100 % outliers; the protocol is renamed, so that
    ``cmax tables`` will not put it beside the preset's results; bad items name themselves."""
    seq, pred, out, *_ = evaluated
    base = ["evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--dt", 1, "--no-progress",
            "--method", "strict", "--sequence", "indoor_flying1", "--all-windows", "--figures", 0]
    rc, stdout, err = cli(capsys, *base, "--out", tmp_path / "strict", "--protocol-set", "outlier_px=0.5",
                          "--protocol-set", "valid_gt=both_nonzero")
    assert rc == 0, err
    name = "standard+valid_gt=both_nonzero+outlier_px=0.5"
    assert f"protocol {name}: AEE 1.000 px, 100.00 % outliers over 16 of 16" in stdout
    m = json.loads((tmp_path / "strict" / "metrics.json").read_text())
    assert m["protocol"]["name"] == name and m["protocol"]["outlier_px"] == 0.5
    assert m["protocol"]["valid_gt"] == "both_nonzero" and m["protocol"]["hood_row"] == 193  # the rest: the preset's
    rc, _, err = cli(capsys, "tables", out, tmp_path / "strict")
    assert rc == 2 and "different protocols" in err and name in err
    rc, stdout, err = cli(capsys, *base, "--out", tmp_path / "named", "--protocol-set", "outlier_px=0.5",
                          "--protocol-set", "name=strict")
    assert rc == 0 and "protocol strict: AEE 1.000 px, 100.00 % outliers" in stdout
    for item, why in (("foo=1", "FlowProtocol has no field 'foo'"), ("event_mask=bogus", "event_mask='bogus'"),
                      ("outlier_px", "expected FIELD=VALUE"), ("name=", "must not be empty")):
        rc, _, err = cli(capsys, *base, "--out", tmp_path / "bad", "--protocol-set", item)
        assert rc == 2 and why in err and not (tmp_path / "bad").exists(), (item, err)


def test_protocol_set_names_read_as_text_and_a_setting_of_the_presets_value_changes_no_name():
    """``--protocol-set name=2019`` names the protocol "2019" (the text, not the number a literal reads as); an item
    that sets a field to the preset's own value changes nothing, so the name stays the preset's; the last item of
    a field wins."""
    from scripts.cli import _protocol_with_settings

    assert _protocol_with_settings("standard", []) == "standard"
    named = _protocol_with_settings("standard", ["name=2019", "outlier_px=0.5"])
    assert named.name == "2019" and named.outlier_px == 0.5
    same = _protocol_with_settings("standard", ["outlier_px=3.0"])
    assert same.name == "standard" and same.outlier_px == 3.0
    last = _protocol_with_settings("standard", ["outlier_px=0.5", "outlier_px=2"])
    assert last.name == "standard+outlier_px=2" and last.outlier_px == 2


def test_an_earlier_evaluation_of_other_inputs_is_kept_unless_overwrite(evaluated, tmp_path, capsys):
    seq, pred, out, rc, _, _ = evaluated
    assert rc == 0
    first = json.loads((out / "metrics.json").read_text())
    assert first["figures"] and all((out / f).is_file() for f in first["figures"])
    other = make_pred(tmp_path / "other.h5", seq["data"], 1, lambda k, t0, t1: V)
    args = ["evaluate", "--data", seq["data"], "--gt", seq["gt"], "--dt", 1, "--out", out, "--no-progress",
            "--all-windows"]
    rc, _, err = cli(capsys, *args, "--pred", other, "--figures", 0)
    assert rc == 2 and "holds an evaluation of other inputs (its pred differs)" in err and "--overwrite" in err
    assert json.loads((out / "metrics.json").read_text()) == first
    # --resume without parts to resume is a new run there: refused the same way
    shutil.rmtree(out / ".evaluate_parts")
    rc, _, err = cli(capsys, *args, "--pred", other, "--figures", 0, "--resume")
    assert rc == 2 and "holds an evaluation of other inputs" in err
    assert json.loads((out / "metrics.json").read_text()) == first
    # the same inputs again: replaced without asking (nothing is lost), its figures drawn again
    rc, _, err = cli(capsys, *args, "--pred", pred, "--method", "ours", "--sequence", "indoor_flying1",
                     "--figures", 1)
    assert rc == 0, err
    again = json.loads((out / "metrics.json").read_text())["figures"]
    assert again == first["figures"] and all((out / f).is_file() for f in again)
    # --overwrite replaces it, and the earlier figures go with it (once the new evaluation is written)
    rc, stdout, err = cli(capsys, *args, "--pred", other, "--overwrite", "--figures", 0)
    assert rc == 0 and "AEE 0.000 px" in stdout, err
    assert json.loads((out / "metrics.json").read_text())["files"]["pred"] == str(other.resolve())
    assert not any((out / f).exists() for f in first["figures"]) and (out / "metrics.json").is_file()
    rc, _, err = cli(capsys, *args, "--pred", other, "--overwrite", "--resume")
    assert rc == 2 and "exclude each other" in err


def test_an_overwrite_stopped_while_drawing_keeps_the_earlier_evaluation_whole(evaluated, tmp_path,
                                                                                           capsys, monkeypatch):
    import eval.evaluate as ev

    seq, pred, out, rc, _, _ = evaluated
    assert rc == 0 and (out / "metrics.json").is_file()
    other = make_pred(tmp_path / "other.h5", seq["data"], 1, lambda k, t0, t1: V)
    args = ["evaluate", "--data", seq["data"], "--gt", seq["gt"], "--dt", 1, "--out", out, "--no-progress",
            "--all-windows", "--pred", other, "--figures", 1]
    real = ev._window_figures

    def stopped(*a, **k):
        real(*a, **k)  # the new figures are drawn over the earlier ones ...
        raise KeyboardInterrupt  # ... and the run stops before its metrics.json

    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    figures = {p.name: p.read_bytes() for p in (out / "figures").iterdir()}
    monkeypatch.setattr(ev, "_window_figures", stopped)
    rc, _, err = cli(capsys, *args, "--overwrite")
    assert rc == 130 and "run again with --resume" in err
    # the earlier evaluation is whole: its metrics.json and its own figures, nothing drawn over them
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert {p.name: p.read_bytes() for p in (out / "figures").iterdir()} == figures
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]  # no drawing folder left behind
    monkeypatch.setattr(ev, "_window_figures", real)
    rc, stdout, err = cli(capsys, *args, "--resume")
    assert rc == 0 and "AEE 0.000 px" in stdout, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["files"]["pred"] == str(other.resolve()) and all((out / f).is_file() for f in m["figures"])


def test_a_full_disk_at_the_new_metrics_keeps_the_earlier_evaluation_whole(evaluated, tmp_path, capsys,
                                                                          monkeypatch):
    import errno

    import eval.evaluate as ev

    seq, pred, out, rc, _, _ = evaluated
    assert rc == 0
    other = make_pred(tmp_path / "other.h5", seq["data"], 1, lambda k, t0, t1: V)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and ".evaluate" not in str(p)}

    real = ev._json_text

    def full(obj):  # the disk fills as the new metrics.json is written
        if isinstance(obj, dict) and "figures" in obj:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(obj)

    monkeypatch.setattr(ev, "_json_text", full)
    rc, _, err = cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--dt", 1, "--out", out,
                     "--no-progress", "--all-windows", "--pred", other, "--figures", 1, "--overwrite")
    assert rc == 2 and "No space left on device writing" in err and "metrics.json" in err
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and ".evaluate" not in str(p)}
    assert after == before  # the new figures were not moved in: the metrics failed first


def test_evaluate_no_name_check_takes_files_named_for_other_sequences(tmp_path, capsys):
    """Data and GT whose names give two sequences are refused, naming ``--no-name-check``, which takes them."""
    seq = make_sequence(tmp_path)
    gt = tmp_path / "renamed_gt.hdf5"
    shutil.copy(seq["gt"], gt)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    args = ["evaluate", "--data", seq["data"], "--gt", gt, "--pred", pred, "--dt", 1, "--no-progress", "--figures", 0]
    rc, _, err = cli(capsys, *args, "--out", tmp_path / "checked")
    assert rc == 2 and "the files name different sequences" in err and "--no-name-check" in err, err
    rc, stdout, err = cli(capsys, *args, "--out", tmp_path / "unchecked", "--no-name-check")
    assert rc == 0 and "AEE 0.000 px" in stdout, err


def test_evaluate_bad_input(tmp_path, capsys):
    seq = make_sequence(tmp_path)
    pred = make_pred(tmp_path / "p.h5", seq["data"], 1, lambda k, t0, t1: V)
    args = ["evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", pred, "--out", tmp_path / "o",
            "--no-progress"]
    rc, _, err = cli(capsys, *args, "--dt", 4)
    assert rc == 2 and "cmax: error:" in err and "do not match" in err and "looks like dt = 1" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "metrics.json").exists()
    rc, _, err = cli(capsys, *args[:4], tmp_path / "missing_gt.hdf5", *args[5:], "--dt", 1)
    assert rc == 2 and "GT file not found" in err
    rc, _, err = cli(capsys, *args, "--dt", 1, "--figures", -1)
    assert rc == 2 and "--figures" in err
    with pytest.raises(SystemExit):
        main([str(a) for a in args] + ["--dt", "2"])  # argparse: only 1 or 4
    capsys.readouterr()
    bad = make_pred(tmp_path / "bad.h5", seq["data"], 1, lambda k, t0, t1: V, status=["nope"] * 16)
    rc, stdout, _ = cli(capsys, *args[:6], bad, *args[7:], "--dt", 1)
    assert rc == 1 and "no window could be scored (pred_not_ok: 16)" in stdout
    # --out names an existing file: said so, nothing written
    (tmp_path / "taken").write_text("x")
    rc, _, err = cli(capsys, *args[:-3], "--out", tmp_path / "taken", "--no-progress", "--dt", 1)
    assert rc == 2 and f"--out {tmp_path / 'taken'} is a file; name a folder" in err
    assert (tmp_path / "taken").read_text() == "x"


def test_tables_bad_input(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, _, err = cli(capsys, "tables", tmp_path / "empty")
    assert rc == 2 and "no metrics.json found" in err
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metrics.json").write_text("{not json")
    rc, _, err = cli(capsys, "tables", tmp_path / "broken")
    assert rc == 2 and "cannot read" in err


def test_tables_notes_when_nothing_matches(evaluated, tmp_path, capsys):
    _, _, out, rc, _, _ = evaluated
    assert rc == 0
    rc, _, err = cli(capsys, "tables", out, "--sequences", "nosuchseq")
    assert rc == 0 and "no result is for nosuchseq; the results are for indoor_flying1" in err
    rc, _, err = cli(capsys, "tables", out, "--out", tmp_path)
    assert rc == 2 and f"--out {tmp_path} is a folder" in err
    # an evaluation that scored nothing: a note, not a blank table alone
    seq = make_sequence(tmp_path / "n")
    bad = make_pred(tmp_path / "bad.h5", seq["data"], 1, lambda k, t0, t1: V, status=["nope"] * 16)
    assert cli(capsys, "evaluate", "--data", seq["data"], "--gt", seq["gt"], "--pred", bad, "--dt", 1, "--out",
               tmp_path / "none", "--no-progress", "--figures", 0)[0] == 1
    rc, _, err = cli(capsys, "tables", tmp_path / "none")
    assert rc == 0 and "no scored flow, egomotion or depth result in" in err


def test_simulate_wiring(tmp_path, capsys, monkeypatch):
    import eval.simulator as sim

    seen = {}

    def fake(scene, out_dir, name=None, duration_s=4.0, seed=0, config=None, **overrides):
        seen.update(scene=scene, out_dir=str(out_dir), name=name, duration_s=duration_s, seed=seed, **overrides)
        return {"data": tmp_path / "x_data.hdf5", "gt": tmp_path / "x_gt.hdf5", "num_events": {"left": 7}}

    monkeypatch.setattr(sim, "simulate", fake)
    rc, stdout, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "x", "--duration", 0.5,
                          "--seed", 3, "--no-progress")
    assert rc == 0, err
    assert seen == {"scene": "rotation", "out_dir": str(tmp_path), "name": "x", "duration_s": 0.5, "seed": 3,
                    "progress": False}
    assert "left 7 events" in stdout and "x_data.hdf5" in stdout
    # an existing sequence of that name is kept unless --overwrite (the check runs before simulating)
    (tmp_path / "x_gt.hdf5").write_bytes(b"old")
    seen.clear()
    rc, _, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "x", "--no-progress")
    assert rc == 2 and f"{tmp_path / 'x_gt.hdf5'} exists; pass --overwrite" in err and not seen
    rc, _, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "x", "--overwrite", "--no-progress")
    assert rc == 0 and seen["name"] == "x", err
    # the IMU's noise: a preset, a gyro bias and its random walk, into SimConfig's fields
    from eval.simulator.simulate import IMU_NOISE_PRESETS

    seen.clear()
    rc, stdout, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "y", "--no-progress",
                          "--imu-noise", "mpu6150", "--imu-gyro-bias", 0.01, 0, -0.02, "--imu-gyro-random-walk", 1e-4)
    assert rc == 0, err
    assert {k: seen[k] for k in ("gyro_noise_density", "accel_noise_density", "gyro_bias_rad_per_s",
                                 "gyro_random_walk")} == {**IMU_NOISE_PRESETS["mpu6150"],
                                                          "gyro_bias_rad_per_s": (0.01, 0.0, -0.02),
                                                          "gyro_random_walk": 1e-4}
    assert "mpu6150 IMU noise, gyro bias 0.01 0 -0.02 rad/s, gyro random walk 0.0001" in stdout
    seen.clear()
    rc, stdout, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "w", "--no-progress",
                          "--duration", 1, "--still-start", 0.25)
    assert rc == 0 and seen["still_start_s"] == 0.25 and "still for 0.25 s" in stdout, err
    for argv, msg in ((["--imu-gyro-bias", 0, "nan", 0], "--imu-gyro-bias must be three finite"),
                      (["--duration", 1, "--still-start", 1], "--still-start must be in [0, --duration)"),
                      (["--imu-gyro-random-walk", -1], "--imu-gyro-random-walk must be a finite number >= 0"),
                      # a slip of the exponent wrote gyro samples of about 1e299 rad/s
                      (["--imu-gyro-random-walk", 1e300], "--imu-gyro-random-walk must be at most 1 rad/s^2/sqrt(Hz)"),
                      (["--imu-gyro-bias", 0, 20, 0], "--imu-gyro-bias must be at most 10 rad/s on each axis")):
        seen.clear()
        rc, _, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "z", *argv)
        assert rc == 2 and msg in err and not seen, (argv, err)
    rc, stdout, _ = cli(capsys, "simulate", "--list")
    assert rc == 0 and stdout.split() == list(sim.list_scenes())
    for argv, msg in ((["simulate", "nowhere", "--out", tmp_path], "unknown scene"),
                      (["simulate", "rotation"], "--out DIR is required"),
                      (["simulate", "rotation", "--out", tmp_path, "--duration", 0], "--duration"),
                      (["simulate", "rotation", "--out", tmp_path, "--seed", -1], "--seed"),
                      (["simulate", "rotation", "--out", tmp_path / "x_gt.hdf5"], "is a file; name a folder")):
        rc, _, err = cli(capsys, *argv)
        assert rc == 2 and msg in err, (argv, err)


def test_simulate_then_evaluate_exact_gt(tmp_path, capsys):
    """A short real simulation, then a prediction made from its own GT flow: AEE 0."""
    rc, _, err = cli(capsys, "simulate", "rotation", "--out", tmp_path, "--name", "rot", "--duration", 0.15,
                     "--seed", 1, "--no-progress")
    assert rc == 0, err
    data, gt = tmp_path / "rot_data.hdf5", tmp_path / "rot_gt.hdf5"
    with MvsecData(data) as d:
        windows = d.frame_windows(1)
        size = d.sensor_size
    from eval.flow_gt import propagate_flow_gt

    with MvsecGT(gt) as g:
        ts = g.flow_dist_ts
        flows = {}
        for i, (t0, t1, *_r) in enumerate(windows):
            try:
                flows[i] = propagate_flow_gt(ts, g.flow_dist, t0, t1)[0] / (t1 - t0)
            except ValueError:
                flows[i] = np.zeros((2, *size))
    pred = make_pred(tmp_path / "p.h5", data, 1, lambda k, t0, t1: flows[k], size=size)
    rc, stdout, err = cli(capsys, "evaluate", "--data", data, "--gt", gt, "--pred", pred, "--dt", 1,
                          "--out", tmp_path / "ev", "--no-progress", "--figures", 0)
    assert rc == 0, err
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["sequence_metrics"]["n_windows"] >= 1
    assert m["sequence_metrics"]["aee"] < 1e-3 and m["sequence_metrics"]["outlier_pct"] == 0.0


def test_tables_say_results_that_no_column_shows(tmp_path, capsys):
    """Only the flow table's results outside the paper's columns were said, and only without --sequences: an
    egomotion or depth result of another sequence than outdoor_day1 was a row of "-", unremarked."""
    out = tmp_path / "ev"
    out.mkdir()
    (out / "metrics.json").write_text(json.dumps(
        {"method": "m", "sequence": "indoor_flying1", "dt": 1, "protocol": {"name": "standard"},
         "sequence_metrics": {"aee": 1.0, "outlier_pct": 0.0, "n_windows": 4},
         "egomotion": {"arpe_deg": 9.0, "arre_rad": 0.01, "arre_norm": "angle"},
         "depth": {"10": 1.0, "20": 2.0, "30": 3.0}}))
    rc, stdout, err = cli(capsys, "tables", out)
    assert rc == 0 and "| dt = 1 frame | m | - | - | 1.00 | 0.0 |" in stdout
    assert "flow results for" not in err
    for table in ("egomotion", "depth"):
        assert (f"cmax tables: note: {table} results for indoor_flying1 are not in the paper's columns; show them "
                "with --sequences") in err
    (tmp_path / "ev2").mkdir()
    other = json.loads((out / "metrics.json").read_text()) | {"sequence": "sim_b"}
    (tmp_path / "ev2" / "metrics.json").write_text(json.dumps(other))
    rc, stdout, err = cli(capsys, "tables", out, tmp_path / "ev2", "--sequences", "indoor_flying1")
    assert rc == 0 and "| m | 9.00 | 0.01000 |" in stdout
    for table in ("flow", "egomotion", "depth"):
        assert f"cmax tables: note: {table} results for sim_b are not in the --sequences columns; add them there" in err
