"""What the egodepth loss terms say about the truth: each term at the ground truth and along lines
through it, on stereo training samples of a simulated sequence.

Usage::

    python benchmarks/egodepth_loss_landscape.py                       # simulates a drive (about 1 min)
    python benchmarks/egodepth_loss_landscape.py --data D.hdf5 --gt G.hdf5 --calib CALIB_DIR

It draws ``--samples`` training samples as ``cmax train --model egodepth`` does
(:class:`learned.stereo_dataset.StereoEventWindowDataset`, random start and crop, seeded) and builds their
ground truth in the network's terms: the window's relative pose (``eval.metrics.pose_at`` at the first
and last event) as ``(psi, beta, phi, T)`` (:func:`learned.egodepth_geometry.relative_motion_to_pose`),
and the disparity ``f b / Z`` of the nearest GT depth frame (pixels without depth: 1 km). Then, with
:func:`learned.egodepth_loss.egodepth_loss` at the training defaults (census window 5, dither 1 px):

- the **stereo** term of each decoder scale (H/8 .. H) for the GT disparity times 0, 0.5, 1, 1.5, 2, 3
  (averaged onto each scale's grid), under ``stereo_resolution = "scale"`` and ``"input"``. A term
  that is lowest at 1 x points training to the truth; one lowest at 0 x pulls it to zero disparity;
- the **temporal** term of the left camera (GT disparity, GT rotation) for the GT translation times
  0 .. 2, on the input grid and on grids 2, 4 and 8 times coarser (events and flow scaled), with the
  slope ``dL/ds`` of each sample along that line from the analytic gradient. A loss that falls
  smoothly towards 1 x while the per-sample gradients disagree in sign is what gradient descent on the
  pose sees.

An accuracy tool, not a speed benchmark: nothing is timed.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from eval.metrics import pose_at, relative_pose
from eval.mvsec_gt import MvsecGT, MvsecGTError
from learned.egodepth_geometry import relative_motion_to_pose
from learned.egodepth_loss import STEREO_RESOLUTIONS, camera_flow_at_events, egodepth_loss
from learned.stereo_dataset import StereoEventWindowDataset, collate_stereo_windows
from learned.torch_loss import timestamp_loss
from learned.train_egodepth import load_stereo_cameras

__all__ = ["ground_truth", "main"]

_FAR_M = 1000.0
_SCALES = (8, 4, 2, 1)  # input pixels per decoder-scale pixel, coarse to fine
_STEREO_FACTORS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
_TEMPORAL_FACTORS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)


def ground_truth(samples: list[dict], gt: MvsecGT, focal_px: float, baseline_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(poses (N, 6) in the network's terms, disparities (N, 1, h, w) px)`` of stereo samples."""
    ts, poses = gt.pose_ts, gt.poses()
    depth_ts = gt.depth_ts
    out_pose, out_disp = [], []
    for s in samples:
        t0, t1 = float(s["left"]["t0_s"]), float(s["left"]["t1_s"])
        rel = relative_pose(pose_at(ts, poses, t0), pose_at(ts, poses, t1))
        out_pose.append(relative_motion_to_pose(rel[None, :3, :3], rel[None, :3, 3])[0])
        j = int(np.argmin(np.abs(depth_ts - 0.5 * (t0 + t1))))
        x0, y0 = (int(v) for v in s["left"]["crop_origin"])
        h, w = s["left"]["volume"].shape[1:]
        z = gt.depth(j)[y0:y0 + h, x0:x0 + w]
        z = np.where(np.isfinite(z) & (z > 0), z, _FAR_M)
        out_disp.append((focal_px * baseline_m / z)[None])
    return np.array(out_pose), np.array(out_disp, dtype=np.float32)


def _pyramid(disp: torch.Tensor) -> list[torch.Tensor]:
    return [(F.avg_pool2d(disp, k) / k if k > 1 else disp).clamp(min=1e-3) for k in _SCALES]


