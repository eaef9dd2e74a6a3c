import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
from gymnasium.utils.env_checker import check_env

from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

from unidex_bench.agents.residual_controller import ResidualConfig
from unidex_bench.objects.specs import SEEN_OBJECTS, UNSEEN_OBJECTS
from unidex_bench.tasks.grasp_lift import (
    CUSTOM_OBS_MODES, HOLD_STEPS, NOMINAL_OBJECT_XY, PLACEMENT_XY, PLACEMENT_YAW, OBJECT_IDS, state_slice,
)
from unidex_bench.tasks.observations.pointcloud import LABEL_CAMERA, LABEL_TIP, LABEL_TIP_CONTACT
from unidex_bench.utils.rotations import quaternion_to_matrix, rotation_6d_to_matrix

OBS_MODES = ["state", "state_dict", *CUSTOM_OBS_MODES]
TASK_IDS = [f"UniDexGraspLift-{o}-v1" for o in OBJECT_IDS]


def test_every_object_has_a_registered_task():
    assert len(SEEN_OBJECTS) == 10 and len(UNSEEN_OBJECTS) == 5
    for task_id in TASK_IDS + ["UniDexGraspLift-v1"]:
        assert task_id in gym.registry


# Per task, the modes whose observations depend on the object (its cloud, its one-hot id and pose, its
# state); state_dict (the flat state, unflattened) and state_baseline (state_baseline_contact without the
# contact bits) are object-independent reshapes, checked in every mode on the mug by the env checker below.
PER_TASK_OBS_MODES = ("state", "visuotactile", "state_baseline_contact")


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_every_task_makes_resets_and_steps_in_its_object_dependent_obs_modes(task_id):
    for mode in PER_TASK_OBS_MODES:
        env = gym.make(task_id, obs_mode=mode)
        obs, info = env.reset(seed=1)
        hold = env.unwrapped.agent.current_target()
        obs, reward, terminated, truncated, info = env.step(hold)
        assert torch.isfinite(torch.as_tensor(reward)).all()
        assert {"success", "lifted", "fail", "num_contacts"} <= set(info)
        if mode == "visuotactile":
            assert obs["pcd"].shape == (1, 512, 6) and obs["pcd"].dtype == torch.float32
            assert obs["proprio"].shape == (1, 42) and obs["contact"].shape == (1, 4)
        env.close()


@pytest.mark.parametrize("mode", OBS_MODES)
def test_gymnasium_env_checker_passes(mode):
    # A fresh scene per episode: PhysX keeps contact caches across resets of one scene (see grasp_lift.py).
    env = CPUGymWrapper(gym.make("UniDexGraspLift-025_mug-v1", obs_mode=mode, reconfiguration_freq=1))
    # The checker's own close check re-makes the env from its spec, which ManiSkill's TimeLimit wrapper
    # does not support; closing twice is checked here instead.
    check_env(env, skip_render_check=True, skip_close_check=True)
    env.close()
    env.close()


def test_multi_object_task_and_unknown_ids():
    env = gym.make("UniDexGraspLift-v1", object_ids=["004_sugar_box"], obs_mode="state_baseline")
    obs, _ = env.reset(seed=0)
    assert obs["object_id"][0].argmax().item() == OBJECT_IDS.index("004_sugar_box")
    env.close()
    with pytest.raises(ValueError, match="valid ids are.*005_tomato_soup_can"):
        gym.make("UniDexGraspLift-v1", object_ids=["007_not_an_object"])
    with pytest.raises(ValueError, match="needs object_ids"):
        gym.make("UniDexGraspLift-v1")
    with pytest.raises(ValueError, match="unsupported obs_mode 'pcd'"):
        gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="pcd")


def test_same_seed_same_start_and_placements_inside_the_ranges():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    assert torch.equal(a, b)
    u = env.unwrapped
    xs, yaws = [], []
    for seed in range(30):
        env.reset(seed=seed)
        p, q = u.obj.pose.p[0], u.obj.pose.q[0]
        xs.append((p[:2] - torch.tensor(NOMINAL_OBJECT_XY)).abs().max().item())
        yaws.append(abs(2 * torch.atan2(q[3], q[0]).item()))
    assert max(xs) <= PLACEMENT_XY + 1e-6 and max(yaws) <= PLACEMENT_YAW + 1e-6
    assert max(xs) > 0.5 * PLACEMENT_XY and len({round(x, 6) for x in xs}) == 30
    env.close()


