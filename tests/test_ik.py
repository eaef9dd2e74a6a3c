import math

import numpy as np
import pytest
import torch

from unidex_bench.agents.ik import DLSConfig, FingertipIK, WristIK, orientation_error
from unidex_bench.agents.kinematics import PinocchioKinematics, TorchKinematics

from conftest import current_target, random_qpos


@pytest.fixture(scope="module")
def solvers(robot_env):
    ctrl = robot_env.unwrapped.agent.controller
    return ctrl, ctrl.ik.arm_ik, ctrl.ik.hand_ik


def test_jacobians_match_finite_differences_and_backends_agree(robot_env):
    desc = robot_env.unwrapped.agent.description
    agent = robot_env.unwrapped.agent
    hand = desc.hand_urdf.read_text()
    pin = PinocchioKinematics(hand, agent.hand_joint_names, agent.tip_link_names)
    tk = TorchKinematics(hand, agent.hand_joint_names, agent.tip_link_names)
    q = torch.rand(2, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.8
    T, J = pin.poses_and_jacobians(q)
    T2, J2 = tk.poses_and_jacobians(q)
    assert torch.allclose(T, T2, atol=1e-5) and torch.allclose(J, J2, atol=1e-5)
    eps = 1e-3
    for j in range(16):
        qp, qm = q.clone(), q.clone()
        qp[:, j] += eps
        qm[:, j] -= eps
        fd = (pin.poses_and_jacobians(qp)[0][..., :3, 3] - pin.poses_and_jacobians(qm)[0][..., :3, 3]) / (2 * eps)
        assert torch.allclose(fd, J[..., :3, j], atol=1e-4)


def test_wrist_ik_reaches_reachable_targets_within_limits(solvers):
    _, arm_ik, _ = solvers
    gen = np.random.default_rng(1)
    lo, hi = arm_ik.lower, arm_ik.upper
    limits = torch.stack([lo, hi], -1)
    cfg = DLSConfig(max_iterations=200)
    ik = WristIK(arm_ik.kin, lo, hi, cfg)
    for _ in range(10):
        q_goal = torch.as_tensor(random_qpos(limits, gen, margin=0.15))[None]
        target = ik.kin.poses_and_jacobians(q_goal)[0][:, 0]
        q0 = q_goal + torch.as_tensor(gen.uniform(-0.3, 0.3, size=7))[None]
        q = ik.solve(q0, target)
        pos_err, rot_err = ik.error(q, target)
        assert pos_err.item() < 5e-3 and math.degrees(rot_err.item()) < 3.0
        assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all()


def test_fingertip_ik_reaches_reachable_targets_within_limits(solvers):
    _, _, hand_ik = solvers
    gen = np.random.default_rng(2)
    limits = torch.stack([hand_ik.lower, hand_ik.upper], -1)
    ik = FingertipIK(hand_ik.kin, hand_ik.lower, hand_ik.upper, DLSConfig(damping=0.01, max_iterations=200))
    for _ in range(10):
        q_goal = torch.as_tensor(random_qpos(limits, gen, margin=0.1))[None]
        targets = ik.tip_positions(q_goal)
        q = ik.solve(torch.as_tensor(random_qpos(limits, gen, margin=0.1))[None], targets)
        assert (ik.tip_positions(q) - targets).norm(dim=-1).max().item() < 5e-3
        assert (q >= ik.lower - 1e-9).all() and (q <= ik.upper + 1e-9).all()


def test_unreachable_target_gets_nearest_reachable_solution(solvers):
    _, arm_ik, _ = solvers
    converge = DLSConfig(max_iterations=500, stall_ratio=0.0, max_damping=1e3)
    ik = WristIK(arm_ik.kin, arm_ik.lower, arm_ik.upper, converge)
    q0 = torch.tensor([[0.0, 0.2, 0.0, -2.2, 0.0, 2.4, 0.785]], dtype=torch.float64)
    start = ik.kin.poses_and_jacobians(q0)[0][:, 0]
    far = start.clone()
    far[:, :3, 3] = torch.tensor([3.0, 0.0, 0.5], dtype=torch.float64)  # 3 m away: out of reach
    q = ik.solve(q0, far)
    assert not torch.allclose(q, q0), "the solver froze on an unreachable target"
    assert (q >= ik.lower - 1e-9).all() and (q <= ik.upper + 1e-9).all()
    reached = ik.kin.poses_and_jacobians(q)[0][:, 0, :3, 3]
    # the best solution stretches the arm toward the target while keeping the hand's orientation
    assert reached[0, 0] > start[0, 0, 3] + 0.1
    # and it is a fixed point: solving again from there stays there instead of wandering
    assert torch.allclose(ik.solve(q, far), q, atol=1e-3)

    # The controller's budgeted solver, warm-started step after step, closes in on the same point and
    # the solver's objective (squared position + orientation error) never grows.
    def objective(qq):
        T = ik.kin.poses_and_jacobians(qq)[0][:, 0]
        e_rot = orientation_error(T[:, :3, :3], far[:, :3, :3])
        return float(((far[:, :3, 3] - T[:, :3, 3]) ** 2).sum() + (e_rot**2).sum())

    fast = WristIK(arm_ik.kin, arm_ik.lower, arm_ik.upper, DLSConfig())
    qs, objectives = q0, []
    for _ in range(40):
        qs = fast.solve(qs, far)
        objectives.append(objective(qs))
    assert all(b <= a + 1e-12 for a, b in zip(objectives, objectives[1:]))
    assert fast.error(qs, far)[0].item() < fast.error(q, far)[0].item() + 0.01


def test_controller_tracks_a_target_in_the_scene(robot_env):
    robot_env.reset(seed=0)
    agent = robot_env.unwrapped.agent
    act = current_target(agent)
    act[:3] += torch.tensor([0.05, -0.05, 0.08])
    act[9:] = act[9:].reshape(4, 3).add(torch.tensor([0.0, 0.0, 0.0])).reshape(-1)
    tips = act[9:].reshape(4, 3).clone()
    tips[1:, 0] += 0.02  # curl index, middle and ring toward the palm
    act[9:] = tips.reshape(-1)
    for _ in range(30):
        robot_env.step(act.numpy())
    now = current_target(agent)
    assert (now[:3] - act[:3]).norm() < 5e-3
    assert (now[9:].reshape(4, 3) - tips).norm(dim=-1).max() < 5e-3
    q = agent.robot.get_qpos()[0]
    lim = agent.robot.get_qlimits()[0]
    assert (q >= lim[:, 0] - 1e-3).all() and (q <= lim[:, 1] + 1e-3).all()


def test_batched_torch_backend_solves_like_pinocchio(solvers):
    """The GPU path (pytorch_kinematics, batched) gives the CPU path's answers; run here on the CPU."""
    ctrl, arm_ik, hand_ik = solvers
    desc_arm = ctrl.config.arm_urdf
    from pathlib import Path

    tk = TorchKinematics(Path(desc_arm).read_text(), ctrl.config.arm_joint_names, [ctrl.config.wrist_link_name])
    gen = np.random.default_rng(4)
    limits = torch.stack([arm_ik.lower, arm_ik.upper], -1)
    q_goal = torch.as_tensor(np.stack([random_qpos(limits, gen, 0.2) for _ in range(6)]))
    targets = arm_ik.kin.poses_and_jacobians(q_goal)[0][:, 0]
    q0 = q_goal + torch.as_tensor(gen.uniform(-0.2, 0.2, size=(6, 7)))
    cfg = DLSConfig(max_iterations=100)
    q_torch = WristIK(tk, arm_ik.lower, arm_ik.upper, cfg).solve(q0, targets)
    pos, rot = WristIK(arm_ik.kin, arm_ik.lower, arm_ik.upper, cfg).error(q_torch, targets)
    assert pos.max().item() < 5e-3 and math.degrees(rot.max().item()) < 3.0


def test_wrist_ik_turns_half_a_turn(solvers):
    """A target rotated ~180 deg from the start: the sin-based error has a saddle there, the log map not."""
    _, arm_ik, _ = solvers
    ik = WristIK(arm_ik.kin, arm_ik.lower, arm_ik.upper, DLSConfig(max_iterations=300, stall_ratio=0.0, max_damping=1e3))
    q0 = torch.tensor([[0.0, -0.1406, 0.0, -2.0519, 0.0, 1.9114, 0.785]], dtype=torch.float64)
    start = ik.kin.poses_and_jacobians(q0)[0][:, 0]
    target = start.clone()
    flip = torch.tensor([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]], dtype=torch.float64)  # 180 deg about z
    target[:, :3, :3] = start[:, :3, :3] @ flip
    q = ik.solve(q0, target)
    pos_err, rot_err = ik.error(q, target)
    assert pos_err.item() < 5e-3 and math.degrees(rot_err.item()) < 3.0
