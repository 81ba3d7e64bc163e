"""Data-parallel training (DistributedDataParallel, gloo) with 2 CPU processes: the same weights as one
process with the combined batch; process 0 writes the run folder."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from eval.simulator import simulate
from learned.train import TrainConfig, distributed_rank_world, load_checkpoint, train

# 10 samples: 5 steps an epoch for 2 processes of batch 1, so 7 steps cross an epoch (and the rate's decay)
CFG = TrainConfig(num_events=600, crop=(32, 64), num_bins=5, batch_size=1, steps=7, checkpoint_every=7,
                  lr=1e-3, lr_decay=0.5, lr_decay_epochs=1, seed=3, random_crop=True, random_start=True)


def _worker(rank: int, world: int, init_file: str, data: str, run_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        assert distributed_rank_world() == (rank, world)
        torch.set_num_threads(1)
        train(CFG, data, run_dir, progress=False)
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="no gloo backend")
def test_two_processes_match_one_process_with_the_combined_batch(tmp_path):
    data = simulate("indoor_flying", tmp_path / "sim", duration_s=0.2, seed=0, progress=False,
                    camera_scale=0.25)["data"]
    run = tmp_path / "ddp"
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(data), str(run)), nprocs=2, join=True)
    single = train(dataclasses.replace(CFG, batch_size=2), data, tmp_path / "single", progress=False)
    half = train(CFG, data, tmp_path / "half", progress=False)  # one process, its own batch of 1: not the same
    a = load_checkpoint(run / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "single" / "checkpoint.pt")
    c = load_checkpoint(tmp_path / "half" / "checkpoint.pt")
    assert a["step"] == b["step"] == c["step"] == 7
    assert (a["epoch"], a["position"]) == (b["epoch"], b["position"]) == (1, 2)

    def gap(x, y):  # mean absolute weight difference
        diffs = torch.cat([(x["model"][k] - y["model"][k]).abs().flatten() for k in x["model"]])
        return float(diffs.mean())

    # Adam turns float-rounding differences of near-zero gradients into weight differences of up to the
    # learning rate on a few elements, and they grow step by step, so the check is on the mean: the
    # 2-process run sits far closer to the combined batch than a run on another batch does (measured
    # 0.14 of it after 7 steps, under 0.05 after 3)
    assert gap(a, b) < 0.25 * gap(c, b)
    # each step's loss: the processes' mean is the combined batch's, up to the same growing rounding
    # (measured 2e-7 at step 1 to 1.3e-2 at step 7; consecutive steps' losses differ by 0.09 to 0.64)
    losses = [[float(row.split(",")[3]) for row in (folder / "metrics.csv").read_text().splitlines()[1:]]
              for folder in (run, run / "rank1", tmp_path / "single")]
    gaps = [abs((x + y) / 2 - z) for x, y, z in zip(*losses, strict=True)]
    assert max(gaps[:3]) < 1e-4 and max(gaps) < 0.05
    moved = sum(float((a["model"][k] - load_checkpoint(run / "rank1" / "checkpoint.pt")["model"][k]).abs().max())
                for k in a["model"])
    assert moved == 0.0  # the processes hold the same weights
    epochs_lrs = [[row.split(",")[1:3] for row in (folder / "metrics.csv").read_text().splitlines()[1:]]
                  for folder in (run, run / "rank1", tmp_path / "single")]
    assert epochs_lrs[0] == epochs_lrs[1] == epochs_lrs[2]  # every process in the same epoch, at the same rate
    assert [e for e, _ in epochs_lrs[0]] == ["0"] * 5 + ["1"] * 2
    assert single["steps"] == half["steps"] == 7
    assert distributed_rank_world() == (0, 1)
