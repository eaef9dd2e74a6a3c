"""The CPU backend's direct reads and writes give the same bits as ManiSkill's general paths they replace:
link, wrist and object poses and tip velocities read from PhysX's components, drive targets written to
its joints, the arm base's pose read once per episode, the state vector as one concatenation, and the
IK's column cross product. A rollout with every fast path switched back to the general one must produce
the same observations, joint targets and outcomes, step for step. The contact sensor, which skips the pad
test of points without impulse, is checked against the every-point computation on the same contacts; scenes
rebuilt from the once-parsed robot description against scenes from a fresh parse each."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils import common

from unidex_bench.agents import sensors
from unidex_bench.agents.ik import _column_cross_np, orientation_error
from unidex_bench.tasks.grasp_lift import UniDexGraspLiftEnv
from unidex_bench.utils.rotations import euler_to_matrix, quaternion_angle, quaternion_to_matrix, rotation_angle


def _general_paths(env) -> None:
    """Switch one env back to ManiSkill's general paths (what the task ran before the CPU fast paths)."""
    u = env.unwrapped
    u.agent._cpu_tip_bodies = u.agent._cpu_wrist_body = None
    u.agent.controller._cpu_joints = None
    u.object_pose = lambda: u.obj.pose.raw_pose.clone()
    u._flatten_raw_obs = lambda obs: BaseEnv._flatten_raw_obs(u, obs)
    solve = u.agent.controller.solve

    def solve_reading_the_base(action, q0):  # the base's pose read at every step, as before
        u.agent.controller._root_world = None
        return solve(action, q0)

    u.agent.controller.solve = solve_reading_the_base


def _drive_targets(u) -> torch.Tensor:
    """The 23 joint drive targets PhysX holds now (what the controller wrote)."""
    return torch.as_tensor(np.stack([j.drive_target for j in u.agent.controller.joints])).reshape(-1)


def _rollout(general: bool, steps: int = 70) -> dict:
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   reward_mode="normalized_dense", reference="synthesized-v3", residual_start_sd=(0.02, 5.0, 0.005))
    obs, _ = env.reset(seed=7)
    if general:
        _general_paths(env)
    rng = np.random.default_rng(0)
    rows = dict(obs=[obs.clone()], reward=[], success=[], hold=[], target=[], contact=[])
    for _ in range(steps):
        obs, reward, _, _, info = env.step(torch.as_tensor(rng.normal(0.0, 0.3, (1, 18)), dtype=torch.float32))
        u = env.unwrapped
        rows["obs"].append(obs.clone())
        rows["reward"].append(reward.clone())
        rows["success"].append(info["success"].clone())
        rows["hold"].append(info["hold_steps"].clone())
        rows["target"].append(_drive_targets(u))
        rows["contact"].append(u.tip_forces.clone())
    env.close()
    return {k: torch.stack([torch.as_tensor(x) for x in v]) for k, v in rows.items()}


def test_a_rollout_on_the_cpu_fast_paths_equals_the_general_paths_bit_for_bit():
    fast, general = _rollout(general=False), _rollout(general=True)
    for key in fast:
        assert torch.equal(fast[key], general[key]), key
    assert fast["obs"].dtype == torch.float32


def _rebuilt_episodes(steps: int = 25) -> dict:
    """Three episodes, each in a fresh scene (domain randomization on), under random residuals."""
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   reward_mode="normalized_dense", reference="synthesized-v3", reconfiguration_freq=1,
                   render_backend="none", domain_randomization=True)
    rng = np.random.default_rng(1)
    rows = dict(obs=[], reward=[], target=[], qpos=[])
    for seed in (3, 4, 3):  # seed 3 twice: a scene built after others is built like the first
        obs, _ = env.reset(seed=seed)
        rows["obs"].append(obs.clone())
        for _ in range(steps):
            obs, reward, _, _, _ = env.step(torch.as_tensor(rng.normal(0.0, 0.3, (1, 18)), dtype=torch.float32))
            u = env.unwrapped
            rows["obs"].append(obs.clone())
            rows["reward"].append(reward.clone())
            rows["target"].append(_drive_targets(u))
            rows["qpos"].append(u.agent.robot.get_qpos().clone())
    env.close()
    return {k: torch.stack([torch.as_tensor(x) for x in v]) for k, v in rows.items()}


