"""Damped-least-squares IK that respects joint limits, for the arm (wrist pose) and the hand (fingertips).

SAPIEN's Pinocchio IK ignores joint limits and ManiSkill's IK controller keeps the current qpos when IK
fails, so an unreachable target would freeze the robot. This solver instead takes projected DLS steps
(Wampler / Buss): dq = J^T (J J^T + lambda^2 I)^-1 e, clamps q to its limits, and drops the columns of
joints that sit on a limit and push outward, so it converges to the nearest reachable solution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from unidex_bench.agents.kinematics import ChainKinematics
from unidex_bench.utils.rotations import matrix_to_rotvec, rotation_angle


@dataclass
class DLSConfig:
    damping: float = 0.05
    max_iterations: int = 30
    pos_tolerance: float = 1e-3  # m
    rot_tolerance: float = 0.005  # rad (0.3 deg)
    max_step: float = 0.2  # rad per iteration and joint: keeps linearization honest far from the target
    stall_ratio: float = 1e-3  # stop once an accepted step lowers the squared error by less than 0.1%
    max_damping: float = 1.0  # stop once rejected steps have raised the damping this far


ResidualFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def _xp(x):
    """numpy for numpy arrays (the CPU path: one env per process, where torch's per-op overhead on
    3x3 problems cost more than the math), torch otherwise. The solver below uses only operations the
    two share, so one implementation serves both."""
    return np if isinstance(x, np.ndarray) else torch


_EYE_NP: dict[int, np.ndarray] = {}  # the numpy path's identities, made once per size


def _dls_step(J, e, damping):
    xp = _xp(J)
    Jt = J.swapaxes(-1, -2)
    m = J.shape[-2]
    if xp is np:
        eye = _EYE_NP.get(m)
        if eye is None:
            eye = _EYE_NP[m] = np.eye(m)
    else:
        eye = torch.eye(m, dtype=J.dtype, device=J.device)
    y = xp.linalg.solve(J @ Jt + (damping**2)[:, None, None] * eye, e[..., None])
    return (Jt @ y)[..., 0]


def _where(cond, a, b):
    """xp.where(cond, a, b). For one numpy problem (the CPU path's batch of one) a Python branch picks the
    same values: numpy's where costs a few microseconds a call, and the solver makes six per iteration."""
    if isinstance(cond, np.ndarray):
        return (a if cond.item() else b) if cond.size == 1 else np.where(cond, a, b)
    return torch.where(cond, a, b)


def _clip(x, low, high):
    """xp.clip(x, low, high) (either bound may be None); in numpy as maximum and minimum, the same values
    without np.clip's dispatch, which costs more than the comparison at this size."""
    if not isinstance(x, np.ndarray):
        return torch.clip(x, low, high)
    if low is not None:
        x = np.maximum(x, low)
    return x if high is None else np.minimum(x, high)


def dls_solve(residual: ResidualFn, q0, lower, upper, cfg: DLSConfig):
    """Generic projected DLS. ``residual(q)`` returns (error e (B, m), Jacobian (B, m, n), done (B,)).
    Arrays are all numpy or all torch.

    Levenberg-Marquardt damping: a step that does not lower |e| is rejected and the damping raised, so
    the error never grows and an unreachable target settles at a fixed point instead of oscillating.
    """
    xp = _xp(q0)
    q = xp.minimum(xp.maximum(q0, lower), upper)
    e, J, done = residual(q)
    err = (e * e).sum(-1)
    lam = xp.full_like(err, cfg.damping)
    for _ in range(cfg.max_iterations):
        if bool(done.all()):
            break
        dq = _dls_step(J, e, lam)
        blocked = ((q <= lower) & (dq < 0)) | ((q >= upper) & (dq > 0))
        if bool(blocked.any()):
            dq = _dls_step(J * (~blocked)[..., None, :], e, lam)
        dq = _clip(dq, -cfg.max_step, cfg.max_step) * (~done)[..., None]
        q_new = xp.minimum(xp.maximum(q + dq, lower), upper)
        e_new, J_new, done_new = residual(q_new)
        err_new = (e_new * e_new).sum(-1)
        better = (err_new < err) & ~done
        # Converged to the nearest reachable point: the error has stopped shrinking.
        stalled = better & (err - err_new < cfg.stall_ratio * err)
        done_new = done_new | stalled
        keep = better[..., None]
        q = _where(keep, q_new, q)
        e = _where(keep, e_new, e)
        J = _where(keep[..., None], J_new, J)
        done = _where(better, done_new, done)
        err = _where(better, err_new, err)
        lam = _where(better, _clip(lam * 0.5, cfg.damping, None), lam * 4.0)
        # Nothing left to gain anywhere: damping has grown so large that steps vanish.
        if bool(((lam > cfg.max_damping) | done).all()):
            break
    return q


def _column_cross_np(a, b):
    """np.cross(a, b, axis=-2) for (..., 3, 3) arrays: the same products and differences in the same
    order (so the same bits), without np.cross's axis moves, which cost more than the math at this size."""
    a0, a1, a2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    b0, b1, b2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-2)