def _simulate(folder: Path, seconds: float, scale: float, seed: int) -> tuple[str, str, str]:
    from eval.simulator import simulate

    paths = simulate("outdoor_driving", folder, duration_s=seconds, seed=seed, progress=False, camera_scale=scale)
    return str(paths["data"]), str(paths["gt"]), str(paths["calib_dir"])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="MVSEC-format *_data.hdf5 with both cameras (default: simulate a drive)")
    ap.add_argument("--gt", help="its *_gt.hdf5")
    ap.add_argument("--calib", help="its calibration folder or camchain")
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated drive length (default 2)")
    ap.add_argument("--camera-scale", type=float, default=0.5, help="simulated sensor scale (default 0.5)")
    ap.add_argument("--seed", type=int, default=20, help="simulator and sampling seed (default 20)")
    ap.add_argument("--num-events", type=int, default=7500)
    ap.add_argument("--crop", type=int, default=128)
    ap.add_argument("--samples", type=int, default=4)
    args = ap.parse_args(argv)
    given = [args.data, args.gt, args.calib]
    if any(given) and not all(given):
        ap.error("--data, --gt and --calib go together")
    with tempfile.TemporaryDirectory() as tmp:
        data, gt_path, calib = given if all(given) else _simulate(Path(tmp), args.seconds, args.camera_scale,
                                                                  args.seed)
        try:  # the readers' errors name the file and key: one line, not a traceback
            left, right, _ = load_stereo_cameras(calib)
            ds = StereoEventWindowDataset([data], left, right, num_events=args.num_events,
                                          crop=(args.crop, args.crop), num_bins=9, seed=args.seed, random_crop=True,
                                          random_start=True)
        except (OSError, ValueError) as exc:
            raise SystemExit(f"egodepth_loss_landscape: {exc}") from exc
        idx = np.linspace(0, len(ds) - 1, min(args.samples, len(ds))).round().astype(int)
        samples = [ds[int(i)] for i in idx]
        batch = collate_stereo_windows(samples)
        try:
            with MvsecGT(gt_path) as gt:
                pose_np, disp_np = ground_truth(samples, gt, left.fx, right.baseline_m)
        except (OSError, MvsecGTError) as exc:  # (the GT file's keys are read here)
            raise SystemExit(f"egodepth_loss_landscape: {exc}") from exc
    pose, disp = torch.tensor(pose_np, dtype=torch.float32), torch.from_numpy(disp_np)
    spans = [1e3 * (s["left"]["t1_s"] - s["left"]["t0_s"]) for s in samples]
    print(f"{len(samples)} samples of {args.num_events} events, {args.crop} px crops, {np.mean(spans):.0f} ms each; "
          f"GT |T| {np.linalg.norm(pose_np[:, 3:], axis=1).mean():.3f} m, GT disparity (pixels with depth) "
          f"median {np.median(disp_np[disp_np > 0.05]):.2f} px")

    def terms(p, d, **kw):
        out = {"disparity": d, "pose": p}
        return egodepth_loss(out, out, batch, 9, census_window=5, dither_px=1.0, normalize="touched", **kw)

    for res in STEREO_RESOLUTIONS:
        print(f"\nstereo term per scale, stereo_resolution = {res!r} (GT pose; ratio to the 0 x row)")
        print("  GT disp x  " + "".join(f"{'H/' + str(k) if k > 1 else 'H':>16s}" for k in _SCALES))
        rows = {}
        for a in _STEREO_FACTORS:
            with torch.no_grad():
                t = terms(pose, _pyramid(disp * a), stereo_resolution=res)
            rows[a] = [float(t[f"stereo_{s}"]) for s in range(len(_SCALES))]
        for a, vals in rows.items():
            print(f"  {a:9.2f}  " + "".join(f"{v:9.4f} ({v / z:4.2f})" for v, z in zip(vals, rows[0.0], strict=True)))
        best = [min(rows, key=lambda a, s=s: rows[a][s]) for s in range(len(_SCALES))]
        print("  lowest at " + ", ".join(f"{a:g} x" for a in best))

    ev, k_left = batch["left"], batch["intrinsics_left"].float()
    gen = torch.Generator().manual_seed(0)  # the training loss's dither of the left events
    jitter = (torch.rand(2, ev["x"].shape[0], generator=gen, dtype=torch.float64) - 0.5).float()
    for k in _SCALES[::-1]:
        print(f"\ntemporal term of the left camera on the {'input grid' if k == 1 else f'1/{k} grid'} (GT disparity, "
              "GT rotation) along s x GT translation")
        print("     s      loss   dL/ds of each sample")
        x = (ev["x"] + jitter[0] + 0.5) / k - 0.5
        y = (ev["y"] + jitter[1] + 0.5) / k - 0.5
        h, w = (int(v) // k for v in disp.shape[2:])
        for a in _TEMPORAL_FACTORS:
            p = pose.clone()
            p[:, 3:] *= a
            p.requires_grad_(True)
            _, uv = camera_flow_at_events(disp.clamp(min=1e-3), p, ev, k_left, batch["baseline_m"].float(), 9,
                                          tuple(disp.shape[2:]))
            per = timestamp_loss(x, y, ev["tau"], ev["pol"], (uv[:, 0] / k).contiguous(), (uv[:, 1] / k).contiguous(),
                                 h, w, ev["offsets"], normalize="touched", reduction="none")
            per.sum().backward()
            slope = (p.grad[:, 3:] * pose[:, 3:]).sum(1)  # d(sample's loss)/ds
            print(f"  {a:4.2f}  {float(per.detach().mean()):.4f}   " + " ".join(f"{v:+.3f}" for v in slope.tolist()))

if __name__ == "__main__":
    main()
