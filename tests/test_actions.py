import gymnasium as gym
import numpy as np
import pytest

from conftest import current_target


def test_wrong_action_shape_names_the_expected_shape(robot_env):
    with pytest.raises(ValueError, match=r"shape \(20,\).*expected \(1, 21\)"):
        robot_env.step(np.zeros(20, dtype=np.float32))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_the_component(robot_env, bad):
    act = current_target(robot_env.unwrapped.agent).numpy()
    act[4] = bad
    with pytest.raises(ValueError, match=r"NaN or inf at component\(s\) \[4\]"):
        robot_env.step(act)


def test_unknown_control_mode_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown control mode 'pd_ee_pose'.*pd_wrist_fingertip_target"):
        gym.make("UniDexRobotTable-v1", num_envs=1, control_mode="pd_ee_pose")


@pytest.mark.parametrize("mode,dim", [("pd_joint_pos", 23), ("pd_joint_delta_pos", 23)])
def test_maniskill_joint_modes_stay_available(mode, dim):
    env = gym.make("UniDexRobotTable-v1", num_envs=1, control_mode=mode)
    env.reset(seed=0)
    assert env.action_space.shape == (dim,)
    env.step(np.zeros(dim, dtype=np.float32) if "delta" in mode else env.unwrapped.agent.robot.get_qpos()[0].numpy())
    env.close()


def test_same_seed_same_rollout():
    def rollout():
        env = gym.make("UniDexRobotTable-v1", num_envs=1)
        env.reset(seed=3)
        act = current_target(env.unwrapped.agent)
        act[2] += 0.05
        for _ in range(5):
            env.step(act.numpy())
        q = env.unwrapped.agent.robot.get_qpos().clone()
        env.close()
        return q

    assert (rollout() == rollout()).all()
