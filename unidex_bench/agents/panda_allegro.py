"""The ``panda_allegro`` agent: a Franka Panda arm (no gripper) carrying ManiSkill's right Allegro hand."""

from __future__ import annotations

from copy import deepcopy

import numpy as np
import sapien
import torch

from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import deepcopy_dict
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.allegro_hand.allegro import AllegroHandRight
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.urdf_loader import URDFLoader

from unidex_bench.agents.action_layout import ACTION_DIM
from unidex_bench.agents.kinematics import ArmHandKinematics
from unidex_bench.agents.robot_description import WRIST_LINK, build_robot_description
from unidex_bench.agents.sensors import FingertipContactSensor, proprioception
from unidex_bench.agents.shaped_joint_controller import ShapedPDJointPosControllerConfig
from unidex_bench.agents.target_shaping import JointLimits, shaping_limits
from unidex_bench.agents.wrist_fingertip_controller import (
    PDWristFingertipControllerConfig, PDWristFingertipResidualControllerConfig,
)
from unidex_bench.utils.rotations import matrix_to_rotation_6d, quaternion_to_matrix

ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
# Allegro joints in name order: index 0-3, middle 4-7, ring 8-11, thumb 12-15. (The articulation's own
# qpos order interleaves fingers: joint_0, 4, 8, 12, 1, ...; everything here goes by name.)
HAND_JOINTS = [f"joint_{i}.0" for i in range(16)]
# Fingertips in the paper's order: thumb, index, middle, ring.
TIP_LINKS = ["link_15.0_tip", "link_3.0_tip", "link_7.0_tip", "link_11.0_tip"]
FINGER_NAMES = ["thumb", "index", "middle", "ring"]

# Franka Panda joint torque limits (Nm) from its datasheet. Allegro joints give ~0.7 Nm continuous on
# the real hand; the simulation allows 5 Nm, headroom for the simulator's stiffer, point-like contacts
# where the real hand's soft pads spread the load. Measured with reference replay of scripted-v1 on
# training seeds (3 per seen object): 29/30 at 5 Nm, 26/30 at 0.7 Nm, the difference being the heaviest
# objects (power drill 0/3, bleach cleanser 2/3). The hardware loop keeps the real hand's own limits.
ARM_FORCE_LIMIT = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
ARM_STIFFNESS, ARM_DAMPING = 1e3, 1e2
HAND_STIFFNESS, HAND_DAMPING, HAND_FORCE_LIMIT = 2e2, 1e1, 5.0

# The Panda's base on the table top (z = 0) of the task's world; where the arm's reach is measured from.
ROBOT_BASE_POSE = sapien.Pose(p=[-0.615, 0.0, 0.0])

# Arm joints for the wrist 0.5 m above the table and 0.515 m in front of the base, fingers pointing down
# with their tips 0.27 m up, above the tallest object; the hand open with the thumb at its lower limits
# (its zero pose is outside them).
REST_ARM_QPOS = np.array([0.0, -0.1406, 0.0, -2.0519, 0.0, 1.9114, 0.785])
REST_HAND_QPOS = np.array([0.0] * 12 + [0.263, -0.105, -0.189, -0.162])


def robot_kinematics(description=None, device="cpu") -> ArmHandKinematics:
    """FK of the robot from joint positions alone (the simulated agent's, and the real robot's)."""
    d = description or build_robot_description()
    return ArmHandKinematics(d.arm_urdf.read_text(), d.hand_urdf.read_text(), ARM_JOINTS, HAND_JOINTS, TIP_LINKS,
                             WRIST_LINK, device)


