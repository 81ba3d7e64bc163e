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
* ``tensorboard/``: the same per-step scalars for TensorBoard, when the ``tensorboard`` package is
  installed (:func:`tensorboard_writer`);
* with validation configured (``val_data``, ``val_gt``): ``validation.csv`` (step, AEE, outlier %,
  windows) after every checkpoint, and ``val/`` (the last prediction and its evaluation);
* ``.train.lock`` while a trainer runs (:func:`run_lock`): a second one on the folder (a resume, or a fresh
  run) is refused with :class:`RunInUseError` instead of interleaving its checkpoints with the first's.

Exact resume: the data order of epoch ``e`` is ``numpy.random.default_rng([seed, e]).permutation``
(the dataset's own draws depend only on seed, epoch and index), so a checkpoint's (epoch, batch
position) fixes the rest of the run; ``train(..., resume=True)`` continues with the same loss curve
and weights as an uninterrupted run (the tests hold this, on CPU, single process).

What the paper's loss does on these CPUs (measured on simulated indoor_flying windows of 30,000 events,
128 x 128 crops; scripts kept out of the repository, numbers in the closing notes of the learned-flow
issue). With the paper's settings (``loss_eps`` 1e-9, per-evaluation touched-cell count, no canvas
margin) a quarter-width network diverged within 300 steps (AEE 121 px: events pushed out of the image).
With a canvas margin it still never beat zero flow: the count is piecewise constant, so the gradient
sees the plain sum, whose minimum on integer-coordinate events is zero flow. Options added for that:
``loss_normalize = "soft"`` (a differentiable cell count, :mod:`cmax.loss_kernels`: moving off zero
flow now lowers the loss, and along the line from zero to the true flow the true flow is lowest),
``canvas_margin_px`` (no push-out) and ``random_flip`` (mirrored samples, so the data's mean motion is
not a solution). A free per-patch flow field optimised on that loss from the true flow stays near it
(AEE 0.47 px on 3.8 px flows), but from zero flow it stops in a local minimum near zero, and a network
trained on it alone for 300-600 steps predicted nearly the same flow for every input (worse than zero
flow on held-out windows). The remedy that worked is the teacher term (``teacher_files``,
``teacher_weight``, ``teacher_steps``; :func:`learned.losses.teacher_loss`): the CMax solver's own
flows of the training windows (``cmax solve DATA --window-events N``; the classical solver escapes the
local minima with its global search; no ground truth anywhere) pull the network into the right basin
while the timestamp loss trains alongside. The checkpoint kept for the demo
(``learned/checkpoints/``) was trained so.

A non-finite loss or gradient (or a NaN/inf flow given to the loss) stops the run with
:class:`TrainingError` naming the step, before the optimiser step; the last good checkpoint is kept as it
was. So does an optimiser step that leaves a weight, or Adam's moments, non-finite (a finite gradient past
~1.8e19 squares to inf in float32: that weight then froze, silently, the inf written into every later
checkpoint), before that step's row and checkpoint.

Several processes (``torchrun --nproc_per_node K -m scripts.cli train ...``; :func:`init_distributed_from_env`
joins the group, gloo on CPU, NCCL on GPUs): the network is wrapped in ``DistributedDataParallel``, each
process takes every K-th sample of the epoch order, so one step's K batches of ``batch_size`` are the
single-process batch of K x ``batch_size`` (the tests hold that the weights match), and process 0
writes the run folder (the others keep their identical checkpoints and logs in ``RUN_DIR/rank<k>/``;
validation runs on process 0 only).

The loop (:func:`run_training`) and the resume check (:func:`check_resume`) are shared with the
egomotion + depth trainer (:mod:`learned.train_egodepth`), whose checkpoints have their own format
string; :func:`load_checkpoint` tells the two kinds apart by name (:data:`KNOWN_FORMATS`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import hashlib
import io
import json
import math
import operator
import os
import pickle
import random
import signal
import sys
import threading
import time
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from cmax import interrupts
from cmax.atomic import atomic_path, file_sha256, free_bytes, write_text_atomic
from cmax.locks import exclusive_lock

try:
    import tomllib
except ImportError:  # Python 3.10: the tomli backport, if installed
    try:
        import tomli as tomllib
    except ImportError:
        tomllib = None

from ._checks import is_count, is_number
from .dataset import EventWindowDataset, collate_event_windows
from .losses import flow_loss, teacher_loss
from .network import WIDTHS, FlowNet
from .ops import NonFiniteInputError

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "TrainConfig",
    "TrainingDataError",
    "TrainingError",
    "KNOWN_FORMATS",
    "RunInUseError",
    "build_model",
    "check_resume",
    "distributed_rank_world",
    "export_checkpoint",
    "export_under_lock",
    "init_distributed_from_env",
    "load_checkpoint",
    "model_from_checkpoint",
    "read_checkpoint",
    "run_lock",
    "run_training",
    "train",
]

CHECKPOINT_FORMAT = "cmax-flownet-checkpoint-v1"
CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.csv"
LOCK_NAME = ".train.lock"

# Config fields that may change between a run and its resumption: they do not change what is trained
# (num_workers not even a digit; threads and device change the order of torch's floating-point sums,
# so the continued curve then differs from an uninterrupted run in its last digits; init_checkpoint only
# starts a fresh run: a resumed one loads its own checkpoint).
_RESUMABLE_CHANGES = ("steps", "checkpoint_every", "num_workers", "device", "threads", "val_data", "val_gt", "val_dt",
                      "val_num_events", "val_region", "init_checkpoint")
# Config fields holding file paths: compared on resume as the files they name (a relative path given
# again as absolute, or with a trailing slash, is the same file)
PATH_FIELDS = ("calib", "teacher_files", "val_data", "val_gt", "init_checkpoint", "rectify_maps")
VALIDATION_NAME = "validation.csv"
#: The most torch threads a config may ask for: far past any machine's cores (100,000 exhausted the process's
#: resources and killed it), under which a run's own share is given.
MAX_THREADS = 1024
#: The most DataLoader worker processes a config may ask for (each a forked copy of the trainer: 100,000 would
#: try to start as many processes).
MAX_WORKERS = 256
#: The most residual blocks a config may ask for (the paper: 2; each adds two convolutions of 8 x base channels:
#: 10**9 built blocks until memory ran out, naming no setting).
MAX_RESIDUAL = 100
#: The most one tensor of a training batch may take, as the config fixes it (the event volume of a batch, the
#: loss's canvas): a setting past it (a num_bins or canvas_margin_px of 2**60) is named, not left to torch's
#: allocation error, or the loss kernel's integer overflow, that named no setting.
MAX_BATCH_TENSOR_BYTES = 16 << 30
#: The most optimiser steps a config may ask for, far past any run: 10**9 steps take 17 years at the 0.55 s a step
#: measured on the 2 cores here, still 4 months at 10 ms a step, and the summary keeps every step's loss in memory
#: (32 bytes a step, measured: 32 GB). A typo of extra zeros is named, not trained on until the memory runs out.
MAX_STEPS = 10 ** 9
#: The largest float32 (the networks' weights): Adam's update of a weight, lr / (1 - betas[0]) at its first step,
#: and weight_decay are converted to it (:meth:`TrainConfig.validate`).
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _paths(value) -> tuple[str, ...]:
    """A config's list of paths as a tuple (one path given alone: a tuple of it)."""
    if isinstance(value, (str, os.PathLike)):
        return (str(value),)
    if not isinstance(value, (list, tuple)) or not all(isinstance(t, (str, os.PathLike)) for t in value):
        raise TypeError(f"not a list of paths: {value!r}")
    return tuple(str(t) for t in value)


def _number(value):
    """``value`` if it is a number (not a bool), else TypeError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"not a number: {value!r}")
    return value


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss or gradient); the message names the step."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or of another architecture / config."""


class TrainingDataError(TrainingError, ValueError):
    """A window of the training data that is not valid events, found as it was read during the run (the
    message names the step, the file, its rows and the problem; the last good checkpoint is kept)."""


