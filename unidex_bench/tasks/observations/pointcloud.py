"""The labeled point cloud of eq. (observation): 508 camera points by farthest point sampling plus the
four FK fingertip points, each with a one-hot label (1,0,0) camera, (0,1,0) non-contacting fingertip,
(0,0,1) contacting fingertip, all in the scene (world) frame: P_t in R^{512 x 6}.

Camera points come from one of two depth sources:
- ``raycast`` (default, CPU): an Open3D RaycastingScene over the posed collision meshes, cast like a
  pinhole depth camera. SAPIEN's CPU renderer (lavapipe) costs 20-40 ms per frame; this costs a few ms.
- ``camera``: ManiSkill's own camera rendering (obs_mode "pointcloud"), for GPU machines.
"""

from __future__ import annotations

from dataclasses import dataclass

import fpsample
import numpy as np
import torch

from mani_skill.utils.geometry.trimesh_utils import get_component_meshes

NUM_CAMERA_POINTS = 508
NUM_POINTS = NUM_CAMERA_POINTS + 4
LABEL_CAMERA, LABEL_TIP, LABEL_TIP_CONTACT = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class DepthCameraSpec:
    """A pinhole depth camera. Defaults: a tabletop RealSense L515-like view at reduced resolution."""

    width: int = 160
    height: int = 120
    fovy: float = np.deg2rad(55.0)
    near: float = 0.05
    far: float = 2.0


@dataclass(frozen=True)
class WorkspaceCrop:
    """Axis-aligned crop in the world frame; z > 5 mm drops the table plane, as on the real robot."""

    low: tuple[float, float, float] = (-0.45, -0.40, 0.005)
    high: tuple[float, float, float] = (0.30, 0.40, 0.70)

    def mask(self, points: np.ndarray) -> np.ndarray:
        return np.all((points >= self.low) & (points <= self.high), axis=-1)


def camera_ray_directions(spec: DepthCameraSpec) -> np.ndarray:
    """(H*W, 3) unit ray directions in SAPIEN's camera frame (x forward, y left, z up)."""
    f, _, _, _ = camera_intrinsics(spec)
    u, v = np.meshgrid(np.arange(spec.width) + 0.5, np.arange(spec.height) + 0.5)
    d = np.stack([np.ones_like(u) * f, -(u - spec.width / 2), -(v - spec.height / 2)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _open3d():
    """Open3D's ray caster, imported where it is used: state-only runs (GPU machines brought up with a
    few wheels) never need it."""
    try:
        import open3d
    except ImportError as e:
        raise ImportError(f"the visuotactile point cloud ray-casts with Open3D, which is not installed ({e}); "
                          "pip install open3d, or use obs_mode='state'") from None
    return open3d


class RaycastCamera:
    """Casts a depth image against the collision meshes of the given bodies at their current poses.

    All meshes are posed and merged into one triangle soup per call, so the scene is built in one
    Open3D call; convex hulls of each body part keep the triangle count (and the cost) small.
    """

    def __init__(self, camera_pose: np.ndarray, spec: DepthCameraSpec, bodies: list):
        self.spec = spec
        R, t = camera_pose[:3, :3], camera_pose[:3, 3]
        cam_dirs = camera_ray_directions(spec)
        self.cos_to_axis = cam_dirs[:, 0]  # SAPIEN's camera looks along its x axis
        dirs = cam_dirs @ R.T.astype(np.float32)
        self._o3d = o3d = _open3d()
        self.rays = o3d.core.Tensor(np.concatenate([np.broadcast_to(t, dirs.shape), dirs], -1).astype(np.float32))
        self.origin, self.dirs = t.astype(np.float32), dirs
        self.bodies, self.local_vertices, triangles = [], [], []
        offset = 0
        for body in bodies:
            meshes = get_component_meshes(body)
            if not meshes:
                continue
            verts, faces = [], []
            for m in meshes:
                hull = m.convex_hull if len(m.vertices) > 8 else m
                faces.append(np.asarray(hull.faces) + offset + sum(len(v) for v in verts))
                verts.append(np.asarray(hull.vertices, dtype=np.float32))
            v = np.concatenate(verts)
            self.bodies.append(body)
            self.local_vertices.append(v)
            triangles.append(np.concatenate(faces))
            offset += len(v)
        self.triangles = o3d.core.Tensor(np.concatenate(triangles).astype(np.uint32))

    def _cast(self) -> tuple[np.ndarray, np.ndarray]:
        """(H*W,) ray distance of every pixel and whether it hit something between near and far."""
        posed = []
        for body, v in zip(self.bodies, self.local_vertices):
            T = body.entity_pose.to_transformation_matrix().astype(np.float32)
            posed.append(v @ T[:3, :3].T + T[:3, 3])
        o3d = self._o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.concatenate(posed)), self.triangles)
        t_hit = scene.cast_rays(self.rays)["t_hit"].numpy()
        return t_hit, (t_hit > self.spec.near) & (t_hit < self.spec.far)

    def points(self) -> np.ndarray:
        """(M, 3) world points of the pixels that hit something between near and far."""
        t_hit, hit = self._cast()
        return self.origin + self.dirs[hit] * t_hit[hit, None]

    def depth_image(self) -> np.ndarray:
        """(H, W) float32 depth along the optical axis in metres, 0 where nothing is hit between near and
        far: what a depth camera at this pose would report (the digital twin's camera)."""
        t_hit, hit = self._cast()
        # z-depth = ray length x cos(angle to the optical axis)
        depth = np.where(hit, t_hit * self.cos_to_axis, 0.0).astype(np.float32)
        return depth.reshape(self.spec.height, self.spec.width)


