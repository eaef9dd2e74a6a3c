"""A torch Dataset over collected demonstrations, for the generalists (ACT and the baseline zoo).

Item t of a trajectory: the observation at step t (the keys asked for: pcd, proprio, contact,
object_id, object_pose) and the action chunk a_t .. a_{t+chunk-1} (ACT's 30-step chunks), padded past
the episode's end with its last action and flagged in ``action_is_pad`` (ACT's convention). The split
into train and validation is by trajectory, from a hash of (object, episode seed), so it never changes
when more data is collected. Normalization statistics (mean and std of actions and proprio over the
training split) are z-score, as in ACT.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from unidex_bench.specialists.trajectory_io import TrajectoryFileError, shards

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


def index_trajectories(root: Path) -> list[TrajectoryRef]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no dataset here; build one with `unidex-bench collect --out {root} ...`")
    refs = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        for shard in shards(folder):
            for e in shard.validate()["episodes"]:
                refs.append(TrajectoryRef(shard.h5_path, e["episode_id"], folder.name, e["episode_seed"],
                                          e["elapsed_steps"]))
    if not refs:
        raise FileNotFoundError(f"{root}: no trajectories (shard_*.h5 + .json under one folder per object)")
    return refs


class DemonstrationDataset(Dataset):
    def __init__(self, root: Path, split: str = "train", val_fraction: float = 0.1, chunk: int = 30,
                 obs_keys=("pcd", "proprio", "contact"), normalize: bool = True, stats: dict | None = None):
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        unknown = set(obs_keys) - set(OBS_KEYS)
        if unknown:
            raise ValueError(f"unknown observation keys {sorted(unknown)}; stored keys are {OBS_KEYS}")
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.root, self.split, self.chunk, self.obs_keys = Path(root), split, chunk, tuple(obs_keys)
        every = index_trajectories(self.root)
        self.val_fraction = val_fraction
        if split == "all":
            self.trajectories = every
        else:
            want_val = split == "val"
            self.trajectories = [r for r in every if is_validation(r.object_id, r.seed, val_fraction) == want_val]
        self._files: dict = {}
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

    def compute_stats(self) -> dict[str, np.ndarray]:
        """Mean and std of actions (and proprio, when used) over this split, std floored at 1e-2."""
        acts = np.concatenate([self._load(i)["actions"] for i in range(len(self.trajectories))])
        stats = dict(action_mean=acts.mean(0), action_std=np.maximum(acts.std(0), 1e-2))
        if "proprio" in self.obs_keys:
            pro = np.concatenate([self._load(i, ("proprio",))["proprio"] for i in range(len(self.trajectories))])
            stats.update(proprio_mean=pro.mean(0), proprio_std=np.maximum(pro.std(0), 1e-2))
        return stats

    def __getstate__(self):  # DataLoader workers pickle the dataset: without the open files
        state = dict(self.__dict__)
        state["_files"] = {}
        return state

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i, t = self.index[k]
        g = self._group(i)
        T = self.trajectories[i].length
        steps = np.arange(t, t + self.chunk)
        pad = steps >= T
        # only the rows this item needs: step t's observation and the chunk's actions (a full trajectory
        # is ~2.5 MB uncompressed, the paper's dataset 10,000 of them)
        actions = g["actions"][t:min(t + self.chunk, T)]
        action = torch.as_tensor(actions[np.minimum(steps - t, len(actions) - 1)], dtype=torch.float32)
        item = {key: torch.as_tensor(g["obs"][key][t], dtype=torch.float32) for key in self.obs_keys}
        if self.normalize:
            action = (action - self.stats["action_mean"]) / self.stats["action_std"]
            if "proprio" in item:
                item["proprio"] = (item["proprio"] - self.stats["proprio_mean"]) / self.stats["proprio_std"]
        item.update(action=action, action_is_pad=torch.as_tensor(pad))
        return item
