"""benchmarks/egomotion_accuracy.py: the per-case ARPE / ARRE / AEE table, its means and its options."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from cmax.result_file import read_result
from tests.learned._egodepth_data import quarter_scale_simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import _cases  # noqa: E402
from egomotion_accuracy import main  # noqa: E402


def _rows(text: str, start: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith(start)]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    # the script's own 0.5 s drive at a quarter of the resolution: simulated by the first test, reused by the
    # others (the same --duration; its settings recorded beside it)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_cases, "simulate", quarter_scale_simulate)
        yield tmp_path_factory.mktemp("ego")


def test_rows_means_and_settings(folder, capsys):
    assert main(["--out", str(folder), "--seeds", "1", "--cases", "outdoor_driving:4", "outdoor_driving:1",
                 "--duration", "0.5", "--set", "rigid_init=sweep", "--tag", "sweep"]) == 0
    out = capsys.readouterr().out
    rows = _rows(out, "| 1 |")
    assert [r[1] for r in rows] == ["outdoor_driving dt = 4", "outdoor_driving dt = 1"]
    # dt = 1 on this small, slow drive: every window is flagged no_motion, so nothing is scored (nan)
    assert rows[1][2] == "0 / 4" and rows[1][3] == rows[1][5] == "nan"
    arpe = float(rows[0][3])
    assert rows[0][2] != "0 / 4"
    # the row's figures are the case's metrics.json
    m = json.loads((folder / "sim_outdoor_driving_s1_dt4_egomotion_sweep_eval" / "metrics.json").read_text())
    assert arpe == pytest.approx(m["egomotion"]["arpe_deg"], abs=0.006)
    assert float(rows[0][4]) == pytest.approx(m["egomotion"]["arre_rad"], abs=6e-5)
    assert float(rows[0][5]) == pytest.approx(m["sequence_metrics"]["aee"], abs=0.006)
    mean = _rows(out, "| mean |")[0]  # over the scored cases only
    assert float(mean[3]) == pytest.approx(arpe, abs=0.006)
    res = read_result(folder / "sim_outdoor_driving_s1_dt4_egomotion_sweep.h5", load_flow=False)
    assert res.attrs["solver"]["rigid_init"] == "sweep" and res.attrs["method"] == "egomotion"
    assert (folder / "sim_outdoor_driving_s1_dt4_egomotion_sweep_eval" / "metrics.json").is_file()


def test_rotation_has_no_arpe(folder, capsys):
    assert main(["--out", str(folder), "--seeds", "1", "--cases", "outdoor_driving:4", "outdoor_driving:1",
                 "--duration", "0.5", "--method", "rotation"]) == 0
    out = capsys.readouterr().out
    row, unscored = _rows(out, "| 1 |")
    m = json.loads((folder / "sim_outdoor_driving_s1_dt4_rotation_eval" / "metrics.json").read_text())
    assert row[3] == "nan" and float(row[4]) == pytest.approx(m["rotation"]["arre_rad"], abs=6e-5)
    # dt = 1: no window scored, the rotation metrics null in metrics.json: nan, not a crash
    assert unscored[2] == "0 / 4" and unscored[3] == unscored[4] == unscored[5] == "nan"
    mean = _rows(out, "| mean |")[0]
    assert mean[3] == "nan" and float(mean[4]) == pytest.approx(float(row[4]), abs=6e-5)


@pytest.mark.parametrize(("argv", "message"), [
    (["--cases", "indoor_flying:2"], "is not SCENE:DT"),
    (["--cases", "indoorflying:4"], "'indoorflying:4' is not SCENE:DT with SCENE one of indoor_flying, "),
    (["--min-window-events", "-1"], "--min-window-events must be >= 0"),
    (["--tag", "a/b"], "--tag must be"),
    (["--gyro", "--gyro-bias", "0.1", "0.2"], "--gyro-bias takes WX WY WZ"),
    (["--gyro", "--gyro-bias", "0.1", "x", "0"], "--gyro-bias takes WX WY WZ"),
    (["--gyro-bias", "auto"], "--gyro-bias needs --gyro"),
])
def test_bad_options(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message):
        main(["--out", str(tmp_path), *argv])


def test_names_of_gyro_variants_and_noisy_imus():
    import argparse

    from _cases import add_variant_options, sequence_name, variant

    p = argparse.ArgumentParser()
    add_variant_options(p)
    assert variant(p.parse_args(["--gyro", "--gyro-bias", "auto"])) == (
        ["--min-window-events", 0, "--gyro", "--gyro-bias", "auto"], "_gyro_auto")
    assert variant(p.parse_args(["--gyro", "--gyro-bias", "0.01", "0", "-0.02"]))[1] == "_gyro_0.01_0_-0.02"
    assert sequence_name("indoor_flying", 2) == "sim_indoor_flying_s2"
    assert sequence_name("indoor_flying", 2, "mvsec", "mpu6150", (0.02, -0.01, 0.0)) == \
        "sim_indoor_flying_s2_mvsec_imu-mpu6150_gb_0.02_-0.01_0"


def test_a_noisy_imu_sequence_is_simulated_with_its_settings(tmp_path, monkeypatch):
    import _cases

    from eval.simulator.simulate import IMU_NOISE_PRESETS

    seen = {}
    monkeypatch.setattr(_cases, "simulate", lambda scene, out, **kw: seen.update(scene=scene, **kw))
    data, gt, calib = _cases.sequence(tmp_path, "indoor_flying", 3, 2.0, "pinhole", "mpu6150", (0.02, 0.0, -0.01))
    assert Path(data).name == "sim_indoor_flying_s3_imu-mpu6150_gb_0.02_0_-0.01_data.hdf5"
    assert seen == {"scene": "indoor_flying", "name": "sim_indoor_flying_s3_imu-mpu6150_gb_0.02_0_-0.01",
                    "duration_s": 2.0, "seed": 3, "progress": False, "lens": "pinhole",
                    **IMU_NOISE_PRESETS["mpu6150"], "gyro_bias_rad_per_s": (0.02, 0.0, -0.01)}
    seen.clear()
    _cases.sequence(tmp_path, "indoor_flying", 3, 2.0)
    assert seen["name"] == "sim_indoor_flying_s3" and "gyro_bias_rad_per_s" not in seen
    assert {k: seen[k] for k in IMU_NOISE_PRESETS["ideal"]} == IMU_NOISE_PRESETS["ideal"]



def test_a_sequence_is_reused_only_with_the_settings_asked_for(tmp_path, monkeypatch, capsys):
    """A sequence of the case's name was reused whatever ``--duration`` (lens, IMU, ...) had made it, so the
    figures could be of another sequence: it is reused only when the settings recorded beside it are the ones
    asked for, and simulated again (saying why, naming the folder) otherwise, or without the record."""
    calls = []

    def fake(scene, out, name, **kw):
        calls.append(kw["duration_s"])
        for k in ("data.hdf5", "gt.hdf5"):
            (out / f"{name}_{k}").write_text(str(kw["duration_s"]))
        (out / f"{name}_calib").mkdir(exist_ok=True)

    monkeypatch.setattr(_cases, "simulate", fake)
    record = tmp_path / "sim_indoor_flying_s3_simulation.json"
    _cases.sequence(tmp_path, "indoor_flying", 3, 2.0)
    assert calls == [2.0] and capsys.readouterr().err == ""
    saved = json.loads(record.read_text())
    assert saved["duration_s"] == 2.0 and saved["scene"] == "indoor_flying" and saved["seed"] == 3
    assert saved["config"]["lens"] == "pinhole" and saved["config"]["still_start_s"] == 0.0
    _cases.sequence(tmp_path, "indoor_flying", 3, 2.0)  # the same settings: reused
    assert calls == [2.0]
    data, _, _ = _cases.sequence(tmp_path, "indoor_flying", 3, 4.0)  # another duration: simulated again
    assert calls == [2.0, 4.0] and Path(data).read_text() == "4.0"
    assert json.loads(record.read_text())["duration_s"] == 4.0
    err = capsys.readouterr().err
    assert f"simulating {tmp_path / 'sim_indoor_flying_s3'} again" in err and "duration_s=2.0, asked 4.0" in err
    # a simulator setting that is not an argument of sequence() (here the still start) is compared too
    saved = json.loads(record.read_text())
    saved["config"]["still_start_s"] = 0.5
    record.write_text(json.dumps(saved))
    _cases.sequence(tmp_path, "indoor_flying", 3, 4.0)
    assert calls == [2.0, 4.0, 4.0] and "config.still_start_s=0.5, asked 0.0" in capsys.readouterr().err
    # a sequence made before the record (or whose simulation was cut short): simulated again, not reused
    record.unlink()
    _cases.sequence(tmp_path, "indoor_flying", 3, 4.0)
    assert calls == [2.0, 4.0, 4.0, 4.0] and "simulation.json missing" in capsys.readouterr().err
    # a re-simulation that fails leaves no record vouching for the earlier sequence

    def failing(scene, out, name, **kw):
        raise ValueError("no event")

    monkeypatch.setattr(_cases, "simulate", failing)
    with pytest.raises(ValueError, match="no event"):
        _cases.sequence(tmp_path, "indoor_flying", 3, 1.0)
    assert not record.exists()
    monkeypatch.setattr(_cases, "simulate", fake)
    _cases.sequence(tmp_path, "indoor_flying", 3, 4.0)
    assert calls[-1] == 4.0 and len(calls) == 5

def test_fisheye_cases_are_solved_rectified(tmp_path, capsys, monkeypatch):
    """``--lens mvsec``: the case's fisheye sequence under its own name (simulated small), solved with
    --rectify, its result beside the pinhole's names."""
    monkeypatch.setattr(_cases, "simulate", quarter_scale_simulate)
    assert main(["--out", str(tmp_path), "--seeds", "1", "--cases", "outdoor_driving:4", "--method", "rotation",
                 "--duration", "0.5", "--lens", "mvsec"]) == 0
    (row,) = _rows(capsys.readouterr().out, "| 1 |")
    assert row[2] != "0 / 4" and row[4] != "nan"
    res = read_result(tmp_path / "sim_outdoor_driving_s1_mvsec_dt4_rotation.h5", load_flow=False)
    assert res.attrs["rectified_events"]
    assert not (tmp_path / "sim_outdoor_driving_s1_data.hdf5").exists()


def test_an_out_that_cannot_be_a_folder_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    """--out naming a file, or a folder below one, was a traceback of mkdir (NotADirectoryError, FileExistsError);
    it is one line naming --out (cmax's rule for an output folder), before anything is simulated."""
    monkeypatch.setattr(_cases, "simulate", lambda *a, **k: pytest.fail("simulated"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    below = re.escape(f"--out {blocker}/runs: {blocker} is a file, so no folder can be made there")
    with pytest.raises(SystemExit, match=below):
        main(["--out", str(blocker / "runs"), "--seeds", "1", "--cases", "outdoor_driving:4"])
    with pytest.raises(SystemExit, match=re.escape(f"--out {blocker} is a file; name a folder to write into")):
        main(["--out", str(blocker), "--seeds", "1", "--cases", "outdoor_driving:4"])
    assert capsys.readouterr().out == ""
