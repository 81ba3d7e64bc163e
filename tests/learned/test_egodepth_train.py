"""learned.train_egodepth: every term in metrics.csv, exact resume, the separate checkpoint format (a flow
checkpoint refused by name and vice versa), config checks."""

from __future__ import annotations

import csv
import dataclasses
import shutil

import pytest
import torch

from learned.predict import predict
from learned.predict_egodepth import predict_egodepth
from learned.train import KNOWN_FORMATS, CheckpointError, TrainConfig, load_checkpoint, train
from learned.train_egodepth import (
    CHECKPOINT_FORMAT,
    EgoDepthConfig,
    build_egodepth_model,
    load_egodepth_checkpoint,
    train_egodepth,
)
from tests.learned._egodepth_data import CROP, depth_teacher_file, small_stereo_sequence

# 5177 left events: 6 samples of 800, 3 batches of 2 per epoch: 4 steps cross an epoch boundary
BASE = {"num_events": 800, "crop": CROP, "num_bins": 5, "batch_size": 2, "steps": 4, "checkpoint_every": 2,
        "lr": 1e-3, "seed": 3, "width": "quarter", "census_window": 3}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return small_stereo_sequence(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="module")
def cfg(seq):
    return EgoDepthConfig(**BASE, calib=str(seq["calib_dir"]))


@pytest.fixture(scope="module")
def straight(seq, cfg, tmp_path_factory):
    run = tmp_path_factory.mktemp("straight")
    return train_egodepth(cfg, seq["data"], run, progress=False), run


def _rows(path):
    with open(path, newline="") as fh:
        return [r[:-1] for r in csv.reader(fh)]


def test_defaults_follow_the_paper():
    c = EgoDepthConfig()
    assert (c.lambda_stereo, c.lambda_consistency, c.lambda_smooth) == (1.0, 0.1, 0.2)
    assert (c.num_events, c.crop, c.num_bins) == (30000, (256, 256), 9)
    assert c.architecture()["max_disparity_px"] == 256.0
    assert KNOWN_FORMATS[CHECKPOINT_FORMAT][1] == "egodepth"


def test_metrics_log_every_term_and_the_checkpoint_holds_the_cameras(straight):
    summary, run = straight
    rows = _rows(run / "metrics.csv")
    header = rows[0]
    for term in ("temporal", "stereo", "consistency", "smoothness"):
        assert term in header and all(f"{term}_{s}" in header for s in range(4))
    assert [r[0] for r in rows[1:]] == ["1", "2", "3", "4"] and summary["steps"] == 4
    ckpt = load_egodepth_checkpoint(run / "checkpoint.pt")
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["step"] == 4
    assert ckpt["cameras"]["right"]["baseline_m"] == pytest.approx(0.0999)


