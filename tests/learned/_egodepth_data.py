"""Shared small stereo data for the egodepth tests: a seeded simulated driving sequence (both cameras,
exact GT) at a quarter of MVSEC's resolution (65 x 86)."""

from __future__ import annotations

from eval.simulator import simulate

CROP = (48, 64)


def small_stereo_sequence(folder, duration_s: float = 0.3, seed: int = 1) -> dict:
    """``simulate("outdoor_driving", ...)``'s paths: ``data``, ``gt``, ``calib_dir``, ``camchain`` ..."""
    return simulate("outdoor_driving", folder, duration_s=duration_s, seed=seed, progress=False, camera_scale=0.25)
