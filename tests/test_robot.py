import os

import numpy as np
import torch
from lxml import etree as ET

from mani_skill import PACKAGE_ASSET_DIR

from unidex_bench.agents.panda_allegro import ARM_FORCE_LIMIT, HAND_JOINTS, TIP_LINKS
from unidex_bench.agents.robot_description import build_robot_description, compose_srdf, compose_urdfs

from conftest import random_qpos


def test_urdf_is_composed_from_the_installed_mani_skill_files():
    desc = build_robot_description()
    root = ET.parse(str(desc.urdf)).getroot()
    links = {l.get("name") for l in root.iter("link")}
    assert {"panda_link0", "panda_link8", "base_link", "wrist", *TIP_LINKS} <= links
    assert not {"panda_hand", "panda_leftfinger", "panda_rightfinger"} & links
    meshes = [m.get("filename") for m in root.iter("mesh")]
    assert meshes and all(m.startswith(os.path.realpath(PACKAGE_ASSET_DIR)) for m in meshes)
    assert all(os.path.isfile(m) for m in meshes)
    mount = [j for j in root.iter("joint") if j.get("name") == "allegro_mount_joint"][0]
    assert mount.find("parent").get("link") == "panda_link8" and mount.find("child").get("link") == "base_link"


def test_description_is_cached_and_rebuilt_only_on_change(tmp_path, monkeypatch):
    monkeypatch.setenv("UNIDEX_BENCH_CACHE", str(tmp_path))
    first = build_robot_description()
    mtime = first.urdf.stat().st_mtime_ns
    again = build_robot_description()
    assert again == first and first.urdf.stat().st_mtime_ns == mtime
    from unidex_bench.agents.robot_description import MountConfig

    other = build_robot_description(MountConfig(yaw=0.0))
    assert other.urdf != first.urdf


def test_srdf_disables_adjacent_pairs_with_the_reason_sapien_honours():
    full, _, _ = compose_urdfs()
    srdf = ET.fromstring(compose_srdf(full).encode())
    pairs = {(e.get("link1"), e.get("link2")) for e in srdf.iter("disable_collisions")}
    assert all(e.get("reason") == "Default" for e in srdf.iter("disable_collisions"))
    # through the virtual flange/palm/wrist frames, the last arm link touches the hand base
    assert ("panda_link7", "base_link") in pairs
    assert ("link_3.0", "link_3.0_tip") in pairs and ("base_link", "link_12.0") in pairs
    assert ("link_3.0_tip", "link_15.0_tip") not in pairs  # fingers still collide with each other


def test_robot_loads_with_23_dof_and_realistic_drives(robot_env):
    agent = robot_env.unwrapped.agent
    assert agent.uid == "panda_allegro"
    assert int(agent.robot.dof[0]) == 23
    names = {j.name for j in agent.robot.get_active_joints()}
    assert names == set(agent.arm_joint_names) | set(HAND_JOINTS)
    assert [l.name for l in agent.tip_links] == TIP_LINKS
    force = {j.name: float(j.force_limit[0]) for j in agent.robot.get_active_joints()}
    assert [force[j] for j in agent.arm_joint_names] == ARM_FORCE_LIMIT
    assert set(agent.supported_control_modes) >= {"pd_wrist_fingertip_target", "pd_joint_pos", "pd_joint_delta_pos"}


def test_fk_fingertips_equal_sapien_link_poses(robot_env):
    agent = robot_env.unwrapped.agent
    limits = agent.robot.get_qlimits()[0]
    gen = np.random.default_rng(0)
    root = agent.robot.pose.to_transformation_matrix()
    for _ in range(5):
        q = torch.as_tensor(random_qpos(limits, gen), dtype=torch.float32)[None]
        agent.robot.set_qpos(q)
        fk = agent.kinematics.tips_world(q[:, agent.arm_qpos_index], q[:, agent.hand_qpos_index], root)
        assert torch.allclose(fk.float(), agent.tip_positions, atol=1e-4)
        wrist = root.double() @ agent.kinematics.wrist_pose(q[:, agent.arm_qpos_index])
        assert torch.allclose(wrist[:, :3, 3].float(), agent.wrist_pose[:, :3], atol=1e-4)
    robot_env.reset(seed=0)


def test_proprioception_layout(robot_env):
    agent = robot_env.unwrapped.agent
    p = agent.proprioception_vector()
    assert p.shape == (1, 42)
    assert torch.allclose(p[:, :16], agent.hand_qpos())
    assert torch.allclose(p[:, 16:23], agent.arm_qpos())
    assert torch.allclose(p[:, 23:30], agent.wrist_pose)
    assert torch.allclose(p[:, 30:], agent.tip_positions.reshape(1, 12))
