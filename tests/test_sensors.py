import gymnasium as gym
import pytest
import sapien
import torch

from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env

from unidex_bench.tasks.robot_table_scene import RobotTableEnv

from conftest import current_target

BOX_HALF = 0.015


@register_env("UniDexTestFixedBox-v1", max_episode_steps=100)
class FixedBoxEnv(RobotTableEnv):
    """The robot scene plus a fixed (kinematic) box right under the index fingertip."""

    def _load_scene(self, options):
        super()._load_scene(options)
        self.box = actors.build_box(
            self.scene, [BOX_HALF] * 3, color=[0.8, 0.2, 0.2, 1], name="fixed_box", body_type="kinematic",
            initial_pose=sapien.Pose([0, 0, -1]),
        )

    def _initialize_episode(self, env_idx, options):
        super()._initialize_episode(env_idx, options)
        index_tip = self.agent.tip_positions[0, 1]
        top = float(index_tip[2]) - 0.025  # 13 mm below the fingertip surface: no contact at rest
        self.box.set_pose(sapien.Pose([float(index_tip[0]), float(index_tip[1]), top - BOX_HALF]))


@pytest.fixture(scope="module")
def box_env():
    env = gym.make("UniDexTestFixedBox-v1", num_envs=1)
    env.reset(seed=0)
    yield env
    env.close()


def test_pad_normal_points_where_flexion_moves_the_tip(robot_env):
    agent = robot_env.unwrapped.agent
    robot_env.reset(seed=0)
    q = agent.robot.get_qpos().clone()
    names = [j.name for j in agent.robot.get_active_joints()]
    tip = agent.tip_links[1]
    before = tip.pose.p[0].clone()
    R = tip.pose.to_transformation_matrix()[0, :3, :3]
    q[0, names.index("joint_3.0")] += 0.3
    agent.robot.set_qpos(q)
    moved = (tip.pose.p[0] - before) @ R  # displacement in the tip frame
    normal = torch.as_tensor(agent.contact_sensor._pad_normals[1])
    assert torch.dot(moved / moved.norm(), normal) > 0.9
    robot_env.reset(seed=0)


def test_contact_bit_turns_on_when_the_fingertip_presses_a_fixed_box(box_env):
    box_env.reset(seed=0)
    agent = box_env.unwrapped.agent
    sensor = agent.contact_sensor
    hold = current_target(agent)
    for _ in range(5):
        box_env.step(hold.numpy())
    assert sensor.bits().tolist() == [[False, False, False, False]]
    press = hold.clone()
    press[2] -= 0.025  # lower the wrist 2.5 cm: the index tip would go 12 mm into the box
    for _ in range(10):
        box_env.step(press.numpy())
    forces = sensor.forces()
    bits = sensor.bits(forces)
    assert bits.tolist() == [[False, True, False, False]], forces
    assert forces[0, 1] > 1.0
    # lifting off clears it again
    for _ in range(10):
        box_env.step(hold.numpy())
    assert not sensor.bits().any()


def test_hand_self_contact_never_sets_a_bit(robot_env):
    robot_env.reset(seed=0)
    agent = robot_env.unwrapped.agent
    act = current_target(agent)
    tips = act[9:].reshape(4, 3)
    # drive the thumb tip onto the index tip: a pinch with nothing in between
    tips[0] = tips[1] + torch.tensor([0.0, 0.0, 0.0])
    tips[1, 0] += 0.03
    act[9:] = tips.reshape(-1)
    hand = {l.name for l in agent.robot.get_links()} - {f"panda_link{i}" for i in range(9)}
    touched = 0.0
    for _ in range(20):
        robot_env.step(act.numpy())
        for c in robot_env.unwrapped.scene.px.get_contacts():
            names = {b.entity.name for b in c.bodies}
            if all(any(n.endswith(h) for h in hand) for n in names) and any(n.endswith("tip") for n in names):
                touched = max(touched, sum(float(abs(p.impulse).sum()) for p in c.points))
        assert not agent.contact_sensor.bits().any()
    print("self-contact impulse", touched)
    assert touched > 0.0, "the test did not produce fingertip self-contact"