def orientation_error(R, R_target):
    """Rotation error as an axis times a magnitude, in the root frame (numpy or torch).

    Below 90 deg: the resolved-rate error 1/2 sum_i r_i x r_target_i (Siciliano et al., Robotics, 3.7.3),
    the axis scaled by sin(angle), cheap (no log map). It vanishes again at 180 deg, a saddle the solver
    would stall on, so larger errors take the axis-angle vector of the log map instead."""
    numpy = isinstance(R, np.ndarray)
    cross = _column_cross_np(R, R_target) if numpy else torch.linalg.cross(R, R_target, dim=-2)
    e = 0.5 * cross.sum(-1)
    rel = R_target @ R.swapaxes(-1, -2)
    trace = np.trace(rel, axis1=-2, axis2=-1) if numpy else rel.diagonal(dim1=-2, dim2=-1).sum(-1)
    large = trace < 1.0  # cos(angle) < 0
    if bool(large.any()):
        rotvec = matrix_to_rotvec(torch.as_tensor(rel[large]))
        e = e.copy() if numpy else e.clone()
        e[large] = rotvec.numpy() if numpy else rotvec
    return e


class _RecentKinematics:
    """A chain's numpy FK and Jacobians, with the results of its last few configurations kept.

    The controller warm-starts each solve from the previous one's solution, so a solve's first evaluation
    repeats one made in the solve before; the same q gives the same bits, so it is looked up instead.
    The arrays it returns are shared with later lookups: the solver only reads them."""

    # More than the rejected steps that can follow a solve's last accepted one at the controller's
    # damping (at most 3 before the damping passes max_damping); a larger max_damping costs lookups only.
    size = 8

    def __init__(self, fk: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]):
        self.fk = fk
        self.recent: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = (q.shape, q.tobytes())
        out = self.recent.get(key)
        if out is None:
            out = self.recent[key] = self.fk(q)
            if len(self.recent) > self.size:
                del self.recent[next(iter(self.recent))]  # the oldest
        return out


def _backend(kin, q0: torch.Tensor, target: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
             limits_np: tuple[np.ndarray, np.ndarray], recent: _RecentKinematics | None):
    """(fk, q0, target, lower, upper) in numpy when the kinematics has a numpy path (Pinocchio on the
    CPU; ``recent`` wraps it), else in float64 torch on q0's device."""
    if recent is not None:
        arrays = (x.detach().cpu().double().numpy() for x in (q0, target))
        return (recent, *arrays, *limits_np)
    return (kin.poses_and_jacobians, q0.to(torch.float64), target.to(torch.float64), lower.to(q0.device),
            upper.to(q0.device))


