"""learned.train: config (TOML), exact resume, metrics log, NaN stop, refused checkpoints."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import random
import re
import shutil
import signal

import numpy as np
import pytest
import torch

import learned.train as train_mod
from eval.simulator import simulate
from learned.train import CheckpointError, TrainConfig, TrainingError, build_model, load_checkpoint, train

# 6362 events in the file: 10 samples of 600, 5 batches of 2 per epoch, so 6 steps cross an epoch boundary
# (and the learning-rate decay, every epoch here); the resume at step 3 is mid-epoch.
CFG = TrainConfig(num_events=600, crop=(32, 64), num_bins=5, batch_size=2, steps=6, checkpoint_every=3,
                  lr=1e-3, lr_decay=0.5, lr_decay_epochs=1, seed=3)


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return simulate("indoor_flying", out, duration_s=0.2, seed=0, progress=False, camera_scale=0.25)["data"]


@pytest.fixture(scope="module")
def straight(sim_file, tmp_path_factory):
    run = tmp_path_factory.mktemp("straight")
    return train(CFG, sim_file, run, progress=False), run


def _rows(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return [r[:-1] for r in rows]  # all but the wall-clock seconds


def _same_weights(a, b):
    ma, mb = load_checkpoint(a)["model"], load_checkpoint(b)["model"]
    return ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma)


def test_defaults_follow_the_paper():
    c = TrainConfig()
    assert (c.num_events, c.crop, c.num_bins, c.lambda_smooth) == (30000, (256, 256), 9, 1.0)
    assert (c.lr, c.batch_size, c.width) == (1e-5, 8, "quarter")


def test_straight_run_logs_every_term(straight):
    summary, run = straight
    assert summary["steps"] == 6 and len(summary["losses"]) == 6
    rows = _rows(run / "metrics.csv")
    header = rows[0]
    for key in ("step", "epoch", "lr", "loss", "timestamp", "smooth", "timestamp_0", "smooth_3"):
        assert key in header
    assert [int(r[0]) for r in rows[1:]] == [1, 2, 3, 4, 5, 6]
    assert [float(r[3]) for r in rows[1:]] == summary["losses"]
    epochs = [int(r[1]) for r in rows[1:]]
    lrs = [float(r[2]) for r in rows[1:]]
    assert epochs == [0] * 5 + [1] and lrs == [1e-3] * 5 + [5e-4]
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert (ckpt["step"], ckpt["epoch"], ckpt["position"]) == (6, 1, 1)
    assert {"python", "numpy", "torch"} <= set(ckpt["rng"])


def test_training_moves_every_weight_from_its_seeded_start(straight):
    """Every parameter tensor of the trained network differs from the seed's initial one (a zero gradient,
    a zero learning rate or a frozen layer would leave some unchanged). That the loss trains a network that
    beats zero flow is checked on the kept checkpoint (tests/learned/test_predict.py): on runs this small
    the paper's loss hardly moves (learned/train.py)."""
    _, run = straight
    init = build_model(CFG.architecture(), seed=CFG.seed).state_dict()
    trained = load_checkpoint(run / "checkpoint.pt")["model"]
    params = {name for name, _ in build_model(CFG.architecture(), seed=CFG.seed).named_parameters()}
    assert params and params <= trained.keys()
    assert [k for k in params if torch.equal(init[k], trained[k])] == []


