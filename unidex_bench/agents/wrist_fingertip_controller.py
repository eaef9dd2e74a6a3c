"""Control mode ``pd_wrist_fingertip_target``: the paper's 21-D task-space action (eq. action).

a_t = (wrist position 3, wrist rotation 6D 6, thumb/index/middle/ring tip positions in the wrist frame 12),
all in the environment's world frame for the wrist. Arm DLS IK tracks the wrist pose, per-finger IK
tracks the fingertips, and the joint PD drives track the resulting 23 joint targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from gymnasium import spaces


from unidex_bench.agents.action_layout import TIPS, WRIST_POS, WRIST_ROT6D
from unidex_bench.agents.ik import DLSConfig, FingertipIK, WristIK
from unidex_bench.agents.kinematics import ArmHandKinematics
from unidex_bench.agents.residual_controller import RESIDUAL_DIM, ResidualConfig, ResidualController
from unidex_bench.agents.shaped_joint_controller import ShapedPDJointPosController, ShapedPDJointPosControllerConfig
from unidex_bench.utils.rotations import rotation_6d_to_matrix


# Per control step, warm-started from the last solution: a few iterations track a moving target, and
# more do not help a target inside an object (a grasp squeezes by aiming there).
def default_arm_ik() -> DLSConfig:
    return DLSConfig(max_iterations=15)


def default_hand_ik() -> DLSConfig:
    return DLSConfig(damping=0.01, max_iterations=8, stall_ratio=0.02, max_damping=0.2)


@dataclass
class PDWristFingertipControllerConfig(ShapedPDJointPosControllerConfig):
    arm_joint_names: list[str] = field(default_factory=list)
    hand_joint_names: list[str] = field(default_factory=list)
    tip_link_names: list[str] = field(default_factory=list)
    wrist_link_name: str = "wrist"
    arm_urdf: str = ""
    hand_urdf: str = ""
    arm_ik: DLSConfig = field(default_factory=default_arm_ik)
    hand_ik: DLSConfig = field(default_factory=default_hand_ik)
    # Bounds of the action space (world frame for the wrist, wrist frame for the tips).
    wrist_low: tuple = (-1.5, -1.5, -0.5)
    wrist_high: tuple = (1.5, 1.5, 2.0)
    tip_bound: float = 0.3
    normalize_action: bool = False
    controller_cls = None  # set below


class TaskSpaceIK:
    """The 21-D target -> 23 joint targets map of eq. (action): DLS arm IK for the wrist pose, per-finger
    IK for the fingertips. One object for the simulated controller and the real robot's deployment loop,
    so that both turn a policy's action into the same joint targets."""

    def __init__(self, kinematics: ArmHandKinematics, lower, upper, arm_ik: DLSConfig, hand_ik: DLSConfig, n_arm: int = 7):
        lower, upper = torch.as_tensor(lower, dtype=torch.float64), torch.as_tensor(upper, dtype=torch.float64)
        self.kinematics, self.n_arm = kinematics, n_arm
        self.lower, self.upper = lower, upper
        self.arm_ik = WristIK(kinematics.arm, lower[:n_arm], upper[:n_arm], arm_ik)
        self.hand_ik = FingertipIK(kinematics.hand, lower[n_arm:], upper[n_arm:], hand_ik)
        self._rotation_memo: tuple[torch.Tensor, torch.Tensor] | None = None  # (6D input, its matrix)
        self._root_inverse: tuple[object, torch.Tensor] | None = None  # (the caller's root pose, its inverse)

    def _wrist_rotation(self, rot6d: torch.Tensor) -> torch.Tensor:
        """rotation_6d_to_matrix, kept for a repeated target rotation (a held reference frame, a resting
        residual): equal inputs, the same bits."""
        memo = self._rotation_memo
        if memo is None or not torch.equal(memo[0], rot6d):
            memo = self._rotation_memo = (rot6d.clone(), rotation_6d_to_matrix(rot6d))
        return memo[1]

    def _world_to_root(self, root_world, batch: int, device) -> torch.Tensor:
        """inv(root_world) (batch, 4, 4), kept while the caller passes the same tensor (a fixed base)."""
        cached = self._root_inverse
        if cached is None or cached[0] is not root_world or cached[1].shape[0] != batch:
            root = torch.as_tensor(root_world).to(device, torch.float64)
            if root.shape[0] != batch:
                root = root.expand(batch, 4, 4)
            self._root_inverse = cached = (root_world, torch.linalg.inv(root))
        return cached[1]

    @classmethod
    def from_config(cls, cfg: "PDWristFingertipControllerConfig", lower, upper, device="cpu") -> "TaskSpaceIK":
        kinematics = ArmHandKinematics(
            open(cfg.arm_urdf).read(), open(cfg.hand_urdf).read(), cfg.arm_joint_names, cfg.hand_joint_names,
            cfg.tip_link_names, cfg.wrist_link_name, device,
        )
        return cls(kinematics, lower, upper, cfg.arm_ik, cfg.hand_ik, len(cfg.arm_joint_names))

    def solve(self, action: torch.Tensor, q0: torch.Tensor, root_world: torch.Tensor) -> torch.Tensor:
        """Joint targets (B, 23) for 21-D actions (B, 21), warm-started from q0 (B, 23); ``root_world``
        (B or 1, 4, 4) is the arm base's pose in the world frame of the actions."""
        action = torch.as_tensor(action).to(torch.float64)
        batch = action.shape[0]
        wrist_world = torch.eye(4, dtype=torch.float64, device=action.device).repeat(batch, 1, 1)
        wrist_world[:, :3, :3] = self._wrist_rotation(action[:, WRIST_ROT6D])
        wrist_world[:, :3, 3] = action[:, WRIST_POS]
        wrist_root = self._world_to_root(root_world, batch, action.device) @ wrist_world
        q_arm = self.arm_ik.solve(q0[:, : self.n_arm], wrist_root)
        tips_hand = self.kinematics.wrist_to_hand(action[:, TIPS].reshape(batch, 4, 3))
        q_hand = self.hand_ik.solve(q0[:, self.n_arm :], tips_hand)
        return torch.cat([q_arm, q_hand], dim=-1)


