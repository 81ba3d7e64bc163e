"""A record of the h5py dataset reads a test makes, to check that a reader reads a slice, not a whole array."""

from __future__ import annotations

from typing import NamedTuple

import h5py
import numpy as np


class Read(NamedTuple):
    file: str  # the HDF5 file's name
    name: str  # the dataset's, "/inverse_depth"
    shape: tuple  # of what the read returned


def recorded_reads(monkeypatch) -> list[Read]:
    """The list each ``h5py.Dataset`` read appends its :class:`Read` to, from now until the test ends."""
    reads: list[Read] = []
    getitem = h5py.Dataset.__getitem__

    def recorded(self, args, *rest, **kw):
        out = getitem(self, args, *rest, **kw)
        reads.append(Read(self.file.filename, self.name, np.shape(out)))
        return out

    monkeypatch.setattr(h5py.Dataset, "__getitem__", recorded)
    return reads