def test_scenes_built_from_the_once_parsed_robot_equal_freshly_parsed_ones(monkeypatch):
    from unidex_bench.agents.panda_allegro import PandaAllegro, _ParsedOnceURDFLoader

    reused = _rebuilt_episodes()
    assert len(_ParsedOnceURDFLoader._parsed) == 1  # one robot, one parse for every scene
    monkeypatch.setattr(PandaAllegro, "reuse_parsed_urdf", False)
    fresh = _rebuilt_episodes()
    for key in reused:
        assert torch.equal(reused[key], fresh[key]), key


def test_the_state_vector_is_maniskills_flattening_of_the_state_dict():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual")
    env.reset(seed=1)
    env.step(torch.zeros(1, 18))
    u = env.unwrapped
    flat = u.get_obs()
    expected = common.flatten_state_dict(u.get_obs(unflattened=True), use_torch=True)
    assert flat.dtype == expected.dtype and torch.equal(flat, expected)
    env.close()


def test_direct_reads_match_maniskills_pose_objects():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=2)
    env.step(env.unwrapped.agent.current_target())
    u = env.unwrapped
    agent = u.agent
    assert torch.equal(agent.tip_positions, torch.stack([l.pose.p for l in agent.tip_links], dim=1))
    assert torch.equal(agent.wrist_pose, torch.cat([agent.wrist_link.pose.p, agent.wrist_link.pose.q], -1))
    assert torch.equal(agent.tip_linear_velocities(),
                       torch.stack([l.linear_velocity for l in agent.tip_links], 1).reshape(1, 12))
    assert torch.equal(u.object_pose(), u.obj.pose.raw_pose)
    env.close()


def test_the_base_pose_is_read_again_after_a_reset():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=0)
    ctl = env.unwrapped.agent.controller
    env.step(env.unwrapped.agent.current_target())
    assert ctl._root_world is not None
    env.reset(seed=1)
    assert ctl._root_world is None  # read anew at the first step of the episode
    env.close()


def test_one_envs_ik_gives_the_batched_solvers_bits(monkeypatch):
    """The CPU IK's batch of one branches in Python instead of numpy's where, and looks up the FK of the
    configurations it evaluated last (each solve starts from the previous solution): every solve of a
    rollout must equal the batched solver's, which has neither, on the same problem."""
    from unidex_bench.agents import ik

    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   reference="synthesized-v3", render_backend="none")
    env.reset(seed=5)
    task_ik = env.unwrapped.agent.controller.ik
    solves = []
    for solver in (task_ik.arm_ik, task_ik.hand_ik):
        def recorded(q0, target, solve=solver.solve, solver=solver):
            q = solve(q0, target)
            solves.append((solver, q0.clone(), target.clone(), q))
            return q
        monkeypatch.setattr(solver, "solve", recorded)
    lookups, evaluations = [], []  # the memo of each lookup and of each evaluation
    look_up = ik._RecentKinematics.__call__
    monkeypatch.setattr(ik._RecentKinematics, "__call__", lambda self, q: lookups.append(self) or look_up(self, q))
    for solver in (task_ik.arm_ik, task_ik.hand_ik):
        memo = solver._recent
        monkeypatch.setattr(memo, "fk", lambda q, fk=memo.fk, memo=memo: evaluations.append(memo) or fk(q))
    rng = np.random.default_rng(2)
    for _ in range(60):  # through the first contacts, random residuals turning the wrist too
        env.step(torch.as_tensor(rng.normal(0.0, 0.5, (1, 18)), dtype=torch.float32))
    env.close()
    assert len(solves) == 120
    for solver in (task_ik.arm_ik, task_ik.hand_ik):  # each solver looks up, not evaluates, often
        assert evaluations.count(solver._recent) < 0.8 * lookups.count(solver._recent)
    for solver in (task_ik.arm_ik, task_ik.hand_ik):  # nothing kept: every configuration evaluated
        monkeypatch.setattr(solver, "_recent", solver._recent.fk)
    for solver, q0, target, q in solves:
        twice = type(solver).solve(solver, q0.repeat(2, 1), target.repeat(2, *[1] * (target.ndim - 1)))
        assert torch.equal(twice[0:1], q) and torch.equal(twice[1:2], q)
    # Both sides above share these: the hand's linear rows alone are the full Jacobians' first rows, and
    # maximum/minimum are np.clip, at the configurations the rollout solved from.
    kin = task_ik.hand_ik.kin
    for solver, q0, _, _ in solves:
        if solver is task_ik.hand_ik:
            T, J = kin.poses_and_jacobians_np(q0.numpy())
            T_lin, J_lin = kin.poses_and_jacobians_np(q0.numpy(), linear_only=True)
            assert np.array_equal(T, T_lin) and np.array_equal(J[:, :, :3], J_lin)
    x = rng.normal(0.0, 0.3, (50, 16))
    assert np.array_equal(ik._clip(x, -0.2, 0.2), np.clip(x, -0.2, 0.2))
    assert np.array_equal(ik._clip(x, 0.05, None), np.clip(x, 0.05, None))


