"""A torch Dataset over collected demonstrations, for the generalists (ACT and the baseline zoo).

Item t of a trajectory: the observation at step t (the keys asked for: pcd, proprio, contact,
object_id, object_pose) and the action chunk a_t .. a_{t+chunk-1} (ACT's 30-step chunks), padded past
the episode's end with its last action and flagged in ``action_is_pad`` (ACT's convention). The split
into train and validation is by trajectory, from a hash of (object, episode seed), so it never changes
when more data is collected. Normalization statistics (mean and std of actions and proprio over the
training split) are z-score, as in ACT.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from unidex_bench.specialists.trajectory_io import (TrajectoryFileError, collected_reference_set,
                                                    collected_task_version, shards)

OBS_KEYS = ("pcd", "proprio", "contact", "object_id", "object_pose")


def split_value(object_id: str, seed: int) -> float:
    """A trajectory's fixed place in [0, 1): below ``val_fraction`` it is validation data."""
    h = int.from_bytes(hashlib.sha256(f"{object_id}/{seed}".encode()).digest()[:8], "little")
    return h / 2**64


def is_validation(object_id: str, seed: int, val_fraction: float) -> bool:
    return split_value(object_id, seed) < val_fraction


@dataclass(frozen=True)
class TrajectoryRef:
    h5_path: Path
    episode_id: int
    object_id: str
    seed: int
    length: int
    reference_set: str  # the set it was collected on
    task_version: int  # the task version it was collected on
    reference_index: int | None = None  # which of its object's references the episode followed


def index_trajectories(root: Path) -> list[TrajectoryRef]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no dataset here; build one with `unidex-bench collect --out {root} ...`")
    refs = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        for shard in shards(folder):
            meta = shard.validate()
            for e in meta["episodes"]:
                path, _ = shard.episode_location(e)  # its part while the shard is open
                refs.append(TrajectoryRef(path, e["episode_id"], folder.name, e["episode_seed"], e["elapsed_steps"],
                                          collected_reference_set(meta), collected_task_version(meta),
                                          e.get("info", {}).get("reference")))
    if not refs:
        raise FileNotFoundError(f"{root}: no trajectories (shard_*.h5 + .json under one folder per object)")
    return refs


def first_per_object(refs: list[TrajectoryRef], per_object: int, root: Path) -> list[TrajectoryRef]:
    """The first ``per_object`` trajectories of every object in the order they were kept (collection
    appends in candidate order, so a smaller set is a prefix of a larger one: the points of a
    data-scaling curve are nested). An object with fewer is an error, not a smaller point."""
    by_object: dict[str, list[TrajectoryRef]] = {}
    for r in refs:
        by_object.setdefault(r.object_id, []).append(r)
    short = {o: len(v) for o, v in by_object.items() if len(v) < per_object}
    if short:
        raise ValueError(f"{root}: per_object={per_object} asks for more trajectories than these objects hold: {short}; "
                         f"collect more (`unidex-bench collect --per-object {per_object} --out {root} ...` resumes) "
                         "or ask for fewer")
    return [r for v in by_object.values() for r in v[:per_object]]


