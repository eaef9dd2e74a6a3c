"""The per-trial HDF5 log of the deployment loop: one row per control tick, flushed as it goes, so a trial
that is stopped or crashes keeps every tick it ran. Attributes hold the trial's metadata as JSON and,
once it ends, its outcome (``complete`` says whether it ended cleanly)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


class TrialLog:
    FLUSH_EVERY = 10  # ticks

    def __init__(self, path: Path, meta: dict):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists: a trial log is never overwritten; give the trial another id")
        self.file = h5py.File(self.path, "w")
        self.file.attrs["meta"] = json.dumps(meta, default=str)
        self.file.attrs["complete"] = False
        self.steps = self.file.create_group("steps")
        self.n = 0

    def append(self, row: dict) -> None:
        for key, value in row.items():
            value = np.asarray(value)
            if key not in self.steps:
                dtype = h5py.string_dtype() if value.dtype.kind in "UO" else value.dtype
                self.steps.create_dataset(key, shape=(0, *value.shape), maxshape=(None, *value.shape), dtype=dtype,
                                          chunks=(64, *value.shape), compression="gzip" if value.size > 64 else None)
            ds = self.steps[key]
            if ds.shape[0] < self.n:  # a key first seen late: earlier rows stay zero / empty
                ds.resize(self.n, axis=0)
            ds.resize(self.n + 1, axis=0)
            ds[self.n] = value.astype(object) if value.dtype.kind == "U" else value
        self.n += 1
        if self.n % self.FLUSH_EVERY == 0:
            self.file.flush()

    def close(self, outcome: dict, complete: bool = True) -> None:
        """Write the outcome; ``complete`` False marks a run that ended in an exception."""
        if self.file is None:
            return
        for key in self.steps:  # every column as long as the log
            if self.steps[key].shape[0] < self.n:
                self.steps[key].resize(self.n, axis=0)
        self.file.attrs["outcome"] = json.dumps(outcome, default=str)
        self.file.attrs["complete"] = bool(complete)
        self.file.attrs["num_steps"] = self.n
        self.file.close()
        self.file = None


def read_trial_log(path: Path) -> dict:
    """meta, outcome, complete and every column as numpy arrays."""
    with h5py.File(path, "r") as f:
        out = dict(meta=json.loads(f.attrs["meta"]), complete=bool(f.attrs["complete"]),
                   outcome=json.loads(f.attrs["outcome"]) if "outcome" in f.attrs else None)
        out["steps"] = {k: f["steps"][k][()] for k in f["steps"]}
    return out