@pytest.mark.parametrize("batch", [1, 4])
def test_the_column_cross_product_is_numpys_bit_for_bit(batch):
    rng = np.random.default_rng(batch)
    for _ in range(200):
        a, b = rng.normal(size=(batch, 3, 3)), rng.normal(size=(batch, 3, 3))
        assert np.array_equal(_column_cross_np(a, b), np.cross(a, b, axis=-2))
    R = euler_to_matrix(torch.tensor(rng.uniform(-1, 1, (batch, 3)))).numpy()
    T = euler_to_matrix(torch.tensor(rng.uniform(-1, 1, (batch, 3)))).numpy()
    assert np.allclose(orientation_error(R, T), orientation_error(torch.tensor(R), torch.tensor(T)).numpy(), atol=1e-12)


def test_quaternion_angle_is_the_geodesic_angle_and_stays_accurate_near_zero():
    from unidex_bench.utils.rotations import matrix_to_quaternion

    gen = torch.Generator().manual_seed(0)
    euler_a = torch.rand(500, 3, generator=gen, dtype=torch.float64) * 6 - 3
    euler_b = torch.rand(500, 3, generator=gen, dtype=torch.float64) * 6 - 3
    Ra, Rb = euler_to_matrix(euler_a), euler_to_matrix(euler_b)
    qa, qb = matrix_to_quaternion(Ra), matrix_to_quaternion(Rb)
    exact = rotation_angle(Ra, Rb)
    assert torch.allclose(quaternion_angle(qa, qb), exact, atol=1e-9)
    assert torch.allclose(quaternion_angle(qa, -qb), exact, atol=1e-9)  # either sign of a quaternion
    # a 0.1 mrad turn in float32: the half-angle chords resolve it, an arccos of the cosine would not
    small = matrix_to_quaternion(euler_to_matrix(torch.tensor([[1e-4, 0.0, 0.0]], dtype=torch.float64)))
    one = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    assert float(quaternion_angle(one, small.float())) == pytest.approx(1e-4, rel=1e-3)
    assert torch.allclose(quaternion_to_matrix(small.float()), euler_to_matrix(torch.tensor([[1e-4, 0.0, 0.0]])), atol=1e-7)


