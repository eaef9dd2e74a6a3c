import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from unidex_bench.agents.residual_controller import RESIDUAL_DIM, ResidualConfig, ResidualController
from unidex_bench.utils.rotations import euler_to_matrix, matrix_to_rotation_6d, rotation_6d_to_matrix, rotation_angle


residual_sequences = arrays(
    np.float32,
    st.tuples(st.integers(1, 60), st.just(RESIDUAL_DIM)),
    elements=st.floats(-1e4, 1e4, width=32),
)


@settings(max_examples=200, deadline=None)
@given(residual_sequences, st.floats(0.01, 1.0))
def test_accumulator_never_leaves_its_bounds(seq, alpha):
    ctrl = ResidualController(1, ResidualConfig(alpha=alpha))
    bound = ctrl.config.bound()
    for u in seq:
        delta = ctrl.update(torch.from_numpy(u)[None])
        assert (delta.abs() <= bound + 1e-7).all()


def test_matches_hand_computed_sequence():
    cfg = ResidualConfig(alpha=0.5, wrist_pos_scale=1.0, wrist_rot_scale_deg=math.degrees(1.0), fingertip_scale=1.0)
    ctrl = ResidualController(1, cfg)
    u = torch.zeros(1, RESIDUAL_DIM)
    u[0, 0] = 1.0  # wrist x
    # EMA: 0.5, 0.75, 0.875, 0.9375 ; delta += s * ema * 0.05 -> 0.025, 0.0625, 0.10625 -> clipped 0.1
    expected = [0.025, 0.0625, 0.1, 0.1]
    for e in expected:
        assert ctrl.update(u)[0, 0].item() == pytest.approx(e, abs=1e-7)
    # A negative command comes back through the EMA: ema = 0.5*-1 + 0.5*0.9375 = -0.03125
    u[0, 0] = -1.0
    assert ctrl.update(u)[0, 0].item() == pytest.approx(0.1 - 0.03125 * 0.05, abs=1e-7)


def test_bounds_are_the_papers():
    b = ResidualConfig().bound()
    assert torch.allclose(b[:3], torch.tensor(0.1))
    assert torch.allclose(b[3:6], torch.tensor(math.radians(40.0)))
    assert torch.allclose(b[6:], torch.tensor(0.05))


def test_corrected_target_adds_positions_and_turns_the_reference_frame():
    ctrl = ResidualController(1)
    ref_euler = torch.tensor([[0.2, -0.3, 0.5]])
    R_ref = euler_to_matrix(ref_euler)
    reference = torch.cat([torch.tensor([[0.1, 0.2, 0.3]]), matrix_to_rotation_6d(R_ref), torch.rand(1, 12) * 0.1], -1)
    delta = torch.zeros(1, RESIDUAL_DIM)
    delta[0, :3] = torch.tensor([0.01, -0.02, 0.03])
    delta[0, 3:6] = torch.tensor([0.1, 0.0, -0.2])
    delta[0, 6:] = 0.004
    out = ctrl.apply(reference, delta)
    assert torch.allclose(out[:, :3], reference[:, :3] + delta[:, :3])
    assert torch.allclose(out[:, 9:], reference[:, 9:] + 0.004)
    assert torch.allclose(out[:, 3:9], matrix_to_rotation_6d(R_ref @ euler_to_matrix(delta[:, 3:6])), atol=1e-6)
    # zero residual gives the reference back
    assert torch.allclose(ctrl.apply(reference, torch.zeros(1, RESIDUAL_DIM)), reference, atol=1e-6)


