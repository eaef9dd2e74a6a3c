"""Moving a reference to an episode's object placement, and the training augmentation.

Both are the rigid motion of the paper's "Reward and training": a translation and a rotation about the
vertical axis through the object's initial position, applied to every pose and point of the reference
(human wrist and tips, object, robot wrist); the wrist-frame fingertip targets are unchanged by it.
"""

from __future__ import annotations

import copy

import numpy as np

from unidex_bench.references.reference import HOIReference
from unidex_bench.references.retarget import matrix_from_wxyz, quat_wxyz


def yaw_of(q_wxyz: np.ndarray) -> float:
    w, x, y, z = q_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rigid_transform(ref: HOIReference, translation, yaw: float) -> HOIReference:
    """Rotate by ``yaw`` about the vertical through the reference's initial object position, then
    translate by ``translation`` (3,)."""
    pivot = ref.object_pose[0, :3].copy()
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.asarray(translation, dtype=np.float64)

    def move_points(p):
        return (p - pivot) @ Rz.T + pivot + t

    def move_pose(pose):
        out = pose.copy()
        out[:, :3] = move_points(pose[:, :3])
        out[:, 3:] = quat_wxyz(Rz @ matrix_from_wxyz(pose[:, 3:]))
        return out

    new = copy.copy(ref)
    new.human_wrist = move_pose(ref.human_wrist)
    new.object_pose = move_pose(ref.object_pose)
    new.human_tips = move_points(ref.human_tips)
    new.robot_wrist_pos = move_points(ref.robot_wrist_pos)
    new.robot_wrist_quat = quat_wxyz(Rz @ matrix_from_wxyz(ref.robot_wrist_quat))
    new.robot_tips_rel = ref.robot_tips_rel.copy()
    new.provenance = dict(ref.provenance, aligned=dict(translation=t.tolist(), yaw=float(yaw)))
    return new


def align_to_placement(ref: HOIReference, object_pos, object_yaw: float) -> HOIReference:
    """Move ``ref`` so that its initial object pose lands on the episode's placement (x, y, yaw)."""
    start = ref.object_pose[0]
    dyaw = object_yaw - yaw_of(start[3:])
    translation = np.array([object_pos[0] - start[0], object_pos[1] - start[1], 0.0])
    return rigid_transform(ref, translation, dyaw)


def augment(ref: HOIReference, rng: np.random.Generator, max_shift: float = 0.02, max_yaw: float = np.deg2rad(10)) -> HOIReference:
    """Training augmentation: a random small shift in x, y and yaw about the object's vertical axis."""
    shift = np.append(rng.uniform(-max_shift, max_shift, size=2), 0.0)
    return rigid_transform(ref, shift, float(rng.uniform(-max_yaw, max_yaw)))