def camera_intrinsics(spec: DepthCameraSpec) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of ``spec`` in the OpenCV convention (pixel centres at integer coordinates), the
    pinhole that ``camera_ray_directions`` casts."""
    f = (spec.height / 2) / np.tan(spec.fovy / 2)
    return float(f), float(f), spec.width / 2 - 0.5, spec.height / 2 - 0.5


def sapien_to_opencv_camera(pose: np.ndarray) -> np.ndarray:
    """A camera pose (4, 4) in SAPIEN's convention (x forward, y left, z up) -> the OpenCV optical frame
    (x right, y down, z forward) at the same place."""
    # columns: OpenCV x = -SAPIEN y, OpenCV y = -SAPIEN z, OpenCV z = SAPIEN x
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = np.array(pose, dtype=np.float64).copy()
    out[:3, :3] = out[:3, :3] @ R
    return out


def farthest_point_sample(points: np.ndarray, n: int = NUM_CAMERA_POINTS) -> np.ndarray:
    """(n, 3) points by farthest point sampling (fpsample's bucket QuickFPS, seeded at index 0, so the
    same cloud always gives the same samples). Fewer than n points are repeated cyclically; none
    gives zeros."""
    if len(points) == 0:
        return np.zeros((n, 3), dtype=np.float32)
    if len(points) <= n:
        return points[np.arange(n) % len(points)].astype(np.float32)
    idx = fpsample.bucket_fps_kdline_sampling(points.astype(np.float32), n, h=5, start_idx=0)
    return points[idx].astype(np.float32)


def labeled_point_cloud(camera_points: torch.Tensor, tip_points: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
    """Assemble P_t (N, 512, 6) from sampled camera points (N, 508, 3), FK tips (N, 4, 3), bits (N, 4)."""
    n = camera_points.shape[0]
    device = camera_points.device
    cam_label = torch.tensor(LABEL_CAMERA, device=device).expand(n, NUM_CAMERA_POINTS, 3)
    tip_label = torch.where(
        contact.bool()[..., None],
        torch.tensor(LABEL_TIP_CONTACT, device=device),
        torch.tensor(LABEL_TIP, device=device),
    )
    cam = torch.cat([camera_points.float(), cam_label], -1)
    tips = torch.cat([tip_points.float(), tip_label], -1)
    return torch.cat([cam, tips], dim=1)
