"""Unsupervised training of the flow network (:class:`learned.network.FlowNet`) on the shared loss.

:func:`train` runs Adam on :func:`learned.losses.flow_loss` (timestamp loss at every decoder scale plus
Charbonnier smoothness) over :class:`learned.dataset.EventWindowDataset` samples. Everything is set by a
:class:`TrainConfig` (a plain dataclass, loadable from TOML with :meth:`TrainConfig.from_toml`).

Defaults. The paper (Zhu et al. 2019, "Implementation Details") gives N = 30000 events per sample, a
256 x 256 central crop, B = 9 bins and lambda_1 = 1.0 (smoothness); it does not state the optimiser
settings. Those follow EV-FlowNet (Zhu et al. 2018), the paper's base network: Adam, learning rate
1e-5, multiplied by 0.8 every 4 epochs, batch size 8. The width defaults to ``"quarter"`` (0.89 M
parameters) so that a CPU run is practical; the paper's network is ``"full"``. Training samples use a
random crop and a random start offset (augmentation; ``random_crop`` / ``random_start``).

Run folder (``run_dir``):

* ``checkpoint.pt``: the last checkpoint, written atomically (:func:`cmax.atomic.atomic_path`) every
  ``checkpoint_every`` steps and at the end: model, optimiser and scheduler state, step, epoch, the
  position in the epoch, the RNG states of python / numpy / torch, the config and the architecture;
* ``metrics.csv``: one row per step (every loss term separately, learning rate, seconds), appended
  and flushed as it goes; on resume the rows after the checkpoint's step are dropped first;
* ``config.json``: the config of the run;
* with validation configured (``val_data``, ``val_gt``): ``validation.csv`` (step, AEE, outlier %,
  windows) after every checkpoint, and ``val/`` (the last prediction and its evaluation).

Exact resume: the data order of epoch ``e`` is ``numpy.random.default_rng([seed, e]).permutation``
(the dataset's own draws depend only on seed, epoch and index), so a checkpoint's (epoch, batch
position) fixes the rest of the run; ``train(..., resume=True)`` continues with the same loss curve
and weights as an uninterrupted run (the tests hold this, on CPU, single process).

A non-finite loss or gradient stops the run with :class:`TrainingError` naming the step, before the
optimiser step; the last good checkpoint is kept as it was. Not done here: multi-GPU / multi-node
(DistributedDataParallel).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from cmax.atomic import atomic_path, write_text_atomic

try:
    import tomllib
except ImportError:  # Python 3.10: the tomli backport, if installed
    try:
        import tomli as tomllib
    except ImportError:
        tomllib = None

from .dataset import EventWindowDataset, collate_event_windows
from .losses import flow_loss
from .network import WIDTHS, FlowNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "TrainConfig",
    "TrainingError",
    "build_model",
    "load_checkpoint",
    "train",
]

CHECKPOINT_FORMAT = "cmax-flownet-checkpoint-v1"
CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.csv"

# Config fields that may change between a run and its resumption (they do not change the loss curve).
_RESUMABLE_CHANGES = ("steps", "checkpoint_every", "num_workers", "device", "val_data", "val_gt", "val_dt",
                      "val_num_events")
VALIDATION_NAME = "validation.csv"


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss or gradient); the message names the step."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or of another architecture / config."""