def test_the_reward_reads_the_goals_the_task_reports():
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", obs_mode="state", reference="synthesized-v3",
                   control_mode="pd_wrist_fingertip_residual")
    env.reset(seed=701005)
    u = env.unwrapped
    for _ in range(30):
        env.step(torch.zeros(1, 18))
    g = u.goals()
    wrist = u.agent.wrist_pose
    obj = u.object_pose()
    terms = u.reward_terms()
    from unidex_bench.tasks.reward import tracking_reward

    expected = tracking_reward(
        u.reward_config, obj[:, :3], g["obj"], rotation_angle(quaternion_to_matrix(obj[:, 3:]), g["obj_rot"]),
        u.agent.tip_positions, g["tips"], wrist[:, :3], g["wrist"], rotation_angle(quaternion_to_matrix(wrist[:, 3:]), g["wrist_rot"]),
        u.contact_bits, u.tip_forces, u.body_force, u.agent.robot.get_qvel())
    for k in expected:
        assert torch.allclose(terms[k], expected[k], atol=2e-3), k
    env.close()


def test_the_workers_action_draw_is_tanh_normals_bit_for_bit():
    from torchrl.modules import TanhNormal

    from unidex_bench.specialists.rollouts import sample_tanh_normal

    gen = torch.Generator().manual_seed(3)
    for scale_shape in ((1, 18), (18,)):
        for spread in (0.1, 1.0, 30.0):  # 30: deep in the tanh's saturation, where the safe transform clamps
            loc = torch.randn(1, 18, generator=gen) * spread
            scale = torch.rand(scale_shape, generator=gen) * 0.3 + 0.01
            torch.manual_seed(11)
            expected = TanhNormal(loc, scale, low=-1.0, high=1.0).sample()
            torch.manual_seed(11)
            assert torch.equal(sample_tanh_normal(loc, scale), expected)


def _forces_every_point(sensor) -> tuple[np.ndarray, float]:
    """The tips' pad forces and the body force as the sensor measured them before (the same sums in the
    same order): every contact point's pad test made, whatever its impulse, every norm by np.linalg.norm."""
    dt, tips, body = sensor.scene.px.timestep, np.zeros(4), 0.0
    for contact in sensor.scene.px.get_contacts():
        robot_sides = sum(id(b) in sensor._robot_ids for b in contact.bodies)
        if robot_sides == 1 and not any(id(b) in sensor._tip_index for b in contact.bodies):
            body += sum(float(np.linalg.norm(p.impulse)) for p in contact.points) / dt
            continue
        for b, other in (contact.bodies, contact.bodies[::-1]):
            tip = sensor._tip_index.get(id(b))
            if tip is None or id(other) in sensor._hand_ids:
                continue
            inv, total = sensor._tip_entities[tip].pose.inv(), 0.0
            for p in contact.points:
                local = inv * sensors._as_pose(p.position)
                d = local.p / (np.linalg.norm(local.p) + 1e-9)
                if float(d @ sensor._pad_normals[tip]) >= sensor.pad_min_cos:
                    total += float(np.linalg.norm(p.impulse))
            tips[tip] += total / dt
    return tips, body


def test_the_contact_sensor_gives_the_forces_of_testing_every_point():
    """Reference replay grasps the soup can; at every step the sensor's pad forces and body force equal
    those of the every-point computation on the same contacts, bit for bit."""
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   reference="synthesized-v3")
    env.reset(seed=1)
    u = env.unwrapped
    sensor, touching, idle_points = u.agent.contact_sensor, 0, 0
    for _ in range(120):
        env.step(torch.zeros(1, 18))
        tips, body = sensor.measure()
        expected_tips, expected_body = _forces_every_point(sensor)
        assert torch.equal(tips, torch.tensor(expected_tips[None], dtype=torch.float32))
        assert torch.equal(body, torch.tensor([expected_body], dtype=torch.float32))
        touching += bool((tips > sensor.threshold).any())
        idle_points += sum(float(np.linalg.norm(p.impulse)) == 0.0 for c in u.scene.px.get_contacts() for p in c.points)
    env.close()
    assert touching >= 20 and idle_points > 0  # the grasp happened, and points without impulse were skipped
