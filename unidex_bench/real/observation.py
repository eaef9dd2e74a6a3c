"""The policy's observation on hardware, built by the same functions as in simulation (eq. observation):
depth -> robot-base-frame points -> the task's world frame -> workspace crop -> 508 FPS points + the 4
forward-kinematics fingertips with their contact labels (P_t, 512 x 6), the 42-D proprioception and the
4 contact bits.

The task's world frame is the simulator's: the robot base sits at ``ROBOT_BASE_POSE`` in it, so a
point in the real base frame maps to the frame the policy was trained in by that constant transform.
Wrist pose and fingertips come from forward kinematics of the measured joints (the simulator reads
them from its link poses; the kinematic model is the same URDF).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from unidex_bench.agents.kinematics import ArmHandKinematics
from unidex_bench.agents.panda_allegro import robot_kinematics
from unidex_bench.agents.sensors import proprio_vector
from unidex_bench.real.drivers import CameraCalibration, CameraIntrinsics, DepthFrame, JointState, TactileFrame
from unidex_bench.real.tactile import TactileCalibration
from unidex_bench.tasks.observations.pointcloud import (
    NUM_CAMERA_POINTS, WorkspaceCrop, farthest_point_sample, labeled_point_cloud,
)
from unidex_bench.tasks.robot_table_scene import ROBOT_BASE_POSE
from unidex_bench.utils.rotations import matrix_to_quaternion


# The simulator's wrist quaternion (w, x, y, z) at the rest pose: a half turn about x (a test keeps it so).
REST_WRIST_QUATERNION = np.array([0.0, 1.0, 0.0, 0.0])


def base_to_world() -> np.ndarray:
    """(4, 4) the robot base's pose in the task's world frame."""
    return ROBOT_BASE_POSE.to_transformation_matrix().astype(np.float64)


def deproject(depth_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(M, 3) camera-frame (OpenCV) points of the pixels with a return (depth > 0), in raster order."""
    h, w = depth_m.shape
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise ValueError(f"depth image is {w}x{h}; the camera's intrinsics are for {intrinsics.width}x{intrinsics.height}")
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], -1)


@dataclass
class RobotObservation:
    """What the loop passes to the policy (``obs``, batched by one) and logs beside it."""

    obs: dict
    bits: np.ndarray  # (4,)
    counts: np.ndarray  # (S,) raw tactile counts
    wrist_world: np.ndarray  # (4, 4)
    tips_world: np.ndarray  # (4, 3)
    num_camera_points: int  # returns inside the workspace crop, before sampling
    extras: dict = field(default_factory=dict)


class ObservationBuilder:
    def __init__(self, camera: CameraCalibration, tactile: TactileCalibration, workspace: WorkspaceCrop = WorkspaceCrop(),
                 kinematics: ArmHandKinematics | None = None):
        self.camera_to_world = base_to_world() @ camera.matrix()
        self.tactile = tactile
        self.workspace = workspace
        self.kinematics = kinematics or robot_kinematics()
        self.root_world = torch.as_tensor(base_to_world())[None]
        self._last_quat: np.ndarray | None = None

    def reset(self) -> None:
        self._last_quat = None

    def camera_points(self, frame: DepthFrame) -> np.ndarray:
        """(M, 3) world points inside the workspace crop."""
        pts = deproject(frame.metres(), frame.intrinsics)
        T = self.camera_to_world
        world = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return world[self.workspace.mask(world)]

    def forward_kinematics(self, q_arm: np.ndarray, q_hand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Wrist pose (4, 4) and fingertips (4, 3) in the world frame."""
        qa = torch.as_tensor(q_arm, dtype=torch.float64)[None]
        qh = torch.as_tensor(q_hand, dtype=torch.float64)[None]
        wrist = (self.root_world @ self.kinematics.wrist_pose(qa))[0].numpy()
        tips = self.kinematics.tips_world(qa, qh, self.root_world)[0].numpy()
        return wrist, tips

    def wrist_quaternion(self, R: np.ndarray) -> np.ndarray:
        """(w, x, y, z) of R with the simulator's sign. q and -q are one rotation, and at the rest pose
        (fingers down) w is about 0, so a fixed sign rule would flip between ticks. The simulator's link
        quaternions are composed along the chain and move continuously, starting near
        ``REST_WRIST_QUATERNION``: the sign is chosen nearest to that at a trial's first tick and kept
        continuous after it."""
        q = matrix_to_quaternion(torch.as_tensor(R)).numpy()
        reference = REST_WRIST_QUATERNION if self._last_quat is None else self._last_quat
        if float(q @ reference) < 0:
            q = -q
        self._last_quat = q
        return q

    def build(self, arm: JointState, hand: JointState, frame: DepthFrame, tactile: TactileFrame) -> RobotObservation:
        wrist, tips = self.forward_kinematics(arm.position, hand.position)
        quat = self.wrist_quaternion(wrist[:3, :3])
        bits = self.tactile.bits(tactile.counts)
        proprio = proprio_vector(np.asarray(hand.position)[None], np.asarray(arm.position)[None],
                                 np.concatenate([wrist[:3, 3], quat])[None], tips[None])
        points = self.camera_points(frame)
        sampled = farthest_point_sample(points, NUM_CAMERA_POINTS)
        pcd = labeled_point_cloud(torch.as_tensor(sampled)[None], torch.as_tensor(tips, dtype=torch.float32)[None],
                                  torch.as_tensor(bits)[None])
        obs = dict(pcd=pcd.numpy().astype(np.float32), proprio=proprio.numpy().astype(np.float32), contact=bits[None].copy())
        return RobotObservation(obs=obs, bits=bits, counts=np.asarray(tactile.counts), wrist_world=wrist,
                                tips_world=tips, num_camera_points=int(len(points)))
