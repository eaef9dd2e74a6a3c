"""Forward kinematics and Jacobians of a URDF chain, on the CPU (Pinocchio) or batched in torch.

Both backends return, for a batch of joint vectors q (B, n) and a list of links, the link poses
(B, L, 4, 4) in the chain's root frame and the Jacobians (B, L, 6, n) whose rows are the linear
velocity of the link *origin* and the angular velocity, both expressed in the root frame.
Pinocchio's world-frame Jacobian is the spatial one (the velocity of the point at the root origin,
not of the tip), so the Pinocchio backend takes the link-local Jacobian and rotates it instead.
"""

from __future__ import annotations

from contextlib import redirect_stderr, redirect_stdout
from os import devnull
from typing import Protocol, Sequence

import numpy as np
import torch


class ChainKinematics(Protocol):
    joint_names: list[str]

    def poses_and_jacobians(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


class PinocchioKinematics:
    """SAPIEN's Pinocchio model: microseconds per call, one configuration at a time (CPU simulation)."""

    def __init__(self, urdf: str, joint_names: Sequence[str], link_names: Sequence[str]):
        from sapien.wrapper.pinocchio_model import PinocchioModel

        self.joint_names = list(joint_names)
        self.link_names = list(link_names)
        self.model = PinocchioModel(urdf, np.array([0.0, 0.0, -9.81]))
        self.model.set_joint_order(self.joint_names)
        # The link order must name every link of the model; ours go first so indices 0..L-1 are ours.
        all_links = _urdf_link_names(urdf)
        self.model.set_link_order(self.link_names + [l for l in all_links if l not in self.link_names])

    def poses_and_jacobians(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        poses, jacs = self.poses_and_jacobians_np(q.detach().cpu().double().numpy())
        return (
            torch.from_numpy(poses).to(q.device, torch.float64),
            torch.from_numpy(jacs).to(q.device, torch.float64),
        )

    def poses_and_jacobians_np(self, q_np: np.ndarray, linear_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The same in numpy (float64), for the IK's numpy path. ``linear_only``: the Jacobians' three
        linear rows alone (B, L, 3, n), for callers that place points."""
        batch, n, num_links = q_np.shape[0], q_np.shape[1], len(self.link_names)
        poses = np.zeros((batch, num_links, 4, 4))
        jacs = np.zeros((batch, num_links, 3 if linear_only else 6, n))
        for b in range(batch):
            self.model.compute_forward_kinematics(q_np[b])
            for i in range(num_links):
                T = self.model.get_link_pose(i).to_transformation_matrix()
                J_local = self.model.compute_single_link_local_jacobian(q_np[b], i)
                R = T[:3, :3]
                poses[b, i] = T
                jacs[b, i, :3] = R @ J_local[:3]
                if not linear_only:
                    jacs[b, i, 3:] = R @ J_local[3:]
        return poses, jacs


class TorchKinematics:
    """pytorch_kinematics serial chains, batched on any torch device (ManiSkill's GPU simulation)."""

    def __init__(self, urdf: str, joint_names: Sequence[str], link_names: Sequence[str], device="cpu"):
        import pytorch_kinematics as pk

        self.joint_names = list(joint_names)
        self.link_names = list(link_names)
        self.device = torch.device(device)
        self.chains = []
        self.columns = []  # for each link, the columns of q that its chain uses
        with open(devnull, "w") as null, redirect_stderr(null), redirect_stdout(null):
            for link in self.link_names:
                chain = pk.build_serial_chain_from_urdf(urdf.encode(), end_link_name=link)
                chain = chain.to(dtype=torch.float64, device=self.device)
                names = chain.get_joint_parameter_names()
                self.chains.append(chain)
                self.columns.append(torch.tensor([self.joint_names.index(j) for j in names], device=self.device))

    def poses_and_jacobians(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = q.to(self.device, torch.float64)
        batch, n = q.shape
        poses = torch.zeros(batch, len(self.chains), 4, 4, dtype=q.dtype, device=q.device)
        jacs = torch.zeros(batch, len(self.chains), 6, n, dtype=q.dtype, device=q.device)
        for i, (chain, cols) in enumerate(zip(self.chains, self.columns)):
            qi = q[:, cols]
            J, T = chain.jacobian(qi, ret_eef_pose=True)
            poses[:, i] = T
            jacs[:, i][:, :, cols] = J
        return poses, jacs


def _urdf_link_names(urdf: str) -> list[str]:
    from lxml import etree as ET

    return [l.get("name") for l in ET.fromstring(urdf.encode()).iter("link")]


# A CPU worker rebuilds its scene, and with it the robot's controller and kinematics, every episode; the
# Pinocchio models are built once per process (each call computes from q alone, so one model serves all).
_PINOCCHIO_MODELS: dict[tuple, PinocchioKinematics] = {}


def make_kinematics(urdf: str, joint_names, link_names, device: torch.device | str = "cpu") -> ChainKinematics:
    """Pinocchio on the CPU (fastest for one environment per process), torch chains on a GPU."""
    if torch.device(device).type == "cpu":
        key = (urdf, tuple(joint_names), tuple(link_names))
        if key not in _PINOCCHIO_MODELS:
            _PINOCCHIO_MODELS[key] = PinocchioKinematics(urdf, joint_names, link_names)
        return _PINOCCHIO_MODELS[key]
    return TorchKinematics(urdf, joint_names, link_names, device=device)


class ArmHandKinematics:
    """FK of the composed robot from joint positions alone: wrist pose in the arm root frame and the four
    fingertips in the wrist frame. Shared by the task-space controller (its IK) and by observations that
    need FK fingertips without a simulator (the real robot)."""

    def __init__(self, arm_urdf: str, hand_urdf: str, arm_joints, hand_joints, tip_links, wrist_link="wrist", device="cpu"):
        self.arm = make_kinematics(arm_urdf, arm_joints, [wrist_link], device)
        self.hand = make_kinematics(hand_urdf, hand_joints, list(tip_links), device)
        # The wrist frame inside the hand model is fixed: find it once.
        wrist = make_kinematics(hand_urdf, hand_joints, [wrist_link], "cpu")
        T, _ = wrist.poses_and_jacobians(torch.zeros(1, len(hand_joints), dtype=torch.float64))
        self.hand_T_wrist = T[0, 0].to(device)
        self.wrist_T_hand = torch.linalg.inv(self.hand_T_wrist)

    def wrist_pose(self, q_arm: torch.Tensor) -> torch.Tensor:
        """(B, 4, 4) wrist pose in the arm root frame."""
        T, _ = self.arm.poses_and_jacobians(q_arm.to(torch.float64))
        return T[:, 0]

    def tips_in_wrist(self, q_hand: torch.Tensor) -> torch.Tensor:
        """(B, 4, 3) fingertip positions in the wrist frame."""
        T, _ = self.hand.poses_and_jacobians(q_hand.to(torch.float64))
        W = self.wrist_T_hand.to(T.device)
        return T[:, :, :3, 3] @ W[:3, :3].T + W[:3, 3]

    def wrist_to_hand(self, points: torch.Tensor) -> torch.Tensor:
        """Points (..., 3) from the wrist frame to the hand model's root frame."""
        T = self.hand_T_wrist.to(points.device, points.dtype)
        return points @ T[:3, :3].T + T[:3, 3]

    def tips_world(self, q_arm: torch.Tensor, q_hand: torch.Tensor, root_world: torch.Tensor) -> torch.Tensor:
        """(B, 4, 3) fingertip positions in the world, given the arm root pose (B, 4, 4)."""
        W = root_world.to(torch.float64) @ self.wrist_pose(q_arm)
        tips = self.tips_in_wrist(q_hand)
        return tips @ W[:, :3, :3].transpose(-1, -2) + W[:, None, :3, 3]
