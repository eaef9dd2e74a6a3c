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
import torch

from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from unidex_bench.agents.residual_controller import RESIDUAL_DIM
from unidex_bench.objects.loader import build_object
from unidex_bench.objects.specs import OBJECTS, get_spec
from unidex_bench.references.sets import resolve_reference_set
from unidex_bench.tasks.depth_camera_views import CAMERA_EYE, CAMERA_TARGET, DepthCameraViews
from unidex_bench.tasks.full_state import FullState, state_leaves
from unidex_bench.tasks.observations.pointcloud import DepthCameraSpec, WorkspaceCrop
from unidex_bench.tasks.reference_tracking import ReferenceTracking
from unidex_bench.tasks.reward import RewardConfig, tracking_reward
from unidex_bench.tasks.robot_table_scene import SIM_FREQ, TASK_VERSION, RobotTableEnv
from unidex_bench.utils.rotations import quaternion_angle

OBJECT_IDS = list(OBJECTS)  # the one-hot identity order
NOMINAL_OBJECT_XY = (-0.08, 0.0)  # in front of the hand's rest position, 0.54 m from the robot base
PLACEMENT_XY = 0.15  # m, +- uniform
PLACEMENT_YAW = math.radians(15.0)  # +- uniform
LIFT_SUCCESS = 0.20  # m
HOLD_STEPS = 60  # 3 s at 20 Hz
EPISODE_STEPS = 200  # 10 s: approach, grasp, lift and hold
# A tabletop L515-like depth camera: front-left of the workspace, looking down at it.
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


class UniDexGraspLiftEnv(ReferenceTracking, FullState, DepthCameraViews, RobotTableEnv):
    """The grasp-and-lift task in ManiSkill's shape: the scene (``_load_scene``), the episode's placement
    (``_initialize_episode``), success (``evaluate``), the reward (``compute_dense_reward``) and the
    observations here; which reference an episode follows and its goals in ``ReferenceTracking``, the
    full saved state in ``FullState``, the depth camera's points in ``DepthCameraViews``."""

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
            leaves = list(state_leaves(obs))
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


def _register():
    from unidex_bench.tasks.ids import drop_placeholders, task_ids

    drop_placeholders([i for i in task_ids() if i.startswith("UniDexGraspLift")])
    register_env("UniDexGraspLift-v1", max_episode_steps=EPISODE_STEPS)(UniDexGraspLiftEnv)
    for object_id in OBJECT_IDS:
        # one class per registered id keeps ManiSkill's registry (which keys on the class) unambiguous
        cls = type(f"UniDexGraspLift_{object_id}", (UniDexGraspLiftEnv,), {})
        register_env(f"UniDexGraspLift-{object_id}-v1", max_episode_steps=EPISODE_STEPS, object_ids=[object_id])(cls)


_register()
