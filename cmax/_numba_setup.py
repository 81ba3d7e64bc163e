"""numba configuration shared by every kernel module (imported before any kernel is compiled).

numba's OpenMP threading layer makes processes forked after its first parallel call die (DataLoader
workers, multiprocessing pools). The ``workqueue`` layer has no such problem and is always present,
so it is the default here; a user who sets ``NUMBA_THREADING_LAYER`` keeps their choice. Kernels
never rely on numba's global thread count: those that run in parallel take ``num_threads`` as an
argument and split their work into that many chunks with private buffers.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numba  # noqa: E402

if "NUMBA_THREADING_LAYER" in os.environ:
    numba.config.THREADING_LAYER = os.environ["NUMBA_THREADING_LAYER"]

__all__ = ["check_num_threads"]


def check_num_threads(num_threads: int) -> int:
    """Validate a thread count argument (1 .. the number of numba threads available)."""
    n = int(num_threads)
    if n < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    return min(n, numba.config.NUMBA_NUM_THREADS)
