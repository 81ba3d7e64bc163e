"""``cmax train`` and ``cmax predict``: end to end on a tiny simulated file, resume, bad input."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cmax.mvsec import MvsecData
from cmax.result_file import read_result
from eval.simulator import simulate
from learned.train import load_checkpoint
from scripts.cli import main

TOML = """[train]
num_events = 600
crop = [32, 64]
num_bins = 5
batch_size = 2
steps = 2
checkpoint_every = 1
"""


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return simulate("indoor_flying", out, duration_s=0.2, seed=0, progress=False, camera_scale=0.25)


def test_train_resume_predict(sim, tmp_path, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    run = tmp_path / "run"
    rc, out, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--config", cfg, "--no-progress")
    assert rc == 0, err
    assert "steps 0 -> 2" in out and load_checkpoint(run / "checkpoint.pt")["step"] == 2
    rc, out, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--config", cfg, "--no-progress")
    assert rc == 2 and "already holds a checkpoint" in err and "--resume" in err
    # the other network's resume is named as such (not the config.json fields it does not know)
    rc, _, err = cli(capsys, "train", "--model", "egodepth", "--data", sim["data"], "--out", run, "--resume",
                     "--no-progress")
    assert rc == 2 and "it is a checkpoint of the flow-network (use --model flow)" in err
    # the weights-only export must not replace the run's own (resumable) checkpoint
    before = (run / "checkpoint.pt").read_bytes()
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--resume", "--steps", 3,
                     "--export", run / "checkpoint.pt", "--no-progress")
    assert rc == 2 and "--export must not be the run's own checkpoint" in err
    assert (run / "checkpoint.pt").read_bytes() == before
    # resume without --config: the run's own config.json, more steps
    rc, out, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--resume", "--steps", 3,
                       "--no-progress")
    assert rc == 0, err
    assert "steps 2 -> 3" in out
    with open(run / "metrics.csv", newline="") as fh:
        assert [r[0] for r in csv.reader(fh)][1:] == ["1", "2", "3"]
    # a resume to fewer steps than the run has made trains nothing and says so
    rc, out, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--resume", "--steps", 2,
                       "--no-progress")
    assert rc == 0 and "the run is at step 3 already, not below its 2 steps: nothing to train" in err
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 3
    # a folder given as the checkpoint: its run's checkpoint is named
    rc, _, err = cli(capsys, "predict", "--checkpoint", run, "--data", sim["data"], "--dt", 1, "--out",
                     tmp_path / "p0.h5", "--no-progress")
    assert rc == 2 and f"its run's checkpoint is {run / 'checkpoint.pt'}" in err
    # an unreadable config.json is named, not a traceback
    saved = (run / "config.json").read_text()
    (run / "config.json").write_text('{"crop": 5}')
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--resume", "--no-progress")
    assert rc == 2 and "config.json: cannot read the run's config (TrainConfig.crop = 5: must be (H, W)" in err
    (run / "config.json").write_text(saved)
    pred = tmp_path / "pred.h5"
    rc, out, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1,
                       "--out", pred, "--no-progress")
    assert rc == 0, err
    r = read_result(pred)
    assert f"{len(r)} windows" in out and r.flow_px_per_s.shape[1:] == (2, 65, 86)
    # an existing result is kept unless --overwrite, which replaces it with the same prediction
    before = pred.read_bytes()
    rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1,
                     "--out", pred, "--no-progress")
    assert rc == 2 and f"{pred} exists; pass --overwrite" in err and pred.read_bytes() == before
    for out_arg in (sim["data"], run / "checkpoint.pt"):
        rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1,
                         "--out", out_arg, "--overwrite", "--no-progress")
        assert rc == 2 and "--out must not be the --data file or the checkpoint" in err
    rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1,
                     "--out", tmp_path, "--overwrite", "--no-progress")
    assert rc == 2 and "is a folder; name the file to write" in err
    rc, _, err = cli(capsys, "predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1,
                     "--out", pred, "--overwrite", "--no-progress")
    assert rc == 0, err
    np.testing.assert_array_equal(read_result(pred).flow_px_per_s, r.flow_px_per_s)


def test_a_repeated_data_or_teacher_option_adds_its_files(sim, tmp_path, capsys, monkeypatch):
    """`--data A --data B` trained on B alone (argparse kept the last list, silently)."""
    import learned.train

    seen = {}

    def fake(config, data, run_dir, **kwargs):
        seen["data"], seen["teacher"] = list(data), list(config.teacher_files)
        raise ValueError("stop here")

    monkeypatch.setattr(learned.train, "train", fake)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML + "teacher_weight = 1.0\nteacher_steps = 2\n")
    other = tmp_path / "other_data.hdf5"
    other.write_bytes(Path(sim["data"]).read_bytes())
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--data", other, "--teacher", tmp_path / "t1.h5",
                     "--teacher", tmp_path / "t2.h5", "--out", tmp_path / "run", "--config", cfg, "--no-progress")
    assert rc == 2 and "stop here" in err
    assert seen["data"] == [str(sim["data"]), str(other)]
    assert seen["teacher"] == [str((tmp_path / "t1.h5").resolve()), str((tmp_path / "t2.h5").resolve())]


def test_export_over_an_input_of_the_run_is_refused(sim, tmp_path, capsys):
    """--export DATA wrote the weights-only copy over the training data after training."""
    data = tmp_path / "sim_data.hdf5"
    data.write_bytes(Path(sim["data"]).read_bytes())
    before = data.read_bytes()
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    rc, _, err = cli(capsys, "train", "--data", data, "--out", tmp_path / "run", "--config", cfg, "--export", data,
                     "--no-progress")
    assert rc == 2 and f"--export {data} is an input of the run" in err
    assert data.read_bytes() == before and not (tmp_path / "run").exists()
    gt = Path(sim["gt"])  # an input named in the config (here --val) is one too
    rc, _, err = cli(capsys, "train", "--data", data, "--out", tmp_path / "run", "--config", cfg, "--val", data, gt,
                     "--export", gt, "--no-progress")
    assert rc == 2 and f"--export {gt} is an input of the run" in err
    rc, _, err = cli(capsys, "train", "--data", data, "--out", tmp_path / "run", "--config", cfg, "--export",
                     tmp_path / "run" / "metrics.csv", "--no-progress")
    assert rc == 2 and "is the run's own metrics.csv" in err


def test_a_resume_without_config_json_takes_the_checkpoints_config(sim, tmp_path, capsys):
    """With config.json gone, the resume took the paper's defaults and was refused as another architecture
    (num_bins 9 against the run's 5), though the checkpoint holds the run's config."""
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    run = tmp_path / "run"
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--config", cfg, "--no-progress")
    assert rc == 0, err
    (run / "config.json").unlink()
    rc, out, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--resume", "--steps", 3, "--no-progress")
    assert rc == 0, err
    assert "config.json is missing; the run's config is taken from its checkpoint" in err and "steps 2 -> 3" in out
    assert (run / "config.json").is_file() and load_checkpoint(run / "checkpoint.pt")["config"]["num_bins"] == 5


def test_interrupt_messages_say_what_each_command_keeps(sim, tmp_path, capsys, monkeypatch):
    import learned.predict
    import learned.train

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(learned.train, "train", interrupted)
    monkeypatch.setattr(learned.predict, "predict", interrupted)
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r", "--no-progress")
    assert rc == 130 and "no checkpoint was written yet: run again without --resume" in err
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "checkpoint.pt").write_bytes(b"a checkpoint")
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r", "--no-progress")
    assert rc == 130 and "the run's checkpoint is kept" in err and "--resume" in err
    rc, _, err = cli(capsys, "predict", "--checkpoint", tmp_path / "c.pt", "--data", sim["data"], "--dt", 1,
                     "--out", tmp_path / "p.h5", "--no-progress")
    assert rc == 130 and "finished windows are kept, run again with --resume" in err


def test_a_full_disk_in_training_says_the_last_checkpoint_is_kept(sim, tmp_path, capsys, monkeypatch):
    import errno

    import learned.train

    def full(config, data, run_dir, **kwargs):  # a run that wrote a periodic checkpoint, then met a full disk
        if "later" in str(run_dir):
            (Path(run_dir) / "checkpoint.pt").write_bytes(b"a checkpoint")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(learned.train, "train", full)
    args = ["train", "--data", str(sim["data"]), "--no-progress", "--out"]
    rc, _, err = cli(capsys, *args, tmp_path / "early")
    assert rc == 2 and err.strip() == ("cmax: error: [Errno 28] No space left on device (not enough disk space); no "
                                       "checkpoint was written yet: run again without --resume once there is room")
    (tmp_path / "later").mkdir()
    rc, _, err = cli(capsys, *args, tmp_path / "later")
    assert rc == 2 and err.strip() == ("cmax: error: [Errno 28] No space left on device (not enough disk space); the "
                                       "run's last checkpoint is kept, run again with --resume once there is room to "
                                       "continue from it")
    # as a step of another command (the demo), the step's own advice is left out
    from scripts.cli import main

    assert main([*args, str(tmp_path / "nested")], nested=True) == 2
    assert capsys.readouterr().err.strip() == "cmax: error: [Errno 28] No space left on device"


def test_bad_input(sim, tmp_path, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("num_event = 5\n")
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r", "--config", cfg,
                     "--no-progress")
    assert rc == 2 and "unknown TrainConfig field" in err
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r2", "--resume", "--no-progress")
    assert rc == 2 and "cannot resume" in err
    # the missing file is named as the option that gave it (not "EventWindowDataset: ..."), for either network
    for model in ("flow", "egodepth"):
        rc, _, err = cli(capsys, "train", "--model", model, "--data", tmp_path / "missing.hdf5", "--out",
                         tmp_path / "r3", "--steps", 1, "--no-progress")
        assert rc == 2 and err.strip() == f"cmax: error: --data {tmp_path / 'missing.hdf5'}: no such file"
        rc, _, err = cli(capsys, "train", "--model", model, "--data", tmp_path, "--out", tmp_path / "r3", "--steps", 1,
                         "--no-progress")  # a folder is not said to be missing
        assert rc == 2 and err.strip() == f"cmax: error: --data {tmp_path} is a folder; name its *_data.hdf5 file(s)"
    # --teacher with the config's teacher_weight at its default 0 would be silently unused
    cfg.write_text(TOML)
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r4", "--config", cfg,
                     "--teacher", tmp_path / "teacher.h5", "--no-progress")
    assert rc == 2 and "teacher_weight" in err and "would not be used" in err
    assert not (tmp_path / "r4" / "checkpoint.pt").exists()
    # the validation files and the --export path are checked before training
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r5", "--config", cfg,
                     "--val", sim["data"], tmp_path / "missing_gt.hdf5", "--no-progress")
    assert rc == 2 and "missing_gt.hdf5: no such file" in err and not (tmp_path / "r5").exists()
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", tmp_path / "r6", "--config", cfg,
                     "--export", tmp_path, "--no-progress")
    assert rc == 2 and f"--export {tmp_path} is a folder" in err and not (tmp_path / "r6").exists()
    # a file too short for one window of dt = 4 frames: said so, as cmax solve says it
    short = simulate("indoor_flying", tmp_path / "short", duration_s=0.1, seed=1, progress=False, camera_scale=0.25)
    with MvsecData(short["data"]) as d:
        frames = d.image_ts.shape[0]
    assert frames <= 4
    rc, _, err = cli(capsys, "predict", "--checkpoint", tmp_path / "none.pt", "--data", short["data"], "--dt", 4,
                     "--out", tmp_path / "p.h5", "--no-progress")
    assert rc == 2 and f"its {frames} grayscale frames" in err and "make no window of dt = 4" in err
    junk = tmp_path / "c.pt"
    junk.write_text("x")
    rc, _, err = cli(capsys, "predict", "--checkpoint", junk, "--data", sim["data"], "--dt", 4, "--out",
                     tmp_path / "p.h5", "--no-progress")
    assert rc == 2 and "c.pt: not a torch checkpoint" in err
    # a result file given as the checkpoint: named as HDF5, not an unpickler's KeyError
    rc, _, err = cli(capsys, "predict", "--checkpoint", short["data"], "--data", sim["data"], "--dt", 4, "--out",
                     tmp_path / "p.h5", "--no-progress")
    assert rc == 2 and "not a torch checkpoint" in err and "it is an HDF5 file" in err and "KeyError" not in err
    assert not (tmp_path / "p.h5").exists()


def test_a_refused_override_names_its_option(tmp_path, capsys):
    """A command-line override the config refuses was said as the config field (``TrainConfig.threads = 0:
    must be None (torch's default) ...``), naming no option the user gave; a config file's value still is."""
    data = tmp_path / "x_data.hdf5"  # (refused before the data are read)
    data.write_bytes(b"")
    base = ["train", "--data", data, "--out", tmp_path / "run", "--no-progress"]
    for option, said in ((["--threads", 0], "--threads 0: must be >= 1"),
                         (["--threads", 100000], "--threads 100000: must be at most 1024"),
                         (["--steps", 0], "--steps 0: must be >= 1"),
                         (["--steps", 10 ** 10], "--steps 10000000000: must be at most 1000000000"),
                         (["--model", "egodepth", "--val", data, data],
                          f"--val {data} {data}: validation during training is a flow-network feature")):
        rc, _, err = cli(capsys, *base, *option)
        assert rc == 2 and said in err and "Config." not in err, err
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("threads = 0\n")
    rc, _, err = cli(capsys, *base, "--config", cfg)
    assert rc == 2 and "cfg.toml: TrainConfig.threads = 0: must be None" in err
    assert not (tmp_path / "run").exists()


def test_predict_threads_gives_that_thread_counts_result_bit_for_bit(sim, tmp_path, capsys):
    """``cmax predict --threads T``: the network runs on T torch threads whatever the process's count (which
    is restored after), so the result is that of a run at T threads, bit for bit (at torch's default, one
    thread per core, the flows differ in their last bits between machines of other core counts)."""
    import torch

    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    run = tmp_path / "run"
    rc, _, err = cli(capsys, "train", "--data", sim["data"], "--out", run, "--config", cfg, "--threads", 1,
                     "--no-progress")
    assert rc == 0, err
    before = torch.get_num_threads()
    args = ("predict", "--checkpoint", run / "checkpoint.pt", "--data", sim["data"], "--dt", 1, "--full-sensor",
            "--no-progress")
    try:
        torch.set_num_threads(3)
        rc, _, err = cli(capsys, *args, "--out", tmp_path / "t1.h5", "--threads", 1)
        assert rc == 0, err
        assert torch.get_num_threads() == 3  # the process's own count again
        want = {}
        for threads in (1, 3):
            torch.set_num_threads(threads)
            rc, _, err = cli(capsys, *args, "--out", tmp_path / f"at{threads}.h5")
            assert rc == 0, err
            want[threads] = read_result(tmp_path / f"at{threads}.h5").flow_px_per_s
        torch.set_num_threads(1)
        rc, _, err = cli(capsys, *args, "--out", tmp_path / "t3.h5", "--threads", 3)
        assert rc == 0, err
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(read_result(tmp_path / "t1.h5").flow_px_per_s, want[1])
    np.testing.assert_array_equal(read_result(tmp_path / "t3.h5").flow_px_per_s, want[3])
    for bad in (0, 100000):
        rc, _, err = cli(capsys, *args, "--out", tmp_path / "bad.h5", "--threads", bad)
        assert rc == 2 and f"--threads {bad}: must be between 1 and 1024" in err
        assert not (tmp_path / "bad.h5").exists()