def test_success_needs_60_held_steps_at_lift_height():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=0)
    u = env.unwrapped
    hold = u.agent.current_target()
    up = u.init_obj_pos[0] + torch.tensor([0.0, 0.0, 0.25])
    for step in range(1, HOLD_STEPS + 1):
        # keep the object 0.25 m up by hand (it falls ~1 cm within a control step, still above 0.20 m)
        u.obj.set_pose(sapien.Pose(up.numpy()))
        u.obj.set_linear_velocity(torch.zeros(1, 3))
        _, _, terminated, _, info = env.step(hold)
        assert info["lifted"].item()
        assert info["success"].item() == (step >= HOLD_STEPS), step
    assert terminated.item()
    # dropping it resets the hold
    for _ in range(15):
        _, _, _, _, info = env.step(hold)
    assert not info["lifted"].item() and info["hold_steps"].item() == 0
    env.close()


def test_point_cloud_labels_fingertips_and_contact_bits_agree():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="visuotactile")
    env.reset(seed=0)
    u = env.unwrapped
    agent = u.agent
    # move the object away and press the open hand (fingers down) on the table: the longest finger touches
    u.obj.set_pose(sapien.Pose([0.2, 0.3, 0.0]))
    press = agent.current_target().clone()
    press[0, 2] -= agent.tip_positions[0, :, 2].min() - 0.003
    for _ in range(40):
        obs, *_ = env.step(press)
    pcd, contact = obs["pcd"][0], obs["contact"][0]
    assert contact.sum() >= 1, "the test did not make a fingertip contact"
    assert torch.equal(contact.bool(), u.contact_bits[0])
    tips = pcd[508:]
    for j in range(4):
        expected = LABEL_TIP_CONTACT if contact[j] else LABEL_TIP
        assert tips[j, 3:].tolist() == list(expected)
    assert (pcd[:508, 3:] == torch.tensor(LABEL_CAMERA)).all()
    q = agent.robot.get_qpos()
    fk = agent.kinematics.tips_world(q[:, agent.arm_qpos_index], q[:, agent.hand_qpos_index],
                                     agent.robot.pose.to_transformation_matrix())
    assert torch.allclose(tips[:, :3], fk[0].float(), atol=1e-4)
    # camera points are inside the workspace crop and off the table plane
    cam = pcd[:508, :3].numpy()
    assert u.workspace.mask(cam).all()
    env.close()


def test_raycast_depth_matches_the_rendered_camera():
    """The CPU ray-cast source sees what ManiSkill's own camera renders (lavapipe here, a GPU elsewhere)."""
    clouds = {}
    for source in ("raycast", "camera"):
        env = gym.make("UniDexGraspLift-006_mustard_bottle-v1", obs_mode="visuotactile", pcd_source=source,
                       render_backend="cpu")
        env.reset(seed=0)
        clouds[source] = env.unwrapped.camera_points()[0]
        env.close()
    a, b = clouds["raycast"], clouds["camera"]
    assert abs(len(a) - len(b)) < 0.1 * len(b)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b).query(a)
    assert np.mean(d < 0.005) > 0.9


def test_reward_terms_and_normalized_reward():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=0)
    u = env.unwrapped
    hold = u.agent.current_target()
    _, r, *_ = env.step(hold)  # ManiSkill's default reward mode is the normalized dense reward
    terms = u.reward_terms()
    assert set(terms) >= {"r_obj", "r_hand", "r_wrist", "r_contact", "p_col", "p_reg"}
    n = u.compute_normalized_dense_reward(None, None, None)
    assert (n <= 1.0).all() and torch.isfinite(n).all()
    assert torch.allclose(n, r)
    assert torch.allclose(u.compute_dense_reward(None, None, None), n * u.reward_config.max_reward)
    env.close()