def test_resume_matches_an_uninterrupted_run(straight, seq, cfg, tmp_path):
    summary, run = straight
    first = train_egodepth(dataclasses.replace(cfg, steps=2), seq["data"], tmp_path, progress=False)
    rest = train_egodepth(cfg, seq["data"], tmp_path, resume=True, progress=False)
    assert first["losses"] + rest["losses"] == summary["losses"]
    assert _rows(tmp_path / "metrics.csv") == _rows(run / "metrics.csv")
    a, b = load_checkpoint(run / "checkpoint.pt", CHECKPOINT_FORMAT), load_checkpoint(tmp_path / "checkpoint.pt",
                                                                                       CHECKPOINT_FORMAT)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    with pytest.raises(CheckpointError, match=r"another config \(lambda_stereo: checkpoint 1.0, now 0.5"):
        train_egodepth(dataclasses.replace(cfg, lambda_stereo=0.5), seq["data"], tmp_path, resume=True,
                       progress=False)
    # the calibration folder moved: the same content, so the run resumes from the new place; another
    # calibration is refused
    moved = tmp_path.parent / f"{tmp_path.name}_calib_moved"
    shutil.copytree(seq["calib_dir"], moved)
    train_egodepth(dataclasses.replace(cfg, steps=5, calib=str(moved)), seq["data"], tmp_path, resume=True,
                   progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt", CHECKPOINT_FORMAT)["step"] == 5
    camchain = next(moved.glob("camchain-*.yaml"))
    camchain.write_text(camchain.read_text() + "\n# edited\n")
    with pytest.raises(CheckpointError, match="another config \\(calib: .* changed since the checkpoint"):
        train_egodepth(dataclasses.replace(cfg, steps=6, calib=str(moved)), seq["data"], tmp_path, resume=True,
                       progress=False)


def test_flow_and_egodepth_checkpoints_are_told_apart(straight, seq, tmp_path):
    _, run = straight
    ego = run / "checkpoint.pt"
    with pytest.raises(CheckpointError, match=r"not a cmax flow-network checkpoint .*egomotion \+ depth network "
                                              r"\(use --model egodepth\)"):
        load_checkpoint(ego)
    with pytest.raises(CheckpointError, match="use --model egodepth"):
        predict(ego, seq["data"], 1, tmp_path / "p.h5", progress=False)
    flow_cfg = TrainConfig(num_events=800, crop=CROP, num_bins=5, batch_size=2, steps=1, seed=0)
    flow_run = tmp_path / "flow"
    train(flow_cfg, seq["data"], flow_run, progress=False)
    with pytest.raises(CheckpointError, match=r"not a cmax egomotion \+ depth network checkpoint .*flow-network "
                                              r"\(use --model flow\)"):
        load_egodepth_checkpoint(flow_run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="use --model flow"):
        predict_egodepth(flow_run / "checkpoint.pt", seq["data"], 1, tmp_path / "q.h5", progress=False)
    with pytest.raises(CheckpointError, match="use --model flow"):
        train_egodepth(EgoDepthConfig(**BASE, calib=str(seq["calib_dir"])), seq["data"], flow_run, resume=True,
                       progress=False)
    with pytest.raises(CheckpointError, match="use --model egodepth"):
        train(flow_cfg, seq["data"], run, resume=True, progress=False)


def test_config_checks(seq, tmp_path):
    with pytest.raises(ValueError, match="calib.*required"):
        train_egodepth(EgoDepthConfig(**BASE), seq["data"], tmp_path, progress=False)
    with pytest.raises(ValueError, match="census_window"):
        EgoDepthConfig(census_window=4)
    # a census window of 10001 (10**8 channels a pixel) gave torch's allocation error, naming no setting
    with pytest.raises(ValueError, match=r"EgoDepthConfig.census_window = 10001: the census of a batch's images "
                                         r"\(batch_size 8 x \(w\*w - 1\) channels x crop 256 x 256, float32\) would "
                                         r"take 1.954e\+05 GiB, over the 16 GiB"):
        EgoDepthConfig(census_window=10001)
    assert EgoDepthConfig(census_window=51).census_window == 51  # (generous: the default is 5)
    # past the census's own bound (cmax.census.MAX_WINDOW) on a crop small enough for the memory bound: named
    # here, not at the first step's loss
    with pytest.raises(ValueError, match=r"EgoDepthConfig.census_window = 53: must be at most 51 "
                                         r"\(cmax.census.MAX_WINDOW\)"):
        EgoDepthConfig(census_window=53, crop=(32, 32))
    with pytest.raises(ValueError, match="EgoDepthConfig.camera"):
        EgoDepthConfig(camera="right")
    with pytest.raises(ValueError, match="EgoDepthConfig.val_data"):
        EgoDepthConfig(val_data="a", val_gt="b")
    with pytest.raises(ValueError, match="EgoDepthConfig.random_flip"):
        EgoDepthConfig(random_flip=True)
    with pytest.raises(ValueError, match="EgoDepthConfig.stereo_resolution"):
        EgoDepthConfig(stereo_resolution="coarse")
    with pytest.raises(ValueError, match="EgoDepthConfig.outside_margin_px"):
        EgoDepthConfig(outside_margin_px=-1.0)
    with pytest.raises(ValueError, match="EgoDepthConfig.pose_teacher_weight"):
        EgoDepthConfig(pose_teacher_weight=-1.0)
    with pytest.raises(ValueError, match="pose_teacher_weight.*teacher_steps"):
        EgoDepthConfig(pose_teacher_weight=1.0)
    with pytest.raises(TypeError, match="train_egodepth"):
        train(EgoDepthConfig(**BASE, calib=str(seq["calib_dir"])), seq["data"], tmp_path / "f", progress=False)
    path = tmp_path / "cfg.toml"
    path.write_text('[train]\nnum_events = 800\ncrop = [48, 64]\nlambda_consistency = 0.3\ncalib = "x"\n')
    c = EgoDepthConfig.from_toml(path)
    assert (c.lambda_consistency, c.calib, c.lambda_smooth) == (0.3, "x", 0.2)
    assert EgoDepthConfig.from_dict(c.to_dict()) == c


def test_stereo_tau_ref_is_a_time_of_the_window():
    """stereo_tau_ref, the time the stereo term's count images are warped to, was taken outside the window: 1e9
    warped every event off the images (a stereo term of empty images, without a word), -1 extrapolated the flow
    back a whole window. The window's ends are fine."""
    for bad in (-1.0, 1.5, 1e9):
        with pytest.raises(ValueError, match=rf"EgoDepthConfig.stereo_tau_ref = {bad!r}: must be in \[0, 1\]"):
            EgoDepthConfig(stereo_tau_ref=bad)
    assert [EgoDepthConfig(stereo_tau_ref=t).stereo_tau_ref for t in (0.0, 1)] == [0.0, 1]


def test_dither_px_is_bounded_by_the_crop():
    """dither_px = 1e9 was taken: every event was moved off the crop, and the temporal and stereo terms were of no
    event, trained on without a word. At most the crop's smaller side (a sub-pixel dither is meant)."""
    for bad, crop in ((1e9, (256, 256)), (64.5, (64, 96))):
        with pytest.raises(ValueError, match=rf"EgoDepthConfig.dither_px = {bad!r}: must be at most the crop's "
                                             rf"smaller side, {min(crop)} px"):
            EgoDepthConfig(dither_px=bad, crop=crop)
    assert EgoDepthConfig(dither_px=64, crop=(64, 96)).dither_px == 64


def test_inherited_fields_are_named_as_the_egodepth_config(tmp_path):
    """The fields EgoDepthConfig inherits from TrainConfig were named TrainConfig.x, in an egodepth config."""
    path = tmp_path / "ego.toml"
    for bad, why in (("lr = -1.0", "EgoDepthConfig.lr = -1.0: must be > 0"),
                     ("crop = [30, 64]", r"EgoDepthConfig.crop = \(30, 64\): must be \(H, W\), positive multiples"),
                     ('width = "huge"', "EgoDepthConfig.width = 'huge': must be one of"),
                     ("threads = 0", "EgoDepthConfig.threads = 0: must be None"),
                     ("crop = 5", "EgoDepthConfig.crop = 5: must be")):
        path.write_text(f"[train]\n{bad}\n")
        with pytest.raises(ValueError, match=f"ego.toml: {why}"):
            EgoDepthConfig.from_toml(path)
    with pytest.raises(ValueError, match="TrainConfig.lr = -1.0"):  # (the flow network's own, as before)
        TrainConfig(lr=-1.0)
    with pytest.raises(ValueError, match="EgoDepthConfig.device = 'meta': must be"):
        train_egodepth(EgoDepthConfig(**BASE, calib="c", device="meta"), "d.hdf5", tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_depth_teacher_term_is_logged_and_weighted_while_it_lasts(seq, cfg, tmp_path):
    teacher, _, _ = depth_teacher_file(seq, tmp_path, BASE["num_events"])
    c = dataclasses.replace(cfg, steps=3, teacher_files=(str(teacher),), teacher_weight=2.0, teacher_steps=2)
    summary = train_egodepth(c, seq["data"], tmp_path / "run", progress=False)
    rows = _rows(tmp_path / "run" / "metrics.csv")
    col = {name: i for i, name in enumerate(rows[0])}
    weights = [float(r[col["teacher_weight"]]) for r in rows[1:]]
    assert weights == [2.0, 1.0, 0.0]  # falling linearly to 0 at teacher_steps
    for r, w in zip(rows[1:], weights, strict=True):
        base = sum(lam * float(r[col[t]]) for t, lam in (("temporal", 1.0), ("stereo", 1.0), ("consistency", 0.1),
                                                        ("smoothness", 0.2)))
        assert float(r[col["teacher"]]) > 0
        assert float(r[col["loss"]]) == pytest.approx(base + w * float(r[col["teacher"]]), rel=1e-5)
    assert summary["steps"] == 3
    with pytest.raises(ValueError, match="teacher_weight > 0 needs teacher_files"):
        train_egodepth(dataclasses.replace(cfg, teacher_weight=1.0, teacher_steps=5), seq["data"], tmp_path / "x",
                       progress=False)


def test_a_depth_teacher_trains_with_rectified_events(seq, cfg, tmp_path):
    """rectify = true with a teacher: the trainer hands the dataset the teacher's way onto the rectified grid
    (the dataset refuses the pair without it); on the simulator's pinhole that way is the identity, so the
    teacher term of the first step is the unrectified run's."""
    teacher, _, _ = depth_teacher_file(seq, tmp_path, BASE["num_events"])
    c = dataclasses.replace(cfg, steps=1, teacher_files=(str(teacher),), teacher_weight=1.0, teacher_steps=2)
    train_egodepth(dataclasses.replace(c, rectify=True), seq["data"], tmp_path / "rect", progress=False)
    train_egodepth(c, seq["data"], tmp_path / "raw", progress=False)
    rect, raw = _rows(tmp_path / "rect" / "metrics.csv"), _rows(tmp_path / "raw" / "metrics.csv")
    col = rect[0].index("teacher")
    assert float(rect[1][col]) > 0
    assert float(rect[1][col]) == pytest.approx(float(raw[1][col]), rel=1e-3)


def test_pose_teacher_term_is_logged_and_weighted_while_it_lasts(seq, cfg, tmp_path):
    teacher, _, _ = depth_teacher_file(seq, tmp_path, BASE["num_events"])
    c = dataclasses.replace(cfg, steps=3, teacher_files=(str(teacher),), pose_teacher_weight=3.0, teacher_steps=3)
    train_egodepth(c, seq["data"], tmp_path / "run", progress=False)
    rows = _rows(tmp_path / "run" / "metrics.csv")
    col = {name: i for i, name in enumerate(rows[0])}
    assert "teacher" not in col  # the depth teacher is off (teacher_weight 0)
    weights = [float(r[col["pose_teacher_weight"]]) for r in rows[1:]]
    assert weights == pytest.approx([3.0, 2.0, 1.0])
    for r, w in zip(rows[1:], weights, strict=True):
        base = sum(lam * float(r[col[t]]) for t, lam in (("temporal", 1.0), ("stereo", 1.0), ("consistency", 0.1),
                                                        ("smoothness", 0.2)))
        assert float(r[col["pose_teacher"]]) > 0
        assert float(r[col["loss"]]) == pytest.approx(base + w * float(r[col["pose_teacher"]]), rel=1e-5)
    with pytest.raises(ValueError, match="needs teacher_files"):
        train_egodepth(dataclasses.replace(cfg, pose_teacher_weight=1.0, teacher_steps=5), seq["data"],
                       tmp_path / "x", progress=False)


def test_a_pose_teacher_file_without_motion_is_named_before_training(seq, cfg, tmp_path):
    """It gave pose_teacher_loss's KeyError (a traceback in cmax train) at the first step."""
    from cmax.result_file import read_result, write_result

    teacher, _, _ = depth_teacher_file(seq, tmp_path, BASE["num_events"])
    r = read_result(teacher)
    still = write_result(tmp_path / "depth_only.h5", dataclasses.replace(r, extras={
        k: v for k, v in r.extras.items() if k not in ("angular_velocity_rad_per_s", "linear_velocity")}))
    c = dataclasses.replace(cfg, steps=1, teacher_files=(str(still),), pose_teacher_weight=1.0, teacher_steps=2)
    with pytest.raises(ValueError, match="pose_teacher_weight > 0: teacher file .*depth_only.h5 holds no motion"):
        train_egodepth(c, seq["data"], tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    # the depth teacher alone needs no motion
    c = dataclasses.replace(c, pose_teacher_weight=0.0, teacher_weight=1.0)
    assert train_egodepth(c, seq["data"], tmp_path / "depth", progress=False)["steps"] == 1


def test_a_flow_checkpoint_as_init_is_named_without_the_model_advice(seq, cfg, tmp_path):
    """--init with a flow-network checkpoint said "(use --model flow)": no advice for a run that needs its own."""
    flow_format = next(f for f, (_, model) in KNOWN_FORMATS.items() if model == "flow")
    torch.save({"format": flow_format}, tmp_path / "flow.pt")
    c = dataclasses.replace(cfg, steps=1, init_checkpoint=str(tmp_path / "flow.pt"))
    with pytest.raises(CheckpointError, match=r"init_checkpoint \(cmax train --init\): .*flow.pt is a checkpoint of "
                                              r"the flow-network; an egomotion \+ depth run starts from an egomotion "
                                              r"\+ depth checkpoint") as e:
        train_egodepth(c, seq["data"], tmp_path / "run", progress=False)
    assert "--model flow" not in str(e.value) and not (tmp_path / "run").exists()


def test_a_pose_stage_from_a_checkpoint_trains_the_pose_head_only(straight, seq, cfg, tmp_path):
    _, run = straight
    init = load_egodepth_checkpoint(run / "checkpoint.pt")["model"]
    stage = dataclasses.replace(cfg, steps=2, init_checkpoint=str(run / "checkpoint.pt"), reset_pose_head=True,
                                train_only_pose=True, seed=5)
    train_egodepth(stage, seq["data"], tmp_path / "a", progress=False)
    after = load_egodepth_checkpoint(tmp_path / "a" / "checkpoint.pt")["model"]
    fresh_pose = {k: v for k, v in build_egodepth_model(cfg.architecture(), seed=5).state_dict().items()
                  if k.startswith("pose.")}
    for k, v in after.items():
        if k.startswith("pose."):  # re-seeded, then trained
            assert not torch.equal(v, init[k]) and not torch.equal(v, fresh_pose[k])
        else:  # frozen at the init checkpoint's weights
            assert torch.equal(v, init[k]), k
    # resumed, the frozen weights stay frozen, and the run equals an uninterrupted one
    train_egodepth(dataclasses.replace(stage, steps=1), seq["data"], tmp_path / "b", progress=False)
    train_egodepth(stage, seq["data"], tmp_path / "b", resume=True, progress=False)
    resumed = load_egodepth_checkpoint(tmp_path / "b" / "checkpoint.pt")["model"]
    assert all(torch.equal(resumed[k], after[k]) for k in after)
    # the whole network from the checkpoint (no reset, nothing frozen): every weight moves on from it
    train_egodepth(dataclasses.replace(cfg, steps=1, init_checkpoint=str(run / "checkpoint.pt")), seq["data"],
                   tmp_path / "c", progress=False)
    whole = load_egodepth_checkpoint(tmp_path / "c" / "checkpoint.pt")["model"]
    assert not torch.equal(whole["encoder.0.weight"], init["encoder.0.weight"])
    other = dataclasses.replace(cfg, steps=1, width="half", init_checkpoint=str(run / "checkpoint.pt"))
    with pytest.raises(CheckpointError, match="init_checkpoint is of another architecture"):
        train_egodepth(other, seq["data"], tmp_path / "d", progress=False)
    # a missing init checkpoint is named as the setting that gave it, not only as "PATH: no such checkpoint"
    gone = dataclasses.replace(cfg, steps=1, init_checkpoint=str(tmp_path / "gone.pt"))
    with pytest.raises(CheckpointError,
                       match=r"EgoDepthConfig.init_checkpoint \(cmax train --init\): .*gone.pt: no such"):
        train_egodepth(gone, seq["data"], tmp_path / "e", progress=False)
    with pytest.raises(ValueError, match="EgoDepthConfig.train_only_pose"):
        EgoDepthConfig(train_only_pose=1)


def test_dataloader_workers_give_the_same_run(straight, seq, cfg, tmp_path):
    summary, _ = straight
    s = train_egodepth(dataclasses.replace(cfg, num_workers=2, steps=2), seq["data"], tmp_path, progress=False)
    assert s["losses"] == summary["losses"][:2]


def test_kept_checkpoint_matches_its_recipe():
    from pathlib import Path

    import learned
    from learned.train_egodepth import egodepth_model_from_checkpoint

    folder = Path(learned.__file__).resolve().parent / "checkpoints"
    ckpt = load_egodepth_checkpoint(folder / "egodepth_quarter_sim.pt")
    # two stages: depth (egodepth_quarter_sim.toml), then the pose head from it (..._pose.toml)
    depth_stage = EgoDepthConfig.from_toml(folder / "egodepth_quarter_sim.toml")
    recipe = EgoDepthConfig.from_toml(folder / "egodepth_quarter_sim_pose.toml")
    assert recipe.train_only_pose and recipe.reset_pose_head and not depth_stage.train_only_pose
    assert ckpt["arch"] == recipe.architecture() == depth_stage.architecture() and ckpt["step"] == recipe.steps
    # paths aside; a field added after the checkpoint was trained must hold its default in the recipe
    skip = ("teacher_files", "calib", "init_checkpoint", "threads")  # paths, and what leaves the run unchanged
    saved = {k: v for k, v in ckpt["config"].items() if k not in skip}
    now = {k: v for k, v in recipe.to_dict().items() if k not in skip}
    defaults = EgoDepthConfig().to_dict()
    assert saved == {k: v for k, v in now.items() if k in saved}
    assert {k: v for k, v in now.items() if k not in saved} == {k: defaults[k] for k in now if k not in saved}
    assert ckpt["cameras"]["right"]["baseline_m"] > 0 and ckpt["cameras"]["left"]["sensor_size"] == [130, 173]
    model = egodepth_model_from_checkpoint(ckpt)
    out = model(torch.zeros(1, recipe.num_bins, 64, 64))
    assert out["pose"].shape == (1, 6) and out["disparity"][-1].shape == (1, 1, 64, 64)


def test_the_teacher_weight_goes_on_from_the_resumed_step(seq, cfg, tmp_path):
    """The teacher's weight is that of the optimiser step a batch is for: a run resumed at step 1 goes on with 1.0
    and 0.0 (teacher_steps = 2), not from 2.0 again, so the resumed run's log is the uninterrupted one's."""
    teacher, _, _ = depth_teacher_file(seq, tmp_path, BASE["num_events"])
    c = dataclasses.replace(cfg, steps=3, teacher_files=(str(teacher),), teacher_weight=2.0, teacher_steps=2)
    train_egodepth(dataclasses.replace(c, steps=1), seq["data"], tmp_path / "run", progress=False)
    train_egodepth(c, seq["data"], tmp_path / "run", resume=True, progress=False)
    rows = _rows(tmp_path / "run" / "metrics.csv")
    col = {name: i for i, name in enumerate(rows[0])}
    assert [int(r[0]) for r in rows[1:]] == [1, 2, 3]
    assert [float(r[col["teacher_weight"]]) for r in rows[1:]] == [2.0, 1.0, 0.0]
