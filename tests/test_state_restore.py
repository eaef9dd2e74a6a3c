"""Restoring a task's state reproduces its observation exactly, through the flat vector and the dict, and
ManiSkill's trajectory tool (through ``unidex-bench replay-trajectory``) replays our recordings."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

OBJ = "005_tomato_soup_can"


@pytest.mark.parametrize("control_mode", ["pd_wrist_fingertip_residual", "pd_wrist_fingertip_target"])
def test_set_state_of_get_state_reproduces_the_observation(control_mode):
    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="state", control_mode=control_mode)
    try:
        env.reset(seed=11)
        env.action_space.seed(0)
        base = env.unwrapped
        for _ in range(6):
            env.step(env.action_space.sample())
        obs, flat, nested = base.get_obs().clone(), base.get_state().clone(), base.get_state_dict()
        controller = {k: v.clone() for k, v in base.agent.controller.get_state().items()}
        for _ in range(4):  # move away: the controller, the reference progress and the contacts all change
            env.step(env.action_space.sample())
        base.set_state(flat)
        # link poses that PhysX recomputes from the restored joints can differ from the stepped ones in the
        # last bit of float32 (seen: 6e-8 in the wrist quaternion)
        torch.testing.assert_close(base.get_obs(), obs, rtol=0, atol=1e-6)
        for k, v in controller.items():  # ManiSkill's flat vector is float32: the float64 IK state rounds
            torch.testing.assert_close(base.agent.controller.get_state()[k].to(v.dtype), v, rtol=0, atol=1e-6)
        for _ in range(4):
            env.step(env.action_space.sample())
        base.set_state_dict(nested)
        torch.testing.assert_close(base.get_obs(), obs, rtol=0, atol=1e-6)
        for k, v in controller.items():
            assert torch.equal(base.agent.controller.get_state()[k], v), k
        with pytest.raises(ValueError, match="state vector has 3 values"):
            base.set_state(torch.zeros(1, 3))
    finally:
        env.close()


def _replay(traj: Path, obs_mode: str) -> Path:
    cmd = [sys.executable, "-m", "unidex_bench.cli", "replay-trajectory", "--traj-path", str(traj), "--use-env-states",
           "-o", obs_mode, "--save-traj", "--allow-failure", "-b", "physx_cpu"]  # random actions do not lift
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    (converted,) = [p for p in traj.parent.glob(f"{traj.stem}.{obs_mode}.*.h5")]
    return converted


def test_maniskill_replay_converts_a_record_episode_recording(tmp_path):
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   max_episode_steps=6)
    env = RecordEpisode(env, output_dir=str(tmp_path), save_video=False, trajectory_name="rec", source_type="test",
                        source_desc="a few random residual steps")
    env.reset(seed=5)
    env.action_space.seed(1)
    for _ in range(6):
        env.step(env.action_space.sample())
    env.close()
    converted = _replay(tmp_path / "rec.h5", "state_dict")
    with h5py.File(tmp_path / "rec.h5") as src, h5py.File(converted) as dst:
        assert dst["traj_0/actions"].shape == src["traj_0/actions"].shape == (6, 18)
        assert dst["traj_0/obs/extra/tip_vel"].shape == (7, 12)
        # the first observation comes from the restored first state: it equals the recorded one
        flat_first = src["traj_0/obs"][0]
        got = np.concatenate([np.ravel(dst[f"traj_0/obs/{k}"][0]) for k in _leaf_keys(dst["traj_0/obs"])])
        np.testing.assert_allclose(got, flat_first, atol=1e-6)


def _leaf_keys(group, prefix=""):
    keys = []
    for k, v in group.items():
        keys += _leaf_keys(v, f"{prefix}{k}/") if isinstance(v, h5py.Group) else [f"{prefix}{k}"]
    return keys


@pytest.mark.parametrize("control_mode", ["pd_wrist_fingertip_residual", "pd_wrist_fingertip_target"])
def test_state_layout_is_the_tasks_flat_state_observation(control_mode):
    from unidex_bench.tasks.grasp_lift import state_layout

    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="state_dict", control_mode=control_mode)
    try:
        obs, _ = env.reset(seed=0)
        actual = [[k, int(np.prod(v.shape[1:]))] for k, v in _flat_items(obs)]
        assert actual == state_layout(control_mode)
    finally:
        env.close()


def _flat_items(d, prefix=""):
    out = []
    for k, v in d.items():
        out += _flat_items(v, f"{prefix}{k}/") if isinstance(v, dict) else [(f"{prefix}{k}", v)]
    return out


def test_a_specialist_trained_on_another_layout_is_refused(tmp_path):
    import shutil

    from unidex_bench.evaluation.submission import CheckpointError, load_checkpoint

    shipped = (Path(__file__).parents[1] / "leaderboards" / "task_versions" / "specialists" / "float16" / "checkpoints"
               / "specialist_021_bleach_cleanser_v4")  # a published specialist, as the checkout keeps it
    policy = load_checkpoint(shipped)
    assert policy.metadata()["obs_layout"][5] == ["agent/proprio", 42]
    shutil.copytree(shipped, tmp_path / "ck")
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    cfg["obs_layout"][8] = ["extra/tip_velocity", 12]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"entry 8 is \['extra/tip_velocity', 12\]"):
        load_checkpoint(tmp_path / "ck")
