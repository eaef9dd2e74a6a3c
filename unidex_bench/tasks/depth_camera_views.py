"""The task's depth camera as the visuo-tactile observation sees it (paper eq. observation: P_t, 508
camera points and the 4 fingertips with their contact labels).

``DepthCameraViews`` gives the task its camera points (ray-cast against the robot's links and the object,
or from ManiSkill's rendered point cloud with ``pcd_source="camera"``), depth images and the labeled
point cloud. The task provides ``pcd_source``, ``depth_camera``, ``workspace``, ``agent``, ``obj`` and
``num_envs``, and resets ``_raycasters`` to None when its bodies change.
"""

from __future__ import annotations

import numpy as np
import torch

from mani_skill.utils import sapien_utils

from unidex_bench.tasks.observations.pointcloud import (
    NUM_CAMERA_POINTS, RaycastCamera, farthest_point_sample, labeled_point_cloud,
)

CAMERA_EYE, CAMERA_TARGET = (0.30, -0.40, 0.50), (-0.10, 0.0, 0.05)


class DepthCameraViews:
    """The depth camera part of the grasp-and-lift task (see the module's docstring)."""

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
