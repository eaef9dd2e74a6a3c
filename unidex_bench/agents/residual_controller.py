"""The bounded residual controller of the specialists (paper eq. residual, Sec. "Object-Specific Residual RL").

Per control step the policy emits a raw residual u_t in [-1, 1]^18: wrist translation (3), wrist Euler
angles (3), wrist-frame fingertip positions (12); components outside [-1, 1] are clipped to it first, as
ManiSkill's normalized controllers clip their actions (so no command moves faster than the action scale
allows). Then
    u~_t    = alpha u_t + (1 - alpha) u~_{t-1}                      (EMA)
    Delta_t = clip(Delta_{t-1} + s * u~_t * dt, Delta_min, Delta_max)   (eq. residual, dt = 0.05 s)
and the corrected target is the reference plus Delta_t in task-space coordinates (eq. action): the wrist
and fingertip positions add, and the wrist rotation's three components, accumulated as Euler angles as
the paper states, turn the reference's own frame: R = R_ref euler_to_matrix(Delta_rot). Adding them to
the absolute Euler angles of R_ref instead (task version 2 and before) went through the decomposition's
90-degree singularity, where a small correction turned a grasp across (the drill's). The result is the
final corrected 21-D target of eq. (action), the action that demonstrations store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from unidex_bench.agents.action_layout import TIPS, WRIST_POS, WRIST_ROT6D
from unidex_bench.utils.rotations import euler_to_matrix, matrix_to_rotation_6d, rotation_6d_to_matrix

RESIDUAL_DIM = 18


@dataclass
class ResidualConfig:
    alpha: float = 0.6  # EMA smoothing coefficient (1 = no smoothing)
    dt: float = 0.05  # s, the 20 Hz control period
    wrist_pos_bound: float = 0.10  # m
    wrist_rot_bound_deg: float = 40.0
    fingertip_bound: float = 0.05  # m
    # Action scale s per group: how fast a saturated command (|u| = 1) moves the residual, per second.
    # At these values a full command reaches its bound in 0.5 s.
    wrist_pos_scale: float = 0.20
    wrist_rot_scale_deg: float = 80.0
    fingertip_scale: float = 0.10

    def __post_init__(self):
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"ResidualConfig.alpha must be in (0, 1], got {self.alpha}")
        if self.dt <= 0:
            raise ValueError(f"ResidualConfig.dt must be positive, got {self.dt}")

    def bound(self) -> torch.Tensor:
        rot = math.radians(self.wrist_rot_bound_deg)
        return torch.tensor([self.wrist_pos_bound] * 3 + [rot] * 3 + [self.fingertip_bound] * 12)

    def scale(self) -> torch.Tensor:
        rot = math.radians(self.wrist_rot_scale_deg)
        return torch.tensor([self.wrist_pos_scale] * 3 + [rot] * 3 + [self.fingertip_scale] * 12)


class ResidualController:
    """Batched EMA + clipped accumulation of residuals, applied to a reference 21-D target stream."""

    def __init__(self, num_envs: int, config: ResidualConfig = ResidualConfig(), device="cpu"):
        self.config = config
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.bound = config.bound().to(self.device)
        self.scale = config.scale().to(self.device)
        self.smoothed = torch.zeros(num_envs, RESIDUAL_DIM, device=self.device)
        self.accumulated = torch.zeros(num_envs, RESIDUAL_DIM, device=self.device)
        self._start: tuple[torch.Tensor | None, torch.Tensor] | None = None
        self._rotation_memo: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def start_next_reset_at(self, env_idx: torch.Tensor | None, accumulated: torch.Tensor) -> None:
        """The accumulated residual the next reset of ``env_idx`` (None: all) leaves instead of zero (the
        task's training-time start randomization; ManiSkill resets controllers after the episode is set up)."""
        self._start = (env_idx, torch.clamp(torch.as_tensor(accumulated, dtype=torch.float32, device=self.device),
                                            -self.bound, self.bound))

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        if env_idx is None:
            self.smoothed.zero_()
            self.accumulated.zero_()
        else:
            self.smoothed[env_idx] = 0.0
            self.accumulated[env_idx] = 0.0
        if self._start is not None:
            idx, start = self._start
            self._start = None
            if idx is None:
                self.accumulated[:] = start
            else:
                self.accumulated[idx] = start

    def update(self, u: torch.Tensor) -> torch.Tensor:
        """Advance by one control step with raw residual u (N, 18); returns Delta a_t (N, 18)."""
        u = torch.as_tensor(u, dtype=torch.float32, device=self.device)
        if u.shape != (self.num_envs, RESIDUAL_DIM):
            raise ValueError(f"residual has shape {tuple(u.shape)}; expected ({self.num_envs}, {RESIDUAL_DIM})")
        if not torch.isfinite(u).all():
            raise ValueError("residual contains NaN or inf; every component must be finite")
        u = torch.clamp(u, -1.0, 1.0)
        a = self.config.alpha
        self.smoothed = a * u + (1.0 - a) * self.smoothed
        step = self.scale * self.smoothed * self.config.dt
        self.accumulated = torch.clamp(self.accumulated + step, -self.bound, self.bound)
        return self.accumulated

    def apply(self, reference: torch.Tensor, delta: torch.Tensor | None = None) -> torch.Tensor:
        """Corrected 21-D target = reference (N, 21) + Delta in task space (rotation in the reference's frame)."""
        delta = self.accumulated if delta is None else delta
        reference = reference.to(self.device)
        ref_rot, delta_rot = reference[:, WRIST_ROT6D], delta[:, 3:6]
        # The corrected rotation repeats while the reference holds a frame and the rotation residual rests
        # (most of an episode's steps): the same inputs give the same bits, so it is kept, not recomputed.
        memo = self._rotation_memo
        if memo is not None and torch.equal(memo[0], ref_rot) and torch.equal(memo[1], delta_rot):
            rot6d = memo[2]
        else:
            rot6d = corrected_rotation_6d(ref_rot, delta_rot)
            self._rotation_memo = (ref_rot.clone(), delta_rot.clone(), rot6d)
        return apply_residual(reference, delta, rot6d)

    def step(self, u: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """One control step: accumulate u and return the corrected 21-D target."""
        return self.apply(reference, self.update(u))

    def get_state(self) -> dict:
        return {"smoothed": self.smoothed.clone(), "accumulated": self.accumulated.clone()}

    def set_state(self, state: dict) -> None:
        """Accepts tensors or numpy arrays (ManiSkill's trajectory replay passes numpy), batched or one env's."""
        for key in ("smoothed", "accumulated"):
            value = torch.as_tensor(state[key], dtype=torch.float32, device=self.device)
            setattr(self, key, value.reshape(self.num_envs, RESIDUAL_DIM).clone())


def corrected_rotation_6d(reference_rot6d: torch.Tensor, delta_euler: torch.Tensor) -> torch.Tensor:
    """The corrected wrist rotation (N, 6): R_ref euler_to_matrix(Delta_rot), the residual turning the
    reference's own frame."""
    R_ref = rotation_6d_to_matrix(reference_rot6d.to(torch.float32))
    return matrix_to_rotation_6d(R_ref @ euler_to_matrix(delta_euler.to(torch.float32)))


def apply_residual(reference: torch.Tensor, delta: torch.Tensor, rot6d: torch.Tensor | None = None) -> torch.Tensor:
    """The corrected target: positions add; the rotation residual turns the reference's wrist frame
    (``rot6d``: that rotation when the caller has it already)."""
    out = reference.clone().to(torch.float32)
    out[:, WRIST_POS] = reference[:, WRIST_POS] + delta[:, 0:3]
    out[:, WRIST_ROT6D] = corrected_rotation_6d(reference[:, WRIST_ROT6D], delta[:, 3:6]) if rot6d is None else rot6d
    out[:, TIPS] = reference[:, TIPS] + delta[:, 6:18]
    return out