class RunInUseError(RuntimeError):
    """Another process is training in the run folder (:func:`run_lock`); the message names the folder."""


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
    (DataLoader), ``device``, ``threads`` (torch's intra-op threads, ``torch.set_num_threads``; None:
    torch's default, one per core. Two runs at the default on this 2-core machine took 7-12 s per step
    each against 0.55 s for one alone: give each of several concurrent runs its share of the cores).
    Validation (optional): with ``val_data`` (a ``*_data.hdf5``) and ``val_gt``
    (its ``*_gt.hdf5``, e.g. a simulated sequence), the AEE over windows of ``val_dt`` frames
    (:func:`learned.predict.predict` with ``val_num_events`` events, default ``num_events``, on the region
    ``val_region``, default ``"full"`` (the whole sensor; ``"crop"``: the central crop, zero flow outside), then
    :func:`eval.evaluate.evaluate_flow`, standard protocol, every window) after every checkpoint.
    ``rectify_maps`` (optional): one DSEC ``rectify_map.h5`` per data file (DSEC ``events.h5`` files, same order;
    ``cmax train --rectify-map``): the samples are rectified as ``cmax predict --rectify-map`` rectifies its inputs
    (:func:`eval.calibration.dsec_rectification`); a resume compares the maps by content, and predict warns where a
    checkpoint trained so is fed raw events, or one trained on raw events rectified ones.
    """

    num_events: int = 30000
    crop: tuple[int, int] = (256, 256)
    num_bins: int = 9
    camera: str = "left"
    random_crop: bool = True
    random_start: bool = True
    random_flip: bool = False
    width: str = "quarter"
    num_residual: int = 2
    max_flow_px_per_bin: float | None = None
    lambda_smooth: float = 1.0
    smooth_eps: float = 1e-3
    loss_eps: float = 1e-9
    loss_normalize: str = "touched"
    canvas_margin_px: int = 0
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
    threads: int | None = None
    val_data: str | None = None
    val_gt: str | None = None
    val_dt: int = 1
    val_num_events: int | None = None
    val_region: str = "full"
    teacher_files: tuple[str, ...] | None = None
    teacher_weight: float = 0.0
    teacher_steps: int = 0
    rectify_maps: tuple[str, ...] | None = None
    extra: dict = field(default_factory=dict, repr=False)  # reserved: unused, keeps TOML round trips

    def __post_init__(self) -> None:
        def convert(name, make, expected):
            value = getattr(self, name)
            try:
                setattr(self, name, make(value))
            except (TypeError, ValueError):
                raise ValueError(f"{type(self).__name__}.{name} = {value!r}: must be {expected}") from None

        for f in dataclasses.fields(self):
            # a numpy number or bool (an np.arange sweep's np.int64 batch size) is held as the Python value it stands
            # for: it had been refused as "batch_size = np.int64(8): must be a positive integer", which it is (and a
            # checkpoint's config holds plain values: torch.load(weights_only=True) reads no numpy scalar)
            value = getattr(self, f.name)
            if isinstance(value, (np.integer, np.floating, np.bool_)):
                setattr(self, f.name, value.item())
        # TOML gives lists; operator.index, not int: a crop of 32.5 or "32" px is refused, not truncated
        convert("crop", lambda v: tuple(operator.index(c) for c in v), "(H, W), two integers")
        if self.teacher_files is not None:
            convert("teacher_files", _paths, "a list of paths")
        if self.rectify_maps is not None:
            convert("rectify_maps", _paths, "a list of paths (one DSEC rectify_map.h5 per data file)")
        convert("betas", lambda v: tuple(float(b) for b in v), "two numbers")
        for name in ("val_data", "val_gt"):  # (stored as text: config.json and the checkpoint hold it)
            if isinstance(getattr(self, name), os.PathLike):
                setattr(self, name, os.fspath(getattr(self, name)))
        if self.max_flow_px_per_bin is not None:
            convert("max_flow_px_per_bin", _number, "a number > 0 or omitted")
        if isinstance(self.device, torch.device):  # (kept as text, as config.json holds it)
            self.device = str(self.device)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        def bad(name, why):  # (named as the config the user wrote: an EgoDepthConfig's inherited fields too)
            raise ValueError(f"{type(self).__name__}.{name} = {getattr(self, name)!r}: {why}")

        for name in ("num_events", "num_bins", "batch_size", "steps", "checkpoint_every", "lr_decay_epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "must be a positive integer")
        if self.steps > MAX_STEPS:
            bad("steps", f"must be at most {MAX_STEPS} (optimiser steps; the default is 10000)")
        if self.num_events < 2:
            bad("num_events", "must be >= 2")
        if self.num_bins < 2:
            bad("num_bins", "must be >= 2")
        if len(self.crop) != 2 or min(self.crop) < 16 or self.crop[0] % 16 or self.crop[1] % 16:
            bad("crop", "must be (H, W), positive multiples of 16 (the network's input)")
        if not isinstance(self.width, str) or self.width not in WIDTHS:  # (a list is unhashable: no TypeError)
            bad("width", f"must be one of {sorted(WIDTHS)}")
        for name in ("random_crop", "random_start", "random_flip"):  # (the text "no" would count as true)
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be true or false")
        if self.camera not in ("left", "right"):
            bad("camera", "must be 'left' or 'right'")
        if self.loss_normalize not in ("touched", "soft", "none", "zero_flow"):
            bad("loss_normalize", "must be 'touched', 'soft', 'none' or 'zero_flow'")
        if isinstance(self.canvas_margin_px, bool) or not isinstance(self.canvas_margin_px, int) \
                or self.canvas_margin_px < 0:
            bad("canvas_margin_px", "must be a non-negative integer")
        (h, w), bound = self.crop, f"over the {MAX_BATCH_TENSOR_BYTES >> 30} GiB a batch's tensor may take"
        volume = self.batch_size * self.num_bins * h * w * 4
        if volume > MAX_BATCH_TENSOR_BYTES:
            bad("num_bins", f"a batch's event volume (batch_size {self.batch_size} x num_bins x crop {h} x {w}, "
                            f"float32) would take {volume / 2 ** 30:.4g} GiB, {bound}; use fewer bins (the paper: 9), "
                            "a smaller crop or a smaller batch")
        m = self.canvas_margin_px
        canvas = self.batch_size * 2 * (h + 2 * m) * (w + 2 * m) * 8
        if canvas > MAX_BATCH_TENSOR_BYTES:
            bad("canvas_margin_px", f"the loss's canvas of a batch (batch_size {self.batch_size} x 2 polarities x "
                                    f"(H + 2 margin) x (W + 2 margin), float64) would take {canvas / 2 ** 30:.4g} GiB, "
                                    f"{bound}; use a margin of about the largest flow in pixels")
        if self.backend not in ("auto", "numba", "torch"):
            bad("backend", "must be 'auto', 'numba' or 'torch'")
        if not isinstance(self.device, str):  # (torch took 5 for cuda:5, and named neither the field nor the file)
            bad("device", "must be a torch device name: 'cpu', 'cuda', 'cuda:N' or 'mps'")
        why = device_name_problem(self.device)  # (here, not at train time: a config file's value is named with it)
        if why is not None:
            bad("device", why)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2 ** 32:
            bad("seed", "must be an integer in [0, 2**32) (numpy's global seed takes no more)")
        if isinstance(self.num_workers, bool) or not isinstance(self.num_workers, int) or self.num_workers < 0:
            bad("num_workers", "must be a non-negative integer")
        if self.num_workers > MAX_WORKERS:
            bad("num_workers", f"must be at most {MAX_WORKERS} (DataLoader worker processes; this machine has "
                               f"{os.cpu_count()} cores)")
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, int)
                                         or self.threads < 1):
            bad("threads", "must be None (torch's default) or a positive integer")
        if self.threads is not None and self.threads > MAX_THREADS:
            bad("threads", f"must be at most {MAX_THREADS} (this machine has {os.cpu_count()} cores; one thread per "
                           "core is torch's default)")
        if isinstance(self.num_residual, bool) or not isinstance(self.num_residual, int) or self.num_residual < 0:
            bad("num_residual", "must be a non-negative integer")
        if self.num_residual > MAX_RESIDUAL:
            bad("num_residual", f"must be at most {MAX_RESIDUAL} (residual blocks; the paper: 2)")
        for name in ("lr", "lambda_smooth", "smooth_eps", "lr_decay", "weight_decay", "loss_eps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
        if not self.lr > 0:
            bad("lr", "must be > 0")
        if not self.loss_eps > 0:
            bad("loss_eps", "must be > 0")
        if not self.smooth_eps > 0:
            bad("smooth_eps", "must be > 0")
        if self.lambda_smooth < 0 or self.weight_decay < 0:
            bad("lambda_smooth" if self.lambda_smooth < 0 else "weight_decay", "must be >= 0")
        if not 0 < self.lr_decay <= 1:
            bad("lr_decay", "must be in (0, 1]")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad("betas", "must be two numbers in [0, 1)")
        # Adam's first step moves a weight by up to lr / (1 - beta1) (its bias correction), a number torch converts
        # to the weights' float32: past its range the step failed with torch's bare "value cannot be converted to
        # type float without overflow", naming neither the step nor the setting (weight_decay likewise)
        first_step = self.lr / (1 - self.betas[0])
        if first_step > FLOAT32_MAX:
            bad("lr", f"is too large: Adam's first step moves a weight by up to lr / (1 - betas[0]) = "
                      f"{first_step:.4g}, past float32's largest number ({FLOAT32_MAX:.4g}, the weights' type); the "
                      "default is 1e-5")
        if self.weight_decay > FLOAT32_MAX:
            bad("weight_decay", f"is past float32's largest number ({FLOAT32_MAX:.4g}, the weights' type: Adam adds "
                                "weight_decay x weight to each gradient)")
        if self.max_flow_px_per_bin is not None and not (math.isfinite(self.max_flow_px_per_bin)
                                                         and self.max_flow_px_per_bin > 0):
            bad("max_flow_px_per_bin", "must be a finite number > 0 or omitted (omitted: a linear head)")
        for name in ("val_data", "val_gt"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), str):
                bad(name, "must be a path (string) or omitted")
        if (self.val_data is None) != (self.val_gt is None):
            bad("val_data" if self.val_gt is not None else "val_gt", "val_data and val_gt go together")
        if isinstance(self.val_dt, bool) or not isinstance(self.val_dt, int) or self.val_dt < 1:
            bad("val_dt", "must be a positive integer (frames)")
        if isinstance(self.teacher_weight, bool) or not isinstance(self.teacher_weight, (int, float)) \
                or not math.isfinite(self.teacher_weight) or self.teacher_weight < 0:
            bad("teacher_weight", "must be a finite number >= 0")
        if isinstance(self.teacher_steps, bool) or not isinstance(self.teacher_steps, int) or self.teacher_steps < 0:
            bad("teacher_steps", "must be a non-negative integer")
        if self.teacher_weight > 0 and self.teacher_steps < 1:
            bad("teacher_weight", "> 0 needs teacher_steps >= 1 (the steps over which its weight falls to 0)")
        if self.val_region not in ("crop", "full"):
            bad("val_region", "must be 'crop' or 'full' (see learned.predict.predict)")
        if self.val_num_events is not None and (not isinstance(self.val_num_events, int) or self.val_num_events < 2):
            bad("val_num_events", "must be an integer >= 2 or omitted")

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples as lists)."""
        out = dataclasses.asdict(self)
        out.pop("extra")
        out["crop"] = list(self.crop)
        out["betas"] = list(self.betas)
        if self.teacher_files is not None:
            out["teacher_files"] = list(self.teacher_files)
        if self.rectify_maps is not None:
            out["rectify_maps"] = list(self.rectify_maps)
        return out

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """A config from a dict of field values; unknown keys raise ValueError (listing the known ones)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        if not isinstance(values, dict):  # (else "'int' object is not iterable", or a list's items as field names)
            raise ValueError(f"the settings must be a table of {cls.__name__} fields, got {type(values).__name__} "
                             f"{values!r}")
        unknown = sorted(set(values) - names)
        if unknown:
            hint = ""
            if cls is TrainConfig:
                from .train_egodepth import EgoDepthConfig

                # (not "extra": reserved in both, and not a setting of either; it was named as the other network's)
                if set(unknown) <= {f.name for f in dataclasses.fields(EgoDepthConfig)} - {"extra"}:
                    hint = " (settings of the egomotion + depth network: cmax train --model egodepth)"
            raise ValueError(f"unknown {cls.__name__} field(s) {unknown}{hint}; known: {sorted(names)}")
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
        except UnicodeDecodeError as exc:  # (a checkpoint or data file given as the config)
            raise ValueError(f"{path}: not a TOML text file (not UTF-8: {exc.reason} at byte {exc.start})") from exc
        if "train" in values:
            if not isinstance(values["train"], dict):
                raise ValueError(f"{path}: train = {values['train']!r}: the settings go in a [train] table (or at "
                                 "top level), not in a value named train")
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
    """A :class:`FlowNet` from an architecture dict (:meth:`TrainConfig.architecture`); the sizes as given (a
    num_bins of 9.5 is refused by the network, not rounded)."""
    return FlowNet(num_bins=arch["num_bins"], base_channels=arch["base_channels"], num_residual=arch["num_residual"],
                   max_flow_px_per_bin=arch["max_flow_px_per_bin"], seed=seed)


#: Checkpoint formats of the toolkit's networks: format string -> (description, ``--model`` name).
KNOWN_FORMATS = {CHECKPOINT_FORMAT: ("flow-network", "flow"),
                 "cmax-egodepth-checkpoint-v1": ("egomotion + depth network", "egodepth")}


def _checkpoint_globals() -> list:
    """The classes besides tensors and plain values that :func:`train`'s checkpoints hold: numpy's RNG state
    (an array of its dtype) and torch's version string. numpy's array constructor under the names of both
    numpy 1 (``numpy.core``) and 2 (``numpy._core``): a pickle names the module of the numpy that saved it."""
    reconstruct = (getattr(np, "_core", None) or np.core).multiarray._reconstruct
    return [(reconstruct, "numpy.core.multiarray._reconstruct"), (reconstruct, "numpy._core.multiarray._reconstruct"),
            np.ndarray, np.dtype, type(np.dtype(np.uint32)), torch.torch_version.TorchVersion]


def _check_checkpoint_signature(path: Path, head: bytes) -> None:
    """Refuse a file that cannot be a torch checkpoint by its first bytes ``head`` (torch.save writes a zip
    archive; its legacy format, a pickle), naming what it is where that is known: the unpickler's own error
    for such a file names nothing (an HDF5 file read as one gave ``KeyError: 544502645``)."""
    if head[:2] == b"PK" or head[:1] == b"\x80":
        return
    if not head:
        what = "an empty file"
    elif head.startswith(b"\x89HDF"):
        what = "an HDF5 file (a result file or MVSEC data?)"
    elif head.startswith(b"\x93NUMPY"):
        what = "a numpy .npy file"
    else:
        what = f"a file starting with {head[:8]!r}"
    raise CheckpointError(f"{path}: not a torch checkpoint (torch.save's zip archive); it is {what}")


def _damaged_advice(path: Path) -> str:
    """What to do about a damaged checkpoint: for a run folder's own, that the trainer keeps no other."""
    if path.name == CHECKPOINT_NAME and any((path.parent / n).is_file() for n in ("config.json", METRICS_NAME)):
        return (f"; the run folder {path.parent} keeps no earlier checkpoint (each one replaces the last): restore "
                f"{CHECKPOINT_NAME} from a copy of it, or train again in a new run folder")
    return "; use an intact copy of it"