class PDWristFingertipController(ShapedPDJointPosController):
    config: PDWristFingertipControllerConfig

    def _initialize_joints(self):
        super()._initialize_joints()
        cfg = self.config
        limits = self.articulation.get_qlimits()[0, self.active_joint_indices].cpu().double()
        self.ik = TaskSpaceIK.from_config(cfg, limits[:, 0], limits[:, 1], self.device)
        self.kinematics = self.ik.kinematics
        self._root_world = None

    def _initialize_action_space(self):
        cfg = self.config
        low = np.concatenate([cfg.wrist_low, -np.ones(6), -cfg.tip_bound * np.ones(12)]).astype(np.float32)
        high = np.concatenate([cfg.wrist_high, np.ones(6), cfg.tip_bound * np.ones(12)]).astype(np.float32)
        self.single_action_space = spaces.Box(low, high, dtype=np.float32)

    def reset_subscenes(self, env_idx: torch.Tensor | None) -> None:
        """Reset the controller state of the sub-scenes ``env_idx`` (None: all) and no other: the IK warm
        start (and the shaper) start from the configuration those robots were reset to."""
        super().reset_subscenes(env_idx)
        self._root_world = None  # the episode may place the robot anew
        q = self.qpos.clone().double()
        current = getattr(self, "_ik_qpos", None)
        if env_idx is None or current is None or current.shape != q.shape:
            self._ik_qpos = q
        else:
            current[env_idx] = q[env_idx].to(current.device)

    def solve(self, action: torch.Tensor, q0: torch.Tensor) -> torch.Tensor:
        """Joint targets (B, 23) for a batch of 21-D actions, warm-started from q0 (B, 23)."""
        # The arm's base is fixed within an episode: its pose is read once per reset (or restored state).
        if self._root_world is None:
            self._root_world = self.articulation.pose.to_transformation_matrix()
        return self.ik.solve(action, q0, self._root_world)

    def set_action(self, action: torch.Tensor):
        action = self._preprocess_action(action)
        self._step = 0
        self._start_qpos = self.qpos
        q = self.solve(torch.as_tensor(action, device=self.device), self._ik_qpos.to(self.device))
        self._ik_qpos = q
        self._target_qpos = q.to(self._start_qpos.dtype)
        self.set_drive_targets(self._target_qpos)

    def get_state(self) -> dict:
        return {"ik_qpos": self._ik_qpos, **super().get_state()}

    def set_state(self, state: dict):
        super().set_state(state)
        self._root_world = None
        if state is not None and "ik_qpos" in state:
            # tensors or numpy arrays (ManiSkill's trajectory replay passes numpy), batched or one env's
            q = torch.as_tensor(state["ik_qpos"], dtype=torch.float64, device=self.device)
            self._ik_qpos = q.reshape(-1, q.shape[-1]).clone()


