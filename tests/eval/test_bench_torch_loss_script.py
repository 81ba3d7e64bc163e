"""benchmarks/bench_torch_loss.py: the table's difference column is measured on each row's own dtype."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_torch_loss  # noqa: E402


def test_differences_are_those_of_the_rows_dtype():
    """The float32 rows printed the float64 check's differences (1e-16 / 1e-14), not their own."""
    arrays, offs = bench_torch_loss.batch_input(bench_torch_loss.CROP)
    d64 = bench_torch_loss.differences(arrays, offs, bench_torch_loss.CROP, torch.float64)
    d32 = bench_torch_loss.differences(arrays, offs, bench_torch_loss.CROP, torch.float32)
    assert max(d64) <= 1e-9  # the check made before timing
    # float32 inputs: the two backends round on their own, far above float64's agreement, far below 1 %
    assert 1e-7 < d32[1] < 1e-2 and d32[1] > 1e3 * d64[1]