def test_object_tracking_counts_orientation():
    from unidex_bench.tasks.reward import RewardConfig, tracking_reward

    cfg = RewardConfig()
    n = 2
    args = dict(obj_pos=torch.zeros(n, 3), obj_goal=torch.zeros(n, 3), tips=torch.zeros(n, 4, 3),
                tips_goal=torch.zeros(n, 4, 3), wrist_pos=torch.zeros(n, 3), wrist_goal=torch.zeros(n, 3),
                wrist_rot_err=torch.zeros(n), contact_bits=torch.zeros(n, 4), tip_forces=torch.zeros(n, 4),
                body_force=torch.zeros(n), qvel=torch.zeros(n, 23))
    r = tracking_reward(cfg, obj_rot_err=torch.tensor([0.0, 0.5]), **args)["r_obj"]
    assert torch.allclose(r, torch.exp(torch.tensor([0.0, -0.5 * cfg.k_obj_rot])))
    # in the task: the goal's orientation is the reference's object orientation at the current step
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=3)
    u = env.unwrapped
    g = u.goals()
    yaw = u.obj.pose.q[0]
    assert torch.allclose(g["obj_rot"][0], quaternion_to_matrix(yaw[None])[0], atol=1e-4)  # at rest on its placement
    env.close()


def test_goals_rise_to_the_least_lift_where_a_reference_lifts_less():
    from unidex_bench.tasks.reward import RewardConfig

    # the bleach's reference 4 in synthesized-v3 lifts the bottle 0.203 m, 3 mm above the success line;
    # seed 701005 draws it
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", obs_mode="state", reference="synthesized-v3")
    env.reset(seed=701005)
    u = env.unwrapped
    assert int(u.ref_index[0]) == 4
    lift = u.ref_object_pos[0, :, 2] - u.ref_object_pos[0, 0, 2]
    assert float(lift[-1]) == pytest.approx(0.203, abs=2e-3)
    least = u.reward_config.min_goal_lift
    raised = lift + u.goal_lift_raise[0]
    assert float(raised[-1]) == pytest.approx(least, abs=1e-5)  # the profile, scaled to the least lift
    assert torch.allclose(raised / least, lift / float(lift[-1]), atol=1e-5)
    g0 = u.goals()  # at the start, before the reference lifts, the goals are the reference's own
    assert torch.allclose(g0["wrist"], u.reference_targets()[:, :3])
    u.elapsed_steps[:] = u.ref_actions.shape[1] - 1  # the held last frame: all three goals rise alike
    g = u.goals()
    up = float(u.goal_lift_raise[0, -1])
    assert up == pytest.approx(least - float(lift[-1]), abs=1e-5)
    assert float(g["obj"][0, 2] - u.ref_object_pos[0, -1, 2]) == pytest.approx(up, abs=1e-6)
    assert float(g["wrist"][0, 2] - u.reference_targets()[0, 2]) == pytest.approx(up, abs=1e-6)
    t = u.reference_targets()
    R = rotation_6d_to_matrix(t[:, 3:9])
    tips_as_mapped = t[:, 9:].reshape(-1, 4, 3) @ R.transpose(-1, -2) + t[:, None, :3]
    assert torch.allclose(g["tips"] - tips_as_mapped, torch.tensor([0.0, 0.0, up]).expand(1, 4, 3), atol=1e-6)
    env.close()
    # references that lift enough, and the setting off, leave the goals as mapped
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", obs_mode="state", reference="synthesized-v3",
                   reward_config=RewardConfig(min_goal_lift=None))
    env.reset(seed=701005)
    assert not env.unwrapped.goal_lift_raise.any()
    env.close()
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", obs_mode="state", reference="synthesized-v3")
    for seed in range(701000, 701005):
        env.reset(seed=seed)
        assert int(env.unwrapped.ref_index[0]) != 4
        assert not env.unwrapped.goal_lift_raise.any()  # the other four lift 0.236-0.317 m
    env.close()