def _check_checkpoint_archive(path: Path, data: bytes) -> None:
    """Refuse a zip checkpoint that is cut short or whose bytes were changed since torch.save wrote them
    (each archive member's CRC-32, which torch.save records and torch.load does not check: a flipped byte in
    a weight loaded silently; a cut file gave miniz's "failed finding central directory")."""
    if data[:2] != b"PK":
        return
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        if b"PK\x05\x06" not in data[-(22 + 65535):]:  # the end record, at the very end of a whole archive
            raise CheckpointError(f"{path}: the checkpoint is truncated: its zip archive has no end record (the "
                                  f"file's {len(data):,} bytes end before the archive does: cut short, or its end "
                                  f"lost){_damaged_advice(path)}") from exc
        raise CheckpointError(f"{path}: the checkpoint is damaged: its zip archive's directory cannot be read "
                              f"({' '.join(str(exc).split())}){_damaged_advice(path)}") from exc
    with archive:
        for info in archive.infolist():
            if info.CRC == 0 and info.file_size > 0:  # (written without checksums: nothing to compare)
                continue
            try:
                with archive.open(info) as member:  # (its CRC-32 compared at the end; a block at a time)
                    while member.read(1 << 24):
                        pass
            except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError, UnicodeDecodeError,
                    zlib.error) as exc:  # (zlib's: a compressed member, a checkpoint zipped again, torch loads those)
                raise CheckpointError(f"{path}: the checkpoint is damaged: its member {info.filename!r} does not "
                                      f"read back as written ({' '.join(str(exc).split())})"
                                      f"{_damaged_advice(path)}") from exc


def load_checkpoint(path: str | os.PathLike, expected_format: str = CHECKPOINT_FORMAT) -> dict:
    """Read a checkpoint written by :func:`train` (or, with its ``expected_format``, by
    :func:`learned.train_egodepth.train_egodepth`) on CPU. Raises :class:`CheckpointError` for a file
    that is missing, unreadable or not such a checkpoint (a checkpoint of the other network says so)."""
    return read_checkpoint(path, expected_format)[0]