class WristIK:
    """Arm IK: the 7 Panda joints place the Allegro wrist frame at a target pose (root frame)."""

    def __init__(self, kin: ChainKinematics, lower, upper, cfg: DLSConfig = DLSConfig()):
        self.kin, self.cfg = kin, cfg
        self.lower, self.upper = torch.as_tensor(lower, dtype=torch.float64), torch.as_tensor(upper, dtype=torch.float64)
        self._limits_np = (self.lower.cpu().numpy(), self.upper.cpu().numpy())  # the numpy path's, converted once
        numpy_fk = getattr(kin, "poses_and_jacobians_np", None)
        self._recent = _RecentKinematics(numpy_fk) if callable(numpy_fk) else None

    def solve(self, q0: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """q0 (B, 7); target (B, 4, 4) wrist pose in the arm's root frame. Returns q (B, 7)."""
        cfg = self.cfg
        fk, q0_, target_, lower, upper = _backend(self.kin, q0, target, self.lower, self.upper, self._limits_np,
                                                  self._recent)

        def residual(q):
            T, J = fk(q)
            T, J = T[:, 0], J[:, 0]
            e_pos = target_[:, :3, 3] - T[:, :3, 3]
            e_rot = orientation_error(T[:, :3, :3], target_[:, :3, :3])
            norm = lambda v: (v * v).sum(-1) ** 0.5
            done = (norm(e_pos) < cfg.pos_tolerance) & (norm(e_rot) < cfg.rot_tolerance)
            cat = np.concatenate if isinstance(e_pos, np.ndarray) else torch.cat
            return cat([e_pos, e_rot], -1), J, done

        q = dls_solve(residual, q0_, lower, upper, cfg)
        return torch.as_tensor(q, device=q0.device).to(q0.dtype)

    def error(self, q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Position (m) and rotation (rad) error of the wrist at q against target."""
        T, _ = self.kin.poses_and_jacobians(q.to(torch.float64))
        T = T[:, 0]
        target = target.to(torch.float64)
        return (target[:, :3, 3] - T[:, :3, 3]).norm(dim=-1), rotation_angle(T[:, :3, :3], target[:, :3, :3])


class FingertipIK:
    """Hand IK: each finger's 4 joints place its tip at a target point (hand root frame).

    The fingers are independent, so J J^T is block-diagonal and one stacked DLS solve is the same as
    four per-finger solves.
    """

    def __init__(self, kin: ChainKinematics, lower, upper, cfg: DLSConfig = DLSConfig()):
        self.kin, self.cfg = kin, cfg
        self.lower, self.upper = torch.as_tensor(lower, dtype=torch.float64), torch.as_tensor(upper, dtype=torch.float64)
        self._limits_np = (self.lower.cpu().numpy(), self.upper.cpu().numpy())  # the numpy path's, converted once
        numpy_fk = getattr(kin, "poses_and_jacobians_np", None)
        # The tips' positions only: the numpy path skips the Jacobians' angular rows.
        self._recent = _RecentKinematics(lambda q: numpy_fk(q, linear_only=True)) if callable(numpy_fk) else None

    def solve(self, q0: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """q0 (B, 16); targets (B, 4, 3). Returns q (B, 16)."""
        cfg = self.cfg
        batch = q0.shape[0]
        fk, q0_, targets_, lower, upper = _backend(self.kin, q0, targets, self.lower, self.upper, self._limits_np,
                                                   self._recent)

        def residual(q):
            T, J = fk(q)
            e = targets_ - T[:, :, :3, 3]
            done = (((e * e).sum(-1) ** 0.5) < cfg.pos_tolerance).all(-1)
            return e.reshape(batch, -1), J[:, :, :3].reshape(batch, -1, q.shape[-1]), done

        q = dls_solve(residual, q0_, lower, upper, cfg)
        return torch.as_tensor(q, device=q0.device).to(q0.dtype)

    def tip_positions(self, q: torch.Tensor) -> torch.Tensor:
        T, _ = self.kin.poses_and_jacobians(q.to(torch.float64))
        return T[:, :, :3, 3]
