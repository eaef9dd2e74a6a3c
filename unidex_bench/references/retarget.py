"""Retargeting human wrist and fingertips to the robot (paper Sec. "Human-Object Interaction References").

Human wrist frame from keypoints 0 (wrist), 5 (index MCP) and 9 (middle MCP), as dex-retargeting
does: the palm normal from an SVD plane fit of those points (signed to point out of the palm), x from
the wrist to the middle MCP projected onto the palm plane, z = x cross normal.
Robot wrist frame (the Allegro `wrist` link): x = palm normal, z = finger direction, y = z cross x
(towards the index finger). Human thumb, index, middle and ring tips (keypoints 4, 8, 12, 16) map to
the Allegro thumb, index, middle and ring tips; wrist-to-tip vectors are scaled by ``scale`` and the
fixed hand-mount offset (robot wrist frame) separates the human wrist from the robot's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

TIP_KEYPOINTS = (4, 8, 12, 16)  # thumb, index, middle, ring
PALM_KEYPOINTS = (0, 5, 9)
# Robot frame from human frame: robot x = human y (normal), robot y = human z, robot z = human x.
HUMAN_TO_ROBOT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class RetargetConfig:
    scale: float = 1.0  # offline position retargeting (teleoperation configs use 1.6)
    mount_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # robot wrist minus human wrist, robot frame (m)
    right_hand: bool = True


# Human wrist -> Allegro wrist (robot wrist frame: x palm normal, y towards the index, z along the
# fingers). Fingertip positions keep their world places (scale 1: offline position retargeting, as
# DexMV does); the Allegro, about 1.5x a human hand, sits further back along its fingers and off its
# palm than the human wrist. The offset was chosen on clean top grasps replayed on training seeds
# (lifted: 10 of 18 at (-0.035, 0, -0.035), 14 of 15 at (-0.025, 0, -0.045), 19-20 of 20 from x = -0.025
# to -0.015 with z = -0.045). It is a constant of the mapping: the same for every synthesized grasp and
# the default for DexYCB sequences (`dexycb.load_sequence`).
HUMAN_TO_ALLEGRO = RetargetConfig(scale=1.0, mount_offset=(-0.02, 0.0, -0.045))


def human_wrist_frame(keypoints: np.ndarray, right_hand: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(T, 21, 3) keypoints -> wrist positions (T, 3) and rotations (T, 3, 3) with columns x, normal, z."""
    kp = np.asarray(keypoints, dtype=np.float64)
    wrist = kp[:, 0]
    palm = kp[:, PALM_KEYPOINTS]
    centred = palm - palm.mean(1, keepdims=True)
    normal = np.linalg.svd(centred)[2][:, -1]  # the plane's normal: the smallest singular direction
    # Sign: out of the palm. For a right hand (index MCP - wrist) x (middle MCP - wrist) points palm-ward.
    ref = np.cross(kp[:, 5] - wrist, kp[:, 9] - wrist) * (1.0 if right_hand else -1.0)
    normal *= np.sign(np.einsum("ti,ti->t", normal, ref))[:, None]
    x = kp[:, 9] - wrist
    x -= np.einsum("ti,ti->t", x, normal)[:, None] * normal
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    z = np.cross(x, normal)
    return wrist, np.stack([x, normal, z], axis=-1)


def human_to_robot(wrist_pos, wrist_rot, tips, cfg: RetargetConfig = RetargetConfig()):
    """Human wrist (T, 3), (T, 3, 3) and tips (T, 4, 3) -> robot wrist position (T, 3), rotation
    (T, 3, 3) and fingertip targets in the robot wrist frame (T, 4, 3)."""
    R = wrist_rot @ HUMAN_TO_ROBOT
    offset = np.asarray(cfg.mount_offset)
    robot_pos = wrist_pos + R @ offset
    rel = cfg.scale * np.einsum("tji,tkj->tki", R, tips - wrist_pos[:, None]) - offset
    return robot_pos, R, rel


def robot_to_human(robot_pos, robot_rot, tips_rel, cfg: RetargetConfig = RetargetConfig()):
    """The inverse of `human_to_robot`: the human wrist and tips that retarget to the given robot targets."""
    offset = np.asarray(cfg.mount_offset)
    wrist_pos = robot_pos - robot_rot @ offset
    wrist_rot = robot_rot @ HUMAN_TO_ROBOT.T
    tips = wrist_pos[:, None] + np.einsum("tij,tkj->tki", robot_rot, (tips_rel + offset) / cfg.scale)
    return wrist_pos, wrist_rot, tips


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_from_wxyz(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q, scalar_first=True).as_matrix()