PDWristFingertipControllerConfig.controller_cls = PDWristFingertipController


@dataclass
class PDWristFingertipResidualControllerConfig(PDWristFingertipControllerConfig):
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    controller_cls = None  # set below


class PDWristFingertipResidualController(PDWristFingertipController):
    """Control mode ``pd_wrist_fingertip_residual``: the 18-D raw residual u_t in [-1, 1] of eq. (residual)
    is smoothed, accumulated and added to the reference stream the task attaches; the corrected 21-D
    target then goes through the same IK as ``pd_wrist_fingertip_target``. ``last_target`` holds the
    final corrected target of the step: the action that demonstrations store."""

    config: PDWristFingertipResidualControllerConfig

    def _initialize_joints(self):
        super()._initialize_joints()
        self.residual = ResidualController(self.scene.num_envs, self.config.residual, device=self.device)
        self.reference_source = None
        self.last_target = None

    def _initialize_action_space(self):
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(RESIDUAL_DIM,), dtype=np.float32)

    def attach_reference(self, source) -> None:
        """``source()`` returns the current reference targets (N, 21) of every sub-scene."""
        self.reference_source = source

    def reset_subscenes(self, env_idx: torch.Tensor | None) -> None:
        super().reset_subscenes(env_idx)
        self.residual.reset(env_idx)

    def set_action(self, action: torch.Tensor):
        if self.reference_source is None:
            raise RuntimeError(
                "control mode 'pd_wrist_fingertip_residual' needs a reference stream: use a UniDexGraspLift "
                "task, which attaches its episode's reference, or call controller.attach_reference(fn)"
            )
        action = self._preprocess_action(action)
        reference = torch.as_tensor(self.reference_source(), dtype=torch.float32, device=self.device)
        self.last_target = self.residual.step(torch.as_tensor(action, device=self.device), reference)
        self._step = 0
        self._start_qpos = self.qpos
        q = self.solve(self.last_target, self._ik_qpos.to(self.device))
        self._ik_qpos = q
        self._target_qpos = q.to(self._start_qpos.dtype)
        self.set_drive_targets(self._target_qpos)

    def get_state(self) -> dict:
        state = super().get_state()
        state.update({f"residual_{k}": v for k, v in self.residual.get_state().items()})
        return state

    def set_state(self, state: dict):
        super().set_state(state)
        if state is not None and "residual_smoothed" in state:
            self.residual.set_state(dict(smoothed=state["residual_smoothed"], accumulated=state["residual_accumulated"]))


PDWristFingertipResidualControllerConfig.controller_cls = PDWristFingertipResidualController