@dataclass
class TrainConfig:
    """Training settings (see the module docstring for where the defaults come from).

    Data: ``num_events`` N per sample, ``crop`` (H, W) (multiples of 16), ``num_bins`` B, ``camera``,
    ``random_crop`` / ``random_start`` (augmentation). Network: ``width`` (``"full"``, ``"half"``,
    ``"quarter"``), ``num_residual``, ``max_flow_px_per_bin`` (None: linear head). Loss:
    ``lambda_smooth`` (lambda_1), ``smooth_eps``, ``backend`` (``"auto"``: numba on CPU, torch on GPU).
    Optimiser: Adam with ``lr``, ``weight_decay``, ``betas``; the rate times ``lr_decay`` every
    ``lr_decay_epochs`` epochs. Loop: ``batch_size``, ``steps`` (total optimiser steps),
    ``checkpoint_every`` steps, ``seed`` (network init, data order and draws), ``num_workers``
    (DataLoader), ``device``. Validation (optional): with ``val_data`` (a ``*_data.hdf5``) and ``val_gt``
    (its ``*_gt.hdf5``, e.g. a simulated sequence), the AEE over windows of ``val_dt`` frames
    (:func:`learned.predict.predict` with ``val_num_events`` events, default ``num_events``, then
    :func:`eval.evaluate.evaluate_flow`, standard protocol, every window) after every checkpoint.
    """

    num_events: int = 30000
    crop: tuple[int, int] = (256, 256)
    num_bins: int = 9
    camera: str = "left"
    random_crop: bool = True
    random_start: bool = True
    width: str = "quarter"
    num_residual: int = 2
    max_flow_px_per_bin: float | None = None
    lambda_smooth: float = 1.0
    smooth_eps: float = 1e-3
    backend: str = "auto"
    lr: float = 1e-5
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    lr_decay: float = 0.8
    lr_decay_epochs: int = 4
    batch_size: int = 8
    steps: int = 10000
    checkpoint_every: int = 100
    seed: int = 0
    num_workers: int = 0
    device: str = "cpu"
    val_data: str | None = None
    val_gt: str | None = None
    val_dt: int = 1
    val_num_events: int | None = None
    extra: dict = field(default_factory=dict, repr=False)  # reserved: unused, keeps TOML round trips

    def __post_init__(self) -> None:
        self.crop = tuple(int(c) for c in self.crop)  # TOML gives lists
        self.betas = tuple(float(b) for b in self.betas)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        def bad(name, why):
            raise ValueError(f"TrainConfig.{name} = {getattr(self, name)!r}: {why}")

        for name in ("num_events", "num_bins", "batch_size", "steps", "checkpoint_every", "lr_decay_epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "must be a positive integer")
        if self.num_events < 2:
            bad("num_events", "must be >= 2")
        if self.num_bins < 2:
            bad("num_bins", "must be >= 2")
        if len(self.crop) != 2 or min(self.crop) < 16 or self.crop[0] % 16 or self.crop[1] % 16:
            bad("crop", "must be (H, W), positive multiples of 16 (the network's input)")
        if self.width not in WIDTHS:
            bad("width", f"must be one of {sorted(WIDTHS)}")
        if self.camera not in ("left", "right"):
            bad("camera", "must be 'left' or 'right'")
        if self.backend not in ("auto", "numba", "torch"):
            bad("backend", "must be 'auto', 'numba' or 'torch'")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            bad("seed", "must be a non-negative integer")
        if isinstance(self.num_workers, bool) or not isinstance(self.num_workers, int) or self.num_workers < 0:
            bad("num_workers", "must be a non-negative integer")
        if isinstance(self.num_residual, bool) or not isinstance(self.num_residual, int) or self.num_residual < 0:
            bad("num_residual", "must be a non-negative integer")
        for name in ("lr", "lambda_smooth", "smooth_eps", "lr_decay", "weight_decay"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
        if not self.lr > 0:
            bad("lr", "must be > 0")
        if not self.smooth_eps > 0:
            bad("smooth_eps", "must be > 0")
        if self.lambda_smooth < 0 or self.weight_decay < 0:
            bad("lambda_smooth" if self.lambda_smooth < 0 else "weight_decay", "must be >= 0")
        if not 0 < self.lr_decay <= 1:
            bad("lr_decay", "must be in (0, 1]")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad("betas", "must be two numbers in [0, 1)")
        if self.max_flow_px_per_bin is not None and not float(self.max_flow_px_per_bin) > 0:
            bad("max_flow_px_per_bin", "must be > 0 or omitted")
        if (self.val_data is None) != (self.val_gt is None):
            bad("val_data" if self.val_gt is not None else "val_gt", "val_data and val_gt go together")
        if isinstance(self.val_dt, bool) or not isinstance(self.val_dt, int) or self.val_dt < 1:
            bad("val_dt", "must be a positive integer (frames)")
        if self.val_num_events is not None and (not isinstance(self.val_num_events, int) or self.val_num_events < 2):
            bad("val_num_events", "must be an integer >= 2 or omitted")

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples as lists)."""
        out = dataclasses.asdict(self)
        out.pop("extra")
        out["crop"] = list(self.crop)
        out["betas"] = list(self.betas)
        return out

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """A config from a dict of field values; unknown keys raise ValueError (listing the known ones)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}; known: {sorted(names)}")
        return cls(**values)

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> TrainConfig:
        """A config from a TOML file: the fields at top level or in a ``[train]`` table (``max_flow_px_per_bin``
        omitted means None)."""
        path = Path(path)
        if tomllib is None:
            raise RuntimeError("reading TOML needs Python >= 3.11 (tomllib) or the tomli package")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such config file")
        try:
            values = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from exc
        if "train" in values:
            if set(values) != {"train"}:
                raise ValueError(f"{path}: put every setting in the [train] table (found also "
                                 f"{sorted(set(values) - {'train'})})")
            values = values["train"]
        try:
            return cls.from_dict(values)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from exc

    def architecture(self) -> dict:
        """The fields that fix the network's shape (a checkpoint of another architecture is refused)."""
        return {"num_bins": self.num_bins, "base_channels": WIDTHS[self.width], "num_residual": self.num_residual,
                "max_flow_px_per_bin": self.max_flow_px_per_bin}