class _ParsedOnceURDFLoader(URDFLoader):
    """ManiSkill's URDF loader that parses each robot description once per process and hands out the same
    builders to every later scene.

    A CPU worker builds a fresh scene every episode (its PhysX state starts clean), and parsing the
    robot's URDF into builders was almost half of that rebuild (a reset took 34 ms, and 18.5 ms with
    the builders reused, on a 2-core AMD EPYC). The builders hold records only (joints, shapes with
    their files and materials, inertias); each ``build()`` makes new PhysX components from them, so a
    scene built from a reused builder is the scene a fresh parse gives (rollouts across rebuilt scenes
    come out the same bit for bit, tested). The key is the file and every
    loader setting (materials, root fixing, collision options), so a different configuration parses anew."""

    _parsed: dict[tuple, dict] = {}

    def parse(self, urdf_file, srdf_file=None, package_dir=None):
        settings = sorted(((k, repr(v)) for k, v in vars(self).items() if k != "scene"))
        key = (str(urdf_file), srdf_file, package_dir, tuple(settings))
        parsed = self._parsed.get(key)
        if parsed is None:
            parsed = self._parsed[key] = super().parse(urdf_file, srdf_file, package_dir)
        for builder in parsed["articulation_builders"]:
            # into this loader's scene, with what a fresh builder starts with (build() fills these in)
            builder.set_scene(self.scene)
            builder.scene_idxs, builder.initial_pose = None, None
        return parsed


