"""Demonstrations in ManiSkill's trajectory format (.h5 + .json), written safely.

A shard is the pair ``shard_NNN.h5`` / ``shard_NNN.json``. The JSON has ManiSkill's ``env_info``
(env_id, max_episode_steps, env_kwargs), ``episodes`` (episode_id, episode_seed, reset_kwargs,
control_mode, elapsed_steps, info), ``source_type`` and ``source_desc``; the H5 has one group
``traj_<episode_id>`` per episode with ``actions [T]``, ``terminated [T]``, ``truncated [T]``,
``success [T]``, ``fail [T]``, ``env_states`` (nested, ``[T+1]``) and ``obs`` (``[T+1]``), so
ManiSkill's own tools can replay a shard.

Writing is append-only and linear: an episode added to an open shard goes into its own part file
(``shard_NNN.parts/traj_K.h5``, written atomically) and the shard's JSON lists it with that part;
``seal()`` copies the parts once into ``shard_NNN.h5`` (atomically, then the JSON, then the parts go).
Every write is a whole file renamed into place (the JSON last), so a collection killed at any moment
leaves every listed episode readable, and readers (``load``, ``episode_location``) find an episode
in its part or in the sealed file alike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from unidex_bench.paths import atomic_write, atomic_write_text
from unidex_bench.references.sets import UNRECORDED_REFERENCE_SET


class TrajectoryFileError(ValueError):
    """A shard is unreadable or its .h5 and .json disagree."""


@dataclass
class Episode:
    """One rollout: per-step arrays (T or T+1 leading dims) and its ManiSkill episode record."""

    seed: int
    actions: np.ndarray  # (T, 21) the final corrected targets
    obs: dict[str, np.ndarray]  # each (T+1, ...)
    env_states: dict  # nested dict of (T+1, ...) arrays
    success: np.ndarray  # (T,)
    fail: np.ndarray  # (T,)
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. the raw residuals (T, 18)
    info: dict = field(default_factory=dict)  # JSON-able per-episode facts (verification, reference, ...)
    reset_kwargs: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.actions)


def _write_nested(group: h5py.Group, data: dict) -> None:
    for k, v in data.items():
        if isinstance(v, dict):
            _write_nested(group.create_group(k), v)
        else:
            v = np.asarray(v)
            big = v.nbytes > 1 << 16
            group.create_dataset(k, data=v, compression="lzf" if big else None)


def _read_nested(group: h5py.Group) -> dict:
    return {k: _read_nested(v) if isinstance(v, h5py.Group) else v[()] for k, v in group.items()}


def write_episode_group(f: h5py.File, episode_id: int, ep: Episode) -> None:
    g = f.create_group(f"traj_{episode_id}")
    g.create_dataset("actions", data=ep.actions.astype(np.float32))
    T = ep.length
    terminated = np.asarray(ep.fail, bool)
    truncated = np.zeros(T, bool)
    truncated[-1] = not terminated[-1]
    g.create_dataset("terminated", data=terminated)
    g.create_dataset("truncated", data=truncated)
    g.create_dataset("success", data=np.asarray(ep.success, bool))
    g.create_dataset("fail", data=np.asarray(ep.fail, bool))
    _write_nested(g.create_group("env_states"), ep.env_states)
    _write_nested(g.create_group("obs"), ep.obs)
    for k, v in ep.extras.items():
        g.create_dataset(k, data=v)


def episode_record(episode_id: int, ep: Episode, control_mode: str) -> dict:
    return dict(episode_id=episode_id, episode_seed=int(ep.seed), reset_kwargs=ep.reset_kwargs,
                control_mode=control_mode, elapsed_steps=ep.length, info=ep.info)


class Shard:
    """One shard pair; ``append`` adds an episode atomically."""

    def __init__(self, h5_path: Path):
        self.h5_path = Path(h5_path)
        self.json_path = self.h5_path.with_suffix(".json")
        self.parts_dir = self.h5_path.with_suffix(".parts")

    def exists(self) -> bool:
        return self.json_path.is_file()

    def episode_location(self, episode: dict) -> tuple[Path, str]:
        """(file, group) holding an episode the JSON lists: its part while the shard is open, else the shard."""
        if episode.get("part"):
            return self.json_path.parent / episode["part"], f"traj_{episode['episode_id']}"
        return self.h5_path, f"traj_{episode['episode_id']}"

    def read_json(self) -> dict:
        try:
            meta = json.loads(self.json_path.read_text())
            meta["episodes"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise TrajectoryFileError(f"{self.json_path}: not a ManiSkill trajectory JSON ({e}); delete the shard "
                                      "pair and run `unidex-bench collect` again to regenerate it") from None
        return meta

    def validate(self) -> dict:
        """The JSON, after checking that every episode it lists is in a readable file."""
        meta = self.read_json()
        files: dict[Path, list[str]] = {}
        for e in meta["episodes"]:
            path, group = self.episode_location(e)
            files.setdefault(path, []).append(group)
        for path, groups in files.items():
            try:
                with h5py.File(path, "r") as f:
                    missing = [g for g in groups if g not in f]
            except OSError as e:
                raise TrajectoryFileError(f"{path}: not a readable HDF5 file ({e}); delete the shard (its .json, "
                                          ".h5 and .parts) and run `unidex-bench collect` again to regenerate it") from None
            if missing:
                raise TrajectoryFileError(f"{path}: episodes {missing} listed in {self.json_path.name} are "
                                          "missing; the shard is inconsistent: delete it and collect again")
        return meta

    def append(self, ep: Episode, env_info: dict, source_type: str, source_desc: str, control_mode: str) -> int:
        """Add ``ep`` to this (open) shard as a part file; returns its episode id. The part is written
        first and the JSON after it, each atomically, so a kill in between leaves an unlisted part that
        the next append of that id replaces."""
        meta = self.validate() if self.exists() else dict(env_info=env_info, episodes=[], source_type=source_type,
                                                         source_desc=source_desc)
        if meta.get("sealed"):
            raise ValueError(f"{self.json_path}: the shard is sealed; add episodes to a new shard")
        episode_id = len(meta["episodes"])
        part = self.parts_dir / f"traj_{episode_id}.h5"

        def write_part(tmp):
            with h5py.File(tmp, "w") as out:
                write_episode_group(out, episode_id, ep)

        atomic_write(part, write_part)
        meta["episodes"].append(dict(episode_record(episode_id, ep, control_mode),
                                     part=str(part.relative_to(self.json_path.parent))))
        atomic_write_text(self.json_path, json.dumps(meta, indent=1))
        return episode_id

    def seal(self) -> None:
        """Copy the parts into ``shard_NNN.h5`` once (the final ManiSkill file), then list the episodes
        there and remove the parts. A kill at any point leaves the JSON naming files that exist."""
        if not self.exists():
            return
        meta = self.validate()
        if not any(e.get("part") for e in meta["episodes"]):
            return

        def write_h5(tmp):
            with h5py.File(tmp, "w") as out:
                for e in meta["episodes"]:
                    path, group = self.episode_location(e)
                    with h5py.File(path, "r") as src:
                        src.copy(src[group], out, name=group)

        atomic_write(self.h5_path, write_h5)
        for e in meta["episodes"]:
            e.pop("part", None)
        meta["sealed"] = True
        atomic_write_text(self.json_path, json.dumps(meta, indent=1))
        for p in self.parts_dir.glob("*.h5"):
            p.unlink()
        if self.parts_dir.is_dir() and not any(self.parts_dir.iterdir()):
            self.parts_dir.rmdir()

    def episodes(self) -> list[dict]:
        return self.read_json()["episodes"] if self.json_path.is_file() else []

    def load(self, episode_id: int) -> dict:
        """One episode's arrays as a nested dict (actions, obs, env_states, success, ...)."""
        listed = [e for e in self.episodes() if e["episode_id"] == episode_id]
        path, group = self.episode_location(listed[0]) if listed else (self.h5_path, f"traj_{episode_id}")
        try:
            with h5py.File(path, "r") as f:
                return _read_nested(f[group])
        except (OSError, KeyError) as e:
            raise TrajectoryFileError(f"{path}: cannot read {group} ({e}); delete the shard and run "
                                      "`unidex-bench collect` again") from None


def shards(folder: Path) -> list[Shard]:
    return [Shard(p.with_suffix(".h5")) for p in sorted(Path(folder).glob("shard_*.json"))]


def collected_reference_set(meta: dict) -> str:
    """The reference set a shard's episodes were collected on, as its JSON's env_kwargs name it (shards
    written before collection recorded it used scripted-v1)."""
    return meta["env_info"]["env_kwargs"].get("reference", UNRECORDED_REFERENCE_SET)


def collected_task_version(meta: dict) -> int:
    """The task version a shard's episodes were collected on (shards written before collection recorded
    it were collected on version 3 or earlier)."""
    return int(meta["env_info"]["env_kwargs"].get("task_version", 3))


def stack_steps(steps: list[dict]) -> dict:
    """A list of per-step nested dicts of arrays -> one nested dict of stacked arrays."""
    first = steps[0]
    if isinstance(first, dict):
        return {k: stack_steps([s[k] for s in steps]) for k in first}
    return np.stack([np.asarray(s) for s in steps])