def build_model(arch: dict, seed: int = 0) -> FlowNet:
    """A :class:`FlowNet` from an architecture dict (:meth:`TrainConfig.architecture`)."""
    return FlowNet(num_bins=int(arch["num_bins"]), base_channels=int(arch["base_channels"]),
                   num_residual=int(arch["num_residual"]), max_flow_px_per_bin=arch["max_flow_px_per_bin"],
                   seed=int(seed))


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`train` (on CPU). Raises :class:`CheckpointError` for a file that
    is missing, unreadable or not such a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means: not a usable checkpoint
        raise CheckpointError(f"{path}: cannot read as a torch checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a cmax flow-network checkpoint (format "
                              f"{ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r}, "
                              f"expected {CHECKPOINT_FORMAT!r})")
    for key in ("model", "arch", "config", "step"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint has no {key!r}")
    return ckpt


def model_from_checkpoint(ckpt: dict, path: str | os.PathLike = "checkpoint") -> FlowNet:
    """The network of a loaded checkpoint, weights loaded (a mismatch raises :class:`CheckpointError`)."""
    try:
        model = build_model(ckpt["arch"])
        model.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the architecture {ckpt.get('arch')}: {exc}") from exc
    return model


class _EpochSampler(Sampler):
    """Indices of one epoch in the order ``default_rng([seed, epoch]).permutation(n)``, from ``skip`` on."""

    def __init__(self, n: int, seed: int, epoch: int, skip: int = 0) -> None:
        self.order = np.random.default_rng([seed, epoch]).permutation(n)[skip:]

    def __iter__(self):
        return iter(int(i) for i in self.order)

    def __len__(self) -> int:
        return len(self.order)


def _rng_states() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def _set_rng_states(states: dict) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])


def _differences(old: dict, new: dict) -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        if key in _RESUMABLE_CHANGES:
            continue
        a, b = old.get(key, "<missing>"), new.get(key, "<missing>")
        if a != b:
            out.append(f"{key}: checkpoint {a!r}, now {b!r}")
    return out


def _read_metrics(path: Path, max_step: int) -> tuple[list[str] | None, list[list[str]]]:
    if not path.exists():
        return None, []
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return None, []
    header, body = rows[0], rows[1:]
    kept = [r for r in body if len(r) == len(header) and r[0].isdigit() and int(r[0]) <= max_step]
    return header, kept


