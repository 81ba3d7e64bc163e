"""Unsupervised training of the egomotion + depth network (:class:`learned.egodepth_network.EgoDepthNet`)
on stereo event windows (Zhu et al. 2019, sec. 3.4).

:func:`train_egodepth` runs the shared training loop of :mod:`learned.train`
(:func:`learned.train.run_training`: Adam with step decay, seeded epoch order, atomic checkpoints,
``metrics.csv`` with every loss term, exact resume, the non-finite stop) on
:func:`learned.egodepth_loss.egodepth_loss` over :class:`learned.stereo_dataset.StereoEventWindowDataset`
samples. The left and right volumes go through the one network (one forward pass on both, stacked).

Settings: :class:`EgoDepthConfig`, a :class:`learned.train.TrainConfig` with the egodepth fields
(the stereo calibration ``calib``, the loss weights lambda_2..4 = ``lambda_stereo``,
``lambda_consistency``, ``lambda_smooth`` = the paper's 1.0, 0.1, 0.2, the census, the network's
disparity and pose scales). The paper does not state the census window; the default 5 (24 channels)
costs half of 7 on a CPU.

What CPU-sized runs did (half-scale simulated drives s20-s22, 7,500 events, 128 px crops, batch 4,
quarter width; held-out drive s23, dt = 1; ``benchmarks/egodepth_loss_landscape.py`` shows the terms'
landscape; numbers in the closing notes of the learned-egodepth issue):

* with the stereo census term on each scale's own grid (the old behaviour, ``stereo_resolution =
  "scale"``), lr 3e-4, 1,000 steps: flat loss, the disparity collapsed to zero;
* on the input grid, lr 3e-4: flat loss again; the depth stayed at its initial ~8 m everywhere (its
  error at 10 m, 1.8 m, is the initial value's, not learned);
* on the input grid, lr 2e-3, seed 0: at step 400 the held-out depth followed the ground truth (log-depth
  correlation 0.78 per window; 0.93 m error at 10 m after one scale per window, against 1.42 m for the
  best constant per window) but at twice its distance (7.1 m error at 10 m), with ARPE 17 deg; between
  steps 400 and 500 the run left that for a pose of about 15 m per window whose flow pushes every event
  off the image, where the timestamp loss and the census of the emptied count images are both
  smallest (the same run at step 1,000: ARPE 87 deg, AEE 1e6 px). Seed 1 fell into such a solution
  within 100 steps. Bounding the pose head (tanh, 1 m and 0.1 rad per window; tried, not kept) did not
  prevent a collapse;
* the same with ``lambda_outside = 1`` (seeds 0 and 1, 600 steps): neither run collapsed (held-out flow
  AEE 1.3-1.7 px, ARRE 0.001-0.004 rad), but neither learned usable depth: seed 0 reached a log-depth
  correlation of 0.54 at three times the true distance (ARPE 22 deg), seed 1 none. No run beat the
  baselines of ``cmax baseline`` (ARPE 0.26 deg, ARRE 0.00095 rad on the nearly straight drive).
* with a depth teacher as well (``teacher_files`` from ``cmax solve --method stereo-egomotion
  --window-events 7500``; :func:`learned.egodepth_loss.disparity_teacher_loss`), 600 steps:
  - teacher weight 1: the teacher term stayed at 0.4-0.5 px, about what a constant per sample scores
    (0.44 px), and the held-out depth was far too far (25 m error at 10 m);
  - weight 10 (falling to 5; ``learned/checkpoints/egodepth_quarter_sim.toml``), seeds 0 and 1: the
    term fell to 0.28-0.30 px. Held out: error at 10 m 1.51 and 1.38 m (baseline 12.0 m, classical
    solver 1.08 m), log-depth correlation 0.81 and 0.66 per window. ARPE stayed at 49 deg.
  The kept checkpoint and its table are in ``learned/checkpoints/README.md``.
* why the pose stays wrong (2026-12-13, 20:00-20:40 UTC): the kept network's pose head outputs one
  direction for every window (std 0.007 of the unit vector over s23's windows), 50 deg off, at 1.25 m/s
  against the GT's 8 m/s; 57 of the first pose stage's 64 channels never fire. With the GT depth and
  pose of eight s20 training samples the total loss (the recipe's weights) is lowest at half the GT
  translation: the ``outside`` term (0.21 there) grows as the forward motion expands the events past
  the crop. With ``outside_margin_px = 4`` it is lowest at the GT (and the GT direction beats it turned
  by 30-90 deg either way). Retrained from the kept recipe with margin 4: seed 0, ARPE 37.3 deg on s23
  and 37.9 on s24 (49.5 and 50.0 kept), depth at 10 m 1.38 / 1.15 m (1.51 / 1.24), ARRE 0.0019 / 0.0020
  rad, but the direction still one constant; seed 1, ARPE 16.9 / 17.3 deg and flow AEE 1.30 / 1.13 px
  (1.60 / 1.47 kept), but the depth 7.5 / 7.2 m off at 10 m; a leaky-ReLU pose head (slope 0.1, margin
  0): 64 deg;
  ``translation_scale = 0.5``: 53 deg and 6.4 m at 10 m. None replaced the kept checkpoint.
* a translation teacher (2026-12-13, 22:00-22:40 UTC; ``pose_teacher_weight``,
  :func:`learned.egodepth_loss.pose_teacher_loss`): the classical stereo solver's motion of the same
  windows, usable since its direction search (per-window ARPE 18-22 deg on s20-s22, its mean direction
  3-9 deg off). From scratch with both teachers (weight 10): ARPE 11.1 deg with ``outside_margin_px = 4``
  and 12.8 without, but depth at 10 m 2.9 / 4.5 m (1.5 kept): with the translation at its true size the
  temporal term's gradient reaches the depth. As a second stage on the kept network (its encoder and
  decoder fixed, a fresh pose head: ``init_checkpoint``, ``reset_pose_head``, ``train_only_pose``; lr 1e-3,
  600 steps, about 5 min): ARPE 6.9 deg on s23 and 6.5 on s24, flow AEE 0.84 / 0.70 px, depth unchanged,
  ARRE 0.0038 / 0.0041 rad (0.0024 / 0.0029 before), median speed 5.2 m/s against 8.0. That is the kept
  checkpoint now (``learned/checkpoints/egodepth_quarter_sim_pose.toml``); seed 1 of the same stage: 17.1
  deg on both drives, at a median speed of 1.2 m/s (seed-sensitive). The same pose stage without
  a teacher (``outside_margin_px = 4``, 300 steps): 74.6 deg; with the teacher and ``outside_margin_px =
  4``: 15.4 deg at a median speed of 23 m/s (flow AEE 5.9 px): at margin 0 the ``outside`` term holds the
  speed down (5.2 m/s), at 4 nothing does.

Checkpoints: format :data:`CHECKPOINT_FORMAT` (``"cmax-egodepth-checkpoint-v1"``), with the training
cameras (``cameras``: left and right ``fx, fy, cx, cy, baseline_m``) so that prediction can turn
disparity into metric depth without the calibration; a flow-network checkpoint given here, or this one
given to the flow network's tools, raises :class:`learned.train.CheckpointError` saying which it is.

Calibration (:func:`load_stereo_cameras`): a Kalibr camchain (``.yaml``, or a folder holding one
``camchain*.yaml``, as the simulator's ``NAME_calib/``), read by :func:`eval.calibration.read_camchain`
(imported lazily: ``learned`` runs the network, ``eval`` owns the file formats). Both cameras need
their rectified ``projection_matrix``; the right one's ``P[0][3] = -f b`` gives the baseline.
With ``rectify = true`` the events are rectified with the folder's maps (real MVSEC, and the simulator's
``--lens mvsec`` files; its default pinhole files' events are rectified already, their maps the identity).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch

from cmax.camera import CameraError, PinholeCamera
from cmax.census import MAX_WINDOW as MAX_CENSUS_WINDOW
from cmax.stereo_sync import SYNC_TOLERANCE_S

from ._checks import is_number
from .egodepth_loss import STEREO_RESOLUTIONS, disparity_teacher_loss, egodepth_loss, pose_teacher_loss
from .egodepth_network import EgoDepthNet
from .network import WIDTHS
from .stereo_dataset import StereoEventWindowDataset, TeacherOnRectifiedGrid, collate_stereo_windows
from .train import (
    KNOWN_FORMATS,
    MAX_BATCH_TENSOR_BYTES,
    CheckpointError,
    TrainConfig,
    check_arch_fields,
    check_device,
    check_resume,
    checkpoint_value_error,
    export_under_lock,
    model_from_checkpoint,
    read_checkpoint,
    run_lock,
    run_training,
    teacher_weight_at,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "EgoDepthConfig",
    "build_egodepth_model",
    "egodepth_model_from_checkpoint",
    "load_egodepth_checkpoint",
    "load_stereo_cameras",
    "read_egodepth_checkpoint",
    "train_egodepth",
]

CHECKPOINT_FORMAT = "cmax-egodepth-checkpoint-v1"


@dataclass
class EgoDepthConfig(TrainConfig):
    """:class:`learned.train.TrainConfig` plus the egodepth settings (see the module docstring).

    ``calib``: camchain file or folder (required to train). ``lambda_stereo``, ``lambda_consistency``,
    ``lambda_smooth``: lambda_2, lambda_3, lambda_4 (the paper: 1.0, 0.1, 0.2). ``census_window``,
    ``census_beta``, ``charbonnier_eps``, ``stereo_tau_ref``, ``dither_px`` (the events' sub-pixel dither,
    seeded by ``seed``), ``stereo_resolution`` (``"input"`` or ``"scale"``: the grid of each scale's census
    term), ``lambda_outside`` (the weight of the loss's ``outside`` term, not in the paper; 0: off) and
    ``outside_margin_px`` (the distance outside the crop it does not count):
    :func:`learned.egodepth_loss.egodepth_loss`.
    ``init_disparity_fraction``, ``rotation_scale``, ``translation_scale``: the network
    (:class:`learned.egodepth_network.EgoDepthNet`; its disparity scale is the crop width). ``rectify``:
    rectify events with the calibration folder's maps. ``max_time_offset_s``: the left / right
    synchronisation tolerance of the streams' first and last events; ``max_sync_offset_s``: of their event
    rates (:mod:`cmax.stereo_sync`; ``inf``: not checked).
    ``loss_eps`` and ``loss_normalize`` go to the timestamp loss as for the flow
    network. ``teacher_files``, ``teacher_weight``, ``teacher_steps``: the depth teacher (one
    ``cmax solve DATA --method stereo-egomotion --window-events num_events`` result per data file; its
    weight falls linearly to 0 at ``teacher_steps``, as the flow network's teacher term):
    :func:`learned.egodepth_loss.disparity_teacher_loss`, logged as ``teacher``. ``pose_teacher_weight``
    (default 0: off): the same files' motion as a translation teacher, on the same schedule
    (:func:`learned.egodepth_loss.pose_teacher_loss`, logged as ``pose_teacher``). ``init_checkpoint``: a
    fresh run starts from that egodepth checkpoint's weights (same architecture; full or exported);
    ``reset_pose_head``: the pose head seeded afresh; ``train_only_pose``: every weight outside the pose
    head stays fixed (a pose stage after a depth stage). The flow-only fields must
    keep their defaults (``camera = "left"``, ``max_flow_px_per_bin`` unset, no validation files, no
    ``random_flip`` or ``canvas_margin_px``).
    """

    calib: str | None = None
    lambda_smooth: float = 0.2
    lambda_stereo: float = 1.0
    lambda_consistency: float = 0.1
    census_window: int = 5
    census_beta: float = 0.1
    charbonnier_eps: float = 1e-3
    stereo_tau_ref: float = 0.5
    init_disparity_fraction: float = 0.01
    rotation_scale: float = 0.01
    translation_scale: float = 0.1
    dither_px: float = 1.0
    stereo_resolution: str = "input"
    lambda_outside: float = 0.0
    outside_margin_px: float = 0.0
    pose_teacher_weight: float = 0.0
    init_checkpoint: str | None = None
    reset_pose_head: bool = False
    train_only_pose: bool = False
    rectify: bool = False
    max_time_offset_s: float = 0.1
    max_sync_offset_s: float = SYNC_TOLERANCE_S

    def validate(self) -> None:
        super().validate()

        def bad(name, why):
            raise ValueError(f"EgoDepthConfig.{name} = {getattr(self, name)!r}: {why}")

        for name in ("lambda_stereo", "lambda_consistency", "lambda_outside", "census_beta", "charbonnier_eps",
                     "rotation_scale", "translation_scale", "max_time_offset_s", "stereo_tau_ref",
                     "init_disparity_fraction", "dither_px", "outside_margin_px", "pose_teacher_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
        for name in ("lambda_stereo", "lambda_consistency", "dither_px", "lambda_outside", "outside_margin_px",
                     "pose_teacher_weight"):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        for name in ("census_beta", "charbonnier_eps", "rotation_scale", "translation_scale", "max_time_offset_s"):
            if not getattr(self, name) > 0:
                bad(name, "must be > 0")
        if isinstance(self.max_sync_offset_s, bool) or not isinstance(self.max_sync_offset_s, (int, float)) \
                or not self.max_sync_offset_s > 0:
            bad("max_sync_offset_s", "must be a number > 0 (inf: no check)")
        if self.pose_teacher_weight > 0 and self.teacher_steps < 1:
            bad("pose_teacher_weight", "> 0 needs teacher_steps >= 1 (the steps over which its weight falls to 0)")
        if not 0 < self.init_disparity_fraction < 1:
            bad("init_disparity_fraction", "must be in (0, 1)")
        if self.dither_px > min(self.crop):  # (1e9 moved every event off the crop: losses of no event, unsaid)
            bad("dither_px", f"must be at most the crop's smaller side, {min(self.crop)} px (a sub-pixel dither; the "
                             "default is 1)")
        if not 0 <= self.stereo_tau_ref <= 1:  # (1e9 warped every event off the count images: no stereo term)
            bad("stereo_tau_ref", "must be in [0, 1] (normalised window time: 0 its start, 1 its end; the paper: 0.5)")
        w = self.census_window
        if isinstance(w, bool) or not isinstance(w, int) or w < 3 or w % 2 == 0:
            bad("census_window", "must be an odd integer >= 3")
        (h, cw), census = self.crop, self.batch_size * (w * w - 1) * self.crop[0] * self.crop[1] * 4
        if census > MAX_BATCH_TENSOR_BYTES:  # (torch's allocation error named no setting)
            bad("census_window", f"the census of a batch's images (batch_size {self.batch_size} x (w*w - 1) channels "
                                 f"x crop {h} x {cw}, float32) would take {census / 2 ** 30:.4g} GiB, over the "
                                 f"{MAX_BATCH_TENSOR_BYTES >> 30} GiB a batch's tensor may take; use a smaller window "
                                 "(default 5)")
        if w > MAX_CENSUS_WINDOW:  # (the loss's own bound: named here, not at the first step)
            bad("census_window", f"must be at most {MAX_CENSUS_WINDOW} (cmax.census.MAX_WINDOW)")
        if self.camera != "left":
            bad("camera", "the egodepth network trains on both cameras (samples are drawn on the left one)")
        if self.max_flow_px_per_bin is not None:
            bad("max_flow_px_per_bin", "is a flow-network setting (omit it)")
        if getattr(self, "random_flip", False):
            bad("random_flip", "a mirrored sample is no longer a rectified stereo pair with these intrinsics")
        if getattr(self, "canvas_margin_px", 0):
            bad("canvas_margin_px", "is a flow-network setting (omit it)")
        if self.rectify_maps is not None:
            bad("rectify_maps", "is a flow-network setting (DSEC events.h5 files; omit it): the egodepth network "
                                "rectifies with its calibration's maps, rectify = true")
        if self.val_data is not None:
            bad("val_data", "validation during training is a flow-network feature (evaluate checkpoints with "
                            "cmax predict --model egodepth and cmax evaluate)")
        if self.calib is not None and not isinstance(self.calib, str):
            bad("calib", "must be a path (string)")
        if self.stereo_resolution not in STEREO_RESOLUTIONS:
            bad("stereo_resolution", f"must be one of {STEREO_RESOLUTIONS}")
        if not isinstance(self.rectify, bool):
            bad("rectify", "must be true or false")
        for name in ("reset_pose_head", "train_only_pose"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be true or false")
        if self.init_checkpoint is not None and not isinstance(self.init_checkpoint, str):
            bad("init_checkpoint", "must be a path (string)")

    def architecture(self) -> dict:
        return {"model": "egodepth", "num_bins": self.num_bins, "base_channels": WIDTHS[self.width],
                "num_residual": self.num_residual, "max_disparity_px": float(self.crop[1]),
                "init_disparity_fraction": self.init_disparity_fraction, "rotation_scale": self.rotation_scale,
                "translation_scale": self.translation_scale}


def build_egodepth_model(arch: dict, seed: int = 0) -> EgoDepthNet:
    """An :class:`EgoDepthNet` from an architecture dict (:meth:`EgoDepthConfig.architecture`)."""
    return EgoDepthNet(num_bins=arch["num_bins"], base_channels=arch["base_channels"],
                       num_residual=arch["num_residual"], max_disparity_px=arch["max_disparity_px"],
                       init_disparity_fraction=arch["init_disparity_fraction"],
                       rotation_scale=arch["rotation_scale"], translation_scale=arch["translation_scale"], seed=seed)


def load_egodepth_checkpoint(path: str | os.PathLike) -> dict:
    """Read an egodepth checkpoint (on CPU); :class:`learned.train.CheckpointError` for anything else
    (a flow-network checkpoint is named as such)."""
    return read_egodepth_checkpoint(path)[0]


def read_egodepth_checkpoint(path: str | os.PathLike) -> tuple[dict, str]:
    """``(checkpoint, sha256)`` of an egodepth checkpoint, the hash of the bytes it was loaded from
    (:func:`learned.train.read_checkpoint`)."""
    ckpt, sha256 = read_checkpoint(path, CHECKPOINT_FORMAT)
    if "cameras" not in ckpt:
        raise CheckpointError(f"{path}: checkpoint has no 'cameras'")
    _check_arch_numbers(path, ckpt["arch"])
    _check_cameras(path, ckpt)
    return ckpt, sha256


def _check_arch_numbers(path, arch: dict) -> None:
    """The number fields of the network's ``arch`` (its integer fields: :func:`learned.train.read_checkpoint`):
    float() took the text "1.5" as 1.5 and True as 1.0, and a scale of 0 or inf made the outputs 0 or inf."""
    def positive(v):
        return is_number(v) and v > 0

    check_arch_fields(path, arch, (
        ("max_disparity_px", positive, "must be a finite number > 0 (the disparity of a sigmoid of 1, px)"),
        ("init_disparity_fraction", lambda v: is_number(v) and 0 < v < 1, "must be a number in (0, 1)"),
        ("rotation_scale", positive, "must be a finite number > 0 (radians per unit of the pose head)"),
        ("translation_scale", positive, "must be a finite number > 0 (metres per unit of the pose head)")))


def _check_cameras(path, ckpt: dict) -> None:
    """The training cameras and the ``rectify`` setting as :func:`train_egodepth` writes them (prediction reads
    them; a hand-edited entry gave a KeyError or TypeError traceback, or float()'s bare words)."""
    cams = ckpt["cameras"]
    if not isinstance(cams, dict) or not all(isinstance(cams.get(k), dict) for k in ("left", "right")):
        raise checkpoint_value_error(path, "'cameras'", cams, "must be a table with the tables 'left' and 'right'")

    for side, keys in (("left", ("fx", "fy", "cx", "cy")), ("right", ("baseline_m",))):
        for key in keys:
            v = cams[side].get(key, "<missing>")
            if not is_number(v):
                raise checkpoint_value_error(path, f"cameras {side} {key!r}", v, "must be a finite number")
    size = cams["left"].get("sensor_size", "<missing>")
    if not isinstance(size, (list, tuple)) or len(size) != 2 or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in size):
        raise checkpoint_value_error(path, "cameras left 'sensor_size'", size, "must be [H, W], two positive integers")
    if "calib" in cams and not isinstance(cams["calib"], str):
        raise checkpoint_value_error(path, "cameras 'calib'", cams["calib"], "must be a path (text)")
    if not isinstance(ckpt["config"].get("rectify", False), bool):  # (bool("no") is True)
        raise checkpoint_value_error(path, "config 'rectify'", ckpt["config"]["rectify"], "must be true or false")


def egodepth_model_from_checkpoint(ckpt: dict, path: str | os.PathLike = "checkpoint") -> EgoDepthNet:
    """The network of a loaded egodepth checkpoint, weights loaded (a mismatch raises CheckpointError)."""
    return model_from_checkpoint(ckpt, path, build_egodepth_model)


def load_stereo_cameras(calib: str | os.PathLike) -> tuple[PinholeCamera, PinholeCamera, Path]:
    """``(left, right, camchain path)``: the rectified cameras of a stereo calibration (the right one with
    ``baseline_m`` > 0). Raises ``eval.calibration.CalibrationError`` (a ValueError) naming the file and
    the key for a calibration without rectified projections or without a baseline."""
    from eval.calibration import CalibrationError, find_camchain, read_camchain

    path = find_camchain(calib)
    stereo = read_camchain(path)
    for cam, name in ((stereo.left, "cam0"), (stereo.right, "cam1")):
        if cam.projection_matrix is None:
            raise CalibrationError(f"{path}: {name}/projection_matrix: missing key (the rectified projection is "
                                   "needed for the intrinsics and, on cam1, the stereo baseline -P[0][3] / P[0][0])")
    p = stereo.right.projection_matrix
    if not float(p[0, 3]) < 0:
        raise CalibrationError(f"{path}: cam1/projection_matrix: P[0][3] = {float(p[0, 3])!r} gives no stereo baseline "
                               "(b = -P[0][3] / P[0][0] must be > 0: the right camera of a rectified pair)")
    left = PinholeCamera.from_calibration(stereo.left)
    right = PinholeCamera.from_calibration(stereo.right)
    if left.sensor_size != right.sensor_size:
        raise CalibrationError(f"{path}: cam0 and cam1 have different resolutions {left.sensor_size}, "
                               f"{right.sensor_size}")
    return left, right, path


def _warn_distortion(camchain: Path) -> None:
    """A :class:`eval.calibration.CalibrationWarning` when training without ``rectify`` on a calibration of a
    lens with distortion (``eval.calibration.distortion_note``): the losses' rectified cameras would be fed
    raw pixels."""
    import warnings

    from eval.calibration import CalibrationWarning, distortion_note, read_camera

    note = distortion_note(read_camera(camchain, "cam0"))
    if note:
        warnings.warn(f"{camchain}: {note}; set rectify = true (the folder's maps rectify the events)",
                      CalibrationWarning, stacklevel=3)


def _rectifiers(camchain: Path) -> dict:
    from eval.calibration import calibration_maps, rectify_events

    maps = calibration_maps(camchain, need_right=True)
    return {"left": partial(rectify_events, map_x=maps.left_x, map_y=maps.left_y),
            "right": partial(rectify_events, map_x=maps.right_x, map_y=maps.right_y)}


def _teacher_grid(camchain: Path):
    """The depth teachers' raw-grid inverse depth onto the rectified events' grid (the left camera's)."""
    from eval.calibration import read_camera

    return TeacherOnRectifiedGrid(read_camera(camchain, "cam0"))


def _camera_dict(cam: PinholeCamera) -> dict:
    return {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "baseline_m": cam.baseline_m,
            "sensor_size": list(cam.sensor_size)}


def _to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


def train_egodepth(config: EgoDepthConfig, data_files: str | os.PathLike | Sequence[str | os.PathLike],
                   run_dir: str | os.PathLike, resume: bool = False, progress: bool = True,
                   export: str | os.PathLike | None = None) -> dict:
    """Train (or with ``resume=True`` continue training) the egomotion + depth network.

    Args: as :func:`learned.train.train` (``export`` too: the copy written under the run folder's lock);
    ``data_files`` hold both cameras (MVSEC layout).

    Returns: the summary of :func:`learned.train.train` (``validation`` empty).

    Raises:
        ValueError: no ``config.calib``; a calibration without baseline (naming the file and key);
            unsynchronised or missing right-camera data (naming the file and key).
        FileExistsError / CheckpointError / TrainingError / RunInUseError / MemoryError: as
            :func:`learned.train.train` (a flow-network checkpoint in ``run_dir`` is refused by name).
    """
    if not isinstance(config, EgoDepthConfig):
        raise TypeError(f"config must be an EgoDepthConfig, got {type(config).__name__}")
    config.validate()
    if config.calib is None:
        raise ValueError("EgoDepthConfig.calib: the stereo calibration (camchain .yaml or its folder) is required "
                         "(cmax train --model egodepth --calib DIR)")
    teachers = config.teacher_weight > 0 or config.pose_teacher_weight > 0
    if teachers and not config.teacher_files:
        raise ValueError("EgoDepthConfig.teacher_weight > 0 needs teacher_files (as does pose_teacher_weight > 0): "
                         "one result file of `cmax solve DATA --method stereo-egomotion --window-events num_events` "
                         "per data file (cmax train --teacher)")
    run_dir = Path(run_dir)
    arch = config.architecture()
    check_device(config.device, type(config).__name__)
    with run_lock(run_dir):  # one trainer per run folder, from the resume check to the last checkpoint
        return export_under_lock(_train_egodepth(config, data_files, run_dir, resume, progress, arch), export)


def _train_egodepth(config: EgoDepthConfig, data_files, run_dir: Path, resume: bool, progress: bool,
                    arch: dict) -> dict:
    ckpt = check_resume(run_dir, resume, arch, config, CHECKPOINT_FORMAT, data_files)
    teachers = config.teacher_weight > 0 or config.pose_teacher_weight > 0
    left_cam, right_cam, camchain = load_stereo_cameras(config.calib)
    rectify = _rectifiers(camchain) if config.rectify else None
    if not config.rectify:
        _warn_distortion(camchain)
    device = torch.device(config.device)
    try:
        dataset = StereoEventWindowDataset(data_files, left_cam, right_cam, num_events=config.num_events,
                                           crop=config.crop, num_bins=config.num_bins, seed=config.seed,
                                           random_crop=config.random_crop, random_start=config.random_start,
                                           rectify=rectify, max_time_offset_s=config.max_time_offset_s,
                                           max_sync_offset_s=config.max_sync_offset_s,
                                           teacher_files=config.teacher_files if teachers else None,
                                           teacher_grid=_teacher_grid(camchain) if teachers and rectify else None)
    except CameraError as exc:
        raise CameraError(f"calibration {camchain}: {exc}") from exc
    if config.pose_teacher_weight > 0:  # (else pose_teacher_loss's KeyError at the first step)
        for tpath, motion in zip(dataset.teacher_files, dataset._teacher_motion, strict=True):
            if motion is None:
                raise ValueError(f"EgoDepthConfig.pose_teacher_weight > 0: teacher file {tpath} holds no motion "
                                 "('angular_velocity_rad_per_s' and 'linear_velocity'); a translation teacher is a "
                                 "`cmax solve DATA --method stereo-egomotion` result, which writes both")
    model = build_egodepth_model(arch, seed=config.seed)
    _initialise(model, config, arch, fresh=ckpt is None)
    model = model.to(device)
    counter = {"step": 0 if ckpt is None else int(ckpt["step"])}  # the optimiser step a batch is for

    def step_terms(batch: dict) -> dict:
        batch = _to_device(batch, device)
        n = batch["left"]["volume"].shape[0]
        out = model(torch.cat([batch["left"]["volume"], batch["right"]["volume"]], 0))
        out_left = {"disparity": [d[:n] for d in out["disparity"]], "pose": out["pose"][:n]}
        out_right = {"disparity": [d[n:] for d in out["disparity"]], "pose": out["pose"][n:]}
        terms = _loss_fn(out_left, out_right, batch, config, counter["step"])
        counter["step"] += 1
        return terms

    cameras = {"left": _camera_dict(left_cam), "right": _camera_dict(right_cam), "calib": str(camchain.resolve())}
    return run_training(config, run_dir, ckpt, model, dataset, collate_stereo_windows, step_terms, CHECKPOINT_FORMAT,
                        arch, progress=progress, extra_state={"cameras": cameras}, data_files=data_files)


def _initialise(model: EgoDepthNet, config: EgoDepthConfig, arch: dict, fresh: bool) -> None:
    """For a fresh run, ``init_checkpoint``'s weights (an egodepth checkpoint of the same architecture, full
    or exported), then, with ``reset_pose_head``, the pose head seeded afresh (as a new network of
    ``config.seed``); on resume the run's own checkpoint holds every weight. With ``train_only_pose``
    every weight outside the pose head is frozen (on resume too)."""
    if fresh and config.init_checkpoint is not None:
        try:
            init = load_egodepth_checkpoint(config.init_checkpoint)
        except CheckpointError as exc:  # (a bare "PATH: no such checkpoint" did not say which setting gave it)
            found = getattr(exc, "found_format", None)
            if found in KNOWN_FORMATS and found != CHECKPOINT_FORMAT:  # ("use --model flow" was no advice here)
                raise CheckpointError(f"EgoDepthConfig.init_checkpoint (cmax train --init): {config.init_checkpoint} "
                                      f"is a checkpoint of the {KNOWN_FORMATS[found][0]}; an egomotion + depth run "
                                      "starts from an egomotion + depth checkpoint (of cmax train --model egodepth, or "
                                      "its --export copy)") from exc
            raise CheckpointError(f"EgoDepthConfig.init_checkpoint (cmax train --init): {exc}") from exc
        if init["arch"] != arch:
            raise CheckpointError(f"{config.init_checkpoint}: init_checkpoint is of another architecture "
                                  f"{init['arch']}, the config gives {arch}")
        model.load_state_dict(egodepth_model_from_checkpoint(init, config.init_checkpoint).state_dict())
    if fresh and config.reset_pose_head:
        model.pose.load_state_dict(build_egodepth_model(arch, seed=config.seed).pose.state_dict())
    if config.train_only_pose:
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith("pose."))


def _loss_fn(out_left, out_right, batch, config: EgoDepthConfig, step: int = 0) -> dict:
    """The training loss of a batch (a module-level hook, so tests can inject a bad batch)."""
    terms = egodepth_loss(out_left, out_right, batch, config.num_bins, lambda_stereo=config.lambda_stereo,
                         lambda_consistency=config.lambda_consistency, lambda_smooth=config.lambda_smooth,
                         census_window=config.census_window, census_beta=config.census_beta,
                         charbonnier_eps=config.charbonnier_eps, smooth_eps=config.smooth_eps,
                         stereo_tau_ref=config.stereo_tau_ref, dither_px=config.dither_px,
                         dither_seed=config.seed, stereo_resolution=config.stereo_resolution,
                         lambda_outside=config.lambda_outside, outside_margin_px=config.outside_margin_px,
                         eps=config.loss_eps, normalize=config.loss_normalize, backend=config.backend)
    # the teacher terms: logged every step, weighted while their weight lasts (one schedule for both)
    for name, weight, loss_of in (("teacher", config.teacher_weight, disparity_teacher_loss),
                                  ("pose_teacher", config.pose_teacher_weight, pose_teacher_loss)):
        if weight > 0:
            w = teacher_weight_at(config, step, weight)
            lt = loss_of(out_left, batch)
            terms[name] = lt.detach()
            terms[f"{name}_weight"] = torch.tensor(w)
            if w > 0:
                terms["loss"] = terms["loss"] + w * lt
    return terms
