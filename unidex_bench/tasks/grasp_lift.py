"""UniDex grasp-and-lift tasks (paper Sec. "Experimental Setup").

``UniDexGraspLift-<object_id>-v1`` for every object and ``UniDexGraspLift-v1`` (``object_ids=[...]``,
one object per sub-scene, for multi-task RL and for evaluating one generalist across objects).
The object's position is perturbed uniformly by +-15 cm in x and y and its yaw by +-15 deg from the
seed; success is the object lifted >= 0.20 m above its initial height and held there for >= 3 s
(60 control steps at 20 Hz), as in "Robot Demonstrations from Specialist Rollouts".

Observation modes, besides ManiSkill's own:
- ``visuotactile`` (eq. observation): dict(pcd (N, 512, 6), proprio (N, 42), contact (N, 4)).
- ``state`` / ``state_dict``: the specialists' privileged observation ("Privileged observation").
- ``state_baseline`` / ``state_baseline_contact``: proprio, one-hot object identity, ground-truth object
  pose (and the contact bits), the inputs of the state-based ACT, DP and BC-Transformer baselines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
import torch

from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from unidex_bench.agents.residual_controller import RESIDUAL_DIM
from unidex_bench.objects.loader import build_object
from unidex_bench.objects.specs import OBJECTS, get_spec
from unidex_bench.references.align import align_to_placement, augment
from unidex_bench.references.sets import resolve_reference_set
from unidex_bench.tasks.observations.pointcloud import (
    NUM_CAMERA_POINTS, DepthCameraSpec, RaycastCamera, WorkspaceCrop, farthest_point_sample, labeled_point_cloud,
)
from unidex_bench.tasks.reward import RewardConfig, tracking_reward
from unidex_bench.tasks.robot_table_scene import SIM_FREQ, TASK_VERSION, RobotTableEnv
from unidex_bench.utils.rotations import (
    matrix_to_quaternion, quaternion_angle, quaternion_to_matrix, rotation_6d_to_matrix,
)

OBJECT_IDS = list(OBJECTS)  # the one-hot identity order
NOMINAL_OBJECT_XY = (-0.08, 0.0)  # in front of the hand's rest position, 0.54 m from the robot base
PLACEMENT_XY = 0.15  # m, +- uniform
PLACEMENT_YAW = math.radians(15.0)  # +- uniform
LIFT_SUCCESS = 0.20  # m
HOLD_STEPS = 60  # 3 s at 20 Hz
EPISODE_STEPS = 200  # 10 s: approach, grasp, lift and hold
# A tabletop L515-like depth camera: front-left of the workspace, looking down at it.
CAMERA_EYE, CAMERA_TARGET = (0.30, -0.40, 0.50), (-0.10, 0.0, 0.05)
CUSTOM_OBS_MODES = ("visuotactile", "state_baseline", "state_baseline_contact")


def placement_from_seed(seed: int) -> tuple[float, float, float]:
    """The object placement (dx, dy in m from the nominal position, yaw in rad) that a reset with ``seed``
    draws: the same draws, in the same order, from the same generator as ``_initialize_episode``
    (ManiSkill seeds each episode's generator with ``RandomState(seed)``). The hardware trial protocol
    places objects by it, so the twin, the simulator and the robot share placements."""
    rng = np.random.RandomState(seed)
    xy = rng.uniform(-PLACEMENT_XY, PLACEMENT_XY, size=(2,))
    yaw = rng.uniform(-PLACEMENT_YAW, PLACEMENT_YAW, size=(1,))
    return float(xy[0]), float(xy[1]), float(yaw[0])


def state_layout(control_mode: str) -> list[list]:
    """[key, size] of the flat ``state`` observation, in order (ManiSkill flattens the state dict: the
    agent's joints, its controller's state and proprioception, then the task's extras). What a specialist
    checkpoint records and checks; a test keeps it equal to the task's actual observation."""
    controller = [["agent/controller/ik_qpos", 23]]
    if control_mode == "pd_wrist_fingertip_residual":
        controller += [["agent/controller/residual_smoothed", 18], ["agent/controller/residual_accumulated", 18]]
    elif control_mode != "pd_wrist_fingertip_target":
        raise ValueError(f"no state layout for control mode {control_mode!r}; the specialists' modes are "
                         "'pd_wrist_fingertip_residual' and 'pd_wrist_fingertip_target'")
    extra = [("joint_torque", 23), ("joint_vel", 23), ("obj_linear_vel", 3), ("obj_angular_vel", 3), ("tip_vel", 12),
             ("proprio", 42), ("contact", 4), ("contact_force", 4), ("reference", 24), ("obj_mass", 1),
             ("obj_friction", 1), ("obj_scale", 1), ("obj_pose", 7)]
    return ([["agent/qpos", 23], ["agent/qvel", 23]] + controller + [["agent/proprio", 42]]
            + [[f"extra/{k}", n] for k, n in extra])


def state_slice(control_mode: str, key: str) -> tuple[int, int]:
    """(start, stop) of one entry of the flat ``state`` observation, e.g. "extra/contact"."""
    start = 0
    for name, n in state_layout(control_mode):
        if name == key:
            return start, start + n
        start += n
    raise KeyError(f"{key!r} is not in the 'state' observation under {control_mode!r}")


def check_residual_start_sd(sd) -> None:
    """None, or three non-negative standard deviations of a training episode's starting residual."""
    if sd is not None and (len(sd) != 3 or min(sd) < 0):
        raise ValueError("residual_start_sd takes three non-negative standard deviations (wrist position in m, "
                         f"wrist rotation in degrees, fingertips in m), got {sd!r}")


def task_info(obs_mode: str, control_mode: str, task_version: int = TASK_VERSION) -> dict:
    """The task configuration an evaluation ran (what its run file and records identity record)."""
    from dataclasses import asdict

    from unidex_bench.agents.residual_controller import ResidualConfig

    from unidex_bench.agents.target_shaping import SHAPING_FRACTION, shaping_limits

    info = dict(env_id="UniDexGraspLift-v1", version=int(task_version), obs_mode=obs_mode, control_mode=control_mode,
                episode_steps=EPISODE_STEPS, lift_success_m=LIFT_SUCCESS, hold_steps=HOLD_STEPS,
                placement_xy_m=PLACEMENT_XY, placement_yaw_rad=PLACEMENT_YAW, pcd_source="raycast",
                reward_mode="none", residual=asdict(ResidualConfig()), reward=asdict(RewardConfig()))
    if task_version >= 4:
        # the limits the joint targets were shaped to (arm joints 1-7, then the hand's 16), per substep
        info["target_shaping"] = dict(fraction_of_robot_limits=SHAPING_FRACTION, rate_hz=SIM_FREQ,
                                      velocity_feedforward="arm", limits=shaping_limits().to_dict())
    return info


def can_still_succeed(hold_steps, steps_done):
    """Whether an episode that has not succeeded yet still can: success needs HOLD_STEPS consecutive
    lifted steps, and each of the episode's remaining steps adds at most one to the count. Ints, or
    arrays of them (one per episode)."""
    return hold_steps + (EPISODE_STEPS - steps_done) >= HOLD_STEPS


def default_reconfiguration_freq(domain_randomization, num_envs: int) -> int:
    """1 (a fresh scene, and fresh draws, every episode) for a randomized single-scene env; else 0."""
    return 1 if domain_randomization and num_envs == 1 else 0


@dataclass
class DomainRandomization:
    """Multiplicative ranges sampled per sub-scene at each reconfiguration (off unless passed).

    Where they are drawn: a single-scene env (the CPU backend, one per worker process) rebuilds its scene
    every episode, so each episode draws its own object scale, mass and friction. A batched env (GPU
    sub-scenes) draws them once per sub-scene when the scene is built and never reconfigures: its
    episodes restart by partial resets, which ManiSkill cannot combine with reconfiguration."""

    mass: tuple[float, float] = (0.8, 1.2)
    friction: tuple[float, float] = (0.7, 1.3)
    scale: tuple[float, float] = (0.9, 1.1)


class UniDexGraspLiftEnv(RobotTableEnv):
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "sensor_data", "pointcloud", "rgb", "depth", "rgbd",
                           *CUSTOM_OBS_MODES)

    def __init__(self, *args, object_ids=None, obs_mode=None, pcd_source: str = "raycast",
                 domain_randomization: DomainRandomization | bool | None = None, use_real_ycb: bool = False,
                 reward_config: RewardConfig | None = None, depth_camera: DepthCameraSpec = DepthCameraSpec(),
                 workspace: WorkspaceCrop = WorkspaceCrop(), reference=None, reference_seed: int = 0,
                 augment_references: bool = False, reference_weights: dict[str, list[float]] | None = None,
                 residual_start_sd: tuple[float, float, float] | None = None, **kwargs):
        if object_ids is None:
            raise ValueError(f"UniDexGraspLift-v1 needs object_ids=[...]; valid ids are {OBJECT_IDS}")
        if isinstance(object_ids, str):
            object_ids = [object_ids]
        self.object_specs = [get_spec(o) for o in object_ids]
        if pcd_source not in ("raycast", "camera"):
            raise ValueError(f"pcd_source must be 'raycast' or 'camera', got {pcd_source!r}")
        if obs_mode is not None and obs_mode not in self.SUPPORTED_OBS_MODES:
            raise ValueError(f"unsupported obs_mode {obs_mode!r}; choose one of {self.SUPPORTED_OBS_MODES}")
        self.pcd_source = pcd_source
        self.custom_obs_mode = obs_mode if obs_mode in CUSTOM_OBS_MODES else None
        if domain_randomization is True:
            domain_randomization = DomainRandomization()
        self.domain_randomization = domain_randomization or None
        self.use_real_ycb = use_real_ycb
        self.reward_config = reward_config or RewardConfig()
        self.depth_camera, self.workspace = depth_camera, workspace
        self.reference_set, self._reference_seed = resolve_reference_set(reference), reference_seed
        self._reference_pools = {o: self.reference_set.pool(o, reference_seed) for o in object_ids}
        self.augment_references = augment_references  # training: jitter each episode's reference (align.augment)
        self.reference_weights = self._check_reference_weights(reference_weights or {})
        check_residual_start_sd(residual_start_sd)
        self.residual_start_sd = residual_start_sd
        # ManiSkill parses only its own modes: run it in the mode that renders what ours needs.
        base_mode = obs_mode
        if self.custom_obs_mode is not None:
            base_mode = "pointcloud" if (obs_mode == "visuotactile" and pcd_source == "camera") else "state_dict"
        kwargs.setdefault("reconfiguration_freq", default_reconfiguration_freq(self.domain_randomization,
                                                                             kwargs.get("num_envs", 1)))
        super().__init__(*args, obs_mode=base_mode, **kwargs)

    def reset(self, seed=None, options=None):
        """``options={"object_id": ...}`` switches a single-env task to another object (rebuilding the
        scene), so one pool of CPU worker processes can evaluate every object."""
        if options and "object_id" in options:
            spec = get_spec(options["object_id"])
            if spec.object_id not in self._reference_pools:
                self._reference_pools[spec.object_id] = self.reference_set.pool(spec.object_id, self._reference_seed)
            options = {k: v for k, v in options.items() if k != "object_id"}
            if [spec] != self.object_specs:
                self.object_specs = [spec]
                options["reconfigure"] = True
        return super().reset(seed=seed, options=options)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(CAMERA_EYE, CAMERA_TARGET)
        cam = self.depth_camera
        return [CameraConfig("depth_camera", pose, cam.width, cam.height, cam.fovy, cam.near, cam.far)]

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        n = self.num_envs
        rng = np.random.default_rng(self._batched_episode_rng[0].randint(2**31) if self._batched_episode_rng else 0)
        scales, mass_scales, friction_scales, actors = [], [], [], []
        for i in range(n):
            spec = self.object_specs[i % len(self.object_specs)]
            dr = self.domain_randomization
            s, m, f = (1.0, 1.0, 1.0) if dr is None else (rng.uniform(*dr.scale), rng.uniform(*dr.mass), rng.uniform(*dr.friction))
            actors.append(build_object(self.scene, spec, name=f"object-{i}", scene_idxs=[i], scale=s, mass_scale=m,
                                       friction_scale=f, use_real_ycb=self.use_real_ycb,
                                       color_index=OBJECT_IDS.index(spec.object_id)))
            scales.append(s), mass_scales.append(m), friction_scales.append(f)
        self.obj = Actor.merge(actors, name="object")
        specs = [self.object_specs[i % len(self.object_specs)] for i in range(n)]
        with torch.device(self.device):
            self.obj_scale = torch.tensor(scales, dtype=torch.float32)
            self.obj_mass = torch.tensor([s.mass * m for s, m in zip(specs, mass_scales)], dtype=torch.float32)
            self.obj_friction = torch.tensor([s.friction * f for s, f in zip(specs, friction_scales)], dtype=torch.float32)
            self.obj_rest_z = torch.tensor([0.0 for _ in specs])  # proxies rest on their bottom at z = 0
            ids = torch.tensor([OBJECT_IDS.index(s.object_id) for s in specs])
            self.obj_onehot = torch.nn.functional.one_hot(ids, len(OBJECT_IDS)).float()
            self.obj_height = torch.tensor([s.size[2] for s in specs], dtype=torch.float32) * self.obj_scale
        self.agent.contact_sensor.watch([self.obj, self.table_scene.table, self.table_scene.ground])
        self._nominal_xy = torch.tensor(NOMINAL_OBJECT_XY, device=self.device)
        self._raycasters = None

    def _check_reference_weights(self, weights: dict[str, list[float]]) -> dict[str, np.ndarray]:
        out = {}
        for object_id, w in weights.items():
            if object_id not in self._reference_pools:
                raise ValueError(f"reference_weights names {object_id!r}, which this task does not hold "
                                 f"(its objects: {sorted(self._reference_pools)})")
            w = np.asarray(w, dtype=np.float64)
            n = len(self._reference_pools[object_id])
            if w.shape != (n,) or (w < 0).any() or not w.sum() > 0:
                raise ValueError(f"reference_weights[{object_id!r}] must be {n} non-negative weights (one per "
                                 f"reference of its set), not all zero; got {w.tolist()}")
            out[object_id] = np.cumsum(w) / w.sum()
        return out

    def _after_reconfigure(self, options):
        super()._after_reconfigure(options)
        self._raycasters = None  # the bodies changed: rebuild lazily

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        xy = rng.uniform(-PLACEMENT_XY, PLACEMENT_XY, size=(2,))
        yaw = rng.uniform(-PLACEMENT_YAW, PLACEMENT_YAW, size=(1,))
        with torch.device(self.device):
            xy = torch.as_tensor(np.asarray(xy), dtype=torch.float32).reshape(b, 2)
            yaw = torch.as_tensor(np.asarray(yaw), dtype=torch.float32).reshape(b)
            # The verification rollouts of demonstration collection: the same episode, perturbed a little
            # (dx, dy in m, dyaw in rad; one triple, or one per reset sub-scene).
            if options.get("placement_perturbation") is not None:
                d = torch.as_tensor(np.asarray(options["placement_perturbation"], dtype=np.float32)).reshape(-1, 3)
                xy, yaw = xy + d[:, :2], yaw + d[:, 2]
            p = torch.zeros(b, 3)
            p[:, 0] = NOMINAL_OBJECT_XY[0] + xy[:, 0]
            p[:, 1] = NOMINAL_OBJECT_XY[1] + xy[:, 1]
            p[:, 2] = self.obj_rest_z[env_idx] + 1e-3
            q = torch.stack([torch.cos(yaw / 2), torch.zeros(b), torch.zeros(b), torch.sin(yaw / 2)], -1)
            self.obj.set_pose(Pose.create_from_pq(p, q))
            self.obj.set_linear_velocity(torch.zeros(b, 3))
            self.obj.set_angular_velocity(torch.zeros(b, 3))
            if not hasattr(self, "init_obj_pos") or self.init_obj_pos.shape[0] != self.num_envs:
                self.init_obj_pos = torch.zeros(self.num_envs, 3)
                self.hold_steps = torch.zeros(self.num_envs, dtype=torch.int32)
                self.tip_forces = torch.zeros(self.num_envs, 4)
                self.body_force = torch.zeros(self.num_envs)
                self.tip_vel = torch.zeros(self.num_envs, 12)
            self.init_obj_pos[env_idx] = p
            self._choose_references(env_idx, p, yaw)
            if self.residual_start_sd is not None:
                self._start_residual(env_idx, rng)
            self.hold_steps[env_idx] = 0
            self.tip_forces[env_idx] = 0.0
            self.body_force[env_idx] = 0.0
            self.tip_vel[env_idx] = 0.0  # the robot starts at rest

    def _start_residual(self, env_idx: torch.Tensor, rng) -> None:
        """Training only: half the episodes start with a random accumulated residual (Gaussian, per group
        ``residual_start_sd``, within the bounds), the other half at zero as evaluations do. Action noise
        explores offsets poorly: the integrator turns it into a random walk of ~5 mm over 100 steps at the
        specialists' std 0.05, and a larger std breaks the grasps it explores around (on the bleach,
        reference replay with std 0.2 on the wrist's translation alone fell from 37 to 18 of 50 training
        seeds). Starting episodes at offsets lets the critic learn what an offset is worth."""
        residual = getattr(self.agent.controller, "residual", None)
        if residual is None:
            return
        b = len(env_idx)
        coin = np.asarray(rng.uniform(0.0, 1.0, size=(1,))).reshape(b)
        z = torch.as_tensor(np.asarray(rng.normal(0.0, 1.0, size=(RESIDUAL_DIM,))), dtype=torch.float32).reshape(b, -1)
        pos, rot_deg, tip = self.residual_start_sd
        sd = torch.tensor([pos] * 3 + [math.radians(rot_deg)] * 3 + [tip] * 12)
        start = z * sd * torch.as_tensor(coin < 0.5)[:, None]
        residual.start_next_reset_at(env_idx, start)  # within the bounds

    # ------------------------------------------------------------------ per step
    def _after_control_step(self):
        # Contacts once per control step: the bits, the info, the reward and the observations share them.
        self.tip_forces, self.body_force = self.agent.contact_sensor.measure()
        # Fingertip velocities are measured here and kept as task state: the simulator refreshes link
        # velocities only when it steps, so reading them after a restored state would not reproduce the
        # observation.
        self.tip_vel = self.agent.tip_linear_velocities()
        lifted = self.object_pose()[:, 2] - self.init_obj_pos[:, 2] >= LIFT_SUCCESS
        self.hold_steps = torch.where(lifted, self.hold_steps + 1, torch.zeros_like(self.hold_steps))

    def object_pose(self) -> torch.Tensor:
        """(N, 7) the object's world pose, a fresh tensor. On the CPU backend read from its one PhysX body
        directly (the float32 numbers of ManiSkill's ``obj.pose.raw_pose``, without its Pose objects)."""
        if self.gpu_sim_enabled:
            return self.obj.pose.raw_pose.clone()
        pose = self.obj._objs[0].pose
        return torch.from_numpy(np.concatenate([pose.p, pose.q]))[None]

    @property
    def contact_bits(self) -> torch.Tensor:
        return self.tip_forces > self.agent.contact_sensor.threshold

    def evaluate(self):
        pos = self.object_pose()[:, :3]
        lift = pos[:, 2] - self.init_obj_pos[:, 2]
        off_table = pos[:, 2] < -0.05
        left_workspace = (pos[:, :2] - self._nominal_xy).abs().max(-1).values > 0.45
        return dict(
            success=self.hold_steps >= HOLD_STEPS,
            lifted=lift >= LIFT_SUCCESS,
            lift_height=lift,
            hold_steps=self.hold_steps.clone(),
            num_contacts=self.contact_bits.sum(-1),
            fail=off_table | left_workspace,
            reference_index=self.ref_index.clone(),  # which reference of the set the episode follows
        )

    # ------------------------------------------------------------------ goals and reward
    # ------------------------------------------------------------------ references
    def _choose_references(self, env_idx: torch.Tensor, obj_pos: torch.Tensor, yaw: torch.Tensor) -> None:
        """Per reset sub-scene: a reference of its object, drawn from the seed, moved to the placement."""
        n, specs = self.num_envs, [self.object_specs[i % len(self.object_specs)] for i in range(self.num_envs)]
        horizon = max(len(r) for s in specs for r in self._reference_pools[s.object_id])
        if not hasattr(self, "ref_actions") or self.ref_actions.shape[:2] != (n, horizon):
            self.ref_actions = torch.zeros(n, horizon, 21, device=self.device)
            self.ref_object_pos = torch.zeros(n, horizon, 3, device=self.device)
            self.ref_object_quat = torch.zeros(n, horizon, 4, device=self.device)
            self.ref_index = torch.zeros(n, dtype=torch.long, device=self.device)
            self.goal_lift_raise = torch.zeros(n, horizon, device=self.device)
        picks = self._batched_episode_rng[env_idx].randint(0, 2**31, size=())
        for j, i in enumerate(env_idx.tolist()):
            pool = self._reference_pools[specs[i].object_id]
            pick = int(np.asarray(picks).reshape(-1)[j])
            cdf = self.reference_weights.get(specs[i].object_id)
            # training's reference weights (a curriculum); uniform otherwise, as evaluations draw
            k = pick % len(pool) if cdf is None else min(int(np.searchsorted(cdf, pick / 2**31, side="right")), len(pool) - 1)
            ref = align_to_placement(pool[k], obj_pos[j].cpu().numpy(), float(yaw[j]))
            if self.augment_references:  # after alignment: the reference is then off the object a little
                ref = augment(ref, np.random.default_rng(pick))
            actions = ref.robot_actions().to(self.device)
            pad = horizon - len(actions)  # shorter references hold their last frame
            self.ref_actions[i] = torch.cat([actions, actions[-1:].expand(pad, -1)])
            pos = torch.as_tensor(ref.object_pose[:, :3], dtype=torch.float32, device=self.device)
            self.ref_object_pos[i] = torch.cat([pos, pos[-1:].expand(pad, -1)])
            quat = torch.as_tensor(ref.object_pose[:, 3:], dtype=torch.float32, device=self.device)
            self.ref_object_quat[i] = torch.cat([quat, quat[-1:].expand(pad, -1)])
            self.ref_index[i] = k
            self.goal_lift_raise[i] = self._goal_lift_raise(self.ref_object_pos[i, :, 2])
        self._update_goal_table(env_idx)
        if hasattr(self.agent.controller, "attach_reference"):
            self.agent.controller.attach_reference(self.reference_targets)

    def _goal_lift_raise(self, ref_object_z: torch.Tensor) -> torch.Tensor:
        """(horizon,) how far the reward's goals rise above one reference's, per step: a reference that lifts
        the object less than ``RewardConfig.min_goal_lift`` has its lift profile scaled up to that lift."""
        lift = ref_object_z - ref_object_z[0]
        least, final = self.reward_config.min_goal_lift, float(lift[-1])
        if least is None or final >= least or final <= 0.01:  # lifts enough, or lifts nothing to scale
            return torch.zeros_like(lift)
        return lift.clamp(min=0.0) * (least / final - 1.0)

    def _ref_step(self) -> torch.Tensor:
        return self.elapsed_steps.clamp(max=self.ref_actions.shape[1] - 1).long()

    def reference_targets(self) -> torch.Tensor:
        """(N, 21) the mapped reference's robot targets at the current control step."""
        return self.ref_actions[torch.arange(self.num_envs, device=self.device), self._ref_step()]

    def _update_goal_table(self, env_idx: torch.Tensor) -> None:
        """Every step's tracking goals (N, horizon, ...) of the reset sub-scenes' references, computed once
        per reset: the reward reads one row a step instead of converting rotations each step. Only the
        reset rows are computed (a batched GPU scene resets a few sub-scenes at a time)."""
        target = self.ref_actions[env_idx]
        b, horizon = target.shape[:2]
        R = rotation_6d_to_matrix(target[..., 3:9])
        up = torch.zeros(b, horizon, 3, device=self.device)
        up[..., 2] = self.goal_lift_raise[env_idx]
        wrist = target[..., :3] + up
        tips = target[..., 9:].reshape(b, horizon, 4, 3) @ R.transpose(-1, -2) + wrist[..., None, :]
        rows = dict(obj=self.ref_object_pos[env_idx] + up, obj_quat=self.ref_object_quat[env_idx], wrist=wrist,
                    wrist_rot=R, wrist_quat=matrix_to_quaternion(R), tips=tips)
        table = getattr(self, "_goal_table", None)
        if table is None or table["obj"].shape[:2] != (self.num_envs, horizon):
            self._goal_table = table = {k: torch.zeros((self.num_envs, *v.shape[1:]), device=self.device)
                                        for k, v in rows.items()}
        for k, v in rows.items():
            table[k][env_idx] = v

    def goals(self) -> dict[str, torch.Tensor]:
        """The reward's tracking goals: the reference's object pose, wrist pose and fingertips now,
        raised where the reference lifts less than ``RewardConfig.min_goal_lift`` (the hand carries the
        object, so all three rise alike)."""
        g = self._goals_now()
        return dict(obj=g["obj"], obj_rot=quaternion_to_matrix(g["obj_quat"]), wrist=g["wrist"], wrist_rot=g["wrist_rot"],
                    tips=g["tips"])

    def _goals_now(self) -> dict[str, torch.Tensor]:
        rows, step = torch.arange(self.num_envs, device=self.device), self._ref_step()
        return {k: v[rows, step] for k, v in self._goal_table.items()}

    def compute_dense_reward(self, obs, action, info):
        return self.reward_terms()["reward"]

    def reward_terms(self) -> dict[str, torch.Tensor]:
        g = self._goals_now()
        wrist = self.agent.wrist_pose
        obj = self.object_pose()
        return tracking_reward(
            self.reward_config, obj[:, :3], g["obj"], quaternion_angle(obj[:, 3:], g["obj_quat"]), self.agent.tip_positions,
            g["tips"], wrist[:, :3], g["wrist"], quaternion_angle(wrist[:, 3:], g["wrist_quat"]), self.contact_bits,
            self.tip_forces, self.body_force, self.agent.robot.get_qvel(),
        )

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / self.reward_config.max_reward

    # ------------------------------------------------------------------ observations
    def _get_obs_state_dict(self, info: dict):
        """ManiSkill's (agent, extra) state dict, with the agent's joint velocities and proprioception
        read once for both parts (the same values; each was assembled twice per step)."""
        agent = self._get_obs_agent()
        return dict(agent=agent, extra=self._get_obs_extra(info, agent_obs=agent))

    def _flatten_raw_obs(self, obs):
        """The ``state`` vector: ManiSkill's flatten_state_dict (leaves in order, 1-D ones as columns, its
        float64 groups cast to float32) as one concatenation instead of one per nested dict."""
        if self._obs_mode == "state":
            leaves = list(_leaves(obs))
            if all(torch.is_tensor(v) and v.ndim in (1, 2) for v in leaves):
                return torch.hstack([v[:, None] if v.ndim == 1 else v for v in leaves]).to(torch.float32)
        return super()._flatten_raw_obs(obs)

    def _get_obs_extra(self, info: dict, agent_obs: dict | None = None):
        """The privileged observation o_spec = (s_priv, p, b, F, tau_hat, e) of "Privileged observation"."""
        agent = self.agent
        obj = self.obj
        if agent_obs is None:
            agent_obs = dict(qvel=agent.robot.get_qvel(), proprio=agent.proprioception_vector())
        # the reference's object position now (goals()["obj"], without the rotations the reward also needs)
        ref_obj = self.ref_object_pos[torch.arange(self.num_envs, device=self.device), self._ref_step()]
        return dict(
            joint_torque=agent.robot.get_qf(),
            joint_vel=agent_obs["qvel"].clone(),
            obj_linear_vel=obj.linear_velocity,
            obj_angular_vel=obj.angular_velocity,
            tip_vel=self.tip_vel.clone(),
            proprio=agent_obs["proprio"].clone(),
            contact=self.contact_bits.float(),
            contact_force=self.tip_forces.clone(),
            reference=torch.cat([self.reference_targets(), ref_obj], -1),
            # fresh tensors: observations must not share memory from one call to the next
            obj_mass=self.obj_mass[:, None].clone(),
            obj_friction=self.obj_friction[:, None].clone(),
            obj_scale=self.obj_scale[:, None].clone(),
            obj_pose=self.object_pose(),
        )

    def demonstration_obs(self) -> dict[str, torch.Tensor]:
        """What a demonstration stores per step: the union of the ``visuotactile`` observation (pcd,
        proprio, contact) and the state baselines' (proprio, object_id, object_pose, contact)."""
        contact = self.contact_bits.float()
        return dict(pcd=self.point_cloud(contact), proprio=self.agent.proprioception_vector(), contact=contact,
                    object_id=self.obj_onehot.clone(), object_pose=self.object_pose())

    # ------------------------------------------------------------------ states
    TASK_STATE = ("tip_forces", "body_force", "hold_steps", "init_obj_pos", "tip_vel")

    def get_state_dict(self):
        """ManiSkill's state (actors, articulations, controller) plus what the task keeps between steps:
        the contact measurement, the hold counter, the initial object position and the step count, so
        that ``set_state_dict`` restores observations (up to the last float32 bit of link poses that PhysX
        recomputes from the joints; the episode's reference comes from its reset seed)."""
        state = super().get_state_dict()
        # every leaf (N, d), as ManiSkill's state leaves are (its trajectory tools index them so)
        state["task"] = {k: getattr(self, k).clone().float().reshape(self.num_envs, -1) for k in self.TASK_STATE}
        state["task"]["elapsed_steps"] = self.elapsed_steps.clone().float().reshape(self.num_envs, 1)
        return state

    def set_state_dict(self, state: dict, env_idx=None):
        state = dict(state)
        task, controller = state.pop("task", None), state.pop("controller", None)
        super().set_state_dict(state, env_idx)
        if controller is not None:
            self.agent.set_controller_state(controller)
        if task is not None:
            as_t = lambda v: torch.as_tensor(np.asarray(v) if not torch.is_tensor(v) else v, device=self.device)
            for k in self.TASK_STATE:
                old = getattr(self, k)
                setattr(self, k, as_t(task[k]).to(old.dtype).reshape(old.shape))
            self._elapsed_steps[:] = as_t(task["elapsed_steps"]).to(self._elapsed_steps.dtype).reshape(-1)

    def set_state(self, state, env_idx=None):
        """The flat state vector of ``get_state()`` restored in full: ManiSkill's ``set_state`` reads only
        actors and articulations from it, so the controller's IK and residual state and the task's state
        (reference progress, hold counter, contacts) would be lost. The vector is split following the
        layout of ``get_state_dict()``, which ``get_state()`` flattens in order."""
        state = torch.as_tensor(np.asarray(state) if not torch.is_tensor(state) else state, device=self.device)
        if state.ndim == 1:
            state = state[None]
        template = self.get_state_dict()
        size = sum(_width(v) for v in _leaves(template))
        if state.shape[-1] != size:
            raise ValueError(f"state vector has {state.shape[-1]} values; this task's get_state() has {size} "
                             "(was it recorded with another object set or control mode?)")
        self.set_state_dict(_unflatten_like(template, state), env_idx)

    def get_obs(self, info=None, unflattened: bool = False):
        if self.custom_obs_mode is None:
            return super().get_obs(info, unflattened)
        if info is None:
            info = self.get_info()
        proprio = self.agent.proprioception_vector()
        contact = self.contact_bits.float()
        if self.custom_obs_mode == "visuotactile":
            return dict(pcd=self.point_cloud(contact), proprio=proprio, contact=contact)
        obs = dict(proprio=proprio, object_id=self.obj_onehot.clone(), object_pose=self.object_pose())
        if self.custom_obs_mode == "state_baseline_contact":
            obs["contact"] = contact
        return obs

    def camera_points(self) -> list[np.ndarray]:
        """Per sub-scene, the world points the depth camera sees inside the workspace crop."""
        if self.pcd_source == "camera":
            obs = super().get_obs(unflattened=True)
            xyzw = obs["pointcloud"]["xyzw"].cpu().numpy()
            out = []
            for cloud in xyzw:
                pts = cloud[cloud[:, 3] > 0, :3]
                out.append(pts[self.workspace.mask(pts)])
            return out
        if self._raycasters is None:
            self._raycasters = self._build_raycasters()
        out = []
        for caster in self._raycasters:
            pts = caster.points()
            out.append(pts[self.workspace.mask(pts)])
        return out

    def depth_images(self) -> list[np.ndarray]:
        """Per sub-scene, the (H, W) depth image in metres of the task's depth camera (0: no return), as
        a real depth camera at ``depth_camera_pose()`` would see the robot and the object."""
        if self._raycasters is None:
            self._raycasters = self._build_raycasters()
        return [caster.depth_image() for caster in self._raycasters]

    @staticmethod
    def depth_camera_pose() -> np.ndarray:
        """The depth camera's pose (4, 4) in the world frame, SAPIEN's camera convention."""
        return sapien_utils.look_at(CAMERA_EYE, CAMERA_TARGET).sp.to_transformation_matrix()

    def _build_raycasters(self) -> list[RaycastCamera]:
        cam_T = self.depth_camera_pose()
        casters = []
        for i in range(self.num_envs):
            # The table is left out: everything it hides lies below its top, which the crop drops anyway,
            # and it would cover most pixels (a 6x cheaper cast without it).
            bodies = [link._bodies[i] for link in self.agent.robot.get_links()] + [self.obj._bodies[i]]
            casters.append(RaycastCamera(cam_T, self.depth_camera, bodies))
        return casters

    def point_cloud(self, contact: torch.Tensor | None = None) -> torch.Tensor:
        """P_t (N, 512, 6): 508 FPS camera points and the 4 FK fingertips with one-hot labels."""
        if contact is None:
            contact = self.contact_bits.float()
        sampled = np.stack([farthest_point_sample(p, NUM_CAMERA_POINTS) for p in self.camera_points()])
        cam = torch.as_tensor(sampled, device=self.device)
        return labeled_point_cloud(cam, self.agent.tip_positions, contact)


def _leaves(d: dict):
    for v in d.values():
        if isinstance(v, dict):
            yield from _leaves(v)
        else:
            yield v


def _width(v) -> int:
    return 1 if v.ndim == 1 else v.shape[-1]


def _unflatten_like(template: dict, flat: torch.Tensor, start: int = 0) -> dict:
    """The nested dict of ``template``'s layout cut from ``flat`` (N, D), as flatten_state_dict orders it."""

    def cut(t: dict) -> dict:
        nonlocal start
        out = {}
        for k, v in t.items():
            if isinstance(v, dict):
                out[k] = cut(v)
                continue
            w = _width(v)
            piece = flat[:, start : start + w]
            out[k] = (piece[:, 0] if v.ndim == 1 else piece).to(v.dtype)
            start += w
        return out

    return cut(template)


def _register():
    from unidex_bench.tasks.ids import drop_placeholders, task_ids

    drop_placeholders([i for i in task_ids() if i.startswith("UniDexGraspLift")])
    register_env("UniDexGraspLift-v1", max_episode_steps=EPISODE_STEPS)(UniDexGraspLiftEnv)
    for object_id in OBJECT_IDS:
        # one class per registered id keeps ManiSkill's registry (which keys on the class) unambiguous
        cls = type(f"UniDexGraspLift_{object_id}", (UniDexGraspLiftEnv,), {})
        register_env(f"UniDexGraspLift-{object_id}-v1", max_episode_steps=EPISODE_STEPS, object_ids=[object_id])(cls)


_register()