def test_reference_weights_draw_references_in_proportion_and_bad_weights_say_why():
    kw = dict(obs_mode="state", reference="synthesized-v3")
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", **kw, reference_weights={"021_bleach_cleanser": [0, 0, 1, 0, 3]})
    drawn = []
    for seed in range(40):
        env.reset(seed=seed)
        drawn.append(int(env.unwrapped.ref_index[0]))
    env.close()
    assert set(drawn) == {2, 4} and 20 <= drawn.count(4) <= 38  # 3 of 4 expected
    for bad, match in [({"021_bleach_cleanser": [1, 1]}, "must be 5 non-negative weights"),
                       ({"021_bleach_cleanser": [0] * 5}, "not all zero"),
                       ({"025_mug": [1] * 5}, "does not hold")]:
        with pytest.raises(ValueError, match=match):
            gym.make("UniDexGraspLift-021_bleach_cleanser-v1", **kw, reference_weights=bad)


def test_residual_starts_are_random_in_half_the_training_episodes_and_zero_in_evaluations():
    kw = dict(obs_mode="state", control_mode="pd_wrist_fingertip_residual", reference="synthesized-v3")
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", **kw, residual_start_sd=(0.02, 5.0, 0.005))
    accumulated = slice(*state_slice("pd_wrist_fingertip_residual", "agent/controller/residual_accumulated"))
    starts = []
    for seed in range(24):
        obs, _ = env.reset(seed=seed)
        acc = env.unwrapped.agent.controller.residual.accumulated[0].clone()
        assert torch.allclose(obs[0, accumulated], acc)  # the policy sees it
        starts.append(acc)
    obs, _ = env.reset(seed=5)
    assert torch.equal(env.unwrapped.agent.controller.residual.accumulated[0], starts[5])  # seeded
    env.close()
    s = torch.stack(starts)
    moved = s.abs().sum(-1) > 0
    assert 6 <= int(moved.sum()) <= 18  # about half
    bound = ResidualConfig().bound()
    assert (s.abs() <= bound + 1e-6).all()
    assert 0.005 < float(s[moved, :3].std()) < 0.04 and float(s[moved, 6:].std()) < 0.012
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", **kw)
    for seed in range(3):
        env.reset(seed=seed)
        assert not env.unwrapped.agent.controller.residual.accumulated.any()
    env.close()
    with pytest.raises(ValueError, match="three non-negative"):
        gym.make("UniDexGraspLift-021_bleach_cleanser-v1", **kw, residual_start_sd=(0.02, 5.0))


def test_domain_randomization_is_off_by_default_and_varies_when_on():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    env.reset(seed=0)
    assert env.unwrapped.obj_mass.item() == pytest.approx(0.349)
    assert env.unwrapped.obj._bodies[0].mass == pytest.approx(0.349, rel=1e-4)
    env.close()
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", domain_randomization=True)
    masses = set()
    for seed in range(3):
        env.reset(seed=seed)
        u = env.unwrapped
        masses.add(round(u.obj_mass.item(), 6))
        assert 0.8 * 0.349 <= u.obj_mass.item() <= 1.2 * 0.349
        assert u.obj._bodies[0].mass == pytest.approx(u.obj_mass.item(), rel=1e-4)
    assert len(masses) == 3
    env.close()


def test_scripted_top_grasp_lifts_and_holds_the_soup_can():
    """The physics holds a real grasp: the scripted top grasp lifts the can 0.2+ m and holds it 3 s."""
    from unidex_bench.references.scripted_grasp import run_top_grasp

    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state")
    info = run_top_grasp(env, seed=0)
    assert info["success"].item() and info["lift_height"].item() > 0.25
    assert info["num_contacts"].item() >= 2  # the thumb and at least one finger press the can
    env.close()


def test_domain_randomization_reconfigures_single_scene_envs_only():
    """Batched envs restart by partial resets, which ManiSkill cannot combine with reconfiguring: their
    draws are made per sub-scene when the scene is built."""
    from unidex_bench.tasks.grasp_lift import default_reconfiguration_freq

    assert default_reconfiguration_freq(True, 1) == 1
    assert default_reconfiguration_freq(True, 8192) == 0
    assert default_reconfiguration_freq(None, 1) == 0
    env = gym.make("UniDexGraspLift-v1", object_ids=["005_tomato_soup_can"], domain_randomization=True)
    assert env.unwrapped.reconfiguration_freq == 1
    env.close()