def windowed_order(lengths, sizes, budget: int, rng: np.random.Generator) -> np.ndarray:
    """One epoch's item order when the trajectories do not fit the cache: the trajectories, shuffled, are
    packed into windows that each fit ``budget`` bytes, and each window's items are shuffled together, so
    every item comes once per epoch and a window's trajectories are read once and then served from the
    cache (a shuffle buffer, as streaming loaders such as WebDataset use). Items are numbered as the
    dataset's index: trajectory by trajectory, step by step."""
    lengths, sizes = np.asarray(lengths, dtype=np.int64), np.asarray(sizes, dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    windows, current, used = [], [], 0
    for i in rng.permutation(len(lengths)):
        if current and used + sizes[i] > budget:
            windows.append(current)
            current, used = [], 0
        current.append(i)
        used += sizes[i]
    if current:
        windows.append(current)
    order = [rng.permutation(np.concatenate([first[i] + np.arange(lengths[i]) for i in w])) for w in windows]
    return np.concatenate(order) if order else np.zeros(0, dtype=np.int64)


class DemonstrationDataset(Dataset):
    """Items of collected demonstrations for every baseline family.

    ``chunk`` actions starting at step ``t + action_offset`` (ACT: offset 0, chunk 30; Diffusion Policy:
    offset -(obs_horizon - 1), chunk 16; BC-Transformer: offset 0, chunk 1); steps before the episode's
    start repeat its first action, steps past its end repeat its last and are flagged in ``action_is_pad``.
    ``obs_horizon`` > 1 gives each observation key a leading history axis (steps t-H+1..t, the first frame
    repeated before the start, as the frame stacks of DP and robomimic do at rollout time).

    Reading: a trajectory's arrays are read whole on first use and kept in a per-process LRU cache of at
    most ``cache_bytes`` (the paper's 10,000 trajectories do not fit in memory; a CPU-scale set does). A
    split larger than the cache is streamed: training draws its items in windows of trajectories that fit
    the cache (``epoch_order``), so each trajectory is read once per epoch instead of once per item (once
    per DataLoader worker and epoch with workers, each of which holds a cache of its own). A single
    trajectory larger than the whole cache is read row by row from HDF5.
    """

    def __init__(self, root: Path, split: str = "train", val_fraction: float = 0.1, chunk: int = 30,
                 obs_keys=("pcd", "proprio", "contact"), normalize: bool = True, stats: dict | None = None,
                 obs_horizon: int = 1, action_offset: int = 0, cache_bytes: int = 2 << 30,
                 per_object: int | None = None):
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        unknown = set(obs_keys) - set(OBS_KEYS)
        if unknown:
            raise ValueError(f"unknown observation keys {sorted(unknown)}; stored keys are {OBS_KEYS}")
        if chunk < 1 or obs_horizon < 1:
            raise ValueError(f"chunk and obs_horizon must be >= 1, got {chunk} and {obs_horizon}")
        self.root, self.split, self.chunk, self.obs_keys = Path(root), split, chunk, tuple(obs_keys)
        self.obs_horizon, self.action_offset, self.cache_bytes = obs_horizon, action_offset, cache_bytes
        every = index_trajectories(self.root)
        if per_object is not None:
            if per_object < 1:
                raise ValueError(f"per_object must be >= 1 (or None for every trajectory), got {per_object}")
            every = first_per_object(every, per_object, self.root)
        self.per_object = per_object
        self.val_fraction = val_fraction
        if split == "all":
            self.trajectories = every
        else:
            want_val = split == "val"
            self.trajectories = [r for r in every if is_validation(r.object_id, r.seed, val_fraction) == want_val]
        self._files: dict = {}
        self._cache: OrderedDict = OrderedDict()
        self._cached_bytes = 0
        self.index = [(i, t) for i, r in enumerate(self.trajectories) for t in range(r.length)]
        self.normalize = normalize
        if normalize:
            if stats is None and not self.trajectories:
                raise ValueError(f"the {split!r} split of {self.root} has no trajectories to compute normalization "
                                 f"statistics from (val_fraction={val_fraction}); collect more or pass stats=")
            if stats is None:
                if split == "val":
                    raise ValueError("a validation split normalizes with the training split's statistics: pass "
                                     "stats=train_dataset.stats")
                stats = self.compute_stats()
            self.stats = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in stats.items()}
        else:
            self.stats = stats

    def _group(self, i: int) -> h5py.Group:
        """The trajectory's HDF5 group; files stay open per process (h5py handles do not survive fork, so
        DataLoader workers open their own)."""
        ref = self.trajectories[i]
        try:
            key = (os.getpid(), ref.h5_path)
            if key not in self._files:
                self._files[key] = h5py.File(ref.h5_path, "r")
            return self._files[key][f"traj_{ref.episode_id}"]
        except (OSError, KeyError) as e:
            raise TrajectoryFileError(f"{ref.h5_path}: cannot read traj_{ref.episode_id} ({e}); delete the shard "
                                      "pair and run `unidex-bench collect` again") from None

    def _load(self, i: int, keys=("actions",)) -> dict:
        g = self._group(i)
        return {k: g[k][()] if k == "actions" else g["obs"][k][()] for k in keys}

    def _arrays(self, i: int):
        """The trajectory's arrays (whole, from the cache) or its HDF5 group (read row by row)."""
        key = (os.getpid(), i)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        g = self._group(i)
        size = g["actions"].nbytes + sum(g["obs"][k].nbytes for k in self.obs_keys)
        if size > self.cache_bytes:
            return dict(actions=g["actions"], **{k: g["obs"][k] for k in self.obs_keys})
        arrays = self._load(i, ("actions", *self.obs_keys))
        while self._cache and self._cached_bytes + size > self.cache_bytes:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= sum(a.nbytes for a in old.values())
        self._cache[key] = arrays
        self._cached_bytes += size
        return arrays

    def trajectory_bytes(self, i: int) -> int:
        """What trajectory ``i``'s arrays take in the cache."""
        g = self._group(i)
        return int(g["actions"].nbytes + sum(g["obs"][k].nbytes for k in self.obs_keys))

    @functools.cached_property
    def _trajectory_sizes(self) -> list[int]:  # read once: every epoch's order needs them
        return [self.trajectory_bytes(i) for i in range(len(self.trajectories))]

    def fits_cache(self) -> bool:
        return sum(self._trajectory_sizes) <= self.cache_bytes

    def epoch_order(self, rng: np.random.Generator) -> np.ndarray:
        """An epoch's item order that streams through the cache (``windowed_order``)."""
        return windowed_order([r.length for r in self.trajectories], self._trajectory_sizes, self.cache_bytes, rng)

    def compute_stats(self) -> dict[str, np.ndarray]:
        """Over this split: mean and std (floored at 1e-2) and min and max of the actions and of every
        continuous observation key used (proprio, object_pose), for z-score or min-max scaling."""
        n = len(self.trajectories)
        columns = {"action": np.concatenate([self._load(i)["actions"] for i in range(n)])}
        for key in ("proprio", "object_pose"):
            if key in self.obs_keys:
                columns[key] = np.concatenate([self._load(i, (key,))[key] for i in range(n)])
        stats = {}
        for key, x in columns.items():
            stats.update({f"{key}_mean": x.mean(0), f"{key}_std": np.maximum(x.std(0), 1e-2),
                          f"{key}_min": x.min(0), f"{key}_max": x.max(0)})
        return stats

    def __getstate__(self):  # DataLoader workers pickle the dataset: without the open files and the cache
        state = dict(self.__dict__)
        state["_files"], state["_cache"], state["_cached_bytes"] = {}, OrderedDict(), 0
        return state

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i, t = self.index[k]
        data = self._arrays(i)
        T = self.trajectories[i].length
        steps = np.arange(t + self.action_offset, t + self.action_offset + self.chunk)
        pad = steps >= T
        lo, hi = max(0, steps[0]), min(T - 1, steps[-1])
        actions = np.asarray(data["actions"][lo:hi + 1])  # only the rows this item needs
        action = torch.as_tensor(actions[np.clip(steps, lo, hi) - lo], dtype=torch.float32)
        if self.obs_horizon == 1:
            item = {key: torch.as_tensor(np.asarray(data[key][t]), dtype=torch.float32) for key in self.obs_keys}
        else:
            rows = np.clip(np.arange(t - self.obs_horizon + 1, t + 1), 0, None)
            first = rows[0]
            item = {key: torch.as_tensor(np.asarray(data[key][first:t + 1])[rows - first], dtype=torch.float32)
                    for key in self.obs_keys}
        if self.normalize:
            action = (action - self.stats["action_mean"]) / self.stats["action_std"]
            if "proprio" in item:
                item["proprio"] = (item["proprio"] - self.stats["proprio_mean"]) / self.stats["proprio_std"]
        item.update(action=action, action_is_pad=torch.as_tensor(pad))
        return item
