import math

import torch
from hypothesis import given, settings, strategies as st

from unidex_bench.utils import rotations as rot


def random_rotations(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return rot.quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True))


def test_6d_is_first_two_columns_and_round_trips():
    R = random_rotations(64)
    d6 = rot.matrix_to_rotation_6d(R)
    assert torch.allclose(d6[:, :3], R[:, :, 0]) and torch.allclose(d6[:, 3:], R[:, :, 1])
    assert torch.allclose(rot.rotation_6d_to_matrix(d6), R, atol=1e-5)


def test_6d_gram_schmidt_projects_non_orthogonal_input():
    d6 = torch.tensor([[2.0, 0, 0, 1.0, 3.0, 0]])
    R = rot.rotation_6d_to_matrix(d6)[0]
    assert torch.allclose(R, torch.eye(3), atol=1e-6)


def test_quaternion_and_euler_round_trips():
    R = random_rotations(64, seed=1)
    q = rot.matrix_to_quaternion(R)
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(rot.quaternion_to_matrix(q), R, atol=1e-5)
    assert torch.allclose(rot.euler_to_matrix(rot.matrix_to_euler(R)), R, atol=1e-4)
    assert torch.allclose(rot.rotation_6d_to_quaternion(rot.quaternion_to_rotation_6d(q)), q, atol=1e-5)


def test_euler_convention_is_intrinsic_xyz():
    a, b, c = 0.3, -0.5, 1.1
    Rx = rot.euler_to_matrix(torch.tensor([a, 0.0, 0.0]))
    Ry = rot.euler_to_matrix(torch.tensor([0.0, b, 0.0]))
    Rz = rot.euler_to_matrix(torch.tensor([0.0, 0.0, c]))
    assert torch.allclose(rot.euler_to_matrix(torch.tensor([a, b, c])), Rx @ Ry @ Rz, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.floats(min_value=0.0, max_value=math.pi - 1e-3))
def test_rotation_angle(angle):
    R = rot.euler_to_matrix(torch.tensor([0.0, 0.0, angle], dtype=torch.float64))
    assert abs(rot.rotation_angle(torch.eye(3, dtype=torch.float64), R).item() - angle) < 1e-6