def read_checkpoint(path: str | os.PathLike, expected_format: str = CHECKPOINT_FORMAT) -> tuple[dict, str]:
    """``(checkpoint, sha256)``: :func:`load_checkpoint`'s checkpoint and the hex SHA-256 of the very bytes it
    was loaded from (the file is read once: a training run that replaces it meanwhile changes neither)."""
    path = Path(path)
    if not path.is_file():
        hint = (f" (a folder: its run's checkpoint is {path / CHECKPOINT_NAME})"
                if path.is_dir() and (path / CHECKPOINT_NAME).is_file() else "")
        raise CheckpointError(f"{path}: no such checkpoint{hint}")
    try:  # the bytes read once: what is checked is what is loaded, whatever replaces the file meanwhile
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc})") from exc
    _check_checkpoint_signature(path, data[:8])
    _check_checkpoint_archive(path, data)
    try:
        # weights_only: a checkpoint from elsewhere cannot run code as it loads (a plain pickle can); the few
        # classes a training checkpoint holds beside tensors (numpy's RNG state, torch's version string) allowed
        with torch.serialization.safe_globals(_checkpoint_globals()):
            ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means: not a usable checkpoint
        first = " ".join(str(exc).split())
        if isinstance(exc, pickle.UnpicklingError) and "Unsupported global" in first:
            first = first[first.index("Unsupported global"):].split(" was not an allowed global")[0]
            raise CheckpointError(f"{path}: holds objects other than a cmax checkpoint's ({first}); not loaded, as "
                                  "loading them could run code") from exc
        raise CheckpointError(f"{path}: cannot read as a torch checkpoint ({type(exc).__name__}: {first})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != expected_format:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        what = KNOWN_FORMATS.get(expected_format, (expected_format, None))[0]
        hint = ""
        if found in KNOWN_FORMATS and found != expected_format:
            other, model = KNOWN_FORMATS[found]
            hint = f"; it is a checkpoint of the {other} (use --model {model})"
        error = CheckpointError(f"{path}: not a cmax {what} checkpoint (format {found!r}, expected "
                                f"{expected_format!r}){hint}")
        error.found_format = found  # (for a caller whose advice is not --model's)
        raise error
    for key in ("model", "arch", "config", "step"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint has no {key!r}")
    for key in ("arch", "config"):  # (what prediction and resume read of them)
        if not isinstance(ckpt[key], dict):
            raise CheckpointError(f"{path}: checkpoint's {key!r} is not a table ({type(ckpt[key]).__name__})")
    for key in ("num_events", "crop"):
        if key not in ckpt["config"]:
            raise CheckpointError(f"{path}: checkpoint's config has no {key!r}")
    _check_checkpoint_values(path, ckpt)
    return ckpt, hashlib.sha256(data).hexdigest()


def checkpoint_value_error(path, field: str, value, why: str) -> CheckpointError:
    """The error for a checkpoint entry of the wrong type or range (a hand-edited or damaged file): ``field``
    as the checkpoint holds it (``'step'``, ``config 'crop'``)."""
    return CheckpointError(f"{path}: checkpoint's {field} = {value!r}: {why} (a hand-edited or damaged checkpoint; "
                           "use the run's own, or an intact copy)")


def _check_checkpoint_values(path: Path, ckpt: dict) -> None:
    """The entries prediction and resume read as numbers, of the types :func:`train` writes (a ``step`` of
    None or text, a ``crop`` of one integer, a ``num_events`` of text gave a TypeError traceback or int()'s
    bare words), the integer fields of ``arch`` that both networks are built from, and the flow network's
    ``max_flow_px_per_bin`` (the egodepth network's number fields: :mod:`learned.train_egodepth`)."""
    if not is_count(ckpt["step"], 0):
        raise checkpoint_value_error(path, "'step'", ckpt["step"], "must be a non-negative integer (the optimiser "
                                     "steps it was trained for)")
    cfg = ckpt["config"]
    if not is_count(cfg["num_events"], 2):
        raise checkpoint_value_error(path, "config 'num_events'", cfg["num_events"], "must be an integer >= 2 (the "
                                     "events per training sample)")
    crop = cfg["crop"]
    if not isinstance(crop, (list, tuple)) or len(crop) != 2 or not all(is_count(c, 1) and c % 16 == 0 for c in crop):
        raise checkpoint_value_error(path, "config 'crop'", crop, "must be [H, W], two positive integers, multiples of "
                                     "16 (the network's input)")
    # the network is rebuilt from these: int() took a num_bins of 9.5 as 9 (and the text "9" as 9), silently
    check_arch_fields(path, ckpt["arch"], (
        ("num_bins", lambda v: is_count(v, 2), "must be an integer >= 2 (the time bins of the input volume)"),
        ("base_channels", lambda v: is_count(v, 2) and v % 2 == 0,
         "must be an even integer >= 2 (the channels of the first layer)"),
        ("num_residual", lambda v: is_count(v, 0) and v <= MAX_RESIDUAL,
         f"must be an integer in [0, {MAX_RESIDUAL}] (the residual blocks)")))
    if ckpt["format"] == CHECKPOINT_FORMAT:  # (the flow network's own field; float() took the text "1.5", and True)
        check_arch_fields(path, ckpt["arch"], (
            ("max_flow_px_per_bin", lambda v: v is None or (is_number(v) and v > 0),
             "must be a finite number > 0, or None (a linear flow head)"),))


def check_arch_fields(path, arch: dict, checks) -> None:
    """Each ``(key, ok, why)`` of ``checks``: ``ok(arch[key])`` holds, else :func:`checkpoint_value_error` naming
    the file and the field (a missing field as ``'<missing>'``)."""
    for key, ok, why in checks:
        value = arch.get(key, "<missing>")
        if not ok(value):
            raise checkpoint_value_error(path, f"arch {key!r}", value, why)


def model_from_checkpoint(ckpt: dict, path: str | os.PathLike = "checkpoint", builder=None) -> FlowNet:
    """The network of a loaded checkpoint, weights loaded (a mismatch raises :class:`CheckpointError`);
    ``builder(arch)`` makes the network (default :func:`build_model`, the flow network)."""
    try:
        model = (builder or build_model)(ckpt["arch"])
        model.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the architecture {ckpt.get('arch')}: {exc}") from exc
    return model


class _RunBatches(Sampler):
    """The batches of a run from ``(epoch, position)`` on, ``steps`` of them, epoch after epoch, as lists
    of ``(epoch, index)`` keys (:class:`_AtEpoch`): one loader serves the whole run, so DataLoader workers
    start once, not once per epoch. Epoch ``e``'s order is ``default_rng([seed, e]).permutation(n)``;
    with ``world`` processes, process ``rank`` takes every ``world``-th index of it (from its own offset),
    so the processes' batches of one step together are the single-process batch of ``world`` times the
    size; every process takes ``batches_per_epoch`` batches of an epoch (the same count on each)."""

    def __init__(self, n: int, seed: int, epoch: int, position: int, steps: int, batch_size: int,
                 batches_per_epoch: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.seed, self.epoch, self.position, self.steps = n, seed, epoch, position, steps
        self.batch_size, self.batches_per_epoch, self.rank, self.world = batch_size, batches_per_epoch, rank, world

    def batch(self, epoch: int, position: int) -> list[int]:
        """The sample indices of batch ``position`` of ``epoch`` (this process's share)."""
        order = np.random.default_rng([self.seed, epoch]).permutation(self.n)[self.rank::self.world]
        return [int(i) for i in order[position * self.batch_size:(position + 1) * self.batch_size]]

    def __iter__(self):
        epoch, position, left = self.epoch, self.position, self.steps
        while left > 0:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.n)[self.rank::self.world]
            for b in range(position, self.batches_per_epoch):
                if left <= 0:
                    return
                yield [(epoch, int(i)) for i in order[b * self.batch_size:(b + 1) * self.batch_size]]
                left -= 1
            epoch, position = epoch + 1, 0

    def __len__(self) -> int:
        return max(int(self.steps), 0)


class _AtEpoch(Dataset):
    """``dataset`` indexed by ``(epoch, index)``: the sample ``index`` with ``epoch``'s draws (set in the
    process that loads it, a worker's copy included)."""

    def __init__(self, dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, index = key
        self.dataset.set_epoch(epoch)
        return self.dataset[index]


def _rng_states() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def _set_rng_states(states: dict) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])


def resolve_paths(value):
    """A path field's value (a path, a list of them, or None) with every path made absolute."""
    if value is None or value == "<missing>":
        return value
    if isinstance(value, (list, tuple)):
        return [str(Path(v).resolve()) for v in value]
    return str(Path(value).resolve())


def path_fingerprint(key: str, value) -> list | None:
    """What a resume compares of a path field where the path itself changed (the run's files moved), or
    None where a file is missing: for ``calib``, the name and sha256 of its camchain YAML and of the
    rectification maps beside it (small files, all that is read); for ``rectify_maps`` each map's name and sha256
    (DSEC's maps of all sequences share their name and size); for other fields (the teacher files), each
    file's name and size, as :func:`data_fingerprint` does for the data."""
    if value is None:
        return None
    if key == "rectify_maps":
        maps = list(value) if isinstance(value, (list, tuple)) else [value]
        if not all(Path(f).is_file() for f in maps):
            return None
        return [[Path(f).name, file_sha256(f)] for f in maps]
    if key == "calib":
        from eval.calibration import calibration_fingerprint

        try:
            return calibration_fingerprint(value)
        except (ValueError, OSError):
            return None
    files = list(value) if isinstance(value, (list, tuple)) else [value]
    if not all(Path(f).is_file() for f in files):
        return None
    return [[Path(f).name, Path(f).stat().st_size] for f in files]


def _fingerprints(config) -> dict:
    """:func:`path_fingerprint` of each path field of ``config`` that a resume compares."""
    return {k: path_fingerprint(k, getattr(config, k)) for k in PATH_FIELDS
            if k not in _RESUMABLE_CHANGES and getattr(config, k, None) is not None}


def _differences(old: dict, new: dict, defaults: dict | None = None, old_prints: dict | None = None) -> list[str]:
    """The settings that differ; a field missing from ``old`` (added after that run was started) counts
    as its default from ``defaults``; path fields are compared as the files they name: the same path, or,
    where ``old_prints`` (the checkpoint's :func:`path_fingerprint` s) has the field, files of the same
    fingerprint (the run's files moved). A calibration changed at the same path differs."""
    defaults = defaults or {}
    old_prints = old_prints or {}
    out = []
    for key in sorted(set(old) | set(new)):
        if key in _RESUMABLE_CHANGES:
            continue
        a, b = old.get(key, defaults.get(key, "<missing>")), new.get(key, "<missing>")
        if key in PATH_FIELDS and old_prints.get(key) is not None and b not in (None, "<missing>"):
            now = path_fingerprint(key, b)
            if now == old_prints[key]:
                continue  # the same files, wherever they are now
            if now is not None and resolve_paths(a) == resolve_paths(b):
                out.append(f"{key}: {b!r} changed since the checkpoint was written")
                continue
        if key in PATH_FIELDS and resolve_paths(a) == resolve_paths(b):
            continue
        if a != b:
            out.append(f"{key}: checkpoint {a!r}, now {b!r}")
    return out


def _read_metrics(path: Path, max_step: int) -> tuple[list[str] | None, list[list[str]]]:
    if not path.exists():
        return None, []
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:  # (the codec's words named no file)
        raise ValueError(f"{path}: the run's log cannot be read as CSV text ({exc}); restore it, or move it away "
                         "to resume without the rows logged so far") from exc
    if not rows:
        return None, []
    header, body = rows[0], rows[1:]
    kept = [r for r in body if len(r) == len(header) and r[0].isdigit() and int(r[0]) <= max_step]
    return header, kept


def _save_checkpoint(path: Path, state: dict) -> None:
    # through a file handle: torch names the archive inside after a path, and the temporary one is random
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        try:
            torch.save(state, fh)
        except RuntimeError as exc:  # torch's own words for a full disk name neither the file nor the disk
            free = free_bytes(tmp)  # (while the partial temporary still takes its room)
            if free is not None and free < (1 << 20):
                raise OSError(errno.ENOSPC, f"{path}: cannot be written, its disk has {free:,} bytes free "
                                            f"(torch.save: {' '.join(str(exc).split())})") from exc
            raise


def data_fingerprint(data_files) -> list[list]:
    """``[[file name, size in bytes], ...]`` of the training data (None for a missing file): stored in the
    checkpoints, so that a resume on other data is refused (:func:`check_resume`)."""
    files = [data_files] if isinstance(data_files, (str, os.PathLike)) else list(data_files)
    return [[Path(f).name, Path(f).stat().st_size if Path(f).is_file() else None] for f in files]


def device_name_problem(device: str) -> str | None:
    """Why ``device`` is not a device a config may name (not a torch device name, or not CPU, CUDA or MPS),
    or None; whether this machine has it is :func:`check_device`'s question."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        return f"not a torch device ({exc}); use \"cpu\", \"cuda\" (\"cuda:N\": GPU N) or \"mps\""
    if dev.type not in ("cpu", "cuda", "mps"):  # (a "meta" device trained nothing and failed in torch's words)
        return "must be \"cpu\", \"cuda\" (\"cuda:N\": GPU N) or \"mps\""
    return None


def check_device(device: str, config_name: str = "TrainConfig") -> None:
    """ValueError where the config's ``device`` cannot run here (CUDA on a torch or machine without it);
    ``config_name``: the config class the message names (``TrainConfig.device = 'cuda': ...``)."""
    field = f"{config_name}.device = {device!r}"
    why = device_name_problem(device)
    if why is not None:
        raise ValueError(f"{field}: {why}")
    dev = torch.device(device)
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{field}: this torch ({torch.__version__}) has no MPS device here; use device = \"cpu\"")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{field}: this torch ({torch.__version__}) has no CUDA device here; use device = \"cpu\"")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"{field}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                         f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")


def _ignore_sigint(_worker_id: int) -> None:
    """DataLoader worker start: Ctrl-C is the main process's to handle (it stops the workers itself), so a worker
    does not die of it first (a terminal's Ctrl-C reaches every process of the job) and turn the interrupt into a
    worker failure. A SIGTERM ends a worker (its default, not the trainer's handler the fork copied): it is how
    Python's multiprocessing ends the workers left at exit, after a run stopped by an error. (Ignored, as they
    were for a while, a run that failed with workers waited at exit for ever.) A job-wide SIGTERM that ends
    them is the trainer's stop, not a worker failure (see :func:`_run_training`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def remove_stale_temporaries(run_dir: Path) -> None:
    """Remove the temporary files a killed run left beside its checkpoint and logs (``.NAME.*.tmp`` of
    :func:`cmax.atomic.make_temp`), before the next run writes its own."""
    for name in (CHECKPOINT_NAME, METRICS_NAME, VALIDATION_NAME, "config.json"):
        for stale in Path(run_dir).glob(f".{name}.*.tmp"):
            stale.unlink(missing_ok=True)


@contextmanager
def run_lock(run_dir: str | os.PathLike) -> Iterator[Path | None]:
    """Hold the run folder's lock (``RUN_DIR/.train.lock``, ``fcntl.flock``, created with the folder) while the
    block runs: a second trainer (a fresh run or a resume) on the same folder would interleave its
    checkpoints and logs with the first's, and is refused with :class:`RunInUseError` naming the folder.

    The lock is the open file's (the system drops it with the process, a SIGKILL included: a killed run's
    lock file is no lock). The file is removed as the lock is given up, and the folder too where it was made
    here and holds nothing else (a run refused before its first write). Yields the lock file's path (None
    where ``fcntl`` is missing: no lock). (:func:`cmax.locks.exclusive_lock`.)"""
    run_dir = Path(run_dir)

    def refused(holder: str, path: Path) -> RunInUseError:
        return RunInUseError(f"{run_dir}: another training run is using this run folder ({holder} holds "
                             f"{path}); wait for it to finish or stop it, or choose another run folder")

    with exclusive_lock(run_dir, LOCK_NAME, refused) as path:
        yield path


def train(config: TrainConfig, data_files: str | os.PathLike | Sequence[str | os.PathLike],
          run_dir: str | os.PathLike, resume: bool = False, progress: bool = True,
          export: str | os.PathLike | None = None) -> dict:
    """Train (or with ``resume=True`` continue training) a flow network; see the module docstring.

    Args:
        config: the settings. data_files: MVSEC-format ``*_data.hdf5`` file(s) or DSEC ``events.h5`` files
            (:func:`learned.dataset.open_event_file`) to train on.
        run_dir: folder for ``checkpoint.pt``, ``metrics.csv`` and ``config.json`` (created).
        resume: continue from ``run_dir/checkpoint.pt`` (its architecture and config must match
            ``config``, except ``steps``, ``checkpoint_every``, ``num_workers``, ``device``, ``threads``, the
            validation fields ``val_data``, ``val_gt``, ``val_dt``, ``val_num_events``, ``val_region``, and
            ``init_checkpoint``: ``_RESUMABLE_CHANGES``).
        progress: a tqdm progress bar (the validation AEE after each checkpoint is printed either way).
        export: also write a weights-only copy of the final checkpoint there (:func:`export_checkpoint`),
            while the run folder is still locked: what is copied is the checkpoint this run wrote last, not one
            another run replaced it with meanwhile.

    Returns:
        ``{"steps": total steps done, "start_step": step this call started at, "final_loss",
        "losses": [loss of each step run by this call], "validation": [{"step", "aee", "outlier_pct",
        "n_windows"} of each validation run by this call], "checkpoint", "metrics", "seconds"}`` (and
        ``"export"``, its path, with ``export``).

    Raises:
        FileExistsError: ``run_dir`` already holds a checkpoint and ``resume`` is False.
        RunInUseError: another process is training in ``run_dir`` (:func:`run_lock`).
        CheckpointError: ``resume`` without a checkpoint, or one of another architecture / config.
        TrainingError: a non-finite loss or gradient, or weights / optimiser state left non-finite by an
            optimiser step, or a DataLoader worker process that died (the last good checkpoint is kept); its subclass
            TrainingDataError (a ValueError too) for a window of the data found not to be valid events as it
            was read (a NaN time, a coordinate outside the sensor: the file, rows and problem named).
        ValueError / FileNotFoundError: bad config or data (from the dataset; each file's events are checked
            at evenly spaced rows as it is opened, :func:`learned.dataset.check_event_sample`).
        MemoryError: the GPU, or the host's memory, ran out in a training step (its cause
            torch.cuda.OutOfMemoryError, or the RuntimeError of torch's CPU allocator; the step, device and
            batch_size named, the last good checkpoint kept).
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    config.validate()
    run_dir = Path(run_dir)
    arch = config.architecture()
    if config.teacher_weight > 0 and not config.teacher_files:
        raise ValueError("TrainConfig.teacher_weight > 0 needs teacher_files: one result file of `cmax solve DATA "
                         "--window-events num_events` per data file (cmax train --teacher)")
    for name in ("val_data", "val_gt"):  # (else found missing only after the first checkpoint_every steps)
        path = getattr(config, name)
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"TrainConfig.{name} = {path!r}: no such file (the validation sequence's "
                                    f"{'*_data.hdf5' if name == 'val_data' else '*_gt.hdf5'}; cmax train --val)")
    if config.val_data is not None:
        _check_validation_windows(config)
    if arch.get("model", "flow") != "flow":
        raise TypeError(f"train() trains the flow network; a {type(config).__name__} goes to "
                        "learned.train_egodepth.train_egodepth")
    rank, world = distributed_rank_world()
    if rank > 0:  # the other processes keep their own (identical) checkpoints and logs out of the way
        run_dir = run_dir / f"rank{rank}"
    check_device(config.device, type(config).__name__)
    with run_lock(run_dir):  # one trainer per run folder, from the resume check to the last checkpoint
        summary = _train(config, data_files, run_dir, resume, progress, arch, rank, world)
        return export_under_lock(summary, export, rank)


def export_under_lock(summary: dict, export: str | os.PathLike | None, rank: int = 0) -> dict:
    """``summary`` with ``"export"``: the weights-only copy of its checkpoint written to ``export``
    (:func:`export_checkpoint`; process 0 only). Called while the trainer still holds the run folder's lock,
    so that another run cannot replace the checkpoint between its last write and the copy."""
    if export is not None and rank == 0:
        summary["export"] = export_checkpoint(summary["checkpoint"], export)
    return summary


def _train(config: TrainConfig, data_files, run_dir: Path, resume: bool, progress: bool, arch: dict, rank: int,
           world: int) -> dict:
    ckpt = check_resume(run_dir, resume, arch, config, CHECKPOINT_FORMAT, data_files)  # before touching the data
    device = torch.device(config.device)
    dataset = EventWindowDataset(data_files, num_events=config.num_events, crop=config.crop,
                                 num_bins=config.num_bins, seed=config.seed, camera=config.camera,
                                 random_crop=config.random_crop, random_start=config.random_start,
                                 random_flip=config.random_flip,
                                 teacher_files=config.teacher_files if config.teacher_weight > 0 else None,
                                 rectify_maps=config.rectify_maps)
    model = build_model(arch, seed=config.seed).to(device)
    counter = {"step": 0 if ckpt is None else int(ckpt["step"])}  # the optimiser step a batch is for
    net = model
    if world > 1:  # gradients averaged over the processes (torchrun; gloo on CPU, NCCL on GPUs)
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model)

    def step_terms(batch: dict) -> dict:
        flows = net(batch["volume"].to(device))
        terms = _loss_fn(flows, {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)}, config,
                         counter["step"])
        counter["step"] += 1
        return terms

    validate = None
    if config.val_data is not None and rank == 0:
        def validate(step: int) -> dict:
            return _validate(config, run_dir, run_dir / CHECKPOINT_NAME, step)

    return run_training(config, run_dir, ckpt, model, dataset, collate_event_windows, step_terms,
                        CHECKPOINT_FORMAT, arch, validate=validate, progress=progress, data_files=data_files)


def distributed_rank_world() -> tuple[int, int]:
    """``(rank, world size)`` of this process in an initialised ``torch.distributed`` group, else (0, 1)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed_from_env(device: str = "cpu") -> bool:
    """Join the process group that ``torchrun`` describes in the environment (``WORLD_SIZE`` > 1): gloo on
    CPU, NCCL on CUDA. Returns whether this process is part of a multi-process run."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if str(device).startswith("cuda") else "gloo")
    return True


def tensorboard_writer(folder: Path, purge_step: int | None = None):
    """A ``torch.utils.tensorboard.SummaryWriter`` logging into ``folder`` when the ``tensorboard`` package
    is installed (every loss term, the learning rate, per step, beside ``metrics.csv``), else None.
    ``purge_step``: the events of that step and later, logged before (by the run a resume continues, past
    its checkpoint), are hidden, as ``metrics.csv`` drops its rows after the checkpoint's step."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard not installed: metrics.csv only
        return None
    return SummaryWriter(log_dir=str(folder), purge_step=purge_step)


def check_resume(run_dir: Path, resume: bool, arch: dict, config, checkpoint_format: str,
                 data_files=None) -> dict | None:
    """The checkpoint to resume from (None for a fresh run), checked against ``arch``, ``config`` (a
    dataclass with ``to_dict``) and, where both it and the call have them, the training data
    (:func:`data_fingerprint` of ``data_files``); shared by the trainers.

    Raises:
        FileExistsError: a fresh run in a folder that holds a checkpoint.
        CheckpointError: resume without a checkpoint, from a weights-only export, or of another format /
            architecture / config / training data.
    """
    ckpt_path = Path(run_dir) / CHECKPOINT_NAME
    if ckpt_path.exists() and not resume:
        raise FileExistsError(f"{run_dir} already holds a checkpoint ({ckpt_path}); pass resume=True (--resume) "
                              "to continue it, or choose another run folder")
    if not resume:
        return None
    if not ckpt_path.exists():
        raise CheckpointError(f"cannot resume: {ckpt_path} does not exist (train without resume first)")
    ckpt = load_checkpoint(ckpt_path, checkpoint_format)
    if ckpt.get("resumable") is False or "optimizer" not in ckpt:
        init = (", or start a new run with it as init_checkpoint (--init)" if "init_checkpoint" in ckpt["config"]
                else "")
        raise CheckpointError(f"cannot resume: {ckpt_path} is a weights-only export (no optimiser state; "
                              f"exported from {ckpt.get('exported_from', 'a training checkpoint')}); resume from "
                              f"the run's own checkpoint{init}")
    missing = [k for k in ("scheduler", "epoch", "position", "rng") if k not in ckpt]
    if missing:  # (a KeyError of the loop's first lines, before)
        raise CheckpointError(f"cannot resume: {ckpt_path} has no {', '.join(map(repr, missing))} (the training "
                              "state a resume continues from); resume from the run's own checkpoint")
    for key in ("epoch", "position"):  # (a negative one drew other batches than the run's, silently)
        if not is_count(ckpt[key], 0):
            raise checkpoint_value_error(ckpt_path, repr(key), ckpt[key], "must be a non-negative integer (where in "
                                         "the data order the run stopped)")
    if ckpt["arch"] != arch:
        raise CheckpointError(f"{ckpt_path}: the checkpoint is of another architecture {ckpt['arch']}, the "
                              f"config gives {arch}; use the run's own config or another run folder")
    diffs = _differences(ckpt["config"], config.to_dict(), type(config)().to_dict(), ckpt.get("path_fingerprints"))
    if diffs:
        raise CheckpointError(f"{ckpt_path}: the checkpoint was trained with another config ("
                              + "; ".join(diffs) + "); resume with the run's own config")
    if data_files is not None and ckpt.get("data_files") is not None:
        now = data_fingerprint(data_files)
        if now != ckpt["data_files"]:
            def show(fp):
                return ", ".join(f"{n} ({'missing' if b is None else f'{b} bytes'})" for n, b in fp)
            raise CheckpointError(f"{ckpt_path}: the run was trained on other data ({show(ckpt['data_files'])}); "
                                  f"now {show(now)}; resume with the run's own --data files, in the same order")
    return ckpt


def run_training(config, run_dir: Path, ckpt: dict | None, model: torch.nn.Module, dataset, collate_fn,
                 step_terms, checkpoint_format: str, arch: dict, *, validate=None, progress: bool = True,
                 extra_state: dict | None = None, data_files=None) -> dict:
    """The training loop shared by the trainers: Adam with the step decay of ``config``, the seeded epoch
    order, atomic checkpoints (``checkpoint_format``) every ``config.checkpoint_every`` steps and at the
    end, ``metrics.csv`` (every term of ``step_terms(batch) -> {"loss": ..., term: ...}``), exact resume
    from ``ckpt`` (:func:`check_resume`), the non-finite stop, and optionally ``validate(step) -> row``
    after every checkpoint (``validation.csv``). ``dataset`` needs ``set_epoch`` and ``len``;
    ``extra_state`` entries are stored in every checkpoint too, and ``data_files``' fingerprint
    (:func:`data_fingerprint`, checked on resume). With ``config.threads`` torch runs on that
    many threads meanwhile (restored after). Returns the summary described in :func:`train`."""
    threads = getattr(config, "threads", None)
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        extra = dict(extra_state or {})
        if data_files is not None:
            extra["data_files"] = data_fingerprint(data_files)
        extra["path_fingerprints"] = _fingerprints(config)
        return _run_training(config, run_dir, ckpt, model, dataset, collate_fn, step_terms, checkpoint_format, arch,
                             validate=validate, progress=progress, extra_state=extra)
    finally:
        if threads is not None:
            torch.set_num_threads(before)


def _run_training(config, run_dir: Path, ckpt: dict | None, model: torch.nn.Module, dataset, collate_fn,
                  step_terms, checkpoint_format: str, arch: dict, *, validate, progress: bool,
                  extra_state: dict | None) -> dict:
    run_dir = Path(run_dir)
    ckpt_path = run_dir / CHECKPOINT_NAME
    metrics_path = run_dir / METRICS_NAME
    resume = ckpt is not None
    rank, world = distributed_rank_world()
    lead = rank == 0  # the process that writes checkpoints and logs
    batches_per_epoch = len(dataset) // (config.batch_size * world)
    if batches_per_epoch < 1:
        raise ValueError(f"the data hold {len(dataset)} samples of {config.num_events} events, fewer than one "
                         f"batch of batch_size={config.batch_size}; use more data, fewer events or a smaller batch")
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, betas=config.betas,
                                 weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda epoch: config.lr_decay ** (epoch // config.lr_decay_epochs))
    step, epoch, position = 0, 0, 0
    if resume:
        try:  # (torch's own words, e.g. "loaded state dict has a different number of parameter groups", name no file)
            model.load_state_dict(ckpt["model"])
            optimiser.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            step, epoch, position = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["position"])
            _set_rng_states(ckpt["rng"])
        except (KeyError, IndexError, ValueError, TypeError, RuntimeError) as exc:
            raise CheckpointError(f"cannot resume: the training state in {ckpt_path} does not fit this run "
                                  f"({type(exc).__name__}: {' '.join(str(exc).split())}); resume from the run's own "
                                  "checkpoint") from exc
    else:
        random.seed(config.seed)
        np.random.seed(config.seed)
        torch.manual_seed(config.seed)
    header, kept = _read_metrics(metrics_path, step) if resume else (None, [])  # (refused before anything is written)
    val_path = run_dir / VALIDATION_NAME
    val_header, val_kept = _read_metrics(val_path, step) if resume else (None, [])
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(run_dir)
    write_text_atomic(run_dir / "config.json", json.dumps(config.to_dict(), indent=2, sort_keys=True) + "\n")

    loss_keys: list[str] | None = None
    if resume and header is not None:
        with atomic_path(metrics_path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
            csv.writer(fh).writerows([header, *kept])
    elif metrics_path.exists():
        metrics_path.unlink()  # a fresh run: a stale log without checkpoint is replaced
    if val_header is not None:
        with atomic_path(val_path) as tmp, tmp.open("w", newline="", encoding="utf-8") as vfh:
            csv.writer(vfh).writerows([val_header, *val_kept])
    elif val_path.exists():
        val_path.unlink()
    validations: list[dict] = []
    val_steps = {int(r[0]) for r in val_kept}

    def checkpoint() -> None:
        _save_checkpoint(ckpt_path, state())
        validate_checkpoint()

    def validate_checkpoint() -> None:
        if validate is None:
            return
        if step in val_steps:  # already validated (the final checkpoint right after a periodic one)
            return
        row = validate(step)
        validations.append(row)
        val_steps.add(step)
        new = not val_path.exists()
        with val_path.open("a", newline="", encoding="utf-8") as vfh:
            w = csv.writer(vfh)
            if new:
                w.writerow(list(row))
            w.writerow([repr(v) if isinstance(v, float) else v for v in row.values()])
        if lead and "aee" in row:  # a result, printed with or without the bar (a log file keeps it)
            bar.write(f"step {step}: validation AEE {row['aee']:.4g} px over {row['n_windows']} windows")

    def state() -> dict:
        return {"format": checkpoint_format, "model": model.state_dict(), "optimizer": optimiser.state_dict(),
                "scheduler": scheduler.state_dict(), "step": step, "epoch": epoch, "position": position,
                "rng": _rng_states(), "config": config.to_dict(), "arch": arch,
                "torch_version": torch.__version__, **(extra_state or {})}

    losses: list[float] = []
    start_step = step
    t_start = time.perf_counter()
    bar = tqdm(total=config.steps, initial=min(step, config.steps), disable=not progress or not lead, desc="train",
               unit="step", dynamic_ncols=True)
    fh = metrics_path.open("a", newline="", encoding="utf-8")
    writer = csv.writer(fh)
    # (step + 1: the first step this call logs; a fresh run's 1 hides a stale log's, as its metrics.csv goes)
    board = tensorboard_writer(run_dir / "tensorboard", purge_step=step + 1)
    if header is not None:
        loss_keys = header[4:-1]
    # Ctrl-C: the step under way finishes, a checkpoint of it is written (resumable exactly, as the
    # periodic ones), then KeyboardInterrupt; a second Ctrl-C stops at once (the main thread only). A SIGTERM
    # (a batch system's time limit, `kill`) the same: it leaves a grace period before its SIGKILL, a step is short
    interrupt = {"asked": False}

    def ask_to_stop(signum, frame):
        if interrupt["asked"]:
            interrupts.note(signum)
            raise KeyboardInterrupt
        interrupt["asked"] = True
        interrupts.note(signum, stop=False)  # (which signal, for the command's message; the step goes on)
        # (a notice, on stderr with the bar and the command's other notices: stdout holds results, as the AEE lines)
        bar.write("terminated (SIGTERM): finishing this step and writing a checkpoint (another SIGTERM or a Ctrl-C "
                  "stops at once)" if signum == signal.SIGTERM else
                  "interrupted: finishing this step and writing a checkpoint (Ctrl-C again to stop at once)",
                  file=sys.stderr)

    # (not where a signal is ignored, as Ctrl-C for a background job of a shell, or outside the main thread)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = {signum: signal.signal(signum, ask_to_stop) for signum in interrupts.STOP_SIGNALS
                if main_thread and signal.getsignal(signum) is not signal.SIG_IGN}
    loaded = None
    try:
        if resume and 0 < step < config.steps and step % config.checkpoint_every == 0:
            # a periodic checkpoint whose validation never ran (a Ctrl-C during that step, or the validation
            # failed): its row, before training on (the last step's comes with the final checkpoint)
            validate_checkpoint()
        model.train()
        batches = _RunBatches(len(dataset), config.seed, epoch, position, config.steps - step, config.batch_size,
                              batches_per_epoch, rank, world)
        loader = DataLoader(_AtEpoch(dataset), batch_sampler=batches, collate_fn=collate_fn,
                            num_workers=config.num_workers,
                            worker_init_fn=_ignore_sigint if config.num_workers > 0 else None,
                            generator=torch.Generator().manual_seed(config.seed * 1_000_003))
        dataset.set_epoch(epoch)
        loaded = iter(loader)
        while True:
            try:
                batch = next(loaded)
            except StopIteration:
                break
            except (ConnectionError, EOFError) as exc:  # (a worker's end seen on its connection before its SIGCHLD)
                died = _dead_worker_error(loaded)
                if died is None:
                    raise
                raise died from exc
            except ValueError as exc:  # a window of the data that is not valid events (each checked as it is read)
                at = (epoch + 1, 0) if position >= batches_per_epoch else (epoch, position)
                raise TrainingDataError(f"step {step + 1}: the training data: {_loader_error(exc)} (samples "
                                        f"{batches.batch(*at)} of epoch {at[0]}); stopped, the last good checkpoint "
                                        f"is kept ({_last_good(ckpt_path)})") from exc
            if position >= batches_per_epoch:  # (a checkpoint saved at an epoch's end before 2026-12-14)
                epoch, position = epoch + 1, 0
                scheduler.step()
                dataset.set_epoch(epoch)
            t0 = time.perf_counter()
            with _out_of_device_memory(step + 1, config, ckpt_path):  # (the batch's memory is taken here)
                try:
                    terms = step_terms(batch)
                except NonFiniteInputError as exc:  # the network's flow (or a batch) held NaN/inf
                    raise TrainingError(f"step {step + 1}: {exc} on the batch of epoch {epoch}, samples "
                                        f"{batches.batch(epoch, position)}; stopped, the last good checkpoint is "
                                        f"kept ({_last_good(ckpt_path)})") from exc
                loss = terms["loss"]
                if not bool(torch.isfinite(loss)):
                    samples = batches.batch(epoch, position)
                    raise TrainingError(f"step {step + 1}: the loss is {float(loss.detach())} (non-finite"
                                        f"{_non_finite_terms(terms)}) on the batch of epoch {epoch}, samples "
                                        f"{samples}; stopped, the last good checkpoint is kept "
                                        f"({_last_good(ckpt_path)})")
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                bad = [n for n, p in model.named_parameters() if p.grad is not None and
                       not bool(torch.isfinite(p.grad).all())]
                if bad:
                    raise TrainingError(f"step {step + 1}: non-finite gradient in {bad[:3]}; stopped, the last good "
                                        f"checkpoint is kept ({_last_good(ckpt_path)})")
                optimiser.step()
                bad = _non_finite_after_step(model, optimiser)
                if bad:  # (before this step's row and checkpoint: the state on disk stays the last good one)
                    raise TrainingError(f"step {step + 1}: the optimiser step left non-finite values in {bad[:3]} "
                                        "(a finite gradient too large for float32's square in Adam's second moment, "
                                        "|g| > 1.8e19, or an update past float32's range: the run diverges; the loss "
                                        f"was {float(loss.detach()):.4g}); stopped, the last good checkpoint is kept "
                                        f"({_last_good(ckpt_path)}); a smaller lr may train")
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
            if board is not None:
                board.add_scalar("loss", value, step)
                board.add_scalar("lr", optimiser.param_groups[0]["lr"], step)
                for k in loss_keys:
                    board.add_scalar(k, float(terms[k].detach()), step)
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4g}", epoch=epoch)
            if position >= batches_per_epoch:  # the epoch's last batch: the next epoch's state is what is saved
                epoch, position = epoch + 1, 0
                scheduler.step()
                dataset.set_epoch(epoch)
            if interrupt["asked"]:
                # (the workers first: a job-wide SIGTERM ends them too, and torch's SIGCHLD handler raised their
                # death inside the checkpoint's write, which torch's zip writer then failed on; off its watch, the
                # finished step's checkpoint is written whole)
                _stop_workers(loaded)
                _save_checkpoint(ckpt_path, state())
                raise KeyboardInterrupt
            if step % config.checkpoint_every == 0:
                checkpoint()
        checkpoint()
    except RuntimeError as raised:
        exc = _worker_death(raised)
        if exc is None:
            raise
        _stop_workers(loaded)  # (first: torch's SIGCHLD handler raises again while their pids are registered)
        if interrupt["asked"] and interrupts.last_signal() == signal.SIGTERM:
            # (a SIGTERM sent to every process of the job ended the workers too: the stop it asked for, the step
            # under way lost with them; torch's SIGCHLD handler may have raised anywhere, so no checkpoint of it)
            bar.write(f"terminated (SIGTERM): the data-loading workers ended with it; the last good checkpoint is "
                      f"kept ({_last_good(ckpt_path)})", file=sys.stderr)
            interrupts.note(signal.SIGTERM)
            raise KeyboardInterrupt from exc
        # (torch raises it from its SIGCHLD handler: wherever the loop was, a checkpoint's atomic save included)
        raise TrainingError(f"step {step + 1}: a data-loading worker died ({' '.join(str(exc).split())}; one killed by "
                            "SIGKILL, 'Killed', is most often the system's out-of-memory killer's: each worker is a "
                            "copy of the trainer); stopped, the last good checkpoint is kept "
                            f"({_last_good(ckpt_path)}); continue it with resume=True (--resume), with fewer "
                            "num_workers where memory ran out (a resume may change them)") from exc
    finally:
        _stop_workers(loaded)
        for signum, handler in previous.items():
            if handler is None:  # (a handler not set from Python)
                handler = signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL
            signal.signal(signum, handler)
        fh.close()
        bar.close()
        if board is not None:
            board.close()
    return {"steps": step, "start_step": start_step, "final_loss": losses[-1] if losses else None,
            "losses": losses, "validation": validations, "checkpoint": ckpt_path, "metrics": metrics_path,
            "seconds": time.perf_counter() - t_start}


def _stop_workers(loaded) -> None:
    """Shut a DataLoader iterator's worker processes down (where it has them), which also takes their pids off
    torch's SIGCHLD watch: while they are on it, the death of one raised its RuntimeError again wherever the
    stopping run was (releasing the run's lock, say), past the handler that names the step."""
    shutdown = getattr(loaded, "_shutdown_workers", None)
    if shutdown is not None:
        with contextlib.suppress(Exception):
            shutdown()


def _worker_death(exc: BaseException) -> RuntimeError | None:
    """torch's RuntimeError for a DataLoader worker that died, where ``exc`` is it or was raised while it was
    handled (its ``__context__`` chain): its SIGCHLD handler raises it wherever the loop is, and where that was
    inside torch.save, the zip writer's own RuntimeError ("unexpected pos ...") replaced it; else None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if type(exc) is RuntimeError and str(exc).startswith(_WORKER_DIED):
            return exc
        exc = exc.__context__
    return None


def _dead_worker_error(loaded) -> RuntimeError | None:
    """torch's RuntimeError for a DataLoader worker that died ("DataLoader worker (pid N) is killed by signal:
    ..."), where one did; the workers then shut down. A worker's death can reach the trainer first as the end of
    its connection (ConnectionResetError, EOFError), before torch's SIGCHLD handler raises that error."""
    from torch.utils.data._utils import signal_handling

    try:
        signal_handling._error_if_any_worker_fails()
    except RuntimeError as exc:
        if str(exc).startswith(_WORKER_DIED):
            _stop_workers(loaded)
            return exc
    return None


#: How torch's DataLoader starts the RuntimeError of a worker process that died (killed by a signal, or exited)
#: rather than raised an error of its own ("Caught ... in DataLoader worker process 0"): "DataLoader worker (pid 123)
#: is killed by signal: Killed.", "DataLoader worker (pid(s) 123) exited unexpectedly".
_WORKER_DIED = "DataLoader worker (pid"


def _non_finite_terms(terms: dict) -> str:
    """``"; non-finite terms: teacher = nan, ..."`` for the logged terms of a step (its ``terms`` but the total) that
    hold NaN/inf, or ``""``: which one broke (a teacher file's NaN flows, an overflowing smoothness term) is what a
    non-finite total alone does not say."""
    bad = [f"{k} = {float(v.detach().sum())}" for k, v in terms.items()
           if k != "loss" and isinstance(v, torch.Tensor) and not bool(torch.isfinite(v).all())]
    if not bad:
        return ""
    return "; non-finite terms: " + ", ".join(bad[:8]) + (f" and {len(bad) - 8} more" if len(bad) > 8 else "")


def _non_finite_after_step(model: torch.nn.Module, optimiser: torch.optim.Optimizer) -> list[str]:
    """The parameters whose weight, or whose optimiser state (Adam's moments: the state of the parameter's shape),
    holds NaN/inf after an optimiser step (``"NAME"`` or ``"NAME (exp_avg_sq)"``). The gradient check before the
    step does not see these: a finite gradient of more than ~1.8e19 squares to inf in float32, after which that
    weight's update is 0 (m / inf) at every later step, the run going on, silently frozen, and its checkpoints
    holding the inf.

    A float64 sum per tensor is finite exactly where every value is (float32's largest number times any tensor's
    size stays far inside float64's range), one device sync for all: 1.8 ms a step for the quarter width's
    weights and moments on one thread here, against 7 ms for ``isfinite().all()`` per tensor (which MPS, without
    float64, uses)."""
    named = []
    for name, p in model.named_parameters():
        named.append((name, p.detach()))
        named += [(f"{name} ({k})", v) for k, v in optimiser.state.get(p, {}).items()
                  if isinstance(v, torch.Tensor) and v.is_floating_point() and v.shape == p.shape]

    def finite(t: torch.Tensor) -> torch.Tensor:
        return torch.isfinite(t).all() if t.device.type == "mps" else torch.isfinite(t.sum(dtype=torch.float64))

    flags = torch.stack([finite(t) for _, t in named]).tolist() if named else []
    return [name for (name, _), ok in zip(named, flags, strict=True) if not ok]


def _loader_error(exc: BaseException) -> str:
    """The words of a dataset's error, as the DataLoader passes it on: a worker's comes back as an error of its
    class whose message is the worker's whole traceback ("Caught MvsecFormatError in DataLoader worker process
    0. Original Traceback ..."), whose last line is the error's own."""
    text = str(exc)
    if "Original Traceback" not in text:
        return text
    last = [line for line in text.splitlines() if line.strip()][-1].strip()
    head, sep, rest = last.partition(": ")
    return rest if sep and head.rsplit(".", 1)[-1] == type(exc).__name__ else last


def _validate(config: TrainConfig, run_dir: Path, ckpt_path: Path, step: int) -> dict:
    """AEE of the checkpoint on the validation sequence (RNG states left as they were)."""
    from eval.evaluate import evaluate_flow

    from .predict import predict

    states = _rng_states()
    try:
        folder = run_dir / "val"
        pred = predict(ckpt_path, config.val_data, config.val_dt, folder / "pred.h5",
                       num_events=config.val_num_events, region=config.val_region, device=config.device,
                       progress=False)
        m = evaluate_flow(config.val_data, config.val_gt, pred, config.val_dt, "standard", folder / "eval",
                          progress=False, section="all", figures=0, overwrite=True)  # the run's own folder
    finally:
        _set_rng_states(states)
    s = m.get("sequence_metrics") or {}
    return {"step": step, "aee": s.get("aee", float("nan")), "outlier_pct": s.get("outlier_pct", float("nan")),
            "n_windows": s.get("n_windows", 0)}


def _check_validation_windows(config: TrainConfig) -> None:
    """ValueError where the validation sequence holds no window of ``val_dt`` frames: each validation then
    scored an AEE of NaN over 0 windows, silently, checkpoint after checkpoint. (A validation file that is not
    MVSEC-format is named here too, not after the first ``checkpoint_every`` steps.)"""
    from cmax.mvsec import MvsecData

    with MvsecData(config.val_data, "left") as data:  # (the camera learned.predict.predict validates on)
        frames = int(data.image_ts.shape[0])
    if frames <= config.val_dt:
        raise ValueError(f"TrainConfig.val_dt = {config.val_dt}: the validation sequence {config.val_data} has "
                         f"{frames} grayscale frames, so no window of val_dt frames (at most {max(frames - 1, 0)} "
                         "there); use a smaller val_dt or a longer sequence (cmax train --val)")


#: The words of torch's CPU allocator (c10's DefaultCPUAllocator) when a host allocation fails, raised as a plain
#: RuntimeError: "can't allocate memory" where posix_memalign failed (measured here: "[enforce fail at
#: alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you tried to allocate 70368744177664
#: bytes. Error code 12 (Cannot allocate memory)"), "not enough memory" on Windows.
_CPU_ALLOCATION_FAILURES = ("DefaultCPUAllocator: can't allocate memory", "DefaultCPUAllocator: not enough memory")


@contextmanager
def _out_of_device_memory(step: int, config, ckpt_path: Path) -> Iterator[None]:
    """An out-of-memory error of training step ``step`` as a MemoryError naming the step, the device and the
    batch size, torch's error its cause: torch's are RuntimeErrors (torch.cuda.OutOfMemoryError on the GPU, a
    plain RuntimeError in the words of its CPU allocator, :data:`_CPU_ALLOCATION_FAILURES`), which ``cmax train``
    printed as torch's words alone (naming neither the batch size nor what was kept), where a MemoryError gets the
    command line's advice. Any other RuntimeError (a TrainingError included) goes on as it was."""
    try:
        yield
    except RuntimeError as exc:
        if isinstance(exc, torch.cuda.OutOfMemoryError):
            where = config.device
        elif type(exc) is RuntimeError and any(words in str(exc) for words in _CPU_ALLOCATION_FAILURES):
            where = "cpu"  # (the host's memory, whatever the device)
        else:
            raise
        raise MemoryError(f"step {step}: {where} ran out of memory with batch_size {config.batch_size} "
                          f"({' '.join(str(exc).split())}); a smaller batch_size (or crop) needs less; stopped, the "
                          f"last good checkpoint is kept ({_last_good(ckpt_path)})") from exc


def _last_good(ckpt_path: Path) -> str:
    if not ckpt_path.exists():
        return "none written yet"
    try:
        with torch.serialization.safe_globals(_checkpoint_globals()):
            step = int(torch.load(ckpt_path, map_location="cpu", weights_only=True)["step"])
        return f"{ckpt_path}, step {step}"
    except Exception:  # noqa: BLE001 - only for the message
        return str(ckpt_path)


def teacher_weight_at(config: TrainConfig, step: int, weight: float | None = None) -> float:
    """The teacher term's weight at optimiser step ``step`` (0-based): ``teacher_weight`` (or ``weight``,
    another teacher term on the same schedule) falling linearly to 0 at ``teacher_steps``, 0 after."""
    weight = config.teacher_weight if weight is None else weight
    if weight <= 0 or config.teacher_steps < 1:
        return 0.0
    return float(weight) * max(0.0, 1.0 - step / config.teacher_steps)


def _loss_fn(flows, batch, config: TrainConfig, step: int = 0) -> dict:
    """The training loss of a batch (a module-level hook, so tests can inject a bad batch)."""
    terms = flow_loss(flows, batch, config.num_bins, lambda_smooth=config.lambda_smooth,
                      smooth_eps=config.smooth_eps, eps=config.loss_eps, normalize=config.loss_normalize,
                      canvas_margin_px=config.canvas_margin_px, backend=config.backend)
    if config.teacher_weight > 0:  # logged every step, weighted while its weight lasts
        w = teacher_weight_at(config, step)
        lt = teacher_loss(flows, batch, config.num_bins)
        terms["teacher"] = lt.detach()
        terms["teacher_weight"] = torch.tensor(w)
        if w > 0:
            terms["loss"] = terms["loss"] + w * lt
    return terms


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """A weights-only copy of a training checkpoint (model, architecture, config, step; no optimiser,
    scheduler or RNG state: about a third of the size), loadable by :func:`learned.predict.predict` but
    not resumable. File paths in the config are reduced to their names (the copy is meant to travel).
    Written atomically; returns ``out``. Either network's checkpoint (the egomotion + depth one keeps its
    ``cameras``)."""
    try:
        ckpt = load_checkpoint(checkpoint)
    except CheckpointError as first:
        from .train_egodepth import load_egodepth_checkpoint

        try:
            ckpt = load_egodepth_checkpoint(checkpoint)
        except CheckpointError:
            raise first from None
    config = dict(ckpt["config"])
    for key in ("val_data", "val_gt"):
        if config.get(key):
            config[key] = Path(config[key]).name
    for key in ("teacher_files", "rectify_maps"):
        if config.get(key):
            config[key] = [Path(t).name for t in config[key]]
    if config.get("calib"):  # the egomotion + depth network's calibration (its cameras travel in the file)
        config["calib"] = Path(config["calib"]).name
    slim = {k: ckpt[k] for k in ("format", "model", "arch", "step", "cameras") if k in ckpt}
    slim.update(config=config, epoch=ckpt.get("epoch"), exported_from=Path(checkpoint).name, resumable=False)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _save_checkpoint(out, slim)
    return out