@register_agent()
class PandaAllegro(BaseAgent):
    uid = "panda_allegro"
    # ManiSkill's own Allegro materials: high-friction fingertip pads.
    urdf_config = deepcopy(AllegroHandRight.urdf_config)
    keyframes = dict(
        rest=Keyframe(qpos=np.concatenate([REST_ARM_QPOS, REST_HAND_QPOS]), pose=sapien.Pose()),
    )
    arm_joint_names = ARM_JOINTS
    hand_joint_names = HAND_JOINTS
    tip_link_names = TIP_LINKS
    wrist_link_name = WRIST_LINK
    contact_threshold = 1.0  # N: the paper's contact bit threshold (Sec. "A Four-Bit Tactile Interface")
    # The limits every control mode shapes its joint targets to (arm joints 1-7, then the hand's 16), or
    # None for targets that go to the drives as set (task version 3). ``with_target_shaping`` makes the
    # agent class of another setting.
    target_shaping: JointLimits | None = shaping_limits()

    def __init__(self, *args, contact_threshold: float | None = None, **kwargs):
        self.description = build_robot_description()
        self.urdf_path = str(self.description.urdf)
        if contact_threshold is not None:
            self.contact_threshold = float(contact_threshold)
        super().__init__(*args, **kwargs)

    _variants: dict = {}

    @classmethod
    def with_target_shaping(cls, limits: JointLimits | None) -> type["PandaAllegro"]:
        """This agent with its control modes shaping to ``limits`` (None: unshaped): a subclass, the same
        one for the same limits, that a task passes to ManiSkill as its robot."""
        if limits == cls.target_shaping:
            return cls
        key = (cls, limits)
        if key not in PandaAllegro._variants:
            PandaAllegro._variants[key] = type(cls.__name__, (cls,), dict(target_shaping=limits, __module__=cls.__module__))
        return PandaAllegro._variants[key]

    # Reuse the parsed robot description across scene rebuilds (``_ParsedOnceURDFLoader``); False: parse
    # the URDF for every scene, as ManiSkill does.
    reuse_parsed_urdf = True

    def _load_articulation(self, initial_pose=None):
        if not self.reuse_parsed_urdf or self.build_separate:
            return super()._load_articulation(initial_pose)
        scene = self.scene

        def loader():
            made = _ParsedOnceURDFLoader()
            made.set_scene(scene)
            return made

        # ManiSkill's loading (its URDF settings, names, state registry) with this loader in it: the scene
        # answers its create_urdf_loader() with one for this call only
        scene.create_urdf_loader = loader
        try:
            return super()._load_articulation(initial_pose)
        finally:
            del scene.create_urdf_loader

    # ------------------------------------------------------------------ controllers
    @property
    def _controller_configs(self):
        joints = self.arm_joint_names + self.hand_joint_names
        stiffness = [ARM_STIFFNESS] * 7 + [HAND_STIFFNESS] * 16
        damping = [ARM_DAMPING] * 7 + [HAND_DAMPING] * 16
        force_limit = ARM_FORCE_LIMIT + [HAND_FORCE_LIMIT] * 16

        shaping = self.target_shaping

        def limits(sl):
            return None if shaping is None else JointLimits(shaping.velocity[sl], shaping.acceleration[sl], shaping.jerk[sl])

        # The Panda's controller tracks a shaped trajectory's velocity too; the Allegro's driver is a PD loop
        # on position targets alone (shaped_joint_controller.py says what feeding it forward did)
        feedforward = (True,) * 7 + (False,) * 16

        def joint_pos(names, sl, **kw):
            return ShapedPDJointPosControllerConfig(
                names, kw.pop("lower", None), kw.pop("upper", None),
                stiffness[sl], damping[sl], force_limit[sl], normalize_action=False, shaping=limits(sl),
                velocity_feedforward=feedforward[sl], **kw,
            )

        arm, hand = slice(0, 7), slice(7, 23)
        task_space = dict(
            arm_joint_names=self.arm_joint_names, hand_joint_names=self.hand_joint_names,
            tip_link_names=self.tip_link_names, wrist_link_name=self.wrist_link_name,
            arm_urdf=str(self.description.arm_urdf), hand_urdf=str(self.description.hand_urdf),
            shaping=shaping, velocity_feedforward=feedforward,
        )
        configs = dict(
            pd_joint_pos=dict(arm=joint_pos(self.arm_joint_names, arm), hand=joint_pos(self.hand_joint_names, hand)),
            pd_joint_delta_pos=dict(
                arm=joint_pos(self.arm_joint_names, arm, lower=-0.1, upper=0.1, use_delta=True),
                hand=joint_pos(self.hand_joint_names, hand, lower=-0.1, upper=0.1, use_delta=True),
            ),
            pd_wrist_fingertip_target=PDWristFingertipControllerConfig(joints, None, None, stiffness, damping,
                                                                        force_limit, **task_space),
            # the residual of eq. (residual) on a reference stream that the task attaches
            pd_wrist_fingertip_residual=PDWristFingertipResidualControllerConfig(
                joints, None, None, stiffness, damping, force_limit, **task_space),
        )
        # ManiSkill's joint-delta configs clip in [-1, 1] and scale; keep them normalized like upstream.
        for c in configs["pd_joint_delta_pos"].values():
            c.normalize_action = True
        return deepcopy_dict(configs)

    def set_control_mode(self, control_mode: str = None):
        if control_mode is None:
            control_mode = self._default_control_mode
        if control_mode not in self.supported_control_modes:
            raise ValueError(
                f"unknown control mode {control_mode!r} for agent {self.uid!r}; "
                f"choose one of {sorted(self.supported_control_modes)}"
            )
        super().set_control_mode(control_mode)

    def set_action(self, action):
        self.check_action(action)
        super().set_action(action)

    def check_action(self, action) -> None:
        """Raise a ValueError that names the problem for a wrongly shaped or non-finite action."""
        arr = action.detach().cpu().numpy() if isinstance(action, torch.Tensor) else np.asarray(action)
        single = tuple(self.single_action_space.shape)
        batched = (self.scene.num_envs, *single)
        if arr.shape != batched and not (arr.shape == single and self.scene.num_envs == 1):
            what = " (the 21-D wrist/fingertip target)" if single == (ACTION_DIM,) else ""
            raise ValueError(
                f"action for control mode {self.control_mode!r} has shape {arr.shape}; expected {batched}"
                + (f" or {single}" if self.scene.num_envs == 1 else "") + what
            )
        if not np.isfinite(arr).all():
            bad = sorted(set(np.argwhere(~np.isfinite(arr.reshape(-1, single[0])))[:, 1].tolist()))
            raise ValueError(f"action contains NaN or inf at component(s) {bad}; every component must be finite")

    # ------------------------------------------------------------------ links and sensors
    def _after_init(self):
        links = self.robot.get_links()
        self.tip_links = sapien_utils.get_objs_by_names(links, self.tip_link_names)
        self.wrist_link = sapien_utils.get_obj_by_name(links, self.wrist_link_name)
        names = [j.name for j in self.robot.get_active_joints()]
        self.arm_qpos_index = torch.tensor([names.index(j) for j in self.arm_joint_names], device=self.device)
        self.hand_qpos_index = torch.tensor([names.index(j) for j in self.hand_joint_names], device=self.device)
        self.contact_sensor = FingertipContactSensor(self, threshold=self.contact_threshold)
        self.kinematics = robot_kinematics(self.description, self.device)
        # The CPU backend's one scene: PhysX's link components, read directly. ManiSkill's Link.pose builds
        # a batched Pose object per call (~30 us), and the task reads these poses several times a step;
        # the values are the same float32 numbers.
        self._cpu_tip_bodies = None if self.scene.gpu_sim_enabled else [l._objs[0] for l in self.tip_links]
        self._cpu_wrist_body = None if self.scene.gpu_sim_enabled else self.wrist_link._objs[0]

    @property
    def tip_positions(self) -> torch.Tensor:
        """(N, 4, 3) world positions of the thumb, index, middle and ring tips."""
        if self._cpu_tip_bodies is not None:
            return torch.from_numpy(np.stack([b.entity_pose.p for b in self._cpu_tip_bodies]))[None]
        return torch.stack([link.pose.p for link in self.tip_links], dim=1)

    def tip_linear_velocities(self) -> torch.Tensor:
        """(N, 12) world linear velocities of the four tips, in tip order."""
        if self._cpu_tip_bodies is not None:
            return torch.from_numpy(np.concatenate([b.linear_velocity for b in self._cpu_tip_bodies]))[None]
        return torch.stack([l.linear_velocity for l in self.tip_links], 1).reshape(self.scene.num_envs, 12)

    @property
    def wrist_pose(self) -> torch.Tensor:
        """(N, 7) world wrist pose: position and quaternion (w, x, y, z)."""
        if self._cpu_wrist_body is not None:
            pose = self._cpu_wrist_body.entity_pose
            return torch.from_numpy(np.concatenate([pose.p, pose.q]))[None]
        pose = self.wrist_link.pose
        return torch.cat([pose.p, pose.q], dim=-1)

    def current_target(self) -> torch.Tensor:
        """(N, 21) the pd_wrist_fingertip_target action that holds the robot where it is now:
        wrist position, wrist 6D rotation, fingertips in the wrist frame."""
        wp = self.wrist_pose
        R = quaternion_to_matrix(wp[:, 3:])
        tips = (self.tip_positions - wp[:, None, :3]) @ R
        return torch.cat([wp[:, :3], matrix_to_rotation_6d(R), tips.reshape(-1, 12)], dim=-1)

    def hand_qpos(self) -> torch.Tensor:
        return self.robot.get_qpos()[:, self.hand_qpos_index]

    def arm_qpos(self) -> torch.Tensor:
        return self.robot.get_qpos()[:, self.arm_qpos_index]

    def proprioception_vector(self) -> torch.Tensor:
        return proprioception(self)

    def get_proprioception(self):
        obs = super().get_proprioception()
        # The target shaper's state is controller state for restoring env states, not an observation: the
        # robot's qpos and qvel, observed, are what it shapes toward, and the observation keeps the layout
        # policies were trained on.
        if isinstance(obs.get("controller"), dict):
            obs["controller"] = self._without_shaping(obs["controller"])
            if not obs["controller"]:
                del obs["controller"]
        obs["proprio"] = proprioception(self)
        return obs

    @staticmethod
    def _without_shaping(state: dict) -> dict:
        """A controller state (or a combined controller's, by sub-controller) without the shaper's keys;
        sub-controllers left with nothing are dropped."""
        out = {k: PandaAllegro._without_shaping(v) if isinstance(v, dict) else v
               for k, v in state.items() if not k.startswith("shaped_")}
        return {k: v for k, v in out.items() if not (isinstance(v, dict) and not v)}
