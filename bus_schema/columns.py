"""A per-step record that streams to disk: memory stays flat however long the run, the file is an ordinary .npz.

The plant's record and the estimator's estimates gain one row a step. Kept as Python objects they grew for the whole
run: ~0.7 kB a step in the plant (six small arrays and two floats) and ~1.6 kB in the ground, which then kept the
estimates (a whole estimate with its covariance), by the objects' sizes, so 130 and 320 MB over a soak's 200,000
steps (estimated, not measured). Here rows gather in one block per column and each full block is appended to a
raw file beside the target. ``close`` writes the .npz from those files through memory maps (numpy writes an array
into a zip in buffered chunks) and removes them, so the numbers are the same bits the lists would have given.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

BLOCK = 4096  # rows per write: a write every ~40 s of a 100 Hz run, ~1 MB held per column at most


class ColumnLog:
    """Rows of named columns, written to ``path`` (None: counted, not kept). ``columns`` gives each column's row
    shape (() for a scalar); its dtype is the one np.array gives its first block (float64 if it has no rows)."""

    def __init__(self, path: str | Path | None, columns: dict[str, tuple[int, ...]]) -> None:
        self.path = None if path is None else Path(path)
        self.parts = None if self.path is None else self.path.with_name(self.path.name + ".parts")
        if self.parts is not None:
            shutil.rmtree(self.parts, ignore_errors=True)  # a killed writer's blocks: not this run's rows
            self.parts.mkdir(parents=True)
        self.shapes = dict(columns)  # in row order
        self.rows = 0
        self._pending: dict[str, list] = {c: [] for c in self.shapes}
        self._dtypes: dict[str, np.dtype] = {}

    def append(self, **values: object) -> None:
        """One row: a value for every column (scalars or arrays of the column's shape)."""
        for c, pending in self._pending.items():
            pending.append(values[c])
        self.rows += 1
        if self.rows % BLOCK == 0:
            self._spill()

    def _spill(self) -> None:
        if self.parts is None:
            self._pending = {c: [] for c in self.shapes}
            return
        for c in self.shapes:
            block = np.array(self._pending[c])  # the dtype np.array gives the whole column's list
            if block.shape[1:] != self.shapes[c]:
                raise ValueError(f"column {c} holds rows of shape {block.shape[1:]}, not {self.shapes[c]}")
            self._dtypes.setdefault(c, block.dtype)
            with open(self.parts / f"{c}.bin", "ab") as fh:
                block.astype(self._dtypes[c], copy=False).tofile(fh)
            self._pending[c] = []

    def close(self) -> None:
        """Write the .npz (an empty column for a log without rows) and remove the block files."""
        if self.rows % BLOCK:
            self._spill()
        if self.parts is None:
            return
        arrays = {}
        for c, row in self.shapes.items():
            shape = (self.rows, *row)
            arrays[c] = (np.memmap(self.parts / f"{c}.bin", dtype=self._dtypes[c], mode="r", shape=shape)
                         if self.rows else np.zeros(shape))
        np.savez(self.path, **arrays)
        del arrays
        shutil.rmtree(self.parts, ignore_errors=True)