@pytest.mark.parametrize("at", [3, 5])  # mid-epoch, and at the end of the first epoch (5 batches)
def test_resume_matches_an_uninterrupted_run(straight, sim_file, tmp_path, at):
    summary, run = straight
    first = train(dataclasses.replace(CFG, steps=at), sim_file, tmp_path, progress=False)
    second = train(CFG, sim_file, tmp_path, resume=True, progress=False)
    assert second["start_step"] == at
    assert first["losses"] + second["losses"] == summary["losses"]
    assert _same_weights(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    assert _rows(tmp_path / "metrics.csv") == _rows(run / "metrics.csv")
    oa = load_checkpoint(run / "checkpoint.pt")["optimizer"]["state"]
    ob = load_checkpoint(tmp_path / "checkpoint.pt")["optimizer"]["state"]
    assert all(torch.equal(oa[k]["exp_avg_sq"], ob[k]["exp_avg_sq"]) for k in oa)


def _hook_loss(monkeypatch, call: int, effect):
    """Replace the training loss by one that applies ``effect(terms)`` to the terms of its ``call``-th
    call (1-based); returns the real loss, to put back."""
    real = train_mod._loss_fn
    calls = {"n": 0}

    def hooked(flows, batch, config, step=0):
        calls["n"] += 1
        out = real(flows, batch, config, step)
        return effect(out) if calls["n"] == call else out

    monkeypatch.setattr(train_mod, "_loss_fn", hooked)
    return real


def test_nan_stops_keeps_last_good_checkpoint_and_resume_recovers(straight, sim_file, tmp_path, monkeypatch):
    summary, run = straight
    real = _hook_loss(monkeypatch, 5, lambda out: {**out, "loss": out["loss"] * float("nan")})
    with pytest.raises(TrainingError, match=r"step 5: the loss is nan.*last good checkpoint is kept.*step 3"):
        train(CFG, sim_file, tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 3
    assert len(_rows(tmp_path / "metrics.csv")) == 1 + 4  # steps 1..4 logged before the stop
    monkeypatch.setattr(train_mod, "_loss_fn", real)
    resumed = train(CFG, sim_file, tmp_path, resume=True, progress=False)  # as after a kill at step 4
    assert resumed["losses"] == summary["losses"][3:]
    assert _rows(tmp_path / "metrics.csv") == _rows(run / "metrics.csv")
    assert _same_weights(run / "checkpoint.pt", tmp_path / "checkpoint.pt")


def test_a_non_finite_loss_names_the_terms_that_broke(sim_file, tmp_path, monkeypatch):
    """The stop named the total alone: a teacher file's NaN flows stopped the run as "the loss is nan" on the
    batch's samples, which pointed at the events, not at the teacher term."""
    nan = float("nan")
    _hook_loss(monkeypatch, 2, lambda out: {**out, "smooth_1": out["smooth_1"] * nan,
                                            "teacher": torch.tensor(-math.inf), "loss": out["loss"] * nan})
    with pytest.raises(TrainingError, match=r"step 2: the loss is nan \(non-finite; non-finite terms: smooth_1 = nan, "
                                            r"teacher = -inf\) on the batch of epoch 0"):
        train(CFG, sim_file, tmp_path, progress=False)


def test_a_finite_gradient_too_large_for_adam_stops_before_its_checkpoint(sim_file, tmp_path, monkeypatch):
    """A loss of ~1e25 (finite, as are its gradients) squares to inf in Adam's float32 second moment: that
    weight's update is 0 ever after (m / inf), so the run went on, frozen, and wrote the inf into its checkpoint
    (step 4, a checkpoint step here). It stops at that step, before its row and checkpoint."""
    cfg = dataclasses.replace(CFG, checkpoint_every=2)
    _hook_loss(monkeypatch, 4, lambda out: {**out, "loss": out["loss"] * 1e25})
    with pytest.raises(TrainingError, match=r"step 4: the optimiser step left non-finite values in "
                                            r"\['encoder\.0\.weight \(exp_avg_sq\)'.*last good checkpoint is kept.*"
                                            r"step 2\).*smaller lr"):
        train(cfg, sim_file, tmp_path, progress=False)
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ckpt["step"] == 2
    state = [t for s in ckpt["optimizer"]["state"].values() for t in s.values()]
    assert state and all(bool(torch.isfinite(t).all()) for t in state)
    assert all(bool(torch.isfinite(w).all()) for w in ckpt["model"].values())
    assert [int(r[0]) for r in _rows(tmp_path / "metrics.csv")[1:]] == [1, 2, 3]


def _raising_loss(exc, where: str):
    """train's loss function raising ``exc`` in the step's ``where`` ("forward" or "backward") pass."""
    real = train_mod._loss_fn

    class RaiseBackward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x.clone()

        @staticmethod
        def backward(ctx, grad):
            raise exc

    def loss(flows, batch, config, step=0):
        if where == "forward":
            raise exc
        out = real(flows, batch, config, step)
        return {**out, "loss": RaiseBackward.apply(out["loss"])}
    return loss


def test_a_cuda_out_of_memory_step_is_named_with_its_batch_size_and_what_was_kept(straight, sim_file, tmp_path,
                                                                                  monkeypatch, capsys):
    """torch's CUDA out-of-memory error is a RuntimeError: cmax train printed torch's words alone, without the advice
    a MemoryError gets (a smaller batch, what was kept); in the forward or the backward pass it is now a MemoryError
    naming the step, the device and batch_size, torch's error its cause."""
    from scripts.cli import main

    _, run = straight
    words = "CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity of 79.19 GiB"

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    message = (r"step 7: cpu ran out of memory with batch_size 2 \(CUDA out of memory\. Tried to allocate 2\.00 GiB\. "
               r".*\); a smaller batch_size \(or crop\) needs less; stopped, the last good checkpoint is kept \(.*"
               r"checkpoint.pt, step 6\)")
    for where in ("forward", "backward"):
        with monkeypatch.context() as m:
            m.setattr(train_mod, "_loss_fn", _raising_loss(torch.cuda.OutOfMemoryError(words), where))
            with pytest.raises(MemoryError, match=message) as e:
                train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
            assert isinstance(e.value.__cause__, torch.cuda.OutOfMemoryError), where
            assert main(["train", "--data", str(sim_file), "--out", str(copy), "--resume", "--steps", "7",
                         "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert re.search(r"^cmax: error: out of memory \(" + message + r"\); run again with --resume .* to continue "
                         r"from that checkpoint; a smaller batch_size or num_events is a new run", err, re.M), err
        assert err.count("checkpoint is kept") == 1  # (the advice said it again)
        assert "Traceback" not in err
        assert load_checkpoint(copy / "checkpoint.pt")["step"] == 6
        assert _rows(copy / "metrics.csv") == _rows(run / "metrics.csv")[:7]  # (no row of the failed step)


def test_a_cpu_allocation_failure_in_a_step_is_a_memory_error_and_other_runtime_errors_are_not(
        straight, sim_file, tmp_path, monkeypatch, capsys):
    """torch's CPU allocator fails with a plain RuntimeError (its words as measured here, and Windows'), which cmax
    train printed as torch's words alone: in the forward or the backward pass it is now a MemoryError naming the
    step, the device and batch_size, as a CUDA out-of-memory step is. Any other RuntimeError, one that speaks of
    memory included, goes on unchanged (a bug's traceback is what a report needs)."""
    from scripts.cli import main

    _, run = straight
    posix = ("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you tried to "
             "allocate 70368744177664 bytes. Error code 12 (Cannot allocate memory)")
    windows = ("[enforce fail at C:\\actions-runner\\alloc_cpu.cpp:72] data. DefaultCPUAllocator: not enough memory: "
               "you tried to allocate 70368744177664 bytes.")

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    cfg = dataclasses.replace(CFG, steps=7)
    for words, where in ((posix, "forward"), (posix, "backward"), (windows, "forward")):
        exc = RuntimeError(words)
        with monkeypatch.context() as m:
            m.setattr(train_mod, "_loss_fn", _raising_loss(exc, where))
            with pytest.raises(MemoryError, match=r"^step 7: cpu ran out of memory with batch_size 2 \(\[enforce fail "
                               r".*DefaultCPUAllocator: .*\); a smaller batch_size \(or crop\) needs less; stopped, "
                               r"the last good checkpoint is kept \(.*checkpoint.pt, step 6\)$") as e:
                train(cfg, sim_file, copy, resume=True, progress=False)
            assert e.value.__cause__ is exc, where
            if words is posix and where == "forward":
                assert main(["train", "--data", str(sim_file), "--out", str(copy), "--resume", "--steps", "7",
                             "--no-progress"]) == 2
                err = capsys.readouterr().err
                assert re.search(r"^cmax: error: out of memory \(step 7: cpu ran out of memory with batch_size 2 .*\); "
                                 r"run again with --resume .* from that checkpoint", err, re.M), err
                assert err.count("checkpoint is kept") == 1
                assert "Traceback" not in err
    for words in ("mat1 and mat2 shapes cannot be multiplied (2x3 and 4x5)",
                  "not enough memory to hold the cache",  # (memory, but not torch's CPU allocator)
                  "CUDA error: an illegal memory access was encountered"):
        for where in ("forward", "backward"):
            exc = RuntimeError(words)
            with monkeypatch.context() as m:
                m.setattr(train_mod, "_loss_fn", _raising_loss(exc, where))
                with pytest.raises(RuntimeError) as e:
                    train(cfg, sim_file, copy, resume=True, progress=False)
            assert e.value is exc and not isinstance(e.value, MemoryError), (words, where)
    assert load_checkpoint(copy / "checkpoint.pt")["step"] == 6
    assert _rows(copy / "metrics.csv") == _rows(run / "metrics.csv")[:7]  # (no row of a failed step)


def test_a_nan_flow_stops_the_run_naming_the_step(sim_file, tmp_path, monkeypatch):
    """A diverged network's NaN flow: the loss op refuses it (it would drop those events silently), and the
    run stops as on a NaN loss, naming the step, with the last good checkpoint kept."""
    real = train_mod._loss_fn
    calls = {"n": 0}

    def hooked(flows, batch, config, step=0):
        calls["n"] += 1
        if calls["n"] == 5:
            flows = [f * float("nan") for f in flows]
        return real(flows, batch, config, step)

    monkeypatch.setattr(train_mod, "_loss_fn", hooked)
    with pytest.raises(TrainingError, match=r"step 5: timestamp loss: u holds NaN/inf on the batch of epoch 0, "
                                            r"samples .*last good checkpoint is kept.*step 3"):
        train(CFG, sim_file, tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 3


def test_refuses_other_architecture_config_and_overwrite(straight, sim_file):
    _, run = straight
    with pytest.raises(CheckpointError, match="another architecture"):
        train(dataclasses.replace(CFG, width="half"), sim_file, run, resume=True, progress=False)
    with pytest.raises(CheckpointError, match=r"another config \(lr: checkpoint 0.001, now 0.01"):
        train(dataclasses.replace(CFG, lr=1e-2), sim_file, run, resume=True, progress=False)
    with pytest.raises(FileExistsError, match="already holds a checkpoint"):
        train(CFG, sim_file, run, progress=False)
    # nothing of the run was touched
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 6
    assert len(_rows(run / "metrics.csv")) == 7


def test_ctrl_c_finishes_the_step_checkpoints_it_and_resumes_exactly(straight, sim_file, tmp_path, monkeypatch,
                                                                     capsys):
    summary, run = straight

    def ctrl_c(out):
        os.kill(os.getpid(), signal.SIGINT)  # as a terminal's Ctrl-C, in the middle of step 2
        return out

    real = _hook_loss(monkeypatch, 2, ctrl_c)
    # (Ctrl-C as a terminal delivers it, also where the tests run with SIGINT ignored: nohup, a background job)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(CFG, sim_file, tmp_path, progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is given back
    finally:
        signal.signal(signal.SIGINT, outer)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2  # step 2 finished; checkpoint_every is 3
    out, err = capsys.readouterr()  # the notice with the command's others, on stderr (it was printed on stdout)
    assert "interrupted: finishing this step and writing a checkpoint" in err and "interrupted" not in out
    monkeypatch.setattr(train_mod, "_loss_fn", real)
    resumed = train(CFG, sim_file, tmp_path, resume=True, progress=False)
    assert resumed["start_step"] == 2 and resumed["losses"] == summary["losses"][2:]
    assert _same_weights(run / "checkpoint.pt", tmp_path / "checkpoint.pt")
    assert _rows(tmp_path / "metrics.csv") == _rows(run / "metrics.csv")


def test_a_sigterm_finishes_the_step_checkpoints_it_and_is_named(straight, sim_file, tmp_path, monkeypatch, capsys):
    # a batch system's time limit (SIGTERM, then SIGKILL after a grace period): as the first Ctrl-C, the step under
    # way finishes and its checkpoint is written; the command line (cmax.interrupts.recording) is told which signal
    from cmax import interrupts

    summary, run = straight

    def sigterm(out):
        os.kill(os.getpid(), signal.SIGTERM)  # in the middle of step 2
        return out

    real = _hook_loss(monkeypatch, 2, sigterm)

    def unhandled(signum, frame):  # (a SIGTERM that reached this would end the test run, not fail a test)
        raise AssertionError("the SIGTERM reached the handler outside the command")

    outer = signal.signal(signal.SIGTERM, unhandled)
    try:
        with interrupts.recording():
            with pytest.raises(KeyboardInterrupt):
                train(CFG, sim_file, tmp_path, progress=False)
            assert signal.getsignal(signal.SIGTERM) is interrupts._handler  # the handler is given back
        assert interrupts.last_signal() == signal.SIGTERM
    finally:
        signal.signal(signal.SIGTERM, outer)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2  # step 2 finished; checkpoint_every is 3
    assert "terminated (SIGTERM): finishing this step and writing a checkpoint" in capsys.readouterr().err
    monkeypatch.setattr(train_mod, "_loss_fn", real)
    resumed = train(CFG, sim_file, tmp_path, resume=True, progress=False)
    assert resumed["start_step"] == 2 and resumed["losses"] == summary["losses"][2:]


def test_data_loading_workers_leave_ctrl_c_to_the_trainer_and_end_by_sigterm():
    # a terminal's Ctrl-C reaches every process of the job: a worker that died of it would turn the trainer's
    # orderly stop (the step's checkpoint) into "a data-loading worker died". A SIGTERM ends a worker (its
    # default, not the trainer's handler copied by the fork): Python's multiprocessing ends the workers left at exit
    # by it (ignored, a run that failed with workers waited at exit for ever)
    outer = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        signal.signal(signal.SIGTERM, lambda signum, frame: None)  # (as the trainer's, which the fork copies)
        train_mod._ignore_sigint(0)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        for s, handler in outer.items():
            signal.signal(s, handler)


_FAIL_WITH_A_WORKER = """
import dataclasses, sys
from learned.train import train
from tests.learned.test_train import CFG
try:
    train(dataclasses.replace(CFG, num_workers=1, checkpoint_every=1), sys.argv[1], sys.argv[2], progress=False)
except ValueError as exc:
    print(type(exc).__name__)
"""


def test_a_run_stopped_by_an_error_with_workers_exits(sim_file, tmp_path):
    """A run that stops with an error while its DataLoader worker is alive (the worker kept by the traceback's
    frames) must let the process exit: multiprocessing ends such workers at exit by SIGTERM, which the workers
    had been made to ignore, so the process waited for ever after the error."""
    import subprocess
    import sys

    import h5py

    from tests._proc import ROOT

    bad = tmp_path / "bad_data.hdf5"
    shutil.copyfile(sim_file, bad)
    with h5py.File(bad, "r+") as f:
        n = f["davis/left/events"].shape[0]
        checked = set(np.linspace(0, n - 1, 65).round().astype(int).tolist())
        row = next(i for i in range(3000, n) if i not in checked)
        values = f["davis/left/events"][row]
        values[2] = np.nan
        f["davis/left/events"][row] = values
    try:
        done = subprocess.run([sys.executable, "-c", _FAIL_WITH_A_WORKER, str(bad), str(tmp_path / "run")],
                              capture_output=True, text=True, timeout=240, cwd=ROOT)
    except subprocess.TimeoutExpired:
        pytest.fail("the failed run's process did not exit (its data-loading worker ignores SIGTERM?)")
    assert done.returncode == 0 and done.stdout.strip() == "TrainingDataError", done.stderr


def test_a_job_wide_sigterm_that_ends_the_workers_is_the_trainers_stop(straight, sim_file, tmp_path, monkeypatch):
    """A SIGTERM sent to every process of the job (scancel, a container's stop) ends the workers by it: the run
    stops as terminated (KeyboardInterrupt, the signal recorded for the command's status 143), keeping the last
    good checkpoint, not as "a data-loading worker died"."""
    from cmax import interrupts

    main_pid, real = os.getpid(), train_mod._AtEpoch.__getitem__

    def job_stopped_in_epoch_1(self, key):  # (the trainer's SIGTERM first, then the worker's own)
        if key[0] == 1 and os.getpid() != main_pid:
            os.kill(main_pid, signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
        return real(self, key)

    monkeypatch.setattr(train_mod._AtEpoch, "__getitem__", job_stopped_in_epoch_1)
    with interrupts.recording(), pytest.raises(KeyboardInterrupt):
        train(dataclasses.replace(CFG, num_workers=1), sim_file, tmp_path, progress=False)
    assert interrupts.last_signal() == signal.SIGTERM
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] >= 3


def test_a_workers_death_raised_inside_the_checkpoints_write_is_still_seen_as_such(straight, sim_file, tmp_path,
                                                                                   monkeypatch):
    """torch's SIGCHLD handler raises a worker's death wherever the loop is: inside torch.save, the zip writer's
    own RuntimeError ("unexpected pos ...") replaced it, and a job-wide SIGTERM's stop went out as that raw error
    (a flaky CI failure of the test above). It is found in the raised error's context (here the stop's write is
    made to fail so, without workers): the stop is the SIGTERM's, the last good checkpoint kept. (The trainer now
    also shuts its workers down before that write, which the test above runs through.)"""
    from cmax import interrupts

    real_get, real_save = train_mod._AtEpoch.__getitem__, train_mod._save_checkpoint
    sent, saved = [], []

    def sigterm_in_epoch_1(self, key):  # (once: a second SIGTERM stops at once, without the checkpoint)
        if key[0] == 1 and not sent:
            sent.append(key)
            os.kill(os.getpid(), signal.SIGTERM)
        return real_get(self, key)

    def save(path, state):  # (the stop's checkpoint, once the SIGTERM is noted: the worker's death raised in it)
        if interrupts.last_signal() != signal.SIGTERM:
            return real_save(path, state)
        saved.append(state["step"])
        try:
            raise RuntimeError("DataLoader worker (pid 12345) is killed by signal: Terminated. ")
        except RuntimeError:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 117952 vs 117904") from None

    monkeypatch.setattr(train_mod._AtEpoch, "__getitem__", sigterm_in_epoch_1)
    monkeypatch.setattr(train_mod, "_save_checkpoint", save)
    with interrupts.recording(), pytest.raises(KeyboardInterrupt):
        train(CFG, sim_file, tmp_path, progress=False)
    assert interrupts.last_signal() == signal.SIGTERM
    assert len(saved) == 1  # (the stop's checkpoint was tried, and failed)
    kept = load_checkpoint(tmp_path / "checkpoint.pt")["step"]
    assert kept == 3 < saved[0]  # (the last good one, the periodic checkpoint of step 3)
    # an error of its own in the write is not taken for a worker's death
    monkeypatch.setattr(train_mod, "_save_checkpoint",
                        lambda path, state: (_ for _ in ()).throw(RuntimeError("disk says no")))
    with pytest.raises(RuntimeError, match="^disk says no$"):
        train(CFG, sim_file, tmp_path / "other", progress=False)


_HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, f"{os.getpid()} elsewhere\\n".encode())
print("held", flush=True)
time.sleep(120)
"""


def test_a_run_folder_in_use_is_refused_and_a_killed_runs_lock_holds_nothing(straight, sim_file, tmp_path, capsys):
    """Two trainers on one run folder (two resumes, or a fresh run and a resume) were not kept apart: they
    would have interleaved their checkpoints and logs."""
    import socket
    import subprocess
    import sys

    from scripts.cli import main

    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    more = dataclasses.replace(CFG, steps=7)
    in_use = rf"{re.escape(str(copy))}: another training run is using this run folder \(process "
    with train_mod.run_lock(copy) as lock:  # (a lock of this process's own is another open file's: refused too)
        assert lock == copy / ".train.lock" and lock.read_text().split()[0] == str(os.getpid())
        me = rf"{os.getpid()} on {re.escape(socket.gethostname())}"
        with pytest.raises(train_mod.RunInUseError, match=rf"{in_use}{me} holds .*\.train\.lock\); wait for it to "
                                                          "finish"):
            train(more, sim_file, copy, resume=True, progress=False)
        with pytest.raises(train_mod.RunInUseError, match=in_use):  # a fresh run there, before its own refusal
            train(CFG, sim_file, copy, progress=False)
        args = ["train", "--data", str(sim_file), "--out", str(copy), "--resume", "--steps", "7", "--no-progress"]
        assert main(args) == 2 and "another training run is using this run folder" in capsys.readouterr().err
    assert not lock.exists()  # given up with the lock
    assert load_checkpoint(copy / "checkpoint.pt")["step"] == 6
    assert _rows(copy / "metrics.csv") == _rows(run / "metrics.csv")
    # another process's lock; killed (SIGKILL: nothing of it runs), its lock file stays but locks nothing
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(train_mod.RunInUseError, match=rf"{in_use}{holder.pid} on elsewhere holds"):
            train(more, sim_file, copy, resume=True, progress=False)
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert lock.exists()
    assert train(more, sim_file, copy, resume=True, progress=False)["steps"] == 7
    assert sorted(p.name for p in copy.iterdir()) == ["checkpoint.pt", "config.json", "metrics.csv"]


def test_same_seed_same_checkpoint_bytes(straight, sim_file, tmp_path):
    """Two runs with one seed write byte-identical checkpoints (the archive inside is not named after the
    random temporary file), so a file hash shows reproducibility."""
    _, run = straight
    train(CFG, sim_file, tmp_path, progress=False)
    assert (tmp_path / "checkpoint.pt").read_bytes() == (run / "checkpoint.pt").read_bytes()


def test_resume_refuses_other_data_and_exports_and_takes_paths_as_files(straight, sim_file, tmp_path, monkeypatch):
    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    assert load_checkpoint(copy / "checkpoint.pt")["data_files"] == [[sim_file.name, sim_file.stat().st_size]]
    other = tmp_path / "other_data.hdf5"
    shutil.copyfile(sim_file, other)
    with pytest.raises(CheckpointError, match=r"trained on other data \(sim_indoor_flying_s0_data.hdf5 "
                                              r"\(\d+ bytes\)\); now other_data.hdf5"):
        train(dataclasses.replace(CFG, steps=7), other, copy, resume=True, progress=False)
    # a path field given relative at the start and absolute (or with a trailing slash) now is the same file
    monkeypatch.chdir(tmp_path)
    rel = dataclasses.replace(CFG, teacher_files=("t.h5",))
    assert train_mod._differences(rel.to_dict(), dataclasses.replace(rel, teacher_files=(str(tmp_path / "t.h5"),))
                                  .to_dict()) == []
    assert train_mod._differences({"calib": "c"}, {"calib": "c/"}) == []
    assert train_mod._differences({"calib": "c"}, {"calib": "d"}) == ["calib: checkpoint 'c', now 'd'"]
    # a folder moved since the run started is the same input where the checkpoint has its fingerprint: the
    # camchain's and the maps' content (not other files of the folder), the teacher files' names and sizes
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "camchain-x.yaml").write_text("fx: 1\n")
    (tmp_path / "c" / "x_left_x_map.txt").write_text("0 1\n")
    old = {"calib": train_mod.path_fingerprint("calib", tmp_path / "c")}
    assert old["calib"][1][0] == "x_left_x_map.txt"
    shutil.move(tmp_path / "c", tmp_path / "d")
    (tmp_path / "d" / "notes.txt").write_text("not read")
    assert train_mod._differences({"calib": "c"}, {"calib": "d"}, old_prints=old) == []
    for name in ("camchain-x.yaml", "x_left_x_map.txt"):
        (tmp_path / "d" / name).write_text("edited\n")
        assert train_mod._differences({"calib": "c"}, {"calib": "d"}, old_prints=old) == [
            "calib: checkpoint 'c', now 'd'"]
    assert train_mod.path_fingerprint("calib", tmp_path / "nowhere") is None
    (tmp_path / "t.h5").write_bytes(b"12345")
    assert train_mod.path_fingerprint("teacher_files", [tmp_path / "t.h5"]) == [["t.h5", 5]]
    assert load_checkpoint(copy / "checkpoint.pt")["path_fingerprints"] == {}  # CFG names no file
    # a weights-only export in the run folder cannot be resumed: said so, no traceback
    exported = train_mod.export_checkpoint(copy / "checkpoint.pt", tmp_path / "slim.pt")
    shutil.copyfile(exported, copy / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="weights-only export"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)


def test_a_checkpoint_without_the_state_a_resume_needs_is_named(straight, sim_file, tmp_path):
    """A checkpoint without its RNG states, scheduler or epoch position gave a KeyError traceback on resume,
    and an optimiser state of other parameter groups torch's words naming no file."""
    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    for key in ("rng", "scheduler", "position"):
        torch.save({k: v for k, v in state.items() if k != key}, copy / "checkpoint.pt")
        with pytest.raises(CheckpointError, match=rf"cannot resume: .*checkpoint.pt has no '{key}' \(the training "
                                                  r"state a resume continues from\)"):
            train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    for key, value in (("position", -3), ("epoch", -1), ("epoch", "0")):  # (-3 drew other batches, silently)
        torch.save({**state, key: value}, copy / "checkpoint.pt")
        with pytest.raises(CheckpointError, match=rf"checkpoint.pt: checkpoint's '{key}' = {value!r}: must be a "
                                                  r"non-negative integer \(where in the data order the run stopped\)"):
            train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    torch.save({**state, "optimizer": {"state": {}, "param_groups": []}}, copy / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=r"cannot resume: the training state in .*checkpoint.pt does not fit "
                                              r"this run \(ValueError: loaded state dict has a different number"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    assert _rows(copy / "metrics.csv") == _rows(run / "metrics.csv")  # nothing of the run was touched


def test_a_run_log_that_is_not_text_is_named_before_anything_is_written(straight, sim_file, tmp_path):
    """The codec's "'utf-8' codec can't decode byte 0xff in position 0" named no file."""
    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    for name in ("metrics.csv", "validation.csv"):
        (copy / name).write_bytes(b"\xff\xfe step,epoch\n")
        (copy / "config.json").write_bytes(b"{}")  # (rewritten only once the logs are read)
        with pytest.raises(ValueError, match=rf"{name}: the run's log cannot be read as CSV text \('utf-8' codec"):
            train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
        assert (copy / "config.json").read_bytes() == b"{}"
        shutil.copyfile(run / "metrics.csv", copy / "metrics.csv")


def test_a_device_other_than_cpu_or_an_existing_gpu_is_named(sim_file, tmp_path, monkeypatch):
    """device = "meta" ran and failed in torch's words ("Tensor.item() cannot be called on meta tensors")."""
    with pytest.raises(ValueError, match="TrainConfig.device = 'meta': must be \"cpu\", \"cuda\""):
        train(dataclasses.replace(CFG, device="meta"), sim_file, tmp_path / "m", progress=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a machine of two GPUs, asked for a third
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ValueError, match="TrainConfig.device = 'cuda:2': this machine has 2 CUDA device"):
        train(dataclasses.replace(CFG, device="cuda:2"), sim_file, tmp_path / "m", progress=False)
    assert not (tmp_path / "m").exists()


def test_a_bad_device_names_the_field_and_the_config_file(tmp_path, capsys, monkeypatch):
    """device = "cuda:x" in a config file was refused only at train time, as "device 'cuda:x' is not a torch
    device", naming neither the field nor the file; a CUDA device on a machine without one, the same."""
    from learned.train_egodepth import EgoDepthConfig
    from scripts.cli import main

    path = tmp_path / "cfg.toml"
    for cls in (TrainConfig, EgoDepthConfig):
        path.write_text('device = "cuda:x"\n')
        with pytest.raises(ValueError, match=rf"cfg.toml: {cls.__name__}.device = 'cuda:x': not a torch device"):
            cls.from_toml(path)
    with pytest.raises(ValueError, match="TrainConfig.device = 'cuda:x': not a torch device"):
        TrainConfig(device="cuda:x")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    path.write_text('device = "cuda"\n')
    for model, cls in (("flow", "TrainConfig"), ("egodepth", "EgoDepthConfig")):
        assert main(["train", "--model", model, "--data", str(path), "--out", str(tmp_path / "run"), "--config",
                     str(path), "--no-progress"]) == 2
        assert f"cfg.toml: {cls}.device = 'cuda': this torch " in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("workers", [0, 1])
def test_a_bad_event_found_as_its_window_is_read_stops_the_run_naming_it(straight, sim_file, tmp_path, workers):
    """A NaN time between the rows checked as the file is opened stopped the run with the dataset's bare error
    (through a DataLoader worker: torch's message holding the worker's whole traceback), not naming the step
    or what was kept."""
    import h5py

    with h5py.File(sim_file, "r") as f:
        n = f["davis/left/events"].shape[0]
    checked = set(np.linspace(0, n - 1, 65).round().astype(int).tolist())  # (learned.dataset.SAMPLE_CHECK_EVENTS)
    row = next(i for i in range(3000, n) if i not in checked)
    bad = tmp_path / "bad_data.hdf5"
    shutil.copyfile(sim_file, bad)
    with h5py.File(bad, "r+") as f:
        values = f["davis/left/events"][row]
        values[2] = np.nan
        f["davis/left/events"][row] = values
    run = tmp_path / "run"
    config = dataclasses.replace(CFG, num_workers=workers, checkpoint_every=1)
    with pytest.raises(ValueError) as caught:  # (the first epoch draws every sample)
        train(config, bad, run, progress=False)
    message = str(caught.value)
    assert type(caught.value).__name__ == "TrainingDataError" and isinstance(caught.value, TrainingError)
    assert "Traceback" not in message and "\n" not in message
    step = int(re.match(r"step (\d+): the training data: ", message).group(1))
    assert re.search(r"bad_data.hdf5: davis/left/events: rows \[\d+, \d+\): field 't' holds 1 NaN/inf value\(s\), "
                     r"the first at index \d+ of these \d+ events \(t\[\d+\] = nan\): drop those events .* "
                     r"\(samples \[\d+, \d+\] of epoch 0\); stopped, the last good checkpoint is kept \(", message)
    assert (f"{run / 'checkpoint.pt'}, step {step - 1})" in message if step > 1
            else message.endswith("(none written yet)"))


def test_stale_temporaries_are_removed_and_cuda_needs_a_device(straight, sim_file, tmp_path):
    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    stale = [copy / ".checkpoint.pt.abc123.tmp", copy / ".metrics.csv.x.tmp"]
    for path in stale:
        path.write_bytes(b"left by a kill")
    keep = copy / ".other.tmp"
    keep.write_bytes(b"not ours")
    train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    assert not any(p.exists() for p in stale) and keep.exists()
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="TrainConfig.device = 'cuda'.*no CUDA device here"):
            train(dataclasses.replace(CFG, device="cuda"), sim_file, tmp_path / "c", progress=False)
    with pytest.raises(ValueError, match="not a torch device"):
        train(dataclasses.replace(CFG, device="gpu7"), sim_file, tmp_path / "g", progress=False)


def test_resume_without_checkpoint_and_bad_files(sim_file, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        train(CFG, sim_file, tmp_path / "empty", resume=True, progress=False)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a torch checkpoint .*starting with b'not a ch"):
        load_checkpoint(junk)
    torch.save({"weights": 1}, tmp_path / "other.pt")
    cut = tmp_path / "cut.pt"  # a zip archive, cut short: said so (was miniz's "failed finding central directory")
    cut.write_bytes((tmp_path / "other.pt").read_bytes()[:200])
    with pytest.raises(CheckpointError, match="cut.pt: the checkpoint is truncated: its zip archive has no end record "
                                              r"\(the file's 200 bytes .*\); use an intact copy of it"):
        load_checkpoint(cut)
    with pytest.raises(CheckpointError, match="not a cmax flow-network checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(dataclasses.replace(CFG, num_events=3000, batch_size=4), sim_file, tmp_path / "r", progress=False)


def test_a_truncated_or_damaged_checkpoint_is_named_with_what_to_do(straight, sim_file, tmp_path):
    """A run's checkpoint cut short gave torch's "PytorchStreamReader failed reading zip archive: failed finding
    central directory"; one with a changed byte in a weight loaded silently (torch.load checks no CRC-32)."""
    import io
    import zipfile

    _, run = straight
    data = (run / "checkpoint.pt").read_bytes()
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    (copy / "checkpoint.pt").write_bytes(data[:len(data) // 2])
    folder = (rf"the run folder {re.escape(str(copy))} keeps no earlier checkpoint \(each one replaces the last\): "
              "restore checkpoint.pt from a copy of it, or train again in a new run folder")
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(copy / 'checkpoint.pt'))}: the checkpoint is "
                                              rf"truncated: .*{folder}"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    # a byte changed inside a weight tensor: the member's CRC-32 no longer matches
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)  # (stored, not compressed: its bytes are in the file)
        start = data.index(z.read(info))
    flipped = bytearray(data)
    flipped[start + info.file_size // 2] ^= 0x01
    (copy / "checkpoint.pt").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match=rf"checkpoint.pt: the checkpoint is damaged: its member "
                                              rf"'{info.filename}' does not read back as written "
                                              rf"\(Bad CRC-32.*{folder}"):
        load_checkpoint(copy / "checkpoint.pt")
    # the intact file loads as before (and one written without checksums is not refused for lacking them)
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 6
    before = torch.serialization.get_crc32_options()
    torch.serialization.set_crc32_options(False)
    try:
        torch.save(torch.load(run / "checkpoint.pt", weights_only=False), tmp_path / "no_crc.pt")
    finally:
        torch.serialization.set_crc32_options(before)
    assert load_checkpoint(tmp_path / "no_crc.pt")["step"] == 6


def test_a_damaged_compressed_checkpoint_is_named(tmp_path, capsys):
    """A checkpoint zipped again with compression (torch.load reads those) whose compressed bytes are damaged: the
    archive check's zlib.error escaped it (a traceback of cmax info, train and predict), not a CheckpointError."""
    import io
    import zipfile

    from scripts.cli import main

    buf = io.BytesIO()
    torch.save({"weights": torch.arange(1000.0)}, buf)
    stored = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for info in stored.infolist():
            z.writestr(info.filename, stored.read(info.filename))
    data = bytearray(out.getvalue())
    assert torch.load(io.BytesIO(bytes(data)), weights_only=True)["weights"][-1] == 999.0  # (torch reads it)
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as z:
        info = z.getinfo(next(n for n in z.namelist() if n.endswith("data.pkl")))
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data[start] = 0x07  # the first deflate block's type: 3, which no block has ("invalid block type")
    bad = tmp_path / "zipped.pt"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"zipped\.pt: the checkpoint is damaged: its member '.*data\.pkl' "
                                              r"does not read back as written \(Error -3 while decompressing data"):
        load_checkpoint(bad)
    rc = main(["info", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "the checkpoint is damaged" in err, err


def test_a_checkpoint_without_the_config_prediction_reads_is_named(straight, sim_file, tmp_path):
    """A checkpoint of the right format whose config lacks 'crop' gave predict's KeyError: 'crop'."""
    from learned.predict import predict

    _, run = straight
    ckpt = load_checkpoint(run / "checkpoint.pt")
    for key, broken in (("crop", {**ckpt, "config": {k: v for k, v in ckpt["config"].items() if k != "crop"}}),
                        ("config", {**ckpt, "config": None})):
        torch.save(broken, tmp_path / "broken.pt")
        with pytest.raises(CheckpointError, match=f"broken.pt: checkpoint's (config has no )?'{key}'"):
            predict(tmp_path / "broken.pt", sim_file, 1, tmp_path / "p.h5", progress=False)


def test_a_hand_edited_checkpoint_entry_is_named_with_its_file_and_field(straight, sim_file, tmp_path, capsys):
    """A step of None or text, a crop of one integer or a num_events of text ended predict in a TypeError
    traceback or int()'s bare words (and a resume at the loop's int(ckpt["step"]))."""
    from learned.predict import predict
    from scripts.cli import main

    _, run = straight
    ckpt = load_checkpoint(run / "checkpoint.pt")
    path = tmp_path / "edited.pt"
    for field, value, why in (
            ("step", None, r"'step' = None: must be a non-negative integer"),
            ("step", "x", r"'step' = 'x': must be a non-negative integer"),
            ("step", True, r"'step' = True: must be a non-negative integer"),
            ("crop", 5, r"config 'crop' = 5: must be \[H, W\], two positive integers"),
            ("crop", [32, "64"], r"config 'crop' = \[32, '64'\]: must be \[H, W\]"),
            # (FlowNet's own words, naming neither the checkpoint nor its config)
            ("crop", [40, 40], r"config 'crop' = \[40, 40\]: must be \[H, W\], two positive integers, multiples of "
                               r"16 \(the network's input\)"),
            ("num_events", "600", r"config 'num_events' = '600': must be an integer >= 2")):
        edited = {**ckpt, field: value} if field == "step" else {**ckpt, "config": {**ckpt["config"], field: value}}
        torch.save(edited, path)
        message = rf"edited.pt: checkpoint's {why}.*\(a hand-edited or damaged checkpoint"
        with pytest.raises(CheckpointError, match=message):
            predict(path, sim_file, 1, tmp_path / "p.h5", progress=False)
        assert main(["predict", "--checkpoint", str(path), "--data", str(sim_file), "--dt", "1", "--out",
                     str(tmp_path / "p.h5"), "--no-progress"]) == 2
        assert re.search(message, capsys.readouterr().err)
        assert not (tmp_path / "p.h5").exists()
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    torch.save({**torch.load(copy / "checkpoint.pt", weights_only=False), "step": "x"}, copy / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=r"checkpoint.pt: checkpoint's 'step' = 'x'"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)


def test_a_hand_edited_arch_field_is_named_not_rounded(straight, sim_file, tmp_path, capsys):
    """The network was rebuilt with int() of the checkpoint's arch: a num_bins of 5.5 (or the text "5") built the
    5-bin network and predicted without a word; an odd base_channels gave the network's own words."""
    from learned.predict import predict
    from scripts.cli import main

    _, run = straight
    ckpt = load_checkpoint(run / "checkpoint.pt")
    path = tmp_path / "edited.pt"
    cases = [("num_bins", 5.5, r"'num_bins' = 5.5: must be an integer >= 2 \(the time bins"),
             ("num_bins", "5", r"'num_bins' = '5': must be an integer >= 2"),
             ("num_bins", True, r"'num_bins' = True: must be an integer >= 2"),
             ("num_bins", None, r"'num_bins' = '<missing>': must be an integer >= 2"),
             ("base_channels", 16.0, r"'base_channels' = 16.0: must be an even integer >= 2"),
             ("base_channels", 15, r"'base_channels' = 15: must be an even integer >= 2"),
             ("num_residual", 2.5, r"'num_residual' = 2.5: must be an integer in \[0, 100\]"),
             ("num_residual", 10 ** 9, r"'num_residual' = 1000000000: must be an integer in \[0, 100\]")]
    for key, value, why in cases:
        arch = {k: v for k, v in ckpt["arch"].items() if k != key}
        torch.save({**ckpt, "arch": arch if value is None else {**arch, key: value}}, path)
        message = rf"edited.pt: checkpoint's arch {why}.*\(a hand-edited or damaged checkpoint"
        with pytest.raises(CheckpointError, match=message):
            predict(path, sim_file, 1, tmp_path / "p.h5", progress=False)
        assert not (tmp_path / "p.h5").exists()
    assert main(["predict", "--checkpoint", str(path), "--data", str(sim_file), "--dt", "1", "--out",
                 str(tmp_path / "p.h5"), "--no-progress"]) == 2
    assert re.search(r"edited.pt: checkpoint's arch 'num_residual' = 1000000000", capsys.readouterr().err)


def test_a_hand_edited_max_flow_px_per_bin_is_named_not_read_with_float(straight, sim_file, tmp_path, capsys):
    """The flow head's bound went to float(): the text "1.5" or true built a tanh head without a word, and inf gave
    a NaN flow (inf * tanh(x / inf))."""
    from scripts.cli import main

    _, run = straight
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["arch"]["max_flow_px_per_bin"] is None
    path = tmp_path / "edited.pt"
    for value in ("1.5", True, float("inf"), float("nan"), 0, -2.0):
        torch.save({**ckpt, "arch": {**ckpt["arch"], "max_flow_px_per_bin": value}}, path)
        with pytest.raises(CheckpointError, match=rf"edited.pt: checkpoint's arch 'max_flow_px_per_bin' = "
                                                  rf"{re.escape(repr(value))}: must be a finite number > 0, or None "
                                                  r"\(a linear flow head\) \(a hand-edited or damaged checkpoint"):
            load_checkpoint(path)
    assert main(["predict", "--checkpoint", str(path), "--data", str(sim_file), "--dt", "1", "--out",
                 str(tmp_path / "p.h5"), "--no-progress"]) == 2
    assert re.search(r"edited.pt: checkpoint's arch 'max_flow_px_per_bin' = -2.0", capsys.readouterr().err)
    assert not (tmp_path / "p.h5").exists()
    torch.save({**ckpt, "arch": {**ckpt["arch"], "max_flow_px_per_bin": 4}}, path)  # (a whole number is a number)
    assert load_checkpoint(path)["arch"]["max_flow_px_per_bin"] == 4


class _RunsCode:
    """A pickled object that runs a command as it is loaded (what a plain pickle of a checkpoint allows)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (shutil.copyfile, (__file__, self.marker))


def test_a_checkpoint_saved_under_numpy_1_loads(straight, tmp_path):
    # a pickle names numpy's array constructor after the numpy that saved it: numpy.core before 2.0
    import io
    import zipfile

    _, run = straight
    data = (run / "checkpoint.pt").read_bytes()
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        names = z.namelist()
        contents = {n: z.read(n) for n in names}
    pkl = next(n for n in names if n.endswith("data.pkl"))
    assert b"numpy._core.multiarray" in contents[pkl] or b"numpy.core.multiarray" in contents[pkl]
    contents[pkl] = contents[pkl].replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for n in names:
            z.writestr(n, contents[n])
    (tmp_path / "np1.pt").write_bytes(out.getvalue())
    assert load_checkpoint(tmp_path / "np1.pt")["step"] == load_checkpoint(run / "checkpoint.pt")["step"]


def test_a_checkpoint_that_would_run_code_is_not_loaded(tmp_path):
    marker = tmp_path / "ran.txt"
    torch.save({"format": train_mod.CHECKPOINT_FORMAT, "model": {}, "arch": {}, "config": {}, "step": 1,
                "payload": _RunsCode(marker)}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match=r"evil.pt: holds objects other than a cmax checkpoint's \(Unsupported "
                                              r"global: GLOBAL shutil.copyfile\); not loaded"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()


def _assert_refused(path, cases) -> None:
    """Each ``(toml text, message pattern)`` of ``cases``, written to ``path``, is refused with that message."""
    for bad, why in cases:
        path.write_text(bad + "\n")
        with pytest.raises(ValueError, match=why):
            TrainConfig.from_toml(path)


def test_config_from_toml(tmp_path):
    path = tmp_path / "cfg.toml"
    path.write_text('[train]\nnum_events = 600\ncrop = [32, 64]\nwidth = "half"\nlr = 2e-4\n')
    c = TrainConfig.from_toml(path)
    assert (c.num_events, c.crop, c.width, c.lr, c.num_bins) == (600, (32, 64), "half", 2e-4, 9)
    assert TrainConfig.from_dict(c.to_dict()) == c
    path.write_text("num_events = 600\nbatch_sise = 4\n")
    with pytest.raises(ValueError, match=r"unknown TrainConfig field\(s\) \['batch_sise'\]; known"):
        TrainConfig.from_toml(path)
    path.write_text("lambda_outside = 1.0\n")  # the other network's setting: named as such
    with pytest.raises(ValueError, match=r"\['lambda_outside'\] \(settings of the egomotion \+ depth network: "
                                         r"cmax train --model egodepth\)"):
        TrainConfig.from_toml(path)
    path.write_text("[train]\nextra = {a = 1}\n")  # reserved, a setting of neither network: not named as the other's
    with pytest.raises(ValueError, match=r"unknown TrainConfig field\(s\) \['extra'\]; known") as refused:
        TrainConfig.from_toml(path)
    assert "egomotion" not in str(refused.value)
    _assert_refused(path, [
        ("crop = 5", "TrainConfig.crop = 5: must be \\(H, W\\), two integers"),
        ('betas = 0.9', "TrainConfig.betas = 0.9: must be two numbers"),
        ('teacher_files = 5', "TrainConfig.teacher_files = 5: must be a list of paths"),
        ('max_flow_px_per_bin = "x"', "TrainConfig.max_flow_px_per_bin = 'x': must be a number"),
    ])
    assert TrainConfig(teacher_files="one.h5").teacher_files == ("one.h5",)
    path.write_text("crop = [30, 64]\n")
    with pytest.raises(ValueError, match="multiples of 16"):
        TrainConfig.from_toml(path)
    path.write_text("lr = [\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        TrainConfig.from_toml(path)
    path.write_bytes(b"PK\x03\x04\x80\x81 a checkpoint given as the config")  # named, not the codec's bare words
    with pytest.raises(ValueError, match="cfg.toml: not a TOML text file \\(not UTF-8"):
        TrainConfig.from_toml(path)
    with pytest.raises(ValueError, match="width"):
        TrainConfig(width="huge")


def test_config_values_of_the_wrong_type_or_range_are_named(tmp_path):
    """Not a TypeError of the check itself, a bare path error later, or numpy's unnamed seed limit."""
    path = tmp_path / "cfg.toml"
    _assert_refused(path, [
        ("width = [1]", r"TrainConfig.width = \[1\]: must be one of"),
        ("seed = 4294967296", r"TrainConfig.seed = 4294967296: must be an integer in \[0, 2\*\*32\)"),
        ("val_data = 5\nval_gt = 6", "TrainConfig.val_data = 5: must be a path"),
        ('val_data = "d.hdf5"\nval_gt = 6', "TrainConfig.val_gt = 6: must be a path"),
        # torch read 5 as cuda:5 and true as its own argument error, naming neither the field nor the file
        ("device = 5", "cfg.toml: TrainConfig.device = 5: must be a torch device name"),
        ("device = true", "cfg.toml: TrainConfig.device = True: must be a torch device name"),
        # settings that are not a table: "'int' object is not iterable", or a list's items read as field names
        ("train = 5", r"cfg.toml: train = 5: the settings go in a \[train\] table"),
        ("train = [1]", r"cfg.toml: train = \[1\]: the settings go in a \[train\] table"),
    ])
    with pytest.raises(ValueError, match=r"the settings must be a table of TrainConfig fields, got list \[1, 2\]"):
        TrainConfig.from_dict([1, 2])  # (a run's config.json holding a list)
    assert TrainConfig(device=torch.device("cpu")).device == "cpu"
    assert TrainConfig(seed=2 ** 32 - 1).seed == 2 ** 32 - 1
    # a path object is kept as text, as config.json and the checkpoint store it
    c = TrainConfig(val_data=tmp_path / "d.hdf5", val_gt=tmp_path / "g.hdf5")
    assert (c.val_data, c.val_gt) == (str(tmp_path / "d.hdf5"), str(tmp_path / "g.hdf5"))


def test_absurd_sizes_are_named_with_their_bound(tmp_path, capsys):
    """threads = 100000 exhausted the process's resources and killed it, a canvas_margin_px near 2**63 gave the
    loss kernel's raw integer error and a huge num_bins torch's allocation error, naming no setting."""
    from scripts.cli import main

    path = tmp_path / "cfg.toml"
    _assert_refused(path, [
        ("threads = 100000", r"cfg.toml: TrainConfig.threads = 100000: must be at most 1024 \(this machine has "),
        ("num_bins = 1000000000", r"TrainConfig.num_bins = 1000000000: a batch's event volume \(batch_size 8 x "
                                  r"num_bins x crop 256 x 256, float32\) would take 1.953e\+06 GiB, over the 16 GiB"),
        ("canvas_margin_px = 9223372036854775000", r"TrainConfig.canvas_margin_px = 9223372036854775000: the loss's "
                                                   r"canvas of a batch .* over the 16 GiB a batch's tensor may take"),
    ])
    _assert_refused(path, [  # (100,000 worker processes forked; 10**9 residual blocks built until memory ran out)
        ("num_workers = 100000", r"TrainConfig.num_workers = 100000: must be at most 256 \(DataLoader worker"),
        ("num_residual = 1000000000", r"TrainConfig.num_residual = 1000000000: must be at most 100"),
    ])
    assert (TrainConfig(num_workers=256).num_workers, TrainConfig(num_residual=100).num_residual) == (256, 100)
    # (steps = 10**12 trained on, with every step's loss kept in memory, until stopped by hand or out of memory)
    _assert_refused(path, [("steps = 1000000000000", r"TrainConfig.steps = 1000000000000: must be at most 1000000000 "
                                                     r"\(optimiser steps")])
    assert TrainConfig(steps=10 ** 9).steps == 10 ** 9
    ok = TrainConfig(threads=1024, num_bins=900, canvas_margin_px=1000)  # generous: far past any sensible run
    assert (ok.threads, ok.num_bins, ok.canvas_margin_px) == (1024, 900, 1000)
    with pytest.raises(ValueError, match="EgoDepthConfig.num_bins = 10000000"):
        from learned.train_egodepth import EgoDepthConfig

        EgoDepthConfig(num_bins=10 ** 7)
    assert main(["train", "--data", str(path), "--out", str(tmp_path / "run"), "--threads", "100000",
                 "--no-progress"]) == 2
    assert "--threads 100000: must be at most 1024" in capsys.readouterr().err
    assert main(["train", "--data", str(path), "--out", str(tmp_path / "run"), "--steps", str(10 ** 10),
                 "--no-progress"]) == 2
    assert "--steps 10000000000: must be at most 1000000000" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_learning_rate_or_weight_decay_past_float32_is_named(tmp_path):
    """Adam's first step moves a weight by lr / (1 - betas[0]), converted to the weights' float32: past its range
    (lr 1e38, weight_decay 1e39) the first step failed with torch's bare "value cannot be converted to type float
    without overflow", naming neither the step nor the setting."""
    from learned.train_egodepth import EgoDepthConfig

    path = tmp_path / "cfg.toml"
    _assert_refused(path, [
        ("lr = 1e38", r"cfg.toml: TrainConfig.lr = 1e\+38: is too large: Adam's first step moves a weight by up to "
                      r"lr / \(1 - betas\[0\]\) = 1e\+39, past float32's largest number \(3.403e\+38"),
        ("lr = 1e36\nbetas = [0.999, 0.999]", r"TrainConfig.lr = 1e\+36: is too large: .* = 1e\+39"),
        ("weight_decay = 1e39", r"TrainConfig.weight_decay = 1e\+39: is past float32's largest number"),
    ])
    with pytest.raises(ValueError, match=r"EgoDepthConfig.lr = 1e\+38: is too large"):
        EgoDepthConfig(lr=1e38)
    assert TrainConfig(lr=3e37, weight_decay=3e38).lr == 3e37  # (a first step of 3e38: still a float32)


def test_config_takes_numpy_numbers_as_the_values_they_are():
    """A numpy number (an np.arange sweep's np.int64 batch size, an np.float32 learning rate) or np.bool_ was refused
    as "TrainConfig.batch_size = np.int64(4): must be a positive integer", which it is; it is held as the Python
    value it stands for (what config.json and the checkpoint, read with weights_only, hold)."""
    from learned.train_egodepth import EgoDepthConfig

    for cls in (TrainConfig, EgoDepthConfig):
        cfg = cls(batch_size=np.int64(4), lr=np.float32(0.5), seed=np.uint32(7), random_start=np.bool_(False))
        assert cfg == cls(batch_size=4, lr=0.5, seed=7, random_start=False)
        assert [type(v) for v in (cfg.batch_size, cfg.lr, cfg.seed, cfg.random_start)] == [int, float, int, bool]
    with pytest.raises(ValueError, match=r"^TrainConfig.batch_size = True: must be a positive integer$"):
        TrainConfig(batch_size=np.bool_(True))


def test_config_values_that_would_be_misread_are_refused(tmp_path):
    """A fractional or textual crop was truncated / converted, the text "no" for a switch counted as true, and
    an infinite flow bound passed the check to give a NaN loss at step 1."""
    path = tmp_path / "cfg.toml"
    _assert_refused(path, [
        ("crop = [32.5, 64]", r"TrainConfig.crop = \[32.5, 64\]: must be \(H, W\), two integers"),
        ('crop = ["32", "64"]', r"TrainConfig.crop = \['32', '64'\]: must be \(H, W\), two integers"),
        ('random_crop = "no"', "TrainConfig.random_crop = 'no': must be true or false"),
        ("random_start = 0", "TrainConfig.random_start = 0: must be true or false"),
        ('random_flip = "false"', "TrainConfig.random_flip = 'false': must be true or false"),
        ("max_flow_px_per_bin = inf", "TrainConfig.max_flow_px_per_bin = inf: must be a finite number"),
    ])
    path.write_text("crop = [32, 64]\nrandom_crop = false\nmax_flow_px_per_bin = 2.5\n")
    c = TrainConfig.from_toml(path)
    assert (c.crop, c.random_crop, c.max_flow_px_per_bin) == ((32, 64), False, 2.5)
    assert TrainConfig(crop=np.array([32, 64])).crop == (32, 64)  # numpy integers are integers


def test_torn_metrics_row_and_disk_full_keep_the_run_consistent(straight, sim_file, tmp_path, monkeypatch):
    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    with open(copy / "metrics.csv", "a") as fh:
        fh.write("7,1,0.0005,2.")  # a row torn by a kill
    train(CFG, sim_file, copy, resume=True, progress=False)  # nothing left to do; the log is repaired
    assert _rows(copy / "metrics.csv") == _rows(run / "metrics.csv")

    def disk_full(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(train_mod.torch, "save", disk_full)
    with pytest.raises(OSError, match="No space left"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    # torch's own error on a full disk ("unexpected pos ...") names no file: said to be the disk, with the path
    import cmax.atomic

    def torch_full(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 1596864 vs 1596752")

    monkeypatch.setattr(train_mod.torch, "save", torch_full)
    monkeypatch.setattr(train_mod, "free_bytes", lambda path: 512)
    with pytest.raises(OSError, match=r"checkpoint.pt: cannot be written, its disk has 512 bytes free "
                                      r"\(torch.save: \[enforce fail .*unexpected pos") as e:
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    assert e.value.errno == 28
    monkeypatch.setattr(train_mod, "free_bytes", cmax.atomic.free_bytes)  # room on the disk: torch's error as it is
    with pytest.raises(RuntimeError, match="unexpected pos"):
        train(dataclasses.replace(CFG, steps=7), sim_file, copy, resume=True, progress=False)
    monkeypatch.undo()
    assert load_checkpoint(copy / "checkpoint.pt")["step"] == 6  # the previous checkpoint survives
    assert _same_weights(run / "checkpoint.pt", copy / "checkpoint.pt")
    assert sorted(p.name for p in copy.iterdir()) == ["checkpoint.pt", "config.json", "metrics.csv"]


def test_validation_aee_after_every_checkpoint(sim_file, tmp_path, capsys):
    gt = sim_file.with_name(sim_file.name.replace("_data.hdf5", "_gt.hdf5"))
    cfg = dataclasses.replace(CFG, steps=2, checkpoint_every=1, val_data=str(sim_file), val_gt=str(gt),
                              val_num_events=500)
    s = train(cfg, sim_file, tmp_path, progress=False)
    assert [v["step"] for v in s["validation"]] == [1, 2]
    # printed without the bar too (a log file keeps the figures; the CLI draws bars on a terminal only)
    out = capsys.readouterr().out
    assert "step 1: validation AEE" in out and "step 2: validation AEE" in out
    assert all(v["aee"] > 0 and v["n_windows"] > 0 for v in s["validation"])
    with open(tmp_path / "validation.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["step", "aee", "outlier_pct", "n_windows"] and [r[0] for r in rows[1:]] == ["1", "2"]
    again = train(dataclasses.replace(cfg, steps=3), sim_file, tmp_path, resume=True, progress=False)
    assert [v["step"] for v in again["validation"]] == [3]
    with open(tmp_path / "validation.csv", newline="") as fh:
        assert [r[0] for r in csv.reader(fh)][1:] == ["1", "2", "3"]
    with pytest.raises(ValueError, match="val_data and val_gt go together"):
        dataclasses.replace(CFG, val_data=str(sim_file))


def test_a_resume_validates_a_periodic_checkpoint_whose_validation_did_not_run(sim_file, tmp_path, monkeypatch):
    """A Ctrl-C during a step that ends on checkpoint_every writes that checkpoint but not its validation; the
    resume adds the missing row instead of leaving validation.csv without it."""
    gt = sim_file.with_name(sim_file.name.replace("_data.hdf5", "_gt.hdf5"))
    cfg = dataclasses.replace(CFG, steps=4, checkpoint_every=2, val_data=str(sim_file), val_gt=str(gt),
                              val_num_events=500)
    straight = train(cfg, sim_file, tmp_path / "straight", progress=False)
    assert [v["step"] for v in straight["validation"]] == [2, 4]

    def ctrl_c(out):
        os.kill(os.getpid(), signal.SIGINT)  # in the middle of step 2, the step of the first checkpoint
        return out

    real = _hook_loss(monkeypatch, 2, ctrl_c)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(cfg, sim_file, tmp_path / "run", progress=False)
    finally:
        signal.signal(signal.SIGINT, outer)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 2
    assert not (tmp_path / "run" / "validation.csv").exists()
    monkeypatch.setattr(train_mod, "_loss_fn", real)
    resumed = train(cfg, sim_file, tmp_path / "run", resume=True, progress=False)
    assert resumed["validation"] == straight["validation"]
    assert _rows(tmp_path / "run" / "metrics.csv") == _rows(tmp_path / "straight" / "metrics.csv")
    with open(tmp_path / "run" / "validation.csv", newline="") as a, \
            open(tmp_path / "straight" / "validation.csv", newline="") as b:
        assert list(csv.reader(a)) == list(csv.reader(b))

def test_missing_validation_files_are_named_before_training(sim_file, tmp_path):
    """Not found only by the first validation, after checkpoint_every steps of training, as a bare path."""
    gt = sim_file.with_name(sim_file.name.replace("_data.hdf5", "_gt.hdf5"))
    for data, truth, key in ((tmp_path / "no_data.hdf5", gt, "val_data"),
                             (sim_file, tmp_path / "no_gt.hdf5", "val_gt")):
        cfg = dataclasses.replace(CFG, steps=2, checkpoint_every=1, val_data=str(data), val_gt=str(truth))
        missing = data if key == "val_data" else truth
        with pytest.raises(FileNotFoundError, match=f"TrainConfig.{key} = '{missing}': no such file"):
            train(cfg, sim_file, tmp_path / "run", progress=False)
        assert not (tmp_path / "run").exists()


def test_a_validation_window_longer_than_the_sequence_is_named_before_training(sim_file, tmp_path):
    """A val_dt past the validation sequence's frames scored an AEE of NaN over 0 windows at every checkpoint,
    silently."""
    from cmax.mvsec import MvsecData

    gt = sim_file.with_name(sim_file.name.replace("_data.hdf5", "_gt.hdf5"))
    with MvsecData(sim_file) as data:
        frames = data.image_ts.shape[0]
    cfg = dataclasses.replace(CFG, steps=2, checkpoint_every=1, val_data=str(sim_file), val_gt=str(gt),
                              val_dt=frames)
    with pytest.raises(ValueError, match=rf"TrainConfig.val_dt = {frames}: the validation sequence .*_data.hdf5 has "
                                         rf"{frames} grayscale frames, so no window of val_dt frames \(at most "
                                         rf"{frames - 1} there\)"):
        train(cfg, sim_file, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_dataloader_workers_and_progress_bar_give_the_same_run(straight, sim_file, tmp_path, capsys):
    summary, _ = straight
    s = train(dataclasses.replace(CFG, num_workers=2), sim_file, tmp_path, progress=True)
    assert s["losses"] == summary["losses"]
    assert "train" in capsys.readouterr().err  # the tqdm bar


def test_a_data_loading_worker_that_dies_stops_the_run_naming_the_step_and_the_run_resumes(straight, sim_file,
                                                                                            tmp_path, monkeypatch):
    """A worker killed (the out-of-memory killer's SIGKILL, here its own) came out as torch's bare RuntimeError
    "DataLoader worker (pid N) is killed by signal: Killed.", naming neither the step nor what was kept, nor that
    a resume goes on (raised by torch's SIGCHLD handler wherever the loop was)."""
    summary, run = straight
    main_pid, real = os.getpid(), train_mod._AtEpoch.__getitem__

    def dies_in_epoch_1(self, key):  # (the 6th batch: its worker starts it after the checkpoint of step 3)
        if key[0] == 1 and os.getpid() != main_pid:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, key)

    monkeypatch.setattr(train_mod._AtEpoch, "__getitem__", dies_in_epoch_1)
    # (torch says it one of two ways, by which of its checks saw the death first: its SIGCHLD handler's "is killed
    # by signal: Killed", or the loader's wait for the batch, "exited unexpectedly")
    with pytest.raises(TrainingError, match=r"step [4-6]: a data-loading worker died \(DataLoader worker \(pid(\(s\))? "
                                            r"\d+\) (is killed by signal: Killed|exited unexpectedly).*last good "
                                            r"checkpoint is kept \(.*step 3\); continue it with resume=True "
                                            r"\(--resume\)"):
        train(dataclasses.replace(CFG, num_workers=1), sim_file, tmp_path, progress=False)
    monkeypatch.setattr(train_mod._AtEpoch, "__getitem__", real)
    resumed = train(dataclasses.replace(CFG, num_workers=1), sim_file, tmp_path, resume=True, progress=False)
    assert resumed["start_step"] == 3 and resumed["losses"] == summary["losses"][3:]
    assert _same_weights(run / "checkpoint.pt", tmp_path / "checkpoint.pt")


class _PidSamples:
    """A toy dataset: each sample is (index, epoch, pid of the process that loaded it)."""

    def __init__(self, n):
        self.n, self.epoch = n, 0

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return i, self.epoch, os.getpid()


def test_one_loader_serves_every_epoch_with_each_epochs_draws(tmp_path):
    # 10 samples in batches of 2: 5 batches an epoch, 12 steps run into a third epoch; two workers load them
    seen = []
    model = torch.nn.Linear(1, 1)

    def step_terms(batch):
        seen.extend(batch)
        return {"loss": (model.weight ** 2).sum()}

    cfg = dataclasses.replace(CFG, steps=12, checkpoint_every=12, num_workers=2)
    train_mod.run_training(cfg, tmp_path, None, model, _PidSamples(10), list, step_terms, "toy", {}, progress=False)
    assert len(seen) == 24
    assert len({pid for _, _, pid in seen}) == 2 and os.getpid() not in {pid for _, _, pid in seen}  # started once
    for e in range(3):
        got = [i for i, epoch, _ in seen if epoch == e]
        order = np.random.default_rng([CFG.seed, e]).permutation(10).tolist()
        assert got == order[:len(got)] and len(got) == (10 if e < 2 else 4)
    with open(tmp_path / "metrics.csv", newline="") as fh:
        assert [r[1] for r in csv.reader(fh)][1:] == ["0"] * 5 + ["1"] * 5 + ["2"] * 2


def test_every_process_takes_the_same_batches_per_epoch():
    # 11 samples, 2 processes, batches of 2: rank 0's share holds 6 samples, but both take 2 batches an epoch
    runs = [list(train_mod._RunBatches(11, 5, 0, 0, 4, 2, 11 // 4, rank, 2)) for rank in (0, 1)]
    order = np.random.default_rng([5, 0]).permutation(11)
    for rank, batches in enumerate(runs):
        assert [b[0][0] for b in batches] == [0, 0, 1, 1]
        assert [i for _, i in batches[0] + batches[1]] == order[rank::2][:4].tolist()
    both = {i for b in runs[0][:2] + runs[1][:2] for _, i in b}
    assert both == set(order[:8].tolist())  # one step's batches together: the single-process batch of 4
    # a resume mid-epoch (position 1) continues with the same batches
    assert list(train_mod._RunBatches(11, 5, 0, 1, 3, 2, 2, 0, 2)) == runs[0][1:]


def test_teacher_term_schedule_resume_and_config(sim_file, tmp_path):
    from learned.train import teacher_weight_at
    from scripts.cli import main

    teacher = tmp_path / "teacher.h5"
    assert main(["solve", str(sim_file), "--window-events", str(CFG.num_events), "--out", str(teacher),
                 "--no-progress"]) == 0
    cfg = dataclasses.replace(CFG, teacher_files=(str(teacher),), teacher_weight=0.5, teacher_steps=4,
                              random_flip=True)
    assert [teacher_weight_at(cfg, s) for s in range(6)] == [0.5, 0.375, 0.25, 0.125, 0.0, 0.0]
    full = train(cfg, sim_file, tmp_path / "a", progress=False)
    rows = _rows(tmp_path / "a" / "metrics.csv")
    head = rows[0]
    weights = [float(r[head.index("teacher_weight")]) for r in rows[1:]]
    assert weights == [0.5, 0.375, 0.25, 0.125, 0.0, 0.0]
    assert all(float(r[head.index("teacher")]) > 0 for r in rows[1:])
    # the loss holds the weighted teacher term: loss = timestamp + smooth + w * teacher
    for r in rows[1:]:
        total = sum(float(r[head.index(k)]) for k in ("timestamp", "smooth"))
        total += float(r[head.index("teacher_weight")]) * float(r[head.index("teacher")])
        assert float(r[head.index("loss")]) == pytest.approx(total, rel=1e-5)
    # resume mid-schedule continues the same curve
    train(dataclasses.replace(cfg, steps=3), sim_file, tmp_path / "b", progress=False)
    resumed = train(cfg, sim_file, tmp_path / "b", resume=True, progress=False)
    assert resumed["losses"] == full["losses"][3:]
    with pytest.raises(ValueError, match="teacher_weight > 0 needs teacher_files"):
        train(TrainConfig(teacher_weight=1.0, teacher_steps=10), sim_file, tmp_path / "c", progress=False)
    with pytest.raises(ValueError, match="teacher_steps >= 1"):
        TrainConfig(teacher_weight=1.0)
    with pytest.raises(ValueError, match="loss_normalize"):
        TrainConfig(loss_normalize="mean")


def test_export_checkpoint_predicts_the_same(straight, sim_file, tmp_path):
    from learned.predict import predict
    from learned.train import export_checkpoint

    _, run = straight
    slim = export_checkpoint(run / "checkpoint.pt", tmp_path / "slim.pt")
    assert slim.stat().st_size < 0.6 * (run / "checkpoint.pt").stat().st_size
    a = predict(run / "checkpoint.pt", sim_file, 1, tmp_path / "a.h5", progress=False)
    b = predict(slim, sim_file, 1, tmp_path / "b.h5", progress=False)
    from cmax.result_file import read_result

    np.testing.assert_array_equal(read_result(a).flow_px_per_s, read_result(b).flow_px_per_s)
    assert "optimizer" not in load_checkpoint(slim)


def test_the_export_is_written_while_the_run_folder_is_locked(straight, sim_file, tmp_path, monkeypatch):
    """cmax train --export copied the checkpoint after the run had given up its folder's lock: a resume started
    in that gap could replace the checkpoint before it was copied."""
    from scripts.cli import main

    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    seen = []
    real = train_mod.export_checkpoint

    def export(checkpoint, out):  # what another trainer starting now would find
        try:
            with train_mod.run_lock(copy):
                seen.append("free")
        except train_mod.RunInUseError:
            seen.append("locked")
        return real(checkpoint, out)

    monkeypatch.setattr(train_mod, "export_checkpoint", export)
    slim = tmp_path / "slim.pt"
    assert main(["train", "--data", str(sim_file), "--out", str(copy), "--resume", "--steps", "7", "--no-progress",
                 "--export", str(slim)]) == 0
    assert seen == ["locked"]
    assert load_checkpoint(slim)["step"] == 7 and load_checkpoint(slim)["resumable"] is False
    out = train(dataclasses.replace(CFG, steps=8), sim_file, copy, resume=True, progress=False, export=slim)
    assert seen == ["locked", "locked"] and out["export"] == slim and load_checkpoint(slim)["step"] == 8


def test_a_process_other_than_the_first_writes_no_export_and_says_none(straight, sim_file, tmp_path, monkeypatch,
                                                                      capsys):
    """Under torchrun only process 0 writes the --export copy (export_under_lock); the other processes' cmax train
    then read the summary's "export", which they lack: a KeyError traceback, and a failed rank for torchrun."""
    from scripts.cli import main

    _, run = straight
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    shutil.copytree(run, copy / "rank1")  # (process 1's own checkpoint and logs, out of process 0's way)
    monkeypatch.setattr(train_mod, "distributed_rank_world", lambda: (1, 1))
    slim = tmp_path / "slim.pt"
    assert main(["train", "--data", str(sim_file), "--out", str(copy), "--resume", "--steps", "7", "--no-progress",
                 "--export", str(slim)]) == 0
    out = capsys.readouterr().out
    assert "weights only" not in out and f"checkpoint -> {copy / 'rank1' / 'checkpoint.pt'}" in out
    assert not slim.exists() and load_checkpoint(copy / "rank1" / "checkpoint.pt")["step"] == 7


def test_tensorboard_scalars_when_installed(sim_file, tmp_path, monkeypatch):
    # tensorboard is not installed here: a stand-in SummaryWriter records what the trainer would log
    import sys
    import types

    logged = []
    purges = []

    class FakeWriter:
        def __init__(self, log_dir, purge_step=None):
            self.log_dir = log_dir
            purges.append(purge_step)

        def add_scalar(self, tag, value, step):
            logged.append((tag, float(value), int(step)))

        def close(self):
            logged.append(("closed", 0.0, 0))

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    summary = train(dataclasses.replace(CFG, steps=2), sim_file, tmp_path, progress=False)
    losses = [(v, s) for t, v, s in logged if t == "loss"]
    assert losses == [(pytest.approx(x), i + 1) for i, x in enumerate(summary["losses"])]
    assert {t for t, _, _ in logged} >= {"loss", "lr", "timestamp", "smooth", "closed"}
    # a resume hides what the run logged past its checkpoint (it logs those steps again), as metrics.csv
    # drops their rows; a fresh run hides a stale log's from step 1
    train(dataclasses.replace(CFG, steps=3), sim_file, tmp_path, resume=True, progress=False)
    assert purges == [1, 3]
    monkeypatch.delitem(sys.modules, "torch.utils.tensorboard")
    monkeypatch.setattr("builtins.__import__", _refusing_import("torch.utils.tensorboard"))
    assert train_mod.tensorboard_writer(tmp_path / "tb") is None


def _refusing_import(name):
    import builtins

    real = builtins.__import__

    def imp(mod, *args, **kwargs):
        if mod == name:
            raise ImportError(f"no {name}")
        return real(mod, *args, **kwargs)

    return imp


def test_threads_setting(straight, sim_file, tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="threads"):
        dataclasses.replace(CFG, threads=0)
    with pytest.raises(ValueError, match="threads"):
        TrainConfig(threads=1.5)
    _, run = straight
    shutil.copytree(run, tmp_path / "run")
    calls = []
    real = torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (calls.append(n), real(n)))
    before = torch.get_num_threads()
    # a thread count is not part of the run: resuming with another is allowed (two more steps here)
    out = train(dataclasses.replace(CFG, steps=8, threads=1), sim_file, tmp_path / "run", resume=True,
                progress=False)
    assert out["start_step"] == 6 and out["steps"] == 8
    assert calls == [1, before] and torch.get_num_threads() == before


def test_resume_of_a_run_saved_before_a_field_existed(straight, sim_file, tmp_path):
    """A run whose checkpoint predates a config field resumes while the field keeps its default (and is
    refused when it does not)."""
    _, run = straight
    shutil.copytree(run, tmp_path / "run")
    ckpt_path = tmp_path / "run" / "checkpoint.pt"
    ckpt = torch.load(ckpt_path, weights_only=False)
    del ckpt["config"]["val_region"], ckpt["config"]["teacher_steps"]  # as if saved by an older version
    torch.save(ckpt, ckpt_path)
    with pytest.raises(CheckpointError, match="teacher_steps"):
        train(dataclasses.replace(CFG, steps=7, teacher_steps=5), sim_file, tmp_path / "run", resume=True,
              progress=False)
    out = train(dataclasses.replace(CFG, steps=7), sim_file, tmp_path / "run", resume=True, progress=False)
    assert out["start_step"] == 6 and out["steps"] == 7


def test_a_workers_death_seen_first_on_its_connection_is_named_and_its_pids_unwatched(monkeypatch):
    """A worker's SIGKILL can reach the trainer first as the end of its connection (ConnectionResetError from the
    loader), torch's SIGCHLD handler raising "DataLoader worker (pid N) is killed" only later, wherever the stopping
    run then was (releasing its lock: a bare RuntimeError past the handler that names the step, seen in CI). The
    death is read from torch's worker check there, and the workers are shut down, which takes their pids off the
    SIGCHLD watch."""
    from torch.utils.data._utils import signal_handling

    class Loaded:
        shut = 0

        def _shutdown_workers(self):
            self.shut += 1

    died = RuntimeError("DataLoader worker (pid 123) is killed by signal: Killed. ")

    def fails():
        raise died

    loaded = Loaded()
    monkeypatch.setattr(signal_handling, "_error_if_any_worker_fails", fails)
    assert train_mod._dead_worker_error(loaded) is died and loaded.shut == 1
    monkeypatch.setattr(signal_handling, "_error_if_any_worker_fails", lambda: None)
    assert train_mod._dead_worker_error(loaded) is None and loaded.shut == 1  # (a reset of another cause: raised)
    train_mod._stop_workers(None)  # (no loader yet, or workers = 0: nothing to stop)


def _toy_run(tmp_path, validate=None, **changes):
    """``run_training`` of a one-weight model on :class:`_PidSamples` (10 samples, 5 batches of 2 an epoch), in the
    main process; returns (summary, metrics rows without the seconds)."""
    model = torch.nn.Linear(1, 1)

    def step_terms(batch):
        return {"loss": ((model.weight - 3.0) ** 2).sum() + 0.0 * len(batch)}

    cfg = dataclasses.replace(CFG, **changes)
    summary = train_mod.run_training(cfg, tmp_path, None, model, _PidSamples(10), list, step_terms, "toy", {},
                                     validate=validate, progress=False)
    return summary, _rows(tmp_path / "metrics.csv")


def test_the_learning_rate_falls_every_lr_decay_epochs_epochs(tmp_path):
    """lr * lr_decay ** (epoch // lr_decay_epochs): with lr_decay_epochs = 2, epochs 0 and 1 at lr, 2 and 3 at half
    of it, 4 at a quarter (CFG's lr_decay_epochs = 1 cannot tell epoch // 1 from epoch)."""
    _, rows = _toy_run(tmp_path, steps=21, checkpoint_every=21, lr_decay_epochs=2)
    lrs = [float(r[2]) for r in rows[1:]]
    assert [int(r[1]) for r in rows[1:]] == [0] * 5 + [1] * 5 + [2] * 5 + [3] * 5 + [4]
    assert lrs == [1e-3] * 10 + [5e-4] * 10 + [2.5e-4]


def test_a_checkpoint_at_an_epochs_end_holds_the_next_epochs_state(tmp_path):
    """A run that ends with an epoch's last batch saves (epoch + 1, position 0) and the scheduler stepped to it
    (the module's exact resume: 'the next epoch's state is what is saved'), not the old epoch at its end."""
    _toy_run(tmp_path, steps=5, checkpoint_every=5)
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert (ckpt["step"], ckpt["epoch"], ckpt["position"]) == (5, 1, 0)
    assert ckpt["scheduler"]["last_epoch"] == 1
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == 5e-4


def test_validation_after_every_checkpoint_and_once_at_the_end(tmp_path):
    """``validate(step)`` runs after each periodic checkpoint (steps 3, 6) and after the final one (step 7); a
    final checkpoint right after a periodic one (steps = 6) is not validated twice."""
    for steps, want in ((7, [3, 6, 7]), (6, [3, 6])):
        seen = []
        run = tmp_path / f"run{steps}"
        summary, _ = _toy_run(run, validate=lambda step, s=seen: (s.append(step), {"step": step, "aee": 0.5,
                                                                                  "n_windows": 1})[1],
                              steps=steps, checkpoint_every=3)
        assert seen == want and [v["step"] for v in summary["validation"]] == want
        with open(run / "validation.csv", newline="") as fh:
            assert [int(r[0]) for r in list(csv.reader(fh))[1:]] == want


def test_a_fresh_run_seeds_the_global_generators_whatever_ran_before(tmp_path):
    """A fresh run seeds Python's, numpy's and torch's global generators from ``seed``: its checkpoint (the RNG
    states it stores for an exact resume included) does not depend on what drew from them before it."""
    _toy_run(tmp_path / "a", steps=2, checkpoint_every=2)
    random.random(), np.random.random(), torch.rand(1)  # (a draw from each, as other code in the process may make)
    _toy_run(tmp_path / "b", steps=2, checkpoint_every=2)
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False)["rng"] for r in "ab")
    assert a["python"] == b["python"] == random.Random(CFG.seed).getstate()
    assert all(np.array_equal(x, y) for x, y in zip(a["numpy"], b["numpy"], strict=True))
    assert np.array_equal(a["numpy"][1], np.random.RandomState(CFG.seed).get_state()[1])
    assert torch.equal(a["torch"], b["torch"])
    assert torch.equal(a["torch"], torch.Generator().manual_seed(CFG.seed).get_state())


def test_a_hand_edited_num_events_under_2_is_named(straight, tmp_path):
    """A training sample holds at least 2 events (a window's span): a checkpoint's config num_events of 1 is
    refused as it loads, 2 is taken."""
    _, run = straight
    ckpt = load_checkpoint(run / "checkpoint.pt")
    path = tmp_path / "edited.pt"
    torch.save({**ckpt, "config": {**ckpt["config"], "num_events": 1}}, path)
    with pytest.raises(CheckpointError, match=r"edited.pt: checkpoint's config 'num_events' = 1: must be an "
                                              r"integer >= 2"):
        load_checkpoint(path)
    torch.save({**ckpt, "config": {**ckpt["config"], "num_events": 2}}, path)
    assert load_checkpoint(path)["config"]["num_events"] == 2
