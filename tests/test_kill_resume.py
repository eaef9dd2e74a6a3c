"""Fault injection: an evaluation and a collection killed with SIGKILL mid-run resume with nothing lost
or repeated, and a checkpoint whose two files come from different saves is refused."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from unidex_bench.evaluation.submission import CheckpointError, MLPPolicy, load_checkpoint, save_checkpoint

OBJ = "005_tomato_soup_can"
CLI = [sys.executable, "-m", "unidex_bench.cli"]


def _kill_when(cmd: list[str], ready, timeout: float = 300.0) -> None:
    """Start ``cmd`` in its own process group and SIGKILL the group as soon as ``ready()`` holds."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.monotonic()
    try:
        while not ready():
            assert proc.poll() is None, f"{cmd} ended before it could be killed"
            assert time.monotonic() - t0 < timeout, "timed out waiting to kill"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.is_file() else []


def test_an_evaluation_killed_mid_run_resumes_with_nothing_lost_or_repeated(tmp_path):
    out = tmp_path / "lb"
    cmd = CLI + ["evaluate", "--policy", "reference_replay", "--objects", OBJ, "--seeds", "1", "--trials", "4",
                 "--workers", "1", "--run", "killed", "--out", str(out)]
    records = out / "records" / "killed.jsonl"
    _kill_when(cmd, lambda: len(_lines(records)) >= 1)
    first = len([l for l in _lines(records) if l.strip()])
    assert 1 <= first < 4
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    keys = [json.loads(l)["key"] for l in _lines(records) if l.strip().endswith("}")]
    assert sorted(keys) == sorted(f"{OBJ}/1000003/{i}" for i in range(4))  # each trial once
    result = json.loads((out / "runs" / "killed.json").read_text())
    assert result["trials"] == 4


def test_a_collection_killed_mid_run_resumes_with_nothing_lost_or_repeated(tmp_path):
    from unidex_bench.specialists.trajectory_io import shards

    out = tmp_path / "data"
    cmd = CLI + ["collect", "--policy", f"{OBJ}=reference_replay", "--per-object", "3", "--verification-rollouts", "1",
                 "--workers", "1", "--out", str(out), "--references", "scripted-v1"]  # replays that lift: quick

    def kept() -> int:
        try:
            return sum(len(s.episodes()) for s in shards(out / OBJ))
        except Exception:  # a JSON being replaced at this instant
            return 0

    _kill_when(cmd, lambda: kept() >= 1)
    before = kept()
    assert 1 <= before < 3
    subprocess.run(cmd, check=True, capture_output=True, timeout=900)
    episodes = [e for s in shards(out / OBJ) for e in s.validate()["episodes"]]
    seeds = [e["episode_seed"] for e in episodes]
    assert len(seeds) == 3 and len(set(seeds)) == 3
    for s in shards(out / OBJ):  # every listed episode is readable
        for e in s.episodes():
            assert s.load(e["episode_id"])["actions"].shape[1] == 21


def test_a_torn_checkpoint_pair_is_refused(tmp_path):
    torch.manual_seed(0)
    save_checkpoint(MLPPolicy(obs_dim=2, action_dim=3, hidden=(4,)), tmp_path / "a", obs_dim=2, action_dim=3, hidden=[4])
    torch.manual_seed(1)
    save_checkpoint(MLPPolicy(obs_dim=2, action_dim=3, hidden=(4,)), tmp_path / "b", obs_dim=2, action_dim=3, hidden=[4])
    assert load_checkpoint(tmp_path / "a").checkpoint_sha256 != load_checkpoint(tmp_path / "b").checkpoint_sha256
    (tmp_path / "a" / "model.safetensors").write_bytes((tmp_path / "b" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="the pair is torn"):
        load_checkpoint(tmp_path / "a")


def test_an_open_shard_appends_parts_and_seals_once(tmp_path):
    import h5py
    import numpy as np

    from unidex_bench.specialists.trajectory_io import Episode, Shard

    def episode(seed):
        T = 3
        return Episode(seed=seed, actions=np.full((T, 21), seed, np.float32), obs={"proprio": np.zeros((T + 1, 42))},
                       env_states={"actors": {"a": np.zeros((T + 1, 13))}}, success=np.zeros(T, bool),
                       fail=np.zeros(T, bool))

    shard = Shard(tmp_path / "shard_000.h5")
    info = dict(env_id="UniDexGraspLift-v1", max_episode_steps=200, env_kwargs={})
    for seed in (5, 6):
        shard.append(episode(seed), info, "rl", "test", "pd_wrist_fingertip_target")
    assert not shard.h5_path.exists() and len(list(shard.parts_dir.glob("*.h5"))) == 2  # nothing copied yet
    assert shard.load(1)["actions"][0, 0] == 6
    # a kill after writing a part and before listing it: the stray part is replaced by the next append
    (shard.parts_dir / "traj_2.h5").write_bytes(b"torn")
    shard.append(episode(7), info, "rl", "test", "pd_wrist_fingertip_target")
    shard.seal()
    meta = shard.validate()
    assert meta["sealed"] and not shard.parts_dir.exists() and [e["episode_seed"] for e in meta["episodes"]] == [5, 6, 7]
    with h5py.File(shard.h5_path) as f:
        assert sorted(f) == ["traj_0", "traj_1", "traj_2"] and f["traj_2/actions"][0, 0] == 7
    with pytest.raises(ValueError, match="sealed"):
        shard.append(episode(8), info, "rl", "test", "pd_wrist_fingertip_target")