def _save_checkpoint(path: Path, state: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def train(config: TrainConfig, data_files: str | os.PathLike | Sequence[str | os.PathLike],
          run_dir: str | os.PathLike, resume: bool = False, progress: bool = True) -> dict:
    """Train (or with ``resume=True`` continue training) a flow network; see the module docstring.

    Args:
        config: the settings. data_files: MVSEC-format ``*_data.hdf5`` file(s) to train on.
        run_dir: folder for ``checkpoint.pt``, ``metrics.csv`` and ``config.json`` (created).
        resume: continue from ``run_dir/checkpoint.pt`` (its architecture and config must match
            ``config``, except ``steps``, ``checkpoint_every``, ``num_workers`` and ``device``).
        progress: a tqdm progress bar.

    Returns:
        ``{"steps": total steps done, "start_step": step this call started at, "final_loss",
        "losses": [loss of each step run by this call], "validation": [{"step", "aee", "outlier_pct",
        "n_windows"} of each validation run by this call], "checkpoint", "metrics", "seconds"}``.

    Raises:
        FileExistsError: ``run_dir`` already holds a checkpoint and ``resume`` is False.
        CheckpointError: ``resume`` without a checkpoint, or one of another architecture / config.
        TrainingError: a non-finite loss or gradient (the last good checkpoint is kept).
        ValueError / FileNotFoundError: bad config or data (from the dataset).
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    config.validate()
    run_dir = Path(run_dir)
    ckpt_path = run_dir / CHECKPOINT_NAME
    metrics_path = run_dir / METRICS_NAME
    if ckpt_path.exists() and not resume:
        raise FileExistsError(f"{run_dir} already holds a checkpoint ({ckpt_path}); pass resume=True (--resume) "
                              "to continue it, or choose another run folder")
    arch = config.architecture()
    ckpt = None
    if resume:  # refuse a missing / foreign checkpoint before touching the data
        if not ckpt_path.exists():
            raise CheckpointError(f"cannot resume: {ckpt_path} does not exist (train without resume first)")
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["arch"] != arch:
            raise CheckpointError(f"{ckpt_path}: the checkpoint is of another architecture {ckpt['arch']}, the "
                                  f"config gives {arch}; use the run's own config or another run folder")
        diffs = _differences(ckpt["config"], config.to_dict())
        if diffs:
            raise CheckpointError(f"{ckpt_path}: the checkpoint was trained with another config ("
                                  + "; ".join(diffs) + "); resume with the run's own config")
    device = torch.device(config.device)
    dataset = EventWindowDataset(data_files, num_events=config.num_events, crop=config.crop,
                                 num_bins=config.num_bins, seed=config.seed, camera=config.camera,
                                 random_crop=config.random_crop, random_start=config.random_start)
    batches_per_epoch = len(dataset) // config.batch_size
    if batches_per_epoch < 1:
        raise ValueError(f"the data hold {len(dataset)} samples of {config.num_events} events, fewer than one "
                         f"batch of batch_size={config.batch_size}; use more data, fewer events or a smaller batch")
    model = build_model(arch, seed=config.seed).to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, betas=config.betas,
                                 weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda epoch: config.lr_decay ** (epoch // config.lr_decay_epochs))
    step, epoch, position = 0, 0, 0
    if resume:
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step, epoch, position = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["position"])
        _set_rng_states(ckpt["rng"])
    else:
        random.seed(config.seed)
        np.random.seed(config.seed)
        torch.manual_seed(config.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.json", json.dumps(config.to_dict(), indent=2, sort_keys=True) + "\n")

    loss_keys: list[str] | None = None
    header, kept = _read_metrics(metrics_path, step) if resume else (None, [])
    if resume and header is not None:
        with atomic_path(metrics_path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
            csv.writer(fh).writerows([header, *kept])
    elif metrics_path.exists():
        metrics_path.unlink()  # a fresh run: a stale log without checkpoint is replaced
    val_path = run_dir / VALIDATION_NAME
    val_header, val_kept = _read_metrics(val_path, step) if resume else (None, [])
    if val_header is not None:
        with atomic_path(val_path) as tmp, tmp.open("w", newline="", encoding="utf-8") as vfh:
            csv.writer(vfh).writerows([val_header, *val_kept])
    elif val_path.exists():
        val_path.unlink()
    validations: list[dict] = []
    val_steps = {int(r[0]) for r in val_kept}

    def checkpoint() -> None:
        _save_checkpoint(ckpt_path, state())
        if config.val_data is None:
            return
        if step in val_steps:  # already validated (the final checkpoint right after a periodic one)
            return
        row = _validate(config, run_dir, ckpt_path, step)
        validations.append(row)
        val_steps.add(step)
        new = not val_path.exists()
        with val_path.open("a", newline="", encoding="utf-8") as vfh:
            w = csv.writer(vfh)
            if new:
                w.writerow(list(row))
            w.writerow([repr(v) if isinstance(v, float) else v for v in row.values()])
        if progress:
            bar.write(f"step {step}: validation AEE {row['aee']:.4g} px over {row['n_windows']} windows")

    def state() -> dict:
        return {"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "optimizer": optimiser.state_dict(),
                "scheduler": scheduler.state_dict(), "step": step, "epoch": epoch, "position": position,
                "rng": _rng_states(), "config": config.to_dict(), "arch": arch,
                "torch_version": torch.__version__}

    losses: list[float] = []
    start_step = step
    t_start = time.perf_counter()
    bar = tqdm(total=config.steps, initial=min(step, config.steps), disable=not progress, desc="train",
               unit="step", dynamic_ncols=True)
    fh = metrics_path.open("a", newline="", encoding="utf-8")
    writer = csv.writer(fh)
    if header is not None:
        loss_keys = header[4:-1]
    try:
        model.train()
        while step < config.steps:
            if position >= batches_per_epoch:
                epoch, position = epoch + 1, 0
                scheduler.step()
            dataset.set_epoch(epoch)
            first = position
            sampler = _EpochSampler(len(dataset), config.seed, epoch, first * config.batch_size)
            loader = DataLoader(dataset, batch_size=config.batch_size, sampler=sampler, drop_last=True,
                                collate_fn=collate_event_windows, num_workers=config.num_workers,
                                generator=torch.Generator().manual_seed(config.seed * 1_000_003 + epoch))
            for batch in loader:
                if step >= config.steps:
                    break
                t0 = time.perf_counter()
                volume = batch["volume"].to(device)
                flows = model(volume)
                terms = _loss_fn(flows, {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)},
                                 config)
                loss = terms["loss"]
                if not bool(torch.isfinite(loss)):
                    b0 = (position - first) * config.batch_size
                    samples = sampler.order[b0:b0 + config.batch_size].tolist()
                    raise TrainingError(f"step {step + 1}: the loss is {float(loss.detach())} (non-finite) on the "
                                        f"batch of epoch {epoch}, samples {samples}; "
                                        f"stopped, the last good checkpoint is kept ({_last_good(ckpt_path)})")
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                bad = [n for n, p in model.named_parameters() if p.grad is not None and
                       not bool(torch.isfinite(p.grad).all())]
                if bad:
                    raise TrainingError(f"step {step + 1}: non-finite gradient in {bad[:3]}; stopped, the last good "
                                        f"checkpoint is kept ({_last_good(ckpt_path)})")
                optimiser.step()
                step += 1
                position += 1
                value = float(loss.detach())
                losses.append(value)
                if loss_keys is None:
                    loss_keys = [k for k in terms if k != "loss"]
                    writer.writerow(["step", "epoch", "lr", "loss", *loss_keys, "seconds"])
                writer.writerow([step, epoch, repr(optimiser.param_groups[0]["lr"]), repr(value),
                                 *(repr(float(terms[k].detach())) for k in loss_keys),
                                 f"{time.perf_counter() - t0:.4f}"])
                fh.flush()
                bar.update(1)
                bar.set_postfix(loss=f"{value:.4g}", epoch=epoch)
                if step % config.checkpoint_every == 0:
                    checkpoint()
            else:
                continue  # the epoch ran out: the next one starts at the top of the while loop
            break
        checkpoint()
    finally:
        fh.close()
        bar.close()
    return {"steps": step, "start_step": start_step, "final_loss": losses[-1] if losses else None,
            "losses": losses, "validation": validations, "checkpoint": ckpt_path, "metrics": metrics_path,
            "seconds": time.perf_counter() - t_start}


def _validate(config: TrainConfig, run_dir: Path, ckpt_path: Path, step: int) -> dict:
    """AEE of the checkpoint on the validation sequence (RNG states left as they were)."""
    from eval.evaluate import evaluate_flow

    from .predict import predict

    states = _rng_states()
    try:
        folder = run_dir / "val"
        pred = predict(ckpt_path, config.val_data, config.val_dt, folder / "pred.h5",
                       num_events=config.val_num_events, device=config.device, progress=False)
        m = evaluate_flow(config.val_data, config.val_gt, pred, config.val_dt, "standard", folder / "eval",
                          progress=False, section="all", figures=0)
    finally:
        _set_rng_states(states)
    s = m.get("sequence_metrics") or {}
    return {"step": step, "aee": s.get("aee", float("nan")), "outlier_pct": s.get("outlier_pct", float("nan")),
            "n_windows": s.get("n_windows", 0)}


def _last_good(ckpt_path: Path) -> str:
    if not ckpt_path.exists():
        return "none written yet"
    try:
        return f"{ckpt_path}, step {int(torch.load(ckpt_path, map_location='cpu', weights_only=False)['step'])}"
    except Exception:  # noqa: BLE001 - only for the message
        return str(ckpt_path)


def _loss_fn(flows, batch, config: TrainConfig) -> dict:
    """The training loss of a batch (a module-level hook, so tests can inject a bad batch)."""
    return flow_loss(flows, batch, config.num_bins, lambda_smooth=config.lambda_smooth,
                     smooth_eps=config.smooth_eps, backend=config.backend)
