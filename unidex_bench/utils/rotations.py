"""Rotation conversions used across unidex-bench: 6D, matrix, quaternion (w, x, y, z), Euler angles.

Conventions, fixed once here:
- 6D is the continuous encoding of Zhou et al. (CVPR 2019) used by the paper's action (eq. action):
  the first two *columns* of the rotation matrix, (R[:, 0], R[:, 1]) flattened to 6 numbers.
- Quaternions are (w, x, y, z), as in SAPIEN and ManiSkill.
- Euler angles are intrinsic "XYZ" (R = Rx(a) @ Ry(b) @ Rz(c)); the residual controller accumulates
  wrist rotation in these coordinates (eq. residual).
All functions take torch tensors with any leading batch shape. The conversions themselves come from
ManiSkill's port of PyTorch3D's rotation_conversions; this module fixes the conventions.
"""

from __future__ import annotations

import torch

from mani_skill.utils.geometry import rotation_conversions as rc

EULER_CONVENTION = "XYZ"


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; the two 3-vectors are the first two columns."""
    # PyTorch3D's version treats them as rows: transpose its result.
    return rc.rotation_6d_to_matrix(d6).transpose(-1, -2)


def matrix_to_rotation_6d(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): first column then second column."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    return rc.quaternion_to_matrix(q)


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) (w, x, y, z) with w >= 0."""
    return rc.standardize_quaternion(rc.matrix_to_quaternion(matrix))


def euler_to_matrix(euler: torch.Tensor) -> torch.Tensor:
    return rc.euler_angles_to_matrix(euler, EULER_CONVENTION)


def matrix_to_euler(matrix: torch.Tensor) -> torch.Tensor:
    return rc.matrix_to_euler_angles(matrix, EULER_CONVENTION)


def quaternion_to_rotation_6d(q: torch.Tensor) -> torch.Tensor:
    return matrix_to_rotation_6d(quaternion_to_matrix(q))


def rotation_6d_to_quaternion(d6: torch.Tensor) -> torch.Tensor:
    return matrix_to_quaternion(rotation_6d_to_matrix(d6))


def matrix_to_rotvec(matrix: torch.Tensor) -> torch.Tensor:
    """Axis-angle vector (..., 3) of a rotation matrix; the IK's orientation error."""
    return rc.matrix_to_axis_angle(matrix)


def rotation_angle(matrix_a: torch.Tensor, matrix_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between two rotations, numerically safe near 0 and pi."""
    rel = matrix_a.transpose(-1, -2) @ matrix_b
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.arccos(cos)


def quaternion_angle(q_a: torch.Tensor, q_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between the rotations of two unit quaternions (..., 4), either sign: the
    angle ``rotation_angle`` gives for their matrices, from half-angle chords (4 atan2(|a - b|, |a + b|)),
    which stay accurate near 0 where an arccos of a float32 cosine resolves only ~0.5 mrad."""
    sign = torch.where((q_a * q_b).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    q_b = q_b * sign
    norm = torch.linalg.vector_norm
    return 4.0 * torch.atan2(norm(q_a - q_b, dim=-1), norm(q_a + q_b, dim=-1))