def test_a_small_rotation_residual_stays_small_at_the_euler_singularity():
    """At 90 deg of pitch the absolute Euler angles are degenerate; the correction turns the reference's
    own frame, so 0.05 rad of residual turns the wrist by 0.05 rad, whatever the reference."""
    ctrl = ResidualController(1)
    R_ref = euler_to_matrix(torch.tensor([[0.3, math.pi / 2, -0.4]]))
    reference = torch.cat([torch.zeros(1, 3), matrix_to_rotation_6d(R_ref), torch.zeros(1, 12)], -1)
    delta = torch.zeros(1, RESIDUAL_DIM)
    delta[0, 3] = 0.05
    R = rotation_6d_to_matrix(ctrl.apply(reference, delta)[:, 3:9])
    assert torch.allclose(rotation_angle(R, R_ref), torch.tensor([0.05]), atol=1e-4)


def test_reset_per_env_and_bad_input():
    ctrl = ResidualController(2)
    ctrl.update(torch.ones(2, RESIDUAL_DIM))
    ctrl.reset(torch.tensor([0]))
    assert (ctrl.accumulated[0] == 0).all() and (ctrl.accumulated[1] != 0).all()
    with pytest.raises(ValueError, match="shape"):
        ctrl.update(torch.ones(2, 21))
    with pytest.raises(ValueError, match="NaN or inf"):
        ctrl.update(torch.full((2, RESIDUAL_DIM), float("nan")))
    with pytest.raises(ValueError, match="alpha"):
        ResidualConfig(alpha=0.0)


def test_a_partial_reset_resets_only_its_sub_scenes_controller_state():
    """ManiSkill resets controllers under an all-ones reset mask; the task names the sub-scenes instead,
    and only theirs lose the accumulated residual, the IK warm start and the shaped motion (batched GPU
    scenes): the others' drives keep the targets and velocities their shaping had reached."""
    from types import SimpleNamespace

    from unidex_bench.agents.target_shaping import TargetShaper, shaping_limits
    from unidex_bench.agents.wrist_fingertip_controller import PDWristFingertipResidualController

    n, dof = 3, 23
    ctrl = PDWristFingertipResidualController.__new__(PDWristFingertipResidualController)  # no simulator
    ctrl.residual = ResidualController(n)
    ctrl.active_joint_indices = torch.arange(dof)
    reset_qpos = torch.full((n, dof), 0.5)
    ctrl.articulation = SimpleNamespace(get_qpos=lambda: reset_qpos)
    ctrl._ik_qpos = torch.ones(n, dof, dtype=torch.float64)
    ctrl.shaper = TargetShaper(shaping_limits(), 0.01, n)
    ctrl.shaper.reset(np.zeros((n, dof)))
    for _ in range(3):
        ctrl.shaper.step(np.ones((n, dof)))  # moving toward 1 rad on every joint
    moving = {k: v.copy() for k, v in ctrl.shaper.get_state().items()}
    driven = []
    ctrl._drive = lambda position, velocity: driven.append((position.copy(), velocity.copy()))
    ctrl.residual.update(torch.ones(n, RESIDUAL_DIM))
    before = ctrl.residual.accumulated.clone()
    ctrl.reset_subscenes(torch.tensor([1]))
    assert torch.equal(ctrl.residual.accumulated[[0, 2]], before[[0, 2]]) and not ctrl.residual.accumulated[1].any()
    assert torch.equal(ctrl._ik_qpos[:, 0], torch.tensor([1.0, 0.5, 1.0], dtype=torch.float64))
    state = ctrl.shaper.get_state()
    for key in ("position", "velocity", "acceleration"):
        assert np.array_equal(state[key][[0, 2]], moving[key][[0, 2]])
    assert (state["position"][1] == 0.5).all() and not state["velocity"][1].any() and not state["acceleration"][1].any()
    assert moving["velocity"][1].all()  # it was moving: the reset stopped it
    (position, velocity), = driven  # every drive told once: the reset row at rest, the others as they were
    assert np.array_equal(position, state["position"]) and np.array_equal(velocity, state["velocity"])
    ctrl.reset_subscenes(None)  # a full reset: every sub-scene
    assert not ctrl.residual.accumulated.any() and torch.equal(ctrl._ik_qpos, reset_qpos.double())
